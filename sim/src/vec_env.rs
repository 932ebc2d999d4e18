//! `VecEnv`: E worlds stepped together on an owned rayon pool (ARCHITECTURE §4).
//!
//! Observations go into a caller-visible buffer `[E][A][D]` (A agent slots per env, 1 under
//! `control = "sdc"`), actions come from a caller buffer `[E][A]`. When an episode ends the
//! env auto-resets through the caller's hook, which supplies the next (scene, perturbation,
//! seed); the finished episode's summary is kept in [`VecEnv::finished`]. Stepping allocates
//! nothing after warm-up and gives bit-identical results on any number of threads.

use crate::config::SimConfig;
use crate::perturb::EpisodeInit;
use crate::threat::{ThreatConfig, step_threat};
use crate::world::{ObsScratch, World, write_obs};

/// What the hook returns for an env that needs a new episode.
#[derive(Clone, Debug)]
pub struct EpisodeStart {
    pub init: EpisodeInit,
    /// Seed of the episode's random streams (action sampling in the actor).
    pub seed: u64,
    /// Record the ego's step threat c_t (t = 0..T) of this episode (paired rollouts); read it
    /// back with [`VecEnv::finished_threat`] once the episode ended.
    pub track_threat: bool,
}

impl EpisodeStart {
    /// An episode without threat tracking.
    pub fn new(init: EpisodeInit, seed: u64) -> EpisodeStart {
        EpisodeStart { init, seed, track_threat: false }
    }
}

/// Summary of an episode that ended at the last step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FinishedEpisode {
    pub env_idx: usize,
    pub seed: u64,
    /// Return of the ego (agent 0).
    pub ego_return: f32,
    pub length: u32,
    pub collided: bool,
    pub off_road: bool,
    pub goal: bool,
    pub truncated: bool,
    /// Safety metrics of the ego's episode, when the VecEnv tracks them.
    pub metrics: Option<crate::metrics::EpisodeMetrics>,
}

mod par;

/// A run of consecutive envs and their rows of every per-step buffer.
struct Run<'a> {
    /// Index of the run's first env.
    first: usize,
    slots: &'a mut [Slot],
    obs: &'a mut [f32],
    final_obs: &'a mut [f32],
    rewards: &'a mut [f32],
    dones: &'a mut [u8],
    actions: &'a [u16],
    ended: &'a mut [u8],
    terminated: &'a mut [u8],
    truncated: &'a mut [u8],
    stepped: &'a mut [u32],
    pending: &'a mut [Option<EpisodeStart>],
}

/// Runs of consecutive envs per thread in a parallel step (for balance; each run steps its
/// envs in order, touching the next one's data ahead), at most [`par::MAX_RUNS`] in all.
const RUNS_PER_THREAD: usize = 16;

/// About how many envs' data a core's cache still holds from the last step. The run order
/// turns around each step ([`par::Serpentine`]), so a thread first steps the envs it stepped
/// last, whose data is still cached; it touches ahead ([`Slot::touch`]) only once past about
/// this many, where the data has been evicted. Measured here (2 MiB of L2 a core, default
/// observation): touching ahead for only a thread's last quarter of 128 envs was 1.03–1.05×
/// faster than touching for all of them, which in turn was 1.03× faster than for none; the
/// other presets and one thread were no slower.
const CACHED_ENVS_PER_THREAD: usize = 96;

/// One env slot: the world, scratch and per-episode bookkeeping.
#[derive(Debug)]
struct Slot {
    world: World,
    scratch: ObsScratch,
    seed: u64,
    collided: bool,
    off_road: bool,
    goal: bool,
    ended: bool,
    /// Observation slots known to hold zeros.
    zeroed: Vec<bool>,
    /// Per-episode safety metrics of the ego (when enabled).
    metrics: Option<crate::metrics::MetricsTracker>,
    /// A parked slot is not stepped (its obs rows stay as they are).
    active: bool,
    /// c_t of the running episode (when `tracking_threat`) and of the last ended one.
    tracking_threat: bool,
    threat_cfg: ThreatConfig,
    threat: Vec<f32>,
    last_threat: Vec<f32>,
    /// The summary of the episode that ended at this step, until it is collected.
    summary: Option<FinishedEpisode>,
}

