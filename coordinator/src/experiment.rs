//! `coordinator experiment`: the ablation grid (issue #16). Each cell is one config at one
//! seed: a `coordinator up` run at the grid's budget, then the two-stage benchmark of its final
//! policy. A cell whose `bench.json` exists is finished and skipped, so an interrupted grid
//! goes on where it stopped. This module holds the pure parts: the cell list, the statistics
//! over seeds, the steps-to-reach computation and `summary.md`.

use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One cell of the grid.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Cell {
    /// The config's name (`vanilla_ppo`, or a path's file stem).
    pub config: String,
    /// The config file.
    pub path: PathBuf,
    pub seed: u64,
}

impl Cell {
    /// `OUT/cells/<config>-s<seed>`.
    pub fn dir(&self, out: &Path) -> PathBuf {
        out.join("cells").join(format!("{}-s{}", self.config, self.seed))
    }

    /// The cell is finished: its benchmark (`bench.json`) is written.
    pub fn finished(&self, out: &Path) -> bool {
        self.dir(out).join("bench.json").is_file()
    }
}

/// The cells of `configs` (names in `configs/` or paths) × seeds 1..=`seeds`, seed-major: every
/// config at seed 1 first, so an interrupted grid already compares them all.
pub fn cells(configs: &str, seeds: u64) -> anyhow::Result<Vec<Cell>> {
    anyhow::ensure!(seeds >= 1, "--seeds must be ≥ 1");
    let mut named = Vec::new();
    for c in configs.split(',').map(str::trim).filter(|c| !c.is_empty()) {
        let path = if c.ends_with(".toml") { PathBuf::from(c) } else { PathBuf::from(format!("configs/{c}.toml")) };
        anyhow::ensure!(path.is_file(), "config {c:?}: {} is not a file", path.display());
        let config = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| c.to_string());
        named.push((config, path));
    }
    anyhow::ensure!(!named.is_empty(), "--configs names no config");
    Ok((1..=seeds)
        .flat_map(|seed| {
            named.iter().map(move |(config, path)| Cell { config: config.clone(), path: path.clone(), seed })
        })
        .collect())
}

/// Two-sided 97.5% quantiles of Student's t for 1..=30 degrees of freedom.
const T975: [f64; 30] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131, 2.120,
    2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
];

/// Mean over seeds and the half-width of its 95% t-interval (None for a single seed).
pub fn seed_interval(v: &[f64]) -> (f64, Option<f64>) {
    let n = v.len();
    if n == 0 {
        return (f64::NAN, None);
    }
    let mean = v.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return (mean, None);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let t = T975[(n - 2).min(T975.len() - 1)];
    (mean, Some(t * (var / n as f64).sqrt()))
}

/// "m ± h" (or "m" for one seed).
pub fn fmt_pm(v: &[f64]) -> String {
    fmt_pm_digits(v, 1)
}

/// One point of a training curve: env steps, km driven, value.
pub type CurvePoint = (f64, f64, f64);

/// A column of `metrics.csv` as (env steps, km, value) points.
pub fn curve(rows: &[Vec<Option<f64>>], column: &str) -> Vec<CurvePoint> {
    let at = |n: &str| crate::rundir::METRICS_COLUMNS.iter().position(|c| *c == n);
    let (Some(s), Some(k), Some(c)) = (at("env_steps"), at("km"), at(column)) else { return Vec::new() };
    rows.iter()
        .filter_map(|r| {
            Some((r.get(s).copied().flatten()?, r.get(k).copied().flatten()?, r.get(c).copied().flatten()?))
        })
        .collect()
}

/// Trailing means of `window` points (fewer at the start).
pub fn trailing_mean(pts: &[CurvePoint], window: usize) -> Vec<CurvePoint> {
    let w = window.max(1);
    (0..pts.len())
        .map(|i| {
            let lo = (i + 1).saturating_sub(w);
            let m = pts[lo..=i].iter().map(|p| p.2).sum::<f64>() / (i + 1 - lo) as f64;
            (pts[i].0, pts[i].1, m)
        })
        .collect()
}

/// The mean of the last `frac` of a curve's values (at least one point).
pub fn final_value(pts: &[CurvePoint], frac: f64) -> Option<f64> {
    if pts.is_empty() {
        return None;
    }
    let n = ((pts.len() as f64 * frac).ceil() as usize).clamp(1, pts.len());
    Some(pts[pts.len() - n..].iter().map(|p| p.2).sum::<f64>() / n as f64)
}

