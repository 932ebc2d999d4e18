//! `tpsp-learner`: the PPO core — [`gae`] and [`ppo`] (clipped loss, value loss, entropy,
//! minibatches; AdamW with global-norm clipping and checkpointable state comes from
//! [`tpsp_policy::optim`], shared with the perturber) — plus [`batcher`], which turns validated
//! trajectory chunks into a flattened batch, and [`intake`], the gate and the staleness rule every
//! chunk passes, from shared memory or the trajectory relay. [`learn`] is the learner's state and
//! its step from a full batch to the next version, [`checkpoint`] its files, and [`worker`] the
//! process around them (its session with the coordinator, the relay, the intake loop).

#![forbid(unsafe_code)]

pub mod batcher;
pub mod checkpoint;
pub mod gae;
pub mod intake;
pub mod learn;
pub mod ppo;
pub mod worker;
