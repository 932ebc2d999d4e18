//! Hand-made scenes for tests (this crate's and downstream crates'): a straight two-lane road
//! along +x with road edges at y = ±`half_road_m`, and vehicles on constant-speed logs.

use crate::perturb::{EgoPerturbation, ObjectPerturbation, Perturbation, apply};
use crate::scene::{LOG_STEPS, ObjectRecord, Point, RoadRecord, SceneFile};
use crate::{EpisodeInit, Scene};
use std::sync::Arc;

/// A vehicle on a constant-velocity log along +x.
#[derive(Clone, Copy, Debug)]
pub struct Car {
    /// Position at log step 0.
    pub x0: f64,
    pub y: f64,
    pub speed_mps: f64,
    pub length: f64,
    pub width: f64,
    pub kind: &'static str,
}

impl Car {
    pub fn at(x0: f64, y: f64, speed_mps: f64) -> Car {
        Car { x0, y, speed_mps, length: 4.5, width: 2.0, kind: "vehicle" }
    }
}

/// Build a scene file: car 0 is the ego (sdc).
pub fn straight_road(cars: &[Car], half_road_m: f64) -> SceneFile {
    let objects = cars
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let pos: Vec<Point> = (0..LOG_STEPS)
                .map(|t| Point { x: c.x0 + c.speed_mps * t as f64 * 0.1, y: c.y, z: Some(0.0) })
                .collect();
            let goal = pos[LOG_STEPS - 1];
            ObjectRecord {
                position: pos,
                width: c.width,
                length: c.length,
                height: Some(1.5),
                heading: vec![0.0; LOG_STEPS],
                velocity: vec![[c.speed_mps, 0.0]; LOG_STEPS],
                valid: vec![true; LOG_STEPS],
                goal,
                kind: c.kind.to_string(),
                id: Some(i as i64),
                mark_as_expert: Some(false),
            }
        })
        .collect();
    let edge = |y: f64, id: i64| RoadRecord {
        geometry: (0..=50).map(|i| Point { x: -100.0 + 10.0 * i as f64, y, z: Some(0.0) }).collect(),
        kind: "road_edge".into(),
        map_element_id: Some(id),
        id: Some(id),
    };
    let lane = RoadRecord {
        geometry: (0..=50).map(|i| Point { x: -100.0 + 10.0 * i as f64, y: 0.0, z: Some(0.0) }).collect(),
        kind: "lane".into(),
        map_element_id: Some(2),
        id: Some(2),
    };
    SceneFile {
        name: "testkit".into(),
        scenario_id: Some("testkit".into()),
        objects,
        roads: vec![edge(-half_road_m, 0), edge(half_road_m, 1), lane],
        tl_states: serde_json::Value::Object(Default::default()),
        sdc_track_index: Some(0),
        metadata_extra: Default::default(),
    }
}

/// Compile a test scene into an `Arc<Scene>`.
pub fn compile(file: &SceneFile) -> std::sync::Arc<crate::Scene> {
    match crate::Scene::compile(file, "test", "test.json") {
        Ok(s) => std::sync::Arc::new(s),
        Err(e) => panic!("test scene does not compile: {e}"),
    }
}

/// The folder of the real GPUDrive scenes that tests read in place: `$TPSP_DATA_DIR`, else
/// `shared/data/gpudrive_examples` beside the repository. Tests skip what needs it where it is
/// absent (`.ci/run` also runs them with `TPSP_DATA_DIR` at an empty folder).
pub fn real_data_dir() -> std::path::PathBuf {
    std::env::var_os("TPSP_DATA_DIR").map(std::path::PathBuf::from).unwrap_or_else(|| {
        std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/gpudrive_examples")
    })
}

/// A mix of episode starts: two hand-made scenes, with and without a perturbation, plus one
/// real WOMD scene where [`real_data_dir`] holds it.
pub fn sample_inits() -> Vec<EpisodeInit> {
    let mut v = Vec::new();
    let a = compile(&straight_road(
        &[Car::at(0.0, 0.0, 10.0), Car::at(30.0, 0.0, 6.0), Car::at(10.0, 3.5, 12.0), Car::at(-20.0, 0.0, 14.0)],
        5.5,
    ));
    let b = compile(&straight_road(&[Car::at(0.0, 0.0, 5.0), Car::at(15.0, 0.0, 0.0), Car::at(40.0, -3.0, 8.0)], 5.0));
    for s in [&a, &b] {
        v.push(apply(s, &Perturbation::ZERO).expect("test perturbation applies"));
        let z = Perturbation::new(
            &[ObjectPerturbation { obj: 1, dv: 0.4, dt_s: -0.5 }],
            EgoPerturbation { ds_m: 1.0, dd_m: 0.5, dpsi_rad: 0.05, dv_mps: 1.0 },
        )
        .expect("test perturbation applies");
        v.push(apply(s, &z).expect("test perturbation applies"));
    }
    let real = real_data_dir().join("tfrecord-00000-of-01000_222.json");
    if let Ok(s) = Scene::load(&real, Default::default()) {
        v.push(apply(&Arc::new(s), &Perturbation::ZERO).expect("test perturbation applies"));
    } else {
        eprintln!("note: real scene not found at {}; using generated test scenes only", real.display());
    }
    v
}

/// One fuzz case of the scene loader: `bytes` as `fuzz.json`, strict and lenient; an accepted
/// scene is compiled (its result may be an error), a refused one must name the file. `Err` holds
/// the error that did not.
pub fn fuzz_load(bytes: &[u8]) -> Result<(), String> {
    for lenient in [false, true] {
        match crate::scene::parse_scene("fuzz.json", bytes, crate::scene::LoadOptions { lenient }) {
            Ok(f) => {
                let _ = Scene::compile(&f, "fuzz", "fuzz.json");
            }
            Err(e) if !e.to_string().starts_with("fuzz.json: ") => return Err(e.to_string()),
            Err(_) => {}
        }
    }
    Ok(())
}

/// Cases per property of the fuzz tests: `$TPSP_FUZZ_CASES`, else 256 (the suite's figure).
pub fn fuzz_cases() -> u32 {
    std::env::var("TPSP_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(256)
}

/// The seed of a fuzz test binary's random cases: `$PROPTEST_RNG_SEED`, else one drawn from
/// the clock, so that each run explores new cases. It is written to stderr past the test
/// harness's capture once per binary, so that a run killed from outside (out of memory, a
/// timeout) still names the seed that reproduces it.
pub fn fuzz_seed() -> u64 {
    static SEED: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *SEED.get_or_init(|| {
        let seed = std::env::var("PROPTEST_RNG_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or_else(|| {
            let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
            crate::rng::Rng::new(t.as_nanos() as u64 ^ u64::from(std::process::id())).next_u64()
        });
        use std::io::Write;
        let _ = writeln!(std::io::stderr(), "fuzz: PROPTEST_RNG_SEED={seed} reproduces these cases");
        seed
    })
}
