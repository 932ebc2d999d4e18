//! [`PolicyConfig`]: the observation layout π_θ reads and the widths of its layers.

use serde::{Deserialize, Serialize};
use tpsp_sim::config::ObsLayout;

use crate::{PolicyError, Result};

/// Network shape of π_θ (paper Table 2). Validate with [`PolicyConfig::validate`]; every
/// constructor in this crate does.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    /// Observation layout (default P = 16 partners, R = 64 road segments, D = 998 floats).
    pub layout: ObsLayout,
    /// Width of each encoder's output (ego, partner, road) (default 64).
    pub hidden: usize,
    /// Width of the latent z_π that the actor and critic heads read (default 64).
    pub latent: usize,
    /// Factored actor head (default false): 13 steering + 7 acceleration logits whose sums
    /// are the 91 joint logits, so π(a) = π(steer)·π(accel) and what is learnt about one
    /// steering bin holds for every acceleration. The 91-way joint distribution, its sampling,
    /// log-probabilities and entropy are unchanged downstream.
    pub factored_actions: bool,
    /// How the factored head scores the 7 acceleration bins (default [`AccelHead::Categorical`]).
    pub accel_head: AccelHead,
}

/// The acceleration part of the factored actor head.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AccelHead {
    /// Seven free logits, one per bin.
    #[default]
    Categorical,
    /// A discretised Gaussian over the bin indices (*ours*): two outputs, a centre μ and a width
    /// σ, give logit_k = −(k − 3 − μ)² / (2σ²), so the distribution over the bins is unimodal and
    /// its most likely bin is the one nearest μ. A categorical head can put its mass on two
    /// distant bins (hard braking and holding speed): sampled, the mixture keeps a mean
    /// deceleration, while greedy decoding takes one mode and drops the other. The
    /// ordinal/Gaussian parameterisations of Tang & Agrawal 2020 ("Discretizing continuous
    /// action space for on-policy optimization") share this structure.
    Gaussian,
}

impl AccelHead {
    /// The config name.
    pub fn as_str(self) -> &'static str {
        match self {
            AccelHead::Categorical => "categorical",
            AccelHead::Gaussian => "gaussian",
        }
    }
}

impl std::str::FromStr for AccelHead {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<AccelHead, String> {
        match s {
            "categorical" => Ok(AccelHead::Categorical),
            "gaussian" => Ok(AccelHead::Gaussian),
            o => Err(format!("must be categorical | gaussian, got {o:?}")),
        }
    }
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            layout: ObsLayout::DEFAULT,
            hidden: 64,
            latent: 64,
            factored_actions: false,
            accel_head: AccelHead::Categorical,
        }
    }
}

impl PolicyConfig {
    /// Largest accepted width; keeps a corrupt snapshot from asking for huge allocations.
    pub const MAX_WIDTH: usize = 4096;

    /// Check every field; all problems are reported together.
    pub fn validate(&self) -> Result<()> {
        let mut errs = Vec::new();
        let l = &self.layout;
        if l.num_partners == 0 || l.num_partners > 256 {
            errs.push(format!("layout.num_partners must be in 1..=256, got {}", l.num_partners));
        }
        if l.num_roads == 0 || l.num_roads > 1024 {
            errs.push(format!("layout.num_roads must be in 1..=1024, got {}", l.num_roads));
        }
        for (k, v) in [("hidden", self.hidden), ("latent", self.latent)] {
            if v == 0 || v > Self::MAX_WIDTH {
                errs.push(format!("{k} must be in 1..={}, got {v}", Self::MAX_WIDTH));
            }
        }
        if self.accel_head == AccelHead::Gaussian && !self.factored_actions {
            errs.push(
                "accel_head = gaussian needs factored_actions (the head scores the acceleration bins apart)".into(),
            );
        }
        if errs.is_empty() { Ok(()) } else { Err(PolicyError::Config(errs)) }
    }

    /// Width of the concatenated encoder outputs fed to the fusion layer (3 · hidden).
    pub fn fused_dim(&self) -> usize {
        3 * self.hidden
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_paper_shape() {
        let c = PolicyConfig::default();
        c.validate().unwrap();
        assert_eq!((c.hidden, c.latent, c.layout.dim()), (64, 64, 998));
        let back: PolicyConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn validate_reports_all() {
        let c = PolicyConfig {
            layout: ObsLayout { num_partners: 0, num_roads: 5000 },
            hidden: 0,
            latent: 64,
            factored_actions: false,
            accel_head: AccelHead::Gaussian,
        };
        match c.validate() {
            Err(PolicyError::Config(errs)) => assert_eq!(errs.len(), 4, "{errs:?}"),
            other => panic!("expected config error, got {other:?}"),
        }
        assert!(serde_json::from_str::<PolicyConfig>(r#"{"hiden": 3}"#).is_err());
    }
}
