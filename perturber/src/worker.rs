//! The perturber as a worker of a run: its session with the coordinator ([`Session`]), G_φ
//! restored from the run directory, π_θ̄ kept current by following policy versions, the
//! `tpsp.v1.Perturber` server, and the outcomes of the paired threat reports (`perturber.csv`,
//! TensorBoard, buffer candidates and stats to the coordinator, checkpoints).

use crate::service::{BatchRecord, PerturberCore, PerturberService, ReportOutcome};
use anyhow::{Context, Result};
use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::net::TcpListener;
use tonic::transport::Server;
use tonic::transport::server::TcpIncoming;
use tpsp_proto::client::{CoordinatorClient, follow_policies};
use tpsp_proto::session::Session;
use tpsp_proto::tensorboard::EventWriter;
use tpsp_proto::v1;
use tpsp_proto::v1::perturber_server::PerturberServer;
use tpsp_sim::source::SceneSource;

/// What the `perturber` command line sets.
#[derive(Clone, Debug)]
pub struct WorkerArgs {
    /// The coordinator's URL.
    pub coordinator: String,
    /// The member name (stable across restarts).
    pub name: String,
    /// The listen address (default: the run config's `perturber.addr`).
    pub addr: Option<SocketAddr>,
    /// The address actors dial (default: `http://<bound address>`).
    pub advertise: Option<String>,
    /// The run directory: G_φ checkpoints go to `RUN_DIR/checkpoints`, batches to `perturber.csv`.
    pub run_dir: Option<PathBuf>,
}

/// Most buffer candidates kept across failed PushBuffer calls.
const MAX_UNSENT_CANDIDATES: usize = 4096;

/// A failure worth retrying the same request for.
fn is_transient(code: tonic::Code) -> bool {
    use tonic::Code::*;
    matches!(code, Unavailable | DeadlineExceeded | Unknown | Cancelled | ResourceExhausted | Aborted)
}

const LATEST: &str = "perturber-latest.safetensors";

