//! Rollout collection: fill one trajectory chunk (T steps of E envs) from a [`VecEnv`] with
//! batched inference by the frozen policy π_θ̄. Observation, action, log-prob and value go into
//! the chunk row of step t before the env steps; reward, done and truncated after; a time-limit
//! end also records V(s_final) for the learner's bootstrap.
//!
//! **Paired rollouts** (ARCHITECTURE §1, step 5). An episode planned with a [`PairPlan`] also
//! runs the *original* scene (as drawn, without the new z) in shadow env `e` of a second
//! `VecEnv`, whose steps never reach the chunk. Both rollouts have the same seed: every env has
//! its own action stream `Rng::new(seed)`, restarted at each episode, so the two draw identical
//! uniforms. They step in lockstep under the same policy (a policy swap between chunks hits
//! both at the same step), and shadow row `e` sits at the same batch position as training row
//! `e` in a forward of the same shape, so with z = 0 the two are bit-identical. When both have
//! ended, their c_t series become a [`ThreatPair`].

use tpsp_policy::Policy;
use tpsp_proto::chunk::ChunkWriter;
use tpsp_proto::telemetry::PHASE_TARGET;
use tpsp_sim::perturb::EpisodeInit;
use tpsp_sim::rng::Rng;
use tpsp_sim::vec_env::{EpisodeStart, FinishedEpisode, VecEnv};

/// What an episode needs beyond its start to run a paired original rollout.
#[derive(Clone, Debug)]
pub struct PairPlan {
    /// The perturber's id of z.
    pub perturbation_id: u64,
    /// The original: the scene as drawn (its stored z from B, if any, without the new one).
    pub original: EpisodeInit,
}

/// An episode to start: the (perturbed) start and, on update iterations, its pairing.
#[derive(Clone, Debug)]
pub struct Planned {
    pub start: EpisodeStart,
    pub pair: Option<PairPlan>,
}

impl Planned {
    pub fn unpaired(start: EpisodeStart) -> Planned {
        Planned { start, pair: None }
    }
}

/// Both threat series of one paired episode.
#[derive(Clone, Debug, PartialEq)]
pub struct ThreatPair {
    pub perturbation_id: u64,
    pub c_per: Vec<f32>,
    pub c_org: Vec<f32>,
    /// The perturbed ego start had to be shrunk or dropped.
    pub infeasible: bool,
}

#[derive(Clone, Debug)]
struct Pending {
    perturbation_id: u64,
    infeasible: bool,
    c_per: Option<Vec<f32>>,
    c_org: Option<Vec<f32>>,
}

/// Counters of the pairing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PairCounts {
    /// Paired episodes started.
    pub started: u64,
    /// Pairs asked for whose shadow env was still busy with an earlier pair: run unpaired.
    pub skipped: u64,
    /// Shadow (original) env steps.
    pub shadow_steps: u64,
}

type PlannedSlot = Option<(u64, Option<PairPlan>, bool)>;

/// Note env `e`'s plan (launched after the step) and return its start; paired episodes record
/// their threat series.
fn record(planned: &mut [PlannedSlot], e: usize, p: Planned) -> EpisodeStart {
    let mut start = p.start;
    start.track_threat = p.pair.is_some();
    let infeasible = start.init.adjustment.halvings > 0 || start.init.adjustment.dropped;
    planned[e] = Some((start.seed, p.pair, infeasible));
    start
}

/// Reused per-step buffers, per-env action streams and the shadow envs.
#[derive(Debug, Default)]
pub struct Collector {
    actions: Vec<u16>,
    logp: Vec<f32>,
    values: Vec<f32>,
    trunc_obs: Vec<f32>,
    trunc_idx: Vec<usize>,
    trunc_values: Vec<f32>,
    scratch_actions: Vec<u16>,
    scratch_logp: Vec<f32>,
    /// One action stream per env, restarted from the episode seed at every episode start.
    rngs: Vec<Rng>,
    uniforms: Vec<f32>,
    /// Episodes started by the hook and not yet launched (rng seeded, shadow started).
    planned: Vec<PlannedSlot>,
    shadow: Option<VecEnv>,
    shadow_rngs: Vec<Rng>,
    shadow_uniforms: Vec<f32>,
    shadow_actions: Vec<u16>,
    shadow_logp: Vec<f32>,
    shadow_values: Vec<f32>,
    pending: Vec<Option<Pending>>,
    ended: Vec<usize>,
    /// Finished pairs, drained by the caller.
    pub pairs: Vec<ThreatPair>,
    pub pair_counts: PairCounts,
}

