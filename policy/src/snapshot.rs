//! Policy snapshots: safetensors bytes of every parameter plus version metadata, so that actors
//! and the perturber can load π_θ̄ = version n and refuse one built for another layout.
//!
//! Metadata keys (all strings): `format` = [`SNAPSHOT_FORMAT`], `policy_version`, `env_steps`,
//! `obs_layout_hash` (`0x` + 16 hex digits, [`ObsLayout::hash`]), `policy_config` (JSON of
//! [`PolicyConfig`]). Tensors are f32, named as in the VarMap (`ego.weight`, ...).
//! Reading never panics: truncated or corrupted bytes, missing or misshapen tensors and
//! non-finite weights are errors.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Deserialize, Serialize};
use tpsp_sim::config::ObsLayout;

use crate::net::param_specs;
use crate::{Policy, PolicyConfig, PolicyError, Result};

/// The `format` metadata value this crate writes and accepts.
pub const SNAPSHOT_FORMAT: &str = "tpsp-policy/1";

/// What a snapshot records besides the weights and the network shape.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SnapshotMeta {
    /// Policy version n (the learner's update count; π_θ̄ of iteration n).
    pub policy_version: u64,
    /// Environment steps the learner had consumed when it took the snapshot.
    pub env_steps: u64,
}

/// The parsed header of a snapshot.
struct Header {
    cfg: PolicyConfig,
    meta: SnapshotMeta,
    layout_hash: u64,
}

fn corrupt(msg: impl std::fmt::Display) -> PolicyError {
    PolicyError::Snapshot(msg.to_string())
}

fn read_header(bytes: &[u8]) -> Result<Header> {
    let (_, md) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(format!("not safetensors: {e}")))?;
    let md = md.metadata().as_ref().ok_or_else(|| corrupt("no metadata"))?;
    let get = |k: &str| md.get(k).map(String::as_str).ok_or_else(|| corrupt(format!("metadata has no `{k}`")));
    let format = get("format")?;
    if format != SNAPSHOT_FORMAT {
        return Err(corrupt(format!("format `{format}`, this build reads `{SNAPSHOT_FORMAT}`")));
    }
    let num = |k: &str| -> Result<u64> { get(k)?.parse().map_err(|e| corrupt(format!("metadata `{k}`: {e}"))) };
    let meta = SnapshotMeta { policy_version: num("policy_version")?, env_steps: num("env_steps")? };
    let hash_str = get("obs_layout_hash")?;
    let layout_hash = hash_str
        .strip_prefix("0x")
        .and_then(|h| u64::from_str_radix(h, 16).ok())
        .ok_or_else(|| corrupt(format!("metadata `obs_layout_hash` = `{hash_str}` is not 0x-hex")))?;
    let cfg: PolicyConfig =
        serde_json::from_str(get("policy_config")?).map_err(|e| corrupt(format!("metadata `policy_config`: {e}")))?;
    cfg.validate()?;
    if cfg.layout.hash() != layout_hash {
        return Err(corrupt(format!(
            "recorded layout hash {layout_hash:#018x} does not match its own config's layout {:?} ({:#018x})",
            cfg.layout,
            cfg.layout.hash()
        )));
    }
    Ok(Header { cfg, meta, layout_hash })
}

fn layout_mismatch(snapshot: &ObsLayout, expected: &ObsLayout) -> PolicyError {
    PolicyError::LayoutMismatch {
        snapshot: snapshot.hash(),
        expected: expected.hash(),
        snapshot_layout: format!("{snapshot:?}"),
        expected_layout: format!("{expected:?}"),
    }
}

/// Decode every parameter of `cfg` from `bytes`, checking names, dtypes, shapes and values.
fn read_tensors(bytes: &[u8], cfg: &PolicyConfig, device: &Device) -> Result<Vec<(&'static str, Tensor)>> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(format!("not safetensors: {e}")))?;
    let specs = param_specs(cfg);
    if let Some(extra) = st.names().into_iter().find(|n| !specs.iter().any(|p| p.name == *n)) {
        return Err(corrupt(format!("unexpected tensor `{extra}`")));
    }
    specs
        .iter()
        .map(|p| {
            let view = st.tensor(p.name).map_err(|e| corrupt(format!("tensor `{}`: {e}", p.name)))?;
            if view.dtype() != Dtype::F32 || view.shape() != p.shape.as_slice() {
                return Err(corrupt(format!(
                    "tensor `{}` is {:?} {:?}, want F32 {:?}",
                    p.name,
                    view.dtype(),
                    view.shape(),
                    p.shape
                )));
            }
            let data: Vec<f32> =
                view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            if data.len() != p.shape.iter().product::<usize>() {
                return Err(corrupt(format!("tensor `{}` has {} values", p.name, data.len())));
            }
            if data.iter().any(|v| !v.is_finite()) {
                return Err(corrupt(format!("tensor `{}` has non-finite values", p.name)));
            }
            Ok((p.name, Tensor::from_vec(data, p.shape.as_slice(), device)?))
        })
        .collect()
}

