//! π_θ, the late-fusion actor-critic (ARCHITECTURE §7, paper Table 2).
//!
//! ```text
//! obs [B, D] ─┬─ ego (6)        ── Linear 6→H  + tanh ─────────────────────────┐
//!             ├─ partners P×10  ── Linear 10→H + tanh, shared, max over valid ─┼─ concat 3H
//!             └─ roads    R×13  ── Linear 13→H + tanh, shared, max over valid ─┘
//!   concat ── Linear 3H→L + tanh = z_π (L) ─┬─ actor  Linear L→91 (logits)
//!                                           └─ critic Linear L→1  (value)
//! ```
//!
//! Each encoder is one `Linear + tanh` (ours; the paper gives only "MLP, hidden 64"): it keeps
//! the learner cheap and lets the three encoders run as the fused kernel
//! [`crate::kernels::slot_encode_groups`], which never materialises per-slot activations. A slot is
//! valid when any of its features is nonzero; an all-padded group pools to 0.
//!
//! Parameters live in a candle-nn [`VarMap`] under `ego.*`, `partner.*`, `road.*`, `fuse.*`,
//! `actor.*`, `critic.*` (`weight [out, in]`, `bias [out]`). Initialisation is orthogonal with
//! gain √2 for the hidden layers, 0.01 for the actor head and 1.0 for the critic head, zero
//! biases, from a `u64` seed.

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Linear, VarBuilder, VarMap};
use tpsp_sim::config::ObsLayout;
use tpsp_sim::rng::Rng;

use crate::config::AccelHead;
use crate::kernels::{SlotSpec, bias_tanh, slot_encode_groups};
use crate::{NUM_ACTIONS, PolicyConfig, PolicyError, Result, init};
use tpsp_sim::world::dynamics::{NUM_ACCEL, NUM_STEER, steer_of};

/// What one forward pass returns.
#[derive(Clone, Debug)]
pub struct PolicyOutput {
    /// Action logits `[B, 91]`.
    pub logits: Tensor,
    /// State values `[B]`.
    pub value: Tensor,
    /// The latent z_π `[B, latent]` (detached in [`Policy::forward_detached`]).
    pub latent: Tensor,
}

/// One parameter tensor: its VarMap name, shape `[out, in]` (or `[out]`) and init gain.
pub(crate) struct ParamSpec {
    pub name: &'static str,
    pub shape: Vec<usize>,
    /// Orthogonal gain; `None` = zeros (biases).
    pub gain: Option<f64>,
}

/// Outputs of the actor head: 91 joint logits, or 13 + 7 factored ones.
pub(crate) fn actor_outputs(cfg: &PolicyConfig) -> usize {
    match (cfg.factored_actions, cfg.accel_head) {
        (true, AccelHead::Gaussian) => NUM_STEER + 2,
        (true, AccelHead::Categorical) => NUM_STEER + NUM_ACCEL,
        (false, _) => NUM_ACTIONS,
    }
}

/// The fixed `[13 + 7, 91]` 0/1 matrix that turns factored logits (steer 0..13, then accel
/// 0..7) into joint ones: joint[a] = steer[a % 13] + accel[a / 13] (action = accel·13 + steer).
fn expansion(device: &Device) -> Result<Tensor> {
    let mut m = vec![0f32; (NUM_STEER + NUM_ACCEL) * NUM_ACTIONS];
    for a in 0..NUM_ACTIONS {
        m[(a % NUM_STEER) * NUM_ACTIONS + a] = 1.0;
        m[(NUM_STEER + a / NUM_STEER) * NUM_ACTIONS + a] = 1.0;
    }
    Ok(Tensor::from_vec(m, (NUM_STEER + NUM_ACCEL, NUM_ACTIONS), device)?)
}

