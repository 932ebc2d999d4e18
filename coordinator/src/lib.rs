//! `tpsp-coordinator`: the coordinator role. [`state`] is the synchronous core (membership,
//! policy store, scene sampler, per-version statistics), [`service`] the `tpsp.v1.Coordinator`
//! gRPC layer over it, [`rundir`] the run directory, [`supervisor`] the process supervisor of
//! `coordinator up`, [`gate`] the clock of the λ and p_B schedules, [`server`] wires the service
//! onto a TCP listener, and [`http`] serves the Prometheus metrics and the live status page
//! ([`status`]); [`certs`] writes a private CA and a certificate for TLS.

#![forbid(unsafe_code)]

pub mod buffer;
pub mod certs;
pub mod cli;
pub mod experiment;
mod experiment_run;
pub mod gate;
pub mod http;
pub mod ladder;
mod ladder_run;
pub mod limits;
pub mod plot;
pub mod rundir;
pub mod select;
mod select_run;
pub mod server;
pub mod service;
pub mod state;
pub mod status;
pub mod supervisor;
pub mod topology;
pub mod up;
