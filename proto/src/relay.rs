//! The trajectory relay (`tpsp.v1.TrajectoryRelay`): the chunk bytes that iceoryx2 carries on
//! the learner's host, over a client-streaming gRPC call from actors anywhere.
//!
//! - [`RelayService`] is the learner's side. It checks every chunk with [`ChunkView::parse`],
//!   the check a shared-memory sample gets, refuses a bad one with `INVALID_ARGUMENT` naming
//!   what is wrong (and counts it), and hands the good ones ([`CheckedChunk`]) to the learner's
//!   loop through a bounded queue: while the queue is full the handler stops reading the stream, so HTTP/2's
//!   flow control slows the sending actor instead of the learner buffering without limit.
//! - [`RelaySender`] is the actor's side: a task that streams the chunks it is given to the
//!   learner's current relay address, connecting (and reconnecting after a learner restart) on
//!   its own. [`RelaySender::send_blocking`] waits while its queue is full.
//! - [`AlignedBuf`] (the chunk module's) becomes a [`Bytes`] without a copy, so an actor writes a
//!   chunk in place and hands it over as it is.

use crate::chunk::{AlignedBuf, BUFFER_ALIGN, ChunkLayout, ChunkView, Expectation};
use crate::client::{Auth, ClientError, chain};
use crate::tls::TlsFiles;
use crate::v1;
use bytes::Bytes;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tonic::{Request, Response, Status, Streaming};

/// Chunks a relay holds between its streams and the learner's loop, and an actor holds before
/// its stream: small, so that a slow learner is felt by its actors within a chunk or two.
pub const RELAY_QUEUE: usize = 2;

/// `b` itself when it starts 8-byte aligned, else an aligned copy: a decoded message's bytes
/// may sit anywhere in the receive buffer.
pub fn aligned(b: Bytes) -> Bytes {
    if (b.as_ptr() as usize).is_multiple_of(BUFFER_ALIGN) { b } else { AlignedBuf::from_bytes(&b).into() }
}

/// Chunk bytes that passed [`ChunkView::parse`] in the relay's handler, immutable since
/// ([`Bytes`]): the learner's loop reads them without checking every value a second time.
#[derive(Clone, Debug)]
pub struct CheckedChunk {
    bytes: Bytes,
    expect: Expectation,
}

impl CheckedChunk {
    /// The chunk's view (its header and shape read again; its values were checked).
    pub fn view(&self) -> ChunkView<'_> {
        ChunkView::parse_shape(&self.bytes, &self.expect).expect("checked by the relay's handler; Bytes do not change")
    }

    pub fn bytes(&self) -> &[u8] {
        &self.bytes
    }
}

/// What a relay has taken and refused since it started.
#[derive(Debug, Default)]
pub struct RelayStats {
    /// Chunks checked and queued for the learner.
    pub chunks: AtomicU64,
    /// Their bytes.
    pub bytes: AtomicU64,
    /// Chunks refused (bad layout, run or values), each ending its stream.
    pub refused: AtomicU64,
    /// Streams opened.
    pub streams: AtomicU64,
    /// Streams open now (remote actors sending): the learner takes up to this many relay chunks
    /// per round, as it takes one per shared-memory publisher, so each actor gets its share.
    pub open: AtomicU64,
    /// Chunks that the decoder left at an address not 8-byte aligned, copied to one that is.
    pub realigned: AtomicU64,
}

/// The message for `chunk` from `worker_id`, padded so that the chunk's bytes start 8-byte
/// aligned relative to the message's first byte (the chunk is the message's last field).
pub fn message(worker_id: u64, chunk: Bytes) -> v1::TrajectoryChunk {
    use prost::encoding::encoded_len_varint;
    const ZEROS: [u8; 16] = [0; 16];
    // fixed64 worker_id: a tag byte and 8 bytes, absent when 0; then the chunk's tag and length.
    let head = if worker_id == 0 { 0 } else { 9 } + 1 + encoded_len_varint(chunk.len() as u64);
    // A pad field of p bytes takes 2 + p (p < 128; an empty one is not sent).
    let p = match (8 - head % 8) % 8 {
        0 => None,
        e @ 1..=2 => Some(e + 6),
        e => Some(e - 2),
    };
    let pad = p.map_or_else(Bytes::new, |p| Bytes::from_static(&ZEROS[..p]));
    v1::TrajectoryChunk { worker_id, pad, chunk }
}

