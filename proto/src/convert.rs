//! Boundary conversions: protobuf messages become checked domain types through `TryFrom`, so a service handler
//! never touches an unchecked field. A rejected field is a [`FieldError`] naming it (`episodes[3].nc`), and
//! becomes `INVALID_ARGUMENT` with the message `"<field>: <what is wrong>"` (ARCHITECTURE §9).

use std::borrow::Cow;

use crate::v1;

/// Longest accepted worker name, in characters.
pub const MAX_NAME_CHARS: usize = 128;
/// Longest accepted scene id, in bytes.
pub const MAX_SCENE_ID_BYTES: usize = 256;
/// Longest accepted episode, in steps (episodes run 80 controlled steps by default).
pub const MAX_EPISODE_LENGTH: u32 = 10_000;
/// Most scenes one `SampleScenes` call may ask for.
pub const MAX_SAMPLE_COUNT: u32 = 4096;
/// Most episodes one `ReportEpisodes` call may carry.
pub const MAX_EPISODES_PER_REPORT: usize = 4096;
/// Largest accepted per-episode distance, km (a generous bound on 10,000 steps at 10 Hz).
pub const MAX_EPISODE_KM: f32 = 1_000.0;

/// One invalid field of a request.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {msg}")]
pub struct FieldError {
    /// Field path within the request, e.g. `name` or `episodes[3].nc`.
    pub field: Cow<'static, str>,
    /// What is wrong with it.
    pub msg: String,
}

impl FieldError {
    /// An error for `field`.
    pub fn new(field: impl Into<Cow<'static, str>>, msg: impl Into<String>) -> Self {
        Self { field: field.into(), msg: msg.into() }
    }

    /// The same error with its field nested under `parent` (`parent.field`).
    pub fn within(self, parent: &str) -> Self {
        Self { field: Cow::Owned(format!("{parent}.{}", self.field)), msg: self.msg }
    }
}

impl From<FieldError> for tonic::Status {
    fn from(err: FieldError) -> Self {
        tonic::Status::invalid_argument(format!("{}: {}", err.field, err.msg))
    }
}

fn finite(field: &'static str, x: f32) -> Result<f32, FieldError> {
    if x.is_finite() { Ok(x) } else { Err(FieldError::new(field, format!("must be finite, got {x}"))) }
}

fn unit_interval(field: &'static str, x: f32) -> Result<f32, FieldError> {
    if (0.0..=1.0).contains(&x) { Ok(x) } else { Err(FieldError::new(field, format!("must be in [0, 1], got {x}"))) }
}

fn worker_id(field: &'static str, id: u64) -> Result<u64, FieldError> {
    if id == 0 { Err(FieldError::new(field, "must be set (the id Join returned; ids start at 1)")) } else { Ok(id) }
}

/// A worker's role; `role as i32` is its `v1::Role` value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum WorkerRole {
    /// Collects rollouts.
    Actor = 1,
    /// Runs PPO.
    Learner = 2,
    /// Runs G_φ.
    Perturber = 3,
}

impl TryFrom<i32> for WorkerRole {
    type Error = FieldError;

    fn try_from(raw: i32) -> Result<Self, FieldError> {
        match v1::Role::try_from(raw) {
            Ok(v1::Role::Actor) => Ok(WorkerRole::Actor),
            Ok(v1::Role::Learner) => Ok(WorkerRole::Learner),
            Ok(v1::Role::Perturber) => Ok(WorkerRole::Perturber),
            Ok(v1::Role::Unspecified) => Err(FieldError::new("role", "must be set (ROLE_UNSPECIFIED)")),
            Err(_) => Err(FieldError::new("role", format!("unknown role value {raw}"))),
        }
    }
}

impl From<WorkerRole> for v1::Role {
    fn from(role: WorkerRole) -> Self {
        match role {
            WorkerRole::Actor => v1::Role::Actor,
            WorkerRole::Learner => v1::Role::Learner,
            WorkerRole::Perturber => v1::Role::Perturber,
        }
    }
}

/// A checked `JoinRequest`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct JoinInfo {
    /// Not unspecified.
    pub role: WorkerRole,
    /// 1..=128 characters, no control characters, no surrounding whitespace.
    pub name: String,
    /// Non-zero.
    pub obs_layout_hash: u64,
    /// Where the worker serves gRPC (`http://host:port`), if it does.
    pub advertise_addr: Option<String>,
    /// The host the worker says it runs on, if it says (see [`check_host`]).
    pub host: Option<String>,
    /// How it moves trajectories, if it says (see [`check_transport`]).
    pub transport: Option<String>,
}

/// How a coordinator that waits for its topology's quorum begins the UNAVAILABLE status it
/// answers `SampleScenes` with until the run starts.
pub const NOT_STARTED: &str = "the run has not started";

/// The status of a run that waits for its quorum (see [`NOT_STARTED`]).
pub fn not_started(why: &str) -> tonic::Status {
    tonic::Status::unavailable(format!("{NOT_STARTED}: {why}"))
}

