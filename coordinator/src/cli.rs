//! The `coordinator` command line: `up` ([`crate::up`]), `stats`, `health`, `eval`, `ladder`,
//! `plot`, `bench`, `experiment`, `select` and `certs`.

use crate::up::{EvalSim, run_bench, run_eval, up};
use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;
use tpsp_proto::config::RunConfig;
use tpsp_proto::v1;

/// The embedded default run: full TPSP on generated scenes with the single_host preset.
pub(crate) const DEFAULT_CONFIG: &str = include_str!("../../configs/tpsp.toml");

#[derive(Parser, Debug)]
#[command(name = "coordinator", version, about = "TPSP coordinator: run, watch and evaluate training")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Serve the coordinator and run the learner and actors as supervised child processes.
    Up {
        /// A run config (e.g. configs/vanilla_ppo.toml) over the built-in defaults of every option; without one the embedded configs/tpsp.toml runs.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override one key, e.g. --set learner.lr=1e-4 (repeatable).
        #[arg(long = "set")]
        sets: Vec<String>,
        /// Shorthand for --set run.env_steps=N.
        #[arg(long)]
        env_steps: Option<u64>,
        /// Run directory (default runs/<name>-<unix time>).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Continue the run in DIR from its last checkpoint.
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Serve only: spawn nothing and wait for workers started elsewhere.
        #[arg(long)]
        serve_only: bool,
        /// With --serve-only: the topology (deploy/topologies/*.toml) whose workers to wait for;
        /// the run starts when its quorum has joined, or after the timeout with whoever has.
        #[arg(long, requires = "serve_only", value_name = "FILE")]
        topology: Option<PathBuf>,
        /// With --topology: seconds to wait for the quorum (default: the file's
        /// quorum.timeout_s, else 300).
        #[arg(long, requires = "topology", value_name = "SECS")]
        quorum_timeout_s: Option<f64>,
        /// Listen address (overrides coordinator.addr; port 0 picks a free port).
        #[arg(long)]
        addr: Option<SocketAddr>,
        /// Skip the held-out evaluation at the end.
        #[arg(long)]
        no_eval: bool,
    },
    /// Evaluate a policy checkpoint on held-out scenes (runs `actor eval` as a process).
    Eval {
        /// A policy snapshot (runs/<name>/checkpoints/policy-v<N>.safetensors).
        #[arg(long)]
        policy: PathBuf,
        /// Scene source: dir:PATH or gen:FAMILY[,…]@A..B.
        #[arg(long)]
        scenes: String,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Where to write the JSON report (default: next to the policy, eval-<stem>.json).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Sample actions with this seed instead of taking the most likely one (greedy).
        #[arg(long)]
        sample: Option<u64>,
        /// Background traffic: log | reactive (use the run's `sim.traffic`).
        #[arg(long, default_value = "log")]
        traffic: String,
        /// End the ego's episode when it goes off-road (use the run's `sim.offroad_ends_episode`).
        #[arg(long)]
        offroad_ends_episode: bool,
        /// Hardest braking of the ego, m/s² (use the run's `sim.max_brake_mps2`).
        #[arg(long, default_value_t = 4.0)]
        max_brake: f32,
        /// Every controllable vehicle of every scene is the ego once (--episodes is ignored).
        #[arg(long)]
        all_egos: bool,
    },
    /// The learning ladder: train vanilla PPO on one scene per family, one real scene, 64
    /// scenes and the held-out set, each with a stated budget, and print PASS/FAIL with the
    /// figures (resumable: finished rungs are judged again, not retrained).
    Ladder {
        /// Ladder directory (default runs/ladder).
        #[arg(long, default_value = "runs/ladder")]
        out: PathBuf,
        /// Only these rungs (comma-separated names, e.g. single-cut_in,train-64).
        #[arg(long)]
        rungs: Option<String>,
        /// Budget of the held-out rung (default: the main job's run.env_steps).
        #[arg(long)]
        main_steps: Option<u64>,
        /// Override one key in every rung, e.g. --set learner.lr=1e-4 (repeatable).
        #[arg(long = "set")]
        sets: Vec<String>,
    },
    /// Write PNG learning curves of a run directory to RUN_DIR/plots/; with several run
    /// directories, also one overlay of them all (goal, at-fault collision, return, entropy
    /// against env steps) to --out.
    Plot {
        #[arg(required = true)]
        run_dirs: Vec<PathBuf>,
        /// The overlay PNG (default: overlay.png in the current directory).
        #[arg(long, default_value = "overlay.png")]
        out: PathBuf,
    },
    /// The two-stage safety benchmark of a policy checkpoint (runs `actor bench`): stage 1 on
    /// the held-out generated scenes (and the real scenes where present), stage 2 on the same
    /// scenes with the frozen hard perturbations of bench/two_stage/stage2.jsonl.
    Bench {
        #[arg(long)]
        policy: PathBuf,
        /// The run config whose sim settings (traffic, off-road rule) the episodes use
        /// (default: the embedded configs/tpsp.toml, the same for every method config).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value = tpsp_sim::source::STAGE2_FILE)]
        stage2: PathBuf,
        #[arg(long, default_value = tpsp_sim::source::STAGE_SCENES)]
        scenes: String,
        /// Write bench.json and bench.md here (default: next to the policy).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The ablation grid: each config at each seed trained at one budget, then benchmarked;
    /// writes OUT/summary.md and OUT/fig3.png. Resumable: finished cells are skipped.
    Experiment {
        /// Comma-separated config names in configs/ (or .toml paths).
        #[arg(long, default_value = "vanilla_ppo,random_perturbation,tpsp_no_pa,tpsp")]
        configs: String,
        /// Seeds 1..=N.
        #[arg(long, default_value_t = 3)]
        seeds: u64,
        /// The budget of every cell (default: each config's run.env_steps, which is the same).
        #[arg(long)]
        env_steps: Option<u64>,
        #[arg(long)]
        out: PathBuf,
        /// The config the steps-to-reach target comes from.
        #[arg(long, default_value = "vanilla_ppo")]
        baseline: String,
        /// Override one key in every cell (repeatable).
        #[arg(long = "set")]
        sets: Vec<String>,
        /// Train nothing: rewrite summary.md, fig3.png and the scene renders from the finished cells.
        #[arg(long)]
        report_only: bool,
    },
    /// Select a finished run's policy: validate some of its checkpoints on run.select_scenes
    /// and name the one with the most clean episodes (`coordinator up` does this at the end).
    Select {
        /// The run directory (its config.toml gives the validation settings).
        #[arg(long)]
        run_dir: PathBuf,
        /// Override one key of the run's config, e.g. --set run.select_candidates=32.
        #[arg(long = "set")]
        sets: Vec<String>,
    },
    /// Write a private CA and a certificate it signs for --hosts (ca.pem, cert.pem, key.pem in
    /// --out), for TLS: export TPSP_TLS_CA=OUT/ca.pem TPSP_TLS_CERT=OUT/cert.pem
    /// TPSP_TLS_KEY=OUT/key.pem (and TPSP_TLS_CLIENT_AUTH=1 for mutual TLS) before `up`.
    Certs {
        #[arg(long)]
        out: PathBuf,
        /// Names and IP addresses the certificate is for (comma-separated).
        #[arg(long, default_value = "localhost,127.0.0.1", value_delimiter = ',')]
        hosts: Vec<String>,
    },
    /// Ask a server's gRPC health service (grpc.health.v1) whether it serves: exit 0 when it
    /// answers SERVING, 2 otherwise (for container healthchecks: the image has no shell).
    Health {
        #[arg(long, default_value = "http://127.0.0.1:50061")]
        addr: String,
        /// The service to ask about (default: the server as a whole).
        #[arg(long, default_value = "")]
        service: String,
    },
    /// Show a running coordinator's stats.
    Stats {
        #[arg(long, default_value = "http://127.0.0.1:50061")]
        addr: String,
        /// Keep printing, once a second.
        #[arg(long)]
        watch: bool,
        #[arg(long)]
        json: bool,
    },
}

