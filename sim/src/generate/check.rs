//! Scene checks used while generating (oriented-box overlap between tracks, road-edge contact),
//! and the background-traffic sampler that only accepts vehicles passing them.

use super::kin::{Dims, Frame, Path, Track};
use super::plan::{PlanSpec, plan};
use super::road::RoadPoly;
use crate::rng::Rng;
use crate::scene::{LOG_STEPS, RoadType};

/// Boxes are grown by this much (length and width) when the generator checks overlap, so the
/// exact checks on the written scene pass with room to spare.
pub(crate) const INFLATE_M: f64 = 0.3;
/// Edge contact is checked with boxes grown by this much.
const EDGE_INFLATE_M: f64 = 0.3;

/// Do two tracks' (inflated) boxes overlap at any step?
pub(crate) fn collide(a: &Track, b: &Track) -> bool {
    let r = a.radius() + b.radius() + INFLATE_M;
    (0..LOG_STEPS).any(|t| {
        let (dx, dy) = (a.x[t] - b.x[t], a.y[t] - b.y[t]);
        dx * dx + dy * dy <= r * r && a.obb(t, INFLATE_M).intersects(&b.obb(t, INFLATE_M))
    })
}

/// A run of up to 16 consecutive edge segments and its bounding box.
type Chunk = ([f64; 4], Vec<[[f32; 2]; 2]>);

/// Road-edge segments in chunks with bounding boxes, for fast contact tests.
#[derive(Debug)]
pub(crate) struct EdgeIndex {
    chunks: Vec<Chunk>,
}

impl EdgeIndex {
    pub(crate) fn new(roads: &[RoadPoly]) -> EdgeIndex {
        let mut chunks = Vec::new();
        for r in roads.iter().filter(|r| r.kind == RoadType::RoadEdge) {
            for piece in r.pts.windows(2).collect::<Vec<_>>().chunks(16) {
                let mut bb = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
                let mut segs = Vec::with_capacity(piece.len());
                for w in piece {
                    for p in w.iter() {
                        bb = [bb[0].min(p[0]), bb[1].min(p[1]), bb[2].max(p[0]), bb[3].max(p[1])];
                    }
                    segs.push([[w[0][0] as f32, w[0][1] as f32], [w[1][0] as f32, w[1][1] as f32]]);
                }
                chunks.push((bb, segs));
            }
        }
        EdgeIndex { chunks }
    }

    /// Does a vehicle track touch a road edge at any step? Pedestrians never do.
    pub(crate) fn touches(&self, tr: &Track) -> bool {
        if tr.vru {
            return false;
        }
        let r = tr.radius() + EDGE_INFLATE_M;
        (0..LOG_STEPS).any(|t| {
            let (x, y) = (tr.x[t], tr.y[t]);
            self.chunks.iter().any(|(bb, segs)| {
                x + r >= bb[0]
                    && x - r <= bb[2]
                    && y + r >= bb[1]
                    && y - r <= bb[3]
                    && segs.iter().any(|s| tr.obb(t, EDGE_INFLATE_M).intersects_segment(s[0], s[1]))
            })
        })
    }
}

/// A lane where background vehicles may drive: a straight path, the arc-length range to start
/// in, the range that must contain the whole log, and the desired-speed range.
#[derive(Clone, Copy, Debug)]
pub(crate) struct LaneSpec {
    pub lane: Frame,
    pub start: (f64, f64),
    pub extent: (f64, f64),
    pub speed: (f64, f64),
}

/// Dimensions of a background vehicle: mostly cars, sometimes a van or a truck.
pub(crate) fn vehicle_dims(rng: &mut Rng) -> Dims {
    let r = rng.f64();
    if r < 0.8 {
        Dims { length: rng.range(4.2, 5.2), width: rng.range(1.8, 2.1), height: rng.range(1.4, 1.8) }
    } else if r < 0.93 {
        Dims { length: rng.range(5.2, 6.5), width: rng.range(2.0, 2.3), height: rng.range(1.9, 2.6) }
    } else {
        Dims { length: rng.range(8.0, 11.0), width: rng.range(2.3, 2.5), height: rng.range(2.8, 3.6) }
    }
}

/// Add up to `n` background vehicles. Each draw picks a lane, a start and a desired speed,
/// plans around every track already present, and is kept only if it overlaps no other track
/// and no road edge; draws are bounded, so fewer may be added.
pub(crate) fn add_background(rng: &mut Rng, n: usize, lanes: &[LaneSpec], tracks: &mut Vec<Track>, edges: &EdgeIndex) {
    if lanes.is_empty() {
        return;
    }
    let mut added = 0;
    for _ in 0..n * 5 {
        if added == n {
            break;
        }
        let ls = lanes[rng.below(lanes.len() as u64) as usize];
        let dims = vehicle_dims(rng);
        let s0 = rng.range(ls.start.0, ls.start.1);
        let v0 = rng.range(ls.speed.0, ls.speed.1);
        // Keep a clear stretch around the spawn point.
        let p = ls.lane.at(s0, 0.0);
        let spawn = Track {
            vru: false,
            dims: Dims { length: dims.length + 10.0, width: dims.width + 0.6, height: dims.height },
            x: vec![p[0]; 1],
            y: vec![p[1]; 1],
            h: vec![ls.lane.th; 1],
            v: vec![0.0; 1],
        };
        if tracks.iter().any(|tr| tr.obb(0, 0.0).intersects(&spawn.obb(0, 0.0))) {
            continue;
        }
        let spec = PlanSpec { lane: ls.lane, s0, v0, v_des: v0, length: dims.length, width: dims.width };
        let others: Vec<&Track> = tracks.iter().collect();
        let (s, v, ok) = plan(&spec, &others);
        let half = 0.5 * dims.length;
        if !ok || s[0] - half < ls.extent.0 || s[LOG_STEPS - 1] + half > ls.extent.1 {
            continue;
        }
        let tr = Track::new(&Path::Line(ls.lane), &s, &v, dims, false);
        if tracks.iter().any(|o| collide(o, &tr)) || edges.touches(&tr) {
            continue;
        }
        tracks.push(tr);
        added += 1;
    }
}
