//! The perturber's ablation modes and the high-level [`Proposer`]: features of a batch of
//! scenes in, one [`Proposal`] (a `Perturbation` plus what the update needs) per scene out.
//!
//! - `tpsp`: G_φ with the policy feature e_policy = MLP(z_π̄).
//! - `tpsp_no_pa`: G_φ without e_policy (`GNetConfig::use_policy = false`); z_π̄ is ignored.
//! - `random` (`random_perturbation`): no network; K random valid objects and
//!   z = λ·z_max ⊙ tanh(ε), ε ~ N(0, 1) (z_raw = ε, log p = log N(ε; 0, 1)).
//!
//! Random draws, per scene in batch order: for `random`, the selection (min(K, valid) draws)
//! then [`Z_DIM`] normals; for the G_φ modes, [`Z_DIM`] normals. The same seed and inputs give
//! the same proposals.

use candle_core::Device;
use serde::{Deserialize, Serialize};
use tpsp_sim::rng::Rng;
use tpsp_sim::{Perturbation, ZMax};

use crate::batch::FeatureBatch;
use crate::dist::{Sample, Z_DIM, gaussian_log_prob, sample_raw, squash, to_perturbation, zmax_vector};
use crate::features::SceneFeatures;
use crate::net::GNetConfig;
use crate::schedule::LinearSchedule;
use crate::select::random_k;
use crate::update::{Reinforce, ReinforceConfig, UpdateStats};
use crate::{PerturberError, Result};

/// Which perturber runs: the run config's `perturber.mode`, one enum for the config, the
/// service and the core.
pub use tpsp_proto::config::PerturberMode as Mode;

/// The perturber core's configuration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PerturberConfig {
    /// Which perturber (default `tpsp`).
    pub mode: Mode,
    /// Shape of G_φ (paper Table 4 defaults). `net.use_policy` is set from `mode` by
    /// [`Proposer::new`].
    pub net: GNetConfig,
    /// REINFORCE hyper-parameters (lr 1e-4, entropy 0.01, clip 0.5).
    pub train: ReinforceConfig,
    /// Bounds z_max (δv 0.5, δt 2 s, δs 4 m, δd 1 m, δψ 0.15 rad, δv 3 m/s).
    pub z_max: ZMax,
    /// The perturbation scale λ over the run's progress (default 0.2 → 1.0; both in [0, 1]).
    pub lambda: LinearSchedule,
}

impl PerturberConfig {
    /// Check every field; all problems are reported together.
    pub fn validate(&self) -> Result<()> {
        let mut errs = Vec::new();
        for r in [self.net.validate(), self.train.validate()] {
            if let Err(PerturberError::Config(e)) = r {
                errs.extend(e);
            }
        }
        if let Err(e) = self.z_max.validate() {
            errs.push(e);
        }
        if let Err(e) = self.lambda.validate("lambda", 0.0, 1.0) {
            errs.extend(e);
        }
        if errs.is_empty() { Ok(()) } else { Err(PerturberError::Config(errs)) }
    }
}

/// One scene's perturbation and what the REINFORCE update needs to score it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Proposal {
    /// The perturbation to apply (objects by scene index).
    pub perturbation: Perturbation,
    /// z = λ·z_max ⊙ tanh(z_raw), in z order (0 in unused positions).
    pub z: [f32; Z_DIM],
    /// z_raw and the selected slots: store it with the scene for [`Proposer::update`].
    pub sample: Sample,
    /// log p(z_raw) under the distribution it was drawn from (Gaussian, before the squash).
    pub log_prob: f32,
}

/// Proposes perturbations in one [`Mode`] and trains G_φ in the network modes.
#[derive(Debug)]
pub struct Proposer {
    mode: Mode,
    k: usize,
    zmax: [f32; Z_DIM],
    trainer: Option<Reinforce>,
    batch: FeatureBatch,
}

impl Proposer {
    /// A proposer for `cfg` (validated); G_φ is seeded by `seed` in the network modes.
    pub fn new(cfg: &PerturberConfig, seed: u64, device: &Device) -> Result<Proposer> {
        cfg.validate()?;
        let net_cfg = GNetConfig { use_policy: cfg.mode.uses_policy(), ..cfg.net };
        let trainer =
            if cfg.mode.uses_network() { Some(Reinforce::new(net_cfg, cfg.train, seed, device)?) } else { None };
        Ok(Proposer {
            mode: cfg.mode,
            k: cfg.net.k,
            zmax: zmax_vector(&cfg.z_max),
            trainer,
            batch: FeatureBatch::default(),
        })
    }

    /// The mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The G_φ trainer (`None` in `random` mode), e.g. for checkpoints.
    pub fn trainer(&self) -> Option<&Reinforce> {
        self.trainer.as_ref()
    }

    /// The G_φ trainer, mutably (to load a checkpoint).
    pub fn trainer_mut(&mut self) -> Option<&mut Reinforce> {
        self.trainer.as_mut()
    }

