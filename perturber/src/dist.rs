//! The perturbation distribution of G_φ (paper eqs. for μ, σ, z_raw and the bounded z):
//! z_raw ~ N(μ, diag σ²), z = λ·z_max ⊙ tanh(z_raw).
//!
//! z is a fixed vector of [`Z_DIM`] = 2K + 4 = 20 floats: for each selected position p < K,
//! (δv_p, δt_p) at [2p, 2p + 1], then the ego's (δs, δd, δψ, δv) at [`EGO_Z_OFFSET`]..; the
//! bounds follow [`ZMax::as_array`]. A mask (1 = used) hides the positions of objects that were
//! not selected (fewer than K valid objects); every density and entropy sums over the masked
//! dimensions only.
//!
//! - [`gaussian_log_prob`] / [`log_prob_tensor`]: log p(z_raw), the quantity REINFORCE
//!   differentiates (the tanh is a fixed bijection, so it changes no gradient in φ).
//! - [`gaussian_entropy`] / [`entropy_tensor`]: the entropy H of the Gaussian over z_raw (the
//!   squashed entropy has no closed form); the loss's −0.01·H.
//! - [`squashed_log_prob`]: log p(z) of the bounded z, with the Jacobian of z = a ⊙ tanh(z_raw),
//!   a = λ·z_max: log p(z) = log p(z_raw) − Σ log(a_d·(1 − tanh² z_raw_d)). A dimension with
//!   a_d = 0 is a point mass at 0 and is left out of the sum.
//! - [`to_perturbation`]: z plus the selected slots and their scene objects → a
//!   [`Perturbation`].

use candle_core::{D, Tensor};
use serde::{Deserialize, Serialize};
use tpsp_sim::perturb::{EgoPerturbation, MAX_SELECTED, ObjectPerturbation};
use tpsp_sim::rng::Rng;
use tpsp_sim::{Perturbation, ZMax};

use crate::features::N_MAX;
use crate::select::Selection;
use crate::{PerturberError, Result};

/// Floats of z (and of μ, log σ and the mask): 2K + 4.
pub const Z_DIM: usize = 2 * MAX_SELECTED + 4;
/// Index of the ego's δs in z.
pub const EGO_Z_OFFSET: usize = 2 * MAX_SELECTED;
/// ½·ln(2π).
const HALF_LN_TAU: f32 = 0.918_938_5;

/// What a proposal keeps for the REINFORCE update: the raw sample and the slots it perturbed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// z_raw (0 in unused positions).
    pub z_raw: [f32; Z_DIM],
    /// The perturbed object slots, in z order.
    pub selection: Selection,
}

/// z_max in z order: [δv, δt] per object position, then [δs, δd, δψ, δv].
pub fn zmax_vector(zmax: &ZMax) -> [f32; Z_DIM] {
    let a = zmax.as_array();
    std::array::from_fn(|d| if d < EGO_Z_OFFSET { a[d % 2] } else { a[2 + d - EGO_Z_OFFSET] })
}

/// Draw z_raw = μ + σ·ε for one row: one ε ~ N(0, 1) per dimension, all [`Z_DIM`] drawn in
/// order whatever the mask (so the stream does not depend on it); masked-out dimensions are 0.
pub fn sample_raw(mu: &[f32], log_std: &[f32], mask: &[f32; Z_DIM], rng: &mut Rng) -> Result<[f32; Z_DIM]> {
    check_row("mu", mu)?;
    check_row("log_std", log_std)?;
    let mut z = [0.0; Z_DIM];
    for d in 0..Z_DIM {
        let eps = rng.normal() as f32;
        if mask[d] > 0.0 {
            z[d] = mu[d] + log_std[d].exp() * eps;
        }
    }
    Ok(z)
}

/// z = λ·z_max ⊙ tanh(z_raw), |z_d| ≤ λ·z_max_d.
pub fn squash(z_raw: &[f32; Z_DIM], lambda: f32, zmax: &[f32; Z_DIM]) -> [f32; Z_DIM] {
    std::array::from_fn(|d| lambda * zmax[d] * z_raw[d].tanh())
}

/// log N(z_raw; μ, σ²) summed over the masked dimensions.
pub fn gaussian_log_prob(z_raw: &[f32], mu: &[f32], log_std: &[f32], mask: &[f32]) -> f32 {
    let mut lp = 0.0;
    for d in 0..mask.len().min(z_raw.len()).min(mu.len()).min(log_std.len()) {
        if mask[d] > 0.0 {
            let u = (z_raw[d] - mu[d]) * (-log_std[d]).exp();
            lp += -0.5 * u * u - log_std[d] - HALF_LN_TAU;
        }
    }
    lp
}

