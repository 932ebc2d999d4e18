//! `cargo run --release -p tpsp-policy --example policy_bench [-- --repeats N] [--naive] [--inherit-env] [--dump-obs FILE]`
//!
//! Figures for π_θ on the default layout (D = 998), medians over repeats, on the global rayon
//! pool (2 threads; candle's matmul follows `RAYON_NUM_THREADS`, else the physical core count):
//!
//! - inference: `Policy::act` (forward + seeded sampling) and the bare forward, µs per call at
//!   batch 128 and 512 (and `act` on a 1-thread pool, as an actor sharing its cores would run);
//! - one PPO-style training step at minibatch 4096 and 6400: forward, `log_prob_entropy`,
//!   clipped surrogate + 0.5 · value loss − 0.01 · entropy, backward, global-norm clip to 0.5,
//!   candle-nn AdamW (lr 3e-4) step; samples/s. The minibatch tensors are built beforehand.
//!
//! Observations come from the simulator (generated scenes of every family, random actions), so
//! the partner / road padding is realistic. `--naive` also times the same network written with
//! stock candle ops (per-slot Linear, candle tanh, masked max), for comparison. `--dump-obs FILE`
//! writes the observation rows as raw little-endian f32 for `bench/ppo_torch.py --obs FILE`.
//!
//! The process environment matters on a 2-core host, and can only be set before start-up, so
//! unless `--inherit-env` is given the bench re-runs itself with [`TUNED_ENV`]:
//! - `CANDLE_NUM_THREADS=1`: candle's element-wise ops then run inline. Otherwise candle 0.11
//!   runs them on its own spinning "barrier pool", which competes with rayon (matmul and the
//!   fused kernels) for the two cores; backward was about 1.7× slower that way.
//! - glibc `MALLOC_MMAP_THRESHOLD_` / `MALLOC_TRIM_THRESHOLD_`: keep freed multi-MB tensor
//!   buffers in the heap instead of returning them, which otherwise costs a page fault per 4 KiB
//!   on every fresh activation buffer.

