//! Simulator configuration: control mode, observation layout, collision and reward settings.
//!
//! [`SimConfig`] is validated once ([`SimConfig::validate`]); the observation layout
//! [`ObsLayout`] is the one description of the observation vector shared by sim, policy and
//! perturber.

use serde::{Deserialize, Serialize};

/// Which agents the policy drives.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Control {
    /// Only the ego (sdc); every other object replays its (perturbed) log. Default.
    #[default]
    Sdc,
    /// Every valid, non-static, non-expert vehicle, GPUDrive-style.
    AllVehicles,
}

/// How the objects that the policy does not drive move (ARCHITECTURE §4, `sim.traffic`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Traffic {
    /// Non-reactive log replay on each object's warped clock (the paper's GPUDrive setting).
    /// Default.
    #[default]
    Log,
    /// Each object follows its logged path with an IDM speed profile
    /// ([`crate::world::traffic`]): it tracks its log's speed (scaled by 1 + δv) and brakes for
    /// whatever is ahead of it on its path, the ego included, as nuPlan's and Waymax's reactive
    /// agents do.
    Reactive,
}

impl Traffic {
    pub const ALL: [Traffic; 2] = [Traffic::Log, Traffic::Reactive];

    /// Parse a mode name (`log`, `reactive`), as in the config.
    pub fn parse(s: &str) -> Option<Traffic> {
        Traffic::ALL.into_iter().find(|t| t.as_str() == s)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Traffic::Log => "log",
            Traffic::Reactive => "reactive",
        }
    }
}

/// Layout of one agent's observation: ego (6: speed/30, length/10, width/5, goal x/50 and
/// y/50 in the agent frame, share of the episode left), P partner slots × 10, R road slots × 13.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ObsLayout {
    /// Partner slots P (default 16; `gpudrive` preset 63).
    pub num_partners: usize,
    /// Road-segment slots R (default 64; `gpudrive` preset 200).
    pub num_roads: usize,
}

impl ObsLayout {
    pub const EGO_DIM: usize = 6;
    pub const PARTNER_DIM: usize = 10;
    pub const ROAD_DIM: usize = 13;
    /// Observation radius; positions are divided by it.
    pub const RADIUS_M: f32 = 50.0;

    pub const DEFAULT: ObsLayout = ObsLayout { num_partners: 16, num_roads: 64 };
    pub const GPUDRIVE: ObsLayout = ObsLayout { num_partners: 63, num_roads: 200 };

    pub fn preset(name: &str) -> Option<ObsLayout> {
        match name {
            "default" => Some(Self::DEFAULT),
            "gpudrive" => Some(Self::GPUDRIVE),
            _ => None,
        }
    }

    /// Total floats per agent.
    pub const fn dim(&self) -> usize {
        Self::EGO_DIM + self.num_partners * Self::PARTNER_DIM + self.num_roads * Self::ROAD_DIM
    }
    pub const fn partner_offset(&self) -> usize {
        Self::EGO_DIM
    }
    pub const fn road_offset(&self) -> usize {
        Self::EGO_DIM + self.num_partners * Self::PARTNER_DIM
    }

    /// A stable hash of the layout (FNV-1a over its defining numbers), carried in policy
    /// snapshots so a snapshot for another layout is refused.
    pub fn hash(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        // Version 2: ego feature 5 is the share of the episode left (was a collided flag).
        for v in [
            2u64,
            Self::EGO_DIM as u64,
            Self::PARTNER_DIM as u64,
            Self::ROAD_DIM as u64,
            self.num_partners as u64,
            self.num_roads as u64,
        ] {
            for b in v.to_le_bytes() {
                h ^= b as u64;
                h = h.wrapping_mul(0x100_0000_01b3);
            }
        }
        h
    }
}

