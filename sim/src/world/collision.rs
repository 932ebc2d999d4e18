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
