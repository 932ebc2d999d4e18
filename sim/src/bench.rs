//! `sim bench`: controlled-agent steps per second of [`VecEnv`], with a per-phase split.
//!
//! The headline runs E envs on the chosen number of threads with random actions (the policy is
//! not part of the simulator's cost) and auto-reset, and reports the median over repeats. The
//! split runs the same kind of workload on one thread, timing each phase on its own: advance
//! (bicycle + log replay), events (collision, off-road, goal, reward) and observation.

use crate::config::SimConfig;
use crate::perturb::EpisodeInit;
use crate::rng::Rng;
use crate::vec_env::{EpisodeStart, VecEnv, VecEnvError};
use crate::world::{ObsScratch, World, write_obs};
use std::time::Instant;

/// Bench settings.
#[derive(Clone, Debug)]
pub struct BenchConfig {
    pub sim: SimConfig,
    pub num_envs: usize,
    pub agents_per_env: usize,
    pub threads: usize,
    pub steps_per_repeat: usize,
    pub repeats: usize,
}

/// Bench result: one agent-steps/s figure per repeat, and the single-thread phase split.
#[derive(Clone, Debug)]
pub struct BenchReport {
    pub agent_steps_per_s: Vec<f64>,
    pub env_steps_per_s: Vec<f64>,
    pub mean_agents_per_env: f64,
    /// Episodes that ended during the timed repeats, and their mean length in steps.
    pub episodes: u64,
    pub mean_episode_len: f64,
    /// Seconds per agent-step of (advance, events, observation), single thread.
    pub phase_s: [f64; 3],
    /// The heap's page size in use while the envs were held ([`crate::hugepages::status`]).
    pub heap_pages: String,
}

/// The machine a figure was measured on: the first `model name` of `/proc/cpuinfo`, the cores
/// this process may use and CPU 0's data caches, e.g. "AMD EPYC 7B13, 2 cores, L1d 32 KiB,
/// L2 512 KiB, L3 32 MiB" ("unknown CPU" off Linux; no caches where sysfs has none).
pub fn machine() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|t| cpu_model(&t));
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let mut s = format!("{}, {cores} cores", model.unwrap_or_else(|| "unknown CPU".into()));
    for c in cpu_caches(std::path::Path::new("/sys/devices/system/cpu/cpu0/cache")) {
        s.push_str(&format!(", {c}"));
    }
    s
}

/// The data and unified caches of one CPU from its sysfs folder (`index*/{level,type,size}`),
/// by level, e.g. ["L1d 32 KiB", "L2 1 MiB", "L3 35.8 MiB"]; empty where it is absent.
pub fn cpu_caches(dir: &std::path::Path) -> Vec<String> {
    let read = |p: std::path::PathBuf| std::fs::read_to_string(p).ok().map(|t| t.trim().to_string());
    let mut caches: Vec<(u32, String)> = std::fs::read_dir(dir)
        .map(|rd| rd.filter_map(|e| e.ok()).map(|e| e.path()).collect::<Vec<_>>())
        .unwrap_or_default()
        .into_iter()
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("index")))
        .filter_map(|p| {
            let level: u32 = read(p.join("level"))?.parse().ok()?;
            let kind = read(p.join("type"))?;
            let kib: f64 = read(p.join("size"))?.strip_suffix('K')?.parse().ok()?;
            let tag = match kind.as_str() {
                "Data" => "d",
                "Unified" => "",
                _ => return None,
            };
            let size = if kib >= 1024.0 {
                format!("{} MiB", (kib / 1024.0 * 10.0).round() / 10.0)
            } else {
                format!("{kib} KiB")
            };
            Some((level, format!("L{level}{tag} {size}")))
        })
        .collect();
    caches.sort();
    caches.into_iter().map(|(_, c)| c).collect()
}

/// The first `model name` value of a `/proc/cpuinfo` text.
pub fn cpu_model(cpuinfo: &str) -> Option<String> {
    cpuinfo
        .lines()
        .find_map(|l| l.split_once(':').filter(|(k, _)| k.trim() == "model name").map(|(_, v)| v.trim().to_string()))
        .filter(|m| !m.is_empty())
}

pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return f64::NAN;
    }
    let n = s.len();
    if n % 2 == 1 { s[n / 2] } else { 0.5 * (s[n / 2 - 1] + s[n / 2]) }
}

