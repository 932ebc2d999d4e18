//! Step threat c_t and rollout threat ξ (paper "Threat-guided Scene Perturbation Optimization",
//! eqs. 11–15; ARCHITECTURE §5).
//!
//! - [`step_threat`] scores the ego at one step (state after the step):
//!   c_t = w_ttc·c_ttc + w_dist·c_dist + w_edge·c_edge + w_col·c_col + w_off·c_off, in [0, 1].
//! - [`criticality`] C (mean of the top-k c_t), [`instability`] V (mean |Δc_t|), [`threat`]
//!   ξ = C·(1+βV)/(1+β) and [`delta_threat`] Δξ = ξ(τ_per) − ξ(τ_org) score a rollout.
//!
//! TTC ([`time_to_overlap`]) projects both boxes at constant velocity with fixed headings, so the
//! relative motion is a pure translation p + u·t. A closed-form bounding-circle test (the
//! quadratic |p + u t| ≤ r_a + r_b) rejects most pairs; for the rest the exact answer is closed
//! form too: by the separating-axis theorem two rectangles overlap iff their centre offset,
//! projected on each of the four face normals, lies within the sum of the projected half
//! extents. Under translation each condition is a slab |α + β t| ≤ R, an interval of t, so the
//! overlap times are the intersection of four intervals and the TTC is its start — exact (to
//! f32 rounding; checked against parry's `Obb::intersects` by dense sampling in the tests), with
//! no sampling, and even grazing contacts are found. Nothing here allocates (criticality keeps
//! its top-k on the stack for k ≤ [`STACK_TOP_K`]).
//!
//! Decisions *(ours)*: object boxes are the collision boxes (scaled by `collision_box_scale`,
//! as the collision test uses them); the edge box is unscaled (as the off-road test uses it).
//! Objects in `World::ego_ignore` (overlapping the ego at t₀) are ignored, as collisions ignore
//! them. When the ego has been removed (after a collision or the goal), its last state is used.

use crate::math::Obb;
use crate::metrics::{at_fault, classify_in_world, is_behind};
use crate::world::World;
use crate::world::collision::edge_distance;
use serde::{Deserialize, Serialize};

#[cfg(test)]
pub(crate) mod testkit;
#[cfg(test)]
mod tests;

/// Largest k for which [`criticality`] keeps its top-k buffer on the stack.
pub const STACK_TOP_K: usize = 64;

/// Threat weights and scales (paper eq. 11–14; values *(ours)*, ARCHITECTURE §5).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ThreatConfig {
    /// Weight of the time-to-collision term c_ttc (default 0.30, unitless).
    pub w_ttc: f32,
    /// Weight of the distance term c_dist (default 0.15, unitless).
    pub w_dist: f32,
    /// Weight of the road-edge proximity term c_edge (default 0.10, unitless).
    pub w_edge: f32,
    /// Weight of the collision term c_col (default 0.30, unitless).
    pub w_col: f32,
    /// Weight of the off-road term c_off (default 0.15, unitless).
    pub w_off: f32,
    /// TTC horizon: c_ttc = clip(1 − TTC/horizon, 0, 1) (default 4.0 s).
    pub ttc_horizon_s: f32,
    /// Distance scale: c_dist = clip(1 − d_min/scale, 0, 1) (default 10.0 m).
    pub dist_scale_m: f32,
    /// Edge scale: c_edge = clip(1 − d_edge/scale, 0, 1) (default 2.0 m).
    pub edge_scale_m: f32,
    /// k of the top-k criticality C (default 10 steps).
    pub top_k: usize,
    /// β, the weight of the instability V in ξ (default 0.5, unitless).
    pub beta: f32,
    /// Count only the threats the ego can answer for *(ours)*: the TTC and distance terms skip
    /// objects behind the ego (nuPlan's `is_agent_behind`, [`crate::metrics::is_behind`]), and
    /// c_col counts only a collision the ego is at fault for (NC's rule,
    /// [`crate::metrics::at_fault`]). Default false (the paper's symmetric terms). Under log
    /// replay a follower sped up by δv rams any ego that keeps its log's pace, and with the
    /// symmetric terms G_φ learns exactly those unavoidable threats (issue #15 note).
    pub accountable_only: bool,
}

