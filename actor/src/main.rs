//! `actor`: joins the coordinator, keeps its lease, follows policy versions, prefetches scene
//! assignments, runs E envs with batched inference and publishes each filled trajectory chunk
//! over iceoryx2; reports finished episodes to the coordinator.

use anyhow::{Context, Result};
use candle_core::Device;
use clap::Parser;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use tpsp_actor::collect::{Collector, PairPlan, Planned};
use tpsp_policy::Policy;
use tpsp_proto::chunk::{ChunkLayout, ChunkMeta, ChunkWriter};
use tpsp_proto::client::{CoordinatorClient, connect, fetch_policy};
use tpsp_proto::config::RunConfig;
use tpsp_proto::shm::ChunkPublisher;
use tpsp_proto::telemetry;
use tpsp_proto::v1;
use tpsp_sim::perturb::{Perturbation, apply, with_reachable_goal};
use tpsp_sim::source::SceneSource;
use tpsp_sim::vec_env::{EpisodeStart, FinishedEpisode, VecEnv};

#[derive(Parser, Debug)]
#[command(name = "actor", version, about = "TPSP actor: a sim shard feeding the learner, and evaluation rollouts")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Subcommand, Debug)]
enum Cmd {
    /// Join a coordinator and collect trajectories for its learner.
    Run(Args),
    /// Evaluate a policy checkpoint greedily on a scene source; prints a table, writes JSON.
    Eval {
        /// A policy snapshot (runs/<name>/checkpoints/policy-v<N>.safetensors).
        #[arg(long, required_unless_present = "driver", conflicts_with = "driver")]
        policy: Option<std::path::PathBuf>,
        /// A reference driver in the ego's seat instead of a policy: log (the ego's log as
        /// recorded) | idm (IDM along the logged path, keeping its distance; the reachable
        /// goal's reference driver). The baselines of what the benchmark asks.
        #[arg(long)]
        driver: Option<String>,
        /// Scene source: dir:PATH or gen:FAMILY[,…]@A..B.
        #[arg(long, required_unless_present = "perturbed", conflicts_with = "perturbed")]
        scenes: Option<String>,
        /// Perturbed scenes instead of --scenes: one {"scene": "gen/FAMILY/SEED", "z": …} per
        /// line (the stage-2 format, each scene once, z within z_max), one episode each.
        #[arg(long)]
        perturbed: Option<std::path::PathBuf>,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Write the report as JSON here.
        #[arg(long)]
        out: Option<std::path::PathBuf>,
        /// Observation preset the policy was trained with: default | gpudrive.
        #[arg(long, default_value = "default")]
        obs: String,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Sample actions from the policy with this seed instead of taking the most likely one.
        #[arg(long, conflicts_with = "driver")]
        sample: Option<u64>,
        /// Background traffic: log (replay) | reactive (IDM along the logged paths).
        #[arg(long, default_value = "log")]
        traffic: String,
        /// End the ego's episode when it goes off-road (as `sim.offroad_ends_episode`).
        #[arg(long)]
        offroad_ends_episode: bool,
        /// Every controllable vehicle of every scene is the ego once (real scenes hold one
        /// sdc each); --episodes is then ignored.
        #[arg(long)]
        all_egos: bool,
    },
    /// The two-stage benchmark (issue #16): stage 1 on held-out scenes (and the real scenes
    /// where present), stage 2 on the frozen hard perturbations of a stage-2 file.
    Bench {
        #[arg(long)]
        policy: std::path::PathBuf,
        /// The stage-2 set (one {"scene", "z"} per line).
        #[arg(long, default_value = tpsp_actor::bench::STAGE2_FILE)]
        stage2: std::path::PathBuf,
        /// Stage-1 generated scenes (one greedy episode each).
        #[arg(long, default_value = tpsp_actor::bench::STAGE_SCENES)]
        scenes: String,
        /// Write bench.json and bench.md into this folder.
        #[arg(long)]
        out: Option<std::path::PathBuf>,
        #[command(flatten)]
        sim: BenchSim,
    },
    /// Find the stage-2 set: a per-scene cross-entropy search for the z that maximises the
    /// reference policy's threat ξ (see `tpsp_actor::bench::search`). Deterministic given
    /// --seed and the policy.
    Stage2Search {
        /// The reference policy checkpoint.
        #[arg(long)]
        policy: std::path::PathBuf,
        #[arg(long, default_value = tpsp_actor::bench::STAGE_SCENES)]
        scenes: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 16)]
        population: usize,
        #[arg(long, default_value_t = 4)]
        iterations: usize,
        #[arg(long, default_value_t = 4)]
        elites: usize,
        #[arg(long)]
        out: std::path::PathBuf,
        #[command(flatten)]
        sim: BenchSim,
    },
    /// Render a scene as drawn and perturbed by z side by side, each with the policy's greedy
    /// rollout, the perturbed objects outlined, ξ and Δξ in the caption (the paper's Fig. 2).
    Render {
        #[arg(long)]
        policy: std::path::PathBuf,
        /// A generated scene id (gen/<family>/<seed>) or a scene file.
        #[arg(long)]
        scene: String,
        /// The perturbation z as JSON ({"objects": [{"obj", "dv", "dt_s"}], "ego": {…}}),
        /// within the default z_max.
        #[arg(long)]
        z: std::path::PathBuf,
        /// An extra caption line.
        #[arg(long)]
        note: Option<String>,
        #[arg(long)]
        out: std::path::PathBuf,
        #[command(flatten)]
        sim: BenchSim,
    },
    /// Chunk throughput over iceoryx2 shared memory and over the trajectory relay on loopback,
    /// in one run (GB/s, env steps/s, and relay / shm as a ratio; medians over repeats).
    BenchTransport {
        /// A run config whose actor.num_envs, actor.chunk_steps and sim.obs size the chunks
        /// (default: the built-in defaults, the single_host chunk).
        #[arg(long)]
        config: Option<std::path::PathBuf>,
        /// Chunks per repeat and transport.
        #[arg(long, default_value_t = 400)]
        chunks: u64,
        #[arg(long, default_value_t = 5)]
        repeats: usize,
    },
    /// Fault injection (tests/faults.py): publish corrupted chunks to a running learner over
    /// iceoryx2, as a rogue or broken local process could. The learner must refuse each one,
    /// count it in metrics.csv's dropped_bad, and go on.
    InjectChunk {
        /// The run id (`coordinator stats --json`'s run_id).
        #[arg(long)]
        run_id: String,
        /// nan (a valid header, a NaN reward) | actions (an action index out of range) |
        /// magic (a wrong magic number) | garbage (random bytes).
        #[arg(long, default_value = "nan")]
        kind: String,
        /// The run's config.toml, for the observation size D of its chunks (a wrong D would be
        /// refused as a bad shape before any value is read).
        #[arg(long, required_unless_present = "obs_dim")]
        config: Option<std::path::PathBuf>,
        /// D itself, instead of --config.
        #[arg(long)]
        obs_dim: Option<usize>,
        #[arg(long, default_value_t = 1)]
        count: u32,
        /// The actor id to publish as (its own iceoryx2 service; ids of the run's actors are
        /// 0..num_actors).
        #[arg(long, default_value_t = 4000)]
        actor_id: u32,
    },
}

