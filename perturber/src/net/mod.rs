//! G_φ, the scene perturbation network (paper "Policy-aware Scene Encoder" and "Targeted Scene
//! Perturbation", Table 4; ARCHITECTURE §7), in candle, batched over B scenes.
//!
//! ```text
//! e_ego  [B,8]        ── ego MLP  8→H→H ───────────────────────────────┬─ query ─┐
//! e_obj  [B,N,14]     ── obj MLP 14→H→H (shared) = e_obj_i ─┬─ keys/values ───────┴─ masked attention → c_obj [B,H]
//! e_road [B,R,13]     ── road MLP 13→H→H (shared), max over valid slots ─┐
//! e_risk [B,3]        ── raw ────────────────────────────────────────────┤
//! z_π̄   [B,64]       ── policy MLP 64→P→P (absent in tpsp_no_pa) ──────┤
//!   [e_ego, c_obj, e_road, e_risk, e_policy] ── fusion MLP → h [B,F] ───┘
//!   f_score([e_obj_i, h]) → masked softmax over valid objects = w_obj; top-K slots (CPU, detached)
//!   per selected position p: E_K row = e_obj_slot · s(w_slot); g_μ, g_σ([E_K row, h]) → (δv, δt)
//!   ego: g_μ, g_σ(h) → (δs, δd, δψ, δv);  μ, log σ: [B, 2K+4], μ soft-bounded to ±3
//!   ([`MU_MAX`]), log σ clamped to [−3, 2]
//! ```
//!
//! Every MLP is Linear + ReLU per layer (ours; the paper gives widths only). The road pool is a
//! max over `ReLU(..) · mask`: the activations are ≥ 0, so padded slots never win and an
//! all-padded scene pools to 0. Attention and object scores use [`masked_softmax`], which gives
//! padded slots exactly zero weight and a scene without objects all-zero weights (c_obj = 0).
//!
//! Row scale s(w) *(ours, [`RowScale`])*: `weight` (ARCHITECTURE §7) scales the row by its
//! softmax weight w, so the scorer gets gradient through μ; `straight_through` (the default)
//! uses 1 + w − stopgrad(w), which keeps the row's value (the paper's E_K) and gives the scorer
//! the same gradient. With N objects w ≈ 1/N, so `weight` shrinks the rows with the object
//! count; the design's version is kept as the option.
//!
//! Parameters live in a [`VarMap`] under `ego.*`, `obj.*`, `road.*`, `policy.*`, `attn.*`,
//! `fuse.*`, `score.*`, `obj_mu.*`, `obj_log_std.*`, `ego_mu.*`, `ego_log_std.*`. Init is
//! seeded: weights uniform in ±gain·√(3/fan_in) (He for ReLU layers, gain √2; 1 for attention
//! and the score output; 0.01 for the μ and log σ outputs, so μ ≈ 0 and log σ ≈ `init_log_std`
//! at the start), biases 0 except the log σ outputs' (`init_log_std`).

use std::collections::HashMap;

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Linear, VarMap};
use serde::{Deserialize, Serialize};
use tpsp_sim::perturb::MAX_SELECTED;
use tpsp_sim::rng::Rng;

use crate::batch::FeatureBatch;
use crate::dist::Z_DIM;
use crate::features::{EGO_DIM, N_MAX, OBJ_DIM, RISK_DIM, ROAD_DIM};
use crate::select::{Selection, top_k};
use crate::{PerturberError, Result};

/// Bounds of log σ (σ ∈ [e⁻³, e²]). The floor keeps G_φ exploring: with the batch-normalised
/// advantage (Â has unit spread however alike the samples are) a σ that collapses after G_φ
/// has found its optimum turns every update into noise scaled by 1/σ, and G_φ walks away again.
/// Measured on the synthetic optimum of `update::tests` (lr 1e-3, three seeds): with a floor at
/// e⁻⁵ the distance fell from 1.5 to 0.18–0.27 by update 100, σ went to the floor and it rose
/// back to 0.28–1.19 by update 500; with e⁻³ it stayed at 0.06–0.11.
pub const LOG_STD_MIN: f32 = -3.0;
/// Upper bound of log σ.
pub const LOG_STD_MAX: f32 = 2.0;