/// The discretised-Gaussian acceleration head ([`AccelHead::Gaussian`]): `head [B, 13 + 2]`
/// (steering logits, then the raw centre and width) → `[B, 13 + 7]` factored logits. In bin
/// units around the middle bin: μ = 3.5·tanh(x₀) ∈ (−3.5, 3.5), σ = 0.3 + 1.7·e^{clamp(x₁, −6, 1.5)}
/// (2 bins at x₁ = 0, a near-uniform start; at least 0.3, where the next bin has ~0.4% of the
/// mass), and logit_k = −(k − 3 − μ)² / (2σ²).
pub(crate) fn gaussian_accel_logits(head: &Tensor) -> Result<Tensor> {
    let b = head.dim(0)?;
    let steer = head.narrow(1, 0, NUM_STEER)?;
    let mu = (head.narrow(1, NUM_STEER, 1)?.tanh()? * GAUSS_MU_MAX)?;
    let sigma =
        ((head.narrow(1, NUM_STEER + 1, 1)?.clamp(-6.0f32, 1.5f32)?.exp()? * GAUSS_SIGMA_SCALE)? + GAUSS_SIGMA_MIN)?;
    let mid = (NUM_ACCEL / 2) as f32;
    let bins: Vec<f32> = (0..NUM_ACCEL).map(|k| k as f32 - mid).collect();
    let bins = Tensor::from_vec(bins, (1, NUM_ACCEL), head.device())?.broadcast_as((b, NUM_ACCEL))?;
    let d = bins.broadcast_sub(&mu)?;
    let two_var = (sigma.sqr()? * 2.0)?;
    let accel = d.sqr()?.broadcast_div(&two_var)?.neg()?;
    Ok(Tensor::cat(&[&steer, &accel], 1)?)
}

/// μ's range of the Gaussian head, in bins from the middle one.
const GAUSS_MU_MAX: f64 = 3.5;
/// σ's floor and scale of the Gaussian head, in bins.
const GAUSS_SIGMA_MIN: f64 = 0.3;
const GAUSS_SIGMA_SCALE: f64 = 1.7;

/// Every parameter of π_θ for `cfg`, in a fixed order (also the order of seeded init streams).
pub(crate) fn param_specs(cfg: &PolicyConfig) -> Vec<ParamSpec> {
    let (h, l) = (cfg.hidden, cfg.latent);
    let sqrt2 = std::f64::consts::SQRT_2;
    let layers: [(&'static str, &'static str, usize, usize, f64); 6] = [
        ("ego.weight", "ego.bias", h, ObsLayout::EGO_DIM, sqrt2),
        ("partner.weight", "partner.bias", h, ObsLayout::PARTNER_DIM, sqrt2),
        ("road.weight", "road.bias", h, ObsLayout::ROAD_DIM, sqrt2),
        ("fuse.weight", "fuse.bias", l, cfg.fused_dim(), sqrt2),
        ("actor.weight", "actor.bias", actor_outputs(cfg), l, 0.01),
        ("critic.weight", "critic.bias", 1, l, 1.0),
    ];
    layers
        .into_iter()
        .flat_map(|(w, b, out, inp, gain)| {
            [
                ParamSpec { name: w, shape: vec![out, inp], gain: Some(gain) },
                ParamSpec { name: b, shape: vec![out], gain: None },
            ]
        })
        .collect()
}

/// π_θ: late-fusion actor-critic over one [`ObsLayout`].
///
/// The fused kernels run on the CPU (`Device::Cpu`); on another device `forward` returns an
/// error. Parameters are candle `Var`s in [`Policy::varmap`], so an optimiser built over
/// `varmap().all_vars()` trains it, and [`Policy::load_weights_from`] updates it in place.
pub struct Policy {
    cfg: PolicyConfig,
    device: Device,
    varmap: VarMap,
    /// (weight `[out, in]`, bias `[out]`) of the ego, partner and road encoders and of the
    /// fusion layer; these run as fused kernels, the heads as candle-nn `Linear`s.
    ego: (Tensor, Tensor),
    partner: (Tensor, Tensor),
    road: (Tensor, Tensor),
    fuse: (Tensor, Tensor),
    actor: Linear,
    critic: Linear,
    /// Factored head: the expansion to joint logits ([`expansion`]).
    expand: Option<Tensor>,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy").field("cfg", &self.cfg).field("device", &self.device).finish_non_exhaustive()
    }
}