/// How `bench` and `stage2-search` simulate (the method configs' settings by default).
#[derive(clap::Args, Debug)]
struct BenchSim {
    /// Observation preset the policy was trained with: default | gpudrive.
    #[arg(long, default_value = "default")]
    obs: String,
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Background traffic: log | reactive.
    #[arg(long, default_value = "reactive")]
    traffic: String,
    /// End the ego's episode when it goes off-road.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    offroad_ends_episode: bool,
}

#[derive(clap::Args, Debug)]
struct Args {
    #[arg(long, default_value = "http://127.0.0.1:50061")]
    coordinator: String,
    #[arg(long, default_value = "actor-0")]
    name: String,
    /// Actor index (for the chunk header and the random streams).
    #[arg(long, default_value_t = 0)]
    id: u32,
    /// How this actor's chunks reach the learner: shm | grpc | auto (default: the run's
    /// `actor.transport`).
    #[arg(long)]
    transport: Option<String>,
}

fn main() -> std::process::ExitCode {
    tpsp_sim::hugepages::reexec();
    let phases = telemetry::init("info", telemetry::LogTo::Stdout);
    let result = match Cli::parse().cmd {
        Cmd::Run(args) => run(args, &phases),
        Cmd::Eval {
            policy,
            driver,
            scenes,
            perturbed,
            episodes,
            out,
            obs,
            threads,
            sample,
            traffic,
            offroad_ends_episode,
            all_egos,
        } => {
            let sim = (traffic.as_str(), offroad_ends_episode);
            let what = match (scenes, perturbed) {
                (Some(s), None) => EvalOn::Scenes { spec: s, episodes, all_egos },
                (None, Some(p)) => EvalOn::Perturbed(p),
                // clap enforces exactly one of the two.
                _ => return exit(Err(anyhow::anyhow!("give exactly one of --scenes and --perturbed"))),
            };
            match (policy, driver) {
                (Some(policy), None) => eval(&policy, &what, out.as_deref(), &obs, threads, sample, sim),
                (None, Some(driver)) => eval_driver(&driver, &what, out.as_deref(), sim),
                // clap enforces exactly one of the two.
                _ => Err(anyhow::anyhow!("give exactly one of --policy and --driver")),
            }
        }
        Cmd::Bench { policy, stage2, scenes, out, sim } => bench(&policy, &stage2, &scenes, out.as_deref(), &sim),
        Cmd::Stage2Search { policy, scenes, seed, population, iterations, elites, out, sim } => {
            let cfg = tpsp_actor::bench::SearchConfig { population, iterations, elites, seed, ..Default::default() };
            stage2_search(&policy, &scenes, cfg, &out, &sim)
        }
        Cmd::Render { policy, scene, z, note, out, sim } => render(&policy, &scene, &z, note.as_deref(), &out, &sim),
        Cmd::BenchTransport { config, chunks, repeats } => bench_transport(config.as_deref(), chunks, repeats),
        Cmd::InjectChunk { run_id, kind, config, obs_dim, count, actor_id } => {
            inject_chunk(&run_id, &kind, config.as_deref(), obs_dim, count, actor_id)
        }
    };
    exit(result)
}

