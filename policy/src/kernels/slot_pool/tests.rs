//! Tests of the fused slot encoder against an unfused candle reference.

use super::*;
use candle_core::{D, DType, Device, Var};

/// The unfused reference: per-slot Linear + tanh, padded slots pushed to −∞, max, 0 if none.
fn reference(obs: &Tensor, w: &Tensor, b: &Tensor, spec: SlotSpec) -> Tensor {
    let rows = obs.dim(0).unwrap();
    let x = obs.narrow(1, spec.offset, spec.num_slots * spec.feat).unwrap();
    let x = x.contiguous().unwrap().reshape((rows, spec.num_slots, spec.feat)).unwrap();
    let h = x.broadcast_matmul(&w.t().unwrap()).unwrap().broadcast_add(b).unwrap().tanh().unwrap();
    if !spec.masked {
        return h.max(1).unwrap();
    }
    let valid = x.abs().unwrap().max(D::Minus1).unwrap().gt(0.0).unwrap().unsqueeze(2).unwrap();
    let neg = Tensor::full(-1e9f32, h.shape(), &Device::Cpu).unwrap();
    let pooled = valid.broadcast_as(h.shape()).unwrap().where_cond(&h, &neg).unwrap().max(1).unwrap();
    let any = valid.to_dtype(DType::F32).unwrap().max(1).unwrap();
    pooled.broadcast_mul(&any).unwrap()
}

fn fixture() -> (Tensor, Var, Var, SlotSpec) {
    fixture_h(6)
}

/// 70 rows of 2 + 5×4 columns with varied padding; weight `[h, 4]`.
fn fixture_h(h: usize) -> (Tensor, Var, Var, SlotSpec) {
    let mut rng = tpsp_sim::rng::Rng::new(3);
    let (rows, d) = (70, 2 + 5 * 4);
    let spec = SlotSpec { offset: 2, num_slots: 5, feat: 4, masked: true };
    let mut obs: Vec<f32> = (0..rows * d).map(|_| rng.normal() as f32).collect();
    for r in 0..rows {
        // Pad a varying number of slots, including whole rows (r % 6 == 0).
        let keep = r % 6;
        for s in keep..5 {
            obs[r * d + 2 + s * 4..r * d + 2 + (s + 1) * 4].fill(0.0);
        }
        if r % 7 == 3 {
            obs[r * d + 2 + 4] = 0.0; // a valid slot with one zero feature
        }
    }
    let obs = Tensor::from_vec(obs, (rows, d), &Device::Cpu).unwrap();
    let w: Vec<f32> = (0..h * 4).map(|_| rng.normal() as f32 * 0.7).collect();
    let b: Vec<f32> = (0..h).map(|_| rng.normal() as f32 * 0.3).collect();
    let w = Var::from_tensor(&Tensor::from_vec(w, (h, 4), &Device::Cpu).unwrap()).unwrap();
    let b = Var::from_tensor(&Tensor::from_vec(b, h, &Device::Cpu).unwrap()).unwrap();
    (obs, w, b, spec)
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    a.sub(b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
}

#[test]
fn forward_matches_unfused_reference() {
    let (obs, w, b, spec) = fixture();
    let got = slot_encode(&obs, &w, &b, spec).unwrap();
    let want = reference(&obs, &w, &b, spec);
    assert!(max_diff(&got, &want) < 2e-6, "{}", max_diff(&got, &want));
    // All-padded rows give exactly 0.
    let rows: Vec<Vec<f32>> = got.to_vec2().unwrap();
    assert!(rows[0].iter().all(|&v| v == 0.0));
    let ego = SlotSpec { offset: 0, num_slots: 1, feat: 4, masked: false };
    let got = slot_encode(&obs, &w, &b, ego).unwrap();
    assert!(max_diff(&got, &reference(&obs, &w, &b, ego)) < 2e-6);
}

/// Upstream gradient `[70, cols]` with varied values.
fn upstream(cols: usize) -> Tensor {
    let v = (0..70 * cols).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.1).collect();
    Tensor::from_vec(v, (70, cols), &Device::Cpu).unwrap()
}

#[test]
fn backward_matches_unfused_reference() {
    // 6: one partial block; 64: exactly one block; 70: a full and a partial block.
    for h in [6, 64, 70] {
        let (obs, w, b, spec) = fixture_h(h);
        let out = slot_encode(&obs, &w, &b, spec).unwrap();
        assert!(max_diff(&out, &reference(&obs, &w, &b, spec)) < 2e-6, "h = {h}");
        let up = upstream(h);
        let g1 = out.mul(&up).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = reference(&obs, &w, &b, spec).mul(&up).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&w, &b] {
            let (a, r) = (g1.get(v).unwrap(), g2.get(v).unwrap());
            assert!(max_diff(a, r) < 1e-4, "h = {h}: grad diff {}", max_diff(a, r));
        }
        assert!(g1.get(&obs).is_none());
    }
}

