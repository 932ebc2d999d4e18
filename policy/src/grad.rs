//! Global-norm gradient clipping over a candle `GradStore` (candle-nn has none).

use candle_core::Var;
use candle_core::backprop::GradStore;

use crate::Result;

/// Scale the gradients of `vars` in `grads` so that their global L2 norm is at most
/// `max_norm` (PyTorch's `clip_grad_norm_`). Returns the norm before clipping. Variables
/// without a gradient are skipped; a non-finite norm leaves the gradients untouched.
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f64> {
    let mut sum_sq = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v) {
            sum_sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
    }
    let norm = sum_sq.sqrt();
    if norm.is_finite() && norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.get(v) {
                let scaled = g.affine(scale, 0.0)?;
                grads.insert(v, scaled);
            }
        }
    }
    Ok(norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    #[test]
    fn clips_to_max_norm() {
        let a = Var::new(&[1.0f32, 2.0], &Device::Cpu).unwrap();
        let b = Var::new(&[3.0f32], &Device::Cpu).unwrap();
        // loss = 3·a0 + 4·a1 + 12·b → grads (3, 4), (12): norm 13.
        let w = Tensor::new(&[3.0f32, 4.0], &Device::Cpu).unwrap();
        let loss = a.mul(&w).unwrap().sum_all().unwrap().add(&b.affine(12.0, 0.0).unwrap().sum_all().unwrap()).unwrap();
        let mut grads = loss.backward().unwrap();
        let vars = [a.clone(), b.clone()];
        let norm = clip_grad_norm(&mut grads, &vars, 0.5).unwrap();
        assert!((norm - 13.0).abs() < 1e-5);
        let ga: Vec<f32> = grads.get(&a).unwrap().to_vec1().unwrap();
        let gb: Vec<f32> = grads.get(&b).unwrap().to_vec1().unwrap();
        let new_norm = (ga[0] * ga[0] + ga[1] * ga[1] + gb[0] * gb[0]).sqrt();
        assert!((new_norm - 0.5).abs() < 1e-5, "{new_norm}");
        assert!((ga[0] / ga[1] - 0.75).abs() < 1e-5);
        // Under the limit: untouched.
        let norm = clip_grad_norm(&mut grads, &vars, 1.0).unwrap();
        assert!((norm - 0.5).abs() < 1e-5);
        assert_eq!(grads.get(&a).unwrap().to_vec1::<f32>().unwrap(), ga);
    }
}
