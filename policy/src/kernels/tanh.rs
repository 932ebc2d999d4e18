//! A fast, accurate tanh: the kernel ([`tanh_f32`], [`tanh_slice`]) and the candle op
//! ([`fast_tanh`]) with its backward pass, `∂tanh(x)/∂x = 1 − y²`.
//!
//! The approximation is Eigen's rational minimax fit `x·P(x²)/Q(x²)` (degree 13 / 6) on
//! `|x| ≤ 7.9053`, clamped outside, and `x` itself for `|x| < 4e-4`. Against `f32::tanh` its
//! maximum absolute error is about 4e-7 (tested: ≤ 2e-6). It is branch-free in the loop, so it
//! vectorises: about 1 ns per element against ~10 ns for libm's scalar `tanhf`.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::{Kernel, MulAdd, contiguous_f32, simd, with_f32};

/// Elements per rayon task; below this the op runs on the calling thread.
const PAR_CHUNK: usize = 1 << 15;

/// tanh(x), rational approximation (see the module docs); NaN in gives NaN out.
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    let c = x.clamp(-CLAMP, CLAMP);
    let c2 = c * c;
    let mut p = -2.760_768_5e-16_f32;
    p = p * c2 + 2.000_188e-13;
    p = p * c2 + -8.604_672e-11;
    p = p * c2 + 5.122_297e-8;
    p = p * c2 + 1.485_722_4e-5;
    p = p * c2 + 6.372_619_3e-4;
    p = p * c2 + 4.893_524_6e-3;
    p *= c;
    let mut q = 1.198_258_4e-6_f32;
    q = q * c2 + 1.185_347_1e-4;
    q = q * c2 + 2.268_434_6e-3;
    q = q * c2 + 4.893_525e-3;
    let r = p / q;
    if x.abs() < 4e-4 { x } else { r }
}

struct TanhKernel<'a> {
    src: &'a [f32],
    dst: &'a mut [f32],
}

impl Kernel for TanhKernel<'_> {
    type Out = ();
    #[inline(always)]
    fn run<M: MulAdd>(self) {
        for (d, &s) in self.dst.iter_mut().zip(self.src) {
            *d = tanh_f32(s);
        }
    }
}

struct TanhGradKernel<'a> {
    grad: &'a [f32],
    y: &'a [f32],
    dst: &'a mut [f32],
}

impl Kernel for TanhGradKernel<'_> {
    type Out = ();
    #[inline(always)]
    fn run<M: MulAdd>(self) {
        for ((d, &g), &y) in self.dst.iter_mut().zip(self.grad).zip(self.y) {
            *d = g * (1.0 - y * y);
        }
    }
}

/// `dst[i] = tanh(src[i])`, vectorised, on the calling thread (up to the shorter length).
pub fn tanh_slice(src: &[f32], dst: &mut [f32]) {
    simd(TanhKernel { src, dst })
}

/// `dst[i] = grad[i] · (1 − y[i]²)`, vectorised, on the calling thread.
fn tanh_grad_slice(grad: &[f32], y: &[f32], dst: &mut [f32]) {
    simd(TanhGradKernel { grad, y, dst })
}

/// Element-wise tanh of an f32 tensor on the CPU, differentiable (backward `grad · (1 − y²)`).
pub fn fast_tanh(x: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(FastTanh)
}

/// The candle op behind [`fast_tanh`].
#[derive(Clone, Copy, Debug)]
pub struct FastTanh;

impl CustomOp1 for FastTanh {
    fn name(&self) -> &'static str {
        "tpsp-fast-tanh"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let src = contiguous_f32(self.name(), s, l)?;
        let mut out = vec![0f32; src.len()];
        if src.len() <= PAR_CHUNK {
            tanh_slice(src, &mut out);
        } else {
            out.par_chunks_mut(PAR_CHUNK).zip(src.par_chunks(PAR_CHUNK)).for_each(|(d, s)| tanh_slice(s, d));
        }
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad_res.contiguous()?.apply_op2_no_bwd(&res.contiguous()?, &TanhGrad)?))
    }
}

/// `grad · (1 − y²)` as one pass (first-order only: it has no backward of its own).
#[derive(Clone, Copy, Debug)]
struct TanhGrad;

