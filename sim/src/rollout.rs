//! Single-scene rollouts with a simple built-in policy (expert log replay, constant, random),
//! recorded step by step with the threat components c_t and the episode's safety metrics.
//! Used by `sim rollout` and `sim render`, and as the reference for paired rollouts.

use crate::config::SimConfig;
use crate::metrics::{
    CollisionKind, EpisodeMetrics, MetricsTracker, at_fault, classify_in_world, is_static_object, ttc_offender,
};
use crate::perturb::{EgoAdjustment, EpisodeInit, Perturbation, apply};
use crate::render::{BoxMark, Frame, RenderOptions, Trace, render, save_png, side_by_side};
use crate::rng::Rng;
use crate::scene::Scene;
use crate::threat::{StepThreat, ThreatConfig, criticality, instability, step_threat, threat};
use crate::world::World;
use crate::world::collision::touches_edge;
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

/// One object's state: the centre, heading, speed and velocity vector, and the box (the
/// logged length and width; collision tests scale them by `collision_box_scale`).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct ObjectStateLog {
    pub obj: u32,
    /// `vehicle`, `pedestrian` or `cyclist`.
    pub kind: &'static str,
    pub x: f32,
    pub y: f32,
    pub heading: f32,
    pub speed: f32,
    pub vx: f32,
    pub vy: f32,
    pub length: f32,
    pub width: f32,
}

/// A collision of the ego as NC reads it.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct CollisionLog {
    pub obj: u32,
    pub kind: CollisionKind,
    pub at_fault: bool,
    /// A vehicle that never moves in its log (NC scores it 0 like any vehicle; see
    /// [`crate::metrics`]).
    pub parked_vehicle: bool,
}

/// Why the ego is off-road at a step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OffRoadCause {
    /// Its box touches a road edge.
    EdgeContact,
    /// Its centre is beyond an edge (it crossed one earlier and has not come back).
    BeyondEdge,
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
    /// The collision of this step, classified (NC's rule).
    pub collision: Option<CollisionLog>,
    pub off_road: bool,
    pub off_road_cause: Option<OffRoadCause>,
    pub goal: bool,
    pub reward: f32,
    /// The object that fails the TTC test at this state, if any.
    pub ttc_failed_by: Option<u32>,
    /// Arc length of the ego's projection onto its logged route, m, and EP if the episode
    /// ended here.
    pub route_s: f32,
    pub ep: f32,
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
    /// The state at k = 0: the ego, every present object, the threat c_0, and the object
    /// failing the TTC test there (the metric checks the initial state too).
    pub start: ObjectStateLog,
    pub start_objects: Vec<ObjectStateLog>,
    pub start_threat: StepThreat,
    pub start_ttc_failed_by: Option<u32>,
    /// Arc lengths (m) along the logged route of the ego's start and of the point where its
    /// goal counts as reached (the goal's projection less the goal radius): EP's ends.
    pub route_start_s: f32,
    pub route_target_s: f32,
    pub steps: Vec<StepLog>,
    /// The c_t series of the T + 1 states, c_0 (the start) first, then one per step.
    pub c_series: Vec<f32>,
    /// Criticality C (eq. 12) and instability V (eq. 13) of `c_series`.
    pub criticality: f32,
    pub instability: f32,
    /// ξ of the rollout (eq. 14).
    pub xi: f32,
    /// The first step at which the TTC test failed (0 = the start; the object is that step's
    /// `ttc_failed_by`), and the step of the first at-fault collision (NC = 0); none when the
    /// metric passed.
    pub ttc_failed_at: Option<usize>,
    pub nc_failed_at: Option<usize>,
    pub ego_return: f32,
    pub truncated: bool,
    pub metrics: EpisodeMetrics,
}

fn state(w: &World, j: usize) -> ObjectStateLog {
    let o = &w.scene.objects;
    ObjectStateLog {
        obj: j as u32,
        kind: o.kind[j].as_str(),
        x: w.x[j],
        y: w.y[j],
        heading: w.heading[j],
        speed: w.speed[j],
        vx: w.vx[j],
        vy: w.vy[j],
        length: o.length[j],
        width: o.width[j],
    }
}

