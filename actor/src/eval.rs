//! Evaluation rollouts (`actor eval`): the policy on the first N scenes of a source, greedy
//! (the most likely action) or sampled from a seeded stream, with NC, DAC, TTC, EP, goal,
//! collision and off-road reported as percentages over episodes.

use serde::Serialize;
use tpsp_policy::Policy;
use tpsp_sim::SimConfig;
use tpsp_sim::metrics::interval::{Interval, interval};
use tpsp_sim::metrics::{CollisionKind, MetricsTracker};
use tpsp_sim::perturb::{EpisodeInit, Perturbation, apply};
use tpsp_sim::rng::Rng;
use tpsp_sim::source::SceneSource;
use tpsp_sim::threat::ThreatConfig;
use tpsp_sim::vec_env::{EpisodeStart, FinishedEpisode, VecEnv};
use tpsp_sim::world::World;

/// One evaluated episode.
#[derive(Clone, Debug, Serialize)]
pub struct EvalEpisode {
    pub scene_id: String,
    pub episode_return: f32,
    pub length: u32,
    pub goal: bool,
    pub collided: bool,
    pub off_road: bool,
    /// How the collision happened (stopped_ego, stopped_track, active_rear, active_front,
    /// active_lateral), if there was one.
    pub collision_kind: Option<tpsp_sim::metrics::CollisionKind>,
    /// The collision was the ego's fault (NC's rule).
    pub at_fault: bool,
    /// The collision was with a pedestrian or cyclist.
    pub collided_vru: bool,
    pub nc: f32,
    pub dac: f32,
    pub ttc: f32,
    pub ep: f32,
    pub km: f32,
    /// Where the TTC test first failed: step, object, both speeds and the gap.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ttc_fail: Option<tpsp_sim::metrics::TtcFail>,
}

/// Percentages over the evaluated episodes (NC, DAC, TTC, EP are means × 100).
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub policy_version: u64,
    /// The reference driver evaluated instead of a policy (`log` | `idm`), if one was.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub driver: Option<String>,
    pub scenes: String,
    /// `greedy`, `sampled (seed N)`, or `the log/idm reference driver's`.
    pub actions: String,
    pub episodes: usize,
    pub nc: f64,
    pub dac: f64,
    pub ttc: f64,
    pub ep: f64,
    pub goal: f64,
    pub collision: f64,
    pub off_road: f64,
    /// The collision split (percent of episodes): at fault, not at fault, with a vehicle,
    /// with a pedestrian or cyclist, hit from behind or while stopped.
    pub collision_at_fault: f64,
    pub collision_not_at_fault: f64,
    pub collision_vehicle: f64,
    pub collision_vru: f64,
    pub collision_rear_ended: f64,
    pub mean_return: f64,
    pub km: f64,
    /// 95% bootstrap intervals over episodes of the headline metrics (percent).
    pub intervals: EvalIntervals,
    pub per_episode: Vec<EvalEpisode>,
}

/// 95% percentile-bootstrap intervals over episodes ([`tpsp_sim::metrics::interval`]), in
/// percent.
#[derive(Clone, Debug, Default, Serialize)]
pub struct EvalIntervals {
    pub nc: Interval,
    pub dac: Interval,
    pub ttc: Interval,
    pub ep: Interval,
    pub goal: Interval,
    pub collision: Interval,
    pub collision_at_fault: Interval,
    pub off_road: Interval,
}

impl EvalIntervals {
    /// The headline metrics' means and 95% bootstrap intervals over `episodes`, in percent.
    pub fn of(episodes: &[&EvalEpisode]) -> EvalIntervals {
        let ci = |f: &dyn Fn(&EvalEpisode) -> f64| {
            interval(&episodes.iter().map(|e| f(e)).collect::<Vec<_>>()).scaled(100.0)
        };
        EvalIntervals {
            nc: ci(&|e| e.nc as f64),
            dac: ci(&|e| e.dac as f64),
            ttc: ci(&|e| e.ttc as f64),
            ep: ci(&|e| e.ep as f64),
            goal: ci(&|e| e.goal as u8 as f64),
            collision: ci(&|e| e.collided as u8 as f64),
            collision_at_fault: ci(&|e| e.at_fault as u8 as f64),
            off_road: ci(&|e| e.off_road as u8 as f64),
        }
    }
}

