//! Annotated scene renders (issue #16, the paper's Fig. 2): a scene as drawn and as perturbed by
//! z, side by side at t₀, each with the greedy rollout of one policy (π_θ̄: the ego's path and
//! every object's), the objects z perturbs outlined, and a caption with ξ of each rollout, their
//! difference Δξ, and each rollout's outcome.

use std::collections::BTreeMap;
use std::sync::Arc;
use tpsp_policy::Policy;
use tpsp_sim::SimConfig;
use tpsp_sim::perturb::{EpisodeInit, Perturbation, apply};
use tpsp_sim::render::{Frame, RenderOptions, Trace, render, save_png, side_by_side, with_caption, world_boxes};
use tpsp_sim::scene::Scene;
use tpsp_sim::threat::{ThreatConfig, threat};
use tpsp_sim::vec_env::{EpisodeStart, VecEnv};

/// One traced greedy episode.
#[derive(Clone, Debug)]
pub struct Traced {
    pub frame: Frame,
    /// ξ of the ego's rollout under the given threat config.
    pub xi: f32,
    pub length: u32,
    pub goal: bool,
    pub collided: bool,
    pub off_road: bool,
}

impl Traced {
    /// "goal", "collision", "off-road" or "timeout", with the length in steps.
    pub fn outcome(&self) -> String {
        outcome(self.collided, self.off_road, self.goal, self.length)
    }
}

/// How an episode ended, "collision", "off-road", "goal" or "timeout", with its length in steps.
pub fn outcome(collided: bool, off_road: bool, goal: bool, length: u32) -> String {
    let what = if collided {
        "collision"
    } else if off_road {
        "off-road"
    } else if goal {
        "goal"
    } else {
        "timeout"
    };
    format!("{what} at step {length}")
}

/// Run `policy` greedily on `init` and record every present object's path; the objects in
/// `highlight` are outlined in the frame's boxes (at t₀).
pub fn traced_rollout(
    policy: &Policy,
    init: &EpisodeInit,
    sim: SimConfig,
    threat_cfg: ThreatConfig,
    highlight: &[u32],
) -> anyhow::Result<Traced> {
    let start = EpisodeStart { track_threat: true, ..EpisodeStart::new(init.clone(), 0) };
    let mut venv = VecEnv::new(SimConfig { control: tpsp_sim::Control::Sdc, ..sim }, 1, 1, 1, |_| start.clone())?;
    venv.set_threat_config(threat_cfg);
    let w = venv.world(0);
    let ego = w.ego_obj();
    let boxes = world_boxes(w, highlight);
    let mut paths: BTreeMap<usize, Vec<[f32; 2]>> = BTreeMap::new();
    record(venv.world(0), &mut paths);
    let (mut actions, mut logp, mut value) = (vec![0u16; 1], vec![0.0f32; 1], vec![0.0f32; 1]);
    let finished = loop {
        policy.act_greedy(&venv.obs, 1, &mut actions, &mut logp, &mut value)?;
        venv.step_with(&actions, |_| None);
        if let Some(f) = venv.finished.first().copied() {
            break f;
        }
        record(venv.world(0), &mut paths);
    };
    let xi = threat(venv.finished_threat(0), &threat_cfg);
    let mut traces: Vec<Trace> =
        paths.iter().filter(|(j, _)| **j != ego).map(|(_, p)| Trace { points: p.clone(), is_ego: false }).collect();
    if let Some(p) = paths.get(&ego) {
        traces.push(Trace { points: p.clone(), is_ego: true });
    }
    Ok(Traced {
        frame: Frame { title: init.scene.id.clone(), boxes, traces },
        xi,
        length: finished.length,
        goal: finished.goal,
        collided: finished.collided,
        off_road: finished.off_road,
    })
}

/// Append every present object's centre to its path.
fn record(w: &tpsp_sim::world::World, paths: &mut BTreeMap<usize, Vec<[f32; 2]>>) {
    for j in (0..w.scene.objects.num_objects).filter(|&j| w.present[j]) {
        let b = w.obb(j, false);
        paths.entry(j).or_default().push([b.cx, b.cy]);
    }
}

/// What [`render_pair`] drew.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PairSummary {
    pub scene: String,
    pub policy_version: u64,
    pub xi_org: f32,
    pub xi_per: f32,
    pub delta_xi: f32,
    pub outcome_org: String,
    pub outcome_per: String,
    pub selected: Vec<u32>,
}

