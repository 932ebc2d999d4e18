//! `coordinator experiment`: run the ablation grid's cells as `coordinator up` and
//! `actor bench` processes, then write `summary.md` and `fig3.png` (see
//! [`crate::experiment`]).

use crate::experiment::{self, CellResult, CurvePoint, curve, trailing_mean};
use crate::plot::{Panel, Series, overlay};
use anyhow::{Context, Result, bail};
use std::path::Path;
use std::time::Instant;
use tpsp_proto::config::RunConfig;

/// A config file layered over the built-in defaults, with `--set` overrides.
pub fn load_config(path: &Path, sets: &[String]) -> Result<RunConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(RunConfig::from_layers(&[&text], sets)?)
}

/// For each finished cell that kept its run's `config.toml`, where that config differs from the
/// one the cell would train with now ([`experiment::config_drift`]), one line per key.
fn drifted_cells(cells: &[experiment::Cell], out: &Path, budget: u64, sets: &[String]) -> Result<Vec<String>> {
    let defaults: toml::Table = RunConfig::default().to_toml().parse().context("the built-in config as TOML")?;
    let mut lines = Vec::new();
    for c in cells {
        let recorded = c.dir(out).join("config.toml");
        if !c.finished(out) || !recorded.is_file() {
            continue;
        }
        let mut s = sets.to_vec();
        s.extend([format!("run.seed={}", c.seed), format!("run.env_steps={budget}")]);
        let now: toml::Table = load_config(&c.path, &s)?.to_toml().parse().context("the cell's config as TOML")?;
        let text = std::fs::read_to_string(&recorded).with_context(|| format!("reading {}", recorded.display()))?;
        let then: toml::Table = text.parse().with_context(|| format!("parsing {}", recorded.display()))?;
        let tag = format!("{}-s{}", c.config, c.seed);
        lines.extend(experiment::config_drift(&now, &then, &defaults).into_iter().map(|d| format!("{tag}: {d}")));
    }
    Ok(lines)
}

fn fmt_secs(s: f64) -> String {
    if s >= 3600.0 { format!("{:.1} h", s / 3600.0) } else { format!("{:.0} min", s / 60.0) }
}