impl EvalReport {
    /// A small fixed-width table.
    pub fn table(&self) -> String {
        let mut s = match &self.driver {
            Some(d) => {
                format!("evaluation of the {d} reference driver on {} ({} episodes)\n", self.scenes, self.episodes)
            }
            None => format!(
                "evaluation of policy v{} on {} ({} episodes, {} actions)\n",
                self.policy_version, self.scenes, self.episodes, self.actions
            ),
        };
        s.push_str("  NC      DAC     TTC     EP      goal    collision  off-road  return\n");
        s.push_str(&format!(
            "  {:<7.1} {:<7.1} {:<7.1} {:<7.1} {:<7.1} {:<10.1} {:<9.1} {:.3}\n",
            self.nc, self.dac, self.ttc, self.ep, self.goal, self.collision, self.off_road, self.mean_return
        ));
        s.push_str(&format!(
            "  collisions: at fault {:.1}, not at fault {:.1} (rear-ended {:.1}); vehicle {:.1}, VRU {:.1}\n",
            self.collision_at_fault,
            self.collision_not_at_fault,
            self.collision_rear_ended,
            self.collision_vehicle,
            self.collision_vru
        ));
        let i = &self.intervals;
        s.push_str(&format!(
            "  95% bootstrap intervals: NC [{:.1}, {:.1}]  DAC [{:.1}, {:.1}]  TTC [{:.1}, {:.1}]  EP [{:.1}, {:.1}]  goal [{:.1}, {:.1}]  collision [{:.1}, {:.1}]  at-fault [{:.1}, {:.1}]  off-road [{:.1}, {:.1}]\n",
            i.nc.lo, i.nc.hi, i.dac.lo, i.dac.hi, i.ttc.lo, i.ttc.hi, i.ep.lo, i.ep.hi, i.goal.lo, i.goal.hi,
            i.collision.lo, i.collision.hi, i.collision_at_fault.lo, i.collision_at_fault.hi, i.off_road.lo, i.off_road.hi
        ));
        s
    }
}

/// The starts `actor eval --scenes` runs: scenes 0..episodes of `source` (cycled if it is
/// smaller), unperturbed; with `all_egos`, every controllable vehicle of every scene as the ego
/// once. All scenes are loaded first, so a bad scene is an error before any episode runs.
pub fn eval_starts(
    source: &SceneSource,
    spec: &str,
    episodes: usize,
    all_egos: bool,
) -> anyhow::Result<Vec<(String, EpisodeInit)>> {
    anyhow::ensure!(episodes > 0, "--episodes must be ≥ 1");
    let mut starts = Vec::with_capacity(episodes);
    if all_egos {
        // Every controllable vehicle of every scene is the ego once.
        for idx in 0..source.len() {
            let scene = source.get(idx)?;
            for j in (0..scene.objects.num_objects).filter(|&j| scene.controllable(j)) {
                let variant = std::sync::Arc::new(scene.with_ego(j));
                starts.push((variant.id.clone(), apply(&variant, &Perturbation::ZERO)?));
            }
        }
        anyhow::ensure!(!starts.is_empty(), "no scene of {spec} has a controllable vehicle");
    } else {
        for k in 0..episodes {
            let idx = k % source.len();
            let scene = source.get(idx)?;
            starts.push((source.id(idx)?, apply(&scene, &Perturbation::ZERO)?));
        }
    }
    Ok(starts)
}

/// The episodes of [`rollouts`] as evaluation records.
fn records(starts: &[(String, EpisodeInit)], finished: &[Rollout]) -> Vec<EvalEpisode> {
    starts.iter().zip(finished).map(|((id, _), r)| record(id, &r.episode)).collect()
}

