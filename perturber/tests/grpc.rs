//! The Perturber service over real gRPC: bad input gets INVALID_ARGUMENT naming the field, and
//! the service keeps serving.

use std::sync::{Arc, Mutex};
use tonic::Code;
use tpsp_perturber::service::{PerturberCore, PerturberService};
use tpsp_proto::config::RunConfig;
use tpsp_proto::v1;
use tpsp_proto::v1::perturber_client::PerturberClient;
use tpsp_proto::v1::perturber_server::PerturberServer;
use tpsp_sim::source::SceneSource;

type Core = Arc<Mutex<PerturberCore>>;
type Client = PerturberClient<tonic::transport::Channel>;

/// A perturber of `mode` on `gen:*@0..10`, served on a free loopback port as the perturber
/// binary serves it (the size-status layer, a decoding limit of `max_bytes`).
async fn serve(mode: &str, max_bytes: usize) -> (Core, Arc<SceneSource>, Client) {
    let mut cfg = RunConfig::default();
    cfg.perturber.enabled = true;
    cfg.perturber.mode = mode.into();
    cfg.run.scenes = "gen:*@0..10".into();
    let source = Arc::new(SceneSource::parse(&cfg.run.scenes).unwrap());
    let core = Arc::new(Mutex::new(PerturberCore::new(cfg, source.clone()).unwrap()));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let svc = PerturberService::new(core.clone(), None, None);
    tokio::spawn(async move {
        tonic::transport::Server::builder()
            .layer(tpsp_proto::size_limit::SizeStatusLayer)
            .add_service(PerturberServer::new(svc).max_decoding_message_size(max_bytes))
            .serve_with_incoming(tonic::transport::server::TcpIncoming::from(listener))
            .await
    });
    let client = loop {
        match PerturberClient::connect(format!("http://{addr}")).await {
            Ok(c) => break c,
            Err(_) => tokio::time::sleep(std::time::Duration::from_millis(50)).await,
        }
    };
    (core, source, client)
}

/// Scene `i` of `source`, from D, with seed `i`.
fn assignment(source: &SceneSource, i: u64) -> v1::SceneAssignment {
    v1::SceneAssignment {
        scene_id: source.id(i as usize).unwrap(),
        seed: i,
        scene_index: i,
        base: None,
        as_drawn: false,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_are_invalid_argument_and_serving_goes_on() {
    let (_core, source, mut client) = serve("tpsp_no_pa", 16 << 20).await;
    let scene = |i: u64| assignment(&source, i);
    let reply = client
        .perturb(v1::PerturbRequest { worker_id: 1, policy_version: 1, scenes: (0..4).map(scene).collect() })
        .await
        .unwrap()
        .into_inner();
    let id = reply.items[0].perturbation_id;
    assert!(reply.items.iter().all(|i| i.paired && i.z.is_some()));
    let report = |id: u64, c_per: Vec<f32>| v1::ReportThreatRequest {
        worker_id: 1,
        reports: vec![v1::ThreatReport { perturbation_id: id, c_per, c_org: vec![0.1, 0.2], infeasible: false }],
    };
    for (req, field) in [
        (report(424_242, vec![0.3]), "reports[0].perturbation_id"),
        (report(id, vec![0.3, f32::NAN]), "reports[0].c_per[1]"),
        (report(id, vec![]), "reports[0].c_per"),
    ] {
        let e = client.report_threat(req).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert!(e.message().starts_with(field), "{}", e.message());
    }
    let mut bad = scene(2);
    bad.scene_index = 1_000;
    let e =
        client.perturb(v1::PerturbRequest { worker_id: 1, policy_version: 1, scenes: vec![bad] }).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    // Still serving, and nothing was consumed by the refused calls.
    let ok = client.report_threat(report(id, vec![0.3, 0.4])).await.unwrap().into_inner();
    assert_eq!(ok.accepted, 1);
    let stats = client.get_perturber_stats(v1::GetPerturberStatsRequest {}).await.unwrap().into_inner();
    assert_eq!((stats.mode.as_str(), stats.reports, stats.perturbations), ("tpsp_no_pa", 1, 4));
}

/// GetPerturberStats never waits for a busy core (a G_φ update holds its lock for up to
/// seconds): it answers with the stats of the last Perturb at once. And a request over the
/// server's size limit gets RESOURCE_EXHAUSTED, gRPC's code for it, not tonic's OUT_OF_RANGE.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stats_answer_while_the_core_is_busy_and_oversize_is_resource_exhausted() {
    let (core, source, mut client) = serve("random", 4 << 10).await;
    let scene = |i: u64| assignment(&source, i);
    client
        .perturb(v1::PerturbRequest { worker_id: 1, policy_version: 1, scenes: (0..3).map(scene).collect() })
        .await
        .unwrap();

    // Hold the core's lock for 3 s on another thread, as an update would.
    let (held_tx, held_rx) = std::sync::mpsc::channel();
    let busy = core.clone();
    let holder = std::thread::spawn(move || {
        let _guard = busy.lock().unwrap();
        held_tx.send(()).unwrap();
        std::thread::sleep(std::time::Duration::from_secs(3));
    });
    held_rx.recv().unwrap();
    let t0 = std::time::Instant::now();
    let stats = client.get_perturber_stats(v1::GetPerturberStatsRequest {}).await.unwrap().into_inner();
    let waited = t0.elapsed();
    assert!(waited < std::time::Duration::from_secs(1), "GetPerturberStats waited {waited:?} for the core");
    assert_eq!((stats.mode.as_str(), stats.perturbations), ("random", 3), "the stats of the last Perturb");
    holder.join().unwrap();

    // 200 scene ids of 64 bytes: well over the 4 KiB limit.
    let long = v1::SceneAssignment { scene_id: "x".repeat(64), seed: 0, scene_index: 0, base: None, as_drawn: false };
    let e = client
        .perturb(v1::PerturbRequest { worker_id: 1, policy_version: 1, scenes: vec![long; 200] })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("the limit is: 4096 bytes"), "{}", e.message());
    // Still serving.
    let stats = client.get_perturber_stats(v1::GetPerturberStatsRequest {}).await.unwrap().into_inner();
    assert_eq!(stats.perturbations, 3);
}