fn present_objects(w: &World, ego: usize) -> Vec<ObjectStateLog> {
    (0..w.scene.objects.num_objects).filter(|&j| j != ego && w.present[j]).map(|j| state(w, j)).collect()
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
    let start_objects = present_objects(&w, ego);
    let start_threat = step_threat(&w, &tcfg);
    let start_ttc_failed_by = ttc_offender(&w, ego).map(|j| j as u32);
    let (route_start_s, route_target_s) = metrics.route_ends();
    let mut steps: Vec<StepLog> = Vec::new();
    let mut c_series = vec![start_threat.c_t];
    let mut ttc_failed_at = start_ttc_failed_by.map(|_| 0);
    let mut nc_failed_at = None;
    while !w.is_over() && steps.len() < max_steps {
        let action = match policy {
            PolicyKind::Expert | PolicyKind::Constant => encode_action(0.0, 0.0),
            PolicyKind::Random => rng.below(NUM_ACTIONS as u64) as u16,
        };
        w.step(&[action]);
        metrics.observe(&w);
        let th = step_threat(&w, &tcfg);
        c_series.push(th.c_t);
        let objects = present_objects(&w, ego);
        let e = w.events[0];
        let collision = e.collided_with.filter(|&j| (j as usize) < w.scene.objects.num_objects).map(|j| {
            let kind = classify_in_world(&w, ego, j as usize);
            let at_fault = at_fault(kind, e.off_road);
            CollisionLog { obj: j, kind, at_fault, parked_vehicle: is_static_object(&w.scene, j as usize) }
        });
        if collision.is_some_and(|c| c.at_fault) && nc_failed_at.is_none() {
            nc_failed_at = Some(w.step_idx);
        }
        let off_road_cause = e.off_road.then(|| {
            if touches_edge(&w.scene.map, &w.obb(ego, false)) {
                OffRoadCause::EdgeContact
            } else {
                OffRoadCause::BeyondEdge
            }
        });
        // The metric tests every state up to the ego's last, as the log holds them.
        let ttc_failed_by = ttc_offender(&w, ego).map(|j| j as u32);
        if ttc_failed_by.is_some() && ttc_failed_at.is_none() {
            ttc_failed_at = Some(w.step_idx);
        }
        let (ep, route_s) = metrics.progress(&w.scene, [w.x[ego], w.y[ego]]);
        steps.push(StepLog {
            k: w.step_idx,
            action,
            ego: state(&w, ego),
            objects,
            threat: th,
            collided_with: e.collided_with,
            collision,
            off_road: e.off_road,
            off_road_cause,
            goal: e.goal,
            reward: w.reward[0],
            ttc_failed_by,
            route_s,
            ep,
        });
    }
    let xi = threat(&c_series, &tcfg);
    let (criticality, instability) = (criticality(&c_series, tcfg.top_k), instability(&c_series));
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
        start_objects,
        start_threat,
        start_ttc_failed_by,
        route_start_s,
        route_target_s,
        criticality,
        instability,
        ttc_failed_at,
        nc_failed_at,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::threat::testkit::{far_edge, scene, track};
    use crate::threat::{criticality, instability};

    #[test]
    fn the_log_carries_c0_and_where_each_metric_failed() {
        // Ego at 10 m/s holding its speed towards a car at 1 m/s, 15.5 m ahead (the metrics
        // tests' geometry): the gap closes by 0.9 m a step; the 0.9 s projection closes 8.1 m,
        // so TTC first fails at step 9 (gap 7.4 m; 8.3 m at step 8), and contact comes at step
        // 18, active-front and at fault.
        let sc = scene(vec![track(0.0, 0.0, 0.0, 10.0), track(20.0, 0.0, 0.0, 1.0)], vec![far_edge()]);
        let init = apply(&sc, &Perturbation::ZERO).unwrap();
        let log = run_rollout(SimConfig::default(), &init, PolicyKind::Constant, 0, usize::MAX);
        assert_eq!(log.steps.len(), 18);
        assert_eq!(log.c_series.len(), log.steps.len() + 1, "T + 1 states");
        assert_eq!(log.c_series[0], log.start_threat.c_t);
        assert!(log.start_threat.c_t > 0.0, "the lead is within the distance and TTC scales at t₀");
        for (c, s) in log.c_series[1..].iter().zip(&log.steps) {
            assert_eq!(*c, s.threat.c_t);
        }
        assert_eq!(log.criticality, criticality(&log.c_series, 10));
        assert_eq!(log.instability, instability(&log.c_series));
        let beta = ThreatConfig::default().beta;
        assert!((log.xi - log.criticality * (1.0 + beta * log.instability) / (1.0 + beta)).abs() < 1e-6);
        assert_eq!((log.start_ttc_failed_by, log.ttc_failed_at, log.nc_failed_at), (None, Some(9), Some(18)));
        assert_eq!(log.steps[8].ttc_failed_by, Some(1));
        assert_eq!(log.steps[7].ttc_failed_by, None);
        let c = log.steps[17].collision.expect("a collision at step 18");
        assert!(c.obj == 1 && c.kind == CollisionKind::ActiveFront && c.at_fault && !c.parked_vehicle, "{c:?}");
        assert_eq!((log.metrics.nc, log.metrics.ttc), (0.0, 0.0));
        // The box, velocity and type of every object; the route progress of the ego.
        let lead = log.start_objects[0];
        assert_eq!((lead.obj, lead.kind, lead.length, lead.width), (1, "vehicle", 4.5, 2.0));
        assert!((lead.vx - 1.0).abs() < 1e-6 && lead.vy.abs() < 1e-6);
        assert!(log.route_start_s.abs() < 1e-3 && (log.route_target_s - 78.0).abs() < 1e-3, "{log:?}");
        let last = &log.steps[17];
        assert!((last.route_s - 18.0).abs() < 0.01 && (last.ep - 18.0 / 78.0).abs() < 1e-3, "{last:?}");
        assert!((log.metrics.ep - last.ep).abs() < 1e-6);
    }
}
