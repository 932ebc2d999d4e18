//! Fuzzing what crosses a trust boundary into the run (issue #13): the trajectory chunk parser,
//! every protobuf → domain conversion, and the config loader. Each property feeds mutated or
//! random input and asserts that the result is `Ok` or a clean error, never a panic, and that
//! whatever is accepted is usable (a parsed chunk's every slice can be read).
//!
//! `TPSP_FUZZ_CASES` sets the number of cases per property (256 by default, for CI); the
//! issue #13 figure is `TPSP_FUZZ_CASES=10000 cargo test -p tpsp-proto --test fuzz`. Each run
//! draws new cases; the seed goes to stderr, and `PROPTEST_RNG_SEED=<seed>` replays them.

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use prost::Message;
use tpsp_proto::chunk::{AlignedBuf, ChunkLayout, ChunkMeta, ChunkView, ChunkWriter, Expectation};
use tpsp_proto::config::RunConfig;
use tpsp_proto::convert::{
    EpisodeBatch, EpisodeReport, JoinInfo, SampleRequest, ThreatBatch, ThreatSeries, perturbation_from_proto,
};
use tpsp_proto::v1;
use tpsp_sim::testkit::{fuzz_cases, fuzz_seed};

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: fuzz_cases(),
        rng_seed: RngSeed::Fixed(fuzz_seed()),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

const RUN: u64 = 0x0123_4567_89ab_cdef;
const EXPECT: Expectation = Expectation { run_id_hash: RUN, obs_dim: 4 };

/// A valid chunk, E = 2, T = 3, D = 4, with a done and a truncation.
fn valid_chunk() -> Vec<u8> {
    let layout = ChunkLayout::new(2, 3, 4).unwrap();
    let mut buf = AlignedBuf::zeroed(layout.total_bytes());
    let meta = ChunkMeta { run_id_hash: RUN, actor_id: 3, policy_version: 5, seq_no: 8 };
    let mut w = ChunkWriter::new(buf.as_bytes_mut(), layout, &meta).unwrap();
    for t in 0..=3 {
        for (i, x) in w.obs_row_mut(t).iter_mut().enumerate() {
            *x = (t * 10 + i) as f32 * 0.1;
        }
        for v in w.value_row_mut(t) {
            *v = 0.5;
        }
    }
    for t in 0..3 {
        for e in 0..2 {
            w.actions_row_mut(t)[e] = (t * 7 + e) as u16;
            w.logp_row_mut(t)[e] = -1.0;
            w.reward_row_mut(t)[e] = 0.1;
            w.done_row_mut(t)[e] = u8::from(t == 2 && e == 0);
            w.truncated_row_mut(t)[e] = u8::from(t == 2 && e == 1);
        }
    }
    w.finish().to_vec()
}

/// Parse, and read every slice of an accepted chunk.
fn parse_and_read(bytes: &[u8]) {
    let buf = AlignedBuf::from_bytes(bytes);
    if let Ok(view) = ChunkView::parse(buf.as_bytes(), &EXPECT) {
        let (e, t, d) = (view.num_envs(), view.num_steps(), view.obs_dim());
        assert_eq!(view.obs().len(), (t + 1) * e * d);
        for step in 0..=t {
            assert_eq!(view.obs_row(step).len(), e * d);
        }
        let mut floats =
            view.obs().iter().chain(view.logp()).chain(view.values()).chain(view.rewards()).chain(view.trunc_values());
        assert!(floats.all(|x| x.is_finite()), "an accepted chunk holds only finite floats");
        assert!(view.actions().iter().all(|&a| a < tpsp_proto::chunk::NUM_ACTIONS));
        assert!(view.dones().iter().chain(view.truncated()).all(|&f| f <= 1));
    }
}

