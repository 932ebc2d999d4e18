//! The learner as a worker of a run: its session with the coordinator ([`Session`]), its
//! trajectory relay when `learner.relay_addr` is set, the intake loop over shared memory and the
//! relay, and the publishing of every version the [`Learner`] makes, each checkpointed.
//!
//! A learner restarted mid-run resumes from its last checkpoint, or from the coordinator's latest
//! version when that is newer, so that its first publish is newer than the latest.

use crate::intake::Source;
use crate::learn::{Learner, Update};
use anyhow::{Context, Result};
use candle_core::Device;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tpsp_policy::Policy;
use tpsp_proto::chunk::{ChunkLayout, Expectation};
use tpsp_proto::config::RunConfig;
use tpsp_proto::relay::{CheckedChunk, RelayStats};
use tpsp_proto::session::Session;
use tpsp_proto::shm::ChunkSubscriber;
use tpsp_proto::telemetry;
use tpsp_proto::v1;

/// What the `learner` command line sets.
#[derive(Clone, Debug)]
pub struct WorkerArgs {
    /// The coordinator's URL.
    pub coordinator: String,
    /// The member name (stable across restarts).
    pub name: String,
    /// The run directory (checkpoints go to DIR/checkpoints).
    pub run_dir: PathBuf,
    /// The relay's address as actors reach it (default: from the bound address).
    pub relay_advertise: Option<String>,
}

/// `scheme://bound`, with this host's name in place of an unspecified IP (0.0.0.0, ::), which
/// no actor can connect to.
pub fn advertised(scheme: &str, bound: std::net::SocketAddr) -> String {
    if !bound.ip().is_unspecified() {
        return format!("{scheme}://{bound}");
    }
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "127.0.0.1".into());
    format!("{scheme}://{host}:{}", bound.port())
}

/// The relay's listener, bound before the loop's state exists, with its TLS and the address it
/// is advertised under.
struct BoundRelay {
    listener: tokio::net::TcpListener,
    tls: Option<tonic::transport::ServerTlsConfig>,
    advertise: String,
}

fn bind_relay(rt: &tokio::runtime::Runtime, cfg: &RunConfig, advertise: Option<&str>) -> Result<Option<BoundRelay>> {
    let l = &cfg.learner;
    if l.relay_addr.is_empty() {
        return Ok(None);
    }
    let want: std::net::SocketAddr = l.relay_addr.parse().context("learner.relay_addr")?;
    let listener = rt
        .block_on(tokio::net::TcpListener::bind(want))
        .with_context(|| format!("binding the trajectory relay on {want}"))?;
    let bound = listener.local_addr()?;
    let tls = match tpsp_proto::tls::TlsFiles::from_env()? {
        Some(f) => f.server_config()?,
        None => None,
    };
    let scheme = if tls.is_some() { "https" } else { "http" };
    let advertise = advertise.map(str::to_string).unwrap_or_else(|| advertised(scheme, bound));
    Ok(Some(BoundRelay { listener, tls, advertise }))
}

/// The relay's chunks (checked by its handler) and its counters.
struct Relay {
    rx: tokio::sync::mpsc::Receiver<CheckedChunk>,
    stats: std::sync::Arc<RelayStats>,
}

/// Serve `tpsp.v1.TrajectoryRelay` (and gRPC health) on the bound listener.
fn serve_relay(rt: &tokio::runtime::Runtime, bound: BoundRelay, cfg: &RunConfig, expect: Expectation) -> Result<Relay> {
    let chunk = ChunkLayout::new(cfg.actor.num_envs as usize, cfg.actor.chunk_steps as usize, cfg.sim.obs.dim())?;
    let (svc, rx) = tpsp_proto::relay::RelayService::new(expect, cfg.effective_token());
    let stats = svc.stats();
    let mut builder = tpsp_proto::relay::server_builder(&chunk);
    if let Some(c) = bound.tls {
        builder = builder.tls_config(c)?;
    }
    let (health, health_service) = rt.block_on(async {
        let (h, s) = tonic_health::server::health_reporter();
        h.set_serving::<v1::trajectory_relay_server::TrajectoryRelayServer<tpsp_proto::relay::RelayService>>().await;
        (h, s)
    });
    let router = builder
        .layer(tpsp_proto::size_limit::SizeStatusLayer)
        .add_service(health_service)
        .add_service(svc.into_server(&chunk));
    let incoming = tonic::transport::server::TcpIncoming::from(bound.listener).with_nodelay(Some(true));
    rt.spawn(async move {
        let _keep = health;
        if let Err(e) = router.serve_with_incoming(incoming).await {
            tracing::error!("the trajectory relay stopped: {e}");
        }
    });
    eprintln!("learner: trajectory relay on {}", bound.advertise);
    Ok(Relay { rx, stats })
}