impl Policy {
    /// The weights as safetensors bytes, with `meta`, the layout hash and the config recorded.
    pub fn to_snapshot(&self, meta: &SnapshotMeta) -> Result<Vec<u8>> {
        let vars = self.varmap().data().lock().map_err(|_| PolicyError::Poisoned)?;
        let mut blobs: Vec<(&'static str, Vec<usize>, Vec<u8>)> = Vec::new();
        for p in param_specs(self.config()) {
            let var = vars.get(p.name).ok_or_else(|| corrupt(format!("policy has no `{}`", p.name)))?;
            let values: Vec<f32> = var.as_tensor().flatten_all()?.to_vec1()?;
            blobs.push((p.name, p.shape, values.iter().flat_map(|v| v.to_le_bytes()).collect()));
        }
        drop(vars);
        let views = blobs
            .iter()
            .map(|(name, shape, data)| {
                TensorView::new(Dtype::F32, shape.clone(), data).map(|v| (*name, v)).map_err(corrupt)
            })
            .collect::<Result<Vec<_>>>()?;
        let cfg_json = serde_json::to_string(self.config()).map_err(corrupt)?;
        let md = HashMap::from([
            ("format".to_string(), SNAPSHOT_FORMAT.to_string()),
            ("policy_version".to_string(), meta.policy_version.to_string()),
            ("env_steps".to_string(), meta.env_steps.to_string()),
            ("obs_layout_hash".to_string(), format!("{:#018x}", self.config().layout.hash())),
            ("policy_config".to_string(), cfg_json),
        ]);
        safetensors::serialize(views, Some(md)).map_err(corrupt)
    }

    /// A policy from snapshot bytes. Refuses (with both hashes named) a snapshot whose
    /// observation layout is not `expected_layout`.
    pub fn from_snapshot(bytes: &[u8], expected_layout: &ObsLayout, device: &Device) -> Result<(Policy, SnapshotMeta)> {
        let h = read_header(bytes)?;
        if h.layout_hash != expected_layout.hash() || h.cfg.layout != *expected_layout {
            return Err(layout_mismatch(&h.cfg.layout, expected_layout));
        }
        let tensors = read_tensors(bytes, &h.cfg, device)?;
        let mut policy = Policy::new(h.cfg, 0, device)?;
        policy.set_weights(&tensors)?;
        Ok((policy, h.meta))
    }

    /// Replace the weights in place (an actor moving to a new π_θ̄). The snapshot must have this
    /// policy's layout and config; on any error the current weights are left unchanged.
    pub fn load_weights_from(&mut self, bytes: &[u8]) -> Result<SnapshotMeta> {
        let h = read_header(bytes)?;
        if h.layout_hash != self.config().layout.hash() {
            return Err(layout_mismatch(&h.cfg.layout, &self.config().layout));
        }
        if h.cfg != *self.config() {
            return Err(PolicyError::ConfigMismatch {
                snapshot: format!("{:?}", h.cfg),
                expected: format!("{:?}", self.config()),
            });
        }
        let tensors = read_tensors(bytes, &h.cfg, self.device())?;
        self.set_weights(&tensors)?;
        Ok(h.meta)
    }

    fn set_weights(&mut self, tensors: &[(&'static str, Tensor)]) -> Result<()> {
        let vars = self.varmap().data().lock().map_err(|_| PolicyError::Poisoned)?;
        for (name, t) in tensors {
            let var = vars.get(*name).ok_or_else(|| corrupt(format!("policy has no `{name}`")))?;
            var.set(t)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::tests::{random_obs, tiny_cfg};

    fn outputs(p: &Policy, obs: &[f32], rows: usize) -> Vec<f32> {
        let t = Tensor::from_slice(obs, (rows, p.config().layout.dim()), &Device::Cpu).unwrap();
        let o = p.forward(&t).unwrap();
        let mut v: Vec<f32> = o.logits.flatten_all().unwrap().to_vec1().unwrap();
        v.extend(o.value.to_vec1::<f32>().unwrap());
        v
    }

    #[test]
    fn round_trip_gives_identical_outputs() {
        let cfg = tiny_cfg();
        let p = Policy::new(cfg, 21, &Device::Cpu).unwrap();
        let meta = SnapshotMeta { policy_version: 7, env_steps: 123_456 };
        let bytes = p.to_snapshot(&meta).unwrap();
        let (q, back) = Policy::from_snapshot(&bytes, &cfg.layout, &Device::Cpu).unwrap();
        assert_eq!(back, meta);
        assert_eq!(q.config(), p.config());
        let obs = random_obs(&cfg.layout, 9, 4);
        assert!(outputs(&p, &obs, 9) == outputs(&q, &obs, 9));
        // In-place update of another policy with the same shape.
        let mut r = Policy::new(cfg, 22, &Device::Cpu).unwrap();
        assert!(outputs(&r, &obs, 9) != outputs(&p, &obs, 9));
        assert_eq!(r.load_weights_from(&bytes).unwrap(), meta);
        assert!(outputs(&r, &obs, 9) == outputs(&p, &obs, 9));
    }

    #[test]
    fn layout_or_config_mismatch_is_refused() {
        let cfg = tiny_cfg();
        let bytes = Policy::new(cfg, 1, &Device::Cpu).unwrap().to_snapshot(&SnapshotMeta::default()).unwrap();
        let other = ObsLayout { num_partners: 3, num_roads: 5 };
        let err = Policy::from_snapshot(&bytes, &other, &Device::Cpu).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, PolicyError::LayoutMismatch { .. }), "{msg}");
        assert!(
            msg.contains(&format!("{:#018x}", cfg.layout.hash())) && msg.contains(&format!("{:#018x}", other.hash())),
            "{msg}"
        );
        let mut wrong_layout = Policy::new(PolicyConfig { layout: other, ..cfg }, 1, &Device::Cpu).unwrap();
        assert!(matches!(wrong_layout.load_weights_from(&bytes), Err(PolicyError::LayoutMismatch { .. })));
        let mut wrong_width = Policy::new(PolicyConfig { hidden: 9, ..cfg }, 1, &Device::Cpu).unwrap();
        assert!(matches!(wrong_width.load_weights_from(&bytes), Err(PolicyError::ConfigMismatch { .. })));
    }

    #[test]
    fn corrupted_bytes_are_errors_not_panics() {
        let cfg = tiny_cfg();
        let p = Policy::new(cfg, 3, &Device::Cpu).unwrap();
        let bytes = p.to_snapshot(&SnapshotMeta { policy_version: 1, env_steps: 2 }).unwrap();
        let mut q = Policy::new(cfg, 4, &Device::Cpu).unwrap();
        let obs = random_obs(&cfg.layout, 3, 1);
        let before = outputs(&q, &obs, 3);
        assert!(Policy::from_snapshot(&[], &cfg.layout, &Device::Cpu).is_err());
        assert!(Policy::from_snapshot(b"not a snapshot at all", &cfg.layout, &Device::Cpu).is_err());
        for cut in [1, 7, 8, 9, bytes.len() / 2, bytes.len() - 1] {
            assert!(Policy::from_snapshot(&bytes[..cut], &cfg.layout, &Device::Cpu).is_err(), "cut {cut}");
            assert!(q.load_weights_from(&bytes[..cut]).is_err());
        }
        // Flip bytes everywhere: must never panic; errors or (payload flips) a valid policy.
        let mut rng = tpsp_sim::rng::Rng::new(9);
        for _ in 0..400 {
            let mut b = bytes.clone();
            let i = rng.below(b.len() as u64) as usize;
            b[i] ^= 1 << rng.below(8);
            let _ = Policy::from_snapshot(&b, &cfg.layout, &Device::Cpu);
        }
        // NaN weights are refused, and a refused load leaves the weights unchanged.
        let header_len = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let mut nan = bytes.clone();
        nan[header_len..header_len + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(q.load_weights_from(&nan), Err(PolicyError::Snapshot(_))));
        assert!(outputs(&q, &obs, 3) == before, "a refused load changed the weights");
    }
}
