//! Collision queries (parry2d OBB tests after a grid broadphase).
//!
//! Static: the ego box against road-edge segments through the map's edge grid. Dynamic: a
//! spatial hash grid over the objects present at a step ([`DynamicGrid`]), rebuilt each step
//! into reused buffers, then exact parry2d box–box tests.

use crate::map::{CELL_M, RoadMap};
use crate::math::{Obb, obb_segment_distance};

/// Does the box touch any road-edge segment?
pub fn touches_edge(map: &RoadMap, obb: &Obb) -> bool {
    let r = obb.radius();
    let g = &map.edge_grid;
    let (x0, y0, x1, y1) = g.cell_range(&[obb.cx - r, obb.cy - r, obb.cx + r, obb.cy + r]);
    for cy in y0..=y1 {
        for cx in x0..=x1 {
            for &e in g.cell(cx, cy) {
                let (a, b) = map.edges[e as usize];
                // Bounding-circle reject before the exact parry2d test.
                if crate::math::point_segment_distance([obb.cx, obb.cy], a, b) > r {
                    continue;
                }
                if obb.intersects_segment(a, b) {
                    return true;
                }
            }
        }
    }
    false
}

/// A point with no lane centreline within this distance is outside the drivable area.
const LANE_MAX_DISTANCE_M: f32 = 80.0;
/// Half sides (m) of the search squares for the nearest lane centreline in [`outside_drivable`];
/// the last one is exact up to [`LANE_MAX_DISTANCE_M`].
const LANE_SEARCH_RADII_M: [f32; 4] = [10.0, 20.0, 40.0, LANE_MAX_DISTANCE_M + 0.5 * crate::map::MAX_SEGMENT_LEN_M];

/// Is the point outside the drivable area? Our maps carry road edges and lane centrelines but
/// no drivable polygons, so a point is outside when the straight line from it to the nearest
/// point of a lane centreline crosses a road edge, or when no lane centreline lies within 80 m.
/// The search runs over the lane-only grid in growing squares.
/// A map without lane centrelines has no inside to tell from: no point is outside then.
pub fn outside_drivable(map: &RoadMap, p: [f32; 2]) -> bool {
    if map.lane_grid_ends.is_empty() {
        return false;
    }
    match nearest_lane_point(map, p) {
        Some((d2, q)) => beyond_nearest_lane(map, p, d2, q),
        None => true,
    }
}

/// The nearest lane-centreline point to `p` and its squared distance, exact up to
/// [`LANE_MAX_DISTANCE_M`] (`None`: no lane centreline that near).
fn nearest_lane_point(map: &RoadMap, p: [f32; 2]) -> Option<(f32, [f32; 2])> {
    let g = &map.lane_grid;
    // Nearest lane-centreline point, over the lane-only grid. Segments are binned by centre and
    // are at most MAX_SEGMENT_LEN_M long, so a search square of half side r is exact once the
    // best distance is within r − MAX_SEGMENT_LEN_M / 2.
    let mut best: Option<(f32, [f32; 2])> = None;
    let ends = &map.lane_grid_ends;
    // Each square scans only the cells the last one did not.
    let mut done: Option<(usize, usize, usize, usize)> = None;
    for r in LANE_SEARCH_RADII_M {
        let (x0, y0, x1, y1) = g.cell_range(&[p[0] - r, p[1] - r, p[0] + r, p[1] + r]);
        for cy in y0..=y1 {
            // Cells x0..=x1 of a row are contiguous in the compressed-row layout.
            let row = cy * g.nx;
            let cells = |a: usize, b: usize| (g.start[row + a] as usize, g.start[row + b + 1] as usize);
            match done {
                Some((dx0, dy0, dx1, dy1)) if (dy0..=dy1).contains(&cy) => {
                    if x0 < dx0 {
                        let (lo, hi) = cells(x0, dx0 - 1);
                        nearest_on(&ends[lo..hi], p, &mut best);
                    }
                    if dx1 < x1 {
                        let (lo, hi) = cells(dx1 + 1, x1);
                        nearest_on(&ends[lo..hi], p, &mut best);
                    }
                }
                _ => {
                    let (lo, hi) = cells(x0, x1);
                    nearest_on(&ends[lo..hi], p, &mut best);
                }
            }
        }
        done = Some((x0, y0, x1, y1));
        let reach = r - 0.5 * crate::map::MAX_SEGMENT_LEN_M;
        if best.is_some_and(|(d2, _)| d2 <= reach * reach) {
            break;
        }
    }
    best
}

