//! `coordinator`: the front door of a TPSP run — `up` (serve, spawn and supervise the roles),
//! `stats`, `eval` and `plot`.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tpsp_coordinator::rundir::RunDir;
use tpsp_coordinator::service::CoordinatorService;
use tpsp_coordinator::state::Core;
use tpsp_coordinator::supervisor::{ChildSpec, RestartPolicy, SuperviseEvent, Supervisor, sibling_binary};
use tpsp_proto::config::RunConfig;
use tpsp_proto::v1;
use tpsp_sim::source::SceneSource;

mod experiment_run;
mod ladder_run;
mod select_run;

/// The embedded default run: full TPSP on generated scenes with the single_host preset.
const DEFAULT_CONFIG: &str = include_str!("../../configs/tpsp.toml");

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

fn main() -> ExitCode {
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
        Cmd::Up { config, sets, env_steps, run_dir, resume, serve_only, addr, no_eval } => {
            rt.block_on(up(config, sets, env_steps, run_dir, resume, serve_only, addr, no_eval))
        }
        Cmd::Stats { addr, watch, json } => rt.block_on(stats(addr, watch, json)),
        Cmd::Health { addr, service } => rt.block_on(health(&addr, &service)),
        Cmd::Eval { policy, scenes, episodes, out, sample, traffic, offroad_ends_episode, all_egos } => {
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
                &EvalSim { traffic: &traffic, offroad_ends_episode, all_egos },
                false,
            )
        }
        Cmd::Ladder { out, rungs, main_steps, sets } => {
            let main_steps = match main_steps {
                Some(n) => n,
                None => RunConfig::from_layers(&[DEFAULT_CONFIG], &[])?.run.env_steps,
            };
            if ladder_run::ladder(&out, rungs.as_deref(), main_steps, &sets)? {
                Ok(())
            } else {
                bail!("some rungs failed")
            }
        }
        Cmd::Plot { run_dirs, out } => {
            for run_dir in &run_dirs {
                let (_, ranges) = tpsp_coordinator::plot::plot(run_dir)?;
                for r in ranges {
                    println!("{r}");
                }
            }
            if run_dirs.len() > 1 {
                tpsp_coordinator::plot::overlay_runs(&run_dirs, &out)?;
                println!("overlay of {} runs: {}", run_dirs.len(), out.display());
            }
            Ok(())
        }
        Cmd::Bench { policy, config, stage2, scenes, out } => {
            let cfg = match &config {
                Some(p) => experiment_run::load_config(p, &[])?,
                None => RunConfig::from_layers(&[DEFAULT_CONFIG], &[])?,
            };
            let out = out.unwrap_or_else(|| policy.parent().map(Path::to_path_buf).unwrap_or_default());
            run_bench(&policy, &cfg, &stage2, &scenes, &out)
        }
        Cmd::Experiment { configs, seeds, env_steps, out, baseline, sets, report_only } => {
            experiment_run::experiment(&configs, seeds, env_steps, &out, &baseline, &sets, report_only)
        }
        Cmd::Select { run_dir, sets } => select_run::select_cmd(&run_dir, &sets),
        Cmd::Certs { out, hosts } => {
            let f = tpsp_coordinator::certs::write(&out, &hosts)?;
            println!("export {}={}", tpsp_proto::tls::CA_ENV, f.ca.display());
            println!("export {}={}", tpsp_proto::tls::CERT_ENV, f.cert.display());
            println!("export {}={}", tpsp_proto::tls::KEY_ENV, f.key.display());
            println!("# and for mutual TLS: export {}=1", tpsp_proto::tls::CLIENT_AUTH_ENV);
            Ok(())
        }
    }
}