impl CustomOp2 for TanhGrad {
    fn name(&self) -> &'static str {
        "tpsp-fast-tanh-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let grad = contiguous_f32(self.name(), s1, l1)?;
        let y = contiguous_f32(self.name(), s2, l2)?;
        if grad.len() != y.len() {
            candle_core::bail!("{}: grad {:?} vs output {:?}", self.name(), l1.dims(), l2.dims());
        }
        let mut out = vec![0f32; y.len()];
        if y.len() <= PAR_CHUNK {
            tanh_grad_slice(grad, y, &mut out);
        } else {
            out.par_chunks_mut(PAR_CHUNK)
                .zip(grad.par_chunks(PAR_CHUNK).zip(y.par_chunks(PAR_CHUNK)))
                .for_each(|(d, (g, y))| tanh_grad_slice(g, y, d));
        }
        Ok((CpuStorage::F32(out), l2.shape().clone()))
    }
}

/// `tanh(x + b)` for `x [B, H]` and a bias `b [H]` broadcast over rows, differentiable in both:
/// one autograd node instead of a bias add and a tanh.
pub fn bias_tanh(x: &Tensor, bias: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op2(&bias.contiguous()?, BiasTanh)
}

#[derive(Clone, Copy, Debug)]
struct BiasTanh;

/// Rows per rayon task in [`BiasTanh`].
const BIAS_ROWS: usize = 256;

struct BiasTanhKernel<'a> {
    x: &'a [f32],
    bias: &'a [f32],
    dst: &'a mut [f32],
}

impl Kernel for BiasTanhKernel<'_> {
    type Out = ();
    #[inline(always)]
    fn run<M: MulAdd>(self) {
        let h = self.bias.len();
        for (d, x) in self.dst.chunks_exact_mut(h).zip(self.x.chunks_exact(h)) {
            for ((d, &x), &b) in d.iter_mut().zip(x).zip(self.bias) {
                *d = tanh_f32(x + b);
            }
        }
    }
}

/// Backward of [`BiasTanh`] over a run of rows: writes `∂x`, returns the partial `∂b`.
struct BiasTanhGradKernel<'a> {
    grad: &'a [f32],
    y: &'a [f32],
    dst: &'a mut [f32],
    hidden: usize,
}

impl Kernel for BiasTanhGradKernel<'_> {
    type Out = Vec<f32>;
    #[inline(always)]
    fn run<M: MulAdd>(self) -> Vec<f32> {
        let mut gb = vec![0f32; self.hidden];
        let rows = self.dst.chunks_exact_mut(self.hidden).zip(self.grad.chunks_exact(self.hidden));
        for ((d, g), y) in rows.zip(self.y.chunks_exact(self.hidden)) {
            for (((d, &g), &y), gb) in d.iter_mut().zip(g).zip(y).zip(gb.iter_mut()) {
                *d = g * (1.0 - y * y);
                *gb += *d;
            }
        }
        gb
    }
}

impl BiasTanh {
    fn dims(x: &[usize], b: &[usize]) -> candle_core::Result<(usize, usize)> {
        match (x, b) {
            (&[rows, h], &[hb]) if h == hb && h > 0 => Ok((rows, h)),
            _ => candle_core::bail!("bias-tanh: want x [B, H] and bias [H], got {x:?} and {b:?}"),
        }
    }
}

