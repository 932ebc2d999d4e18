//! The static road map of a scene: polylines, observation segments and two uniform grids.
//!
//! Built once per scene and shared through `Arc`. Raw WOMD polylines carry a point every
//! ~0.5 m; they are simplified (Douglas–Peucker, [`SIMPLIFY_TOL_M`]) and then split so that no
//! segment is longer than [`MAX_SEGMENT_LEN_M`]. The segment grid bins segments by centre (the
//! observation ranks by centre distance); the edge grid bins road-edge segments by their
//! bounding box, for collision and edge-distance queries.

use crate::scene::RoadType;

/// Longest observation segment; longer pieces are split (ARCHITECTURE §4).
pub const MAX_SEGMENT_LEN_M: f32 = 5.0;
/// Douglas–Peucker tolerance applied to raw polylines *(ours)*.
pub const SIMPLIFY_TOL_M: f32 = 0.1;
/// Half width of the box used for a road-edge segment (a 0.2 m wide box).
pub const EDGE_HALF_WIDTH_M: f32 = 0.1;
/// Grid cell size.
pub const CELL_M: f32 = 10.0;

/// One road polyline in centred coordinates.
#[derive(Clone, Debug)]
pub struct Polyline {
    pub kind: RoadType,
    pub id: i64,
    pub points: Vec<[f32; 2]>,
}

/// Observation segments, structure-of-arrays.
#[derive(Clone, Debug, Default)]
pub struct Segments {
    pub cx: Vec<f32>,
    pub cy: Vec<f32>,
    pub half_len: Vec<f32>,
    pub cos: Vec<f32>,
    pub sin: Vec<f32>,
    pub kind: Vec<RoadType>,
}

impl Segments {
    pub fn len(&self) -> usize {
        self.cx.len()
    }
    pub fn is_empty(&self) -> bool {
        self.cx.is_empty()
    }
    /// End points of segment `i`.
    pub fn ends(&self, i: usize) -> ([f32; 2], [f32; 2]) {
        let (dx, dy) = (self.cos[i] * self.half_len[i], self.sin[i] * self.half_len[i]);
        ([self.cx[i] - dx, self.cy[i] - dy], [self.cx[i] + dx, self.cy[i] + dy])
    }
}

/// One road segment as the observation reads it, in 24 bytes.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SegmentRecord {
    pub cx: f32,
    pub cy: f32,
    pub cos: f32,
    pub sin: f32,
    pub half_len: f32,
    /// Segment index (low [`SegmentRecord::KIND_SHIFT`] bits) and road type above.
    pub id_kind: u32,
}

impl SegmentRecord {
    pub const KIND_SHIFT: u32 = 29;
    const ID_MASK: u32 = (1 << Self::KIND_SHIFT) - 1;
    /// Most segments a map may hold (the index must fit below the type).
    pub const MAX_SEGMENTS: usize = Self::ID_MASK as usize;

    fn of(s: &Segments, i: u32) -> SegmentRecord {
        let k = i as usize;
        SegmentRecord {
            cx: s.cx[k],
            cy: s.cy[k],
            cos: s.cos[k],
            sin: s.sin[k],
            half_len: s.half_len[k],
            id_kind: (i & Self::ID_MASK) | ((s.kind[k] as u32) << Self::KIND_SHIFT),
        }
    }

    /// The segment's index in [`RoadMap::segments`].
    #[inline]
    pub fn id(&self) -> u32 {
        Self::id_of(self.id_kind)
    }

    /// The segment's [`RoadType`] as an index.
    #[inline]
    pub fn kind(&self) -> usize {
        Self::kind_of(self.id_kind)
    }

    /// The index part of a packed `id_kind`.
    #[inline]
    pub fn id_of(id_kind: u32) -> u32 {
        id_kind & Self::ID_MASK
    }

    /// The road-type part of a packed `id_kind`, as an index.
    #[inline]
    pub fn kind_of(id_kind: u32) -> usize {
        (id_kind >> Self::KIND_SHIFT) as usize
    }
}

/// A uniform grid in compressed-row form: items of cell c are `items[start[c]..start[c+1]]`.
#[derive(Clone, Debug, Default)]
pub struct Grid {
    pub min: [f32; 2],
    pub nx: usize,
    pub ny: usize,
    pub start: Vec<u32>,
    pub items: Vec<u32>,
}