/// Open the run's scene source and check every scene file of a `dir:` source (generated
/// scenes are valid by construction): each bad file is named with its error, and the run
/// refuses to start, unless `run.skip_bad_scenes` is set, which leaves them out of sampling
/// with a count. Returns the source and the indices left out.
fn open_scenes(cfg: &RunConfig) -> Result<(Arc<SceneSource>, Vec<usize>)> {
    let source = SceneSource::parse(&cfg.run.scenes).context("run.scenes")?;
    let n = source.len();
    let t = Instant::now();
    let bad = source.check_files();
    if t.elapsed() > Duration::from_secs(2) {
        eprintln!("coordinator: checked {n} scene files in {:.1} s", t.elapsed().as_secs_f64());
    }
    if bad.is_empty() {
        return Ok((Arc::new(source), Vec::new()));
    }
    let list: Vec<String> = bad.iter().map(|(_, e)| format!("  {e}")).collect();
    if !cfg.run.skip_bad_scenes || bad.len() == n {
        bail!(
            "run.scenes {}: {} of {n} scene files do not load{}:\n{}",
            cfg.run.scenes,
            bad.len(),
            if cfg.run.skip_bad_scenes {
                " (all of them)"
            } else {
                "; fix them, or --set run.skip_bad_scenes=true to leave them out"
            },
            list.join("\n")
        );
    }
    eprintln!(
        "coordinator: run.skip_bad_scenes: {} of {n} scene files do not load and are left out:\n{}",
        bad.len(),
        list.join("\n")
    );
    Ok((Arc::new(source), bad.into_iter().map(|(i, _)| i).collect()))
}

fn resolve_config(
    config: Option<&Path>,
    resume: Option<&Path>,
    mut sets: Vec<String>,
    env_steps: Option<u64>,
) -> Result<RunConfig> {
    // The embedded default (full TPSP) only when no config is given: a config file is complete
    // on top of the built-in defaults, so `--config vanilla_ppo.toml` runs without a perturber.
    let mut layers = Vec::new();
    if config.is_none() && resume.is_none() {
        layers.push(DEFAULT_CONFIG.to_string());
    }
    if let Some(dir) = resume {
        layers.push(
            std::fs::read_to_string(dir.join("config.toml"))
                .with_context(|| format!("reading {}/config.toml", dir.display()))?,
        );
    }
    if let Some(p) = config {
        layers.push(std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?);
    }
    if let Some(n) = env_steps {
        sets.push(format!("run.env_steps={n}"));
    }
    let refs: Vec<&str> = layers.iter().map(String::as_str).collect();
    Ok(RunConfig::from_layers(&refs, &sets)?)
}

