//! The fused slot encoder: `Linear + tanh`, shared over slots, max-pooled over the valid slots,
//! read straight from the observation rows ([`slot_encode`], [`slot_encode_groups`]).
//!
//! For observation rows `obs [B, D]`, a group of `S` slots of `F` features starting at column
//! `offset`, weight `W [H, F]` and bias `b [H]`:
//!
//! ```text
//! out[b, h] = tanh( max_{s valid} (x_{b,s} · W[h, :]) + b[h] )      (0 if no slot is valid)
//! ```
//!
//! A slot is valid when any of its features is nonzero (padding is all zeros), so padded slots
//! never win the max. This equals max-pooling `tanh(x_s·Wᵀ + b)` over the valid slots, since
//! tanh is increasing and `b` is shared. With `masked = false` and `S = 1` it is a plain
//! `tanh(Linear(x))` on a column range (the ego encoder). Several groups (ego, partners, roads)
//! run as one op whose output is their concatenation, so the network's fusion input `[B, 3H]`
//! is a single autograd node.
//!
//! Backward (for `W` and `b`; the observation gets no gradient): with `g' = g · (1 − y²)` on rows
//! that had a valid slot, `∂b[h] = Σ_b g'[b,h]` and `∂W[h,f] = Σ_b g'[b,h] · x_{b, s*(b,h), f}`,
//! where `s*` is the winning slot, recorded in the forward pass (first slot on ties).

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::{Kernel, MulAdd, Prefetch, ROWS_PER_TASK, contiguous_f32, simd, tanh::tanh_f32, with_f32};

/// No valid slot in this row (the output is 0 and gets no gradient).
const NO_SLOT: u32 = u32::MAX;

/// Output channels computed together: four AVX-512 registers, eight AVX2 ones.
const BLOCK: usize = 64;

/// Where a slot group sits in the observation row, and whether padding is masked.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SlotSpec {
    /// First column of slot 0.
    pub offset: usize,
    /// Number of slots S.
    pub num_slots: usize,
    /// Features per slot F.
    pub feat: usize,
    /// Skip all-zero (padded) slots; without it every slot counts.
    pub masked: bool,
}

/// One group: `tanh(max over valid slots of Linear(slot))` for every row of `obs [B, D]` →
/// `[B, H]`. Differentiable in `weight [H, F]` and `bias [H]`; `obs` gets no gradient.
pub fn slot_encode(obs: &Tensor, weight: &Tensor, bias: &Tensor, spec: SlotSpec) -> candle_core::Result<Tensor> {
    slot_encode_groups(obs, weight, bias, &[spec])
}

/// Several groups at once → `[B, G·H]`, group g in columns `g·H..(g+1)·H`. `weight [H, ΣF]`
/// holds group g's weight in columns `Σ_{k<g} F_k ..` (the groups' weights concatenated along
/// dim 1), `bias [G·H]` the biases concatenated.
pub fn slot_encode_groups(
    obs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    specs: &[SlotSpec],
) -> candle_core::Result<Tensor> {
    let op = SlotEncoder { specs: specs.to_vec(), winners: Mutex::new(Vec::new()) };
    let (obs, weight, bias) = (obs.contiguous()?, weight.contiguous()?, bias.contiguous()?);
    if weight.track_op() || bias.track_op() {
        obs.apply_op3(&weight, &bias, op)
    } else {
        obs.apply_op3_no_bwd(&weight, &bias, &op)
    }
}

/// The candle op behind [`slot_encode_groups`]; it keeps the winning slots for backward.
#[derive(Debug)]
struct SlotEncoder {
    specs: Vec<SlotSpec>,
    /// `[B, G·H]` winning slot index (or [`NO_SLOT`]), written by the forward pass.
    winners: Mutex<Vec<u32>>,
}

/// Shapes of one call, checked once.
#[derive(Clone, Copy, Debug)]
struct Dims {
    rows: usize,
    obs_dim: usize,
    hidden: usize,
    /// Σ F over groups (columns of the weight).
    feat_total: usize,
}

