//! tpsp-perturber: the perturber core (ARCHITECTURE §3, §5, §7; paper "Method"), synchronous
//! and unit-tested; the gRPC service is a thin layer on top.
//!
//! - [`features`]: [`SceneFeatures`] of a scene as drawn, at t₀, in the ego frame (e_ego,
//!   e_obj for up to N_MAX = 32 objects with a mask and their scene indices, e_road from the
//!   ego's policy observation, e_risk), plus the ego's observation row for z_π̄;
//!   [`FeatureExtractor`] reuses its buffers. [`FeatureBatch`] packs B scenes for G_φ.
//! - [`net`]: G_φ ([`GNet`], [`GNetConfig`]) in candle: encoders, ego-query attention,
//!   fusion, object scores and top-K selection, μ / log σ heads over `[B, 2K+4]`.
//! - [`dist`]: z_raw ~ N(μ, σ²), z = λ·z_max ⊙ tanh(z_raw), masked log-probs and entropy, the
//!   squashed density, z → [`tpsp_sim::Perturbation`].
//! - [`select`]: [`Selection`], top-K and random-K slot selection.
//! - [`schedule`]: [`LinearSchedule`] (λ 0.2 → 1.0; also p_B 0 → 0.5).
//! - [`update`]: the REINFORCE trainer [`Reinforce`] on Δξ, and [`buffer_candidates`];
//!   [`checkpoint`]: its safetensors checkpoints.
//! - [`mode`]: [`Mode`] (`tpsp`, `tpsp_no_pa`, `random`) and the high-level [`Proposer`].
//! - [`worker`]: the `perturber` process: its session with the coordinator, the server, the
//!   outcomes of the reports.
//!
//! ```
//! use candle_core::Device;
//! use tpsp_perturber::{FeatureExtractor, Mode, PerturberConfig, Proposer};
//! use tpsp_sim::rng::Rng;
//! use tpsp_sim::testkit::{Car, compile, straight_road};
//!
//! let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(30.0, 0.0, 5.0)], 5.5));
//! let features = FeatureExtractor::new(Default::default())?.extract(&scene)?;
//! let cfg = PerturberConfig { mode: Mode::TpspNoPa, ..Default::default() };
//! let mut proposer = Proposer::new(&cfg, 1, &Device::Cpu)?;
//! let lambda = cfg.lambda.at(0.0);
//! let proposals = proposer.propose(&[features], &[], lambda, &mut Rng::new(7))?;
//! let z = proposals[0].perturbation;
//! assert_eq!(z.objects()[0].obj, 1);
//! assert!(tpsp_sim::perturb::apply(&scene, &z).is_ok());
//! # Ok::<(), tpsp_perturber::PerturberError>(())
//! ```
#![forbid(unsafe_code)]

pub mod batch;
pub mod checkpoint;
pub mod dist;
mod error;
pub mod features;
pub mod mode;
pub mod net;
pub mod schedule;
pub mod select;
pub mod service;
#[cfg(test)]
pub(crate) mod testutil;
pub mod update;
pub mod worker;

pub use batch::FeatureBatch;
pub use checkpoint::CHECKPOINT_FORMAT;
pub use dist::{Sample, Z_DIM};
pub use error::{PerturberError, Result};
pub use features::{FeatureExtractor, N_MAX, SceneFeatures};
pub use mode::{Mode, PerturberConfig, Proposal, Proposer};
pub use net::{GNet, GNetConfig, GOutput, RowScale};
pub use schedule::LinearSchedule;
pub use select::Selection;
pub use update::{Reinforce, ReinforceConfig, UpdateStats, buffer_candidates, buffer_candidates_top};
