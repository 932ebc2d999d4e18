//! Per-episode safety metrics for the ego, NAVSIM v2 PDM-scorer style (ARCHITECTURE §6).
//!
//! [`MetricsTracker::new`] at the episode start, [`MetricsTracker::observe`] after every step
//! (allocation-free), [`MetricsTracker::finish`] at the end gives [`EpisodeMetrics`]:
//!
//! - **NC** (no at-fault collision), minimum over time: 0 for an at-fault collision with a
//!   vehicle, pedestrian or cyclist, 1 otherwise (NAVSIM's 0.5 for a static object never applies:
//!   see below). A collision is classified
//!   ([`classify_collision`]) in NAVSIM's order: stopped-ego (ego speed < 0.05 m/s),
//!   stopped-track (other speed < 0.05 m/s), active-rear (the other's centre is more than 150°
//!   off the ego heading, seen from the ego's rear axle — nuPlan's `is_agent_behind`),
//!   active-front (the other's box touches the front edge of the ego box), else active-lateral.
//!   At fault ([`at_fault`]): active-front, stopped-track, or active-lateral while the ego is
//!   off-road at that step (our stand-in for NAVSIM's "multiple lanes or non-drivable area").
//! - **Static objects**: the scenes hold only vehicles, pedestrians and cyclists (the format's
//!   `other`/`unset` objects are skipped at compile time), so NAVSIM's static classes (cones,
//!   barriers), the only ones its NC scores 0.5, do not exist, and every at-fault collision
//!   scores 0 — a parked car included, as NAVSIM and ARCHITECTURE §6 score any vehicle. (An
//!   earlier reading scored a vehicle that never moved in its log as static, 0.5.)
//!   [`is_static_object`] still tells a parked vehicle apart, for `sim rollout --log`.
//! - **DAC**: 0 if the ego ever touches a road edge (`StepEvents::off_road`), else 1.
//! - **TTC** (binary): at every observed state (the initial one included), unless the ego's
//!   speed is below 5e-3 m/s, the ego box is moved along its heading at its speed by 0, 0.3, 0.6
//!   and 0.9 s and tested against every present object moved at its constant velocity by the
//!   same time, counting only objects whose moved centre is ahead of the moved ego (x > 0 in
//!   the ego frame at that time; *ours*: NAVSIM compares the moved track with the current ego
//!   pose, which flags a faster follower that would pass the ego's current position). Any hit
//!   → 0. As in NAVSIM only objects overlapping at t₀ (`World::ego_ignore`) are excluded, so
//!   the collided object counts too.
//! - **EP**: progress along the logged ego route (its valid log positions, steps 10–90), from
//!   where the ego actually started to where the goal counts as reached: with s(p) the arc
//!   length of p's projection onto the route, EP = (s(end) − s(start)) / (s(goal) − r − s(start)),
//!   clipped to [0, 1], r the goal radius; 1 when that stretch is shorter than 1 m. So a start
//!   shifted forward along the route earns no progress, and a reached goal gives 1 because the
//!   ego got there, not by a rule (the episode ends inside the radius; the goal is the route's
//!   end in the real scenes and 1 s of the log before it in the generated ones,
//!   [`crate::generate::GOAL_LEAD_STEPS`]). An earlier reading measured from the logged start
//!   over the whole route and set EP = 1 at the goal.
//! - goal, collided (any fault), off-road (ever), km driven (sum of per-step ego displacement).
//!
//! Boxes in collision tests are the collision boxes (`collision_box_scale`), as in the world.
//! Observing stops after the step where the ego's episode ends (collision or goal).

pub mod interval;

use crate::math::Obb;
use crate::scene::{EPISODE_END_STEP, EPISODE_START_STEP, ObjectLogs, ObjectType, Scene};
use crate::world::World;
use serde::{Deserialize, Serialize};

#[cfg(test)]
mod tests;

