//! [`ChunkPublisher`]: the actor's end. Loan a sample, write the chunk straight into it, publish it.

use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::sample_mut::SampleMut;

use super::{
    DATA_EVENT, EventService, HELLO_INTERVAL, MAX_LOANED, RunNames, ShmConfig, ShmError, ShmService, TrajectoryService,
    create_node, ice, open_event_service, open_trajectory_service, token_of,
};

/// A loaned, zero-initialised shared-memory sample: write a chunk into [`LoanedChunk::bytes_mut`] (e.g. through a
/// [`ChunkWriter`](crate::chunk::ChunkWriter)), then hand it to [`ChunkPublisher::publish`]. Dropping it returns the
/// sample unsent.
pub struct LoanedChunk {
    sample: SampleMut<ShmService, [u8], ()>,
}

impl LoanedChunk {
    /// The sample's bytes; the start is 64-byte aligned.
    pub fn bytes_mut(&mut self) -> &mut [u8] {
        self.sample.payload_mut()
    }

    /// The sample's bytes.
    pub fn bytes(&self) -> &[u8] {
        self.sample.payload()
    }

    /// Length in bytes.
    pub fn len(&self) -> usize {
        self.sample.payload().len()
    }

    /// True for a zero-length loan.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl std::fmt::Debug for LoanedChunk {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoanedChunk").field("len", &self.len()).finish_non_exhaustive()
    }
}

/// Publishes an actor's chunks to its trajectory service. Fields drop in order: ports, services, node.
pub struct ChunkPublisher {
    publisher: Publisher<ShmService, [u8], ()>,
    to_learner: Notifier<ShmService>,
    from_learner: Listener<ShmService>,
    _trajectories: TrajectoryService,
    _to_learner_service: EventService,
    _to_actors_service: EventService,
    /// Kept alive with its ports (and so registered, and cleaned up at exit, as a node of this process).
    _node: Node<ShmService>,
    run_id: String,
    actor_id: u32,
    token: EventId,
    cfg: ShmConfig,
    is_ready: bool,
    num_published: u64,
}

impl std::fmt::Debug for ChunkPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChunkPublisher")
            .field("run_id", &self.run_id)
            .field("actor_id", &self.actor_id)
            .field("is_ready", &self.is_ready)
            .field("num_published", &self.num_published)
            .finish_non_exhaustive()
    }
}

impl ChunkPublisher {
    /// Opens (or creates) the run's services with [`ShmConfig::default`] and a publisher sized for chunks of
    /// `max_chunk_bytes` (larger loans still work: the data segment grows by powers of two). Does not wait for a
    /// subscriber; the first [`publish`](Self::publish) does.
    pub fn open(run_id: &str, actor_id: u32, max_chunk_bytes: usize) -> Result<Self, ShmError> {
        Self::open_with(run_id, actor_id, max_chunk_bytes, &ShmConfig::default())
    }

