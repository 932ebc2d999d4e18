//! The learner's synchronous core: the policy, its optimizer and version, the batch being
//! filled through the [`Intake`], and the PPO step that turns a full batch into the next
//! version. No I/O: the worker ([`crate::worker`]) feeds it chunks and publishes what it makes.

use crate::batcher::Returns;
use crate::intake::{Intake, Source};
use crate::ppo::{Batch, PpoConfig, update};
use anyhow::{Context, Result};
use candle_core::Device;
use std::path::Path;
use std::time::Instant;
use tpsp_policy::optim::{AdamW, AdamWConfig};
use tpsp_policy::{Policy, PolicyConfig, SnapshotMeta};
use tpsp_proto::chunk::Expectation;
use tpsp_proto::config::{LearnerSection, RunConfig};
use tpsp_proto::v1;
use tpsp_sim::rng::Rng;

/// `[learner]`'s PPO hyper-parameters.
pub fn ppo_config(l: &LearnerSection) -> PpoConfig {
    PpoConfig {
        epochs: l.epochs as usize,
        minibatch_size: l.minibatch_size as usize,
        clip: l.clip,
        vf_coef: l.vf_coef,
        ent_coef: l.ent_coef,
        max_grad_norm: l.max_grad_norm,
    }
}

/// `[learner]`'s return settings (GAE).
pub fn returns_config(l: &LearnerSection) -> Returns {
    Returns { gamma: l.gamma, lambda: l.gae_lambda, bootstrap_time_limit: l.bootstrap_time_limit }
}

/// AdamW over every variable of `policy`, at `[learner]`'s rate and weight decay.
pub fn optimizer(policy: &Policy, l: &LearnerSection) -> Result<AdamW> {
    let named: Vec<(String, candle_core::Var)> = policy
        .varmap()
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("the policy's variables are poisoned"))?
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    Ok(AdamW::new(named, AdamWConfig { lr: l.lr, weight_decay: l.weight_decay, ..Default::default() })?)
}

/// Where a learner starts.
#[derive(Debug)]
pub struct Start {
    pub policy: Policy,
    pub opt: AdamW,
    /// The version it publishes first.
    pub version: u64,
    pub env_steps: u64,
    /// The checkpoint it resumed from, if any.
    pub resumed_from: Option<u64>,
}

/// The learner's start from `ckpt_dir`: the latest checkpoint (policy and optimizer moments; it
/// publishes the version after it), or `learner.init_policy`'s weights at v1, or a fresh policy
/// from the run seed at v1.
pub fn start(cfg: &RunConfig, ckpt_dir: &Path, device: &Device) -> Result<Start> {
    let l = &cfg.learner;
    let layout = cfg.sim.obs;
    if let Some(v) = crate::checkpoint::latest(ckpt_dir) {
        let path = crate::checkpoint::policy_path(ckpt_dir, v);
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let (policy, meta) = Policy::from_snapshot(&bytes, &layout, device)?;
        let mut opt = optimizer(&policy, l)?;
        let st = candle_core::safetensors::load(crate::checkpoint::optim_path(ckpt_dir, v), device)?;
        opt.load_state(&st)?;
        tracing::info!(version = v, "resuming from checkpoint");
        return Ok(Start {
            policy,
            opt,
            version: meta.policy_version + 1,
            env_steps: meta.env_steps,
            resumed_from: Some(v),
        });
    }
    let policy = if l.init_policy.is_empty() {
        let pcfg = PolicyConfig {
            layout,
            hidden: l.hidden as usize,
            factored_actions: l.factored_actions,
            accel_head: l.accel_head.parse().map_err(|e| anyhow::anyhow!("learner.accel_head: {e}"))?,
            ..PolicyConfig::default()
        };
        let p = Policy::new(pcfg, cfg.run.seed, device)?;
        if l.steer_prior_rad > 0.0 {
            p.set_steer_prior(l.steer_prior_rad)?;
        }
        p
    } else {
        // A fresh run starting from another run's weights (e.g. a trained vanilla policy under
        // `learner.frozen` for the perturber's threat-finding check).
        let bytes = std::fs::read(&l.init_policy).with_context(|| format!("learner.init_policy {}", l.init_policy))?;
        let (p, meta) = Policy::from_snapshot(&bytes, &layout, device)
            .with_context(|| format!("learner.init_policy {}", l.init_policy))?;
        tracing::info!(from = %l.init_policy, from_version = meta.policy_version, "initial weights loaded");
        p
    };
    let opt = optimizer(&policy, l)?;
    Ok(Start { policy, opt, version: 1, env_steps: 0, resumed_from: None })
}

