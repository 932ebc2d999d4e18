//! The categorical action distribution over the 91 discrete actions: log-probabilities and
//! entropy for PPO ([`log_prob_entropy`]), and row-wise sampling for actors.

use candle_core::{DType, Tensor};

use crate::kernels::log_prob_entropy_op;
use crate::kernels::softmax::row_softmax_parts;
use crate::{PolicyError, Result};

/// `(log π(a|s) [B], entropy [B])` for logits `[B, A]` and actions `[B]` (u32), both
/// differentiable in the logits.
///
/// One fused op ([`log_prob_entropy_op`]): log-softmax with the row max subtracted, so it is
/// stable for any finite logits. An action outside `0..A` is an error.
pub fn log_prob_entropy(logits: &Tensor, actions: &Tensor) -> Result<(Tensor, Tensor)> {
    let rows = match logits.dims() {
        &[b, a] if a > 0 => b,
        dims => return Err(PolicyError::Shape(format!("logits must be [B, A], got {dims:?}"))),
    };
    if actions.dims() != [rows] || actions.dtype() != DType::U32 {
        return Err(PolicyError::Shape(format!(
            "actions must be [{rows}] u32, got {:?} {:?}",
            actions.dims(),
            actions.dtype()
        )));
    }
    let both = log_prob_entropy_op(logits, actions)?;
    Ok((both.narrow(1, 0, 1)?.squeeze(1)?, both.narrow(1, 1, 1)?.squeeze(1)?))
}

/// Sample from softmax(row) with a uniform draw `u ∈ [0, 1)`; returns `(action, log p)`.
/// `scratch` has the row's length.
#[inline]
pub(crate) fn sample_row(row: &[f32], u: f32, scratch: &mut [f32]) -> (usize, f32) {
    let (m, z) = row_softmax_parts(row, scratch);
    let target = u * z;
    let mut cum = 0f32;
    // Fallback for rounding: the last action with nonzero probability.
    let mut pick = None;
    for (i, &e) in scratch.iter().enumerate() {
        if e > 0.0 {
            pick = Some(i);
            cum += e;
            if cum > target {
                break;
            }
        }
    }
    let a = pick.unwrap_or(0);
    (a, row[a] - m - z.ln())
}

