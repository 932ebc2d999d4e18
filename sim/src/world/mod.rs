//! The world: episode state, log replay, dynamics, collision, observation and reward.

pub mod collision;
pub mod dynamics;
pub mod env;
pub mod obs;
pub mod replay;
pub mod traffic;

pub use env::{EPISODE_STEPS, StepEvents, World};
pub use obs::{ObsScratch, write_obs};

/// A goal is reached when ‖pos − goal‖ < 2.0 m.
pub const GOAL_RADIUS_M: f32 = 2.0;