pub fn experiment(
    configs: &str,
    seeds: u64,
    env_steps: Option<u64>,
    out: &Path,
    baseline: &str,
    sets: &[String],
    report_only: bool,
) -> Result<()> {
    let cells = experiment::cells(configs, seeds)?;
    // One budget for all.
    let budget = match env_steps {
        Some(n) => n,
        None => {
            let mut b = None;
            for c in &cells {
                let n = load_config(&c.path, sets)?.run.env_steps;
                if b.is_some_and(|x| x != n) {
                    bail!(
                        "the configs' run.env_steps differ ({} has {n}); pass --env-steps for one budget",
                        c.path.display()
                    );
                }
                b = Some(n);
            }
            b.expect("at least one cell")
        }
    };
    let mut order: Vec<String> = Vec::new();
    for c in &cells {
        if !order.contains(&c.config) {
            order.push(c.config.clone());
        }
    }
    std::fs::create_dir_all(out.join("cells")).with_context(|| format!("creating {}", out.display()))?;
    // The run folders (checkpoints, logs, event files) stay out of git; each cell keeps its
    // results beside them.
    std::fs::write(out.join(".gitignore"), "cells/*/run/\n")?;
    let me = std::env::current_exe().context("locating the coordinator binary")?;
    let n = cells.len();
    let done_before = cells.iter().filter(|c| c.finished(out)).count();
    let drift = drifted_cells(&cells, out, budget, sets)?;
    if !drift.is_empty() {
        let list = drift.join("\n  ");
        if !report_only {
            bail!(
                "finished cells in {} were trained with other configs than the ones given now, and the grid would \
                 mix them:\n  {list}\nmove those cells out of {}, or run with the configs and --set they were \
                 trained with",
                out.display(),
                out.join("cells").display()
            );
        }
        eprintln!("experiment: warning: finished cells trained with other configs than the ones given now:\n  {list}");
    }
    if report_only {
        finish(&cells, &order, out, budget, baseline)?;
        println!(
            "experiment: {done_before} of {n} cells finished; summary in {}, Fig. 3 in {}",
            out.join("summary.md").display(),
            out.join("fig3.png").display()
        );
        return Ok(());
    }
    println!(
        "experiment: {} configs × {seeds} seeds = {n} cells at {budget} env steps each, into {} ({done_before} finished already)",
        order.len(),
        out.display()
    );
    // Finished cells that still have their checkpoints but no selected policy yet (cells run
    // before selection existed): select and benchmark now, before training anything.
    for cell in &cells {
        let dir = cell.dir(out);
        if cell.finished(out) && !dir.join("selected/bench.json").is_file() && dir.join("run/checkpoints").is_dir() {
            select_and_bench(&format!("{} seed {}", cell.config, cell.seed), &dir)?;
            write_outputs(&cells, &order, out, budget, baseline)?;
        }
    }
    let mut spent: Vec<f64> = Vec::new();
    for (i, cell) in cells.iter().enumerate() {
        let dir = cell.dir(out);
        let tag = format!("[{}/{n}] {} seed {}", i + 1, cell.config, cell.seed);
        if cell.finished(out) {
            println!("{tag}: finished, skipped");
            continue;
        }
        let left = cells[i..].iter().filter(|c| !c.finished(out)).count();
        let eta = if spent.is_empty() {
            "ETA after the first cell".to_string()
        } else {
            format!("ETA {}", fmt_secs(spent.iter().sum::<f64>() / spent.len() as f64 * left as f64))
        };
        let run = dir.join("run");
        if run.exists() {
            println!("{tag}: an interrupted run is in {}; starting the cell again", run.display());
            std::fs::remove_dir_all(&run).with_context(|| format!("removing {}", run.display()))?;
        }
        std::fs::create_dir_all(&dir)?;
        let cells_left = if left == 1 { "1 cell left".to_string() } else { format!("{left} cells left") };
        println!("{tag}: training ({cells_left}, {eta}); log in {}", dir.join("up.log").display());
        let t0 = Instant::now();
        let log = std::fs::File::create(dir.join("up.log"))?;
        let mut cmd = std::process::Command::new(&me);
        cmd.arg("up").arg("--config").arg(&cell.path).arg("--run-dir").arg(&run);
        cmd.args(["--env-steps", &budget.to_string(), "--no-eval", "--addr", "127.0.0.1:0"]);
        cmd.args(["--set", &format!("run.seed={}", cell.seed), "--set", "perturber.addr=127.0.0.1:0"]);
        for s in sets {
            cmd.args(["--set", s]);
        }
        let status = cmd.stdout(log.try_clone()?).stderr(log).status().context("starting coordinator up")?;
        if !status.success() {
            bail!("{tag}: training failed ({status}); see {}", dir.join("up.log").display());
        }
        // An interrupted `up` (SIGINT, SIGTERM) stops gracefully and exits 0: only a run that
        // reached the budget is a finished cell.
        let trained = trained_env_steps(&run.join("metrics.csv"));
        if trained < budget {
            bail!(
                "{tag}: the run stopped at {trained} of {budget} env steps (interrupted?); the cell is not finished \
                 and starts again the next time (see {})",
                dir.join("up.log").display()
            );
        }
        let latest = std::fs::read_to_string(run.join("checkpoints/latest"))
            .with_context(|| format!("{tag}: no checkpoints/latest in {}", run.display()))?;
        let policy = run.join(format!("checkpoints/policy-v{}.safetensors", latest.trim()));
        let kept = dir.join("policy-final.safetensors");
        std::fs::copy(&policy, &kept).with_context(|| format!("copying {}", policy.display()))?;
        for f in ["metrics.csv", "perturber.csv", "config.toml"] {
            if run.join(f).is_file() {
                std::fs::copy(run.join(f), dir.join(f))?;
            }
        }
        let cfg = load_config(&cell.path, sets)?;
        println!("{tag}: benchmarking v{} ({:.0} s of training)", latest.trim(), t0.elapsed().as_secs_f64());
        crate::up::run_bench(
            &kept,
            &cfg,
            Path::new(tpsp_sim::source::STAGE2_FILE),
            tpsp_sim::source::STAGE_SCENES,
            &dir,
        )?;
        select_and_bench(&tag, &dir)?;
        let secs = t0.elapsed().as_secs_f64();
        std::fs::write(dir.join("cell.json"), format!("{{\"seconds\": {secs:.1}, \"env_steps\": {budget}}}\n"))?;
        spent.push(secs);
        write_outputs(&cells, &order, out, budget, baseline)?;
    }
    finish(&cells, &order, out, budget, baseline)?;
    println!(
        "experiment: summary in {}, Fig. 3 in {}",
        out.join("summary.md").display(),
        out.join("fig3.png").display()
    );
    Ok(())
}