impl Default for ObsLayout {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Reward weights (paper Appendix A): r = −3.5·d_col − 0.75·d_off + 0.5·d_goal, plus an
/// optional potential-based goal-progress term (off by default).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Paid once, at the collision step (default −3.5).
    pub collision: f32,
    /// Paid every step the agent is off-road (default −0.75).
    pub off_road: f32,
    /// Paid once, when the goal is reached (default 0.5).
    pub goal: f32,
    /// Goal-progress shaping weight w (default 0, off): each step pays
    /// w · (d_{t−1} − d_t) / max(d_0, 10 m), with d the distance to the goal. It is the
    /// difference of the potential −w·d/d_0, so it sums to w · (d_0 − d_T)/d_0 over an episode
    /// whatever the path. The potential is not zeroed at the end (Ng et al. 1999 would), so it
    /// is a dense progress bonus, not policy-invariant: it pays for ending closer to the goal,
    /// by a collision too, and with w > |collision| a crash near the goal can pay off.
    pub goal_progress: f32,
    /// TTC shaping weight (default 0, off): each step at which the agent fails the TTC
    /// metric's test (its box, moved along its heading at its speed by 0.3, 0.6 or 0.9 s, hits
    /// an object ahead moved at its own velocity; ARCHITECTURE §6) pays −`ttc_violation`.
    pub ttc_violation: f32,
    /// Paid once (−`ttc_first`), at the first step of an episode at which the agent fails the
    /// TTC test (default 0, off): the metric is binary per episode, and a per-step cost alone
    /// prices a short violation (say, arriving at the goal at speed behind a stopped car, 1–4
    /// steps) below the time it saves.
    pub ttc_first: f32,
    /// TTC margin weight w (default 0, off): each step at which the agent drove and fails the
    /// TTC test with its horizon stretched to `ttc_margin_s` (projections every 0.3 s up to it)
    /// pays −w. The metric's test (0.9 s) is binary and fails only in the last few steps of a
    /// closing approach, by which time braking cannot save it; the stretched test fails
    /// earlier in the same approach, for more steps the faster the ego closes, so it prices
    /// the whole approach rather than its end.
    pub ttc_margin: f32,
    /// Horizon of the TTC margin test, s (default 1.5; in [0.9, 3]).
    pub ttc_margin_s: f32,
    /// Paid every step the agent drives, the goal or collision step included (default 0, off).
    /// A negative value is a time cost: the same route driven in fewer steps pays more, which
    /// the sparse goal reward (+0.5, discounted over up to 80 steps) and the progress shaping
    /// (whose sum does not depend on the pace) barely do.
    pub per_step: f32,
    /// Paid once, at the step the episode reaches its time limit, by every agent still driving
    /// (not arrived, not collided, not ended off-road; default 0, off). A negative value is a
    /// cost for running out of time: with the sparse goal (+0.5, discounted) and the progress
    /// shaping alone, a policy that drives a little under the pace the goal needs loses only
    /// the last stretch of the shaping and the small goal reward, which the near-miss cost
    /// can outweigh.
    pub timeout: f32,
    /// Acceleration cost weight w (default 0, off): each step an agent drives pays
    /// −w·(a / 4 m/s²)², a the acceleration of its action (an L2 control cost, a comfort
    /// term). Without it a policy is free to drive by alternating hard braking and hard
    /// acceleration, whose mean sets its pace: its sampled actions keep the pace and its most
    /// likely action, flipping between the two, does not.
    pub accel: f32,
    /// When off-road ends an agent's episode (`offroad_ends_episode`), it also pays what the
    /// rest of the episode would have cost it: `per_step` for each step left and `timeout`
    /// (default false). Without it, ending the episode off-road (`off_road` once, −0.75) is
    /// cheaper than any wait longer than about 10 steps under `per_step` −0.02 and `timeout`
    /// −1, and a policy that expects to wait (a pedestrian on the crossing) learns to leave the
    /// road. A collision (−3.5) already costs more than any rest of an episode (at most 80
    /// steps of `per_step` and `timeout`).
    pub offroad_pays_rest: bool,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig::DEFAULT
    }
}

impl RewardConfig {
    /// The defaults, as a constant.
    pub const DEFAULT: RewardConfig = RewardConfig {
        collision: -3.5,
        off_road: -0.75,
        goal: 0.5,
        goal_progress: 0.0,
        ttc_violation: 0.0,
        ttc_first: 0.0,
        ttc_margin: 0.0,
        ttc_margin_s: 1.5,
        per_step: 0.0,
        timeout: 0.0,
        accel: 0.0,
        offroad_pays_rest: false,
    };
}

