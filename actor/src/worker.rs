//! The actor as a worker of a run: its session with the coordinator ([`Session`]), the control
//! plane (policy versions, scene prefetch with the perturber's z, episode and threat reports), and
//! the sim loop that fills trajectory chunks ([`crate::collect::Collector`]) and delivers them to
//! the learner over iceoryx2 shared memory or the trajectory relay.

use crate::collect::{Collector, PairPlan, Planned};
use anyhow::{Context, Result};
use candle_core::Device;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use tpsp_policy::Policy;
use tpsp_proto::chunk::{ChunkLayout, ChunkMeta, ChunkWriter};
use tpsp_proto::client::fetch_policy;
use tpsp_proto::config::Transport;
use tpsp_proto::session::Session;
use tpsp_proto::shm::ChunkPublisher;
use tpsp_proto::telemetry;
use tpsp_proto::v1;
use tpsp_sim::perturb::{Perturbation, apply, with_reachable_goal};
use tpsp_sim::source::SceneSource;
use tpsp_sim::vec_env::{EpisodeStart, FinishedEpisode, VecEnv};

/// What the `actor run` command line sets.
#[derive(Clone, Debug)]
pub struct WorkerArgs {
    /// The coordinator's URL.
    pub coordinator: String,
    /// The member name (stable across restarts).
    pub name: String,
    /// The actor index (the chunk header's actor id, and its iceoryx2 service).
    pub id: u32,
    /// `shm | grpc | auto`; default: the run's `actor.transport`.
    pub transport: Option<String>,
}

/// Follow the heartbeats' news: the perturber's address and the learner's relay address, which
/// change when either restarts.
async fn follow_news(
    mut news: tokio::sync::watch::Receiver<v1::HeartbeatReply>,
    perturber_addr: Arc<std::sync::Mutex<String>>,
    relay_addr: tokio::sync::watch::Sender<String>,
) {
    loop {
        {
            let r = news.borrow_and_update();
            let mut p = perturber_addr.lock().unwrap_or_else(|p| p.into_inner());
            if *p != r.perturber_addr {
                p.clone_from(&r.perturber_addr);
            }
            relay_addr.send_if_modified(|a| {
                let changed = *a != r.learner_relay_addr;
                if changed {
                    a.clone_from(&r.learner_relay_addr);
                }
                changed
            });
        }
        if news.changed().await.is_err() {
            return;
        }
    }
}

/// Counts of the reachable goal (`sim.reachable_goal`) over this actor's planned episodes, for
/// its log: perturbed episodes, those whose goal moved back, and the sum of the moves (cm).
struct ReachCounts {
    perturbed: AtomicU64,
    moved: AtomicU64,
    moved_cm: AtomicU64,
}

static REACH: ReachCounts =
    ReachCounts { perturbed: AtomicU64::new(0), moved: AtomicU64::new(0), moved_cm: AtomicU64::new(0) };

/// The episode for assignment `s`: the scene as drawn (its stored z from B, if any) composed
/// with the perturber's new z; paired when the perturber asks for it. Both get the reachable
/// goal of their scene where `sim.reachable_goal` asks for it.
fn plan_episode(
    source: &SceneSource,
    s: &v1::SceneAssignment,
    item: Option<&v1::PerturbItem>,
    sim: &tpsp_sim::SimConfig,
) -> Result<(Planned, EpisodeTag)> {
    let scene = source.get(s.scene_index as usize)?;
    let base = match &s.base {
        Some(b) => tpsp_proto::convert::perturbation_from_proto(b).context("the assignment's base z")?,
        None => Perturbation::ZERO,
    };
    let z = match item.and_then(|i| i.z.as_ref()) {
        Some(z) => tpsp_proto::convert::perturbation_from_proto(z).context("the perturber's z")?,
        None => base,
    };
    let init = with_reachable_goal(apply(&scene, &z)?, sim);
    if !z.is_zero() {
        REACH.perturbed.fetch_add(1, Ordering::Relaxed);
        if init.goal_moved_m > 0.0 {
            REACH.moved.fetch_add(1, Ordering::Relaxed);
            REACH.moved_cm.fetch_add((init.goal_moved_m * 100.0) as u64, Ordering::Relaxed);
        }
    }
    let pair = match item {
        Some(i) if i.paired && i.perturbation_id != 0 => Some(PairPlan {
            perturbation_id: i.perturbation_id,
            original: with_reachable_goal(apply(&scene, &base)?, sim),
        }),
        _ => None,
    };
    let tag = EpisodeTag { scene_id: s.scene_id.clone(), perturbed: !z.is_zero() };
    Ok((Planned { start: EpisodeStart::new(init, s.seed), pair }, tag))
}

