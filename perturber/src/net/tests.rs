use super::*;
use crate::testutil::{random_features, random_z_pi, tiny_cfg};

fn vec2(t: &Tensor) -> Vec<Vec<f32>> {
    t.to_vec2().unwrap()
}

#[test]
fn masked_softmax_golden() {
    let dev = Device::Cpu;
    // Row 0: softmax of (1, 2, 3) with a padded 100 → (0.0900306, 0.2447285, 0.6652410, 0).
    // Row 1: nothing valid → all 0, no NaN.
    let logits = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 100.0, 5.0, -7.0, 0.0, 1e30], (2, 4), &dev).unwrap();
    let mask = Tensor::from_slice(&[1.0f32, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0], (2, 4), &dev).unwrap();
    let w = vec2(&masked_softmax(&logits, &mask).unwrap());
    let want = [0.090_030_6, 0.244_728_5, 0.665_241];
    for (got, want) in w[0].iter().zip(want) {
        assert!((got - want).abs() < 1e-6, "{w:?}");
    }
    assert_eq!(w[0][3], 0.0);
    assert_eq!(w[1], vec![0.0; 4]);
}

#[test]
fn padded_objects_get_exactly_zero_weight_and_change_nothing() {
    let cfg = tiny_cfg();
    let net = GNet::new(cfg, 3, &Device::Cpu).unwrap();
    let feats = [random_features(3, 2, 1), random_features(0, 0, 2), random_features(32, 5, 3)];
    let z_pi = random_z_pi(3, cfg.latent_in, 4);
    let batch = FeatureBatch::from_features(&feats).unwrap();
    let out = net.forward(&batch, &z_pi, None).unwrap();
    let (attn, w) = (vec2(&out.attn), vec2(&out.obj_weights));
    for (b, f) in feats.iter().enumerate() {
        for s in 0..N_MAX {
            if s >= f.num_objects {
                assert_eq!((attn[b][s], w[b][s]), (0.0, 0.0), "scene {b} slot {s}");
            } else {
                assert!(attn[b][s] > 0.0 && w[b][s] > 0.0);
            }
        }
        let total: f32 = attn[b].iter().sum();
        assert!((total - if f.num_objects > 0 { 1.0 } else { 0.0 }).abs() < 1e-5);
    }
    // A scene without objects: c_obj = 0 exactly, finite outputs, only the ego dimensions used.
    let c_obj = vec2(&out.c_obj);
    assert!(c_obj[1].iter().all(|&v| v == 0.0));
    assert!(vec2(&out.mu).iter().flatten().chain(vec2(&out.log_std).iter().flatten()).all(|v| v.is_finite()));
    assert!(out.selections[1].is_empty());
    assert_eq!(vec2(&out.mask)[1].iter().sum::<f32>(), 4.0);
    // Garbage in the padded object and road slots changes no output bit.
    let mut dirty = batch.clone();
    for (b, f) in feats.iter().enumerate().take(2) {
        for s in f.num_objects..N_MAX {
            for d in 0..OBJ_DIM {
                dirty.obj[(b * N_MAX + s) * OBJ_DIM + d] = 1e3 * (d as f32 + 1.0);
            }
        }
    }
    for s in 2..5 {
        dirty.road[s * ROAD_DIM..(s + 1) * ROAD_DIM].fill(-50.0);
    }
    let out2 = net.forward(&dirty, &z_pi, None).unwrap();
    assert_eq!(vec2(&out.mu), vec2(&out2.mu));
    assert_eq!(vec2(&out.log_std), vec2(&out2.log_std));
    assert_eq!(out.selections, out2.selections);
}

