//! Perturbations z and their application (ARCHITECTURE §3).
//!
//! A perturbation selects up to K = 8 objects, each with a speed scale δv_i and a spawn shift
//! δt_i, and offsets the ego's initial state by (δs, δd, δψ, δv). Applying it is a pure
//! function `(&Arc<Scene>, &Perturbation) -> EpisodeInit` that shares the scene and copies
//! nothing large. [`Perturbation`] is fixed-size and `Copy`, so auto-resets allocate nothing.

use crate::math::{Obb, wrap_angle};
use crate::scene::{EPISODE_START_STEP, ObjectLogs, Scene};
use crate::world::replay::replay;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// K: objects a perturbation may select.
pub const MAX_SELECTED: usize = 8;
/// How many times an infeasible ego offset is halved before it is dropped.
pub const MAX_EGO_HALVINGS: u32 = 3;

/// Per-object part of z.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectPerturbation {
    /// Index of the object among the scene's kept objects.
    pub obj: u32,
    /// Relative speed scale δv_i: the object replays its log on a clock running at (1 + δv_i).
    #[serde(default)]
    pub dv: f32,
    /// Spawn time shift δt_i in seconds; positive means it appears later.
    #[serde(default)]
    pub dt_s: f32,
}

/// Ego part of z.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EgoPerturbation {
    /// Longitudinal offset δs along the initial heading, m.
    pub ds_m: f32,
    /// Lateral offset δd to the left of the initial heading, m.
    pub dd_m: f32,
    /// Heading offset δψ, rad.
    pub dpsi_rad: f32,
    /// Speed offset δv, m/s (the speed is clamped at 0).
    pub dv_mps: f32,
}

impl EgoPerturbation {
    fn scaled(self, f: f32) -> EgoPerturbation {
        EgoPerturbation {
            ds_m: self.ds_m * f,
            dd_m: self.dd_m * f,
            dpsi_rad: self.dpsi_rad * f,
            dv_mps: self.dv_mps * f,
        }
    }
    pub fn is_zero(&self) -> bool {
        *self == EgoPerturbation::default()
    }
}

/// A perturbation z. Serialised as `{"objects": [...], "ego": {...}}`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "PerturbationRepr", into = "PerturbationRepr")]
pub struct Perturbation {
    selected: [ObjectPerturbation; MAX_SELECTED],
    num_selected: u8,
    pub ego: EgoPerturbation,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PerturbationRepr {
    #[serde(default)]
    objects: Vec<ObjectPerturbation>,
    #[serde(default)]
    ego: EgoPerturbation,
}

impl From<Perturbation> for PerturbationRepr {
    fn from(p: Perturbation) -> Self {
        PerturbationRepr { objects: p.objects().to_vec(), ego: p.ego }
    }
}

impl TryFrom<PerturbationRepr> for Perturbation {
    type Error = PerturbError;
    fn try_from(r: PerturbationRepr) -> Result<Self, PerturbError> {
        Perturbation::new(&r.objects, r.ego)
    }
}

/// A perturbation that cannot be applied.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PerturbError {
    #[error("a perturbation selects at most {MAX_SELECTED} objects, got {0}")]
    TooMany(usize),
    #[error("objects[{idx}].obj: object {obj} does not exist (the scene has {num_objects})")]
    NoSuchObject { idx: usize, obj: u32, num_objects: usize },
    #[error("objects[{idx}].obj: object {obj} is selected twice")]
    Duplicate { idx: usize, obj: u32 },
    #[error("{0}: must be finite")]
    NonFinite(String),
    #[error("objects[{0}].dv: the speed scale must be > −1")]
    ReversedClock(usize),
}

impl Perturbation {
    /// The zero perturbation: the original scene.
    pub const ZERO: Perturbation = Perturbation {
        selected: [ObjectPerturbation { obj: 0, dv: 0.0, dt_s: 0.0 }; MAX_SELECTED],
        num_selected: 0,
        ego: EgoPerturbation { ds_m: 0.0, dd_m: 0.0, dpsi_rad: 0.0, dv_mps: 0.0 },
    };

