//! Loader tests on the real GPUDrive/WOMD scenes in `../shared/data` (read in place, never
//! copied; skipped with a message where the data is absent), plus corrupted copies made in
//! memory and a proptest fuzz of the loader.

use proptest::prelude::*;
use std::path::PathBuf;
use tpsp_sim::Scene;
use tpsp_sim::scene::{LoadOptions, SceneError, load_scene_file, parse_scene};

fn data_dir() -> Option<PathBuf> {
    let dir = tpsp_sim::testkit::real_data_dir();
    if !real_files(&dir).is_empty() {
        Some(dir)
    } else {
        eprintln!("SKIP: no real scenes at {} (set TPSP_DATA_DIR)", dir.display());
        None
    }
}

fn real_files(dir: &std::path::Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|e| e == "json")).collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn every_real_scene_loads_and_round_trips_exactly() {
    let Some(dir) = data_dir() else { return };
    let files = real_files(&dir);
    assert_eq!(files.len(), 3, "expected the three WOMD example scenes in {}", dir.display());
    for f in files {
        let raw = load_scene_file(&f, LoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
        let scene = Scene::load(&f, LoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
        assert!(scene.objects.num_objects > 10);
        assert!(!scene.map.segments.is_empty());
        assert!(scene.skipped.driveways > 0 || f.to_string_lossy().contains("_407"));
        let text = raw.to_json_string();
        let back =
            parse_scene("roundtrip.json", text.as_bytes(), LoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(back, raw, "{}: load → write → load is not exact", f.display());
        // Centred coordinates are small even though the raw ones are thousands of metres.
        let o = &scene.objects;
        let max = (0..o.x.len()).filter(|&i| o.valid[i]).fold(0.0f32, |m, i| m.max(o.x[i].abs()).max(o.y[i].abs()));
        assert!(max < 2000.0, "centred coordinates reach {max}");
    }
}

fn corrupt(
    dir: &std::path::Path,
    edit: impl FnOnce(&mut String),
) -> (String, Result<tpsp_sim::scene::SceneFile, SceneError>) {
    let name = "tfrecord-00000-of-01000_4.json";
    let mut text = std::fs::read_to_string(dir.join(name)).unwrap_or_else(|e| panic!("{e}"));
    edit(&mut text);
    let r = parse_scene(name, text.as_bytes(), LoadOptions::default());
    (name.to_string(), r)
}

#[test]
fn corrupted_copies_name_the_file_and_path() {
    let Some(dir) = data_dir() else { return };
    // Truncated.
    let (name, r) = corrupt(&dir, |t| t.truncate(t.len() / 2));
    let e = r.unwrap_err().to_string();
    assert!(e.starts_with(&name) && e.contains("invalid JSON") && e.contains("EOF"), "{e}");
    // A number replaced by a string: the first heading of objects[0].
    let (_, r) = corrupt(&dir, |t| {
        let v: serde_json::Value = serde_json::from_str(t).unwrap();
        let mut v = v;
        v["objects"][3]["position"][17]["x"] = serde_json::Value::String("oops".into());
        *t = v.to_string();
    });
    let e = r.unwrap_err().to_string();
    assert_eq!(e, format!("{name}: objects[3].position[17].x: expected a number, found a string"));
    // A heading set to NaN (as Python's json module writes it).
    let (_, r) = corrupt(&dir, |t| {
        let mut v: serde_json::Value = serde_json::from_str(t).unwrap();
        v["objects"][2]["heading"][5] = serde_json::json!(12345.678);
        *t = v.to_string().replacen("12345.678", "NaN", 1);
    });
    let e = r.unwrap_err().to_string();
    assert_eq!(e, format!("{name}: objects[2].heading[5]: expected a finite number, found NaN"));
    // No metadata.
    let (_, r) = corrupt(&dir, |t| {
        let mut v: serde_json::Value = serde_json::from_str(t).unwrap();
        v.as_object_mut().unwrap().remove("metadata");
        *t = v.to_string();
    });
    let e = r.unwrap_err().to_string();
    assert!(e.starts_with(&format!("{name}: metadata: missing")), "{e}");
    // Wrong array length, out-of-range sdc, no roads.
    let (_, r) = corrupt(&dir, |t| {
        let mut v: serde_json::Value = serde_json::from_str(t).unwrap();
        v["objects"][0]["valid"].as_array_mut().unwrap().pop();
        *t = v.to_string();
    });
    assert_eq!(r.unwrap_err().to_string(), format!("{name}: objects[0].valid: expected 91 entries, found 90"));
    let (_, r) = corrupt(&dir, |t| {
        let mut v: serde_json::Value = serde_json::from_str(t).unwrap();
        v["metadata"]["sdc_track_index"] = serde_json::json!(500);
        *t = v.to_string();
    });
    assert!(r.unwrap_err().to_string().contains("metadata.sdc_track_index: 500 is out of range"));
    let (_, r) = corrupt(&dir, |t| {
        let mut v: serde_json::Value = serde_json::from_str(t).unwrap();
        v["roads"] = serde_json::json!([]);
        *t = v.to_string();
    });
    assert!(r.unwrap_err().to_string().contains("roads: no roads"));
}

#[test]
fn legacy_fixtures_need_lenient() {
    let Some(dir) = data_dir() else { return };
    for f in ["agent-agent-collision.json", "agent-road-edge-collision.json"] {
        let p = dir.join("legacy_format_fixtures").join(f);
        let e = load_scene_file(&p, LoadOptions::default()).unwrap_err().to_string();
        assert!(e.starts_with(f) && e.contains("missing"), "{e}");
        let scene = Scene::load(&p, LoadOptions { lenient: true }).unwrap_or_else(|e| panic!("{e}"));
        assert!(scene.objects.num_objects >= 1);
    }
}

fn small_real_scene() -> Option<String> {
    static CACHE: std::sync::OnceLock<Option<String>> = std::sync::OnceLock::new();
    CACHE.get_or_init(load_small_real_scene).clone()
}

fn load_small_real_scene() -> Option<String> {
    let dir = data_dir()?;
    let text = std::fs::read_to_string(dir.join("tfrecord-00002-of-01000_407.json")).ok()?;
    let mut v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v["objects"].as_array_mut()?.truncate(15);
    v["roads"].as_array_mut()?.truncate(6);
    Some(v.to_string())
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 200,
        rng_seed: proptest::test_runner::RngSeed::Fixed(tpsp_sim::testkit::fuzz_seed()),
        ..ProptestConfig::default()
    })]

    /// Random byte edits of a real scene: the loader returns Ok or an Err that names its file,
    /// and an accepted scene compiles or fails with an error; never a panic.
    #[test]
    fn fuzz_bytes_never_panic(edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8)) {
        let Some(text) = small_real_scene() else { return Ok(()) };
        let mut bytes = text.into_bytes();
        for (i, b) in edits {
            let i = i.index(bytes.len());
            bytes[i] = b;
        }
        if let Err(e) = tpsp_sim::testkit::fuzz_load(&bytes) {
            prop_assert!(false, "an error that does not name its file: {e}");
        }
    }

    /// Random value replacements at random JSON paths: never a panic, and an Err names a path.
    #[test]
    fn fuzz_values_never_panic(obj in 0usize..16, key in 0usize..12, step in 0usize..95, val in 0usize..8) {
        let Some(text) = small_real_scene() else { return Ok(()) };
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let keys = ["position", "heading", "velocity", "valid", "width", "length", "height", "goalPosition", "type", "id", "mark_as_expert", "nope"];
        let vals = [serde_json::json!(null), serde_json::json!("x"), serde_json::json!(-1), serde_json::json!(1e308), serde_json::json!([]), serde_json::json!({}), serde_json::json!(true), serde_json::json!(3.5)];
        if let Some(o) = v["objects"].get_mut(obj) {
            let target = &mut o[keys[key]];
            if let Some(a) = target.as_array_mut() {
                if step < a.len() { a[step] = vals[val].clone(); } else { a.truncate(step % 91); }
            } else {
                *target = vals[val].clone();
            }
        }
        let bytes = v.to_string().into_bytes();
        if let Err(e) = tpsp_sim::testkit::fuzz_load(&bytes) {
            prop_assert!(false, "an error that does not name its file: {e}");
        }
    }
}