impl Collector {
    /// The hook for `VecEnv::new`: records the plan of env `e` (launched by the first `fill`)
    /// and returns its start.
    pub fn plan(&mut self, e: usize, p: Planned) -> EpisodeStart {
        if self.planned.len() <= e {
            self.planned.resize(e + 1, None);
        }
        record(&mut self.planned, e, p)
    }

    /// Seed env `e`'s action stream and start its shadow original, if planned.
    fn launch(&mut self, e: usize, venv: &VecEnv) {
        let Some((seed, pair, infeasible)) = self.planned.get_mut(e).and_then(Option::take) else { return };
        self.rngs[e] = Rng::new(seed);
        let Some(pair) = pair else { return };
        let shadow = self.shadow.get_or_insert_with(|| {
            let cfg = *venv.config();
            let init = pair.original.clone();
            let mut s =
                VecEnv::new(cfg, venv.num_envs(), venv.agents_per_env(), 1, |_| EpisodeStart::new(init.clone(), 0))
                    .expect("the shadow envs take the training envs' validated config");
            for j in 0..venv.num_envs() {
                s.park(j);
            }
            // Both series of a pair are scored with the same weights.
            s.set_threat_config(venv.threat_config());
            s
        });
        if shadow.is_active(e) || self.pending[e].is_some() {
            self.pair_counts.skipped += 1;
            return;
        }
        shadow.start_env(e, &EpisodeStart { init: pair.original, seed, track_threat: true });
        self.shadow_rngs[e] = Rng::new(seed);
        self.pending[e] = Some(Pending { perturbation_id: pair.perturbation_id, infeasible, c_per: None, c_org: None });
        self.pair_counts.started += 1;
    }

    fn complete(&mut self, e: usize) {
        if let Some(p) = &self.pending[e]
            && p.c_per.is_some()
            && p.c_org.is_some()
            && let Some(p) = self.pending[e].take()
        {
            self.pairs.push(ThreatPair {
                perturbation_id: p.perturbation_id,
                c_per: p.c_per.unwrap_or_default(),
                c_org: p.c_org.unwrap_or_default(),
                infeasible: p.infeasible,
            });
        }
    }