/// The env steps and km at which the trailing mean (over `window` points) of a curve first
/// falls to `target` or below, after the first `window` points (so that one lucky early point
/// does not count).
pub fn steps_to_reach(pts: &[CurvePoint], target: f64, window: usize) -> Option<(f64, f64)> {
    trailing_mean(pts, window).into_iter().skip(window.saturating_sub(1)).find(|p| p.2 <= target).map(|p| (p.0, p.1))
}

/// The means of a curve's values over its first, middle and last third of points (`None` for
/// fewer than 3 points).
pub fn thirds(pts: &[CurvePoint]) -> Option<[f64; 3]> {
    let n = pts.len();
    if n < 3 {
        return None;
    }
    let mean = |a: usize, b: usize| pts[a..b].iter().map(|p| p.2).sum::<f64>() / (b - a) as f64;
    Some([mean(0, n / 3), mean(n / 3, 2 * n / 3), mean(2 * n / 3, n)])
}

/// "m ± h" with `digits` decimals (or "m" for one seed).
fn fmt_pm_digits(v: &[f64], digits: usize) -> String {
    match seed_interval(v) {
        (m, _) if m.is_nan() => "—".into(),
        (m, Some(h)) => format!("{m:.digits$} ± {h:.digits$}"),
        (m, None) => format!("{m:.digits$}"),
    }
}

/// The "G_φ and B over training" table: for each config that perturbs (its cells report
/// Δξ), the mean Δξ per batch over each third of the run, ξ of the perturbed rollouts over
/// the last third, and |B| and p_B at the end, each a mean over seeds.
fn perturbation_table(by: &BTreeMap<&str, Vec<&CellResult>>, order: &[String]) -> Option<String> {
    let mut s = String::from(
        "| config | seeds | Δξ, first third | Δξ, middle third | Δξ, last third | ξ perturbed, last third | size of B at the end | p_B at the end |\n|---|---|---|---|---|---|---|---|\n",
    );
    let mut any = false;
    for name in order {
        let Some(rs) = by.get(name.as_str()) else { continue };
        let parts: Vec<[f64; 3]> = rs.iter().filter_map(|r| thirds(&curve(&r.metrics, "delta_xi"))).collect();
        if parts.is_empty() {
            continue;
        }
        any = true;
        let third = |i: usize| parts.iter().map(|p| p[i]).collect::<Vec<f64>>();
        let last = |column: &str| -> Vec<f64> {
            rs.iter().filter_map(|r| curve(&r.metrics, column).last().map(|p| p.2)).collect()
        };
        let xi_last: Vec<f64> = rs.iter().filter_map(|r| thirds(&curve(&r.metrics, "xi_per")).map(|t| t[2])).collect();
        s.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} |\n",
            parts.len(),
            fmt_pm_digits(&third(0), 4),
            fmt_pm_digits(&third(1), 4),
            fmt_pm_digits(&third(2), 4),
            fmt_pm_digits(&xi_last, 3),
            fmt_pm_digits(&last("buffer_size"), 0),
            fmt_pm_digits(&last("p_buffer"), 2),
        ));
    }
    any.then_some(s)
}

/// Points of the grid's rate curves: the training at-fault collision, collision and off-road
/// rates, and the learning-curve columns drawn in Fig. 3.
pub const TARGET_COLUMN: &str = "collision_at_fault";
pub const TARGET_WINDOW: usize = 10;
pub const FINAL_FRACTION: f64 = 0.1;

/// What one finished cell holds: the bench report of its final policy, that of its
/// validation-selected policy where it has one, and its training curve.
#[derive(Debug)]
pub struct CellResult {
    pub cell: Cell,
    pub bench: Value,
    pub selected: Option<Value>,
    pub metrics: Vec<Vec<Option<f64>>>,
}

/// The benchmark columns of the summary's tables, in order.
const COLUMNS: [(&str, &str); 12] = [
    ("stage1", "nc"),
    ("stage1", "dac"),
    ("stage1", "ttc"),
    ("stage1", "ep"),
    ("stage2", "nc"),
    ("stage2", "dac"),
    ("stage2", "ttc"),
    ("stage2", "ep"),
    ("stage1", "goal"),
    ("stage2", "goal"),
    ("stage1", "collision_at_fault"),
    ("stage2", "collision_at_fault"),
];