/// The `coordinator` command: parse the command line and run the subcommand; exit 2 on an error.
pub fn main() -> ExitCode {
    // Before any thread starts; the roles it spawns inherit the setting.
    tpsp_sim::hugepages::reexec();
    // The progress line is the interface: logs below warnings only with RUST_LOG=info.
    tpsp_proto::telemetry::init("warn", tpsp_proto::telemetry::LogTo::Stderr);
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run() -> Result<()> {
    let cli = Cli::parse();
    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().thread_name("coord-rt").build()?;
    match cli.cmd {
        Cmd::Up { config, sets, env_steps, run_dir, resume, serve_only, topology, quorum_timeout_s, addr, no_eval } => {
            let serve = crate::up::Serve { only: serve_only, topology, quorum_timeout_s };
            rt.block_on(up(config, sets, env_steps, run_dir, resume, serve, addr, no_eval))
        }
        Cmd::Stats { addr, watch, json } => rt.block_on(stats(addr, watch, json)),
        Cmd::Health { addr, service } => rt.block_on(health(&addr, &service)),
        Cmd::Eval { policy, scenes, episodes, out, sample, traffic, offroad_ends_episode, max_brake, all_egos } => {
            let out = out.unwrap_or_else(|| {
                policy.with_file_name(format!(
                    "eval-{}.json",
                    policy.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
                ))
            });
            run_eval(
                &policy,
                &scenes,
                episodes,
                &out,
                sample,
                &EvalSim { traffic: &traffic, offroad_ends_episode, max_brake_mps2: max_brake, all_egos },
                false,
            )
        }
        Cmd::Ladder { out, rungs, main_steps, sets } => {
            let main_steps = match main_steps {
                Some(n) => n,
                None => RunConfig::from_layers(&[DEFAULT_CONFIG], &[])?.run.env_steps,
            };
            if crate::ladder_run::ladder(&out, rungs.as_deref(), main_steps, &sets)? {
                Ok(())
            } else {
                bail!("some rungs failed")
            }
        }
        Cmd::Plot { run_dirs, out } => {
            for run_dir in &run_dirs {
                let (_, ranges) = crate::plot::plot(run_dir)?;
                for r in ranges {
                    println!("{r}");
                }
            }
            if run_dirs.len() > 1 {
                crate::plot::overlay_runs(&run_dirs, &out)?;
                println!("overlay of {} runs: {}", run_dirs.len(), out.display());
            }
            Ok(())
        }
        Cmd::Bench { policy, config, stage2, scenes, out } => {
            let cfg = match &config {
                Some(p) => crate::experiment_run::load_config(p, &[])?,
                None => RunConfig::from_layers(&[DEFAULT_CONFIG], &[])?,
            };
            let out = out.unwrap_or_else(|| policy.parent().map(Path::to_path_buf).unwrap_or_default());
            run_bench(&policy, &cfg, &stage2, &scenes, &out)
        }
        Cmd::Experiment { configs, seeds, env_steps, out, baseline, sets, report_only } => {
            crate::experiment_run::experiment(&configs, seeds, env_steps, &out, &baseline, &sets, report_only)
        }
        Cmd::Select { run_dir, sets } => crate::select_run::select_cmd(&run_dir, &sets),
        Cmd::Certs { out, hosts } => {
            let f = crate::certs::write(&out, &hosts)?;
            println!("export {}={}", tpsp_proto::tls::CA_ENV, f.ca.display());
            println!("export {}={}", tpsp_proto::tls::CERT_ENV, f.cert.display());
            println!("export {}={}", tpsp_proto::tls::KEY_ENV, f.key.display());
            println!("# and for mutual TLS: export {}=1", tpsp_proto::tls::CLIENT_AUTH_ENV);
            Ok(())
        }
    }
}

/// `coordinator health`: one grpc.health.v1 Check.
async fn health(addr: &str, service: &str) -> Result<()> {
    use tonic_health::pb::health_check_response::ServingStatus;
    let ch = tpsp_proto::client::connect_channel(addr, Duration::from_secs(5)).await?;
    let mut client = tonic_health::pb::health_client::HealthClient::new(ch);
    let r = client
        .check(tonic_health::pb::HealthCheckRequest { service: service.to_string() })
        .await
        .with_context(|| format!("health check of {addr}"))?
        .into_inner();
    let status = ServingStatus::try_from(r.status).unwrap_or(ServingStatus::Unknown);
    println!(
        "{addr}{}: {}",
        if service.is_empty() { String::new() } else { format!(" {service}") },
        status.as_str_name()
    );
    anyhow::ensure!(status == ServingStatus::Serving, "{addr} is not serving ({})", status.as_str_name());
    Ok(())
}

/// One line per worker, sorted by role then name: where it runs (the host it named, and the
/// address its Join came from) and how it moves trajectories.
pub(crate) fn worker_table(workers: &[v1::WorkerInfo]) -> String {
    let mut w: Vec<&v1::WorkerInfo> = workers.iter().collect();
    w.sort_by_key(|a| (a.role, natural_key(&a.name)));
    let dash = |s: &str| if s.is_empty() { "-".to_string() } else { s.to_string() };
    let mut out = format!(
        "  {:<14} {:<10} {:<28} {:<22} {:<9} {:>9}\n",
        "worker", "role", "host", "peer", "transport", "last seen"
    );
    for x in w {
        let role = match v1::Role::try_from(x.role) {
            Ok(v1::Role::Actor) => "actor",
            Ok(v1::Role::Learner) => "learner",
            Ok(v1::Role::Perturber) => "perturber",
            _ => "?",
        };
        out += &format!(
            "  {:<14} {:<10} {:<28} {:<22} {:<9} {:>7} ms\n",
            x.name,
            role,
            dash(&x.host),
            dash(&x.peer),
            dash(&x.transport),
            x.last_seen_ms
        );
    }
    out
}

/// "actor-10" after "actor-9": the name's trailing number compared as a number.
fn natural_key(name: &str) -> (String, u64) {
    let digits = name.len() - name.trim_end_matches(|c: char| c.is_ascii_digit()).len();
    let (stem, num) = name.split_at(name.len() - digits);
    (stem.to_string(), num.parse().unwrap_or(0))
}

async fn stats(addr: String, watch: bool, json: bool) -> Result<()> {
    // The roles' own client: TLS and the token from the environment, as they have them.
    let mut client = tpsp_proto::client::connect(&addr, Duration::from_secs(5))
        .await
        .with_context(|| format!("connecting to {addr}"))?;
    loop {
        let s = client.get_stats(v1::GetStatsRequest {}).await?.into_inner();
        if json {
            let workers: Vec<_> = s.workers.iter().map(|w| serde_json::json!({"worker_id": w.worker_id, "role": w.role, "name": w.name, "last_seen_ms": w.last_seen_ms,
                "host": w.host, "transport": w.transport, "peer": w.peer})).collect();
            println!(
                "{}",
                serde_json::json!({"run_id": s.run_id, "policy_version": s.policy_version, "env_steps": s.env_steps, "km": s.km, "sps": s.sps, "episodes": s.episodes,
                    "return": s.mean_return, "collision_rate": s.collision_rate, "off_road_rate": s.off_road_rate, "goal_rate": s.goal_rate,
                    "nc": s.nc, "dac": s.dac, "ttc": s.ttc, "ep": s.ep, "elapsed_s": s.elapsed_s, "stopping": s.stopping, "workers": workers,
                    "buffer_size": s.buffer_size, "p_buffer": s.p_buffer, "buffer_xi_mean": s.buffer_xi_mean,
                    "perturber": s.perturber.as_ref().map(|p| serde_json::json!({"mode": p.mode, "lambda": p.lambda, "updates": p.updates,
                        "perturbations": p.perturbations, "reports": p.reports, "delta_xi_mean": p.delta_xi_mean, "delta_xi_std": p.delta_xi_std,
                        "delta_xi_hist": p.delta_xi_hist, "xi_per_mean": p.xi_per_mean, "xi_org_mean": p.xi_org_mean,
                        "infeasible_fraction": p.infeasible_fraction, "selected_types": {"vehicle": p.selected_types.first(),
                        "pedestrian": p.selected_types.get(1), "cyclist": p.selected_types.get(2)}, "policy_version": p.policy_version,
                        "loss": p.loss, "entropy": p.entropy}))})
            );
        } else {
            println!(
                "run {}  v{}  steps {}  sps {:.0}  episodes {}  return {:.3}  collision {:.1}%  off-road {:.1}%  goal {:.1}%  NC {:.3} DAC {:.3} TTC {:.3} EP {:.3}  workers {}",
                s.run_id,
                s.policy_version,
                s.env_steps,
                s.sps,
                s.episodes,
                s.mean_return,
                100.0 * s.collision_rate,
                100.0 * s.off_road_rate,
                100.0 * s.goal_rate,
                s.nc,
                s.dac,
                s.ttc,
                s.ep,
                s.workers.len()
            );
            if let Some(p) = &s.perturber {
                let t = |i: usize| p.selected_types.get(i).copied().unwrap_or(0);
                println!(
                    "  perturber {}  λ {:.3}  G_φ updates {}  |B| {} (mean ξ {:.3})  p_B {:.3}  Δξ {:+.4} ± {:.4}  ξ_per {:.4}  ξ_org {:.4}  infeasible {:.1}%  selected: vehicle {} pedestrian {} cyclist {}",
                    p.mode,
                    p.lambda,
                    p.updates,
                    s.buffer_size,
                    s.buffer_xi_mean,
                    s.p_buffer,
                    p.delta_xi_mean,
                    p.delta_xi_std,
                    p.xi_per_mean,
                    p.xi_org_mean,
                    100.0 * p.infeasible_fraction,
                    t(0),
                    t(1),
                    t(2)
                );
                println!("  Δξ histogram over [-1, 1]: {:?}", p.delta_xi_hist);
            }
            if !watch {
                print!("{}", worker_table(&s.workers));
            }
        }
        if !watch {
            return Ok(());
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
}