/// Does the sight line p–q cross a road edge?
fn sight_line_crosses_edge(map: &RoadMap, p: [f32; 2], q: [f32; 2]) -> bool {
    let e = &map.edge_grid;
    let (x0, y0, x1, y1) = e.cell_range(&[p[0].min(q[0]), p[1].min(q[1]), p[0].max(q[0]), p[1].max(q[1])]);
    for cy in y0..=y1 {
        for cx in x0..=x1 {
            for &k in e.cell(cx, cy) {
                let (a, b) = map.edges[k as usize];
                if segments_cross(p, q, a, b) {
                    return true;
                }
            }
        }
    }
    false
}

/// Fold the lane segments `ends` into the nearest point to `p` so far (first minimum wins).
#[inline]
fn nearest_on(ends: &[[f32; 4]], p: [f32; 2], best: &mut Option<(f32, [f32; 2])>) {
    for &[ax, ay, bx, by] in ends {
        let q = closest_point_on_segment(p, [ax, ay], [bx, by]);
        let d2 = (q[0] - p[0]) * (q[0] - p[0]) + (q[1] - p[1]) * (q[1] - p[1]);
        if best.is_none_or(|(bd2, _)| d2 < bd2) {
            *best = Some((d2, q));
        }
    }
}

/// Lane-centreline segments around where an agent was, so that an agent that stays off-road
/// need not search the lane grid every step (see [`outside_drivable_cached`]). Or, for an agent
/// far from every lane, how far it can go before a lane can come within
/// [`LANE_MAX_DISTANCE_M`].
#[derive(Clone, Debug, Default)]
pub struct LaneCache {
    ref_xy: [f32; 2],
    /// Every lane segment within this distance of `ref_xy` is in `ends`.
    radius: f32,
    valid: bool,
    /// Segment ends `[ax, ay, bx, by]`, in lane-grid order.
    ends: Vec<[f32; 4]>,
    /// When positive (and `valid` is false): no lane point lies within
    /// `LANE_MAX_DISTANCE_M + far_slack` of `ref_xy`, so any point less than `far_slack` from
    /// it is outside the drivable area.
    far_slack: f32,
}

/// Most segments a [`LaneCache`] holds (its room is reserved up front, so stepping never
/// allocates); where more lie near, the agent gets the full search.
pub const LANE_CACHE_CAPACITY: usize = 128;
/// A cache serves this much travel away from where it was gathered.
const LANE_CACHE_TRAVEL_M: f32 = 5.0;
/// An agent found farther than [`LANE_MAX_DISTANCE_M`] from every lane has the square of this
/// much more half side searched too, so that it is known to stay outside for up to this much
/// travel.
const FAR_SLACK_M: f32 = 20.0;

impl LaneCache {
    /// An empty cache with its room reserved.
    pub fn with_capacity() -> LaneCache {
        LaneCache { ends: Vec::with_capacity(LANE_CACHE_CAPACITY), ..LaneCache::default() }
    }

    /// Forget the gathered segments (a new episode or map).
    pub fn invalidate(&mut self) {
        self.valid = false;
        self.far_slack = 0.0;
    }
}