/// Entropy of N(μ, σ²) over the masked dimensions: Σ (½·ln(2πe) + log σ_d).
pub fn gaussian_entropy(log_std: &[f32], mask: &[f32]) -> f32 {
    log_std.iter().zip(mask).filter(|(_, m)| **m > 0.0).map(|(l, _)| 0.5 + HALF_LN_TAU + l).sum()
}

/// ln(1 − tanh² x), stable for large |x|: 2·(ln 2 − |x| − ln(1 + e^{−2|x|})).
fn log_one_minus_tanh2(x: f32) -> f32 {
    let a = x.abs();
    2.0 * (std::f32::consts::LN_2 - a - (-2.0 * a).exp().ln_1p())
}

/// log p(z) of the squashed z = λ·z_max ⊙ tanh(z_raw) (see the module docs), over the masked
/// dimensions with λ·z_max_d > 0.
pub fn squashed_log_prob(
    z_raw: &[f32],
    mu: &[f32],
    log_std: &[f32],
    mask: &[f32],
    lambda: f32,
    zmax: &[f32; Z_DIM],
) -> f32 {
    let mut lp = gaussian_log_prob(z_raw, mu, log_std, mask);
    for d in 0..mask.len().min(z_raw.len()).min(Z_DIM) {
        let a = lambda * zmax[d];
        if mask[d] > 0.0 && a > 0.0 {
            lp -= a.ln() + log_one_minus_tanh2(z_raw[d]);
        }
    }
    lp
}

/// Differentiable log p(z_raw) `[B]` of `z_raw`, `mu`, `log_std`, `mask`, each `[B, Z_DIM]`.
pub fn log_prob_tensor(z_raw: &Tensor, mu: &Tensor, log_std: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let u = ((z_raw - mu)? * log_std.neg()?.exp()?)?;
    let per_dim = ((u.sqr()? * -0.5)? - log_std)?.affine(1.0, -(HALF_LN_TAU as f64))?;
    Ok((per_dim * mask)?.sum(D::Minus1)?)
}

/// Differentiable entropy `[B]` of N(μ, σ²) over the masked dimensions (`[B, Z_DIM]` inputs).
pub fn entropy_tensor(log_std: &Tensor, mask: &Tensor) -> Result<Tensor> {
    Ok((log_std.affine(1.0, 0.5 + HALF_LN_TAU as f64)? * mask)?.sum(D::Minus1)?)
}

/// Differentiable single-sample estimate `[B]` of the entropy of the *squashed* z = λ·z_max ⊙
/// tanh(z_raw) over the masked dimensions, up to the constant Σ log(λ·z_max): with
/// z_raw = μ + σ·ε (reparameterised, `eps` `[B, Z_DIM]` of N(0, 1) draws),
/// H(z) ≈ Σ_d [log σ_d + ½ε_d² + ½ln 2π + log(1 − tanh²(z_raw_d))].
/// Unlike the Gaussian entropy of z_raw it does not grow without bound as σ does: once tanh
/// saturates, a wider z_raw spreads z no further, and the Jacobian term pays for it.
pub fn squashed_entropy_tensor(mu: &Tensor, log_std: &Tensor, eps: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let z_raw = (mu + (log_std.exp()? * eps)?)?;
    let jac = z_raw.tanh()?.sqr()?.affine(-1.0, 1.0 + 1e-6)?.log()?;
    let per_dim = ((log_std + (eps.sqr()? * 0.5)?)?.affine(1.0, HALF_LN_TAU as f64)? + jac)?;
    Ok((per_dim * mask)?.sum(D::Minus1)?)
}

/// The [`Perturbation`] of one scene: position p of `selection` is slot `selection.slots()[p]`,
/// whose scene object is `slot_obj[slot]`; (δv, δt) = z[2p], z[2p + 1]; the ego part is
/// z[16..20].
pub fn to_perturbation(z: &[f32; Z_DIM], selection: &Selection, slot_obj: &[u32; N_MAX]) -> Result<Perturbation> {
    let mut objects = [ObjectPerturbation::default(); MAX_SELECTED];
    for (p, &slot) in selection.slots().iter().enumerate() {
        objects[p] = ObjectPerturbation { obj: slot_obj[slot as usize], dv: z[2 * p], dt_s: z[2 * p + 1] };
    }
    let e = &z[EGO_Z_OFFSET..];
    let ego = EgoPerturbation { ds_m: e[0], dd_m: e[1], dpsi_rad: e[2], dv_mps: e[3] };
    Ok(Perturbation::new(&objects[..selection.len()], ego)?)
}

