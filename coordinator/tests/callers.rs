//! The attacks of issue #13 ("any caller may lie"), each reproduced against a coordinator on
//! loopback with no token, as any local process could make them: each is refused with the
//! status code the call's convention gives, and the run's `metrics.csv` and `buffer.jsonl` are
//! byte for byte what they were.

use std::sync::Arc;
use tonic::Code;
use tpsp_coordinator::buffer::{BUFFER_LOG_FILE, BufferLog, SceneBuffer};
use tpsp_coordinator::rundir::RunDir;
use tpsp_coordinator::service::CoordinatorService;
use tpsp_coordinator::state::Core;
use tpsp_proto::config::RunConfig;
use tpsp_proto::v1;
use tpsp_proto::v1::coordinator_client::CoordinatorClient;
use tpsp_sim::source::SceneSource;

type Client = CoordinatorClient<tonic::transport::Channel>;

fn snapshot(cfg: &RunConfig, version: u64) -> Vec<u8> {
    let pcfg = tpsp_policy::PolicyConfig { layout: cfg.sim.obs, ..Default::default() };
    let p = tpsp_policy::Policy::new(pcfg, 1, &candle_core::Device::Cpu).unwrap();
    p.to_snapshot(&tpsp_policy::SnapshotMeta { policy_version: version, env_steps: 0 }).unwrap()
}

async fn publish(c: &mut Client, worker_id: u64, version: u64, data: Vec<u8>) -> Result<u64, tonic::Status> {
    let chunk = v1::PolicyChunk {
        version,
        total_bytes: data.len() as u64,
        offset: 0,
        data,
        env_steps: 0,
        ppo: None,
        worker_id,
    };
    Ok(c.publish_policy(tokio_stream::iter(vec![chunk])).await?.into_inner().version)
}

async fn join(c: &mut Client, role: v1::Role, name: &str, addr: &str) -> Result<u64, tonic::Status> {
    let r = c
        .join(v1::JoinRequest {
            role: role as i32,
            name: name.into(),
            advertise_addr: addr.into(),
            ..Default::default()
        })
        .await?;
    Ok(r.into_inner().worker_id)
}

