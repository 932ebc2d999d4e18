//! Row-wise softmax over action logits: a vectorisable [`exp_f32`], the fused
//! [`log_prob_entropy_op`] (log π(a|s) and entropy in one pass, with its backward), and row
//! helpers for sampling.
//!
//! For a row `l` with max `m`, `Z = Σ_j exp(l_j − m)`, `log p_j = l_j − m − ln Z` and
//! `H = ln Z − Σ_j p_j (l_j − m)`. Backward, for upstream `(g_lp, g_H)` and the row's action `a`:
//! `∂/∂l_j = g_lp (1[j = a] − p_j) − g_H p_j (log p_j + H)`.

use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::{Kernel, MulAdd, contiguous_f32, simd, with_f32};

/// Rows per rayon task.
const ROWS_PER_TASK: usize = 256;

/// e^x, Cephes-style: `2^n · P(r)` with `x = n ln 2 + r`, `|r| ≤ ln 2 / 2`. Relative error
/// ≈ 2e-7 for x in [−87, 88]; x is clamped to [−87.3, 88.3] (so it never overflows to inf and
/// underflows to ~1e-38 instead of 0); NaN gives NaN. Branch-free, so it vectorises.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2^23: adding and subtracting it rounds to an integer
    let x = x.clamp(-87.3, 88.3);
    let n = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e = p * (r * r) + r + 1.0;
    e * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// Lanes of the partial reductions below: a float reduction only vectorises when its
/// association order is spelled out.
const LANES: usize = 16;

/// `Σ x` in a fixed order (16 partial sums, then the remainder).
#[inline(always)]
pub fn sum_f32(x: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = x.chunks_exact(LANES);
    let rest: f32 = chunks.remainder().iter().sum();
    for c in chunks {
        for l in 0..LANES {
            acc[l] += c[l];
        }
    }
    acc.iter().sum::<f32>() + rest
}

/// `max x` (−∞ for an empty slice; NaN-ignoring like `f32::max`).
#[inline(always)]
pub fn max_f32(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder().iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for c in chunks {
        for l in 0..LANES {
            acc[l] = acc[l].max(c[l]);
        }
    }
    acc.iter().copied().fold(rest, f32::max)
}

/// One row's `(max, Z)`, with `e[j] = exp(l_j − max)` written to `e` (same length as `row`).
#[inline(always)]
pub fn row_softmax_parts(row: &[f32], e: &mut [f32]) -> (f32, f32) {
    let m = max_f32(row);
    for (e, &l) in e.iter_mut().zip(row) {
        *e = exp_f32(l - m);
    }
    (m, sum_f32(e))
}

/// `[B, 2]` = (log π(a|s), entropy) per row of `logits [B, A]` (f32) for `actions [B]` (u32);
/// differentiable in the logits. Actions out of range are an error.
pub fn log_prob_entropy_op(logits: &Tensor, actions: &Tensor) -> candle_core::Result<Tensor> {
    logits.contiguous()?.apply_op2(&actions.contiguous()?, LogProbEntropy)
}

#[derive(Clone, Copy, Debug)]
struct LogProbEntropy;

struct ForwardKernel<'a> {
    num_actions: usize,
    logits: &'a [f32],
    actions: &'a [u32],
    out: &'a mut [f32],
}

impl Kernel for ForwardKernel<'_> {
    type Out = ();
    #[inline(always)]
    fn run<M: MulAdd>(self) {
        let mut e = vec![0f32; self.num_actions];
        let rows = self.logits.chunks_exact(self.num_actions).zip(self.actions);
        for ((row, &a), out) in rows.zip(self.out.chunks_exact_mut(2)) {
            let (m, z) = row_softmax_parts(row, &mut e);
            let log_z = z.ln();
            // Σ e_j (l_j − m), reusing `e` once its sum is taken.
            for (e, &l) in e.iter_mut().zip(row) {
                *e = M::mul_add(*e, l, -*e * m);
            }
            let el = sum_f32(&e);
            out[0] = row[a as usize] - m - log_z;
            out[1] = log_z - el / z;
        }
    }
}

struct BackwardKernel<'a> {
    num_actions: usize,
    logits: &'a [f32],
    actions: &'a [u32],
    res: &'a [f32],
    grad: &'a [f32],
    out: &'a mut [f32],
}

