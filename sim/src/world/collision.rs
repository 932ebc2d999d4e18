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
    let Some((d2, q)) = best else {
        // No lane near: outside, unless the map has no lane centrelines at all.
        return !map.lane_grid_ends.is_empty();
    };
    if d2 > LANE_MAX_DISTANCE_M * LANE_MAX_DISTANCE_M {
        return true;
    }
    // Does the sight line p–q cross a road edge?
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
    (v / CELL_M).floor() as i32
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
        let mut scenes: Vec<(String, std::sync::Arc<crate::Scene>)> = Vec::new();
        let source = crate::source::SceneSource::parse("gen:*@0..10").unwrap();
        for k in 0..source.len() {
            scenes.push((source.id(k).unwrap(), source.get(k).unwrap()));
        }
        // The real WOMD maps too, where they are (read in place, never copied).
        let real = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/gpudrive_examples");
        match crate::source::SceneSource::parse(&format!("dir:{}", real.display())) {
            Ok(src) => {
                for k in 0..src.len() {
                    scenes.push((src.id(k).unwrap(), src.get(k).unwrap()));
                }
            }
            Err(e) => eprintln!("SKIP the real maps: {e}"),
        }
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