/// Room reserved for threat series: T + 1 = 81 states of an 80-step episode, with slack.
const THREAT_SERIES_CAPACITY: usize = 128;

impl Slot {
    fn new(cfg: &SimConfig, s: &EpisodeStart) -> Slot {
        let mut slot = Slot {
            world: World::new(*cfg, &s.init),
            scratch: ObsScratch::default(),
            seed: s.seed,
            collided: false,
            off_road: false,
            goal: false,
            ended: false,
            zeroed: Vec::new(),
            metrics: None,
            active: true,
            tracking_threat: false,
            threat_cfg: ThreatConfig::default(),
            threat: Vec::new(),
            last_threat: Vec::new(),
            summary: None,
        };
        slot.arm_threat(s.track_threat);
        slot
    }

    fn arm_threat(&mut self, on: bool) {
        self.tracking_threat = on;
        self.threat.clear();
        if on {
            if self.threat.capacity() < THREAT_SERIES_CAPACITY {
                self.threat.reserve(THREAT_SERIES_CAPACITY);
                self.last_threat.reserve(THREAT_SERIES_CAPACITY);
            }
            self.threat.push(step_threat(&self.world, &self.threat_cfg).c_t);
        }
    }

    /// Sum up the episode that ended at this step as env `env_idx` (into `summary`), keep its
    /// threat series and re-arm the metrics (`tracking`). Returns whether it was truncated.
    fn finish_episode(&mut self, env_idx: usize, tracking: bool) -> bool {
        if self.tracking_threat {
            std::mem::swap(&mut self.threat, &mut self.last_threat);
            self.threat.clear();
        } else {
            self.last_threat.clear();
        }
        let w = &self.world;
        let truncated = w.truncated();
        self.summary = Some(FinishedEpisode {
            env_idx,
            seed: self.seed,
            ego_return: w.episode_return[0],
            length: w.step_idx as u32,
            collided: self.collided,
            off_road: self.off_road,
            goal: self.goal,
            truncated,
            metrics: self.metrics.take().map(|m| m.finish(w)),
        });
        if self.metrics.is_none() && tracking {
            // Re-armed by `start`.
            self.metrics = Some(crate::metrics::MetricsTracker::new(w));
        }
        truncated
    }

    fn start(&mut self, s: &EpisodeStart) {
        let scene = &s.init.scene;
        self.scratch.reserve(scene.objects.num_objects, scene.map.segments.len());
        self.scratch.invalidate();
        self.world.reset(&s.init);
        if self.metrics.is_some() {
            self.metrics = Some(crate::metrics::MetricsTracker::new(&self.world));
        }
        self.seed = s.seed;
        self.collided = false;
        self.off_road = false;
        self.goal = false;
        self.ended = false;
        self.active = true;
        self.arm_threat(s.track_threat);
    }

    /// Load what stepping this env reads first, so that the misses overlap with the previous
    /// env's work (see [`World::touch_next_step`]). Not the observation rows: they are written
    /// front to back, which the hardware prefetcher follows (touching them too measured 4%
    /// slower on huge pages).
    fn touch(&self) -> u32 {
        if !self.active {
            return 0;
        }
        let w = &self.world;
        w.touch_next_step() ^ self.scratch.touch(&w.done)
    }

