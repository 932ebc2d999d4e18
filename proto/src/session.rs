//! The worker session every role shares (issue #13): connect to the coordinator, join, keep the
//! lease with heartbeats, join again under the same name when the coordinator no longer knows
//! the worker (its lease lapsed while the worker was stopped, or a restarted coordinator took
//! over the run), and hear the coordinator's stop and news (the perturber's and the trajectory
//! relay's addresses, the latest policy version).
//!
//! The learner, the actors and the perturber each hold one [`Session`]; its [`Heartbeats`] run on
//! a Tokio runtime beside the role's own loop, which reads [`Heartbeats::stop_flag`] (a
//! synchronous loop) or awaits [`Heartbeats::stop_signal`] (a server's shutdown).

use crate::client::{ClientError, CoordinatorClient};
use crate::config::{ConfigError, RunConfig};
use crate::v1;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;
use tokio::sync::watch;

/// A session error: the coordinator could not be reached, refused the join, or sent a config
/// that does not load.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error(transparent)]
    Connect(#[from] ClientError),
    #[error("joining the coordinator: {0}")]
    Join(tonic::Status),
    #[error("the coordinator's config: {0}")]
    Config(#[from] ConfigError),
    #[error(
        "the coordinator now runs {now:?}, not {joined:?}, the run this worker joined (it restarted): \
         this worker exits so that its supervisor starts it again in the new run"
    )]
    OtherRun { joined: String, now: String },
}

/// One worker's membership in a run: its client, the join it made and the id it holds now
/// (the id changes when the worker joins again).
#[derive(Debug, Clone)]
pub struct Session {
    client: CoordinatorClient,
    request: v1::JoinRequest,
    reply: v1::JoinReply,
    id: Arc<AtomicU64>,
    /// The transport this worker says it uses (shared by the clones, so the heartbeat task
    /// hears [`Session::set_transport`] calls made after it started).
    transport: Arc<std::sync::Mutex<String>>,
}

/// This machine's host name as the worker reports it in its Join (`/proc/sys/kernel/hostname`,
/// else `$HOSTNAME`; empty when neither says). On Kubernetes it is the pod's name, under compose
/// the container's.
pub fn this_host() -> String {
    let raw = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_default();
    let h = raw.trim();
    match crate::convert::check_host(h) {
        Ok(Some(h)) => h,
        _ => String::new(),
    }
}

/// What one heartbeat found.
#[derive(Debug, Clone, PartialEq)]
pub enum Beat {
    /// The lease is renewed; the reply carries the run's news.
    Alive(v1::HeartbeatReply),
    /// The coordinator did not know this worker (lease lapsed, or a new coordinator): it joined
    /// again under the same name and now holds `worker_id`.
    Rejoined { worker_id: u64 },
    /// It joined again, but the coordinator now runs another run: this worker's work (chunks,
    /// versions, reports) belongs to none of it, so the session stops.
    OtherRun { run_id: String },
    /// The heartbeat (or the join after it) failed; the next one tries again.
    Failed(String),
}

impl Session {
    /// Connect to `url` (retrying until `timeout`) and join as `role` under `name`.
    pub async fn join(url: &str, role: v1::Role, name: &str, timeout: Duration) -> Result<Session, SessionError> {
        let client = crate::client::connect(url, timeout).await?;
        let request = v1::JoinRequest { role: role as i32, name: name.into(), host: this_host(), ..Default::default() };
        Session::join_with(client, request).await
    }

    /// Join with `client` as `request` says.
    pub async fn join_with(mut client: CoordinatorClient, request: v1::JoinRequest) -> Result<Session, SessionError> {
        let reply = client.join(request.clone()).await.map_err(SessionError::Join)?.into_inner();
        let transport = Arc::new(std::sync::Mutex::new(request.transport.clone()));
        Ok(Session { client, id: Arc::new(AtomicU64::new(reply.worker_id)), request, reply, transport })
    }

    /// Say how this worker moves trajectories (`shm`, `grpc`, `shm+grpc`): the next heartbeat
    /// tells the coordinator (`coordinator stats` shows it), and later joins carry it.
    pub fn set_transport(&self, transport: &str) {
        *self.transport.lock().unwrap_or_else(|p| p.into_inner()) = transport.to_string();
    }

