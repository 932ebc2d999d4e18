//! `learner`: joins the coordinator, subscribes to the run's trajectory chunks over iceoryx2
//! (and serves the trajectory relay when `learner.relay_addr` is set), runs PPO on each batch and
//! publishes every new policy version, checkpointed (`tpsp_learner::worker`).

use clap::Parser;
use std::path::PathBuf;
use tpsp_learner::worker::{WorkerArgs, run};
use tpsp_proto::telemetry;

#[derive(Parser, Debug)]
#[command(name = "learner", version, about = "TPSP learner: PPO on the actors' trajectory chunks")]
struct Args {
    /// Coordinator URL.
    #[arg(long, default_value = "http://127.0.0.1:50061")]
    coordinator: String,
    #[arg(long, default_value = "learner-0")]
    name: String,
    /// Run directory (checkpoints go to DIR/checkpoints).
    #[arg(long)]
    run_dir: PathBuf,
    /// The trajectory relay's address as actors reach it (default: the scheme and the bound
    /// address, with this host's name for an unspecified IP such as 0.0.0.0).
    #[arg(long)]
    relay_advertise: Option<String>,
}

fn main() -> std::process::ExitCode {
    tpsp_sim::hugepages::reexec();
    let phases = telemetry::init("info", telemetry::LogTo::Stdout);
    let a = Args::parse();
    let args =
        WorkerArgs { coordinator: a.coordinator, name: a.name, run_dir: a.run_dir, relay_advertise: a.relay_advertise };
    match run(&args, &phases) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