/// Speed below which the ego or a track counts as stopped in collision classification, m/s.
pub const STOPPED_SPEED_MPS: f32 = 0.05;
/// Ego speed below which the TTC check is skipped, m/s.
pub const TTC_MIN_EGO_SPEED_MPS: f32 = 5e-3;
/// Projection times of the TTC check, s.
pub const TTC_PROJECTIONS_S: [f32; 4] = [0.0, 0.3, 0.6, 0.9];
/// Projection times of the TTC margin test (`sim.reward.ttc_margin`), s: the metric's, then on
/// in steps of 0.3 s; the test at horizon h uses those up to h.
pub const TTC_MARGIN_PROJECTIONS_S: [f32; 11] = [0.0, 0.3, 0.6, 0.9, 1.2, 1.5, 1.8, 2.1, 2.4, 2.7, 3.0];
/// Longest horizon of the TTC margin test, s.
pub const TTC_MARGIN_MAX_S: f32 = 3.0;
/// A vehicle whose valid log stays within this distance of its first position is static.
pub const STATIC_MAX_DISPLACEMENT_M: f32 = 0.5;
/// Rear axle behind the box centre, as a fraction of the length (nuPlan's Pacifica,
/// 1.461 m of 5.176 m).
pub const REAR_AXLE_BEHIND_CENTRE_FRAC: f32 = 0.282;
/// nuPlan's `is_agent_behind` tolerance: more than 150° off the heading is behind.
pub const BEHIND_ANGLE_DEG: f32 = 150.0;
/// A stretch to the goal shorter than this gives EP = 1, m.
pub const MIN_ROUTE_LEN_M: f32 = 1.0;

/// NAVSIM's collision types.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionKind {
    StoppedEgo,
    StoppedTrack,
    ActiveRear,
    ActiveFront,
    ActiveLateral,
}

/// One episode's metrics for the ego.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    /// No at-fault collision: 1, or 0 (an at-fault collision).
    pub nc: f32,
    /// Drivable-area compliance: 0 if the ego ever touched a road edge, else 1.
    pub dac: f32,
    /// Binary time-to-collision score.
    pub ttc: f32,
    /// Ego progress along the logged route, in [0, 1].
    pub ep: f32,
    pub goal: bool,
    /// Any collision, at fault or not.
    pub collided: bool,
    pub off_road: bool,
    /// Distance driven, km.
    pub km: f32,
    /// Steps observed.
    pub steps: u32,
    /// Type of the ego's (first) collision.
    pub collision_kind: Option<CollisionKind>,
    /// The ego had an at-fault collision (NC's rule, [`at_fault`]).
    pub at_fault: bool,
    /// The ego's (first) collision was with a pedestrian or cyclist.
    pub collided_vru: bool,
    /// Where the TTC test first failed, if it did.
    pub ttc_fail: Option<TtcFail>,
}

/// The first TTC failure of an episode: what a reader needs to tell a tailgate from a late
/// approach to a stopped car.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TtcFail {
    /// Steps taken when it failed (0: the initial state).
    pub step: u32,
    /// The offending object's index.
    pub object: u32,
    /// The ego's speed then (m/s).
    pub ego_speed: f32,
    /// The offending object's speed then (m/s).
    pub object_speed: f32,
    /// Centre distance, minus both half lengths (m): about the bumper-to-bumper gap of a lead.
    pub gap_m: f32,
}

impl TtcFail {
    fn of(w: &World, ego: usize, j: usize, step: u32) -> TtcFail {
        let (dx, dy) = (w.x[j] - w.x[ego], w.y[j] - w.y[ego]);
        let o = &w.scene.objects;
        TtcFail {
            step,
            object: j as u32,
            ego_speed: w.speed[ego],
            object_speed: (w.vx[j] * w.vx[j] + w.vy[j] * w.vy[j]).sqrt(),
            gap_m: (dx * dx + dy * dy).sqrt() - 0.5 * (o.length[ego] + o.length[j]),
        }
    }
}