const TABLE_HEAD: &str = "| config | seeds | S1 NC | S1 DAC | S1 TTC | S1 EP | S2 NC | S2 DAC | S2 TTC | S2 EP | S1 goal | S2 goal | S1 at-fault coll. | S2 at-fault coll. |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";

/// One table row per config that has benches: the mean ± t-interval over the benches `pick`
/// returns, one column per (stage, key) of `columns`, under `head`; `None` without a row.
fn bench_table(
    by: &BTreeMap<&str, Vec<&CellResult>>,
    order: &[String],
    head: &str,
    columns: &[(&str, &str)],
    pick: fn(&CellResult) -> Option<&Value>,
) -> Option<String> {
    let mut s = String::from(head);
    let mut rows = 0;
    for name in order {
        let Some(rs) = by.get(name.as_str()) else { continue };
        let benches: Vec<&Value> = rs.iter().filter_map(|r| pick(r)).collect();
        if benches.is_empty() {
            continue;
        }
        rows += 1;
        let mut line = format!("| {name} | {} |", benches.len());
        for (stage, key) in columns {
            let v: Vec<f64> = benches.iter().filter_map(|b| stage_value(b, stage, key)).collect();
            line.push_str(&format!(" {} |", fmt_pm(&v)));
        }
        s.push_str(&line);
        s.push('\n');
    }
    (rows > 0).then_some(s)
}

/// The columns of "stage 2 taken apart" (`actor bench`'s object-only and ego-only runs of the
/// stage-2 set).
const PART_COLUMNS: [(&str, &str); 7] = [
    ("stage2", "nc"),
    ("stage2_objects", "nc"),
    ("stage2_objects", "ttc"),
    ("stage2_objects", "collision_at_fault"),
    ("stage2_ego", "nc"),
    ("stage2_ego", "dac"),
    ("stage2_ego", "off_road"),
];

const PART_HEAD: &str = "| config | seeds | S2 NC | objects only: NC | TTC | at-fault coll. | ego only: NC | DAC | off-road |\n|---|---|---|---|---|---|---|---|---|\n";

/// Stage 2 in its two parts, one row per config whose final benches have them (benches
/// written before `actor bench` ran the parts have none), or `None`.
fn parts_table(by: &BTreeMap<&str, Vec<&CellResult>>, order: &[String]) -> Option<String> {
    bench_table(by, order, PART_HEAD, &PART_COLUMNS, |r| Some(&r.bench).filter(|b| b.get("stage2_objects").is_some()))
}

fn stage_value(bench: &Value, stage: &str, key: &str) -> Option<f64> {
    bench.get(stage)?.get("report")?.get(key)?.as_f64()
}