    pub fn new(objects: &[ObjectPerturbation], ego: EgoPerturbation) -> Result<Perturbation, PerturbError> {
        if objects.len() > MAX_SELECTED {
            return Err(PerturbError::TooMany(objects.len()));
        }
        let mut p = Perturbation { ego, ..Perturbation::ZERO };
        for (i, o) in objects.iter().enumerate() {
            if !o.dv.is_finite() {
                return Err(PerturbError::NonFinite(format!("objects[{i}].dv")));
            }
            if !o.dt_s.is_finite() {
                return Err(PerturbError::NonFinite(format!("objects[{i}].dt_s")));
            }
            if o.dv <= -1.0 {
                return Err(PerturbError::ReversedClock(i));
            }
            if objects[..i].iter().any(|q| q.obj == o.obj) {
                return Err(PerturbError::Duplicate { idx: i, obj: o.obj });
            }
            p.selected[i] = *o;
        }
        for (k, v) in
            [("ego.ds_m", ego.ds_m), ("ego.dd_m", ego.dd_m), ("ego.dpsi_rad", ego.dpsi_rad), ("ego.dv_mps", ego.dv_mps)]
        {
            if !v.is_finite() {
                return Err(PerturbError::NonFinite(k.into()));
            }
        }
        p.num_selected = objects.len() as u8;
        Ok(p)
    }

    /// The selected objects.
    pub fn objects(&self) -> &[ObjectPerturbation] {
        &self.selected[..self.num_selected as usize]
    }

    /// Speed scale and spawn shift of object `obj` (zeros when it is not selected).
    #[inline]
    pub fn clock_of(&self, obj: usize) -> (f32, f32) {
        self.objects().iter().find(|o| o.obj as usize == obj).map(|o| (o.dv, o.dt_s)).unwrap_or((0.0, 0.0))
    }

    pub fn is_zero(&self) -> bool {
        self.ego.is_zero() && self.objects().iter().all(|o| o.dv == 0.0 && o.dt_s == 0.0)
    }
}

/// Per-dimension bounds z_max of a perturbation (ARCHITECTURE §3; ours, configurable).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZMax {
    /// |δv_i|, relative speed scale (default 0.5).
    pub obj_dv: f32,
    /// |δt_i|, spawn shift in s (default 2.0).
    pub obj_dt_s: f32,
    /// |δs|, ego longitudinal offset in m (default 4.0).
    pub ego_ds_m: f32,
    /// |δd|, ego lateral offset in m (default 1.0).
    pub ego_dd_m: f32,
    /// |δψ|, ego heading offset in rad (default 0.15).
    pub ego_dpsi_rad: f32,
    /// |δv|, ego speed offset in m/s (default 3.0).
    pub ego_dv_mps: f32,
}

impl Default for ZMax {
    fn default() -> Self {
        ZMax { obj_dv: 0.5, obj_dt_s: 2.0, ego_ds_m: 4.0, ego_dd_m: 1.0, ego_dpsi_rad: 0.15, ego_dv_mps: 3.0 }
    }
}

impl ZMax {
    /// Check every bound: each must be finite and ≥ 0, and the speed scale below 1 so that no
    /// clock runs backwards.
    pub fn validate(&self) -> Result<(), String> {
        let mut errs = Vec::new();
        for (k, v) in [
            ("obj_dv", self.obj_dv),
            ("obj_dt_s", self.obj_dt_s),
            ("ego_ds_m", self.ego_ds_m),
            ("ego_dd_m", self.ego_dd_m),
            ("ego_dpsi_rad", self.ego_dpsi_rad),
            ("ego_dv_mps", self.ego_dv_mps),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                errs.push(format!("z_max.{k} must be finite and >= 0, got {v}"));
            }
        }
        if self.obj_dv >= 1.0 {
            errs.push(format!("z_max.obj_dv must be < 1 (a clock may not stop), got {}", self.obj_dv));
        }
        if errs.is_empty() { Ok(()) } else { Err(errs.join("; ")) }
    }

    /// The six bounds in z's vector order: δv_i, δt_i, then δs, δd, δψ, δv.
    pub fn as_array(&self) -> [f32; 6] {
        [self.obj_dv, self.obj_dt_s, self.ego_ds_m, self.ego_dd_m, self.ego_dpsi_rad, self.ego_dv_mps]
    }
}

impl Perturbation {
    /// Is every component within `zmax` (with a relative slack of 1e-5 for rounding)?
    pub fn within(&self, zmax: &ZMax) -> bool {
        let ok = |v: f32, m: f32| v.abs() <= m * (1.0 + 1e-5);
        self.objects().iter().all(|o| ok(o.dv, zmax.obj_dv) && ok(o.dt_s, zmax.obj_dt_s))
            && ok(self.ego.ds_m, zmax.ego_ds_m)
            && ok(self.ego.dd_m, zmax.ego_dd_m)
            && ok(self.ego.dpsi_rad, zmax.ego_dpsi_rad)
            && ok(self.ego.dv_mps, zmax.ego_dv_mps)
    }