#[allow(clippy::too_many_arguments)]
async fn up(
    config: Option<PathBuf>,
    sets: Vec<String>,
    env_steps: Option<u64>,
    run_dir: Option<PathBuf>,
    resume: Option<PathBuf>,
    serve_only: bool,
    addr: Option<SocketAddr>,
    no_eval: bool,
) -> Result<()> {
    let mut cfg = resolve_config(config.as_deref(), resume.as_deref(), sets, env_steps)?;
    if let Some(a) = addr {
        cfg.coordinator.addr = a.to_string();
    }
    let root = match (&resume, run_dir) {
        (Some(r), _) => r.clone(),
        (None, Some(d)) => d,
        (None, None) => {
            let t =
                std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
            PathBuf::from("runs").join(format!("{}-{t}", cfg.run.name))
        }
    };
    // Everything that can refuse the start comes before the run directory exists, so a failed
    // start leaves nothing behind (the same command then does not say it "already holds a run").
    let (source, skipped) = open_scenes(&cfg)?;
    // TLS from the environment (tpsp_proto::tls); the children inherit the same variables.
    let tls = tpsp_proto::tls::TlsFiles::from_env()?;
    let server_tls = match &tls {
        Some(f) => f.server_config()?,
        None => None,
    };
    if let Some(f) = &tls
        && server_tls.is_some() != f.ca.is_some()
    {
        bail!(
            "TLS: `coordinator up` serves and connects: set both {} and {} / {}, or neither",
            tpsp_proto::tls::CA_ENV,
            tpsp_proto::tls::CERT_ENV,
            tpsp_proto::tls::KEY_ENV
        );
    }
    let scheme = if server_tls.is_some() { "https" } else { "http" };
    let listen: SocketAddr = cfg.coordinator.addr.parse().context("coordinator.addr")?;
    let (listener, bound) =
        tpsp_coordinator::server::bind(listen).await.with_context(|| format!("binding {listen}"))?;
    cfg.coordinator.addr = bound.to_string();
    let http_listener = if cfg.coordinator.http_addr.is_empty() {
        None
    } else {
        let want: SocketAddr = cfg.coordinator.http_addr.parse().context("coordinator.http_addr")?;
        Some(
            tokio::net::TcpListener::bind(want)
                .await
                .with_context(|| format!("binding coordinator.http_addr {want}"))?,
        )
    };
    let rundir = RunDir::create(&root, &cfg.to_toml(), resume.is_some())
        .with_context(|| format!("creating the run directory {}", root.display()))?;
    let run_id = format!("{}-{}", cfg.run.name, std::process::id());
    let budget = cfg.run.env_steps;
    let mut core = Core::new(cfg.clone(), run_id.clone(), source, Some(rundir.clone()));
    core.exclude_scenes(&skipped);
    let resumed = if resume.is_some() {
        let p = rundir.resume_point().with_context(|| format!("reading {}/metrics.csv", root.display()))?;
        if p.version > 0 {
            eprintln!(
                "coordinator: resuming after version {} at {} env steps ({} episodes, {:.0} s)",
                p.version, p.env_steps, p.episodes, p.elapsed_s
            );
        }
        core.resume_from(p);
        p.env_steps
    } else {
        0
    };
    if cfg.perturber.enabled {
        let path = rundir.root.join(tpsp_coordinator::buffer::BUFFER_LOG_FILE);
        let (buffer, report) = tpsp_coordinator::buffer::SceneBuffer::recover(&path, cfg.buffer.capacity as usize)
            .with_context(|| format!("recovering buffer B from {}", path.display()))?;
        if !buffer.is_empty() || !report.is_clean() {
            eprintln!("coordinator: buffer B recovered from {}: {report}", path.display());
        }
        let log =
            tpsp_coordinator::buffer::BufferLog::open(&path).with_context(|| format!("opening {}", path.display()))?;
        core.attach_buffer(buffer, Some(log));
    }
    let svc = CoordinatorService::new(core);
    let metrics = Arc::new(tpsp_coordinator::http::Metrics::new());
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server =
        tokio::spawn(tpsp_coordinator::server::serve(listener, svc.clone(), metrics.clone(), server_tls, async {
            let _ = stop_rx.await;
        }));
    eprintln!("coordinator: run {run_id} serving on {scheme}://{bound}; run directory {}", root.display());
    // Prometheus /metrics beside the gRPC port (empty coordinator.http_addr: off).
    let (http_stop_tx, http_stop_rx) = tokio::sync::oneshot::channel::<()>();
    if let Some(l) = http_listener {
        let at = l.local_addr()?;
        std::fs::write(root.join("http_addr"), format!("{at}\n")).ok();
        eprintln!("coordinator: status page on http://{at}/ (Prometheus metrics on http://{at}/metrics)");
        let (m, core) = (metrics.clone(), svc.core_handle());
        tokio::spawn(async move {
            if let Err(e) = tpsp_coordinator::http::serve(l, m, core, async {
                let _ = http_stop_rx.await;
            })
            .await
            {
                tracing::error!("the HTTP side stopped: {e}");
            }
        });
    }

    let mut sup = if serve_only {
        eprintln!("coordinator: --serve-only: waiting for workers started elsewhere");
        None
    } else {
        let coord = format!("{scheme}://{bound}");
        // candle's element-wise thread pool competes with ours on small machines, and glibc's
        // mmap threshold makes every fresh tensor buffer page-fault (policy/ measurements).
        let mut env: Vec<(String, String)> = [
            ("CANDLE_NUM_THREADS", "1"),
            ("MALLOC_MMAP_THRESHOLD_", "33554432"),
            ("MALLOC_TRIM_THRESHOLD_", "4294967295"),
        ]
        .iter()
        .filter(|(k, _)| std::env::var_os(k).is_none())
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        // Children stop when this process dies (tpsp_proto::lifetime), and get the run's token
        // in their environment, never on a command line or in config.toml.
        env.push((tpsp_proto::lifetime::PARENT_PID_ENV.into(), std::process::id().to_string()));
        if let Some(t) = cfg.effective_token() {
            env.push((tpsp_proto::config::TOKEN_ENV.into(), t));
        }
        let mut specs = vec![ChildSpec {
            role: "learner".into(),
            id: 0,
            program: sibling_binary("learner"),
            args: vec![
                "--coordinator".into(),
                coord.clone(),
                "--name".into(),
                "learner-0".into(),
                "--run-dir".into(),
                root.display().to_string(),
            ],
            env: env.clone(),
            log: rundir.log_path("learner", 0),
        }];
        if cfg.perturber.enabled {
            specs.push(ChildSpec {
                role: "perturber".into(),
                id: 0,
                program: sibling_binary("perturber"),
                args: vec![
                    "--coordinator".into(),
                    coord.clone(),
                    "--name".into(),
                    "perturber-0".into(),
                    "--run-dir".into(),
                    root.display().to_string(),
                ],
                env: env.clone(),
                log: rundir.log_path("perturber", 0),
            });
        }
        for i in 0..cfg.actor.num_actors {
            specs.push(ChildSpec {
                role: "actor".into(),
                id: i,
                program: sibling_binary("actor"),
                args: vec![
                    "run".into(),
                    "--coordinator".into(),
                    coord.clone(),
                    "--name".into(),
                    format!("actor-{i}"),
                    "--id".into(),
                    i.to_string(),
                ],
                env: env.clone(),
                log: rundir.log_path("actor", i),
            });
        }
        for s in &specs {
            if !s.program.exists() {
                bail!(
                    "{} not found next to the coordinator ({}); build the workspace: cargo build --release",
                    s.role,
                    s.program.display()
                );
            }
        }
        let policy = RestartPolicy {
            max_restarts: cfg.coordinator.max_restarts,
            window: Duration::from_secs(cfg.coordinator.restart_window_s as u64),
            base_backoff: Duration::from_millis(500),
            max_backoff: Duration::from_secs(10),
        };
        let s = Supervisor::start(specs, policy)?;
        for (n, pid) in s.pids() {
            eprintln!("coordinator: started {n} (pid {pid})");
        }
        Some(s)
    };

    let started = Instant::now();
    let mut last_print = Instant::now() - Duration::from_secs(10);
    let mut interrupted = false;
    let mut failure: Option<anyhow::Error> = None;
    let mut ctrl_c = Box::pin(tokio::signal::ctrl_c());
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let plain_every = Duration::from_secs(
        std::env::var("TPSP_PROGRESS_S").ok().and_then(|v| v.parse().ok()).filter(|&s: &u64| s > 0).unwrap_or(30),
    );
    let run_started = Instant::now();
    loop {
        tokio::select! {
            _ = &mut ctrl_c => { interrupted = true; eprintln!("\ncoordinator: interrupted; stopping gracefully (final checkpoint)…"); }
            _ = tokio::time::sleep(Duration::from_millis(250)) => {}
        }
        if interrupted {
            break;
        }
        if let Some(s) = sup.as_mut() {
            match s.poll() {
                Ok(events) => {
                    for e in events {
                        match e {
                            SuperviseEvent::Exited { name, status, restart_in } => eprintln!(
                                "\ncoordinator: {name} exited ({status}); restarting in {:.1} s",
                                restart_in.as_secs_f64()
                            ),
                            SuperviseEvent::Restarted { name, pid } => {
                                eprintln!("coordinator: restarted {name} (pid {pid})");
                                metrics.restarted(name.rsplit_once('-').map_or(name.as_str(), |(r, _)| r));
                            }
                        }
                    }
                }
                Err(e) => {
                    failure = Some(e.into());
                    break;
                }
            }
        }
        let (st, done) = {
            let mut c = svc.core();
            c.expire();
            (c.stats(), c.budget_reached())
        };
        // On a terminal, one line updated in place every 2 s; otherwise (a file, CI) a plain
        // line every `TPSP_PROGRESS_S` seconds (default 30).
        let every = if tty { Duration::from_secs(2) } else { plain_every };
        if last_print.elapsed() >= every {
            last_print = Instant::now();
            let pert = match &st.perturber {
                Some(p) => format!(
                    "  λ {:.2}  |B| {}  p_B {:.2}  Δξ {:+.3}  G_φ updates {}",
                    p.lambda, st.buffer_size, st.p_buffer, p.delta_xi_mean, p.updates
                ),
                None if cfg.perturber.enabled => "  (perturber not reporting yet)".into(),
                None => String::new(),
            };
            let (at_fault, entropy) = {
                let c = svc.core();
                let r = c.last_row();
                (r.collision_at_fault, r.ppo.map(|p| p.entropy))
            };
            let elapsed = run_started.elapsed().as_secs_f64();
            // From this process's own pace (a resumed run's earlier steps took no time here).
            let done_here = st.env_steps.saturating_sub(resumed);
            let eta = if done_here > 0 && st.env_steps < budget {
                format!("{:.0} s", elapsed * (budget - st.env_steps) as f64 / done_here as f64)
            } else {
                "-".into()
            };
            let line = format!(
                "v{:<5} steps {:>10}/{budget}  {:>4.0} s  ETA {eta:>6}  sps {:>7.0}  return {:>7.3}  collision {:>5.1}% (at fault {:>5.1}%)  off-road {:>5.1}%  goal {:>5.1}%  entropy {}  workers {}{pert}",
                st.policy_version,
                st.env_steps,
                elapsed,
                st.sps,
                st.mean_return,
                100.0 * st.collision_rate,
                100.0 * at_fault,
                100.0 * st.off_road_rate,
                100.0 * st.goal_rate,
                entropy.map_or_else(|| "-".to_string(), |h| format!("{h:.2}")),
                st.workers.len()
            );
            if tty {
                eprint!("\r{line}   ");
            } else {
                eprintln!("{line}");
            }
        }
        if done {
            eprintln!("\ncoordinator: step budget reached; stopping workers");
            break;
        }
    }
    // Graceful stop: heartbeats now answer stop = true; give the learner time to checkpoint.
    svc.core().stopping = true;
    let stop_at = Instant::now();
    if let Some(s) = sup.as_mut()
        && !s.wait_all(Duration::from_secs(30))
    {
        eprintln!("coordinator: some workers did not stop within 30 s; terminating them");
        s.shutdown(Duration::from_secs(5));
    }
    if sup.is_some() {
        // Members that are not this process's children (an actor started on another host,
        // streaming through the learner's relay) hear `stop` in their next heartbeat: wait
        // until each has, or its lease has lapsed, before the listener closes.
        let lease = Duration::from_millis(svc.core().cfg.coordinator.lease_ms as u64);
        let deadline = Instant::now() + lease + Duration::from_secs(1);
        while Instant::now() < deadline {
            let untold = {
                let mut c = svc.core();
                c.expire();
                c.members.values().filter(|m| m.last_seen < stop_at).count()
            };
            if untold == 0 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
    }
    let st = {
        let mut c = svc.core();
        c.finish();
        c.stats()
    };
    if sup.is_none() {
        // --serve-only: the workers are someone else's processes; give them the same grace to
        // see `stop` in their heartbeats, checkpoint and leave before the listener closes.
        let deadline = Instant::now() + Duration::from_secs(30);
        while Instant::now() < deadline {
            let left = {
                let mut c = svc.core();
                c.expire();
                c.members.len()
            };
            if left == 0 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
    }
    let _ = stop_tx.send(());
    let _ = http_stop_tx.send(());
    // Open server streams (WatchPolicy, WatchStats) would hold a graceful shutdown forever.
    let mut server = server;
    if tokio::time::timeout(Duration::from_secs(5), &mut server).await.is_err() {
        server.abort();
    }
    eprintln!(
        "coordinator: {} after {:.0} s: {} versions, {} env steps ({:.0} steps/s overall on {}), {} episodes, last version: return {:.3}, collision {:.1}%, off-road {:.1}%, goal {:.1}%; restarts {}",
        if interrupted {
            "interrupted"
        } else if failure.is_some() {
            "failed"
        } else {
            "finished"
        },
        started.elapsed().as_secs_f64(),
        st.policy_version,
        st.env_steps,
        st.env_steps as f64 / started.elapsed().as_secs_f64().max(1e-9),
        tpsp_sim::bench::machine(),
        st.episodes,
        st.mean_return,
        100.0 * st.collision_rate,
        100.0 * st.off_road_rate,
        100.0 * st.goal_rate,
        sup.as_ref().map(|s| s.total_restarts()).unwrap_or(0)
    );
    eprintln!("coordinator: metrics in {}", root.join("metrics.csv").display());
    if let Some(e) = failure {
        return Err(e);
    }
    match tpsp_coordinator::plot::plot(&root) {
        Ok((files, _)) => eprintln!("coordinator: {} learning curves in {}", files.len(), root.join("plots").display()),
        Err(e) => eprintln!("coordinator: no learning curves: {e:#}"),
    }
    if !no_eval && !interrupted {
        let ckpt = root.join("checkpoints");
        let latest: Option<u64> = std::fs::read_to_string(ckpt.join("latest")).ok().and_then(|s| s.trim().parse().ok());
        let Some(v) = latest else {
            bail!("no checkpoint was written, so there is nothing to evaluate (see {})", root.join("logs").display());
        };
        // The selected policy, chosen on validation scenes disjoint from the held-out ones.
        let selected = match select_run::select(&root, &cfg) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("coordinator: checkpoint selection failed, so only the final policy is evaluated: {e:#}");
                None
            }
        };
        let mut labels = vec![("initial", 1u64), ("final", v)];
        labels.extend(selected.map(|s| ("selected", s)));
        for (label, version) in labels {
            let policy = ckpt.join(format!("policy-v{version}.safetensors"));
            if !policy.exists() {
                eprintln!("coordinator: {} is missing; skipping the {label} evaluation", policy.display());
                continue;
            }
            eprintln!(
                "coordinator: evaluating the {label} policy (v{version}) on {} ({} episodes), greedy and sampled",
                cfg.run.eval_scenes, cfg.run.eval_episodes
            );
            // Greedy (the most likely action), and sampled as in training: with 91 actions the
            // two can differ a lot, so both are reported.
            for (suffix, sample) in [("", None), ("-sampled", Some(cfg.run.seed))] {
                run_eval(
                    &policy,
                    &cfg.run.eval_scenes,
                    cfg.run.eval_episodes as usize,
                    &root.join("eval").join(format!("{label}{suffix}.json")),
                    sample,
                    &EvalSim::of(&cfg),
                    false,
                )?;
            }
        }
        // The final (and the selected) policy on the real scenes, every vehicle as the ego once.
        match real_scene_dir() {
            Some(dir) => {
                let mut which = vec![("final", v)];
                which.extend(selected.map(|s| ("selected", s)));
                for (label, version) in which {
                    let policy = ckpt.join(format!("policy-v{version}.safetensors"));
                    eprintln!(
                        "coordinator: evaluating the {label} policy (v{version}) on the real scenes in {} (every vehicle as ego)",
                        dir.display()
                    );
                    let sim = EvalSim { all_egos: true, ..EvalSim::of(&cfg) };
                    run_eval(
                        &policy,
                        &format!("dir:{}", dir.display()),
                        1,
                        &root.join("eval").join(format!("{label}-real.json")),
                        None,
                        &sim,
                        false,
                    )?;
                }
            }
            None => eprintln!(
                "coordinator: no real scenes in $TPSP_DATA_DIR or ../shared/data/gpudrive_examples; skipping the real-scene evaluation"
            ),
        }
        // What a driver that keeps its distance gets on the same held-out episodes: the IDM
        // reference driver along the ego's logged path (`actor eval --driver idm`).
        eprintln!("coordinator: evaluating the IDM reference driver on {}", cfg.run.eval_scenes);
        run_driver_eval(
            "idm",
            &cfg.run.eval_scenes,
            cfg.run.eval_episodes as usize,
            &root.join("eval").join("reference-idm.json"),
            &EvalSim::of(&cfg),
        )?;
        print!("{}", eval_summary(&root.join("eval")));
    }
    Ok(())
}

