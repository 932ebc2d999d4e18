//! Paired rollouts (ARCHITECTURE §1 step 5, §5): with z = 0 the perturbed and the original
//! rollout are bit-identical and Δξ = 0 exactly; with a real z they differ.

use candle_core::Device;
use tpsp_actor::collect::{Collector, PairPlan, Planned, ThreatPair};
use tpsp_policy::{Policy, PolicyConfig};
use tpsp_proto::chunk::{AlignedBuf, ChunkLayout, ChunkMeta, ChunkWriter};
use tpsp_sim::perturb::{EgoPerturbation, ObjectPerturbation, apply};
use tpsp_sim::source::SceneSource;
use tpsp_sim::threat::{ThreatConfig, delta_threat};
use tpsp_sim::vec_env::{EpisodeStart, VecEnv};
use tpsp_sim::{Perturbation, SimConfig};

const E: usize = 6;
const T: usize = 32;

/// Run `chunks` chunks where every episode is paired, its perturbed start built by `z_of`.
fn run_pairs(
    z_of: impl Fn(usize) -> Perturbation + Send,
    chunks: usize,
) -> (Vec<ThreatPair>, tpsp_actor::collect::PairCounts) {
    let source = SceneSource::parse("gen:*@0..20").unwrap();
    let policy = Policy::new(PolicyConfig::default(), 7, &Device::Cpu).unwrap();
    let mut next_id = 0usize;
    let mut plan = move || {
        next_id += 1;
        let scene = source.get(next_id % source.len()).unwrap();
        let original = apply(&scene, &Perturbation::ZERO).unwrap();
        let init = apply(&scene, &z_of(next_id)).unwrap();
        Planned {
            start: EpisodeStart::new(init, 1000 + next_id as u64),
            pair: Some(PairPlan { perturbation_id: next_id as u64, original }),
        }
    };
    let mut collector = Collector::default();
    let mut venv = VecEnv::new(SimConfig::default(), E, 1, 1, |e| {
        let p = plan();
        collector.plan(e, p)
    })
    .unwrap();
    let layout = ChunkLayout::new(E, T, SimConfig::default().obs.dim()).unwrap();
    let mut buf = AlignedBuf::zeroed(layout.total_bytes());
    let mut finished = Vec::new();
    for seq in 0..chunks {
        let meta = ChunkMeta { seq_no: seq as u64, ..Default::default() };
        let mut w = ChunkWriter::new(buf.as_bytes_mut(), layout, &meta).unwrap();
        collector.fill(&mut venv, &policy, &mut w, T, |_| plan(), &mut finished).unwrap();
    }
    (std::mem::take(&mut collector.pairs), collector.pair_counts)
}

#[test]
fn zero_perturbation_pairs_are_bit_identical() {
    let (pairs, counts) = run_pairs(|_| Perturbation::ZERO, 8);
    assert!(pairs.len() >= E, "only {} pairs finished ({counts:?})", pairs.len());
    assert_eq!(counts.skipped, 0, "with z = 0 both rollouts end together, so no pair is skipped");
    let cfg = ThreatConfig::default();
    for p in &pairs {
        assert!(p.c_per.len() >= 2, "a series covers t = 0..T");
        let bits = |c: &[f32]| c.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&p.c_per), bits(&p.c_org), "pair {} differs", p.perturbation_id);
        assert_eq!(delta_threat(&p.c_per, &p.c_org, &cfg), 0.0);
    }
    // Not a vacuous comparison: the series carry threat.
    assert!(pairs.iter().any(|p| p.c_per.iter().any(|&c| c > 0.0)));
}

#[test]
fn real_perturbations_change_the_threat() {
    let z = |i: usize| {
        Perturbation::new(
            &[ObjectPerturbation { obj: 0, dv: 0.4, dt_s: 0.0 }, ObjectPerturbation { obj: 1, dv: -0.3, dt_s: 1.0 }],
            EgoPerturbation {
                ds_m: 0.0,
                dd_m: if i.is_multiple_of(2) { 0.8 } else { -0.8 },
                dpsi_rad: 0.1,
                dv_mps: 2.0,
            },
        )
        .unwrap()
    };
    let (pairs, _) = run_pairs(z, 8);
    assert!(!pairs.is_empty());
    let cfg = ThreatConfig::default();
    let differing = pairs.iter().filter(|p| delta_threat(&p.c_per, &p.c_org, &cfg) != 0.0).count();
    assert!(differing * 2 > pairs.len(), "only {differing} of {} pairs differ", pairs.len());
}
