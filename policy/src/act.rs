//! Batched action selection for actors and evaluation: [`Policy::act`] (seeded categorical
//! sampling), [`Policy::act_greedy`] (argmax), and the detached latent z_π̄ for the perturber.

use candle_core::Tensor;
use tpsp_sim::rng::Rng;

use crate::dist::{greedy_row, sample_row};
use crate::kernels::with_f32;
use crate::{NUM_ACTIONS, Policy, PolicyError, Result};

impl Policy {
    /// Sample one action per row of `obs` (`batch × D` floats, row-major) from softmax(logits),
    /// drawing one uniform per row from `rng` in row order: the same seed gives the same
    /// actions. Writes `actions`, `logp` (log π(a|s)) and `value`, each of length `batch`.
    pub fn act(
        &self,
        obs: &[f32],
        batch: usize,
        rng: &mut Rng,
        actions: &mut [u16],
        logp: &mut [f32],
        value: &mut [f32],
    ) -> Result<()> {
        self.act_with(obs, batch, actions, logp, value, |row, scratch| sample_row(row, rng.f32(), scratch))
    }

    /// Like [`Policy::act`] with the uniform of each row given (`uniforms[i]` in [0, 1) for row
    /// i): callers that keep one random stream per env (paired rollouts) draw them themselves.
    pub fn act_uniform(
        &self,
        obs: &[f32],
        batch: usize,
        uniforms: &[f32],
        actions: &mut [u16],
        logp: &mut [f32],
        value: &mut [f32],
    ) -> Result<()> {
        if uniforms.len() != batch {
            return Err(PolicyError::Shape(format!("uniforms has {} values, want batch {batch}", uniforms.len())));
        }
        let mut row_idx = 0;
        self.act_with(obs, batch, actions, logp, value, |row, scratch| {
            let r = sample_row(row, uniforms[row_idx], scratch);
            row_idx += 1;
            r
        })
    }

    /// Like [`Policy::act`] with the most probable action (first on ties); uses no randomness.
    pub fn act_greedy(
        &self,
        obs: &[f32],
        batch: usize,
        actions: &mut [u16],
        logp: &mut [f32],
        value: &mut [f32],
    ) -> Result<()> {
        self.act_with(obs, batch, actions, logp, value, greedy_row)
    }

    /// One forward pass, then `pick(logits_row, scratch) -> (action, log π)` per row in order.
    fn act_with(
        &self,
        obs: &[f32],
        batch: usize,
        actions: &mut [u16],
        logp: &mut [f32],
        value: &mut [f32],
        mut pick: impl FnMut(&[f32], &mut [f32]) -> (usize, f32),
    ) -> Result<()> {
        self.check_buffers(batch, actions, logp, value)?;
        let out = self.forward_detached(&self.obs_tensor(obs, batch)?)?;
        with_f32(&out.logits, |logits| {
            with_f32(&out.value, |v| {
                let mut scratch = [0f32; NUM_ACTIONS];
                for (row_idx, row) in logits.chunks_exact(NUM_ACTIONS).enumerate() {
                    let (a, lp) = pick(row, &mut scratch);
                    actions[row_idx] = a as u16;
                    logp[row_idx] = lp;
                }
                value.copy_from_slice(v);
                Ok(())
            })
        })?;
        Ok(())
    }

    /// The latent z_π̄ (`batch × latent`, row-major) of `obs`, detached: the policy feature G_φ
    /// reads. No gradient can flow from it into π_θ.
    pub fn latent(&self, obs: &[f32], batch: usize) -> Result<Vec<f32>> {
        let mut out = vec![0f32; batch * self.config().latent];
        self.latent_into(obs, batch, &mut out)?;
        Ok(out)
    }

    /// [`Policy::latent`] into a caller-owned buffer of `batch × latent` floats.
    pub fn latent_into(&self, obs: &[f32], batch: usize, out: &mut [f32]) -> Result<()> {
        let want = batch * self.config().latent;
        if out.len() != want {
            return Err(PolicyError::Shape(format!("latent buffer has {} floats, want {want}", out.len())));
        }
        let z = self.forward_detached(&self.obs_tensor(obs, batch)?)?.latent;
        with_f32(&z, |z| {
            out.copy_from_slice(z);
            Ok(())
        })?;
        Ok(())
    }

