//! Transport tests between threads of one process (each with its own node and ports, as separate processes would
//! have); every test uses its own run id so parallel tests never share a service.

use std::sync::atomic::{AtomicU32, Ordering};
use std::thread;
use std::time::Duration;

use super::*;
use crate::chunk::{ChunkLayout, ChunkMeta, ChunkView, ChunkWriter, Expectation};

const RUN_HASH: u64 = 0x5eed;
const NUM_CHUNKS: u64 = 50;
/// E = 16, T = 16, D = 998: about 1.1 MB per chunk.
const SHAPE: (usize, usize, usize) = (16, 16, 998);

fn unique_run_id(tag: &str) -> String {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    format!("test-{tag}-{}-{}", std::process::id(), COUNTER.fetch_add(1, Ordering::Relaxed))
}

fn layout() -> ChunkLayout {
    ChunkLayout::new(SHAPE.0, SHAPE.1, SHAPE.2).unwrap()
}

/// The value at element `idx` of row `t` of chunk `seq_no` (exactly representable).
fn obs_value(seq_no: u64, t: usize, idx: usize) -> f32 {
    ((seq_no as usize * 7 + t * 131 + idx) % 65_521) as f32
}

fn publish_all(run_id: &str, actor_id: u32) {
    let layout = layout();
    let mut publisher = ChunkPublisher::open(run_id, actor_id, layout.total_bytes()).unwrap();
    for seq_no in 0..NUM_CHUNKS {
        let mut loan = publisher.loan(layout.total_bytes()).unwrap();
        let meta = ChunkMeta { run_id_hash: RUN_HASH, actor_id, policy_version: 1, seq_no };
        let mut writer = ChunkWriter::new(loan.bytes_mut(), layout, &meta).unwrap();
        for t in 0..=layout.num_steps() {
            for (idx, x) in writer.obs_row_mut(t).iter_mut().enumerate() {
                *x = obs_value(seq_no, t, idx);
            }
            writer.value_row_mut(t).fill(seq_no as f32);
        }
        for t in 0..layout.num_steps() {
            writer.actions_row_mut(t).fill((seq_no % 91) as u16);
            writer.reward_row_mut(t).fill(-(t as f32));
            writer.done_row_mut(t)[0] = u8::from(t + 1 == layout.num_steps());
        }
        writer.finish();
        publisher.publish(loan).unwrap();
    }
    assert_eq!(publisher.num_published(), NUM_CHUNKS);
    // Keep the port alive until the subscriber has everything (dropping it early is allowed by iceoryx2, but the
    // test should not depend on it).
    thread::sleep(Duration::from_millis(200));
}

/// Receives NUM_CHUNKS chunks and checks order, header and every observation byte.
fn receive_all(subscriber: &mut ChunkSubscriber) {
    let expect = Expectation { run_id_hash: RUN_HASH, obs_dim: SHAPE.2 as u32 };
    let mut next_seq_no = 0;
    while next_seq_no < NUM_CHUNKS {
        let chunk = subscriber.recv_chunk_timeout(Duration::from_secs(20)).unwrap().expect("chunk within 20 s");
        assert_eq!(chunk.bytes().as_ptr() as usize % PAYLOAD_ALIGN, 0, "sample is 64-byte aligned");
        let view = ChunkView::parse(chunk.bytes(), &expect).unwrap();
        assert_eq!(view.header().seq_no, next_seq_no, "in order, none lost");
        for t in 0..=view.num_steps() {
            let row = view.obs_row(t);
            assert!(row.iter().enumerate().all(|(idx, &x)| x == obs_value(next_seq_no, t, idx)), "obs row {t}");
        }
        assert!(view.values().iter().all(|&v| v == next_seq_no as f32));
        assert!(view.actions().iter().all(|&a| a == (next_seq_no % 91) as u16));
        next_seq_no += 1;
    }
    assert!(subscriber.try_recv(|_| ()).unwrap().is_none(), "nothing extra");
}