    /// [`open`](Self::open) with explicit sizing and timeouts.
    pub fn open_with(run_id: &str, actor_id: u32, max_chunk_bytes: usize, cfg: &ShmConfig) -> Result<Self, ShmError> {
        let names = RunNames::new(run_id)?;
        let node = create_node(&format!("tpsp-actor-{actor_id}"))?;
        let to_actors_service = open_event_service(&node, &names.to_actors, cfg)?;
        let to_learner_service = open_event_service(&node, &names.to_learner, cfg)?;
        // The listener exists before the publisher port, so no acknowledgement of this port can be missed.
        let from_learner = to_actors_service.listener_builder().create().map_err(ice("create listener"))?;
        let to_learner = to_learner_service.notifier_builder().create().map_err(ice("create notifier"))?;
        let trajectories = open_trajectory_service(&node, &names, token_of(actor_id), cfg)?;
        let send_timeout = cfg.send_timeout;
        let publisher = trajectories
            .publisher_builder()
            .initial_max_slice_len(max_chunk_bytes.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(MAX_LOANED)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            // RetryUntilDelivered, but bounded: past `send_timeout`, or once the process is told to terminate, the
            // send fails instead of blocking on.
            .set_backpressure_handler(move |info: &BackpressureInfo| {
                if info.elapsed_time >= send_timeout || super::termination_requested() {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(ice("create publisher"))?;
        Ok(Self {
            publisher,
            to_learner,
            from_learner,
            _trajectories: trajectories,
            _to_learner_service: to_learner_service,
            _to_actors_service: to_actors_service,
            _node: node,
            run_id: run_id.to_owned(),
            actor_id,
            token: token_of(actor_id),
            cfg: *cfg,
            is_ready: false,
            num_published: 0,
        })
    }

    /// Loans a zero-initialised sample of `len` bytes (for a chunk, `ChunkLayout::total_bytes()`).
    pub fn loan(&self, len: usize) -> Result<LoanedChunk, ShmError> {
        let sample = self.publisher.loan_slice(len).map_err(ice("loan_slice"))?;
        Ok(LoanedChunk { sample })
    }

    /// Copies `bytes` into a fresh sample and publishes it like [`publish`](Self::publish); the sample is not
    /// zero-filled first. For chunks that already exist in memory (e.g. relayed ones); rollouts should write in
    /// place through [`loan`](Self::loan) instead.
    pub fn publish_copy(&mut self, bytes: &[u8]) -> Result<(), ShmError> {
        let sample = self.publisher.loan_slice_uninit(bytes.len()).map_err(ice("loan_slice_uninit"))?;
        self.publish(LoanedChunk { sample: sample.write_from_slice(bytes) })
    }

    /// Sends a written sample to the subscriber, first completing the handshake if this publisher has none yet
    /// (waiting up to [`ShmConfig::ready_timeout`]). Blocks while the subscriber's buffer is full, up to
    /// [`ShmConfig::send_timeout`] or until SIGINT/SIGTERM ([`ShmError::Terminated`]). A send that reaches no
    /// subscriber is [`ShmError::NotDelivered`].
    pub fn publish(&mut self, chunk: LoanedChunk) -> Result<(), ShmError> {
        if !self.is_ready {
            self.wait_ready(self.cfg.ready_timeout)?;
        }
        let num_delivered = chunk
            .sample
            .send()
            .map_err(|e| if super::termination_requested() { ShmError::Terminated } else { ice("send")(e) })?;
        if num_delivered == 0 {
            self.is_ready = false;
            return Err(ShmError::NotDelivered { actor_id: self.actor_id, num_published: self.num_published });
        }
        self.num_published += 1;
        self.to_learner.notify_with_custom_event_id(EventId::new(DATA_EVENT)).map_err(ice("notify data"))?;
        Ok(())
    }

    /// The handshake: repeats `hello(token)` until the subscriber answers `ready(token)`, which it sends only after
    /// connecting to this publisher. Returns at once when already done.
    pub fn wait_ready(&mut self, timeout: Duration) -> Result<(), ShmError> {
        if self.is_ready {
            return Ok(());
        }
        let deadline = Instant::now() + timeout;
        // Acknowledgements already pending answer an earlier hello (or a previous port of this actor id).
        self.from_learner.try_wait(|_| {}).map_err(ice("drain listener"))?;
        loop {
            if self.termination_requested() {
                return Err(ShmError::Terminated);
            }
            self.to_learner.notify_with_custom_event_id(self.token).map_err(ice("notify hello"))?;
            let now = Instant::now();
            if now >= deadline {
                return Err(ShmError::NotReady { run_id: self.run_id.clone(), actor_id: self.actor_id, timeout });
            }
            let mut is_acked = false;
            let token = self.token;
            self.from_learner
                .timed_wait(|event| is_acked |= event.id == token, HELLO_INTERVAL.min(deadline - now))
                .map_err(ice("wait for ready"))?;
            if is_acked {
                tracing::debug!(run_id = %self.run_id, actor_id = self.actor_id, "trajectory subscriber ready");
                self.is_ready = true;
                return Ok(());
            }
        }
    }

    /// True once a handshake completed and no delivery has failed since.
    pub fn is_ready(&self) -> bool {
        self.is_ready
    }

    /// Chunks delivered so far.
    pub fn num_published(&self) -> u64 {
        self.num_published
    }

    /// True once SIGINT/SIGTERM was received.
    pub fn termination_requested(&self) -> bool {
        super::termination_requested()
    }
}
