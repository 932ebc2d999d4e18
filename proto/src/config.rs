//! The run configuration shared by every role (sent as TOML in `JoinReply.config_toml`).
//!
//! One typed struct per component, each field documented with its default and unit; parsed
//! from TOML with `--set key=value` overrides, then validated once into a [`RunConfig`] whose
//! problems are all reported together.

use serde::{Deserialize, Serialize};
use tpsp_sim::SimConfig;

/// `[run]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunSection {
    /// Run name; the run directory is `runs/<name>` (default "tpsp").
    pub name: String,
    /// Seed of every random stream (default 1).
    pub seed: u64,
    /// Environment steps to train for (default 3,000,000).
    pub env_steps: u64,
    /// Training scenes D: `dir:PATH` or `gen:FAMILY[,…]@A..B` (default `gen:*@0..10000`).
    pub scenes: String,
    /// Leave scene files of D that do not load out of sampling, with a count, instead of
    /// refusing to start (default false: every bad file is named and the run does not start).
    pub skip_bad_scenes: bool,
    /// Held-out evaluation scenes (default `gen:*@100000..100100`).
    pub eval_scenes: String,
    /// Evaluation episodes at the end of a run (default 100).
    pub eval_episodes: u32,
    /// Validation scenes for checkpoint selection (`coordinator/src/select.rs`): generated seeds
    /// disjoint from `scenes` and `eval_scenes` (default `gen:*@200000..200100`).
    pub select_scenes: String,
    /// Validation episodes per candidate checkpoint; 0 turns selection off (default 500).
    pub select_episodes: u32,
    /// Checkpoints validated, spread evenly over the run, the latest always among them
    /// (default 16).
    pub select_candidates: u32,
}

impl Default for RunSection {
    fn default() -> Self {
        RunSection {
            name: "tpsp".into(),
            seed: 1,
            env_steps: 3_000_000,
            scenes: "gen:*@0..10000".into(),
            skip_bad_scenes: false,
            eval_scenes: "gen:*@100000..100100".into(),
            eval_episodes: 100,
            select_scenes: "gen:*@200000..200100".into(),
            select_episodes: 500,
            select_candidates: 16,
        }
    }
}

/// `[actor]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActorSection {
    /// Actor processes (default 2).
    pub num_actors: u32,
    /// Envs per actor E (default 64).
    pub num_envs: u32,
    /// Steps per trajectory chunk T (default 64).
    pub chunk_steps: u32,
    /// Sim threads per actor (default 1).
    pub sim_threads: u32,
    /// Scene assignments fetched per SampleScenes call (default 64).
    pub scene_prefetch: u32,
    /// How chunks reach the learner (default "shm"): "shm" (iceoryx2 shared memory, the
    /// learner's host only), "grpc" (the learner's trajectory relay, `learner.relay_addr`, from
    /// anywhere), or "auto" (shared memory when the learner subscribes within a few seconds,
    /// the relay otherwise). `actor --transport` overrides it for one actor.
    pub transport: String,
}

/// The chunk transports of `actor.transport`.
pub const TRANSPORTS: &[&str] = &["shm", "grpc", "auto"];

/// How an actor's chunks reach the learner (`actor.transport`, `actor --transport`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Transport {
    /// iceoryx2 shared memory (the learner's host only).
    Shm,
    /// The learner's trajectory relay over gRPC.
    Grpc,
    /// Shared memory when the learner subscribes within a few seconds, the relay otherwise.
    Auto,
}

impl Transport {
    /// The config name.
    pub fn as_str(self) -> &'static str {
        match self {
            Transport::Shm => "shm",
            Transport::Grpc => "grpc",
            Transport::Auto => "auto",
        }
    }
}

impl std::str::FromStr for Transport {
    type Err = String;

    fn from_str(s: &str) -> Result<Transport, String> {
        match s {
            "shm" => Ok(Transport::Shm),
            "grpc" => Ok(Transport::Grpc),
            "auto" => Ok(Transport::Auto),
            _ => Err(format!("must be one of {}, got {s:?}", TRANSPORTS.join(" | "))),
        }
    }
}

impl ActorSection {
    /// `transport` as its enum (a validated config's always parses).
    pub fn transport_kind(&self) -> Result<Transport, String> {
        self.transport.parse().map_err(|e| format!("actor.transport {e}"))
    }
}

impl Default for ActorSection {
    fn default() -> Self {
        ActorSection {
            num_actors: 2,
            num_envs: 64,
            chunk_steps: 64,
            sim_threads: 1,
            scene_prefetch: 64,
            transport: "shm".into(),
        }
    }
}