/// What one update made.
#[derive(Clone, Debug)]
pub struct Update {
    /// The new version.
    pub version: u64,
    /// Env steps behind it (the batch's included).
    pub env_steps: u64,
    /// Samples in the batch.
    pub samples: usize,
    /// Seconds the update took.
    pub seconds: f64,
    /// The PPO diagnostics (none for a frozen learner).
    pub ppo: Option<v1::PpoStats>,
    /// The oldest and newest policy versions of the batch's chunks.
    pub chunk_versions: (u64, u64),
}

/// The learner's state between chunks.
#[derive(Debug)]
pub struct Learner {
    pub policy: Policy,
    pub opt: AdamW,
    /// The version the policy is at (the last one published).
    pub version: u64,
    pub env_steps: u64,
    pub intake: Intake,
    section: LearnerSection,
    ppo: PpoConfig,
    budget: u64,
    rng: Rng,
    batch: Batch,
    device: Device,
    /// Stale and bad chunks already reported in an update's stats.
    reported: (u64, u64),
}

impl Learner {
    /// A learner at `start` for `cfg`'s run, taking chunks that meet `expect`.
    pub fn new(start: Start, cfg: &RunConfig, expect: Expectation, device: Device) -> Learner {
        let l = cfg.learner.clone();
        Learner {
            policy: start.policy,
            opt: start.opt,
            version: start.version,
            env_steps: start.env_steps,
            intake: Intake::new(expect, returns_config(&l), l.max_policy_lag),
            ppo: ppo_config(&l),
            budget: cfg.run.env_steps,
            rng: Rng::stream(cfg.run.seed, 0x1EA7),
            batch: Batch::default(),
            device,
            reported: (0, 0),
            section: l,
        }
    }

    /// Take a chunk's bytes (checked, and dropped when too old); the gate's error for a bad one.
    pub fn take(&mut self, bytes: &[u8], source: Source) -> Result<(), tpsp_proto::chunk::ChunkError> {
        self.intake.take(bytes, source, self.version, &mut self.batch)
    }

    /// Take a chunk the relay's handler has checked.
    pub fn take_checked(&mut self, c: &tpsp_proto::relay::CheckedChunk) {
        self.intake.take_checked(c, self.version, &mut self.batch);
    }

    /// Samples in the batch being filled.
    pub fn batch_len(&self) -> usize {
        self.batch.len()
    }

    /// Whether the batch holds `learner.batch_size` samples.
    pub fn is_full(&self) -> bool {
        self.batch.len() >= self.section.batch_size as usize
    }

    /// The policy's snapshot at its version.
    pub fn snapshot(&self) -> Result<Vec<u8>> {
        Ok(self.policy.to_snapshot(&self.meta())?)
    }

    /// The version and env steps a snapshot or checkpoint carries.
    pub fn meta(&self) -> SnapshotMeta {
        SnapshotMeta { policy_version: self.version, env_steps: self.env_steps }
    }

