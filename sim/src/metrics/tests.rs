//! Hand-made episodes with hand-computed safety metrics.

use super::*;
use crate::perturb::{EgoPerturbation, ObjectPerturbation, Perturbation};
use crate::scene::Point;
use crate::threat::testkit::{CAR_L, edge, far_edge, scene, track, world};
use crate::world::dynamics::encode_action;

fn coast() -> u16 {
    encode_action(0.0, 0.0)
}

/// Brake at −4 m/s² until stopped, then hold (the bicycle's v̄ = v + ½a·dt is not clamped, so
/// braking at a standstill would creep backwards).
fn brake(w: &World) -> u16 {
    if w.speed[0] > 0.0 { encode_action(-4.0, 0.0) } else { coast() }
}

/// Drive the ego with `policy` until the episode is over, tracking metrics.
fn run(w: &mut World, mut policy: impl FnMut(&World) -> u16) -> EpisodeMetrics {
    let mut m = MetricsTracker::new(w);
    while !w.is_over() {
        let a = policy(w);
        w.step(&[a]);
        m.observe(w);
    }
    m.finish(w)
}

/// Bumper-to-bumper gap from the ego to object 1 (both on the x axis, object 1 ahead).
fn gap(w: &World) -> f32 {
    w.x[1] - w.x[0] - CAR_L as f32
}

fn far_goal(mut o: crate::scene::ObjectRecord) -> crate::scene::ObjectRecord {
    o.goal = Point { x: 1000.0, y: 1000.0, z: None };
    o
}

#[test]
fn rear_end_by_a_sped_up_follower_is_not_at_fault() {
    // Follower 8 m behind (3.5 m gap) at the ego's 5 m/s; with δv = +0.5 it replays at 7.5 m/s
    // and closes 0.25 m per step: contact after ~14 steps, from behind.
    let sc = scene(vec![track(0.0, 0.0, 0.0, 5.0), track(-8.0, 0.0, 0.0, 5.0)], vec![far_edge()]);
    let z =
        Perturbation::new(&[ObjectPerturbation { obj: 1, dv: 0.5, dt_s: 0.0 }], EgoPerturbation::default()).unwrap();
    let mut w = world(&sc, &z);
    let m = run(&mut w, |_| coast());
    assert!(m.collided, "{m:?}");
    assert_eq!(m.collision_kind, Some(CollisionKind::ActiveRear));
    assert_eq!(m.nc, 1.0);
    // The split: not at fault, rear-ended, with a vehicle.
    assert!(!m.at_fault && m.rear_ended() && !m.collided_vru, "{m:?}");
    assert!((14..=15).contains(&m.steps), "{m:?}");
    // The follower is behind, so it never counts for TTC.
    assert_eq!((m.ttc, m.dac, m.goal), (1.0, 1.0, false));
    // km: 5 m/s for `steps` steps.
    assert!((m.km - 5.0 * 0.1 * m.steps as f32 / 1000.0).abs() < 1e-6, "{m:?}");
}