/// `[learner]` — PPO (paper Table 5).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerSection {
    /// Steps per PPO batch (default 16,384).
    pub batch_size: u32,
    /// Minibatch size (default 4,096).
    pub minibatch_size: u32,
    /// Epochs over each batch (default 2).
    pub epochs: u32,
    /// AdamW learning rate (default 3e-4).
    pub lr: f64,
    /// Anneal the learning rate linearly from `lr` towards 0 over `run.env_steps`, as
    /// CleanRL's PPO does (default false).
    pub anneal_lr: bool,
    /// AdamW weight decay (default 0.0).
    pub weight_decay: f64,
    /// PPO clip ε (default 0.2).
    pub clip: f32,
    /// Discount γ (default 0.99).
    pub gamma: f32,
    /// GAE λ (default 0.95).
    pub gae_lambda: f32,
    /// At a step that ends the episode by the time limit, bootstrap the return from
    /// V(s_final), the value of the episode's last observation (default true). False treats the
    /// time limit as the end of the task (the next value is 0), which is what it is when the
    /// observation carries the time left and the goal counts only by the limit (Pardo et al.
    /// 2018, "Time limits in reinforcement learning"): V(s_final) at 0 time left is then a
    /// value the critic never trains on, and whatever it extrapolates is credited to running
    /// out of time.
    pub bootstrap_time_limit: bool,
    /// Value-loss coefficient (default 0.5).
    pub vf_coef: f32,
    /// Entropy coefficient (default 0.01).
    pub ent_coef: f32,
    /// Global gradient-norm clip (default 0.5).
    pub max_grad_norm: f32,
    /// Oldest policy version accepted into a batch, as a lag behind the current (default 1).
    pub max_policy_lag: u64,
    /// Checkpoint every N versions (default 10).
    pub checkpoint_every: u64,
    /// Keep the policy frozen (no updates; versions still advance) (default false).
    pub frozen: bool,
    /// Start a fresh run from this policy snapshot's weights instead of a random init
    /// (default empty: random init from the run seed).
    pub init_policy: String,
    /// π_θ's actor head is factored into 13 steering and 7 acceleration logits (default false:
    /// one logit per each of the 91 joint actions; see `PolicyConfig::factored_actions`).
    pub factored_actions: bool,
    /// The factored head's acceleration part: `categorical` (7 free logits) or `gaussian` (a
    /// discretised Gaussian over the bins: unimodal, so greedy decoding takes the bin nearest
    /// its centre; see `tpsp_policy::AccelHead`) (default categorical; gaussian needs
    /// `factored_actions`).
    pub accel_head: String,
    /// Width H of π_θ's three slot encoders (ego, partners, roads; each Linear + tanh, then
    /// max-pooled), the fused layer taking 3H (default 64, the paper's "hidden 64"; 8..=512).
    /// A snapshot carries its own width: `init_policy` and a resumed run keep theirs.
    pub hidden: u32,
    /// A fresh policy starts from a steering prior: actor bias −½(steer/σ)² with this σ in rad
    /// (default 0: the uniform start of an orthogonal init; see `Policy::set_steer_prior`).
    pub steer_prior_rad: f32,
    /// Serve the trajectory relay (tpsp.v1.TrajectoryRelay) on this address, for actors with
    /// `actor.transport = "grpc"` (default empty: none; port 0 picks a free one). The learner
    /// takes chunks from shared memory and the relay at once.
    pub relay_addr: String,
}

impl Default for LearnerSection {
    fn default() -> Self {
        LearnerSection {
            batch_size: 16_384,
            minibatch_size: 4_096,
            epochs: 2,
            lr: 3e-4,
            anneal_lr: false,
            weight_decay: 0.0,
            clip: 0.2,
            gamma: 0.99,
            gae_lambda: 0.95,
            bootstrap_time_limit: true,
            vf_coef: 0.5,
            ent_coef: 0.01,
            max_grad_norm: 0.5,
            max_policy_lag: 1,
            checkpoint_every: 10,
            frozen: false,
            init_policy: String::new(),
            steer_prior_rad: 0.0,
            hidden: 64,
            accel_head: "categorical".into(),
            factored_actions: false,
            relay_addr: String::new(),
        }
    }
}

/// `[coordinator]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoordinatorSection {
    /// gRPC listen address (default 127.0.0.1:50061).
    pub addr: String,
    /// Bearer token required on mutating calls; empty = none, or the `TPSP_TOKEN` environment
    /// variable when that is set (default empty). Prefer the variable: the token is never
    /// written to `config.toml` or sent in a JoinReply, and `coordinator up` hands it to the
    /// workers it starts.
    pub token: String,
    /// Worker lease, ms (default 10,000).
    pub lease_ms: u32,
    /// Restarts allowed per child within `restart_window_s` before the run stops (default 5).
    pub max_restarts: u32,
    /// Window for counting restarts, s (default 120).
    pub restart_window_s: u32,
    /// HTTP listen address of Prometheus `/metrics` and the live status page `/` (default
    /// 127.0.0.1:0, a free loopback port, printed at start and written to `RUN_DIR/http_addr`);
    /// empty = off.
    pub http_addr: String,
}

impl Default for CoordinatorSection {
    fn default() -> Self {
        CoordinatorSection {
            addr: "127.0.0.1:50061".into(),
            token: String::new(),
            lease_ms: 10_000,
            max_restarts: 5,
            restart_window_s: 120,
            http_addr: "127.0.0.1:0".into(),
        }
    }
}