/// Is `status` a coordinator's "not started yet" (retry later), not a failure?
pub fn is_not_started(status: &tonic::Status) -> bool {
    status.code() == tonic::Code::Unavailable && status.message().starts_with(NOT_STARTED)
}

/// The longest host name a worker may give (a DNS name's limit).
pub const MAX_HOST_CHARS: usize = 253;

/// The transports a worker may name (`JoinRequest.transport`, `HeartbeatRequest.transport`).
pub const TRANSPORTS: [&str; 3] = ["shm", "grpc", "shm+grpc"];

/// A worker's host name: empty is "not said"; otherwise 1..=253 characters, no whitespace or
/// control characters.
pub fn check_host(host: &str) -> Result<Option<String>, FieldError> {
    match host {
        "" => Ok(None),
        h if h.chars().count() > MAX_HOST_CHARS => {
            Err(FieldError::new("host", format!("is {} characters, at most {MAX_HOST_CHARS}", h.chars().count())))
        }
        h if h.chars().any(|c| c.is_control() || c.is_whitespace()) => {
            Err(FieldError::new("host", "must not hold whitespace or control characters"))
        }
        h => Ok(Some(h.to_string())),
    }
}

/// A worker's transport: empty is "not said"; otherwise one of [`TRANSPORTS`].
pub fn check_transport(transport: &str) -> Result<Option<String>, FieldError> {
    match transport {
        "" => Ok(None),
        t if TRANSPORTS.contains(&t) => Ok(Some(t.to_string())),
        t => Err(FieldError::new(
            "transport",
            format!(
                "must be one of {} (or empty), got {:?}",
                TRANSPORTS.join(", "),
                t.chars().take(40).collect::<String>()
            ),
        )),
    }
}

impl TryFrom<v1::JoinRequest> for JoinInfo {
    type Error = FieldError;

    fn try_from(req: v1::JoinRequest) -> Result<Self, FieldError> {
        let role = WorkerRole::try_from(req.role)?;
        let num_chars = req.name.chars().count();
        if num_chars == 0 {
            return Err(FieldError::new("name", "must not be empty"));
        }
        if num_chars > MAX_NAME_CHARS {
            return Err(FieldError::new("name", format!("is {num_chars} characters, at most {MAX_NAME_CHARS}")));
        }
        if req.name.chars().any(char::is_control) || req.name.trim() != req.name {
            return Err(FieldError::new("name", "must not hold control characters or surrounding whitespace"));
        }
        // 0: the worker adopts the run's layout from `JoinReply.config_toml` (the coordinator
        // checks a non-zero hash against the run's).
        let advertise_addr = match req.advertise_addr.as_str() {
            "" => None,
            a if a.len() <= 256
                && (a.starts_with("http://") || a.starts_with("https://"))
                && !a.chars().any(|c| c.is_control() || c.is_whitespace()) =>
            {
                Some(a.to_string())
            }
            a => return Err(FieldError::new("advertise_addr", format!("must be http(s)://host:port, got {a:?}"))),
        };
        let host = check_host(&req.host)?;
        let transport = check_transport(&req.transport)?;
        Ok(Self { role, name: req.name, obs_layout_hash: req.obs_layout_hash, advertise_addr, host, transport })
    }
}

/// A checked `SampleScenesRequest`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SampleRequest {
    /// Non-zero.
    pub worker_id: u64,
    /// 1..=[`MAX_SAMPLE_COUNT`].
    pub count: u32,
    /// The policy version the actor collects with.
    pub policy_version: u64,
}

impl TryFrom<v1::SampleScenesRequest> for SampleRequest {
    type Error = FieldError;

    fn try_from(req: v1::SampleScenesRequest) -> Result<Self, FieldError> {
        let worker_id = worker_id("worker_id", req.worker_id)?;
        if !(1..=MAX_SAMPLE_COUNT).contains(&req.count) {
            return Err(FieldError::new("count", format!("must be in 1..={MAX_SAMPLE_COUNT}, got {}", req.count)));
        }
        Ok(Self { worker_id, count: req.count, policy_version: req.policy_version })
    }
}

/// A checked `EpisodeSummary`.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeReport {
    /// `gen/<family>/<seed>` or `file:<stem>`, at most [`MAX_SCENE_ID_BYTES`].
    pub scene_id: String,
    /// The policy version that drove the episode.
    pub policy_version: u64,
    /// Finite.
    pub episode_return: f32,
    /// Steps, 1..=[`MAX_EPISODE_LENGTH`].
    pub length: u32,
    /// The ego collided.
    pub collided: bool,
    /// The ego left the road.
    pub off_road: bool,
    /// The ego reached its goal.
    pub goal: bool,
    /// Cut off by the time limit.
    pub truncated: bool,
    /// No-collision score, [0, 1].
    pub nc: f32,
    /// Drivable-area compliance, [0, 1].
    pub dac: f32,
    /// Time-to-collision score, [0, 1].
    pub ttc: f32,
    /// Ego progress, [0, 1].
    pub ep: f32,
    /// Distance driven, km, in [0, [`MAX_EPISODE_KM`]].
    pub km: f32,
    /// The collision was the ego's fault (implies `collided`).
    pub at_fault: bool,
    /// The collision was with a pedestrian or cyclist (implies `collided`).
    pub collided_vru: bool,
    /// The ego was hit from behind or while stopped (implies `collided`).
    pub rear_ended: bool,
    /// The episode ran under a perturbation (not a scene of D as drawn).
    pub perturbed: bool,
}