#[test]
fn driving_into_a_slower_car_is_active_front_and_at_fault() {
    // Ego 10 m/s, a car ahead at 1 m/s (15.5 m gap): closes at 9 m/s.
    let sc = scene(vec![track(0.0, 0.0, 0.0, 10.0), track(20.0, 0.0, 0.0, 1.0)], vec![far_edge()]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let m = run(&mut w, |_| coast());
    assert!(m.collided);
    assert_eq!(m.collision_kind, Some(CollisionKind::ActiveFront));
    assert_eq!(m.nc, 0.0);
    assert!(m.at_fault && !m.rear_ended() && !m.collided_vru, "{m:?}");
    // It was ahead within 0.9 s well before contact.
    assert_eq!(m.ttc, 0.0);
    // 15.5 m / 9 m/s ≈ 1.72 s → contact on step 18.
    assert_eq!(m.steps, 18, "{m:?}");
}

#[test]
fn driving_into_a_stopped_car_is_stopped_track_at_fault() {
    // A car that drove up to x = 20 and stopped there at the episode start (not static: it
    // moved 5 m in its log). NAVSIM classifies a hit on a stopped track as stopped-track.
    let mut stopped = track(20.0, 0.0, 0.0, 0.0);
    for k in 0..10 {
        stopped.position[k].x = 20.0 - 0.5 * (10 - k) as f64;
        stopped.velocity[k] = [5.0, 0.0];
    }
    let sc = scene(vec![track(0.0, 0.0, 0.0, 10.0), stopped], vec![far_edge()]);
    assert!(!is_static_object(&sc, 1));
    let mut w = world(&sc, &Perturbation::ZERO);
    let m = run(&mut w, |_| coast());
    assert_eq!(m.collision_kind, Some(CollisionKind::StoppedTrack));
    assert_eq!((m.nc, m.ttc), (0.0, 0.0));
    // 15.5 m at 10 m/s: contact on step 16 (touching at 15.5 m may count on step 16 or 17).
    assert!((16..=17).contains(&m.steps), "{m:?}");
}

#[test]
fn driving_into_a_parked_car_scores_zero() {
    // A vehicle that never moves in its log is still a vehicle: NC 0, as NAVSIM scores any
    // vehicle (its 0.5 is for static classes, cones and barriers, which the scenes do not hold).
    let sc = scene(vec![track(0.0, 0.0, 0.0, 10.0), track(20.0, 0.0, 0.0, 0.0)], vec![far_edge()]);
    assert!(is_static_object(&sc, 1));
    let mut w = world(&sc, &Perturbation::ZERO);
    let m = run(&mut w, |_| coast());
    assert_eq!(m.collision_kind, Some(CollisionKind::StoppedTrack));
    assert!(m.at_fault);
    assert_eq!(m.nc, 0.0);
}

#[test]
fn crossing_a_road_edge_fails_dac() {
    // A road edge across the ego's path, 20 m ahead.
    let sc = scene(vec![far_goal(track(0.0, 0.0, 0.0, 10.0))], vec![edge(&[(20.0, -5.0), (20.0, 5.0)])]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let m = run(&mut w, |_| coast());
    assert!(m.off_road && !m.collided, "{m:?}");
    assert_eq!((m.dac, m.nc, m.ttc, m.steps), (0.0, 1.0, 1.0, 80));
    assert!((m.km - 0.08).abs() < 1e-5, "{m:?}");
}

#[test]
fn ttc_fails_when_closing_within_0_9_s_even_without_a_collision() {
    // Ego at 5 m/s towards a parked car 10 m ahead; it coasts until the gap is under 4.2 m
    // (at 4.0 m the 0.9 s projection covers 4.5 m: a hit), then brakes at −4 m/s² and stops
    // 3.12 m later (Σ 0.1·(4.8 − 0.4 i), i = 0..12), 0.88 m short.
    let sc = scene(vec![far_goal(track(0.0, 0.0, 0.0, 5.0)), track(14.5, 0.0, 0.0, 0.0)], vec![far_edge()]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let mut braking = false;
    let m = run(&mut w, |w| {
        braking |= gap(w) < 4.2;
        if braking { brake(w) } else { coast() }
    });
    assert!(!m.collided, "{m:?}");
    assert!((gap(&w) - 0.88).abs() < 0.01, "gap {}", gap(&w));
    assert_eq!((m.ttc, m.nc, m.dac), (0.0, 1.0, 1.0));
    // It first failed after 11 steps of 0.5 m (the gap 10 → 4.5 m, which the 0.9 s projection
    // just touches: a hit), at full speed, on car 1.
    let f = m.ttc_fail.expect("the failure is recorded");
    assert_eq!((f.step, f.object, f.ego_speed, f.object_speed), (11, 1, 5.0, 0.0), "{f:?}");
    assert!((f.gap_m - 4.5).abs() < 0.01, "{f:?}");
    // Braking at an 8 m gap keeps the 0.9 s projection clear: TTC = 1.
    let mut w = world(&sc, &Perturbation::ZERO);
    let mut braking = false;
    let m = run(&mut w, |w| {
        braking |= gap(w) < 8.2;
        if braking { brake(w) } else { coast() }
    });
    assert!((gap(&w) - 4.88).abs() < 0.01, "gap {}", gap(&w));
    assert_eq!((m.ttc, m.nc, m.ttc_fail), (1.0, 1.0, None));
}

#[test]
fn ttc_counts_the_half_plane_ahead_not_a_cone() {
    // Ours: an object counts when its moved centre is ahead of the moved ego (x > 0 in the ego
    // frame), a half-plane. A car beside the ego and 1 m ahead of it (62° off the heading, so
    // outside nuPlan's ±30° `is_agent_ahead` cone), boxes overlapping, counts: it is the cut-in
    // and merge conflict. The same car 1 m behind does not (a follower is never the ego's fault).
    use crate::threat::testkit::set_state;
    let sc = scene(vec![far_goal(track(0.0, 0.0, 0.0, 10.0)), track(0.0, 40.0, 0.0, 10.0)], vec![far_edge()]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let (x, y) = (w.x[0], w.y[0]);
    set_state(&mut w, 1, x + 1.0, y + 1.9, 0.0, 10.0);
    assert!((1.9f32).atan2(1.0).to_degrees() > 60.0);
    assert!(ttc_hit(&w, 0));
    set_state(&mut w, 1, x - 1.0, y + 1.9, 0.0, 10.0);
    assert!(!ttc_hit(&w, 0));
    // Beside and ahead but 2.1 m to the side (boxes 2 m wide, parallel): no overlap, no hit.
    set_state(&mut w, 1, x + 1.0, y + 2.1, 0.0, 10.0);
    assert!(!ttc_hit(&w, 0));
}

#[test]
fn expert_like_drive_scores_full_marks() {
    // The ego repeats its log: 5 m/s for 80 steps = the 40 m route.
    let sc = scene(vec![far_goal(track(0.0, 0.0, 0.0, 5.0)), track(0.0, 30.0, 0.0, 5.0)], vec![far_edge()]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let m = run(&mut w, |_| coast());
    let want = EpisodeMetrics { nc: 1.0, dac: 1.0, ttc: 1.0, ep: 1.0, steps: 80, km: m.km, ..Default::default() };
    assert_eq!(m, want);
    assert!((m.km - 0.04).abs() < 1e-5, "{m:?}");
    // With the goal at the route's end the episode stops ~2 m short; reaching it is EP = 1.
    let sc = scene(vec![track(0.0, 0.0, 0.0, 5.0)], vec![far_edge()]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let m = run(&mut w, |_| coast());
    assert!(m.goal && (76..=77).contains(&m.steps), "{m:?}");
    assert_eq!(m.ep, 1.0);
}

#[test]
fn stopping_halfway_gives_half_progress() {
    // 36 steps at 5 m/s (18 m), then braking: 3.12 m more. The far goal projects onto the
    // route's end (40 m), so the goal counts from 38 m: EP = 21.12 / 38 = 0.5558.
    let sc = scene(vec![far_goal(track(0.0, 0.0, 0.0, 5.0))], vec![far_edge()]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let x0 = w.x[0];
    let m = run(&mut w, |w| if w.step_idx < 36 { coast() } else { brake(w) });
    assert!((w.x[0] - x0 - 21.12).abs() < 0.01, "{}", w.x[0] - x0);
    assert!((m.ep - 21.12 / 38.0).abs() < 1e-3, "{m:?}");
    let (s, total) = route_progress(&sc, [w.x[0], w.y[0]]);
    assert!((total - 40.0).abs() < 1e-3 && (s - 21.12).abs() < 0.01, "{s} / {total}");
}

#[test]
fn progress_counts_from_where_the_ego_started() {
    // The same stop as above from a start shifted 10 m forward along the route (an ego start
    // offset): it stops at 31.12 m, but only 21.12 m of that is progress, over the 28 m from its
    // start to where the goal counts: EP = 21.12 / 28 = 0.7543 (from the logged start it would
    // have read 31.12 / 40 = 0.778, 10 m of it free).
    let sc = scene(vec![far_goal(track(0.0, 0.0, 0.0, 5.0))], vec![far_edge()]);
    let z = Perturbation::new(&[], EgoPerturbation { ds_m: 10.0, ..Default::default() }).unwrap();
    let mut w = world(&sc, &z);
    let x0 = w.x[0];
    let m = run(&mut w, |w| if w.step_idx < 36 { coast() } else { brake(w) });
    assert!((w.x[0] - x0 - 21.12).abs() < 0.01, "{}", w.x[0] - x0);
    assert!((m.ep - 21.12 / 28.0).abs() < 1e-3, "{m:?}");
}

#[test]
fn a_reached_goal_is_full_progress_by_the_distance_driven() {
    // The goal 30 m along a 40 m route: the ego at 5 m/s enters its 2 m radius at 28 m.
    let mut ego = track(0.0, 0.0, 0.0, 5.0);
    ego.goal = Point { x: ego.position[70].x, y: ego.position[70].y, z: None };
    let sc = scene(vec![ego], vec![far_edge()]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let x0 = w.x[0];
    let m = run(&mut w, |_| coast());
    assert!(m.goal, "{m:?}");
    let driven = w.x[0] - x0;
    assert!(driven > 27.99 && driven < 28.6, "{driven}");
    // 1 up to f32 rounding of the goal's position (the goal test is d < r).
    assert!(m.ep > 0.9999, "{m:?}");
    // Braking from step 47 (23.5 m) stops at 26.62 m, 1.4 m short of the radius: EP = 26.62 / 28.
    let mut w = world(&sc, &Perturbation::ZERO);
    let m = run(&mut w, |w| if w.step_idx < 47 { coast() } else { brake(w) });
    assert!(!m.goal);
    let driven = w.x[0] - x0;
    assert!((m.ep - driven / 28.0).abs() < 1e-3 && m.ep < 1.0, "{m:?} after {driven} m");
}

#[test]
fn short_logged_route_gives_full_progress() {
    let sc = scene(vec![track(0.0, 0.0, 0.0, 0.0)], vec![far_edge()]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let m = run(&mut w, |_| coast());
    assert_eq!((m.ep, m.km, m.ttc), (1.0, 0.0, 1.0));
}

#[test]
fn route_projection_clamps_to_the_ends() {
    let sc = scene(vec![track(0.0, 0.0, 0.0, 5.0)], vec![far_edge()]);
    let o = &sc.objects;
    let i0 = ObjectLogs::at(0, EPISODE_START_STEP);
    let (x0, y0) = (o.x[i0], o.y[i0]);
    let (s, total) = route_progress(&sc, [x0 - 10.0, y0 + 3.0]);
    assert!(s == 0.0 && (total - 40.0).abs() < 1e-3, "{s} / {total}");
    let (s, total) = route_progress(&sc, [x0 + 55.0, y0 - 1.0]);
    assert!((s - 40.0).abs() < 1e-3 && (total - 40.0).abs() < 1e-3);
    let (s, _) = route_progress(&sc, [x0 + 12.3, y0 + 2.0]);
    assert!((s - 12.3).abs() < 1e-3, "{s}");
}

#[test]
fn collision_classification_rules() {
    let ego = Obb::new(0.0, 0.0, 0.0, 4.5, 2.0);
    let ahead = Obb::new(4.0, 0.0, 0.0, 4.5, 2.0);
    let behind = Obb::new(-4.0, 0.0, 0.0, 4.5, 2.0);
    // Rotated 90° beside the ego: spans x ∈ [−1, 1], clear of the front edge at x = 2.25.
    let side = Obb::new(0.0, 1.9, std::f32::consts::FRAC_PI_2, 4.5, 2.0);
    assert_eq!(classify_collision(&ego, 5.0, &ahead, 3.0), CollisionKind::ActiveFront);
    assert_eq!(classify_collision(&ego, 5.0, &behind, 7.0), CollisionKind::ActiveRear);
    assert_eq!(classify_collision(&ego, 5.0, &side, 3.0), CollisionKind::ActiveLateral);
    assert_eq!(classify_collision(&ego, 0.01, &ahead, 3.0), CollisionKind::StoppedEgo);
    assert_eq!(classify_collision(&ego, 5.0, &ahead, 0.0), CollisionKind::StoppedTrack);
    // Heading matters: the same box ahead hits the front of an ego facing +x, the rear of one
    // facing −x.
    let flipped = Obb { heading: std::f32::consts::PI, ..ego };
    assert_eq!(classify_collision(&flipped, 5.0, &ahead, 3.0), CollisionKind::ActiveRear);
    for (kind, on, off) in [
        (CollisionKind::StoppedEgo, false, false),
        (CollisionKind::StoppedTrack, true, true),
        (CollisionKind::ActiveRear, false, false),
        (CollisionKind::ActiveFront, true, true),
        (CollisionKind::ActiveLateral, false, true),
    ] {
        assert_eq!((at_fault(kind, false), at_fault(kind, true)), (on, off), "{kind:?}");
    }
}

#[test]
fn driving_into_a_walking_pedestrian_is_an_at_fault_vru_collision() {
    // Ego 10 m/s, a pedestrian ahead walking the same way at 1 m/s (20 m apart): the same
    // geometry as the slower car above, so contact on step 18, front first, at fault.
    let mut ped = track(20.0, 0.0, 0.0, 1.0);
    ped.kind = "pedestrian".into();
    ped.width = 0.8;
    ped.length = 0.8;
    let sc = scene(vec![track(0.0, 0.0, 0.0, 10.0), ped], vec![far_edge()]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let m = run(&mut w, |_| coast());
    assert!(m.collided && m.collided_vru && m.at_fault && !m.rear_ended(), "{m:?}");
    assert_eq!(m.collision_kind, Some(CollisionKind::ActiveFront));
    assert_eq!(m.nc, 0.0);
}

#[test]
fn static_objects_are_parked_vehicles_only() {
    let mut ped = track(0.0, 20.0, 0.0, 0.0);
    ped.kind = "pedestrian".into();
    let mut jitter = track(0.0, -20.0, 0.0, 0.0);
    jitter.position[50].x += 0.4;
    let sc = scene(
        vec![track(0.0, 0.0, 0.0, 5.0), track(10.0, 10.0, 0.0, 0.0), ped, jitter, track(30.0, 5.0, 0.0, 0.1)],
        vec![far_edge()],
    );
    assert!(!is_static_object(&sc, 0));
    assert!(is_static_object(&sc, 1));
    assert!(!is_static_object(&sc, 2));
    assert!(is_static_object(&sc, 3));
    // 0.1 m/s over 9 s moves 0.9 m.
    assert!(!is_static_object(&sc, 4));
    assert!(!is_static_object(&sc, 99));
}

#[test]
fn observing_stops_after_the_episode_ends_and_serde_names() {
    let sc = scene(vec![track(0.0, 0.0, 0.0, 10.0), track(20.0, 0.0, 0.0, 1.0)], vec![far_edge()]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let mut m = MetricsTracker::new(&w);
    while !w.is_over() {
        w.step(&[coast()]);
        m.observe(&w);
    }
    // Extra observations (e.g. a batch still stepping) change nothing.
    let before = m.clone().finish(&w);
    w.step(&[coast()]);
    m.observe(&w);
    assert_eq!(m.finish(&w), before);
    let json = serde_json::to_string(&before).unwrap();
    assert!(json.contains("\"collision_kind\":\"active_front\""), "{json}");
    assert_eq!(serde_json::from_str::<EpisodeMetrics>(&json).unwrap(), before);
}