/// Join, bind, serve `tpsp.v1.Perturber` until the coordinator says the run is stopping, and
/// checkpoint G_φ on the way out.
pub async fn run(args: &WorkerArgs) -> Result<()> {
    // Under `coordinator up`: stop if the coordinator dies (and free the port for --resume).
    tpsp_proto::lifetime::exit_with_parent("perturber");
    let mut session =
        Session::join(&args.coordinator, v1::Role::Perturber, &args.name, Duration::from_secs(60)).await?;
    let cfg = session.config()?;
    let listen: SocketAddr = match args.addr {
        Some(a) => a,
        None => cfg.perturber.addr.parse().context("perturber.addr")?,
    };
    let listener = TcpListener::bind(listen).await.with_context(|| format!("binding {listen}"))?;
    let bound = listener.local_addr()?;
    // TLS from the environment, as every role has it (tpsp_proto::tls).
    let server_tls = match tpsp_proto::tls::TlsFiles::from_env()? {
        Some(f) => f.server_config()?,
        None => None,
    };
    let scheme = if server_tls.is_some() { "https" } else { "http" };
    // The first join fetched the run config (the listen address is in it); joining again under
    // the same name advertises the bound address (the coordinator replaces the member), and the
    // session's re-joins after a lapsed lease advertise it too.
    let advertise = args.advertise.clone().unwrap_or_else(|| format!("{scheme}://{bound}"));
    session.advertise(&advertise).await.context("advertising the perturber's address")?;
    let worker_id = session.worker_id();
    let source = Arc::new(SceneSource::parse(&cfg.run.scenes).context("run.scenes")?);
    let mut core = PerturberCore::new(cfg.clone(), source).map_err(anyhow::Error::msg)?;
    restore(&mut core, args.run_dir.as_ref())?;
    let mode = core.mode();
    let core = Arc::new(Mutex::new(core));
    tracing::info!(worker_id, %advertise, mode = mode.as_str(), "perturber joined");

    // Heartbeats; the server stops when the coordinator says the run is stopping.
    let heartbeats = session.keep_alive(&tokio::runtime::Handle::current());
    let mut stop_rx = heartbeats.stop_signal();
    // π_θ̄: the latest version, then every new one.
    {
        let core = core.clone();
        tokio::spawn(follow_policies(session.client(), 0, move |ver, env_steps, bytes| {
            let core = core.clone();
            async move {
                tokio::task::spawn_blocking(move || {
                    core.lock().unwrap_or_else(|p| p.into_inner()).set_policy(ver, env_steps, &bytes)
                })
                .await
                .map_err(|e| format!("policy task: {e}"))??;
                Ok(true)
            }
        }));
    }
    // Outcomes: perturber.csv rows, buffer candidates and stats to the coordinator, checkpoints.
    let (out_tx, out_rx) = tokio::sync::mpsc::unbounded_channel::<ReportOutcome>();
    let pusher = tokio::spawn(push_outcomes(
        core.clone(),
        session.client(),
        session.id_cell(),
        args.run_dir.clone(),
        cfg.perturber.checkpoint_every.max(1),
        out_rx,
    ));

    // The run's token comes from the environment (the JoinReply's config never carries it).
    let token = cfg.effective_token();
    let svc = PerturberService::new(core.clone(), token, Some(out_tx));
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<PerturberServer<PerturberService>>().await;
    // Reflection names only what this server serves (the descriptor set also holds
    // tpsp.v1.Coordinator), as the coordinator's does.
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(tpsp_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .with_service_name("tpsp.v1.Perturber")
        .with_service_name("grpc.health.v1.Health")
        .with_service_name("grpc.reflection.v1.ServerReflection")
        .build_v1()?;
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
    eprintln!("perturber: mode {} serving on {scheme}://{bound}", mode.as_str());
    let mut builder = Server::builder();
    if let Some(c) = server_tls {
        builder = builder.tls_config(c)?;
    }
    builder
        .layer(tpsp_proto::size_limit::SizeStatusLayer)
        .add_service(health_service)
        .add_service(reflection)
        .add_service(PerturberServer::new(svc).max_decoding_message_size(16 << 20))
        .serve_with_incoming_shutdown(incoming, async move {
            let _ = stop_rx.wait_for(|s| *s).await;
        })
        .await?;
    pusher.abort();
    let updates = core.lock().unwrap_or_else(|p| p.into_inner()).stats().updates;
    checkpoint(&core, args.run_dir.as_ref(), updates);
    tracing::info!(updates, "stopping");
    heartbeats.finish()?;
    Ok(())
}

/// G_φ from the run directory's latest checkpoint, and `perturber.csv`'s numbering continued
/// after G_φ's restored updates or the last batch the file holds (random mode has no updates to
/// restore).
fn restore(core: &mut PerturberCore, run_dir: Option<&PathBuf>) -> Result<()> {
    let Some(run_dir) = run_dir else { return Ok(()) };
    let dir = run_dir.join("checkpoints");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let latest = dir.join(LATEST);
    if latest.exists() {
        let bytes = std::fs::read(&latest).with_context(|| format!("reading {}", latest.display()))?;
        match core.proposer_mut().trainer_mut().map(|t| t.load_checkpoint(&bytes)) {
            Some(Ok(())) => tracing::info!("G_φ resumed from {}", latest.display()),
            Some(Err(e)) => anyhow::bail!("{}: {e}", latest.display()),
            None => {}
        }
    }
    let done = last_csv_batch(&run_dir.join("perturber.csv")).unwrap_or(0);
    let updates = core.proposer_mut().trainer_mut().map_or(0, |t| t.num_updates());
    core.continue_batches_after(done.max(updates));
    if core.batches() > 0 {
        tracing::info!(batches = core.batches(), "perturber.csv continues after batch {}", core.batches());
    }
    Ok(())
}

/// The outcomes of the reports: `perturber.csv` rows and their TensorBoard scalars, G_φ
/// checkpoints every `ckpt_every` updates, and buffer candidates with the stats pushed to the
/// coordinator (at least every 2 s), kept for the next push when the coordinator was
/// unreachable.
async fn push_outcomes(
    core: Arc<Mutex<PerturberCore>>,
    mut c: CoordinatorClient,
    current_id: Arc<std::sync::atomic::AtomicU64>,
    run_dir: Option<PathBuf>,
    ckpt_every: u64,
    mut out_rx: tokio::sync::mpsc::UnboundedReceiver<ReportOutcome>,
) {
    let mut csv = run_dir.as_ref().and_then(|d| open_csv(&d.join("perturber.csv")));
    let mut tb = run_dir.as_ref().and_then(|d| match EventWriter::create(&d.join("tb"), "perturber") {
        Ok(w) => Some(w),
        Err(e) => {
            tracing::warn!("no TensorBoard events for G_φ's batches: {e}");
            None
        }
    });
    let header: Vec<&str> = BatchRecord::CSV_HEADER.split(',').collect();
    let mut tick = tokio::time::interval(Duration::from_secs(2));
    // Candidates a failed PushBuffer could not deliver, sent again with the next push.
    let mut unsent: Vec<v1::BufferCandidate> = Vec::new();
    loop {
        let mut candidates = std::mem::take(&mut unsent);
        tokio::select! {
            o = out_rx.recv() => match o {
                Some(o) => {
                    if o.stale > 0 {
                        tracing::info!(stale = o.stale, "reports of a G_φ too many updates old: scored, not trained on");
                    }
                    for b in &o.batches {
                        log_batch(b);
                        let line = b.csv();
                        if let Some(f) = csv.as_mut() {
                            let _ = f.write_all(line.as_bytes());
                            let _ = f.flush();
                        }
                        // The same row in TensorBoard, at step = env steps.
                        if let Some(w) = tb.as_mut()
                            && let Err(e) = w.csv_row(&header, &line, "env_steps", batch_tag)
                        {
                            tracing::warn!("TensorBoard write to {} failed: {e}", w.path().display());
                        }
                        if let Some(u) = &b.update
                            && u.num_updates % ckpt_every == 0
                        {
                            checkpoint(&core, run_dir.as_ref(), u.num_updates);
                        }
                    }
                    candidates.extend(o.candidates);
                }
                None => return,
            },
            _ = tick.tick() => {}
        }
        let taken = core.lock().unwrap_or_else(|p| p.into_inner()).take_stats();
        let worker_id = current_id.load(std::sync::atomic::Ordering::SeqCst);
        let req = v1::PushBufferRequest { worker_id, candidates: candidates.clone(), stats: Some(taken.stats.clone()) };
        match c.push_buffer(req).await {
            Ok(r) => {
                let mut c = core.lock().unwrap_or_else(|p| p.into_inner());
                c.set_run_env_steps(r.get_ref().env_steps);
                c.set_schedule_progress(r.get_ref().schedule_progress);
            }
            Err(e) => {
                // The window's reports count in the next push instead (after a deadline
                // the push may have landed, so they can count twice, and B can get a
                // duplicate).
                core.lock().unwrap_or_else(|p| p.into_inner()).restore_stats(taken);
                if is_transient(e.code()) {
                    // The coordinator was unreachable or busy: keep the newest
                    // MAX_UNSENT_CANDIDATES for the next push.
                    let drop = candidates.len().saturating_sub(MAX_UNSENT_CANDIDATES);
                    candidates.drain(..drop);
                    tracing::warn!("push_buffer: {e}; {} buffer candidates kept for the next push", candidates.len());
                    unsent = candidates;
                } else {
                    // Refused (e.g. INVALID_ARGUMENT): resending the same candidates would
                    // fail again.
                    tracing::warn!("push_buffer refused: {e}; {} buffer candidates dropped", candidates.len());
                }
            }
        }
    }
}

/// The TensorBoard tag of a `perturber.csv` column (`perturber_batch/…`; the batch number and
/// the step column are not scalars).
fn batch_tag(column: &str) -> Option<String> {
    (column != "batch" && column != "env_steps").then(|| format!("perturber_batch/{column}"))
}

/// The batch number of `perturber.csv`'s last complete row.
fn last_csv_batch(path: &std::path::Path) -> Option<u64> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines().rev().filter(|l| !l.trim().is_empty()).find_map(|l| l.split(',').next()?.trim().parse().ok())
}