#[test]
fn groups_equal_separate_encoders() {
    let (obs, w_slots, b_slots, slots) = fixture_h(8);
    let mut rng = tpsp_sim::rng::Rng::new(8);
    let ego = SlotSpec { offset: 0, num_slots: 1, feat: 2, masked: false };
    let w_ego = Var::from_tensor(
        &Tensor::from_vec((0..16).map(|_| rng.normal() as f32).collect(), (8, 2), &Device::Cpu).unwrap(),
    )
    .unwrap();
    let b_ego = Var::from_tensor(&Tensor::full(0.2f32, 8, &Device::Cpu).unwrap()).unwrap();
    let w_all = Tensor::cat(&[w_ego.as_tensor(), w_slots.as_tensor()], 1).unwrap();
    let b_all = Tensor::cat(&[b_ego.as_tensor(), b_slots.as_tensor()], 0).unwrap();
    let both = slot_encode_groups(&obs, &w_all, &b_all, &[ego, slots]).unwrap();
    let sep = Tensor::cat(
        &[&slot_encode(&obs, &w_ego, &b_ego, ego).unwrap(), &slot_encode(&obs, &w_slots, &b_slots, slots).unwrap()],
        1,
    )
    .unwrap();
    assert_eq!(max_diff(&both, &sep), 0.0);
    let up = upstream(16);
    let g1 = both.mul(&up).unwrap().sum_all().unwrap().backward().unwrap();
    let g2 = sep.mul(&up).unwrap().sum_all().unwrap().backward().unwrap();
    for v in [&w_ego, &b_ego, &w_slots, &b_slots] {
        assert!(max_diff(g1.get(v).unwrap(), g2.get(v).unwrap()) < 1e-6);
    }
}

#[test]
fn bad_shapes_are_errors() {
    let (obs, w, b, _) = fixture();
    assert!(slot_encode_groups(&obs, &w, &b, &[]).is_err());
    let unmasked = SlotSpec { offset: 2, num_slots: 5, feat: 4, masked: false };
    assert!(slot_encode(&obs, &w, &b, unmasked).is_err());
    let spec = SlotSpec { offset: 3, num_slots: 5, feat: 4, masked: true };
    assert!(slot_encode(&obs, &w, &b, spec).is_err());
    let spec = SlotSpec { offset: 2, num_slots: 5, feat: 3, masked: true };
    assert!(slot_encode(&obs, &w, &b, spec).is_err());
}

#[test]
fn baseline_and_fma_paths_agree() {
    // The dispatched op runs the AVX-512 / AVX2+FMA build here; run the kernel body directly as
    // the no-FMA baseline build (what a CPU without AVX2 gets) and compare.
    use crate::kernels::{Fused, Unfused};
    let (obs, w, b, spec) = fixture_h(70);
    let op = SlotEncoder { specs: vec![spec], winners: Mutex::new(Vec::new()) };
    let d = op.dims(obs.dims(), w.dims(), b.dims()).unwrap();
    let (obs_v, w_v, b_v): (Vec<f32>, Vec<f32>, Vec<f32>) = (
        obs.flatten_all().unwrap().to_vec1().unwrap(),
        w.flatten_all().unwrap().to_vec1().unwrap(),
        b.to_vec1().unwrap(),
    );
    let blocks = op.weight_blocks(&w_v, d);
    let run = |fused: bool| {
        let mut out = vec![0f32; 70 * 70];
        let mut winners = vec![NO_SLOT; 70 * 70];
        let k = ForwardKernel {
            specs: &op.specs,
            obs_dim: d.obs_dim,
            hidden: d.hidden,
            wt_blocks: &blocks,
            bias: &b_v,
            obs: &obs_v,
            out: &mut out,
            winners: &mut winners,
        };
        if fused {
            k.run::<Fused>()
        } else {
            k.run::<Unfused>()
        }
        (out, winners)
    };
    let want: Vec<f32> = slot_encode(&obs, &w, &b, spec).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    for fused in [false, true] {
        let (out, _) = run(fused);
        let max = out.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(max < 1e-5, "fused = {fused}: {max}");
    }
}