impl CollisionKind {
    /// Hit from behind by a moving object while itself moving (NAVSIM's active-rear), or hit
    /// while stopped: collisions the policy did not cause.
    pub fn is_rear_end(self) -> bool {
        matches!(self, CollisionKind::ActiveRear | CollisionKind::StoppedEgo)
    }
}

impl EpisodeMetrics {
    /// The ego's (first) collision was a rear end ([`CollisionKind::is_rear_end`]).
    pub fn rear_ended(&self) -> bool {
        self.collision_kind.is_some_and(CollisionKind::is_rear_end)
    }
}

/// Classify a collision between the ego box and another box (NAVSIM `get_collision_type`).
pub fn classify_collision(ego: &Obb, ego_speed: f32, other: &Obb, other_speed: f32) -> CollisionKind {
    if ego_speed < STOPPED_SPEED_MPS {
        return CollisionKind::StoppedEgo;
    }
    if other_speed < STOPPED_SPEED_MPS {
        return CollisionKind::StoppedTrack;
    }
    if is_behind(ego, other) {
        return CollisionKind::ActiveRear;
    }
    let k = ego.corners();
    if other.intersects_segment(k[0], k[3]) {
        return CollisionKind::ActiveFront;
    }
    CollisionKind::ActiveLateral
}

/// Classify the collision of agent box `ego` with object `j` in `w`'s current state.
pub fn classify_in_world(w: &World, ego: usize, j: usize) -> CollisionKind {
    classify_collision(&w.obb(ego, true), w.speed[ego], &w.obb(j, true), w.speed[j])
}

/// Is `other`'s centre behind the ego: more than [`BEHIND_ANGLE_DEG`] off the ego's heading,
/// seen from its rear axle (nuPlan's `is_agent_behind`)?
pub fn is_behind(ego: &Obb, other: &Obb) -> bool {
    let (s, c) = ego.heading.sin_cos();
    let back = REAR_AXLE_BEHIND_CENTRE_FRAC * 2.0 * ego.half_len;
    let (rx, ry) = (other.cx - (ego.cx - c * back), other.cy - (ego.cy - s * back));
    let norm = (rx * rx + ry * ry).sqrt();
    norm > 0.0 && (rx * c + ry * s) / norm < BEHIND_ANGLE_DEG.to_radians().cos()
}

/// Is the ego at fault for a collision of `kind` (off-road at that step counts for lateral)?
pub fn at_fault(kind: CollisionKind, ego_off_road: bool) -> bool {
    match kind {
        CollisionKind::ActiveFront | CollisionKind::StoppedTrack => true,
        CollisionKind::ActiveLateral => ego_off_road,
        CollisionKind::StoppedEgo | CollisionKind::ActiveRear => false,
    }
}

/// A static object *(ours)*: a vehicle whose valid log never strays more than
/// [`STATIC_MAX_DISPLACEMENT_M`] from its first valid position.
pub fn is_static_object(scene: &Scene, obj: usize) -> bool {
    let o = &scene.objects;
    if obj >= o.num_objects || o.kind[obj] != ObjectType::Vehicle {
        return false;
    }
    let Some((first, last)) = o.valid_span(obj) else { return false };
    let i0 = ObjectLogs::at(obj, first);
    let lim2 = STATIC_MAX_DISPLACEMENT_M * STATIC_MAX_DISPLACEMENT_M;
    (first..=last).map(|k| ObjectLogs::at(obj, k)).filter(|&i| o.valid[i]).all(|i| {
        let (dx, dy) = (o.x[i] - o.x[i0], o.y[i] - o.y[i0]);
        dx * dx + dy * dy <= lim2
    })
}

/// Does the ego's projected box hit an object ahead within 0.9 s (NAVSIM TTC)?
#[inline]
pub(crate) fn ttc_hit(w: &World, ego: usize) -> bool {
    ttc_offender(w, ego).is_some()
}

/// The TTC test of [`ttc_hit`], naming the first object (by index) that fails it.
pub fn ttc_offender(w: &World, ego: usize) -> Option<usize> {
    ttc_offender_at(w, ego, &TTC_PROJECTIONS_S)
}

