//! Golden and property tests for the step and rollout threat.

use super::testkit::{far_edge, local, scene, set_state, track, world};
use super::*;
use crate::perturb::Perturbation;
use crate::rng::Rng;

fn close(a: f32, b: f32, tol: f32) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn default_config_validates_and_bad_config_lists_every_problem() {
    assert!(ThreatConfig::default().validate().is_ok());
    let bad = ThreatConfig { w_ttc: -0.1, top_k: 0, beta: f32::NAN, edge_scale_m: 0.0, ..Default::default() };
    let e = bad.validate().unwrap_err();
    // w_ttc < 0, the sum is 0.6, edge_scale, top_k, beta.
    assert_eq!(e.0.len(), 5, "{e}");
    let off = ThreatConfig { w_dist: 0.2, ..Default::default() };
    assert_eq!(off.validate().unwrap_err().0.len(), 1);
    let json = serde_json::to_string(&ThreatConfig::default()).unwrap();
    let back: ThreatConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back, ThreatConfig::default());
    assert!(serde_json::from_str::<ThreatConfig>(r#"{"w_bogus": 1}"#).is_err());
}

#[test]
fn golden_threat_of_a_hand_made_series() {
    let c = [0.1, 0.5, 0.2, 0.9, 0.4];
    let cfg = ThreatConfig { top_k: 3, ..Default::default() };
    // Top-3 = {0.9, 0.5, 0.4}: C = 1.8 / 3 = 0.6.
    assert!(close(criticality(&c, 3), 0.6, 1e-6));
    // |0.5−0.1| + |0.2−0.5| + |0.9−0.2| + |0.4−0.9| = 0.4 + 0.3 + 0.7 + 0.5 = 1.9; V = 1.9 / 4 = 0.475.
    assert!(close(instability(&c), 0.475, 1e-6));
    // ξ = 0.6 · (1 + 0.5·0.475) / 1.5 = 0.6 · 1.2375 / 1.5 = 0.495.
    assert!(close(threat(&c, &cfg), 0.495, 1e-6));
    // Default k = 10 > 5 values: k' = 5, C = 2.1 / 5 = 0.42, ξ = 0.42 · 1.2375 / 1.5 = 0.3465.
    assert!(close(threat(&c, &ThreatConfig::default()), 0.3465, 1e-6));
}

#[test]
fn rollout_shorter_than_k() {
    let c = [0.2, 0.6];
    let cfg = ThreatConfig::default();
    // k' = min(10, 2) = 2: C = 0.8 / 2 = 0.4; V = 0.4 / 1 = 0.4; ξ = 0.4 · 1.2 / 1.5 = 0.32.
    assert!(close(criticality(&c, cfg.top_k), 0.4, 1e-6));
    assert!(close(instability(&c), 0.4, 1e-6));
    assert!(close(threat(&c, &cfg), 0.32, 1e-6));
    // Δξ against the series above: 0.3465 − 0.32 = 0.0265.
    assert!(close(delta_threat(&[0.1, 0.5, 0.2, 0.9, 0.4], &c, &cfg), 0.0265, 1e-6));
}

#[test]
fn empty_single_and_degenerate_series() {
    let cfg = ThreatConfig::default();
    assert_eq!(criticality(&[], 10), 0.0);
    assert_eq!(instability(&[]), 0.0);
    assert_eq!(threat(&[], &cfg), 0.0);
    assert_eq!(delta_threat(&[], &[], &cfg), 0.0);
    assert_eq!(criticality(&[0.3, 0.9], 0), 0.0);
    // One value: C = 0.6, V = 0, ξ = 0.6 / 1.5 = 0.4.
    assert_eq!(instability(&[0.6]), 0.0);
    assert!(close(threat(&[0.6], &cfg), 0.4, 1e-6));
    // NaN counts as 0.
    assert!(close(criticality(&[f32::NAN, 0.5], 1), 0.5, 1e-6));
    assert!(close(instability(&[f32::NAN, 0.5]), 0.5, 1e-6));
}

#[test]
fn criticality_matches_a_sort_on_every_path() {
    let mut rng = Rng::new(7);
    let c: Vec<f32> = (0..200).map(|_| rng.f32()).collect();
    let mut sorted = c.clone();
    sorted.sort_by(|a, b| b.total_cmp(a));
    for k in [1, 2, 10, 64, 65, 100, 136, 137, 150, 199, 200, 300] {
        let kk = k.min(c.len());
        let want = sorted[..kk].iter().sum::<f32>() / kk as f32;
        assert!(close(criticality(&c, k), want, 1e-4), "k = {k}");
    }
    // Ties and repeated maxima.
    assert!(close(criticality(&[0.5, 0.5, 0.5, 0.1], 2), 0.5, 1e-6));
    assert!(close(criticality(&[0.1, 0.2, 0.9, 0.9], 3), 2.0 / 3.0, 1e-6));
}

/// Two 4.5 × 2 m cars head-on on the x axis, 5 m apart (bumper to bumper), closing at 10 m/s.
fn head_on_world() -> World {
    let sc = scene(vec![track(0.0, 0.0, 0.0, 5.0), track(30.0, 0.0, std::f64::consts::PI, 5.0)], vec![far_edge()]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let [x0, y0] = local(&sc, 0.0, 0.0);
    set_state(&mut w, 0, x0, y0, 0.0, 5.0);
    set_state(&mut w, 1, x0 + 9.5, y0, std::f32::consts::PI, 5.0);
    w
}

#[test]
fn head_on_ttc_golden() {
    let w = head_on_world();
    let s = step_threat(&w, &ThreatConfig::default());
    // The 5 m gap closes at 10 m/s: TTC = 0.5 s, c_ttc = 1 − 0.5/4 = 0.875.
    assert!(close(s.ttc_min_s, 0.5, 2e-3), "{s:?}");
    assert!(close(s.c_ttc, 0.875, 1e-3), "{s:?}");
    // d_min = 5 m: c_dist = 1 − 5/10 = 0.5. The edge is ~1 km away: c_edge = 0.
    assert!(close(s.d_min_m, 5.0, 1e-4) && close(s.c_dist, 0.5, 1e-4), "{s:?}");
    assert_eq!((s.c_edge, s.d_edge_m, s.c_col, s.c_off), (0.0, 2.0, 0.0, 0.0));
    // c_t = 0.30·0.875 + 0.15·0.5 = 0.3375.
    assert!(close(s.c_t, 0.3375, 1e-3), "{s:?}");
}

#[test]
fn removed_ego_uses_its_last_state() {
    let mut w = head_on_world();
    let before = step_threat(&w, &ThreatConfig::default());
    let ego = w.ego_obj();
    w.present[ego] = false;
    assert_eq!(step_threat(&w, &ThreatConfig::default()), before);
}

#[test]
fn no_threat_when_far_and_separating() {
    let sc = scene(vec![track(0.0, 0.0, 0.0, 5.0), track(-40.0, 0.0, std::f64::consts::PI, 5.0)], vec![far_edge()]);
    let w = world(&sc, &Perturbation::ZERO);
    let s = step_threat(&w, &ThreatConfig::default());
    assert_eq!(s.ttc_min_s, f32::INFINITY);
    assert_eq!((s.c_ttc, s.c_dist, s.c_edge, s.c_col, s.c_off, s.c_t), (0.0, 0.0, 0.0, 0.0, 0.0, 0.0));
    assert_eq!(s.d_min_m, 10.0);
    // A follower at the same speed never closes in.
    let sc = scene(vec![track(0.0, 0.0, 0.0, 5.0), track(-12.0, 0.0, 0.0, 5.0)], vec![far_edge()]);
    let s = step_threat(&world(&sc, &Perturbation::ZERO), &ThreatConfig::default());
    assert_eq!((s.ttc_min_s, s.c_ttc), (f32::INFINITY, 0.0));
    assert!(close(s.d_min_m, 7.5, 1e-4), "{s:?}");
}

#[test]
fn collision_off_road_and_edge_terms() {
    // The ego's box edge is 1 m from a road edge along y = 2: c_edge = 1 − 1/2 = 0.5.
    let sc = scene(
        vec![track(0.0, 0.0, 0.0, 0.0), track(0.0, 40.0, 0.0, 0.0)],
        vec![super::testkit::edge(&[(-20.0, 2.0), (20.0, 2.0)])],
    );
    let mut w = world(&sc, &Perturbation::ZERO);
    let s = step_threat(&w, &ThreatConfig::default());
    assert!(close(s.d_edge_m, 1.0, 1e-4) && close(s.c_edge, 0.5, 1e-4), "{s:?}");
    assert!(close(s.c_t, 0.05, 1e-5), "{s:?}");
    // Overlapping now (TTC = 0, d = 0), collided and off-road:
    // c_t = 0.30·1 + 0.15·1 + 0.10·0.5 + 0.30·1 + 0.15·1 = 0.95.
    let [x, y] = [w.x[0], w.y[0]];
    set_state(&mut w, 1, x + 3.0, y, 0.0, 0.0);
    w.events[0].collided_with = Some(1);
    w.events[0].off_road = true;
    let s = step_threat(&w, &ThreatConfig::default());
    assert_eq!((s.ttc_min_s, s.c_ttc, s.d_min_m, s.c_dist, s.c_col, s.c_off), (0.0, 1.0, 0.0, 1.0, 1.0, 1.0));
    assert!(close(s.c_t, 0.95, 1e-5), "{s:?}");
    // Objects that overlapped the ego at t₀ are ignored.
    w.ego_ignore[1] = true;
    let s = step_threat(&w, &ThreatConfig::default());
    assert_eq!((s.ttc_min_s, s.c_dist), (f32::INFINITY, 0.0));
}

#[test]
fn accountable_only_skips_followers_and_not_at_fault_collisions() {
    let acc = ThreatConfig { accountable_only: true, ..Default::default() };
    // A follower 7.5 m behind (box gap) closing at 5 m/s: TTC 1.5 s under the paper's terms,
    // nothing when only the ego's accountable threats count.
    let sc = scene(vec![track(0.0, 0.0, 0.0, 5.0), track(-12.0, 0.0, 0.0, 10.0)], vec![far_edge()]);
    let w = world(&sc, &Perturbation::ZERO);
    let sym = step_threat(&w, &ThreatConfig::default());
    assert!(close(sym.ttc_min_s, 1.5, 2e-3) && close(sym.d_min_m, 7.5, 1e-4), "{sym:?}");
    let s = step_threat(&w, &acc);
    assert_eq!((s.ttc_min_s, s.c_ttc, s.c_dist, s.c_t), (f32::INFINITY, 0.0, 0.0, 0.0), "{s:?}");
    // The same car 12 m ahead, approached at 5 m/s, counts in both.
    let sc = scene(vec![track(0.0, 0.0, 0.0, 10.0), track(12.0, 0.0, 0.0, 5.0)], vec![far_edge()]);
    let w = world(&sc, &Perturbation::ZERO);
    assert_eq!(step_threat(&w, &acc), step_threat(&w, &ThreatConfig::default()));
    assert!(step_threat(&w, &acc).c_ttc > 0.0);
    // Rear-ended while moving (active-rear): c_col = 1 under the paper's terms, 0 here; the
    // ego's front into a slower car ahead (active-front, at fault): 1 in both.
    let sc = scene(vec![track(0.0, 0.0, 0.0, 5.0), track(-20.0, 0.0, 0.0, 8.0)], vec![far_edge()]);
    let mut w = world(&sc, &Perturbation::ZERO);
    let [x, y] = [w.x[0], w.y[0]];
    set_state(&mut w, 1, x - 4.4, y, 0.0, 8.0);
    w.events[0].collided_with = Some(1);
    assert_eq!(step_threat(&w, &ThreatConfig::default()).c_col, 1.0);
    assert_eq!(step_threat(&w, &acc).c_col, 0.0);
    set_state(&mut w, 1, x + 4.4, y, 0.0, 2.0);
    assert_eq!((step_threat(&w, &ThreatConfig::default()).c_col, step_threat(&w, &acc).c_col), (1.0, 1.0));
}

#[test]
fn step_threat_serde_round_trip_keeps_infinity() {
    let s = StepThreat { ttc_min_s: f32::INFINITY, d_min_m: 10.0, d_edge_m: 2.0, ..Default::default() };
    let json = serde_json::to_string(&s).unwrap();
    assert!(json.contains("\"ttc_min_s\":null"), "{json}");
    assert_eq!(serde_json::from_str::<StepThreat>(&json).unwrap(), s);
    let s = StepThreat { ttc_min_s: 1.25, ..s };
    assert_eq!(serde_json::from_str::<StepThreat>(&serde_json::to_string(&s).unwrap()).unwrap(), s);
}

/// First overlap by dense sampling (every `dt`), and how long the first overlap lasts.
fn brute_first_overlap(a: &Obb, va: [f32; 2], b: &Obb, vb: [f32; 2], horizon: f32, dt: f32) -> Option<(f32, f32)> {
    let at = |o: &Obb, v: [f32; 2], t: f32| Obb { cx: o.cx + v[0] * t, cy: o.cy + v[1] * t, ..*o };
    let n = (horizon / dt).round() as usize;
    let first = (0..=n).map(|i| i as f32 * dt).find(|&t| at(a, va, t).intersects(&at(b, vb, t)))?;
    let last = (0..=n)
        .map(|i| i as f32 * dt)
        .filter(|&t| t >= first)
        .take_while(|&t| at(a, va, t).intersects(&at(b, vb, t)))
        .last();
    Some((first, last.unwrap_or(first) - first))
}

#[test]
fn time_to_overlap_matches_dense_sampling() {
    let mut rng = Rng::new(11);
    let (mut hits, mut between_samples) = (0, 0);
    let cases = 3000;
    for _ in 0..cases {
        let obb = |r: &mut Rng| {
            let (cx, cy) = (r.range(-25.0, 25.0) as f32, r.range(-25.0, 25.0) as f32);
            Obb::new(cx, cy, r.range(-3.2, 3.2) as f32, r.range(0.6, 6.0) as f32, r.range(0.6, 2.5) as f32)
        };
        let (a, b) = (obb(&mut rng), obb(&mut rng));
        let vel = |r: &mut Rng| [r.range(-15.0, 15.0) as f32, r.range(-15.0, 15.0) as f32];
        let (va, vb) = (vel(&mut rng), vel(&mut rng));
        let got = time_to_overlap(&a, va, &b, vb, 4.0);
        let dt = 0.002;
        match (got, brute_first_overlap(&a, va, &b, vb, 4.0, dt)) {
            (Some(t), Some((tb, _))) => {
                hits += 1;
                // The sampled entry is the first sample at or after the true one.
                assert!(t <= tb + 1e-4 && tb - t <= dt + 1e-4, "got {t}, sampled {tb}: {a:?} {va:?} {b:?} {vb:?}");
            }
            (None, Some((tb, len))) => panic!("missed an overlap at {tb} lasting {len}: {a:?} {va:?} {b:?} {vb:?}"),
            // An overlap shorter than the sampling step (a grazing touch): parry agrees just
            // inside it.
            (Some(t), None) => {
                between_samples += 1;
                let fine = brute_first_overlap(&a, va, &b, vb, 4.0, 1e-5);
                assert!(
                    fine.is_some_and(|(tf, _)| (tf - t).abs() < 1e-3),
                    "got {t}, parry finds {fine:?}: {a:?} {va:?} {b:?} {vb:?}"
                );
            }
            (None, None) => {}
        }
    }
    assert!(hits > cases / 20, "only {hits} of {cases} random cases overlapped");
    assert!(between_samples * 100 < hits, "{between_samples} sub-sample overlaps of {hits}");
}

#[test]
fn time_to_overlap_edge_cases() {
    let a = Obb::new(0.0, 0.0, 0.0, 4.5, 2.0);
    // Overlapping now.
    assert_eq!(time_to_overlap(&a, [0.0; 2], &Obb::new(1.0, 0.5, 0.3, 4.5, 2.0), [0.0; 2], 4.0), Some(0.0));
    // Relatively static and apart.
    assert_eq!(time_to_overlap(&a, [3.0, 0.0], &Obb::new(10.0, 0.0, 0.0, 4.5, 2.0), [3.0, 0.0], 4.0), None);
    // Beyond the horizon: a 40 m gap closing at 5 m/s needs 8 s.
    assert_eq!(time_to_overlap(&a, [5.0, 0.0], &Obb::new(44.5, 0.0, 0.0, 4.5, 2.0), [0.0, 0.0], 4.0), None);
    // A passing car 2.5 m to the side (boxes 0.5 m apart laterally) never touches.
    assert_eq!(time_to_overlap(&a, [0.0, 0.0], &Obb::new(20.0, 2.5, 0.0, 4.5, 2.0), [-10.0, 0.0], 4.0), None);
    // Bad horizons.
    assert_eq!(time_to_overlap(&a, [0.0; 2], &a, [0.0; 2], f32::NAN), None);
    assert_eq!(time_to_overlap(&a, [0.0; 2], &a, [0.0; 2], -1.0), None);
}