/// The end-of-run table: every greedy evaluation in `eval/` side by side (the sampled ones and
/// the intervals are in the JSON files).
fn eval_summary(eval: &Path) -> String {
    let mut s = format!("\nSummary of the held-out evaluations (greedy; 95% intervals in {}/*.json)\n", eval.display());
    s.push_str(&format!(
        "  {:<26} {:>9} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>10} {:>9}\n",
        "policy", "episodes", "NC", "DAC", "TTC", "EP", "goal", "coll.", "at fault", "off-road"
    ));
    let mut rows = 0;
    for (label, file) in [
        ("initial", "initial.json"),
        ("final", "final.json"),
        ("selected", "selected.json"),
        ("final, real scenes", "final-real.json"),
        ("selected, real scenes", "selected-real.json"),
        ("IDM reference driver", "reference-idm.json"),
    ] {
        let Ok(text) = std::fs::read_to_string(eval.join(file)) else { continue };
        let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else { continue };
        let f = |k: &str| v.get(k).and_then(|x| x.as_f64()).unwrap_or(f64::NAN);
        let name = match v.get("driver") {
            Some(_) => label.to_string(),
            None => format!("{label} v{}", v.get("policy_version").and_then(|x| x.as_u64()).unwrap_or(0)),
        };
        s.push_str(&format!(
            "  {:<26} {:>9} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>10.1} {:>9.1}\n",
            name,
            v.get("episodes").and_then(|x| x.as_u64()).unwrap_or(0),
            f("nc"),
            f("dac"),
            f("ttc"),
            f("ep"),
            f("goal"),
            f("collision"),
            f("collision_at_fault"),
            f("off_road")
        ));
        rows += 1;
    }
    if rows == 0 { String::new() } else { s }
}

