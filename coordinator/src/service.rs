//! The `tpsp.v1.Coordinator` gRPC service over [`Core`](crate::state::Core). Every request is
//! converted and checked at the boundary; bad input gets `INVALID_ARGUMENT` naming the field.
//! Mutating calls need `authorization: Bearer <token>` when a token is configured.

use crate::state::{Core, MAX_SNAPSHOT_BYTES, MemberError, Snapshot};
use std::pin::Pin;
use std::sync::{Arc, Mutex, MutexGuard};
use tokio::sync::watch;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use tpsp_proto::convert::{EpisodeReport, JoinInfo, SampleRequest};
use tpsp_proto::v1;

/// Policy chunks are sent in pieces of this size.
pub const POLICY_CHUNK_BYTES: usize = 256 << 10;

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

/// Shared service state.
#[derive(Debug, Clone)]
pub struct CoordinatorService {
    core: Arc<Mutex<Core>>,
    token: Option<String>,
    run_id_hash: u64,
    policy_tx: Arc<watch::Sender<v1::PolicyVersion>>,
}

pub use tpsp_proto::chunk::run_id_hash;

impl CoordinatorService {
    pub fn new(core: Core) -> CoordinatorService {
        let token = core.cfg.effective_token();
        let run_id_hash = run_id_hash(&core.run_id);
        let (policy_tx, _) = watch::channel(v1::PolicyVersion { version: 0, env_steps: 0 });
        CoordinatorService { core: Arc::new(Mutex::new(core)), token, run_id_hash, policy_tx: Arc::new(policy_tx) }
    }

    /// The core, for the `up` loop (progress, budget, shutdown).
    /// The shared state, for the HTTP side (`/metrics`).
    pub fn core_handle(&self) -> Arc<Mutex<Core>> {
        self.core.clone()
    }

    pub fn core(&self) -> MutexGuard<'_, Core> {
        // A panic while holding the lock would poison it; the state is still consistent
        // (every mutation is a few plain assignments), so keep serving.
        self.core.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn authorize<T>(&self, req: &Request<T>) -> Result<(), Status> {
        tpsp_proto::client::check_bearer(self.token.as_deref(), req)
    }
}

#[tonic::async_trait]
impl v1::coordinator_server::Coordinator for CoordinatorService {
    async fn join(&self, req: Request<v1::JoinRequest>) -> Result<Response<v1::JoinReply>, Status> {
        self.authorize(&req)?;
        let remote = req.remote_addr();
        let peer = remote.map(|a| a.to_string());
        let r = req.into_inner();
        let expected = {
            let c = self.core();
            c.cfg.sim.obs.hash()
        };
        if r.obs_layout_hash != 0 && r.obs_layout_hash != expected {
            return Err(Status::invalid_argument(format!(
                "obs_layout_hash: {:#x} does not match the run's {expected:#x}",
                r.obs_layout_hash
            )));
        }
        let info = JoinInfo::try_from(r)?;
        let mut c = self.core();
        if let Some(ip) = remote.map(|a| a.ip()) {
            c.join_limiter.allow(ip, std::time::Instant::now()).map_err(Status::resource_exhausted)?;
        }
        let id = c.join(info.role.into(), info.name.clone(), info.advertise_addr.clone())?;
        if let Some(m) = c.members.get_mut(&id) {
            m.peer = peer;
            m.host = info.host.clone();
            m.transport = info.transport.clone();
        }
        tracing::info!(worker_id = id, role = ?info.role, name = %info.name, "joined");
        Ok(Response::new(v1::JoinReply {
            worker_id: id,
            run_id: c.run_id.clone(),
            run_id_hash: self.run_id_hash,
            lease_ms: c.cfg.coordinator.lease_ms,
            config_toml: c.cfg.to_toml(),
        }))
    }

    async fn heartbeat(&self, req: Request<v1::HeartbeatRequest>) -> Result<Response<v1::HeartbeatReply>, Status> {
        self.authorize(&req)?;
        let r = req.into_inner();
        let id = r.worker_id;
        let transport = tpsp_proto::convert::check_transport(&r.transport)?;
        let mut c = self.core();
        if !c.heartbeat(id) {
            return Err(Status::not_found(format!("worker_id: {id} is not a member (lease lapsed?); join again")));
        }
        if let Some(t) = transport
            && let Some(m) = c.members.get_mut(&id)
        {
            m.transport = Some(t);
        }
        Ok(Response::new(v1::HeartbeatReply {
            lease_ms: c.cfg.coordinator.lease_ms,
            stop: c.stopping,
            latest_policy_version: c.latest_version(),
            perturber_addr: c.perturber_addr.clone().unwrap_or_default(),
            learner_relay_addr: c.learner_relay_addr.clone().unwrap_or_default(),
        }))
    }