/// The env steps of the last row of a run's `metrics.csv` (0 when it has none).
fn trained_env_steps(metrics: &Path) -> u64 {
    let at = crate::rundir::METRICS_COLUMNS.iter().position(|c| *c == "env_steps");
    crate::rundir::RunDir::read_metrics(metrics)
        .ok()
        .and_then(|rows| rows.iter().rev().find_map(|r| r.get(at?).copied().flatten()))
        .map_or(0, |v| v as u64)
}

/// Select the cell's policy on validation ([`crate::select_run::select`], under the config its
/// run recorded) and benchmark it into `DIR/selected/`.
fn select_and_bench(tag: &str, dir: &Path) -> Result<()> {
    let run = dir.join("run");
    let text = std::fs::read_to_string(run.join("config.toml"))
        .with_context(|| format!("{tag}: reading {}/config.toml", run.display()))?;
    let cfg = RunConfig::from_layers(&[&text], &[])?;
    let Some(v) = crate::select_run::select(&run, &cfg)? else { return Ok(()) };
    let sel = dir.join("selected");
    std::fs::create_dir_all(&sel)?;
    for f in ["select.json", "select.md"] {
        std::fs::copy(run.join("eval").join(f), sel.join(f))?;
    }
    let kept = sel.join("policy-selected.safetensors");
    std::fs::copy(run.join(format!("checkpoints/policy-v{v}.safetensors")), &kept)?;
    println!("{tag}: benchmarking the selected v{v}");
    crate::up::run_bench(&kept, &cfg, Path::new(tpsp_sim::source::STAGE2_FILE), tpsp_sim::source::STAGE_SCENES, &sel)
}

/// The grid's outputs from the finished cells: `summary.md`, `fig3.png` and the scene renders
/// (whose absence is reported, not an error).
fn finish(cells: &[experiment::Cell], order: &[String], out: &Path, budget: u64, baseline: &str) -> Result<()> {
    write_outputs(cells, order, out, budget, baseline)?;
    if let Err(e) = scene_renders(cells, out) {
        println!("experiment: no scene renders: {e:#}");
    }
    Ok(())
}

/// One entry of a run's buffer B (`buffer.jsonl`).
#[derive(serde::Deserialize)]
struct BufferEntry {
    scene_id: String,
    z: serde_json::Value,
    dxi: f64,
    version: u64,
}