/// Soft bound of μ: μ = M·tanh(μ_pre / M), so |μ| ≤ M (tanh(3) = 0.995: z still reaches 99.5%
/// of λ·z_max at the mean). Without it μ had no bound: where a larger perturbation pays more
/// Δξ, REINFORCE pushes μ on past saturation (every selected object at ±λ·z_max), into tanh's
/// flat tail, where the samples differ only in the noise and the squashed entropy bonus has no
/// gradient left (its 1e-6 floor). In a TPSP run at 16M steps (seed 4, round 8 of
/// the issue #15 note) the entropy estimate fell from +5.1 to −210 (the floor, ≈ −13.8 per used
/// dimension, so |z_raw| ≳ 7 in every dimension), the REINFORCE loss reached ±8·10⁶ and the
/// gradient norm 5.6·10⁸ (stale samples scored under a μ that had moved by far more than σ):
/// G_φ had become a fixed maximal perturbation. Test: `update::tests::mu_stays_bounded_when_saturation_pays`.
pub const MU_MAX: f32 = 3.0;

/// How a selected object row enters the heads (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RowScale {
    /// Row · w (ARCHITECTURE §7).
    Weight,
    /// Row · (1 + w − stopgrad(w)): the row's value, w's gradient (the default: with 32
    /// objects, w ≈ 0.03 would shrink the rows until the heads could not tell objects apart).
    #[default]
    StraightThrough,
}

/// Shape of G_φ (paper Table 4). Validate with [`GNetConfig::validate`]; [`GNet::new`] does.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GNetConfig {
    /// Encoder width H: ego, object and road MLPs, attention, score and head layers (default 128).
    pub hidden: usize,
    /// Width of the fused representation h (default 256).
    pub fusion: usize,
    /// Width of the policy feature e_policy = MLP(z_π̄) (default 64).
    pub policy_dim: usize,
    /// Width of z_π̄, the frozen policy's latent (default 64, π_θ's latent).
    pub latent_in: usize,
    /// Objects selected per scene, K ≤ 8 (default 8).
    pub k: usize,
    /// Initial log σ: the bias of the log σ heads (default −1.0).
    pub init_log_std: f32,
    /// Read the policy feature (default true; false is the `tpsp_no_pa` ablation).
    pub use_policy: bool,
    /// How selected rows are scaled by their softmax weight (default `weight`).
    pub row_scale: RowScale,
}

impl Default for GNetConfig {
    fn default() -> Self {
        GNetConfig {
            hidden: 128,
            fusion: 256,
            policy_dim: 64,
            latent_in: 64,
            k: MAX_SELECTED,
            init_log_std: -1.0,
            use_policy: true,
            row_scale: RowScale::StraightThrough,
        }
    }
}

impl GNetConfig {
    /// Largest accepted width; keeps a corrupt checkpoint from asking for huge allocations.
    pub const MAX_WIDTH: usize = 4096;

    /// Check every field; all problems are reported together.
    pub fn validate(&self) -> Result<()> {
        let mut errs = Vec::new();
        for (k, v) in [
            ("hidden", self.hidden),
            ("fusion", self.fusion),
            ("policy_dim", self.policy_dim),
            ("latent_in", self.latent_in),
        ] {
            if v == 0 || v > Self::MAX_WIDTH {
                errs.push(format!("net.{k} must be in 1..={}, got {v}", Self::MAX_WIDTH));
            }
        }
        if self.k > MAX_SELECTED {
            errs.push(format!("net.k must be in 0..={MAX_SELECTED}, got {}", self.k));
        }
        if !(self.init_log_std.is_finite() && (LOG_STD_MIN..=LOG_STD_MAX).contains(&self.init_log_std)) {
            errs.push(format!("net.init_log_std must be in [{LOG_STD_MIN}, {LOG_STD_MAX}], got {}", self.init_log_std));
        }
        if errs.is_empty() { Ok(()) } else { Err(PerturberError::Config(errs)) }
    }
}

/// What one forward pass returns.
#[derive(Clone, Debug)]
pub struct GOutput {
    /// μ `[B, Z_DIM]`, |μ| < [`MU_MAX`].
    pub mu: Tensor,
    /// log σ `[B, Z_DIM]`, clamped to [[`LOG_STD_MIN`], [`LOG_STD_MAX`]].
    pub log_std: Tensor,
    /// `[B, Z_DIM]` f32: 1 for used dimensions (selected objects and the ego), 0 otherwise.
    pub mask: Tensor,
    /// The selected slots of each scene, in z order.
    pub selections: Vec<Selection>,
    /// Object importance weights w_obj `[B, N_MAX]` (0 at padded slots).
    pub obj_weights: Tensor,
    /// Ego-query attention weights `[B, N_MAX]` (0 at padded slots).
    pub attn: Tensor,
    /// The aggregated object context c_obj `[B, hidden]`.
    pub c_obj: Tensor,
}

