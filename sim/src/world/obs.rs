//! Ego-centric observation per [`ObsLayout`] (ARCHITECTURE §4).
//!
//! x points along the agent's heading; positions are divided by the 50 m radius. Partner slots
//! hold the P nearest present objects within 50 m, road slots the R nearest road segments by
//! centre distance (found through the map's segment grid), ties broken by index. Partner slots
//! are in an unspecified but deterministic order, road slots in the map's grid order (the
//! policy max-pools over them); the rest are zero.
//!
//! Road segments come from a per-agent cache (see [`ROAD_CACHE_MARGIN_M`]) that holds every
//! segment that can be among the R nearest while the agent stays within the margin of where it
//! was built, so the observation is the same as without it, bit for bit. The R-th nearest
//! distance moves by at most the distance travelled, so each step first brackets it around the
//! last step's and sorts only the few candidates inside the bracket.

use super::env::{EPISODE_STEPS, World};
use crate::config::ObsLayout;
use crate::scene::{ObjectType, RoadType};

/// Speed normaliser (m/s).
pub const SPEED_NORM: f32 = 30.0;
/// Length and width normalisers (m).
pub const LENGTH_NORM: f32 = 10.0;
pub const WIDTH_NORM: f32 = 5.0;

/// Road candidates are cached around a reference point and refreshed once the agent is this
/// far from it. The cache holds every segment within d_R + 2·margin of the reference (or a
/// little more), where d_R is the R-th nearest distance there (at most 50 m + margin): any
/// segment that can be among the R nearest within 50 m of a point within the margin is then in
/// the cache.
pub const ROAD_CACHE_MARGIN_M: f32 = 7.0;

/// The radius of a road cache gathered with nothing known: every segment that can be among
/// the R nearest within 50 m of a point within the margin.
pub const FULL_GATHER_RADIUS_M: f32 = ObsLayout::RADIUS_M + ROAD_CACHE_MARGIN_M;

/// A cached road segment beside its centre: direction, scaled half length, index and type (the
/// map's [`crate::map::SegmentRecord`] less the centre, which the cache keeps in columns).
#[derive(Clone, Copy, Debug, Default)]
struct CachedSegment {
    cos: f32,
    sin: f32,
    /// Half length over [`crate::map::MAX_SEGMENT_LEN_M`] (the slot's feature).
    half_len_n: f32,
    id_kind: u32,
}

impl CachedSegment {
    #[inline]
    fn of(r: &crate::map::SegmentRecord) -> CachedSegment {
        CachedSegment { cos: r.cos, sin: r.sin, half_len_n: r.half_len * INV_SEG, id_kind: r.id_kind }
    }
    #[inline]
    fn id(&self) -> u32 {
        crate::map::SegmentRecord::id_of(self.id_kind)
    }
    #[inline]
    fn kind(&self) -> usize {
        crate::map::SegmentRecord::kind_of(self.id_kind)
    }
}

const INV_SEG: f32 = 1.0 / crate::map::MAX_SEGMENT_LEN_M;

/// Cached road-segment candidates of one agent, in grid order.
#[derive(Clone, Debug, Default)]
struct RoadCache {
    ref_xy: [f32; 2],
    valid: bool,
    /// The R the cache was built for.
    num_roads: usize,
    /// Centres in columns, so that the per-step distance passes vectorize; the rest of each
    /// segment in `segs` (24 bytes a segment in all: the caches of every env are read each step
    /// and do not all fit in L2, so bytes per env count).
    cx: Vec<f32>,
    cy: Vec<f32>,
    segs: Vec<CachedSegment>,
    /// Where the agent was at its last observation and the R-th nearest distance then (NaN
    /// when it had at most R segments within 50 m, or is unknown): the start of this step's
    /// bracket.
    last_xy: [f32; 2],
    last_cut: f32,
}

impl RoadCache {
    fn len(&self) -> usize {
        self.segs.len()
    }

    fn clear(&mut self) {
        self.cx.clear();
        self.cy.clear();
        self.segs.clear();
    }