    /// Fill `w` with `num_steps` steps; finished episodes go to `finished`, finished pairs to
    /// [`Collector::pairs`]. `hook(e)` plans env `e`'s next episode.
    #[allow(clippy::too_many_arguments)]
    pub fn fill(
        &mut self,
        venv: &mut VecEnv,
        policy: &Policy,
        w: &mut ChunkWriter<'_>,
        num_steps: usize,
        mut hook: impl FnMut(usize) -> Planned + Send,
        finished: &mut Vec<FinishedEpisode>,
    ) -> anyhow::Result<()> {
        let e_n = venv.num_envs();
        let d = venv.obs_dim();
        self.actions.resize(e_n, 0);
        self.logp.resize(e_n, 0.0);
        self.values.resize(e_n, 0.0);
        self.uniforms.resize(e_n, 0.0);
        self.rngs.resize_with(e_n, || Rng::new(0));
        self.planned.resize(e_n, None);
        self.pending.resize(e_n, None);
        self.shadow_rngs.resize_with(e_n, || Rng::new(0));
        self.shadow_uniforms.resize(e_n, 0.0);
        self.shadow_actions.resize(e_n, 0);
        self.shadow_logp.resize(e_n, 0.0);
        self.shadow_values.resize(e_n, 0.0);
        for e in 0..e_n {
            self.launch(e, venv);
        }
        for t in 0..num_steps {
            let inference = tracing::info_span!(target: PHASE_TARGET, "actor.inference").entered();
            for (u, r) in self.uniforms.iter_mut().zip(&mut self.rngs) {
                *u = r.f32();
            }
            policy.act_uniform(&venv.obs, e_n, &self.uniforms, &mut self.actions, &mut self.logp, &mut self.values)?;
            let shadow_live = self.shadow.as_ref().is_some_and(|s| (0..e_n).any(|j| s.is_active(j)));
            if shadow_live && let Some(shadow) = self.shadow.as_ref() {
                for j in 0..e_n {
                    self.shadow_uniforms[j] = if shadow.is_active(j) { self.shadow_rngs[j].f32() } else { 0.0 };
                }
                policy.act_uniform(
                    &shadow.obs,
                    e_n,
                    &self.shadow_uniforms,
                    &mut self.shadow_actions,
                    &mut self.shadow_logp,
                    &mut self.shadow_values,
                )?;
            }
            drop(inference);
            w.obs_row_mut(t).copy_from_slice(&venv.obs);
            w.actions_row_mut(t).copy_from_slice(&self.actions);
            w.logp_row_mut(t).copy_from_slice(&self.logp);
            w.value_row_mut(t).copy_from_slice(&self.values);
            let sim = tracing::info_span!(target: PHASE_TARGET, "actor.sim").entered();
            {
                let planned = &mut self.planned;
                venv.step(&self.actions, |e| record(planned, e, hook(e)));
            }
            // The shadow originals: ended ones are parked and their series kept.
            if shadow_live && let Some(shadow) = self.shadow.as_mut() {
                self.pair_counts.shadow_steps += (0..e_n).filter(|&j| shadow.is_active(j)).count() as u64;
                shadow.step_with(&self.shadow_actions, |_| None);
                self.ended.clear();
                for f in &shadow.finished {
                    if let Some(p) = self.pending[f.env_idx].as_mut() {
                        p.c_org = Some(shadow.finished_threat(f.env_idx).to_vec());
                    }
                    self.ended.push(f.env_idx);
                }
                for j in 0..self.ended.len() {
                    self.complete(self.ended[j]);
                }
            }
            for f in &venv.finished {
                if let Some(p) = self.pending[f.env_idx].as_mut()
                    && p.c_per.is_none()
                {
                    p.c_per = Some(venv.finished_threat(f.env_idx).to_vec());
                }
            }
            for j in 0..venv.finished.len() {
                let e = venv.finished[j].env_idx;
                self.complete(e);
                self.launch(e, venv);
            }
            drop(sim);
            w.reward_row_mut(t).copy_from_slice(&venv.rewards);
            w.done_row_mut(t).copy_from_slice(&venv.terminated);
            w.truncated_row_mut(t).copy_from_slice(&venv.truncated);
            // V(s_final) of time-limit ends, batched.
            self.trunc_idx.clear();
            self.trunc_obs.clear();
            for (e, &tr) in venv.truncated.iter().enumerate() {
                if tr != 0 {
                    self.trunc_idx.push(e);
                    self.trunc_obs.extend_from_slice(&venv.final_obs[e * d..(e + 1) * d]);
                }
            }
            let tv = w.trunc_value_row_mut(t);
            tv.fill(0.0);
            if !self.trunc_idx.is_empty() {
                let _inference = tracing::info_span!(target: PHASE_TARGET, "actor.inference").entered();
                let k = self.trunc_idx.len();
                self.trunc_values.resize(k, 0.0);
                self.scratch_actions.resize(k, 0);
                self.scratch_logp.resize(k, 0.0);
                policy.act(
                    &self.trunc_obs,
                    k,
                    &mut Rng::new(0),
                    &mut self.scratch_actions,
                    &mut self.scratch_logp,
                    &mut self.trunc_values,
                )?;
                for (j, &e) in self.trunc_idx.iter().enumerate() {
                    tv[e] = self.trunc_values[j];
                }
            }
            finished.extend_from_slice(&venv.finished);
        }
        // Bootstrap row T.
        {
            let _inference = tracing::info_span!(target: PHASE_TARGET, "actor.inference").entered();
            policy.act(&venv.obs, e_n, &mut Rng::new(0), &mut self.actions, &mut self.logp, &mut self.values)?;
        }
        w.obs_row_mut(num_steps).copy_from_slice(&venv.obs);
        w.value_row_mut(num_steps).copy_from_slice(&self.values);
        Ok(())
    }
}
