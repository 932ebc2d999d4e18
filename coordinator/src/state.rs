//! The coordinator's synchronous core: membership and leases, the policy snapshot store, the
//! scene sampler over D, and per-version episode statistics that become `metrics.csv` rows.
//! The gRPC service ([`crate::service`]) is a thin layer over it.

use crate::buffer::{BufferEntry, BufferLog, SceneBuffer};
use crate::http::role_name;
use crate::rundir::{MetricsRow, PerturberRow, RunDir};
use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use std::time::Instant;
use tpsp_proto::config::RunConfig;
use tpsp_proto::v1;
use tpsp_sim::rng::Rng;
use tpsp_sim::source::SceneSource;

/// Largest accepted policy snapshot.
pub const MAX_SNAPSHOT_BYTES: u64 = 64 << 20;
/// Snapshots kept in memory.
pub const KEEP_SNAPSHOTS: usize = 4;

#[derive(Clone, Debug)]
pub struct Member {
    pub role: v1::Role,
    pub name: String,
    pub last_seen: Instant,
    /// The address the worker's Join came from (its host, as this coordinator sees it).
    pub peer: Option<String>,
    pub joined: Instant,
    /// The address a perturber serves on (its Join's `advertise_addr`).
    pub addr: Option<String>,
    /// The host the worker named in its Join.
    pub host: Option<String>,
    /// The transport it named in its Join or its last heartbeat.
    pub transport: Option<String>,
}

/// Why a caller may not make a call (see [`Core::check_member`]).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum MemberError {
    #[error("worker_id: must be set (the id Join returned)")]
    Unset,
    #[error("worker_id: {0} is not a live member of this run (its lease lapsed, or it never joined); join again")]
    Unknown(u64),
    #[error("worker_id: {id} joined as {is}; this call is for the {want} role")]
    WrongRole { id: u64, is: &'static str, want: &'static str },
}

#[derive(Clone, Debug)]
pub struct Snapshot {
    pub version: u64,
    pub env_steps: u64,
    pub bytes: Arc<Vec<u8>>,
    /// The PPO update that produced it, as the learner reported it.
    pub ppo: Option<v1::PpoStats>,
}

/// Sums over the episodes reported since the last published version.
#[derive(Clone, Copy, Debug, Default)]
pub struct EpisodeAgg {
    pub episodes: u64,
    pub ret: f64,
    pub collided: u64,
    pub off_road: u64,
    pub goal: u64,
    pub nc: f64,
    pub dac: f64,
    pub ttc: f64,
    pub ep: f64,
    pub at_fault: u64,
    pub vru: u64,
    pub rear_ended: u64,
    /// Episodes that ran unperturbed (scenes of D as drawn), and how many reached their goal.
    pub original: u64,
    pub original_goal: u64,
}

impl EpisodeAgg {
    pub fn add(&mut self, e: &tpsp_proto::convert::EpisodeReport) {
        self.episodes += 1;
        self.ret += e.episode_return as f64;
        self.collided += e.collided as u64;
        self.off_road += e.off_road as u64;
        self.goal += e.goal as u64;
        self.nc += e.nc as f64;
        self.dac += e.dac as f64;
        self.ttc += e.ttc as f64;
        self.ep += e.ep as f64;
        self.at_fault += e.at_fault as u64;
        self.vru += e.collided_vru as u64;
        self.rear_ended += e.rear_ended as u64;
        self.original += !e.perturbed as u64;
        self.original_goal += (!e.perturbed && e.goal) as u64;
    }
    fn mean(&self, v: f64) -> f64 {
        if self.episodes == 0 { 0.0 } else { v / self.episodes as f64 }
    }
}

/// Sums over the perturber's reports since the last published version, weighted by the
/// number of paired reports behind each push.
#[derive(Clone, Copy, Debug, Default)]
pub struct PerturberAgg {
    pub reports: u64,
    pub hist: [u64; 20],
    pub xi_per: f64,
    pub xi_org: f64,
    pub dxi: f64,
    pub dxi_sq: f64,
    pub infeasible: f64,
}

impl PerturberAgg {
    fn add(&mut self, s: &v1::PerturberStats, new_reports: u64) {
        let n = new_reports as f64;
        self.reports += new_reports;
        self.xi_per += s.xi_per_mean * n;
        self.xi_org += s.xi_org_mean * n;
        self.dxi += s.delta_xi_mean * n;
        self.dxi_sq += (s.delta_xi_std * s.delta_xi_std + s.delta_xi_mean * s.delta_xi_mean) * n;
        self.infeasible += s.infeasible_fraction * n;
        if new_reports > 0 {
            for (h, c) in self.hist.iter_mut().zip(&s.delta_xi_hist) {
                *h += c;
            }
        }
    }
}

/// What one actor report can physically hold (see [`Core::check_report`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReportBounds {
    pub max_env_steps: u64,
    pub max_length: u64,
    pub max_abs_return: f64,
    pub max_km: f64,
}

/// A speed no ego reaches in an episode (m/s): it starts at a logged or perturbed speed and
/// gains at most 4 m/s² × 8 s.
pub const MAX_PLAUSIBLE_SPEED_MPS: f64 = 100.0;

impl ReportBounds {
    pub fn of(cfg: &RunConfig) -> ReportBounds {
        use tpsp_sim::world::env::{EPISODE_STEPS, GOAL_PROGRESS_MIN_SCALE_M};
        let l = EPISODE_STEPS as f64;
        let rw = &cfg.sim.reward;
        let reach_m = l * tpsp_sim::scene::DT_S as f64 * MAX_PLAUSIBLE_SPEED_MPS;
        let per_step =
            (rw.per_step.abs() + rw.off_road.abs() + rw.ttc_violation.abs() + rw.ttc_margin.abs() + rw.accel.abs())
                as f64;
        let once = (rw.collision.abs() + rw.goal.abs() + rw.timeout.abs() + rw.ttc_first.abs()) as f64;
        // The progress shaping sums to goal_progress · (d_0 − d_end)/d_0, d_0 ≥ its floor.
        let shaping = rw.goal_progress.abs() as f64 * (1.0 + reach_m / GOAL_PROGRESS_MIN_SCALE_M as f64);
        ReportBounds {
            max_env_steps: cfg.actor.num_envs as u64 * cfg.actor.chunk_steps as u64,
            max_length: EPISODE_STEPS as u64,
            max_abs_return: l * per_step + once + shaping,
            max_km: reach_m / 1000.0,
        }
    }
}

