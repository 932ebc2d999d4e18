//! The `actor` command line: `actor run` (a worker of a run, [`crate::worker`]) and the
//! evaluation, benchmark, stage-2 search, render, transport-benchmark and fault-injection
//! subcommands around the same sim and policy.

use crate::worker::WorkerArgs;
use anyhow::{Context, Result};
use candle_core::Device;
use clap::Parser;
use std::time::Duration;
use tpsp_policy::Policy;
use tpsp_proto::chunk::{ChunkLayout, ChunkMeta, ChunkWriter};
use tpsp_proto::config::RunConfig;
use tpsp_proto::shm::ChunkPublisher;
use tpsp_proto::telemetry;
use tpsp_sim::perturb::{Perturbation, apply};
use tpsp_sim::source::SceneSource;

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
        /// Hardest braking of the ego, m/s² (as `sim.max_brake_mps2`; 4 is GPUDrive's grid).
        #[arg(long, default_value_t = 4.0)]
        max_brake: f32,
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
        #[arg(long, default_value = crate::bench::STAGE2_FILE)]
        stage2: std::path::PathBuf,
        /// Stage-1 generated scenes (one greedy episode each).
        #[arg(long, default_value = crate::bench::STAGE_SCENES)]
        scenes: String,
        /// Write bench.json and bench.md into this folder.
        #[arg(long)]
        out: Option<std::path::PathBuf>,
        #[command(flatten)]
        sim: BenchSim,
    },
    /// Find the stage-2 set: a per-scene cross-entropy search for the z that maximises the
    /// reference policy's threat ξ (see `crate::bench::search`). Deterministic given
    /// --seed and the policy.
    Stage2Search {
        /// The reference policy checkpoint.
        #[arg(long)]
        policy: std::path::PathBuf,
        #[arg(long, default_value = crate::bench::STAGE_SCENES)]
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
    /// One episode of a policy on one scene, step by step: the ego's speed and distance to
    /// its goal, the action taken, and the policy's distribution over the acceleration bins.
    Trace {
        #[arg(long)]
        policy: std::path::PathBuf,
        /// A generated scene id (gen/<family>/<seed>) or a scene file.
        #[arg(long)]
        scene: String,
        /// Sample actions with this seed instead of taking the most likely one.
        #[arg(long)]
        sample: Option<u64>,
        /// A run config (a run directory's config.toml) whose `[sim.reward]` prices the steps
        /// in the reward column (default: the simulator's defaults, the paper's reward).
        #[arg(long)]
        rewards: Option<std::path::PathBuf>,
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
    /// Hardest braking of the ego, m/s² (as `sim.max_brake_mps2`; 4 is GPUDrive's grid).
    #[arg(long, default_value_t = 4.0)]
    max_brake: f32,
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

/// The `actor` command: parse the command line and run the subcommand; exit 2 on an error.
pub fn main() -> std::process::ExitCode {
    tpsp_sim::hugepages::reexec();
    let phases = telemetry::init("info", telemetry::LogTo::Stdout);
    let result = match Cli::parse().cmd {
        Cmd::Run(a) => {
            let args = WorkerArgs { coordinator: a.coordinator, name: a.name, id: a.id, transport: a.transport };
            crate::worker::run(&args, &phases)
        }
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
            max_brake,
            all_egos,
        } => {
            let sim = (traffic.as_str(), offroad_ends_episode, max_brake);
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
            let cfg = crate::bench::SearchConfig { population, iterations, elites, seed, ..Default::default() };
            stage2_search(&policy, &scenes, cfg, &out, &sim)
        }
        Cmd::Render { policy, scene, z, note, out, sim } => render(&policy, &scene, &z, note.as_deref(), &out, &sim),
        Cmd::Trace { policy, scene, sample, rewards, sim } => trace(&policy, &scene, sample, rewards.as_deref(), &sim),
        Cmd::BenchTransport { config, chunks, repeats } => bench_transport(config.as_deref(), chunks, repeats),
        Cmd::InjectChunk { run_id, kind, config, obs_dim, count, actor_id } => {
            inject_chunk(&run_id, &kind, config.as_deref(), obs_dim, count, actor_id)
        }
    };
    exit(result)
}

/// `actor bench-transport`: see [`crate::transport_bench`].
fn bench_transport(config: Option<&std::path::Path>, chunks: u64, repeats: usize) -> Result<()> {
    let cfg = match config {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            RunConfig::from_layers(&[&text], &[])?
        }
        None => RunConfig::default(),
    };
    let layout = ChunkLayout::new(cfg.actor.num_envs as usize, cfg.actor.chunk_steps as usize, cfg.sim.obs.dim())?;
    let s = crate::transport_bench::Settings { layout, chunks, repeats };
    let mb = layout.total_bytes() as f64 / 1e6;
    println!(
        "bench-transport: {chunks} chunks of {} envs × {} steps × {} obs ({mb:.2} MB) per repeat and transport, {repeats} repeats; {}",
        layout.num_envs(),
        layout.num_steps(),
        layout.obs_dim(),
        tpsp_sim::bench::machine()
    );
    let (shm, relay) = crate::transport_bench::run(&s, |what, r, secs| {
        let gbs = chunks as f64 * layout.total_bytes() as f64 / secs / 1e9;
        println!("  repeat {}: {what:<5} {gbs:6.2} GB/s ({secs:.3} s)", r + 1);
    })?;
    let line = |what: &str, f: &crate::transport_bench::Figures| {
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
                Ok((spec.clone(), crate::eval::eval_starts(&source, spec, *episodes, *all_egos)?))
            }
            EvalOn::Perturbed(path) => {
                let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                let zmax = tpsp_sim::perturb::ZMax::default();
                let entries = crate::bench::parse_stage2(&path.display().to_string(), &text, &zmax)?;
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
    (traffic, offroad_ends_episode, max_brake): (&str, bool, f32),
) -> Result<()> {
    let (p, version, sim) = load_policy(policy, obs, (traffic, offroad_ends_episode, max_brake))?;
    let (spec, starts) = on.starts()?;
    let report = crate::eval::evaluate_starts(&p, version, &spec, starts, sim, threads, sample)?;
    write_report(&report, out)
}

/// `actor eval --driver`: a reference driver on the same starts and metrics as a policy.
fn eval_driver(
    driver: &str,
    on: &EvalOn,
    out: Option<&std::path::Path>,
    (traffic, offroad_ends_episode, max_brake): (&str, bool, f32),
) -> Result<()> {
    use crate::eval::{Driver, evaluate_driver};
    let d = Driver::parse(driver).with_context(|| format!("unknown --driver {driver:?} (log | idm)"))?;
    let sim = eval_sim(traffic, offroad_ends_episode, max_brake)?;
    let (spec, starts) = on.starts()?;
    let report = evaluate_driver(d, &spec, &starts, sim)?;
    write_report(&report, out)
}

fn write_report(report: &crate::eval::EvalReport, out: Option<&std::path::Path>) -> Result<()> {
    print!("{}", report.table());
    if let Some(path) = out {
        std::fs::write(path, serde_json::to_string_pretty(report)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// The policy of a checkpoint, and the sim settings an evaluation runs under.
fn load_policy(
    policy: &std::path::Path,
    obs: &str,
    (traffic, offroad_ends_episode, max_brake): (&str, bool, f32),
) -> Result<(Policy, u64, tpsp_sim::SimConfig)> {
    let base = eval_sim(traffic, offroad_ends_episode, max_brake)?;
    let layout =
        tpsp_sim::ObsLayout::preset(obs).with_context(|| format!("unknown --obs {obs:?} (default | gpudrive)"))?;
    let bytes = std::fs::read(policy).with_context(|| format!("reading {}", policy.display()))?;
    let (p, meta) = Policy::from_snapshot(&bytes, &layout, &Device::Cpu)
        .with_context(|| format!("loading {}", policy.display()))?;
    let sim = tpsp_sim::SimConfig { obs: layout, ..base };
    Ok((p, meta.policy_version, sim))
}

/// The evaluation world of `--traffic`, `--offroad-ends-episode` and `--max-brake` (the rest
/// built in).
fn eval_sim(traffic: &str, offroad_ends_episode: bool, max_brake: f32) -> Result<tpsp_sim::SimConfig> {
    let traffic =
        tpsp_sim::Traffic::parse(traffic).with_context(|| format!("unknown --traffic {traffic:?} (log | reactive)"))?;
    let sim = tpsp_sim::SimConfig { traffic, offroad_ends_episode, max_brake_mps2: max_brake, ..Default::default() };
    sim.validate().map_err(|e| anyhow::anyhow!("--max-brake: {e}"))?;
    Ok(sim)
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
    use crate::bench;
    let threads = args.threads;
    let (p, version, sim) = load_policy(policy, &args.obs, (&args.traffic, args.offroad_ends_episode, args.max_brake))?;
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
    let stages = bench::bench(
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
        stages,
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
    cfg: crate::bench::SearchConfig,
    out: &std::path::Path,
    args: &BenchSim,
) -> Result<()> {
    use crate::bench;
    let threads = args.threads;
    let (p, version, sim) = load_policy(policy, &args.obs, (&args.traffic, args.offroad_ends_episode, args.max_brake))?;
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

/// `actor trace`: see [`crate::trace`].
fn trace(
    policy: &std::path::Path,
    scene: &str,
    sample: Option<u64>,
    rewards: Option<&std::path::Path>,
    args: &BenchSim,
) -> Result<()> {
    let (p, version, mut sim) =
        load_policy(policy, &args.obs, (&args.traffic, args.offroad_ends_episode, args.max_brake))?;
    if let Some(path) = rewards {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        sim.reward = RunConfig::from_layers(&[&text], &[]).with_context(|| format!("{}", path.display()))?.sim.reward;
    }
    let init = crate::trace::start_of(&scene_by_id(scene)?)?;
    let t = crate::trace::trace(&p, &init, sim, sample)?;
    let actions = sample.map_or_else(|| "greedy".to_string(), |s| format!("sampled (seed {s})"));
    println!("policy v{version} on {scene}, {actions} actions, traffic {}", args.traffic);
    print!("{}", crate::trace::table(&t));
    Ok(())
}

fn render(
    policy: &std::path::Path,
    scene: &str,
    z: &std::path::Path,
    note: Option<&str>,
    out: &std::path::Path,
    args: &BenchSim,
) -> Result<()> {
    let (p, version, sim) = load_policy(policy, &args.obs, (&args.traffic, args.offroad_ends_episode, args.max_brake))?;
    let text = std::fs::read_to_string(z).with_context(|| format!("reading {}", z.display()))?;
    let zz: Perturbation =
        serde_json::from_str(&text).with_context(|| format!("{}: not a valid perturbation", z.display()))?;
    let zmax = tpsp_sim::ZMax::default();
    anyhow::ensure!(zz.within(&zmax), "{}: z exceeds z_max {zmax:?}; nothing is clipped", z.display());
    let scene = scene_by_id(scene)?;
    let threat = tpsp_sim::threat::ThreatConfig { accountable_only: true, ..Default::default() };
    let s = crate::render::render_pair(&p, version, &scene, &zz, sim, threat, note, out)?;
    println!("{}", serde_json::to_string(&s)?);
    Ok(())
}