/// One finished episode as an evaluation record.
fn record(id: &str, f: &FinishedEpisode) -> EvalEpisode {
    let m = f.metrics.unwrap_or_default();
    EvalEpisode {
        scene_id: id.to_string(),
        episode_return: f.ego_return,
        length: f.length,
        goal: f.goal,
        collided: f.collided,
        off_road: f.off_road,
        collision_kind: m.collision_kind,
        at_fault: f.collided && m.at_fault,
        collided_vru: f.collided && m.collided_vru,
        nc: m.nc,
        dac: m.dac,
        ttc: m.ttc,
        ep: m.ep,
        km: m.km,
        ttc_fail: m.ttc_fail,
    }
}

/// A reference driver in the ego's seat instead of a policy (`actor eval --driver`): the
/// baselines that say what the benchmark asks of a driver.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Driver {
    /// The ego's log as recorded (Waymax's "expert" / log playback); the other agents still
    /// follow the run's traffic mode, so reactive followers brake for it.
    Log,
    /// The IDM driver along the ego's logged path at its logged speed, that the reachable goal
    /// uses as its reference ([`tpsp_sim::perturb::reference_drive`]): the log where nothing is
    /// in the way, keeping its distance where something is.
    Idm,
}

impl Driver {
    pub fn parse(s: &str) -> Option<Driver> {
        match s {
            "log" => Some(Driver::Log),
            "idm" => Some(Driver::Idm),
            _ => None,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Driver::Log => "log",
            Driver::Idm => "idm",
        }
    }
}

/// Evaluate `driver` on `starts` as [`evaluate_starts`] evaluates a policy: the same worlds
/// (`sim`, the ego as the only controlled agent), the same metrics and episode ends.
pub fn evaluate_driver(
    driver: Driver,
    spec: &str,
    starts: &[(String, EpisodeInit)],
    sim: SimConfig,
) -> anyhow::Result<EvalReport> {
    anyhow::ensure!(!starts.is_empty(), "no episodes to run");
    let cfg = SimConfig { control: tpsp_sim::Control::Sdc, ..sim };
    let out = starts
        .iter()
        .enumerate()
        .map(|(k, (id, init))| {
            let mut w = World::new(cfg, init);
            match driver {
                Driver::Log => w.expert[0] = true,
                Driver::Idm => w.idm_ego = true,
            }
            let mut m = MetricsTracker::new(&w);
            let (mut collided, mut off_road, mut goal) = (false, false, false);
            while !w.is_over() {
                // The action is ignored: the driver moves the ego.
                w.step(&[0]);
                m.observe(&w);
                let e = w.events[0];
                collided |= e.collided_with.is_some();
                off_road |= e.off_road;
                goal |= e.goal;
            }
            let f = FinishedEpisode {
                env_idx: 0,
                seed: k as u64,
                ego_return: w.episode_return[0],
                length: w.step_idx as u32,
                collided,
                off_road,
                goal,
                truncated: w.truncated(),
                metrics: Some(m.finish(&w)),
            };
            record(id, &f)
        })
        .collect();
    let mut r = report(0, spec, None, out);
    r.actions = format!("the {} reference driver's", driver.as_str());
    r.driver = Some(driver.as_str().to_string());
    Ok(r)
}

/// One finished episode of [`rollouts`], with its threat ξ when it was asked for.
#[derive(Clone, Copy, Debug)]
pub struct Rollout {
    pub episode: FinishedEpisode,
    pub xi: Option<f32>,
}