/// `[perturber]` — G_φ and the Perturber service (paper Table 4; ARCHITECTURE §7).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PerturberSection {
    /// Run a perturber: scenes are perturbed, paired rollouts scored, buffer B filled
    /// (default false: vanilla PPO).
    pub enabled: bool,
    /// `tpsp` (full method) | `tpsp_no_pa` (no policy feature e_policy) | `random`
    /// (z = λ·z_max ⊙ tanh(ε) on K random objects) (default "tpsp").
    pub mode: String,
    /// gRPC listen address of the perturber (default 127.0.0.1:50062).
    pub addr: String,
    /// Every `update_interval`-th policy version is an update iteration: its episodes run
    /// paired original rollouts and their reports train G_φ (default 4).
    pub update_interval: u64,
    /// Paired reports that make one G_φ update batch (default 128).
    pub update_batch: u32,
    /// Reports of z drawn by a G_φ at most this many updates old still train it; older ones
    /// only count in the stats. Actors prefetch scenes, so a z is a few updates old by the time
    /// its pair ends (default 8).
    pub max_generation_lag: u64,
    /// Adam learning rate of G_φ (default 1e-4).
    pub lr: f64,
    /// Entropy coefficient c_ent (default 0.01).
    pub ent_coef: f32,
    /// Global gradient-norm clip (default 0.5).
    pub max_grad_norm: f32,
    /// Perturbation scale λ at the start of the run (default 0.2).
    pub lambda_start: f32,
    /// λ at the end of the run; it moves linearly with env steps (default 1.0).
    pub lambda_end: f32,
    /// Checkpoint G_φ every N updates (default 10).
    pub checkpoint_every: u64,
    /// Per-dimension bounds z_max (defaults of ARCHITECTURE §3).
    pub z_max: tpsp_sim::ZMax,
    /// Threat weights and scales for ξ (defaults of ARCHITECTURE §5).
    pub threat: tpsp_sim::threat::ThreatConfig,
}

impl Default for PerturberSection {
    fn default() -> Self {
        PerturberSection {
            enabled: false,
            mode: "tpsp".into(),
            addr: "127.0.0.1:50062".into(),
            update_interval: 4,
            update_batch: 128,
            max_generation_lag: 8,
            lr: 1e-4,
            ent_coef: 0.01,
            max_grad_norm: 0.5,
            lambda_start: 0.2,
            lambda_end: 1.0,
            checkpoint_every: 10,
            z_max: tpsp_sim::ZMax::default(),
            threat: tpsp_sim::threat::ThreatConfig::default(),
        }
    }
}

/// The perturber modes.
pub const PERTURBER_MODES: &[&str] = &["tpsp", "tpsp_no_pa", "random"];

/// Which perturber runs (`perturber.mode`; paper "Ablation").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PerturberMode {
    /// The full method.
    #[default]
    Tpsp,
    /// G_φ without the policy feature.
    TpspNoPa,
    /// Random objects and random bounded z; no network, no update.
    Random,
}

impl PerturberMode {
    /// Does this mode run G_φ?
    pub fn uses_network(self) -> bool {
        !matches!(self, PerturberMode::Random)
    }

    /// Does this mode read z_π̄?
    pub fn uses_policy(self) -> bool {
        matches!(self, PerturberMode::Tpsp)
    }

    /// The config name (`tpsp`, `tpsp_no_pa`, `random`).
    pub fn as_str(self) -> &'static str {
        match self {
            PerturberMode::Tpsp => "tpsp",
            PerturberMode::TpspNoPa => "tpsp_no_pa",
            PerturberMode::Random => "random",
        }
    }
}

impl std::str::FromStr for PerturberMode {
    type Err = String;

    fn from_str(s: &str) -> Result<PerturberMode, String> {
        match s {
            "tpsp" => Ok(PerturberMode::Tpsp),
            "tpsp_no_pa" => Ok(PerturberMode::TpspNoPa),
            "random" => Ok(PerturberMode::Random),
            _ => Err(format!("must be one of {}, got {s:?}", PERTURBER_MODES.join(" | "))),
        }
    }
}

impl PerturberSection {
    /// `mode` as its enum (a validated config's always parses).
    pub fn mode_kind(&self) -> Result<PerturberMode, String> {
        self.mode.parse().map_err(|e| format!("perturber.mode {e}"))
    }
}

/// The most episodes the schedule gate's window may hold ([`BufferSection::gate_window`]).
pub const MAX_GATE_WINDOW: u32 = 100_000;

/// `[buffer]` — scene buffer B (ARCHITECTURE §7, ours).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BufferSection {
    /// Entries kept; the lowest ξ is evicted first (default 10,000).
    pub capacity: u32,
    /// Share p_B of scenes drawn from B at the start of the run (default 0.0).
    pub p_start: f32,
    /// p_B at the end of the run; it moves linearly with env steps (default 0.5).
    pub p_end: f32,
    /// A candidate needs Δξ > 0 and ξ_per in this top fraction of its update batch (default 0.25).
    pub top_fraction: f32,
    /// Share of the scenes drawn from D that run as drawn, unperturbed and unpaired (default 0:
    /// every scene is perturbed by G_φ, as in the paper's Algorithm 1). The paper's text mixes
    /// "the original and perturbed scenes" in the training set; this is that mix. Which scenes
    /// run as drawn follows from each assignment's seed, so a run seed fixes it.
    pub original_share: f32,
    /// The schedule gate (ours; default 0: off). When > 0, the λ and p_B schedules follow a
    /// clock of their own instead of env steps: it moves forward with env steps while the goal
    /// rate over the last `gate_window` unperturbed training episodes is at least this, and
    /// back at the same pace while it is below (coordinator/src/gate.rs). So the
    /// perturbations grow only as fast as the policy keeps driving the scenes as drawn.
    pub gate_goal_rate: f32,
    /// Unperturbed training episodes behind the gate's goal rate (default 500).
    pub gate_window: u32,
    /// With the gate on and this > 0, G_φ's share of the scenes from D follows its clock too
    /// (ours; default 0: off): every scene from D runs as drawn while the clock is at 0, and the
    /// share that runs as drawn falls linearly to `original_share` as the clock reaches this
    /// fraction of the budget. So a gate that walks the clock back to 0 takes every perturbation
    /// out of training (p_B is then `p_start`), not only the growth of λ and p_B. Measured at
    /// 0.1 (results/issue15/README.md, round 11) and not adopted.
    pub gate_ramp: f32,
}