/// Join, resume, and train until the coordinator says the run is stopping (or a termination
/// signal arrives); the last version is checkpointed on the way out.
pub fn run(args: &WorkerArgs, phases: &telemetry::PhaseTimes) -> Result<()> {
    // Under `coordinator up`: stop (with a final checkpoint) if the coordinator dies.
    tpsp_proto::lifetime::exit_with_parent("learner");
    // One runtime thread drives heartbeats and the relay while the main thread trains.
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let mut session =
        rt.block_on(Session::join(&args.coordinator, v1::Role::Learner, &args.name, Duration::from_secs(60)))?;
    let cfg = session.config()?;
    // The relay: bound now, served once the loop's state exists, and advertised by joining
    // again under the same name (the coordinator replaces the entry).
    let relay = bind_relay(&rt, &cfg, args.relay_advertise.as_deref())?;
    // It takes chunks over shared memory always, and over the relay when it serves one.
    session.set_transport(if relay.is_some() { "shm+grpc" } else { "shm" });
    if let Some(r) = &relay {
        rt.block_on(session.advertise(&r.advertise)).context("advertising the trajectory relay")?;
    }
    // Heartbeats from here on; re-joins advertise the relay too.
    let heartbeats = session.keep_alive(rt.handle());
    let stop = heartbeats.stop_flag();
    tracing::info!(
        worker_id = session.worker_id(),
        run_id = %session.run_id(),
        relay = %relay.as_ref().map_or("", |r| r.advertise.as_str()),
        "joined"
    );
    let device = Device::Cpu;
    let ckpt_dir = args.run_dir.join("checkpoints");
    std::fs::create_dir_all(&ckpt_dir)?;
    let mut start = crate::learn::start(&cfg, &ckpt_dir, &device)?;
    let mut client = session.client();
    // Restarted mid-run, the checkpoint may be older than what the coordinator holds (a
    // checkpoint written but not yet published is not, since every version is checkpointed
    // before the next is made): take the coordinator's latest, keep the checkpoint's moments.
    if let Some(ckpt) = start.resumed_from {
        match rt.block_on(tpsp_proto::client::fetch_policy(&mut client, 0)) {
            Ok((v, bytes)) if v >= start.version => match Policy::from_snapshot(&bytes, &cfg.sim.obs, &device) {
                Ok((p, meta)) => {
                    tracing::warn!(
                        checkpoint = ckpt,
                        latest = v,
                        "the coordinator holds newer versions than the last checkpoint: continuing from its latest"
                    );
                    (start.policy, start.version, start.env_steps) =
                        (p, v.max(meta.policy_version) + 1, meta.env_steps);
                }
                Err(e) => tracing::error!(
                    "the coordinator's latest policy v{v} does not load ({e}): resuming from checkpoint v{ckpt}"
                ),
            },
            Ok(_) => {}
            Err(e) => tracing::info!("no newer policy at the coordinator ({e}): resuming from checkpoint v{ckpt}"),
        }
    }
    let expect = Expectation { run_id_hash: session.run_id_hash(), obs_dim: cfg.sim.obs.dim() as u32 };
    let mut learner = Learner::new(start, &cfg, expect, device);
    let every = cfg.learner.checkpoint_every;
    let publish = |learner: &Learner, ppo: Option<v1::PpoStats>| -> Result<()> {
        let bytes = learner.snapshot()?;
        let mut client = session.client();
        rt.block_on(tpsp_proto::client::publish_policy(
            &mut client,
            session.worker_id(),
            learner.version,
            learner.env_steps,
            &bytes,
            ppo,
        ))?;
        Ok(())
    };
    let checkpoint =
        |learner: &Learner| crate::checkpoint::save(&ckpt_dir, &learner.policy, &learner.opt, &learner.meta(), every);
    publish(&learner, None)?;
    tracing::info!(version = learner.version, "published the initial policy");
    // The untrained policy (kept for the before/after evaluation), or where a resumed one
    // goes on from.
    checkpoint(&learner)?;

    let mut sub = ChunkSubscriber::open(session.run_id())?;
    let mut relay = match relay {
        Some(bound) => Some(serve_relay(&rt, bound, &cfg, expect)?),
        None => None,
    };
    let loop_start = phases.wall();
    let mut relay_first = false;
    while !stop.load(Ordering::SeqCst) && !sub.termination_requested() {
        let recv = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.recv").entered();
        let round = intake_round(&rt, &mut sub, relay.as_mut(), &mut learner, relay_first)?;
        relay_first = !relay_first;
        drop(recv);
        match round {
            Round::Interrupted => break,
            Round::Took if learner.is_full() => {}
            _ => continue,
        }
        let update_span = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.update").entered();
        let u = learner.update()?;
        drop(update_span);
        log_update(&u, &learner, relay.as_ref(), phases, loop_start);
        {
            let _publish = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.publish").entered();
            publish(&learner, u.ppo)?;
        }
        checkpoint(&learner)?;
    }
    checkpoint(&learner)?;
    let (dropped_bad, dropped_stale) = (learner.intake.dropped_bad(), learner.intake.dropped_stale());
    tracing::info!(
        version = learner.version,
        dropped_bad,
        dropped_stale,
        chunks_shm = learner.intake.taken.shm,
        chunks_relay = learner.intake.taken.relay,
        phases = %phases.fractions(),
        "stopping"
    );
    if dropped_bad > 0 {
        tracing::warn!("{dropped_bad} bad chunks were dropped during the run");
    }
    heartbeats.finish()?;
    Ok(())
}