impl Kernel for BackwardKernel<'_> {
    type Out = ();
    #[inline(always)]
    fn run<M: MulAdd>(self) {
        let n = self.num_actions;
        let rows = self.logits.chunks_exact(n).zip(self.actions).zip(self.res.chunks_exact(2));
        for (((row, &a), res), (g, out)) in rows.zip(self.grad.chunks_exact(2).zip(self.out.chunks_exact_mut(n))) {
            let (m, z) = row_softmax_parts(row, out);
            let (log_z, inv_z) = (z.ln(), 1.0 / z);
            let (g_lp, g_h, h) = (g[0], g[1], res[1]);
            for (o, &l) in out.iter_mut().zip(row) {
                let p = *o * inv_z;
                let log_p = l - m - log_z;
                *o = -g_lp * p - g_h * p * (log_p + h);
            }
            out[a as usize] += g_lp;
        }
    }
}

impl LogProbEntropy {
    fn dims(logits: &[usize], actions: &[usize]) -> candle_core::Result<(usize, usize)> {
        match (logits, actions) {
            (&[b, n], &[ba]) if b == ba && n > 0 => Ok((b, n)),
            _ => {
                candle_core::bail!("log-prob-entropy: want logits [B, A] and actions [B]; got {logits:?}, {actions:?}")
            }
        }
    }
}

impl CustomOp2 for LogProbEntropy {
    fn name(&self) -> &'static str {
        "tpsp-log-prob-entropy"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (rows, n) = Self::dims(l1.dims(), l2.dims())?;
        let logits = contiguous_f32(self.name(), s1, l1)?;
        let actions = match l2.contiguous_offsets() {
            Some((a, b)) => &s2.as_slice::<u32>()?[a..b],
            None => candle_core::bail!("log-prob-entropy: actions must be contiguous"),
        };
        if let Some(bad) = actions.iter().find(|&&a| a as usize >= n) {
            candle_core::bail!("log-prob-entropy: action {bad} out of range for {n} actions")
        }
        let mut out = vec![0f32; rows * 2];
        out.par_chunks_mut(ROWS_PER_TASK * 2)
            .zip(logits.par_chunks(ROWS_PER_TASK * n).zip(actions.par_chunks(ROWS_PER_TASK)))
            .for_each(|(out, (logits, actions))| simd(ForwardKernel { num_actions: n, logits, actions, out }));
        Ok((CpuStorage::F32(out), Shape::from((rows, 2))))
    }

    fn bwd(
        &self,
        logits: &Tensor,
        actions: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (rows, n) = Self::dims(logits.dims(), actions.dims())?;
        let actions_v: Vec<u32> = actions.to_vec1()?;
        let mut out = vec![0f32; rows * n];
        with_f32(logits, |logits| {
            with_f32(res, |res| {
                with_f32(grad, |grad| {
                    out.par_chunks_mut(ROWS_PER_TASK * n)
                        .zip(logits.par_chunks(ROWS_PER_TASK * n).zip(actions_v.par_chunks(ROWS_PER_TASK)))
                        .zip(res.par_chunks(ROWS_PER_TASK * 2).zip(grad.par_chunks(ROWS_PER_TASK * 2)))
                        .for_each(|((out, (logits, actions)), (res, grad))| {
                            simd(BackwardKernel { num_actions: n, logits, actions, res, grad, out })
                        });
                    Ok(())
                })
            })
        })?;
        Ok((Some(Tensor::from_vec(out, (rows, n), logits.device())?), None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_std() {
        let n = 200_000;
        let mut max_rel = 0f64;
        for i in 0..=n {
            let x = -87.0 + 175.0 * i as f32 / n as f32;
            let (a, b) = (exp_f32(x) as f64, (x as f64).exp());
            max_rel = max_rel.max((a - b).abs() / b);
        }
        assert!(max_rel < 1e-6, "max relative error {max_rel}");
        assert_eq!(exp_f32(0.0), 1.0);
        assert!(exp_f32(-1e4) < 1e-37 && exp_f32(-1e4) >= 0.0);
        assert!(exp_f32(1e4).is_finite());
        assert!(exp_f32(f32::NAN).is_nan());
    }

    #[test]
    fn out_of_range_action_is_an_error() {
        let dev = candle_core::Device::Cpu;
        let l = Tensor::zeros((2, 3), candle_core::DType::F32, &dev).unwrap();
        let a = Tensor::new(&[0u32, 3], &dev).unwrap();
        assert!(log_prob_entropy_op(&l, &a).is_err());
    }
}
