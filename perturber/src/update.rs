//! REINFORCE on the threat difference Δξ (paper eqs. 15–17; ARCHITECTURE §7), and the buffer
//! rule.
//!
//! One [`Reinforce::update`] on a batch of S scenes, each with the sample (z_raw and the
//! selected slots) drawn for it:
//!
//! ```text
//! Â_s   = (Δξ_s − mean Δξ) / (std Δξ + ε)          population std, ε = 1e-8
//! L     = −mean_s(Â_s · log p_φ(z_raw_s | E_K, h)) − c_ent · mean_s H_s      c_ent = 0.01
//! φ    ← Adam(φ, clip_global_norm(∇L, 0.5)),  lr 1e-4, weight decay 0
//! ```
//!
//! The forward pass is recomputed with the *stored* selections, so log p is the density of the
//! sample under the objects it actually perturbed. A non-finite loss or gradient leaves φ
//! unchanged and is an error.
//!
//! [`buffer_candidates`]: the perturbed scenes worth keeping in buffer B — Δξ > 0 and ξ_per in
//! the top 25% of the batch *(ours)*.

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use tpsp_policy::optim::{AdamW, AdamWConfig, grad_norm};

use crate::batch::FeatureBatch;
use crate::dist::{Sample, Z_DIM, log_prob_tensor, squashed_entropy_tensor};
use crate::features::SceneFeatures;
use crate::net::{GNet, GNetConfig};
use crate::select::Selection;
use crate::{PerturberError, Result};

/// Share of an update batch, by ξ_per, whose scenes may enter buffer B.
pub const BUFFER_TOP_FRACTION: f32 = 0.25;

/// REINFORCE hyper-parameters (paper Table 4).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReinforceConfig {
    /// Adam learning rate (default 1e-4).
    pub lr: f64,
    /// Entropy coefficient c_ent (default 0.01).
    pub entropy_coef: f32,
    /// Global gradient-norm clip (default 0.5; 0 disables).
    pub max_grad_norm: f32,
    /// ε in the advantage normalisation (default 1e-8).
    pub adv_eps: f32,
}

impl Default for ReinforceConfig {
    fn default() -> Self {
        ReinforceConfig { lr: 1e-4, entropy_coef: 0.01, max_grad_norm: 0.5, adv_eps: 1e-8 }
    }
}

impl ReinforceConfig {
    /// Check every field; all problems are reported together.
    pub fn validate(&self) -> Result<()> {
        let mut errs = Vec::new();
        if !(self.lr.is_finite() && self.lr > 0.0) {
            errs.push(format!("train.lr must be finite and > 0, got {}", self.lr));
        }
        for (k, v) in [("entropy_coef", self.entropy_coef), ("max_grad_norm", self.max_grad_norm)] {
            if !(v.is_finite() && v >= 0.0) {
                errs.push(format!("train.{k} must be finite and >= 0, got {v}"));
            }
        }
        if !(self.adv_eps.is_finite() && self.adv_eps > 0.0) {
            errs.push(format!("train.adv_eps must be finite and > 0, got {}", self.adv_eps));
        }
        if errs.is_empty() { Ok(()) } else { Err(PerturberError::Config(errs)) }
    }
}

/// What one update did (namespaced `perturber/…` in the logs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    /// L, the loss minimised.
    pub loss: f32,
    /// −mean(Â · log p), the policy-gradient part of L.
    pub pg_loss: f32,
    /// mean H over the batch (Gaussian entropy of z_raw over the used dimensions).
    pub entropy: f32,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    /// Mean |μ| over the used dimensions (before the step).
    pub mu_abs_mean: f32,
    /// Mean log σ over the used dimensions (before the step).
    pub log_std_mean: f32,
    /// Mean Δξ of the batch.
    pub dxi_mean: f32,
    /// Population std of Δξ.
    pub dxi_std: f32,
    /// Scenes in the batch.
    pub num_samples: usize,
    /// Updates taken so far, this one included.
    pub num_updates: u64,
}

/// The G_φ trainer: the network, its Adam state and reused batch buffers.
#[derive(Debug)]
pub struct Reinforce {
    pub(crate) net: GNet,
    pub(crate) opt: AdamW,
    pub(crate) cfg: ReinforceConfig,
    pub(crate) num_updates: u64,
    batch: FeatureBatch,
}

/// Mean and population std of `v`.
fn mean_std(v: &[f32]) -> (f32, f32) {
    let n = v.len().max(1) as f64;
    let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
    let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean as f32, var.sqrt() as f32)
}

