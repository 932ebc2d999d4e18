//! The coordinator's synchronous core: membership and leases, the policy snapshot store, the
//! scene sampler over D, and per-version episode statistics that become `metrics.csv` rows.
//! The gRPC service ([`crate::service`]) is a thin layer over it.

use crate::rundir::{MetricsRow, RunDir};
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
}

#[derive(Clone, Debug)]
pub struct Snapshot {
    pub version: u64,
    pub env_steps: u64,
    pub bytes: Arc<Vec<u8>>,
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
    }
    fn mean(&self, v: f64) -> f64 {
        if self.episodes == 0 { 0.0 } else { v / self.episodes as f64 }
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
    pub policies: BTreeMap<u64, Snapshot>,
    source: Arc<SceneSource>,
    rng: Rng,
    /// Episodes since the last version, and of the version before it (the one shown in stats).
    agg: EpisodeAgg,
    last_row: MetricsRow,
    pub env_steps: u64,
    pub km: f64,
    pub episodes_total: u64,
    version_started: Instant,
    version_env_steps: u64,
    rundir: Option<RunDir>,
    pub stopping: bool,
}

impl Core {
    pub fn new(cfg: RunConfig, run_id: String, source: Arc<SceneSource>, rundir: Option<RunDir>) -> Core {
        let seed = cfg.run.seed;
        Core {
            cfg,
            run_id,
            started: Instant::now(),
            next_worker: 1,
            members: HashMap::new(),
            policies: BTreeMap::new(),
            source,
            rng: Rng::stream(seed, 0xC00D),
            agg: EpisodeAgg::default(),
            last_row: MetricsRow::default(),
            env_steps: 0,
            km: 0.0,
            episodes_total: 0,
            version_started: Instant::now(),
            version_env_steps: 0,
            rundir,
            stopping: false,
        }
    }

    pub fn join(&mut self, role: v1::Role, name: String) -> u64 {
        // A restarted worker re-joins under the same name: drop its old entry.
        self.members.retain(|_, m| !(m.name == name && m.role == role));
        let id = self.next_worker;
        self.next_worker += 1;
        self.members.insert(id, Member { role, name, last_seen: Instant::now() });
        id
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
    }

    pub fn latest_version(&self) -> u64 {
        self.policies.keys().next_back().copied().unwrap_or(0)
    }

    /// Store a new snapshot; closes the metrics row of the previous version.
    pub fn publish(&mut self, snap: Snapshot) -> Result<(), String> {
        let latest = self.latest_version();
        if snap.version <= latest {
            return Err(format!("version: {} is not newer than the latest {latest}", snap.version));
        }
        if latest > 0 {
            self.close_version(latest);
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

    fn close_version(&mut self, version: u64) {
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
        };
        if let Some(rd) = &self.rundir
            && let Err(e) = rd.append_metrics(&row)
        {
            tracing::error!("cannot append to metrics.csv: {e}");
        }
        // Stats show the latest version that has episodes to speak for.
        if a.episodes > 0 {
            self.last_row = row;
        }
        self.agg = EpisodeAgg::default();
    }

    /// Draw `count` scene assignments from D.
    pub fn sample(&mut self, count: u32) -> Result<Vec<v1::SceneAssignment>, String> {
        let n = self.source.len() as u64;
        let mut out = Vec::with_capacity(count as usize);
        for _ in 0..count {
            let idx = self.rng.below(n);
            let scene_id = self.source.id(idx as usize).map_err(|e| e.to_string())?;
            out.push(v1::SceneAssignment { scene_id, seed: self.rng.next_u64(), scene_index: idx });
        }
        Ok(out)
    }

    pub fn report(&mut self, episodes: &[tpsp_proto::convert::EpisodeReport], env_steps: u64) {
        for e in episodes {
            self.agg.add(e);
            self.km += e.km as f64;
        }
        self.episodes_total += episodes.len() as u64;
        self.env_steps += env_steps;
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
                })
                .collect(),
            elapsed_s: self.started.elapsed().as_secs_f64(),
            stopping: self.stopping,
        }
    }

    /// Close the current version's row at the end of a run.
    pub fn finish(&mut self) {
        let v = self.latest_version();
        if v > 0 {
            self.close_version(v);
        }
    }
}