    async fn publish_policy(
        &self,
        req: Request<Streaming<v1::PolicyChunk>>,
    ) -> Result<Response<v1::PublishPolicyReply>, Status> {
        self.authorize(&req)?;
        let mut stream = req.into_inner();
        let first = stream.message().await?.ok_or_else(|| Status::invalid_argument("stream: no chunks"))?;
        if first.version == 0 {
            return Err(Status::invalid_argument("version: must be ≥ 1"));
        }
        if first.total_bytes == 0 || first.total_bytes > MAX_SNAPSHOT_BYTES {
            return Err(Status::invalid_argument(format!(
                "total_bytes: {} is not in 1..={MAX_SNAPSHOT_BYTES}",
                first.total_bytes
            )));
        }
        if let Some(p) = &first.ppo {
            check_ppo_stats(p)?;
        }
        self.core().check_member(first.worker_id, v1::Role::Learner).map_err(member_status)?;
        let (version, env_steps, total, ppo) = (first.version, first.env_steps, first.total_bytes, first.ppo);
        let mut bytes = Vec::with_capacity(first.total_bytes as usize);
        let mut chunk = Some(first);
        while let Some(c) = chunk.take() {
            if c.offset != bytes.len() as u64 {
                return Err(Status::invalid_argument(format!("offset: expected {}, got {}", bytes.len(), c.offset)));
            }
            if bytes.len() as u64 + c.data.len() as u64 > MAX_SNAPSHOT_BYTES {
                return Err(Status::invalid_argument("data: the snapshot outgrows total_bytes"));
            }
            bytes.extend_from_slice(&c.data);
            chunk = stream.message().await?;
        }
        if bytes.len() as u64 != total {
            return Err(Status::invalid_argument(format!("total_bytes: announced {total}, received {}", bytes.len())));
        }
        // Every actor and the perturber load what is accepted here: parse it first (a garbage
        // snapshot used to crash-loop the learner that fetched it back, and end the run).
        let layout = self.core().cfg.sim.obs;
        let bytes = tokio::task::spawn_blocking(move || check_snapshot(bytes, version, &layout))
            .await
            .map_err(|e| Status::internal(format!("snapshot check: {e}")))??;
        let mut c = self.core();
        c.publish(Snapshot { version, env_steps, bytes: Arc::new(bytes), ppo }).map_err(Status::invalid_argument)?;
        drop(c);
        self.policy_tx.send_replace(v1::PolicyVersion { version, env_steps });
        tracing::info!(version, "policy published");
        Ok(Response::new(v1::PublishPolicyReply { version }))
    }

    type FetchPolicyStream = BoxStream<v1::PolicyChunk>;

    async fn fetch_policy(
        &self,
        req: Request<v1::FetchPolicyRequest>,
    ) -> Result<Response<Self::FetchPolicyStream>, Status> {
        let want = req.into_inner().version;
        let snap = {
            let c = self.core();
            let v = if want == 0 { c.latest_version() } else { want };
            c.policies.get(&v).cloned()
        };
        let snap = snap.ok_or_else(|| {
            if want == 0 {
                Status::not_found("no policy has been published yet")
            } else {
                Status::not_found(format!("version: {want} is not held (too old, or not yet published)"))
            }
        })?;
        let total = snap.bytes.len() as u64;
        let chunks: Vec<Result<v1::PolicyChunk, Status>> = snap
            .bytes
            .chunks(POLICY_CHUNK_BYTES)
            .enumerate()
            .map(|(i, d)| {
                Ok(v1::PolicyChunk {
                    version: snap.version,
                    total_bytes: total,
                    offset: (i * POLICY_CHUNK_BYTES) as u64,
                    data: d.to_vec(),
                    env_steps: snap.env_steps,
                    ppo: None,
                    worker_id: 0,
                })
            })
            .collect();
        Ok(Response::new(Box::pin(tokio_stream::iter(chunks))))
    }

    type WatchPolicyStream = BoxStream<v1::PolicyVersion>;

    async fn watch_policy(
        &self,
        req: Request<v1::WatchPolicyRequest>,
    ) -> Result<Response<Self::WatchPolicyStream>, Status> {
        let after = req.into_inner().after_version;
        let rx = self.policy_tx.subscribe();
        let stream = tokio_stream::wrappers::WatchStream::new(rx).filter(move |v| v.version > after).map(Ok);
        Ok(Response::new(Box::pin(stream)))
    }