    /// One proposal per scene of `batch` at perturbation scale `lambda` ∈ [0, 1]. `z_pi` holds
    /// the scenes' z_π̄ rows (B × latent_in) in `tpsp` mode and is ignored otherwise.
    pub fn propose(
        &mut self,
        batch: &[SceneFeatures],
        z_pi: &[f32],
        lambda: f32,
        rng: &mut Rng,
    ) -> Result<Vec<Proposal>> {
        if !(lambda.is_finite() && (0.0..=1.0).contains(&lambda)) {
            return Err(PerturberError::Input(format!("lambda must be in [0, 1], got {lambda}")));
        }
        if batch.is_empty() {
            return Ok(Vec::new());
        }
        let mut out = Vec::with_capacity(batch.len());
        let Some(trainer) = &self.trainer else {
            for f in batch {
                let selection = random_k(&f.obj_valid, self.k, rng);
                let mask = selection.z_mask();
                let z_raw = sample_raw(&[0.0; Z_DIM], &[0.0; Z_DIM], &mask, rng)?;
                let log_prob = gaussian_log_prob(&z_raw, &[0.0; Z_DIM], &[0.0; Z_DIM], &mask);
                out.push(self.finish(f, Sample { z_raw, selection }, lambda, log_prob)?);
            }
            return Ok(out);
        };
        self.batch.fill(batch)?;
        let g = trainer.net().forward(&self.batch, z_pi, None)?;
        let mu: Vec<f32> = g.mu.flatten_all()?.to_vec1()?;
        let log_std: Vec<f32> = g.log_std.flatten_all()?.to_vec1()?;
        if let Some(i) = mu.iter().chain(&log_std).position(|v| !v.is_finite()) {
            return Err(PerturberError::NonFinite { what: if i < mu.len() { "μ" } else { "log σ" } });
        }
        for (b, (f, selection)) in batch.iter().zip(g.selections).enumerate() {
            let (mu, ls) = (&mu[b * Z_DIM..(b + 1) * Z_DIM], &log_std[b * Z_DIM..(b + 1) * Z_DIM]);
            let mask = selection.z_mask();
            let z_raw = sample_raw(mu, ls, &mask, rng)?;
            let log_prob = gaussian_log_prob(&z_raw, mu, ls, &mask);
            out.push(self.finish(f, Sample { z_raw, selection }, lambda, log_prob)?);
        }
        Ok(out)
    }

    fn finish(&self, f: &SceneFeatures, sample: Sample, lambda: f32, log_prob: f32) -> Result<Proposal> {
        let z = squash(&sample.z_raw, lambda, &self.zmax);
        let perturbation = to_perturbation(&z, &sample.selection, &f.slot_obj)?;
        Ok(Proposal { perturbation, z, sample, log_prob })
    }