/// What one intake round did.
enum Round {
    /// It took at least one chunk (which may have been dropped as stale or bad).
    Took,
    /// Neither source had a chunk.
    Idle,
    /// A termination signal interrupted the wait.
    Interrupted,
}

/// One intake round over shared memory and the relay, one chunk per producer: up to one per
/// shared-memory publisher (the subscriber goes round its actors) and one per open relay stream,
/// so that every actor gets its share whichever way it sends (with one slot per source, two shm
/// actors beside one remote actor had a quarter each and their deeper queues went stale). The
/// source that goes first alternates by round (`relay_first`): a round can fill the batch, and
/// the second source would otherwise never get a turn. Without a relay the shared-memory wait is
/// 200 ms; with one, neither source having a chunk waits 2 ms on the relay.
fn intake_round(
    rt: &tokio::runtime::Runtime,
    sub: &mut ChunkSubscriber,
    mut relay: Option<&mut Relay>,
    learner: &mut Learner,
    relay_first: bool,
) -> Result<Round> {
    let take = |bytes: &[u8], learner: &mut Learner| {
        let _ingest = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.ingest").entered();
        if let Err(e) = learner.take(bytes, Source::Shm) {
            tracing::warn!("dropped a bad chunk from {:?} ({} so far): {e}", Source::Shm, learner.intake.dropped_bad());
        }
    };
    let take_relayed = |c: &CheckedChunk, learner: &mut Learner| {
        let _ingest = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.ingest").entered();
        learner.take_checked(c);
    };
    let (shm_slots, relay_slots) = match &relay {
        Some(r) => (sub.number_of_publishers().max(1), (r.stats.open.load(Ordering::Relaxed) as usize).max(1)),
        None => (1, 0),
    };
    let mut got = false;
    let order = if relay_first { [Source::Relay, Source::Shm] } else { [Source::Shm, Source::Relay] };
    for source in order {
        match source {
            Source::Shm => {
                for slot in 0..shm_slots {
                    if learner.is_full() {
                        break;
                    }
                    let wait = if relay.is_none() && slot == 0 { Duration::from_millis(200) } else { Duration::ZERO };
                    match sub.recv_timeout(wait, |bytes| take(bytes, learner)) {
                        Ok(Some(())) => got = true,
                        Ok(None) => break,
                        // SIGTERM/SIGINT interrupt iceoryx2's wait: stop gracefully with a checkpoint.
                        Err(e) if sub.termination_requested() || e.to_string().contains("Interrupt") => {
                            tracing::info!("interrupted ({e}); stopping");
                            return Ok(Round::Interrupted);
                        }
                        Err(e) => return Err(e.into()),
                    }
                }
            }
            Source::Relay => {
                let Some(r) = relay.as_deref_mut() else { continue };
                for _ in 0..relay_slots {
                    if learner.is_full() {
                        break;
                    }
                    let Ok(c) = r.rx.try_recv() else { break };
                    take_relayed(&c, learner);
                    got = true;
                }
            }
        }
    }
    // Neither had a chunk: a short wait on the relay (shared memory is polled again after it).
    if !got && let Some(r) = relay {
        let next = rt.block_on(async { tokio::time::timeout(Duration::from_millis(2), r.rx.recv()).await });
        if let Ok(Some(c)) = next {
            take_relayed(&c, learner);
            got = true;
        }
    }
    Ok(if got { Round::Took } else { Round::Idle })
}