/// Why [`Core::join`] refused a Join.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum JoinRefused {
    /// The run already has a live learner or perturber under another name: ALREADY_EXISTS.
    Taken(String),
    /// The run has [`crate::limits::MAX_MEMBERS`] live members: RESOURCE_EXHAUSTED.
    Exhausted(String),
}

impl From<JoinRefused> for tonic::Status {
    fn from(r: JoinRefused) -> Self {
        match r {
            JoinRefused::Taken(m) => tonic::Status::already_exists(m),
            JoinRefused::Exhausted(m) => tonic::Status::resource_exhausted(m),
        }
    }
}

impl std::fmt::Display for JoinRefused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            JoinRefused::Taken(m) | JoinRefused::Exhausted(m) => f.write_str(m),
        }
    }
}

/// Mutable coordinator state (behind one mutex; every operation is short).
#[derive(Debug)]
pub struct Core {
    pub cfg: RunConfig,
    pub run_id: String,
    pub started: Instant,
    next_worker: u64,
    pub members: HashMap<u64, Member>,
    /// Joins per peer address ([`crate::limits`]).
    pub join_limiter: crate::limits::JoinLimiter,
    pub policies: BTreeMap<u64, Snapshot>,
    source: Arc<SceneSource>,
    /// The indices of D that sampling draws from, when some are left out.
    usable: Option<Vec<u32>>,
    rng: Rng,
    /// Episodes since the last version, and of the version before it (the one shown in stats).
    agg: EpisodeAgg,
    last_row: MetricsRow,
    pub env_steps: u64,
    pub km: f64,
    pub episodes_total: u64,
    /// The last version of a resumed run's `metrics.csv` (0 for a new run): the first version
    /// published after a resume must be newer.
    pub resumed_version: u64,
    version_started: Instant,
    version_env_steps: u64,
    rundir: Option<RunDir>,
    pub stopping: bool,
    /// Buffer B and its durable log (runs with a perturber).
    pub buffer: Option<SceneBuffer>,
    buffer_log: Option<BufferLog>,
    /// The live perturber's address and its latest stats.
    pub perturber_addr: Option<String>,
    /// The address the live learner serves its trajectory relay on (its Join's
    /// `advertise_addr`; `None` when it serves none).
    pub learner_relay_addr: Option<String>,
    pub perturber_stats: Option<v1::PerturberStats>,
    pagg: PerturberAgg,
    /// Scenes drawn from B / from D.
    pub drawn_from_buffer: u64,
    pub drawn_from_data: u64,
    /// The rows with episodes since this coordinator started, thinned to at most
    /// [`HISTORY_POINTS`] (the status page's curves; `metrics.csv` keeps every row).
    pub history: History,
    /// The clock of the λ and p_B schedules when `buffer.gate_goal_rate` is set
    /// ([`crate::gate`]); without it they follow env steps.
    pub gate: Option<crate::gate::ScheduleGate>,
    /// Why the run has not started yet (`coordinator up --topology` waiting for its quorum):
    /// while set, `SampleScenes` answers UNAVAILABLE with it, so no actor collects.
    pub hold: Option<String>,
}

/// The most points [`History`] keeps.
pub const HISTORY_POINTS: usize = 1024;

/// The run's rows for live curves, thinned as they grow: once [`HISTORY_POINTS`] are held,
/// every second one is dropped and from then on only every second new row is kept (and so on,
/// doubling), so the curves span the whole run at an even spacing in versions.
#[derive(Clone, Debug, Default)]
pub struct History {
    pub rows: Vec<MetricsRow>,
    /// Keep one row in `stride` (a power of two).
    stride: u64,
    seen: u64,
}

impl History {
    pub fn push(&mut self, row: &MetricsRow) {
        let stride = self.stride.max(1);
        self.seen += 1;
        if !(self.seen - 1).is_multiple_of(stride) {
            return;
        }
        self.rows.push(row.clone());
        if self.rows.len() >= HISTORY_POINTS {
            let mut k = 0;
            self.rows.retain(|_| {
                k += 1;
                k % 2 == 1
            });
            self.stride = stride * 2;
        }
    }
}

impl Core {
    pub fn new(cfg: RunConfig, run_id: String, source: Arc<SceneSource>, rundir: Option<RunDir>) -> Core {
        let seed = cfg.run.seed;
        let b = &cfg.buffer;
        let gate = (b.gate_goal_rate > 0.0)
            .then(|| crate::gate::ScheduleGate::new(b.gate_goal_rate, b.gate_window, cfg.run.env_steps));
        Core {
            cfg,
            run_id,
            started: Instant::now(),
            next_worker: 1,
            members: HashMap::new(),
            policies: BTreeMap::new(),
            source,
            usable: None,
            rng: Rng::stream(seed, 0xC00D),
            agg: EpisodeAgg::default(),
            last_row: MetricsRow::default(),
            env_steps: 0,
            km: 0.0,
            episodes_total: 0,
            resumed_version: 0,
            version_started: Instant::now(),
            version_env_steps: 0,
            rundir,
            stopping: false,
            buffer: None,
            buffer_log: None,
            perturber_addr: None,
            hold: None,
            learner_relay_addr: None,
            perturber_stats: None,
            join_limiter: crate::limits::JoinLimiter::default(),
            pagg: PerturberAgg::default(),
            drawn_from_buffer: 0,
            drawn_from_data: 0,
            history: History::default(),
            gate,
        }
    }