#[test]
fn shapes_init_selection_and_determinism() {
    let cfg = GNetConfig { k: 4, ..tiny_cfg() };
    let net = GNet::new(cfg, 7, &Device::Cpu).unwrap();
    let feats = [random_features(3, 5, 1), random_features(10, 1, 2)];
    let z_pi = random_z_pi(2, cfg.latent_in, 3);
    let batch = FeatureBatch::from_features(&feats).unwrap();
    let out = net.forward(&batch, &z_pi, None).unwrap();
    assert_eq!(out.mu.dims(), &[2, Z_DIM]);
    assert_eq!(out.log_std.dims(), &[2, Z_DIM]);
    assert_eq!(out.mask.dims(), &[2, Z_DIM]);
    // Fewer valid objects than K: all 3; otherwise K = 4, in descending weight order.
    assert_eq!(out.selections[0].len(), 3);
    assert_eq!(out.selections[1].len(), 4);
    let w = vec2(&out.obj_weights);
    let ws: Vec<f32> = out.selections[1].slots().iter().map(|&s| w[1][s as usize]).collect();
    assert!(ws.windows(2).all(|p| p[0] >= p[1]), "{ws:?}");
    let best = w[1][..10].iter().copied().fold(0.0, f32::max);
    assert_eq!(ws[0], best);
    let mask = vec2(&out.mask);
    assert_eq!(mask[0].iter().sum::<f32>(), 10.0);
    assert_eq!(mask[1].iter().sum::<f32>(), 12.0);
    // Init: μ ≈ 0 and log σ ≈ −1 (output gain 0.01).
    assert!(vec2(&out.mu).iter().flatten().all(|m| m.abs() < 0.1), "{:?}", vec2(&out.mu));
    assert!(vec2(&out.log_std).iter().flatten().all(|l| (l + 1.0).abs() < 0.1));
    // Seeded.
    let again = GNet::new(cfg, 7, &Device::Cpu).unwrap().forward(&batch, &z_pi, None).unwrap();
    assert_eq!(vec2(&again.mu), vec2(&out.mu));
    let other = GNet::new(cfg, 8, &Device::Cpu).unwrap().forward(&batch, &z_pi, None).unwrap();
    assert_ne!(vec2(&other.mu), vec2(&out.mu));
    // Replaying the stored selections gives the same μ and σ.
    let replay = net.forward(&batch, &z_pi, Some(&out.selections)).unwrap();
    assert_eq!(vec2(&replay.mu), vec2(&out.mu));
    assert_eq!(vec2(&replay.log_std), vec2(&out.log_std));
    // Bad inputs are errors.
    assert!(net.forward(&batch, &z_pi[1..], None).is_err());
    let padded = [out.selections[0], Selection::new(&[11]).unwrap()];
    assert!(net.forward(&batch, &z_pi, Some(&padded)).is_err());
    assert!(net.forward(&batch, &z_pi, Some(&out.selections[..1])).is_err());
    let too_many = [out.selections[0], Selection::new(&[0, 1, 2, 3, 4]).unwrap()];
    assert!(net.forward(&batch, &z_pi, Some(&too_many)).is_err());
}

#[test]
fn no_policy_feature_ablation_ignores_z_pi() {
    let cfg = GNetConfig { use_policy: false, ..tiny_cfg() };
    let net = GNet::new(cfg, 1, &Device::Cpu).unwrap();
    assert!(net.named_vars().unwrap().iter().all(|(n, _)| !n.starts_with("policy.")));
    let full = GNet::new(tiny_cfg(), 1, &Device::Cpu).unwrap();
    assert!(full.num_params().unwrap() > net.num_params().unwrap());
    let batch = FeatureBatch::from_features(&[random_features(4, 2, 9)]).unwrap();
    let a = net.forward(&batch, &[], None).unwrap();
    let b = net.forward(&batch, &random_z_pi(1, 6, 1), None).unwrap();
    assert_eq!(vec2(&a.mu), vec2(&b.mu));
}

#[test]
fn the_scorer_gets_gradient_through_mu() {
    for row_scale in [RowScale::Weight, RowScale::StraightThrough] {
        let net = GNet::new(GNetConfig { row_scale, ..tiny_cfg() }, 2, &Device::Cpu).unwrap();
        let batch = FeatureBatch::from_features(&[random_features(5, 3, 1), random_features(2, 1, 2)]).unwrap();
        let out = net.forward(&batch, &random_z_pi(2, 6, 3), None).unwrap();
        let loss = (out.mu * &out.mask).unwrap().sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let vars = net.named_vars().unwrap();
        let g = |name: &str| {
            let (_, v) = vars.iter().find(|(n, _)| n == name).unwrap();
            grads.get(v.as_tensor()).map(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap())
        };
        assert!(g("score.out.weight").is_some_and(|v| v > 0.0), "{row_scale:?}");
        assert!(g("attn.q.weight").is_some_and(|v| v > 0.0));
        assert!(g("policy.0.weight").is_some_and(|v| v > 0.0));
    }
    // Straight-through keeps the row's value: μ differs from the weight-scaled network's.
    let a = GNet::new(GNetConfig { row_scale: RowScale::Weight, ..tiny_cfg() }, 2, &Device::Cpu).unwrap();
    let b = GNet::new(GNetConfig { row_scale: RowScale::StraightThrough, ..tiny_cfg() }, 2, &Device::Cpu).unwrap();
    let batch = FeatureBatch::from_features(&[random_features(5, 3, 1)]).unwrap();
    let z = random_z_pi(1, 6, 3);
    assert_ne!(vec2(&a.forward(&batch, &z, None).unwrap().mu), vec2(&b.forward(&batch, &z, None).unwrap().mu));
}

#[test]
fn config_validation_reports_all() {
    let bad = GNetConfig { hidden: 0, k: 9, init_log_std: f32::NAN, ..GNetConfig::default() };
    match bad.validate() {
        Err(PerturberError::Config(errs)) => assert_eq!(errs.len(), 3, "{errs:?}"),
        other => panic!("{other:?}"),
    }
    let c: GNetConfig = serde_json::from_str(r#"{"use_policy": false, "row_scale": "straight_through"}"#).unwrap();
    assert_eq!(c, GNetConfig { use_policy: false, row_scale: RowScale::StraightThrough, ..GNetConfig::default() });
    assert!(serde_json::from_str::<GNetConfig>(r#"{"hiden": 3}"#).is_err());
}