    fn step_and_observe(
        &mut self,
        actions: &[u16],
        obs: &mut [f32],
        rewards: &mut [f32],
        dones: &mut [u8],
        cfg: &SimConfig,
    ) {
        if !self.active {
            return;
        }
        let w = &mut self.world;
        w.step(actions);
        if let Some(m) = self.metrics.as_mut() {
            m.observe(w);
        }
        if self.tracking_threat {
            self.threat.push(step_threat(w, &self.threat_cfg).c_t);
        }
        let e = w.events[0];
        self.collided |= e.collided_with.is_some();
        self.off_road |= e.off_road;
        self.goal |= e.goal;
        self.ended = w.is_over();
        let na = w.num_agents().min(rewards.len());
        for a in 0..rewards.len() {
            (rewards[a], dones[a]) = if a < na { (w.reward[a], w.done[a] as u8) } else { (0.0, 1) };
        }
        self.observe(obs, cfg);
    }

    /// Write the observation of every live agent; done agents and empty slots get zeros
    /// (written once, then left as they are).
    fn observe(&mut self, obs: &mut [f32], cfg: &SimConfig) {
        let d = cfg.obs.dim();
        let w = &self.world;
        let na = w.num_agents();
        let slots = obs.len() / d;
        if self.zeroed.len() < slots {
            self.zeroed.resize(slots, false);
        }
        for a in 0..slots {
            let out = &mut obs[a * d..(a + 1) * d];
            if a < na && !w.done[a] {
                write_obs(w, a, &cfg.obs, out, &mut self.scratch);
                self.zeroed[a] = false;
            } else if !self.zeroed[a] {
                out.fill(0.0);
                self.zeroed[a] = true;
            }
        }
    }
}

/// E worlds stepped together.
#[derive(Debug)]
pub struct VecEnv {
    cfg: SimConfig,
    slots: Vec<Slot>,
    agents_per_env: usize,
    pool: Option<rayon::ThreadPool>,
    /// Step envs in parallel (on `pool`, or on the current pool inside [`VecEnv::in_pool`]).
    parallel: bool,
    /// Episode metrics are tracked.
    tracking: bool,
    /// Observations `[E][A][D]` after the last step (of the new episode where one reset).
    pub obs: Vec<f32>,
    /// Rewards `[E][A]` of the last step.
    pub rewards: Vec<f32>,
    /// Agent done flags `[E][A]` of the last step (1 = terminated or absent slot).
    pub agent_dones: Vec<u8>,
    /// Env-level flags `[E]`: the episode ended at the last step by termination / time limit.
    pub terminated: Vec<u8>,
    pub truncated: Vec<u8>,
    /// Episodes that ended at the last step.
    pub finished: Vec<FinishedEpisode>,
    /// `[E][A][D]`: for envs with `truncated[e] == 1`, the observation of the episode's final
    /// state (the value bootstrap at a time-limit end; `obs` already holds the next episode's
    /// first observation). Stale elsewhere.
    pub final_obs: Vec<f32>,
    /// `[E]`: the env's episode ended at the last step (set by the parallel step).
    ended: Vec<u8>,
    /// `[E]`: controlled agents stepped at the last step.
    stepped: Vec<u32>,
    /// `[E]`: the next episode of each ended env, from the hook, until it is started.
    pending: Vec<Option<EpisodeStart>>,
    /// The order of the next parallel step's runs.
    order: par::Serpentine,
}

