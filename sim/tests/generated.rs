//! Every family × 100 seeds: the generated scene passes the strict loader, round-trips
//! exactly, and the ego's expert log, replayed in the simulator, never collides and never goes
//! off-road.

use std::sync::Arc;
use tpsp_sim::generate::{Family, GenConfig, generate};
use tpsp_sim::perturb::{Perturbation, apply};
use tpsp_sim::rollout::{PolicyKind, run_rollout};
use tpsp_sim::scene::{LoadOptions, parse_scene};
use tpsp_sim::{Scene, SimConfig};

#[test]
fn expert_replay_is_safe_on_every_generated_scene() {
    let mut checked = 0;
    for family in Family::ALL {
        for seed in 0..100u64 {
            let file = generate(family, seed, &GenConfig::default());
            let text = file.to_json_string();
            let back = parse_scene("gen.json", text.as_bytes(), LoadOptions::default())
                .unwrap_or_else(|e| panic!("{family:?}/{seed}: {e}"));
            assert_eq!(back, file, "{family:?}/{seed}: round trip is not exact");
            let scene = Arc::new(
                Scene::compile(&back, format!("gen/{}/{seed}", family.as_str()), "gen.json")
                    .unwrap_or_else(|e| panic!("{e}")),
            );
            let init = apply(&scene, &Perturbation::ZERO).unwrap();
            let log = run_rollout(SimConfig::default(), &init, PolicyKind::Expert, seed, usize::MAX);
            let m = log.metrics;
            assert!(
                !m.collided,
                "{family:?}/{seed}: the expert log collides: {:?}",
                log.steps.iter().find(|s| s.collided_with.is_some()).map(|s| (s.k, s.collided_with))
            );
            assert!(
                !m.off_road,
                "{family:?}/{seed}: the expert log goes off-road at step {:?}",
                log.steps.iter().find(|s| s.off_road).map(|s| s.k)
            );
            assert_eq!(m.dac, 1.0);
            assert_eq!(m.nc, 1.0);
            assert!(
                m.goal || log.steps.len() == 80,
                "{family:?}/{seed}: the expert episode ended early without its goal"
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 500);
}

/// A mistyped coordinate (one road point or one valid object position kilometres away) or a
/// road thousands of kilometres long is refused with the path of the point, before the map
/// sizes its grids by it; a scene at the limit's scale still compiles.
#[test]
fn a_scene_too_wide_or_with_too_much_road_is_refused_by_name() {
    use tpsp_sim::scene::{MAX_ROAD_LENGTH_M, MAX_SCENE_SPAN_M, Point};
    let base = generate(Family::ALL[0], 3, &GenConfig::default());
    let compile =
        |f: &tpsp_sim::scene::SceneFile| Scene::compile(f, "gen", "gen.json").map(|_| ()).map_err(|e| e.to_string());
    compile(&base).unwrap();

    let mut f = base.clone();
    f.roads[2].geometry[1].x += 1e6;
    let e = compile(&f).unwrap_err();
    assert!(e.starts_with("gen.json: roads[2].geometry[1]: the scene spans "), "{e}");
    assert!(e.contains(&format!("more than {MAX_SCENE_SPAN_M:.0} m a side")), "{e}");

    let mut f = base.clone();
    let t = f.objects[1].valid.iter().position(|&v| v).unwrap();
    f.objects[1].position[t].y -= 3e5;
    let e = compile(&f).unwrap_err();
    assert!(e.starts_with(&format!("gen.json: objects[1].position[{t}]: the scene spans ")), "{e}");

    // An invalid step's position is not part of the scene.
    let mut f = base.clone();
    if let Some(t) = f.objects[1].valid.iter().position(|&v| !v) {
        f.objects[1].position[t].y -= 3e5;
        compile(&f).unwrap();
    }

    // 12 km of span is fine (the legacy collision fixture spans 10.8 km).
    let mut f = base.clone();
    let p = f.roads[0].geometry[0];
    f.roads[0].geometry.push(Point { x: p.x + 12_000.0, ..p });
    compile(&f).unwrap();

    // A road going back and forth over 19 km: 30 legs, 570 km.
    let mut f = base.clone();
    f.roads[0].geometry = (0..31).map(|k| Point { x: p.x + if k % 2 == 0 { 0.0 } else { 19_000.0 }, ..p }).collect();
    let e = compile(&f).unwrap_err();
    assert!(e.starts_with("gen.json: roads: "), "{e}");
    assert!(e.contains(&format!("m of road in all, more than {MAX_ROAD_LENGTH_M:.0} m")), "{e}");
}

/// An object's box larger than [`MAX_OBJECT_SIZE_M`] a side is refused by name (each step
/// looks the box up in the map's cells); a bus-sized one loads.
#[test]
fn an_object_box_too_large_is_refused_by_name() {
    use tpsp_sim::scene::MAX_OBJECT_SIZE_M;
    let base = generate(Family::ALL[0], 3, &GenConfig::default());
    let with = |key: &str, x: f64| {
        let mut v: serde_json::Value = serde_json::from_str(&base.to_json_string()).unwrap();
        v["objects"][1][key] = serde_json::json!(x);
        parse_scene("gen.json", v.to_string().as_bytes(), LoadOptions::default()).map(|_| ()).map_err(|e| e.to_string())
    };
    with("length", 25.0).unwrap();
    with("width", MAX_OBJECT_SIZE_M).unwrap();
    assert_eq!(
        with("length", 1e6).unwrap_err(),
        format!(
            "gen.json: objects[1].length: must be ≤ {MAX_OBJECT_SIZE_M:.0} m (a long bus is about 25 m), found 1000000"
        )
    );
    assert!(with("height", 150.5).unwrap_err().starts_with("gen.json: objects[1].height: must be ≤ "));
}