/// [`outside_drivable`] through a per-agent [`LaneCache`]: the same answer (up to exact ties
/// between two nearest lane points) from the few segments near the agent.
///
/// The cache holds every lane segment within r of its centre c. For the agent at p, the best
/// cached distance d_c bounds the true nearest distance d* from above, and the true nearest
/// segment lies within d* + |p − c| ≤ d_c + |p − c| of c: once that is within r, it is cached
/// and d_c = d*. Gathered with r = d(c) + 2·travel, the cache answers for `travel` metres.
/// When it no longer answers, d_c still bounds d*, so the segments within d_c + 2·travel of p
/// hold the nearest one: they are gathered straight away, without searching for it first.
///
/// An agent with no lane within 80 m + s of c is outside anywhere less than s from c: then
/// the cache keeps only that.
pub fn outside_drivable_cached(map: &RoadMap, p: [f32; 2], cache: &mut LaneCache) -> bool {
    if map.lane_grid_ends.is_empty() {
        return false;
    }
    let travel = (p[0] - cache.ref_xy[0]).hypot(p[1] - cache.ref_xy[1]);
    // A millimetre of slack for the rounding of the distances, here and below.
    if !cache.valid && travel + 1e-3 < cache.far_slack {
        return true;
    }
    let mut bound = None;
    if cache.valid {
        let mut best = None;
        nearest_on(&cache.ends, p, &mut best);
        if let Some((d2, q)) = best {
            if d2.sqrt() + travel + 1e-3 <= cache.radius {
                return beyond_nearest_lane(map, p, d2, q);
            }
            bound = Some(d2.sqrt());
        }
    }
    cache.valid = false;
    cache.far_slack = 0.0;
    if let Some(b) = bound.filter(|&b| b <= LANE_MAX_DISTANCE_M) {
        gather_lanes(map, p, b + 2.0 * LANE_CACHE_TRAVEL_M, cache);
        let mut best = None;
        if cache.valid {
            // The nearest lane point is within b of p, so it is gathered.
            nearest_on(&cache.ends, p, &mut best);
        }
        if let Some((d2, q)) = best {
            return beyond_nearest_lane(map, p, d2, q);
        }
        cache.valid = false;
    }
    let best = nearest_lane_point(map, p);
    let Some((d2, q)) = best.filter(|&(d2, _)| d2 <= LANE_MAX_DISTANCE_M * LANE_MAX_DISTANCE_M) else {
        // Nothing within 80 m: find out for how much travel that holds.
        let free = lane_free_radius(map, p, LANE_MAX_DISTANCE_M + FAR_SLACK_M);
        cache.ref_xy = p;
        cache.far_slack = free - LANE_MAX_DISTANCE_M;
        return true;
    };
    gather_lanes(map, p, d2.sqrt() + 2.0 * LANE_CACHE_TRAVEL_M, cache);
    beyond_nearest_lane(map, p, d2, q)
}

/// A radius, at most `upto`, within which no lane-centreline point lies around `p`.
fn lane_free_radius(map: &RoadMap, p: [f32; 2], upto: f32) -> f32 {
    // Segments are binned by centre and at most MAX_SEGMENT_LEN_M long: the cells within
    // `upto` + half that of p hold every segment that comes within `upto`.
    let reach = upto + 0.5 * crate::map::MAX_SEGMENT_LEN_M;
    let mut best = None;
    for span in map.lane_grid.row_spans(p[0], p[1], reach) {
        nearest_on(&map.lane_grid_ends[span], p, &mut best);
    }
    best.map_or(upto, |(d2, _): (f32, _)| d2.sqrt().min(upto))
}

/// The drivable-area answer for `p` given its nearest lane point `q` at squared distance `d2`:
/// too far from any lane, or a road edge between.
#[inline]
fn beyond_nearest_lane(map: &RoadMap, p: [f32; 2], d2: f32, q: [f32; 2]) -> bool {
    d2 > LANE_MAX_DISTANCE_M * LANE_MAX_DISTANCE_M || sight_line_crosses_edge(map, p, q)
}