/// Run one episode from each of `inits` (in order; at most 32 at a time) with `policy`, greedy
/// or sampled from `Rng::new(seed)`, with the safety metrics tracked; with `threat`, also the
/// ego's step threat, summed up as ξ (ARCHITECTURE §5). Deterministic whatever `threads`.
pub fn rollouts(
    policy: &Policy,
    inits: &[&EpisodeInit],
    sim: SimConfig,
    threads: usize,
    sample: Option<u64>,
    threat: Option<ThreatConfig>,
) -> anyhow::Result<Vec<Rollout>> {
    let episodes = inits.len();
    anyhow::ensure!(episodes > 0, "no episodes to run");
    let num_envs = episodes.min(32);
    // Env e runs episodes e, e + E, e + 2E, …; `running[e]` is the index of its current one.
    let mut running: Vec<usize> = vec![0; num_envs];
    let mut next = 0usize;
    let track = threat.is_some();
    let mut start_next = |e: usize, running: &mut Vec<usize>| -> EpisodeStart {
        let k = next.min(episodes - 1);
        next += 1;
        running[e] = k;
        EpisodeStart { track_threat: track, ..EpisodeStart::new(inits[k].clone(), k as u64) }
    };
    let mut venv = VecEnv::new(SimConfig { control: tpsp_sim::Control::Sdc, ..sim }, num_envs, 1, threads, |e| {
        start_next(e, &mut running)
    })?;
    if let Some(cfg) = threat {
        // The first episodes have not stepped: their c_0 is recomputed under `cfg`.
        venv.set_threat_config(cfg);
    }
    venv.track_metrics();
    let mut actions = vec![0u16; num_envs];
    let (mut logp, mut value) = (vec![0.0f32; num_envs], vec![0.0f32; num_envs]);
    let mut results: Vec<Option<Rollout>> = vec![None; episodes];
    let mut ended_k: Vec<usize> = Vec::new();
    let mut rng = sample.map(Rng::new);
    while results.iter().any(Option::is_none) {
        match rng.as_mut() {
            Some(rng) => policy.act(&venv.obs, num_envs, rng, &mut actions, &mut logp, &mut value)?,
            None => policy.act_greedy(&venv.obs, num_envs, &mut actions, &mut logp, &mut value)?,
        }
        ended_k.clear();
        venv.step(&actions, |e| {
            ended_k.push(running[e]);
            start_next(e, &mut running)
        });
        for (f, &k) in venv.finished.iter().zip(&ended_k) {
            if results[k].is_some() {
                continue;
            }
            let xi = threat.map(|cfg| tpsp_sim::threat::threat(venv.finished_threat(f.env_idx), &cfg));
            results[k] = Some(Rollout { episode: *f, xi });
        }
    }
    Ok(results.into_iter().flatten().collect())
}

/// Evaluate `policy` on one episode from each of `starts` (scene id, start): greedily, or with
/// actions sampled from `Rng::new(seed)` when `sample` is `Some(seed)`.
pub fn evaluate_starts(
    policy: &Policy,
    policy_version: u64,
    spec: &str,
    starts: Vec<(String, EpisodeInit)>,
    sim: SimConfig,
    threads: usize,
    sample: Option<u64>,
) -> anyhow::Result<EvalReport> {
    let inits: Vec<&EpisodeInit> = starts.iter().map(|(_, i)| i).collect();
    let done = rollouts(policy, &inits, sim, threads, sample, None)?;
    Ok(report(policy_version, spec, sample, records(&starts, &done)))
}

