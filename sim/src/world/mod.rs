//! The world: episode state, log replay, dynamics, collision, observation and reward.

/// A goal is reached when ‖pos − goal‖ < 2.0 m.
pub const GOAL_RADIUS_M: f32 = 2.0;
