//! [`ChunkSubscriber`]: the learner's end. Receives chunk bytes zero-copy and answers publishers' handshakes.

use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use super::{
    DATA_EVENT, EventService, MAX_TOKEN, MAX_WAIT_SLICE, RunNames, ShmConfig, ShmError, ShmService, TrajectoryService,
    create_node, ice, open_event_service, open_trajectory_service,
};

/// A received sample, borrowed from shared memory until dropped (a subscriber holds at most 2 at once; drop each
/// after parsing or copying it).
pub struct ReceivedChunk {
    sample: Sample<ShmService, [u8], ()>,
}

impl ReceivedChunk {
    /// The chunk bytes as published; the start is 64-byte aligned. Untrusted: parse them with
    /// [`ChunkView::parse`](crate::chunk::ChunkView::parse).
    pub fn bytes(&self) -> &[u8] {
        self.sample.payload()
    }
}

impl std::ops::Deref for ReceivedChunk {
    type Target = [u8];

    fn deref(&self) -> &[u8] {
        self.bytes()
    }
}

impl std::fmt::Debug for ReceivedChunk {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReceivedChunk").field("len", &self.bytes().len()).finish_non_exhaustive()
    }
}

/// One actor's trajectory service (or several actors', if their ids share a token) and our subscriber on it.
/// Fields drop in order: port, then service.
struct ActorPort {
    token: usize,
    subscriber: Subscriber<ShmService, [u8], ()>,
    service: TrajectoryService,
}

/// Receives the chunks of every actor of a run, round-robin over actors. Fields drop in order: ports, services,
/// node.
pub struct ChunkSubscriber {
    actors: Vec<ActorPort>,
    /// Where the next round-robin scan starts.
    next_actor: usize,
    from_actors: Listener<ShmService>,
    to_actors: Notifier<ShmService>,
    _to_learner_service: EventService,
    _to_actors_service: EventService,
    node: Node<ShmService>,
    names: RunNames,
    cfg: ShmConfig,
    run_id: String,
    /// `pending_hellos[token]`: a hello with that token arrived and is not yet answered.
    pending_hellos: Vec<bool>,
    has_pending_hellos: bool,
}

impl std::fmt::Debug for ChunkSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChunkSubscriber").field("run_id", &self.run_id).finish_non_exhaustive()
    }
}

impl ChunkSubscriber {
    /// Opens (or creates) the run's event services with [`ShmConfig::default`]. Each actor's trajectory service is
    /// subscribed to when it first says hello; publishers already waiting are connected on the first receive
    /// call.
    pub fn open(run_id: &str) -> Result<Self, ShmError> {
        Self::open_with(run_id, &ShmConfig::default())
    }

    /// [`open`](Self::open) with explicit sizing and timeouts.
    pub fn open_with(run_id: &str, cfg: &ShmConfig) -> Result<Self, ShmError> {
        let names = RunNames::new(run_id)?;
        let node = create_node("tpsp-learner")?;
        let to_actors_service = open_event_service(&node, &names.to_actors, cfg)?;
        let to_learner_service = open_event_service(&node, &names.to_learner, cfg)?;
        let from_actors = to_learner_service.listener_builder().create().map_err(ice("create listener"))?;
        let to_actors = to_actors_service.notifier_builder().create().map_err(ice("create notifier"))?;
        Ok(Self {
            actors: Vec::new(),
            next_actor: 0,
            from_actors,
            to_actors,
            _to_learner_service: to_learner_service,
            _to_actors_service: to_actors_service,
            node,
            names,
            cfg: *cfg,
            run_id: run_id.to_owned(),
            pending_hellos: vec![false; MAX_TOKEN + 1],
            has_pending_hellos: false,
        })
    }

    /// Non-blocking: answers pending handshakes, then lends the next buffered chunk's bytes to `f` and returns
    /// its result (`Ok(None)` when nothing is buffered). The sample goes back to the publisher when `f` returns.
    pub fn try_recv<R>(&mut self, f: impl FnOnce(&[u8]) -> R) -> Result<Option<R>, ShmError> {
        Ok(self.try_recv_chunk()?.map(|chunk| f(chunk.bytes())))
    }