/// The learner's side of the relay.
#[derive(Clone, Debug)]
pub struct RelayService {
    tx: mpsc::Sender<CheckedChunk>,
    expect: Expectation,
    token: Option<String>,
    stats: Arc<RelayStats>,
}

impl RelayService {
    /// A relay checking chunks against `expect` and queueing them for `rx`, the learner's
    /// receiver ([`RELAY_QUEUE`] deep). With `token`, every stream needs `Bearer <token>`.
    pub fn new(expect: Expectation, token: Option<String>) -> (Self, mpsc::Receiver<CheckedChunk>) {
        let (tx, rx) = mpsc::channel(RELAY_QUEUE);
        (RelayService { tx, expect, token, stats: Arc::default() }, rx)
    }

    pub fn stats(&self) -> Arc<RelayStats> {
        Arc::clone(&self.stats)
    }

    /// The tonic server for this service, taking messages up to one chunk of `layout` (and a
    /// little for the framing) and refusing larger ones.
    pub fn into_server(self, layout: &ChunkLayout) -> v1::trajectory_relay_server::TrajectoryRelayServer<Self> {
        v1::trajectory_relay_server::TrajectoryRelayServer::new(self).max_decoding_message_size(max_message(layout))
    }
}

/// The largest relay message for chunks of `layout`: the chunk, the worker id and the framing.
pub fn max_message(layout: &ChunkLayout) -> usize {
    layout.total_bytes() + 64
}

/// HTTP/2 flow-control window of a relay stream and connection, on both sides, for messages of
/// up to `max_message` bytes: two messages (1 MiB at least, 256 MiB at most). hyper's default
/// of 64 KiB stalls a multi-megabyte chunk on a window update every 64 KiB; two messages keep
/// the link busy while one is being read and still bound what is in flight.
pub fn window(max_message: usize) -> u32 {
    (2 * max_message).clamp(1 << 20, 256 << 20) as u32
}

/// HTTP/2 frame size of the relay (hyper's default is 16 KiB).
pub const RELAY_FRAME: u32 = 1 << 20;

/// A server builder with the relay's windows and frame size for messages of `layout`.
pub fn server_builder(layout: &ChunkLayout) -> tonic::transport::Server {
    let w = window(max_message(layout));
    tonic::transport::Server::builder()
        .initial_stream_window_size(w)
        .initial_connection_window_size(w)
        .max_frame_size(RELAY_FRAME)
}

/// Counts a stream in [`RelayStats::open`] while it lives, whichever way its handler returns.
struct OpenStream<'a>(&'a RelayStats);

impl<'a> OpenStream<'a> {
    fn new(stats: &'a RelayStats) -> Self {
        stats.open.fetch_add(1, Ordering::Relaxed);
        OpenStream(stats)
    }
}

impl Drop for OpenStream<'_> {
    fn drop(&mut self) {
        self.0.open.fetch_sub(1, Ordering::Relaxed);
    }
}