    #[inline]
    fn push(&mut self, r: &crate::map::SegmentRecord) {
        self.cx.push(r.cx);
        self.cy.push(r.cy);
        self.segs.push(CachedSegment::of(r));
    }

    /// Keep the segments whose centre lies within `radius` of (px, py), in order.
    fn retain_within(&mut self, px: f32, py: f32, radius: f32) {
        let r2 = radius * radius;
        let mut m = 0;
        for i in 0..self.len() {
            let (dx, dy) = (self.cx[i] - px, self.cy[i] - py);
            if dx * dx + dy * dy <= r2 {
                self.cx[m] = self.cx[i];
                self.cy[m] = self.cy[i];
                self.segs[m] = self.segs[i];
                m += 1;
            }
        }
        self.cx.truncate(m);
        self.cy.truncate(m);
        self.segs.truncate(m);
    }
}

/// Reused buffers of one env slot: candidate keys and per-agent road caches. Call
/// [`ObsScratch::invalidate`] when the env resets.
#[derive(Clone, Debug, Default)]
pub struct ObsScratch {
    keys: Vec<u64>,
    d2: Vec<f32>,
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
        self.d2.reserve(num_segments.saturating_sub(self.d2.len()));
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
        c.last_cut = f32::NAN;
        c.cx.reserve(n.saturating_sub(c.cx.len()));
        c.cy.reserve(n.saturating_sub(c.cy.len()));
        c.segs.reserve(n.saturating_sub(c.segs.len()));
    }

    /// Load the road caches of the agents not `done` (see [`World::touch_next_step`]).
    pub fn touch(&self, done: &[bool]) -> u32 {
        let mut acc = 0u32;
        for (c, _) in self.roads.iter().zip(done).filter(|(_, d)| !**d) {
            // One load per 64-byte line.
            for v in c.cx.chunks(16).chain(c.cy.chunks(16)) {
                acc = acc.wrapping_add(v[0].to_bits());
            }
            for v in c.segs.chunks(4) {
                acc = acc.wrapping_add(v[0].id_kind);
            }
        }
        acc
    }

    /// Forget cached road candidates (a new episode or scene).
    pub fn invalidate(&mut self) {
        for c in &mut self.roads {
            c.valid = false;
            c.last_cut = f32::NAN;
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

/// Candidates whose keys are selected on the stack; larger sets use the env's buffer.
const STACK_KEYS: usize = 512;
/// Most candidates inside a step's bracket (more: a full selection instead).
const BAND: usize = 64;
/// Most road slots listed on the stack before they are written (more: written as found).
const SURE: usize = 256;
/// Caches of up to this many segments keep their per-step distances on the stack (larger ones
/// in the env's buffer).
const STACK_D2: usize = 256;

/// Gather the road segments around (px, py) for `num_roads` slots (see [`ROAD_CACHE_MARGIN_M`]).
///
/// When the agent's last R-th nearest distance d is known, from a point `moved` away, the R-th
/// nearest distance here is at most d + moved, so the disc of radius d + moved + 2·margin holds
/// everything the cache must. Otherwise gather the full 50 m + margin and cut it down to the
/// R-th nearest distance here + 2·margin.
fn refresh_road_cache(
    c: &mut RoadCache,
    map: &crate::map::RoadMap,
    px: f32,
    py: f32,
    num_roads: usize,
    spill: &mut Vec<u64>,
) {
    // 2^29 segments is far beyond any map (a JSON file of tens of GB); the tie-break index
    // would wrap past it.
    assert!(
        map.segments.len() <= crate::map::SegmentRecord::MAX_SEGMENTS,
        "{} road segments: too many",
        map.segments.len()
    );
    let margin = ROAD_CACHE_MARGIN_M;
    let full = FULL_GATHER_RADIUS_M;
    let known = c.valid && c.num_roads == num_roads && num_roads > 0 && c.last_cut.is_finite();
    if known {
        let moved = (px - c.last_xy[0]).hypot(py - c.last_xy[1]);
        // 0.01 m of slack for rounding, as in the bracket.
        gather_segments(c, map, px, py, (c.last_cut + moved + 2.0 * margin + 0.01).min(full));
    } else {
        gather_segments(c, map, px, py, full);
        if num_roads > 0 && c.len() >= num_roads {
            // The env's buffer (a refresh is rare; a stack array would be zeroed each time).
            let keys = grown(spill, c.len());
            for (i, k) in keys.iter_mut().enumerate() {
                let (dx, dy) = (c.cx[i] - px, c.cy[i] - py);
                *k = key(dx * dx + dy * dy, c.segs[i].id());
            }
            let (_, &mut cut, _) = keys.select_nth_unstable(num_roads - 1);
            let keep = f32::from_bits((cut >> 32) as u32).sqrt() + 2.0 * margin;
            if keep < full {
                c.retain_within(px, py, keep);
            }
        }
    }
    c.ref_xy = [px, py];
    c.num_roads = num_roads;
    c.valid = true;
}

/// Every road segment whose centre lies within `radius` of (px, py), in grid order.
fn gather_segments(c: &mut RoadCache, map: &crate::map::RoadMap, px: f32, py: f32, radius: f32) {
    let r2 = radius * radius;
    c.clear();
    for span in map.segment_grid.row_spans(px, py, radius) {
        for r in &map.segment_grid_records[span] {
            let (dx, dy) = (r.cx - px, r.cy - py);
            if dx * dx + dy * dy <= r2 {
                c.push(r);
            }
        }
    }
}

/// The first `n` of a stack buffer, or of `spill` (grown to fit) when it is too short.
#[inline]
fn key_buffer<'a>(stack: &'a mut [u64; STACK_KEYS], spill: &'a mut Vec<u64>, n: usize) -> &'a mut [u64] {
    if n <= STACK_KEYS { &mut stack[..n] } else { grown(spill, n) }
}

/// The first `n` of `spill`, grown to fit.
#[inline]
fn grown<T: Copy + Default>(spill: &mut Vec<T>, n: usize) -> &mut [T] {
    if spill.len() < n {
        spill.resize(n, T::default());
    }
    &mut spill[..n]
}

/// An agent's position and heading (cos, sin), for moving things into its frame.
struct EgoFrame {
    px: f32,
    py: f32,
    cos: f32,
    sin: f32,
}

const _: () = assert!(6 + RoadType::COUNT == ObsLayout::ROAD_DIM, "road slot: 6 features, then the one-hot type");

/// One road slot: relative position, half length, half width, direction, one-hot type, of
/// cached segment `i`.
#[inline(always)]
fn write_road_slot(slot: &mut [f32], c: &RoadCache, i: usize, f: &EgoFrame) {
    let inv_r = 1.0 / ObsLayout::RADIUS_M;
    let slot: &mut [f32; ObsLayout::ROAD_DIM] = slot.try_into().expect("a road slot is ROAD_DIM floats");
    let cs = &c.segs[i];
    let (dx, dy) = (c.cx[i] - f.px, c.cy[i] - f.py);
    // Position and segment direction in the ego frame.
    let (rx, ry) = (dx * f.cos + dy * f.sin, -dx * f.sin + dy * f.cos);
    let (co, sg) = (cs.cos * f.cos + cs.sin * f.sin, -cs.cos * f.sin + cs.sin * f.cos);
    *slot = [0.0; ObsLayout::ROAD_DIM];
    slot[0] = rx * inv_r;
    slot[1] = ry * inv_r;
    slot[2] = cs.half_len_n;
    slot[3] = crate::map::EDGE_HALF_WIDTH_M * INV_SEG;
    slot[4] = co;
    slot[5] = sg;
    slot[6 + cs.kind()] = 1.0;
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

    let (gx, gy) = to_ego(w.goal[a][0] - px, w.goal[a][1] - py);
    const INV_SPEED: f32 = 1.0 / SPEED_NORM;
    const INV_LENGTH: f32 = 1.0 / LENGTH_NORM;
    const INV_WIDTH: f32 = 1.0 / WIDTH_NORM;
    out[0] = w.speed[j] * INV_SPEED;
    out[1] = o.length[j] * INV_LENGTH;
    out[2] = o.width[j] * INV_WIDTH;
    out[3] = gx * inv_r;
    out[4] = gy * inv_r;
    // The share of the episode left: the goal counts only if reached in time, so without it
    // the state is not Markov (Pardo et al. 2018, "Time Limits in Reinforcement Learning").
    out[5] = EPISODE_STEPS.saturating_sub(w.step_idx) as f32 / EPISODE_STEPS as f32;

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
    let rn = layout.num_roads;
    if rn == 0 {
        return;
    }
    let cache = &mut scratch.roads[a];
    let (ddx, ddy) = (px - cache.ref_xy[0], py - cache.ref_xy[1]);
    if !cache.valid || cache.num_roads != rn || ddx * ddx + ddy * ddy > ROAD_CACHE_MARGIN_M * ROAD_CACHE_MARGIN_M {
        refresh_road_cache(cache, map, px, py, rn, &mut scratch.keys);
    }
    // The R nearest within 50 m by key (everything within 50 m when there are at most R).
    // First try the bracket around the last step's R-th nearest distance: what lies below it
    // is surely in, and only the few inside it need sorting.
    let bracket = cache.last_cut.is_finite();
    let (lo2, hi2) = if bracket {
        let moved = (px - cache.last_xy[0]).hypot(py - cache.last_xy[1]);
        let lo = (cache.last_cut - moved - 0.01).max(0.0);
        let hi = cache.last_cut + moved + 0.01;
        (lo * lo, (hi * hi).min(r2))
    } else {
        (-1.0, -1.0)
    };
    // Distances², and counts within 50 m, surely in (below the bracket) and inside the
    // bracket: a pass that vectorizes.
    let n = cache.len();
    let mut stack_d2 = [0f32; STACK_D2];
    let d2s: &mut [f32] = if n <= STACK_D2 { &mut stack_d2[..n] } else { grown(&mut scratch.d2, n) };
    let (mut within, mut ns, mut nb) = (0u32, 0u32, 0u32);
    for ((d, &x), &y) in d2s.iter_mut().zip(&cache.cx).zip(&cache.cy) {
        let (dx, dy) = (x - px, y - py);
        let d2 = dx * dx + dy * dy;
        *d = d2;
        within += (d2 <= r2) as u32;
        ns += (d2 < lo2) as u32;
        nb += (d2 >= lo2 && d2 <= hi2) as u32;
    }
    let d2s = &*d2s;
    let (within, ns, nb) = (within as usize, ns as usize, nb as usize);
    // The cut key, and whether no other segment lies at exactly its distance (then the
    // distance alone decides).
    let (cut, untied) = if within <= rn {
        (key(r2, u32::MAX), true)
    } else if bracket && nb <= BAND && ns < rn && ns + nb >= rn && n <= u16::MAX as usize {
        // The cut lies in the bracket: the (R − sure)-th smallest key inside it. Only keys in
        // the bracket can share its distance. Its members are listed branch-free (which ones
        // are in is unpredictable; the last entry absorbs the writes after the last member).
        let mut members = [0u16; BAND + 1];
        let mut k = 0;
        for (i, &d2) in d2s.iter().enumerate() {
            members[k.min(BAND)] = i as u16;
            k += ((d2 >= lo2) & (d2 <= hi2)) as usize;
        }
        let mut band = [0u64; BAND];
        for (b, &i) in band.iter_mut().zip(&members[..nb]) {
            *b = key(d2s[i as usize], cache.segs[i as usize].id());
        }
        let band = &mut band[..nb];
        band.sort_unstable();
        let c = rn - ns - 1;
        let same = |k: Option<&u64>| k.is_some_and(|k| k >> 32 == band[c] >> 32);
        (band[c], !same(c.checked_sub(1).and_then(|p| band.get(p))) && !same(band.get(c + 1)))
    } else {
        // No usable bracket: select among every candidate within 50 m.
        let mut stack = [0u64; STACK_KEYS];
        let keys = key_buffer(&mut stack, &mut scratch.keys, n);
        let mut m = 0;
        for (i, &d2) in d2s.iter().enumerate() {
            keys[m] = key(d2, cache.segs[i].id());
            m += (d2 <= r2) as usize;
        }
        let (_, &mut cut, _) = keys[..m].select_nth_unstable(rn - 1);
        (cut, false)
    };
    // Emit the selected (key ≤ cut, which implies within 50 m) in cache order: listed
    // branch-free first (which ones are in is unpredictable), then written.
    let base = layout.road_offset();
    let rd = ObsLayout::ROAD_DIM;
    let frame = EgoFrame { px, py, cos: cs_h, sin: sn };
    let cut_d2 = f32::from_bits((cut >> 32) as u32);
    let selected = |i: usize, d2: f32| if untied { d2 <= cut_d2 } else { key(d2, cache.segs[i].id()) <= cut };
    let mut s = 0;
    if rn <= SURE && n <= u16::MAX as usize {
        // One entry of room past SURE absorbs the writes after the last selected one.
        let mut list = [0u16; SURE + 1];
        if untied {
            for (i, &d2) in d2s.iter().enumerate() {
                list[s.min(SURE)] = i as u16;
                s += (d2 <= cut_d2) as usize;
            }
        } else {
            for (i, &d2) in d2s.iter().enumerate() {
                list[s.min(SURE)] = i as u16;
                s += selected(i, d2) as usize;
            }
        }
        for (slot, &i) in out[base..base + s * rd].chunks_exact_mut(rd).zip(&list[..s]) {
            write_road_slot(slot, cache, i as usize, &frame);
        }
    } else {
        for (i, &d2) in d2s.iter().enumerate() {
            if selected(i, d2) {
                write_road_slot(&mut out[base + s * rd..base + (s + 1) * rd], cache, i, &frame);
                s += 1;
            }
        }
    }
    let cut = (within > rn).then_some(cut);
    cache.last_xy = [px, py];
    cache.last_cut = cut.map_or(f32::NAN, |c| f32::from_bits((c >> 32) as u32).sqrt());
    debug_assert!(s <= rn);
    out[base + s * rd..base + rn * rd].fill(0.0);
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

    /// Check that agent 0's road slots in `out` hold exactly the R nearest segments within 50 m by
    /// (distance, index), found by brute force over the whole map. Returns whether more than R
    /// lay within 50 m, and whether another segment lay at exactly the R-th one's distance.
    fn check_road_slots(w: &World, layout: &ObsLayout, out: &[f32]) -> (bool, bool) {
        let rd = ObsLayout::ROAD_DIM;
        let j = w.agents[0] as usize;
        let (px, py) = (w.x[j], w.y[j]);
        let seg = &w.scene.map.segments;
        let r2 = ObsLayout::RADIUS_M * ObsLayout::RADIUS_M;
        let mut keys: Vec<u64> = (0..seg.len())
            .filter_map(|i| {
                let (dx, dy) = (seg.cx[i] - px, seg.cy[i] - py);
                let d2 = dx * dx + dy * dy;
                (d2 <= r2).then(|| key(d2, i as u32))
            })
            .collect();
        keys.sort_unstable();
        let rn = layout.num_roads;
        let full = keys.len() > rn;
        let tied =
            full && (keys[rn] >> 32 == keys[rn - 1] >> 32 || (rn > 1 && keys[rn - 2] >> 32 == keys[rn - 1] >> 32));
        keys.truncate(rn);
        // The slots' (relative x, relative y) bits, as a set, against the brute force's.
        let (sn, cs) = w.heading[j].sin_cos();
        let inv_r = 1.0 / ObsLayout::RADIUS_M;
        let mut want: Vec<(u32, u32)> = keys
            .iter()
            .map(|&k| {
                let i = (k & 0xFFFF_FFFF) as usize;
                let (dx, dy) = (seg.cx[i] - px, seg.cy[i] - py);
                (((dx * cs + dy * sn) * inv_r).to_bits(), ((-dx * sn + dy * cs) * inv_r).to_bits())
            })
            .collect();
        let base = layout.road_offset();
        let mut got: Vec<(u32, u32)> =
            (0..keys.len()).map(|s| (out[base + s * rd].to_bits(), out[base + s * rd + 1].to_bits())).collect();
        assert!(out[base + keys.len() * rd..].iter().all(|&v| v == 0.0), "unused road slots are zero");
        want.sort_unstable();
        got.sort_unstable();
        assert_eq!(got, want, "step {}", w.step_idx);
        (full, tied)
    }

    /// Road slots hold exactly the R nearest segments within 50 m by (distance, index), found by
    /// brute force over the whole map, along random rollouts on generated scenes of every
    /// family (where more than R lie within 50 m, so the bracket and the full selection both
    /// run) and the real ones.
    #[test]
    fn road_slots_are_the_nearest_segments() {
        let layout = ObsLayout::DEFAULT;
        let mut inits = sample_inits();
        let source = crate::source::SceneSource::parse("gen:*@0..4").unwrap();
        for k in 0..source.len() {
            inits.push(apply(&source.get(k).unwrap(), &Perturbation::ZERO).unwrap());
        }
        let (mut full, mut steps) = (0, 0);
        for init in inits {
            let mut w = World::new(SimConfig::default(), &init);
            let mut scratch = ObsScratch::default();
            let mut out = vec![0.0; layout.dim()];
            let mut rng = Rng::new(9);
            while !w.is_over() {
                write_obs(&w, 0, &layout, &mut out, &mut scratch);
                full += check_road_slots(&w, &layout, &out).0 as usize;
                steps += 1;
                w.step(&[rng.below(91) as u16]);
            }
        }
        assert!(full > steps / 2, "{full} of {steps} observations had more than R segments within 50 m");
    }

    /// Segments at exactly the R-th nearest distance are taken by index: an ego driving along the
    /// axis of a road whose lines mirror each other, so that the cut falls on a mirrored pair.
    #[test]
    fn road_slot_distance_ties_go_by_index() {
        let mut file = crate::testkit::straight_road(&[crate::testkit::Car::at(0.0, 0.0, 8.0)], 5.5);
        for (k, y) in [3.5, -3.5, 7.0, -7.0, 11.0, -11.0].into_iter().enumerate() {
            let mut line = file.roads[2].clone();
            line.kind = "road_line".into();
            line.id = Some(10 + k as i64);
            line.map_element_id = line.id;
            for p in &mut line.geometry {
                p.y = y;
            }
            file.roads.push(line);
        }
        let init = apply(&crate::testkit::compile(&file), &Perturbation::ZERO).unwrap();
        let layout = ObsLayout::DEFAULT;
        let mut w = World::new(SimConfig::default(), &init);
        let mut scratch = ObsScratch::default();
        let mut out = vec![0.0; layout.dim()];
        let straight = crate::world::dynamics::encode_action(0.0, 0.0);
        let (mut tied, mut steps) = (0, 0);
        while !w.is_over() {
            write_obs(&w, 0, &layout, &mut out, &mut scratch);
            let (full, t) = check_road_slots(&w, &layout, &out);
            assert!(full, "step {}: more than R segments lie within 50 m", w.step_idx);
            tied += t as usize;
            steps += 1;
            w.step(&[straight]);
        }
        assert!(tied > steps / 2, "the cut fell on a tie at {tied} of {steps} steps");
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
        // The whole episode is left at the start; 3/4 of it after 20 of 80 steps.
        assert_eq!(out[5], 1.0);
        let mut w = w;
        for _ in 0..20 {
            w.step(&[crate::world::dynamics::encode_action(0.0, 0.0)]);
        }
        write_obs(&w, 0, &layout, &mut out, &mut ObsScratch::default());
        assert_eq!(out[5], 0.75);
        let r = layout.road_offset();
        assert!(out[r..].chunks(13).filter(|s| s.iter().any(|&v| v != 0.0)).all(|s| s[6..].iter().sum::<f32>() == 1.0));
    }
}
