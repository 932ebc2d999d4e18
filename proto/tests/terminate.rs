//! A SIGTERM ends a publish that is blocked on a full subscriber: the send returns `Terminated` at once instead of
//! waiting out `send_timeout`, and every port of the process keeps seeing the request. (A test binary of its own:
//! the signal goes to the whole process.)

use std::thread;
use std::time::{Duration, Instant};

use tpsp_proto::shm::{ChunkPublisher, ChunkSubscriber, ShmConfig, ShmError};

#[test]
fn sigterm_ends_a_publish_blocked_on_a_full_subscriber() {
    let run_id = format!("test-terminate-{}", std::process::id());
    let mut subscriber = ChunkSubscriber::open(&run_id).unwrap();
    let cfg = ShmConfig { send_timeout: Duration::from_secs(120), ..ShmConfig::default() };
    let publisher = {
        let run_id = run_id.clone();
        thread::spawn(move || {
            let mut publisher = ChunkPublisher::open_with(&run_id, 7, 4096, &cfg).unwrap();
            let mut num_sent = 0u64;
            loop {
                let loan = publisher.loan(64).unwrap();
                let t0 = Instant::now();
                if let Err(e) = publisher.publish(loan) {
                    return (e, t0.elapsed(), num_sent, publisher.termination_requested());
                }
                num_sent += 1;
            }
        })
    };
    // One chunk completes the handshake; then the subscriber stops taking them, its buffer fills and the
    // publisher blocks.
    let got = subscriber.recv_timeout(Duration::from_secs(20), |b| b.len()).unwrap();
    assert_eq!(got, Some(64), "the first chunk within 20 s");
    thread::sleep(Duration::from_millis(500));
    assert!(!publisher.is_finished(), "the publisher is blocked on the full buffer");
    let status = std::process::Command::new("kill").args(["-TERM", &std::process::id().to_string()]).status();
    assert!(status.as_ref().is_ok_and(|s| s.success()), "kill -TERM: {status:?}");
    let (err, blocked_for, num_sent, latched) = publisher.join().unwrap();
    assert!(matches!(err, ShmError::Terminated), "{err}");
    assert!(blocked_for < Duration::from_secs(60), "blocked for {blocked_for:?} (send_timeout 120 s)");
    assert!(num_sent >= 1, "{num_sent} chunks sent before the block");
    assert!(latched, "the publisher still sees the termination request");
    assert!(subscriber.termination_requested(), "so does the subscriber");
}
