//! The two-stage safety benchmark (issue #16; `actor bench`, `coordinator bench`).
//!
//! - **Stage 1**: held-out scenes as they are: generated families with seeds disjoint from
//!   every training range, and (reported apart) the real scenes where they are present.
//! - **Stage 2**: the same generated scenes with frozen hard perturbations, one
//!   `{"scene": ID, "z": Z}` per line of `bench/two_stage/stage2.jsonl`. The file is data: it
//!   was found once by [`search`] (a per-scene cross-entropy search that maximises the threat ξ
//!   of a fixed reference policy, with the ego start checked by the sim) and is then committed;
//!   every report prints its content hash.
//!
//! Each stage reports NC, DAC, TTC, EP, goal, collision (total and at fault) and off-road as
//! means with 95% bootstrap intervals over scenes (one greedy episode per scene), and the same
//! per family.
//!
//! Stage 2 is also run in its two parts ([`parts`]): each z's object part alone (the objects'
//! δv, δt; the ego as logged) and its ego part alone (δs, δd, δψ, δv; no object perturbed).
//! They answer where a policy's stage-2 failures come from, which the full z cannot: a stage-2
//! episode ends when the ego leaves the road, so an ego that the ego part sends off the road
//! early is never met by the objects the object part moved, and the full z's NC can rise as
//! the policy leaves the road more (grid 6 of `results/issue16/README.md`).

use crate::eval::{EvalEpisode, EvalIntervals, EvalReport, rollouts};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;
use tpsp_policy::Policy;
use tpsp_sim::metrics::interval::Interval;
use tpsp_sim::perturb::{EgoPerturbation, EpisodeInit, ObjectPerturbation, Perturbation, ZMax, apply};
use tpsp_sim::rng::Rng;
use tpsp_sim::scene::{EPISODE_END_STEP, EPISODE_START_STEP, ObjectLogs, Scene};
use tpsp_sim::source::SceneSource;
use tpsp_sim::threat::ThreatConfig;
use tpsp_sim::{SimConfig, perturb::MAX_SELECTED};

pub use tpsp_sim::source::{STAGE_SCENES, STAGE2_FILE};

/// One line of the stage-2 file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage2Entry {
    /// A generated scene id, `gen/FAMILY/SEED`.
    pub scene: String,
    /// The frozen perturbation (λ = 1: within z_max).
    pub z: Perturbation,
    /// ξ of the reference policy's rollout on the perturbed scene, as found by the search.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub xi: Option<f32>,
    /// ξ of the same policy on the original scene.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub xi_org: Option<f32>,
}

/// A bad stage-2 file: every problem, each with its line number.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {}", .problems.join("; "))]
pub struct Stage2Error {
    pub path: String,
    pub problems: Vec<String>,
}

/// The FNV-1a 64-bit hash of `bytes`, as `fnv1a64:` and 16 hex digits: a content hash that
/// names the stage-2 set in every report (an identity, not a security check).
pub fn content_hash(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("fnv1a64:{h:016x}")
}

/// The scene of a generated id `gen/FAMILY/SEED`.
pub fn generated_scene(id: &str) -> Result<Arc<Scene>, String> {
    let bad = || format!("scene {id:?} is not a generated scene id (gen/FAMILY/SEED)");
    let mut parts = id.strip_prefix("gen/").ok_or_else(bad)?.splitn(2, '/');
    let family = parts.next().ok_or_else(bad)?;
    let seed: u64 = parts.next().and_then(|s| s.parse().ok()).ok_or_else(bad)?;
    let end = seed.checked_add(1).ok_or_else(bad)?;
    let source =
        SceneSource::parse(&format!("gen:{family}@{seed}..{end}")).map_err(|e| format!("{bad}: {e}", bad = bad()))?;
    source.get(0).map_err(|e| format!("scene {id:?}: {e}"))
}