/// A populated message of every kind the conversions take, encoded.
fn valid_messages() -> Vec<(&'static str, Vec<u8>)> {
    let ep = v1::EpisodeSummary {
        scene_id: "gen/merge/3".into(),
        policy_version: 4,
        episode_return: 1.5,
        length: 80,
        collided: true,
        at_fault: true,
        nc: 0.0,
        dac: 1.0,
        ttc: 0.0,
        ep: 0.7,
        km: 0.3,
        ..Default::default()
    };
    let z = v1::Perturbation {
        objects: vec![v1::ObjectPerturbation { obj: 2, dv: 0.3, dt_s: -1.0 }],
        ego: Some(v1::EgoPerturbation { ds_m: 1.0, dd_m: -0.5, dpsi_rad: 0.05, dv_mps: 2.0 }),
    };
    let threat =
        v1::ThreatReport { perturbation_id: 9, c_per: vec![0.1, 0.5], c_org: vec![0.1, 0.2], infeasible: false };
    vec![
        (
            "join",
            v1::JoinRequest {
                role: v1::Role::Actor as i32,
                name: "actor-0".into(),
                obs_layout_hash: 77,
                advertise_addr: "http://127.0.0.1:1".into(),
                host: "node-1".into(),
                transport: "grpc".into(),
            }
            .encode_to_vec(),
        ),
        ("sample", v1::SampleScenesRequest { worker_id: 3, count: 64, policy_version: 2 }.encode_to_vec()),
        ("episode", ep.encode_to_vec()),
        (
            "episodes",
            v1::ReportEpisodesRequest { worker_id: 3, episodes: vec![ep.clone(), ep], env_steps: 4096 }.encode_to_vec(),
        ),
        ("perturbation", z.encode_to_vec()),
        ("threat", threat.encode_to_vec()),
        ("threats", v1::ReportThreatRequest { worker_id: 5, reports: vec![threat.clone(), threat] }.encode_to_vec()),
    ]
}

/// Decode `bytes` as the message `kind` and convert it; decoding may fail, nothing may panic.
fn decode_and_convert(kind: &str, bytes: &[u8]) {
    match kind {
        "join" => {
            if let Ok(m) = v1::JoinRequest::decode(bytes) {
                let _ = JoinInfo::try_from(m);
            }
        }
        "sample" => {
            if let Ok(m) = v1::SampleScenesRequest::decode(bytes) {
                let _ = SampleRequest::try_from(m);
            }
        }
        "episode" => {
            if let Ok(m) = v1::EpisodeSummary::decode(bytes) {
                let _ = EpisodeReport::try_from(m);
            }
        }
        "episodes" => {
            if let Ok(m) = v1::ReportEpisodesRequest::decode(bytes) {
                let _ = EpisodeBatch::try_from(m);
            }
        }
        "perturbation" => {
            if let Ok(m) = v1::Perturbation::decode(bytes)
                && let Ok(z) = perturbation_from_proto(&m)
            {
                assert!(z.objects().iter().all(|o| o.dv.is_finite() && o.dt_s.is_finite()), "{z:?}");
            }
        }
        "threat" => {
            if let Ok(m) = v1::ThreatReport::decode(bytes) {
                let _ = ThreatSeries::try_from(m);
            }
        }
        "threats" => {
            if let Ok(m) = v1::ReportThreatRequest::decode(bytes) {
                let _ = ThreatBatch::try_from(m);
            }
        }
        other => unreachable!("no message kind {other}"),
    }
}

/// Keys a `--set` may name (some of them wrong), for the config loader.
const KEYS: &[&str] = &[
    "run.env_steps",
    "run.scenes",
    "run.eval_episodes",
    "run.seed",
    "actor.num_envs",
    "actor.chunk_steps",
    "learner.lr",
    "learner.gamma",
    "learner.epochs",
    "learner.batch_size",
    "perturber.mode",
    "perturber.lambda_end",
    "perturber.z_max.obj_dv",
    "buffer.p_end",
    "buffer.capacity",
    "sim.reward.goal",
    "sim.traffic",
    "coordinator.addr",
    "nope.nope",
    "run",
    "",
];
const VALUES: &[&str] = &[
    "0",
    "-1",
    "1e309",
    "nan",
    "inf",
    "18446744073709551616",
    "\"x\"",
    "x",
    "[1, 2]",
    "{a = 1}",
    "true",
    "0.5",
    "gen:*@0..10",
    "gen:*@5..1",
    "\"",
    "=",
    "",
];