impl CustomOp2 for BiasTanh {
    fn name(&self) -> &'static str {
        "tpsp-bias-tanh"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (rows, h) = Self::dims(l1.dims(), l2.dims())?;
        let x = contiguous_f32(self.name(), s1, l1)?;
        let bias = contiguous_f32(self.name(), s2, l2)?;
        let mut out = vec![0f32; rows * h];
        out.par_chunks_mut(BIAS_ROWS * h)
            .zip(x.par_chunks(BIAS_ROWS * h))
            .for_each(|(dst, x)| simd(BiasTanhKernel { x, bias, dst }));
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (rows, h) = Self::dims(x.dims(), bias.dims())?;
        let mut gx = vec![0f32; rows * h];
        let partials: Vec<Vec<f32>> = with_f32(grad, |grad| {
            with_f32(res, |y| {
                Ok(gx
                    .par_chunks_mut(BIAS_ROWS * h)
                    .zip(grad.par_chunks(BIAS_ROWS * h).zip(y.par_chunks(BIAS_ROWS * h)))
                    .map(|(dst, (grad, y))| simd(BiasTanhGradKernel { grad, y, dst, hidden: h }))
                    .collect())
            })
        })?;
        let mut gb = vec![0f32; h];
        for p in partials {
            gb.iter_mut().zip(&p).for_each(|(a, b)| *a += b);
        }
        Ok((Some(Tensor::from_vec(gx, (rows, h), x.device())?), Some(Tensor::from_vec(gb, h, bias.device())?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn matches_std_tanh() {
        let n = 400_000;
        let mut max_err = 0f32;
        for i in 0..=n {
            let x = -12.0 + 24.0 * i as f32 / n as f32;
            max_err = max_err.max((tanh_f32(x) - x.tanh()).abs());
        }
        for x in [0.0f32, -0.0, 1e-30, -3e-4, 5e-4, 20.0, -1e30, f32::INFINITY, f32::NEG_INFINITY] {
            max_err = max_err.max((tanh_f32(x) - x.tanh()).abs());
        }
        assert!(max_err <= 2e-6, "max abs error {max_err}");
        assert!(tanh_f32(f32::NAN).is_nan());
        assert_eq!(tanh_f32(0.0), 0.0);
        // Odd, bounded.
        assert_eq!(tanh_f32(0.7), -tanh_f32(-0.7));
        assert!(tanh_f32(100.0) <= 1.0);
    }

    #[test]
    fn op_matches_kernel_on_large_and_strided_inputs() {
        let data: Vec<f32> = (0..100_003).map(|i| ((i % 997) as f32 - 498.0) * 0.013).collect();
        let t = Tensor::from_vec(data.clone(), 100_003, &Device::Cpu).unwrap();
        let y: Vec<f32> = fast_tanh(&t).unwrap().to_vec1().unwrap();
        assert!(y.iter().zip(&data).all(|(y, x)| *y == tanh_f32(*x)));
        let m = Tensor::from_vec(data[..600].to_vec(), (20, 30), &Device::Cpu).unwrap().t().unwrap();
        let got: Vec<Vec<f32>> = fast_tanh(&m).unwrap().to_vec2().unwrap();
        let want: Vec<Vec<f32>> = m.tanh().unwrap().to_vec2().unwrap();
        for (g, w) in got.iter().flatten().zip(want.iter().flatten()) {
            assert!((g - w).abs() <= 2e-6);
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let xs: Vec<f32> = vec![-3.0, -1.2, -0.3, 0.0, 0.01, 0.5, 1.7, 4.0];
        let v = Var::new(xs.as_slice(), &Device::Cpu).unwrap();
        // Weighted sum so every element sees a different upstream gradient.
        let w = Tensor::new(&[1.0f32, -2.0, 0.5, 3.0, 1.5, -1.0, 2.0, 0.25], &Device::Cpu).unwrap();
        let loss = fast_tanh(v.as_tensor()).unwrap().mul(&w).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let g: Vec<f32> = grads.get(v.as_tensor()).unwrap().to_vec1().unwrap();
        let wv: Vec<f32> = w.to_vec1().unwrap();
        for (i, &x) in xs.iter().enumerate() {
            let h = 1e-3f64;
            let xd = x as f64;
            let num = wv[i] as f64 * ((xd + h).tanh() - (xd - h).tanh()) / (2.0 * h);
            assert!((g[i] as f64 - num).abs() < 1e-4, "x={x}: analytic {} numeric {num}", g[i]);
            // And the op's own output, differenced in f32 with a wider step.
            let hf = 1e-2f32;
            let numf = wv[i] * (tanh_f32(x + hf) - tanh_f32(x - hf)) / (2.0 * hf);
            assert!((g[i] - numf).abs() < 2e-3 * wv[i].abs().max(1.0), "x={x}: {} vs {numf}", g[i]);
        }
    }

    #[test]
    fn bias_tanh_matches_composition() {
        let dev = Device::Cpu;
        let (rows, h) = (300, 5); // spans two kernel tasks
        let xs: Vec<f32> = (0..rows * h).map(|i| ((i * 31 % 17) as f32 - 8.0) * 0.3).collect();
        let x = Var::from_tensor(&Tensor::from_vec(xs, (rows, h), &dev).unwrap()).unwrap();
        let b = Var::new(&[0.1f32, -0.4, 0.0, 2.0, -1.0], &dev).unwrap();
        let up = Tensor::from_vec((0..rows * h).map(|i| (i % 7) as f32 - 3.0).collect(), (rows, h), &dev).unwrap();
        let fused = bias_tanh(&x, &b).unwrap();
        let plain = x.broadcast_add(&b).unwrap().tanh().unwrap();
        let diff = |a: &Tensor, b: &Tensor| -> f32 {
            a.sub(b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
        };
        assert!(diff(&fused, &plain) <= 2e-6);
        let g1 = fused.mul(&up).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = plain.mul(&up).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(diff(g1.get(&x).unwrap(), g2.get(&x).unwrap()) < 1e-5);
        assert!(diff(g1.get(&b).unwrap(), g2.get(&b).unwrap()) < 1e-3);
        assert!(bias_tanh(&x, &Tensor::zeros(4, candle_core::DType::F32, &dev).unwrap()).is_err());
    }
}
