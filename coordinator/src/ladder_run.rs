//! The process side of `coordinator ladder` (the rungs and pass lines are in
//! [`crate::ladder`]): each rung is a `coordinator up` child with its own run
//! directory under the ladder's, its output in `<rung>.log`; finished rungs (their
//! `eval/final.json` exists) are judged again without retraining, so an interrupted ladder
//! resumes where it stopped.

use crate::ladder::{Rung, judge, rungs};
use crate::supervisor::sibling_binary;
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The config every rung layers its scenes and budget over.
const VANILLA_CONFIG: &str = include_str!("../../configs/vanilla_ppo.toml");

/// The first real scene file ([`tpsp_sim::source::real_scene_files`]), as an absolute path.
fn real_scene() -> Option<PathBuf> {
    tpsp_sim::source::real_scene_files().into_iter().next().and_then(|p| std::fs::canonicalize(p).ok())
}

/// Run the ladder into `out`; `only` selects rungs by name. Returns whether every rung passed.
pub fn ladder(out: &Path, only: Option<&str>, main_steps: u64, sets: &[String]) -> Result<bool> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let cfg_path = out.join("vanilla_ppo.toml");
    std::fs::write(&cfg_path, VANILLA_CONFIG)?;
    let real = real_scene();
    if real.is_none() {
        eprintln!(
            "ladder: no real scenes in $TPSP_DATA_DIR or ../shared/data/gpudrive_examples; skipping the real single-scene rung"
        );
    }
    let mut all = rungs(real.as_ref().and_then(|p| p.to_str()), main_steps);
    if let Some(names) = only {
        let want: Vec<&str> = names.split(',').map(str::trim).collect();
        for w in &want {
            if !all.iter().any(|r| r.name == *w) {
                let known: Vec<&str> = all.iter().map(|r| r.name.as_str()).collect();
                bail!("unknown rung {w:?} (rungs: {})", known.join(", "));
            }
        }
        all.retain(|r| want.contains(&r.name.as_str()));
    }
    let mut lines = Vec::new();
    let mut passed_all = true;
    for (i, rung) in all.iter().enumerate() {
        let dir = out.join(&rung.name);
        let report_path = dir.join("eval").join("final.json");
        let started = Instant::now();
        if report_path.exists() {
            eprintln!(
                "ladder [{}/{}] {}: already trained; judging {}",
                i + 1,
                all.len(),
                rung.name,
                report_path.display()
            );
        } else {
            eprintln!(
                "ladder [{}/{}] {}: training on {} for {} env steps (log: {})",
                i + 1,
                all.len(),
                rung.name,
                rung.train_scenes,
                rung.env_steps,
                out.join(format!("{}.log", rung.name)).display()
            );
            train(rung, &dir, &cfg_path, sets, &out.join(format!("{}.log", rung.name)))?;
        }
        let text = std::fs::read_to_string(&report_path)
            .with_context(|| format!("rung {}: reading {}", rung.name, report_path.display()))?;
        let report: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("rung {}: parsing {}", rung.name, report_path.display()))?;
        let v = judge(rung, &report);
        passed_all &= v.pass;
        let line = format!(
            "{:<28} {}  budget {:>10} env steps, eval {} ({} ep): {}",
            rung.name,
            if v.pass { "PASS" } else { "FAIL" },
            rung.env_steps,
            rung.eval_scenes,
            rung.eval_episodes,
            v.figures.join(", ")
        );
        println!("{line}  [{:.0} s]", started.elapsed().as_secs_f64());
        lines.push(line);
    }
    let summary = format!("# learning ladder\n\n```\n{}\n```\n", lines.join("\n"));
    std::fs::write(out.join("ladder.md"), summary)?;
    println!(
        "ladder: {}; summary in {}",
        if passed_all { "every rung PASS" } else { "FAILED" },
        out.join("ladder.md").display()
    );
    Ok(passed_all)
}

/// Train one rung with a `coordinator up` child (free port, its own run directory).
fn train(rung: &Rung, dir: &Path, cfg: &Path, sets: &[String], log: &Path) -> Result<()> {
    if dir.exists() {
        // A rung interrupted before its evaluation: start it again.
        std::fs::remove_dir_all(dir).with_context(|| format!("removing the unfinished {}", dir.display()))?;
    }
    let me = sibling_binary("coordinator");
    let mut cmd = std::process::Command::new(&me);
    cmd.arg("up").arg("--config").arg(cfg).arg("--run-dir").arg(dir);
    cmd.args(["--addr", "127.0.0.1:0", "--env-steps", &rung.env_steps.to_string()]);
    for s in [
        format!("run.scenes={}", rung.train_scenes),
        format!("run.eval_scenes={}", rung.eval_scenes),
        format!("run.eval_episodes={}", rung.eval_episodes),
        format!("run.name=ladder-{}", rung.name),
    ] {
        cmd.arg("--set").arg(s);
    }
    for s in sets {
        cmd.arg("--set").arg(s);
    }
    let f = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
    cmd.stdout(f.try_clone()?).stderr(f);
    let status = cmd.status().with_context(|| format!("starting {}", me.display()))?;
    if !status.success() {
        bail!("rung {}: coordinator up failed ({status}); see {}", rung.name, log.display());
    }
    Ok(())
}
