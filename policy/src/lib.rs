//! tpsp-policy: the driving policy π_θ (ARCHITECTURE §7) in candle.
//!
//! - [`PolicyConfig`]: observation layout and widths (paper Table 2: hidden 64, latent 64).
//! - [`Policy`]: the late-fusion actor-critic. Ego, partner and road encoders (Linear + tanh,
//!   the partner and road ones shared over slots and max-pooled over the *valid* slots), a
//!   fusion layer to the latent z_π, an actor head over the 91 discrete actions and a critic head.
//! - [`log_prob_entropy`]: log π(a|s) and the entropy of the categorical, differentiable.
//! - [`Policy::act`] / [`Policy::act_greedy`]: batched, seeded sampling for actors.
//! - Snapshots ([`Policy::to_snapshot`], [`Policy::from_snapshot`]): safetensors bytes with
//!   version metadata; a snapshot for another observation layout is refused.
//! - [`kernels`]: the fused CPU kernels that make this fast (a vectorised tanh op; a fused
//!   "Linear + masked max-pool + tanh" slot encoder that never materialises `[B·S, 64]`; a
//!   fused log-prob/entropy op), about 30× faster to train than the same network in stock
//!   candle ops (`examples/policy_bench.rs`).
//! - [`clip_grad_norm`]: global-norm gradient clipping over a candle `GradStore`.
//! - [`optim`]: AdamW with global-norm clipping and checkpointable state, shared by the learner
//!   (π_θ) and the perturber (G_φ, as Adam with weight decay 0).
//!
//! Processes that train or run π_θ on a small host should start with `CANDLE_NUM_THREADS=1`
//! (candle's element-wise ops inline instead of on a second, spinning thread pool that competes
//! with rayon) and, with glibc, `MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=4294967295`
//! (no page faults on every fresh activation buffer); see `examples/policy_bench.rs`.
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use tpsp_policy::{Policy, PolicyConfig};
//! use tpsp_sim::config::ObsLayout;
//!
//! let cfg = PolicyConfig { layout: ObsLayout { num_partners: 2, num_roads: 3 }, ..Default::default() };
//! let policy = Policy::new(cfg, 7, &Device::Cpu)?;
//! let obs = Tensor::zeros((4, cfg.layout.dim()), candle_core::DType::F32, &Device::Cpu)?;
//! let out = policy.forward(&obs)?;
//! assert_eq!(out.logits.dims(), &[4, tpsp_policy::NUM_ACTIONS]);
//! # Ok::<(), tpsp_policy::PolicyError>(())
//! ```
#![forbid(unsafe_code)]

mod act;
mod config;
mod dist;
mod error;
mod grad;
mod init;
pub mod kernels;
mod net;
pub mod optim;
mod snapshot;

pub use config::{AccelHead, PolicyConfig};
pub use dist::log_prob_entropy;
pub use error::{PolicyError, Result};
pub use grad::clip_grad_norm;
pub use net::{Policy, PolicyOutput};
pub use snapshot::{SNAPSHOT_FORMAT, SnapshotMeta};
pub use tpsp_sim::world::dynamics::NUM_ACTIONS;