impl SlotEncoder {
    fn dims(&self, obs: &[usize], w: &[usize], b: &[usize]) -> candle_core::Result<Dims> {
        let (&[rows, obs_dim], &[hidden, feat_total], &[hb]) = (obs, w, b) else {
            candle_core::bail!("slot-encode: want obs [B, D], weight [H, ΣF], bias [G·H]; got {obs:?}, {w:?}, {b:?}")
        };
        let specs = &self.specs;
        let fits = specs.iter().all(|s| s.num_slots > 0 && s.feat > 0 && s.offset + s.num_slots * s.feat <= obs_dim);
        if specs.is_empty()
            || !fits
            || feat_total != specs.iter().map(|s| s.feat).sum::<usize>()
            || hb != hidden * specs.len()
        {
            candle_core::bail!("slot-encode: {specs:?} do not fit obs {obs:?}, weight {w:?}, bias {b:?}")
        }
        if let Some(s) = specs.iter().find(|s| !s.masked && s.num_slots != 1) {
            candle_core::bail!("slot-encode: unmasked encoding supports one slot, got {s:?}")
        }
        Ok(Dims { rows, obs_dim, hidden, feat_total })
    }

    /// Per group, `Wᵀ` in blocks `[num_blocks][F][BLOCK]`, zero-padded past `hidden`.
    fn weight_blocks(&self, w: &[f32], d: Dims) -> Vec<Vec<f32>> {
        let num_blocks = d.hidden.div_ceil(BLOCK);
        let blocks = |(spec, f_off): (&SlotSpec, usize)| {
            let mut wt = vec![0f32; num_blocks * spec.feat * BLOCK];
            for h in 0..d.hidden {
                let (b_idx, lane) = (h / BLOCK, h % BLOCK);
                for f in 0..spec.feat {
                    wt[(b_idx * spec.feat + f) * BLOCK + lane] = w[h * d.feat_total + f_off + f];
                }
            }
            wt
        };
        self.specs.iter().zip(self.feat_offsets()).map(blocks).collect()
    }

    /// Column of group g's first feature in the weight.
    fn feat_offsets(&self) -> Vec<usize> {
        self.specs.iter().scan(0, |acc, s| Some(std::mem::replace(acc, *acc + s.feat))).collect()
    }
}

/// `acc = max(acc, t)`, recording slot `s` (as f32) where `t` wins; strict `>` keeps the first.
#[inline(always)]
fn take_max(t: &[f32; BLOCK], s: f32, acc: &mut [f32; BLOCK], win: &mut [f32; BLOCK]) {
    for l in 0..BLOCK {
        let better = t[l] > acc[l];
        acc[l] = if better { t[l] } else { acc[l] };
        win[l] = if better { s } else { win[l] };
    }
}

/// Max over `valid` slots of `x_s · wb` for one block of [`BLOCK`] output channels, and the
/// winning slot (as f32; −1 if none won). `x` is one row's slots `[S, F]`, `wb` is `[F, BLOCK]`.
/// Two slots at a time, so that the FMA chains overlap.
#[inline(always)]
fn pool_block<M: MulAdd>(x: &[f32], feat: usize, valid: &[u32], wb: &[f32]) -> ([f32; BLOCK], [f32; BLOCK]) {
    let mut acc = [f32::NEG_INFINITY; BLOCK];
    let mut win = [-1f32; BLOCK];
    let mut pairs = valid.chunks_exact(2);
    for pair in &mut pairs {
        let (s0, s1) = (pair[0] as usize, pair[1] as usize);
        let (x0, x1) = (&x[s0 * feat..(s0 + 1) * feat], &x[s1 * feat..(s1 + 1) * feat]);
        let mut t0 = [0f32; BLOCK];
        let mut t1 = [0f32; BLOCK];
        for f in 0..feat {
            let w = &wb[f * BLOCK..(f + 1) * BLOCK];
            let (a, b) = (x0[f], x1[f]);
            for l in 0..BLOCK {
                t0[l] = M::mul_add(a, w[l], t0[l]);
                t1[l] = M::mul_add(b, w[l], t1[l]);
            }
        }
        take_max(&t0, s0 as f32, &mut acc, &mut win);
        take_max(&t1, s1 as f32, &mut acc, &mut win);
    }
    for &s in pairs.remainder() {
        let s = s as usize;
        let xs = &x[s * feat..(s + 1) * feat];
        let mut t = [0f32; BLOCK];
        for (f, &xf) in xs.iter().enumerate() {
            let w = &wb[f * BLOCK..(f + 1) * BLOCK];
            for l in 0..BLOCK {
                t[l] = M::mul_add(xf, w[l], t[l]);
            }
        }
        take_max(&t, s as f32, &mut acc, &mut win);
    }
    (acc, win)
}

/// Whether a slot holds an object: any feature nonzero (−0.0 counts as zero; NaN as nonzero).
/// Exits at the first nonzero feature, which for a real object is almost always the first.
#[inline(always)]
fn is_valid(xs: &[f32]) -> bool {
    xs.iter().any(|&v| v.to_bits() << 1 != 0)
}