#[tonic::async_trait]
impl v1::trajectory_relay_server::TrajectoryRelay for RelayService {
    async fn push_chunks(
        &self,
        req: Request<Streaming<v1::TrajectoryChunk>>,
    ) -> Result<Response<v1::PushChunksReply>, Status> {
        crate::client::check_bearer(self.token.as_deref(), &req)?;
        self.stats.streams.fetch_add(1, Ordering::Relaxed);
        let _open = OpenStream::new(&self.stats);
        let mut stream = req.into_inner();
        let mut accepted = 0u64;
        while let Some(m) = stream.message().await? {
            let misaligned = !(m.chunk.as_ptr() as usize).is_multiple_of(BUFFER_ALIGN);
            let chunk = aligned(m.chunk);
            if misaligned {
                self.stats.realigned.fetch_add(1, Ordering::Relaxed);
            }
            if let Err(e) = ChunkView::parse(&chunk, &self.expect) {
                self.stats.refused.fetch_add(1, Ordering::Relaxed);
                return Err(Status::invalid_argument(format!(
                    "chunk: {e} (chunk {} of this stream from worker {}; the {accepted} before it were taken)",
                    accepted + 1,
                    m.worker_id
                )));
            }
            let n = chunk.len() as u64;
            // Waits while the learner's queue is full: the stream is not read meanwhile.
            let checked = CheckedChunk { bytes: chunk, expect: self.expect };
            self.tx.send(checked).await.map_err(|_| Status::unavailable("the learner is stopping"))?;
            self.stats.chunks.fetch_add(1, Ordering::Relaxed);
            self.stats.bytes.fetch_add(n, Ordering::Relaxed);
            accepted += 1;
        }
        Ok(Response::new(v1::PushChunksReply { accepted }))
    }
}

/// The relay client type.
pub type RelayClient = v1::trajectory_relay_client::TrajectoryRelayClient<
    tonic::service::interceptor::InterceptedService<tonic::transport::Channel, Auth>,
>;

/// Connect to a relay at `url` once, over TLS when `tls` has a CA, with the token from the
/// environment, sending messages up to `max_message` bytes.
pub async fn connect_relay(url: &str, tls: Option<&TlsFiles>, max_message: usize) -> Result<RelayClient, ClientError> {
    let w = window(max_message);
    let ep = crate::client::endpoint_for(url, tls)?
        .initial_stream_window_size(w)
        .initial_connection_window_size(w)
        .max_frame_size(RELAY_FRAME);
    let ch = ep.connect().await.map_err(|e| ClientError::Unreachable(url.into(), Duration::from_secs(2), chain(&e)))?;
    Ok(v1::trajectory_relay_client::TrajectoryRelayClient::with_interceptor(ch, Auth::from_env())
        .max_encoding_message_size(max_message))
}

/// The actor's side of the relay: chunks given to [`RelaySender::send_blocking`] are streamed
/// to the relay address that `addr` holds (empty: none yet), in order.
#[derive(Debug)]
pub struct RelaySender {
    tx: mpsc::Sender<Bytes>,
    rt: tokio::runtime::Handle,
}

/// A chunk could not be handed to the relay task: it has stopped.
#[derive(Debug, thiserror::Error)]
#[error("the relay task has stopped")]
pub struct RelayClosed;

impl RelaySender {
    /// Start the task on `rt`. `worker_id` names the actor in each message (it can change when
    /// the actor joins again); `max_message` bounds a message, as the relay does.
    pub fn start(
        rt: &tokio::runtime::Handle,
        addr: watch::Receiver<String>,
        worker_id: Arc<AtomicU64>,
        tls: Option<TlsFiles>,
        max_message: usize,
    ) -> Self {
        let (tx, rx) = mpsc::channel(RELAY_QUEUE);
        rt.spawn(pump(rx, addr, worker_id, tls, max_message));
        RelaySender { tx, rt: rt.clone() }
    }

    /// Queue one chunk, waiting while the queue is full (the learner's pace), and asking
    /// `stop` every 100 ms meanwhile: `Ok(false)` when it said to stop before the chunk could be
    /// queued (a learner that has gone for good leaves the queue full). Not from inside the
    /// runtime.
    pub fn send_blocking(&self, chunk: Bytes, stop: impl Fn() -> bool) -> Result<bool, RelayClosed> {
        loop {
            // The timer is made inside the runtime (it needs its time driver).
            let reserve = async { tokio::time::timeout(Duration::from_millis(100), self.tx.reserve()).await };
            match self.rt.block_on(reserve) {
                Ok(Ok(permit)) => {
                    permit.send(chunk);
                    return Ok(true);
                }
                Ok(Err(_)) => return Err(RelayClosed),
                Err(_) if stop() => return Ok(false),
                Err(_) => {}
            }
        }
    }
}

