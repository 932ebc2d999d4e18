//! Evaluation rollouts (`actor eval`): the greedy policy on the first N scenes of a source,
//! with NC, DAC, TTC, EP, goal, collision and off-road reported as percentages over episodes.

use serde::Serialize;
use tpsp_policy::Policy;
use tpsp_sim::SimConfig;
use tpsp_sim::perturb::{Perturbation, apply};
use tpsp_sim::source::SceneSource;
use tpsp_sim::vec_env::{EpisodeStart, VecEnv};

/// One evaluated episode.
#[derive(Clone, Debug, Serialize)]
pub struct EvalEpisode {
    pub scene_id: String,
    pub episode_return: f32,
    pub length: u32,
    pub goal: bool,
    pub collided: bool,
    pub off_road: bool,
    pub nc: f32,
    pub dac: f32,
    pub ttc: f32,
    pub ep: f32,
    pub km: f32,
}

/// Percentages over the evaluated episodes (NC, DAC, TTC, EP are means × 100).
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub policy_version: u64,
    pub scenes: String,
    pub episodes: usize,
    pub nc: f64,
    pub dac: f64,
    pub ttc: f64,
    pub ep: f64,
    pub goal: f64,
    pub collision: f64,
    pub off_road: f64,
    pub mean_return: f64,
    pub km: f64,
    pub per_episode: Vec<EvalEpisode>,
}

impl EvalReport {
    /// A small fixed-width table.
    pub fn table(&self) -> String {
        let mut s =
            format!("evaluation of policy v{} on {} ({} episodes)\n", self.policy_version, self.scenes, self.episodes);
        s.push_str("  NC      DAC     TTC     EP      goal    collision  off-road  return\n");
        s.push_str(&format!(
            "  {:<7.1} {:<7.1} {:<7.1} {:<7.1} {:<7.1} {:<10.1} {:<9.1} {:.3}\n",
            self.nc, self.dac, self.ttc, self.ep, self.goal, self.collision, self.off_road, self.mean_return
        ));
        s
    }
}

/// Evaluate `policy` greedily on scenes 0..episodes of `source` (cycled if it is smaller).
/// All scenes are loaded first, so a bad scene is an error before any episode runs.
pub fn evaluate(
    policy: &Policy,
    policy_version: u64,
    source: &SceneSource,
    spec: &str,
    episodes: usize,
    sim: SimConfig,
    threads: usize,
) -> anyhow::Result<EvalReport> {
    anyhow::ensure!(episodes > 0, "--episodes must be ≥ 1");
    let mut starts = Vec::with_capacity(episodes);
    for k in 0..episodes {
        let idx = k % source.len();
        let scene = source.get(idx)?;
        starts.push((source.id(idx)?, apply(&scene, &Perturbation::ZERO)?));
    }
    let num_envs = episodes.min(32);
    // Env e runs episodes e, e + E, e + 2E, …; `running[e]` is the index of its current one.
    let mut running: Vec<usize> = vec![0; num_envs];
    let mut next = 0usize;
    let mut start_next = |e: usize, running: &mut Vec<usize>| -> EpisodeStart {
        let k = next.min(episodes - 1);
        next += 1;
        running[e] = k;
        EpisodeStart::new(starts[k].1.clone(), k as u64)
    };
    let mut venv = VecEnv::new(SimConfig { control: tpsp_sim::Control::Sdc, ..sim }, num_envs, 1, threads, |e| {
        start_next(e, &mut running)
    })?;
    venv.track_metrics();
    let mut actions = vec![0u16; num_envs];
    let (mut logp, mut value) = (vec![0.0f32; num_envs], vec![0.0f32; num_envs]);
    let mut results: Vec<Option<EvalEpisode>> = vec![None; episodes];
    let mut ended_k: Vec<usize> = Vec::new();
    while results.iter().any(Option::is_none) {
        policy.act_greedy(&venv.obs, num_envs, &mut actions, &mut logp, &mut value)?;
        ended_k.clear();
        venv.step(&actions, |e| {
            ended_k.push(running[e]);
            start_next(e, &mut running)
        });
        for (f, &k) in venv.finished.iter().zip(&ended_k) {
            if results[k].is_some() {
                continue;
            }
            let m = f.metrics.unwrap_or_default();
            results[k] = Some(EvalEpisode {
                scene_id: starts[k].0.clone(),
                episode_return: f.ego_return,
                length: f.length,
                goal: f.goal,
                collided: f.collided,
                off_road: f.off_road,
                nc: m.nc,
                dac: m.dac,
                ttc: m.ttc,
                ep: m.ep,
                km: m.km,
            });
        }
    }
    let out: Vec<EvalEpisode> = results.into_iter().flatten().collect();
    let n = out.len() as f64;
    let pct = |f: &dyn Fn(&EvalEpisode) -> f64| 100.0 * out.iter().map(f).sum::<f64>() / n;
    Ok(EvalReport {
        policy_version,
        scenes: spec.to_string(),
        episodes: out.len(),
        nc: pct(&|e| e.nc as f64),
        dac: pct(&|e| e.dac as f64),
        ttc: pct(&|e| e.ttc as f64),
        ep: pct(&|e| e.ep as f64),
        goal: pct(&|e| e.goal as u8 as f64),
        collision: pct(&|e| e.collided as u8 as f64),
        off_road: pct(&|e| e.off_road as u8 as f64),
        mean_return: out.iter().map(|e| e.episode_return as f64).sum::<f64>() / n,
        km: out.iter().map(|e| e.km as f64).sum(),
        per_episode: out,
    })
}