proptest! {
    #![proptest_config(config())]

    /// Byte edits, truncation and extension of a valid chunk.
    #[test]
    fn chunk_parser_never_panics(
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..12),
        cut in prop::option::of(any::<prop::sample::Index>()),
        extra in prop::collection::vec(any::<u8>(), 0..3),
    ) {
        let mut bytes = valid_chunk();
        for (i, b) in edits {
            let i = i.index(bytes.len());
            bytes[i] = b;
        }
        if let Some(c) = cut {
            bytes.truncate(c.index(bytes.len()));
        }
        bytes.extend(extra);
        parse_and_read(&bytes);
    }

    /// Random bytes as a chunk, with a valid header now and then.
    #[test]
    fn random_chunks_never_panic(header in any::<bool>(), body in prop::collection::vec(any::<u8>(), 0..2048)) {
        let mut bytes = if header { valid_chunk()[..64].to_vec() } else { Vec::new() };
        bytes.extend(body);
        parse_and_read(&bytes);
    }

    /// Byte edits of valid encoded messages, then the conversion.
    #[test]
    fn conversions_of_mutated_messages_never_panic(
        which in 0usize..7,
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..6),
        cut in prop::option::of(any::<prop::sample::Index>()),
    ) {
        let (kind, mut bytes) = valid_messages().swap_remove(which);
        for (i, b) in edits {
            let i = i.index(bytes.len());
            bytes[i] = b;
        }
        if let Some(c) = cut {
            bytes.truncate(c.index(bytes.len()));
        }
        decode_and_convert(kind, &bytes);
    }

    /// Extreme field values: every float (NaN and the infinities included), every integer.
    #[test]
    fn conversions_of_extreme_values_never_panic(
        f in prop::collection::vec(any::<f32>(), 8),
        u in prop::collection::vec(any::<u64>(), 4),
        n in 0usize..5000,
        role in any::<i32>(),
        name in ".{0,200}",
    ) {
        let ep = v1::EpisodeSummary {
            scene_id: name.clone(), policy_version: u[0], episode_return: f[0], length: u[1] as u32,
            nc: f[1], dac: f[2], ttc: f[3], ep: f[4], km: f[5], collided: u[2] % 2 == 0,
            at_fault: u[2] % 3 == 0, rear_ended: u[2] % 5 == 0, collided_vru: u[2] % 7 == 0, ..Default::default()
        };
        let _ = EpisodeReport::try_from(ep.clone());
        let _ = EpisodeBatch::try_from(v1::ReportEpisodesRequest {
            worker_id: u[3], episodes: vec![ep; n % 8 + usize::from(n > 4096) * 4090], env_steps: u[0],
        });
        let _ = JoinInfo::try_from(v1::JoinRequest {
            role, name: name.clone(), obs_layout_hash: u[1], advertise_addr: name.clone(), host: name.clone(), transport: name,
        });
        let _ = SampleRequest::try_from(v1::SampleScenesRequest { worker_id: u[0], count: u[1] as u32, policy_version: u[2] });
        let z = v1::Perturbation {
            objects: (0..n % 40).map(|i| v1::ObjectPerturbation { obj: u[i % 4] as u32, dv: f[i % 8], dt_s: f[(i + 3) % 8] }).collect(),
            ego: (n % 3 > 0).then(|| v1::EgoPerturbation { ds_m: f[4], dd_m: f[5], dpsi_rad: f[6], dv_mps: f[7] }),
        };
        if let Ok(z) = perturbation_from_proto(&z) {
            prop_assert!(z.objects().iter().all(|o| o.dv.is_finite() && o.dt_s.is_finite()));
        }
        let report = v1::ThreatReport {
            perturbation_id: u[0], c_per: f[..n % 8].to_vec(), c_org: f[n % 8..].to_vec(), infeasible: n % 2 == 0,
        };
        let _ = ThreatSeries::try_from(report.clone());
        let _ = ThreatBatch::try_from(v1::ReportThreatRequest { worker_id: u[1], reports: vec![report; n % 5] });
    }

    /// Random `--set`s over known and unknown keys, and byte edits of a method config.
    #[test]
    fn config_loader_never_panics(
        sets in prop::collection::vec((0usize..KEYS.len(), 0usize..VALUES.len()), 0..6),
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..4),
    ) {
        let sets: Vec<String> = sets.into_iter().map(|(k, v)| format!("{}={}", KEYS[k], VALUES[v])).collect();
        match RunConfig::from_layers(&[""], &sets) {
            Ok(cfg) => prop_assert!(cfg.validate().is_ok(), "an accepted config validates"),
            Err(e) => prop_assert!(e.to_string().starts_with("config: "), "{e}"),
        }
        let mut text = include_str!("../../configs/tpsp.toml").as_bytes().to_vec();
        for (i, b) in edits {
            let i = i.index(text.len());
            text[i] = b;
        }
        if let Ok(text) = std::str::from_utf8(&text) {
            let _ = RunConfig::from_layers(&[text], &sets);
        }
    }
}