/// The paper's Fig. 2 at this scale: the top-Δξ entries of B (one per family, three families)
/// of the first perturbing cell that kept its run, `tpsp` first, each rendered by `actor
/// render` with the checkpoint of π_θ̄ at the time the entry was stored (the latest kept at or
/// before its version) into `OUT/scenes/`, with `OUT/scenes/README.md` listing them.
fn scene_renders(cells: &[experiment::Cell], out: &Path) -> Result<()> {
    let mut with_buffer: Vec<&experiment::Cell> =
        cells.iter().filter(|c| c.dir(out).join("run/buffer.jsonl").is_file()).collect();
    with_buffer.sort_by_key(|c| (c.config != "tpsp", c.seed));
    let Some(cell) = with_buffer.first() else {
        bail!("no finished perturbing cell kept its run directory (run/buffer.jsonl)");
    };
    let run = cell.dir(out).join("run");
    let text = std::fs::read_to_string(run.join("config.toml"))?;
    let cfg = RunConfig::from_layers(&[&text], &[])?;
    let mut entries: Vec<BufferEntry> = Vec::new();
    for (i, line) in std::fs::read_to_string(run.join("buffer.jsonl"))?.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        entries.push(
            serde_json::from_str(line).with_context(|| format!("{}/buffer.jsonl line {}", run.display(), i + 1))?,
        );
    }
    entries.sort_by(|a, b| b.dxi.total_cmp(&a.dxi));
    let mut picked: Vec<&BufferEntry> = Vec::new();
    for e in &entries {
        let family = e.scene_id.split('/').nth(1).unwrap_or("");
        if picked.len() < 3 && !picked.iter().any(|p| p.scene_id.split('/').nth(1) == Some(family)) {
            picked.push(e);
        }
    }
    let kept = crate::select_run::kept_versions(&run.join("checkpoints"))?;
    let dir = out.join("scenes");
    std::fs::create_dir_all(&dir)?;
    let tag = format!("{}-s{}", cell.config, cell.seed);
    let mut md = format!(
        "# Scene renders (Fig. 2)\n\nThe highest-Δξ entries of buffer B of the `{tag}` cell, one per family: the scene \
         as drawn (left) and as perturbed by the stored z (right), each with the greedy rollout of π_θ̄ (the checkpoint \
         kept at or before the policy version the entry was stored at), the objects z perturbs outlined in yellow, the \
         ego in pink. Δξ in B comes from the training's paired rollouts (sampled actions); the caption's from these \
         greedy ones. Drawn by `actor render` (`coordinator experiment` writes them).\n\n\
         | render | scene | Δξ in B | stored at | policy | ξ original | ξ perturbed | Δξ greedy | original | perturbed |\n\
         |---|---|---|---|---|---|---|---|---|---|\n"
    );
    let actor = crate::supervisor::sibling_binary("actor");
    for (k, e) in picked.iter().enumerate() {
        let Some(&v) = kept.iter().rev().find(|&&v| v <= e.version).or(kept.first()) else {
            bail!("no checkpoints in {}", run.join("checkpoints").display());
        };
        let stem = format!("{tag}-top{}-{}", k + 1, e.scene_id.trim_start_matches("gen/").replace('/', "-"));
        let zfile = dir.join(format!("{stem}.z.json"));
        std::fs::write(&zfile, serde_json::to_string_pretty(&e.z)? + "\n")?;
        let png = dir.join(format!("{stem}.png"));
        let note = format!(
            "stored in B at policy v{}: \u{394}\u{3BE} {:+.3} (training rollouts, sampled actions)",
            e.version, e.dxi
        );
        let o = std::process::Command::new(&actor)
            .arg("render")
            .arg("--policy")
            .arg(run.join(format!("checkpoints/policy-v{v}.safetensors")))
            .args(["--scene", &e.scene_id, "--note", &note, "--traffic", cfg.sim.traffic.as_str()])
            .args(["--offroad-ends-episode", if cfg.sim.offroad_ends_episode { "true" } else { "false" }])
            .args(["--max-brake", &cfg.sim.max_brake_mps2.to_string()])
            .arg("--z")
            .arg(&zfile)
            .arg("--out")
            .arg(&png)
            .output()
            .context("starting actor render")?;
        if !o.status.success() {
            bail!("actor render {}: {}", e.scene_id, String::from_utf8_lossy(&o.stderr));
        }
        let s: serde_json::Value = serde_json::from_slice(o.stdout.trim_ascii())
            .with_context(|| format!("actor render's summary: {}", String::from_utf8_lossy(&o.stdout)))?;
        let f = |k: &str| s.get(k).and_then(|x| x.as_f64()).unwrap_or(f64::NAN);
        let t = |k: &str| s.get(k).and_then(|x| x.as_str()).unwrap_or("").to_string();
        md.push_str(&format!(
            "| [{stem}.png]({stem}.png) | {} | {:+.3} | v{} | v{v} | {:.3} | {:.3} | {:+.3} | {} | {} |\n",
            e.scene_id,
            e.dxi,
            e.version,
            f("xi_org"),
            f("xi_per"),
            f("delta_xi"),
            t("outcome_org"),
            t("outcome_per")
        ));
        println!("experiment: rendered {}", png.display());
    }
    std::fs::write(dir.join("README.md"), md)?;
    Ok(())
}