/// Means, the collision split and the 95% bootstrap intervals of evaluated episodes.
pub fn report(policy_version: u64, spec: &str, sample: Option<u64>, out: Vec<EvalEpisode>) -> EvalReport {
    let n = out.len() as f64;
    let pct = |f: &dyn Fn(&EvalEpisode) -> f64| 100.0 * out.iter().map(f).sum::<f64>() / n;
    let rear = |e: &EvalEpisode| e.collision_kind.is_some_and(CollisionKind::is_rear_end) as u8 as f64;
    let intervals = EvalIntervals::of(&out.iter().collect::<Vec<_>>());
    let i = &intervals;
    EvalReport {
        driver: None,
        policy_version,
        scenes: spec.to_string(),
        actions: sample.map_or_else(|| "greedy".to_string(), |s| format!("sampled (seed {s})")),
        episodes: out.len(),
        nc: i.nc.mean,
        dac: i.dac.mean,
        ttc: i.ttc.mean,
        ep: i.ep.mean,
        goal: i.goal.mean,
        collision: i.collision.mean,
        off_road: i.off_road.mean,
        collision_at_fault: i.collision_at_fault.mean,
        collision_not_at_fault: pct(&|e| (e.collided && !e.at_fault) as u8 as f64),
        collision_vehicle: pct(&|e| (e.collided && !e.collided_vru) as u8 as f64),
        collision_vru: pct(&|e| e.collided_vru as u8 as f64),
        collision_rear_ended: pct(&rear),
        intervals,
        mean_return: out.iter().map(|e| e.episode_return as f64).sum::<f64>() / n,
        km: out.iter().map(|e| e.km as f64).sum(),
        per_episode: out,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use tpsp_policy::PolicyConfig;

    fn run(sample: Option<u64>) -> EvalReport {
        let policy = Policy::new(PolicyConfig::default(), 3, &Device::Cpu).unwrap();
        let spec = "gen:*@700..710";
        let source = SceneSource::parse(spec).unwrap();
        let starts = eval_starts(&source, spec, 10, false).unwrap();
        evaluate_starts(&policy, 1, spec, starts, SimConfig::default(), 1, sample).unwrap()
    }

    fn outcomes(r: &EvalReport) -> Vec<(u32, u32)> {
        r.per_episode.iter().map(|e| (e.length, e.episode_return.to_bits())).collect()
    }

    /// Greedy and seeded-sampled evaluations are each reproducible, and sampling changes the
    /// rollouts (a fresh policy's most likely action is one fixed action; samples are not).
    #[test]
    fn greedy_and_sampled_are_reproducible_and_differ() {
        let (g1, g2) = (run(None), run(None));
        let (s1, s2, s3) = (run(Some(5)), run(Some(5)), run(Some(6)));
        assert_eq!((g1.actions.as_str(), s1.actions.as_str()), ("greedy", "sampled (seed 5)"));
        assert_eq!(outcomes(&g1), outcomes(&g2));
        assert_eq!(outcomes(&s1), outcomes(&s2));
        assert_ne!(outcomes(&g1), outcomes(&s1));
        assert_ne!(outcomes(&s1), outcomes(&s3));
        assert_eq!(s1.episodes, 10);
    }

    /// The two reference drivers on a straight road, by hand: with the lane clear both drive
    /// the ego's log (10 m/s, goal 1 s before the end) to the goal with every metric at 100;
    /// with a car stopped 40 m ahead in the lane, the log drives into it (an at-fault collision)
    /// and the IDM driver stops behind it (no collision, no goal, TTC kept).
    #[test]
    fn the_log_driver_hits_a_stopped_car_and_the_idm_driver_stops_behind_it() {
        use tpsp_sim::testkit::{Car, compile, straight_road};
        let sim = SimConfig { traffic: tpsp_sim::Traffic::Reactive, ..SimConfig::default() };
        let start = |cars: &[Car]| {
            let scene = compile(&straight_road(cars, 5.5));
            ("testkit".to_string(), apply(&scene, &Perturbation::ZERO).unwrap())
        };
        let clear = [start(&[Car::at(0.0, 0.0, 10.0)])];
        for d in [Driver::Log, Driver::Idm] {
            let r = evaluate_driver(d, "testkit", &clear, sim).unwrap();
            assert_eq!((r.goal, r.collision, r.off_road), (100.0, 0.0, 0.0), "{d:?}");
            assert_eq!((r.nc, r.dac, r.ttc), (100.0, 100.0, 100.0), "{d:?}");
            assert_eq!(r.driver.as_deref(), Some(d.as_str()));
        }
        let blocked = [start(&[Car::at(0.0, 0.0, 10.0), Car::at(40.0, 0.0, 0.0)])];
        let log = evaluate_driver(Driver::Log, "testkit", &blocked, sim).unwrap();
        assert_eq!((log.goal, log.collision, log.collision_at_fault), (0.0, 100.0, 100.0));
        let idm = evaluate_driver(Driver::Idm, "testkit", &blocked, sim).unwrap();
        assert_eq!((idm.goal, idm.collision), (0.0, 0.0));
        assert_eq!(idm.per_episode[0].length, tpsp_sim::world::EPISODE_STEPS as u32, "it waits to the end");
        assert!(idm.table().starts_with("evaluation of the idm reference driver on testkit"));
    }
}