    fn obs_tensor(&self, obs: &[f32], batch: usize) -> Result<Tensor> {
        let d = self.config().layout.dim();
        if obs.len() != batch * d || batch == 0 {
            return Err(PolicyError::Shape(format!(
                "obs has {} floats, want batch {batch} × D {d} (batch ≥ 1)",
                obs.len()
            )));
        }
        Ok(Tensor::from_slice(obs, (batch, d), self.device())?)
    }

    fn check_buffers(&self, batch: usize, actions: &[u16], logp: &[f32], value: &[f32]) -> Result<()> {
        for (name, len) in [("actions", actions.len()), ("logp", logp.len()), ("value", value.len())] {
            if len != batch {
                return Err(PolicyError::Shape(format!("{name} has {len} slots, want batch {batch}")));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::tests::{random_obs, tiny_cfg};
    use crate::{PolicyConfig, log_prob_entropy};
    use candle_core::Device;

    fn run(p: &Policy, obs: &[f32], batch: usize, seed: u64) -> (Vec<u16>, Vec<f32>, Vec<f32>) {
        let (mut a, mut lp, mut v) = (vec![0u16; batch], vec![0f32; batch], vec![0f32; batch]);
        p.act(obs, batch, &mut Rng::new(seed), &mut a, &mut lp, &mut v).unwrap();
        (a, lp, v)
    }

    #[test]
    fn act_is_seeded_and_consistent_with_forward() {
        let cfg = tiny_cfg();
        let p = Policy::new(cfg, 2, &Device::Cpu).unwrap();
        let batch = 40;
        let obs = random_obs(&cfg.layout, batch, 5);
        let a = run(&p, &obs, batch, 1);
        assert_eq!(a, run(&p, &obs, batch, 1));
        assert_ne!(a.0, run(&p, &obs, batch, 2).0);
        // logp and value agree with the differentiable path.
        let t = Tensor::from_slice(&obs, (batch, cfg.layout.dim()), &Device::Cpu).unwrap();
        let out = p.forward(&t).unwrap();
        let actions = Tensor::from_vec(a.0.iter().map(|&x| x as u32).collect::<Vec<_>>(), batch, &Device::Cpu).unwrap();
        let (logp, _) = log_prob_entropy(&out.logits, &actions).unwrap();
        let logp: Vec<f32> = logp.to_vec1().unwrap();
        let value: Vec<f32> = out.value.to_vec1().unwrap();
        for i in 0..batch {
            assert!((logp[i] - a.1[i]).abs() < 1e-5);
            assert_eq!(value[i], a.2[i]);
        }
    }

    #[test]
    fn greedy_and_latent() {
        let cfg = tiny_cfg();
        let p = Policy::new(cfg, 2, &Device::Cpu).unwrap();
        let obs = random_obs(&cfg.layout, 3, 5);
        let (mut a, mut lp, mut v) = (vec![0u16; 3], vec![0f32; 3], vec![0f32; 3]);
        p.act_greedy(&obs, 3, &mut a, &mut lp, &mut v).unwrap();
        let t = Tensor::from_slice(&obs, (3, cfg.layout.dim()), &Device::Cpu).unwrap();
        let out = p.forward_detached(&t).unwrap();
        let logits: Vec<Vec<f32>> = out.logits.to_vec2().unwrap();
        for (row, &ai) in logits.iter().zip(&a) {
            let best = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(row[ai as usize], best);
        }
        let z = p.latent(&obs, 3).unwrap();
        assert_eq!(z, out.latent.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert!(!out.latent.track_op(), "z_π̄ must be detached");
        assert!(p.latent(&obs, 2).is_err());
        assert!(p.act_greedy(&obs, 3, &mut a[..2], &mut lp, &mut v).is_err());
    }

    #[test]
    fn act_on_default_layout() {
        let p = Policy::new(PolicyConfig::default(), 2, &Device::Cpu).unwrap();
        let obs = random_obs(&p.config().layout, 4, 1);
        let (a, lp, _) = run(&p, &obs, 4, 3);
        assert!(a.iter().all(|&a| (a as usize) < NUM_ACTIONS));
        // Near-uniform at init (actor gain 0.01): log p ≈ −ln 91.
        assert!(lp.iter().all(|&l| (l + (NUM_ACTIONS as f32).ln()).abs() < 0.1));
    }
}
