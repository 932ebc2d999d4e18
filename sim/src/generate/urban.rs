//! Urban families: an intersection with crossing traffic, and a pedestrian on a crosswalk.
//!
//! Local frame as in `highway`: the main road runs along +x, the ego starts at x = 0. The
//! crossing road runs along +y through x = `xc`; its road edges (and the main road's) stop at
//! the corners of the intersection box.

use super::Built;
use super::check::{LaneSpec, collide};
use super::highway::{X0, X1, car_dims, ego_dims, lane_width, plan_ego, straight_lanes};
use super::kin::{DT, Dims, Frame, Path, Track, integrate};
use super::road::{Carriageway, ELEM_LANE_SURFACE, Gaps, add_carriageway, add_crosswalk};
use crate::rng::Rng;
use std::f64::consts::FRAC_PI_2;

/// Crossing-road extent in y.
const Y0: f64 = -150.0;
const Y1: f64 = 150.0;

/// Crossing traffic (one to three vehicles at constant speed, in either direction) passes
/// through the intersection; one of them reaches the ego's lane about when the ego would, so
/// the ego yields and goes after it.
pub(super) fn intersection(rng: &mut Rng) -> Built {
    let cw = Carriageway { w: lane_width(rng), n_fwd: 1 + rng.below(2) as usize, n_back: 1 + rng.below(2) as usize };
    let cx = Carriageway { w: lane_width(rng), n_fwd: 1 + rng.below(2) as usize, n_back: 1 + rng.below(2) as usize };
    let v_e = rng.range(8.0, 14.0);
    let t_arr = rng.range(3.0, 5.0);
    let xc = v_e * t_arr;
    let main = Frame::new([0.0, 0.0], 0.0);
    // Crossing frame: u = y, d = xc − x (northbound lanes lie east of xc).
    let cross = Frame::new([xc, 0.0], FRAC_PI_2);
    let box_x = (xc - cx.left_d(), xc - cx.right_d());
    let box_y = (cw.right_d(), cw.left_d());
    let mut roads = Vec::new();
    let gm = Gaps { right_edge: vec![box_x], left_edge: vec![box_x], lines: vec![box_x] };
    add_carriageway(&mut roads, &main, &cw, X0, X1, &gm, ELEM_LANE_SURFACE);
    let gx = Gaps { right_edge: vec![box_y], left_edge: vec![box_y], lines: vec![box_y] };
    add_carriageway(&mut roads, &cross, &cx, Y0, Y1, &gx, ELEM_LANE_SURFACE);

    let d_e = cw.lane_d(true, rng.below(cw.n_fwd as u64) as usize);
    // A crossing lane's straight path: northbound from Y0 or southbound from Y1.
    let cross_lane = |north: bool, i: usize| {
        if north {
            Frame::new(cross.at(Y0, cx.lane_d(true, i)), FRAC_PI_2)
        } else {
            Frame::new(cross.at(Y1, cx.lane_d(false, i)), -FRAC_PI_2)
        }
    };
    let n_hazards = 1 + rng.below(3) as usize;
    let mut hazards: Vec<Track> = Vec::new();
    let t_first = t_arr + rng.range(-0.5, 0.5);
    for k in 0..n_hazards * 3 {
        if hazards.len() == n_hazards {
            break;
        }
        let north = rng.below(2) == 0;
        let i = rng.below(if north { cx.n_fwd } else { cx.n_back } as u64) as usize;
        let v = rng.range(7.0, 13.0);
        let t_pass =
            if k == 0 { t_first } else { t_first + (rng.range(2.5, 4.5) * if rng.below(2) == 0 { -1.0 } else { 1.0 }) };
        if !(0.3..=8.5).contains(&t_pass) {
            continue;
        }
        // Arc length at which the centre is on the ego's lane centre (y = d_e).
        let s_pass = if north { d_e - Y0 } else { Y1 - d_e };
        let (s, vv) = integrate(s_pass - v * t_pass, v, |_, _, _| 0.0);
        let tr = Track::new(&Path::Line(cross_lane(north, i)), &s, &vv, car_dims(rng), false);
        if k == 0 || !hazards.iter().any(|h| collide(h, &tr)) {
            hazards.push(tr);
        }
    }
    let lane = Frame::new([X0, d_e], 0.0);
    let refs: Vec<&Track> = hazards.iter().collect();
    let ego = plan_ego(lane, -X0, v_e, ego_dims(rng), &refs);

    let mut lanes = straight_lanes(&main, &cw, X0, X1, v_e);
    let len = Y1 - Y0;
    for (north, n) in [(true, cx.n_fwd), (false, cx.n_back)] {
        for i in 0..n {
            lanes.push(LaneSpec {
                lane: cross_lane(north, i),
                start: (10.0, 90.0),
                extent: (0.0, len),
                speed: (6.0, 12.0),
            });
        }
    }
    let mut tracks = vec![ego];
    tracks.extend(hazards);
    Built { roads, tracks, lanes, lane_widths: vec![cw.w, cx.w] }
}

