//! The speed planner for vehicles that drive a straight lane (the ego's expert path and the
//! background traffic).
//!
//! Other objects' logs are known in advance, so the planner works in path–time space. Each
//! object that intrudes into the lane corridor occupies an interval `[lo, hi]` of the path at
//! each step. The planner first drives at its desired speed; every object it would then hit
//! from behind becomes a *yielded* obstacle, whose rear (minus a gap) bounds the vehicle's
//! position at each step. The speed profile then keeps, at every step, a braking continuation
//! that stays behind that bound (comfortable braking with a headway first, harder braking with
//! a bare gap only when needed), which is recursively feasible. This repeats until the
//! trajectory conflicts with nothing.

use super::kin::{A_MIN, Frame, Track, step};
use crate::scene::LOG_STEPS;

/// Lateral margin of the corridor against vehicles and against pedestrians.
const LAT_MARGIN_VEH: f64 = 0.4;
const LAT_MARGIN_VRU: f64 = 1.0;
/// Longitudinal gap kept behind a yielded obstacle: comfortable, and bare minimum.
const GAP_SOFT_VEH: f64 = 2.5;
const GAP_SOFT_VRU: f64 = 3.5;
const GAP_HARD_VEH: f64 = 1.0;
const GAP_HARD_VRU: f64 = 1.5;
/// Time headway added to the comfortable gap behind a moving obstacle.
const HEADWAY_S: f64 = 0.8;
/// Margin used to detect a conflict with an obstacle not yet yielded to.
const CONFLICT_MARGIN: f64 = 0.5;

/// What the planner needs to know about the vehicle it plans.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PlanSpec {
    /// The lane: a straight path from `lane.o` in direction `lane.th`.
    pub lane: Frame,
    pub s0: f64,
    pub v0: f64,
    pub v_des: f64,
    pub length: f64,
    pub width: f64,
}

#[derive(Clone, Copy, Debug, Default)]
struct Occ {
    inside: bool,
    lo: f64,
    hi: f64,
    /// Obstacle speed along the lane.
    vlon: f64,
    /// Moving across the lane (more than 30° off its direction) rather than along it.
    crossing: bool,
}

struct Obstacle {
    occ: Vec<Occ>,
    vru: bool,
}

fn occupancy(spec: &PlanSpec, tr: &Track) -> Option<Obstacle> {
    let (sn, cs) = spec.lane.th.sin_cos();
    let half = 0.5 * spec.width + if tr.vru { LAT_MARGIN_VRU } else { LAT_MARGIN_VEH };
    let mut occ = Vec::with_capacity(LOG_STEPS);
    let mut any = false;
    for t in 0..LOG_STEPS {
        let (mut lat_lo, mut lat_hi, mut lo, mut hi) =
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for p in tr.corners(t) {
            let (dx, dy) = (p[0] - spec.lane.o[0], p[1] - spec.lane.o[1]);
            let lon = dx * cs + dy * sn;
            let lat = -dx * sn + dy * cs;
            lat_lo = lat_lo.min(lat);
            lat_hi = lat_hi.max(lat);
            lo = lo.min(lon);
            hi = hi.max(lon);
        }
        let inside = lat_hi > -half && lat_lo < half;
        any |= inside;
        let rel = tr.h[t] - spec.lane.th;
        occ.push(Occ { inside, lo, hi, vlon: tr.v[t] * rel.cos(), crossing: rel.sin().abs() > 0.5 });
    }
    any.then_some(Obstacle { occ, vru: tr.vru })
}

/// Upper bounds on the planned vehicle's arc length per step, and their suffix minima.
struct Envelope {
    bound: Vec<f64>,
    suffix_min: Vec<f64>,
}

impl Envelope {
    fn new(bound: Vec<f64>) -> Envelope {
        let mut suffix_min = bound.clone();
        for t in (0..LOG_STEPS - 1).rev() {
            suffix_min[t] = suffix_min[t].min(suffix_min[t + 1]);
        }
        Envelope { bound, suffix_min }
    }

    /// Can the vehicle, at `(s, v)` on step `t`, brake at `b` and stay behind the bound?
    fn safe(&self, t: usize, s: f64, v: f64, b: f64) -> bool {
        if t >= LOG_STEPS {
            return true;
        }
        if s + v * v / (-2.0 * b) + 0.05 <= self.suffix_min[t] {
            return true;
        }
        let (mut s, mut v) = (s, v);
        for tau in t..LOG_STEPS {
            if v <= 0.0 {
                return s <= self.suffix_min[tau];
            }
            if s > self.bound[tau] {
                return false;
            }
            (s, v) = step(s, v, b);
        }
        true
    }
}