/// Parse and check a stage-2 file: each line a JSON [`Stage2Entry`] with a generated scene id
/// (each scene at most once) and a z within `zmax` whose objects exist in the scene. Blank
/// lines are skipped. Every bad line is reported, with its number.
pub fn parse_stage2(path: &str, text: &str, zmax: &ZMax) -> Result<Vec<(Stage2Entry, EpisodeInit)>, Stage2Error> {
    let mut problems = Vec::new();
    let mut out = Vec::new();
    let mut seen = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let entry: Stage2Entry = match serde_json::from_str(line) {
            Ok(e) => e,
            Err(e) => {
                problems.push(format!("line {n}: {e}"));
                continue;
            }
        };
        if let Some(first) = seen.insert(entry.scene.clone(), n) {
            problems.push(format!("line {n}: scene {:?} is already on line {first}", entry.scene));
            continue;
        }
        if !entry.z.within(zmax) {
            problems.push(format!("line {n}: z exceeds z_max ({zmax:?})"));
            continue;
        }
        let scene = match generated_scene(&entry.scene) {
            Ok(s) => s,
            Err(e) => {
                problems.push(format!("line {n}: {e}"));
                continue;
            }
        };
        match apply(&scene, &entry.z) {
            Ok(init) => out.push((entry, init)),
            Err(e) => problems.push(format!("line {n}: z.{e}")),
        }
    }
    if out.is_empty() && problems.is_empty() {
        problems.push("no entries".into());
    }
    if problems.is_empty() { Ok(out) } else { Err(Stage2Error { path: path.into(), problems }) }
}

/// One family's row of a stage (percent; intervals over its scenes).
#[derive(Clone, Debug, Serialize)]
pub struct FamilyRow {
    pub family: String,
    pub scenes: usize,
    #[serde(flatten)]
    pub metrics: EvalIntervals,
}

/// The family of a scene id (`gen/FAMILY/SEED` → FAMILY; a file id → `real`).
pub fn family_of(id: &str) -> &str {
    id.strip_prefix("gen/").and_then(|r| r.split('/').next()).unwrap_or("real")
}

/// Per-family rows of `episodes`, families in name order.
pub fn family_rows(episodes: &[EvalEpisode]) -> Vec<FamilyRow> {
    let mut by: BTreeMap<&str, Vec<&EvalEpisode>> = BTreeMap::new();
    for e in episodes {
        by.entry(family_of(&e.scene_id)).or_default().push(e);
    }
    by.into_iter()
        .map(|(family, es)| FamilyRow { family: family.to_string(), scenes: es.len(), metrics: EvalIntervals::of(&es) })
        .collect()
}

/// One stage of the benchmark.
#[derive(Clone, Debug, Serialize)]
pub struct StageReport {
    pub report: EvalReport,
    pub families: Vec<FamilyRow>,
}

impl StageReport {
    pub fn new(report: EvalReport) -> StageReport {
        let families = family_rows(&report.per_episode);
        StageReport { report, families }
    }
}

/// The stages of one benchmark run.
#[derive(Clone, Debug, Serialize)]
pub struct Stages {
    pub stage1: StageReport,
    /// The real scenes (every controllable vehicle as the ego once), when present.
    pub stage1_real: Option<StageReport>,
    pub stage2: StageReport,
    /// Stage 2 with each z's object part only ([`parts`]).
    pub stage2_objects: StageReport,
    /// Stage 2 with each z's ego part only.
    pub stage2_ego: StageReport,
}

/// `bench.json`.
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub policy: String,
    pub policy_version: u64,
    pub stage2_file: String,
    pub stage2_hash: String,
    #[serde(flatten)]
    pub stages: Stages,
}

/// The two parts of a z: its objects' (δv, δt) with the ego unperturbed, and the ego's
/// (δs, δd, δψ, δv) with no object perturbed.
pub fn parts(z: &Perturbation) -> (Perturbation, Perturbation) {
    let mut objects = *z;
    objects.ego = EgoPerturbation::default();
    let mut ego = Perturbation::ZERO;
    ego.ego = z.ego;
    (objects, ego)
}

fn cell(i: &Interval) -> String {
    format!("{:.1} [{:.1}, {:.1}]", i.mean, i.lo, i.hi)
}