impl Policy {
    /// A freshly initialised π_θ; the same `(cfg, seed)` gives the same weights.
    pub fn new(cfg: PolicyConfig, seed: u64, device: &Device) -> Result<Policy> {
        cfg.validate()?;
        let varmap = VarMap::new();
        {
            let mut vars = varmap.data().lock().map_err(|_| PolicyError::Poisoned)?;
            for (idx, p) in param_specs(&cfg).iter().enumerate() {
                let data = match (p.gain, p.shape.as_slice()) {
                    (Some(gain), &[rows, cols]) => {
                        init::orthogonal(rows, cols, gain, &mut Rng::stream(seed, idx as u64))
                    }
                    _ => vec![0f32; p.shape.iter().product()],
                };
                let t = Tensor::from_vec(data, p.shape.as_slice(), device)?;
                vars.insert(p.name.to_string(), Var::from_tensor(&t)?);
            }
        }
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let (h, l) = (cfg.hidden, cfg.latent);
        let pair = |name: &str, out: usize, inp: usize| -> Result<(Tensor, Tensor)> {
            Ok((vb.pp(name).get((out, inp), "weight")?, vb.pp(name).get(out, "bias")?))
        };
        let lin = |name: &str, inp: usize, out: usize| -> Result<Linear> {
            Ok(Linear::new(vb.pp(name).get((out, inp), "weight")?, Some(vb.pp(name).get(out, "bias")?)))
        };
        Ok(Policy {
            ego: pair("ego", h, ObsLayout::EGO_DIM)?,
            partner: pair("partner", h, ObsLayout::PARTNER_DIM)?,
            road: pair("road", h, ObsLayout::ROAD_DIM)?,
            fuse: pair("fuse", l, cfg.fused_dim())?,
            actor: lin("actor", l, actor_outputs(&cfg))?,
            critic: lin("critic", l, 1)?,
            expand: if cfg.factored_actions { Some(expansion(device)?) } else { None },
            cfg,
            device: device.clone(),
            varmap,
        })
    }

    /// Start the actor from an action prior instead of the uniform one: the actor bias becomes
    /// logit(a) = −½·(steer(a)/`steer_std_rad`)², so a fresh policy steers mostly straight and
    /// draws every acceleration alike (*ours*, `learner.steer_prior_rad`). Random steering over
    /// ±0.6 rad leaves the road within about a second, so a uniform start spends its early
    /// episodes off-road. The prior only shifts the logits; learning can undo it.
    pub fn set_steer_prior(&self, steer_std_rad: f32) -> Result<()> {
        if !(steer_std_rad > 0.0 && steer_std_rad.is_finite()) {
            return Err(PolicyError::Shape(format!("steer prior std must be positive, got {steer_std_rad}")));
        }
        let prior = |steer: f32| -0.5 * (steer / steer_std_rad) * (steer / steer_std_rad);
        let bias: Vec<f32> = if self.cfg.factored_actions {
            // Steering logits carry the prior; the acceleration outputs stay 0 (uniform logits,
            // or a Gaussian head's centre 0 and its starting width).
            let accel_outputs = actor_outputs(&self.cfg) - NUM_STEER;
            (0..NUM_STEER).map(|i| prior(steer_of(i))).chain(std::iter::repeat_n(0.0, accel_outputs)).collect()
        } else {
            (0..NUM_ACTIONS as u16).map(|a| prior(tpsp_sim::world::dynamics::decode_action(a).1)).collect()
        };
        let n = bias.len();
        let t = Tensor::from_vec(bias, n, &self.device)?;
        let vars = self.varmap.data().lock().map_err(|_| PolicyError::Poisoned)?;
        match vars.get("actor.bias") {
            Some(v) => Ok(v.set(&t)?),
            None => Err(PolicyError::Shape("the policy has no actor.bias".into())),
        }
    }

    /// The network shape.
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// The parameters (for the optimiser and for snapshots).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// The device the parameters live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Number of scalar parameters.
    pub fn num_params(&self) -> usize {
        param_specs(&self.cfg).iter().map(|p| p.shape.iter().product::<usize>()).sum()
    }

    /// Forward pass on `obs [B, D]` (f32), differentiable in the parameters.
    pub fn forward(&self, obs: &Tensor) -> Result<PolicyOutput> {
        self.run(obs, false)
    }