    /// Compose a stored perturbation (`self`, from buffer B) with a new one (ARCHITECTURE §7):
    /// components are added and clipped to `zmax`. An object selected by both gets the sum; the
    /// union keeps the stored objects first, then the new ones, up to K.
    pub fn compose(&self, new: &Perturbation, zmax: &ZMax) -> Perturbation {
        let clip = |v: f32, m: f32| v.clamp(-m, m);
        let mut out = Perturbation::ZERO;
        let mut n = 0usize;
        for o in self.objects().iter().chain(new.objects()) {
            if let Some(q) = out.selected[..n].iter_mut().find(|q| q.obj == o.obj) {
                q.dv = clip(q.dv + o.dv, zmax.obj_dv);
                q.dt_s = clip(q.dt_s + o.dt_s, zmax.obj_dt_s);
            } else if n < MAX_SELECTED {
                out.selected[n] =
                    ObjectPerturbation { obj: o.obj, dv: clip(o.dv, zmax.obj_dv), dt_s: clip(o.dt_s, zmax.obj_dt_s) };
                n += 1;
            }
        }
        out.num_selected = n as u8;
        out.ego = EgoPerturbation {
            ds_m: clip(self.ego.ds_m + new.ego.ds_m, zmax.ego_ds_m),
            dd_m: clip(self.ego.dd_m + new.ego.dd_m, zmax.ego_dd_m),
            dpsi_rad: clip(self.ego.dpsi_rad + new.ego.dpsi_rad, zmax.ego_dpsi_rad),
            dv_mps: clip(self.ego.dv_mps + new.ego.dv_mps, zmax.ego_dv_mps),
        };
        out
    }
}

/// What happened to the ego part of z.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct EgoAdjustment {
    /// Times the ego offset was halved because the start overlapped an object or a road edge.
    pub halvings: u32,
    /// The ego offset was dropped after [`MAX_EGO_HALVINGS`] halvings.
    pub dropped: bool,
}

/// Initial ego state.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EgoStart {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
    pub speed: f32,
}

/// Everything an episode needs to start: the shared scene, the (possibly adjusted)
/// perturbation and the ego start.
#[derive(Clone, Debug)]
pub struct EpisodeInit {
    pub scene: Arc<Scene>,
    /// The perturbation as applied (the ego part after any halving).
    pub perturbation: Perturbation,
    /// The perturbation as requested.
    pub requested: Perturbation,
    pub ego: EgoStart,
    pub adjustment: EgoAdjustment,
    /// The ego's goal for this episode: the scene's, or the reachable goal of a perturbed scene
    /// ([`reachable_goal`]).
    pub ego_goal: [f32; 2],
    /// How far [`reachable_goal`] moved the goal back along the ego's logged path (m; 0 when
    /// the scene's goal stands).
    pub goal_moved_m: f32,
}

fn ego_start(scene: &Scene, ego: &EgoPerturbation) -> EgoStart {
    let o = &scene.objects;
    let i = ObjectLogs::at(scene.sdc_idx, EPISODE_START_STEP);
    let h = o.heading[i];
    let (s, c) = h.sin_cos();
    let speed = (o.vx[i] * o.vx[i] + o.vy[i] * o.vy[i]).sqrt();
    EgoStart {
        x: o.x[i] + c * ego.ds_m - s * ego.dd_m,
        y: o.y[i] + s * ego.ds_m + c * ego.dd_m,
        heading: wrap_angle(h + ego.dpsi_rad),
        speed: (speed + ego.dv_mps).max(0.0),
    }
}

/// The feasible start (*ours*): at t₀ the ego must be able to stop for every object near it.
/// Extra clearance on every side of an object's box, m.
pub const START_MARGIN_M: f32 = 1.0;
/// The braking the ego is assumed to manage at once, m/s² (the dynamics allow 4).
pub const START_BRAKE_MPS2: f32 = 3.0;

/// The margin around an object at t₀ that an ego closing in on it at `closing` m/s needs to
/// stop short of it: [`START_MARGIN_M`], one step of reaction, and the braking distance at
/// [`START_BRAKE_MPS2`].
pub fn stopping_margin(closing: f32) -> f32 {
    let c = closing.max(0.0);
    START_MARGIN_M + c * crate::scene::DT_S + c * c / (2.0 * START_BRAKE_MPS2)
}

/// Does an object box `obj` moving at `ov` leave the ego box `ego` moving at `ev` too little
/// room to stop at t₀: does `obj` grown by [`stopping_margin`] of their closing speed (along
/// the line between their centres) intersect `ego`?
pub fn start_conflict(ego: &Obb, ev: [f32; 2], obj: &Obb, ov: [f32; 2]) -> bool {
    let (dx, dy) = (obj.cx - ego.cx, obj.cy - ego.cy);
    let d = (dx * dx + dy * dy).sqrt().max(1e-6);
    let closing = ((ev[0] - ov[0]) * dx + (ev[1] - ov[1]) * dy) / d;
    let g = stopping_margin(closing);
    Obb::new(obj.cx, obj.cy, obj.heading, 2.0 * (obj.half_len + g), 2.0 * (obj.half_wid + g)).intersects(ego)
}