impl BenchReport {
    /// The Markdown tables (`bench.md`); the same text is printed on stdout.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# Two-stage benchmark: policy v{} ({})\n\nStage-2 set: `{}` ({}, {} scenes). Greedy, one episode per scene; \
             95% bootstrap intervals over scenes.\n\n",
            self.policy_version, self.policy, self.stage2_file, self.stage2_hash, self.stages.stage2.report.episodes
        );
        s.push_str("| stage | scenes | NC | DAC | TTC | EP | goal | collision | at fault | off-road |\n");
        s.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
        let st = &self.stages;
        let mut rows = vec![
            ("S1", &st.stage1),
            ("S2", &st.stage2),
            ("S2 objects only", &st.stage2_objects),
            ("S2 ego only", &st.stage2_ego),
        ];
        if let Some(r) = &st.stage1_real {
            rows.insert(1, ("S1 real", r));
        }
        for (name, st) in &rows {
            let i = &st.report.intervals;
            s.push_str(&format!(
                "| {name} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                st.report.episodes,
                cell(&i.nc),
                cell(&i.dac),
                cell(&i.ttc),
                cell(&i.ep),
                cell(&i.goal),
                cell(&i.collision),
                cell(&i.collision_at_fault),
                cell(&i.off_road)
            ));
        }
        s.push_str(
            "\nS2 objects only: each stage-2 z's object part (δv, δt), the ego as logged; S2 ego only: its ego part \
             (δs, δd, δψ, δv), no object perturbed.\n",
        );
        for (name, st) in [
            ("Stage 1", &st.stage1),
            ("Stage 2", &st.stage2),
            ("Stage 2, objects only,", &st.stage2_objects),
            ("Stage 2, ego only,", &st.stage2_ego),
        ] {
            s.push_str(&format!(
                "\n{name} per family (mean %):\n\n| family | scenes | NC | DAC | TTC | EP | goal | collision | at fault | off-road |\n|---|---|---|---|---|---|---|---|---|---|\n"
            ));
            for f in &st.families {
                s.push_str(&format!(
                    "| {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
                    f.family,
                    f.scenes,
                    f.metrics.nc.mean,
                    f.metrics.dac.mean,
                    f.metrics.ttc.mean,
                    f.metrics.ep.mean,
                    f.metrics.goal.mean,
                    f.metrics.collision.mean,
                    f.metrics.collision_at_fault.mean,
                    f.metrics.off_road.mean
                ));
            }
        }
        s
    }
}

/// Build the stage reports: stage 1 on `stage1` (scene id, start) pairs, stage 2 on the file's,
/// whole and in its two [`parts`].
pub fn bench(
    policy: &Policy,
    policy_version: u64,
    stage1: (&str, Vec<(String, EpisodeInit)>),
    stage1_real: Option<(&str, Vec<(String, EpisodeInit)>)>,
    stage2: (&str, &str, Vec<(Stage2Entry, EpisodeInit)>),
    sim: SimConfig,
    threads: usize,
) -> anyhow::Result<Stages> {
    let run = |label: &str, starts: Vec<(String, EpisodeInit)>| -> anyhow::Result<StageReport> {
        Ok(StageReport::new(crate::eval::evaluate_starts(policy, policy_version, label, starts, sim, threads, None)?))
    };
    let s1 = run(stage1.0, stage1.1)?;
    let real = match stage1_real {
        Some((label, starts)) => Some(run(label, starts)?),
        None => None,
    };
    let (file, hash, entries) = stage2;
    let (mut objects, mut ego) = (Vec::with_capacity(entries.len()), Vec::with_capacity(entries.len()));
    for (e, init) in &entries {
        let (zo, ze) = parts(&e.z);
        let part = |z: &Perturbation, what: &str| {
            apply(&init.scene, z)
                .map_err(|err| anyhow::anyhow!("{file}: scene {}: the {what} part of its z: {err}", e.scene))
        };
        objects.push((e.scene.clone(), part(&zo, "object")?));
        ego.push((e.scene.clone(), part(&ze, "ego")?));
    }
    let starts: Vec<(String, EpisodeInit)> = entries.into_iter().map(|(e, init)| (e.scene, init)).collect();
    let s2 = run(&format!("{file} ({hash})"), starts)?;
    let s2_objects = run(&format!("{file} ({hash}), objects only"), objects)?;
    let s2_ego = run(&format!("{file} ({hash}), ego only"), ego)?;
    Ok(Stages { stage1: s1, stage1_real: real, stage2: s2, stage2_objects: s2_objects, stage2_ego: s2_ego })
}

/// Settings of the stage-2 search.
#[derive(Clone, Copy, Debug)]
pub struct SearchConfig {
    /// Candidates per scene and iteration.
    pub population: usize,
    pub iterations: usize,
    /// Candidates kept to refit the sampling distribution.
    pub elites: usize,
    /// Starting standard deviation of the unbounded z (before tanh).
    pub sigma0: f64,
    pub seed: u64,
}

impl Default for SearchConfig {
    fn default() -> Self {
        SearchConfig { population: 16, iterations: 4, elites: 4, sigma0: 1.0, seed: 1 }
    }
}

