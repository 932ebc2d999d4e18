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

/// Road candidates are cached for a disc this much wider than the observation radius and
/// refreshed once the agent has moved half of it; any segment within 50 m of the agent is then
/// within the cached disc, so the cache changes nothing in the result.
pub const ROAD_CACHE_MARGIN_M: f32 = 10.0;

/// A cached road segment: everything the observation needs, in one 24-byte record, so the
/// per-step loop never touches the (shared, cache-cold) scene arrays.
#[derive(Clone, Copy, Debug, Default)]
struct CachedSegment {
    cx: f32,
    cy: f32,
    cos: f32,
    sin: f32,
    half_len: f32,
    kind: u32,
}

/// Cached road-segment candidates of one agent.
#[derive(Clone, Debug, Default)]
struct RoadCache {
    ref_xy: [f32; 2],
    valid: bool,
    /// Centres, scanned every step (structure-of-arrays for a tight loop).
    cx: Vec<f32>,
    cy: Vec<f32>,
    /// The rest, read only for the selected segments.
    segs: Vec<CachedSegment>,
}

/// Reused buffers of one env slot: candidate keys and per-agent road caches. Call
/// [`ObsScratch::invalidate`] when the env resets.
#[derive(Clone, Debug, Default)]
pub struct ObsScratch {
    keys: Vec<u64>,
    partner_keys: Vec<u64>,
    roads: Vec<RoadCache>,
    scene_ptr: usize,
    reserved_segments: usize,
}

impl ObsScratch {
    /// Room for a scene of `num_objects` objects and `num_segments` road segments.
    pub fn reserve(&mut self, num_objects: usize, num_segments: usize) {
        let n = num_objects.max(num_segments);
        self.keys.reserve(n.saturating_sub(self.keys.len()));
        self.partner_keys.reserve(num_objects.saturating_sub(self.partner_keys.len()));
        self.reserved_segments = self.reserved_segments.max(num_segments);
        for c in &mut self.roads {
            Self::reserve_cache(c, self.reserved_segments);
        }
    }

    /// Room for `num_agents` agents' caches.
    pub fn reserve_agents(&mut self, num_agents: usize) {
        while self.roads.len() < num_agents {
            let mut c = RoadCache::default();
            Self::reserve_cache(&mut c, self.reserved_segments);
            self.roads.push(c);
        }
    }

    fn reserve_cache(c: &mut RoadCache, n: usize) {
        c.segs.reserve(n.saturating_sub(c.segs.len()));
        c.cx.reserve(n.saturating_sub(c.cx.len()));
        c.cy.reserve(n.saturating_sub(c.cy.len()));
    }

    /// Forget cached road candidates (a new episode or scene).
    pub fn invalidate(&mut self) {
        for c in &mut self.roads {
            c.valid = false;
        }
    }
}

/// Distance² and index packed so that integer order is distance order (d² ≥ 0, so its f32
/// bits order like the value), ties broken by index.
#[inline]
fn key(d2: f32, idx: u32) -> u64 {
    ((d2.to_bits() as u64) << 32) | idx as u64
}

/// Keep the `n` smallest keys at the front; returns how many are kept.
#[inline]
fn select_nearest(keys: &mut [u64], n: usize) -> usize {
    if keys.len() > n {
        keys.select_nth_unstable(n - 1);
        n
    } else {
        keys.len()
    }
}

fn refresh_road_cache(c: &mut RoadCache, map: &crate::map::RoadMap, px: f32, py: f32) {
    let rr = ObsLayout::RADIUS_M + ROAD_CACHE_MARGIN_M;
    let r2 = rr * rr;
    let g = &map.segment_grid;
    let seg = &map.segments;
    let (x0, y0, x1, y1) = g.cell_range(&[px - rr, py - rr, px + rr, py + rr]);
    c.segs.clear();
    c.cx.clear();
    c.cy.clear();
    for cy in y0..=y1 {
        let row = cy * g.nx;
        let (lo, hi) = (g.start[row + x0] as usize, g.start[row + x1 + 1] as usize);
        // Cells x0..=x1 of a row are contiguous in the compressed-row layout.
        for (&si, &[sx, sy]) in g.items[lo..hi].iter().zip(&map.segment_grid_xy[lo..hi]) {
            let (dx, dy) = (sx - px, sy - py);
            if dx * dx + dy * dy <= r2 {
                let si = si as usize;
                c.cx.push(sx);
                c.cy.push(sy);
                c.segs.push(CachedSegment {
                    cx: sx,
                    cy: sy,
                    cos: seg.cos[si],
                    sin: seg.sin[si],
                    half_len: seg.half_len[si],
                    kind: seg.kind[si] as u32,
                });
            }
        }
    }
    c.ref_xy = [px, py];
    c.valid = true;
}