fn ego_box(scene: &Scene, start: &EgoStart) -> (Obb, [f32; 2]) {
    let o = &scene.objects;
    let (s, c) = start.heading.sin_cos();
    (
        Obb::new(start.x, start.y, start.heading, o.length[scene.sdc_idx], o.width[scene.sdc_idx]),
        [start.speed * c, start.speed * s],
    )
}

/// Is an ego start infeasible: does its box overlap any object present at t₀ or any road
/// edge, or leave it too little room to stop ([`start_conflict`]) for an object on its logged
/// clock that the logged start left room for? (Objects on changed clocks that conflict with the
/// start wait at t₀ instead: `World::reset`.)
fn start_overlaps(scene: &Scene, p: &Perturbation, start: &EgoStart) -> bool {
    let o = &scene.objects;
    let (ego, ev) = ego_box(scene, start);
    let (logged, lv) = ego_box(scene, &ego_start(scene, &EgoPerturbation::default()));
    for j in 0..o.num_objects {
        if j == scene.sdc_idx {
            continue;
        }
        let (dv, dt) = p.clock_of(j);
        let Some(s) = replay(o, j, 0, dv, dt / crate::scene::DT_S) else { continue };
        let b = Obb::new(s.x, s.y, s.heading, o.length[j], o.width[j]);
        if ego.intersects(&b) {
            return true;
        }
        let ov = [s.vx, s.vy];
        if dv == 0.0 && dt == 0.0 && start_conflict(&ego, ev, &b, ov) && !start_conflict(&logged, lv, &b, ov) {
            return true;
        }
    }
    crate::world::collision::touches_edge(&scene.map, &ego)
}

/// The reachable goal (*ours*): the goal is moved back to where the reference driver is this
/// many steps (1 s) before the episode's end, the same slack a generated goal leaves the log
/// ([`crate::generate::GOAL_LEAD_STEPS`]).
pub const REACH_LEAD_STEPS: usize = crate::generate::GOAL_LEAD_STEPS;
/// A reachable goal closer than this to the ego's logged start (along its path) is no goal:
/// the scene's goal stands.
pub const MIN_REACH_M: f32 = 5.0;

/// What the IDM reference driver did in a scene.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReferenceDrive {
    /// It entered the goal radius.
    pub reached: bool,
    /// It collided (with anything).
    pub collided: bool,
    /// Its position on the ego's logged path (log steps) [`REACH_LEAD_STEPS`] before the
    /// episode's end, or where it stopped.
    pub tau_lead: f32,
}

/// Drive the scene under the object part of `z` with the IDM reference driver: the ego on its
/// logged start, following its logged path with reactive traffic's IDM (`World::idm_ego`),
/// every other object reactive (the spawn gate and goal radius of `cfg`).
pub fn reference_drive(scene: &Arc<Scene>, z: &Perturbation, cfg: &crate::SimConfig) -> ReferenceDrive {
    reference_drive_to(scene, z, scene_goal(scene), cfg)
}

/// The ego's goal as the scene gives it.
fn scene_goal(scene: &Scene) -> [f32; 2] {
    let o = &scene.objects;
    [o.goal_x[scene.sdc_idx], o.goal_y[scene.sdc_idx]]
}

/// [`reference_drive`] towards `goal`.
pub fn reference_drive_to(
    scene: &Arc<Scene>,
    z: &Perturbation,
    goal: [f32; 2],
    cfg: &crate::SimConfig,
) -> ReferenceDrive {
    let objects = Perturbation { ego: EgoPerturbation::default(), ..*z };
    let init = EpisodeInit {
        scene: Arc::clone(scene),
        perturbation: objects,
        requested: objects,
        ego: ego_start(scene, &EgoPerturbation::default()),
        adjustment: EgoAdjustment::default(),
        ego_goal: goal,
        goal_moved_m: 0.0,
    };
    let cfg = crate::SimConfig { traffic: crate::Traffic::Reactive, control: crate::Control::Sdc, ..*cfg };
    let mut w = crate::world::World::new(cfg, &init);
    w.idm_ego = true;
    let lead_step = crate::world::EPISODE_STEPS - REACH_LEAD_STEPS;
    let mut out = ReferenceDrive { reached: false, collided: false, tau_lead: w.idm_ego_tau() };
    while !w.is_over() {
        w.step(&[0]);
        out.reached |= w.events[0].goal;
        out.collided |= w.events[0].collided_with.is_some();
        if w.step_idx <= lead_step && !w.done[0] {
            out.tau_lead = w.idm_ego_tau();
        }
    }
    out
}

