//! One test per rejected field, plus the accepted round trips and the `Status` mapping.

use super::*;

fn episode() -> v1::EpisodeSummary {
    v1::EpisodeSummary {
        scene_id: "gen/cut_in/7".into(),
        policy_version: 3,
        episode_return: 12.5,
        length: 80,
        collided: false,
        off_road: false,
        goal: true,
        truncated: false,
        nc: 1.0,
        dac: 1.0,
        ttc: 0.0,
        ep: 0.75,
        km: 0.42,
        at_fault: false,
        collided_vru: false,
        rear_ended: false,
        perturbed: true,
    }
}

fn field_of<T: std::fmt::Debug>(result: Result<T, FieldError>) -> String {
    match result {
        Ok(v) => panic!("accepted {v:?}"),
        Err(e) => e.field.into_owned(),
    }
}

#[test]
fn episode_round_trip() {
    let report = EpisodeReport::try_from(episode()).unwrap();
    assert_eq!(report.scene_id, "gen/cut_in/7");
    assert_eq!(v1::EpisodeSummary::from(report), episode());
    let file_scene = v1::EpisodeSummary { scene_id: "file:tfrecord-00001".into(), ..episode() };
    assert!(EpisodeReport::try_from(file_scene).is_ok());
}

#[test]
fn episode_rejections_name_the_field() {
    let cases: Vec<(&str, v1::EpisodeSummary)> = vec![
        ("scene_id", v1::EpisodeSummary { scene_id: String::new(), ..episode() }),
        ("scene_id", v1::EpisodeSummary { scene_id: "cut_in/7".into(), ..episode() }),
        ("scene_id", v1::EpisodeSummary { scene_id: format!("gen/{}", "x".repeat(300)), ..episode() }),
        ("scene_id", v1::EpisodeSummary { scene_id: "gen/a\n/1".into(), ..episode() }),
        ("episode_return", v1::EpisodeSummary { episode_return: f32::NAN, ..episode() }),
        ("episode_return", v1::EpisodeSummary { episode_return: f32::INFINITY, ..episode() }),
        ("length", v1::EpisodeSummary { length: 0, ..episode() }),
        ("length", v1::EpisodeSummary { length: 10_001, ..episode() }),
        ("nc", v1::EpisodeSummary { nc: 1.5, ..episode() }),
        ("nc", v1::EpisodeSummary { nc: f32::NAN, ..episode() }),
        ("dac", v1::EpisodeSummary { dac: -0.1, ..episode() }),
        ("ttc", v1::EpisodeSummary { ttc: 2.0, ..episode() }),
        ("ep", v1::EpisodeSummary { ep: f32::NAN, ..episode() }),
        ("km", v1::EpisodeSummary { km: -1.0, ..episode() }),
        ("km", v1::EpisodeSummary { km: f32::NAN, ..episode() }),
        ("km", v1::EpisodeSummary { km: 5_000.0, ..episode() }),
        ("at_fault", v1::EpisodeSummary { at_fault: true, ..episode() }),
        ("collided_vru", v1::EpisodeSummary { collided_vru: true, ..episode() }),
        ("rear_ended", v1::EpisodeSummary { rear_ended: true, ..episode() }),
    ];
    for (field, summary) in cases {
        assert_eq!(field_of(EpisodeReport::try_from(summary.clone())), field, "{summary:?}");
    }
    let ok = v1::EpisodeSummary { length: 10_000, nc: 0.0, ttc: 1.0, km: 0.0, ..episode() };
    assert!(EpisodeReport::try_from(ok).is_ok(), "bounds are inclusive");
}

#[test]
fn episode_batch_prefixes_the_index() {
    let bad = v1::EpisodeSummary { dac: 7.0, ..episode() };
    let req = v1::ReportEpisodesRequest { worker_id: 4, episodes: vec![episode(), episode(), bad], env_steps: 240 };
    let err = EpisodeBatch::try_from(req).unwrap_err();
    assert_eq!(err.field, "episodes[2].dac");
    assert_eq!(err.to_string(), "episodes[2].dac: must be in [0, 1], got 7");
    let req = v1::ReportEpisodesRequest { worker_id: 0, episodes: vec![], env_steps: 0 };
    assert_eq!(field_of(EpisodeBatch::try_from(req)), "worker_id");
    let req = v1::ReportEpisodesRequest { worker_id: 1, episodes: vec![episode(); 4097], env_steps: 0 };
    assert_eq!(field_of(EpisodeBatch::try_from(req)), "episodes");
    let req = v1::ReportEpisodesRequest { worker_id: 4, episodes: vec![episode(); 2], env_steps: 160 };
    let batch = EpisodeBatch::try_from(req).unwrap();
    assert_eq!((batch.worker_id, batch.episodes.len(), batch.env_steps), (4, 2, 160));
}