#[test]
fn fifty_chunks_arrive_in_order_subscriber_first() {
    let run_id = unique_run_id("subfirst");
    let mut subscriber = ChunkSubscriber::open(&run_id).unwrap();
    let publisher = {
        let run_id = run_id.clone();
        thread::spawn(move || publish_all(&run_id, 3))
    };
    receive_all(&mut subscriber);
    publisher.join().unwrap();
}

#[test]
fn fifty_chunks_arrive_when_subscriber_starts_late() {
    let run_id = unique_run_id("sublate");
    let publisher = {
        let run_id = run_id.clone();
        thread::spawn(move || publish_all(&run_id, 4))
    };
    // The publisher is up and blocked in its first publish (handshake) before the subscriber exists.
    thread::sleep(Duration::from_millis(300));
    let receiver = thread::spawn(move || {
        let mut subscriber = ChunkSubscriber::open(&run_id).unwrap();
        receive_all(&mut subscriber);
    });
    receiver.join().unwrap();
    publisher.join().unwrap();
}

#[test]
fn two_publishers_interleave_without_loss() {
    let run_id = unique_run_id("two");
    let mut subscriber = ChunkSubscriber::open(&run_id).unwrap();
    let publishers: Vec<_> = [10u32, 11]
        .into_iter()
        .map(|actor_id| {
            let run_id = run_id.clone();
            thread::spawn(move || {
                let mut publisher = ChunkPublisher::open(&run_id, actor_id, 4096).unwrap();
                for seq_no in 0..20u64 {
                    let mut loan = publisher.loan(64).unwrap();
                    loan.bytes_mut()[..8].copy_from_slice(&seq_no.to_le_bytes());
                    loan.bytes_mut()[8..12].copy_from_slice(&actor_id.to_le_bytes());
                    publisher.publish(loan).unwrap();
                }
                thread::sleep(Duration::from_millis(200));
            })
        })
        .collect();
    let mut next = [0u64; 2];
    while next != [20, 20] {
        let (seq_no, actor_id) = subscriber
            .recv_timeout(Duration::from_secs(20), |bytes| {
                (
                    u64::from_le_bytes(bytes[..8].try_into().unwrap()),
                    u32::from_le_bytes(bytes[8..12].try_into().unwrap()),
                )
            })
            .unwrap()
            .expect("chunk within 20 s");
        let actor_idx = actor_id as usize - 10;
        assert_eq!(seq_no, next[actor_idx], "per-actor order");
        next[actor_idx] += 1;
    }
    for publisher in publishers {
        publisher.join().unwrap();
    }
}

#[test]
fn publish_without_subscriber_times_out() {
    let cfg = ShmConfig { ready_timeout: Duration::from_millis(50), ..ShmConfig::default() };
    let mut publisher = ChunkPublisher::open_with(&unique_run_id("nosub"), 1, 1024, &cfg).unwrap();
    let loan = publisher.loan(100).unwrap();
    assert_eq!(loan.len(), 100);
    assert!(loan.bytes().iter().all(|&b| b == 0), "loans are zero-initialised");
    assert!(matches!(publisher.publish(loan), Err(ShmError::NotReady { actor_id: 1, .. })));
    assert!(!publisher.is_ready());
}

#[test]
fn loans_larger_than_the_initial_size_grow() {
    const LENS: [usize; 3] = [1024, 5000, 300_000];
    let run_id = unique_run_id("grow");
    let mut subscriber = ChunkSubscriber::open(&run_id).unwrap();
    let publisher = thread::spawn(move || {
        let mut publisher = ChunkPublisher::open(&run_id, 2, 1024).unwrap();
        for len in LENS {
            let mut loan = publisher.loan(len).unwrap();
            loan.bytes_mut()[len - 1] = 0xAB;
            publisher.publish(loan).unwrap();
        }
        thread::sleep(Duration::from_millis(200));
    });
    for len in LENS {
        let chunk = subscriber.recv_chunk_timeout(Duration::from_secs(20)).unwrap().expect("chunk within 20 s");
        assert_eq!((chunk.len(), chunk[len - 1]), (len, 0xAB));
    }
    publisher.join().unwrap();
}