impl Default for ThreatConfig {
    fn default() -> Self {
        ThreatConfig {
            w_ttc: 0.30,
            w_dist: 0.15,
            w_edge: 0.10,
            w_col: 0.30,
            w_off: 0.15,
            ttc_horizon_s: 4.0,
            dist_scale_m: 10.0,
            edge_scale_m: 2.0,
            top_k: 10,
            beta: 0.5,
            accountable_only: false,
        }
    }
}

/// An invalid threat configuration; lists every problem found.
#[derive(Debug, thiserror::Error)]
#[error("invalid threat config: {}", .0.join("; "))]
pub struct ThreatConfigError(pub Vec<String>);

impl ThreatConfig {
    /// Check every field; all problems are reported together.
    pub fn validate(&self) -> Result<(), ThreatConfigError> {
        let mut errs = Vec::new();
        let weights = [
            ("w_ttc", self.w_ttc),
            ("w_dist", self.w_dist),
            ("w_edge", self.w_edge),
            ("w_col", self.w_col),
            ("w_off", self.w_off),
        ];
        let mut sum = 0.0f64;
        for (k, v) in weights {
            if !(v.is_finite() && v >= 0.0) {
                errs.push(format!("{k} must be finite and ≥ 0, got {v}"));
            }
            sum += v as f64;
        }
        if sum.is_finite() && (sum - 1.0).abs() > 1e-5 {
            errs.push(format!("the weights must sum to 1 (within 1e-5), got {sum}"));
        }
        for (k, v) in [
            ("ttc_horizon_s", self.ttc_horizon_s),
            ("dist_scale_m", self.dist_scale_m),
            ("edge_scale_m", self.edge_scale_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                errs.push(format!("{k} must be finite and > 0, got {v}"));
            }
        }
        if self.top_k == 0 {
            errs.push("top_k must be ≥ 1".into());
        }
        if !(self.beta.is_finite() && self.beta >= 0.0) {
            errs.push(format!("beta must be finite and ≥ 0, got {}", self.beta));
        }
        if errs.is_empty() { Ok(()) } else { Err(ThreatConfigError(errs)) }
    }
}

/// The ego's threat at one step, with its components and raw measurements.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepThreat {
    /// clip(1 − TTC_min/horizon, 0, 1); 0 when no overlap within the horizon.
    pub c_ttc: f32,
    /// clip(1 − d_min/dist_scale, 0, 1).
    pub c_dist: f32,
    /// clip(1 − d_edge/edge_scale, 0, 1).
    pub c_edge: f32,
    /// 1 when the ego collided at this step.
    pub c_col: f32,
    /// 1 when the ego is off-road at this step.
    pub c_off: f32,
    /// The weighted sum, clipped to [0, 1].
    pub c_t: f32,
    /// Earliest overlap time within the horizon, s; ∞ (JSON `null`) when none.
    #[serde(with = "inf_as_null")]
    pub ttc_min_s: f32,
    /// Box-to-box distance to the nearest present object, m, capped at `dist_scale_m`.
    pub d_min_m: f32,
    /// Distance from the ego box to the nearest road edge, m, capped at `edge_scale_m`.
    pub d_edge_m: f32,
}

/// Serialise a non-finite f32 as `null` and read `null` back as +∞ (JSON has no ∞).
mod inf_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f32, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() { s.serialize_some(v) } else { s.serialize_none() }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
        Ok(Option::<f32>::deserialize(d)?.unwrap_or(f32::INFINITY))
    }
}

#[inline]
fn clip01(v: f32) -> f32 {
    v.clamp(0.0, 1.0)
}