/// `actor bench-transport`: see [`tpsp_actor::transport_bench`].
fn bench_transport(config: Option<&std::path::Path>, chunks: u64, repeats: usize) -> Result<()> {
    let cfg = match config {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            RunConfig::from_layers(&[&text], &[])?
        }
        None => RunConfig::default(),
    };
    let layout = ChunkLayout::new(cfg.actor.num_envs as usize, cfg.actor.chunk_steps as usize, cfg.sim.obs.dim())?;
    let s = tpsp_actor::transport_bench::Settings { layout, chunks, repeats };
    let mb = layout.total_bytes() as f64 / 1e6;
    println!(
        "bench-transport: {chunks} chunks of {} envs × {} steps × {} obs ({mb:.2} MB) per repeat and transport, {repeats} repeats; {}",
        layout.num_envs(),
        layout.num_steps(),
        layout.obs_dim(),
        tpsp_sim::bench::machine()
    );
    let (shm, relay) = tpsp_actor::transport_bench::run(&s, |what, r, secs| {
        let gbs = chunks as f64 * layout.total_bytes() as f64 / secs / 1e9;
        println!("  repeat {}: {what:<5} {gbs:6.2} GB/s ({secs:.3} s)", r + 1);
    })?;
    let line = |what: &str, f: &tpsp_actor::transport_bench::Figures| {
        println!(
            "{what:<5} {:6.2} GB/s  {:>12.0} env steps/s  (median of {repeats})",
            f.gb_per_s(&s),
            f.env_steps_per_s(&s)
        );
    };
    line("shm", &shm);
    line("relay", &relay);
    println!("relay: {} of {} chunks arrived unaligned and were copied", relay.realigned, chunks * repeats as u64);
    println!("relay / shm: {:.2}", relay.gb_per_s(&s) / shm.gb_per_s(&s));
    Ok(())
}