/// Simulator configuration.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Which agents are controlled (default `sdc`).
    pub control: Control,
    /// Observation layout (default P = 16, R = 64).
    pub obs: ObsLayout,
    /// Scale of object boxes in collision tests (default 1.0; GPUDrive uses 0.7).
    pub collision_box_scale: f32,
    /// Goal radius in metres (default 2.0).
    pub goal_radius_m: f32,
    /// Background traffic: `log` replay (default) or `reactive` IDM along the logged paths.
    pub traffic: Traffic,
    /// End a controlled agent's episode when it goes off-road, as GPUDrive removes agents that
    /// hit a road edge (default false: the paper's reading, −0.75 every off-road step). When
    /// true, the off-road penalty is paid once, at the step the agent leaves the road.
    pub offroad_ends_episode: bool,
    /// Hardest braking of a controlled agent, m/s² (default 4: GPUDrive's ±4 grid): the
    /// lowest acceleration bin brakes at −this, the other bins stay on the grid
    /// (−8/3 … +4). The lead of the car-following family brakes at 5–7 m/s², the scenes'
    /// expert plans with up to 7.5 and reactive traffic brakes at up to 8; a policy held to
    /// 4 must keep gaps that its log does not and arrives late.
    pub max_brake_mps2: f32,
    /// Where an agent's log ends stopped (below 0.5 m/s at its last valid step) and its goal is
    /// the scene's own (not moved by `reachable_goal`), the goal counts only at a speed of at
    /// most this, m/s (default 0: off, any speed). A logged driver that stops there stops
    /// behind something (a stopped lead, a red light's queue); arriving at speed is arriving
    /// too fast to stop, which the TTC metric fails and the goal alone does not price. A
    /// training rule, the same for every method: evaluation counts a goal at any speed.
    pub goal_stop_speed_mps: f32,
    /// Reward weights.
    pub reward: RewardConfig,
    /// Spawn gate *(ours)*: an object whose clock a perturbation changed (δv or δt ≠ 0) may
    /// enter the scene mid-episode only where its box, grown by
    /// `spawn_clearance_m + spawn_headway_s · closing speed` on every side, is clear of every
    /// controlled agent; until then it waits at its entry point, absent (its spawn shift grows
    /// by a step). Without it a δt-delayed object appears at its t₀ position wherever the ego has
    /// driven to, at full speed and possibly just ahead of it: a hazard no policy can see
    /// coming. In logged data objects enter at the edge of perception, so the default
    /// clearance is the observation radius, 50 m: a perturbed object never appears inside what
    /// the policy sees. Measured (TPSP, 16M steps, seed 1, issue #15 note round 3): of 40
    /// collisions of a constant-speed ego in G_φ's highway scenes, 33 were with an object that
    /// had just appeared, most within 20 m; the held-out goal rate was 25.8% with a 2 m
    /// clearance and 40.8% with 50 m. Objects on their logged clocks enter as the log has
    /// them. 0 and 0 leave only overlaps gated.
    pub spawn_clearance_m: f32,
    /// See `spawn_clearance_m` (default 2 s).
    pub spawn_headway_s: f32,
    /// The reachable goal (*ours*; default false; `perturb::reachable_goal`): in a training
    /// episode on a perturbed scene whose goal an IDM reference driver on the ego's logged path
    /// reaches as logged but not under the perturbation (it is held back by slowed objects),
    /// the goal moves back to where that driver is 1 s before the end. Evaluation and the
    /// two-stage benchmark keep the scene's goal. Unperturbed scenes never change.
    pub reachable_goal: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig::DEFAULT
    }
}