/// How `actor eval` simulates: the run's traffic mode and off-road rule, and whether every
/// vehicle of a scene is an ego once.
struct EvalSim<'a> {
    traffic: &'a str,
    offroad_ends_episode: bool,
    all_egos: bool,
}

impl EvalSim<'_> {
    fn of(cfg: &RunConfig) -> EvalSim<'static> {
        EvalSim {
            traffic: cfg.sim.traffic.as_str(),
            offroad_ends_episode: cfg.sim.offroad_ends_episode,
            all_egos: false,
        }
    }
}

/// The real scenes evaluated at the end of a run ([`tpsp_sim::source::real_scene_dir`]),
/// where it holds scene files.
fn real_scene_dir() -> Option<PathBuf> {
    if tpsp_sim::source::real_scene_files().is_empty() {
        return None;
    }
    std::fs::canonicalize(tpsp_sim::source::real_scene_dir()).ok()
}

/// Run `actor eval` as a child process, its table on our stdout unless `quiet` (the JSON
/// report is written either way).
fn run_eval(
    policy: &Path,
    scenes: &str,
    episodes: usize,
    out: &Path,
    sample: Option<u64>,
    sim: &EvalSim<'_>,
    quiet: bool,
) -> Result<()> {
    let mut cmd = eval_command(scenes, episodes, out, sim);
    cmd.arg("--policy").arg(policy);
    if let Some(seed) = sample {
        cmd.args(["--sample", &seed.to_string()]);
    }
    if quiet {
        cmd.stdout(std::process::Stdio::null());
    }
    run_actor(cmd, "actor eval")
}