/// The K objects a search perturbs: those whose log comes closest to the ego's log during
/// the episode (ties by index), up to [`MAX_SELECTED`].
pub fn nearest_objects(scene: &Scene) -> Vec<u32> {
    let o = &scene.objects;
    let e = scene.sdc_idx;
    let mut d: Vec<(f32, u32)> = (0..o.num_objects)
        .filter(|&j| j != e)
        .filter_map(|j| {
            let mut best = f32::INFINITY;
            for t in EPISODE_START_STEP..=EPISODE_END_STEP {
                let (ie, ij) = (ObjectLogs::at(e, t), ObjectLogs::at(j, t));
                if o.valid[ie] && o.valid[ij] {
                    best = best.min((o.x[ij] - o.x[ie]).hypot(o.y[ij] - o.y[ie]));
                }
            }
            best.is_finite().then_some((best, j as u32))
        })
        .collect();
    d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    d.truncate(MAX_SELECTED);
    d.into_iter().map(|(_, j)| j).collect()
}

/// z from an unbounded vector u (2 per object, then the 4 ego dimensions):
/// z = z_max ⊙ tanh(u), the paper's bounding at λ = 1.
pub fn z_of(objects: &[u32], u: &[f64], zmax: &ZMax) -> Perturbation {
    let t = |k: usize, m: f32| (u[k].tanh() as f32) * m;
    let objs: Vec<ObjectPerturbation> = objects
        .iter()
        .enumerate()
        .map(|(i, &obj)| ObjectPerturbation { obj, dv: t(2 * i, zmax.obj_dv), dt_s: t(2 * i + 1, zmax.obj_dt_s) })
        .collect();
    let b = 2 * objects.len();
    let ego = EgoPerturbation {
        ds_m: t(b, zmax.ego_ds_m),
        dd_m: t(b + 1, zmax.ego_dd_m),
        dpsi_rad: t(b + 2, zmax.ego_dpsi_rad),
        dv_mps: t(b + 3, zmax.ego_dv_mps),
    };
    Perturbation::new(&objs, ego).expect("finite, within K, no duplicates, |dv| < 1")
}