/// A VecEnv construction error.
#[derive(Debug, thiserror::Error)]
pub enum VecEnvError {
    #[error("num_envs must be ≥ 1")]
    NoEnvs,
    #[error("agents_per_env must be ≥ 1")]
    NoAgents,
    #[error("cannot build the rayon pool: {0}")]
    Pool(#[from] rayon::ThreadPoolBuildError),
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
}

impl VecEnv {
    /// Build E envs, each started by `hook(env_idx)`. `threads == 1` steps inline with no pool.
    pub fn new(
        cfg: SimConfig,
        num_envs: usize,
        agents_per_env: usize,
        threads: usize,
        mut hook: impl FnMut(usize) -> EpisodeStart,
    ) -> Result<VecEnv, VecEnvError> {
        cfg.validate()?;
        if num_envs == 0 {
            return Err(VecEnvError::NoEnvs);
        }
        if agents_per_env == 0 {
            return Err(VecEnvError::NoAgents);
        }
        let pool = if threads > 1 {
            Some(rayon::ThreadPoolBuilder::new().num_threads(threads).thread_name(|i| format!("sim-{i}")).build()?)
        } else {
            None
        };
        let slots = (0..num_envs).map(|e| Slot::new(&cfg, &hook(e))).collect();
        let d = cfg.obs.dim();
        let n = num_envs * agents_per_env;
        let mut v = VecEnv {
            cfg,
            slots,
            agents_per_env,
            parallel: pool.is_some(),
            tracking: false,
            pool,
            obs: vec![0.0; n * d],
            rewards: vec![0.0; n],
            agent_dones: vec![0; n],
            terminated: vec![0; num_envs],
            truncated: vec![0; num_envs],
            finished: Vec::with_capacity(num_envs),
            final_obs: vec![0.0; n * d],
            ended: vec![0; num_envs],
            stepped: vec![0; num_envs],
            pending: (0..num_envs).map(|_| None).collect(),
            order: par::Serpentine::default(),
        };
        for (slot, obs) in v.slots.iter_mut().zip(v.obs.chunks_mut(agents_per_env * d)) {
            slot.observe(obs, &cfg);
        }
        Ok(v)
    }

    pub fn num_envs(&self) -> usize {
        self.slots.len()
    }
    pub fn agents_per_env(&self) -> usize {
        self.agents_per_env
    }
    pub fn obs_dim(&self) -> usize {
        self.cfg.obs.dim()
    }
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }
    pub fn world(&self, env_idx: usize) -> &World {
        &self.slots[env_idx].world
    }
    pub fn seed(&self, env_idx: usize) -> u64 {
        self.slots[env_idx].seed
    }
    /// Controlled agents stepped at the last step, over all envs (the agent-steps it made).
    pub fn last_agent_steps(&self) -> u64 {
        self.stepped.iter().map(|&n| n as u64).sum()
    }

    /// Controlled agents currently stepped in env `e` (for agent-steps counts).
    pub fn active_agents(&self, env_idx: usize) -> usize {
        self.slots[env_idx].world.live_agents(self.agents_per_env)
    }

    /// Reserve room in every env for scenes of up to `num_objects` objects and `num_segments`
    /// road segments, so that auto-resets never allocate.
    pub fn reserve(&mut self, num_objects: usize, num_segments: usize) {
        for s in &mut self.slots {
            s.world.reserve(num_objects);
            s.scratch.reserve(num_objects, num_segments);
            s.scratch.reserve_agents(self.agents_per_env);
        }
    }

    /// Track NC/DAC/TTC/EP/km of every episode from now on (reported in
    /// [`FinishedEpisode::metrics`]); costs a little per step.
    pub fn track_metrics(&mut self) {
        for s in &mut self.slots {
            if s.metrics.is_none() {
                s.metrics = Some(crate::metrics::MetricsTracker::new(&s.world));
            }
        }
        self.tracking = true;
    }

    /// Run `f` on this env's pool (inline when single-threaded). Stepping from inside avoids
    /// the pool's job injection, which allocates now and then.
    pub fn in_pool<R: Send>(&mut self, f: impl FnOnce(&mut VecEnv) -> R + Send) -> R {
        match self.pool.take() {
            Some(pool) => {
                // While inside, `pool` is None and `parallel` stays set, so `step` runs its
                // parallel loop directly on the current (this) pool.
                let r = pool.install(|| f(self));
                self.pool = Some(pool);
                r
            }
            None => f(self),
        }
    }

