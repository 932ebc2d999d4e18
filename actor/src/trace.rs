//! `actor trace`: one episode of a policy on one scene, step by step: the ego's speed, its
//! distance to the goal, the action taken, and the policy's marginal distribution over the
//! acceleration bins with its mean. What a held-out table cannot say (why an episode timed out
//! a few metres short of its goal) shows here.

use candle_core::Tensor;
use std::fmt::Write as _;
use tpsp_policy::Policy;
use tpsp_sim::perturb::{EpisodeInit, Perturbation, apply};
use tpsp_sim::rng::Rng;
use tpsp_sim::scene::Scene;
use tpsp_sim::vec_env::{EpisodeStart, VecEnv};
use tpsp_sim::world::dynamics::{NUM_ACCEL, NUM_STEER, accel_of_with, steer_of};
use tpsp_sim::{Control, SimConfig};

/// One step of a traced episode, before the action is applied.
#[derive(Clone, Debug, PartialEq)]
pub struct TraceStep {
    pub step: usize,
    /// The ego's speed (m/s) and distance to its goal (m).
    pub speed: f32,
    pub goal_dist: f32,
    /// The action taken: acceleration (m/s²) and steering (rad).
    pub accel: f32,
    pub steer: f32,
    /// π(accel bin | s), summed over the steering bins, and its mean (m/s²).
    pub p_accel: [f32; NUM_ACCEL],
    pub mean_accel: f32,
    pub value: f32,
    /// Does this state fail the TTC metric's test (`*` in the table)?
    pub ttc_fail: bool,
    /// The reward the action earned (every term of `sim.reward`).
    pub reward: f32,
}

/// A traced episode and how it ended.
#[derive(Clone, Debug)]
pub struct Trace {
    pub steps: Vec<TraceStep>,
    pub length: u32,
    pub goal: bool,
    pub collided: bool,
    pub off_road: bool,
    /// The lowest acceleration bin's braking (m/s²; `sim.max_brake_mps2`).
    pub max_brake: f32,
}

/// The marginal over acceleration bins of one row of the 91 joint logits
/// (index = accel_idx·13 + steer_idx), and its mean acceleration (the lowest bin braking at
/// `max_brake` m/s²).
pub fn accel_marginal(logits: &[f32], max_brake: f32) -> ([f32; NUM_ACCEL], f32) {
    let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let z: f32 = logits.iter().map(|l| (l - m).exp()).sum();
    let mut p = [0f32; NUM_ACCEL];
    for (i, l) in logits.iter().enumerate() {
        p[i / NUM_STEER] += (l - m).exp() / z;
    }
    let mean = p.iter().enumerate().map(|(i, q)| q * accel_of_with(i, max_brake)).sum();
    (p, mean)
}

/// Run `policy` on `init` (the ego controlled, greedy, or sampled from `Rng::new(seed)`),
/// recording every step.
pub fn trace(policy: &Policy, init: &EpisodeInit, sim: SimConfig, sample: Option<u64>) -> anyhow::Result<Trace> {
    let start = EpisodeStart::new(init.clone(), 0);
    let d = sim.obs.dim();
    let mut venv = VecEnv::new(SimConfig { control: Control::Sdc, ..sim }, 1, 1, 1, |_| start.clone())?;
    let (mut a, mut lp, mut v) = ([0u16; 1], [0f32; 1], [0f32; 1]);
    let mut rng = sample.map(Rng::new);
    let mut steps = Vec::new();
    loop {
        let out = policy.forward_detached(&Tensor::from_slice(&venv.obs, (1, d), policy.device())?)?;
        let logits: Vec<f32> = out.logits.flatten_all()?.to_vec1()?;
        let (p_accel, mean_accel) = accel_marginal(&logits, sim.max_brake_mps2);
        match rng.as_mut() {
            Some(rng) => policy.act(&venv.obs, 1, rng, &mut a, &mut lp, &mut v)?,
            None => policy.act_greedy(&venv.obs, 1, &mut a, &mut lp, &mut v)?,
        }
        let w = venv.world(0);
        let j = w.ego_obj();
        let g = w.goal[0];
        let idx = a[0] as usize;
        steps.push(TraceStep {
            step: w.step_idx,
            speed: w.speed[j],
            goal_dist: (g[0] - w.x[j]).hypot(g[1] - w.y[j]),
            accel: accel_of_with(idx / NUM_STEER, sim.max_brake_mps2),
            steer: steer_of(idx % NUM_STEER),
            p_accel,
            mean_accel,
            value: v[0],
            ttc_fail: tpsp_sim::metrics::ttc_offender(w, j).is_some(),
            reward: 0.0,
        });
        venv.step(&a, |_| start.clone());
        if let Some(last) = steps.last_mut() {
            last.reward = venv.rewards[0];
        }
        if let Some(f) = venv.finished.first() {
            let (length, goal, collided, off_road) = (f.length, f.goal, f.collided, f.off_road);
            return Ok(Trace { steps, length, goal, collided, off_road, max_brake: sim.max_brake_mps2 });
        }
    }
}