/// The finished cells' results.
fn results(cells: &[experiment::Cell], out: &Path) -> Result<Vec<CellResult>> {
    let mut rs = Vec::new();
    for c in cells {
        let dir = c.dir(out);
        let Ok(text) = std::fs::read_to_string(dir.join("bench.json")) else { continue };
        let bench = serde_json::from_str(&text).with_context(|| format!("{}/bench.json", dir.display()))?;
        let metrics = crate::rundir::RunDir::read_metrics(&dir.join("metrics.csv"))
            .with_context(|| format!("{}/metrics.csv", dir.display()))?;
        let selected = match std::fs::read_to_string(dir.join("selected/bench.json")) {
            Ok(t) => Some(serde_json::from_str(&t).with_context(|| format!("{}/selected/bench.json", dir.display()))?),
            Err(_) => None,
        };
        rs.push(CellResult { cell: c.clone(), bench, selected, metrics });
    }
    Ok(rs)
}

fn write_outputs(cells: &[experiment::Cell], order: &[String], out: &Path, budget: u64, baseline: &str) -> Result<()> {
    let rs = results(cells, out)?;
    if rs.is_empty() {
        return Ok(());
    }
    std::fs::write(out.join("summary.md"), experiment::summary(&rs, order, budget, baseline))?;
    fig3(&rs, order, &out.join("fig3.png"))
}

/// (x, y) points of a drawn line, or (lo, hi) of its band.
type Line = Vec<(f64, f64)>;

/// Mean and min..max over seeds of each seed's smoothed curve, on a common km grid.
fn banded(curves: &[Vec<CurvePoint>], scale: f64) -> Option<(Line, Line)> {
    let smooth: Vec<Vec<CurvePoint>> = curves.iter().filter(|c| !c.is_empty()).map(|c| trailing_mean(c, 10)).collect();
    if smooth.is_empty() {
        return None;
    }
    let km_max = smooth.iter().map(|c| c.last().map_or(0.0, |p| p.1)).fold(f64::INFINITY, f64::min);
    if km_max.is_nan() || km_max <= 0.0 {
        return None;
    }
    let at = |c: &[CurvePoint], km: f64| -> f64 {
        match c.iter().position(|p| p.1 >= km) {
            Some(0) | None => c.first().map_or(f64::NAN, |p| p.2),
            Some(i) => {
                let (a, b) = (c[i - 1], c[i]);
                let f = if b.1 > a.1 { (km - a.1) / (b.1 - a.1) } else { 1.0 };
                a.2 + f * (b.2 - a.2)
            }
        }
    };
    let (mut mean, mut band) = (Vec::new(), Vec::new());
    for g in 0..=60 {
        let km = km_max * g as f64 / 60.0;
        let v: Vec<f64> = smooth.iter().map(|c| scale * at(c, km)).collect();
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let (lo, hi) = v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
        mean.push((km, m));
        band.push((lo, hi));
    }
    Some((mean, band))
}

/// The paper's Fig. 3 at this scale: collision and off-road reward per training episode and
/// the at-fault collision rate against km driven; a line per config (mean over seeds) with a
/// min..max band.
fn fig3(rs: &[CellResult], order: &[String], file: &Path) -> Result<()> {
    let collision = tpsp_sim::config::RewardConfig::default().collision as f64;
    let off_road = tpsp_sim::config::RewardConfig::default().off_road as f64;
    let panels: Vec<Panel> = [
        ("collision reward per episode", "collision_rate", collision),
        ("off-road reward per episode", "off_road_rate", off_road),
        ("at-fault collision rate (%)", "collision_at_fault", 100.0),
    ]
    .iter()
    .map(|(title, column, scale)| Panel {
        title: title.to_string(),
        x_label: "km driven (training)".into(),
        series: order
            .iter()
            .filter_map(|name| {
                let curves: Vec<Vec<CurvePoint>> =
                    rs.iter().filter(|r| &r.cell.config == name).map(|r| curve(&r.metrics, column)).collect();
                let (points, band) = banded(&curves, *scale)?;
                Some(Series { name: format!("{name} ({} seeds)", curves.len()), points, band: Some(band) })
            })
            .collect(),
    })
    .collect();
    overlay(&panels, file)
}
