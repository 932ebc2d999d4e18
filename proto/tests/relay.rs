//! The trajectory relay on loopback: good chunks arrive in order and whole, a bad one ends its
//! stream with INVALID_ARGUMENT naming what is wrong (and is counted), a caller without the
//! run's token is refused, and a learner that stops reading stops its actor within a few chunks
//! (the stream is bounded), which then goes on when the learner does. The same chunk sent over
//! iceoryx2 and over the relay arrives bit-identical, and the same corruption is refused on both
//! paths with the same reason.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tpsp_proto::chunk::{AlignedBuf, ChunkLayout, ChunkMeta, ChunkView, ChunkWriter, Expectation};
use tpsp_proto::relay::{RelaySender, RelayService, connect_relay, max_message};
use tpsp_proto::v1;

const RUN: u64 = 0xfeed_beef;

/// A chunk whose every field holds a value of its own (not zeros), so a byte moved or lost shows.
fn chunk(layout: ChunkLayout, seq_no: u64, nan: bool) -> AlignedBuf {
    let mut buf = AlignedBuf::zeroed(layout.total_bytes());
    let meta = ChunkMeta { run_id_hash: RUN, actor_id: 2, policy_version: 1, seq_no };
    let mut w = ChunkWriter::new(buf.as_bytes_mut(), layout, &meta).unwrap();
    for t in 0..=layout.num_steps() {
        for (i, x) in w.obs_row_mut(t).iter_mut().enumerate() {
            *x = (t * 31 + i) as f32 * 0.25 - 3.0;
        }
        w.value_row_mut(t).fill(t as f32 * 0.5);
    }
    for t in 0..layout.num_steps() {
        w.actions_row_mut(t).fill((t * 7 % 91) as u16);
        w.reward_row_mut(t).fill(-(t as f32) * 0.125);
    }
    if nan {
        w.reward_row_mut(1)[0] = f32::NAN;
    }
    w.finish();
    buf
}

/// A relay on 127.0.0.1:0 on `rt`: its URL, stats and the learner's receiver.
fn serve(
    rt: &tokio::runtime::Runtime,
    layout: ChunkLayout,
    token: Option<&str>,
) -> (String, Arc<tpsp_proto::relay::RelayStats>, tokio::sync::mpsc::Receiver<tpsp_proto::relay::CheckedChunk>) {
    let expect = Expectation { run_id_hash: RUN, obs_dim: layout.obs_dim() as u32 };
    let (svc, rx) = RelayService::new(expect, token.map(String::from));
    let stats = svc.stats();
    let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
    let addr = listener.local_addr().unwrap();
    let server = svc.into_server(&layout);
    rt.spawn(async move {
        let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
        tpsp_proto::relay::server_builder(&layout).add_service(server).serve_with_incoming(incoming).await.unwrap();
    });
    (format!("http://{addr}"), stats, rx)
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap()
}