/// The documented stage-2 search. For each scene, a cross-entropy search over z (the K nearest
/// objects' δv, δt and the ego's δs, δd, δψ, δv, bounded by z = z_max ⊙ tanh(u)): each
/// iteration samples `population` u ~ N(μ, σ²) from the scene's own seeded stream, rolls the
/// reference policy out greedily on every perturbed scene (all scenes' candidates in one
/// batch), and refits μ, σ to the `elites` with the highest ξ. A z whose ego start the sim had
/// to move (it overlapped an object or a road edge) is infeasible and never kept. The result
/// is each scene's highest-ξ feasible z, with ξ of the original scene beside it (or no entry,
/// when no feasible z was found). Deterministic given the seed and the policy.
#[allow(clippy::too_many_arguments)]
pub fn search(
    policy: &Policy,
    scenes: &[(String, Arc<Scene>)],
    zmax: &ZMax,
    threat: ThreatConfig,
    sim: SimConfig,
    threads: usize,
    cfg: SearchConfig,
    mut progress: impl FnMut(usize, f32),
) -> anyhow::Result<Vec<Stage2Entry>> {
    anyhow::ensure!(cfg.population >= cfg.elites && cfg.elites >= 1, "need population ≥ elites ≥ 1");
    struct State {
        objects: Vec<u32>,
        mu: Vec<f64>,
        sigma: Vec<f64>,
        rng: Rng,
        best: Option<(f32, Perturbation)>,
    }
    let mut states: Vec<State> = scenes
        .iter()
        .enumerate()
        .map(|(i, (_, s))| {
            let objects = nearest_objects(s);
            let dim = 2 * objects.len() + 4;
            State {
                objects,
                mu: vec![0.0; dim],
                sigma: vec![cfg.sigma0; dim],
                rng: Rng::stream(cfg.seed, i as u64),
                best: None,
            }
        })
        .collect();
    // ξ of each original scene.
    let originals: Vec<EpisodeInit> =
        scenes.iter().map(|(_, s)| apply(s, &Perturbation::ZERO)).collect::<Result<_, _>>()?;
    let xi_org: Vec<f32> = rollouts(policy, &originals.iter().collect::<Vec<_>>(), sim, threads, None, Some(threat))?
        .iter()
        .map(|r| r.xi.unwrap_or(0.0))
        .collect();
    for it in 0..cfg.iterations {
        let mut cand: Vec<(usize, Vec<f64>, Perturbation)> = Vec::new();
        let mut inits: Vec<EpisodeInit> = Vec::new();
        for (si, st) in states.iter_mut().enumerate() {
            for _ in 0..cfg.population {
                let u: Vec<f64> = st.mu.iter().zip(&st.sigma).map(|(m, s)| m + s * st.rng.normal()).collect();
                let z = z_of(&st.objects, &u, zmax);
                let init = apply(&scenes[si].1, &z)?;
                if init.adjustment.halvings > 0 || init.adjustment.dropped {
                    continue;
                }
                cand.push((si, u, z));
                inits.push(init);
            }
        }
        let xis: Vec<f32> = if inits.is_empty() {
            Vec::new()
        } else {
            rollouts(policy, &inits.iter().collect::<Vec<_>>(), sim, threads, None, Some(threat))?
                .iter()
                .map(|r| r.xi.unwrap_or(0.0))
                .collect()
        };
        let mut per_scene: Vec<Vec<(f32, &Vec<f64>, Perturbation)>> = vec![Vec::new(); scenes.len()];
        for ((si, u, z), &xi) in cand.iter().zip(&xis) {
            per_scene[*si].push((xi, u, *z));
        }
        for (st, mut c) in states.iter_mut().zip(per_scene) {
            // Highest ξ first; ties in candidate order (a stable sort).
            c.sort_by(|a, b| b.0.total_cmp(&a.0));
            if let Some(&(xi, _, z)) = c.first()
                && st.best.is_none_or(|(b, _)| xi > b)
            {
                st.best = Some((xi, z));
            }
            let elites: Vec<&Vec<f64>> = c.iter().take(cfg.elites).map(|(_, u, _)| *u).collect();
            if elites.len() >= 2 {
                for d in 0..st.mu.len() {
                    let m = elites.iter().map(|u| u[d]).sum::<f64>() / elites.len() as f64;
                    let v = elites.iter().map(|u| (u[d] - m).powi(2)).sum::<f64>() / elites.len() as f64;
                    st.mu[d] = m;
                    st.sigma[d] = v.sqrt().max(0.05);
                }
            }
        }
        let mean_best = states.iter().filter_map(|s| s.best.map(|b| b.0)).sum::<f32>() / scenes.len().max(1) as f32;
        progress(it + 1, mean_best);
    }
    Ok(scenes
        .iter()
        .zip(states)
        .zip(xi_org)
        .filter_map(|(((id, _), st), x0)| {
            st.best.map(|(xi, z)| Stage2Entry { scene: id.clone(), z, xi: Some(xi), xi_org: Some(x0) })
        })
        .collect())
}

