//! AdamW with global-norm gradient clipping, written out so its state (moments, step count) can
//! be checkpointed and resumed — candle-nn's `AdamW` keeps its moments private.
//!
//! Shared by the learner (PPO on π_θ: AdamW, lr 3e-4) and the perturber (REINFORCE on G_φ:
//! Adam, lr 1e-4, which is this optimizer with `weight_decay = 0`).

use candle_core::backprop::GradStore;
use candle_core::{DType, Result, Tensor, Var};
use std::collections::HashMap;

/// AdamW hyper-parameters (decoupled weight decay, as `torch.optim.AdamW`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamWConfig {
    /// Learning rate (default 3e-4).
    pub lr: f64,
    /// First-moment decay β₁ (default 0.9).
    pub beta1: f64,
    /// Second-moment decay β₂ (default 0.999).
    pub beta2: f64,
    /// ε added to √v̂ (default 1e-8).
    pub eps: f64,
    /// Decoupled weight decay per step, as a fraction of lr (default 0.0: plain Adam).
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig { lr: 3e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0 }
    }
}

/// AdamW over a fixed, named set of variables.
#[derive(Debug)]
pub struct AdamW {
    /// Hyper-parameters (may be changed between steps, e.g. for a learning-rate schedule).
    pub cfg: AdamWConfig,
    vars: Vec<(String, Var)>,
    m: Vec<Var>,
    v: Vec<Var>,
    /// Steps taken (drives the bias correction; saved with the state).
    pub step: u64,
}

/// Global L2 norm of the gradients of `vars` (variables without a gradient count as 0).
pub fn grad_norm(vars: &[(String, Var)], grads: &GradStore) -> Result<f32> {
    let mut sum = 0.0f32;
    for (_, var) in vars {
        if let Some(g) = grads.get(var.as_tensor()) {
            sum += g.sqr()?.sum_all()?.to_scalar::<f32>()?;
        }
    }
    Ok(sum.sqrt())
}

impl AdamW {
    /// `vars` sorted by name, so state files line up whatever the map order.
    pub fn new(mut vars: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<AdamW> {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let zeros = |v: &Var| Var::zeros(v.shape(), DType::F32, v.device());
        let m = vars.iter().map(|(_, v)| zeros(v)).collect::<Result<Vec<_>>>()?;
        let v = vars.iter().map(|(_, v)| zeros(v)).collect::<Result<Vec<_>>>()?;
        Ok(AdamW { cfg, vars, m, v, step: 0 })
    }

    /// The optimised variables, sorted by name.
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// Clip the gradients to a global norm of `max_norm` (when > 0), then take one AdamW step.
    /// Returns the norm before clipping.
    pub fn step(&mut self, grads: &GradStore, max_norm: f32) -> Result<f32> {
        let norm = grad_norm(&self.vars, grads)?;
        let scale = if max_norm > 0.0 && norm > max_norm { (max_norm / (norm + 1e-6)) as f64 } else { 1.0 };
        self.step += 1;
        let c = self.cfg;
        let t = self.step as i32;
        let bc1 = 1.0 - c.beta1.powi(t);
        let bc2 = 1.0 - c.beta2.powi(t);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let g = if scale != 1.0 { (g * scale)? } else { g.clone() };
            let m = ((self.m[i].as_tensor() * c.beta1)? + (&g * (1.0 - c.beta1))?)?;
            let v = ((self.v[i].as_tensor() * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let m_hat = (&m / bc1)?;
            let v_hat = (&v / bc2)?;
            let update = (m_hat / (v_hat.sqrt()? + c.eps)?)?;
            let decayed = (var.as_tensor() * (1.0 - c.lr * c.weight_decay))?;
            var.set(&(decayed - (update * c.lr)?)?)?;
            self.m[i].set(&m)?;
            self.v[i].set(&v)?;
        }
        Ok(norm)
    }

    /// Optimizer state as named tensors (for a safetensors checkpoint).
    pub fn state_tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.insert(format!("adamw.m.{name}"), self.m[i].as_tensor().clone());
            out.insert(format!("adamw.v.{name}"), self.v[i].as_tensor().clone());
        }
        out.insert(
            "adamw.step".into(),
            Tensor::new(
                &[self.step as f32],
                self.vars.first().map(|(_, v)| v.device()).unwrap_or(&candle_core::Device::Cpu),
            )?,
        );
        Ok(out)
    }

    /// Restore state written by [`AdamW::state_tensors`]; shapes must match.
    pub fn load_state(&mut self, t: &HashMap<String, Tensor>) -> Result<()> {
        for (i, (name, _)) in self.vars.iter().enumerate() {
            for (kind, store) in [("m", &self.m[i]), ("v", &self.v[i])] {
                let key = format!("adamw.{kind}.{name}");
                let src =
                    t.get(&key).ok_or_else(|| candle_core::Error::Msg(format!("checkpoint: {key} is missing")))?;
                if src.shape() != store.shape() {
                    return Err(candle_core::Error::Msg(format!(
                        "checkpoint: {key} has shape {:?}, expected {:?}",
                        src.shape(),
                        store.shape()
                    )));
                }
                store.set(src)?;
            }
        }
        let step =
            t.get("adamw.step").ok_or_else(|| candle_core::Error::Msg("checkpoint: adamw.step is missing".into()))?;
        self.step = step.to_vec1::<f32>()?.first().copied().unwrap_or(0.0) as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn clipping_scales_to_the_max_norm_and_adam_moves_against_the_gradient() {
        let dev = Device::Cpu;
        let w = Var::from_slice(&[1.0f32, 2.0], 2, &dev).unwrap();
        // loss = 3·w0 + 4·w1 → grad (3, 4), norm 5.
        let loss = (w.as_tensor() * &Tensor::new(&[3.0f32, 4.0], &dev).unwrap()).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let vars = vec![("w".to_string(), w.clone())];
        assert!((grad_norm(&vars, &grads).unwrap() - 5.0).abs() < 1e-5);
        let mut opt = AdamW::new(vars, AdamWConfig { lr: 0.1, ..Default::default() }).unwrap();
        let norm = opt.step(&grads, 0.5).unwrap();
        assert!((norm - 5.0).abs() < 1e-5);
        // First Adam step moves each weight by ≈ lr·sign(g), whatever the scale.
        let after = w.as_tensor().to_vec1::<f32>().unwrap();
        assert!((after[0] - 0.9).abs() < 1e-4 && (after[1] - 1.9).abs() < 1e-4, "{after:?}");
        let st = opt.state_tensors().unwrap();
        let mut opt2 = AdamW::new(
            vec![("w".to_string(), Var::from_slice(&[0.0f32, 0.0], 2, &dev).unwrap())],
            AdamWConfig::default(),
        )
        .unwrap();
        opt2.load_state(&st).unwrap();
        assert_eq!(opt2.step, 1);
    }
}
