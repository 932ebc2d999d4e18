//! `coordinator experiment`: run the ablation grid's cells as `coordinator up` and
//! `actor bench` processes, then write `summary.md` and `fig3.png` (see
//! [`tpsp_coordinator::experiment`]).

use anyhow::{Context, Result, bail};
use std::path::Path;
use std::time::Instant;
use tpsp_coordinator::experiment::{self, CellResult, CurvePoint, curve, trailing_mean};
use tpsp_coordinator::plot::{Panel, Series, overlay};
use tpsp_proto::config::RunConfig;

/// A config file layered over the built-in defaults, with `--set` overrides.
pub fn load_config(path: &Path, sets: &[String]) -> Result<RunConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(RunConfig::from_layers(&[&text], sets)?)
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
    let done_before = cells.iter().filter(|c| c.dir(out).join("bench.json").is_file()).count();
    if report_only {
        write_outputs(&cells, &order, out, budget, baseline)?;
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
    let mut spent: Vec<f64> = Vec::new();
    for (i, cell) in cells.iter().enumerate() {
        let dir = cell.dir(out);
        let tag = format!("[{}/{n}] {} seed {}", i + 1, cell.config, cell.seed);
        if dir.join("bench.json").is_file() {
            println!("{tag}: finished, skipped");
            continue;
        }
        let left = cells[i..].iter().filter(|c| !c.dir(out).join("bench.json").is_file()).count();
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
        println!("{tag}: training ({left} cells left, {eta}); log in {}", dir.join("up.log").display());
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
        crate::run_bench(&kept, &cfg, Path::new(tpsp_sim::source::STAGE2_FILE), tpsp_sim::source::STAGE_SCENES, &dir)?;
        let secs = t0.elapsed().as_secs_f64();
        std::fs::write(dir.join("cell.json"), format!("{{\"seconds\": {secs:.1}, \"env_steps\": {budget}}}\n"))?;
        spent.push(secs);
        write_outputs(&cells, &order, out, budget, baseline)?;
    }
    write_outputs(&cells, &order, out, budget, baseline)?;
    println!(
        "experiment: summary in {}, Fig. 3 in {}",
        out.join("summary.md").display(),
        out.join("fig3.png").display()
    );
    Ok(())
}

/// The finished cells' results.
fn results(cells: &[experiment::Cell], out: &Path) -> Result<Vec<CellResult>> {
    let mut rs = Vec::new();
    for c in cells {
        let dir = c.dir(out);
        let Ok(text) = std::fs::read_to_string(dir.join("bench.json")) else { continue };
        let bench = serde_json::from_str(&text).with_context(|| format!("{}/bench.json", dir.display()))?;
        let metrics = tpsp_coordinator::rundir::RunDir::read_metrics(&dir.join("metrics.csv"))
            .with_context(|| format!("{}/metrics.csv", dir.display()))?;
        rs.push(CellResult { cell: c.clone(), bench, metrics });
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