/// What an episode's report says about its start: the scene, and whether it ran under a
/// perturbation (the schedule gate counts only the episodes that did not).
#[derive(Clone, Debug, Default)]
struct EpisodeTag {
    scene_id: String,
    perturbed: bool,
}

/// Messages from the control-plane thread to the sim loop.
enum Control {
    Policy(u64, Vec<u8>),
}

fn episode_summary(f: &FinishedEpisode, tag: &EpisodeTag, version: u64) -> v1::EpisodeSummary {
    let m = f.metrics.unwrap_or_default();
    v1::EpisodeSummary {
        scene_id: tag.scene_id.clone(),
        perturbed: tag.perturbed,
        policy_version: version,
        episode_return: f.ego_return,
        length: f.length,
        collided: f.collided,
        off_road: f.off_road,
        goal: f.goal,
        truncated: f.truncated,
        nc: m.nc,
        dac: m.dac,
        ttc: m.ttc,
        ep: m.ep,
        km: m.km,
        at_fault: f.collided && m.at_fault,
        collided_vru: f.collided && m.collided_vru,
        rear_ended: f.collided && m.rear_ended(),
    }
}

/// Where this actor's chunks go: iceoryx2 shared memory, or the learner's trajectory relay.
enum Sink {
    Shm(Box<ChunkPublisher>),
    Relay(tpsp_proto::relay::RelaySender),
}

/// A chunk buffer from its sink: an iceoryx2 sample, or an aligned buffer for the relay.
enum Loan {
    Shm(tpsp_proto::shm::LoanedChunk),
    Relay(tpsp_proto::chunk::AlignedBuf),
}

impl Loan {
    fn bytes_mut(&mut self) -> &mut [u8] {
        match self {
            Loan::Shm(l) => l.bytes_mut(),
            Loan::Relay(b) => b.as_bytes_mut(),
        }
    }
}

impl Sink {
    fn loan(&self, len: usize) -> Result<Loan> {
        Ok(match self {
            Sink::Shm(p) => Loan::Shm(p.loan(len)?),
            Sink::Relay(_) => Loan::Relay(tpsp_proto::chunk::AlignedBuf::zeroed(len)),
        })
    }
}

/// How long `auto` waits for the learner to subscribe over shared memory before it takes the
/// relay.
const AUTO_SHM_WAIT: Duration = Duration::from_secs(5);

/// The sink for `transport`: `shm`, `grpc`, or `auto` (shared memory when the learner answers
/// the handshake within [`AUTO_SHM_WAIT`], the relay otherwise).
fn open_sink(
    transport: Transport,
    run_id: &str,
    actor_id: u32,
    chunk: &ChunkLayout,
    rt: &tokio::runtime::Runtime,
    relay_addr: tokio::sync::watch::Receiver<String>,
    member: Arc<AtomicU64>,
) -> Result<Sink> {
    let relay = |relay_addr| -> Result<Sink> {
        let tls = tpsp_proto::tls::TlsFiles::from_env()?;
        let max = tpsp_proto::relay::max_message(chunk);
        tracing::info!("chunks go to the learner's trajectory relay");
        Ok(Sink::Relay(tpsp_proto::relay::RelaySender::start(rt.handle(), relay_addr, member.clone(), tls, max)))
    };
    match transport {
        Transport::Grpc => relay(relay_addr),
        Transport::Shm => Ok(Sink::Shm(Box::new(ChunkPublisher::open(run_id, actor_id, chunk.total_bytes())?))),
        Transport::Auto => {
            let shm = ChunkPublisher::open(run_id, actor_id, chunk.total_bytes());
            match shm.map(|mut p| p.wait_ready(AUTO_SHM_WAIT).map(|()| p)) {
                Ok(Ok(p)) => {
                    tracing::info!("transport auto: the learner subscribed over shared memory");
                    Ok(Sink::Shm(Box::new(p)))
                }
                Ok(Err(e)) | Err(e) => {
                    tracing::info!("transport auto: no shared-memory learner ({e}); taking the relay");
                    relay(relay_addr)
                }
            }
        }
    }
}