/// Softmax of `logits [B, N]` over the entries where `mask [B, N]` is 1. Masked entries get
/// exactly 0 and a row without any valid entry is all 0 (no NaN); differentiable.
pub fn masked_softmax(logits: &Tensor, mask: &Tensor) -> Result<Tensor> {
    // Valid entries keep their logit, masked ones become exactly −1e9 (whatever their logit).
    let shifted = ((logits * mask)? + mask.affine(1e9, -1e9)?)?;
    // The shift is detached: softmax does not depend on it.
    let m = shifted.max_keepdim(1)?.detach();
    let e = (shifted.broadcast_sub(&m)?.exp()? * mask)?;
    // ≥ 1 when any entry is valid (the max contributes e⁰); 1 when none is.
    let denom = (e.sum_keepdim(1)? + mask.max_keepdim(1)?.affine(-1.0, 1.0)?)?;
    Ok(e.broadcast_div(&denom)?)
}

/// Linear layers with ReLU after each (and after the last when `relu_out`).
#[derive(Clone, Debug)]
struct Mlp {
    layers: Vec<Linear>,
    relu_out: bool,
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(&x)?;
            if self.relu_out || i + 1 < self.layers.len() {
                x = x.relu()?;
            }
        }
        Ok(x)
    }
}

/// Seeded parameter creation into a VarMap (one independent stream per tensor, in order).
struct Init<'a> {
    vars: &'a mut HashMap<String, Var>,
    seed: u64,
    stream: u64,
    device: &'a Device,
}

const HE: f64 = std::f64::consts::SQRT_2;

impl Init<'_> {
    fn var(&mut self, name: String, data: Vec<f32>, shape: &[usize]) -> Result<Tensor> {
        let var = Var::from_tensor(&Tensor::from_vec(data, shape, self.device)?)?;
        let t = var.as_tensor().clone();
        self.vars.insert(name, var);
        Ok(t)
    }

    /// `name.weight [out, inp]` uniform in ±gain·√(3/inp); `name.bias [out]` = `bias` (or none).
    fn linear(&mut self, name: &str, inp: usize, out: usize, gain: f64, bias: Option<f32>) -> Result<Linear> {
        let mut rng = Rng::stream(self.seed, self.stream);
        self.stream += 1;
        let bound = gain * (3.0 / inp as f64).sqrt();
        let w: Vec<f32> = (0..out * inp).map(|_| rng.range(-bound, bound) as f32).collect();
        let w = self.var(format!("{name}.weight"), w, &[out, inp])?;
        let b = match bias {
            Some(b) => Some(self.var(format!("{name}.bias"), vec![b; out], &[out])?),
            None => None,
        };
        Ok(Linear::new(w, b))
    }

    fn mlp(&mut self, name: &str, dims: &[usize], relu_out: bool) -> Result<Mlp> {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, d)| self.linear(&format!("{name}.{i}"), d[0], d[1], HE, Some(0.0)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Mlp { layers, relu_out })
    }
}

/// A per-position head over [row, h]: the first layer split into a row part (with bias) and an
/// h part (no bias), which is a Linear over the concatenation without materialising it.
#[derive(Clone, Debug)]
struct PairHead {
    row: Linear,
    h: Linear,
    out: Linear,
}

impl PairHead {
    /// `rows [B·K, H]`, `h [B, F]` → `[B·K, out]`.
    fn forward(&self, rows: &Tensor, h: &Tensor, k: usize) -> Result<Tensor> {
        let (bk, _) = rows.dims2()?;
        let hp = self.h.forward(h)?;
        let width = hp.dim(1)?;
        let hp = hp.unsqueeze(1)?.broadcast_as((bk / k, k, width))?.reshape((bk, width))?;
        Ok(self.out.forward(&(self.row.forward(rows)? + hp)?.relu()?)?)
    }
}

/// G_φ (see the module docs).
pub struct GNet {
    cfg: GNetConfig,
    device: Device,
    varmap: VarMap,
    ego: Mlp,
    obj: Mlp,
    road: Mlp,
    policy: Option<Mlp>,
    attn_q: Linear,
    attn_k: Linear,
    attn_v: Linear,
    fuse: Mlp,
    score: PairHead,
    obj_mu: PairHead,
    obj_log_std: PairHead,
    ego_mu: Mlp,
    ego_log_std: Mlp,
}

impl std::fmt::Debug for GNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GNet").field("cfg", &self.cfg).field("device", &self.device).finish_non_exhaustive()
    }
}

