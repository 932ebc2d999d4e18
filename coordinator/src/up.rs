//! `coordinator up`: resolve the run's config, check its scenes, serve the coordinator (gRPC,
//! and HTTP for /metrics and the status page), spawn and supervise the roles, follow the run to
//! its budget, stop it, and evaluate what it made.

use crate::rundir::RunDir;
use crate::service::CoordinatorService;
use crate::state::Core;
use crate::supervisor::{ChildSpec, RestartPolicy, SuperviseEvent, Supervisor, sibling_binary};
use anyhow::{Context, Result, bail};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tpsp_proto::config::RunConfig;
use tpsp_sim::source::SceneSource;

/// Open the run's scene source and check every scene file of a `dir:` source (generated
/// scenes are valid by construction): each bad file is named with its error, and the run
/// refuses to start, unless `run.skip_bad_scenes` is set, which leaves them out of sampling
/// with a count. Returns the source and the indices left out.
pub(crate) fn open_scenes(cfg: &RunConfig) -> Result<(Arc<SceneSource>, Vec<usize>)> {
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

pub(crate) fn resolve_config(
    config: Option<&Path>,
    resume: Option<&Path>,
    mut sets: Vec<String>,
    env_steps: Option<u64>,
) -> Result<RunConfig> {
    // The embedded default (full TPSP) only when no config is given: a config file is complete
    // on top of the built-in defaults, so `--config vanilla_ppo.toml` runs without a perturber.
    let mut layers = Vec::new();
    if config.is_none() && resume.is_none() {
        layers.push(crate::cli::DEFAULT_CONFIG.to_string());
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

/// How `coordinator up` serves: spawning its workers, or (`only`) waiting for workers started
/// elsewhere, for the ones a topology names when it has one.
#[derive(Clone, Debug, Default)]
pub(crate) struct Serve {
    pub only: bool,
    pub topology: Option<PathBuf>,
    pub quorum_timeout_s: Option<f64>,
}

/// How often the wait for a topology's quorum says where it stands.
const QUORUM_SAY_EVERY: Duration = Duration::from_secs(10);

#[allow(clippy::too_many_arguments)]
pub(crate) async fn up(
    config: Option<PathBuf>,
    sets: Vec<String>,
    env_steps: Option<u64>,
    run_dir: Option<PathBuf>,
    resume: Option<PathBuf>,
    serve: Serve,
    addr: Option<SocketAddr>,
    no_eval: bool,
) -> Result<()> {
    let serve_only = serve.only;
    let mut cfg = resolve_config(config.as_deref(), resume.as_deref(), sets, env_steps)?;
    let topology = match &serve.topology {
        Some(path) => {
            let timeout = match serve.quorum_timeout_s {
                Some(s) if !(s.is_finite() && (0.0..=86_400.0).contains(&s)) => {
                    bail!("--quorum-timeout-s: must be in 0..=86400 seconds, got {s}")
                }
                s => s.map(Duration::from_secs_f64),
            };
            let mut t = crate::topology::Topology::load(path)?.with_timeout(timeout);
            for note in t.check_run(&cfg)? {
                eprintln!("coordinator: {note}");
            }
            Some(t)
        }
        None => None,
    };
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
    let (listener, bound) = crate::server::bind(listen).await.with_context(|| format!("binding {listen}"))?;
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
        let path = rundir.root.join(crate::buffer::BUFFER_LOG_FILE);
        let (buffer, report) = crate::buffer::SceneBuffer::recover(&path, cfg.buffer.capacity as usize)
            .with_context(|| format!("recovering buffer B from {}", path.display()))?;
        if !buffer.is_empty() || !report.is_clean() {
            eprintln!("coordinator: buffer B recovered from {}: {report}", path.display());
        }
        let log = crate::buffer::BufferLog::open(&path).with_context(|| format!("opening {}", path.display()))?;
        core.attach_buffer(buffer, Some(log));
    }
    let svc = CoordinatorService::new(core);
    let metrics = Arc::new(crate::http::Metrics::new());
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(crate::server::serve(listener, svc.clone(), metrics.clone(), server_tls, async {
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
            if let Err(e) = crate::http::serve(l, m, core, async {
                let _ = http_stop_rx.await;
            })
            .await
            {
                tracing::error!("the HTTP side stopped: {e}");
            }
        });
    }

    let mut quorum = topology.map(|t| {
        let (actors, others): (Vec<_>, Vec<_>) = t.workers.iter().partition(|w| w.role == tpsp_proto::v1::Role::Actor);
        eprintln!(
            "coordinator: --topology {}: the run starts when {} and {} of its {} actors have joined (waiting up to {:.0} s)",
            t.path.display(),
            others.iter().map(|w| w.name.as_str()).collect::<Vec<_>>().join(", "),
            t.min_actors,
            actors.len(),
            t.timeout.as_secs_f64()
        );
        svc.core().hold = Some(format!("waiting for the quorum of topology {}", t.name));
        crate::topology::QuorumWait::new(t, Instant::now(), QUORUM_SAY_EVERY)
    });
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

    let mut started = Instant::now();
    let mut last_print = Instant::now() - Duration::from_secs(10);
    let mut interrupted = false;
    let mut failure: Option<anyhow::Error> = None;
    let mut ctrl_c = Box::pin(tokio::signal::ctrl_c());
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let plain_every = Duration::from_secs(
        std::env::var("TPSP_PROGRESS_S").ok().and_then(|v| v.parse().ok()).filter(|&s: &u64| s > 0).unwrap_or(30),
    );
    let mut run_started = Instant::now();
    let mut transports: Option<(crate::topology::Topology, std::collections::BTreeSet<String>)> = None;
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
        if let Some(w) = quorum.as_mut() {
            let step = {
                let mut c = svc.core();
                c.expire();
                let roll = w.topology.roll_of(&c);
                let step = w.step(&roll, Instant::now());
                match &step {
                    crate::topology::Step::Hold { reason, .. } => c.hold = Some(reason.clone()),
                    crate::topology::Step::Start { .. } => c.release(),
                }
                (step, roll)
            };
            match step {
                (crate::topology::Step::Hold { say: Some(line), .. }, _) => eprintln!("coordinator: {line}"),
                (crate::topology::Step::Hold { say: None, .. }, _) => {}
                (crate::topology::Step::Start { say }, roll) => {
                    eprintln!("coordinator: {say}");
                    if !roll.unexpected.is_empty() {
                        eprintln!(
                            "coordinator: joined, not in the topology (admitted): {}",
                            crate::topology::list(&roll.unexpected, 8)
                        );
                    }
                    (started, run_started) = (Instant::now(), Instant::now());
                    transports = quorum.take().map(|w| (w.topology, std::collections::BTreeSet::new()));
                }
            }
            if quorum.is_some() {
                continue;
            }
        }
        // Actors say their transport once they send (after the start): a worker whose transport
        // is not its node's in the topology is named, once.
        if let Some((t, named)) = transports.as_mut() {
            let roll = {
                let c = svc.core();
                t.roll_of(&c)
            };
            for (name, want, said) in roll.wrong_transport {
                if named.insert(name.clone()) {
                    eprintln!(
                        "\ncoordinator: {name} sends over {said}; its node's transport in the topology is {want}"
                    );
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
    match crate::plot::plot(&root) {
        Ok((files, _)) => eprintln!("coordinator: {} learning curves in {}", files.len(), root.join("plots").display()),
        Err(e) => eprintln!("coordinator: no learning curves: {e:#}"),
    }
    if !no_eval && !interrupted {
        evaluate_run(&root, &cfg)?;
    }
    Ok(())
}

/// The end of a finished run: the policy selected on validation scenes, then the initial, final
/// and selected policies on the held-out episodes (greedy and sampled), the final and selected
/// ones on the real scenes where they are, the IDM reference driver, and the summary table.
fn evaluate_run(root: &Path, cfg: &RunConfig) -> Result<()> {
    let ckpt = root.join("checkpoints");
    let latest: Option<u64> = std::fs::read_to_string(ckpt.join("latest")).ok().and_then(|s| s.trim().parse().ok());
    let Some(v) = latest else {
        bail!("no checkpoint was written, so there is nothing to evaluate (see {})", root.join("logs").display());
    };
    // The selected policy, chosen on validation scenes disjoint from the held-out ones.
    let selected = match crate::select_run::select(root, cfg) {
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
                &EvalSim::of(cfg),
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
                let sim = EvalSim { all_egos: true, ..EvalSim::of(cfg) };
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
        &EvalSim::of(cfg),
    )?;
    print!("{}", eval_summary(&root.join("eval")));
    Ok(())
}

/// The end-of-run table: every greedy evaluation in `eval/` side by side (the sampled ones and
/// the intervals are in the JSON files).
pub(crate) fn eval_summary(eval: &Path) -> String {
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
pub(crate) struct EvalSim<'a> {
    pub(crate) traffic: &'a str,
    pub(crate) offroad_ends_episode: bool,
    pub(crate) max_brake_mps2: f32,
    pub(crate) all_egos: bool,
}

impl EvalSim<'_> {
    pub(crate) fn of(cfg: &RunConfig) -> EvalSim<'static> {
        EvalSim {
            traffic: cfg.sim.traffic.as_str(),
            offroad_ends_episode: cfg.sim.offroad_ends_episode,
            max_brake_mps2: cfg.sim.max_brake_mps2,
            all_egos: false,
        }
    }
}

/// The real scenes evaluated at the end of a run ([`tpsp_sim::source::real_scene_dir`]),
/// where it holds scene files.
pub(crate) fn real_scene_dir() -> Option<PathBuf> {
    if tpsp_sim::source::real_scene_files().is_empty() {
        return None;
    }
    std::fs::canonicalize(tpsp_sim::source::real_scene_dir()).ok()
}

/// Run `actor eval` as a child process, its table on our stdout unless `quiet` (the JSON
/// report is written either way).
pub(crate) fn run_eval(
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
pub(crate) fn run_driver_eval(
    driver: &str,
    scenes: &str,
    episodes: usize,
    out: &Path,
    sim: &EvalSim<'_>,
) -> Result<()> {
    let mut cmd = eval_command(scenes, episodes, out, sim);
    cmd.args(["--driver", driver]);
    run_actor(cmd, "actor eval --driver")
}

/// `actor eval` on `scenes` under `sim`, writing `out`, before the policy or driver is named.
pub(crate) fn eval_command(scenes: &str, episodes: usize, out: &Path, sim: &EvalSim<'_>) -> std::process::Command {
    let mut cmd = std::process::Command::new(sibling_binary("actor"));
    cmd.arg("eval");
    cmd.args(["--scenes", scenes, "--episodes", &episodes.to_string(), "--traffic", sim.traffic, "--out"]).arg(out);
    if sim.offroad_ends_episode {
        cmd.arg("--offroad-ends-episode");
    }
    cmd.args(["--max-brake", &sim.max_brake_mps2.to_string()]);
    if sim.all_egos {
        cmd.arg("--all-egos");
    }
    cmd
}

pub(crate) fn run_actor(mut cmd: std::process::Command, what: &str) -> Result<()> {
    let status = cmd.status().with_context(|| format!("starting {}", cmd.get_program().to_string_lossy()))?;
    if !status.success() {
        bail!("{what} failed ({status})");
    }
    Ok(())
}

/// Run `actor bench` as a child process under `cfg`'s sim settings, its tables on our stdout.
pub(crate) fn run_bench(policy: &Path, cfg: &RunConfig, stage2: &Path, scenes: &str, out: &Path) -> Result<()> {
    let actor = sibling_binary("actor");
    let mut cmd = std::process::Command::new(&actor);
    cmd.args(["bench", "--policy"]).arg(policy).arg("--stage2").arg(stage2);
    cmd.args(["--scenes", scenes, "--traffic", cfg.sim.traffic.as_str()]);
    cmd.args(["--offroad-ends-episode", if cfg.sim.offroad_ends_episode { "true" } else { "false" }]);
    cmd.args(["--max-brake", &cfg.sim.max_brake_mps2.to_string()]);
    cmd.arg("--out").arg(out);
    let status = cmd.status().with_context(|| format!("starting {}", actor.display()))?;
    if !status.success() {
        bail!("actor bench failed ({status})");
    }
    Ok(())
}