/// `actor inject-chunk`: publish `count` corrupted chunks of `kind` on the run's iceoryx2
/// transport as actor `actor_id`.
fn inject_chunk(
    run_id: &str,
    kind: &str,
    config: Option<&std::path::Path>,
    obs_dim: Option<usize>,
    count: u32,
    actor_id: u32,
) -> Result<()> {
    use tpsp_proto::chunk::{AlignedBuf, CHUNK_MAGIC};
    let obs_dim = match (obs_dim, config) {
        (Some(d), _) => d,
        (None, Some(path)) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            RunConfig::from_layers(&[&text], &[])?.sim.obs.dim()
        }
        (None, None) => anyhow::bail!("give --config or --obs-dim"),
    };
    let layout = ChunkLayout::new(2, 4, obs_dim)?;
    let mut buf = AlignedBuf::zeroed(layout.total_bytes());
    let meta =
        ChunkMeta { run_id_hash: tpsp_proto::chunk::run_id_hash(run_id), actor_id, policy_version: 1, seq_no: 0 };
    let mut w = ChunkWriter::new(buf.as_bytes_mut(), layout, &meta)?;
    match kind {
        "nan" => w.reward_row_mut(1)[0] = f32::NAN,
        "actions" => w.actions_row_mut(2)[1] = u16::MAX,
        "magic" | "garbage" => {}
        other => anyhow::bail!("--kind {other:?}: expected nan, actions, magic or garbage"),
    }
    w.finish();
    let mut bytes = buf.as_bytes().to_vec();
    match kind {
        "magic" => bytes[..4].copy_from_slice(&(CHUNK_MAGIC ^ 0xffff).to_le_bytes()),
        "garbage" => {
            let mut rng = tpsp_sim::rng::Rng::new(u64::from(actor_id));
            bytes.iter_mut().for_each(|b| *b = (rng.next_u64() >> 56) as u8);
        }
        _ => {}
    }
    let mut publisher = ChunkPublisher::open(run_id, actor_id, bytes.len())
        .with_context(|| format!("opening the iceoryx2 transport of run {run_id:?}"))?;
    for i in 0..count {
        publisher.publish_copy(&bytes).with_context(|| format!("publishing corrupted chunk {}", i + 1))?;
    }
    // The samples live in this publisher's shared memory: keep it open while the learner,
    // between its updates, gets to them.
    std::thread::sleep(Duration::from_secs(5));
    println!("published {count} {kind} chunk(s) of {} bytes to run {run_id} as actor {actor_id}", bytes.len());
    Ok(())
}