/// `actor eval --driver DRIVER` (a reference driver instead of a policy) on the same episodes.
fn run_driver_eval(driver: &str, scenes: &str, episodes: usize, out: &Path, sim: &EvalSim<'_>) -> Result<()> {
    let mut cmd = eval_command(scenes, episodes, out, sim);
    cmd.args(["--driver", driver]);
    run_actor(cmd, "actor eval --driver")
}

/// `actor eval` on `scenes` under `sim`, writing `out`, before the policy or driver is named.
fn eval_command(scenes: &str, episodes: usize, out: &Path, sim: &EvalSim<'_>) -> std::process::Command {
    let mut cmd = std::process::Command::new(sibling_binary("actor"));
    cmd.arg("eval");
    cmd.args(["--scenes", scenes, "--episodes", &episodes.to_string(), "--traffic", sim.traffic, "--out"]).arg(out);
    if sim.offroad_ends_episode {
        cmd.arg("--offroad-ends-episode");
    }
    if sim.all_egos {
        cmd.arg("--all-egos");
    }
    cmd
}

fn run_actor(mut cmd: std::process::Command, what: &str) -> Result<()> {
    let status = cmd.status().with_context(|| format!("starting {}", cmd.get_program().to_string_lossy()))?;
    if !status.success() {
        bail!("{what} failed ({status})");
    }
    Ok(())
}