/// Earliest time t in [0, `horizon_s`] at which box `a` moving at velocity `va` and box `b`
/// moving at `vb` (positions advance by v·t, headings fixed) overlap; `None` when they do not
/// (or an input is not finite). Exact up to f32 rounding (see the module notes); 0 when they
/// overlap now. Touching counts as overlapping.
pub fn time_to_overlap(a: &Obb, va: [f32; 2], b: &Obb, vb: [f32; 2], horizon_s: f32) -> Option<f32> {
    let (px, py) = (b.cx - a.cx, b.cy - a.cy);
    let (ux, uy) = (vb[0] - va[0], vb[1] - va[1]);
    if !(horizon_s >= 0.0 && [px, py, ux, uy, horizon_s, a.heading, b.heading].iter().all(|v| v.is_finite())) {
        return None;
    }
    // Bounding circles: |p + u t| ≤ r has no solution in [0, horizon] → no overlap (cheap).
    let r = a.radius() + b.radius();
    let (uu, pu, cc) = (ux * ux + uy * uy, px * ux + py * uy, px * px + py * py - r * r);
    if cc > 0.0 && (pu >= 0.0 || pu * pu < uu * cc || -pu > uu * horizon_s + (pu * pu - uu * cc).sqrt()) {
        return None;
    }
    // Separating axes: the boxes overlap iff on each of the four face normals n the centre
    // offset's projection satisfies |n·(p + u t)| ≤ R_a(n) + R_b(n). Each is a slab in t; the
    // overlap times are their intersection, and the TTC is its start.
    let (sa, ca) = a.heading.sin_cos();
    let (sb, cb) = b.heading.sin_cos();
    let (mut lo, mut hi) = (0.0f32, horizon_s);
    for (nx, ny) in [(ca, sa), (-sa, ca), (cb, sb), (-sb, cb)] {
        let ra = a.half_len * (nx * ca + ny * sa).abs() + a.half_wid * (ny * ca - nx * sa).abs();
        let rb = b.half_len * (nx * cb + ny * sb).abs() + b.half_wid * (ny * cb - nx * sb).abs();
        let reach = ra + rb;
        let (alpha, beta) = (nx * px + ny * py, nx * ux + ny * uy);
        if beta.abs() <= 1e-9 {
            if alpha.abs() > reach {
                return None;
            }
            continue;
        }
        let (t1, t2) = ((-reach - alpha) / beta, (reach - alpha) / beta);
        lo = lo.max(t1.min(t2));
        hi = hi.min(t1.max(t2));
        if lo > hi {
            return None;
        }
    }
    Some(lo)
}

/// The ego's (agent 0's) threat at the current step of `w`, from the state after the step.
pub fn step_threat(w: &World, cfg: &ThreatConfig) -> StepThreat {
    let o = &w.scene.objects;
    let ego = w.ego_obj();
    let me = w.obb(ego, true);
    let ve = [w.vx[ego], w.vy[ego]];
    let mut ttc = f32::INFINITY;
    let mut d_min = cfg.dist_scale_m;
    for j in 0..o.num_objects {
        if j == ego || !w.present[j] || w.ego_ignore[j] {
            continue;
        }
        let other = w.obb(j, true);
        if cfg.accountable_only && is_behind(&me, &other) {
            continue;
        }
        let (dx, dy) = (other.cx - me.cx, other.cy - me.cy);
        // Centre distance minus both radii bounds the box distance from below.
        if (dx * dx + dy * dy).sqrt() - me.radius() - other.radius() < d_min {
            d_min = d_min.min(me.distance(&other));
        }
        let horizon = ttc.min(cfg.ttc_horizon_s);
        if let Some(t) = time_to_overlap(&me, ve, &other, [w.vx[j], w.vy[j]], horizon) {
            ttc = ttc.min(t);
        }
    }
    let d_edge = edge_distance(&w.scene.map, &w.obb(ego, false), cfg.edge_scale_m);
    let ev = w.events.first().copied().unwrap_or_default();
    let c_ttc = if ttc.is_finite() { clip01(1.0 - ttc / cfg.ttc_horizon_s) } else { 0.0 };
    let c_dist = clip01(1.0 - d_min / cfg.dist_scale_m);
    let c_edge = clip01(1.0 - d_edge / cfg.edge_scale_m);
    let counted = |j: u32| {
        let j = j as usize;
        !cfg.accountable_only || (j < o.num_objects && at_fault(classify_in_world(w, ego, j), ev.off_road))
    };
    let c_col = if ev.collided_with.is_some_and(counted) { 1.0 } else { 0.0 };
    let c_off = if ev.off_road { 1.0 } else { 0.0 };
    let c_t =
        clip01(cfg.w_ttc * c_ttc + cfg.w_dist * c_dist + cfg.w_edge * c_edge + cfg.w_col * c_col + cfg.w_off * c_off);
    StepThreat { c_ttc, c_dist, c_edge, c_col, c_off, c_t, ttc_min_s: ttc, d_min_m: d_min, d_edge_m: d_edge }
}