/// Â = (Δξ − mean Δξ) / (std Δξ + ε), with the population std.
pub fn normalized_advantages(dxi: &[f32], eps: f32) -> Vec<f32> {
    let (mean, std) = mean_std(dxi);
    dxi.iter().map(|&d| (d - mean) / (std + eps)).collect()
}

/// Indices (ascending) of the scenes with Δξ > 0 whose ξ_per is among the ⌈n/4⌉ highest of the
/// batch ([`buffer_candidates_top`] with [`BUFFER_TOP_FRACTION`]).
pub fn buffer_candidates(xi_per: &[f32], dxi: &[f32]) -> Vec<usize> {
    buffer_candidates_top(xi_per, dxi, BUFFER_TOP_FRACTION)
}

/// Indices (ascending) of the scenes with Δξ > 0 whose ξ_per is among the ⌈n·top_fraction⌉
/// highest of the batch (`top_fraction` clamped to [0, 1], NaN = 0; ties: lower index first;
/// NaN ξ_per ranks last and is never a candidate). Pairs beyond the shorter slice are ignored.
pub fn buffer_candidates_top(xi_per: &[f32], dxi: &[f32], top_fraction: f32) -> Vec<usize> {
    let n = xi_per.len().min(dxi.len());
    let frac = if top_fraction.is_nan() { 0.0 } else { top_fraction.clamp(0.0, 1.0) };
    let top = ((n as f64 * frac as f64).ceil() as usize).min(n);
    let xi = |i: usize| if xi_per[i].is_nan() { f32::NEG_INFINITY } else { xi_per[i] };
    let mut idx: Vec<usize> = (0..n).collect();
    idx.sort_by(|&a, &b| xi(b).total_cmp(&xi(a)));
    let mut out: Vec<usize> = idx[..top].iter().copied().filter(|&i| dxi[i] > 0.0 && !xi_per[i].is_nan()).collect();
    out.sort_unstable();
    out
}

impl Reinforce {
    /// A fresh G_φ (seeded) with Adam = AdamW at weight decay 0.
    pub fn new(net_cfg: GNetConfig, cfg: ReinforceConfig, seed: u64, device: &Device) -> Result<Reinforce> {
        cfg.validate()?;
        let net = GNet::new(net_cfg, seed, device)?;
        let opt = AdamW::new(net.named_vars()?, AdamWConfig { lr: cfg.lr, weight_decay: 0.0, ..Default::default() })?;
        Ok(Reinforce { net, opt, cfg, num_updates: 0, batch: FeatureBatch::default() })
    }