fn candidate(scene_index: u64, scene_id: &str, obj: u32) -> v1::BufferCandidate {
    v1::BufferCandidate {
        scene_id: scene_id.into(),
        scene_index,
        z: Some(v1::Perturbation { objects: vec![v1::ObjectPerturbation { obj, dv: 0.1, dt_s: 0.0 }], ego: None }),
        xi_per: 0.5,
        delta_xi: 0.1,
        policy_version: 1,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lying_callers_are_refused_and_the_run_record_is_untouched() {
    let dir = std::env::temp_dir().join(format!("tpsp-callers-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut cfg = RunConfig::default();
    cfg.run.scenes = "gen:*@0..20".into();
    cfg.perturber.enabled = true;
    let rundir = RunDir::create(&dir, &cfg.to_toml(), false).unwrap();
    let source = Arc::new(SceneSource::parse(&cfg.run.scenes).unwrap());
    let mut core = Core::new(cfg.clone(), "callers".into(), source.clone(), Some(rundir));
    let path = dir.join(BUFFER_LOG_FILE);
    let (buffer, _) = SceneBuffer::recover(&path, 100).unwrap();
    core.attach_buffer(buffer, Some(BufferLog::open(&path).unwrap()));
    let svc = CoordinatorService::new(core);
    let (listener, addr) = tpsp_coordinator::server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let metrics = Arc::new(tpsp_coordinator::http::Metrics::new());
    tokio::spawn(tpsp_coordinator::server::serve(listener, svc.clone(), metrics, None, std::future::pending()));
    let mut c = CoordinatorClient::connect(format!("http://{addr}")).await.unwrap();

    // The run's own workers: a learner with two versions (so metrics.csv has a row), a
    // perturber with one entry in B, an actor with one report.
    let learner = join(&mut c, v1::Role::Learner, "learner-0", "").await.unwrap();
    let perturber = join(&mut c, v1::Role::Perturber, "perturber-0", "http://127.0.0.1:50999").await.unwrap();
    let actor = join(&mut c, v1::Role::Actor, "actor-0", "").await.unwrap();
    publish(&mut c, learner, 1, snapshot(&cfg, 1)).await.unwrap();
    let scene3 = source.id(3).unwrap();
    let push = |worker_id, cands| v1::PushBufferRequest { worker_id, candidates: cands, stats: None };
    assert_eq!(c.push_buffer(push(perturber, vec![candidate(3, &scene3, 1)])).await.unwrap().into_inner().accepted, 1);
    let ep = v1::EpisodeSummary {
        scene_id: scene3.clone(),
        policy_version: 1,
        episode_return: 1.5,
        length: 80,
        goal: true,
        nc: 1.0,
        dac: 1.0,
        ttc: 1.0,
        ep: 1.0,
        km: 0.1,
        ..Default::default()
    };
    let report = |worker_id, episodes, env_steps| v1::ReportEpisodesRequest { worker_id, episodes, env_steps };
    c.report_episodes(report(actor, vec![ep.clone()], 2048)).await.unwrap();
    publish(&mut c, learner, 2, snapshot(&cfg, 2)).await.unwrap();
    let metrics_before = std::fs::read(dir.join("metrics.csv")).unwrap();
    let buffer_before = std::fs::read(&path).unwrap();
    assert!(String::from_utf8_lossy(&metrics_before).lines().count() == 2, "a header and version 1's row");
    let steps_before = c.get_stats(v1::GetStatsRequest {}).await.unwrap().into_inner().env_steps;

    let mut table = Vec::new();
    let mut expect = |what: &str, got: Result<u64, tonic::Status>, code: Code| {
        let status = got.expect_err(what);
        assert_eq!(status.code(), code, "{what}: {}", status.message());
        table.push(format!("{what:<62} {:?}: {}", status.code(), status.message()));
    };

    // 1. A fake perturber advertising a dead address (it stopped all perturbations for good).
    expect(
        "Join as a second perturber with a dead address",
        join(&mut c, v1::Role::Perturber, "evil", "http://127.0.0.1:1").await,
        Code::AlreadyExists,
    );
    let hb = c.heartbeat(v1::HeartbeatRequest { worker_id: actor, ..Default::default() }).await.unwrap().into_inner();
    assert_eq!(hb.perturber_addr, "http://127.0.0.1:50999", "the real perturber's address stands");
    // A transport or a host that is not one, in a Join or a heartbeat.
    let lie = |host: &str, transport: &str| v1::JoinRequest {
        role: v1::Role::Actor as i32,
        name: "actor-5".into(),
        host: host.into(),
        transport: transport.into(),
        ..Default::default()
    };
    let joined = |r: Result<tonic::Response<v1::JoinReply>, tonic::Status>| r.map(|r| r.into_inner().worker_id);
    expect("Join with transport \"udp\"", joined(c.join(lie("h", "udp")).await), Code::InvalidArgument);
    expect("Join with a host holding a newline", joined(c.join(lie("h\nx", "shm")).await), Code::InvalidArgument);
    let beat = v1::HeartbeatRequest { worker_id: actor, transport: "carrier-pigeon".into() };
    let beaten =
        |r: Result<tonic::Response<v1::HeartbeatReply>, tonic::Status>| r.map(|r| r.into_inner().lease_ms as u64);
    expect("Heartbeat with transport \"carrier-pigeon\"", beaten(c.heartbeat(beat).await), Code::InvalidArgument);
    let said = v1::HeartbeatRequest { worker_id: actor, transport: "grpc".into() };
    c.heartbeat(said).await.unwrap();
    let stats = c.get_stats(v1::GetStatsRequest {}).await.unwrap().into_inner();
    let me = stats.workers.iter().find(|w| w.worker_id == actor).unwrap();
    assert_eq!((me.transport.as_str(), me.peer.starts_with("127.0.0.1:")), ("grpc", true), "{me:?}");
    expect("Join as a second learner", join(&mut c, v1::Role::Learner, "learner-9", "").await, Code::AlreadyExists);
    // 2. PushBuffer with object index 10⁹, from an unknown worker, an actor, and the perturber.
    let bad = || push(0, vec![candidate(3, &scene3, 1_000_000_000)]);
    let with = |id: u64| v1::PushBufferRequest { worker_id: id, ..bad() };
    let accepted = |r: Result<tonic::Response<v1::PushBufferReply>, tonic::Status>| r.map(|r| r.into_inner().accepted);
    expect("PushBuffer without a worker id", accepted(c.push_buffer(bad()).await), Code::InvalidArgument);
    expect("PushBuffer from an unknown worker", accepted(c.push_buffer(with(12345)).await), Code::NotFound);
    expect("PushBuffer from an actor", accepted(c.push_buffer(with(actor)).await), Code::PermissionDenied);
    expect("PushBuffer with object index 10⁹", accepted(c.push_buffer(with(perturber)).await), Code::InvalidArgument);
    let huge = v1::PushBufferRequest { worker_id: perturber, ..push(0, vec![candidate(3, &"x".repeat(9 << 20), 1)]) };
    expect("PushBuffer of 9 MiB (over the 8 MiB limit)", accepted(c.push_buffer(huge).await), Code::ResourceExhausted);
    // 3. PublishPolicy with garbage bytes (it crash-looped the learner and ended the run).
    expect("PublishPolicy of garbage bytes", publish(&mut c, learner, 3, vec![7u8; 4096]).await, Code::InvalidArgument);
    expect("PublishPolicy from an actor", publish(&mut c, actor, 3, snapshot(&cfg, 3)).await, Code::PermissionDenied);
    expect("PublishPolicy with no worker id", publish(&mut c, 0, 3, snapshot(&cfg, 3)).await, Code::InvalidArgument);
    expect(
        "PublishPolicy skipping a version",
        publish(&mut c, learner, 9, snapshot(&cfg, 9)).await,
        Code::InvalidArgument,
    );
    expect(
        "PublishPolicy of a snapshot that holds another version",
        publish(&mut c, learner, 3, snapshot(&cfg, 7)).await,
        Code::InvalidArgument,
    );
    // 4. ReportEpisodes with 4,096 fake episodes at return 2.69e38, from an unknown worker and
    //    from a member; 5. env_steps 2^63 and 2^64 − 1.
    let fake = vec![v1::EpisodeSummary { episode_return: 2.69e38, ..ep.clone() }; 4096];
    let count = |r: Result<tonic::Response<v1::ReportEpisodesReply>, tonic::Status>| r.map(|r| r.into_inner().accepted);
    expect(
        "ReportEpisodes from an unknown worker",
        count(c.report_episodes(report(777, fake.clone(), 2048)).await),
        Code::NotFound,
    );
    expect(
        "ReportEpisodes from the perturber",
        count(c.report_episodes(report(perturber, vec![ep.clone()], 2048)).await),
        Code::PermissionDenied,
    );
    expect(
        "ReportEpisodes of 4,096 episodes at return 2.69e38",
        count(c.report_episodes(report(actor, fake, 2048)).await),
        Code::InvalidArgument,
    );
    expect(
        "ReportEpisodes of 2^63 env steps",
        count(c.report_episodes(report(actor, vec![], 1 << 63)).await),
        Code::InvalidArgument,
    );
    expect(
        "ReportEpisodes of 2^64 − 1 env steps",
        count(c.report_episodes(report(actor, vec![], u64::MAX)).await),
        Code::InvalidArgument,
    );
    let sample = |worker_id| v1::SampleScenesRequest { worker_id, count: 4, policy_version: 1 };
    let n = |r: Result<tonic::Response<v1::SampleScenesReply>, tonic::Status>| {
        r.map(|r| r.into_inner().scenes.len() as u64)
    };
    expect("SampleScenes from an unknown worker", n(c.sample_scenes(sample(4242)).await), Code::NotFound);
    // 7. A Join flood from one address: past the burst, RESOURCE_EXHAUSTED.
    let burst = tpsp_coordinator::limits::JOIN_BURST;
    let mut refused = None;
    for i in 0..burst + 5 {
        if let Err(s) = join(&mut c, v1::Role::Actor, &format!("flood-{i}"), "").await {
            refused = Some((i, s));
            break;
        }
    }
    let (i, status) = refused.expect("a flood of Joins from one address is limited");
    assert_eq!(status.code(), Code::ResourceExhausted, "{}", status.message());
    assert!(i < burst, "refused after {i} of the flood");
    table.push(format!(
        "{:<62} {:?}: {}",
        format!("Join #{} from one address in 10 s", burst + 1),
        status.code(),
        status.message()
    ));

    // The run's record and counters are as they were; its own workers still get through.
    assert_eq!(std::fs::read(dir.join("metrics.csv")).unwrap(), metrics_before, "metrics.csv is unchanged");
    assert_eq!(std::fs::read(&path).unwrap(), buffer_before, "buffer.jsonl is unchanged");
    let st = c.get_stats(v1::GetStatsRequest {}).await.unwrap().into_inner();
    assert_eq!((st.env_steps, st.policy_version), (steps_before, 2));
    assert_eq!(c.sample_scenes(sample(actor)).await.unwrap().into_inner().scenes.len(), 4);
    publish(&mut c, learner, 3, snapshot(&cfg, 3)).await.unwrap();
    // A run held for its topology's quorum hands out no scene, and says why; released, it does.
    svc.core().hold = Some("waiting for the quorum of topology t (1 of 2 actors)".into());
    let held = c.sample_scenes(sample(actor)).await.expect_err("a held run hands out scenes");
    assert!(tpsp_proto::convert::is_not_started(&held), "{held:?}");
    assert!(held.message().ends_with("waiting for the quorum of topology t (1 of 2 actors)"), "{}", held.message());
    svc.core().release();
    assert_eq!(c.sample_scenes(sample(actor)).await.unwrap().into_inner().scenes.len(), 4);
    println!("{}", table.join("\n"));
    let _ = std::fs::remove_dir_all(&dir);
}