#[inline]
fn sanitize(v: f32) -> f32 {
    if v.is_nan() { 0.0 } else { v }
}

/// Sum of the `m` largest (`largest`) or smallest values of `c`, with `m ≤ STACK_TOP_K`, kept
/// in a stack buffer (O(len·m)).
fn sum_extreme(c: &[f32], m: usize, largest: bool) -> f32 {
    let mut buf = [0.0f32; STACK_TOP_K];
    let mut len = 0;
    // `worst` is the index in buf of the value to evict next (the smallest kept when `largest`).
    let mut worst = 0;
    let better = |a: f32, b: f32| if largest { a > b } else { a < b };
    for &v in c {
        let v = sanitize(v);
        if len < m {
            buf[len] = v;
            len += 1;
            if len == 1 || better(buf[worst], v) {
                worst = len - 1;
            }
        } else if m > 0 && better(v, buf[worst]) {
            buf[worst] = v;
            worst = (0..len).fold(0, |w, i| if better(buf[w], buf[i]) { i } else { w });
        }
    }
    buf[..len].iter().sum()
}

/// Criticality C (eq. 12): the mean of the k largest c_t, k′ = min(k, len). 0 for an empty
/// series or k = 0. NaN counts as 0. Allocation-free when k ≤ 64 or len − k ≤ 64.
pub fn criticality(c: &[f32], k: usize) -> f32 {
    let k = k.min(c.len());
    if k == 0 {
        return 0.0;
    }
    let total = || c.iter().map(|&v| sanitize(v)).sum::<f32>();
    let top = if k == c.len() {
        total()
    } else if k <= STACK_TOP_K {
        sum_extreme(c, k, true)
    } else if c.len() - k <= STACK_TOP_K {
        total() - sum_extreme(c, c.len() - k, false)
    } else {
        let mut v: Vec<f32> = c.iter().map(|&x| sanitize(x)).collect();
        v.sort_unstable_by(|a, b| b.total_cmp(a));
        v[..k].iter().sum()
    };
    top / k as f32
}

/// Instability V (eq. 13): (1/T)·Σ|c_{t+1} − c_t| over the T = len − 1 differences; 0 for
/// len < 2. NaN counts as 0.
pub fn instability(c: &[f32]) -> f32 {
    if c.len() < 2 {
        return 0.0;
    }
    let s: f32 = c.windows(2).map(|p| (sanitize(p[1]) - sanitize(p[0])).abs()).sum();
    s / (c.len() - 1) as f32
}

/// Rollout threat ξ (eq. 14): C·(1 + βV)/(1 + β), with k = `cfg.top_k`. 0 for an empty series.
pub fn threat(c: &[f32], cfg: &ThreatConfig) -> f32 {
    if c.is_empty() {
        return 0.0;
    }
    criticality(c, cfg.top_k) * (1.0 + cfg.beta * instability(c)) / (1.0 + cfg.beta)
}

/// Threat difference Δξ (eq. 15): ξ(τ_per) − ξ(τ_org).
pub fn delta_threat(c_per: &[f32], c_org: &[f32], cfg: &ThreatConfig) -> f32 {
    threat(c_per, cfg) - threat(c_org, cfg)
}
