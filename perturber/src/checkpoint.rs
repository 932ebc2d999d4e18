//! Checkpoints of the G_φ trainer: safetensors bytes holding every parameter of G_φ
//! (`gnet.<name>`) and the Adam state (`adamw.m.<name>`, `adamw.v.<name>`, `adamw.step`), with
//! metadata `format` = [`CHECKPOINT_FORMAT`], `gnet_config` and `reinforce_config` (JSON) and
//! `num_updates`. Reading never panics: truncated or corrupted bytes, missing, extra or
//! misshapen tensors and non-finite values are errors, and a refused load changes nothing.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use crate::net::GNetConfig;
use crate::update::{Reinforce, ReinforceConfig};
use crate::{PerturberError, Result};

/// The `format` metadata value this crate writes and accepts.
pub const CHECKPOINT_FORMAT: &str = "tpsp-perturber/1";

fn corrupt(msg: impl std::fmt::Display) -> PerturberError {
    PerturberError::Checkpoint(msg.to_string())
}

/// The metadata of a checkpoint.
struct Header {
    net_cfg: GNetConfig,
    num_updates: u64,
}

fn read_header(bytes: &[u8]) -> Result<Header> {
    let (_, md) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(format!("not safetensors: {e}")))?;
    let md = md.metadata().as_ref().ok_or_else(|| corrupt("no metadata"))?;
    let get = |k: &str| md.get(k).map(String::as_str).ok_or_else(|| corrupt(format!("metadata has no `{k}`")));
    let format = get("format")?;
    if format != CHECKPOINT_FORMAT {
        return Err(corrupt(format!("format `{format}`, this build reads `{CHECKPOINT_FORMAT}`")));
    }
    let net_cfg: GNetConfig =
        serde_json::from_str(get("gnet_config")?).map_err(|e| corrupt(format!("metadata `gnet_config`: {e}")))?;
    net_cfg.validate()?;
    let num_updates = get("num_updates")?.parse().map_err(|e| corrupt(format!("metadata `num_updates`: {e}")))?;
    Ok(Header { net_cfg, num_updates })
}

fn to_blob(name: String, t: &Tensor) -> Result<(String, Vec<usize>, Vec<u8>)> {
    let values: Vec<f32> = t.flatten_all()?.to_vec1()?;
    Ok((name, t.dims().to_vec(), values.iter().flat_map(|v| v.to_le_bytes()).collect()))
}