impl SimConfig {
    /// The defaults, as a constant.
    pub const DEFAULT: SimConfig = SimConfig {
        control: Control::Sdc,
        obs: ObsLayout::DEFAULT,
        collision_box_scale: 1.0,
        goal_radius_m: crate::world::GOAL_RADIUS_M,
        traffic: Traffic::Log,
        offroad_ends_episode: false,
        max_brake_mps2: crate::world::dynamics::MAX_ACCEL_MPS2,
        goal_stop_speed_mps: 0.0,
        reward: RewardConfig::DEFAULT,
        spawn_clearance_m: ObsLayout::RADIUS_M,
        spawn_headway_s: 2.0,
        reachable_goal: false,
    };
}

/// An invalid configuration; lists every problem found.
#[derive(Debug, thiserror::Error)]
#[error("invalid sim config: {}", .0.join("; "))]
pub struct ConfigError(pub Vec<String>);

impl SimConfig {
    /// Check every field; all problems are reported together.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let mut errs = Vec::new();
        if self.obs.num_partners == 0 || self.obs.num_partners > 256 {
            errs.push(format!("obs.num_partners must be in 1..=256, got {}", self.obs.num_partners));
        }
        if self.obs.num_roads == 0 || self.obs.num_roads > 1024 {
            errs.push(format!("obs.num_roads must be in 1..=1024, got {}", self.obs.num_roads));
        }
        if !(self.collision_box_scale > 0.0 && self.collision_box_scale <= 2.0) {
            errs.push(format!("collision_box_scale must be in (0, 2], got {}", self.collision_box_scale));
        }
        if !(self.goal_radius_m > 0.0 && self.goal_radius_m.is_finite()) {
            errs.push(format!("goal_radius_m must be positive, got {}", self.goal_radius_m));
        }
        for (k, v) in [("spawn_clearance_m", self.spawn_clearance_m), ("spawn_headway_s", self.spawn_headway_s)] {
            if !(v.is_finite() && (0.0..=100.0).contains(&v)) {
                errs.push(format!("{k} must be in [0, 100], got {v}"));
            }
        }
        for (k, v) in [
            ("reward.collision", self.reward.collision),
            ("reward.off_road", self.reward.off_road),
            ("reward.goal", self.reward.goal),
            ("reward.goal_progress", self.reward.goal_progress),
            ("reward.ttc_violation", self.reward.ttc_violation),
            ("reward.ttc_first", self.reward.ttc_first),
            ("reward.ttc_margin", self.reward.ttc_margin),
            ("reward.per_step", self.reward.per_step),
            ("reward.timeout", self.reward.timeout),
            ("reward.accel", self.reward.accel),
        ] {
            if !v.is_finite() {
                errs.push(format!("{k} must be finite, got {v}"));
            }
        }
        let b = self.max_brake_mps2;
        if !(b.is_finite() && (crate::world::dynamics::MAX_ACCEL_MPS2..=12.0).contains(&b)) {
            errs.push(format!("max_brake_mps2 must be in [4, 12], got {b}"));
        }
        let v = self.goal_stop_speed_mps;
        if !(v.is_finite() && (0.0..=50.0).contains(&v)) {
            errs.push(format!("goal_stop_speed_mps must be in [0, 50], got {v}"));
        }
        let h = self.reward.ttc_margin_s;
        if !(h.is_finite() && (0.9..=crate::metrics::TTC_MARGIN_MAX_S).contains(&h)) {
            errs.push(format!("reward.ttc_margin_s must be in [0.9, {}], got {h}", crate::metrics::TTC_MARGIN_MAX_S));
        }
        if errs.is_empty() { Ok(()) } else { Err(ConfigError(errs)) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_dims() {
        assert_eq!(ObsLayout::DEFAULT.dim(), 6 + 160 + 832);
        assert_eq!(ObsLayout::GPUDRIVE.dim(), 6 + 630 + 2600);
        assert_ne!(ObsLayout::DEFAULT.hash(), ObsLayout::GPUDRIVE.hash());
    }

    #[test]
    fn validate_reports_all() {
        let c = SimConfig { collision_box_scale: 0.0, goal_radius_m: -1.0, ..Default::default() };
        let e = c.validate().unwrap_err();
        assert_eq!(e.0.len(), 2, "{e}");
    }
}