    /// Like [`try_recv`](Self::try_recv), but sleeps on the run's event service until a chunk arrives or `timeout`
    /// passes (`Ok(None)`). Returns [`ShmError::Terminated`] once SIGINT/SIGTERM was received.
    pub fn recv_timeout<R>(&mut self, timeout: Duration, f: impl FnOnce(&[u8]) -> R) -> Result<Option<R>, ShmError> {
        Ok(self.recv_chunk_timeout(timeout)?.map(|chunk| f(chunk.bytes())))
    }

    /// [`try_recv`](Self::try_recv) that returns the sample itself, to hold it past the call.
    pub fn try_recv_chunk(&mut self) -> Result<Option<ReceivedChunk>, ShmError> {
        let (pending, has_pending) = (&mut self.pending_hellos, &mut self.has_pending_hellos);
        self.from_actors.try_wait(|event| note_event(pending, has_pending, event)).map_err(ice("try_wait"))?;
        self.answer_hellos()?;
        // Round-robin: start after the actor that gave the last chunk.
        let n = self.actors.len();
        for i in 0..n {
            let k = (self.next_actor + i) % n;
            if let Some(sample) = self.actors[k].subscriber.receive().map_err(ice("receive"))? {
                self.next_actor = (k + 1) % n;
                return Ok(Some(ReceivedChunk { sample }));
            }
        }
        Ok(None)
    }

    /// [`recv_timeout`](Self::recv_timeout) that returns the sample itself, to hold it past the call.
    pub fn recv_chunk_timeout(&mut self, timeout: Duration) -> Result<Option<ReceivedChunk>, ShmError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(chunk) = self.try_recv_chunk()? {
                return Ok(Some(chunk));
            }
            if self.termination_requested() {
                return Err(ShmError::Terminated);
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            let (pending, has_pending) = (&mut self.pending_hellos, &mut self.has_pending_hellos);
            self.from_actors
                .timed_wait(|event| note_event(pending, has_pending, event), MAX_WAIT_SLICE.min(deadline - now))
                .map_err(ice("timed_wait"))?;
        }
    }

    /// Publishers currently registered with the trajectory services of the actors that said hello.
    pub fn number_of_publishers(&self) -> usize {
        self.actors.iter().map(|a| a.service.dynamic_config().number_of_publishers()).sum()
    }

    /// True once SIGINT/SIGTERM was received.
    pub fn termination_requested(&self) -> bool {
        super::termination_requested()
    }

    /// Subscribes to the service of every actor that said hello (once) and connects to its publishers, then
    /// acknowledges each of them.
    fn answer_hellos(&mut self) -> Result<(), ShmError> {
        if !self.has_pending_hellos {
            return Ok(());
        }
        self.has_pending_hellos = false;
        for token in 0..self.pending_hellos.len() {
            if !std::mem::take(&mut self.pending_hellos[token]) {
                continue;
            }
            let k = match self.actors.iter().position(|a| a.token == token) {
                Some(k) => k,
                None => {
                    let opened = open_trajectory_service(&self.node, &self.names, EventId::new(token), &self.cfg)
                        .and_then(|service| {
                            let subscriber = service
                                .subscriber_builder()
                                .buffer_size(self.cfg.buffer_chunks.max(1))
                                .create()
                                .map_err(ice("create subscriber"))?;
                            Ok(ActorPort { token, subscriber, service })
                        });
                    match opened {
                        Ok(port) => self.actors.push(port),
                        // E.g. the actor died between its hello and now: it will say hello again.
                        Err(e) => {
                            tracing::warn!(run_id = %self.run_id, token, "cannot subscribe to an actor yet: {e}");
                            continue;
                        }
                    }
                    self.actors.len() - 1
                }
            };
            // A hello is sent only after its publisher port exists, so the service lists it now; if it lists none,
            // the port that said hello is gone again and there is nobody to acknowledge.
            let port = &self.actors[k];
            if port.service.dynamic_config().number_of_publishers() > 0 {
                port.subscriber.update_connections().map_err(ice("update_connections"))?;
                self.to_actors.notify_with_custom_event_id(EventId::new(token)).map_err(ice("notify ready"))?;
            }
        }
        tracing::debug!(run_id = %self.run_id, actors = self.actors.len(), "answered trajectory publishers' hellos");
        Ok(())
    }
}

fn note_event(pending: &mut [bool], has_pending: &mut bool, event: EventActivation) {
    let token = event.id.as_value();
    if token != DATA_EVENT
        && let Some(slot) = pending.get_mut(token)
    {
        *slot = true;
        *has_pending = true;
    }
}