    /// The threat weights used for tracked episodes from now on (default: ARCHITECTURE §5).
    pub fn set_threat_config(&mut self, cfg: ThreatConfig) {
        for s in &mut self.slots {
            s.threat_cfg = cfg;
            // An episode that has not stepped yet gets its c_0 under the new weights.
            if s.tracking_threat && s.threat.len() == 1 {
                s.threat[0] = step_threat(&s.world, &cfg).c_t;
            }
        }
    }

    /// The threat weights of tracked episodes.
    pub fn threat_config(&self) -> ThreatConfig {
        self.slots.first().map_or_else(ThreatConfig::default, |s| s.threat_cfg)
    }

    /// Is env `e` running an episode (not parked)?
    pub fn is_active(&self, env_idx: usize) -> bool {
        self.slots[env_idx].active
    }

    /// Start env `e` on a new episode now (typically a parked one), writing its observation.
    pub fn start_env(&mut self, env_idx: usize, start: &EpisodeStart) {
        let (a, d, cfg) = (self.agents_per_env, self.cfg.obs.dim(), self.cfg);
        let slot = &mut self.slots[env_idx];
        if self.tracking && slot.metrics.is_none() {
            slot.metrics = Some(crate::metrics::MetricsTracker::new(&slot.world));
        }
        slot.start(start);
        slot.observe(&mut self.obs[env_idx * a * d..(env_idx + 1) * a * d], &cfg);
    }

    /// Park env `e` now: it is not stepped until [`VecEnv::start_env`]; its episode is dropped
    /// without a summary.
    pub fn park(&mut self, env_idx: usize) {
        let slot = &mut self.slots[env_idx];
        slot.active = false;
        slot.tracking_threat = false;
        slot.threat.clear();
    }

    /// c_t (t = 0..T) of the episode of env `e` that ended at the last step, if it was started
    /// with `track_threat`; empty otherwise. Valid until env `e`'s next episode ends.
    pub fn finished_threat(&self, env_idx: usize) -> &[f32] {
        &self.slots[env_idx].last_threat
    }

    /// Step every env with `actions` (`[E][A]`), auto-resetting ended episodes via `hook`.
    pub fn step(&mut self, actions: &[u16], mut hook: impl FnMut(usize) -> EpisodeStart + Send) {
        self.step_with(actions, |e| Some(hook(e)))
    }

