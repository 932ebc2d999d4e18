//! Reactive background traffic (`sim.traffic = "reactive"`, ARCHITECTURE §4).
//!
//! Each object that the policy does not drive follows its *logged path* with an IDM speed
//! profile, as nuPlan's and Waymax's reactive agents do. Its state is a position τ on its own
//! log (in log steps, interpolated between frames, so the path is the log's polyline) and a
//! speed v. Each step:
//!
//! - the desired speed v₀ is the log's speed at the object's *nominal* clock, the clock of log
//!   replay τ_nom = t₀ + (k − δt/dt)(1 + δv), scaled by (1 + δv): the perturbations keep their
//!   meaning (δv scales the speed along the path, δt shifts the object in time along its log);
//! - the acceleration is min(a_track, a_lead): a_track = (v₀ − v)/dt follows the log's speed
//!   profile, and a_lead = A·(1 − (s*/g)²), s* = s₀ + max(0, v·T + v·Δv/(2√(A·B))), is IDM's
//!   interaction term for the nearest object ahead on the path (gap g, closing speed Δv),
//!   clamped to [−[`MAX_BRAKE_MPS2`], ∞);
//! - the object moves v̄·dt along its path, never past τ_nom (it can fall behind its log but
//!   not get ahead of it).
//!
//! An object that is in step with its log and not held back by a leader is placed exactly where
//! log replay would put it, so with nothing in the way reactive traffic *is* the log, bit for
//! bit. An object follows the log clock until it first appears (a δt spawn shift, or a log that
//! starts late), and disappears when its path ends (the next log frame is invalid).
//!
//! Leaders: any present object (the controlled agents included) whose centre is ahead of the
//! follower and whose box, seen along the follower's heading, overlaps the follower's lane band
//! (its half width plus [`LATERAL_MARGIN_M`]). Brute force over the objects; fine for the
//! generated scenes (tens of objects) and for evaluation on real ones.

use crate::scene::{LOG_STEPS, ObjectLogs};

/// IDM maximum acceleration A (m/s²).
pub const IDM_ACCEL_MPS2: f32 = 2.0;
/// IDM comfortable deceleration B (m/s²).
pub const IDM_DECEL_MPS2: f32 = 4.0;
/// IDM minimum gap s₀ (m).
pub const IDM_MIN_GAP_M: f32 = 2.0;
/// IDM time headway T (s).
pub const IDM_HEADWAY_S: f32 = 1.0;
/// Hardest braking of a reactive object (m/s²).
pub const MAX_BRAKE_MPS2: f32 = 8.0;
/// Slack on each side of a follower's lane band (m).
pub const LATERAL_MARGIN_M: f32 = 0.3;
/// Leaders farther ahead than this (centre to centre) are ignored (m).
pub const LOOKAHEAD_M: f32 = 50.0;

/// IDM's interaction term for a follower at speed `v` behind a leader at speed `v_lead` (along
/// the follower's heading) with bumper gap `gap_m`: A·(1 − (s*/g)²).
#[inline]
pub fn idm_lead_accel(v: f32, v_lead: f32, gap_m: f32) -> f32 {
    let s_star = IDM_MIN_GAP_M
        + (v * IDM_HEADWAY_S + v * (v - v_lead) / (2.0 * (IDM_ACCEL_MPS2 * IDM_DECEL_MPS2).sqrt())).max(0.0);
    let g = gap_m.max(0.1);
    IDM_ACCEL_MPS2 * (1.0 - (s_star / g) * (s_star / g))
}

/// The acceleration of a reactive object at speed `v` with desired speed `v0` and, if any, a
/// leader `(gap_m, v_lead)`; the second value says whether the leader is what limits it.
#[inline]
pub fn reactive_accel(v: f32, v0: f32, lead: Option<(f32, f32)>, dt_s: f32) -> (f32, bool) {
    let track = (v0 - v) / dt_s;
    let (a, held) = match lead {
        Some((gap, v_lead)) => {
            let l = idm_lead_accel(v, v_lead, gap);
            if l < track { (l, true) } else { (track, false) }
        }
        None => (track, false),
    };
    (a.max(-MAX_BRAKE_MPS2), held)
}

/// Where a walk along a log path ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PathAdvance {
    /// The new log position τ (log steps).
    pub tau: f32,
    /// The path ended before the distance was covered (next frame invalid, or the log's end
    /// short of `tau_max`).
    pub ended: bool,
}