/// `summary.md` of the finished cells (`order` lists the configs in the grid's order).
pub fn summary(results: &[CellResult], order: &[String], env_steps: u64, baseline: &str) -> String {
    let mut by: BTreeMap<&str, Vec<&CellResult>> = BTreeMap::new();
    for r in results {
        by.entry(r.cell.config.as_str()).or_default().push(r);
    }
    let mut s = format!(
        "# Ablation grid\n\nEvery cell: {env_steps} env steps, then `coordinator bench` on its final policy (stage 1: held-out \
         generated scenes, greedy, one episode each; stage 2: the same scenes with the frozen hard perturbations of the \
         stage-2 set). Each entry is the mean over seeds ± the half-width of a 95% t-interval over seeds (a bare number: \
         one seed).\n\n"
    );
    let hashes: Vec<&str> = results.iter().filter_map(|r| r.bench.get("stage2_hash")?.as_str()).collect();
    if let Some(h) = hashes.first() {
        let same = hashes.iter().all(|x| x == h);
        s.push_str(&format!("Stage-2 set: {h}{}.\n\n", if same { "" } else { " (NOT the same in every cell)" }));
    }
    s.push_str(&bench_table(&by, order, TABLE_HEAD, &COLUMNS, |r| Some(&r.bench)).unwrap_or_default());
    if let Some(t) = parts_table(&by, order) {
        s.push_str(
            "\n## Stage 2 taken apart\n\nThe final policies on the stage-2 set with each z's object part only (the \
             objects' δv, δt; the ego as logged) and with its ego part only (δs, δd, δψ, δv; no object perturbed). A \
             stage-2 episode ends when the ego leaves the road, so under the full z an ego sent off the road early never \
             meets the objects: the parts say where the failures come from.\n\n",
        );
        s.push_str(&t);
    }
    let col = |rs: &[&CellResult], stage: &str, key: &str| -> Vec<f64> {
        rs.iter().filter_map(|r| stage_value(&r.bench, stage, key)).collect()
    };
    if results.iter().any(|r| r.selected.is_some()) {
        let versions: Vec<String> = results
            .iter()
            .filter_map(|r| {
                let sel = r.selected.as_ref()?.get("policy_version")?.as_u64()?;
                let fin = r.bench.get("policy_version")?.as_u64()?;
                Some(format!("{}-s{} v{sel} of v{fin}", r.cell.config, r.cell.seed))
            })
            .collect();
        s.push_str(&format!(
            "\n## The validation-selected policies\n\nThe same benchmark of each cell's selected policy: the checkpoint with the \
             most clean episodes (goal, no collision, never off-road, TTC passed) on validation scenes disjoint from the \
             benchmark's (`coordinator select`, `run.select_scenes`). Only cells whose checkpoints were kept have one: \
             {}.\n\n",
            versions.join(", ")
        ));
        s.push_str(&bench_table(&by, order, TABLE_HEAD, &COLUMNS, |r| r.selected.as_ref()).unwrap_or_default());
    }
    // Steps and km to reach the baseline's final training at-fault collision rate.
    let finals: Vec<f64> = by
        .get(baseline)
        .map(|rs| rs.iter().filter_map(|r| final_value(&curve(&r.metrics, TARGET_COLUMN), FINAL_FRACTION)).collect())
        .unwrap_or_default();
    if let (m, _) = seed_interval(&finals)
        && !m.is_nan()
    {
        s.push_str(&format!(
            "\n## Interactions to reach {baseline}'s final at-fault collision rate\n\nTarget: {:.2}% of training \
             episodes, the mean over {baseline}'s seeds of its training at-fault collision rate over the last {:.0}% of \
             its policy versions. A seed reaches it at the first version whose trailing mean over {TARGET_WINDOW} \
             versions is at or below it (training episodes, stage-1 scenes and, for the perturbing methods, their \
             perturbed scenes).\n\n| config | reached (seeds) | env steps (mean of those reached) | km |\n|---|---|---|---|\n",
            100.0 * m,
            100.0 * FINAL_FRACTION
        ));
        for name in order {
            let Some(rs) = by.get(name.as_str()) else { continue };
            let hits: Vec<(f64, f64)> =
                rs.iter().filter_map(|r| steps_to_reach(&curve(&r.metrics, TARGET_COLUMN), m, TARGET_WINDOW)).collect();
            let (steps, km) = if hits.is_empty() {
                ("not reached".to_string(), "—".to_string())
            } else {
                let n = hits.len() as f64;
                (
                    format!("{:.2}M", hits.iter().map(|h| h.0).sum::<f64>() / n / 1e6),
                    format!("{:.0}", hits.iter().map(|h| h.1).sum::<f64>() / n),
                )
            };
            s.push_str(&format!("| {name} | {}/{} | {steps} | {km} |\n", hits.len(), rs.len()));
        }
    }
    if let Some(t) = perturbation_table(&by, order) {
        s.push_str(
            "\n## G_φ and buffer B over training\n\nFrom each cell's `metrics.csv`: the mean Δξ = ξ(perturbed) − ξ(original) \
             of G_φ's paired batches over the first, middle and last third of the run (the signal G_φ is trained on; \
             > 0 means its perturbations raise the threat of π_θ̄'s rollouts), ξ of the perturbed rollouts over the last \
             third, and the buffer's size and sampling share at the end. Mean over seeds ± 95% t-interval.\n\n",
        );
        s.push_str(&t);
    }
    // The ordering found, by stage-2 NC.
    let mut nc2: Vec<(String, f64, Option<f64>)> = order
        .iter()
        .filter_map(|n| {
            let rs = by.get(n.as_str())?;
            let (m, h) = seed_interval(&col(rs, "stage2", "nc"));
            (!m.is_nan()).then(|| (n.clone(), m, h))
        })
        .collect();
    nc2.sort_by(|a, b| b.1.total_cmp(&a.1));
    // One config has nothing to be ordered against.
    if nc2.len() > 1 {
        let overlap = nc2.windows(2).any(|w| match (w[0].2, w[1].2) {
            (Some(a), Some(b)) => w[0].1 - a <= w[1].1 + b,
            _ => true,
        });
        let order_txt: Vec<String> = nc2.iter().map(|(n, m, _)| format!("{n} ({m:.1})")).collect();
        s.push_str(&format!(
            "\n**Ordering found, by stage-2 NC:** {}{}.\n",
            order_txt.join(" > "),
            if overlap {
                "; the intervals of neighbours overlap (or one seed only), so this order is not established"
            } else {
                "; no two neighbours' intervals overlap"
            }
        ));
    }
    s
}

