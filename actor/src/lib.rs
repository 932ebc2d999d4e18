//! `tpsp-actor`: the actor role. [`collect`] is the synchronous core — E envs stepped with
//! batched inference by π_θ̄, each step written straight into a trajectory chunk; [`worker`] is
//! the process around it (its session with the coordinator, the control plane, the chunks'
//! transport); [`cli`] is the `actor` command line.

#![forbid(unsafe_code)]

pub mod bench;
pub mod cli;
pub mod collect;
pub mod eval;
pub mod perturb;
pub mod render;
pub mod trace;
pub mod transport_bench;
pub mod worker;