    /// Continue a resumed run's counters where its `metrics.csv` stopped: env steps (and so the
    /// λ and p_B schedules and the budget), km, episodes, the elapsed time, and the version the
    /// next publish must pass. Without it a resumed run counted from 0 again.
    pub fn resume_from(&mut self, p: crate::rundir::ResumePoint) {
        self.env_steps = p.env_steps;
        self.version_env_steps = p.env_steps;
        self.km = p.km;
        self.episodes_total = p.episodes;
        self.resumed_version = p.version;
        if let Some(g) = &mut self.gate {
            // A run from before the gate's column follows its env steps.
            g.resume(p.schedule_progress.unwrap_or(self.cfg.progress(p.env_steps) as f64));
        }
        let elapsed = std::time::Duration::from_secs_f64(p.elapsed_s.max(0.0));
        self.started = Instant::now().checked_sub(elapsed).unwrap_or(self.started);
    }

    /// Leave scenes of D out of sampling (`run.skip_bad_scenes`: files that do not load).
    /// Leaving out every scene is refused by the caller; here it is ignored.
    pub fn exclude_scenes(&mut self, bad: &[usize]) {
        if bad.is_empty() {
            return;
        }
        let bad: std::collections::HashSet<usize> = bad.iter().copied().collect();
        let usable: Vec<u32> = (0..self.source.len()).filter(|i| !bad.contains(i)).map(|i| i as u32).collect();
        if !usable.is_empty() {
            self.usable = Some(usable);
        }
    }

    /// Use buffer B (recovered from `buffer.jsonl` by the caller), appending to `log`.
    pub fn attach_buffer(&mut self, buffer: SceneBuffer, log: Option<BufferLog>) {
        self.buffer = Some(buffer);
        self.buffer_log = log;
    }

    /// p_B now.
    pub fn p_buffer(&self) -> f32 {
        self.cfg.p_buffer_at(self.schedule_progress())
    }

    /// Where the λ and p_B schedules stand, in [0, 1]: the gate's clock, or env steps over the
    /// budget without one.
    pub fn schedule_progress(&self) -> f32 {
        match &self.gate {
            Some(g) => g.progress(),
            None => self.cfg.progress(self.env_steps),
        }
    }

    /// Offer candidates to B; returns how many were stored. Invalid candidates are refused
    /// before anything is stored (the caller checked them); a failing log write is reported
    /// and the entries stay in memory.
    pub fn push_buffer(&mut self, entries: Vec<BufferEntry>, stats: Option<v1::PerturberStats>) -> u64 {
        if let Some(mut s) = stats {
            let prev = self.perturber_stats.as_ref().map_or(0, |p| p.reports);
            // A restarted perturber counts from 0 again.
            let new = if s.reports >= prev { s.reports - prev } else { s.reports };
            self.pagg.add(&s, new);
            // A push without new reports keeps showing the last window's figures.
            if new == 0
                && let Some(old) = &self.perturber_stats
            {
                s.delta_xi_mean = old.delta_xi_mean;
                s.delta_xi_std = old.delta_xi_std;
                s.xi_per_mean = old.xi_per_mean;
                s.xi_org_mean = old.xi_org_mean;
                s.infeasible_fraction = old.infeasible_fraction;
                s.delta_xi_hist = old.delta_xi_hist.clone();
            }
            self.perturber_stats = Some(s);
        }
        let Some(buf) = self.buffer.as_mut() else { return 0 };
        let out = buf.insert_batch(entries);
        if let Some(log) = self.buffer_log.as_mut()
            && let Err(e) = log.append_batch(&out.accepted)
        {
            tracing::error!("cannot append to buffer.jsonl: {e}");
        }
        out.accepted.len() as u64
    }

    /// Admit a worker. A run has one learner and one perturber: a Join for either role under
    /// another name while one is live is refused (a restarted worker joins under its old name
    /// and replaces its entry; a lapsed one expires after its lease). Without this any local
    /// process could take over the perturber's address and stop every perturbation.
    pub fn join(&mut self, role: v1::Role, name: String, addr: Option<String>) -> Result<u64, JoinRefused> {
        if matches!(role, v1::Role::Learner | v1::Role::Perturber)
            && let Some((id, m)) = self.members.iter().find(|(_, m)| m.role == role && m.name != name)
        {
            return Err(JoinRefused::Taken(format!(
                "role: this run already has a live {} ({:?}, worker {id}); one per run (a restarted worker joins under its old name)",
                role_name(role),
                m.name
            )));
        }
        // A restarted worker re-joins under the same name: drop its old entry.
        self.members.retain(|_, m| !(m.name == name && m.role == role));
        if self.members.len() >= crate::limits::MAX_MEMBERS {
            return Err(JoinRefused::Exhausted(format!(
                "this run has {} live members, the most it takes; a lapsed lease frees a place",
                self.members.len()
            )));
        }
        let id = self.next_worker;
        self.next_worker += 1;
        let now = Instant::now();
        self.members.insert(
            id,
            Member { role, name, last_seen: now, peer: None, joined: now, addr, host: None, transport: None },
        );
        self.refresh_perturber_addr();
        Ok(id)
    }

    /// The live perturber's and learner's addresses, from their member entries (so each goes
    /// when its entry does).
    fn refresh_perturber_addr(&mut self) {
        let addr_of = |role: v1::Role| {
            self.members
                .values()
                .filter(|m| m.role == role && m.addr.is_some())
                .max_by_key(|m| m.joined)
                .and_then(|m| m.addr.clone())
        };
        self.perturber_addr = addr_of(v1::Role::Perturber);
        self.learner_relay_addr = addr_of(v1::Role::Learner);
    }

    /// Is `id` a live member with role `want`?
    pub fn check_member(&self, id: u64, want: v1::Role) -> Result<(), MemberError> {
        if id == 0 {
            return Err(MemberError::Unset);
        }
        match self.members.get(&id) {
            None => Err(MemberError::Unknown(id)),
            Some(m) if m.role != want => {
                Err(MemberError::WrongRole { id, is: role_name(m.role), want: role_name(want) })
            }
            Some(_) => Ok(()),
        }
    }

    /// Renew a lease; false when the worker is unknown (it must re-join).
    pub fn heartbeat(&mut self, id: u64) -> bool {
        match self.members.get_mut(&id) {
            Some(m) => {
                m.last_seen = Instant::now();
                true
            }
            None => false,
        }
    }

