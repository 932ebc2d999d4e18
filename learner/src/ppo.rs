//! The PPO update (paper Table 5), read top to bottom as in CleanRL's `ppo.py`: flatten the
//! batch to `b_*`, then for each epoch shuffle and walk minibatches `mb_*` — clipped surrogate,
//! value loss and entropy bonus, advantages normalised per minibatch, global-norm gradient clip
//! and AdamW.

use candle_core::{Device, Tensor};
use tpsp_policy::PolicyError;

/// Results of this module (candle errors convert into [`PolicyError`]).
pub type Result<T> = std::result::Result<T, PolicyError>;
use tpsp_policy::optim::AdamW;
use tpsp_policy::{Policy, log_prob_entropy};
use tpsp_sim::rng::Rng;

/// PPO hyper-parameters.
#[derive(Clone, Copy, Debug)]
pub struct PpoConfig {
    pub epochs: usize,
    pub minibatch_size: usize,
    pub clip: f32,
    pub vf_coef: f32,
    pub ent_coef: f32,
    pub max_grad_norm: f32,
}

/// A flattened batch `b_*` of N samples.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    pub obs_dim: usize,
    /// `[N][D]`
    pub obs: Vec<f32>,
    pub actions: Vec<u32>,
    pub logp: Vec<f32>,
    pub values: Vec<f32>,
    pub advantages: Vec<f32>,
    pub returns: Vec<f32>,
}

impl Batch {
    pub fn len(&self) -> usize {
        self.actions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
    pub fn clear(&mut self) {
        self.obs.clear();
        self.actions.clear();
        self.logp.clear();
        self.values.clear();
        self.advantages.clear();
        self.returns.clear();
    }
}

/// Means over the update's minibatches (namespaced `losses/…` in the logs).
#[derive(Clone, Copy, Debug, Default)]
pub struct PpoStats {
    pub policy_loss: f32,
    pub value_loss: f32,
    pub entropy: f32,
    pub approx_kl: f32,
    pub clipfrac: f32,
    pub explained_variance: f32,
    pub grad_norm: f32,
    pub minibatches: usize,
}

/// Reused minibatch buffers `mb_*`.
#[derive(Debug, Default)]
struct Minibatch {
    obs: Vec<f32>,
    actions: Vec<u32>,
    logp: Vec<f32>,
    adv: Vec<f32>,
    returns: Vec<f32>,
}

/// The clipped surrogate, value and entropy terms of one minibatch. Returns
/// (loss, policy loss, value loss, entropy, approx_kl, clipfrac) — the last five as scalars.
pub fn ppo_loss(
    logits: &Tensor,
    value: &Tensor,
    actions: &Tensor,
    old_logp: &Tensor,
    adv: &Tensor,
    returns: &Tensor,
    cfg: &PpoConfig,
) -> Result<(Tensor, [f32; 5])> {
    let (new_logp, entropy) = log_prob_entropy(logits, actions)?;
    let logratio = (&new_logp - old_logp)?;
    let ratio = logratio.exp()?;
    let pg1 = (adv.neg()? * &ratio)?;
    let pg2 = (adv.neg()? * ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip)?)?;
    let pg_loss = pg1.maximum(&pg2)?.mean_all()?;
    let v_loss = ((value - returns)?.sqr()?.mean_all()? * 0.5)?;
    let ent = entropy.mean_all()?;
    let loss = ((&pg_loss - (&ent * cfg.ent_coef as f64)?)? + (&v_loss * cfg.vf_coef as f64)?)?;
    // Diagnostics (CleanRL): approx_kl = mean((r − 1) − log r), clipfrac = mean(|r − 1| > ε).
    let approx_kl = ((&ratio - 1.0)? - &logratio)?.mean_all()?.to_scalar::<f32>()?;
    let clipfrac = (&ratio - 1.0)?
        .abs()?
        .gt(cfg.clip as f64)?
        .to_dtype(candle_core::DType::F32)?
        .mean_all()?
        .to_scalar::<f32>()?;
    Ok((loss, [pg_loss.to_scalar::<f32>()?, v_loss.to_scalar::<f32>()?, ent.to_scalar::<f32>()?, approx_kl, clipfrac]))
}

/// Explained variance of `values` as predictors of `returns`: 1 − Var[ret − v] / Var[ret].
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f32 {
    let n = returns.len().max(1) as f64;
    let mean = |x: &mut dyn Iterator<Item = f64>| x.sum::<f64>() / n;
    let mr = mean(&mut returns.iter().map(|&r| r as f64));
    let var_r = mean(&mut returns.iter().map(|&r| (r as f64 - mr).powi(2)));
    let diff: Vec<f64> = returns.iter().zip(values).map(|(&r, &v)| r as f64 - v as f64).collect();
    let md = diff.iter().sum::<f64>() / n;
    let var_d = diff.iter().map(|d| (d - md).powi(2)).sum::<f64>() / n;
    if var_r == 0.0 { f32::NAN } else { (1.0 - var_d / var_r) as f32 }
}