/// Fill `cache` with the lane segments within `radius` of `p` (it stays invalid if they do not
/// fit).
fn gather_lanes(map: &RoadMap, p: [f32; 2], radius: f32, cache: &mut LaneCache) {
    cache.ends.clear();
    // Segments are binned by centre and at most MAX_SEGMENT_LEN_M long.
    let reach = radius + 0.5 * crate::map::MAX_SEGMENT_LEN_M;
    let r2 = radius * radius;
    for span in map.lane_grid.row_spans(p[0], p[1], reach) {
        for &e in &map.lane_grid_ends[span] {
            let q = closest_point_on_segment(p, [e[0], e[1]], [e[2], e[3]]);
            if (q[0] - p[0]) * (q[0] - p[0]) + (q[1] - p[1]) * (q[1] - p[1]) <= r2 {
                if cache.ends.len() == cache.ends.capacity() {
                    return;
                }
                cache.ends.push(e);
            }
        }
    }
    cache.ref_xy = p;
    cache.radius = radius;
    cache.valid = true;
}

#[inline]
fn closest_point_on_segment(p: [f32; 2], a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    let (abx, aby) = (b[0] - a[0], b[1] - a[1]);
    let len2 = abx * abx + aby * aby;
    let t = if len2 > 0.0 { (((p[0] - a[0]) * abx + (p[1] - a[1]) * aby) / len2).clamp(0.0, 1.0) } else { 0.0 };
    [a[0] + t * abx, a[1] + t * aby]
}

/// Do the segments p–q and a–b cross (properly: each strictly separates the other's ends)?
#[inline]
fn segments_cross(p: [f32; 2], q: [f32; 2], a: [f32; 2], b: [f32; 2]) -> bool {
    let orient = |u: [f32; 2], v: [f32; 2], w: [f32; 2]| (v[0] - u[0]) * (w[1] - u[1]) - (v[1] - u[1]) * (w[0] - u[0]);
    orient(a, b, p) * orient(a, b, q) < 0.0 && orient(p, q, a) * orient(p, q, b) < 0.0
}

/// Distance from the box to the nearest road edge, searched within `max_m` (returns `max_m`
/// when none is closer).
pub fn edge_distance(map: &RoadMap, obb: &Obb, max_m: f32) -> f32 {
    let r = obb.radius() + max_m;
    let g = &map.edge_grid;
    let (x0, y0, x1, y1) = g.cell_range(&[obb.cx - r, obb.cy - r, obb.cx + r, obb.cy + r]);
    let mut best = max_m;
    for cy in y0..=y1 {
        for cx in x0..=x1 {
            for &e in g.cell(cx, cy) {
                let (a, b) = map.edges[e as usize];
                // Cheap reject on the centre distance.
                let dc = crate::math::point_segment_distance([obb.cx, obb.cy], a, b) - obb.radius();
                if dc >= best {
                    continue;
                }
                best = best.min(obb_segment_distance(obb, a, b));
                if best == 0.0 {
                    return 0.0;
                }
            }
        }
    }
    best
}

/// Number of hash buckets of the dynamic grid (a power of two).
const BUCKETS: usize = 256;

/// Spatial hash grid over dynamic objects, rebuilt every step without allocating.
#[derive(Clone, Debug)]
pub struct DynamicGrid {
    start: [u32; BUCKETS + 1],
    items: Vec<u32>,
    keys: Vec<u32>,
}

impl Default for DynamicGrid {
    fn default() -> Self {
        DynamicGrid { start: [0; BUCKETS + 1], items: Vec::new(), keys: Vec::new() }
    }
}

#[inline]
fn cell_of(v: f32) -> i32 {
    // The floor, without a libm call where the target lacks a rounding instruction: the cast
    // truncates (saturating, NaN to 0), one less below zero.
    let q = v / CELL_M;
    let t = q as i32;
    t.saturating_sub((q < t as f32) as i32)
}

