//! Fused CPU kernels for π_θ, written as candle custom ops with hand-written backward passes.
//!
//! Candle's CPU `tanh` is a scalar libm call (~10–16 ns per element) and every op allocates a
//! fresh tensor, so the straightforward network spends most of its time in `tanh` and in
//! memory traffic over `[B·S, 64]` slot activations (it trains ~15× slower than this one; see
//! `examples/policy_bench.rs --naive`). These kernels remove that:
//!
//! - [`fast_tanh`] ([`tanh`]): a rational approximation of tanh (max abs error ≈ 4e-7) in a
//!   tight loop that the compiler vectorises, with backward `grad · (1 − y²)`.
//! - [`slot_encode_groups`] ([`slot_pool`]): `Linear + tanh + masked max-pool over slots` for the
//!   ego, partner and road groups fused into one pass over the raw observation rows. Because
//!   tanh is monotonic and the bias is shared by all slots, `max_s tanh(x_s·Wᵀ + b) =
//!   tanh(max_s (x_s·Wᵀ) + b)`, so neither the per-slot activations nor the validity mask are
//!   ever materialised.
//! - [`bias_tanh`]: `tanh(x + b)` as one node (the fusion layer).
//! - [`log_prob_entropy_op`] ([`softmax`]): log π(a|s) and the entropy of the categorical from
//!   the logits in one pass, with a vectorisable [`exp_f32`].
//!
//! Fewer, fused nodes matter twice in candle: each op allocates its output, and backward
//! accumulates every edge's gradient into a fresh zero tensor.
//!
//! All run on the rayon pool and are vectorised for the best instruction set found at run time
//! (AVX-512, AVX2+FMA, else SSE2) through `pulp`'s safe dispatch, so there is no `unsafe` here.
//! Results do not depend on the number of threads (reductions are summed in a fixed order); they
//! may differ in the last bits between instruction sets (FMA or not). CPU only: on another
//! device the ops return an error.

pub mod slot_pool;
pub mod softmax;
pub mod tanh;

pub use slot_pool::{SlotSpec, slot_encode, slot_encode_groups};
pub use softmax::{exp_f32, log_prob_entropy_op};
pub use tanh::{bias_tanh, fast_tanh, tanh_f32, tanh_slice};

use candle_core::{CpuStorage, Layout, Tensor};

/// Rows per rayon task in the kernels; fixed so that reductions are summed in a fixed order.
pub(crate) const ROWS_PER_TASK: usize = 32;

/// A piece of work to compile for the best SIMD instruction set of this CPU.
///
/// Implementors mark `run` `#[inline(always)]` and call only `#[inline(always)]` helpers, so
/// that the whole body is inlined into `pulp`'s `#[target_feature]` entry point and vectorised
/// for it (a closure would be compiled separately, for baseline SSE2, and merely called).
/// `M` says whether `a·b + c` may use a fused multiply-add instruction.
pub(crate) trait Kernel {
    type Out;
    fn run<M: MulAdd>(self) -> Self::Out;
}

/// `a·b + c`, fused where the instruction set has FMA.
pub(crate) trait MulAdd {
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}

/// With FMA (AVX2+FMA, AVX-512, aarch64): one rounding.
pub(crate) struct Fused;
impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

/// Without FMA (`f32::mul_add` would be a libm call there).
pub(crate) struct Unfused;
impl MulAdd for Unfused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

struct Dispatch<K, M>(K, std::marker::PhantomData<M>);

impl<K: Kernel, M: MulAdd> pulp::WithSimd for Dispatch<K, M> {
    type Output = K::Out;
    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> K::Out {
        self.0.run::<M>()
    }
}

/// Run `k` compiled for AVX-512 or AVX2+FMA where this CPU has them, else for the baseline
/// (safe runtime dispatch through `pulp`).
#[inline]
pub(crate) fn simd<K: Kernel>(k: K) -> K::Out {
    #[cfg(target_arch = "x86_64")]
    {
        use std::marker::PhantomData;
        match pulp::Arch::new() {
            pulp::Arch::V4(s) => pulp::Simd::vectorize(s, Dispatch::<K, Fused>(k, PhantomData)),
            pulp::Arch::V3(s) => pulp::Simd::vectorize(s, Dispatch::<K, Fused>(k, PhantomData)),
            _ => k.run::<Unfused>(),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        k.run::<Fused>()
    }
}

/// A software prefetcher for the rows a kernel will read next (safe: `pulp`'s SSE token).
///
/// Observation rows are ~4 KB apart, one page each, so the hardware prefetcher cannot run ahead
/// across them and the first touch of every row stalls on memory. Kernels call
/// [`Prefetch::rows`] for a row a few ahead of the one they work on.
#[derive(Clone, Copy)]
pub(crate) struct Prefetch {
    #[cfg(target_arch = "x86_64")]
    sse: Option<pulp::core_arch::x86::Sse>,
}

impl Prefetch {
    /// How many rows ahead kernels prefetch.
    pub const AHEAD: usize = 2;

    #[inline(always)]
    pub fn new() -> Prefetch {
        Prefetch {
            #[cfg(target_arch = "x86_64")]
            sse: pulp::core_arch::x86::Sse::try_new(),
        }
    }

    /// Hint that `data` will be read soon (one prefetch per 64-byte line); a no-op off x86-64.
    #[inline(always)]
    pub fn rows(self, data: &[f32]) {
        #[cfg(target_arch = "x86_64")]
        if let Some(sse) = self.sse {
            for line in data.chunks(16) {
                sse._mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(line.as_ptr().cast());
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = data;
    }
}

/// The contiguous f32 data of a CPU storage, or an error naming the op.
pub(crate) fn contiguous_f32<'a>(op: &str, s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{op}: input must be contiguous (shape {:?}, strides {:?})", l.dims(), l.stride()),
    }
}

/// Call `f` with the contiguous f32 data of a CPU tensor (copying only if it is strided).
pub(crate) fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> candle_core::Result<R>) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        candle_core::Storage::Cpu(cpu) => f(contiguous_f32("read", cpu, layout)?),
        _ => candle_core::bail!("tpsp-policy kernels run on the CPU device only"),
    }
}