    /// One REINFORCE step on scored proposals (see [`Reinforce::update`]); `None` in `random`
    /// mode, which has nothing to train.
    pub fn update(
        &mut self,
        features: &[SceneFeatures],
        z_pi: &[f32],
        samples: &[Sample],
        dxi: &[f32],
    ) -> Result<Option<UpdateStats>> {
        match &mut self.trainer {
            Some(t) => t.update(features, z_pi, samples, dxi).map(Some),
            None => Ok(None),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::FeatureExtractor;
    use crate::testutil::{random_features, random_z_pi};
    use tpsp_sim::SimConfig;
    use tpsp_sim::testkit::{Car, compile, straight_road};

    fn small(mode: Mode) -> PerturberConfig {
        PerturberConfig { mode, net: crate::testutil::tiny_cfg(), ..Default::default() }
    }

    #[test]
    fn mode_names() {
        for (m, s) in [(Mode::Tpsp, "tpsp"), (Mode::TpspNoPa, "tpsp_no_pa"), (Mode::Random, "random")] {
            assert_eq!(serde_json::to_string(&m).unwrap(), format!("\"{s}\""));
            assert_eq!(serde_json::from_str::<Mode>(&format!("\"{s}\"")).unwrap(), m);
            assert_eq!(m.as_str(), s);
        }
        assert!(serde_json::from_str::<Mode>("\"vanilla\"").is_err());
    }

    #[test]
    fn every_mode_proposes_bounded_applicable_perturbations() {
        // A real scene through the whole path: features, z_π̄ from a policy, proposals, apply.
        let cars =
            [Car::at(0.0, 0.0, 10.0), Car::at(30.0, 0.0, 6.0), Car::at(10.0, 3.5, 12.0), Car::at(-20.0, 0.0, 14.0)];
        let scene = compile(&straight_road(&cars, 5.5));
        let sim = SimConfig { obs: crate::testutil::LAYOUT, ..Default::default() };
        let f = FeatureExtractor::new(sim).unwrap().extract(&scene).unwrap();
        let pcfg = tpsp_policy::PolicyConfig { layout: sim.obs, hidden: 8, latent: 6, ..Default::default() };
        let policy = tpsp_policy::Policy::new(pcfg, 1, &Device::Cpu).unwrap();
        let z_pi = policy.latent(&f.obs, 1).unwrap();
        let zmax = ZMax::default();
        for mode in [Mode::Tpsp, Mode::TpspNoPa, Mode::Random] {
            let mut p = Proposer::new(&small(mode), 3, &Device::Cpu).unwrap();
            assert_eq!(p.trainer().is_some(), mode != Mode::Random);
            let mut rng = Rng::new(8);
            for lambda in [0.0, 0.2, 1.0] {
                let props = p.propose(std::slice::from_ref(&f), &z_pi, lambda, &mut rng).unwrap();
                let pr = &props[0];
                // Three objects ≤ K: all selected, each a real scene object (1, 2 or 3).
                assert_eq!(pr.perturbation.objects().len(), 3, "{mode:?}");
                assert!(pr.perturbation.objects().iter().all(|o| (1..=3).contains(&o.obj)));
                let scaled = ZMax {
                    obj_dv: lambda * zmax.obj_dv,
                    obj_dt_s: lambda * zmax.obj_dt_s,
                    ego_ds_m: lambda * zmax.ego_ds_m,
                    ego_dd_m: lambda * zmax.ego_dd_m,
                    ego_dpsi_rad: lambda * zmax.ego_dpsi_rad,
                    ego_dv_mps: lambda * zmax.ego_dv_mps,
                };
                assert!(pr.perturbation.within(&scaled));
                assert!(pr.log_prob.is_finite());
                tpsp_sim::perturb::apply(&scene, &pr.perturbation).unwrap();
            }
            assert!(p.propose(std::slice::from_ref(&f), &z_pi, 1.5, &mut rng).is_err());
            // Seeded: same seed, same proposals.
            let a = Proposer::new(&small(mode), 3, &Device::Cpu).unwrap().propose(
                std::slice::from_ref(&f),
                &z_pi,
                0.5,
                &mut Rng::new(1),
            );
            let b = Proposer::new(&small(mode), 3, &Device::Cpu).unwrap().propose(
                std::slice::from_ref(&f),
                &z_pi,
                0.5,
                &mut Rng::new(1),
            );
            assert_eq!(a.unwrap(), b.unwrap());
        }
    }

    #[test]
    fn random_mode_draws_k_objects_and_standard_normal_z() {
        let mut p = Proposer::new(&small(Mode::Random), 0, &Device::Cpu).unwrap();
        let feats: Vec<SceneFeatures> = (0..50).map(|i| random_features(20, 1, i)).collect();
        let props = p.propose(&feats, &[], 1.0, &mut Rng::new(2)).unwrap();
        let raw: Vec<f32> = props.iter().flat_map(|pr| pr.sample.z_raw).collect();
        // K = 8 of 20 objects: every dimension is used; z_raw ~ N(0, 1).
        assert!(props.iter().all(|pr| pr.sample.selection.len() == 8));
        let mean = raw.iter().sum::<f32>() / raw.len() as f32;
        let var = raw.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / raw.len() as f32;
        assert!(mean.abs() < 0.1 && (var - 1.0).abs() < 0.15, "mean {mean} var {var}");
        // Objects come from the slots' scene objects (100 + slot).
        assert!(props.iter().flat_map(|pr| pr.perturbation.objects()).all(|o| (100..120).contains(&o.obj)));
        assert_eq!(p.update(&feats, &[], &[], &[]).unwrap(), None);
    }

    #[test]
    fn network_mode_update_goes_through() {
        let mut p = Proposer::new(&small(Mode::Tpsp), 0, &Device::Cpu).unwrap();
        let feats: Vec<SceneFeatures> = (0..4).map(|i| random_features(i as usize * 3, 2, i)).collect();
        let z_pi = random_z_pi(4, 6, 1);
        let props = p.propose(&feats, &z_pi, 0.5, &mut Rng::new(2)).unwrap();
        let samples: Vec<Sample> = props.iter().map(|pr| pr.sample).collect();
        let st = p.update(&feats, &z_pi, &samples, &[0.1, 0.4, -0.2, 0.0]).unwrap().unwrap();
        assert_eq!(st.num_samples, 4);
        // The policy feature is required in tpsp mode, not in tpsp_no_pa.
        assert!(p.propose(&feats, &[], 0.5, &mut Rng::new(2)).is_err());
        let mut q = Proposer::new(&small(Mode::TpspNoPa), 0, &Device::Cpu).unwrap();
        assert!(q.propose(&feats, &[], 0.5, &mut Rng::new(2)).is_ok());
        let bad = PerturberConfig { lambda: LinearSchedule { start: 0.0, end: 2.0 }, ..small(Mode::Tpsp) };
        assert!(Proposer::new(&bad, 0, &Device::Cpu).is_err());
    }
}
