//! Trajectory transport over iceoryx2 shared memory on one host (ARCHITECTURE §1, §9): actors publish chunk bytes
//! ([`crate::chunk`]) as `[u8]` slices written in place into loaned samples; the learner receives them zero-copy.
//!
//! One run uses two event services and one trajectory service per actor, all named from its run id:
//!
//! | service | pattern | from → to | carries |
//! |---|---|---|---|
//! | `tpsp/<run_id>/trajectories/<token>` | publish-subscribe `[u8]` | one actor → learner | chunks |
//! | `tpsp/<run_id>/trajectories/to_learner` | event | actors → learner | `DATA` after each chunk; `hello(token)` |
//! | `tpsp/<run_id>/trajectories/to_actors` | event | learner → actors | `ready(token)` |
//!
//! **Lossless delivery** (STACK-NOTES): the service disables safe overflow and publishers use
//! `RetryUntilDelivered` (bounded by [`ShmConfig::send_timeout`], after which the send fails instead of blocking
//! forever on a dead learner), so a full subscriber buffer blocks the actor rather than dropping data. iceoryx2
//! connects a subscriber to a publisher lazily, and samples sent before that go to nobody, so a publisher does not
//! send until a handshake proves the subscriber holds its connection: the publisher creates its `to_actors`
//! listener, then its publisher port, then repeats `hello(token)` (token = actor id mod 4096, plus 1) every 10 ms;
//! the subscriber, on a hello, checks that the service has publishers, calls `update_connections()`, and answers
//! `ready(token)`. A send that reaches no subscriber (`send() == 0`, e.g. the learner went away) is an error
//! ([`ShmError::NotDelivered`]), and the next publish repeats the handshake.
//!
//! **Fairness**: each actor publishes on a service of its own (named by its handshake token), and the learner opens
//! a subscriber per service as actors say hello and receives from them round-robin. (One shared service would not
//! do: iceoryx2 0.10's subscriber scans its publishers from the first each time, so a learner slower than its
//! actors kept draining one actor while the other's chunks aged past `max_policy_lag` and were dropped.)
//!
//! **Process hygiene**: opening a port first removes the stale resources of dead nodes (`Node::list` +
//! `try_remove_stale_resources`), and asks iceoryx2's signal handler once so that its SIGINT/SIGTERM handler is
//! registered and a terminated process still cleans up. From then on a SIGTERM does **not** kill the process:
//! poll [`ChunkPublisher::termination_requested`] / [`ChunkSubscriber::termination_requested`] (blocking calls
//! here return [`ShmError::Terminated`], a publish blocked on a full subscriber included). iceoryx2 hands a
//! termination request out once, so it is latched here for every port of the process.
//!
//! **Memory**: each publisher preallocates `max_subscribers · (buffer_chunks + 2) + 2` samples of
//! `max_chunk_bytes` in `/dev/shm` (about 200 MB at the single_host chunk of ~17 MB with the defaults); containers
//! that share iceoryx2 need `shm_size` for it. Samples are 64-byte aligned, which [`crate::chunk`] relies on.
//!
//! Ports are `Send` (iceoryx2's `ipc_threadsafe` service type) and may move to the thread that uses them.

mod publisher;
mod subscriber;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;

pub use publisher::{ChunkPublisher, LoanedChunk};
pub use subscriber::{ChunkSubscriber, ReceivedChunk};

/// The iceoryx2 service type used by every tpsp port.
pub type ShmService = ipc_threadsafe::Service;

/// Event id of "a chunk was sent" on `to_learner`; handshake tokens are `1..=MAX_TOKEN`.
const DATA_EVENT: usize = 0;
/// Largest handshake token (event ids run `0..=MAX_TOKEN`).
const MAX_TOKEN: usize = 4096;
/// How often a waiting publisher repeats its hello.
const HELLO_INTERVAL: Duration = Duration::from_millis(10);
/// Longest single sleep of a blocking call between checks for a termination request.
const MAX_WAIT_SLICE: Duration = Duration::from_millis(100);
/// Samples a subscriber may hold at once.
const MAX_BORROWED: usize = 2;
/// Samples a publisher may hold loaned at once.
const MAX_LOANED: usize = 2;
/// Payload alignment of the trajectory service (≥ the chunk's 8-byte requirement; a cache line).
const PAYLOAD_ALIGN: usize = 64;
/// Longest accepted run id, in bytes.
pub const MAX_RUN_ID_BYTES: usize = 64;

