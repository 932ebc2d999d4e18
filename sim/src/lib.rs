//! `tpsp-sim`: the TPSP driving simulator.
//!
//! GPUDrive-compatible scenes ([`scene`]) and a deterministic generator ([`generate`]), the
//! static road map ([`map`]), perturbation application ([`perturb`]), the world — replay,
//! dynamics, collision, observation, reward — ([`world`]), batched stepping ([`vec_env`]),
//! step threat c_t and rollout threat ξ ([`threat`]), per-episode safety metrics ([`metrics`])
//! and rendering ([`render`]). See ARCHITECTURE §3–§6.

pub mod map;
pub mod math;
pub mod scene;
pub mod world;
