//! VecEnv: bit-identical results on 1 and 2 threads, and identical reruns.

use tpsp_sim::rng::Rng;
use tpsp_sim::testkit::sample_inits;
use tpsp_sim::vec_env::{EpisodeStart, VecEnv};
use tpsp_sim::{Control, SimConfig};

struct Run {
    obs: Vec<f32>,
    rewards: Vec<f32>,
    ends: Vec<(usize, u32, u32)>,
}

fn run(cfg: SimConfig, threads: usize, agents: usize, steps: usize) -> Run {
    let inits = sample_inits();
    let mut next = 0usize;
    let mut hook = |e: usize| {
        next += 1;
        EpisodeStart::new(inits[(e + next) % inits.len()].clone(), next as u64)
    };
    let num_envs = 12;
    let mut venv = VecEnv::new(cfg, num_envs, agents, threads, &mut hook).unwrap();
    let mut rng = Rng::new(42);
    let mut actions = vec![0u16; num_envs * agents];
    let mut out = Run { obs: Vec::new(), rewards: Vec::new(), ends: Vec::new() };
    for _ in 0..steps {
        for a in actions.iter_mut() {
            *a = rng.below(91) as u16;
        }
        venv.step(&actions, &mut hook);
        out.obs.extend_from_slice(&venv.obs);
        out.rewards.extend_from_slice(&venv.rewards);
        out.ends.extend(venv.finished.iter().map(|f| (f.env_idx, f.length, f.ego_return.to_bits())));
    }
    out
}

fn same(a: &Run, b: &Run) {
    assert_eq!(a.obs.len(), b.obs.len());
    assert!(a.obs.iter().zip(&b.obs).all(|(x, y)| x.to_bits() == y.to_bits()), "observations differ");
    assert!(a.rewards.iter().zip(&b.rewards).all(|(x, y)| x.to_bits() == y.to_bits()), "rewards differ");
    assert_eq!(a.ends, b.ends);
}

#[test]
fn two_threads_match_serial_bit_for_bit() {
    for (control, agents) in [(Control::Sdc, 1), (Control::AllVehicles, 8)] {
        let cfg = SimConfig { control, ..Default::default() };
        let serial = run(cfg, 1, agents, 200);
        let parallel = run(cfg, 2, agents, 200);
        assert!(!serial.ends.is_empty(), "episodes must end and reset in 200 steps");
        same(&serial, &parallel);
        same(&serial, &run(cfg, 1, agents, 200));
        // More threads than this machine's cores: several helpers share the back of the queue.
        same(&serial, &run(cfg, 4, agents, 200));
    }
}
