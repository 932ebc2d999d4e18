//! `learner`: joins the coordinator, subscribes to the run's trajectory chunks over iceoryx2,
//! runs PPO on each batch and publishes every new policy version. Checkpoints every version
//! (keeping every `checkpoint_every`-th and the newest), and resumes from the run directory's
//! latest checkpoint, or from the coordinator's latest version when that is newer.

use anyhow::{Context, Result};
use candle_core::Device;
use clap::Parser;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tpsp_learner::batcher::Returns;
use tpsp_learner::intake::{Intake, Source};
use tpsp_learner::ppo::{Batch, PpoConfig, update};
use tpsp_policy::optim::{AdamW, AdamWConfig};
use tpsp_policy::{Policy, PolicyConfig, SnapshotMeta};
use tpsp_proto::chunk::{ChunkLayout, Expectation};
use tpsp_proto::client::{CoordinatorClient, connect};
use tpsp_proto::config::RunConfig;
use tpsp_proto::shm::ChunkSubscriber;
use tpsp_proto::telemetry;
use tpsp_proto::v1;
use tpsp_sim::rng::Rng;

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
    match run(Args::parse(), &phases) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

/// `scheme://bound`, with this host's name in place of an unspecified IP (0.0.0.0, ::), which
/// no actor can connect to.
fn advertised(scheme: &str, bound: std::net::SocketAddr) -> String {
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

fn latest_checkpoint(dir: &Path) -> Option<u64> {
    std::fs::read_to_string(dir.join("latest")).ok()?.trim().parse().ok()
}

/// Write checkpoint v: the policy, the optimizer moments, then `latest`. Every version is
/// written, so a learner killed at any point resumes from the last version it published (a
/// checkpoint is ~200 KB); versions that are not a multiple of `every` (nor the initial
/// v1, kept for the before/after evaluation) are transient, and only the newest of them stays.
fn save_checkpoint(dir: &Path, policy: &Policy, opt: &AdamW, meta: &SnapshotMeta, every: u64) -> Result<()> {
    let v = meta.policy_version;
    std::fs::write(dir.join(format!("policy-v{v}.safetensors")), policy.to_snapshot(meta)?)?;
    candle_core::safetensors::save(&opt.state_tensors()?, dir.join(format!("optim-v{v}.safetensors")))?;
    // Written last and renamed into place, so `latest` always names a complete checkpoint.
    let tmp = dir.join("latest.tmp");
    std::fs::write(&tmp, v.to_string())?;
    std::fs::rename(&tmp, dir.join("latest"))?;
    if v.is_multiple_of(every.max(1)) {
        tracing::info!(version = v, "checkpoint written");
    }
    remove_transient(dir, v, every);
    Ok(())
}

/// The version of a checkpoint file name: `policy-v12.safetensors` → 12.
fn checkpoint_version(name: &str) -> Option<u64> {
    let rest = name.strip_prefix("policy-v").or_else(|| name.strip_prefix("optim-v"))?;
    rest.strip_suffix(".safetensors")?.parse().ok()
}

/// Remove the transient checkpoints other than `newest` (see [`save_checkpoint`]).
fn remove_transient(dir: &Path, newest: u64, every: u64) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(v) = name.to_str().and_then(checkpoint_version) else { continue };
        if v != newest && v != 1 && !v.is_multiple_of(every.max(1)) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

fn run(args: Args, phases: &telemetry::PhaseTimes) -> Result<()> {
    // Under `coordinator up`: stop (with a final checkpoint) if the coordinator dies.
    tpsp_proto::lifetime::exit_with_parent("learner");
    // One runtime thread drives heartbeats while the main thread trains.
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let mut client: CoordinatorClient = rt.block_on(connect(&args.coordinator, Duration::from_secs(60)))?;
    let join = rt
        .block_on(client.join(v1::JoinRequest {
            role: v1::Role::Learner as i32,
            name: args.name.clone(),
            obs_layout_hash: 0,
            ..Default::default()
        }))
        .context("joining the coordinator")?
        .into_inner();
    let cfg = RunConfig::from_layers(&[&join.config_toml], &[]).context("the coordinator's config")?;
    let l = cfg.learner.clone();
    let layout = cfg.sim.obs;
    // The trajectory relay: bound now, served once the loop's state exists, and advertised by
    // joining again under the same name (the coordinator replaces the entry).
    let relay = if l.relay_addr.is_empty() {
        None
    } else {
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
        let advertise = args.relay_advertise.clone().unwrap_or_else(|| advertised(scheme, bound));
        Some((listener, tls, advertise))
    };
    let advertise_addr = relay.as_ref().map(|r| r.2.clone()).unwrap_or_default();
    let join = if advertise_addr.is_empty() {
        join
    } else {
        rt.block_on(client.join(v1::JoinRequest {
            role: v1::Role::Learner as i32,
            name: args.name.clone(),
            advertise_addr: advertise_addr.clone(),
            ..Default::default()
        }))
        .context("joining the coordinator with the relay's address")?
        .into_inner()
    };
    tracing::info!(worker_id = join.worker_id, run_id = %join.run_id, relay = %advertise_addr, "joined");
    let device = Device::Cpu;
    let ckpt_dir = args.run_dir.join("checkpoints");
    std::fs::create_dir_all(&ckpt_dir)?;

    // Policy and optimizer: from the latest checkpoint, or fresh from the run seed.
    let pcfg = PolicyConfig { layout, factored_actions: l.factored_actions, ..PolicyConfig::default() };
    let ckpt = latest_checkpoint(&ckpt_dir);
    let (mut policy, mut version, mut env_steps) = match ckpt {
        Some(v) => {
            let bytes = std::fs::read(ckpt_dir.join(format!("policy-v{v}.safetensors")))?;
            let (p, meta) = Policy::from_snapshot(&bytes, &layout, &device)?;
            tracing::info!(version = v, "resuming from checkpoint");
            (p, meta.policy_version, meta.env_steps)
        }
        None if !l.init_policy.is_empty() => {
            // A fresh run starting from another run's weights (e.g. a trained vanilla policy
            // under `learner.frozen` for the perturber's threat-finding check).
            let bytes =
                std::fs::read(&l.init_policy).with_context(|| format!("learner.init_policy {}", l.init_policy))?;
            let (p, meta) = Policy::from_snapshot(&bytes, &layout, &device)
                .with_context(|| format!("learner.init_policy {}", l.init_policy))?;
            tracing::info!(from = %l.init_policy, from_version = meta.policy_version, "initial weights loaded");
            (p, 1, 0)
        }
        None => {
            let p = Policy::new(pcfg, cfg.run.seed, &device)?;
            if l.steer_prior_rad > 0.0 {
                p.set_steer_prior(l.steer_prior_rad)?;
            }
            (p, 1, 0)
        }
    };
    // A learner restarted mid-run (it died, and the supervisor started it again) resumes from
    // its last checkpoint, written every `checkpoint_every` versions, while the coordinator
    // already holds newer versions that it published since. It takes the coordinator's latest
    // snapshot instead and goes on from there (with the checkpoint's optimizer moments): a
    // restart then costs no versions and its first publish is newer than the latest.
    if ckpt.is_some() {
        match rt.block_on(tpsp_proto::client::fetch_policy(&mut client, 0)) {
            Ok((v, bytes)) if v > version => match Policy::from_snapshot(&bytes, &layout, &device) {
                Ok((p, meta)) => {
                    tracing::warn!(
                        checkpoint = version,
                        latest = v,
                        "the coordinator holds newer versions than the last checkpoint: continuing from its latest"
                    );
                    (policy, version, env_steps) = (p, v.max(meta.policy_version), meta.env_steps);
                }
                Err(e) => tracing::error!(
                    "the coordinator's latest policy v{v} does not load ({e}): resuming from checkpoint v{version}"
                ),
            },
            Ok(_) => {}
            Err(e) => tracing::info!("no newer policy at the coordinator ({e}): resuming from checkpoint v{version}"),
        }
    }
    let named: Vec<(String, candle_core::Var)> = policy
        .varmap()
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("the policy's variables are poisoned"))?
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let mut opt = AdamW::new(named, AdamWConfig { lr: l.lr, weight_decay: l.weight_decay, ..Default::default() })?;
    if let Some(c) = ckpt {
        let st = candle_core::safetensors::load(ckpt_dir.join(format!("optim-v{c}.safetensors")), &device)?;
        opt.load_state(&st)?;
        version += 1;
    }

    // Heartbeats on the runtime; `stop` is set when the coordinator says so. A lapsed lease
    // (the learner stalled, or the coordinator restarted) joins again under the same name.
    let stop = Arc::new(AtomicBool::new(false));
    let worker_id = Arc::new(AtomicU64::new(join.worker_id));
    {
        let (mut hb, stop, id, lease) = (client.clone(), stop.clone(), worker_id.clone(), join.lease_ms);
        let rejoin = v1::JoinRequest {
            role: v1::Role::Learner as i32,
            name: args.name.clone(),
            advertise_addr: advertise_addr.clone(),
            ..Default::default()
        };
        rt.spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_millis((lease / 3).max(100) as u64)).await;
                if tpsp_proto::client::heartbeat_or_rejoin(&mut hb, &id, &rejoin).await.is_some_and(|r| r.stop) {
                    stop.store(true, Ordering::SeqCst);
                }
            }
        });
    }
    let publish = |client: &mut CoordinatorClient,
                   policy: &Policy,
                   version: u64,
                   env_steps: u64,
                   ppo: Option<v1::PpoStats>|
     -> Result<()> {
        let bytes = policy.to_snapshot(&SnapshotMeta { policy_version: version, env_steps })?;
        let id = worker_id.load(Ordering::SeqCst);
        rt.block_on(tpsp_proto::client::publish_policy(client, id, version, env_steps, &bytes, ppo))?;
        Ok(())
    };
    let checkpoint = |policy: &Policy, opt: &AdamW, version: u64, env_steps: u64| {
        save_checkpoint(
            &ckpt_dir,
            policy,
            opt,
            &SnapshotMeta { policy_version: version, env_steps },
            l.checkpoint_every,
        )
    };
    publish(&mut client, &policy, version, env_steps, None)?;
    tracing::info!(version, "published the initial policy");
    // The untrained policy (kept for the before/after evaluation), or where a resumed one
    // goes on from.
    checkpoint(&policy, &opt, version, env_steps)?;

    let mut sub = ChunkSubscriber::open(&join.run_id)?;
    let expect = Expectation { run_id_hash: join.run_id_hash, obs_dim: layout.dim() as u32 };
    let ppo = PpoConfig {
        epochs: l.epochs as usize,
        minibatch_size: l.minibatch_size as usize,
        clip: l.clip,
        vf_coef: l.vf_coef,
        ent_coef: l.ent_coef,
        max_grad_norm: l.max_grad_norm,
    };
    let returns = Returns { gamma: l.gamma, lambda: l.gae_lambda, bootstrap_time_limit: l.bootstrap_time_limit };
    let mut rng = Rng::stream(cfg.run.seed, 0x1EA7);
    let mut batch = Batch::default();
    let mut intake = Intake::new(expect, returns, l.max_policy_lag);
    let mut relay_stats: Option<std::sync::Arc<tpsp_proto::relay::RelayStats>> = None;
    // The relay's chunks, checked by its handler, queue here (RELAY_QUEUE deep).
    let mut relay_rx = match relay {
        None => None,
        Some((listener, tls, advertise)) => {
            let chunk = ChunkLayout::new(cfg.actor.num_envs as usize, cfg.actor.chunk_steps as usize, layout.dim())?;
            let (svc, rx) = tpsp_proto::relay::RelayService::new(expect, cfg.effective_token());
            let stats = svc.stats();
            let mut builder = tpsp_proto::relay::server_builder(&chunk);
            if let Some(c) = tls {
                builder = builder.tls_config(c)?;
            }
            let (health, health_service) = rt.block_on(async {
                let (h, s) = tonic_health::server::health_reporter();
                h.set_serving::<tpsp_proto::v1::trajectory_relay_server::TrajectoryRelayServer<
                    tpsp_proto::relay::RelayService,
                >>()
                .await;
                (h, s)
            });
            let router = builder
                .layer(tpsp_proto::size_limit::SizeStatusLayer)
                .add_service(health_service)
                .add_service(svc.into_server(&chunk));
            let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
            rt.spawn(async move {
                let _keep = health;
                if let Err(e) = router.serve_with_incoming(incoming).await {
                    tracing::error!("the trajectory relay stopped: {e}");
                }
            });
            eprintln!("learner: trajectory relay on {advertise}");
            relay_stats = Some(stats);
            Some(rx)
        }
    };
    let (mut dropped_bad_reported, mut dropped_stale_reported) = (0u64, 0u64);
    let loop_start = phases.wall();
    // A bad chunk: counted, and logged (the relay's handler has already refused it).
    let warn_bad = |e: &dyn std::fmt::Display, source: Source, n: u64| {
        tracing::warn!("dropped a bad chunk from {source:?} ({n} so far): {e}");
    };
    let mut relay_first = false;
    'intake: while !stop.load(Ordering::SeqCst) && !sub.termination_requested() {
        let recv = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.recv").entered();
        // Shared memory and the relay in turn, one chunk per producer and round: up to one per
        // shared-memory publisher (the subscriber goes round its actors) and one per open relay
        // stream, so that every actor gets its share whichever way it sends (with one slot per
        // source, two shm actors beside one remote actor had a quarter each and their deeper
        // queues went stale).
        let take = |bytes: &[u8], source: Source, intake: &mut Intake, batch: &mut Batch| {
            let _ingest = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.ingest").entered();
            if let Err(e) = intake.take(bytes, source, version, batch) {
                warn_bad(&e, source, intake.dropped_bad());
            }
        };
        let take_relayed = |c: &tpsp_proto::relay::CheckedChunk, intake: &mut Intake, batch: &mut Batch| {
            let _ingest = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.ingest").entered();
            intake.take_checked(c, version, batch);
        };
        let (shm_slots, relay_slots) = match (&relay_rx, &relay_stats) {
            (Some(_), Some(st)) => {
                (sub.number_of_publishers().max(1), (st.open.load(Ordering::Relaxed) as usize).max(1))
            }
            _ => (1, 0),
        };
        let mut got = false;
        let full = |batch: &Batch| batch.len() >= l.batch_size as usize;
        // The source that goes first alternates by round: a round can fill the batch, and the
        // second source would otherwise never get a turn.
        let order = if relay_first { [Source::Relay, Source::Shm] } else { [Source::Shm, Source::Relay] };
        relay_first = !relay_first;
        for source in order {
            match source {
                Source::Shm => {
                    for slot in 0..shm_slots {
                        if full(&batch) {
                            break;
                        }
                        let wait =
                            if relay_rx.is_none() && slot == 0 { Duration::from_millis(200) } else { Duration::ZERO };
                        match sub.recv_timeout(wait, |bytes| take(bytes, Source::Shm, &mut intake, &mut batch)) {
                            Ok(Some(())) => got = true,
                            Ok(None) => break,
                            // SIGTERM/SIGINT interrupt iceoryx2's wait: stop gracefully with a checkpoint.
                            Err(e) if sub.termination_requested() || e.to_string().contains("Interrupt") => {
                                tracing::info!("interrupted ({e}); stopping");
                                break 'intake;
                            }
                            Err(e) => return Err(e.into()),
                        }
                    }
                }
                Source::Relay => {
                    let Some(rx) = relay_rx.as_mut() else { continue };
                    for _ in 0..relay_slots {
                        if full(&batch) {
                            break;
                        }
                        let Ok(c) = rx.try_recv() else { break };
                        take_relayed(&c, &mut intake, &mut batch);
                        got = true;
                    }
                }
            }
        }
        // Neither had a chunk: a short wait on the relay (shared memory is polled again after it).
        if !got && let Some(rx) = relay_rx.as_mut() {
            let next = rt.block_on(async { tokio::time::timeout(Duration::from_millis(2), rx.recv()).await });
            if let Ok(Some(c)) = next {
                take_relayed(&c, &mut intake, &mut batch);
                got = true;
            }
        }
        drop(recv);
        if !got || batch.len() < l.batch_size as usize {
            continue;
        }
        env_steps += batch.len() as u64;
        let t1 = Instant::now();
        let update_span = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.update").entered();
        let mut ppo_stats = None;
        let (stale_before, bad_before) = (dropped_stale_reported, dropped_bad_reported);
        let (dropped_stale, dropped_bad) = (intake.dropped_stale(), intake.dropped_bad());
        if l.anneal_lr {
            // The share of the budget left before this batch; never quite 0.
            let left = 1.0 - (env_steps - batch.len() as u64) as f64 / cfg.run.env_steps.max(1) as f64;
            opt.cfg.lr = l.lr * left.clamp(0.02, 1.0);
        }
        if !l.frozen {
            let st = update(&policy, &mut opt, &batch, &ppo, &mut rng, &device)?;
            ppo_stats = Some(v1::PpoStats {
                policy_loss: st.policy_loss,
                value_loss: st.value_loss,
                entropy: st.entropy,
                approx_kl: st.approx_kl,
                clipfrac: st.clipfrac,
                explained_variance: st.explained_variance,
                grad_norm: st.grad_norm,
                lr: opt.cfg.lr,
                dropped_stale: dropped_stale - stale_before,
                dropped_bad: dropped_bad - bad_before,
                samples_per_s: (batch.len() * ppo.epochs) as f64 / t1.elapsed().as_secs_f64().max(1e-9),
            });
            (dropped_stale_reported, dropped_bad_reported) = (dropped_stale, dropped_bad);
            tracing::info!(
                version,
                samples = batch.len(),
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
        drop(update_span);
        let dt = t1.elapsed().as_secs_f64();
        // Shares of the time since the loop began (set-up and joining left out).
        let elapsed = (phases.wall() - loop_start).as_secs_f64().max(1e-9);
        let (recv_s, ingest_s) = (phases.seconds("learner.recv"), phases.seconds("learner.ingest"));
        tracing::info!(
            version,
            "perf/update_samples_per_s" = batch.len() as f64 / dt.max(1e-9),
            // Waiting for chunks: time in recv less the time spent taking them in.
            "perf/wait_fraction" = (recv_s - ingest_s) / elapsed,
            "perf/ingest_fraction" = ingest_s / elapsed,
            "perf/update_fraction" = phases.seconds("learner.update") / elapsed,
            "perf/publish_fraction" = phases.seconds("learner.publish") / elapsed,
            dropped_bad,
            dropped_stale,
            chunk_version_min = intake.version_min,
            chunk_version_max = intake.version_max,
            chunks_shm = intake.taken.shm,
            chunks_relay = intake.taken.relay,
            relay_refused = relay_stats.as_ref().map_or(0, |r| r.refused.load(Ordering::Relaxed)),
            "batch done"
        );
        intake.reset_versions();
        batch.clear();
        version += 1;
        {
            let _publish = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.publish").entered();
            publish(&mut client, &policy, version, env_steps, ppo_stats)?;
        }
        checkpoint(&policy, &opt, version, env_steps)?;
    }
    checkpoint(&policy, &opt, version, env_steps)?;
    let (dropped_bad, dropped_stale) = (intake.dropped_bad(), intake.dropped_stale());
    tracing::info!(
        version,
        dropped_bad,
        dropped_stale,
        chunks_shm = intake.taken.shm,
        chunks_relay = intake.taken.relay,
        phases = %phases.fractions(),
        "stopping"
    );
    if dropped_bad > 0 {
        tracing::warn!("{dropped_bad} bad chunks were dropped during the run");
    }
    Ok(())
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

    #[test]
    fn only_the_newest_transient_checkpoint_stays_beside_the_milestones() {
        let dir = std::env::temp_dir().join(format!("tpsp-learner-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for v in [1u64, 9, 10, 11, 12, 20, 21] {
            for kind in ["policy", "optim"] {
                std::fs::write(dir.join(format!("{kind}-v{v}.safetensors")), b"x").unwrap();
            }
        }
        std::fs::write(dir.join("latest"), "21").unwrap();
        remove_transient(&dir, 21, 10);
        let mut left: Vec<u64> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok()?.file_name().to_str().and_then(checkpoint_version))
            .collect();
        left.sort();
        left.dedup();
        assert_eq!(left, vec![1, 10, 20, 21]);
        assert!(dir.join("optim-v21.safetensors").exists() && dir.join("latest").exists());
        assert_eq!(checkpoint_version("policy-final.safetensors"), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