    /// Drop members whose lease lapsed.
    pub fn expire(&mut self) {
        let lease = std::time::Duration::from_millis(self.cfg.coordinator.lease_ms as u64);
        self.members.retain(|_, m| m.last_seen.elapsed() <= lease);
        self.refresh_perturber_addr();
    }

    /// The latest `metrics.csv` row that had episodes to speak for.
    pub fn last_row(&self) -> &MetricsRow {
        &self.last_row
    }

    pub fn latest_version(&self) -> u64 {
        self.policies.keys().next_back().copied().unwrap_or(0)
    }

    /// Store a new snapshot; closes the metrics row of the previous version. Versions go up by
    /// exactly one (the first after a start or a resume may be any newer one: a learner resumes
    /// from its checkpoint), and env steps never go back.
    pub fn publish(&mut self, snap: Snapshot) -> Result<(), String> {
        let latest = self.latest_version();
        if snap.version <= latest.max(self.resumed_version) {
            return Err(format!(
                "version: {} is not newer than the latest {}",
                snap.version,
                latest.max(self.resumed_version)
            ));
        }
        if latest > 0 && snap.version != latest + 1 {
            return Err(format!("version: {} skips ahead; the next version is {}", snap.version, latest + 1));
        }
        if let Some(prev) = self.policies.get(&latest)
            && snap.env_steps < prev.env_steps
        {
            return Err(format!("env_steps: {} is fewer than version {latest}'s {}", snap.env_steps, prev.env_steps));
        }
        if latest > 0 {
            // The update that made this snapshot trained on the latest version's samples.
            self.close_version(latest, snap.ppo);
        }
        self.version_started = Instant::now();
        self.version_env_steps = self.env_steps;
        self.policies.insert(snap.version, snap);
        while self.policies.len() > KEEP_SNAPSHOTS {
            let first = *self.policies.keys().next().unwrap_or(&0);
            self.policies.remove(&first);
        }
        Ok(())
    }

    fn close_version(&mut self, version: u64, ppo: Option<v1::PpoStats>) {
        let dt = self.version_started.elapsed().as_secs_f64().max(1e-9);
        let a = self.agg;
        let row = MetricsRow {
            version,
            env_steps: self.env_steps,
            km: self.km,
            sps: (self.env_steps - self.version_env_steps) as f64 / dt,
            episodes: a.episodes,
            mean_return: a.mean(a.ret),
            collision_rate: a.mean(a.collided as f64),
            off_road_rate: a.mean(a.off_road as f64),
            goal_rate: a.mean(a.goal as f64),
            nc: a.mean(a.nc),
            dac: a.mean(a.dac),
            ttc: a.mean(a.ttc),
            ep: a.mean(a.ep),
            elapsed_s: self.started.elapsed().as_secs_f64(),
            perturber: self.perturber_row(),
            buffer_size: self.buffer.as_ref().map_or(0, |b| b.len() as u64),
            p_buffer: self.p_buffer() as f64,
            collision_at_fault: a.mean(a.at_fault as f64),
            collision_vehicle: a.mean((a.collided - a.vru) as f64),
            collision_vru: a.mean(a.vru as f64),
            collision_rear_ended: a.mean(a.rear_ended as f64),
            goal_rate_original: (a.original > 0).then(|| a.original_goal as f64 / a.original as f64),
            schedule_progress: self.schedule_progress() as f64,
            perturbed_share: a.mean((a.episodes - a.original) as f64),
            ppo,
        };
        self.pagg = PerturberAgg::default();
        if let Some(rd) = &self.rundir
            && let Err(e) = rd.append_metrics(&row)
        {
            tracing::error!("cannot append to metrics.csv: {e}");
        }
        // Stats show the latest version that has episodes to speak for.
        if a.episodes > 0 {
            self.history.push(&row);
            self.last_row = row;
        }
        self.agg = EpisodeAgg::default();
    }

    fn perturber_row(&self) -> Option<PerturberRow> {
        let s = self.perturber_stats.as_ref()?;
        let g = &self.pagg;
        let t = |i: usize| s.selected_types.get(i).copied().unwrap_or(0);
        let selected_types = [t(0), t(1), t(2)];
        if g.reports == 0 {
            return Some(PerturberRow { lambda: s.lambda, updates: s.updates, selected_types, ..Default::default() });
        }
        let n = g.reports as f64;
        let mean = g.dxi / n;
        Some(PerturberRow {
            reports: g.reports,
            xi_per: g.xi_per / n,
            xi_org: g.xi_org / n,
            delta_xi: mean,
            delta_xi_std: (g.dxi_sq / n - mean * mean).max(0.0).sqrt(),
            lambda: s.lambda,
            updates: s.updates,
            infeasible_fraction: g.infeasible / n,
            selected_types,
            delta_xi_hist: g.hist.to_vec(),
        })
    }

    /// Draw `count` scene assignments from D ∪ B: each comes from B with probability p_B (when
    /// B holds anything) and then carries its stored z as `base`.
    pub fn sample(&mut self, count: u32) -> Result<Vec<v1::SceneAssignment>, String> {
        let n = self.source.len() as u64;
        let progress = self.schedule_progress();
        let p_b = self.cfg.p_buffer_at(progress);
        let mut out = Vec::with_capacity(count as usize);
        for _ in 0..count {
            let from_b = p_b > 0.0 && self.rng.f32() < p_b;
            if from_b
                && let Some(b) = self.buffer.as_ref()
                && let Some(e) = b.sample(self.rng.next_u64())
            {
                out.push(v1::SceneAssignment {
                    scene_id: e.scene_id.clone(),
                    seed: self.rng.next_u64(),
                    scene_index: e.scene_index,
                    base: Some(tpsp_proto::convert::perturbation_to_proto(&e.z)),
                    as_drawn: false,
                });
                self.drawn_from_buffer += 1;
                continue;
            }
            let idx = match &self.usable {
                // Sampling is the same as without the check when every scene loads.
                None => self.rng.below(n),
                Some(u) => u[self.rng.below(u.len() as u64) as usize] as u64,
            };
            let scene_id = self.source.id(idx as usize).map_err(|e| e.to_string())?;
            let seed = self.rng.next_u64();
            let as_drawn = self.cfg.buffer.runs_as_drawn(seed, progress);
            out.push(v1::SceneAssignment { scene_id, seed, scene_index: idx, base: None, as_drawn });
            self.drawn_from_data += 1;
        }
        Ok(out)
    }