fn envelopes(spec: &PlanSpec, obs: &[Obstacle], yielded: &[bool]) -> (Envelope, Envelope) {
    let mut soft = vec![f64::INFINITY; LOG_STEPS];
    let mut hard = vec![f64::INFINITY; LOG_STEPS];
    for (o, _) in obs.iter().zip(yielded).filter(|(_, y)| **y) {
        let (gs, gh) = if o.vru { (GAP_SOFT_VRU, GAP_HARD_VRU) } else { (GAP_SOFT_VEH, GAP_HARD_VEH) };
        for (t, oc) in o.occ.iter().enumerate() {
            if oc.inside {
                let rear = oc.lo - 0.5 * spec.length;
                soft[t] = soft[t].min(rear - gs - HEADWAY_S * oc.vlon.max(0.0));
                hard[t] = hard[t].min(rear - gh);
            }
        }
    }
    (Envelope::new(soft), Envelope::new(hard))
}

/// The acceleration for step `t`: the largest one (up to the cruise demand) that keeps a
/// braking continuation feasible, trying comfortable levels before hard ones.
fn choose(t: usize, s: f64, v: f64, a_cruise: f64, soft: &Envelope, hard: &Envelope) -> f64 {
    let levels: [(&Envelope, f64); 5] = [(soft, -3.0), (soft, -4.5), (hard, -4.5), (hard, -6.0), (hard, A_MIN)];
    for (env, b) in levels {
        let ok = |a: f64| {
            let (s1, v1) = step(s, v, a);
            env.safe(t + 1, s1, v1, b)
        };
        if ok(a_cruise) {
            return a_cruise;
        }
        if !ok(b) {
            continue;
        }
        let (mut lo, mut hi) = (b, a_cruise);
        for _ in 0..8 {
            let mid = 0.5 * (lo + hi);
            if ok(mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        return lo;
    }
    A_MIN
}

fn forward(spec: &PlanSpec, soft: &Envelope, hard: &Envelope) -> (Vec<f64>, Vec<f64>) {
    let mut s = Vec::with_capacity(LOG_STEPS);
    let mut v = Vec::with_capacity(LOG_STEPS);
    let (mut cs, mut cv) = (spec.s0, spec.v0);
    for t in 0..LOG_STEPS {
        s.push(cs);
        v.push(cv);
        let a_cruise = (0.6 * (spec.v_des - cv)).clamp(-2.0, 1.5);
        let a = choose(t, cs, cv, a_cruise, soft, hard);
        (cs, cv) = step(cs, cv, a);
    }
    (s, v)
}

/// Plan a speed profile along `spec.lane` around the known `others`. Returns arc length and
/// speed per step; `false` when some conflict could not be resolved by yielding (an object
/// that comes from behind or is already too close), which the caller's check then rejects.
pub(crate) fn plan(spec: &PlanSpec, others: &[&Track]) -> (Vec<f64>, Vec<f64>, bool) {
    let obs: Vec<Obstacle> = others.iter().filter_map(|tr| occupancy(spec, tr)).collect();
    let mut yielded = vec![false; obs.len()];
    loop {
        let (soft, hard) = envelopes(spec, &obs, &yielded);
        let (s, v) = forward(spec, &soft, &hard);
        let half = 0.5 * spec.length + CONFLICT_MARGIN;
        let conflict = (0..LOG_STEPS).find_map(|t| {
            obs.iter().enumerate().find_map(|(j, o)| {
                let oc = o.occ[t];
                (!yielded[j] && oc.inside && s[t] + half > oc.lo && s[t] - half < oc.hi).then_some((j, t))
            })
        });
        match conflict {
            None => return (s, v, true),
            Some((j, t)) => {
                // Yield to what is ahead, and to crossing traffic whose crossing point lies
                // ahead of the start (even if the unyielding plan would be half way past it).
                let oc = obs[j].occ[t];
                let c = 0.5 * (oc.lo + oc.hi);
                if c > s[t] || (oc.crossing && c > spec.s0 + 0.5 * spec.length) {
                    yielded[j] = true;
                } else {
                    return (s, v, false);
                }
            }
        }
    }
}
