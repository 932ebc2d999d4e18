//! Ego-centric observation per [`ObsLayout`] (ARCHITECTURE §4).
//!
//! x points along the agent's heading; positions are divided by the 50 m radius. Partner slots
//! hold the P nearest present objects within 50 m, road slots the R nearest road segments by
//! centre distance (found through the map's segment grid). Slots hold the nearest set in a
//! deterministic but unspecified order (the policy max-pools over them); the rest are zero.

use super::env::World;
use crate::config::ObsLayout;
use crate::scene::{ObjectType, RoadType};

/// Speed normaliser (m/s).
pub const SPEED_NORM: f32 = 30.0;
/// Length and width normalisers (m).
pub const LENGTH_NORM: f32 = 10.0;
pub const WIDTH_NORM: f32 = 5.0;

/// Reused candidate buffers; one per worker thread.
#[derive(Clone, Debug, Default)]
pub struct ObsScratch {
    cand: Vec<(f32, u32)>,
}

impl ObsScratch {
    /// Room for a scene of `num_objects` objects and `num_segments` road segments.
    pub fn reserve(&mut self, num_objects: usize, num_segments: usize) {
        let n = num_objects.max(num_segments);
        self.cand.reserve(n.saturating_sub(self.cand.len()));
    }
}

#[inline]
fn select_nearest(cand: &mut [(f32, u32)], n: usize) -> usize {
    if cand.len() > n {
        cand.select_nth_unstable_by(n - 1, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        n
    } else {
        cand.len()
    }
}

/// Write agent `a`'s observation into `out` (`layout.dim()` floats).
pub fn write_obs(w: &World, a: usize, layout: &ObsLayout, out: &mut [f32], scratch: &mut ObsScratch) {
    debug_assert_eq!(out.len(), layout.dim());
    let scene = &*w.scene;
    let o = &scene.objects;
    let j = w.agents[a] as usize;
    let (px, py, h) = (w.x[j], w.y[j], w.heading[j]);
    let (sn, cs) = h.sin_cos();
    let inv_r = 1.0 / ObsLayout::RADIUS_M;
    // World → ego frame.
    let to_ego = |dx: f32, dy: f32| (dx * cs + dy * sn, -dx * sn + dy * cs);

    let (gx, gy) = to_ego(o.goal_x[j] - px, o.goal_y[j] - py);
    out[0] = w.speed[j] / SPEED_NORM;
    out[1] = o.length[j] / LENGTH_NORM;
    out[2] = o.width[j] / WIDTH_NORM;
    out[3] = gx * inv_r;
    out[4] = gy * inv_r;
    out[5] = if w.events[a].collided_with.is_some() { 1.0 } else { 0.0 };

    // Partners.
    let r2 = ObsLayout::RADIUS_M * ObsLayout::RADIUS_M;
    let cand = &mut scratch.cand;
    cand.clear();
    for i in 0..o.num_objects {
        if i == j || !w.present[i] {
            continue;
        }
        let (dx, dy) = (w.x[i] - px, w.y[i] - py);
        let d2 = dx * dx + dy * dy;
        if d2 <= r2 {
            cand.push((d2, i as u32));
        }
    }
    let np = select_nearest(cand, layout.num_partners);
    let base = layout.partner_offset();
    let pd = ObsLayout::PARTNER_DIM;
    let (evx, evy) = (w.vx[j], w.vy[j]);
    for (s, &(_, i)) in cand[..np].iter().enumerate() {
        let i = i as usize;
        let slot = &mut out[base + s * pd..base + (s + 1) * pd];
        let (rx, ry) = to_ego(w.x[i] - px, w.y[i] - py);
        let (rvx, rvy) = to_ego(w.vx[i] - evx, w.vy[i] - evy);
        let (dsn, dcs) = (w.heading[i] - h).sin_cos();
        let kind = o.kind[i];
        slot[0] = rx * inv_r;
        slot[1] = ry * inv_r;
        slot[2] = dcs;
        slot[3] = dsn;
        slot[4] = rvx / SPEED_NORM;
        slot[5] = rvy / SPEED_NORM;
        slot[6] = o.length[i] / LENGTH_NORM;
        slot[7] = o.width[i] / WIDTH_NORM;
        slot[8] = if kind == ObjectType::Vehicle { 1.0 } else { 0.0 };
        slot[9] = if kind.is_vru() { 1.0 } else { 0.0 };
    }
    out[base + np * pd..base + layout.num_partners * pd].fill(0.0);

    // Road segments.
    let map = &*scene.map;
    let seg = &map.segments;
    let g = &map.segment_grid;
    let rr = ObsLayout::RADIUS_M;
    let (x0, y0, x1, y1) = g.cell_range(&[px - rr, py - rr, px + rr, py + rr]);
    cand.clear();
    for cy in y0..=y1 {
        for cx in x0..=x1 {
            for &si in g.cell(cx, cy) {
                let si_u = si as usize;
                let (dx, dy) = (seg.cx[si_u] - px, seg.cy[si_u] - py);
                let d2 = dx * dx + dy * dy;
                if d2 <= r2 {
                    cand.push((d2, si));
                }
            }
        }
    }
    let nr = select_nearest(cand, layout.num_roads);
    let base = layout.road_offset();
    let rd = ObsLayout::ROAD_DIM;
    for (s, &(_, si)) in cand[..nr].iter().enumerate() {
        let si = si as usize;
        let slot = &mut out[base + s * rd..base + (s + 1) * rd];
        let (rx, ry) = to_ego(seg.cx[si] - px, seg.cy[si] - py);
        // Segment direction in the ego frame.
        let (c, sg) = (seg.cos[si] * cs + seg.sin[si] * sn, -seg.cos[si] * sn + seg.sin[si] * cs);
        slot[0] = rx * inv_r;
        slot[1] = ry * inv_r;
        slot[2] = seg.half_len[si] / crate::map::MAX_SEGMENT_LEN_M;
        slot[3] = crate::map::EDGE_HALF_WIDTH_M / crate::map::MAX_SEGMENT_LEN_M;
        slot[4] = c;
        slot[5] = sg;
        slot[6..6 + RoadType::COUNT].fill(0.0);
        slot[6 + seg.kind[si] as usize] = 1.0;
    }
    out[base + nr * rd..base + layout.num_roads * rd].fill(0.0);
}