/// Run the bench over episode starts `inits` (cycled).
pub fn run(
    cfg: &BenchConfig,
    inits: &[EpisodeInit],
    mut progress: impl FnMut(usize, f64) + Send,
) -> Result<BenchReport, VecEnvError> {
    let mut next = 0usize;
    let mut hook = |_e: usize| {
        next += 1;
        EpisodeStart::new(inits[next % inits.len()].clone(), next as u64)
    };
    let mut venv = VecEnv::new(cfg.sim, cfg.num_envs, cfg.agents_per_env, cfg.threads, &mut hook)?;
    let max_obj = inits.iter().map(|i| i.scene.objects.num_objects).max().unwrap_or(0);
    let max_seg = inits.iter().map(|i| i.scene.map.segments.len()).max().unwrap_or(0);
    venv.reserve(max_obj, max_seg);
    let mut rng = Rng::new(0xBE9C);
    let mut actions = vec![0u16; cfg.num_envs * cfg.agents_per_env];
    let mut agent_sps = Vec::new();
    let mut env_sps = Vec::new();
    let mut agents_total = 0u64;
    let mut env_steps_total = 0u64;
    let (mut episodes, mut episode_steps) = (0u64, 0u64);
    venv.in_pool(|venv| {
        for rep in 0..=cfg.repeats {
            let t0 = Instant::now();
            let mut agent_steps = 0u64;
            for _ in 0..cfg.steps_per_repeat {
                for a in actions.iter_mut() {
                    *a = rng.below(crate::world::dynamics::NUM_ACTIONS as u64) as u16;
                }
                venv.step(&actions, &mut hook);
                agent_steps += venv.last_agent_steps();
                if rep > 0 {
                    episodes += venv.finished.len() as u64;
                    episode_steps += venv.finished.iter().map(|f| f.length as u64).sum::<u64>();
                }
            }
            let dt = t0.elapsed().as_secs_f64();
            // Repeat 0 is warm-up.
            if rep > 0 {
                agent_sps.push(agent_steps as f64 / dt);
                env_sps.push((cfg.steps_per_repeat * venv.num_envs()) as f64 / dt);
                agents_total += agent_steps;
                env_steps_total += (cfg.steps_per_repeat * venv.num_envs()) as u64;
                progress(rep, agent_steps as f64 / dt);
            }
        }
    });
    let heap_pages = crate::hugepages::status();
    drop(venv);
    let phase_s = phase_split(cfg, inits);
    Ok(BenchReport {
        agent_steps_per_s: agent_sps,
        env_steps_per_s: env_sps,
        mean_agents_per_env: agents_total as f64 / env_steps_total.max(1) as f64,
        episodes,
        mean_episode_len: episode_steps as f64 / episodes.max(1) as f64,
        phase_s,
        heap_pages,
    })
}

/// Single-thread seconds per agent-step of each phase.
fn phase_split(cfg: &BenchConfig, inits: &[EpisodeInit]) -> [f64; 3] {
    let num_worlds = cfg.num_envs.min(64);
    let mut worlds: Vec<World> = (0..num_worlds).map(|i| World::new(cfg.sim, &inits[i % inits.len()])).collect();
    let mut scratch: Vec<ObsScratch> = (0..num_worlds).map(|_| ObsScratch::default()).collect();
    let mut obs = vec![0.0f32; cfg.sim.obs.dim()];
    let mut rng = Rng::new(7);
    let mut actions = vec![0u16; cfg.agents_per_env.max(1)];
    let (mut t_adv, mut t_evt, mut t_obs) = (0.0f64, 0.0f64, 0.0f64);
    let mut agent_steps = 0u64;
    let steps = (cfg.steps_per_repeat / 2).max(20);
    for step in 0..steps {
        for (i, w) in worlds.iter_mut().enumerate() {
            if w.is_over() {
                w.reset(&inits[(i + step) % inits.len()]);
                scratch[i].invalidate();
            }
            let active = w.done.iter().filter(|d| !**d).count();
            agent_steps += active as u64;
            for a in actions.iter_mut() {
                *a = rng.below(91) as u16;
            }
            let t = Instant::now();
            w.advance(&actions);
            let t1 = Instant::now();
            w.detect_events();
            let t2 = Instant::now();
            for a in 0..w.num_agents().min(cfg.agents_per_env) {
                write_obs(w, a, &cfg.sim.obs, &mut obs, &mut scratch[i]);
            }
            let t3 = Instant::now();
            t_adv += (t1 - t).as_secs_f64();
            t_evt += (t2 - t1).as_secs_f64();
            t_obs += (t3 - t2).as_secs_f64();
        }
    }
    let n = agent_steps.max(1) as f64;
    [t_adv / n, t_evt / n, t_obs / n]
}

#[cfg(test)]
mod machine_tests {
    #[test]
    fn cpu_model_is_the_first_model_name() {
        let t = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\nprocessor\t: 1\nmodel name\t: other\n";
        assert_eq!(super::cpu_model(t).as_deref(), Some("AMD EPYC 7B13"));
        assert_eq!(super::cpu_model("processor\t: 0\n"), None);
        assert!(super::machine().contains(" cores"));
    }

    #[test]
    fn caches_come_from_sysfs_by_level_data_and_unified_only() {
        let dir = std::env::temp_dir().join(format!("tpsp-caches-{}", std::process::id()));
        for (i, level, kind, size) in [
            (0, "1", "Data", "32K"),
            (1, "1", "Instruction", "32K"),
            (2, "2", "Unified", "1024K"),
            (3, "3", "Unified", "36608K"),
        ] {
            let d = dir.join(format!("index{i}"));
            std::fs::create_dir_all(&d).unwrap();
            for (f, v) in [("level", level), ("type", kind), ("size", size)] {
                std::fs::write(d.join(f), format!("{v}\n")).unwrap();
            }
        }
        assert_eq!(super::cpu_caches(&dir), ["L1d 32 KiB", "L2 1 MiB", "L3 35.8 MiB"]);
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(super::cpu_caches(std::path::Path::new("/nonexistent")).is_empty());
    }
}