/// Run `actor bench` as a child process under `cfg`'s sim settings, its tables on our stdout.
fn run_bench(policy: &Path, cfg: &RunConfig, stage2: &Path, scenes: &str, out: &Path) -> Result<()> {
    let actor = sibling_binary("actor");
    let mut cmd = std::process::Command::new(&actor);
    cmd.args(["bench", "--policy"]).arg(policy).arg("--stage2").arg(stage2);
    cmd.args(["--scenes", scenes, "--traffic", cfg.sim.traffic.as_str()]);
    cmd.args(["--offroad-ends-episode", if cfg.sim.offroad_ends_episode { "true" } else { "false" }]);
    cmd.arg("--out").arg(out);
    let status = cmd.status().with_context(|| format!("starting {}", actor.display()))?;
    if !status.success() {
        bail!("actor bench failed ({status})");
    }
    Ok(())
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

async fn stats(addr: String, watch: bool, json: bool) -> Result<()> {
    // The roles' own client: TLS and the token from the environment, as they have them.
    let mut client = tpsp_proto::client::connect(&addr, Duration::from_secs(5))
        .await
        .with_context(|| format!("connecting to {addr}"))?;
    loop {
        let s = client.get_stats(v1::GetStatsRequest {}).await?.into_inner();
        if json {
            let workers: Vec<_> = s.workers.iter().map(|w| serde_json::json!({"worker_id": w.worker_id, "role": w.role, "name": w.name, "last_seen_ms": w.last_seen_ms})).collect();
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
        }
        if !watch {
            return Ok(());
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
}