    /// The id of scene `idx` of D.
    /// The run's scene source D (shared; loading from it needs no lock on the core).
    pub fn source(&self) -> Arc<SceneSource> {
        Arc::clone(&self.source)
    }

    pub fn scene_id(&self, idx: usize) -> Option<String> {
        self.source.id(idx).ok()
    }

    /// Number of scenes in the run's source D.
    pub fn source_len(&self) -> usize {
        self.source.len()
    }

    /// Check an actor's report against what its envs can have produced since its last one:
    /// at most `actor.num_envs × actor.chunk_steps` env steps (one chunk), episodes no longer
    /// than the episode limit, whose lengths fit in those steps plus what each env carried in,
    /// with a return and a distance within what the reward config and the dynamics allow.
    pub fn check_report(&self, episodes: &[tpsp_proto::convert::EpisodeReport], env_steps: u64) -> Result<(), String> {
        let b = ReportBounds::of(&self.cfg);
        if env_steps > b.max_env_steps {
            return Err(format!(
                "env_steps: {env_steps} is more than one chunk of this run can hold ({} envs × {} steps = {})",
                self.cfg.actor.num_envs, self.cfg.actor.chunk_steps, b.max_env_steps
            ));
        }
        let mut steps = 0u64;
        for (i, e) in episodes.iter().enumerate() {
            if e.length as u64 > b.max_length {
                return Err(format!("episodes[{i}].length: {} is longer than an episode ({})", e.length, b.max_length));
            }
            if e.episode_return.abs() as f64 > b.max_abs_return {
                return Err(format!(
                    "episodes[{i}].episode_return: {} is beyond what this run's rewards can pay (|R| ≤ {:.1})",
                    e.episode_return, b.max_abs_return
                ));
            }
            if e.km as f64 > b.max_km {
                return Err(format!(
                    "episodes[{i}].km: {} is farther than an episode can drive ({:.2} km)",
                    e.km, b.max_km
                ));
            }
            steps += e.length as u64;
        }
        let carried = self.cfg.actor.num_envs as u64 * b.max_length;
        if steps > env_steps + carried {
            return Err(format!(
                "episodes: their lengths sum to {steps} steps, more than the {env_steps} reported plus {carried} carried in"
            ));
        }
        Ok(())
    }

    pub fn report(&mut self, episodes: &[tpsp_proto::convert::EpisodeReport], env_steps: u64) {
        for e in episodes {
            self.agg.add(e);
            self.km += e.km as f64;
        }
        self.episodes_total += episodes.len() as u64;
        self.env_steps += env_steps;
        if let Some(g) = &mut self.gate {
            g.observe(episodes.iter().filter(|e| !e.perturbed).map(|e| e.goal), env_steps);
        }
    }

    /// Start the held run (see [`Core::hold`]): its clocks (elapsed time, the version's pace)
    /// start now, not when the coordinator did.
    pub fn release(&mut self) {
        if self.hold.take().is_some() {
            self.started = Instant::now();
            self.version_started = Instant::now();
        }
    }

    /// Has the run reached its step budget?
    pub fn budget_reached(&self) -> bool {
        self.env_steps >= self.cfg.run.env_steps
    }

    /// Stats: the last closed version's row, plus live counters.
    pub fn stats(&self) -> v1::Stats {
        let r = &self.last_row;
        let live_dt = self.version_started.elapsed().as_secs_f64().max(1e-9);
        let live_sps = (self.env_steps - self.version_env_steps) as f64 / live_dt;
        v1::Stats {
            run_id: self.run_id.clone(),
            policy_version: self.latest_version(),
            env_steps: self.env_steps,
            km: self.km,
            sps: if r.version == 0 { live_sps } else { r.sps },
            episodes: self.episodes_total,
            mean_return: r.mean_return,
            collision_rate: r.collision_rate,
            off_road_rate: r.off_road_rate,
            goal_rate: r.goal_rate,
            nc: r.nc,
            dac: r.dac,
            ttc: r.ttc,
            ep: r.ep,
            workers: self
                .members
                .iter()
                .map(|(id, m)| v1::WorkerInfo {
                    worker_id: *id,
                    role: m.role as i32,
                    name: m.name.clone(),
                    last_seen_ms: m.last_seen.elapsed().as_millis() as u64,
                    host: m.host.clone().unwrap_or_default(),
                    transport: m.transport.clone().unwrap_or_default(),
                    peer: m.peer.clone().unwrap_or_default(),
                })
                .collect(),
            elapsed_s: self.started.elapsed().as_secs_f64(),
            stopping: self.stopping,
            buffer_size: self.buffer.as_ref().map_or(0, |b| b.len() as u64),
            p_buffer: self.p_buffer() as f64,
            perturber: self.perturber_stats.clone(),
            buffer_xi_mean: self.buffer.as_ref().and_then(|b| b.mean_xi_per()).unwrap_or(0.0) as f64,
        }
    }