impl GNet {
    /// A freshly initialised G_φ; the same `(cfg, seed)` gives the same weights.
    pub fn new(cfg: GNetConfig, seed: u64, device: &Device) -> Result<GNet> {
        cfg.validate()?;
        let varmap = VarMap::new();
        let (h, f, p) = (cfg.hidden, cfg.fusion, cfg.policy_dim);
        let mut vars = varmap.data().lock().map_err(|_| PerturberError::Poisoned)?;
        let mut init = Init { vars: &mut vars, seed, stream: 0, device };
        let ego = init.mlp("ego", &[EGO_DIM, h, h], true)?;
        let obj = init.mlp("obj", &[OBJ_DIM, h, h], true)?;
        let road = init.mlp("road", &[ROAD_DIM, h, h], true)?;
        let policy = if cfg.use_policy { Some(init.mlp("policy", &[cfg.latent_in, p, p], true)?) } else { None };
        let attn_q = init.linear("attn.q", h, h, 1.0, None)?;
        let attn_k = init.linear("attn.k", h, h, 1.0, None)?;
        let attn_v = init.linear("attn.v", h, h, 1.0, None)?;
        let fused_in = 3 * h + RISK_DIM + if cfg.use_policy { p } else { 0 };
        let fuse = init.mlp("fuse", &[fused_in, f, f], true)?;
        let mut pair = |name: &str, out: usize, gain: f64, bias: f32| -> Result<PairHead> {
            Ok(PairHead {
                row: init.linear(&format!("{name}.row"), h, h, HE, Some(0.0))?,
                h: init.linear(&format!("{name}.h"), f, h, HE, None)?,
                out: init.linear(&format!("{name}.out"), h, out, gain, Some(bias))?,
            })
        };
        let score = pair("score", 1, 1.0, 0.0)?;
        let obj_mu = pair("obj_mu", 2, 0.01, 0.0)?;
        let obj_log_std = pair("obj_log_std", 2, 0.01, cfg.init_log_std)?;
        let mut head = |name: &str, bias: f32| -> Result<Mlp> {
            Ok(Mlp {
                layers: vec![
                    init.linear(&format!("{name}.0"), f, h, HE, Some(0.0))?,
                    init.linear(&format!("{name}.1"), h, 4, 0.01, Some(bias))?,
                ],
                relu_out: false,
            })
        };
        let ego_mu = head("ego_mu", 0.0)?;
        let ego_log_std = head("ego_log_std", cfg.init_log_std)?;
        drop(vars);
        Ok(GNet {
            cfg,
            device: device.clone(),
            varmap,
            ego,
            obj,
            road,
            policy,
            attn_q,
            attn_k,
            attn_v,
            fuse,
            score,
            obj_mu,
            obj_log_std,
            ego_mu,
            ego_log_std,
        })
    }

    /// The network shape.
    pub fn config(&self) -> &GNetConfig {
        &self.cfg
    }

    /// The parameters.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// The device the parameters live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Every parameter with its name, sorted by name.
    pub fn named_vars(&self) -> Result<Vec<(String, Var)>> {
        let vars = self.varmap.data().lock().map_err(|_| PerturberError::Poisoned)?;
        let mut v: Vec<(String, Var)> = vars.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(v)
    }

    /// Number of scalar parameters.
    pub fn num_params(&self) -> Result<usize> {
        Ok(self.named_vars()?.iter().map(|(_, v)| v.elem_count()).sum())
    }