/// Sizing and timeouts of the trajectory services. Every process of a run must use the same values (a port opening
/// an existing service requires at least these capacities).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ShmConfig {
    /// Chunks a subscriber buffers before publishers block. Default 3: a small queue keeps chunks close to the current policy version (fewer dropped as stale) and bounds shared memory.
    pub buffer_chunks: usize,
    /// Most publishers (actors) per run. Default 16.
    pub max_publishers: usize,
    /// Most subscribers (learners) per run; each costs every publisher `buffer_chunks + 2` samples of shared
    /// memory. Default 1.
    pub max_subscribers: usize,
    /// Longest a publish blocks on a full subscriber buffer before it fails with [`ShmError::NotDelivered`].
    /// Default 300 s: a learner that is slower than its actors keeps them blocked through its updates;
    /// only a learner that stopped draining altogether should fail the send.
    pub send_timeout: Duration,
    /// Longest the first publish (or one after a failed delivery) waits for the handshake before it fails with
    /// [`ShmError::NotReady`]. Default 30 s.
    pub ready_timeout: Duration,
}

impl Default for ShmConfig {
    fn default() -> Self {
        Self {
            buffer_chunks: 3,
            max_publishers: 16,
            max_subscribers: 1,
            send_timeout: Duration::from_secs(300),
            ready_timeout: Duration::from_secs(30),
        }
    }
}

/// A transport failure.
#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    /// The run id cannot name a service.
    #[error("invalid run id {run_id:?}: {reason}")]
    InvalidRunId {
        /// As given.
        run_id: String,
        /// What is wrong.
        reason: &'static str,
    },
    /// An iceoryx2 call failed.
    #[error("iceoryx2: {op} failed: {detail}")]
    Iceoryx {
        /// What was attempted.
        op: &'static str,
        /// iceoryx2's error.
        detail: String,
    },
    /// No subscriber completed the handshake in time.
    #[error("no subscriber acknowledged actor {actor_id} on run {run_id:?} within {timeout:?}")]
    NotReady {
        /// The run.
        run_id: String,
        /// The publisher's actor id.
        actor_id: u32,
        /// How long it waited.
        timeout: Duration,
    },
    /// A chunk reached no subscriber (none connected, or the send timed out on a full buffer); it is lost, and the
    /// next publish repeats the handshake.
    #[error("chunk {num_published} of actor {actor_id} reached no subscriber")]
    NotDelivered {
        /// The publisher's actor id.
        actor_id: u32,
        /// Chunks this publisher had delivered before.
        num_published: u64,
    },
    /// SIGINT or SIGTERM was received; the process should wind down.
    #[error("termination requested (SIGINT/SIGTERM)")]
    Terminated,
}

fn ice<E: std::fmt::Debug>(op: &'static str) -> impl FnOnce(E) -> ShmError {
    move |e| ShmError::Iceoryx { op, detail: format!("{e:?}") }
}

/// Service names of one run.
struct RunNames {
    run_id: String,
    to_learner: ServiceName,
    to_actors: ServiceName,
}

impl RunNames {
    fn new(run_id: &str) -> Result<Self, ShmError> {
        let invalid = |reason| ShmError::InvalidRunId { run_id: run_id.to_owned(), reason };
        if run_id.is_empty() {
            return Err(invalid("empty"));
        }
        if run_id.len() > MAX_RUN_ID_BYTES {
            return Err(invalid("longer than 64 bytes"));
        }
        if !run_id.bytes().all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b)) {
            return Err(invalid("only ASCII letters, digits, '-', '_' and '.' are allowed"));
        }
        let name = |suffix: &str| {
            ServiceName::new(&format!("tpsp/{run_id}/trajectories{suffix}")).map_err(ice("ServiceName::new"))
        };
        Ok(Self { run_id: run_id.to_owned(), to_learner: name("/to_learner")?, to_actors: name("/to_actors")? })
    }

    /// The trajectory service of the actors with handshake token `token`.
    fn trajectories(&self, token: EventId) -> Result<ServiceName, ShmError> {
        ServiceName::new(&format!("tpsp/{}/trajectories/{}", self.run_id, token.as_value()))
            .map_err(ice("ServiceName::new"))
    }
}