    /// G_φ.
    pub fn net(&self) -> &GNet {
        &self.net
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &ReinforceConfig {
        &self.cfg
    }

    /// Updates taken (restored from a checkpoint).
    pub fn num_updates(&self) -> u64 {
        self.num_updates
    }

    /// One REINFORCE step on S scenes: `features[s]`, z_π̄ rows `z_pi` (S × latent_in, ignored
    /// without the policy feature), the `samples[s]` drawn for them, and their Δξ.
    pub fn update(
        &mut self,
        features: &[SceneFeatures],
        z_pi: &[f32],
        samples: &[Sample],
        dxi: &[f32],
    ) -> Result<UpdateStats> {
        let s = features.len();
        if s == 0 || samples.len() != s || dxi.len() != s {
            return Err(PerturberError::Input(format!(
                "an update needs ≥ 1 scene and as many samples and Δξ: {s} scenes, {} samples, {} Δξ",
                samples.len(),
                dxi.len()
            )));
        }
        if let Some(i) = dxi.iter().position(|d| !d.is_finite()) {
            return Err(PerturberError::Input(format!("dxi[{i}] = {} is not finite", dxi[i])));
        }
        if let Some(i) = samples.iter().position(|x| x.z_raw.iter().any(|v| !v.is_finite())) {
            return Err(PerturberError::Input(format!("samples[{i}].z_raw is not finite")));
        }
        let dev = self.net.device().clone();
        self.batch.fill(features)?;
        let selections: Vec<Selection> = samples.iter().map(|x| x.selection).collect();
        let out = self.net.forward(&self.batch, z_pi, Some(&selections))?;
        let z_raw: Vec<f32> = samples.iter().flat_map(|x| x.z_raw).collect();
        let z_raw = Tensor::from_vec(z_raw, (s, Z_DIM), &dev)?;
        let logp = log_prob_tensor(&z_raw, &out.mu, &out.log_std, &out.mask)?;
        // The entropy bonus is on the perturbation z itself (ARCHITECTURE §7 "H_z"), estimated by
        // reparameterised draws: the Gaussian entropy of z_raw would reward σ growing without
        // bound (Adam turns its small constant gradient into full-size steps), saturating tanh.
        // Drawn from a stream keyed by the update count, so a resumed checkpoint draws the same.
        let mut rng = tpsp_sim::rng::Rng::stream(0x5EED_0E27, self.num_updates);
        let eps: Vec<f32> = (0..s * Z_DIM).map(|_| rng.normal() as f32).collect();
        let eps = Tensor::from_vec(eps, (s, Z_DIM), &dev)?;
        let entropy = squashed_entropy_tensor(&out.mu, &out.log_std, &eps, &out.mask)?.mean_all()?;
        let adv = Tensor::from_vec(normalized_advantages(dxi, self.cfg.adv_eps), s, &dev)?;
        let pg_loss = (adv * logp)?.mean_all()?.neg()?;
        let loss = (&pg_loss - (&entropy * self.cfg.entropy_coef as f64)?)?;
        let loss_v = loss.to_scalar::<f32>()?;
        if !loss_v.is_finite() {
            return Err(PerturberError::NonFinite { what: "loss" });
        }
        let grads = loss.backward()?;
        let norm = grad_norm(self.opt.vars(), &grads)?;
        if !norm.is_finite() {
            return Err(PerturberError::NonFinite { what: "gradient norm" });
        }
        self.opt.step(&grads, self.cfg.max_grad_norm)?;
        self.num_updates += 1;

        let used = out.mask.sum_all()?.to_scalar::<f32>()?.max(1.0);
        let masked_mean = |t: &Tensor| -> Result<f32> { Ok((t * &out.mask)?.sum_all()?.to_scalar::<f32>()? / used) };
        let (dxi_mean, dxi_std) = mean_std(dxi);
        Ok(UpdateStats {
            loss: loss_v,
            pg_loss: pg_loss.to_scalar()?,
            entropy: entropy.to_scalar()?,
            grad_norm: norm,
            mu_abs_mean: masked_mean(&out.mu.abs()?)?,
            log_std_mean: masked_mean(&out.log_std)?,
            dxi_mean,
            dxi_std,
            num_samples: s,
            num_updates: self.num_updates,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dist::{sample_raw, squash, zmax_vector};
    use crate::testutil::{random_features, random_z_pi, tiny_cfg};
    use tpsp_sim::ZMax;
    use tpsp_sim::rng::Rng;

    #[test]
    fn advantages_golden() {
        // mean 2.5, population std √1.25 = 1.1180340.
        let a = normalized_advantages(&[1.0, 2.0, 3.0, 4.0], 1e-8);
        let want = [-1.341_640_8, -0.447_213_6, 0.447_213_6, 1.341_640_8];
        assert!(a.iter().zip(want).all(|(x, w)| (x - w).abs() < 1e-5), "{a:?}");
        // Constant Δξ: all zero, not NaN.
        assert_eq!(normalized_advantages(&[0.3; 5], 1e-8), vec![0.0; 5]);
    }

    #[test]
    fn buffer_candidates_on_a_known_batch() {
        // n = 10 → the top ⌈2.5⌉ = 3 by ξ_per are scenes 0 (0.9), 5 (0.8) and 8 (0.75); scene 5
        // has Δξ < 0. Scene 9 has the largest Δξ but a low ξ_per.
        let xi = [0.9, 0.1, 0.5, 0.7, 0.3, 0.8, 0.2, 0.6, 0.75, 0.05];
        let dxi = [0.1, 0.5, -0.2, 0.3, 0.4, -0.1, 0.2, 0.0, 0.2, 0.9];
        assert_eq!(buffer_candidates(&xi, &dxi), vec![0, 8]);
        // n = 8 → top 2 (0 and 5): only 0. Δξ = 0 does not count.
        assert_eq!(buffer_candidates(&xi[..8], &dxi[..8]), vec![0]);
        assert_eq!(buffer_candidates(&[0.5], &[0.0]), Vec::<usize>::new());
        assert_eq!(buffer_candidates(&[0.5], &[0.01]), vec![0]);
        assert!(buffer_candidates(&[], &[]).is_empty());
        // Ties at the cut keep the lower index; NaN ranks last.
        assert_eq!(buffer_candidates(&[0.4, f32::NAN, 0.4, 0.4], &[1.0, 1.0, 1.0, 1.0]), vec![0]);
        // Other fractions: top half of 10 = 5 (0, 5, 8, 3, 7) → Δξ > 0 for 0, 8, 3; none; all.
        assert_eq!(buffer_candidates_top(&xi, &dxi, 0.5), vec![0, 3, 8]);
        assert!(buffer_candidates_top(&xi, &dxi, 0.0).is_empty());
        assert_eq!(buffer_candidates_top(&xi, &dxi, 1.0), vec![0, 1, 3, 4, 6, 8, 9]);
    }

    /// Δξ = −‖z − z*‖ over the used dimensions pulls λ·z_max ⊙ tanh(μ) toward z*.
    /// Two network seeds; the distance must fall below a quarter of its start and stay there
    /// (the σ floor, `net::LOG_STD_MIN`, is what keeps it there: without it σ collapses and G_φ
    /// drifts off the optimum again within a few hundred updates).
    #[test]
    fn reinforce_moves_mu_toward_a_synthetic_optimum() {
        for net_seed in [11, 13] {
            reinforce_toward_optimum(net_seed);
        }
    }

    fn reinforce_toward_optimum(net_seed: u64) {
        let dev = Device::Cpu;
        let net_cfg = tiny_cfg();
        let cfg = ReinforceConfig { lr: 1e-3, ..ReinforceConfig::default() };
        let mut tr = Reinforce::new(net_cfg, cfg, net_seed, &dev).unwrap();
        let feats: Vec<SceneFeatures> = (0..32).map(|i| random_features(i % 6, 1 + i % 5, i as u64)).collect();
        let z_pi = random_z_pi(feats.len(), net_cfg.latent_in, 5);
        let zmax = zmax_vector(&ZMax::default());
        let z_star: [f32; Z_DIM] = std::array::from_fn(|d| if d % 2 == 0 { 0.6 } else { -0.4 } * zmax[d]);
        // Distance in units of z_max per dimension.
        let dist = |z: &[f32], mask: &[f32]| -> f32 {
            (0..Z_DIM).map(|d| mask[d] * ((z[d] - z_star[d]) / zmax[d]).powi(2)).sum::<f32>().sqrt()
        };
        // Mean distance of the deterministic z = z_max ⊙ tanh(μ) (λ = 1).
        let mean_dist = |tr: &Reinforce| -> f32 {
            let batch = FeatureBatch::from_features(&feats).unwrap();
            let out = tr.net().forward(&batch, &z_pi, None).unwrap();
            let (mu, mask): (Vec<Vec<f32>>, Vec<Vec<f32>>) = (out.mu.to_vec2().unwrap(), out.mask.to_vec2().unwrap());
            let rows = mu.iter().zip(&mask).map(|(m, k)| {
                let z: Vec<f32> = m.iter().zip(&zmax).map(|(v, a)| a * v.tanh()).collect();
                dist(&z, k)
            });
            rows.sum::<f32>() / feats.len() as f32
        };
        let before = mean_dist(&tr);
        let mut rng = Rng::new(3);
        let batch = FeatureBatch::from_features(&feats).unwrap();
        let mut late = Vec::new();
        for it in 0..400 {
            if it >= 200 && it % 50 == 0 {
                late.push(mean_dist(&tr));
            }
            let out = tr.net().forward(&batch, &z_pi, None).unwrap();
            let (mu, ls) = (out.mu.to_vec2::<f32>().unwrap(), out.log_std.to_vec2::<f32>().unwrap());
            let mut samples = Vec::new();
            let mut dxi = Vec::new();
            for (b, sel) in out.selections.iter().enumerate() {
                let mask = sel.z_mask();
                let z_raw = sample_raw(&mu[b], &ls[b], &mask, &mut rng).unwrap();
                dxi.push(-dist(&squash(&z_raw, 1.0, &zmax), &mask));
                samples.push(Sample { z_raw, selection: *sel });
            }
            let st = tr.update(&feats, &z_pi, &samples, &dxi).unwrap();
            assert!(st.loss.is_finite() && st.grad_norm.is_finite());
        }
        late.push(mean_dist(&tr));
        assert!(late.iter().all(|&d| d < 0.25 * before), "seed {net_seed}: distance to z* went {before} → {late:?}");
        assert_eq!(tr.num_updates(), 400);
    }

    /// Where Δξ grows with |z| (as a threat often does), REINFORCE pushes μ towards saturation;
    /// the soft bound keeps |μ| ≤ MU_MAX, so the squashed entropy keeps a gradient and the
    /// update stays finite and small (the unbounded μ of a 16M-step run ended deep in tanh's
    /// tail with gradient norms of 10⁸).
    #[test]
    fn mu_stays_bounded_when_saturation_pays() {
        let dev = Device::Cpu;
        let cfg = ReinforceConfig { lr: 1e-2, ..ReinforceConfig::default() };
        let mut tr = Reinforce::new(tiny_cfg(), cfg, 7, &dev).unwrap();
        let feats: Vec<SceneFeatures> = (0..32).map(|i| random_features(i % 6, 1 + i % 5, i as u64)).collect();
        let z_pi = random_z_pi(feats.len(), tiny_cfg().latent_in, 5);
        let zmax = zmax_vector(&ZMax::default());
        let batch = FeatureBatch::from_features(&feats).unwrap();
        let mut rng = Rng::new(9);
        let mut worst_norm = 0f32;
        let mut max_mu = 0f32;
        let mut entropy_per_dim = 0f32;
        for _ in 0..1000 {
            let out = tr.net().forward(&batch, &z_pi, None).unwrap();
            let used = out.mask.sum_all().unwrap().to_scalar::<f32>().unwrap() / feats.len() as f32;
            let (mu, ls) = (out.mu.to_vec2::<f32>().unwrap(), out.log_std.to_vec2::<f32>().unwrap());
            max_mu = mu.iter().flatten().fold(max_mu, |m, v| m.max(v.abs()));
            let mut samples = Vec::new();
            let mut dxi = Vec::new();
            for (b, sel) in out.selections.iter().enumerate() {
                let mask = sel.z_mask();
                let z_raw = sample_raw(&mu[b], &ls[b], &mask, &mut rng).unwrap();
                let z = squash(&z_raw, 1.0, &zmax);
                // Pays for the size of the perturbation: the more saturated, the better.
                dxi.push((0..Z_DIM).map(|d| mask[d] * (z[d] / zmax[d].max(1e-6)).abs()).sum::<f32>());
                samples.push(Sample { z_raw, selection: *sel });
            }
            let st = tr.update(&feats, &z_pi, &samples, &dxi).unwrap();
            worst_norm = worst_norm.max(st.grad_norm);
            entropy_per_dim = st.entropy / used;
        }
        let mu_bound = crate::net::MU_MAX;
        // (Without the bound μ reached 4,634 here and the entropy −8.7 per dimension.)
        assert!(max_mu <= mu_bound, "max |μ| {max_mu}");
        // At |μ| = 3 and σ = e⁻³ a dimension's squashed entropy is about −6.2; the floor, deep
        // in the tail, is about −13.8.
        assert!(entropy_per_dim > -8.0, "squashed entropy per used dimension {entropy_per_dim} (max |μ| {max_mu})");
        assert!(worst_norm < 1e4, "gradient norm reached {worst_norm}");
    }

    #[test]
    fn bad_updates_are_refused_without_a_step() {
        let mut tr = Reinforce::new(tiny_cfg(), ReinforceConfig::default(), 1, &Device::Cpu).unwrap();
        let feats = [random_features(2, 1, 1), random_features(0, 1, 2)];
        let z_pi = random_z_pi(2, 6, 1);
        let ok = [Sample::default(), Sample::default()];
        assert!(tr.update(&feats, &z_pi, &ok[..1], &[0.0, 1.0]).is_err());
        assert!(tr.update(&feats, &z_pi, &ok, &[0.0, f32::NAN]).is_err());
        let mut nan = ok;
        nan[0].z_raw[3] = f32::INFINITY;
        assert!(tr.update(&feats, &z_pi, &nan, &[0.0, 1.0]).is_err());
        let mut padded = ok;
        padded[1].selection = Selection::new(&[0]).unwrap();
        assert!(tr.update(&feats, &z_pi, &padded, &[0.0, 1.0]).is_err());
        assert_eq!(tr.num_updates(), 0);
        let st = tr.update(&feats, &z_pi, &ok, &[0.0, 1.0]).unwrap();
        assert_eq!((st.num_samples, st.num_updates), (2, 1));
        assert!(ReinforceConfig { lr: 0.0, adv_eps: -1.0, ..Default::default() }.validate().is_err());
    }
}