/// The update's PPO diagnostics and the loop's shares of time, in the log.
fn log_update(
    u: &Update,
    learner: &Learner,
    relay: Option<&Relay>,
    phases: &telemetry::PhaseTimes,
    loop_start: Duration,
) {
    let version = u.version - 1;
    if let Some(st) = &u.ppo {
        tracing::info!(
            version,
            samples = u.samples,
            "losses/policy_loss" = st.policy_loss,
            "losses/value_loss" = st.value_loss,
            "losses/entropy" = st.entropy,
            "losses/approx_kl" = st.approx_kl,
            "losses/clipfrac" = st.clipfrac,
            "losses/explained_variance" = st.explained_variance,
            "losses/grad_norm" = st.grad_norm,
            "ppo update"
        );
    }
    // Shares of the time since the loop began (set-up and joining left out).
    let elapsed = (phases.wall() - loop_start).as_secs_f64().max(1e-9);
    let (recv_s, ingest_s) = (phases.seconds("learner.recv"), phases.seconds("learner.ingest"));
    let intake = &learner.intake;
    tracing::info!(
        version,
        "perf/update_samples_per_s" = u.samples as f64 / u.seconds.max(1e-9),
        // Waiting for chunks: time in recv less the time spent taking them in.
        "perf/wait_fraction" = (recv_s - ingest_s) / elapsed,
        "perf/ingest_fraction" = ingest_s / elapsed,
        "perf/update_fraction" = phases.seconds("learner.update") / elapsed,
        "perf/publish_fraction" = phases.seconds("learner.publish") / elapsed,
        dropped_bad = intake.dropped_bad(),
        dropped_stale = intake.dropped_stale(),
        chunk_version_min = u.chunk_versions.0,
        chunk_version_max = u.chunk_versions.1,
        chunks_shm = intake.taken.shm,
        chunks_relay = intake.taken.relay,
        relay_refused = relay.map_or(0, |r| r.stats.refused.load(Ordering::Relaxed)),
        "batch done"
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_relay_is_advertised_by_a_name_actors_can_reach() {
        assert_eq!(advertised("http", "127.0.0.1:50063".parse().unwrap()), "http://127.0.0.1:50063");
        assert_eq!(advertised("https", "[::1]:7".parse().unwrap()), "https://[::1]:7");
        // 0.0.0.0 is no address to connect to: the host's name stands in for it.
        let a = advertised("http", "0.0.0.0:50063".parse().unwrap());
        assert!(a.starts_with("http://") && a.ends_with(":50063") && !a.contains("0.0.0.0"), "{a}");
    }
}