/// A pedestrian waits at the kerb, then walks across the road on the crosswalk, reaching the
/// ego's lane about when the ego would reach the crosswalk; the ego slows or stops for them.
pub(super) fn pedestrian_crossing(rng: &mut Rng) -> Built {
    let cw = Carriageway { w: lane_width(rng), n_fwd: 1 + rng.below(2) as usize, n_back: rng.below(3) as usize };
    let v_e = rng.range(7.0, 13.0);
    let t_arr = rng.range(3.0, 5.0);
    let x_cw = v_e * t_arr;
    let cw_width = rng.range(3.0, 4.5);
    let main = Frame::new([0.0, 0.0], 0.0);
    let mut roads = Vec::new();
    add_carriageway(&mut roads, &main, &cw, X0, X1, &Gaps::default(), ELEM_LANE_SURFACE);
    add_crosswalk(&mut roads, &main, x_cw - 0.5 * cw_width, x_cw + 0.5 * cw_width, cw.right_d(), cw.left_d());

    let d_e = cw.lane_d(true, rng.below(cw.n_fwd as u64) as usize);
    let ped = Dims { length: rng.range(0.6, 0.9), width: rng.range(0.6, 0.9), height: rng.range(1.55, 1.9) };
    let from_right = rng.below(2) == 0;
    let kerb = 1.5;
    let (d_start, th) = if from_right { (cw.right_d() - kerb, FRAC_PI_2) } else { (cw.left_d() + kerb, -FRAC_PI_2) };
    let x_p = x_cw + rng.range(-0.25, 0.25) * cw_width;
    let walk = Frame::new([x_p, d_start], th);
    let total = cw.left_d() - cw.right_d() + 2.0 * kerb;
    let v_p = rng.range(1.0, 1.6);
    let a_p = 1.0;
    let t_hit = t_arr + rng.range(-1.0, 0.5);
    let dist = (d_e - d_start).abs();
    let d_acc = v_p * v_p / (2.0 * a_p);
    let t_need = if dist >= d_acc { v_p / a_p + (dist - d_acc) / v_p } else { (2.0 * dist / a_p).sqrt() };
    let (s0, v0, k_go) = if t_hit >= t_need {
        (0.0, 0.0, ((t_hit - t_need) / DT).round() as usize)
    } else {
        ((dist - v_p * t_hit).max(0.0), v_p, 0)
    };
    let mut stopping = false;
    let (s, v) = integrate(s0, v0, |t, s, v| {
        stopping |= t >= k_go && s + v * v / (2.0 * a_p) >= total;
        if t < k_go {
            0.0
        } else if stopping {
            -a_p
        } else {
            a_p.min((v_p - v) / DT)
        }
    });
    let pedestrian = Track::new(&Path::Line(walk), &s, &v, ped, true);
    let lane = Frame::new([X0, d_e], 0.0);
    let ego = plan_ego(lane, -X0, v_e, ego_dims(rng), &[&pedestrian]);
    let lanes = straight_lanes(&main, &cw, X0, X1, v_e);
    Built { roads, tracks: vec![ego, pedestrian], lanes, lane_widths: vec![cw.w] }
}