fn exit(result: Result<()>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

/// What `actor eval` runs on.
enum EvalOn {
    /// The first `episodes` scenes of a source, unperturbed (or every vehicle as the ego).
    Scenes { spec: String, episodes: usize, all_egos: bool },
    /// The perturbed scenes of a stage-2-format file.
    Perturbed(std::path::PathBuf),
}

impl EvalOn {
    /// The report's scene label and the episode starts.
    fn starts(&self) -> Result<(String, Vec<(String, tpsp_sim::perturb::EpisodeInit)>)> {
        match self {
            EvalOn::Scenes { spec, episodes, all_egos } => {
                let source = SceneSource::parse(spec)?;
                Ok((spec.clone(), tpsp_actor::eval::eval_starts(&source, spec, *episodes, *all_egos)?))
            }
            EvalOn::Perturbed(path) => {
                let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                let zmax = tpsp_sim::perturb::ZMax::default();
                let entries = tpsp_actor::bench::parse_stage2(&path.display().to_string(), &text, &zmax)?;
                let starts = entries.into_iter().map(|(e, init)| (e.scene, init)).collect();
                Ok((format!("perturbed:{}", path.display()), starts))
            }
        }
    }
}

fn eval(
    policy: &std::path::Path,
    on: &EvalOn,
    out: Option<&std::path::Path>,
    obs: &str,
    threads: usize,
    sample: Option<u64>,
    (traffic, offroad_ends_episode): (&str, bool),
) -> Result<()> {
    let (p, version, sim) = load_policy(policy, obs, (traffic, offroad_ends_episode))?;
    let (spec, starts) = on.starts()?;
    let report = tpsp_actor::eval::evaluate_starts(&p, version, &spec, starts, sim, threads, sample)?;
    write_report(&report, out)
}

/// `actor eval --driver`: a reference driver on the same starts and metrics as a policy.
fn eval_driver(
    driver: &str,
    on: &EvalOn,
    out: Option<&std::path::Path>,
    (traffic, offroad_ends_episode): (&str, bool),
) -> Result<()> {
    use tpsp_actor::eval::{Driver, evaluate_driver};
    let d = Driver::parse(driver).with_context(|| format!("unknown --driver {driver:?} (log | idm)"))?;
    let sim = eval_sim(traffic, offroad_ends_episode)?;
    let (spec, starts) = on.starts()?;
    let report = evaluate_driver(d, &spec, &starts, sim)?;
    write_report(&report, out)
}

fn write_report(report: &tpsp_actor::eval::EvalReport, out: Option<&std::path::Path>) -> Result<()> {
    print!("{}", report.table());
    if let Some(path) = out {
        std::fs::write(path, serde_json::to_string_pretty(report)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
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
    transport: &str,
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
        "grpc" => relay(relay_addr),
        "shm" => Ok(Sink::Shm(Box::new(ChunkPublisher::open(run_id, actor_id, chunk.total_bytes())?))),
        _ => {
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

fn run(args: Args, phases: &telemetry::PhaseTimes) -> Result<()> {
    // Under `coordinator up`: stop if the coordinator dies.
    tpsp_proto::lifetime::exit_with_parent("actor");
    // A runtime thread of its own: tonic's connection tasks must run while the sim loop works.
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let mut client: CoordinatorClient = rt.block_on(connect(&args.coordinator, Duration::from_secs(60)))?;
    let join = rt
        .block_on(client.join(v1::JoinRequest {
            role: v1::Role::Actor as i32,
            name: args.name.clone(),
            obs_layout_hash: 0,
            ..Default::default()
        }))
        .context("joining the coordinator")?
        .into_inner();
    let cfg = RunConfig::from_layers(&[&join.config_toml], &[]).context("the coordinator's config")?;
    let a = cfg.actor.clone();
    let transport = args.transport.clone().unwrap_or_else(|| a.transport.clone());
    anyhow::ensure!(
        tpsp_proto::config::TRANSPORTS.contains(&transport.as_str()),
        "--transport must be one of {}, got {transport:?}",
        tpsp_proto::config::TRANSPORTS.join(" | ")
    );
    let (num_envs, num_steps) = (a.num_envs as usize, a.chunk_steps as usize);
    let layout = cfg.sim.obs;
    let device = Device::Cpu;
    tracing::info!(worker_id = join.worker_id, run_id = %join.run_id, num_envs, num_steps, "joined");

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

    // Control plane on its own thread: heartbeats, policy versions, scene prefetch, reports.
    let stop = Arc::new(AtomicBool::new(false));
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
    let use_perturber = cfg.perturber.enabled;
    let source = Arc::new(SceneSource::parse(&cfg.run.scenes).context("run.scenes")?);
    // The id changes when a lapsed lease joins again (below).
    let member = Arc::new(AtomicU64::new(join.worker_id));
    {
        let (stop, client, lease) = (stop.clone(), client.clone(), join.lease_ms);
        let member = member.clone();
        let worker_id = join.worker_id;
        let rejoin = v1::JoinRequest { role: v1::Role::Actor as i32, name: args.name.clone(), ..Default::default() };
        let source = source.clone();
        let (cur_version, perturber_addr) = (cur_version.clone(), perturber_addr.clone());
        let handle = rt.handle().clone();
        std::thread::Builder::new().name("actor-ctl".into()).spawn(move || {
            handle.block_on(async move {
                let mut hb = client.clone();
                let stop_hb = stop.clone();
                let addr_hb = perturber_addr.clone();
                let member_hb = member.clone();
                tokio::spawn(async move {
                    loop {
                        tokio::time::sleep(Duration::from_millis((lease / 3).max(100) as u64)).await;
                        // A lapsed lease (the actor was stopped, or the coordinator restarted)
                        // joins again under the same name.
                        if let Some(r) = tpsp_proto::client::heartbeat_or_rejoin(&mut hb, &member_hb, &rejoin).await {
                            if r.stop {
                                stop_hb.store(true, Ordering::SeqCst);
                            }
                            *addr_hb.lock().unwrap_or_else(|p| p.into_inner()) = r.perturber_addr;
                            relay_addr_tx.send_if_modified(|a| {
                                let changed = *a != r.learner_relay_addr;
                                if changed {
                                    a.clone_from(&r.learner_relay_addr);
                                }
                                changed
                            });
                        }
                    }
                });
                let mut perturber = tpsp_actor::perturb::PerturberLink::new(perturber_addr.clone(), worker_id);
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
                while !stop.load(Ordering::SeqCst) {
                    let policy_version = cur_version.load(Ordering::SeqCst);
                    let worker_id = member.load(Ordering::SeqCst);
                    let reply = sc
                        .sample_scenes(v1::SampleScenesRequest { worker_id, count: prefetch as u32, policy_version })
                        .await;
                    let scenes = match reply {
                        Ok(r) => r.into_inner().scenes,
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
    let mut sink = open_sink(&transport, &join.run_id, args.id, &chunk, &rt, relay_addr, member.clone())?;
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
        let meta = ChunkMeta { run_id_hash: join.run_id_hash, actor_id: args.id, policy_version: version, seq_no: seq };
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
    drop(rt);
    Ok(())
}

/// The policy of a checkpoint, and the sim settings an evaluation runs under.
fn load_policy(
    policy: &std::path::Path,
    obs: &str,
    (traffic, offroad_ends_episode): (&str, bool),
) -> Result<(Policy, u64, tpsp_sim::SimConfig)> {
    let base = eval_sim(traffic, offroad_ends_episode)?;
    let layout =
        tpsp_sim::ObsLayout::preset(obs).with_context(|| format!("unknown --obs {obs:?} (default | gpudrive)"))?;
    let bytes = std::fs::read(policy).with_context(|| format!("reading {}", policy.display()))?;
    let (p, meta) = Policy::from_snapshot(&bytes, &layout, &Device::Cpu)
        .with_context(|| format!("loading {}", policy.display()))?;
    let sim = tpsp_sim::SimConfig { obs: layout, ..base };
    Ok((p, meta.policy_version, sim))
}

/// The evaluation world of `--traffic` and `--offroad-ends-episode` (the rest built in).
fn eval_sim(traffic: &str, offroad_ends_episode: bool) -> Result<tpsp_sim::SimConfig> {
    let traffic =
        tpsp_sim::Traffic::parse(traffic).with_context(|| format!("unknown --traffic {traffic:?} (log | reactive)"))?;
    Ok(tpsp_sim::SimConfig { traffic, offroad_ends_episode, ..Default::default() })
}

/// The stage-1 starts of a generated source: one unperturbed episode per scene.
fn stage1_starts(source: &SceneSource) -> Result<Vec<(String, tpsp_sim::perturb::EpisodeInit)>> {
    (0..source.len()).map(|i| Ok((source.id(i)?, apply(&source.get(i)?, &Perturbation::ZERO)?))).collect()
}

fn bench(
    policy: &std::path::Path,
    stage2: &std::path::Path,
    scenes: &str,
    out: Option<&std::path::Path>,
    args: &BenchSim,
) -> Result<()> {
    use tpsp_actor::bench;
    let threads = args.threads;
    let (p, version, sim) = load_policy(policy, &args.obs, (&args.traffic, args.offroad_ends_episode))?;
    let bytes = std::fs::read(stage2).with_context(|| format!("reading the stage-2 set {}", stage2.display()))?;
    let hash = bench::content_hash(&bytes);
    let text = String::from_utf8(bytes).with_context(|| format!("{}: not UTF-8", stage2.display()))?;
    let file = stage2.display().to_string();
    let entries = bench::parse_stage2(&file, &text, &tpsp_sim::ZMax::default())?;
    println!("stage-2 set {file}: {} scenes, {hash}", entries.len());
    let source = SceneSource::parse(scenes)?;
    let s1 = stage1_starts(&source)?;
    // The real scenes, read in place: every controllable vehicle is the ego once.
    let real_files = tpsp_sim::source::real_scene_files();
    let real = if real_files.is_empty() {
        println!(
            "no real scenes in {} (set TPSP_DATA_DIR); stage 1 is the generated scenes only",
            tpsp_sim::source::real_scene_dir().display()
        );
        None
    } else {
        let dir = format!("dir:{}", tpsp_sim::source::real_scene_dir().display());
        let src = SceneSource::parse(&dir)?;
        let mut starts = Vec::new();
        for idx in 0..src.len() {
            let scene = src.get(idx)?;
            for j in (0..scene.objects.num_objects).filter(|&j| scene.controllable(j)) {
                let v = std::sync::Arc::new(scene.with_ego(j));
                starts.push((v.id.clone(), apply(&v, &Perturbation::ZERO)?));
            }
        }
        Some((dir, starts))
    };
    let (stage1, stage1_real, stage2r) = bench::bench(
        &p,
        version,
        (scenes, s1),
        real.as_ref().map(|(d, s)| (d.as_str(), s.clone())),
        (&file, &hash, entries),
        sim,
        threads,
    )?;
    let report = bench::BenchReport {
        policy: policy.display().to_string(),
        policy_version: version,
        stage2_file: file,
        stage2_hash: hash,
        stage1,
        stage1_real,
        stage2: stage2r,
    };
    let md = report.markdown();
    print!("{md}");
    if let Some(dir) = out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let json = dir.join("bench.json");
        std::fs::write(&json, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", json.display()))?;
        std::fs::write(dir.join("bench.md"), &md).with_context(|| format!("writing {}", dir.display()))?;
        println!("wrote {} and bench.md", json.display());
    }
    Ok(())
}

fn stage2_search(
    policy: &std::path::Path,
    scenes: &str,
    cfg: tpsp_actor::bench::SearchConfig,
    out: &std::path::Path,
    args: &BenchSim,
) -> Result<()> {
    use tpsp_actor::bench;
    let threads = args.threads;
    let (p, version, sim) = load_policy(policy, &args.obs, (&args.traffic, args.offroad_ends_episode))?;
    let source = SceneSource::parse(scenes)?;
    let list: Vec<(String, std::sync::Arc<tpsp_sim::scene::Scene>)> =
        (0..source.len()).map(|i| Ok((source.id(i)?, source.get(i)?))).collect::<Result<_>>()?;
    anyhow::ensure!(list.iter().all(|(id, _)| id.starts_with("gen/")), "the stage-2 set holds generated scenes only");
    println!(
        "stage-2 search: reference policy v{version} ({}), {} scenes, population {}, {} iterations, {} elites, seed {}",
        policy.display(),
        list.len(),
        cfg.population,
        cfg.iterations,
        cfg.elites,
        cfg.seed
    );
    let threat = tpsp_sim::threat::ThreatConfig { accountable_only: true, ..Default::default() };
    let t0 = std::time::Instant::now();
    let entries = bench::search(&p, &list, &tpsp_sim::ZMax::default(), threat, sim, threads, cfg, |it, mean| {
        println!("  iteration {it}/{}: mean best ξ {mean:.4} ({:.0} s)", cfg.iterations, t0.elapsed().as_secs_f64());
    })?;
    let text = bench::stage2_text(&entries);
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(out, &text).with_context(|| format!("writing {}", out.display()))?;
    let gain: Vec<f32> = entries.iter().filter_map(|e| Some(e.xi? - e.xi_org?)).collect();
    println!(
        "wrote {} ({} of {} scenes, mean Δξ {:.4}), {}",
        out.display(),
        entries.len(),
        list.len(),
        gain.iter().sum::<f32>() / gain.len().max(1) as f32,
        bench::content_hash(text.as_bytes())
    );
    Ok(())
}

/// A scene by its id (`gen/<family>/<seed>`) or file path.
fn scene_by_id(id: &str) -> Result<std::sync::Arc<tpsp_sim::scene::Scene>> {
    let spec = match id.strip_prefix("gen/").and_then(|r| r.split_once('/')) {
        Some((family, seed)) => {
            let seed: u64 = seed.parse().with_context(|| format!("scene {id:?}: bad seed {seed:?}"))?;
            format!("gen:{family}@{seed}..{}", seed + 1)
        }
        None => format!("dir:{id}"),
    };
    let src = SceneSource::parse(&spec).with_context(|| format!("scene {id:?}"))?;
    Ok(src.get(0)?)
}

fn render(
    policy: &std::path::Path,
    scene: &str,
    z: &std::path::Path,
    note: Option<&str>,
    out: &std::path::Path,
    args: &BenchSim,
) -> Result<()> {
    let (p, version, sim) = load_policy(policy, &args.obs, (&args.traffic, args.offroad_ends_episode))?;
    let text = std::fs::read_to_string(z).with_context(|| format!("reading {}", z.display()))?;
    let zz: Perturbation =
        serde_json::from_str(&text).with_context(|| format!("{}: not a valid perturbation", z.display()))?;
    let zmax = tpsp_sim::ZMax::default();
    anyhow::ensure!(zz.within(&zmax), "{}: z exceeds z_max {zmax:?}; nothing is clipped", z.display());
    let scene = scene_by_id(scene)?;
    let threat = tpsp_sim::threat::ThreatConfig { accountable_only: true, ..Default::default() };
    let s = tpsp_actor::render::render_pair(&p, version, &scene, &zz, sim, threat, note, out)?;
    println!("{}", serde_json::to_string(&s)?);
    Ok(())
}