fn open_csv(path: &std::path::Path) -> Option<std::fs::File> {
    let new = !path.exists();
    if !new {
        match tpsp_proto::lifetime::drop_torn_tail(path) {
            Ok(0) => {}
            Ok(n) => tracing::warn!("{}: dropped a torn last line ({n} bytes)", path.display()),
            Err(e) => tracing::warn!("{}: {e}", path.display()),
        }
    }
    match std::fs::OpenOptions::new().create(true).append(true).open(path) {
        Ok(mut f) => {
            if new {
                let _ = writeln!(f, "{}", BatchRecord::CSV_HEADER);
            }
            Some(f)
        }
        Err(e) => {
            tracing::error!("cannot open {}: {e}", path.display());
            None
        }
    }
}

fn log_batch(b: &BatchRecord) {
    match &b.update {
        Some(u) => tracing::info!(
            batch = b.batch,
            version = b.policy_version,
            lambda = b.lambda,
            "perturber/dxi_mean" = b.dxi_mean,
            "perturber/dxi_std" = b.dxi_std,
            "perturber/xi_per" = b.xi_per_mean,
            "perturber/loss" = u.loss,
            "perturber/entropy" = u.entropy,
            "perturber/grad_norm" = u.grad_norm,
            "perturber/mu_abs" = u.mu_abs_mean,
            "perturber/log_std" = u.log_std_mean,
            candidates = b.candidates,
            "G_φ update"
        ),
        None => tracing::info!(
            batch = b.batch,
            version = b.policy_version,
            lambda = b.lambda,
            "perturber/dxi_mean" = b.dxi_mean,
            "perturber/xi_per" = b.xi_per_mean,
            candidates = b.candidates,
            "scored batch (random mode: nothing to train)"
        ),
    }
}

/// Write `perturber-v<N>.safetensors` and `perturber-latest.safetensors` (network modes).
fn checkpoint(core: &Mutex<PerturberCore>, run_dir: Option<&PathBuf>, n: u64) {
    let Some(dir) = run_dir.map(|d| d.join("checkpoints")) else { return };
    let bytes = core.lock().unwrap_or_else(|p| p.into_inner()).checkpoint();
    let Some(bytes) = bytes else { return };
    let result = bytes.map_err(anyhow::Error::msg).and_then(|b| {
        let tmp = dir.join(".perturber-latest.tmp");
        std::fs::write(dir.join(format!("perturber-v{n}.safetensors")), &b)?;
        std::fs::write(&tmp, &b)?;
        std::fs::rename(&tmp, dir.join(LATEST))?;
        Ok(())
    });
    if let Err(e) = result {
        tracing::error!("G_φ checkpoint {n}: {e:#}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_transient_push_failures_keep_their_candidates() {
        assert!(is_transient(tonic::Code::Unavailable) && is_transient(tonic::Code::DeadlineExceeded));
        assert!(!is_transient(tonic::Code::InvalidArgument) && !is_transient(tonic::Code::Unauthenticated));
        assert!(!is_transient(tonic::Code::NotFound));
    }
}