    /// Forward pass over `batch`, differentiable in φ. `z_pi` holds B × `latent_in` floats of
    /// z_π̄ (ignored, and may be empty, without the policy feature). With `selections` (one per
    /// scene, as stored at sampling time) the heads read exactly those slots; without, each
    /// scene's top-K valid slots by score are selected.
    pub fn forward(&self, batch: &FeatureBatch, z_pi: &[f32], selections: Option<&[Selection]>) -> Result<GOutput> {
        let (b, n, hd) = (batch.batch, N_MAX, self.cfg.hidden);
        if b == 0 {
            return Err(PerturberError::Input("G_φ needs a batch of at least one scene".into()));
        }
        let t = batch.tensors(&self.device)?;
        let e_ego = self.ego.forward(&t.ego)?;
        let e_obj = self.obj.forward(&t.obj.reshape((b * n, OBJ_DIM))?)?;
        let r = batch.num_roads;
        let e_road = if r == 0 {
            Tensor::zeros((b, hd), DType::F32, &self.device)?
        } else {
            let act = self.road.forward(&t.road.reshape((b * r, ROAD_DIM))?)?.reshape((b, r, hd))?;
            act.broadcast_mul(&t.road_mask.unsqueeze(2)?)?.max(1)?
        };

        // Ego-query attention over the valid objects.
        let q = self.attn_q.forward(&e_ego)?;
        let keys = self.attn_k.forward(&e_obj)?.reshape((b, n, hd))?;
        let values = self.attn_v.forward(&e_obj)?.reshape((b, n, hd))?;
        let logits = (keys.broadcast_mul(&q.unsqueeze(1)?)?.sum(2)? * (1.0 / (hd as f64).sqrt()))?;
        let attn = masked_softmax(&logits, &t.obj_mask)?;
        let c_obj = attn.unsqueeze(2)?.broadcast_mul(&values)?.sum(1)?;

        let mut parts = vec![e_ego, c_obj.clone(), e_road, t.risk.clone()];
        if let Some(policy) = &self.policy {
            let want = b * self.cfg.latent_in;
            if z_pi.len() != want {
                return Err(PerturberError::Input(format!(
                    "z_pi has {} floats, want B {b} × latent_in {}",
                    z_pi.len(),
                    self.cfg.latent_in
                )));
            }
            parts.push(policy.forward(&Tensor::from_slice(z_pi, (b, self.cfg.latent_in), &self.device)?)?);
        }
        let h = self.fuse.forward(&Tensor::cat(&parts, 1)?)?;

        // Object scores and the top-K selection (on detached logits).
        let score_logits = self.score.forward(&e_obj, &h, n)?.reshape((b, n))?;
        let obj_weights = masked_softmax(&score_logits, &t.obj_mask)?;
        let selections = match selections {
            Some(s) => self.check_selections(batch, s)?,
            None => {
                let scores: Vec<f32> = score_logits.detach().flatten_all()?.to_vec1()?;
                (0..b)
                    .map(|i| {
                        let valid: [bool; N_MAX] = std::array::from_fn(|s| batch.obj_valid(i, s));
                        top_k(&scores[i * n..(i + 1) * n], &valid, self.cfg.k)
                    })
                    .collect()
            }
        };

        // Gather the selected rows; unused positions read a zero row (they are masked out, and
        // this keeps their μ independent of whatever a padded slot holds).
        let k = MAX_SELECTED;
        let mut idx = Vec::with_capacity(b * k);
        let mut used = Vec::with_capacity(b * k);
        for (i, s) in selections.iter().enumerate() {
            for p in 0..k {
                idx.push((i * n + s.slots().get(p).copied().unwrap_or(0) as usize) as u32);
                used.push(if p < s.len() { 1f32 } else { 0.0 });
            }
        }
        let idx = Tensor::from_vec(idx, b * k, &self.device)?;
        let used = Tensor::from_vec(used, (b * k, 1), &self.device)?;
        let w_sel = obj_weights.flatten_all()?.index_select(&idx, 0)?.unsqueeze(1)?;
        let factor = match self.cfg.row_scale {
            RowScale::Weight => w_sel,
            RowScale::StraightThrough => (&w_sel - w_sel.detach())?.affine(1.0, 1.0)?,
        };
        let rows = e_obj.index_select(&idx, 0)?.broadcast_mul(&(factor * used)?)?;

        let obj_mu = self.obj_mu.forward(&rows, &h, k)?.reshape((b, 2 * k))?;
        let obj_ls = self.obj_log_std.forward(&rows, &h, k)?.reshape((b, 2 * k))?;
        let mu_pre = Tensor::cat(&[obj_mu, self.ego_mu.forward(&h)?], 1)?;
        let mu = ((mu_pre / MU_MAX as f64)?.tanh()? * MU_MAX as f64)?;
        let log_std = Tensor::cat(&[obj_ls, self.ego_log_std.forward(&h)?], 1)?.clamp(LOG_STD_MIN, LOG_STD_MAX)?;
        let mask: Vec<f32> = selections.iter().flat_map(|s| s.z_mask()).collect();
        let mask = Tensor::from_vec(mask, (b, Z_DIM), &self.device)?;
        Ok(GOutput { mu, log_std, mask, selections, obj_weights, attn, c_obj })
    }

    fn check_selections(&self, batch: &FeatureBatch, s: &[Selection]) -> Result<Vec<Selection>> {
        if s.len() != batch.batch {
            return Err(PerturberError::Input(format!("{} selections for a batch of {}", s.len(), batch.batch)));
        }
        for (i, sel) in s.iter().enumerate() {
            if sel.len() > self.cfg.k {
                return Err(PerturberError::Input(format!(
                    "selection {i} has {} slots, K is {}",
                    sel.len(),
                    self.cfg.k
                )));
            }
            if let Some(&slot) = sel.slots().iter().find(|&&slot| !batch.obj_valid(i, slot as usize)) {
                return Err(PerturberError::Input(format!("selection {i} selects slot {slot}, which is padding")));
            }
        }
        Ok(s.to_vec())
    }
}

#[cfg(test)]
mod tests;