#[inline]
fn bucket(cx: i32, cy: i32) -> usize {
    ((cx.wrapping_mul(73_856_093) ^ cy.wrapping_mul(19_349_663)) as u32 as usize) & (BUCKETS - 1)
}

impl DynamicGrid {
    pub fn reserve(&mut self, num_objects: usize) {
        self.items.reserve(num_objects.saturating_sub(self.items.len()));
        self.keys.reserve(num_objects.saturating_sub(self.keys.len()));
    }

    /// Rebuild from object centres; `present[i] == false` objects are left out.
    pub fn rebuild(&mut self, x: &[f32], y: &[f32], present: &[bool]) {
        self.start = [0; BUCKETS + 1];
        self.keys.clear();
        for i in 0..x.len() {
            let k = if present[i] { bucket(cell_of(x[i]), cell_of(y[i])) as u32 } else { u32::MAX };
            self.keys.push(k);
            if k != u32::MAX {
                self.start[k as usize + 1] += 1;
            }
        }
        for b in 0..BUCKETS {
            self.start[b + 1] += self.start[b];
        }
        self.items.clear();
        self.items.resize(self.start[BUCKETS] as usize, 0);
        let mut fill = self.start;
        for (i, &k) in self.keys.iter().enumerate() {
            if k != u32::MAX {
                self.items[fill[k as usize] as usize] = i as u32;
                fill[k as usize] += 1;
            }
        }
    }

    /// Call `f` with every object whose centre cell lies within `reach_m` of (x, y), in the
    /// chebyshev sense of cells. Objects in buckets that collide may be reported too; the caller
    /// filters by exact geometry. Each object is reported at most once per distinct bucket.
    #[inline]
    pub fn for_each_near(&self, x: f32, y: f32, reach_m: f32, mut f: impl FnMut(usize)) {
        let (cx0, cx1) = (cell_of(x - reach_m), cell_of(x + reach_m));
        let (cy0, cy1) = (cell_of(y - reach_m), cell_of(y + reach_m));
        // A small fixed set of visited buckets so a bucket hit by two cells is scanned once.
        let mut seen = [u16::MAX; 25];
        let mut num_seen = 0;
        for cy in cy0..=cy1 {
            for cx in cx0..=cx1 {
                let b = bucket(cx, cy);
                if seen[..num_seen].contains(&(b as u16)) {
                    continue;
                }
                if num_seen < seen.len() {
                    seen[num_seen] = b as u16;
                    num_seen += 1;
                }
                for &i in &self.items[self.start[b] as usize..self.start[b + 1] as usize] {
                    f(i as usize);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testkit::{Car, compile, straight_road};

    #[test]
    fn cell_of_is_the_floor() {
        let mut rng = crate::rng::Rng::new(5);
        let mut values = vec![0.0, -0.0, CELL_M, -CELL_M, 0.5 * CELL_M, -0.5 * CELL_M, 1e-30, -1e-30, 3e12, -3e12];
        values.extend((0..10_000).map(|_| rng.range(-1000.0, 1000.0) as f32));
        for v in values {
            assert_eq!(cell_of(v), (v / CELL_M).floor() as i32, "v = {v}");
        }
        assert_eq!(cell_of(f32::NAN), 0);
    }

    #[test]
    fn a_road_edge_is_a_line_with_no_width() {
        // Ours (ARCHITECTURE §4 gives each edge segment a 0.2 m wide box): the WOMD edge
        // polyline is the boundary of the drivable area itself, so the ego is off-road when its
        // box touches or crosses the line, not when it comes within 0.1 m of it. Edges at
        // y = ±5.5; a 2 m wide box (the default car is 4.5 × 2) centred 4.45 m off the centre
        // line ends 0.05 m short of the edge.
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0)], 5.5));
        let (x, y) = (scene.objects.x[0] + 30.0, scene.objects.y[0]);
        let (l, w) = (scene.objects.length[0], scene.objects.width[0]);
        assert_eq!((l, w), (4.5, 2.0));
        assert!(!touches_edge(&scene.map, &Obb::new(x, y + 4.45, 0.0, l, w)));
        assert!(!touches_edge(&scene.map, &Obb::new(x, y - 4.45, 0.0, l, w)));
        assert!(touches_edge(&scene.map, &Obb::new(x, y + 4.55, 0.0, l, w)));
        assert!(touches_edge(&scene.map, &Obb::new(x, y - 4.55, 0.0, l, w)));
    }