/// The stage-2 file's text: one JSON entry per line.
pub fn stage2_text(entries: &[Stage2Entry]) -> String {
    let mut s = String::new();
    for e in entries {
        s.push_str(&serde_json::to_string(e).expect("entries serialise"));
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    const Z: &str = r#"{"objects":[{"obj":1,"dv":-0.25,"dt_s":0.5}],"ego":{"dv_mps":1.0}}"#;

    #[test]
    fn parse_accepts_good_lines_and_skips_blank_ones() {
        let text = format!(
            "{{\"scene\":\"gen/car_following/100000\",\"z\":{Z}}}\n\n{{\"scene\":\"gen/merge/100001\",\"z\":{Z},\"xi\":0.4}}\n"
        );
        let got = parse_stage2("s2", &text, &ZMax::default()).unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].0.scene, "gen/car_following/100000");
        assert_eq!(got[0].0.z.objects()[0], ObjectPerturbation { obj: 1, dv: -0.25, dt_s: 0.5 });
        assert_eq!(got[1].0.xi, Some(0.4));
        assert_eq!(got[0].1.perturbation, got[0].0.z);
    }

    #[test]
    fn every_bad_line_is_named_by_its_number() {
        let good = format!("{{\"scene\":\"gen/cut_in/100000\",\"z\":{Z}}}");
        let text = [
            good.clone(),
            "{not json".to_string(),
            good.clone(),
            r#"{"scene":"gen/cut_in/100002","z":{"objects":[{"obj":1,"dv":0.9}]}}"#.to_string(),
            r#"{"scene":"file:real","z":{}}"#.to_string(),
            r#"{"scene":"gen/cut_in/100003","z":{"objects":[{"obj":999}]}}"#.to_string(),
            r#"{"scene":"gen/cut_in/100004","z":{},"extra":1}"#.to_string(),
        ]
        .join("\n");
        let err = parse_stage2("s2.jsonl", &text, &ZMax::default()).unwrap_err();
        let p = &err.problems;
        assert_eq!(p.len(), 6, "{p:?}");
        assert!(p[0].starts_with("line 2: "), "{}", p[0]);
        assert!(p[1].starts_with("line 3: ") && p[1].contains("already on line 1"), "{}", p[1]);
        assert!(p[2].starts_with("line 4: ") && p[2].contains("z_max"), "{}", p[2]);
        assert!(p[3].starts_with("line 5: ") && p[3].contains("not a generated scene id"), "{}", p[3]);
        assert!(p[4].starts_with("line 6: ") && p[4].contains("object 999 does not exist"), "{}", p[4]);
        assert!(p[5].starts_with("line 7: ") && p[5].contains("extra"), "{}", p[5]);
        assert!(err.to_string().starts_with("s2.jsonl: line 2"));
        assert!(parse_stage2("e", "\n", &ZMax::default()).unwrap_err().problems[0].contains("no entries"));
    }

    #[test]
    fn content_hash_is_fnv1a64() {
        // Published FNV-1a 64 test vectors.
        assert_eq!(content_hash(b""), "fnv1a64:cbf29ce484222325");
        assert_eq!(content_hash(b"a"), "fnv1a64:af63dc4c8601ec8c");
        assert_eq!(content_hash(b"foobar"), "fnv1a64:85944171f73967e8");
    }

    #[test]
    fn z_of_bounds_by_tanh_and_orders_the_dimensions() {
        let zmax = ZMax::default();
        let u = [0.0, 100.0, -100.0, 0.5f64.atanh(), 0.0, 0.0, 0.0, 0.0];
        let z = z_of(&[3, 5], &u, &zmax);
        assert_eq!(z.objects()[0], ObjectPerturbation { obj: 3, dv: 0.0, dt_s: zmax.obj_dt_s });
        assert_eq!(z.objects()[1].obj, 5);
        assert_eq!(z.objects()[1].dv, -zmax.obj_dv);
        assert!((z.objects()[1].dt_s - 0.5 * zmax.obj_dt_s).abs() < 1e-6);
        assert!(z.ego.is_zero());
        assert!(z.within(&zmax));
    }

    #[test]
    fn parts_split_a_z_into_its_objects_and_its_ego() {
        let objs =
            [ObjectPerturbation { obj: 3, dv: -0.25, dt_s: 1.5 }, ObjectPerturbation { obj: 1, dv: 0.4, dt_s: -0.5 }];
        let ego = EgoPerturbation { ds_m: -1.5, dd_m: 0.25, dpsi_rad: 0.05, dv_mps: 2.0 };
        let z = Perturbation::new(&objs, ego).unwrap();
        let (zo, ze) = parts(&z);
        assert_eq!(zo.objects(), &objs[..]);
        assert!(zo.ego.is_zero());
        assert!(ze.objects().is_empty());
        assert_eq!(ze.ego, ego);
        // The object part's serialised form has the objects and a zero ego, the ego part no objects.
        let j = serde_json::to_value(ze).unwrap();
        assert_eq!(j["objects"].as_array().unwrap().len(), 0);
        assert_eq!(j["ego"]["dv_mps"].as_f64().unwrap(), 2.0);
        assert_eq!(parts(&Perturbation::ZERO), (Perturbation::ZERO, Perturbation::ZERO));
    }

    #[test]
    fn family_rows_group_by_id() {
        let ep = |id: &str, goal: bool| EvalEpisode {
            scene_id: id.into(),
            episode_return: 0.0,
            length: 80,
            goal,
            collided: false,
            off_road: false,
            collision_kind: None,
            at_fault: false,
            collided_vru: false,
            nc: 1.0,
            dac: 1.0,
            ttc: 1.0,
            ep: 1.0,
            km: 0.1,
            ttc_fail: None,
        };
        let rows = family_rows(&[
            ep("gen/merge/1", true),
            ep("gen/cut_in/1", false),
            ep("gen/merge/2", false),
            ep("file:x", true),
        ]);
        let names: Vec<_> = rows.iter().map(|r| (r.family.as_str(), r.scenes, r.metrics.goal.mean)).collect();
        assert_eq!(names, [("cut_in", 1, 0.0), ("merge", 2, 50.0), ("real", 1, 100.0)]);
    }
}
