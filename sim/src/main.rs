//! `sim`: check, generate, render, roll out and benchmark scenes.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use tpsp_sim::bench::{BenchConfig, median};
use tpsp_sim::generate::{Family, GenConfig, generate};
use tpsp_sim::perturb::{Perturbation, apply};
use tpsp_sim::rollout::{PolicyKind, RolloutLog, run_rollout};
use tpsp_sim::scene::{LoadOptions, Scene, load_scene_file};
use tpsp_sim::source::SceneSource;
use tpsp_sim::{Control, ObsLayout, SimConfig};

#[derive(Parser, Debug)]
#[command(
    name = "sim",
    version,
    about = "TPSP driving simulator: check, generate, render, roll out and benchmark scenes"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum ControlArg {
    Sdc,
    AllVehicles,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum ObsArg {
    Default,
    Gpudrive,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Load and validate scene files; one summary line each. Exits non-zero if any fails.
    Check {
        paths: Vec<PathBuf>,
        /// Accept the legacy format (missing ids, metadata, heights; short logs).
        #[arg(long)]
        lenient: bool,
    },
    /// Generate one scene in GPUDrive's JSON format.
    Gen {
        /// car_following | cut_in | merge | intersection | pedestrian_crossing
        #[arg(long)]
        family: String,
        #[arg(long)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// Number of background vehicles.
        #[arg(long, default_value_t = GenConfig::default().num_background)]
        background: usize,
    },
    /// Draw a scene (and a rollout's traces) to PNG; with --perturb, original | perturbed.
    Render {
        /// A scene file, or a generated scene id such as gen/cut_in/7.
        scene: String,
        /// A JSON file holding a perturbation z, e.g.
        /// {"objects":[{"obj":1,"dv":0.5,"dt_s":1.0}],"ego":{"ds_m":2.0}}; it must be within the
        /// default z_max (ARCHITECTURE §3).
        #[arg(long)]
        perturb: Option<PathBuf>,
        /// Roll out this policy and draw its traces.
        #[arg(long, value_enum)]
        rollout: Option<PolicyKind>,
        /// Steps to roll out (at most 80).
        #[arg(long, default_value_t = 80)]
        steps: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        lenient: bool,
    },
    /// Roll out a scene and log per-step states, threat components, events and metrics.
    Rollout {
        scene: String,
        /// A JSON file holding a perturbation z (as for `render`), within the default z_max.
        #[arg(long)]
        perturb: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "expert")]
        policy: PolicyKind,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Where to write the JSON log.
        #[arg(long)]
        log: PathBuf,
        #[arg(long)]
        lenient: bool,
    },
    /// Measure controlled-agent steps per second.
    Bench {
        /// Scene source: dir:PATH or gen:FAMILY[,…]@A..B.
        #[arg(long, default_value = "gen:*@0..64")]
        scenes: String,
        #[arg(long, default_value_t = 256)]
        envs: usize,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        #[arg(long, value_enum, default_value = "sdc")]
        control: ControlArg,
        #[arg(long, value_enum, default_value = "default")]
        obs: ObsArg,
        /// Agent slots per env under all_vehicles.
        #[arg(long, default_value_t = 64)]
        agents_per_env: usize,
        #[arg(long, default_value_t = 200)]
        steps: usize,
        #[arg(long, default_value_t = 7)]
        repeats: usize,
        /// Print the result as JSON.
        #[arg(long)]
        json: bool,
    },
}