/// After a failed delivery, how long to wait for word that the run is stopping (the learner may
/// have stopped first) before treating it as an error.
const STOP_NOTICE_WAIT: Duration = Duration::from_secs(5);

/// Join, collect until the coordinator says the run is stopping (or a termination signal
/// arrives), and deliver every filled chunk to the learner.
pub fn run(args: &WorkerArgs, phases: &telemetry::PhaseTimes) -> Result<()> {
    // Under `coordinator up`: stop if the coordinator dies.
    tpsp_proto::lifetime::exit_with_parent("actor");
    // A runtime thread of its own: tonic's connection tasks must run while the sim loop works.
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let session =
        rt.block_on(Session::join(&args.coordinator, v1::Role::Actor, &args.name, Duration::from_secs(60)))?;
    // Heartbeats (the lease, re-joins, the stop) on the runtime from the join on, so that the
    // lease holds while the actor waits for the first policy.
    let heartbeats = session.keep_alive(rt.handle());
    let stop = heartbeats.stop_flag();
    let mut client = session.client();
    let cfg = session.config()?;
    let a = cfg.actor.clone();
    let transport: Transport = match &args.transport {
        Some(t) => t.parse().map_err(|e| anyhow::anyhow!("--transport {e}"))?,
        None => a.transport_kind().map_err(anyhow::Error::msg)?,
    };
    let (num_envs, num_steps) = (a.num_envs as usize, a.chunk_steps as usize);
    let layout = cfg.sim.obs;
    let device = Device::Cpu;
    tracing::info!(worker_id = session.worker_id(), run_id = %session.run_id(), num_envs, num_steps, "joined");

    // The first policy: wait until the learner has published one.
    let (mut version, bytes) = loop {
        match rt.block_on(fetch_policy(&mut client, 0)) {
            Ok(v) => break v,
            Err(e) => {
                tracing::info!("waiting for the first policy: {e}");
                std::thread::sleep(Duration::from_millis(500));
            }
        }
    };
    let (mut policy, _) = Policy::from_snapshot(&bytes, &layout, &device)?;
    tracing::info!(version, "policy loaded");

    // The control plane on its own thread: policy versions, scene prefetch, reports.
    let (ctl_tx, ctl_rx) = mpsc::channel::<Control>();
    let prefetch = (a.scene_prefetch as usize).max(1);
    let (scene_tx, mut scene_rx) = tokio::sync::mpsc::channel::<(Planned, EpisodeTag)>(prefetch * 2);
    let (report_tx, mut report_rx) = tokio::sync::mpsc::unbounded_channel::<(Vec<v1::EpisodeSummary>, u64)>();
    let (threat_tx, mut threat_rx) = tokio::sync::mpsc::unbounded_channel::<Vec<v1::ThreatReport>>();
    // The policy version the sim loop collects with, and the perturber's address (from heartbeats).
    let cur_version = Arc::new(AtomicU64::new(version));
    let perturber_addr = Arc::new(std::sync::Mutex::new(String::new()));
    // The learner's trajectory relay, from heartbeats (empty: none, or not up).
    let (relay_addr_tx, relay_addr) = tokio::sync::watch::channel(String::new());
    rt.spawn(follow_news(heartbeats.news(), perturber_addr.clone(), relay_addr_tx));
    let use_perturber = cfg.perturber.enabled;
    let source = Arc::new(SceneSource::parse(&cfg.run.scenes).context("run.scenes")?);
    // The id changes when a lapsed lease joins again.
    let member = session.id_cell();
    {
        let (stop, client) = (stop.clone(), client.clone());
        let member = member.clone();
        let source = source.clone();
        let (cur_version, perturber_addr) = (cur_version.clone(), perturber_addr.clone());
        let handle = rt.handle().clone();
        std::thread::Builder::new().name("actor-ctl".into()).spawn(move || {
            handle.block_on(async move {
                let mut perturber = crate::perturb::PerturberLink::new(perturber_addr.clone(), member.clone());
                if use_perturber {
                    let mut link = perturber.clone();
                    tokio::spawn(async move {
                        while let Some(reports) = threat_rx.recv().await {
                            link.report(reports).await;
                        }
                    });
                }
                let ctl = ctl_tx.clone();
                tokio::spawn(tpsp_proto::client::follow_policies(client.clone(), version, move |ver, _, bytes| {
                    let sent = ctl.send(Control::Policy(ver, bytes)).is_ok();
                    async move { Ok(sent) }
                }));
                let mut rep_client = client.clone();
                let member_rep = member.clone();
                tokio::spawn(async move {
                    while let Some((episodes, env_steps)) = report_rx.recv().await {
                        let worker_id = member_rep.load(Ordering::SeqCst);
                        if let Err(e) = rep_client
                            .report_episodes(v1::ReportEpisodesRequest { worker_id, episodes, env_steps })
                            .await
                        {
                            tracing::warn!("report: {e}");
                        }
                    }
                });
                // Scene prefetch: keeps the sim loop's queue full, loading scenes here.
                let mut sc = client.clone();
                let sim_cfg = cfg.sim;
                let mut waiting_said = false;
                while !stop.load(Ordering::SeqCst) {
                    let policy_version = cur_version.load(Ordering::SeqCst);
                    let worker_id = member.load(Ordering::SeqCst);
                    let reply = sc
                        .sample_scenes(v1::SampleScenesRequest { worker_id, count: prefetch as u32, policy_version })
                        .await;
                    let scenes = match reply {
                        Ok(r) => r.into_inner().scenes,
                        // A coordinator that waits for its topology's quorum answers
                        // UNAVAILABLE until the run starts: said once, not every retry.
                        Err(e) if tpsp_proto::convert::is_not_started(&e) => {
                            if !waiting_said {
                                tracing::info!("waiting for the run to start: {}", e.message());
                                waiting_said = true;
                            }
                            tokio::time::sleep(Duration::from_millis(500)).await;
                            continue;
                        }
                        Err(e) => {
                            tracing::warn!("sample_scenes: {e}");
                            tokio::time::sleep(Duration::from_millis(500)).await;
                            continue;
                        }
                    };
                    // One Perturb call per batch for the scenes to perturb; without a perturber
                    // (or while it is down) the scenes run as drawn, and so do the scenes from D
                    // that the coordinator's mix marks `as_drawn`.
                    let as_drawn: Vec<bool> = scenes.iter().map(|s| s.base.is_none() && s.as_drawn).collect();
                    let to_perturb: Vec<v1::SceneAssignment> =
                        scenes.iter().zip(&as_drawn).filter(|(_, d)| !**d).map(|(s, _)| s.clone()).collect();
                    let items = if use_perturber && !to_perturb.is_empty() {
                        perturber.perturb(policy_version, &to_perturb).await
                    } else {
                        None
                    };
                    // The answers, in order, for the scenes that were sent.
                    let mut answers = items.into_iter().flatten();
                    for (s, drawn) in scenes.into_iter().zip(as_drawn) {
                        let item = if drawn { None } else { answers.next() };
                        match plan_episode(&source, &s, item.as_ref(), &sim_cfg) {
                            Ok(planned) => {
                                // Waits while the queue is full.
                                if scene_tx.send(planned).await.is_err() {
                                    return;
                                }
                            }
                            Err(e) => tracing::warn!("scene {}: {e:#}", s.scene_id),
                        }
                    }
                }
            });
        })?;
    }

    // The sim loop. `scene_ids[e]` names env e's current scene; when an episode ends the hook
    // moves the old id to `ended_ids` (hook calls come in the same order as `finished`).
    let mut scene_ids: Vec<EpisodeTag> = vec![EpisodeTag::default(); num_envs];
    let mut ended_ids: Vec<EpisodeTag> = Vec::new();
    let stop_sim = stop.clone();
    // Set once the scene queue closed while stopping; the chunk being filled is then dropped.
    let scenes_closed = std::sync::atomic::AtomicBool::new(false);
    // Any plan seen, kept once: the stand-in episode for envs that reset after the queue closed.
    let mut stand_in: Option<Planned> = None;
    let mut next = |e: usize, ids: &mut Vec<EpisodeTag>, ended: Option<&mut Vec<EpisodeTag>>| -> Planned {
        let wait = tracing::info_span!(target: telemetry::PHASE_TARGET, "actor.scene_wait").entered();
        let got = if scenes_closed.load(Ordering::Relaxed) { None } else { scene_rx.blocking_recv() };
        drop(wait);
        match got {
            Some((s, id)) => {
                let old = std::mem::replace(&mut ids[e], id);
                if let Some(ended) = ended {
                    ended.push(old);
                }
                if stand_in.is_none() {
                    stand_in = Some(s.clone());
                }
                s
            }
            // The control thread has stopped because the run is over: the env gets a stand-in
            // episode until the chunk ends, and the chunk is dropped.
            None if stop_sim.load(Ordering::SeqCst) && stand_in.is_some() => {
                scenes_closed.store(true, Ordering::Relaxed);
                stand_in.clone().expect("checked above")
            }
            None => {
                tracing::error!("the scene queue closed: the control thread has stopped");
                std::process::exit(3);
            }
        }
    };
    let mut collector = Collector::default();
    let mut venv = VecEnv::new(cfg.sim, num_envs, 1, a.sim_threads as usize, |e| {
        let p = next(e, &mut scene_ids, None);
        collector.plan(e, p)
    })?;
    venv.track_metrics();
    venv.set_threat_config(cfg.perturber.threat);
    let chunk = ChunkLayout::new(num_envs, num_steps, layout.dim())?;
    let mut sink = open_sink(transport, session.run_id(), args.id, &chunk, &rt, relay_addr, member.clone())?;
    // The next heartbeat tells the coordinator (`coordinator stats`), `auto` resolved.
    session.set_transport(match sink {
        Sink::Shm(_) => "shm",
        Sink::Relay(_) => "grpc",
    });
    let mut finished = Vec::new();
    let (mut seq, t_start) = (0u64, Instant::now());
    while !stop.load(Ordering::SeqCst) && !tpsp_proto::shm::termination_requested() {
        while let Ok(Control::Policy(v, bytes)) = ctl_rx.try_recv() {
            match policy.load_weights_from(&bytes) {
                Ok(_) => {
                    version = v;
                    cur_version.store(v, Ordering::SeqCst);
                }
                Err(e) => tracing::error!("policy version {v} refused: {e}"),
            }
        }
        let wait = tracing::info_span!(target: telemetry::PHASE_TARGET, "actor.loan").entered();
        let mut loan = sink.loan(chunk.total_bytes())?;
        drop(wait);
        let meta =
            ChunkMeta { run_id_hash: session.run_id_hash(), actor_id: args.id, policy_version: version, seq_no: seq };
        let mut w = ChunkWriter::new(loan.bytes_mut(), chunk, &meta)?;
        finished.clear();
        ended_ids.clear();
        collector.fill(
            &mut venv,
            &policy,
            &mut w,
            num_steps,
            |e| next(e, &mut scene_ids, Some(&mut ended_ids)),
            &mut finished,
        )?;
        if scenes_closed.load(Ordering::Relaxed) {
            tracing::info!("the run is over and no more scenes come: the last chunk is dropped");
            break;
        }
        w.finish();
        {
            let _publish = tracing::info_span!(target: telemetry::PHASE_TARGET, "actor.publish").entered();
            match (&mut sink, loan) {
                (Sink::Shm(publisher), Loan::Shm(loan)) => {
                    if let Err(e) = publisher.publish(loan) {
                        // At the end of a run the learner may stop before we hear of it (the
                        // next heartbeat or our SIGTERM): not an error once we are told to stop.
                        let told = || stop.load(Ordering::SeqCst) || tpsp_proto::shm::termination_requested();
                        let deadline = Instant::now() + STOP_NOTICE_WAIT;
                        while !told() && Instant::now() < deadline {
                            std::thread::sleep(Duration::from_millis(50));
                        }
                        if told() {
                            tracing::info!("last chunk not delivered while stopping: {e}");
                            break;
                        }
                        // The learner went away mid-run (it died, and its supervisor restarts
                        // it): the chunk is lost, and the next one waits up to the handshake's
                        // timeout for the learner to subscribe again. Before, the actor exited
                        // here, so one learner restart (about 9 s) also restarted every actor.
                        if !matches!(e, tpsp_proto::shm::ShmError::NotDelivered { .. }) {
                            return Err(e.into());
                        }
                        tracing::warn!("{e}: the learner is not subscribed (restarting?); the chunk is dropped");
                    }
                }
                // Waits while the relay's queue is full: the learner's pace.
                (Sink::Relay(sender), Loan::Relay(buf)) => {
                    let told = || stop.load(Ordering::SeqCst) || tpsp_proto::shm::termination_requested();
                    if !sender.send_blocking(buf.into(), told)? {
                        tracing::info!("last chunk not sent to the relay while stopping");
                        break;
                    }
                }
                _ => unreachable!("a loan comes from its own sink"),
            }
        }
        seq += 1;
        let reports: Vec<v1::EpisodeSummary> =
            finished.iter().zip(&ended_ids).map(|(f, id)| episode_summary(f, id, version)).collect();
        let _ = report_tx.send((reports, (num_envs * num_steps) as u64));
        if !collector.pairs.is_empty() {
            let pairs: Vec<v1::ThreatReport> = collector
                .pairs
                .drain(..)
                .map(|p| v1::ThreatReport {
                    perturbation_id: p.perturbation_id,
                    c_per: p.c_per,
                    c_org: p.c_org,
                    infeasible: p.infeasible,
                })
                .collect();
            let _ = threat_tx.send(pairs);
        }
        if seq % 20 == 0 {
            let el = t_start.elapsed().as_secs_f64();
            tracing::info!(
                seq,
                version,
                "perf/env_steps_per_s" = (seq as usize * num_envs * num_steps) as f64 / el,
                "perf/inference_fraction" = phases.seconds("actor.inference") / el,
                "perf/sim_fraction" = phases.seconds("actor.sim") / el,
                "perf/scene_wait_fraction" = phases.seconds("actor.scene_wait") / el,
                "perf/loan_fraction" = phases.seconds("actor.loan") / el,
                "perf/publish_fraction" = phases.seconds("actor.publish") / el,
                pairs_started = collector.pair_counts.started,
                pairs_skipped = collector.pair_counts.skipped,
                shadow_steps = collector.pair_counts.shadow_steps,
                perturbed_episodes = REACH.perturbed.load(Ordering::Relaxed),
                goals_moved = REACH.moved.load(Ordering::Relaxed),
                goal_moved_mean_m = REACH.moved_cm.load(Ordering::Relaxed) as f64
                    / 100.0
                    / REACH.moved.load(Ordering::Relaxed).max(1) as f64,
                "chunks published"
            );
        }
    }
    tracing::info!(seq, phases = %phases.fractions(), "stopping");
    heartbeats.finish()?;
    drop(rt);
    Ok(())
}
