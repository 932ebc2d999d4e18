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