impl Reinforce {
    /// G_φ and the optimizer state as safetensors bytes.
    pub fn checkpoint(&self) -> Result<Vec<u8>> {
        let mut blobs = Vec::new();
        for (name, var) in self.net.named_vars()? {
            blobs.push(to_blob(format!("gnet.{name}"), var.as_tensor())?);
        }
        let mut state: Vec<(String, Tensor)> = self.opt.state_tensors()?.into_iter().collect();
        state.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, t) in state {
            blobs.push(to_blob(name, &t)?);
        }
        let views = blobs
            .iter()
            .map(|(name, shape, data)| {
                TensorView::new(Dtype::F32, shape.clone(), data).map(|v| (name.as_str(), v)).map_err(corrupt)
            })
            .collect::<Result<Vec<_>>>()?;
        let md = HashMap::from([
            ("format".to_string(), CHECKPOINT_FORMAT.to_string()),
            ("gnet_config".to_string(), serde_json::to_string(self.net.config()).map_err(corrupt)?),
            ("reinforce_config".to_string(), serde_json::to_string(&self.cfg).map_err(corrupt)?),
            ("num_updates".to_string(), self.num_updates.to_string()),
        ]);
        safetensors::serialize(views, Some(md)).map_err(corrupt)
    }

    /// A trainer restored from checkpoint bytes, with the network shape they record and the
    /// hyper-parameters `cfg` (which may differ from the recorded ones, e.g. a new lr).
    pub fn from_checkpoint(bytes: &[u8], cfg: ReinforceConfig, device: &Device) -> Result<Reinforce> {
        let h = read_header(bytes)?;
        let mut tr = Reinforce::new(h.net_cfg, cfg, 0, device)?;
        tr.load_checkpoint(bytes)?;
        Ok(tr)
    }

    /// Replace G_φ, the optimizer state and the update count in place. The checkpoint must have
    /// this trainer's network config; on any error nothing is changed.
    pub fn load_checkpoint(&mut self, bytes: &[u8]) -> Result<()> {
        let h = read_header(bytes)?;
        if h.net_cfg != *self.net.config() {
            let json = |c: &GNetConfig| serde_json::to_string(c).unwrap_or_else(|_| format!("{c:?}"));
            return Err(PerturberError::ConfigMismatch {
                checkpoint: json(&h.net_cfg),
                expected: json(self.net.config()),
            });
        }
        let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(format!("not safetensors: {e}")))?;
        // Every tensor this trainer needs, with its expected shape.
        let vars = self.net.named_vars()?;
        let mut want: HashMap<String, Vec<usize>> = HashMap::new();
        for (name, var) in &vars {
            let shape = var.dims().to_vec();
            want.insert(format!("gnet.{name}"), shape.clone());
            want.insert(format!("adamw.m.{name}"), shape.clone());
            want.insert(format!("adamw.v.{name}"), shape);
        }
        want.insert("adamw.step".into(), vec![1]);
        if let Some(extra) = st.names().into_iter().find(|n| !want.contains_key(*n)) {
            return Err(corrupt(format!("unexpected tensor `{extra}`")));
        }
        let device = self.net.device().clone();
        let mut loaded: HashMap<String, Tensor> = HashMap::new();
        for (name, shape) in &want {
            let view = st.tensor(name).map_err(|e| corrupt(format!("tensor `{name}`: {e}")))?;
            if view.dtype() != Dtype::F32 || view.shape() != shape.as_slice() {
                return Err(corrupt(format!(
                    "tensor `{name}` is {:?} {:?}, want F32 {shape:?}",
                    view.dtype(),
                    view.shape()
                )));
            }
            let data: Vec<f32> =
                view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            if data.len() != shape.iter().product::<usize>() {
                return Err(corrupt(format!("tensor `{name}` has {} values", data.len())));
            }
            if data.iter().any(|v| !v.is_finite()) {
                return Err(corrupt(format!("tensor `{name}` has non-finite values")));
            }
            loaded.insert(name.clone(), Tensor::from_vec(data, shape.as_slice(), &device)?);
        }
        // Everything is checked: now change state.
        for (name, var) in &vars {
            if let Some(t) = loaded.get(&format!("gnet.{name}")) {
                var.set(t)?;
            }
        }
        self.opt.load_state(&loaded)?;
        self.num_updates = h.num_updates;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::batch::FeatureBatch;
    use crate::dist::Sample;
    use crate::select::Selection;
    use crate::testutil::{random_features, random_z_pi, tiny_cfg};

    fn mu_of(tr: &Reinforce, batch: &FeatureBatch, z_pi: &[f32]) -> Vec<Vec<f32>> {
        tr.net().forward(batch, z_pi, None).unwrap().mu.to_vec2().unwrap()
    }

    #[test]
    fn checkpoint_round_trip_resumes_exactly() {
        let dev = Device::Cpu;
        let cfg = ReinforceConfig { lr: 1e-2, ..Default::default() };
        let mut a = Reinforce::new(tiny_cfg(), cfg, 4, &dev).unwrap();
        let feats = [random_features(3, 2, 1), random_features(6, 5, 2)];
        let z_pi = random_z_pi(2, 6, 3);
        let mut samples = [Sample::default(); 2];
        samples[0].selection = Selection::new(&[2, 0]).unwrap();
        samples[1].selection = Selection::new(&[5]).unwrap();
        samples[0].z_raw[..4].copy_from_slice(&[0.3, -0.2, 0.5, 0.1]);
        samples[1].z_raw[16..].copy_from_slice(&[1.0, -1.0, 0.2, 0.4]);
        for _ in 0..3 {
            a.update(&feats, &z_pi, &samples, &[0.5, -0.5]).unwrap();
        }
        let bytes = a.checkpoint().unwrap();
        let mut b = Reinforce::from_checkpoint(&bytes, cfg, &dev).unwrap();
        let batch = FeatureBatch::from_features(&feats).unwrap();
        assert_eq!(mu_of(&a, &batch, &z_pi), mu_of(&b, &batch, &z_pi));
        assert_eq!(b.num_updates(), 3);
        // The Adam moments came back too: one more identical step keeps both identical.
        a.update(&feats, &z_pi, &samples, &[0.5, -0.5]).unwrap();
        b.update(&feats, &z_pi, &samples, &[0.5, -0.5]).unwrap();
        assert_eq!(mu_of(&a, &batch, &z_pi), mu_of(&b, &batch, &z_pi));
        let params = |t: &Reinforce| -> Vec<(String, Vec<f32>)> {
            let vars = t.net().named_vars().unwrap();
            vars.iter().map(|(n, v)| (n.clone(), v.flatten_all().unwrap().to_vec1().unwrap())).collect()
        };
        assert_eq!(params(&a), params(&b));
    }

    #[test]
    fn bad_checkpoints_are_refused_and_change_nothing() {
        let dev = Device::Cpu;
        let a = Reinforce::new(tiny_cfg(), ReinforceConfig::default(), 4, &dev).unwrap();
        let bytes = a.checkpoint().unwrap();
        let mut c = Reinforce::new(tiny_cfg(), ReinforceConfig::default(), 5, &dev).unwrap();
        let batch = FeatureBatch::from_features(&[random_features(3, 2, 1)]).unwrap();
        let z_pi = random_z_pi(1, 6, 3);
        let before = mu_of(&c, &batch, &z_pi);
        for cut in [0, 1, 8, 9, bytes.len() / 2, bytes.len() - 1] {
            assert!(c.load_checkpoint(&bytes[..cut]).is_err(), "cut {cut}");
        }
        let mut other =
            Reinforce::new(GNetConfig { hidden: 8, ..tiny_cfg() }, ReinforceConfig::default(), 1, &dev).unwrap();
        assert!(matches!(other.load_checkpoint(&bytes), Err(PerturberError::ConfigMismatch { .. })));
        // A NaN in the last tensor's data is found before anything is set.
        let mut nan = bytes.clone();
        let n = nan.len();
        nan[n - 4..].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(c.load_checkpoint(&nan).is_err());
        // Random bit flips never panic.
        let mut rng = tpsp_sim::rng::Rng::new(2);
        for _ in 0..200 {
            let mut b = bytes.clone();
            let i = rng.below(b.len() as u64) as usize;
            b[i] ^= 1 << rng.below(8);
            let _ = Reinforce::from_checkpoint(&b, ReinforceConfig::default(), &dev);
        }
        assert_eq!(mu_of(&c, &batch, &z_pi), before, "a refused load changed the weights");
        c.load_checkpoint(&bytes).unwrap();
        assert_eq!(mu_of(&c, &batch, &z_pi), mu_of(&a, &batch, &z_pi));
    }
}