impl Grid {
    /// Build from axis-aligned boxes `[min_x, min_y, max_x, max_y]`; each item goes into every
    /// cell its box overlaps.
    pub fn build(bounds: [f32; 4], boxes: &[[f32; 4]]) -> Grid {
        let min = [bounds[0], bounds[1]];
        let nx = (((bounds[2] - bounds[0]) / CELL_M).ceil() as usize).max(1);
        let ny = (((bounds[3] - bounds[1]) / CELL_M).ceil() as usize).max(1);
        let mut g = Grid { min, nx, ny, start: vec![0; nx * ny + 1], items: Vec::new() };
        for b in boxes {
            let (x0, y0, x1, y1) = g.cell_range(b);
            for cy in y0..=y1 {
                for cx in x0..=x1 {
                    g.start[cy * nx + cx + 1] += 1;
                }
            }
        }
        for c in 0..nx * ny {
            g.start[c + 1] += g.start[c];
        }
        let mut fill = g.start.clone();
        g.items = vec![0; g.start[nx * ny] as usize];
        for (i, b) in boxes.iter().enumerate() {
            let (x0, y0, x1, y1) = g.cell_range(b);
            for cy in y0..=y1 {
                for cx in x0..=x1 {
                    let c = cy * nx + cx;
                    g.items[fill[c] as usize] = i as u32;
                    fill[c] += 1;
                }
            }
        }
        g
    }

    /// Inclusive cell index range covered by a box, clamped to the grid.
    #[inline]
    pub fn cell_range(&self, b: &[f32; 4]) -> (usize, usize, usize, usize) {
        // The float-to-int cast truncates, which is the floor for the non-negative values, and
        // takes negative values and NaN to 0 (the floor, clamped at 0, would too); it needs no
        // libm call where the target lacks a rounding instruction.
        let cx = |x: f32| (((x - self.min[0]) / CELL_M) as usize).min(self.nx - 1);
        let cy = |y: f32| (((y - self.min[1]) / CELL_M) as usize).min(self.ny - 1);
        (cx(b[0]), cy(b[1]), cx(b[2]), cy(b[3]))
    }

    /// The item index range of each grid row's cells that the square of half side `r` around
    /// (x, y) covers (a row's cells are contiguous in the compressed-row layout), row by row.
    #[inline]
    pub fn row_spans(&self, x: f32, y: f32, r: f32) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        let (x0, y0, x1, y1) = self.cell_range(&[x - r, y - r, x + r, y + r]);
        (y0..=y1).map(move |cy| {
            let row = cy * self.nx;
            self.start[row + x0] as usize..self.start[row + x1 + 1] as usize
        })
    }

    #[inline]
    pub fn cell(&self, cx: usize, cy: usize) -> &[u32] {
        let c = cy * self.nx + cx;
        &self.items[self.start[c] as usize..self.start[c + 1] as usize]
    }
}

/// The static map of one scene.
#[derive(Clone, Debug, Default)]
pub struct RoadMap {
    pub polylines: Vec<Polyline>,
    pub segments: Segments,
    /// Road-edge segments as end points, for collision and c_edge.
    pub edges: Vec<([f32; 2], [f32; 2])>,
    /// Observation segments by centre.
    pub segment_grid: Grid,
    /// The segments of `segment_grid.items`, in the same order: range queries read them in
    /// sequence instead of gathering from the per-field arrays.
    pub segment_grid_records: Vec<SegmentRecord>,
    /// Road-edge segments by bounding box (inflated by the edge half width).
    pub edge_grid: Grid,
    /// Lane-centreline segments only, by centre (the drivable-area test); items index
    /// `lane_grid_ends`, which holds each one's end points `[ax, ay, bx, by]` in grid order.
    pub lane_grid: Grid,
    pub lane_grid_ends: Vec<[f32; 4]>,
    /// `[min_x, min_y, max_x, max_y]` of the map and the object logs, padded by 60 m.
    pub bounds: [f32; 4],
}

fn simplify(points: &[[f32; 2]], tol: f32, out: &mut Vec<[f32; 2]>) {
    if points.len() <= 2 {
        out.extend_from_slice(points);
        return;
    }
    let mut keep = vec![false; points.len()];
    keep[0] = true;
    keep[points.len() - 1] = true;
    let mut stack = vec![(0usize, points.len() - 1)];
    while let Some((a, b)) = stack.pop() {
        let (mut best, mut best_d) = (0, 0.0f32);
        for (i, p) in points.iter().enumerate().take(b).skip(a + 1) {
            let d = crate::math::point_segment_distance(*p, points[a], points[b]);
            if d > best_d {
                best = i;
                best_d = d;
            }
        }
        if best_d > tol {
            keep[best] = true;
            stack.push((a, best));
            stack.push((best, b));
        }
    }
    out.extend(points.iter().zip(&keep).filter(|(_, k)| **k).map(|(p, _)| *p));
}