/// Forward over a run of rows (one rayon task), compiled per instruction set by [`simd`].
struct ForwardKernel<'a> {
    specs: &'a [SlotSpec],
    obs_dim: usize,
    hidden: usize,
    /// Per group, `Wᵀ` in blocks `[num_blocks][F][BLOCK]`, zero-padded past `hidden`.
    wt_blocks: &'a [Vec<f32>],
    bias: &'a [f32],
    obs: &'a [f32],
    out: &'a mut [f32],
    winners: &'a mut [u32],
}

impl Kernel for ForwardKernel<'_> {
    type Out = ();
    #[inline(always)]
    fn run<M: MulAdd>(self) {
        let h_len = self.hidden;
        let width = h_len * self.specs.len();
        let max_slots = self.specs.iter().map(|s| s.num_slots).max().unwrap_or(0);
        let mut valid: Vec<u32> = Vec::with_capacity(max_slots);
        let (prefetch, d) = (Prefetch::new(), self.obs_dim);
        let rows = self.obs.chunks_exact(d).zip(self.out.chunks_exact_mut(width));
        for (r_idx, ((row, out), win)) in rows.zip(self.winners.chunks_exact_mut(width)).enumerate() {
            if let Some(ahead) = self.obs.get((r_idx + Prefetch::AHEAD) * d..(r_idx + Prefetch::AHEAD + 1) * d) {
                prefetch.rows(ahead);
            }
            let groups = self.specs.iter().zip(self.wt_blocks).zip(out.chunks_exact_mut(h_len));
            for (g_idx, (((spec, wt_blocks), out), win)) in groups.zip(win.chunks_exact_mut(h_len)).enumerate() {
                let x = &row[spec.offset..spec.offset + spec.num_slots * spec.feat];
                valid.clear();
                for (s_idx, xs) in x.chunks_exact(spec.feat).enumerate() {
                    if !spec.masked || is_valid(xs) {
                        valid.push(s_idx as u32);
                    }
                }
                if valid.is_empty() {
                    out.fill(0.0);
                    win.fill(NO_SLOT);
                    continue;
                }
                let bias = &self.bias[g_idx * h_len..(g_idx + 1) * h_len];
                for (b_idx, wb) in wt_blocks.chunks_exact(spec.feat * BLOCK).enumerate() {
                    let (acc, wf) = pool_block::<M>(x, spec.feat, &valid, wb);
                    let lo = b_idx * BLOCK;
                    let n = BLOCK.min(h_len - lo);
                    let outs = out[lo..lo + n].iter_mut().zip(&mut win[lo..lo + n]).zip(&bias[lo..lo + n]);
                    for (((o, w), &b), (&a, &s)) in outs.zip(acc.iter().zip(&wf)) {
                        *o = tanh_f32(a + b);
                        *w = if s < 0.0 { NO_SLOT } else { s as u32 };
                    }
                }
            }
        }
    }
}

/// Backward over a run of rows: partial `(∂W [H, ΣF], ∂b [G·H])`.
struct BackwardKernel<'a> {
    specs: &'a [SlotSpec],
    feat_offsets: &'a [usize],
    dims: Dims,
    obs: &'a [f32],
    y: &'a [f32],
    grad: &'a [f32],
    winners: &'a [u32],
}

impl Kernel for BackwardKernel<'_> {
    type Out = (Vec<f32>, Vec<f32>);
    #[inline(always)]
    fn run<M: MulAdd>(self) -> (Vec<f32>, Vec<f32>) {
        let (h_len, f_total) = (self.dims.hidden, self.dims.feat_total);
        let width = h_len * self.specs.len();
        let mut gw = vec![0f32; h_len * f_total];
        let mut gb = vec![0f32; width];
        let max_span = self.specs.iter().map(|s| s.num_slots * s.feat).max().unwrap_or(0);
        let mut local = vec![0f32; max_span];
        let (prefetch, d) = (Prefetch::new(), self.dims.obs_dim);
        let rows = self.obs.chunks_exact(d).zip(self.y.chunks_exact(width));
        let rest = self.grad.chunks_exact(width).zip(self.winners.chunks_exact(width));
        for (r_idx, ((row, y), (g, win))) in rows.zip(rest).enumerate() {
            if let Some(ahead) = self.obs.get((r_idx + Prefetch::AHEAD) * d..(r_idx + Prefetch::AHEAD + 1) * d) {
                prefetch.rows(ahead);
            }
            for (g_idx, (spec, &f_off)) in self.specs.iter().zip(self.feat_offsets).enumerate() {
                // A sequential copy first (prefetch-friendly); the winners then gather from L1.
                let span = spec.num_slots * spec.feat;
                let x = &mut local[..span];
                x.copy_from_slice(&row[spec.offset..spec.offset + span]);
                let x = &*x;
                let cols = g_idx * h_len..(g_idx + 1) * h_len;
                let (y, g, win) = (&y[cols.clone()], &g[cols.clone()], &win[cols.clone()]);
                let gb = &mut gb[cols];
                for (h, (((&y, &g), &s), gb)) in y.iter().zip(g).zip(win).zip(gb.iter_mut()).enumerate() {
                    if s == NO_SLOT {
                        continue;
                    }
                    let gp = g * (1.0 - y * y);
                    *gb += gp;
                    let xs = &x[s as usize * spec.feat..(s as usize + 1) * spec.feat];
                    let gw_row = &mut gw[h * f_total + f_off..h * f_total + f_off + spec.feat];
                    for (a, &xf) in gw_row.iter_mut().zip(xs) {
                        *a = M::mul_add(gp, xf, *a);
                    }
                }
            }
        }
        (gw, gb)
    }
}