/// Config keys that say where a run listened, not how it learned: [`config_drift`] skips them
/// (a key, or every key under a section).
const NOT_LEARNING: &[&str] = &["coordinator", "perturber.addr", "learner.relay_addr"];

/// `t`'s leaves under dotted keys (`sim.reward.ttc_first`); arrays are leaves.
fn leaves(t: &toml::Table) -> BTreeMap<String, toml::Value> {
    fn walk(prefix: &str, t: &toml::Table, out: &mut BTreeMap<String, toml::Value>) {
        for (k, v) in t {
            let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
            match v {
                toml::Value::Table(sub) => walk(&key, sub, out),
                v => {
                    out.insert(key, v.clone());
                }
            }
        }
    }
    let mut out = BTreeMap::new();
    walk("", t, &mut out);
    out
}

/// Where a finished cell's recorded config (its run's `config.toml`) differs from the config the
/// cell would train with now (`now`), one line per key: `key: trained with A, now B`. A key the
/// record lacks (an option added since) counts only where `now` sets it away from the built-in
/// `defaults`; a key only the record holds (an option removed since) does not count; nor do the
/// addresses ([`NOT_LEARNING`]). An empty list: the cell is the grid's as configured now.
pub fn config_drift(now: &toml::Table, recorded: &toml::Table, defaults: &toml::Table) -> Vec<String> {
    let (now, recorded, defaults) = (leaves(now), leaves(recorded), leaves(defaults));
    let skipped =
        |k: &str| NOT_LEARNING.iter().any(|n| k == *n || k.strip_prefix(n).is_some_and(|r| r.starts_with('.')));
    let mut out = Vec::new();
    for (k, v) in now.iter().filter(|(k, _)| !skipped(k)) {
        match recorded.get(k) {
            Some(r) if r == v => {}
            Some(r) => out.push(format!("{k}: trained with {r}, now {v}")),
            None if defaults.get(k) == Some(v) => {}
            None => out.push(format!("{k}: trained before the option existed, now {v}")),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_interval_by_hand() {
        // [1, 2, 3]: mean 2, s = 1, t(0.975, 2) = 4.303: half-width 4.303 / √3 = 2.4843.
        let (m, h) = seed_interval(&[1.0, 2.0, 3.0]);
        assert_eq!(m, 2.0);
        assert!((h.unwrap() - 2.4843).abs() < 1e-4);
        assert_eq!(seed_interval(&[5.0]), (5.0, None));
        assert_eq!(fmt_pm(&[1.0, 2.0, 3.0]), "2.0 ± 2.5");
        assert_eq!(fmt_pm(&[]), "—");
    }

    #[test]
    fn steps_to_reach_by_hand() {
        // Rates 0.5, 0.4, 0.3, 0.2, 0.1 at 1..5 M steps (km = 10 × M). Trailing means over 2:
        // 0.5, 0.45, 0.35, 0.25, 0.15. Target 0.25: first at the 4th point (the first point is
        // skipped as too early, and its mean is 0.5 anyway).
        let pts: Vec<CurvePoint> = [0.5, 0.4, 0.3, 0.2, 0.1]
            .iter()
            .enumerate()
            .map(|(i, &v)| ((i + 1) as f64 * 1e6, (i + 1) as f64 * 10.0, v))
            .collect();
        assert_eq!(steps_to_reach(&pts, 0.25, 2), Some((4e6, 40.0)));
        assert_eq!(steps_to_reach(&pts, 0.05, 2), None);
        // A single early point at the target does not count: it is within the first window.
        let early: Vec<CurvePoint> = vec![(1.0, 1.0, 0.0), (2.0, 2.0, 0.9), (3.0, 3.0, 0.9)];
        assert_eq!(steps_to_reach(&early, 0.1, 2), None);
        // The final value: the mean of the last 40% (2 of 5 points) = 0.15.
        assert!((final_value(&pts, 0.4).unwrap() - 0.15).abs() < 1e-12);
        // Thirds of 5 points: [0..1], [1..3], [3..5] = 0.5, 0.35, 0.15.
        let t = thirds(&pts).unwrap();
        assert!((t[0] - 0.5).abs() < 1e-12 && (t[1] - 0.35).abs() < 1e-12 && (t[2] - 0.15).abs() < 1e-12, "{t:?}");
        assert_eq!(thirds(&pts[..2]), None);
    }

    #[test]
    fn cells_are_seed_major_and_named_by_stem() {
        let dir = std::env::temp_dir().join(format!("tpsp-exp-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (a, b) = (dir.join("a.toml"), dir.join("b.toml"));
        std::fs::write(&a, "").unwrap();
        std::fs::write(&b, "").unwrap();
        let got = cells(&format!("{},{}", a.display(), b.display()), 2).unwrap();
        let names: Vec<_> = got.iter().map(|c| (c.config.as_str(), c.seed)).collect();
        assert_eq!(names, [("a", 1), ("b", 1), ("a", 2), ("b", 2)]);
        assert!(got[0].dir(Path::new("out")).ends_with("cells/a-s1"));
        assert!(cells("no_such_config_here", 1).is_err());
        assert!(cells(&a.display().to_string(), 0).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn summary_tables_the_final_and_the_selected_policies() {
        let bench = |v: u64, nc: f64| {
            serde_json::json!({
                "policy_version": v,
                "stage1": {"report": {"nc": nc, "goal": 50.0}},
                "stage2": {"report": {"nc": nc - 10.0}},
            })
        };
        let cell = |seed| Cell { config: "a".into(), path: "a.toml".into(), seed };
        let rs = vec![
            CellResult { cell: cell(1), bench: bench(900, 90.0), selected: Some(bench(300, 98.0)), metrics: vec![] },
            CellResult { cell: cell(2), bench: bench(900, 92.0), selected: None, metrics: vec![] },
        ];
        let s = summary(&rs, &["a".into()], 1000, "a");
        // The final policies over two seeds: NC 91 ± 12.706·1/√2·√2 = 12.7.
        assert!(s.contains("| a | 2 | 91.0 ± 12.7 |"), "{s}");
        // The selected one, from the one cell that has it, and which version it was.
        assert!(s.contains("## The validation-selected policies"), "{s}");
        assert!(s.contains("a-s1 v300 of v900"), "{s}");
        assert!(s.contains("| a | 1 | 98.0 |"), "{s}");
        assert!(!s.contains("G_φ and buffer B"), "no Δξ in these cells, no table: {s}");
        assert!(!s.contains("Ordering found"), "one config has nothing to be ordered against: {s}");
    }

    #[test]
    fn stage_two_taken_apart_only_where_the_benches_have_the_parts() {
        let cell = |config: &str, seed| Cell { config: config.into(), path: "x.toml".into(), seed };
        let old = serde_json::json!({"stage1": {"report": {"nc": 99.0}}, "stage2": {"report": {"nc": 67.0}}});
        let new = |nc_obj: f64| {
            serde_json::json!({
                "stage1": {"report": {"nc": 99.0}},
                "stage2": {"report": {"nc": 67.0}},
                "stage2_objects": {"report": {"nc": nc_obj, "ttc": 60.0, "collision_at_fault": 30.0}},
                "stage2_ego": {"report": {"nc": 96.0, "dac": 90.0, "off_road": 10.0}},
            })
        };
        let r = |c: &str, seed, bench| CellResult { cell: cell(c, seed), bench, selected: None, metrics: vec![] };
        let order = ["a".to_string(), "b".to_string()];
        let s = summary(&[r("a", 1, old.clone()), r("b", 1, old.clone())], &order, 1000, "a");
        assert!(!s.contains("Stage 2 taken apart"), "{s}");
        // Config b's two seeds have the parts (object-only NC 70 and 74: 72 ± 12.706·2/√2 = 25.4); a has none.
        let s = summary(&[r("a", 1, old), r("b", 1, new(70.0)), r("b", 2, new(74.0))], &order, 1000, "a");
        assert!(s.contains("## Stage 2 taken apart"), "{s}");
        assert!(
            s.contains(
                "| b | 2 | 67.0 ± 0.0 | 72.0 ± 25.4 | 60.0 ± 0.0 | 30.0 ± 0.0 | 96.0 ± 0.0 | 90.0 ± 0.0 | 10.0 ± 0.0 |"
            ),
            "{s}"
        );
        let part = &s[s.find("## Stage 2 taken apart").unwrap()..];
        assert!(!part.contains("| a |"), "a's benches have no parts: {s}");
    }

    #[test]
    fn the_perturbation_table_gives_dxi_by_thirds_and_b_at_the_end() {
        let col = |n: &str| crate::rundir::METRICS_COLUMNS.iter().position(|c| *c == n).unwrap();
        // Six versions; Δξ only on every other one (the versions with a G_φ batch), as in a run.
        let rows: Vec<Vec<Option<f64>>> = (0..6)
            .map(|i| {
                let mut r = vec![None; crate::rundir::METRICS_COLUMNS.len()];
                r[col("env_steps")] = Some(1e6 * (i + 1) as f64);
                r[col("km")] = Some(10.0 * (i + 1) as f64);
                r[col("buffer_size")] = Some(100.0 * i as f64);
                r[col("p_buffer")] = Some(0.1 * i as f64);
                if i % 2 == 1 {
                    r[col("delta_xi")] = Some([0.01, -0.02, 0.04][i / 2]);
                    r[col("xi_per")] = Some([0.1, 0.2, 0.3][i / 2]);
                }
                r
            })
            .collect();
        let bench = serde_json::json!({"policy_version": 6, "stage1": {"report": {"nc": 90.0}}});
        let cell = Cell { config: "t".into(), path: "t.toml".into(), seed: 1 };
        let rs = vec![CellResult { cell, bench, selected: None, metrics: rows }];
        let s = summary(&rs, &["t".into()], 6_000_000, "t");
        assert!(s.contains("## G_φ and buffer B over training"), "{s}");
        // Thirds of the three Δξ points: 0.01, −0.02, 0.04; ξ over the last third 0.3; B 500 at p_B 0.50.
        assert!(s.contains("| t | 1 | 0.0100 | -0.0200 | 0.0400 | 0.300 | 500 | 0.50 |"), "{s}");
    }

    #[test]
    fn config_drift_names_what_a_finished_cell_was_trained_with() {
        let t = |s: &str| s.parse::<toml::Table>().unwrap();
        let defaults = t("[sim.reward]\nttc_first = 0.0\nper_step = 0.0\n[coordinator]\naddr = \"0.0.0.0:50051\"");
        let now = t(
            "[sim.reward]\nttc_first = 1.0\nper_step = -0.02\n[coordinator]\naddr = \"127.0.0.1:0\"\n[perturber]\naddr = \"127.0.0.1:0\"\nlr = 3e-4",
        );
        // The same config, listening elsewhere: no drift.
        let same = t(
            "[sim.reward]\nttc_first = 1.0\nper_step = -0.02\n[coordinator]\naddr = \"127.0.0.1:42503\"\n[perturber]\naddr = \"127.0.0.1:1\"\nlr = 3e-4",
        );
        assert_eq!(config_drift(&now, &same, &defaults), Vec::<String>::new());
        // A changed value is named with both sides.
        let changed = t("[sim.reward]\nttc_first = 1.0\nper_step = -0.01\n[perturber]\nlr = 3e-4");
        assert_eq!(config_drift(&now, &changed, &defaults), ["sim.reward.per_step: trained with -0.01, now -0.02"]);
        // An option added since: it counts where it is set away from its default (ttc_first), not
        // where it is at it; an option removed since (threads) does not count.
        let older = t("[sim.reward]\nper_step = -0.02\n[learner]\nthreads = 2\n[perturber]\nlr = 3e-4");
        assert_eq!(
            config_drift(&now, &older, &defaults),
            ["sim.reward.ttc_first: trained before the option existed, now 1.0"]
        );
        let now_default = t("[sim.reward]\nttc_first = 0.0\nper_step = -0.02\n[perturber]\nlr = 3e-4");
        assert_eq!(config_drift(&now_default, &older, &defaults), Vec::<String>::new());
    }
}
