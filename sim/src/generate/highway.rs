//! Highway families: car following (the lead brakes hard), cut-in and on-ramp merge, plus the
//! helpers that every family shares (ego sizes, the ego's expert plan, background lanes).
//!
//! Local frame: the main road runs along +x with its centre line at y = 0; the ego starts at
//! x = 0 in a forward lane (y < 0).

use super::Built;
use super::check::LaneSpec;
use super::kin::{DT, Dims, Frame, OffsetPath, Offsets, Path, Track, integrate};
use super::plan::{PlanSpec, plan};
use super::road::{Carriageway, ELEM_LANE_FREEWAY, Gaps, Ramp, add_carriageway};
use crate::rng::Rng;

/// Main-road extent in the local frame.
pub(super) const X0: f64 = -110.0;
pub(super) const X1: f64 = 370.0;

pub(super) fn lane_width(rng: &mut Rng) -> f64 {
    rng.range(3.5, 3.8)
}

pub(super) fn ego_dims(rng: &mut Rng) -> Dims {
    Dims { length: rng.range(4.5, 5.0), width: rng.range(1.9, 2.1), height: rng.range(1.45, 1.75) }
}

/// A passenger car for a hazard role.
pub(super) fn car_dims(rng: &mut Rng) -> Dims {
    Dims { length: rng.range(4.3, 5.0), width: rng.range(1.8, 2.05), height: rng.range(1.4, 1.7) }
}

/// The ego's expert log: it drives its lane at `v` from `s0`, yielding to the `hazards`.
pub(super) fn plan_ego(lane: Frame, s0: f64, v: f64, dims: Dims, hazards: &[&Track]) -> Track {
    let spec = PlanSpec { lane, s0, v0: v, v_des: v, length: dims.length, width: dims.width };
    let (s, v, _) = plan(&spec, hazards);
    Track::new(&Path::Line(lane), &s, &v, dims, false)
}

/// Straight background lanes of a carriageway along `f` over `[u0, u1]`: forward lanes start
/// around the ego (at `u = 0`) and behind it, backward lanes anywhere ahead.
pub(super) fn straight_lanes(f: &Frame, cw: &Carriageway, u0: f64, u1: f64, v_ref: f64) -> Vec<LaneSpec> {
    let len = u1 - u0;
    let mut out = Vec::new();
    for i in 0..cw.n_fwd {
        let o = f.at(u0, cw.lane_d(true, i));
        let lane = Frame::new(o, f.th);
        out.push(LaneSpec {
            lane,
            start: (-80.0 - u0, 120.0 - u0),
            extent: (0.0, len),
            speed: (0.75 * v_ref, 1.1 * v_ref),
        });
    }
    for i in 0..cw.n_back {
        let o = f.at(u1, cw.lane_d(false, i));
        let lane = Frame::new(o, f.th + std::f64::consts::PI);
        out.push(LaneSpec { lane, start: (30.0, u1 + 30.0), extent: (0.0, len), speed: (0.75 * v_ref, 1.05 * v_ref) });
    }
    out
}

fn main_road(rng: &mut Rng, min_fwd: usize, x0: f64, gaps: &Gaps) -> (Carriageway, Vec<super::road::RoadPoly>) {
    let w = lane_width(rng);
    let cw = Carriageway { w, n_fwd: min_fwd + rng.below(2) as usize, n_back: rng.below(3) as usize };
    let mut roads = Vec::new();
    add_carriageway(&mut roads, &Frame::new([0.0, 0.0], 0.0), &cw, x0, X1, gaps, ELEM_LANE_FREEWAY);
    (cw, roads)
}

/// The lead vehicle in the ego's lane brakes hard (−5 to −7 m/s²) at a random time, to a stop
/// or to a crawl; the ego keeps its distance and stops behind it.
pub(super) fn car_following(rng: &mut Rng) -> Built {
    let (cw, roads) = main_road(rng, 2, X0, &Gaps::default());
    let lane = Frame::new([X0, cw.lane_d(true, rng.below(cw.n_fwd as u64) as usize)], 0.0);
    let v_e = rng.range(12.0, 25.0);
    let ego = ego_dims(rng);
    let lead = car_dims(rng);
    let headway = rng.range(1.2, 2.5);
    let x_lead = 0.5 * ego.length + headway * v_e + 0.5 * lead.length;
    let v_l = v_e * rng.range(0.9, 1.05);
    let t_brake = (rng.range(2.0, 5.0) / DT).round() as usize;
    let a_brake = rng.range(-7.0, -5.0);
    let v_end = if rng.f64() < 0.6 { 0.0 } else { v_l * rng.range(0.2, 0.5) };
    let (s, v) =
        integrate(
            x_lead - X0,
            v_l,
            |t, _, v| {
                if t < t_brake || v <= v_end { 0.0 } else { a_brake.max((v_end - v) / DT) }
            },
        );
    let lead = Track::new(&Path::Line(lane), &s, &v, lead, false);
    let ego = plan_ego(lane, -X0, v_e, ego, &[&lead]);
    let lanes = straight_lanes(&Frame::new([0.0, 0.0], 0.0), &cw, X0, X1, v_e);
    Built { roads, tracks: vec![ego, lead], lanes, lane_widths: vec![cw.w] }
}