#[test]
fn good_chunks_arrive_whole_and_a_bad_one_is_refused_by_name() {
    let rt = runtime();
    let layout = ChunkLayout::new(4, 8, 6).unwrap();
    let (url, stats, mut rx) = serve(&rt, layout, None);
    let expect = Expectation { run_id_hash: RUN, obs_dim: 6 };
    // Two good chunks then a NaN reward, on one stream.
    let msgs: Vec<v1::TrajectoryChunk> = [(0, false), (1, false), (2, true)]
        .into_iter()
        .map(|(seq, nan)| tpsp_proto::relay::message(9, chunk(layout, seq, nan).into()))
        .collect();
    let reply = rt.block_on(async {
        let mut c = connect_relay(&url, None, max_message(&layout)).await.unwrap();
        c.push_chunks(tokio_stream::iter(msgs)).await
    });
    let status = reply.unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    let m = status.message();
    assert!(m.contains("non-finite reward") && m.contains("step 1, env 0") && m.contains("chunk 3"), "{m}");
    assert_eq!(stats.refused.load(Ordering::Relaxed), 1);
    assert_eq!(stats.chunks.load(Ordering::Relaxed), 2);
    for seq in 0..2 {
        let got = rx.try_recv().unwrap();
        assert!((got.bytes().as_ptr() as usize).is_multiple_of(8), "queued chunks are aligned");
        // The checked view reads as a full parse does.
        assert_eq!(got.view().seq_no(), ChunkView::parse(got.bytes(), &expect).unwrap().seq_no());
        assert_eq!(got.view().seq_no(), seq, "in order");
    }
    assert!(rx.try_recv().is_err(), "the bad chunk was not queued");
    // A chunk larger than the run's layout is refused before it is read (RESOURCE_EXHAUSTED or
    // OUT_OF_RANGE: tonic's own limit, without the size layer of the roles' servers).
    let big = ChunkLayout::new(8, 8, 6).unwrap();
    let msg = tpsp_proto::relay::message(9, chunk(big, 0, false).into());
    let status = rt
        .block_on(async {
            let mut c = connect_relay(&url, None, max_message(&big)).await.unwrap();
            c.push_chunks(tokio_stream::iter(vec![msg])).await
        })
        .unwrap_err();
    assert!(matches!(status.code(), tonic::Code::OutOfRange | tonic::Code::ResourceExhausted), "{status:?}");
}

#[test]
fn a_relay_with_a_token_refuses_callers_without_it() {
    let rt = runtime();
    let layout = ChunkLayout::new(2, 2, 3).unwrap();
    let (url, stats, _rx) = serve(&rt, layout, Some("s3cret"));
    let msg = tpsp_proto::relay::message(1, chunk(layout, 0, false).into());
    // TPSP_TOKEN is not set in this test process, so the client sends no token.
    assert!(std::env::var("TPSP_TOKEN").is_err(), "run this test without TPSP_TOKEN");
    let status = rt
        .block_on(async {
            let mut c = connect_relay(&url, None, max_message(&layout)).await.unwrap();
            c.push_chunks(tokio_stream::iter(vec![msg])).await
        })
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::Unauthenticated, "{status:?}");
    assert_eq!(stats.chunks.load(Ordering::Relaxed), 0);
}