impl BufferSection {
    /// The share of the scenes from D that run as drawn with the schedules at `progress`:
    /// `original_share` without the schedule gate or its ramp; with both, 1 at clock 0, falling
    /// linearly to `original_share` at clock `gate_ramp` ([`BufferSection::gate_ramp`]).
    pub fn original_share_at(&self, progress: f32) -> f32 {
        if self.gate_goal_rate <= 0.0 || self.gate_ramp <= 0.0 {
            return self.original_share;
        }
        let t = (progress / self.gate_ramp.max(f32::MIN_POSITIVE)).clamp(0.0, 1.0);
        1.0 - (1.0 - self.original_share) * t
    }

    /// Does the scene drawn from D with episode seed `seed` run as drawn, with the schedules at
    /// `progress` ([`BufferSection::original_share_at`])? A pure function of the seed and the
    /// share; the scenes that run as drawn at one share are among those at any larger one.
    pub fn runs_as_drawn(&self, seed: u64, progress: f32) -> bool {
        let share = self.original_share_at(progress);
        if share <= 0.0 {
            return false;
        }
        if share >= 1.0 {
            return true;
        }
        // SplitMix64 finaliser of the seed → a uniform in [0, 1).
        let mut z = seed ^ 0x0816_1A1E_5CE7_E5ED;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        ((z >> 11) as f64 / (1u64 << 53) as f64) < share as f64
    }
}

impl Default for BufferSection {
    fn default() -> Self {
        BufferSection {
            capacity: 10_000,
            p_start: 0.0,
            p_end: 0.5,
            top_fraction: 0.25,
            original_share: 0.0,
            gate_goal_rate: 0.0,
            gate_window: 500,
            gate_ramp: 0.0,
        }
    }
}

/// The environment variable that carries the run's bearer token to every role.
pub const TOKEN_ENV: &str = "TPSP_TOKEN";

/// The whole run configuration.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    pub run: RunSection,
    pub sim: SimConfig,
    pub actor: ActorSection,
    pub learner: LearnerSection,
    pub coordinator: CoordinatorSection,
    pub perturber: PerturberSection,
    pub buffer: BufferSection,
}

/// A bad configuration: every problem found.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config: {0}")]
    Parse(String),
    #[error("config: {}", .0.join("; "))]
    Invalid(Vec<String>),
}

/// Built-in presets (ARCHITECTURE §8).
pub const PRESETS: &[(&str, &str)] = &[
    ("single_host", include_str!("../../configs/presets/single_host.toml")),
    ("cluster_16gpu", include_str!("../../configs/presets/cluster_16gpu.toml")),
];

/// Set `key = value` (dotted key, TOML value; bare words are taken as strings) in a TOML table.
fn set_key(root: &mut toml::Table, key: &str, raw: &str) -> Result<(), String> {
    let value: toml::Value = match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(raw.into())),
        Err(_) => toml::Value::String(raw.into()),
    };
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().filter(|s| !s.is_empty()).ok_or_else(|| format!("--set {key}: empty key"))?;
    let mut t = root;
    for p in parts {
        t = t
            .entry(p)
            .or_insert_with(|| toml::Value::Table(Default::default()))
            .as_table_mut()
            .ok_or_else(|| format!("--set {key}: {p} is not a table"))?;
    }
    t.insert(last.into(), value);
    Ok(())
}

fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Every key of `root` that does not deserialize on its own, each with its message, joined with
/// "; " (serde stops at the first): each leaf is set alone into the default config and
/// deserialized. `None` when no single key fails (then only a combination does, and the caller
/// reports serde's own error).
fn every_type_error(root: &toml::Table) -> Option<String> {
    fn leaves(
        prefix: &str,
        t: &toml::Table,
        out: &mut Vec<(String, Vec<String>, toml::Value)>,
        path: &mut Vec<String>,
    ) {
        for (k, v) in t {
            path.push(k.clone());
            let name = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
            match v {
                toml::Value::Table(sub) if !sub.is_empty() => leaves(&name, sub, out, path),
                _ => out.push((name, path.clone(), v.clone())),
            }
            path.pop();
        }
    }
    let defaults: toml::Table = RunConfig::default().to_toml().parse().ok()?;
    let mut all = Vec::new();
    leaves("", root, &mut all, &mut Vec::new());
    let mut errors = Vec::new();
    for (name, path, value) in all {
        let mut probe = defaults.clone();
        let mut at = &mut probe;
        for k in &path[..path.len() - 1] {
            let entry = at.entry(k.clone()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
            if !entry.is_table() {
                *entry = toml::Value::Table(toml::Table::new());
            }
            let toml::Value::Table(next) = entry else { unreachable!("made a table above") };
            at = next;
        }
        at.insert(path[path.len() - 1].clone(), value);
        if let Err(e) = probe.try_into::<RunConfig>() {
            let msg = e.to_string();
            let msg = msg.trim();
            let line = if msg.contains(&name) { msg.to_string() } else { format!("{name}: {msg}") };
            if !errors.contains(&line) {
                errors.push(line);
            }
        }
    }
    (!errors.is_empty()).then(|| errors.join("; "))
}

impl RunConfig {
    /// Parse layered TOML texts (later ones override earlier ones), then `key=value` overrides.
    pub fn from_layers(layers: &[&str], sets: &[String]) -> Result<RunConfig, ConfigError> {
        let mut root = toml::Table::new();
        for (i, text) in layers.iter().enumerate() {
            let t: toml::Table = text.parse().map_err(|e| ConfigError::Parse(format!("layer {i}: {e}")))?;
            // A `preset = "name"` key pulls a built-in preset in under this layer.
            if let Some(toml::Value::String(p)) = t.get("preset") {
                let (_, preset) = PRESETS.iter().find(|(n, _)| n == p).ok_or_else(|| {
                    ConfigError::Parse(format!("unknown preset {p:?} (known: single_host, cluster_16gpu)"))
                })?;
                let pt: toml::Table = preset.parse().map_err(|e| ConfigError::Parse(format!("preset {p}: {e}")))?;
                merge(&mut root, pt);
            }
            let mut t = t;
            t.remove("preset");
            merge(&mut root, t);
        }
        for s in sets {
            let (k, v) =
                s.split_once('=').ok_or_else(|| ConfigError::Parse(format!("--set {s:?}: expected key=value")))?;
            set_key(&mut root, k.trim(), v.trim()).map_err(ConfigError::Parse)?;
        }
        let cfg: RunConfig = match root.clone().try_into() {
            Ok(cfg) => cfg,
            Err(e) => {
                let e: toml::de::Error = e;
                return Err(ConfigError::Parse(every_type_error(&root).unwrap_or_else(|| e.to_string())));
            }
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// The resolved config as TOML.
    /// The config as TOML, as `config.toml` and every JoinReply carry it: without
    /// `coordinator.token`, which is never written out (workers and a resumed coordinator read
    /// it from [`TOKEN_ENV`]).
    pub fn to_toml(&self) -> String {
        let mut c = self.clone();
        c.coordinator.token.clear();
        toml::to_string_pretty(&c).unwrap_or_default()
    }

    /// The bearer token of the run: `coordinator.token` when set, else [`TOKEN_ENV`]; `None`
    /// for none.
    pub fn effective_token(&self) -> Option<String> {
        Some(self.coordinator.token.clone())
            .filter(|t| !t.is_empty())
            .or_else(|| std::env::var(TOKEN_ENV).ok().filter(|t| !t.is_empty()))
    }

    /// Check every field; report all problems together.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let mut e = Vec::new();
        if let Err(s) = self.sim.validate() {
            e.extend(s.0);
        }
        if self.run.name.is_empty() || self.run.name.contains('/') {
            e.push(format!("run.name must be a non-empty name without '/', got {:?}", self.run.name));
        }
        if self.run.env_steps == 0 {
            e.push("run.env_steps must be ≥ 1".into());
        }
        let mut specs = Vec::new();
        for (k, v) in [
            ("run.scenes", &self.run.scenes),
            ("run.eval_scenes", &self.run.eval_scenes),
            ("run.select_scenes", &self.run.select_scenes),
        ] {
            match v.parse::<tpsp_sim::source::SourceSpec>() {
                Ok(s) => specs.push((k, s)),
                Err(err) => e.push(format!("{k}: {err}")),
            }
        }
        // Selection must not see the scenes it is judged on, nor those it trained on.
        if let Some((_, sel)) = specs.iter().find(|(k, _)| *k == "run.select_scenes") {
            for (k, other) in specs.iter().filter(|(k, _)| *k != "run.select_scenes") {
                if self.run.select_episodes > 0 && sel.overlaps(other) {
                    e.push(format!(
                        "run.select_scenes ({}) shares scenes with {k} ({}); pick a disjoint seed range",
                        self.run.select_scenes,
                        if *k == "run.scenes" { &self.run.scenes } else { &self.run.eval_scenes }
                    ));
                }
            }
        }
        if self.run.select_episodes > 0 && self.run.select_candidates == 0 {
            e.push("run.select_candidates must be ≥ 1 while run.select_episodes > 0".into());
        }
        let a = &self.actor;
        if a.num_actors == 0 || a.num_actors > 256 {
            e.push(format!("actor.num_actors must be in 1..=256, got {}", a.num_actors));
        }
        if a.num_envs == 0 || a.num_envs > 4096 {
            e.push(format!("actor.num_envs must be in 1..=4096, got {}", a.num_envs));
        }
        if a.chunk_steps == 0 || a.chunk_steps > 1024 {
            e.push(format!("actor.chunk_steps must be in 1..=1024, got {}", a.chunk_steps));
        }
        if a.sim_threads == 0 || a.scene_prefetch == 0 {
            e.push("actor.sim_threads and actor.scene_prefetch must be ≥ 1".into());
        }
        if let Err(m) = a.transport_kind() {
            e.push(m);
        }
        let l = &self.learner;
        if !l.relay_addr.is_empty() && l.relay_addr.parse::<std::net::SocketAddr>().is_err() {
            e.push(format!("learner.relay_addr must be empty or host:port (an IP address), got {:?}", l.relay_addr));
        }
        if l.minibatch_size == 0 || l.batch_size < l.minibatch_size {
            e.push(format!(
                "learner.batch_size ({}) must be ≥ learner.minibatch_size ({}) ≥ 1",
                l.batch_size, l.minibatch_size
            ));
        }
        if l.epochs == 0 {
            e.push("learner.epochs must be ≥ 1".into());
        }
        if !(l.lr > 0.0 && l.lr.is_finite()) {
            e.push(format!("learner.lr must be positive, got {}", l.lr));
        }
        for (k, v) in [("learner.clip", l.clip), ("learner.gamma", l.gamma), ("learner.gae_lambda", l.gae_lambda)] {
            if !(v > 0.0 && v <= 1.0) {
                e.push(format!("{k} must be in (0, 1], got {v}"));
            }
        }
        for (k, v) in [
            ("learner.vf_coef", l.vf_coef),
            ("learner.ent_coef", l.ent_coef),
            ("learner.max_grad_norm", l.max_grad_norm),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                e.push(format!("{k} must be ≥ 0, got {v}"));
            }
        }
        match l.accel_head.as_str() {
            "categorical" => {}
            "gaussian" if l.factored_actions => {}
            "gaussian" => e.push("learner.accel_head = \"gaussian\" needs learner.factored_actions = true".into()),
            o => e.push(format!("learner.accel_head must be categorical | gaussian, got {o:?}")),
        }
        if !(8..=512).contains(&l.hidden) {
            e.push(format!("learner.hidden must be in 8..=512, got {}", l.hidden));
        }
        if !(l.steer_prior_rad >= 0.0 && l.steer_prior_rad.is_finite()) {
            e.push(format!("learner.steer_prior_rad must be ≥ 0 (0 = off), got {}", l.steer_prior_rad));
        }
        if self.coordinator.addr.parse::<std::net::SocketAddr>().is_err() {
            e.push(format!("coordinator.addr must be host:port, got {:?}", self.coordinator.addr));
        }
        if !self.coordinator.http_addr.is_empty() && self.coordinator.http_addr.parse::<std::net::SocketAddr>().is_err()
        {
            e.push(format!(
                "coordinator.http_addr must be host:port or empty (off), got {:?}",
                self.coordinator.http_addr
            ));
        }
        if self.coordinator.lease_ms < 500 {
            e.push(format!("coordinator.lease_ms must be ≥ 500, got {}", self.coordinator.lease_ms));
        }
        let p = &self.perturber;
        if let Err(m) = p.mode_kind() {
            e.push(m);
        }
        if p.addr.parse::<std::net::SocketAddr>().is_err() {
            e.push(format!("perturber.addr must be host:port, got {:?}", p.addr));
        }
        if p.update_interval == 0 || p.update_batch < 2 {
            e.push(format!(
                "perturber.update_interval must be ≥ 1 and perturber.update_batch ≥ 2, got {} and {}",
                p.update_interval, p.update_batch
            ));
        }
        if !(p.lr > 0.0 && p.lr.is_finite()) {
            e.push(format!("perturber.lr must be positive, got {}", p.lr));
        }
        for (k, v) in [
            ("perturber.ent_coef", p.ent_coef),
            ("perturber.max_grad_norm", p.max_grad_norm),
            ("perturber.lambda_start", p.lambda_start),
            ("perturber.lambda_end", p.lambda_end),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                e.push(format!("{k} must be ≥ 0, got {v}"));
            }
        }
        if p.lambda_start > 1.0 || p.lambda_end > 1.0 {
            e.push("perturber.lambda_start and perturber.lambda_end must be ≤ 1 (λ scales z_max)".into());
        }
        if let Err(s) = p.z_max.validate() {
            e.push(format!("perturber.{s}"));
        }
        if let Err(s) = p.threat.validate() {
            e.extend(s.0.into_iter().map(|m| format!("perturber.threat.{m}")));
        }
        let b = &self.buffer;
        if b.capacity == 0 {
            e.push("buffer.capacity must be ≥ 1".into());
        }
        if !(1..=MAX_GATE_WINDOW).contains(&b.gate_window) {
            e.push(format!("buffer.gate_window must be in 1..={MAX_GATE_WINDOW}, got {}", b.gate_window));
        }
        if !(0.0..=1.0).contains(&b.gate_ramp) {
            e.push(format!("buffer.gate_ramp must be in [0, 1] (0: off), got {}", b.gate_ramp));
        }
        for (k, v) in [
            ("buffer.p_start", b.p_start),
            ("buffer.p_end", b.p_end),
            ("buffer.top_fraction", b.top_fraction),
            ("buffer.original_share", b.original_share),
            ("buffer.gate_goal_rate", b.gate_goal_rate),
        ] {
            if !(0.0..=1.0).contains(&v) {
                e.push(format!("{k} must be in [0, 1], got {v}"));
            }
        }
        if e.is_empty() { Ok(()) } else { Err(ConfigError::Invalid(e)) }
    }

    /// Fraction of the run done after `env_steps` steps, in [0, 1]: the clock of the λ and
    /// p_B schedules.
    pub fn progress(&self, env_steps: u64) -> f32 {
        (env_steps as f64 / self.run.env_steps.max(1) as f64).clamp(0.0, 1.0) as f32
    }

    /// Perturbation scale λ after `env_steps` steps (linear from `lambda_start` to `lambda_end`).
    pub fn lambda(&self, env_steps: u64) -> f32 {
        self.lambda_at(self.progress(env_steps))
    }

    /// λ with its schedule at `progress` ∈ [0, 1] (clamped).
    pub fn lambda_at(&self, progress: f32) -> f32 {
        let p = &self.perturber;
        p.lambda_start + (p.lambda_end - p.lambda_start) * progress.clamp(0.0, 1.0)
    }

    /// Share p_B of scenes drawn from buffer B after `env_steps` steps (0 without a perturber).
    pub fn p_buffer(&self, env_steps: u64) -> f32 {
        self.p_buffer_at(self.progress(env_steps))
    }

    /// p_B with its schedule at `progress` ∈ [0, 1] (clamped; 0 without a perturber).
    pub fn p_buffer_at(&self, progress: f32) -> f32 {
        if !self.perturber.enabled {
            return 0.0;
        }
        let b = &self.buffer;
        b.p_start + (b.p_end - b.p_start) * progress.clamp(0.0, 1.0)
    }

    /// Is policy version `v` an update iteration of the perturber (versions 1, 1 + interval, …)?
    pub fn is_update_iteration(&self, version: u64) -> bool {
        version >= 1 && (version - 1).is_multiple_of(self.perturber.update_interval.max(1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn original_share_picks_a_seeded_subset_of_that_size() {
        let b = |share| BufferSection { original_share: share, ..BufferSection::default() };
        let frac = |share| (0..20_000u64).filter(|&s| b(share).runs_as_drawn(s, 0.0)).count() as f64 / 20_000.0;
        assert_eq!(frac(0.0), 0.0);
        assert_eq!(frac(1.0), 1.0);
        assert!((frac(0.3) - 0.3).abs() < 0.015, "{}", frac(0.3));
        // A function of the seed: the same seeds every time, nested as the share grows.
        assert!((0..1000u64).all(|s| b(0.3).runs_as_drawn(s, 0.5) == b(0.3).runs_as_drawn(s, 0.5)));
        assert!((0..1000u64).all(|s| !b(0.3).runs_as_drawn(s, 0.0) || b(0.6).runs_as_drawn(s, 0.0)));
        // Without the gate the share does not move with the clock.
        assert!((0..1000u64).all(|s| b(0.3).runs_as_drawn(s, 0.0) == b(0.3).runs_as_drawn(s, 1.0)));
        let bad = RunConfig { buffer: b(1.5), ..RunConfig::default() };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn the_gate_ramps_g_phis_share_of_d_with_its_clock() {
        let b = BufferSection { original_share: 0.5, gate_goal_rate: 0.85, gate_ramp: 0.1, ..BufferSection::default() };
        // Hand-computed: 1 − (1 − 0.5)·min(1, p / 0.1).
        for (p, want) in [(0.0, 1.0), (0.02, 0.9), (0.05, 0.75), (0.1, 0.5), (0.6, 0.5), (-1.0, 1.0)] {
            assert!((b.original_share_at(p) - want).abs() < 1e-6, "p {p}: {} vs {want}", b.original_share_at(p));
        }
        // At clock 0 every scene from D runs as drawn; at 0.05 about three quarters.
        assert!((0..1000u64).all(|s| b.runs_as_drawn(s, 0.0)));
        let frac = (0..20_000u64).filter(|&s| b.runs_as_drawn(s, 0.05)).count() as f64 / 20_000.0;
        assert!((frac - 0.75).abs() < 0.015, "{frac}");
        // The gate off, or its ramp: the share is original_share at any clock.
        let off = BufferSection { gate_goal_rate: 0.0, ..b.clone() };
        assert_eq!(off.original_share_at(0.0), 0.5);
        let no_ramp = BufferSection { gate_ramp: 0.0, ..b.clone() };
        assert_eq!((no_ramp.original_share_at(0.0), no_ramp.original_share_at(0.05)), (0.5, 0.5));
        assert_eq!(BufferSection::default().gate_ramp, 0.0, "off by default");
        for bad in [-0.1, 1.5, f32::NAN] {
            let c = RunConfig { buffer: BufferSection { gate_ramp: bad, ..b.clone() }, ..RunConfig::default() };
            assert!(c.validate().unwrap_err().to_string().contains("buffer.gate_ramp"), "{bad}");
        }
    }

    #[test]
    fn defaults_validate_and_round_trip() {
        let c = RunConfig::default();
        c.validate().unwrap();
        let back = RunConfig::from_layers(&[&c.to_toml()], &[]).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn presets_and_sets_layer() {
        let c =
            RunConfig::from_layers(&["preset = \"cluster_16gpu\""], &["learner.lr=1e-3".into(), "run.name=abc".into()])
                .unwrap();
        assert_eq!(c.learner.batch_size, 204_800);
        assert_eq!(c.learner.lr, 1e-3);
        assert_eq!(c.run.name, "abc");
    }

    #[test]
    fn every_problem_is_reported() {
        let e = RunConfig::from_layers(
            &[""],
            &["actor.num_envs=0".into(), "learner.gamma=2".into(), "run.scenes=bogus".into()],
        )
        .unwrap_err()
        .to_string();
        for k in ["actor.num_envs", "learner.gamma", "run.scenes"] {
            assert!(e.contains(k), "{e}");
        }
        assert!(RunConfig::from_layers(&["[learner]\nbogus = 1"], &[]).is_err());
        // Type errors and unknown keys are reported all at once too, each with its key, where
        // serde alone stops at the first.
        let e = RunConfig::from_layers(
            &["[learner]\nbogus = 1\nlr = \"fast\"\n[actor]\nnum_envs = -3\n[sim.reward]\ngoal = [1]\n"],
            &[],
        )
        .unwrap_err()
        .to_string();
        for k in ["learner.bogus", "learner.lr", "actor.num_envs", "sim.reward.goal"] {
            assert!(e.contains(k), "{k} missing from: {e}");
        }
        assert_eq!(e.matches("; ").count(), 3, "four problems, four messages: {e}");
        let e = RunConfig::from_layers(
            &[""],
            &["perturber.mode=bogus".into(), "buffer.p_end=2".into(), "perturber.z_max.obj_dv=1.5".into()],
        )
        .unwrap_err()
        .to_string();
        for k in ["perturber.mode", "buffer.p_end", "perturber.z_max.obj_dv"] {
            assert!(e.contains(k), "{e}");
        }
    }

    #[test]
    fn select_scenes_must_be_disjoint_from_training_and_held_out() {
        let e = |sets: &[&str]| {
            RunConfig::from_layers(&[""], &sets.iter().map(|s| s.to_string()).collect::<Vec<_>>())
                .err()
                .map(|e| e.to_string())
        };
        assert_eq!(e(&[]), None);
        let msg = e(&["run.select_scenes=gen:*@100050..100060"]).unwrap();
        assert!(msg.contains("run.select_scenes") && msg.contains("run.eval_scenes"), "{msg}");
        let msg = e(&["run.select_scenes=gen:merge@5..6"]).unwrap();
        assert!(msg.contains("run.scenes"), "{msg}");
        // Off, the range is not checked.
        assert_eq!(e(&["run.select_scenes=gen:merge@5..6", "run.select_episodes=0"]), None);
        assert!(e(&["run.select_candidates=0"]).unwrap().contains("run.select_candidates"));
    }

    #[test]
    fn schedules_are_linear_in_env_steps() {
        let mut c = RunConfig::default();
        c.run.env_steps = 1000;
        assert_eq!(c.lambda(0), 0.2);
        assert!((c.lambda(500) - 0.6).abs() < 1e-6);
        assert_eq!(c.lambda(1000), 1.0);
        assert_eq!(c.lambda(5000), 1.0, "clamped past the budget");
        assert_eq!(c.p_buffer(500), 0.0, "no perturber, no B");
        c.perturber.enabled = true;
        assert_eq!(c.p_buffer(0), 0.0);
        assert!((c.p_buffer(500) - 0.25).abs() < 1e-6);
        assert_eq!(c.p_buffer(1000), 0.5);
        let updates: Vec<u64> = (0..10).filter(|&v| c.is_update_iteration(v)).collect();
        assert_eq!(updates, vec![1, 5, 9]);
        // At a progress of their own (the gated clock), the same lines.
        assert!((c.lambda_at(0.5) - 0.6).abs() < 1e-6 && (c.p_buffer_at(0.5) - 0.25).abs() < 1e-6);
        assert_eq!((c.lambda_at(-1.0), c.p_buffer_at(2.0)), (0.2, 0.5), "clamped to [0, 1]");
    }

    #[test]
    fn the_schedule_gate_is_checked() {
        let e = |kv: &[&str]| {
            let kv: Vec<String> = kv.iter().map(|s| s.to_string()).collect();
            RunConfig::from_layers(&[""], &kv).err().map(|e| e.to_string())
        };
        assert_eq!(e(&["buffer.gate_goal_rate=0.85", "buffer.gate_window=200"]), None);
        assert!(e(&["buffer.gate_goal_rate=1.5"]).unwrap().contains("buffer.gate_goal_rate"));
        assert!(e(&["buffer.gate_window=0"]).unwrap().contains("buffer.gate_window"));
        assert_eq!(e(&["actor.transport=grpc", "learner.relay_addr=0.0.0.0:50063"]), None);
        assert!(e(&["actor.transport=udp"]).unwrap().contains("actor.transport"));
        assert!(e(&["learner.relay_addr=localhost"]).unwrap().contains("learner.relay_addr"));
    }

    #[test]
    fn the_policy_shape_options_are_checked() {
        let e = |kv: &[&str]| {
            let kv: Vec<String> = kv.iter().map(|s| s.to_string()).collect();
            RunConfig::from_layers(&[""], &kv).err().map(|e| e.to_string())
        };
        assert_eq!(e(&["learner.accel_head=gaussian", "learner.factored_actions=true", "learner.hidden=128"]), None);
        assert!(e(&["learner.accel_head=gaussian"]).unwrap().contains("needs learner.factored_actions = true"));
        assert!(e(&["learner.accel_head=beta"]).unwrap().contains("learner.accel_head must be categorical | gaussian"));
        assert!(e(&["learner.hidden=4"]).unwrap().contains("learner.hidden must be in 8..=512, got 4"));
    }
}