/// Render `scene` as drawn (left) and perturbed by `z` (right), each with `policy`'s greedy
/// rollout, into `out` (PNG); `note` is an extra caption line (e.g. the Δξ stored in B).
#[allow(clippy::too_many_arguments)]
pub fn render_pair(
    policy: &Policy,
    policy_version: u64,
    scene: &Arc<Scene>,
    z: &Perturbation,
    sim: SimConfig,
    threat_cfg: ThreatConfig,
    note: Option<&str>,
    out: &std::path::Path,
) -> anyhow::Result<PairSummary> {
    let selected: Vec<u32> = z.objects().iter().map(|o| o.obj).collect();
    let org = traced_rollout(policy, &apply(scene, &Perturbation::ZERO)?, sim, threat_cfg, &selected)?;
    let per = traced_rollout(policy, &apply(scene, z)?, sim, threat_cfg, &selected)?;
    // One view for both halves, so that they compare point for point.
    let view = tpsp_sim::render::fit_frames(scene, &[&org.frame, &per.frame]);
    let opts = RenderOptions { view: Some(view), ..RenderOptions::default() };
    let img = side_by_side(&render(scene, &org.frame, &opts)?, &render(scene, &per.frame, &opts)?)?;
    let s = PairSummary {
        scene: scene.id.clone(),
        policy_version,
        xi_org: org.xi,
        xi_per: per.xi,
        delta_xi: per.xi - org.xi,
        outcome_org: org.outcome(),
        outcome_per: per.outcome(),
        selected,
    };
    let mut lines = vec![
        format!("{}   policy v{} greedy   \u{394}\u{3BE} = {:+.3}", s.scene, policy_version, s.delta_xi),
        format!(
            "left: original   \u{3BE} {:.3}   {}     right: perturbed   \u{3BE} {:.3}   {}",
            s.xi_org, s.outcome_org, s.xi_per, s.outcome_per
        ),
        format!(
            "outlined: the {} objects z perturbs   ego start: ds {:+.1} m  dd {:+.1} m  dv {:+.1} m/s",
            s.selected.len(),
            z.ego.ds_m,
            z.ego.dd_m,
            z.ego.dv_mps
        ),
    ];
    if let Some(n) = note {
        lines.push(n.to_string());
    }
    save_png(&with_caption(&img, &lines)?, out)?;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use tpsp_policy::PolicyConfig;
    use tpsp_sim::perturb::{EgoPerturbation, ObjectPerturbation};
    use tpsp_sim::source::SceneSource;

    fn setup() -> (Policy, Arc<Scene>) {
        let policy = Policy::new(PolicyConfig::default(), 3, &Device::Cpu).unwrap();
        let scene = SceneSource::parse("gen:car_following@700..701").unwrap().get(0).unwrap();
        (policy, scene)
    }

    /// With z = 0 the two halves are one rollout: the same ξ (Δξ exactly 0) and outcome; the
    /// traces hold every step, the ego's last; the PNG is written.
    #[test]
    fn zero_z_renders_two_identical_rollouts() {
        let (policy, scene) = setup();
        let dir = std::env::temp_dir().join(format!("tpsp-render-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("pair.png");
        let s = render_pair(
            &policy,
            3,
            &scene,
            &Perturbation::ZERO,
            SimConfig::default(),
            ThreatConfig::default(),
            None,
            &out,
        )
        .unwrap();
        assert_eq!(s.delta_xi, 0.0);
        assert_eq!(s.outcome_org, s.outcome_per);
        assert!(s.xi_org.is_finite() && s.selected.is_empty());
        assert!(std::fs::metadata(&out).unwrap().len() > 1000);
        let t = traced_rollout(
            &policy,
            &apply(&scene, &Perturbation::ZERO).unwrap(),
            SimConfig::default(),
            ThreatConfig::default(),
            &[],
        )
        .unwrap();
        let ego = t.frame.traces.last().unwrap();
        assert!(ego.is_ego && ego.points.len() == t.length as usize, "{} points, {} steps", ego.points.len(), t.length);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The objects z selects are the highlighted boxes, and only they. (A zero entry: a changed
    /// clock could keep the object out at t₀, under the feasible start.)
    #[test]
    fn perturbed_objects_are_highlighted() {
        let (policy, scene) = setup();
        let z = Perturbation::new(&[ObjectPerturbation { obj: 1, dv: 0.0, dt_s: 0.0 }], EgoPerturbation::default())
            .unwrap();
        let init = apply(&scene, &z).unwrap();
        let t = traced_rollout(&policy, &init, SimConfig::default(), ThreatConfig::default(), &[1]).unwrap();
        let lit: Vec<bool> = t.frame.boxes.iter().map(|b| b.highlight).collect();
        assert_eq!(lit.iter().filter(|&&h| h).count(), 1, "{lit:?}");
    }
}