    /// Close the current version's row at the end of a run.
    pub fn finish(&mut self) {
        let v = self.latest_version();
        if v > 0 {
            self.close_version(v, None);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tpsp_sim::perturb::{EgoPerturbation, ObjectPerturbation};

    /// The status page's history keeps every row up to the cap, then halves itself and keeps
    /// every second row from then on: rows 1, 3, 5, … once 1,024 have come, so it always spans
    /// the run at an even spacing.
    #[test]
    fn history_thins_to_an_even_spacing_as_it_grows() {
        let row = |v: u64| MetricsRow { version: v, ..Default::default() };
        let mut h = History::default();
        for v in 1..=(HISTORY_POINTS as u64 - 1) {
            h.push(&row(v));
        }
        assert_eq!(h.rows.len(), HISTORY_POINTS - 1);
        h.push(&row(HISTORY_POINTS as u64));
        assert_eq!(h.rows.len(), HISTORY_POINTS / 2);
        assert!(h.rows.iter().enumerate().all(|(i, r)| r.version == 2 * i as u64 + 1));
        // From now on every second row: 1025 is kept, 1026 not, 1027 is.
        for v in HISTORY_POINTS as u64 + 1..=HISTORY_POINTS as u64 + 3 {
            h.push(&row(v));
        }
        let tail: Vec<u64> = h.rows.iter().rev().take(2).map(|r| r.version).collect();
        assert_eq!(tail, [1027, 1025]);
        // 100,000 rows later it still holds at most the cap, spanning all of them.
        for v in 1028..100_000 {
            h.push(&row(v));
        }
        assert!(h.rows.len() <= HISTORY_POINTS);
        assert!(h.rows.last().unwrap().version > 99_000, "{:?}", h.rows.last().map(|r| r.version));
        assert_eq!(h.rows[0].version, 1);
    }

    fn core(budget: u64) -> Core {
        let mut cfg = RunConfig::default();
        cfg.run.env_steps = budget;
        cfg.run.scenes = "gen:*@0..50".into();
        cfg.perturber.enabled = true;
        let source = Arc::new(SceneSource::parse(&cfg.run.scenes).unwrap());
        let mut c = Core::new(cfg, "t".into(), source, None);
        c.attach_buffer(SceneBuffer::new(4), None);
        c
    }

    fn entry(i: u64, xi: f32) -> BufferEntry {
        let z = tpsp_sim::Perturbation::new(
            &[ObjectPerturbation { obj: 1, dv: 0.1 * i as f32, dt_s: 0.0 }],
            EgoPerturbation::default(),
        )
        .unwrap();
        BufferEntry { scene_id: format!("gen/merge/{i}"), scene_index: i, z, xi_per: xi, dxi: 0.1, version: 1 }
    }

    #[test]
    fn the_sampler_mixes_b_in_with_p_b() {
        let mut c = core(1000);
        assert_eq!(c.push_buffer(vec![entry(3, 0.5), entry(7, 0.6)], None), 2);
        // p_B = 0 at the start: everything from D.
        let s = c.sample(200).unwrap();
        assert!(s.iter().all(|a| a.base.is_none()));
        // Half-way through the budget p_B = 0.25; at the end 0.5.
        c.env_steps = 1000;
        assert_eq!(c.p_buffer(), 0.5);
        let s = c.sample(2000).unwrap();
        let from_b: Vec<_> = s.iter().filter(|a| a.base.is_some()).collect();
        assert!((850..1150).contains(&from_b.len()), "{} of 2000 from B", from_b.len());
        assert!(from_b.iter().all(|a| a.scene_index == 3 || a.scene_index == 7));
        assert!(from_b.iter().any(|a| a.scene_index == 3) && from_b.iter().any(|a| a.scene_index == 7));
        let with_z = from_b.iter().find(|a| a.scene_index == 7).unwrap();
        let z = tpsp_proto::convert::perturbation_from_proto(with_z.base.as_ref().unwrap()).unwrap();
        assert_eq!(z, entry(7, 0.6).z);
        // Capacity 4: the lowest ξ goes first.
        c.push_buffer(vec![entry(1, 0.9), entry(2, 0.8), entry(4, 0.7)], None);
        let ids: Vec<u64> = c.buffer.as_ref().unwrap().iter_by_rank().map(|e| e.scene_index).collect();
        assert_eq!(ids, vec![7, 4, 2, 1]);
    }

    #[test]
    fn perturber_stats_aggregate_per_version() {
        let mut c = core(1000);
        let stats = |reports: u64, dxi: f64| v1::PerturberStats {
            reports,
            delta_xi_mean: dxi,
            xi_per_mean: 0.4,
            xi_org_mean: 0.4 - dxi,
            lambda: 0.3,
            ..Default::default()
        };
        c.push_buffer(vec![], Some(stats(10, 0.1)));
        c.push_buffer(vec![], Some(stats(40, 0.2)));
        let row = c.perturber_row().unwrap();
        // 10 reports at 0.1 and 30 at 0.2.
        assert!((row.delta_xi - 0.175).abs() < 1e-9, "{row:?}");
        // E[Δξ²] = (10·0.01 + 30·0.04) / 40; std = √(E[Δξ²] − 0.175²) = 0.0433.
        assert!((row.delta_xi_std - 0.043_301).abs() < 1e-5, "{row:?}");
        // A push without new reports keeps the last figures on show.
        c.push_buffer(vec![], Some(stats(40, 0.0)));
        assert_eq!(c.stats().perturber.unwrap().delta_xi_mean, 0.2);
    }

    fn episode(length: u32, ret: f32, km: f32) -> tpsp_proto::convert::EpisodeReport {
        tpsp_proto::convert::EpisodeReport {
            scene_id: "gen/cut_in/3".into(),
            policy_version: 1,
            episode_return: ret,
            length,
            collided: false,
            off_road: false,
            goal: true,
            truncated: false,
            nc: 1.0,
            dac: 1.0,
            ttc: 1.0,
            ep: 1.0,
            km,
            at_fault: false,
            collided_vru: false,
            rear_ended: false,
            perturbed: false,
        }
    }

    /// A core over 50 generated scenes, a 10,000-step budget, a perturber and the schedule gate
    /// at 0.8 over 50 episodes, with `edit` applied to its config.
    fn gated_core(edit: impl FnOnce(&mut RunConfig)) -> Core {
        let mut cfg = RunConfig::default();
        cfg.run.env_steps = 10_000;
        cfg.run.scenes = "gen:*@0..50".into();
        cfg.perturber.enabled = true;
        cfg.buffer.gate_goal_rate = 0.8;
        cfg.buffer.gate_window = 50;
        edit(&mut cfg);
        let source = Arc::new(SceneSource::parse(&cfg.run.scenes).unwrap());
        Core::new(cfg, "t".into(), source, None)
    }

    /// With `buffer.gate_goal_rate`, p_B follows the gate's clock: it rises while the
    /// unperturbed episodes reach their goals, stands still on perturbed ones alone (the
    /// window is empty), and falls back when they stop; the rows say where it stood.
    #[test]
    fn the_schedule_gate_drives_p_b() {
        let mut c = gated_core(|_| {});
        let snap = |version: u64| Snapshot { version, env_steps: 0, bytes: Arc::new(vec![1]), ppo: None };
        c.publish(snap(1)).unwrap();
        let ep = |goal: bool, perturbed: bool| tpsp_proto::convert::EpisodeReport {
            goal,
            perturbed,
            ..episode(10, 0.0, 0.0)
        };
        let perturbed: Vec<_> = (0..50).map(|_| ep(false, true)).collect();
        c.report(&perturbed, 2_000);
        assert_eq!((c.env_steps, c.p_buffer()), (2_000, 0.0), "no unperturbed episode yet: the clock stands");
        let reached: Vec<_> = (0..50).map(|_| ep(true, false)).collect();
        c.report(&reached, 2_000);
        // Clock 2,000 of 10,000: p_B = 0.5 × 0.2.
        assert!((c.p_buffer() - 0.1).abs() < 1e-6, "{}", c.p_buffer());
        let missed: Vec<_> = (0..20).map(|_| ep(false, false)).collect();
        c.report(&missed, 1_000);
        // 30 of 50 = 0.6 < 0.8: back to 1,000.
        assert!((c.p_buffer() - 0.05).abs() < 1e-6, "{}", c.p_buffer());
        assert_eq!(c.env_steps, 5_000, "env steps and the budget do not move back");
        c.publish(snap(2)).unwrap();
        c.report(&[ep(true, false), ep(false, true)], 0);
        c.publish(snap(3)).unwrap();
        let row = &c.last_row;
        assert_eq!(row.goal_rate_original, Some(1.0), "one unperturbed episode, reached");
        assert_eq!(row.perturbed_share, 0.5, "one of the two episodes ran perturbed");
        assert!((row.goal_rate - 0.5).abs() < 1e-9);
        assert!((row.schedule_progress - 0.1).abs() < 1e-6, "{}", row.schedule_progress);
        // A resumed coordinator takes the clock from the last row, not from env steps.
        let mut r = core(10_000);
        r.gate = Some(crate::gate::ScheduleGate::new(0.8, 50, 10_000));
        r.resume_from(crate::rundir::ResumePoint {
            env_steps: 9_000,
            schedule_progress: Some(0.3),
            ..Default::default()
        });
        assert!((r.schedule_progress() - 0.3).abs() < 1e-6);
    }

    /// With the gate on, the scenes from D that run as drawn follow its clock: all of them at
    /// clock 0, `original_share` of them once the clock passes `gate_ramp`, and all again when
    /// the gate walks the clock back to 0.
    #[test]
    fn the_schedule_gate_takes_g_phis_share_of_d_back_with_its_clock() {
        let mut c = gated_core(|cfg| {
            cfg.buffer.original_share = 0.5;
            cfg.buffer.gate_ramp = 0.1;
        });
        c.publish(Snapshot { version: 1, env_steps: 0, bytes: Arc::new(vec![1]), ppo: None }).unwrap();
        let share = |c: &mut Core| {
            let a = c.sample(4_000).unwrap();
            assert!(a.iter().all(|s| s.base.is_none()), "B is empty");
            a.iter().filter(|s| s.as_drawn).count() as f64 / a.len() as f64
        };
        assert_eq!(share(&mut c), 1.0, "clock 0: every scene from D runs as drawn");
        let ep = |goal: bool| tpsp_proto::convert::EpisodeReport { goal, ..episode(10, 0.0, 0.0) };
        c.report(&(0..50).map(|_| ep(true)).collect::<Vec<_>>(), 500);
        // Clock 500 of 10,000 = 0.05, half of the ramp: 1 − 0.5 × 0.5 = 0.75 as drawn.
        let s = share(&mut c);
        assert!((s - 0.75).abs() < 0.03, "{s}");
        c.report(&[ep(true)], 1_500);
        let s = share(&mut c);
        assert!((s - 0.5).abs() < 0.03, "clock 0.2, past the ramp: original_share; got {s}");
        // 25 of the last 50 reached: below 0.8, the clock walks back past 0 and clamps there.
        c.report(&(0..25).map(|_| ep(false)).collect::<Vec<_>>(), 5_000);
        assert_eq!(c.schedule_progress(), 0.0);
        assert_eq!(share(&mut c), 1.0, "the gate closed: G_φ's share of D is back to 0");
    }

    /// The learner's relay address is its Join's, and goes with its member entry.
    #[test]
    fn the_learner_relay_address_follows_the_learner() {
        let mut c = core(1000);
        c.join(v1::Role::Learner, "learner-0".into(), None).unwrap();
        assert_eq!(c.learner_relay_addr, None, "a learner without a relay");
        c.join(v1::Role::Learner, "learner-0".into(), Some("http://10.0.0.2:50063".into())).unwrap();
        assert_eq!(c.learner_relay_addr.as_deref(), Some("http://10.0.0.2:50063"));
        assert_eq!(c.perturber_addr, None, "the learner's address is not the perturber's");
        c.cfg.coordinator.lease_ms = 0;
        std::thread::sleep(std::time::Duration::from_millis(5));
        c.expire();
        assert_eq!(c.learner_relay_addr, None);
    }

    #[test]
    fn one_learner_and_one_perturber_per_run_and_roles_are_checked() {
        let mut c = core(1000);
        let l = c.join(v1::Role::Learner, "learner-0".into(), None).unwrap();
        let p = c.join(v1::Role::Perturber, "perturber-0".into(), Some("http://127.0.0.1:9".into())).unwrap();
        let a = c.join(v1::Role::Actor, "actor-0".into(), None).unwrap();
        let a2 = c.join(v1::Role::Actor, "actor-1".into(), None).unwrap();
        assert_ne!(a, a2, "actors are many");
        // A second perturber under another name would take over the perturbations.
        let e = c.join(v1::Role::Perturber, "evil".into(), Some("http://127.0.0.1:1".into())).unwrap_err();
        assert!(matches!(&e, JoinRefused::Taken(m) if m.contains("already has a live perturber")), "{e}");
        assert_eq!(c.perturber_addr.as_deref(), Some("http://127.0.0.1:9"));
        assert!(c.join(v1::Role::Learner, "learner-x".into(), None).is_err());
        // A restart under the old name replaces the entry (and the address).
        let p2 = c.join(v1::Role::Perturber, "perturber-0".into(), Some("http://127.0.0.1:10".into())).unwrap();
        assert!(c.check_member(p, v1::Role::Perturber).is_err() && c.check_member(p2, v1::Role::Perturber).is_ok());
        assert_eq!(c.perturber_addr.as_deref(), Some("http://127.0.0.1:10"));
        assert_eq!(c.check_member(0, v1::Role::Actor), Err(MemberError::Unset));
        assert_eq!(c.check_member(999, v1::Role::Actor), Err(MemberError::Unknown(999)));
        assert!(matches!(c.check_member(a, v1::Role::Learner), Err(MemberError::WrongRole { is: "actor", .. })));
        assert!(c.check_member(l, v1::Role::Learner).is_ok());
        // The address goes with the member: once its lease lapses nothing points at it.
        c.cfg.coordinator.lease_ms = 0;
        std::thread::sleep(std::time::Duration::from_millis(5));
        c.expire();
        assert_eq!(c.perturber_addr, None);
        assert!(c.join(v1::Role::Perturber, "another".into(), None).is_ok(), "a lapsed one holds no slot");
    }

    #[test]
    fn a_run_takes_at_most_max_members_and_a_rejoin_under_the_same_name_needs_no_place() {
        let mut c = core(1000);
        for i in 0..crate::limits::MAX_MEMBERS {
            c.join(v1::Role::Actor, format!("actor-{i}"), None).unwrap();
        }
        let e = c.join(v1::Role::Actor, "one-too-many".into(), None).unwrap_err();
        assert!(matches!(&e, JoinRefused::Exhausted(m) if m.contains("1024 live members")), "{e}");
        assert_eq!(tonic::Status::from(e).code(), tonic::Code::ResourceExhausted);
        // A restarted worker replaces its own entry, so it always gets back in.
        c.join(v1::Role::Actor, "actor-7".into(), None).unwrap();
    }

    #[test]
    fn versions_go_up_by_one_and_a_resume_continues_the_counters() {
        let snap = |version: u64, env_steps: u64| Snapshot { version, env_steps, bytes: Arc::new(vec![1]), ppo: None };
        let mut c = core(1000);
        c.publish(snap(1, 0)).unwrap();
        assert!(c.publish(snap(1, 0)).unwrap_err().contains("not newer"));
        assert!(c.publish(snap(3, 0)).unwrap_err().contains("next version is 2"));
        c.publish(snap(2, 100)).unwrap();
        assert!(c.publish(snap(3, 99)).unwrap_err().contains("env_steps"));
        // A resumed coordinator holds no snapshot: any version past its metrics.csv is next.
        let mut r = core(1000);
        r.resume_from(crate::rundir::ResumePoint {
            version: 40,
            env_steps: 319_488,
            km: 12.5,
            episodes: 900,
            elapsed_s: 30.0,
            schedule_progress: None,
        });
        assert!(r.publish(snap(12, 0)).unwrap_err().contains("latest 40"));
        r.publish(snap(41, 0)).unwrap();
        assert_eq!((r.env_steps, r.episodes_total, r.km), (319_488, 900, 12.5));
        assert!(r.started.elapsed().as_secs_f64() >= 30.0);
        r.report(&[episode(80, 1.0, 0.1)], 2048);
        assert_eq!(r.env_steps, 321_536, "counted on from where the run stopped");
    }

    #[test]
    fn reports_are_held_to_what_the_actor_can_have_produced() {
        let c = core(1000);
        let chunk = c.cfg.actor.num_envs as u64 * c.cfg.actor.chunk_steps as u64;
        let b = ReportBounds::of(&c.cfg);
        assert_eq!(b.max_env_steps, chunk);
        assert!(c.check_report(&[episode(80, 2.5, 0.1)], chunk).is_ok());
        // ReportEpisodes with 2^63 env steps "finished" a run; 2.69e38 went into metrics.csv.
        assert!(c.check_report(&[], 1 << 63).unwrap_err().starts_with("env_steps"));
        assert!(c.check_report(&[episode(80, 2.69e38, 0.1)], chunk).unwrap_err().contains("episode_return"));
        assert!(c.check_report(&[episode(80, 1.0, 50.0)], chunk).unwrap_err().contains("km"));
        assert!(c.check_report(&[episode(500, 1.0, 0.1)], chunk).unwrap_err().contains("length"));
        // 4,096 full-length episodes from one small report cannot have happened.
        let many = vec![episode(80, 1.0, 0.1); 4096];
        assert!(c.check_report(&many, 64).unwrap_err().starts_with("episodes"));
        // The bound holds what the rewards can pay: 80 steps of every per-step cost, the
        // one-off terms and the shaping (d_0 ≥ 10 m, at most 800 m driven).
        let rw = &c.cfg.sim.reward;
        let hand = 80.0
            * (rw.per_step.abs() + rw.off_road.abs() + rw.ttc_violation.abs() + rw.ttc_margin.abs() + rw.accel.abs())
                as f64
            + (rw.collision.abs() + rw.goal.abs() + rw.timeout.abs() + rw.ttc_first.abs()) as f64
            + rw.goal_progress.abs() as f64 * (1.0 + 800.0 / 10.0);
        assert!((b.max_abs_return - hand).abs() < 1e-3, "{} vs {hand}", b.max_abs_return);
    }

    #[test]
    fn scenes_left_out_are_never_drawn() {
        let mut c = core(1000);
        c.cfg.buffer.p_end = 0.0;
        let n = c.source_len();
        c.exclude_scenes(&(0..n - 1).collect::<Vec<_>>());
        for a in c.sample(64).unwrap() {
            assert_eq!(a.scene_index as usize, n - 1);
        }
    }
}
