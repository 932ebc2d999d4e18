//! The worker session (`tpsp_proto::session`) against the real coordinator service on loopback:
//! a join, a lapsed lease joined again under the same name, a restarted coordinator of the same
//! run joined again, another run's coordinator refused, the stop heard, and the run's news (the
//! perturber's address) followed.

use std::sync::Arc;
use std::time::Duration;
use tpsp_coordinator::service::CoordinatorService;
use tpsp_coordinator::state::Core;
use tpsp_proto::config::RunConfig;
use tpsp_proto::session::{Beat, Session};
use tpsp_proto::v1;
use tpsp_sim::source::SceneSource;

/// A coordinator of run `run_id` on `addr` (port 0: a free one) until `shutdown` fires.
async fn coordinator(
    run_id: &str,
    addr: std::net::SocketAddr,
) -> (CoordinatorService, std::net::SocketAddr, tokio::sync::oneshot::Sender<()>, tokio::task::JoinHandle<()>) {
    let mut cfg = RunConfig::default();
    cfg.run.scenes = "gen:*@0..4".into();
    cfg.coordinator.lease_ms = 600;
    let source = Arc::new(SceneSource::parse(&cfg.run.scenes).unwrap());
    let svc = CoordinatorService::new(Core::new(cfg, run_id.into(), source, None));
    let (listener, bound) = tpsp_coordinator::server::bind(addr).await.unwrap();
    let metrics = Arc::new(tpsp_coordinator::http::Metrics::new());
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let server = svc.clone();
    let task = tokio::spawn(async move {
        tpsp_coordinator::server::serve(listener, server, metrics, None, async {
            let _ = rx.await;
        })
        .await
        .unwrap();
    });
    (svc, bound, tx, task)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_keeps_its_lease_joins_again_and_hears_the_stop() {
    let (svc, addr, shutdown, server) = coordinator("run-a", "127.0.0.1:0".parse().unwrap()).await;
    let url = format!("http://{addr}");
    let mut s = Session::join(&url, v1::Role::Actor, "actor-0", Duration::from_secs(10)).await.unwrap();
    assert_eq!(s.run_id(), "run-a");
    assert_eq!(s.config().unwrap().run.scenes, "gen:*@0..4", "the run's config comes with the join");
    let first = s.worker_id();
    assert!(first > 0);
    assert!(matches!(s.beat().await, Beat::Alive(_)));

    // The lease lapses (no heartbeat for longer than it): the next beat joins again under the
    // same name and takes the new id, which every task sending as this worker sees.
    let cell = s.id_cell();
    tokio::time::sleep(Duration::from_millis(900)).await;
    svc.core().expire();
    match s.beat().await {
        Beat::Rejoined { worker_id } => {
            assert!(worker_id != first && cell.load(std::sync::atomic::Ordering::SeqCst) == worker_id)
        }
        other => panic!("expected a re-join, got {other:?}"),
    }
    assert!(matches!(s.beat().await, Beat::Alive(_)));

    // The heartbeats keep the lease through several lease lengths, and carry the news: a
    // perturber that joins is heard of.
    let hb = s.keep_alive(&tokio::runtime::Handle::current());
    let mut news = hb.news();
    let mut p = Session::join(&url, v1::Role::Perturber, "perturber-0", Duration::from_secs(10)).await.unwrap();
    p.advertise("http://127.0.0.1:9").await.unwrap();
    let _p_hb = p.keep_alive(&tokio::runtime::Handle::current());
    for _ in 0..8 {
        tokio::time::sleep(Duration::from_millis(250)).await;
        svc.core().expire();
    }
    let id = s.worker_id();
    assert_eq!(id, cell.load(std::sync::atomic::Ordering::SeqCst));
    assert!(svc.core().heartbeat(id), "the lease held: still a member after 2 s with a 0.6 s lease");
    tokio::time::timeout(Duration::from_secs(5), news.wait_for(|n| n.perturber_addr == "http://127.0.0.1:9"))
        .await
        .expect("the perturber's address reaches the actor's news")
        .unwrap();
    assert!(!hb.stopping());

    // The coordinator goes away and a new one of the same run takes its address (a restart with
    // --resume): the session joins it by itself.
    shutdown.send(()).unwrap();
    server.await.unwrap();
    let (svc2, _, shutdown2, server2) = coordinator("run-a", addr).await;
    let mut joined = false;
    for _ in 0..40 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        if svc2.core().heartbeat(s.worker_id()) {
            joined = true;
            break;
        }
    }
    assert!(joined, "the session joined the restarted coordinator");
    assert!(!hb.stopping());

    // The run stops: every session hears it, the synchronous flag and the async signal alike.
    svc2.core().stopping = true;
    let mut signal = hb.stop_signal();
    tokio::time::timeout(Duration::from_secs(3), signal.wait_for(|s| *s)).await.expect("the stop is heard").unwrap();
    assert!(hb.stopping() && hb.stop_flag().load(std::sync::atomic::Ordering::SeqCst));
    drop(hb);
    shutdown2.send(()).unwrap();
    server2.await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_coordinator_of_another_run_stops_the_session() {
    let (_svc, addr, shutdown, server) = coordinator("run-a", "127.0.0.1:0".parse().unwrap()).await;
    let url = format!("http://{addr}");
    let s = Session::join(&url, v1::Role::Learner, "learner-0", Duration::from_secs(10)).await.unwrap();
    let hb = s.keep_alive(&tokio::runtime::Handle::current());
    shutdown.send(()).unwrap();
    server.await.unwrap();
    // Another run on the same address: this worker's versions and chunks belong to none of it.
    let (svc_b, _, shutdown_b, server_b) = coordinator("run-b", addr).await;
    let mut signal = hb.stop_signal();
    tokio::time::timeout(Duration::from_secs(5), signal.wait_for(|s| *s))
        .await
        .expect("a session that finds another run stops")
        .unwrap();
    // The worker then exits with an error (so that a supervisor that restarts failed workers
    // starts it again in the new run), not as a run that finished.
    match hb.finish() {
        Err(tpsp_proto::session::SessionError::OtherRun { joined, now }) => {
            assert_eq!((joined.as_str(), now.as_str()), ("run-a", "run-b"));
        }
        other => panic!("expected OtherRun, got {other:?}"),
    }
    assert!(hb.stopping());
    drop(svc_b);
    shutdown_b.send(()).unwrap();
    server_b.await.unwrap();
}