/// The TTC test with its horizon stretched to `horizon_s` (the projections of
/// [`TTC_MARGIN_PROJECTIONS_S`] up to it, 0.9 s giving the metric's test): does the ego's
/// projected box hit an object ahead within `horizon_s`?
#[inline]
pub(crate) fn ttc_hit_within(w: &World, ego: usize, horizon_s: f32) -> bool {
    let n = TTC_MARGIN_PROJECTIONS_S.iter().take_while(|&&t| t <= horizon_s + 1e-3).count();
    ttc_offender_at(w, ego, &TTC_MARGIN_PROJECTIONS_S[..n]).is_some()
}

/// The TTC test at the projection times `times` (ascending, the first 0).
fn ttc_offender_at(w: &World, ego: usize, times: &[f32]) -> Option<usize> {
    let speed = w.speed[ego];
    if speed.is_nan() || speed < TTC_MIN_EGO_SPEED_MPS {
        return None;
    }
    let me = w.obb(ego, true);
    let (s, c) = me.heading.sin_cos();
    let horizon = times.last().copied().unwrap_or(0.0);
    for j in 0..w.scene.objects.num_objects {
        if j == ego || !w.present[j] || w.ego_ignore[j] {
            continue;
        }
        let other = w.obb(j, true);
        let (vx, vy) = (w.vx[j], w.vy[j]);
        // Prefilter: the centres cannot come closer than their gap minus the travel.
        let (dx, dy) = (other.cx - me.cx, other.cy - me.cy);
        let reach = me.radius() + other.radius() + horizon * (speed + (vx * vx + vy * vy).sqrt());
        if dx * dx + dy * dy > reach * reach {
            continue;
        }
        for &t in times {
            let o_t = Obb { cx: other.cx + vx * t, cy: other.cy + vy * t, ..other };
            let e_t = Obb { cx: me.cx + c * speed * t, cy: me.cy + s * speed * t, ..me };
            if (o_t.cx - e_t.cx) * c + (o_t.cy - e_t.cy) * s <= 0.0 {
                continue;
            }
            if e_t.intersects(&o_t) {
                return Some(j);
            }
        }
    }
    None
}

/// Arc length of the projection of `p` onto the ego's logged route (valid log points of steps
/// 10–90, in order) and the route's length. The nearest point wins; ties keep the earlier one.
pub fn route_progress(scene: &Scene, p: [f32; 2]) -> (f32, f32) {
    let o = &scene.objects;
    let ego = scene.sdc_idx;
    let mut prev: Option<[f32; 2]> = None;
    let (mut total, mut best_d2, mut best_s) = (0.0f32, f32::INFINITY, 0.0f32);
    for k in EPISODE_START_STEP..=EPISODE_END_STEP {
        let i = ObjectLogs::at(ego, k);
        if !o.valid[i] {
            continue;
        }
        let b = [o.x[i], o.y[i]];
        let Some(a) = prev.replace(b) else {
            best_d2 = (p[0] - b[0]).powi(2) + (p[1] - b[1]).powi(2);
            continue;
        };
        let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
        let len2 = ex * ex + ey * ey;
        let len = len2.sqrt();
        let t = if len2 > 0.0 { (((p[0] - a[0]) * ex + (p[1] - a[1]) * ey) / len2).clamp(0.0, 1.0) } else { 0.0 };
        let d2 = (a[0] + t * ex - p[0]).powi(2) + (a[1] + t * ey - p[1]).powi(2);
        if d2 < best_d2 {
            best_d2 = d2;
            best_s = total + t * len;
        }
        total += len;
    }
    (best_s, total)
}

/// Accumulates one episode's metrics; feed it the world after every step.
#[derive(Clone, Debug)]
pub struct MetricsTracker {
    ego: usize,
    nc: f32,
    ttc: f32,
    ttc_fail: Option<TtcFail>,
    goal: bool,
    collided: bool,
    off_road: bool,
    kind: Option<CollisionKind>,
    at_fault: bool,
    vru: bool,
    dist_m: f64,
    last: [f32; 2],
    steps: u32,
    ended: bool,
    /// Route arc length of the ego's start and of the point where its goal counts as reached.
    route_start: f32,
    route_target: f32,
}

