//! The selection step of `coordinator up` and `coordinator select`: validate some of a run's
//! checkpoints with `actor eval` and name the selected one (the rule is in
//! [`crate::select`]). Resumable: a candidate whose validation report is already in
//! `eval/select/` with the same scenes and episode count is not evaluated again.

use crate::select::{self, Candidate, EvalJson, Selection};
use anyhow::{Context, Result, bail};
use std::path::Path;
use std::time::Instant;
use tpsp_proto::config::RunConfig;

/// The policy versions kept in `dir` (`policy-vN.safetensors`).
pub(crate) fn kept_versions(dir: &Path) -> Result<Vec<u64>> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let name = e?.file_name();
        let name = name.to_string_lossy();
        if let Some(n) = name.strip_prefix("policy-v").and_then(|s| s.strip_suffix(".safetensors"))
            && let Ok(n) = n.parse::<u64>()
        {
            v.push(n);
        }
    }
    v.sort_unstable();
    Ok(v)
}

/// A validation report that can be reused: it parses, and it covers these scenes and episodes.
fn reusable(file: &Path, scenes: &str, episodes: u32) -> Option<EvalJson> {
    let text = std::fs::read_to_string(file).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    if v.get("scenes")?.as_str()? != scenes || v.get("actions")?.as_str()? != "greedy" {
        return None;
    }
    let r: EvalJson = serde_json::from_value(v).ok()?;
    (r.per_episode.len() == episodes as usize).then_some(r)
}

/// Validate the run's candidate checkpoints and record the selected one in
/// `eval/select.json`, `eval/select.md` and `checkpoints/selected`. `Ok(None)` when selection
/// is off (`run.select_episodes = 0`).
pub fn select(root: &Path, cfg: &RunConfig) -> Result<Option<u64>> {
    let r = &cfg.run;
    if r.select_episodes == 0 {
        eprintln!("coordinator: checkpoint selection is off (run.select_episodes = 0)");
        return Ok(None);
    }
    let ckpt = root.join("checkpoints");
    let cands = select::candidates(&kept_versions(&ckpt)?, r.select_candidates);
    let (Some(first), Some(last)) = (cands.first(), cands.last()) else {
        bail!("no policy checkpoints in {}, so there is nothing to select from", ckpt.display());
    };
    let dir = root.join("eval").join("select");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    eprintln!(
        "coordinator: selecting the policy: {} checkpoints (v{first}..v{last}) on the validation scenes {} ({} greedy episodes each)",
        cands.len(),
        r.select_scenes,
        r.select_episodes
    );
    let t0 = Instant::now();
    let sim = crate::up::EvalSim::of(cfg);
    let mut done: Vec<Candidate> = Vec::new();
    for (i, &v) in cands.iter().enumerate() {
        let file = dir.join(format!("v{v}.json"));
        let report = match reusable(&file, &r.select_scenes, r.select_episodes) {
            Some(rep) => rep,
            None => {
                let policy = ckpt.join(format!("policy-v{v}.safetensors"));
                crate::up::run_eval(&policy, &r.select_scenes, r.select_episodes as usize, &file, None, &sim, true)?;
                reusable(&file, &r.select_scenes, r.select_episodes)
                    .with_context(|| format!("{} does not hold the validation it was asked for", file.display()))?
            }
        };
        let c = Candidate::of(&report);
        eprintln!(
            "coordinator:   [{}/{}] v{v}: clean {:.1}%  (goal {:.1}, NC {:.1}, TTC {:.1}, collision {:.1}, off-road {:.1})",
            i + 1,
            cands.len(),
            c.clean,
            c.goal,
            c.nc,
            c.ttc,
            c.collision,
            c.off_road
        );
        done.push(c);
    }
    let best = select::pick(&done).expect("at least one candidate").clone();
    let s = Selection {
        scenes: r.select_scenes.clone(),
        episodes: r.select_episodes,
        rule: select::RULE.into(),
        candidates: done,
        selected: best.version,
    };
    let eval = root.join("eval");
    std::fs::write(eval.join("select.json"), serde_json::to_string_pretty(&s)? + "\n")?;
    std::fs::write(eval.join("select.md"), select::table(&s))?;
    std::fs::write(ckpt.join("selected"), format!("{}\n", best.version))?;
    eprintln!(
        "coordinator: selected v{} ({:.1}% clean validation episodes; the final v{last} had {:.1}%) in {:.0} s; table in {}",
        best.version,
        best.clean,
        s.candidates.last().map_or(f64::NAN, |c| c.clean),
        t0.elapsed().as_secs_f64(),
        eval.join("select.md").display()
    );
    Ok(Some(best.version))
}

/// `coordinator select --run-dir DIR`: selection on a finished run, under its own config.
pub fn select_cmd(root: &Path, sets: &[String]) -> Result<()> {
    let text = std::fs::read_to_string(root.join("config.toml"))
        .with_context(|| format!("reading {}/config.toml (is it a run directory?)", root.display()))?;
    let cfg = RunConfig::from_layers(&[&text], sets)?;
    let v = select(root, &cfg)?;
    if let Some(v) = v {
        print!("{}", std::fs::read_to_string(root.join("eval/select.md"))?);
        println!("\nselected: {}", root.join(format!("checkpoints/policy-v{v}.safetensors")).display());
    }
    Ok(())
}