/// Backpressure: with the learner not reading, an actor sending 40 chunks of ~0.5 MB gets only
/// a few of them queued or in flight and then waits; once the learner reads, all 40 arrive.
#[test]
fn a_learner_that_stops_reading_holds_its_actor_back() {
    let server_rt = runtime();
    let client_rt = runtime();
    let layout = ChunkLayout::new(64, 64, 30).unwrap();
    assert!(layout.total_bytes() > 500_000, "{}", layout.total_bytes());
    let (url, stats, mut rx) = serve(&server_rt, layout, None);
    let (_tx, addr) = tokio::sync::watch::channel(url);
    let sender = RelaySender::start(client_rt.handle(), addr, Arc::new(AtomicU64::new(3)), None, max_message(&layout));
    let queued = Arc::new(AtomicU64::new(0));
    let q = Arc::clone(&queued);
    let t = std::thread::spawn(move || {
        for seq in 0..40 {
            assert!(sender.send_blocking(chunk(layout, seq, false).into(), || false).unwrap());
            q.fetch_add(1, Ordering::SeqCst);
        }
        sender
    });
    std::thread::sleep(Duration::from_secs(2));
    let held = queued.load(Ordering::SeqCst);
    // The actor's queue (2), the stream's (1), the relay's (2), the handler's pending send (1)
    // and HTTP/2's windows: far fewer than 40.
    assert!(held < 20, "{held} of 40 chunks left the actor while the learner read none");
    assert!(stats.chunks.load(Ordering::Relaxed) <= 3, "{:?}", stats);
    // One stream is open: the learner's loop gives the relay one slot per open stream.
    assert_eq!(stats.open.load(Ordering::Relaxed), 1, "{stats:?}");
    let expect = Expectation { run_id_hash: RUN, obs_dim: 30 };
    for seq in 0..40 {
        let c = server_rt
            .block_on(async { tokio::time::timeout(Duration::from_secs(30), rx.recv()).await })
            .unwrap()
            .unwrap();
        assert_eq!(ChunkView::parse(c.bytes(), &expect).unwrap().seq_no(), seq);
    }
    let sender = t.join().unwrap();
    assert_eq!(queued.load(Ordering::SeqCst), 40);
    drop(sender);
    // The actor gone, its stream ends and is no longer counted as open.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while stats.open.load(Ordering::Relaxed) != 0 {
        assert!(std::time::Instant::now() < deadline, "the stream still counts as open: {stats:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(stats.streams.load(Ordering::Relaxed), 1);
}

#[test]
fn a_chunk_arrives_bit_identical_over_shm_and_the_relay_and_a_corrupt_one_is_refused_on_both() {
    use tpsp_proto::shm::{ChunkPublisher, ChunkSubscriber};
    let layout = ChunkLayout::new(4, 8, 6).unwrap();
    let expect = Expectation { run_id_hash: RUN, obs_dim: 6 };
    let (good, bad) = (chunk(layout, 5, false), chunk(layout, 6, true));
    let sent: Vec<Vec<u8>> = [&good, &bad].iter().map(|b| b.as_bytes().to_vec()).collect();

    // Over iceoryx2: what the learner's intake reads, checked as it checks it.
    let run_id = format!("xport-{}", std::process::id());
    let mut sub = ChunkSubscriber::open(&run_id).unwrap();
    let publisher = {
        let (run_id, sent) = (run_id.clone(), sent.clone());
        std::thread::spawn(move || {
            let mut p = ChunkPublisher::open(&run_id, 2, layout.total_bytes()).unwrap();
            for bytes in &sent {
                p.publish_copy(bytes).unwrap();
            }
            std::thread::sleep(Duration::from_millis(200));
        })
    };
    let shm_good = sub.recv_chunk_timeout(Duration::from_secs(20)).unwrap().expect("a chunk within 20 s");
    let shm_good_bytes = shm_good.bytes()[..layout.total_bytes()].to_vec();
    assert!(ChunkView::parse(&shm_good_bytes, &expect).is_ok());
    let shm_bad = sub.recv_chunk_timeout(Duration::from_secs(20)).unwrap().expect("a chunk within 20 s");
    let shm_refusal = ChunkView::parse(&shm_bad.bytes()[..layout.total_bytes()], &expect).unwrap_err().to_string();
    publisher.join().unwrap();

    // Over the relay: what its handler queues for the learner, and what it refuses.
    let rt = runtime();
    let (url, stats, mut rx) = serve(&rt, layout, None);
    let msg = |b: &AlignedBuf| tpsp_proto::relay::message(9, AlignedBuf::from_bytes(b.as_bytes()).into());
    rt.block_on(async {
        let mut c = connect_relay(&url, None, max_message(&layout)).await.unwrap();
        c.push_chunks(tokio_stream::iter(vec![msg(&good)])).await
    })
    .unwrap();
    let relay_good = rx.try_recv().expect("the good chunk is queued");
    let status = rt
        .block_on(async {
            let mut c = connect_relay(&url, None, max_message(&layout)).await.unwrap();
            c.push_chunks(tokio_stream::iter(vec![msg(&bad)])).await
        })
        .unwrap_err();

    assert_eq!(shm_good_bytes, sent[0], "shared memory delivers the bytes sent");
    assert_eq!(relay_good.bytes(), &sent[0][..], "the relay delivers the bytes sent");
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    assert!(shm_refusal.contains("non-finite reward") && shm_refusal.contains("step 1, env 0"), "{shm_refusal}");
    assert!(
        status.message().contains(&shm_refusal),
        "the same reason on both paths: {:?} / {shm_refusal:?}",
        status.message()
    );
    assert_eq!((stats.chunks.load(Ordering::Relaxed), stats.refused.load(Ordering::Relaxed)), (1, 1));
    assert!(rx.try_recv().is_err(), "the corrupt chunk was not queued");
}