/// A vehicle from an adjacent lane cuts in front of the ego; when its centre crosses the lane
/// line the time gap (bumper to bumper over the ego's speed) is 0.8–2 s. It then slows a little.
pub(super) fn cut_in(rng: &mut Rng) -> Built {
    let (cw, roads) = main_road(rng, 2, X0, &Gaps::default());
    let i_e = rng.below(cw.n_fwd as u64) as usize;
    let i_c = if i_e == 0 {
        1
    } else if i_e + 1 == cw.n_fwd || rng.below(2) == 0 {
        i_e - 1
    } else {
        i_e + 1
    };
    let (d_e, d_c) = (cw.lane_d(true, i_e), cw.lane_d(true, i_c));
    let lane = Frame::new([X0, d_e], 0.0);
    let v_e = rng.range(12.0, 25.0);
    let ego = ego_dims(rng);
    let cut = car_dims(rng);
    let v_c = v_e * rng.range(0.75, 0.95);
    let gap_s = rng.range(0.8, 2.0);
    let k_cross = rng.range(25.0, 50.0).round() as usize;
    let t_cross = k_cross as f64 * DT;
    let t_lc = rng.range(1.8, 3.0);
    let l_lc = v_c * t_lc;
    let x_mid = v_e * t_cross + 0.5 * (ego.length + cut.length) + gap_s * v_e;
    let offsets = Offsets { knots: vec![[x_mid - 0.5 * l_lc, d_c], [x_mid + 0.5 * l_lc, d_e]] };
    let path = OffsetPath::new(Frame::new([0.0, 0.0], 0.0), offsets, X0, X1);
    let s0 = path.s_of_u(x_mid) - v_c * t_cross;
    let k_slow = k_cross + (0.5 * t_lc / DT).round() as usize;
    let k_slow_end = k_slow + rng.range(15.0, 30.0).round() as usize;
    let a_slow = rng.range(-3.5, -1.5);
    let (s, v) = integrate(s0, v_c, |t, _, _| if t >= k_slow && t < k_slow_end { a_slow } else { 0.0 });
    let cutter = Track::new(&Path::Offset(path), &s, &v, cut, false);
    let ego = plan_ego(lane, -X0, v_e, ego, &[&cutter]);
    let lanes = straight_lanes(&Frame::new([0.0, 0.0], 0.0), &cw, X0, X1, v_e);
    Built { roads, tracks: vec![ego, cutter], lanes, lane_widths: vec![cw.w] }
}

/// A vehicle on an on-ramp accelerates along the acceleration lane and merges into the ego's
/// (rightmost) lane close in front of it (0.2–1 s time gap), so the ego has to make room.
pub(super) fn merge(rng: &mut Rng) -> Built {
    let w = lane_width(rng);
    let n_fwd = 2 + rng.below(2) as usize;
    let d_right = -(n_fwd as f64 - 0.5) * w;
    let d_acc = d_right - w;
    let v_e = rng.range(14.0, 22.0);
    let ego = ego_dims(rng);
    let car = car_dims(rng);
    let v_r0 = v_e * rng.range(0.55, 0.75);
    let v_r1 = (v_e * rng.range(0.7, 0.9)).max(v_r0);
    let a_r = rng.range(0.5, 1.5);
    let k_m = rng.range(40.0, 65.0).round() as usize;
    let t_m = k_m as f64 * DT;
    let gap_s = rng.range(0.2, 1.0);
    let l_lc = v_r1 * rng.range(2.5, 3.5);
    let x_done = v_e * t_m + 0.5 * (ego.length + car.length) + gap_s * v_e;
    let u_m = x_done - l_lc;
    let u_b = u_m - rng.range(10.0, 30.0);
    let u_c = x_done + rng.range(10.0, 30.0);
    let u_d = u_c + rng.range(50.0, 70.0);
    let accel = |_: usize, _: f64, v: f64| if v < v_r1 { a_r.min((v_r1 - v) / DT) } else { 0.0 };
    let (s_rel, _) = integrate(0.0, v_r0, accel);
    let dist = s_rel[k_m];
    let l_ramp = rng.range(100.0, 130.0).max(dist - (x_done - u_b) + 15.0);
    let u_s = u_b - l_ramp;
    let d0 = d_acc - rng.range(10.0, 16.0);
    let x0 = X0.min(u_s - 10.0);
    let ramp = Ramp { u_s, u_b, u_c, u_d, d0, d_acc, w };

    let gaps = Gaps { right_edge: vec![(u_b, u_d)], ..Gaps::default() };
    let cw = Carriageway { w, n_fwd, n_back: rng.below(3) as usize };
    let f = Frame::new([0.0, 0.0], 0.0);
    let mut roads = Vec::new();
    add_carriageway(&mut roads, &f, &cw, x0, X1, &gaps, ELEM_LANE_FREEWAY);
    ramp.add(&mut roads, &f);

    let offsets = Offsets { knots: vec![[u_s, d0], [u_b, d_acc], [u_m, d_acc], [x_done, d_right]] };
    let path = OffsetPath::new(f, offsets, u_s, X1);
    let s0 = path.s_of_u(x_done) - dist;
    let (s, v) = integrate(s0, v_r0, accel);
    let merger = Track::new(&Path::Offset(path), &s, &v, car, false);
    let lane = Frame::new([x0, d_right], 0.0);
    let ego = plan_ego(lane, -x0, v_e, ego, &[&merger]);
    let lanes = straight_lanes(&f, &cw, x0, X1, v_e);
    Built { roads, tracks: vec![ego, merger], lanes, lane_widths: vec![w] }
}
