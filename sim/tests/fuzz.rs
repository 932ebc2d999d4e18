//! Fuzzing the scene loader on generated scenes (no data directory needed): random byte edits,
//! truncations and value replacements at random JSON paths of a GPUDrive-format scene. The
//! loader returns `Ok` or an `Err` that names its file, and a loaded scene compiles or fails
//! with an error; nothing panics.
//!
//! `TPSP_FUZZ_CASES` sets the number of cases per property (256 by default, for CI); the
//! issue #13 figure is `TPSP_FUZZ_CASES=10000 cargo test -p tpsp-sim --test fuzz`. Each run
//! draws new cases; the seed goes to stderr, and `PROPTEST_RNG_SEED=<seed>` replays them.

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use std::sync::OnceLock;
use tpsp_sim::generate::{Family, GenConfig, generate};
use tpsp_sim::testkit::{fuzz_cases, fuzz_load, fuzz_seed};

/// One generated scene per family as GPUDrive JSON text.
fn scenes() -> &'static [String] {
    static S: OnceLock<Vec<String>> = OnceLock::new();
    S.get_or_init(|| Family::ALL.iter().map(|&f| generate(f, 7, &GenConfig::default()).to_json_string()).collect())
}

fn check(bytes: &[u8]) -> Result<(), TestCaseError> {
    fuzz_load(bytes).map_err(|e| TestCaseError::fail(format!("an error that does not name its file: {e}")))
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: fuzz_cases(),
        rng_seed: RngSeed::Fixed(fuzz_seed()),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// Random byte edits and a random truncation.
    #[test]
    fn byte_edits_never_panic(
        family in 0usize..5,
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..8),
        cut in prop::option::of(any::<prop::sample::Index>()),
    ) {
        let mut bytes = scenes()[family].clone().into_bytes();
        for (i, b) in edits {
            let i = i.index(bytes.len());
            bytes[i] = b;
        }
        if let Some(c) = cut {
            bytes.truncate(c.index(bytes.len()));
        }
        check(&bytes)?;
    }

    /// A random value at a random path: an object's field (one step of a series, or all of
    /// it), a road's field, or a top-level key.
    #[test]
    fn value_replacements_never_panic(
        family in 0usize..5,
        where_ in 0usize..3,
        index in 0usize..40,
        key in 0usize..16,
        step in 0usize..100,
        val in 0usize..12,
    ) {
        let mut v: serde_json::Value = serde_json::from_str(&scenes()[family]).unwrap();
        let object_keys = ["position", "heading", "velocity", "valid", "width", "length", "height", "goalPosition", "type", "id", "mark_as_expert", "nope"];
        let road_keys = ["geometry", "type", "id", "map_element_id", "nope"];
        let top_keys = ["objects", "roads", "name", "scenario_id", "metadata", "tl_states", "nope"];
        let vals = [
            serde_json::json!(null), serde_json::json!("x"), serde_json::json!(-1), serde_json::json!(1e308),
            serde_json::json!(-1e308), serde_json::json!([]), serde_json::json!({}), serde_json::json!(true),
            serde_json::json!(3.5), serde_json::json!(u64::MAX), serde_json::json!([[1, 2]]), serde_json::json!({"x": 1}),
        ];
        let value = vals[val].clone();
        let target = match where_ {
            0 => v["objects"].get_mut(index).map(|o| &mut o[object_keys[key % object_keys.len()]]),
            1 => v["roads"].get_mut(index).map(|r| &mut r[road_keys[key % road_keys.len()]]),
            _ => Some(&mut v[top_keys[key % top_keys.len()]]),
        };
        if let Some(target) = target {
            match target.as_array().map(Vec::len) {
                Some(n) if step < n => target[step] = value,
                Some(_) if step % 2 == 0 => {
                    if let Some(a) = target.as_array_mut() {
                        a.truncate(step % 91);
                    }
                }
                _ => *target = value,
            }
        }
        check(v.to_string().as_bytes())?;
    }
}