    async fn sample_scenes(
        &self,
        req: Request<v1::SampleScenesRequest>,
    ) -> Result<Response<v1::SampleScenesReply>, Status> {
        self.authorize(&req)?;
        let r = SampleRequest::try_from(req.into_inner())?;
        let mut c = self.core();
        c.check_member(r.worker_id, v1::Role::Actor).map_err(member_status)?;
        if let Some(why) = &c.hold {
            return Err(tpsp_proto::convert::not_started(why));
        }
        let scenes = c.sample(r.count).map_err(Status::internal)?;
        Ok(Response::new(v1::SampleScenesReply { scenes }))
    }

    async fn report_episodes(
        &self,
        req: Request<v1::ReportEpisodesRequest>,
    ) -> Result<Response<v1::ReportEpisodesReply>, Status> {
        self.authorize(&req)?;
        let r = req.into_inner();
        let episodes = r
            .episodes
            .into_iter()
            .enumerate()
            .map(|(i, e)| {
                EpisodeReport::try_from(e).map_err(|fe| Status::invalid_argument(format!("episodes[{i}].{fe}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut c = self.core();
        c.check_member(r.worker_id, v1::Role::Actor).map_err(member_status)?;
        c.check_report(&episodes, r.env_steps).map_err(Status::invalid_argument)?;
        c.report(&episodes, r.env_steps);
        Ok(Response::new(v1::ReportEpisodesReply { accepted: episodes.len() as u64 }))
    }

    async fn push_buffer(&self, req: Request<v1::PushBufferRequest>) -> Result<Response<v1::PushBufferReply>, Status> {
        self.authorize(&req)?;
        let r = req.into_inner();
        self.core().check_member(r.worker_id, v1::Role::Perturber).map_err(member_status)?;
        let (num_scenes, zmax) = {
            let c = self.core();
            (c.source_len() as u64, c.cfg.perturber.z_max)
        };
        let id_of = |idx: u64| self.core().scene_id(idx as usize);
        let entries = r
            .candidates
            .iter()
            .enumerate()
            .map(|(i, c)| {
                buffer_entry(c, num_scenes, &zmax, &id_of)
                    .map_err(|e| Status::invalid_argument(format!("candidates[{i}].{e}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        if let Some(s) = &r.stats {
            check_perturber_stats(s).map_err(|e| Status::invalid_argument(format!("stats.{e}")))?;
        }
        // Every object a z names must be in its scene (an index of 10⁹ used to be stored in B,
        // and every actor that drew it failed to apply it).
        let source = self.core().source();
        let entries = tokio::task::spawn_blocking(move || check_objects(entries, &source))
            .await
            .map_err(|e| Status::internal(format!("candidate check: {e}")))??;
        let mut c = self.core();
        let accepted = c.push_buffer(entries, r.stats);
        let buffer_size = c.buffer.as_ref().map_or(0, |b| b.len() as u64);
        Ok(Response::new(v1::PushBufferReply {
            accepted,
            buffer_size,
            env_steps: c.env_steps,
            schedule_progress: Some(c.schedule_progress() as f64),
        }))
    }

    async fn get_stats(&self, _req: Request<v1::GetStatsRequest>) -> Result<Response<v1::Stats>, Status> {
        Ok(Response::new(self.core().stats()))
    }

    type WatchStatsStream = BoxStream<v1::Stats>;

    async fn watch_stats(
        &self,
        req: Request<v1::WatchStatsRequest>,
    ) -> Result<Response<Self::WatchStatsStream>, Status> {
        let interval = std::time::Duration::from_millis(req.into_inner().min_interval_ms.clamp(100, 60_000) as u64);
        let this = self.clone();
        let ticks = tokio_stream::wrappers::IntervalStream::new(tokio::time::interval(interval));
        Ok(Response::new(Box::pin(ticks.map(move |_| Ok(this.core().stats())))))
    }
}

/// The status of a refused caller: `INVALID_ARGUMENT` for a missing id, `NOT_FOUND` for one that
/// is not a live member (it must join again), `PERMISSION_DENIED` for the wrong role.
fn member_status(e: MemberError) -> Status {
    match e {
        MemberError::Unset => Status::invalid_argument(e.to_string()),
        MemberError::Unknown(_) => Status::not_found(e.to_string()),
        MemberError::WrongRole { .. } => Status::permission_denied(e.to_string()),
    }
}

/// Parse a published snapshot as a policy of the run's observation layout, and check that it
/// says it is the version it was published as.
fn check_snapshot(bytes: Vec<u8>, version: u64, layout: &tpsp_sim::ObsLayout) -> Result<Vec<u8>, Status> {
    let (_, meta) = tpsp_policy::Policy::from_snapshot(&bytes, layout, &candle_core::Device::Cpu)
        .map_err(|e| Status::invalid_argument(format!("data: not a policy snapshot of this run: {e:#}")))?;
    if meta.policy_version != version {
        return Err(Status::invalid_argument(format!(
            "data: the snapshot holds version {}, published as {version}",
            meta.policy_version
        )));
    }
    Ok(bytes)
}

/// Check that each candidate's perturbed objects exist in its scene.
fn check_objects(
    entries: Vec<crate::buffer::BufferEntry>,
    source: &tpsp_sim::source::SceneSource,
) -> Result<Vec<crate::buffer::BufferEntry>, Status> {
    for (i, e) in entries.iter().enumerate() {
        let scene = source
            .get(e.scene_index as usize)
            .map_err(|err| Status::failed_precondition(format!("candidates[{i}].scene_index: {err}")))?;
        let n = scene.objects.num_objects;
        if let Some((k, o)) = e.z.objects().iter().enumerate().find(|(_, o)| o.obj as usize >= n) {
            return Err(Status::invalid_argument(format!(
                "candidates[{i}].z.objects[{k}].obj: {} is not an object of {} ({n} objects)",
                o.obj, e.scene_id
            )));
        }
    }
    Ok(entries)
}

/// A checked buffer candidate.
fn buffer_entry(
    c: &v1::BufferCandidate,
    num_scenes: u64,
    zmax: &tpsp_sim::ZMax,
    id_of: &dyn Fn(u64) -> Option<String>,
) -> Result<crate::buffer::BufferEntry, String> {
    if c.scene_id.is_empty() || c.scene_id.len() > tpsp_proto::convert::MAX_SCENE_ID_BYTES {
        return Err(format!("scene_id: must hold 1..={} bytes", tpsp_proto::convert::MAX_SCENE_ID_BYTES));
    }
    if c.scene_index >= num_scenes {
        return Err(format!("scene_index: {} is out of range (D holds {num_scenes} scenes)", c.scene_index));
    }
    if id_of(c.scene_index).as_deref() != Some(c.scene_id.as_str()) {
        return Err(format!("scene_id: {:?} is not scene {} of D", c.scene_id, c.scene_index));
    }
    let z = c.z.as_ref().ok_or("z: must be set")?;
    let z = tpsp_proto::convert::perturbation_from_proto(z).map_err(|e| format!("z.{e}"))?;
    if !z.within(zmax) {
        return Err("z: exceeds z_max".into());
    }
    if !(0.0..=1.0).contains(&c.xi_per) {
        return Err(format!("xi_per: must be in [0, 1], got {}", c.xi_per));
    }
    if !(-1.0..=1.0).contains(&c.delta_xi) {
        return Err(format!("delta_xi: must be in [-1, 1], got {}", c.delta_xi));
    }
    Ok(crate::buffer::BufferEntry {
        scene_id: c.scene_id.clone(),
        scene_index: c.scene_index,
        z,
        xi_per: c.xi_per,
        dxi: c.delta_xi,
        version: c.policy_version,
    })
}

fn check_perturber_stats(s: &v1::PerturberStats) -> Result<(), String> {
    for (k, v) in [
        ("lambda", s.lambda),
        ("delta_xi_mean", s.delta_xi_mean),
        ("delta_xi_std", s.delta_xi_std),
        ("xi_per_mean", s.xi_per_mean),
        ("xi_org_mean", s.xi_org_mean),
        ("infeasible_fraction", s.infeasible_fraction),
        ("loss", s.loss),
        ("entropy", s.entropy),
    ] {
        if !v.is_finite() {
            return Err(format!("{k}: must be finite, got {v}"));
        }
    }
    if s.mode.len() > 32 {
        return Err("mode: at most 32 bytes".into());
    }
    Ok(())
}

/// A publisher's PPO diagnostics must be finite numbers (they go into `metrics.csv`).
fn check_ppo_stats(p: &v1::PpoStats) -> Result<(), Status> {
    let fields = [
        ("policy_loss", p.policy_loss as f64),
        ("value_loss", p.value_loss as f64),
        ("entropy", p.entropy as f64),
        ("approx_kl", p.approx_kl as f64),
        ("clipfrac", p.clipfrac as f64),
        ("explained_variance", p.explained_variance as f64),
        ("grad_norm", p.grad_norm as f64),
        ("lr", p.lr),
        ("samples_per_s", p.samples_per_s),
    ];
    for (name, v) in fields {
        // Explained variance is NaN when the returns have no variance; allow that one.
        let allowed_nan = name == "explained_variance" && v.is_nan();
        if !(v.is_finite() || allowed_nan) {
            return Err(Status::invalid_argument(format!("ppo.{name}: must be finite, got {v}")));
        }
    }
    Ok(())
}