/// The unperturbed start of `scene`.
pub fn start_of(scene: &std::sync::Arc<Scene>) -> anyhow::Result<EpisodeInit> {
    Ok(apply(scene, &Perturbation::ZERO)?)
}

/// The trace as a table, one line per step, and how the episode ended.
pub fn table(t: &Trace) -> String {
    let mut s = format!(
        "step  speed  to goal   accel  steer   π(accel bin): {:4.1} -2.7 -1.3  0.0 +1.3 +2.7 +4.0   mean   value  ttc  reward\n",
        -t.max_brake
    );
    for st in &t.steps {
        let p: Vec<String> = st.p_accel.iter().map(|q| format!("{q:4.2}")).collect();
        let _ = writeln!(
            s,
            "{:4}  {:5.2}  {:6.2} m  {:+5.2}  {:+5.2}                 {}  {:+5.2}  {:+6.3}    {}  {:+6.3}",
            st.step,
            st.speed,
            st.goal_dist,
            st.accel,
            st.steer,
            p.join(" "),
            st.mean_accel,
            st.value,
            if st.ttc_fail { '*' } else { ' ' },
            st.reward
        );
    }
    let _ = writeln!(s, "ended: {}", crate::render::outcome(t.collided, t.off_road, t.goal, t.length));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_acceleration_marginal_sums_the_steering_bins() {
        // Joint logits: ln 3 on every action of accel bin 6 (+4 m/s²), 0 elsewhere: bin 6 holds
        // 3·13 of 3·13 + 6·13 parts = 1/3, each other bin 1/9.
        let mut l = vec![0f32; NUM_ACCEL * NUM_STEER];
        for s in 0..NUM_STEER {
            l[6 * NUM_STEER + s] = 3f32.ln();
        }
        let (p, mean) = accel_marginal(&l, 4.0);
        assert!((p[6] - 1.0 / 3.0).abs() < 1e-6 && (p[0] - 1.0 / 9.0).abs() < 1e-6, "{p:?}");
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        // Bins 0..5 are −4, −8/3, −4/3, 0, 4/3, 8/3: their sum is −4, so the mean is
        // (−4)/9 + 4/3 = 8/9 m/s².
        assert!((mean - 8.0 / 9.0).abs() < 1e-5, "{mean}");
        // With the lowest bin braking at 8 m/s², its 1/9 moves the mean by −4/9.
        let (_, mean8) = accel_marginal(&l, 8.0);
        assert!((mean8 - 4.0 / 9.0).abs() < 1e-5, "{mean8}");
    }

    #[test]
    fn a_greedy_trace_is_reproducible_and_takes_the_most_likely_bin() {
        let scene = tpsp_sim::source::SceneSource::parse("gen:car_following@7..8").unwrap().get(0).unwrap();
        let sim = SimConfig::default();
        // A factored head (π = π_steer · π_accel): the greedy action's accel bin is then the
        // argmax of the accel marginal.
        let cfg = tpsp_policy::PolicyConfig { factored_actions: true, ..Default::default() };
        let p = Policy::new(cfg, 3, &candle_core::Device::Cpu).unwrap();
        let init = start_of(&scene).unwrap();
        let a = trace(&p, &init, sim, None).unwrap();
        assert_eq!(a.steps, trace(&p, &init, sim, None).unwrap().steps);
        assert_eq!(a.steps.len(), a.length as usize);
        assert_eq!((a.steps[0].step, a.steps[1].step), (0, 1));
        for st in &a.steps {
            let bin = ((st.accel + 4.0) * 6.0 / 8.0).round() as usize;
            let best = (0..NUM_ACCEL).max_by(|&i, &k| st.p_accel[i].total_cmp(&st.p_accel[k])).unwrap();
            assert_eq!(bin, best, "step {}: {:?}", st.step, st.p_accel);
        }
        // Sampled, the same seed gives the same trace.
        let s1 = trace(&p, &init, sim, Some(9)).unwrap();
        assert_eq!(s1.steps, trace(&p, &init, sim, Some(9)).unwrap().steps);
        assert!(table(&a).lines().last().unwrap().starts_with("ended: "));
        // The rewards of the steps are the episode's return.
        let ret: f32 = a.steps.iter().map(|st| st.reward).sum();
        let mut venv =
            VecEnv::new(SimConfig { control: Control::Sdc, ..sim }, 1, 1, 1, |_| EpisodeStart::new(init.clone(), 0))
                .unwrap();
        let acts: Vec<u16> =
            a.steps.iter().map(|st| tpsp_sim::world::dynamics::encode_action(st.accel, st.steer)).collect();
        let mut ret_env = None;
        for act in acts {
            venv.step(&[act], |_| EpisodeStart::new(init.clone(), 0));
            if let Some(f) = venv.finished.first() {
                ret_env = Some(f.ego_return);
            }
        }
        assert!((ret - ret_env.unwrap()).abs() < 1e-4, "{ret} vs {ret_env:?}");
    }
}