impl CustomOp3 for SlotEncoder {
    fn name(&self) -> &'static str {
        "tpsp-slot-encode"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = self.dims(l1.dims(), l2.dims(), l3.dims())?;
        let obs = contiguous_f32(self.name(), s1, l1)?;
        let w = contiguous_f32(self.name(), s2, l2)?;
        let bias = contiguous_f32(self.name(), s3, l3)?;
        let h_len = d.hidden;
        let wt_blocks = self.weight_blocks(w, d);
        let width = h_len * self.specs.len();
        let mut out = vec![0f32; d.rows * width];
        let mut winners = vec![NO_SLOT; d.rows * width];
        out.par_chunks_mut(ROWS_PER_TASK * width)
            .zip(winners.par_chunks_mut(ROWS_PER_TASK * width))
            .zip(obs.par_chunks(ROWS_PER_TASK * d.obs_dim))
            .for_each(|((out, winners), obs)| {
                simd(ForwardKernel {
                    specs: &self.specs,
                    obs_dim: d.obs_dim,
                    hidden: h_len,
                    wt_blocks: &wt_blocks,
                    bias,
                    obs,
                    out,
                    winners,
                })
            });
        match self.winners.lock() {
            Ok(mut g) => *g = winners,
            Err(_) => candle_core::bail!("slot-encode: winner buffer poisoned"),
        }
        Ok((CpuStorage::F32(out), Shape::from((d.rows, width))))
    }

    fn bwd(
        &self,
        obs: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = self.dims(obs.dims(), weight.dims(), bias.dims())?;
        let width = d.hidden * self.specs.len();
        let winners = match self.winners.lock() {
            Ok(g) => g,
            Err(_) => candle_core::bail!("slot-encode: winner buffer poisoned"),
        };
        if winners.len() != d.rows * width {
            candle_core::bail!("slot-encode: backward without a matching forward")
        }
        let feat_offsets = self.feat_offsets();
        let (gw, gb) = with_f32(obs, |obs| {
            with_f32(res, |y| {
                with_f32(grad_res, |g| {
                    // Per-task partial sums, reduced in task order: deterministic for any thread count.
                    let partials: Vec<(Vec<f32>, Vec<f32>)> = obs
                        .par_chunks(ROWS_PER_TASK * d.obs_dim)
                        .zip(y.par_chunks(ROWS_PER_TASK * width))
                        .zip(g.par_chunks(ROWS_PER_TASK * width))
                        .zip(winners.par_chunks(ROWS_PER_TASK * width))
                        .map(|(((obs, y), grad), winners)| {
                            simd(BackwardKernel {
                                specs: &self.specs,
                                feat_offsets: &feat_offsets,
                                dims: d,
                                obs,
                                y,
                                grad,
                                winners,
                            })
                        })
                        .collect();
                    let mut gw = vec![0f32; d.hidden * d.feat_total];
                    let mut gb = vec![0f32; width];
                    for (pw, pb) in partials {
                        gw.iter_mut().zip(&pw).for_each(|(a, b)| *a += b);
                        gb.iter_mut().zip(&pb).for_each(|(a, b)| *a += b);
                    }
                    Ok((gw, gb))
                })
            })
        })?;
        drop(winners);
        let gw = Tensor::from_vec(gw, (d.hidden, d.feat_total), weight.device())?;
        let gb = Tensor::from_vec(gb, width, bias.device())?;
        Ok((None, Some(gw), Some(gb)))
    }
}

#[cfg(test)]
mod tests;
