//! `coordinator ladder`: the learning ladder (issue #15). Each rung trains vanilla PPO on the
//! embedded method settings (`configs/vanilla_ppo.toml` over the built-in defaults) on a small
//! scene set with a stated env-step budget, evaluates the final policy greedily, and checks a
//! pass line. A rung that fails points at a bug in reward, episode or learning semantics, not
//! at "needs more steps": the budgets are generous for what each rung asks.
//!
//! The rungs, easiest first:
//! - one scene of each generated family, and one real scene: greedy 100% goal and no
//!   collision on that scene, within 1M env steps;
//! - 64 training scenes: ≥ 95% greedy goal on those same scenes;
//! - held-out: the main job's budget, judged on ≥ 500 held-out generated episodes against the
//!   main job's targets (NC ≥ 97, DAC ≥ 97, TTC ≥ 90, goal ≥ 80%, off-road ≤ 3%).
//!
//! This module holds the rung table and the pass lines; `main.rs` runs the processes.

use serde_json::Value;

/// One threshold of a pass line, on a field of the evaluation JSON (`actor eval --out`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Bound {
    AtLeast(&'static str, f64),
    AtMost(&'static str, f64),
}

impl Bound {
    fn field(&self) -> &'static str {
        match self {
            Bound::AtLeast(f, _) | Bound::AtMost(f, _) => f,
        }
    }

    /// Whether `v` meets the bound.
    pub fn holds(&self, v: f64) -> bool {
        match *self {
            Bound::AtLeast(_, t) => v >= t,
            Bound::AtMost(_, t) => v <= t,
        }
    }
}

impl std::fmt::Display for Bound {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Bound::AtLeast(n, t) => write!(f, "{n} ≥ {t}"),
            Bound::AtMost(n, t) => write!(f, "{n} ≤ {t}"),
        }
    }
}

/// A rung: what to train on, for how long, what to evaluate on and what must hold.
#[derive(Clone, Debug, PartialEq)]
pub struct Rung {
    pub name: String,
    /// `run.scenes` of the training run.
    pub train_scenes: String,
    /// Scenes and episodes of the greedy evaluation.
    pub eval_scenes: String,
    pub eval_episodes: u32,
    /// Env-step budget.
    pub env_steps: u64,
    pub pass: Vec<Bound>,
}

/// The main job's targets (issue #15, ARCHITECTURE §10).
pub const MAIN_TARGETS: &[Bound] = &[
    Bound::AtLeast("nc", 97.0),
    Bound::AtLeast("dac", 97.0),
    Bound::AtLeast("ttc", 90.0),
    Bound::AtLeast("goal", 80.0),
    Bound::AtMost("off_road", 3.0),
];

/// Budget of a single-scene rung.
pub const SINGLE_SCENE_STEPS: u64 = 1_000_000;
/// Budget of the 64-scene rung.
pub const SMALL_SET_STEPS: u64 = 5_000_000;

/// The rungs. `real_scene` is one real scene file for the real single-scene rung (skipped
/// when `None`); `main_steps` is the main job's budget for the held-out rung.
pub fn rungs(real_scene: Option<&str>, main_steps: u64) -> Vec<Rung> {
    let single = |name: &str, scenes: String| Rung {
        name: name.to_string(),
        train_scenes: scenes.clone(),
        eval_scenes: scenes,
        eval_episodes: 1,
        env_steps: SINGLE_SCENE_STEPS,
        pass: vec![Bound::AtLeast("goal", 100.0), Bound::AtMost("collision", 0.0)],
    };
    let mut v: Vec<Rung> = tpsp_sim::generate::Family::ALL
        .iter()
        .map(|f| single(&format!("single-{}", f.as_str()), format!("gen:{}@3..4", f.as_str())))
        .collect();
    if let Some(path) = real_scene {
        v.push(single("single-real", format!("dir:{path}")));
    }
    v.push(Rung {
        name: "train-64".into(),
        train_scenes: "gen:*@0..64".into(),
        eval_scenes: "gen:*@0..64".into(),
        eval_episodes: 64,
        env_steps: SMALL_SET_STEPS,
        pass: vec![Bound::AtLeast("goal", 95.0)],
    });
    v.push(Rung {
        name: "held-out".into(),
        train_scenes: "gen:*@0..10000".into(),
        eval_scenes: "gen:*@100000..100500".into(),
        eval_episodes: 500,
        env_steps: main_steps,
        pass: MAIN_TARGETS.to_vec(),
    });
    v
}

/// The verdict of one rung on its evaluation report.
#[derive(Clone, Debug, PartialEq)]
pub struct Verdict {
    pub pass: bool,
    /// `field value (bound ✓/✗)` for every bound.
    pub figures: Vec<String>,
}

/// Check `rung`'s pass line against an evaluation report (the JSON of `actor eval --out`).
pub fn judge(rung: &Rung, report: &Value) -> Verdict {
    let mut pass = true;
    let mut figures = Vec::new();
    for b in &rung.pass {
        match report.get(b.field()).and_then(Value::as_f64) {
            Some(v) => {
                let ok = b.holds(v);
                pass &= ok;
                figures.push(format!("{} {v:.1} ({b} {})", b.field(), if ok { "ok" } else { "FAILED" }));
            }
            None => {
                pass = false;
                figures.push(format!("{}: missing from the report", b.field()));
            }
        }
    }
    Verdict { pass, figures }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn judge_checks_every_bound() {
        let r = rungs(None, 1).pop().unwrap();
        let good = serde_json::json!({"nc": 97.0, "dac": 99.0, "ttc": 90.0, "goal": 80.0, "off_road": 3.0});
        assert!(judge(&r, &good).pass, "bounds are inclusive");
        let bad = serde_json::json!({"nc": 97.0, "dac": 99.0, "ttc": 89.9, "goal": 80.0, "off_road": 3.0});
        let v = judge(&r, &bad);
        assert!(!v.pass);
        assert_eq!(v.figures.iter().filter(|f| f.contains("FAILED")).count(), 1, "{:?}", v.figures);
        let missing = serde_json::json!({"nc": 100.0});
        assert!(!judge(&r, &missing).pass);
    }

    #[test]
    fn the_rungs_state_budgets_and_pass_lines() {
        let rs = rungs(Some("/data/x.json"), 20_000_000);
        assert_eq!(rs.len(), 8);
        assert!(rs[..6].iter().all(|r| r.env_steps == SINGLE_SCENE_STEPS && r.eval_episodes == 1));
        assert_eq!(rs[5].train_scenes, "dir:/data/x.json");
        assert_eq!(rs[7].env_steps, 20_000_000);
        assert!(rs[7].eval_episodes >= 500);
        assert_eq!(rungs(None, 1).len(), 7);
    }
}