impl TryFrom<v1::EpisodeSummary> for EpisodeReport {
    type Error = FieldError;

    fn try_from(ep: v1::EpisodeSummary) -> Result<Self, FieldError> {
        if ep.scene_id.is_empty() {
            return Err(FieldError::new("scene_id", "must not be empty"));
        }
        if ep.scene_id.len() > MAX_SCENE_ID_BYTES {
            return Err(FieldError::new(
                "scene_id",
                format!("is {} bytes, at most {MAX_SCENE_ID_BYTES}", ep.scene_id.len()),
            ));
        }
        if !(ep.scene_id.starts_with("gen/") || ep.scene_id.starts_with("file:"))
            || ep.scene_id.chars().any(char::is_control)
        {
            return Err(FieldError::new(
                "scene_id",
                format!("must be gen/<family>/<seed> or file:<stem>, got {:?}", ep.scene_id),
            ));
        }
        let episode_return = finite("episode_return", ep.episode_return)?;
        if !(1..=MAX_EPISODE_LENGTH).contains(&ep.length) {
            return Err(FieldError::new("length", format!("must be in 1..={MAX_EPISODE_LENGTH}, got {}", ep.length)));
        }
        let km = finite("km", ep.km)?;
        if !(0.0..=MAX_EPISODE_KM).contains(&km) {
            return Err(FieldError::new("km", format!("must be in [0, {MAX_EPISODE_KM}], got {km}")));
        }
        if (ep.at_fault || ep.collided_vru || ep.rear_ended) && !ep.collided {
            let field = if ep.at_fault {
                "at_fault"
            } else if ep.collided_vru {
                "collided_vru"
            } else {
                "rear_ended"
            };
            return Err(FieldError::new(field, "is set on an episode without a collision"));
        }
        Ok(Self {
            policy_version: ep.policy_version,
            episode_return,
            length: ep.length,
            collided: ep.collided,
            off_road: ep.off_road,
            goal: ep.goal,
            truncated: ep.truncated,
            nc: unit_interval("nc", ep.nc)?,
            dac: unit_interval("dac", ep.dac)?,
            ttc: unit_interval("ttc", ep.ttc)?,
            ep: unit_interval("ep", ep.ep)?,
            km,
            at_fault: ep.at_fault,
            collided_vru: ep.collided_vru,
            rear_ended: ep.rear_ended,
            perturbed: ep.perturbed,
            scene_id: ep.scene_id,
        })
    }
}

impl From<EpisodeReport> for v1::EpisodeSummary {
    fn from(ep: EpisodeReport) -> Self {
        Self {
            scene_id: ep.scene_id,
            policy_version: ep.policy_version,
            episode_return: ep.episode_return,
            length: ep.length,
            collided: ep.collided,
            off_road: ep.off_road,
            goal: ep.goal,
            truncated: ep.truncated,
            nc: ep.nc,
            dac: ep.dac,
            ttc: ep.ttc,
            ep: ep.ep,
            km: ep.km,
            at_fault: ep.at_fault,
            collided_vru: ep.collided_vru,
            rear_ended: ep.rear_ended,
            perturbed: ep.perturbed,
        }
    }
}

/// A checked `ReportEpisodesRequest`.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeBatch {
    /// Non-zero.
    pub worker_id: u64,
    /// At most [`MAX_EPISODES_PER_REPORT`], each checked.
    pub episodes: Vec<EpisodeReport>,
    /// Environment steps since the last report.
    pub env_steps: u64,
}

impl TryFrom<v1::ReportEpisodesRequest> for EpisodeBatch {
    type Error = FieldError;

    fn try_from(req: v1::ReportEpisodesRequest) -> Result<Self, FieldError> {
        let worker_id = worker_id("worker_id", req.worker_id)?;
        if req.episodes.len() > MAX_EPISODES_PER_REPORT {
            let msg = format!("{} episodes, at most {MAX_EPISODES_PER_REPORT} per report", req.episodes.len());
            return Err(FieldError::new("episodes", msg));
        }
        let episodes = req
            .episodes
            .into_iter()
            .enumerate()
            .map(|(idx, ep)| EpisodeReport::try_from(ep).map_err(|e| e.within(&format!("episodes[{idx}]"))))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self { worker_id, episodes, env_steps: req.env_steps })
    }
}

pub mod perturb;
pub use perturb::{ThreatBatch, ThreatSeries, perturbation_from_proto, perturbation_to_proto};

#[cfg(test)]
mod tests;