    /// Train on the batch and move to the next version: the learning rate annealed by the
    /// share of the budget left before the batch (`learner.anneal_lr`, never below 2%), one PPO
    /// update (none when `learner.frozen`), the batch's samples counted in env steps, the batch
    /// cleared for the next.
    pub fn update(&mut self) -> Result<Update> {
        let samples = self.batch.len();
        let t = Instant::now();
        if self.section.anneal_lr {
            let left = 1.0 - self.env_steps as f64 / self.budget.max(1) as f64;
            self.opt.cfg.lr = self.section.lr * left.clamp(0.02, 1.0);
        }
        self.env_steps += samples as u64;
        let mut ppo = None;
        if !self.section.frozen {
            let st = update(&self.policy, &mut self.opt, &self.batch, &self.ppo, &mut self.rng, &self.device)?;
            let (stale, bad) = (self.intake.dropped_stale(), self.intake.dropped_bad());
            ppo = Some(v1::PpoStats {
                policy_loss: st.policy_loss,
                value_loss: st.value_loss,
                entropy: st.entropy,
                approx_kl: st.approx_kl,
                clipfrac: st.clipfrac,
                explained_variance: st.explained_variance,
                grad_norm: st.grad_norm,
                lr: self.opt.cfg.lr,
                dropped_stale: stale - self.reported.0,
                dropped_bad: bad - self.reported.1,
                samples_per_s: (samples * self.ppo.epochs) as f64 / t.elapsed().as_secs_f64().max(1e-9),
            });
            self.reported = (stale, bad);
        }
        let chunk_versions = (self.intake.version_min, self.intake.version_max);
        self.intake.reset_versions();
        self.batch.clear();
        self.version += 1;
        Ok(Update {
            version: self.version,
            env_steps: self.env_steps,
            samples,
            seconds: t.elapsed().as_secs_f64(),
            ppo,
            chunk_versions,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tpsp_proto::chunk::{AlignedBuf, ChunkLayout, ChunkMeta, ChunkWriter};

    const RUN: u64 = 7;

    fn cfg() -> RunConfig {
        let mut cfg = RunConfig::default();
        cfg.learner.batch_size = 32;
        cfg.learner.minibatch_size = 16;
        cfg.learner.epochs = 2;
        cfg.learner.max_policy_lag = 1;
        cfg.run.env_steps = 128;
        cfg
    }

    /// A chunk of 2 envs × 8 steps collected with policy `version` (zero observations, action 0,
    /// reward +1 in env 0 and −1 in env 1).
    fn chunk(cfg: &RunConfig, version: u64) -> AlignedBuf {
        chunk_of(cfg, RUN, version)
    }

    fn chunk_of(cfg: &RunConfig, run_id_hash: u64, version: u64) -> AlignedBuf {
        let layout = ChunkLayout::new(2, 8, cfg.sim.obs.dim()).unwrap();
        let mut buf = AlignedBuf::zeroed(layout.total_bytes());
        let meta = ChunkMeta { run_id_hash, actor_id: 1, policy_version: version, seq_no: 0 };
        let mut w = ChunkWriter::new(buf.as_bytes_mut(), layout, &meta).unwrap();
        // Env 0 is paid each step, env 1 charged: advantages that differ, so PPO has a gradient
        // (all-zero data gives none: zero advantages, and a value head that already predicts 0).
        for t in 0..8 {
            w.reward_row_mut(t).copy_from_slice(&[1.0, -1.0]);
        }
        w.finish();
        buf
    }

    fn learner(cfg: &RunConfig) -> Learner {
        let dir = std::env::temp_dir().join(format!("tpsp-learn-none-{}", std::process::id()));
        let start = start(cfg, &dir, &Device::Cpu).unwrap();
        let expect = Expectation { run_id_hash: RUN, obs_dim: cfg.sim.obs.dim() as u32 };
        Learner::new(start, cfg, expect, Device::Cpu)
    }

    fn weights(l: &Learner) -> Vec<f32> {
        let data = l.policy.varmap().data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        names.iter().flat_map(|n| data[*n].as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect()
    }

    #[test]
    fn a_full_batch_becomes_the_next_version_with_its_env_steps() {
        let cfg = cfg();
        let mut l = learner(&cfg);
        assert_eq!((l.version, l.env_steps, l.batch_len()), (1, 0, 0));
        l.take(chunk(&cfg, 1).as_bytes(), Source::Shm).unwrap();
        assert!(!l.is_full(), "16 of 32 samples");
        l.take(chunk(&cfg, 1).as_bytes(), Source::Relay).unwrap();
        assert!(l.is_full());
        let before = weights(&l);
        let u = l.update().unwrap();
        assert_eq!((u.version, u.env_steps, u.samples, u.chunk_versions), (2, 32, 32, (1, 1)));
        assert_eq!((l.version, l.env_steps, l.batch_len()), (2, 32, 0), "the batch is cleared");
        let ppo = u.ppo.expect("a learner that is not frozen trains");
        assert!(ppo.policy_loss.is_finite() && ppo.value_loss.is_finite() && ppo.entropy > 0.0, "{ppo:?}");
        assert_ne!(before, weights(&l), "PPO moved the weights");
        // The snapshot carries the new version.
        let (_, meta) = Policy::from_snapshot(&l.snapshot().unwrap(), &cfg.sim.obs, &Device::Cpu).unwrap();
        assert_eq!((meta.policy_version, meta.env_steps), (2, 32));
    }

    #[test]
    fn dropped_chunks_are_reported_once_in_the_next_update() {
        let cfg = cfg();
        let mut l = learner(&cfg);
        l.version = 5;
        // Lag 1 at v5: a v3 chunk is stale; another run's chunk is bad.
        l.take(chunk(&cfg, 3).as_bytes(), Source::Shm).unwrap();
        assert!(l.take(chunk_of(&cfg, RUN + 1, 5).as_bytes(), Source::Relay).is_err());
        l.take(chunk(&cfg, 4).as_bytes(), Source::Shm).unwrap();
        l.take(chunk(&cfg, 5).as_bytes(), Source::Shm).unwrap();
        let ppo = l.update().unwrap().ppo.unwrap();
        assert_eq!(ppo.dropped_stale, 1);
        assert_eq!(ppo.dropped_bad, 1);
        l.take(chunk(&cfg, 6).as_bytes(), Source::Shm).unwrap();
        l.take(chunk(&cfg, 6).as_bytes(), Source::Shm).unwrap();
        let ppo = l.update().unwrap().ppo.unwrap();
        assert_eq!((ppo.dropped_stale, ppo.dropped_bad), (0, 0), "counted in the update after they happened only");
    }

    #[test]
    fn the_rate_anneals_with_the_budget_left_before_the_batch() {
        let mut cfg = cfg();
        cfg.learner.anneal_lr = true;
        cfg.learner.lr = 1e-3;
        let mut l = learner(&cfg);
        let mut lrs = Vec::new();
        for v in 1..=4u64 {
            l.take(chunk(&cfg, v).as_bytes(), Source::Shm).unwrap();
            l.take(chunk(&cfg, v).as_bytes(), Source::Shm).unwrap();
            lrs.push(l.update().unwrap().ppo.unwrap().lr);
        }
        // 128 steps of budget, 32 a batch: 0, 32, 64 and 96 spent before each.
        for (got, want) in lrs.iter().zip([1e-3, 0.75e-3, 0.5e-3, 0.25e-3]) {
            assert!((got - want).abs() < 1e-12, "{lrs:?}");
        }
    }

    #[test]
    fn a_frozen_learner_counts_versions_and_keeps_its_weights() {
        let mut cfg = cfg();
        cfg.learner.frozen = true;
        let mut l = learner(&cfg);
        let before = weights(&l);
        l.take(chunk(&cfg, 1).as_bytes(), Source::Shm).unwrap();
        l.take(chunk(&cfg, 1).as_bytes(), Source::Shm).unwrap();
        let u = l.update().unwrap();
        assert!(u.ppo.is_none());
        assert_eq!((u.version, u.env_steps), (2, 32));
        assert_eq!(before, weights(&l));
    }

    #[test]
    fn a_learner_resumes_from_its_checkpoint_with_the_next_version() {
        let cfg = cfg();
        let dir = std::env::temp_dir().join(format!("tpsp-learn-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut l = learner(&cfg);
        l.take(chunk(&cfg, 1).as_bytes(), Source::Shm).unwrap();
        l.take(chunk(&cfg, 1).as_bytes(), Source::Shm).unwrap();
        l.update().unwrap();
        crate::checkpoint::save(&dir, &l.policy, &l.opt, &l.meta(), 10).unwrap();
        let s = start(&cfg, &dir, &Device::Cpu).unwrap();
        assert_eq!((s.version, s.env_steps, s.resumed_from), (3, 32, Some(2)));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
