//! Road geometry for generated scenes: straight multi-lane carriageways (with openings for
//! junctions and ramps), the on-ramp, and crosswalks, as polylines with a point every ~2 m.
//!
//! Conventions (right-hand traffic): a carriageway runs along the `u` axis of a [`Frame`];
//! forward lanes lie at `d < 0` (the right of the direction of travel), backward lanes at `d > 0`.
//! Lane centrelines are written in their direction of travel.

use super::kin::{Frame, Offsets};
use crate::scene::RoadType;

/// Waymo / GPUDrive map element type codes, written as `map_element_id`.
pub(crate) const ELEM_LANE_FREEWAY: i64 = 1;
pub(crate) const ELEM_LANE_SURFACE: i64 = 2;
pub(crate) const ELEM_LINE_BROKEN_WHITE: i64 = 6;
pub(crate) const ELEM_LINE_SOLID_WHITE: i64 = 7;
pub(crate) const ELEM_LINE_DOUBLE_YELLOW: i64 = 12;
pub(crate) const ELEM_EDGE_BOUNDARY: i64 = 15;
pub(crate) const ELEM_CROSSWALK: i64 = 18;

/// Spacing of polyline points.
const POINT_STEP_M: f64 = 2.0;

/// One road polyline in the local frame.
#[derive(Clone, Debug)]
pub(crate) struct RoadPoly {
    pub kind: RoadType,
    pub elem: i64,
    pub pts: Vec<[f64; 2]>,
}

/// Parameter values from `u0` to `u1` (either order) with steps of at most 2 m, ends included.
pub(crate) fn samples(u0: f64, u1: f64) -> Vec<f64> {
    let n = ((u1 - u0).abs() / POINT_STEP_M).ceil().max(1.0) as usize;
    (0..=n).map(|k| u0 + (u1 - u0) * k as f64 / n as f64).collect()
}

/// `[u0, u1]` minus the `gaps`, as sorted pieces longer than 0.5 m.
fn pieces(u0: f64, u1: f64, gaps: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut out = vec![(u0, u1)];
    for &(g0, g1) in gaps {
        let mut next = Vec::new();
        for (a, b) in out {
            if g1 <= a || g0 >= b {
                next.push((a, b));
                continue;
            }
            if g0 > a {
                next.push((a, g0));
            }
            if g1 < b {
                next.push((g1, b));
            }
        }
        out = next;
    }
    out.retain(|(a, b)| b - a > 0.5);
    out
}

/// A carriageway's lane layout.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Carriageway {
    pub w: f64,
    pub n_fwd: usize,
    pub n_back: usize,
}

impl Carriageway {
    /// Lateral offset of a lane centre: forward lane `i` (0 next to the centre line) or backward.
    pub(crate) fn lane_d(&self, fwd: bool, i: usize) -> f64 {
        let d = (i as f64 + 0.5) * self.w;
        if fwd { -d } else { d }
    }
    /// Offset of the right road edge (seen in the forward direction).
    pub(crate) fn right_d(&self) -> f64 {
        -(self.n_fwd as f64) * self.w
    }
    /// Offset of the left road edge.
    pub(crate) fn left_d(&self) -> f64 {
        self.n_back as f64 * self.w
    }
}

/// Openings in the carriageway's edges and lines (pieces of `u` left without a polyline).
#[derive(Clone, Debug, Default)]
pub(crate) struct Gaps {
    pub right_edge: Vec<(f64, f64)>,
    pub left_edge: Vec<(f64, f64)>,
    pub lines: Vec<(f64, f64)>,
}

/// Push a straight polyline at offset `d` from `u0` to `u1` (in that order).
fn straight(out: &mut Vec<RoadPoly>, f: &Frame, kind: RoadType, elem: i64, u0: f64, u1: f64, d: f64) {
    out.push(RoadPoly { kind, elem, pts: samples(u0, u1).into_iter().map(|u| f.at(u, d)).collect() });
}

