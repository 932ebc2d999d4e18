//! `tpsp-sim`: the TPSP driving simulator.
//!
//! GPUDrive-compatible scenes ([`scene`]) and a deterministic generator ([`generate`]), the
//! static road map ([`map`]), perturbation application ([`perturb`]), the world — replay,
//! dynamics, collision, observation, reward — ([`world`]), batched stepping ([`vec_env`]),
//! step threat c_t and rollout threat ξ ([`threat`]), per-episode safety metrics ([`metrics`])
//! and rendering ([`render`]). See ARCHITECTURE §3–§6.

#![forbid(unsafe_code)]

pub mod bench;
pub mod config;
pub mod generate;
pub mod hugepages;
pub mod map;
pub mod math;
pub mod metrics;
pub mod perturb;
pub mod render;
pub mod rng;
pub mod rollout;
pub mod scene;
pub mod source;
pub mod testkit;
pub mod text;
pub mod threat;
pub mod vec_env;
pub mod world;

pub use config::{Control, ObsLayout, SimConfig, Traffic};
pub use perturb::{EpisodeInit, Perturbation, ZMax};
pub use scene::Scene;
