//! `perturber`: serves `tpsp.v1.Perturber`. It joins the coordinator (advertising its address,
//! which actors learn from their heartbeats), keeps its own copy of π_θ̄ current by watching
//! policy versions, samples z from G_φ, trains G_φ on the paired threat reports, pushes buffer
//! candidates and its stats to the coordinator, and checkpoints G_φ in the run directory
//! (`tpsp_perturber::worker`).

use clap::Parser;
use std::net::SocketAddr;
use std::path::PathBuf;
use tpsp_perturber::worker::{WorkerArgs, run};

#[derive(Parser, Debug)]
#[command(name = "perturber", version, about = "TPSP perturber: G_φ, threat-guided REINFORCE, buffer candidates")]
struct Args {
    #[arg(long, default_value = "http://127.0.0.1:50061")]
    coordinator: String,
    #[arg(long, default_value = "perturber-0")]
    name: String,
    /// Listen address (default: the run config's perturber.addr; port 0 picks a free port).
    #[arg(long)]
    addr: Option<SocketAddr>,
    /// Address actors should dial (default: http://<bound address>).
    #[arg(long)]
    advertise: Option<String>,
    /// Run directory: G_φ checkpoints go to <run-dir>/checkpoints, batches to perturber.csv.
    #[arg(long)]
    run_dir: Option<PathBuf>,
}

fn main() -> std::process::ExitCode {
    tpsp_sim::hugepages::reexec();
    tpsp_proto::telemetry::init("info", tpsp_proto::telemetry::LogTo::Stdout);
    let a = Args::parse();
    let args = WorkerArgs {
        coordinator: a.coordinator,
        name: a.name,
        addr: a.addr,
        advertise: a.advertise,
        run_dir: a.run_dir,
    };
    let rt = match tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: tokio runtime: {e}");
            return std::process::ExitCode::from(2);
        }
    };
    match rt.block_on(run(&args)) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