#[test]
fn sample_request_count_bounds() {
    let req = |count| v1::SampleScenesRequest { worker_id: 2, count, policy_version: 9 };
    assert_eq!(SampleRequest::try_from(req(1)).unwrap(), SampleRequest { worker_id: 2, count: 1, policy_version: 9 });
    assert!(SampleRequest::try_from(req(4096)).is_ok());
    assert_eq!(field_of(SampleRequest::try_from(req(0))), "count");
    assert_eq!(field_of(SampleRequest::try_from(req(4097))), "count");
    let unset = v1::SampleScenesRequest { worker_id: 0, count: 8, policy_version: 0 };
    assert_eq!(field_of(SampleRequest::try_from(unset)), "worker_id");
}

#[test]
fn join_checks_role_name_and_hash() {
    let req = |role: i32, name: &str| v1::JoinRequest {
        role,
        name: name.into(),
        obs_layout_hash: 0xabc,
        ..Default::default()
    };
    let info = JoinInfo::try_from(req(v1::Role::Actor as i32, "actor-0")).unwrap();
    assert_eq!((info.role, info.name.as_str()), (WorkerRole::Actor, "actor-0"));
    assert_eq!(v1::Role::from(info.role), v1::Role::Actor);
    for role in [WorkerRole::Actor, WorkerRole::Learner, WorkerRole::Perturber] {
        assert_eq!(role as i32, v1::Role::from(role) as i32, "discriminants are the proto values");
    }
    assert_eq!(JoinInfo::try_from(req(v1::Role::Perturber as i32, "p")).unwrap().role, WorkerRole::Perturber);
    assert_eq!(field_of(JoinInfo::try_from(req(v1::Role::Unspecified as i32, "actor-0"))), "role");
    assert_eq!(field_of(JoinInfo::try_from(req(42, "actor-0"))), "role");
    assert_eq!(field_of(JoinInfo::try_from(req(v1::Role::Learner as i32, ""))), "name");
    assert_eq!(field_of(JoinInfo::try_from(req(v1::Role::Learner as i32, &"n".repeat(129)))), "name");
    assert!(JoinInfo::try_from(req(v1::Role::Learner as i32, &"é".repeat(128))).is_ok(), "128 chars, 256 bytes");
    assert_eq!(field_of(JoinInfo::try_from(req(v1::Role::Learner as i32, " learner"))), "name");
    assert_eq!(field_of(JoinInfo::try_from(req(v1::Role::Learner as i32, "lea\0rner"))), "name");
    let no_hash = v1::JoinRequest {
        role: v1::Role::Learner as i32,
        name: "learner".into(),
        obs_layout_hash: 0,
        ..Default::default()
    };
    assert!(JoinInfo::try_from(no_hash).is_ok(), "0 means: adopt the run's layout");
}

#[test]
fn join_host_and_transport_are_checked() {
    let req = |host: &str, transport: &str| v1::JoinRequest {
        role: v1::Role::Actor as i32,
        name: "actor-3".into(),
        host: host.into(),
        transport: transport.into(),
        ..Default::default()
    };
    let info = JoinInfo::try_from(req("trainer-node1-7f9c", "grpc")).unwrap();
    assert_eq!((info.host.as_deref(), info.transport.as_deref()), (Some("trainer-node1-7f9c"), Some("grpc")));
    let unsaid = JoinInfo::try_from(req("", "")).unwrap();
    assert_eq!((unsaid.host, unsaid.transport), (None, None), "empty is not said");
    for t in ["shm", "grpc", "shm+grpc"] {
        assert!(JoinInfo::try_from(req("h", t)).is_ok(), "{t}");
    }
    assert_eq!(field_of(JoinInfo::try_from(req("h", "udp"))), "transport");
    assert_eq!(field_of(JoinInfo::try_from(req("h", "SHM"))), "transport");
    assert_eq!(field_of(JoinInfo::try_from(req("my host", "shm"))), "host");
    assert_eq!(field_of(JoinInfo::try_from(req("h\n", "shm"))), "host");
    assert!(JoinInfo::try_from(req(&"h".repeat(253), "shm")).is_ok());
    assert_eq!(field_of(JoinInfo::try_from(req(&"h".repeat(254), "shm"))), "host");
}

#[test]
fn field_error_becomes_invalid_argument() {
    let status = tonic::Status::from(FieldError::new("count", "must be in 1..=4096, got 0"));
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert_eq!(status.message(), "count: must be in 1..=4096, got 0");
}