/// Removes the stale shared memory of every dead iceoryx2 node (e.g. a `kill -9`ed actor); returns how many.
pub fn remove_dead_nodes() -> Result<usize, ShmError> {
    let mut num_removed = 0;
    Node::<ShmService>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            num_removed += 1;
        }
        CallbackProgression::Continue
    })
    .map_err(ice("Node::list"))?;
    Ok(num_removed)
}

/// Creates a node after dead-node cleanup and registers iceoryx2's signal handler (by asking it once).
fn create_node(name: &str) -> Result<Node<ShmService>, ShmError> {
    let num_removed = remove_dead_nodes()?;
    if num_removed > 0 {
        tracing::info!(num_removed, "removed stale iceoryx2 resources of dead nodes");
    }
    let node_name = NodeName::new(name).map_err(ice("NodeName::new"))?;
    let node = NodeBuilder::new().name(&node_name).create::<ShmService>().map_err(ice("NodeBuilder::create"))?;
    if termination_requested() {
        return Err(ShmError::Terminated);
    }
    Ok(node)
}

/// A termination request seen once (iceoryx2 hands each SIGINT/SIGTERM out once: whoever reads it first
/// consumes it), so that every port's poll and every blocked send see it.
static TERMINATION_SEEN: AtomicBool = AtomicBool::new(false);

/// True once SIGINT/SIGTERM was received, latched. Reads iceoryx2's signal handler (the one `Node::wait`
/// reads), which registers itself on first use; needs no node, so the publisher's backpressure handler can ask
/// from inside a blocked send.
pub fn termination_requested() -> bool {
    if TERMINATION_SEEN.load(Ordering::Acquire) {
        return true;
    }
    let requested = iceoryx2_bb_posix::signal::SignalHandler::termination_requested();
    if requested {
        TERMINATION_SEEN.store(true, Ordering::Release);
    }
    requested
}

type TrajectoryService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ShmService, [u8], ()>;
type EventService = iceoryx2::service::port_factory::event::PortFactory<ShmService>;

fn open_trajectory_service(
    node: &Node<ShmService>,
    names: &RunNames,
    token: EventId,
    cfg: &ShmConfig,
) -> Result<TrajectoryService, ShmError> {
    let Some(align) = Alignment::new(PAYLOAD_ALIGN) else {
        return Err(ShmError::Iceoryx { op: "Alignment::new", detail: "not a power of two".into() });
    };
    node.service_builder(&names.trajectories(token)?)
        .publish_subscribe::<[u8]>()
        .payload_alignment(align)
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(cfg.buffer_chunks.max(1))
        .subscriber_max_borrowed_samples(MAX_BORROWED)
        .history_size(0)
        .max_publishers(cfg.max_publishers.max(1))
        .max_subscribers(cfg.max_subscribers.max(1))
        .max_nodes(cfg.max_publishers + cfg.max_subscribers + 2)
        .open_or_create()
        .map_err(ice("open trajectory service"))
}

fn open_event_service(node: &Node<ShmService>, name: &ServiceName, cfg: &ShmConfig) -> Result<EventService, ShmError> {
    let num_ports = cfg.max_publishers + cfg.max_subscribers;
    node.service_builder(name)
        .event()
        .event_id_max_value(MAX_TOKEN)
        .max_notifiers(num_ports)
        .max_listeners(num_ports)
        .max_nodes(num_ports + 2)
        .open_or_create()
        .map_err(ice("open event service"))
}

fn token_of(actor_id: u32) -> EventId {
    EventId::new(actor_id as usize % MAX_TOKEN + 1)
}

#[cfg(test)]
mod tests;
