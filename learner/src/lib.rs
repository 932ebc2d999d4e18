//! `tpsp-learner`: the PPO core — [`gae`] and [`ppo`] (clipped loss, value loss, entropy,
//! minibatches; AdamW with global-norm clipping and checkpointable state comes from
//! [`tpsp_policy::optim`], shared with the perturber) — plus [`batcher`], which turns validated
//! trajectory chunks into a flattened batch.

#![forbid(unsafe_code)]

pub mod batcher;
pub mod gae;
pub mod ppo;