/// Add a straight carriageway over `[u0, u1]`: both road edges, the lines between lanes and a
/// centreline per lane.
pub(crate) fn add_carriageway(
    out: &mut Vec<RoadPoly>,
    f: &Frame,
    cw: &Carriageway,
    u0: f64,
    u1: f64,
    gaps: &Gaps,
    lane_elem: i64,
) {
    use RoadType::{Lane, RoadEdge, RoadLine};
    for (a, b) in pieces(u0, u1, &gaps.right_edge) {
        straight(out, f, RoadEdge, ELEM_EDGE_BOUNDARY, a, b, cw.right_d());
    }
    for (a, b) in pieces(u0, u1, &gaps.left_edge) {
        straight(out, f, RoadEdge, ELEM_EDGE_BOUNDARY, a, b, cw.left_d());
    }
    for (a, b) in pieces(u0, u1, &gaps.lines) {
        for k in 1..cw.n_fwd {
            straight(out, f, RoadLine, ELEM_LINE_BROKEN_WHITE, a, b, -(k as f64) * cw.w);
        }
        if cw.n_back > 0 {
            straight(out, f, RoadLine, ELEM_LINE_DOUBLE_YELLOW, a, b, 0.0);
        }
        for k in 1..cw.n_back {
            straight(out, f, RoadLine, ELEM_LINE_BROKEN_WHITE, a, b, k as f64 * cw.w);
        }
    }
    for i in 0..cw.n_fwd {
        straight(out, f, Lane, lane_elem, u0, u1, cw.lane_d(true, i));
    }
    for i in 0..cw.n_back {
        straight(out, f, Lane, lane_elem, u1, u0, cw.lane_d(false, i));
    }
}

/// The on-ramp geometry along the main road's frame (see `highway::merge`).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Ramp {
    /// Ramp start, end of the ramp curve (start of the acceleration lane), end of the
    /// acceleration lane, end of the taper.
    pub u_s: f64,
    pub u_b: f64,
    pub u_c: f64,
    pub u_d: f64,
    /// Offset of the ramp centre at its start, and of the acceleration lane centre.
    pub d0: f64,
    pub d_acc: f64,
    pub w: f64,
}

impl Ramp {
    /// The ramp lane centre: the ramp curve, then the acceleration lane, then the taper into
    /// the rightmost main lane.
    pub(crate) fn centre(&self) -> Offsets {
        Offsets {
            knots: vec![
                [self.u_s, self.d0],
                [self.u_b, self.d_acc],
                [self.u_c, self.d_acc],
                [self.u_d, self.d_acc + self.w],
            ],
        }
    }

    /// Add the ramp's edges, its lane line and its centreline. The main road's right edge must
    /// leave `[u_b, u_d]` open.
    pub(crate) fn add(&self, out: &mut Vec<RoadPoly>, f: &Frame) {
        let curve = self.centre();
        let normal_pt = |u: f64, side: f64| {
            let (d, sl) = curve.eval(u);
            let n = (1.0 + sl * sl).sqrt();
            // Left normal of the tangent (1, sl) is (−sl, 1)/n.
            f.at(u - side * sl / n, d + side / n)
        };
        let hw = 0.5 * self.w;
        // Inner edge: from the ramp start to where it meets the main road's edge line.
        let inner = samples(self.u_s, self.u_b).into_iter().map(|u| normal_pt(u, hw)).collect();
        out.push(RoadPoly { kind: RoadType::RoadEdge, elem: ELEM_EDGE_BOUNDARY, pts: inner });
        // Outer edge: along the ramp, the acceleration lane, then the taper to the main edge.
        let mut outer: Vec<[f64; 2]> = samples(self.u_s, self.u_b).into_iter().map(|u| normal_pt(u, -hw)).collect();
        let d_out = self.d_acc - hw;
        outer.extend(samples(self.u_b, self.u_c).into_iter().skip(1).map(|u| f.at(u, d_out)));
        let taper = samples(self.u_c, self.u_d);
        let span = self.u_d - self.u_c;
        outer.extend(taper.into_iter().skip(1).map(|u| f.at(u, d_out + self.w * (u - self.u_c) / span)));
        out.push(RoadPoly { kind: RoadType::RoadEdge, elem: ELEM_EDGE_BOUNDARY, pts: outer });
        // Line between the rightmost main lane and the acceleration lane.
        straight(out, f, RoadType::RoadLine, ELEM_LINE_SOLID_WHITE, self.u_b, self.u_c, self.d_acc + hw);
        let centre = samples(self.u_s, self.u_d).into_iter().map(|u| f.at(u, curve.eval(u).0)).collect();
        out.push(RoadPoly { kind: RoadType::Lane, elem: ELEM_LANE_FREEWAY, pts: centre });
    }
}

/// A crosswalk polygon (closed polyline) across `[d_lo, d_hi]` between `u0` and `u1`.
pub(crate) fn add_crosswalk(out: &mut Vec<RoadPoly>, f: &Frame, u0: f64, u1: f64, d_lo: f64, d_hi: f64) {
    let pts = vec![f.at(u0, d_lo), f.at(u1, d_lo), f.at(u1, d_hi), f.at(u0, d_hi), f.at(u0, d_lo)];
    out.push(RoadPoly { kind: RoadType::Crosswalk, elem: ELEM_CROSSWALK, pts });
}