    #[test]
    fn outside_drivable_is_beyond_a_road_edge() {
        // Road edges at y = ±5.5, one lane centreline at y = 0.
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0)], 5.5));
        let map = &scene.map;
        // Scene coordinates are centred; the road's centre line is the ego's y.
        let (x, y) = (scene.objects.x[0], scene.objects.y[0]);
        for dy in [0.0, 2.0, -4.0, 5.4, -5.4] {
            assert!(!outside_drivable(map, [x + 30.0, y + dy]), "dy {dy} is on the road");
        }
        for dy in [5.6, -6.0, 9.0, -30.0, 70.0, 200.0] {
            assert!(outside_drivable(map, [x + 30.0, y + dy]), "dy {dy} is off the road");
        }
    }

    /// The scenes of a generated source, and the real WOMD maps where they are (read in place,
    /// never copied), with their ids.
    fn generated_and_real_scenes(generated: &str) -> Vec<(String, std::sync::Arc<crate::Scene>)> {
        let mut scenes = Vec::new();
        let source = crate::source::SceneSource::parse(generated).unwrap();
        for k in 0..source.len() {
            scenes.push((source.id(k).unwrap(), source.get(k).unwrap()));
        }
        let real = crate::testkit::real_data_dir();
        match crate::source::SceneSource::parse(&format!("dir:{}", real.display())) {
            Ok(src) => {
                for k in 0..src.len() {
                    scenes.push((src.id(k).unwrap(), src.get(k).unwrap()));
                }
            }
            Err(e) => eprintln!("SKIP the real maps: {e}"),
        }
        scenes
    }

    /// The lane-grid search agrees with a brute-force nearest lane point over every segment, at
    /// random points on and around generated maps of every family.
    #[test]
    fn outside_drivable_matches_brute_force() {
        use crate::map::RoadMap;
        use crate::scene::RoadType;
        fn brute(map: &RoadMap, p: [f32; 2]) -> bool {
            let seg = &map.segments;
            let mut best: Option<(f32, [f32; 2])> = None;
            for i in (0..seg.len()).filter(|&i| seg.kind[i] == RoadType::Lane) {
                let (a, b) = seg.ends(i);
                let q = closest_point_on_segment(p, a, b);
                let d = (q[0] - p[0]).hypot(q[1] - p[1]);
                if best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, q));
                }
            }
            match best {
                None => false,
                Some((d, _)) if d > LANE_MAX_DISTANCE_M => true,
                Some((_, q)) => map.edges.iter().any(|&(a, b)| segments_cross(p, q, a, b)),
            }
        }
        let scenes = generated_and_real_scenes("gen:*@0..10");
        let mut rng = crate::rng::Rng::new(11);
        let (mut outside, mut total) = (0, 0);
        for (id, scene) in &scenes {
            let map = &scene.map;
            let [x0, y0, x1, y1] = map.bounds;
            for _ in 0..400 {
                let p = [x0 + rng.f32() * (x1 - x0), y0 + rng.f32() * (y1 - y0)];
                let (got, want) = (outside_drivable(map, p), brute(map, p));
                assert_eq!(got, want, "{id} at {p:?}");
                outside += got as usize;
                total += 1;
            }
        }
        // Both kinds of answer were exercised.
        assert!(outside > total / 10 && outside < total * 9 / 10, "{outside} of {total} outside");
    }

    /// The per-agent lane cache gives the uncached answer along random walks that wander on
    /// and off the roads of generated and real maps.
    #[test]
    fn cached_drivable_test_equals_uncached() {
        let scenes = generated_and_real_scenes("gen:*@0..6");
        let mut rng = crate::rng::Rng::new(5);
        let (mut outside, mut total, mut far) = (0, 0, 0);
        for (id, scene) in &scenes {
            let map = &scene.map;
            let o = &scene.objects;
            let mut cache = LaneCache::with_capacity();
            let (mut p, mut heading, mut turn) = ([0.0; 2], 0.0f32, 0.8);
            for k in 0..900 {
                if k % 30 == 0 {
                    // Restart from a logged object's start, off in a random direction; every
                    // third walk goes nearly straight, far from every lane.
                    let i = rng.below(o.num_objects as u64) as usize * crate::scene::LOG_STEPS
                        + crate::scene::EPISODE_START_STEP;
                    p = [o.x[i], o.y[i]];
                    heading = rng.f32() * std::f32::consts::TAU;
                    turn = if k % 90 == 60 { 0.05 } else { 0.8 };
                }
                if turn < 0.1 && k % 30 == 25 {
                    // Out (150 m, past the 80 m cut-off of every lane even on the small
                    // generated maps) and back.
                    heading += std::f32::consts::PI;
                }
                heading += (rng.f32() - 0.5) * turn;
                let step = if turn < 0.1 { 6.0 } else { 0.5 + 3.0 * rng.f32() };
                p = [p[0] + step * heading.cos(), p[1] + step * heading.sin()];
                let (got, want) = (outside_drivable_cached(map, p, &mut cache), outside_drivable(map, p));
                assert_eq!(got, want, "{id} at {p:?}");
                outside += want as usize;
                // What the cache holds is what it claims: the nearest lane point, or no lane
                // point within 80 m + the slack of where it was left.
                if cache.valid {
                    let mut best = None;
                    nearest_on(&cache.ends, p, &mut best);
                    let exact = nearest_lane_point(map, p).map(|b| b.0);
                    assert_eq!(best.map(|b| b.0), exact, "{id} at {p:?}");
                } else if cache.far_slack > 0.0 {
                    let mut best = None;
                    nearest_on(&map.lane_grid_ends, cache.ref_xy, &mut best);
                    let d = best.map_or(f32::INFINITY, |b| b.0.sqrt());
                    assert!(d >= LANE_MAX_DISTANCE_M + cache.far_slack - 1e-3, "{id}: {d} m from {:?}", cache.ref_xy);
                    far += 1;
                }
                total += 1;
            }
        }
        assert!(outside > total / 10 && outside < total * 9 / 10, "{outside} of {total} outside");
        // The far-from-every-lane answers were exercised too.
        assert!(far > total / 50, "{far} of {total} far");
    }

    #[test]
    fn off_road_lasts_while_the_agent_is_beyond_the_edge() {
        use crate::perturb::{Perturbation, apply};
        use crate::world::World;
        use crate::world::dynamics::encode_action;
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0)], 5.5));
        let mut w = World::new(crate::SimConfig::default(), &apply(&scene, &Perturbation::ZERO).unwrap());
        let y0 = w.y[0];
        // Steer left for 6 steps (≈ 0.75 rad of heading), then straight: the ego crosses the
        // edge at y = +5.5 and drives on beyond it.
        let mut flags = Vec::new();
        while !w.is_over() {
            let steer = if w.step_idx < 6 { 0.3 } else { 0.0 };
            w.step(&[encode_action(0.0, steer)]);
            flags.push((w.y[0] - y0, w.events[0].off_road));
        }
        let first = flags.iter().position(|f| f.1).expect("the ego leaves the road");
        assert!(flags[first..].iter().all(|f| f.1), "off-road from the first contact on: {flags:?}");
        assert!(flags.last().unwrap().0 > 20.0, "{flags:?}");
        assert!((w.episode_return[0] - (flags.len() - first) as f32 * -0.75).abs() < 1e-3);
    }
}