#[test]
fn subscriber_handshake_runs_inside_recv() {
    // The handshake needs the subscriber to poll: a publisher waits while nobody receives.
    let run_id = unique_run_id("poll");
    let mut subscriber = ChunkSubscriber::open(&run_id).unwrap();
    let mut publisher = ChunkPublisher::open(&run_id, 5, 1024).unwrap();
    assert!(publisher.wait_ready(Duration::from_millis(30)).is_err());
    assert_eq!(subscriber.number_of_publishers(), 0, "no hello taken in yet");
    let waiter = thread::spawn(move || publisher.wait_ready(Duration::from_secs(10)).map(|()| publisher));
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while !waiter.is_finished() && std::time::Instant::now() < deadline {
        assert!(subscriber.recv_timeout(Duration::from_millis(5), |bytes| bytes.len()).unwrap().is_none());
    }
    let publisher = waiter.join().unwrap().unwrap();
    assert!(publisher.is_ready());
    assert_eq!(subscriber.number_of_publishers(), 1);
}

#[test]
fn run_ids_are_validated() {
    for bad in ["", "a/b", "has space", &"x".repeat(65)] {
        assert!(matches!(ChunkSubscriber::open(bad), Err(ShmError::InvalidRunId { .. })), "{bad:?}");
    }
}

#[test]
fn ports_are_send() {
    fn assert_send<T: Send>() {}
    assert_send::<ChunkPublisher>();
    assert_send::<ChunkSubscriber>();
    assert_send::<LoanedChunk>();
    assert_send::<ReceivedChunk>();
}

/// Two actors that always have a chunk ready and a subscriber slower than both: it takes from them in turn
/// (one shared service would let one actor's queue starve the other's).
#[test]
fn a_slow_subscriber_takes_from_every_actor_in_turn() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let run_id = unique_run_id("fair");
    let mut subscriber = ChunkSubscriber::open(&run_id).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let cfg = ShmConfig { send_timeout: Duration::from_secs(5), ..ShmConfig::default() };
    let publishers: Vec<_> = [20u32, 21]
        .into_iter()
        .map(|actor_id| {
            let (run_id, stop) = (run_id.clone(), stop.clone());
            thread::spawn(move || {
                let mut publisher = ChunkPublisher::open_with(&run_id, actor_id, 4096, &cfg).unwrap();
                while !stop.load(Ordering::SeqCst) {
                    let mut loan = publisher.loan(64).unwrap();
                    loan.bytes_mut()[..4].copy_from_slice(&actor_id.to_le_bytes());
                    if publisher.publish(loan).is_err() {
                        break;
                    }
                }
            })
        })
        .collect();
    let recv = |subscriber: &mut ChunkSubscriber| {
        subscriber
            .recv_timeout(Duration::from_secs(20), |b| u32::from_le_bytes(b[..4].try_into().unwrap()))
            .unwrap()
            .expect("chunk within 20 s")
    };
    // Until both are connected and their queues are full.
    let mut seen = [false; 2];
    while seen != [true; 2] {
        seen[recv(&mut subscriber) as usize - 20] = true;
    }
    thread::sleep(Duration::from_millis(100));
    let mut counts = [0usize; 2];
    for _ in 0..40 {
        counts[recv(&mut subscriber) as usize - 20] += 1;
        thread::sleep(Duration::from_millis(5));
    }
    assert!(counts[0] >= 18 && counts[1] >= 18, "chunks per actor: {counts:?}");
    stop.store(true, Ordering::SeqCst);
    drop(subscriber);
    for publisher in publishers {
        publisher.join().unwrap();
    }
}