fn main() -> ExitCode {
    tpsp_sim::hugepages::reexec();
    match run() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run() -> Result<ExitCode> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Check { paths, lenient } => Ok(check(&paths, lenient)),
        Cmd::Gen { family, seed, out, background } => {
            let fam = Family::parse(&family).with_context(|| {
                format!("unknown family {family:?} (car_following, cut_in, merge, intersection, pedestrian_crossing)")
            })?;
            let file = generate(fam, seed, &GenConfig { num_background: background });
            file.write(&out).with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {} ({} objects, {} roads)", out.display(), file.objects.len(), file.roads.len());
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Render { scene, perturb, rollout, steps, seed, out, lenient } => {
            let scene = resolve_scene(&scene, lenient)?;
            let z = read_perturbation(perturb.as_deref())?;
            tpsp_sim::rollout::render_png(&scene, z.as_ref(), rollout, steps, seed, &out)?;
            println!("wrote {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Rollout { scene, perturb, policy, seed, log, lenient } => {
            let scene = resolve_scene(&scene, lenient)?;
            let z = read_perturbation(perturb.as_deref())?.unwrap_or(Perturbation::ZERO);
            let init = apply(&scene, &z).context("applying the perturbation")?;
            let r: RolloutLog = run_rollout(SimConfig::default(), &init, policy, seed, usize::MAX);
            let text = serde_json::to_string_pretty(&r).context("serialising the log")?;
            std::fs::write(&log, text).with_context(|| format!("writing {}", log.display()))?;
            let m = &r.metrics;
            println!(
                "{}: {} steps, return {:.3}, xi {:.4}, NC {} DAC {} TTC {} EP {:.3} goal {} collided {} off-road {}; log in {}",
                scene.id,
                r.steps.len(),
                r.ego_return,
                r.xi,
                m.nc,
                m.dac,
                m.ttc,
                m.ep,
                m.goal,
                m.collided,
                m.off_road,
                log.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Bench { scenes, envs, threads, control, obs, agents_per_env, steps, repeats, json } => {
            bench(&scenes, envs, threads, control, obs, agents_per_env, steps, repeats, json)
        }
    }
}

/// A scene file path or a generated id `gen/<family>/<seed>`.
fn resolve_scene(s: &str, lenient: bool) -> Result<Arc<Scene>> {
    if let Some(rest) = s.strip_prefix("gen/") {
        let (fam, seed) = rest.split_once('/').context("a generated scene id is gen/<family>/<seed>")?;
        let family = Family::parse(fam).with_context(|| format!("unknown family {fam:?}"))?;
        let seed: u64 = seed.parse().with_context(|| format!("bad seed {seed:?}"))?;
        let file = generate(family, seed, &GenConfig::default());
        return Ok(Arc::new(Scene::compile(&file, s, &file.name)?));
    }
    Ok(Arc::new(Scene::load(Path::new(s), LoadOptions { lenient })?))
}

fn read_perturbation(p: Option<&Path>) -> Result<Option<Perturbation>> {
    let Some(p) = p else { return Ok(None) };
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let z: Perturbation =
        serde_json::from_str(&text).with_context(|| format!("{}: not a valid perturbation", p.display()))?;
    let zmax = tpsp_sim::ZMax::default();
    anyhow::ensure!(z.within(&zmax), "{}: z exceeds z_max {zmax:?} (ARCHITECTURE §3); nothing is clipped", p.display());
    Ok(Some(z))
}

fn check(paths: &[PathBuf], lenient: bool) -> ExitCode {
    if paths.is_empty() {
        eprintln!("error: give at least one scene file");
        return ExitCode::from(2);
    }
    let mut failed = 0;
    for p in paths {
        let opts = LoadOptions { lenient };
        let result = load_scene_file(p, opts).and_then(|raw| {
            let name = p.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
            let scene = Scene::compile(&raw, format!("file:{name}"), &name)?;
            Ok((raw, scene))
        });
        match result {
            Ok((raw, s)) => {
                let all = (0..s.objects.num_objects).filter(|&j| s.controllable(j)).count();
                let sk = s.skipped;
                println!(
                    "ok    {}: {} objects ({} kept; skipped {} unset, {} other), {} roads ({} driveways skipped) -> {} road segments, {} road-edge segments, sdc = object {} (kept index {}), controlled agents: sdc 1, all_vehicles {}",
                    p.display(),
                    raw.objects.len(),
                    s.objects.num_objects,
                    sk.unset_objects,
                    sk.other_objects,
                    raw.roads.len(),
                    sk.driveways,
                    s.map.segments.len(),
                    s.map.edges.len(),
                    s.objects.raw_idx[s.sdc_idx],
                    s.sdc_idx,
                    all
                );
            }
            Err(e) => {
                failed += 1;
                println!("FAIL  {e}");
            }
        }
    }
    println!("{} checked, {} ok, {} failed", paths.len(), paths.len() - failed, failed);
    if failed > 0 { ExitCode::FAILURE } else { ExitCode::SUCCESS }
}

#[allow(clippy::too_many_arguments)]
fn bench(
    scenes: &str,
    envs: usize,
    threads: usize,
    control: ControlArg,
    obs: ObsArg,
    agents_per_env: usize,
    steps: usize,
    repeats: usize,
    json: bool,
) -> Result<ExitCode> {
    let src = SceneSource::parse(scenes)?;
    let control = match control {
        ControlArg::Sdc => Control::Sdc,
        ControlArg::AllVehicles => Control::AllVehicles,
    };
    let obs = match obs {
        ObsArg::Default => ObsLayout::DEFAULT,
        ObsArg::Gpudrive => ObsLayout::GPUDRIVE,
    };
    let agents_per_env = if control == Control::Sdc { 1 } else { agents_per_env };
    if repeats == 0 || steps == 0 {
        bail!("--repeats and --steps must be ≥ 1");
    }
    let mut inits = Vec::new();
    for i in 0..src.len().min(512) {
        inits.push(apply(&src.get(i)?, &Perturbation::ZERO)?);
    }
    let cfg = BenchConfig {
        sim: SimConfig { control, obs, ..Default::default() },
        num_envs: envs,
        agents_per_env,
        threads,
        steps_per_repeat: steps,
        repeats,
    };
    let machine = tpsp_sim::bench::machine();
    eprintln!(
        "bench on {machine}: {} scenes from {scenes}, {envs} envs x {agents_per_env} agent slots, {threads} threads, control {control:?}, obs dim {}, {repeats} repeats x {steps} steps",
        inits.len(),
        obs.dim()
    );
    let rep = tpsp_sim::bench::run(&cfg, &inits, |i, sps| eprintln!("  repeat {i}: {:.0} agent-steps/s", sps))?;
    let med = median(&rep.agent_steps_per_s);
    let total: f64 = rep.phase_s.iter().sum();
    let pages = &rep.heap_pages;
    if json {
        let j = serde_json::json!({
            "machine": machine, "scenes": scenes, "envs": envs, "threads": threads, "control": format!("{control:?}"), "obs_dim": obs.dim(),
            "agent_steps_per_s": rep.agent_steps_per_s, "median_agent_steps_per_s": med,
            "median_env_steps_per_s": median(&rep.env_steps_per_s), "mean_agents_per_env": rep.mean_agents_per_env,
            "episodes": rep.episodes, "mean_episode_len": rep.mean_episode_len,
            "phase_ns_per_agent_step": {"advance": rep.phase_s[0] * 1e9, "events": rep.phase_s[1] * 1e9, "observation": rep.phase_s[2] * 1e9},
            "heap_pages": pages,
        });
        println!("{j}");
    } else {
        println!(
            "median {:.0} agent-steps/s ({:.0} env-steps/s, {:.2} agents/env) over {} repeats on {machine}; min {:.0} max {:.0}; {} episodes ended, mean length {:.1} steps",
            med,
            median(&rep.env_steps_per_s),
            rep.mean_agents_per_env,
            rep.agent_steps_per_s.len(),
            rep.agent_steps_per_s.iter().cloned().fold(f64::INFINITY, f64::min),
            rep.agent_steps_per_s.iter().cloned().fold(0.0, f64::max),
            rep.episodes,
            rep.mean_episode_len
        );
        println!(
            "single-thread split per agent-step: advance {:.0} ns ({:.0}%), events {:.0} ns ({:.0}%), observation {:.0} ns ({:.0}%)",
            rep.phase_s[0] * 1e9,
            100.0 * rep.phase_s[0] / total,
            rep.phase_s[1] * 1e9,
            100.0 * rep.phase_s[1] / total,
            rep.phase_s[2] * 1e9,
            100.0 * rep.phase_s[2] / total
        );
        println!("heap: {pages}");
    }
    Ok(ExitCode::SUCCESS)
}