impl RoadMap {
    /// Build the map from centred polylines. `extra_bounds` widens the grid (object logs).
    pub fn build(polylines: Vec<Polyline>, extra_bounds: [f32; 4]) -> RoadMap {
        let mut segments = Segments::default();
        let mut edges = Vec::new();
        let mut bounds = extra_bounds;
        let mut simplified = Vec::new();
        for pl in &polylines {
            simplified.clear();
            simplify(&pl.points, SIMPLIFY_TOL_M, &mut simplified);
            for p in &simplified {
                bounds = [bounds[0].min(p[0]), bounds[1].min(p[1]), bounds[2].max(p[0]), bounds[3].max(p[1])];
            }
            let pairs: Vec<([f32; 2], [f32; 2])> = if simplified.len() == 1 {
                vec![(simplified[0], simplified[0])]
            } else {
                simplified.windows(2).map(|w| (w[0], w[1])).collect()
            };
            for (a, b) in pairs {
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let len = (dx * dx + dy * dy).sqrt();
                if pl.kind == RoadType::RoadEdge && len > 0.0 {
                    edges.push((a, b));
                }
                let pieces = ((len / MAX_SEGMENT_LEN_M).ceil() as usize).max(1);
                let (c, s) = if len > 0.0 { (dx / len, dy / len) } else { (1.0, 0.0) };
                for k in 0..pieces {
                    let t = (k as f32 + 0.5) / pieces as f32;
                    segments.cx.push(a[0] + dx * t);
                    segments.cy.push(a[1] + dy * t);
                    segments.half_len.push(0.5 * len / pieces as f32);
                    segments.cos.push(c);
                    segments.sin.push(s);
                    segments.kind.push(pl.kind);
                }
            }
        }
        let pad = 60.0;
        let bounds = [bounds[0] - pad, bounds[1] - pad, bounds[2] + pad, bounds[3] + pad];
        let centre_boxes: Vec<[f32; 4]> =
            (0..segments.len()).map(|i| [segments.cx[i], segments.cy[i], segments.cx[i], segments.cy[i]]).collect();
        let segment_grid = Grid::build(bounds, &centre_boxes);
        let segment_grid_records = segment_grid.items.iter().map(|&i| SegmentRecord::of(&segments, i)).collect();
        let h = EDGE_HALF_WIDTH_M;
        let edge_boxes: Vec<[f32; 4]> = edges
            .iter()
            .map(|(a, b)| [a[0].min(b[0]) - h, a[1].min(b[1]) - h, a[0].max(b[0]) + h, a[1].max(b[1]) + h])
            .collect();
        let edge_grid = Grid::build(bounds, &edge_boxes);
        let lanes: Vec<usize> = (0..segments.len()).filter(|&i| segments.kind[i] == RoadType::Lane).collect();
        let lane_boxes: Vec<[f32; 4]> =
            lanes.iter().map(|&i| [segments.cx[i], segments.cy[i], segments.cx[i], segments.cy[i]]).collect();
        let lane_grid = Grid::build(bounds, &lane_boxes);
        let lane_grid_ends = lane_grid
            .items
            .iter()
            .map(|&k| {
                let (a, b) = segments.ends(lanes[k as usize]);
                [a[0], a[1], b[0], b[1]]
            })
            .collect();
        RoadMap {
            polylines,
            segments,
            edges,
            segment_grid,
            segment_grid_records,
            edge_grid,
            lane_grid,
            lane_grid_ends,
            bounds,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simplify_drops_collinear_points() {
        let pts: Vec<[f32; 2]> = (0..101).map(|i| [i as f32 * 0.5, 0.0]).collect();
        let mut out = Vec::new();
        simplify(&pts, 0.1, &mut out);
        assert_eq!(out, vec![[0.0, 0.0], [50.0, 0.0]]);
    }

    #[test]
    fn long_segments_are_split_and_gridded() {
        let map = RoadMap::build(
            vec![Polyline { kind: RoadType::RoadEdge, id: 0, points: vec![[0.0, 0.0], [50.0, 0.0]] }],
            [0.0; 4],
        );
        assert_eq!(map.segments.len(), 10);
        assert!(map.segments.half_len.iter().all(|&h| (h - 2.5).abs() < 1e-5));
        assert_eq!(map.edges.len(), 1);
        let total: usize = (0..map.segment_grid.ny)
            .flat_map(|y| (0..map.segment_grid.nx).map(move |x| (x, y)))
            .map(|(x, y)| map.segment_grid.cell(x, y).len())
            .sum();
        assert_eq!(total, 10);
    }
}