impl MetricsTracker {
    /// Start tracking at the episode start (checks TTC on the initial state).
    pub fn new(w: &World) -> MetricsTracker {
        let ego = w.ego_obj();
        let ttc_fail = ttc_offender(w, ego).map(|j| TtcFail::of(w, ego, j, 0));
        let ttc = if ttc_fail.is_some() { 0.0 } else { 1.0 };
        let (route_start, _) = route_progress(&w.scene, [w.x[ego], w.y[ego]]);
        let goal = w.goal.first().copied().unwrap_or([w.x[ego], w.y[ego]]);
        let route_target = route_progress(&w.scene, goal).0 - w.cfg.goal_radius_m;
        MetricsTracker {
            ego,
            nc: 1.0,
            ttc,
            ttc_fail,
            goal: false,
            collided: false,
            off_road: false,
            kind: None,
            at_fault: false,
            vru: false,
            dist_m: 0.0,
            last: [w.x[ego], w.y[ego]],
            steps: 0,
            ended: false,
            route_start,
            route_target,
        }
    }

    /// Route arc lengths (m) of the ego's start and of the point where its goal counts as
    /// reached: EP's ends.
    pub fn route_ends(&self) -> (f32, f32) {
        (self.route_start, self.route_target)
    }

    /// EP for the ego at `p` (see the module docs), and the route arc length of `p`.
    pub fn progress(&self, scene: &Scene, p: [f32; 2]) -> (f32, f32) {
        let (s, _) = route_progress(scene, p);
        let stretch = self.route_target - self.route_start;
        let ep = if stretch < MIN_ROUTE_LEN_M { 1.0 } else { ((s - self.route_start) / stretch).clamp(0.0, 1.0) };
        (ep, s)
    }

    /// Record the step just taken. Ignored once the ego's episode has ended.
    pub fn observe(&mut self, w: &World) {
        if self.ended {
            return;
        }
        let ego = self.ego;
        self.steps += 1;
        let p = [w.x[ego], w.y[ego]];
        self.dist_m += (((p[0] - self.last[0]) as f64).powi(2) + ((p[1] - self.last[1]) as f64).powi(2)).sqrt();
        self.last = p;
        let ev = w.events.first().copied().unwrap_or_default();
        self.off_road |= ev.off_road;
        self.goal |= ev.goal;
        if let Some(j) = ev.collided_with.map(|j| j as usize).filter(|&j| j < w.scene.objects.num_objects) {
            let kind = classify_in_world(w, ego, j);
            if !self.collided {
                self.kind = Some(kind);
                self.vru = w.scene.objects.kind[j] != ObjectType::Vehicle;
            }
            self.collided = true;
            if at_fault(kind, ev.off_road) {
                self.at_fault = true;
                self.nc = 0.0;
            }
        }
        if self.ttc > 0.0
            && let Some(j) = ttc_offender(w, ego)
        {
            self.ttc = 0.0;
            self.ttc_fail = Some(TtcFail::of(w, ego, j, self.steps));
        }
        self.ended = w.done.first().copied().unwrap_or(true);
    }

    /// The episode's metrics (EP from the ego's final position).
    pub fn finish(self, w: &World) -> EpisodeMetrics {
        let (ep, _) = self.progress(&w.scene, [w.x[self.ego], w.y[self.ego]]);
        EpisodeMetrics {
            nc: self.nc,
            dac: if self.off_road { 0.0 } else { 1.0 },
            ttc: self.ttc,
            ep,
            goal: self.goal,
            collided: self.collided,
            off_road: self.off_road,
            km: (self.dist_m / 1000.0) as f32,
            steps: self.steps,
            collision_kind: self.kind,
            at_fault: self.at_fault,
            collided_vru: self.vru,
            ttc_fail: self.ttc_fail,
        }
    }
}