/// One PPO update of `policy` on `b`.
pub fn update(
    policy: &Policy,
    opt: &mut AdamW,
    b: &Batch,
    cfg: &PpoConfig,
    rng: &mut Rng,
    device: &Device,
) -> Result<PpoStats> {
    let n = b.len();
    let d = b.obs_dim;
    let mbs = cfg.minibatch_size.min(n).max(1);
    let mut idx: Vec<usize> = (0..n).collect();
    let mut mb = Minibatch::default();
    let mut st = PpoStats::default();
    for _epoch in 0..cfg.epochs {
        // Fisher–Yates with the run's stream.
        for i in (1..n).rev() {
            idx.swap(i, rng.below(i as u64 + 1) as usize);
        }
        for start in (0..n).step_by(mbs) {
            let end = (start + mbs).min(n);
            if end - start < 2 {
                continue;
            }
            mb.obs.clear();
            mb.actions.clear();
            mb.logp.clear();
            mb.adv.clear();
            mb.returns.clear();
            for &i in &idx[start..end] {
                mb.obs.extend_from_slice(&b.obs[i * d..(i + 1) * d]);
                mb.actions.push(b.actions[i]);
                mb.logp.push(b.logp[i]);
                mb.adv.push(b.advantages[i]);
                mb.returns.push(b.returns[i]);
            }
            // Advantages normalised per minibatch.
            let m = mb.adv.len() as f32;
            let mean = mb.adv.iter().sum::<f32>() / m;
            let std = (mb.adv.iter().map(|a| (a - mean) * (a - mean)).sum::<f32>() / (m - 1.0)).sqrt();
            for a in mb.adv.iter_mut() {
                *a = (*a - mean) / (std + 1e-8);
            }
            let k = end - start;
            let obs = Tensor::from_slice(&mb.obs, (k, d), device)?;
            let actions = Tensor::from_slice(&mb.actions, k, device)?;
            let old_logp = Tensor::from_slice(&mb.logp, k, device)?;
            let adv = Tensor::from_slice(&mb.adv, k, device)?;
            let returns = Tensor::from_slice(&mb.returns, k, device)?;
            let out = policy.forward(&obs)?;
            let (loss, [pl, vl, ent, kl, cf]) =
                ppo_loss(&out.logits, &out.value, &actions, &old_logp, &adv, &returns, cfg)?;
            let grads = loss.backward()?;
            let gn = opt.step(&grads, cfg.max_grad_norm)?;
            st.policy_loss += pl;
            st.value_loss += vl;
            st.entropy += ent;
            st.approx_kl += kl;
            st.clipfrac += cf;
            st.grad_norm += gn;
            st.minibatches += 1;
        }
    }
    let k = st.minibatches.max(1) as f32;
    st.policy_loss /= k;
    st.value_loss /= k;
    st.entropy /= k;
    st.approx_kl /= k;
    st.clipfrac /= k;
    st.grad_norm /= k;
    st.explained_variance = explained_variance(&b.values, &b.returns);
    Ok(st)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clipped_loss_golden() {
        let dev = Device::Cpu;
        // Two samples, two actions. logits give p = softmax([0, ln 3]) = [0.25, 0.75].
        let l = (3.0f32).ln();
        let logits = Tensor::from_slice(&[0.0f32, l, 0.0, l], (2, 2), &dev).unwrap();
        let actions = Tensor::from_slice(&[1u32, 0], 2, &dev).unwrap();
        // Old probs 0.5 for both → ratios 1.5 and 0.5.
        let old = Tensor::from_slice(&[0.5f32.ln(), 0.5f32.ln()], 2, &dev).unwrap();
        let adv = Tensor::from_slice(&[1.0f32, 1.0], 2, &dev).unwrap();
        let value = Tensor::from_slice(&[1.0f32, 0.0], 2, &dev).unwrap();
        let ret = Tensor::from_slice(&[0.0f32, 0.0], 2, &dev).unwrap();
        let cfg =
            PpoConfig { epochs: 1, minibatch_size: 2, clip: 0.2, vf_coef: 0.5, ent_coef: 0.0, max_grad_norm: 0.5 };
        let (_, [pl, vl, _ent, kl, cf]) = ppo_loss(&logits, &value, &actions, &old, &adv, &ret, &cfg).unwrap();
        // Sample 0: r = 1.5, A = 1: max(−1.5, −1.2) = −1.2. Sample 1: r = 0.5: max(−0.5, −0.8) = −0.5.
        assert!((pl - (-1.2 - 0.5) / 2.0).abs() < 1e-5, "{pl}");
        // Value loss: 0.5·mean([1, 0]) = 0.25.
        assert!((vl - 0.25).abs() < 1e-6);
        // Both ratios are outside [0.8, 1.2].
        assert_eq!(cf, 1.0);
        // approx_kl = mean((r − 1) − ln r) = ((0.5 − ln 1.5) + (−0.5 − ln 0.5)) / 2
        let want = ((0.5 - 1.5f32.ln()) + (-0.5 - 0.5f32.ln())) / 2.0;
        assert!((kl - want).abs() < 1e-5);
    }

    #[test]
    fn explained_variance_cases() {
        assert!((explained_variance(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]) - 1.0).abs() < 1e-6);
        assert!(explained_variance(&[0.0, 0.0, 0.0], &[1.0, 2.0, 3.0]).abs() < 1e-6);
    }
}