/// The most probable action of a row (first on ties) and its log-probability.
#[inline]
pub(crate) fn greedy_row(row: &[f32], scratch: &mut [f32]) -> (usize, f32) {
    let (m, z) = row_softmax_parts(row, scratch);
    let a = row.iter().position(|&l| l == m).unwrap_or(0);
    (a, row[a] - m - z.ln())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, Device, Var};

    /// The same quantities with stock candle ops (log-softmax, gather), as a reference.
    fn reference(logits: &Tensor, actions: &Tensor) -> (Tensor, Tensor) {
        let shifted = logits.broadcast_sub(&logits.max_keepdim(D::Minus1).unwrap().detach()).unwrap();
        let log_z = shifted.exp().unwrap().sum_keepdim(D::Minus1).unwrap().log().unwrap();
        let log_p = shifted.broadcast_sub(&log_z).unwrap();
        let logp = log_p.gather(&actions.unsqueeze(1).unwrap(), 1).unwrap().squeeze(1).unwrap();
        let entropy = log_p.exp().unwrap().mul(&log_p).unwrap().sum(D::Minus1).unwrap().neg().unwrap();
        (logp, entropy)
    }

    #[test]
    fn fused_matches_reference_with_gradients() {
        let mut rng = tpsp_sim::rng::Rng::new(4);
        let (rows, n) = (600, 91); // spans several kernel tasks
        let v: Vec<f32> = (0..rows * n).map(|_| (rng.normal() * 3.0) as f32).collect();
        let l = Var::from_tensor(&Tensor::from_vec(v, (rows, n), &Device::Cpu).unwrap()).unwrap();
        let a: Vec<u32> = (0..rows).map(|_| rng.below(n as u64) as u32).collect();
        let a = Tensor::from_vec(a, rows, &Device::Cpu).unwrap();
        let (lp1, h1) = log_prob_entropy(&l, &a).unwrap();
        let (lp2, h2) = reference(&l, &a);
        let diff = |x: &Tensor, y: &Tensor| -> f32 {
            x.sub(y).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
        };
        assert!(diff(&lp1, &lp2) < 1e-5 && diff(&h1, &h2) < 1e-5);
        // Upstream weights differ per row and between the two outputs.
        let w1 = Tensor::from_vec((0..rows).map(|i| (i % 5) as f32 - 2.0).collect(), rows, &Device::Cpu).unwrap();
        let w2 = Tensor::from_vec((0..rows).map(|i| (i % 3) as f32 * 0.5).collect(), rows, &Device::Cpu).unwrap();
        let loss = |lp: &Tensor, h: &Tensor| lp.mul(&w1).unwrap().add(&h.mul(&w2).unwrap()).unwrap().sum_all().unwrap();
        let g1 = loss(&lp1, &h1).backward().unwrap();
        let g2 = loss(&lp2, &h2).backward().unwrap();
        assert!(diff(g1.get(&l).unwrap(), g2.get(&l).unwrap()) < 1e-5);
    }

    #[test]
    fn log_prob_and_entropy_hand_computed() {
        // Row 0: logits (0, ln 2, ln 3) → p = (1/6, 2/6, 3/6).
        // Row 1: uniform over 3 → log p = −ln 3, H = ln 3. Row 2: huge logits stay finite.
        let l = Tensor::new(&[[0.0f32, 2f32.ln(), 3f32.ln()], [5.0, 5.0, 5.0], [1000.0, 0.0, -1000.0]], &Device::Cpu)
            .unwrap();
        let a = Tensor::new(&[2u32, 0, 1], &Device::Cpu).unwrap();
        let (logp, ent) = log_prob_entropy(&l, &a).unwrap();
        let logp: Vec<f32> = logp.to_vec1().unwrap();
        let ent: Vec<f32> = ent.to_vec1().unwrap();
        let h0 = -(1.0 / 6.0 * (1.0f64 / 6.0).ln() + 2.0 / 6.0 * (2.0f64 / 6.0).ln() + 0.5 * 0.5f64.ln());
        let want_logp = [0.5f64.ln(), -(3f64.ln()), -1000.0];
        let want_ent = [h0, 3f64.ln(), 0.0];
        for i in 0..3 {
            assert!((logp[i] as f64 - want_logp[i]).abs() < 1e-5, "logp[{i}] {} vs {}", logp[i], want_logp[i]);
            assert!((ent[i] as f64 - want_ent[i]).abs() < 1e-5, "H[{i}] {} vs {}", ent[i], want_ent[i]);
        }
    }

    #[test]
    fn gradients_are_softmax_identities() {
        // ∂ log p_a / ∂ l_j = 1[j = a] − p_j ;  ∂H/∂l_j = −p_j (log p_j + H).
        let v = Var::new(&[[0.0f32, 2f32.ln(), 3f32.ln()]], &Device::Cpu).unwrap();
        let a = Tensor::new(&[1u32], &Device::Cpu).unwrap();
        let (logp, _) = log_prob_entropy(&v, &a).unwrap();
        let g: Vec<Vec<f32>> = logp.sum_all().unwrap().backward().unwrap().get(&v).unwrap().to_vec2().unwrap();
        let p = [1.0 / 6.0, 2.0 / 6.0, 0.5];
        for j in 0..3 {
            let want = if j == 1 { 1.0 } else { 0.0 } - p[j];
            assert!((g[0][j] as f64 - want).abs() < 1e-5);
        }
        let (_, ent) = log_prob_entropy(&v, &a).unwrap();
        let g: Vec<Vec<f32>> = ent.sum_all().unwrap().backward().unwrap().get(&v).unwrap().to_vec2().unwrap();
        let h: f64 = -p.iter().map(|p: &f64| p * p.ln()).sum::<f64>();
        for j in 0..3 {
            let want = -p[j] * (p[j].ln() + h);
            assert!((g[0][j] as f64 - want).abs() < 1e-5, "{} vs {want}", g[0][j]);
        }
    }

    #[test]
    fn bad_shapes_are_errors() {
        let l = Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap();
        assert!(log_prob_entropy(&l, &Tensor::new(&[0u32], &Device::Cpu).unwrap()).is_err());
        assert!(log_prob_entropy(&l, &Tensor::new(&[0i64, 1], &Device::Cpu).unwrap()).is_err());
        assert!(log_prob_entropy(&l.flatten_all().unwrap(), &Tensor::new(&[0u32], &Device::Cpu).unwrap()).is_err());
    }

    #[test]
    fn sampling_frequencies_match_softmax() {
        let row = [0.0f32, 1.0, -1.0, 2.0, 0.5];
        let m = 2.0f64;
        let z: f64 = row.iter().map(|&l| (l as f64 - m).exp()).sum();
        let p: Vec<f64> = row.iter().map(|&l| (l as f64 - m).exp() / z).collect();
        let mut scratch = [0f32; 5];
        let mut rng = tpsp_sim::rng::Rng::new(17);
        let n = 20_000;
        let mut counts = [0usize; 5];
        for _ in 0..n {
            let (a, lp) = sample_row(&row, rng.f32(), &mut scratch);
            counts[a] += 1;
            assert!((lp as f64 - p[a].ln()).abs() < 1e-5);
        }
        for (c, p) in counts.iter().zip(&p) {
            let freq = *c as f64 / n as f64;
            let sd = (p * (1.0 - p) / n as f64).sqrt();
            assert!((freq - p).abs() < 5.0 * sd, "freq {freq} vs p {p}");
        }
        assert_eq!(greedy_row(&row, &mut scratch).0, 3);
        // u just below 1 still lands on a valid action.
        assert_eq!(sample_row(&row, 0.999_999_9, &mut scratch).0, 4);
    }
}