/// The reachable goal of a perturbed scene (*ours*). A perturbation that slows the objects
/// ahead of the ego can leave its goal out of reach of any driver that keeps its distance:
/// then no goal reward is to be had in the scene, and a policy trained on many such scenes
/// learns that pace does not pay. So: where the IDM reference driver ([`reference_drive`])
/// reaches the goal in the scene as logged but, under z's object part, neither reaches it nor
/// collides, the goal moves back along the ego's logged path to where that driver is
/// [`REACH_LEAD_STEPS`] before the end (unless that is within [`MIN_REACH_M`] of the start).
/// Returns the goal and how far it moved (m). The scene's goal otherwise, and always for z
/// without object changes.
pub fn reachable_goal(scene: &Arc<Scene>, z: &Perturbation, cfg: &crate::SimConfig) -> ([f32; 2], f32) {
    let o = &scene.objects;
    let ego = scene.sdc_idx;
    let goal = scene_goal(scene);
    if z.objects().iter().all(|p| p.dv == 0.0 && p.dt_s == 0.0) {
        return (goal, 0.0);
    }
    let per = reference_drive(scene, z, cfg);
    if per.reached || per.collided || !reference_drive(scene, &Perturbation::ZERO, cfg).reached {
        return (goal, 0.0);
    }
    let Some(s) = crate::world::replay::log_at(o, ego, per.tau_lead, 1.0) else { return (goal, 0.0) };
    let i0 = ObjectLogs::at(ego, EPISODE_START_STEP);
    let from_start = ((s.x - o.x[i0]).powi(2) + (s.y - o.y[i0]).powi(2)).sqrt();
    if from_start < MIN_REACH_M {
        return (goal, 0.0);
    }
    let moved = ((s.x - goal[0]).powi(2) + (s.y - goal[1]).powi(2)).sqrt();
    ([s.x, s.y], moved)
}

/// `init` with the ego's goal moved to the [`reachable_goal`] of its perturbed scene, when
/// `cfg.reachable_goal` is set (training episodes; evaluation and the benchmark keep the
/// scene's goal).
pub fn with_reachable_goal(mut init: EpisodeInit, cfg: &crate::SimConfig) -> EpisodeInit {
    if cfg.reachable_goal {
        (init.ego_goal, init.goal_moved_m) = reachable_goal(&init.scene, &init.perturbation, cfg);
    }
    init
}