/// Walk `dist_m` metres along object `obj`'s logged path from log position `tau`, stopping at
/// `tau_max` (the nominal clock: an object never runs ahead of its log).
pub fn advance_along_log(logs: &ObjectLogs, obj: usize, tau: f32, dist_m: f32, tau_max: f32) -> PathAdvance {
    let tau_max = tau_max.min((LOG_STEPS - 1) as f32);
    let mut tau = tau.min(tau_max);
    let mut rem = dist_m.max(0.0);
    loop {
        if tau >= tau_max {
            return PathAdvance { tau: tau_max, ended: false };
        }
        let i0 = tau as usize;
        if i0 + 1 >= LOG_STEPS {
            return PathAdvance { tau, ended: rem > 0.0 };
        }
        let (fa, fb) = (logs.frame(obj, i0), logs.frame(obj, i0 + 1));
        if !fb.valid {
            return PathAdvance { tau, ended: true };
        }
        let seg = ((fb.x - fa.x) * (fb.x - fa.x) + (fb.y - fa.y) * (fb.y - fa.y)).sqrt();
        let frac = tau - i0 as f32;
        let left = seg * (1.0 - frac);
        if rem <= left && seg > 1e-6 {
            return PathAdvance { tau: (tau + rem / seg).min(tau_max), ended: false };
        }
        rem -= left;
        tau = (i0 + 1) as f32;
        if rem <= 0.0 && seg > 1e-6 {
            return PathAdvance { tau: tau.min(tau_max), ended: false };
        }
    }
}

/// Per-object state the leader search reads (the world's columns).
#[derive(Clone, Copy, Debug)]
pub struct Bodies<'a> {
    pub x: &'a [f32],
    pub y: &'a [f32],
    pub heading: &'a [f32],
    pub vx: &'a [f32],
    pub vy: &'a [f32],
    pub present: &'a [bool],
    pub length: &'a [f32],
    pub width: &'a [f32],
}

/// The nearest object ahead of object `j` on its lane band: (bumper gap m, its speed along
/// `j`'s heading m/s).
pub fn nearest_leader(b: &Bodies<'_>, j: usize) -> Option<(f32, f32)> {
    let (sn, cs) = b.heading[j].sin_cos();
    let (xj, yj) = (b.x[j], b.y[j]);
    let half_len = 0.5 * b.length[j];
    let half_band = 0.5 * b.width[j] + LATERAL_MARGIN_M;
    let mut best: Option<(f32, f32)> = None;
    for i in 0..b.x.len() {
        if i == j || !b.present[i] {
            continue;
        }
        let (dx, dy) = (b.x[i] - xj, b.y[i] - yj);
        let lon = dx * cs + dy * sn;
        if lon <= 0.0 || lon > LOOKAHEAD_M {
            continue;
        }
        let lat = -dx * sn + dy * cs;
        // i's box extents along and across j's heading.
        let (si, ci) = (b.heading[i] - b.heading[j]).sin_cos();
        let along = 0.5 * (b.length[i] * ci.abs() + b.width[i] * si.abs());
        let across = 0.5 * (b.length[i] * si.abs() + b.width[i] * ci.abs());
        if lat.abs() > half_band + across {
            continue;
        }
        let gap = lon - half_len - along;
        if best.is_none_or(|(g, _)| gap < g) {
            best = Some((gap, b.vx[i] * cs + b.vy[i] * sn));
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idm_interaction_by_hand() {
        // v = 10, stopped leader 30 m ahead: s* = 2 + 10·1 + 10·10/(2·√(2·4)) = 29.6777;
        // a = 2·(1 − (29.6777/30)²) = 0.04273.
        let a = idm_lead_accel(10.0, 0.0, 30.0);
        assert!((a - 0.04273).abs() < 1e-4, "{a}");
        // Same speed as the leader, 12 m gap: s* = 2 + 10 = 12, a = 0.
        assert!(idm_lead_accel(10.0, 10.0, 12.0).abs() < 1e-5);
        // A far leader barely matters: a → A.
        assert!((idm_lead_accel(5.0, 5.0, 1000.0) - IDM_ACCEL_MPS2).abs() < 1e-3);
    }

    #[test]
    fn reactive_accel_tracks_the_log_unless_held() {
        // No leader: track the log speed in one step, (12 − 10)/0.1 = 20.
        assert_eq!(reactive_accel(10.0, 12.0, None, 0.1), (20.0, false));
        // Braking is bounded.
        assert_eq!(reactive_accel(10.0, 0.0, None, 0.1), (-MAX_BRAKE_MPS2, false));
        // A stopped leader 5 m ahead at 10 m/s: IDM says brake hard; the leader holds it.
        let (a, held) = reactive_accel(10.0, 10.0, Some((5.0, 0.0)), 0.1);
        assert!(held && a == -MAX_BRAKE_MPS2, "{a}");
    }

    /// Stopping on a straight lane behind a stopped obstacle, integrating IDM by hand-checked
    /// semi-implicit steps: the follower stops before the obstacle, no closer than ~s₀.
    #[test]
    fn idm_stops_behind_a_stopped_obstacle() {
        let (mut x, mut v) = (0.0f32, 10.0f32);
        let obstacle = 60.0f32;
        for _ in 0..300 {
            let (a, _) = reactive_accel(v, 10.0, Some((obstacle - x, 0.0)), 0.1);
            let v1 = (v + a * 0.1).max(0.0);
            x += 0.5 * (v + v1) * 0.1;
            v = v1;
        }
        assert!(v < 0.05, "still moving at {v}");
        let gap = obstacle - x;
        assert!(gap > 0.5 * IDM_MIN_GAP_M && gap < IDM_MIN_GAP_M + 1.0, "stopped with a gap of {gap} m");
    }
}
