//! `tpsp-learner`: the PPO core — [`gae`], [`ppo`] (clipped loss, value loss, entropy,
//! minibatches) and [`adamw`] (AdamW with global-norm clipping and checkpointable state) —
//! plus [`batcher`], which turns validated trajectory chunks into a flattened batch.

#![forbid(unsafe_code)]

pub mod adamw;
pub mod batcher;
pub mod gae;
pub mod ppo;