    /// Forward pass that records no autograd graph (actors, evaluation, the perturber's z_π̄).
    pub fn forward_detached(&self, obs: &Tensor) -> Result<PolicyOutput> {
        self.run(obs, true)
    }

    fn run(&self, obs: &Tensor, detach: bool) -> Result<PolicyOutput> {
        let d = self.cfg.layout.dim();
        match obs.dims() {
            &[_, cols] if cols == d && obs.dtype() == DType::F32 => {}
            dims => {
                return Err(PolicyError::Shape(format!("obs must be [B, {d}] f32, got {dims:?} {:?}", obs.dtype())));
            }
        }
        let t = |x: &Tensor| if detach { x.detach() } else { x.clone() };
        let l = |x: &Linear| Linear::new(t(x.weight()), x.bias().map(t));
        let layout = &self.cfg.layout;
        let ego_spec = SlotSpec { offset: 0, num_slots: 1, feat: ObsLayout::EGO_DIM, masked: false };
        let partner_spec = SlotSpec {
            offset: layout.partner_offset(),
            num_slots: layout.num_partners,
            feat: ObsLayout::PARTNER_DIM,
            masked: true,
        };
        let road_spec = SlotSpec {
            offset: layout.road_offset(),
            num_slots: layout.num_roads,
            feat: ObsLayout::ROAD_DIM,
            masked: true,
        };
        // The three encoders as one fused node: weights concatenated along the input dim.
        let w_enc = Tensor::cat(&[&t(&self.ego.0), &t(&self.partner.0), &t(&self.road.0)], 1)?;
        let b_enc = Tensor::cat(&[&t(&self.ego.1), &t(&self.partner.1), &t(&self.road.1)], 0)?;
        let fused = slot_encode_groups(obs, &w_enc, &b_enc, &[ego_spec, partner_spec, road_spec])?;
        let latent = bias_tanh(&fused.matmul(&t(&self.fuse.0).t()?)?, &t(&self.fuse.1))?;
        let head = l(&self.actor).forward(&latent)?;
        let head = match self.cfg.accel_head {
            AccelHead::Gaussian => gaussian_accel_logits(&head)?,
            AccelHead::Categorical => head,
        };
        let logits = match &self.expand {
            Some(m) => head.matmul(m)?,
            None => head,
        };
        let value = l(&self.critic).forward(&latent)?.squeeze(1)?;
        Ok(PolicyOutput { logits, value, latent })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn tiny_cfg() -> PolicyConfig {
        PolicyConfig {
            layout: ObsLayout { num_partners: 3, num_roads: 4 },
            hidden: 8,
            latent: 5,
            factored_actions: false,
            accel_head: AccelHead::Categorical,
        }
    }

    /// Random observations with some partner / road slots zero-padded.
    pub(crate) fn random_obs(layout: &ObsLayout, rows: usize, seed: u64) -> Vec<f32> {
        let mut rng = Rng::new(seed);
        let d = layout.dim();
        let mut obs: Vec<f32> = (0..rows * d).map(|_| rng.normal() as f32).collect();
        for r in 0..rows {
            let row = &mut obs[r * d..(r + 1) * d];
            let keep_p = r % (layout.num_partners + 1);
            for s in keep_p..layout.num_partners {
                let o = layout.partner_offset() + s * ObsLayout::PARTNER_DIM;
                row[o..o + ObsLayout::PARTNER_DIM].fill(0.0);
            }
            let keep_r = (r * 7) % (layout.num_roads + 1);
            for s in keep_r..layout.num_roads {
                let o = layout.road_offset() + s * ObsLayout::ROAD_DIM;
                row[o..o + ObsLayout::ROAD_DIM].fill(0.0);
            }
        }
        obs
    }

    fn out_vec(p: &Policy, obs: &[f32], rows: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let t = Tensor::from_slice(obs, (rows, p.config().layout.dim()), &Device::Cpu).unwrap();
        let o = p.forward(&t).unwrap();
        (
            o.logits.flatten_all().unwrap().to_vec1().unwrap(),
            o.value.to_vec1().unwrap(),
            o.latent.flatten_all().unwrap().to_vec1().unwrap(),
        )
    }

    #[test]
    fn shapes_and_param_count() {
        let p = Policy::new(PolicyConfig::default(), 1, &Device::Cpu).unwrap();
        let obs = Tensor::from_vec(random_obs(&ObsLayout::DEFAULT, 5, 2), (5, 998), &Device::Cpu).unwrap();
        let o = p.forward(&obs).unwrap();
        assert_eq!(o.logits.dims(), &[5, 91]);
        assert_eq!(o.value.dims(), &[5]);
        assert_eq!(o.latent.dims(), &[5, 64]);
        // ego, partner, road, fuse, actor, critic: weights + biases.
        let want = (64 * 6 + 64) + (64 * 10 + 64) + (64 * 13 + 64) + (64 * 192 + 64) + (91 * 64 + 91) + (64 + 1);
        assert_eq!(want, 20_380);
        assert_eq!(p.num_params(), want);
        assert_eq!(p.varmap().all_vars().iter().map(|v| v.elem_count()).sum::<usize>(), want);
        assert!(p.forward(&obs.narrow(1, 0, 997).unwrap()).is_err());
    }

    #[test]
    fn initialisation_is_seeded_and_heads_scaled() {
        let cfg = tiny_cfg();
        let obs = random_obs(&cfg.layout, 6, 3);
        let a = out_vec(&Policy::new(cfg, 9, &Device::Cpu).unwrap(), &obs, 6);
        let b = out_vec(&Policy::new(cfg, 9, &Device::Cpu).unwrap(), &obs, 6);
        let c = out_vec(&Policy::new(cfg, 10, &Device::Cpu).unwrap(), &obs, 6);
        assert_eq!(a, b);
        assert_ne!(a, c);
        // Actor gain 0.01: near-uniform initial policy.
        assert!(a.0.iter().all(|l| l.abs() < 0.05), "{:?}", a.0);
        let p = Policy::new(cfg, 9, &Device::Cpu).unwrap();
        let bias: Vec<f32> = p.fuse.1.to_vec1().unwrap();
        assert!(bias.iter().all(|&b| b == 0.0));
    }

    /// Copy every parameter (shapes do not depend on P or R) and perturb the biases so that a
    /// zero slot, if it were not masked, would visibly win or lose the max.
    fn same_weights(src: &Policy, dst: &Policy) {
        let src_vars = src.varmap().data().lock().unwrap();
        let dst_vars = dst.varmap().data().lock().unwrap();
        for (name, v) in src_vars.iter() {
            dst_vars[name].set(v.as_tensor()).unwrap();
        }
    }

    #[test]
    fn padded_slots_equal_absent_slots() {
        let (l3, l2) = (ObsLayout { num_partners: 3, num_roads: 4 }, ObsLayout { num_partners: 2, num_roads: 3 });
        let p3 = Policy::new(PolicyConfig { layout: l3, ..tiny_cfg() }, 4, &Device::Cpu).unwrap();
        let p2 = Policy::new(PolicyConfig { layout: l2, ..tiny_cfg() }, 5, &Device::Cpu).unwrap();
        for v in p3.varmap().all_vars() {
            if v.rank() == 1 {
                v.set(&Tensor::full(0.3f32, v.shape(), &Device::Cpu).unwrap()).unwrap();
            }
        }
        same_weights(&p3, &p2);
        let (pf, rf) = (ObsLayout::PARTNER_DIM, ObsLayout::ROAD_DIM);
        let mut rng = Rng::new(11);
        for trial in 0..20 {
            // Layout P=3, R=4 with one padded partner slot and one padded road slot at varying
            // positions; the same objects in layout P=2, R=3 with no padding.
            let ego: Vec<f32> = (0..ObsLayout::EGO_DIM).map(|_| rng.normal() as f32).collect();
            let partners: Vec<Vec<f32>> = (0..2).map(|_| (0..pf).map(|_| rng.normal() as f32).collect()).collect();
            let roads: Vec<Vec<f32>> = (0..3).map(|_| (0..rf).map(|_| rng.normal() as f32).collect()).collect();
            let (pad_p, pad_r) = (trial % 3, trial % 4);
            let mut row3 = ego.clone();
            let mut it = partners.iter();
            for s in 0..3 {
                row3.extend(if s == pad_p { vec![0.0; pf] } else { it.next().unwrap().clone() });
            }
            let mut it = roads.iter();
            for s in 0..4 {
                row3.extend(if s == pad_r { vec![0.0; rf] } else { it.next().unwrap().clone() });
            }
            let row2: Vec<f32> =
                ego.iter().chain(partners.iter().flatten()).chain(roads.iter().flatten()).copied().collect();
            let (a, b) = (out_vec(&p3, &row3, 1), out_vec(&p2, &row2, 1));
            assert!(a == b, "trial {trial}: padding changed the output");
        }
        // All partner slots padded: the partner encoder gives exactly 0, whatever the bias.
        let t = Tensor::zeros((1, l3.dim()), DType::F32, &Device::Cpu).unwrap();
        let spec = SlotSpec { offset: l3.partner_offset(), num_slots: 3, feat: pf, masked: true };
        let enc = crate::kernels::slot_encode(&t, &p3.partner.0, &p3.partner.1, spec).unwrap();
        assert!(enc.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|&v| v == 0.0));
        // And an unmasked zero slot would not be 0 (the bias is 0.3): the mask is what does it.
        let unmasked = crate::kernels::slot_encode(
            &t,
            &p3.ego.0,
            &p3.ego.1,
            SlotSpec { offset: 0, num_slots: 1, feat: 6, masked: false },
        );
        assert!(unmasked.unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|&v| v > 0.2));
    }

    #[test]
    fn batch_rows_are_independent() {
        let cfg = tiny_cfg();
        let p = Policy::new(cfg, 4, &Device::Cpu).unwrap();
        let rows = 70; // spans several kernel tasks
        let obs = random_obs(&cfg.layout, rows, 8);
        let all = out_vec(&p, &obs, rows);
        let d = cfg.layout.dim();
        // Equal up to float rounding (the matmul kernel blocks differently for other batch sizes).
        for r in [0, 33, 69] {
            let one = out_vec(&p, &obs[r * d..(r + 1) * d], 1);
            assert!((one.1[0] - all.1[r]).abs() < 1e-6);
            let row = &all.0[r * NUM_ACTIONS..(r + 1) * NUM_ACTIONS];
            assert!(one.0.iter().zip(row).all(|(a, b)| (a - b).abs() < 1e-6), "row {r} differs");
        }
    }

    #[test]
    fn factored_head_is_a_product_of_steering_and_acceleration() {
        let cfg = PolicyConfig { factored_actions: true, ..tiny_cfg() };
        let p = Policy::new(cfg, 7, &Device::Cpu).unwrap();
        assert_eq!(p.num_params(), Policy::new(tiny_cfg(), 7, &Device::Cpu).unwrap().num_params() - 71 * (5 + 1));
        p.set_steer_prior(0.15).unwrap();
        let obs = random_obs(&cfg.layout, 3, 9);
        let (logits, _, _) = out_vec(&p, &obs, 3);
        // log π(a) = log π(steer) + log π(accel): the joint log-softmax of each row equals the
        // sum of the two marginal log-softmaxes.
        let lsm = |v: &[f32]| -> Vec<f64> {
            let m = v.iter().cloned().fold(f32::MIN, f32::max) as f64;
            let z: f64 = v.iter().map(|&x| (x as f64 - m).exp()).sum();
            v.iter().map(|&x| x as f64 - m - z.ln()).collect()
        };
        for row in logits.chunks(NUM_ACTIONS) {
            let joint = lsm(row);
            // Steering marginal: logits of accel 0 differ from the steer logits by a constant.
            let steer = lsm(&row[..NUM_STEER]);
            let accel = lsm(&(0..NUM_ACCEL).map(|k| row[k * NUM_STEER]).collect::<Vec<_>>());
            for a in 0..NUM_ACTIONS {
                let want = steer[a % NUM_STEER] + accel[a / NUM_STEER];
                assert!((joint[a] - want).abs() < 1e-5, "action {a}: {} vs {want}", joint[a]);
            }
        }
    }

    #[test]
    fn the_gaussian_accel_head_scores_bins_by_their_distance_from_mu() {
        // By hand: μ = −1 bin (x₀ = atanh(−1/3.5)), σ = 1 bin (x₁ = ln(0.7/1.7)), so
        // logit_k = −(k − 3 + 1)²/2 = [−2, −0.5, 0, −0.5, −2, −4.5, −8]: the −4/3 m/s² bin leads.
        let mut row = vec![0.5f32; NUM_STEER];
        row.extend([(-1.0f64 / 3.5).atanh() as f32, (0.7f64 / 1.7).ln() as f32]);
        let head = Tensor::from_vec(row, (1, NUM_STEER + 2), &Device::Cpu).unwrap();
        let out: Vec<f32> = gaussian_accel_logits(&head).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(out.len(), NUM_STEER + NUM_ACCEL);
        assert!(out[..NUM_STEER].iter().all(|&v| v == 0.5), "the steering logits pass through");
        let want = [-2.0f32, -0.5, 0.0, -0.5, -2.0, -4.5, -8.0];
        for (k, (&got, want)) in out[NUM_STEER..].iter().zip(want).enumerate() {
            assert!((got - want).abs() < 1e-4, "bin {k}: {got} vs {want}");
        }
        // At x = 0 (a fresh policy): μ = 0, σ = 2, a broad start centred on holding speed.
        let zero = Tensor::zeros((1, NUM_STEER + 2), DType::F32, &Device::Cpu).unwrap();
        let z: Vec<f32> = gaussian_accel_logits(&zero).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!((z[NUM_STEER] - (-9.0 / 8.0)).abs() < 1e-5, "−3²/(2·2²): {}", z[NUM_STEER]);
    }

    #[test]
    fn a_gaussian_head_policy_is_unimodal_in_acceleration_and_trains() {
        let cfg = PolicyConfig { factored_actions: true, accel_head: AccelHead::Gaussian, ..tiny_cfg() };
        let p = Policy::new(cfg, 11, &Device::Cpu).unwrap();
        let categorical = Policy::new(PolicyConfig { factored_actions: true, ..tiny_cfg() }, 11, &Device::Cpu).unwrap();
        assert_eq!(p.num_params(), categorical.num_params() - 5 * (5 + 1), "2 acceleration outputs, not 7");
        p.set_steer_prior(0.15).unwrap();
        // Push the head's weights far from init so the distributions are sharp and varied.
        {
            let vars = p.varmap().data().lock().unwrap();
            let w = vars.get("actor.weight").unwrap();
            let big = (w.as_tensor() * 300.0).unwrap();
            w.set(&big).unwrap();
        }
        let obs = random_obs(&cfg.layout, 16, 4);
        let (logits, _, _) = out_vec(&p, &obs, 16);
        for row in logits.chunks(NUM_ACTIONS) {
            let accel: Vec<f32> = (0..NUM_ACCEL).map(|k| row[k * NUM_STEER]).collect();
            let top = (0..NUM_ACCEL).max_by(|&a, &b| accel[a].total_cmp(&accel[b])).unwrap();
            assert!(accel[..=top].windows(2).all(|w| w[0] <= w[1]), "rising to the mode: {accel:?}");
            assert!(accel[top..].windows(2).all(|w| w[0] >= w[1]), "falling after it: {accel:?}");
        }
        // Gradients reach the head's two acceleration outputs.
        let t = Tensor::from_vec(obs, (16, cfg.layout.dim()), &Device::Cpu).unwrap();
        let out = p.forward(&t).unwrap();
        let loss = out.logits.sqr().unwrap().mean_all().unwrap();
        let grads = loss.backward().unwrap();
        let vars = p.varmap().data().lock().unwrap();
        let g = grads.get(vars.get("actor.weight").unwrap().as_tensor()).expect("actor.weight has a gradient");
        let g: Vec<Vec<f32>> = g.to_vec2().unwrap();
        assert!(g[NUM_STEER..].iter().flatten().any(|&v| v != 0.0), "μ and σ get gradients");
    }
}