    fn transport_now(&self) -> String {
        self.transport.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Join again advertising `addr`, where this worker serves gRPC (it binds its port after the
    /// first join told it the run's config); the coordinator replaces the member of the same
    /// name. Call it before [`Session::keep_alive`], whose re-joins then advertise it too.
    pub async fn advertise(&mut self, addr: &str) -> Result<(), SessionError> {
        let mut request = self.request.clone();
        request.advertise_addr = addr.into();
        request.transport = self.transport_now();
        let reply = self.client.join(request.clone()).await.map_err(SessionError::Join)?.into_inner();
        self.id.store(reply.worker_id, Ordering::SeqCst);
        (self.request, self.reply) = (request, reply);
        Ok(())
    }

    /// The run's config, as the coordinator resolved it.
    pub fn config(&self) -> Result<RunConfig, SessionError> {
        Ok(RunConfig::from_layers(&[&self.reply.config_toml], &[])?)
    }

    /// The run's id (it names the shared-memory services).
    pub fn run_id(&self) -> &str {
        &self.reply.run_id
    }

    /// The hash of the run id that every chunk carries.
    pub fn run_id_hash(&self) -> u64 {
        self.reply.run_id_hash
    }

    /// The lease the coordinator granted, in milliseconds.
    pub fn lease_ms(&self) -> u32 {
        self.reply.lease_ms
    }

    /// The worker id held now.
    pub fn worker_id(&self) -> u64 {
        self.id.load(Ordering::SeqCst)
    }

    /// The cell that holds the worker id, for tasks that send as this worker (it changes when
    /// the worker joins again).
    pub fn id_cell(&self) -> Arc<AtomicU64> {
        self.id.clone()
    }

    /// A client for this worker's calls (a cheap clone of the one channel).
    pub fn client(&self) -> CoordinatorClient {
        self.client.clone()
    }

    /// One heartbeat, joining again when the coordinator does not know this worker.
    pub async fn beat(&mut self) -> Beat {
        let worker_id = self.worker_id();
        let transport = self.transport_now();
        match self.client.heartbeat(v1::HeartbeatRequest { worker_id, transport: transport.clone() }).await {
            Ok(r) => Beat::Alive(r.into_inner()),
            Err(e) if e.code() == tonic::Code::NotFound => {
                match self.client.join(v1::JoinRequest { transport, ..self.request.clone() }).await {
                    Ok(j) => {
                        let j = j.into_inner();
                        if j.run_id != self.reply.run_id {
                            return Beat::OtherRun { run_id: j.run_id };
                        }
                        self.id.store(j.worker_id, Ordering::SeqCst);
                        let worker_id = j.worker_id;
                        self.reply = j;
                        Beat::Rejoined { worker_id }
                    }
                    Err(e) => Beat::Failed(format!("joining again: {e}")),
                }
            }
            Err(e) => Beat::Failed(format!("heartbeat: {e}")),
        }
    }

    /// Start the heartbeats on `rt`: one every third of the lease (at least every 100 ms), the
    /// stop flag set when the coordinator says the run is stopping, or when it now runs another
    /// run. The session's later [`Session::advertise`] calls do not reach the task.
    pub fn keep_alive(&self, rt: &tokio::runtime::Handle) -> Heartbeats {
        let stop = Arc::new(AtomicBool::new(false));
        let other_run = Arc::new(std::sync::Mutex::new(None));
        let (stop_tx, stop_rx) = watch::channel(false);
        let (news_tx, news_rx) = watch::channel(v1::HeartbeatReply { lease_ms: self.lease_ms(), ..Default::default() });
        let mut session = self.clone();
        let (flag, other) = (stop.clone(), other_run.clone());
        let task = rt.spawn(async move {
            loop {
                let lease = match news_tx.borrow().lease_ms {
                    0 => session.lease_ms(),
                    l => l,
                };
                tokio::time::sleep(Duration::from_millis((lease / 3).max(100) as u64)).await;
                match session.beat().await {
                    Beat::Alive(r) => {
                        let stopping = r.stop;
                        news_tx.send_if_modified(|n| {
                            let changed = *n != r;
                            if changed {
                                *n = r;
                            }
                            changed
                        });
                        if stopping {
                            flag.store(true, Ordering::SeqCst);
                            let _ = stop_tx.send(true);
                        }
                    }
                    Beat::Rejoined { worker_id } => tracing::warn!(worker_id, "lease lapsed; joined again"),
                    Beat::OtherRun { run_id } => {
                        let e = SessionError::OtherRun { joined: session.run_id().into(), now: run_id };
                        tracing::error!("{e}");
                        *other.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
                        flag.store(true, Ordering::SeqCst);
                        let _ = stop_tx.send(true);
                        return;
                    }
                    Beat::Failed(e) => tracing::warn!("{e}"),
                }
            }
        });
        Heartbeats { stop, stop_rx, news: news_rx, other_run, task }
    }
}

/// The heartbeat task of a [`Session`]; it ends when this is dropped.
#[derive(Debug)]
pub struct Heartbeats {
    stop: Arc<AtomicBool>,
    stop_rx: watch::Receiver<bool>,
    news: watch::Receiver<v1::HeartbeatReply>,
    other_run: Arc<std::sync::Mutex<Option<SessionError>>>,
    task: tokio::task::JoinHandle<()>,
}

impl Heartbeats {
    /// Set once the run is stopping (for a synchronous loop to poll).
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }

    /// Whether the run is stopping.
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    /// A receiver that turns `true` when the run is stopping (for a server's shutdown future:
    /// `rx.wait_for(|s| *s)`).
    pub fn stop_signal(&self) -> watch::Receiver<bool> {
        self.stop_rx.clone()
    }

    /// `Err` when the session stopped because the coordinator now runs another run (a worker
    /// then exits with an error, so that a supervisor such as Kubernetes or compose, which
    /// restarts failed workers only, starts it again in the new run); `Ok` for a run that stops.
    pub fn finish(&self) -> Result<(), SessionError> {
        match self.other_run.lock().unwrap_or_else(|p| p.into_inner()).take() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// The latest heartbeat reply, for a task that follows the run's news (addresses change when
    /// the perturber or the learner restarts).
    pub fn news(&self) -> watch::Receiver<v1::HeartbeatReply> {
        self.news.clone()
    }
}

impl Drop for Heartbeats {
    fn drop(&mut self) {
        self.task.abort();
    }
}