    /// Like [`VecEnv::step`], but `hook` may return `None`: the ended env is then parked (not
    /// stepped, observations left as they are) until [`VecEnv::start_env`].
    ///
    /// In parallel (see [`par::two_phase`]): each run of envs is stepped and its ended episodes
    /// summed up; then, on this thread and in env order (so deterministic whatever the thread
    /// count), the summaries are collected and the hook is asked for each next episode; then
    /// the new episodes start (a reset and a first observation each). The hook is called
    /// inside that parallel step (on a thread of the VecEnv's own pool where it has one),
    /// hence `Send`. While it runs, the pool's other threads wait for it, spinning at first and
    /// then sleeping between checks; so it must not use or wait on that rayon pool itself.
    pub fn step_with(&mut self, actions: &[u16], mut hook: impl FnMut(usize) -> Option<EpisodeStart> + Send) {
        let a = self.agents_per_env;
        let d = self.cfg.obs.dim();
        assert_eq!(actions.len(), self.slots.len() * a, "actions must be [num_envs][agents_per_env]");
        let (cfg, tracking) = (self.cfg, self.tracking);
        let threads = match (&self.pool, self.parallel) {
            (Some(pool), _) => pool.current_num_threads(),
            (None, true) => rayon::current_num_threads(),
            (None, false) => 1,
        };
        let num_runs = (threads * RUNS_PER_THREAD).min(par::MAX_RUNS);
        let run = self.slots.len().div_ceil(num_runs).max(4);
        let (finished, order) = (&mut self.finished, &mut self.order);
        let runs = self
            .slots
            .chunks_mut(run)
            .zip(self.obs.chunks_mut(run * a * d))
            .zip(self.final_obs.chunks_mut(run * a * d))
            .zip(self.rewards.chunks_mut(run * a))
            .zip(self.agent_dones.chunks_mut(run * a))
            .zip(actions.chunks(run * a))
            .zip(self.ended.chunks_mut(run))
            .zip(self.terminated.chunks_mut(run))
            .zip(self.truncated.chunks_mut(run))
            .zip(self.stepped.chunks_mut(run))
            .zip(self.pending.chunks_mut(run))
            .enumerate()
            .map(
                |(
                    k,
                    (
                        (
                            (
                                (((((((slots, obs), final_obs), rewards), dones), actions), ended), terminated),
                                truncated,
                            ),
                            stepped,
                        ),
                        pending,
                    ),
                )| Run {
                    first: k * run,
                    slots,
                    obs,
                    final_obs,
                    rewards,
                    dones,
                    actions,
                    ended,
                    terminated,
                    truncated,
                    stepped,
                    pending,
                },
            );
        // Phase 1: step each env of the run, touching the next env's data while it steps one
        // once the thread is past the envs still cached (its first `touch_from` runs; see
        // `Slot::touch`, `CACHED_ENVS_PER_THREAD`), and sum up the episodes that ended.
        let touch_from = CACHED_ENVS_PER_THREAD / run;
        let step_run = |r: &mut Run<'_>, depth: usize| {
            for i in 0..r.slots.len() {
                if depth >= touch_from
                    && let Some(next) = r.slots.get(i + 1)
                {
                    std::hint::black_box(next.touch());
                }
                let slot = &mut r.slots[i];
                let (rows, agents) = (i * a * d..(i + 1) * a * d, i * a..(i + 1) * a);
                r.stepped[i] = if slot.active { slot.world.live_agents(a) as u32 } else { 0 };
                let (o, rw, dn) =
                    (&mut r.obs[rows.clone()], &mut r.rewards[agents.clone()], &mut r.dones[agents.clone()]);
                slot.step_and_observe(&r.actions[agents], o, rw, dn, &cfg);
                let ended = slot.ended && slot.active;
                r.ended[i] = ended as u8;
                (r.terminated[i], r.truncated[i]) = (0, 0);
                if ended {
                    let truncated = slot.finish_episode(r.first + i, tracking);
                    (r.terminated[i], r.truncated[i]) = ((!truncated) as u8, truncated as u8);
                    if truncated {
                        r.final_obs[rows.clone()].copy_from_slice(&r.obs[rows]);
                    }
                }
            }
        };
        // Between: the summaries and the hook, in env order.
        let collect = |runs: &mut [Option<Run<'_>>]| {
            finished.clear();
            // A run can be missing only when a helper panicked on it (the panic resumes after).
            for r in runs.iter_mut().flatten() {
                for i in 0..r.slots.len() {
                    if r.ended[i] == 0 {
                        continue;
                    }
                    let slot = &mut r.slots[i];
                    finished.extend(slot.summary.take());
                    match hook(r.first + i) {
                        Some(next) => {
                            std::hint::black_box(World::touch_episode_start(&next.init));
                            r.pending[i] = Some(next);
                        }
                        None => {
                            slot.active = false;
                            slot.tracking_threat = false;
                        }
                    }
                }
            }
        };
        // Phase 2: the new episodes.
        let wants_start = |r: &Run<'_>| r.pending.iter().any(Option::is_some);
        let start_run = |r: &mut Run<'_>| {
            for i in 0..r.slots.len() {
                if let Some(next) = r.pending[i].take() {
                    let slot = &mut r.slots[i];
                    slot.start(&next);
                    slot.observe(&mut r.obs[i * a * d..(i + 1) * a * d], &cfg);
                }
            }
        };
        let parallel = self.parallel;
        let step = || par::two_phase(parallel, order, runs, step_run, collect, wants_start, start_run);
        match &self.pool {
            Some(pool) => pool.install(step),
            None => step(),
        }
    }
}
