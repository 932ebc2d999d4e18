//! `tpsp-learner`: the PPO core — [`gae`] and [`ppo`] (clipped loss, value loss, entropy,
//! minibatches; AdamW with global-norm clipping and checkpointable state comes from
//! [`tpsp_policy::optim`], shared with the perturber) — plus [`batcher`], which turns validated
//! trajectory chunks into a flattened batch, and [`intake`], the gate and the staleness rule every
//! chunk passes, from shared memory or the trajectory relay.

#![forbid(unsafe_code)]

pub mod batcher;
pub mod gae;
pub mod intake;
pub mod ppo;
