//! Single-scene rollouts with a simple built-in policy (expert log replay, constant, random),
//! recorded step by step with the threat components c_t and the episode's safety metrics.
//! Used by `sim rollout` and `sim render`, and as the reference for paired rollouts.

use crate::config::SimConfig;
use crate::metrics::{EpisodeMetrics, MetricsTracker};
use crate::perturb::{EgoAdjustment, EpisodeInit, Perturbation, apply};
use crate::render::{BoxMark, Frame, RenderOptions, Trace, render, save_png, side_by_side};
use crate::rng::Rng;
use crate::scene::Scene;
use crate::threat::{StepThreat, ThreatConfig, step_threat, threat};
use crate::world::World;
use crate::world::dynamics::{NUM_ACTIONS, encode_action};
use serde::Serialize;
use std::sync::Arc;

/// A built-in policy for the ego.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum PolicyKind {
    /// Replay the ego's logged (expert) trajectory.
    Expert,
    /// Hold speed and steer straight.
    Constant,
    /// Uniform random actions from the seed.
    Random,
}

#[derive(Clone, Copy, Debug, Serialize)]
pub struct ObjectStateLog {
    pub obj: u32,
    pub x: f32,
    pub y: f32,
    pub heading: f32,
    pub speed: f32,
}

#[derive(Clone, Debug, Serialize)]
pub struct StepLog {
    /// Episode step after the action (1 = first step).
    pub k: usize,
    pub action: u16,
    pub ego: ObjectStateLog,
    /// Objects present after the step.
    pub objects: Vec<ObjectStateLog>,
    pub threat: StepThreat,
    pub collided_with: Option<u32>,
    pub off_road: bool,
    pub goal: bool,
    pub reward: f32,
}

/// A whole rollout. Positions are centred scene coordinates; add `origin` for raw ones.
#[derive(Clone, Debug, Serialize)]
pub struct RolloutLog {
    pub scene_id: String,
    pub origin: [f64; 2],
    pub policy: PolicyKind,
    pub seed: u64,
    pub perturbation: Perturbation,
    pub adjustment: EgoAdjustment,
    /// The ego's goal (centred coordinates) and how far the reachable goal moved it back (m).
    pub goal: [f32; 2],
    pub goal_moved_m: f32,
    pub start: ObjectStateLog,
    pub steps: Vec<StepLog>,
    /// The c_t series, one per step.
    pub c_series: Vec<f32>,
    /// ξ of the rollout (eq. 14).
    pub xi: f32,
    pub ego_return: f32,
    pub truncated: bool,
    pub metrics: EpisodeMetrics,
}

fn state(w: &World, j: usize) -> ObjectStateLog {
    ObjectStateLog { obj: j as u32, x: w.x[j], y: w.y[j], heading: w.heading[j], speed: w.speed[j] }
}

/// Roll out `init` with `policy` for at most `max_steps` steps (or to the episode's end).
pub fn run_rollout(cfg: SimConfig, init: &EpisodeInit, policy: PolicyKind, seed: u64, max_steps: usize) -> RolloutLog {
    let tcfg = ThreatConfig::default();
    let mut w = World::new(SimConfig { control: crate::Control::Sdc, ..cfg }, init);
    if policy == PolicyKind::Expert {
        w.expert[0] = true;
    }
    let mut rng = Rng::stream(seed, 0);
    let mut metrics = MetricsTracker::new(&w);
    let ego = w.ego_obj();
    let start = state(&w, ego);
    let mut steps = Vec::new();
    let mut c_series = Vec::new();
    while !w.is_over() && steps.len() < max_steps {
        let action = match policy {
            PolicyKind::Expert | PolicyKind::Constant => encode_action(0.0, 0.0),
            PolicyKind::Random => rng.below(NUM_ACTIONS as u64) as u16,
        };
        w.step(&[action]);
        metrics.observe(&w);
        let th = step_threat(&w, &tcfg);
        c_series.push(th.c_t);
        let objects =
            (0..w.scene.objects.num_objects).filter(|&j| j != ego && w.present[j]).map(|j| state(&w, j)).collect();
        let e = w.events[0];
        steps.push(StepLog {
            k: w.step_idx,
            action,
            ego: state(&w, ego),
            objects,
            threat: th,
            collided_with: e.collided_with,
            off_road: e.off_road,
            goal: e.goal,
            reward: w.reward[0],
        });
    }
    let xi = threat(&c_series, &tcfg);
    RolloutLog {
        scene_id: w.scene.id.clone(),
        origin: w.scene.origin,
        policy,
        seed,
        perturbation: init.perturbation,
        adjustment: init.adjustment,
        goal: init.ego_goal,
        goal_moved_m: init.goal_moved_m,
        start,
        truncated: w.truncated(),
        ego_return: w.episode_return[0],
        metrics: metrics.finish(&w),
        steps,
        c_series,
        xi,
    }
}

fn frame(scene: &Scene, init: &EpisodeInit, policy: PolicyKind, steps: usize, seed: u64) -> Frame {
    let w = World::new(SimConfig::default(), init);
    let o = &scene.objects;
    let boxes = (0..o.num_objects)
        .filter(|&j| w.present[j])
        .map(|j| BoxMark { obb: w.obb(j, false), kind: o.kind[j], is_ego: j == scene.sdc_idx, highlight: false })
        .collect();
    let log = run_rollout(SimConfig::default(), init, policy, seed, steps);
    let mut traces: Vec<Trace> = Vec::new();
    let mut ego = vec![[log.start.x, log.start.y]];
    let mut others: std::collections::BTreeMap<u32, Vec<[f32; 2]>> = Default::default();
    for s in &log.steps {
        ego.push([s.ego.x, s.ego.y]);
        for ob in &s.objects {
            others.entry(ob.obj).or_default().push([ob.x, ob.y]);
        }
    }
    traces.extend(others.into_values().map(|points| Trace { points, is_ego: false }));
    traces.push(Trace { points: ego, is_ego: true });
    Frame { title: format!("{} ({policy:?})", scene.id), boxes, traces }
}

/// Render a scene at t₀ with the traces of a rollout (the expert's by default); with `z`, the
/// original and the perturbed scene side by side.
pub fn render_png(
    scene: &Arc<Scene>,
    z: Option<&Perturbation>,
    policy: Option<PolicyKind>,
    steps: usize,
    seed: u64,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let policy = policy.unwrap_or(PolicyKind::Expert);
    let opts = RenderOptions::default();
    let org = apply(scene, &Perturbation::ZERO)?;
    let left = render(scene, &frame(scene, &org, policy, steps, seed), &opts)?;
    let img = match z {
        Some(z) => {
            let per = apply(scene, z)?;
            let right = render(scene, &frame(scene, &per, policy, steps, seed), &opts)?;
            side_by_side(&left, &right)?
        }
        None => left,
    };
    save_png(&img, out)?;
    Ok(())
}