/// Write agent `a`'s observation into `out` (`layout.dim()` floats).
pub fn write_obs(w: &World, a: usize, layout: &ObsLayout, out: &mut [f32], scratch: &mut ObsScratch) {
    debug_assert_eq!(out.len(), layout.dim());
    let scene = &*w.scene;
    let o = &scene.objects;
    let j = w.agents[a] as usize;
    let (px, py, h) = (w.x[j], w.y[j], w.heading[j]);
    let (sn, cs_h) = h.sin_cos();
    let inv_r = 1.0 / ObsLayout::RADIUS_M;
    // World → ego frame.
    let to_ego = |dx: f32, dy: f32| (dx * cs_h + dy * sn, -dx * sn + dy * cs_h);

    let (gx, gy) = to_ego(o.goal_x[j] - px, o.goal_y[j] - py);
    const INV_SPEED: f32 = 1.0 / SPEED_NORM;
    const INV_LENGTH: f32 = 1.0 / LENGTH_NORM;
    const INV_WIDTH: f32 = 1.0 / WIDTH_NORM;
    const INV_SEG: f32 = 1.0 / crate::map::MAX_SEGMENT_LEN_M;
    out[0] = w.speed[j] * INV_SPEED;
    out[1] = o.length[j] * INV_LENGTH;
    out[2] = o.width[j] * INV_WIDTH;
    out[3] = gx * inv_r;
    out[4] = gy * inv_r;
    out[5] = if w.events[a].collided_with.is_some() { 1.0 } else { 0.0 };

    // Partners.
    let r2 = ObsLayout::RADIUS_M * ObsLayout::RADIUS_M;
    let keys = &mut scratch.partner_keys;
    keys.clear();
    for i in 0..o.num_objects {
        if i == j || !w.present[i] {
            continue;
        }
        let (dx, dy) = (w.x[i] - px, w.y[i] - py);
        let d2 = dx * dx + dy * dy;
        if d2 <= r2 {
            keys.push(key(d2, i as u32));
        }
    }
    let np = select_nearest(keys, layout.num_partners);
    let base = layout.partner_offset();
    let pd = ObsLayout::PARTNER_DIM;
    let (evx, evy) = (w.vx[j], w.vy[j]);
    for (s, &k) in keys[..np].iter().enumerate() {
        let i = (k & 0xFFFF_FFFF) as usize;
        let slot = &mut out[base + s * pd..base + (s + 1) * pd];
        let (rx, ry) = to_ego(w.x[i] - px, w.y[i] - py);
        let (rvx, rvy) = to_ego(w.vx[i] - evx, w.vy[i] - evy);
        let (dsn, dcs) = (w.heading[i] - h).sin_cos();
        let kind = o.kind[i];
        slot[0] = rx * inv_r;
        slot[1] = ry * inv_r;
        slot[2] = dcs;
        slot[3] = dsn;
        slot[4] = rvx * INV_SPEED;
        slot[5] = rvy * INV_SPEED;
        slot[6] = o.length[i] * INV_LENGTH;
        slot[7] = o.width[i] * INV_WIDTH;
        slot[8] = if kind == ObjectType::Vehicle { 1.0 } else { 0.0 };
        slot[9] = if kind.is_vru() { 1.0 } else { 0.0 };
    }
    out[base + np * pd..base + layout.num_partners * pd].fill(0.0);

    // Road segments, from the agent's cached candidates.
    let map = &*scene.map;
    let scene_ptr = std::sync::Arc::as_ptr(&w.scene) as usize;
    if scratch.scene_ptr != scene_ptr {
        scratch.scene_ptr = scene_ptr;
        scratch.invalidate();
    }
    scratch.reserve_agents(a + 1);
    let cache = &mut scratch.roads[a];
    let (ddx, ddy) = (px - cache.ref_xy[0], py - cache.ref_xy[1]);
    if !cache.valid || ddx * ddx + ddy * ddy > ROAD_CACHE_MARGIN_M * ROAD_CACHE_MARGIN_M {
        refresh_road_cache(cache, map, px, py);
    }
    let keys = &mut scratch.keys;
    // Branch-free compaction into a buffer at least as long as the cache.
    if keys.len() < cache.cx.len() {
        keys.resize(cache.cx.len(), 0);
    }
    let mut m = 0;
    for (ci, (&sx, &sy)) in cache.cx.iter().zip(&cache.cy).enumerate() {
        let (dx, dy) = (sx - px, sy - py);
        let d2 = dx * dx + dy * dy;
        keys[m] = key(d2, ci as u32);
        m += (d2 <= r2) as usize;
    }
    let keys = &mut keys[..m];
    let nr = select_nearest(keys, layout.num_roads);
    let base = layout.road_offset();
    let rd = ObsLayout::ROAD_DIM;
    for (s, &k) in keys[..nr].iter().enumerate() {
        let cs = &cache.segs[(k & 0xFFFF_FFFF) as usize];
        let slot = &mut out[base + s * rd..base + (s + 1) * rd];
        let (rx, ry) = to_ego(cs.cx - px, cs.cy - py);
        // Segment direction in the ego frame.
        let (c, sg) = (cs.cos * cs_h + cs.sin * sn, -cs.cos * sn + cs.sin * cs_h);
        slot[0] = rx * inv_r;
        slot[1] = ry * inv_r;
        slot[2] = cs.half_len * INV_SEG;
        slot[3] = crate::map::EDGE_HALF_WIDTH_M * INV_SEG;
        slot[4] = c;
        slot[5] = sg;
        slot[6..6 + RoadType::COUNT].fill(0.0);
        slot[6 + cs.kind as usize] = 1.0;
    }
    out[base + nr * rd..base + layout.num_roads * rd].fill(0.0);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use crate::perturb::{Perturbation, apply};
    use crate::rng::Rng;
    use crate::testkit::sample_inits;

    /// The road-candidate cache changes nothing: a persistent scratch and a fresh one per step
    /// give bit-identical observations along random rollouts.
    #[test]
    fn cached_observation_equals_uncached() {
        let layout = ObsLayout::DEFAULT;
        for init in sample_inits() {
            let mut w = World::new(SimConfig::default(), &apply(&init.scene, &Perturbation::ZERO).unwrap());
            let mut persistent = ObsScratch::default();
            let (mut a, mut b) = (vec![0.0; layout.dim()], vec![0.0; layout.dim()]);
            let mut rng = Rng::new(3);
            while !w.is_over() {
                write_obs(&w, 0, &layout, &mut a, &mut persistent);
                write_obs(&w, 0, &layout, &mut b, &mut ObsScratch::default());
                assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "step {}", w.step_idx);
                w.step(&[rng.below(91) as u16]);
            }
        }
    }

    #[test]
    fn observation_is_ego_centric() {
        // Ego at the origin heading +x; lead 30 m ahead: partner slot 0 has rel_x = 30/50.
        let scene = crate::testkit::compile(&crate::testkit::straight_road(
            &[crate::testkit::Car::at(0.0, 0.0, 10.0), crate::testkit::Car::at(30.0, 0.0, 10.0)],
            5.5,
        ));
        let w = World::new(SimConfig::default(), &apply(&scene, &Perturbation::ZERO).unwrap());
        let layout = ObsLayout::DEFAULT;
        let mut out = vec![0.0; layout.dim()];
        write_obs(&w, 0, &layout, &mut out, &mut ObsScratch::default());
        assert!((out[0] - 10.0 / 30.0).abs() < 1e-6);
        let p = layout.partner_offset();
        assert!((out[p] - 0.6).abs() < 1e-5 && out[p + 1].abs() < 1e-5, "{:?}", &out[p..p + 10]);
        assert_eq!(out[p + 2], 1.0); // cos Δψ
        assert_eq!(out[p + 8], 1.0); // is_vehicle
        assert!(out[p + 10..p + 160].iter().all(|&v| v == 0.0), "one partner only");
        // Goal: the log's last position, 80 m ahead of the start (step 10 → 90 at 10 m/s).
        assert!((out[3] - 80.0 / 50.0).abs() < 1e-4, "{}", out[3]);
        let r = layout.road_offset();
        assert!(out[r..].chunks(13).filter(|s| s.iter().any(|&v| v != 0.0)).all(|s| s[6..].iter().sum::<f32>() == 1.0));
    }
}