/// Stream `rx` to the relay, one call per connection: a call that fails (the learner went
/// away, or refused a chunk) loses the chunks in flight, and the next chunk opens a new one to
/// whatever address `addr` then holds.
async fn pump(
    mut rx: mpsc::Receiver<Bytes>,
    mut addr: watch::Receiver<String>,
    worker_id: Arc<AtomicU64>,
    tls: Option<TlsFiles>,
    max_message: usize,
) {
    // A chunk taken from `rx` before a call could start: it opens the next call.
    let mut first: Option<Bytes> = None;
    loop {
        if first.is_none() {
            match rx.recv().await {
                Some(c) => first = Some(c),
                None => return,
            }
        }
        let url = loop {
            let a = addr.borrow_and_update().clone();
            if !a.is_empty() {
                break a;
            }
            if addr.changed().await.is_err() {
                return;
            }
        };
        let mut client = match connect_relay(&url, tls.as_ref(), max_message).await {
            Ok(c) => c,
            Err(e) => {
                tracing::warn!("trajectory relay at {url}: {e}; retrying");
                tokio::time::sleep(Duration::from_millis(500)).await;
                continue;
            }
        };
        let (itx, irx) = mpsc::channel::<v1::TrajectoryChunk>(1);
        let id = Arc::clone(&worker_id);
        let call =
            tokio::spawn(async move { client.push_chunks(tokio_stream::wrappers::ReceiverStream::new(irx)).await });
        let message = |chunk: Bytes| message(id.load(Ordering::SeqCst), chunk);
        let mut call = std::pin::pin!(call);
        let mut open = true;
        if let Some(c) = first.take() {
            open = itx.send(message(c)).await.is_ok();
        }
        while open {
            tokio::select! {
                got = rx.recv() => match got {
                    Some(c) => open = itx.send(message(c)).await.is_ok(),
                    None => {
                        // The actor is done: end the stream and wait for the learner's reply.
                        drop(itx);
                        let _ = call.await;
                        return;
                    }
                },
                done = &mut call => {
                    match done {
                        Ok(Ok(_)) => {}
                        Ok(Err(s)) => tracing::warn!("trajectory relay at {url}: {}: {}", s.code(), s.message()),
                        Err(e) => tracing::warn!("trajectory relay task: {e}"),
                    }
                    break;
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The chunk's bytes start at a multiple of 8 in the encoded message, whatever the worker id
    /// and the chunk's length.
    #[test]
    fn the_pad_aligns_the_chunk_within_the_message() {
        use prost::Message as _;
        for worker_id in [0u64, 1, 7, u64::MAX] {
            // A chunk is never empty (its header alone is 64 bytes).
            for len in [1usize, 8, 100, 127, 128, 16_383, 16_384, 1 << 20, 16_690_000, (1 << 21) + 3] {
                let chunk = Bytes::from(vec![0xA5u8; len]);
                let m = message(worker_id, chunk);
                let enc = m.encode_to_vec();
                let offset = enc.len() - len;
                assert_eq!(offset % 8, 0, "worker {worker_id}, {len} bytes: the chunk starts at {offset}");
                let back = v1::TrajectoryChunk::decode(enc.as_slice()).unwrap();
                assert_eq!((back.worker_id, back.chunk.len()), (worker_id, len));
            }
        }
    }

    #[test]
    fn an_aligned_buffer_is_aligned_and_keeps_its_length() {
        let mut b = AlignedBuf::zeroed(13);
        b.as_bytes_mut()[12] = 7;
        let bytes: Bytes = b.into();
        assert_eq!(bytes.len(), 13);
        assert_eq!(bytes[12], 7);
        assert!((bytes.as_ptr() as usize).is_multiple_of(8));
        // A slice one byte in is not aligned, and `aligned` copies it.
        let inner = bytes.slice(1..);
        let a = aligned(inner.clone());
        assert!((a.as_ptr() as usize).is_multiple_of(8));
        assert_eq!(&a[..], &inner[..]);
    }
}