use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{D, DType, Device, Module, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use tpsp_policy::{Policy, PolicyConfig, clip_grad_norm, log_prob_entropy};
use tpsp_sim::config::{ObsLayout, SimConfig};
use tpsp_sim::perturb::{Perturbation, apply};
use tpsp_sim::rng::Rng;
use tpsp_sim::source::SceneSource;
use tpsp_sim::vec_env::{EpisodeStart, VecEnv};

const THREADS: usize = 2;

/// Environment the bench re-runs itself with (see the module docs); the learner should be
/// started with the same.
const TUNED_ENV: [(&str, &str); 3] =
    [("CANDLE_NUM_THREADS", "1"), ("MALLOC_MMAP_THRESHOLD_", "33554432"), ("MALLOC_TRIM_THRESHOLD_", "4294967295")];

/// Re-run this binary with [`TUNED_ENV`] unless told not to; `Some(code)` when it did.
fn rerun_tuned(args: &[String]) -> Result<Option<i32>> {
    if args.iter().any(|a| a == "--inherit-env") || std::env::var_os("TPSP_BENCH_TUNED").is_some() {
        return Ok(None);
    }
    let exe = std::env::current_exe().context("locating the bench binary")?;
    let mut cmd = std::process::Command::new(exe);
    cmd.args(&args[1..]).env("TPSP_BENCH_TUNED", "1");
    for (k, v) in TUNED_ENV {
        cmd.env(k, v);
    }
    let status = cmd.status().context("re-running the bench with the tuned environment")?;
    Ok(Some(status.code().unwrap_or(1)))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// Median seconds per call of `f` over `repeats` timed groups of `iters` calls (after a warm-up).
fn time(repeats: usize, iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    for _ in 0..iters.max(2) {
        f()?;
    }
    let mut per_call = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let t = Instant::now();
        for _ in 0..iters {
            f()?;
        }
        per_call.push(t.elapsed().as_secs_f64() / iters as f64);
    }
    Ok(median(per_call))
}

/// `rows` observation rows from the simulator: envs over generated scenes, random actions.
fn sim_observations(rows: usize) -> Result<Vec<f32>> {
    let src = SceneSource::parse("gen:*@0..200")?;
    let inits = (0..src.len()).map(|i| Ok(apply(&src.get(i)?, &Perturbation::ZERO)?)).collect::<Result<Vec<_>>>()?;
    let num_envs = 640;
    let mut next = 0usize;
    let mut hook = |_e: usize| {
        next += 1;
        EpisodeStart::new(inits[next % inits.len()].clone(), next as u64)
    };
    let cfg = SimConfig::default();
    let mut venv = VecEnv::new(cfg, num_envs, 1, THREADS, &mut hook)?;
    let mut rng = Rng::new(1);
    let mut actions = vec![0u16; num_envs];
    let mut obs = Vec::with_capacity(rows * cfg.obs.dim());
    while obs.len() < rows * cfg.obs.dim() {
        for _ in 0..7 {
            actions.iter_mut().for_each(|a| *a = rng.below(tpsp_policy::NUM_ACTIONS as u64) as u16);
            venv.step(&actions, &mut hook);
        }
        obs.extend_from_slice(&venv.obs);
    }
    obs.truncate(rows * cfg.obs.dim());
    Ok(obs)
}

fn slot_occupancy(obs: &[f32], l: &ObsLayout) -> (f64, f64) {
    let d = l.dim();
    let rows = obs.len() / d;
    let count = |off: usize, n: usize, f: usize| -> usize {
        obs.chunks_exact(d)
            .map(|r| (0..n).filter(|s| r[off + s * f..off + (s + 1) * f].iter().any(|&v| v != 0.0)).count())
            .sum()
    };
    let p = count(l.partner_offset(), l.num_partners, ObsLayout::PARTNER_DIM);
    let r = count(l.road_offset(), l.num_roads, ObsLayout::ROAD_DIM);
    (p as f64 / rows as f64, r as f64 / rows as f64)
}

/// Stock-candle reference of the same network (for `--naive`).
struct Naive {
    w: std::collections::HashMap<String, Tensor>,
    layout: ObsLayout,
}

impl Naive {
    fn new(p: &Policy) -> Result<Naive> {
        let vars = p.varmap().data().lock().map_err(|_| anyhow::anyhow!("poisoned"))?;
        let w = vars.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
        Ok(Naive { w, layout: p.config().layout })
    }
    fn lin(&self, name: &str) -> Result<candle_nn::Linear> {
        let w = self.w.get(&format!("{name}.weight")).context("weight")?.clone();
        let b = self.w.get(&format!("{name}.bias")).context("bias")?.clone();
        Ok(candle_nn::Linear::new(w, Some(b)))
    }
    fn pool(&self, obs: &Tensor, name: &str, off: usize, n: usize, f: usize) -> Result<Tensor> {
        let rows = obs.dim(0)?;
        let x = obs.narrow(1, off, n * f)?.contiguous()?.reshape((rows * n, f))?;
        let h = self.lin(name)?.forward(&x)?.tanh()?.reshape((rows, n, ()))?;
        let valid = x.abs()?.max(D::Minus1)?.gt(0.0)?.reshape((rows, n, 1))?;
        let neg = Tensor::full(-1e9f32, h.shape(), obs.device())?;
        let pooled = valid.broadcast_as(h.shape())?.where_cond(&h, &neg)?.max(1)?;
        Ok(pooled.broadcast_mul(&valid.to_dtype(DType::F32)?.max(1)?)?)
    }
    fn forward(&self, obs: &Tensor) -> Result<(Tensor, Tensor)> {
        let l = &self.layout;
        let ego = self.lin("ego")?.forward(&obs.narrow(1, 0, ObsLayout::EGO_DIM)?.contiguous()?)?.tanh()?;
        let p = self.pool(obs, "partner", l.partner_offset(), l.num_partners, ObsLayout::PARTNER_DIM)?;
        let r = self.pool(obs, "road", l.road_offset(), l.num_roads, ObsLayout::ROAD_DIM)?;
        let z = self.lin("fuse")?.forward(&Tensor::cat(&[&ego, &p, &r], 1)?)?.tanh()?;
        Ok((self.lin("actor")?.forward(&z)?, self.lin("critic")?.forward(&z)?.squeeze(1)?))
    }
}

/// Minibatch tensors for one PPO step.
struct Minibatch {
    obs: Tensor,
    actions: Tensor,
    old_logp: Tensor,
    adv: Tensor,
    returns: Tensor,
}

fn minibatch(obs: &[f32], rows: usize, d: usize, rng: &mut Rng) -> Result<Minibatch> {
    let dev = Device::Cpu;
    let f = |rng: &mut Rng, scale: f64| -> Vec<f32> { (0..rows).map(|_| (rng.normal() * scale) as f32).collect() };
    let actions: Vec<u32> = (0..rows).map(|_| rng.below(tpsp_policy::NUM_ACTIONS as u64) as u32).collect();
    Ok(Minibatch {
        obs: Tensor::from_slice(&obs[..rows * d], (rows, d), &dev)?,
        actions: Tensor::from_vec(actions, rows, &dev)?,
        old_logp: Tensor::from_vec(f(rng, 0.05).iter().map(|x| x - 4.51).collect::<Vec<_>>(), rows, &dev)?,
        adv: Tensor::from_vec(f(rng, 1.0), rows, &dev)?,
        returns: Tensor::from_vec(f(rng, 1.0), rows, &dev)?,
    })
}

/// PPO loss: clipped surrogate + 0.5 · value loss − 0.01 · entropy (advantages normalised).
fn ppo_loss(logits: &Tensor, value: &Tensor, mb: &Minibatch) -> Result<Tensor> {
    let (logp, entropy) = log_prob_entropy(logits, &mb.actions)?;
    let adv = mb.adv.broadcast_sub(&mb.adv.mean_all()?)?;
    let std = adv.sqr()?.mean_all()?.sqrt()?;
    let adv = adv.broadcast_div(&(std + 1e-8)?)?;
    let ratio = (logp - &mb.old_logp)?.exp()?;
    let s1 = ratio.mul(&adv)?;
    let s2 = ratio.clamp(0.8f32, 1.2f32)?.mul(&adv)?;
    let pg = s1.minimum(&s2)?.mean_all()?.neg()?;
    let v_loss = ((value - &mb.returns)?.sqr()?.mean_all()? * 0.5)?;
    Ok(((pg + (v_loss * 0.5)?)? - (entropy.mean_all()? * 0.01)?)?)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if let Some(code) = rerun_tuned(&args)? {
        std::process::exit(code);
    }
    let repeats = args
        .iter()
        .position(|a| a == "--repeats")
        .and_then(|i| args.get(i + 1))
        .map(|s| s.parse::<usize>())
        .transpose()
        .context("--repeats N")?
        .unwrap_or(9)
        .max(7);
    let naive = args.iter().any(|a| a == "--naive");
    rayon::ThreadPoolBuilder::new().num_threads(THREADS).build_global().context("rayon pool")?;
    let cfg = PolicyConfig::default();
    let d = cfg.layout.dim();
    let policy = Policy::new(cfg, 0, &Device::Cpu)?;
    eprintln!("collecting 6400 observation rows from the simulator ...");
    let obs = sim_observations(6400)?;
    if let Some(path) = args.iter().position(|a| a == "--dump-obs").and_then(|i| args.get(i + 1)) {
        let bytes: Vec<u8> = obs.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(path, bytes).with_context(|| format!("writing {path}"))?;
        eprintln!("wrote {} rows of {d} f32 to {path}", obs.len() / d);
    }
    let (occ_p, occ_r) = slot_occupancy(&obs, &cfg.layout);
    let env: Vec<String> =
        TUNED_ENV.iter().map(|(k, _)| format!("{k}={}", std::env::var(k).unwrap_or_else(|_| "unset".into()))).collect();
    println!(
        "policy_bench: D = {d}, {} params, rayon {} threads, candle matmul threads {}, {repeats} repeats (medians)",
        policy.num_params(),
        rayon::current_num_threads(),
        candle_core::utils::get_num_threads()
    );
    println!("  env: {}", env.join(" "));
    println!(
        "  observations: {occ_p:.1} / {} partner slots and {occ_r:.1} / {} road slots valid on average",
        cfg.layout.num_partners, cfg.layout.num_roads
    );

    let mut rng = Rng::new(5);
    let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build().context("1-thread pool")?;
    for batch in [128usize, 512] {
        let (mut a, mut lp, mut v) = (vec![0u16; batch], vec![0f32; batch], vec![0f32; batch]);
        let act = time(repeats, 50, || Ok(policy.act(&obs[..batch * d], batch, &mut rng, &mut a, &mut lp, &mut v)?))?;
        let t = Tensor::from_slice(&obs[..batch * d], (batch, d), &Device::Cpu)?;
        let fwd = time(repeats, 50, || {
            policy.forward_detached(&t)?;
            Ok(())
        })?;
        // The same on one thread (an actor that keeps its other core for the simulator).
        let act1 = one_thread.install(|| {
            time(repeats, 50, || Ok(policy.act(&obs[..batch * d], batch, &mut rng, &mut a, &mut lp, &mut v)?))
        })?;
        print!(
            "  inference batch {batch:>4}: act {:>7.1} µs ({:>6.2} µs/row), forward {:>7.1} µs; act on 1 thread {:>7.1} µs",
            act * 1e6,
            act * 1e6 / batch as f64,
            fwd * 1e6,
            act1 * 1e6
        );
        if naive {
            let n = Naive::new(&policy)?;
            let nf = time(repeats, 10, || {
                n.forward(&t)?;
                Ok(())
            })?;
            print!(", stock-candle forward {:>8.1} µs", nf * 1e6);
        }
        println!();
    }

    let vars: Vec<Var> = policy.varmap().all_vars();
    let mut opt = AdamW::new(vars.clone(), ParamsAdamW { lr: 3e-4, ..Default::default() })?;
    for rows in [4096usize, 6400] {
        let mb = minibatch(&obs, rows, d, &mut rng)?;
        let mut norm = 0.0;
        let step = time(repeats, 2, || {
            let out = policy.forward(&mb.obs)?;
            let loss = ppo_loss(&out.logits, &out.value, &mb)?;
            let mut grads = loss.backward()?;
            norm = clip_grad_norm(&mut grads, &vars, 0.5)?;
            opt.step(&grads)?;
            Ok(())
        })?;
        print!(
            "  train step minibatch {rows:>4}: {:>7.2} ms, {:>8.0} samples/s (grad norm {norm:.3})",
            step * 1e3,
            rows as f64 / step
        );
        if naive {
            let n = Naive::new(&policy)?;
            let ns = time(repeats.min(7), 1, || {
                let (logits, value) = n.forward(&mb.obs)?;
                let loss = ppo_loss(&logits, &value, &mb)?;
                let mut grads = loss.backward()?;
                clip_grad_norm(&mut grads, &vars, 0.5)?;
                opt.step(&grads)?;
                Ok(())
            })?;
            print!(", stock-candle {:>8.2} ms ({:>7.0} samples/s)", ns * 1e3, rows as f64 / ns);
        }
        println!();
    }
    Ok(())
}