fn check_row(name: &str, v: &[f32]) -> Result<()> {
    if v.len() != Z_DIM {
        return Err(PerturberError::Input(format!("{name} has {} floats, want {Z_DIM}", v.len())));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn mask_first(n: usize) -> [f32; Z_DIM] {
        std::array::from_fn(|d| if d < n { 1.0 } else { 0.0 })
    }

    #[test]
    fn log_prob_and_entropy_golden() {
        // One dimension, μ = 0, σ = 1, z_raw = 0.5: log p = −0.125 − ½ln 2π = −1.0439385;
        // H = ½ ln(2πe) = 1.4189385.
        let (mut z, mu, mut ls) = ([0.0; Z_DIM], [0.0; Z_DIM], [0.0; Z_DIM]);
        z[0] = 0.5;
        let m = mask_first(1);
        assert!((gaussian_log_prob(&z, &mu, &ls, &m) - -1.043_938_5).abs() < 1e-6);
        assert!((gaussian_entropy(&ls, &m) - 1.418_938_5).abs() < 1e-6);
        // Squashed with λ = 0.2 and z_max = 2 (a δt slot): a = 0.4, 1 − tanh²(0.5) = 0.7864477,
        // log p(z) = −1.0439385 − ln(0.4 · 0.7864477) = −1.0439385 + 1.1565197 = 0.1125812.
        let zmax = zmax_vector(&ZMax::default());
        let mut m2 = [0.0; Z_DIM];
        m2[1] = 1.0;
        let mut z2 = [0.0; Z_DIM];
        z2[1] = 0.5;
        assert!((squashed_log_prob(&z2, &mu, &ls, &m2, 0.2, &zmax) - 0.112_581_2).abs() < 1e-5);
        // Two dimensions, μ = (0.1, −0.2), log σ = (−1, 0.5), z_raw = (0.3, −1):
        // −½(0.2/e⁻¹)² + 1 − ½ln 2π = −0.0667197 and −½(0.8/e^½)² − 0.5 − ½ln 2π = −1.5366599,
        // sum −1.6033796; H = 2·1.4189385 − 0.5 = 2.3378771. Masked-out dims change nothing.
        let mut mu2 = [7.0; Z_DIM];
        (z[0], z[1], mu2[0], mu2[1], ls[0], ls[1]) = (0.3, -1.0, 0.1, -0.2, -1.0, 0.5);
        ls[5] = 3.0;
        let m = mask_first(2);
        assert!((gaussian_log_prob(&z, &mu2, &ls, &m) - -1.603_379_6).abs() < 1e-5);
        assert!((gaussian_entropy(&ls, &m) - 2.337_877).abs() < 1e-5);
        // The tensor versions agree, row by row.
        let dev = Device::Cpu;
        let t = |v: &[f32; Z_DIM]| Tensor::from_slice(v, (1, Z_DIM), &dev).unwrap();
        let lp = log_prob_tensor(&t(&z), &t(&mu2), &t(&ls), &t(&m)).unwrap().to_vec1::<f32>().unwrap();
        assert!((lp[0] - -1.603_379_6).abs() < 1e-5, "{lp:?}");
        let h = entropy_tensor(&t(&ls), &t(&m)).unwrap().to_vec1::<f32>().unwrap();
        assert!((h[0] - 2.337_877).abs() < 1e-5);
    }

    #[test]
    fn squashed_density_integrates_to_one_and_is_stable() {
        // ∫ p(z) dz over z ∈ (−a, a) for one ego dimension (δs, z_max 4) at λ = 0.5, μ = 0.3,
        // σ = 0.7: midpoint rule in z.
        let zmax = zmax_vector(&ZMax::default());
        let d = EGO_Z_OFFSET;
        let a = 0.5 * zmax[d];
        let mut m = [0.0; Z_DIM];
        m[d] = 1.0;
        let (mut mu, mut ls) = ([0.0; Z_DIM], [0.0; Z_DIM]);
        mu[d] = 0.3;
        ls[d] = 0.7f32.ln();
        let n = 20_000;
        let mut total = 0.0f64;
        for i in 0..n {
            let zv = -a + (i as f32 + 0.5) * (2.0 * a / n as f32);
            let mut zr = [0.0; Z_DIM];
            zr[d] = (zv / a).atanh();
            total += (squashed_log_prob(&zr, &mu, &ls, &m, 0.5, &zmax) as f64).exp() * (2.0 * a / n as f32) as f64;
        }
        assert!((total - 1.0).abs() < 2e-3, "{total}");
        // Far in the tails the Jacobian term stays finite: ln(1 − tanh² 30) ≈ 2 ln 2 − 60.
        assert!((log_one_minus_tanh2(30.0) - (2.0 * std::f32::consts::LN_2 - 60.0)).abs() < 1e-4);
        assert!(log_one_minus_tanh2(-30.0).is_finite());
    }

    #[test]
    fn squashed_samples_stay_within_lambda_zmax() {
        let zmax = zmax_vector(&ZMax::default());
        let mut rng = Rng::new(5);
        let mask = [1.0; Z_DIM];
        for trial in 0..2000 {
            let scale = [0.0f32, 1.0, 30.0, 1e4, 1e30][trial % 5];
            let mu: Vec<f32> = (0..Z_DIM).map(|_| scale * (rng.normal() as f32)).collect();
            let ls: Vec<f32> = (0..Z_DIM).map(|_| (rng.normal() as f32) * 3.0).collect();
            let lambda = [0.2f32, 0.55, 1.0][trial % 3];
            let z = squash(&sample_raw(&mu, &ls, &mask, &mut rng).unwrap(), lambda, &zmax);
            for d in 0..Z_DIM {
                assert!(z[d].abs() <= lambda * zmax[d], "trial {trial} dim {d}: {} > {}", z[d], lambda * zmax[d]);
            }
        }
    }

    #[test]
    fn zmax_order_and_perturbation() {
        let zmax = zmax_vector(&ZMax::default());
        assert_eq!(zmax[..4], [0.5, 2.0, 0.5, 2.0]);
        assert_eq!(zmax[EGO_Z_OFFSET..], [4.0, 1.0, 0.15, 3.0]);
        let mut z = [0.0; Z_DIM];
        (z[0], z[1], z[2], z[3]) = (0.1, -1.0, 0.2, 0.5);
        z[EGO_Z_OFFSET..].copy_from_slice(&[1.0, -0.5, 0.05, 2.0]);
        let mut slot_obj = [0u32; N_MAX];
        (slot_obj[4], slot_obj[1]) = (9, 3);
        let p = to_perturbation(&z, &Selection::new(&[4, 1]).unwrap(), &slot_obj).unwrap();
        let objs: Vec<_> = p.objects().iter().map(|o| (o.obj, o.dv, o.dt_s)).collect();
        assert_eq!(objs, vec![(9, 0.1, -1.0), (3, 0.2, 0.5)]);
        assert_eq!(p.ego, EgoPerturbation { ds_m: 1.0, dd_m: -0.5, dpsi_rad: 0.05, dv_mps: 2.0 });
        // A speed scale of −1 or below is refused, not applied.
        z[0] = -1.0;
        assert!(to_perturbation(&z, &Selection::new(&[4]).unwrap(), &slot_obj).is_err());
    }

    #[test]
    fn squashed_entropy_estimate_peaks_at_moderate_spread() {
        // H(tanh(x)), x ~ N(0, 1): h(N(0, 1)) + E[log(1 − tanh² x)] = 1.4189 − 0.7499 = 0.669
        // (numerical integration); the estimate, averaged over many draws, matches it.
        let n = 20_000;
        let mut rng = Rng::new(5);
        let est = |log_std: f32, rng: &mut Rng| -> f32 {
            let mu = Tensor::zeros((n, Z_DIM), candle_core::DType::F32, &Device::Cpu).unwrap();
            let ls = Tensor::full(log_std, (n, Z_DIM), &Device::Cpu).unwrap();
            let eps: Vec<f32> = (0..n * Z_DIM).map(|_| rng.normal() as f32).collect();
            let eps = Tensor::from_vec(eps, (n, Z_DIM), &Device::Cpu).unwrap();
            let mut m = vec![0f32; Z_DIM];
            m[0] = 1.0;
            let mask = Tensor::from_vec(m, Z_DIM, &Device::Cpu).unwrap().broadcast_as((n, Z_DIM)).unwrap();
            squashed_entropy_tensor(&mu, &ls, &eps, &mask).unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap()
        };
        let h1 = est(0.0, &mut rng);
        assert!((h1 - 0.669).abs() < 0.02, "{h1}");
        // Wider than tanh can use is *less* entropy in z, and so is narrower.
        assert!(est(2.0, &mut rng) < h1 - 0.3);
        assert!(est(-2.0, &mut rng) < h1 - 0.3);
    }
}