/// Apply z to a scene. An ego start that overlaps an object or a road edge, or leaves the ego
/// too little room to stop for an object ([`start_conflict`]), is halved up to
/// [`MAX_EGO_HALVINGS`] times, then dropped; the result says so. The ego's goal is the
/// scene's ([`with_reachable_goal`] may move it).
pub fn apply(scene: &Arc<Scene>, z: &Perturbation) -> Result<EpisodeInit, PerturbError> {
    let n = scene.objects.num_objects;
    for (idx, o) in z.objects().iter().enumerate() {
        if o.obj as usize >= n {
            return Err(PerturbError::NoSuchObject { idx, obj: o.obj, num_objects: n });
        }
    }
    let mut applied = *z;
    let mut adjustment = EgoAdjustment::default();
    let mut start = ego_start(scene, &applied.ego);
    if !z.ego.is_zero() {
        while start_overlaps(scene, &applied, &start) {
            if adjustment.halvings == MAX_EGO_HALVINGS {
                adjustment.dropped = true;
                applied.ego = EgoPerturbation::default();
                start = ego_start(scene, &applied.ego);
                break;
            }
            adjustment.halvings += 1;
            applied.ego = z.ego.scaled(0.5f32.powi(adjustment.halvings as i32));
            start = ego_start(scene, &applied.ego);
        }
    }
    Ok(EpisodeInit {
        scene: Arc::clone(scene),
        perturbation: applied,
        requested: *z,
        ego: start,
        adjustment,
        ego_goal: scene_goal(scene),
        goal_moved_m: 0.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use crate::testkit::{Car, compile, straight_road};
    use crate::world::World;

    fn lead_scene() -> Arc<Scene> {
        // Ego at x=0 (log step 0) at 10 m/s; lead 30 m ahead at 10 m/s.
        compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(30.0, 0.0, 10.0)], 5.5))
    }

    fn lead_x(w: &World) -> f32 {
        w.x[1]
    }

    #[test]
    fn speed_scale_moves_lead_15m_farther_after_3s() {
        let scene = lead_scene();
        let cfg = SimConfig::default();
        let mut w0 = World::new(cfg, &apply(&scene, &Perturbation::ZERO).unwrap());
        let z = Perturbation::new(&[ObjectPerturbation { obj: 1, dv: 0.5, dt_s: 0.0 }], EgoPerturbation::default())
            .unwrap();
        let mut w1 = World::new(cfg, &apply(&scene, &z).unwrap());
        let keep = crate::world::dynamics::encode_action(0.0, 0.0);
        for _ in 0..30 {
            w0.step(&[keep]);
            w1.step(&[keep]);
        }
        let gap = lead_x(&w1) - lead_x(&w0);
        assert!((gap - 15.0).abs() <= 0.1, "gap {gap}");
        assert!((w1.vx[1] - 15.0).abs() < 1e-4, "velocity is scaled: {}", w1.vx[1]);
    }

    #[test]
    fn a_spawn_shift_runs_an_object_there_at_t0_behind_its_log() {
        // The lead's log runs from step 0 (x = 30) at 10 m/s; t₀ is log step 10 (x = 40).
        let scene = lead_scene();
        let shifted = |dt_s: f32| {
            Perturbation::new(&[ObjectPerturbation { obj: 1, dv: 0.0, dt_s }], EgoPerturbation::default()).unwrap()
        };
        // The clock alone: no spawn gate beyond overlaps.
        let cfg = SimConfig { spawn_clearance_m: 0.0, spawn_headway_s: 0.0, ..SimConfig::default() };
        let keep = crate::world::dynamics::encode_action(0.0, 0.0);
        let log_x = |step: usize| scene.objects.frame(1, step).x;
        // δt = 0.5 s, within the log's 1 s of history: there from t₀, where its log was 5 steps
        // earlier, and on at that lag (a small shift is a small change, not an absence).
        let mut w = World::new(cfg, &apply(&scene, &shifted(0.5)).unwrap());
        assert!(w.present[1]);
        assert_eq!(w.x[1], log_x(5));
        for k in 1..=20 {
            w.step(&[keep]);
            assert!(w.present[1], "step {k}");
            assert_eq!(w.x[1], log_x(5 + k), "step {k}");
        }
        // δt = 2 s, past the history: absent for exactly 10 steps, then it enters where its log
        // starts.
        let mut w = World::new(cfg, &apply(&scene, &shifted(2.0)).unwrap());
        let mut first_present = None;
        for k in 0..40 {
            if w.present[1] && first_present.is_none() {
                first_present = Some(k);
                assert_eq!(w.x[1], log_x(0));
            }
            w.step(&[keep]);
        }
        assert_eq!(first_present, Some(10));
    }

    #[test]
    fn ego_offsets_move_the_start_exactly() {
        let scene = lead_scene();
        let base = apply(&scene, &Perturbation::ZERO).unwrap().ego;
        let ego = EgoPerturbation { ds_m: 2.0, dd_m: -0.5, dpsi_rad: 0.1, dv_mps: 1.5 };
        let init = apply(&scene, &Perturbation::new(&[], ego).unwrap()).unwrap();
        assert_eq!(init.adjustment, EgoAdjustment::default());
        assert_eq!(init.ego.x, base.x + 2.0);
        assert_eq!(init.ego.y, base.y - 0.5);
        assert!((init.ego.heading - (base.heading + 0.1)).abs() < 1e-7);
        assert_eq!(init.ego.speed, base.speed + 1.5);
    }

    #[test]
    fn ego_offset_into_a_car_is_shrunk() {
        // Lead 7 m ahead (centre to centre; boxes 4.5 m long leave a 2.5 m gap), same speed.
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(7.0, 0.0, 10.0)], 5.5));
        let ego = EgoPerturbation { ds_m: 4.0, ..Default::default() };
        let init = apply(&scene, &Perturbation::new(&[], ego).unwrap()).unwrap();
        // 4 m overlaps; 2 m leaves 0.5 m, under the stopping margin (1 m at no closing speed);
        // 1 m leaves 1.5 m: fits.
        assert_eq!(init.adjustment, EgoAdjustment { halvings: 2, dropped: false });
        assert_eq!(init.perturbation.ego.ds_m, 1.0);
        // An offset that never fits is dropped.
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(4.6, 0.0, 10.0)], 5.5));
        let init = apply(&scene, &Perturbation::new(&[], ego).unwrap()).unwrap();
        assert_eq!(init.adjustment, EgoAdjustment { halvings: 3, dropped: true });
        assert!(init.perturbation.ego.is_zero());
    }

    #[test]
    fn ego_start_that_cannot_stop_for_a_slower_lead_is_shrunk() {
        // Ego at x = 10 (10 m/s), lead at 30 (5 m/s): a 15.5 m gap; closing at 5 m/s the ego
        // needs 1 + 0.1·5 + 5²/(2·3) = 5.67 m. Moved 12 m forward it has 3.5 m: too little, though
        // the boxes do not overlap; halved to 6 m it has 9.5 m: kept.
        assert!((stopping_margin(5.0) - (1.5 + 25.0 / 6.0)).abs() < 1e-6);
        assert_eq!(stopping_margin(-3.0), START_MARGIN_M);
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(25.0, 0.0, 5.0)], 5.5));
        let ego = EgoPerturbation { ds_m: 12.0, ..Default::default() };
        let init = apply(&scene, &Perturbation::new(&[], ego).unwrap()).unwrap();
        assert_eq!(init.adjustment, EgoAdjustment { halvings: 1, dropped: false });
        assert_eq!(init.perturbation.ego.ds_m, 6.0);
        // A lead that the logged start is already that close to does not shrink the offset:
        // the log is what it is (lead at 15, 0.5 m gap; a 0.2 m offset leaves 0.3 m).
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(10.0, 0.0, 5.0)], 5.5));
        let ego = EgoPerturbation { ds_m: 0.2, ..Default::default() };
        let init = apply(&scene, &Perturbation::new(&[], ego).unwrap()).unwrap();
        assert_eq!(init.adjustment, EgoAdjustment::default());
    }

    const RG: SimConfig = SimConfig { reachable_goal: true, ..SimConfig::DEFAULT };

    /// Ego at x = 10 (log step 10) at 10 m/s with its goal at x = 90 (the log's end); a lead
    /// 30 m ahead at 10 m/s.
    fn slowed_lead(dv: f32) -> (Arc<Scene>, Perturbation) {
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(30.0, 0.0, 10.0)], 5.5));
        let z = Perturbation::new(&[ObjectPerturbation { obj: 1, dv, dt_s: 0.0 }], EgoPerturbation::default()).unwrap();
        (scene, z)
    }

    #[test]
    fn the_reference_driver_with_nothing_in_the_way_is_the_log() {
        let (scene, _) = slowed_lead(0.0);
        let d = reference_drive(&scene, &Perturbation::ZERO, &RG);
        assert!(d.reached && !d.collided, "{d:?}");
        // 1 s before the end (episode step 70) the log is at log step 80.
        assert!((d.tau_lead - 80.0).abs() < 1e-3, "{d:?}");
        let init = with_reachable_goal(apply(&scene, &Perturbation::ZERO).unwrap(), &RG);
        assert_eq!((init.ego_goal, init.goal_moved_m), (scene_goal(&scene), 0.0));
    }

    /// A point's x in the test's coordinates (the scene is centred; the ego starts at x = 10).
    fn raw_x(init: &EpisodeInit, x: f32) -> f32 {
        x - init.ego.x + 10.0
    }

    #[test]
    fn a_goal_behind_a_slowed_lead_moves_back_to_where_the_reference_driver_gets() {
        // The lead slowed to 5 m/s is at x = 40 + 5t. The IDM driver settles behind it at the
        // equilibrium gap s* = s₀ + v·T = 2 + 5·1 = 7 m (bumpers), so 7 s in (1 s before the
        // end) its centre is near 40 + 35 − 4.5 − 7 = 63.5 m: 80 m of route cannot be driven
        // in 8 s at 5 m/s, and the goal moves back to about there.
        let (scene, z) = slowed_lead(-0.5);
        // Only where the config asks for it.
        assert_eq!(with_reachable_goal(apply(&scene, &z).unwrap(), &SimConfig::default()).goal_moved_m, 0.0);
        let init = with_reachable_goal(apply(&scene, &z).unwrap(), &RG);
        let (gx, gy) = (raw_x(&init, init.ego_goal[0]), init.ego_goal[1] - scene_goal(&scene)[1]);
        assert!((60.0..67.0).contains(&gx) && gy.abs() < 1e-4, "goal {gx} {gy}");
        assert!((init.goal_moved_m - (90.0 - gx)).abs() < 1e-3, "{}", init.goal_moved_m);
        // The reference driver reaches the moved goal, with the slack the log had.
        let d = reference_drive_to(&scene, &z, init.ego_goal, &RG);
        assert!(d.reached && !d.collided, "{d:?}");
        // The episode's world pays and ends on the moved goal.
        let w = World::new(SimConfig::default(), &init);
        assert_eq!(w.goal[0], init.ego_goal);
    }

    #[test]
    fn goals_that_stay_reachable_do_not_move() {
        // A lead sped up, or slowed by 5% (it then covers 76 m in 8 s; the log's slack is 1 s),
        // leaves the goal where it is; so does a perturbation of the ego alone.
        for dv in [0.3, -0.05] {
            let (scene, z) = slowed_lead(dv);
            let init = with_reachable_goal(apply(&scene, &z).unwrap(), &RG);
            assert_eq!((init.ego_goal, init.goal_moved_m), (scene_goal(&scene), 0.0), "dv {dv}");
        }
        let (scene, _) = slowed_lead(0.0);
        let ego = EgoPerturbation { dv_mps: 2.0, ..Default::default() };
        let init = with_reachable_goal(apply(&scene, &Perturbation::new(&[], ego).unwrap()).unwrap(), &RG);
        assert_eq!(init.goal_moved_m, 0.0);
    }

    #[test]
    fn bad_perturbations_are_refused() {
        let scene = lead_scene();
        let z = Perturbation::new(&[ObjectPerturbation { obj: 9, dv: 0.0, dt_s: 0.0 }], EgoPerturbation::default())
            .unwrap();
        assert!(matches!(apply(&scene, &z), Err(PerturbError::NoSuchObject { obj: 9, .. })));
        assert!(
            Perturbation::new(&[ObjectPerturbation { obj: 1, dv: f32::NAN, dt_s: 0.0 }], EgoPerturbation::default())
                .is_err()
        );
        assert!(
            Perturbation::new(&[ObjectPerturbation { obj: 1, dv: -1.0, dt_s: 0.0 }], EgoPerturbation::default())
                .is_err()
        );
        let json = r#"{"objects":[{"obj":1,"dv":0.5},{"obj":1,"dv":0.1}]}"#;
        assert!(serde_json::from_str::<Perturbation>(json).is_err());
        let ok: Perturbation =
            serde_json::from_str(r#"{"objects":[{"obj":1,"dv":0.5,"dt_s":1.0}],"ego":{"ds_m":1.0}}"#).unwrap();
        assert_eq!(ok.objects().len(), 1);
        assert_eq!(ok.ego.ds_m, 1.0);
        let back: Perturbation = serde_json::from_str(&serde_json::to_string(&ok).unwrap()).unwrap();
        assert_eq!(back, ok);
    }

    #[test]
    fn compose_adds_and_clips() {
        let zmax = ZMax::default();
        let a = Perturbation::new(
            &[ObjectPerturbation { obj: 1, dv: 0.3, dt_s: 1.5 }, ObjectPerturbation { obj: 2, dv: -0.1, dt_s: 0.0 }],
            EgoPerturbation { ds_m: 3.0, dd_m: 0.5, dpsi_rad: -0.1, dv_mps: 0.0 },
        )
        .unwrap();
        let b = Perturbation::new(
            &[ObjectPerturbation { obj: 3, dv: 0.2, dt_s: -0.5 }, ObjectPerturbation { obj: 1, dv: 0.3, dt_s: 1.0 }],
            EgoPerturbation { ds_m: 2.0, dd_m: -0.25, dpsi_rad: -0.1, dv_mps: 1.0 },
        )
        .unwrap();
        let c = a.compose(&b, &zmax);
        let objs: Vec<_> = c.objects().iter().map(|o| (o.obj, o.dv, o.dt_s)).collect();
        assert_eq!(objs, vec![(1, 0.5, 2.0), (2, -0.1, 0.0), (3, 0.2, -0.5)]);
        assert_eq!(c.ego, EgoPerturbation { ds_m: 4.0, dd_m: 0.25, dpsi_rad: -0.15, dv_mps: 1.0 });
        assert!(c.within(&zmax));
        assert_eq!(Perturbation::ZERO.compose(&b, &zmax), b);
        // The union is capped at K, stored objects first.
        let many = |base: u32| {
            let v: Vec<_> =
                (0..MAX_SELECTED as u32).map(|i| ObjectPerturbation { obj: base + i, dv: 0.1, dt_s: 0.0 }).collect();
            Perturbation::new(&v, EgoPerturbation::default()).unwrap()
        };
        let c = many(0).compose(&many(100), &zmax);
        assert_eq!(c.objects().len(), MAX_SELECTED);
        assert!(c.objects().iter().all(|o| o.obj < 100));
        assert!(ZMax::default().validate().is_ok());
        assert!(ZMax { obj_dv: 1.0, ego_dd_m: -1.0, ..ZMax::default() }.validate().is_err());
    }
}
