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
use tpsp_learner::batcher::{Batcher, Returns};
use tpsp_learner::ppo::{Batch, PpoConfig, update};
use tpsp_policy::optim::{AdamW, AdamWConfig};
use tpsp_policy::{Policy, PolicyConfig, SnapshotMeta};
use tpsp_proto::chunk::{ChunkView, Expectation};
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
    tracing::info!(worker_id = join.worker_id, run_id = %join.run_id, "joined");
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
        let rejoin = v1::JoinRequest { role: v1::Role::Learner as i32, name: args.name.clone(), ..Default::default() };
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
    let mut batcher = Batcher::default();
    let (mut dropped_bad, mut dropped_stale) = (0u64, 0u64);
    // The counts already reported with a published version.
    let (mut dropped_bad_reported, mut dropped_stale_reported) = (0u64, 0u64);
    let (mut chunk_version_min, mut chunk_version_max) = (u64::MAX, 0u64);
    let loop_start = phases.wall();
    while !stop.load(Ordering::SeqCst) && !sub.termination_requested() {
        let recv = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.recv").entered();
        let got = match sub.recv_timeout(Duration::from_millis(200), |bytes| match ChunkView::parse(bytes, &expect) {
            Ok(c) => {
                let _ingest = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.ingest").entered();
                if c.policy_version() + l.max_policy_lag < version {
                    dropped_stale += 1;
                } else {
                    chunk_version_min = chunk_version_min.min(c.policy_version());
                    chunk_version_max = chunk_version_max.max(c.policy_version());
                    batcher.push(&c, returns, &mut batch);
                }
            }
            Err(e) => {
                dropped_bad += 1;
                tracing::warn!("dropped a bad chunk ({} so far): {e}", dropped_bad);
            }
        }) {
            Ok(g) => g,
            // SIGTERM/SIGINT interrupt iceoryx2's wait: stop gracefully with a checkpoint.
            Err(e) if sub.termination_requested() || e.to_string().contains("Interrupt") => {
                tracing::info!("interrupted ({e}); stopping");
                break;
            }
            Err(e) => return Err(e.into()),
        };
        drop(recv);
        if got.is_none() || batch.len() < l.batch_size as usize {
            continue;
        }
        env_steps += batch.len() as u64;
        let t1 = Instant::now();
        let update_span = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.update").entered();
        let mut ppo_stats = None;
        let (stale_before, bad_before) = (dropped_stale_reported, dropped_bad_reported);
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
            chunk_version_min,
            chunk_version_max,
            "batch done"
        );
        (chunk_version_min, chunk_version_max) = (u64::MAX, 0);
        batch.clear();
        version += 1;
        {
            let _publish = tracing::info_span!(target: telemetry::PHASE_TARGET, "learner.publish").entered();
            publish(&mut client, &policy, version, env_steps, ppo_stats)?;
        }
        checkpoint(&policy, &opt, version, env_steps)?;
    }
    checkpoint(&policy, &opt, version, env_steps)?;
    tracing::info!(version, dropped_bad, dropped_stale, phases = %phases.fractions(), "stopping");
    if dropped_bad > 0 {
        tracing::warn!("{dropped_bad} bad chunks were dropped during the run");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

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
