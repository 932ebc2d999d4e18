//! Scene features of a scene *as drawn* (before any perturbation), at t₀ = log step 10, in the
//! ego frame (x along the ego's heading, y to its left): the inputs of the policy-aware scene
//! encoder (paper "Policy-aware Scene Encoder"; ARCHITECTURE §7).
//!
//! | part | size | contents (all scaled to O(1)) |
//! |---|---|---|
//! | e_ego | [`EGO_DIM`] = 8 | speed/30, cos and sin of the ego heading relative to the nearest lane segment (1, 0 without one), goal x/50 and y/50 in the ego frame, goal distance/100, length/10, width/5 |
//! | e_obj | [`N_MAX`] = 32 × [`OBJ_DIM`] = 14 | see [`obj_feat`]; nearest first, padded with zeros, plus the mask `obj_valid` and `slot_obj` |
//! | e_road | R × 13 | the road slots of the ego's policy observation at t₀ (a slot is valid iff any value is nonzero — a real slot has a one-hot type) |
//! | e_risk | [`RISK_DIM`] = 3 | 1/max(d_min, 0.5 m), 1/max(TTC_min, 0.1 s) (0 without a TTC), valid objects / N_MAX |
//!
//! The full ego observation row is kept too ([`SceneFeatures::obs`]): the caller feeds it to
//! the frozen π_θ̄ for the policy feature z_π̄.
//!
//! Decisions *(ours)*:
//! - Objects are every kept object other than the ego that is valid at some log step in
//!   [t₀, 90]; each is described by its log state at its first valid step s ≥ t₀, with
//!   "appears after" = (s − t₀)·0.1 s. The [`N_MAX`] nearest to the ego (centre distance at
//!   that state, ties by index) fill the slots, nearest first.
//! - Boxes are the collision boxes (scaled by `collision_box_scale`, as the threat's c_ttc and
//!   c_dist use them). TTC is [`time_to_overlap`] with constant velocities and a 4 s horizon;
//!   for an object that appears after a s, the ego is first advanced by v_ego·a and the TTC is
//!   a + the TTC from there (none when a ≥ 4 s). Encoded as 1 − TTC/4, 0 without overlap.
//! - d_min is the box-to-box distance (parry, as the threat's c_dist) from the ego to the
//!   nearest slot object present at t₀; e_risk's first entry is 0 when there is none. TTC_min is
//!   over all slot objects.
//! - Positions are divided by 50 m and clamped to ±4 (200 m), so far objects stay O(1).
//!
//! Extraction is deterministic and, after the first scene, allocation-free apart from growing
//! buffers to the largest scene seen ([`FeatureExtractor`] keeps its world and scratch).

use std::sync::Arc;

use tpsp_sim::math::Obb;
use tpsp_sim::perturb::{Perturbation, apply};
use tpsp_sim::scene::{DT_S, EPISODE_END_STEP, EPISODE_START_STEP, ObjectLogs, ObjectType, RoadType};
use tpsp_sim::threat::time_to_overlap;
use tpsp_sim::world::obs::{LENGTH_NORM, SPEED_NORM, WIDTH_NORM};
use tpsp_sim::world::{ObsScratch, World, write_obs};
use tpsp_sim::{ObsLayout, Scene, SimConfig};

use crate::{PerturberError, Result};

/// Object slots N_MAX.
pub const N_MAX: usize = 32;
/// Floats of e_ego.
pub const EGO_DIM: usize = 8;
/// Floats of one e_obj row.
pub const OBJ_DIM: usize = 14;
/// Floats of one road slot (the policy observation's).
pub const ROAD_DIM: usize = ObsLayout::ROAD_DIM;
/// Floats of e_risk.
pub const RISK_DIM: usize = 3;
/// TTC horizon, s (as the threat's c_ttc).
pub const TTC_HORIZON_S: f32 = 4.0;
/// Position normaliser, m (the observation radius).
pub const POS_NORM_M: f32 = ObsLayout::RADIUS_M;
/// Scaled positions and distances are clamped to ±this (200 m).
pub const POS_CLAMP: f32 = 4.0;
/// Goal-distance normaliser, m.
pub const GOAL_DIST_NORM_M: f32 = 100.0;
/// "Appears after" normaliser, s (the episode length).
pub const APPEAR_NORM_S: f32 = 8.0;
/// Floor of d_min in 1/d_min, m.
pub const D_MIN_FLOOR_M: f32 = 0.5;
/// Floor of TTC_min in 1/TTC_min, s.
pub const TTC_MIN_FLOOR_S: f32 = 0.1;

/// Indices into an e_ego row.
pub mod ego_feat {
    /// speed / 30 m/s.
    pub const SPEED: usize = 0;
    /// cos of the heading relative to the nearest lane segment.
    pub const COS_LANE: usize = 1;
    /// sin of the heading relative to the nearest lane segment.
    pub const SIN_LANE: usize = 2;
    /// Goal x in the ego frame / 50 m (clamped to ±4).
    pub const GOAL_X: usize = 3;
    /// Goal y in the ego frame / 50 m (clamped to ±4).
    pub const GOAL_Y: usize = 4;
    /// Goal distance / 100 m.
    pub const GOAL_DIST: usize = 5;
    /// length / 10 m.
    pub const LENGTH: usize = 6;
    /// width / 5 m.
    pub const WIDTH: usize = 7;
}

/// Indices into an e_obj row.
pub mod obj_feat {
    /// Type one-hot: vehicle.
    pub const IS_VEHICLE: usize = 0;
    /// Type one-hot: pedestrian.
    pub const IS_PEDESTRIAN: usize = 1;
    /// Type one-hot: cyclist.
    pub const IS_CYCLIST: usize = 2;
    /// length / 10 m.
    pub const LENGTH: usize = 3;
    /// width / 5 m.
    pub const WIDTH: usize = 4;
    /// Relative x in the ego frame / 50 m (clamped to ±4).
    pub const REL_X: usize = 5;
    /// Relative y in the ego frame / 50 m (clamped to ±4).
    pub const REL_Y: usize = 6;
    /// cos of the heading relative to the ego's.
    pub const COS_DPSI: usize = 7;
    /// sin of the heading relative to the ego's.
    pub const SIN_DPSI: usize = 8;
    /// Relative velocity x in the ego frame / 30 m/s.
    pub const REL_VX: usize = 9;
    /// Relative velocity y in the ego frame / 30 m/s.
    pub const REL_VY: usize = 10;
    /// 1 − TTC/4 s, 0 when the boxes do not overlap within 4 s.
    pub const TTC: usize = 11;
    /// Box-to-box distance / 50 m (clamped to 4).
    pub const DIST: usize = 12;
    /// First valid step after t₀, as (s − t₀)·0.1 s / 8 s; 0 when present at t₀.
    pub const APPEAR: usize = 13;
}

/// Features of one scene as drawn, at t₀, in the ego frame (see the module table).
#[derive(Clone, Debug, PartialEq)]
pub struct SceneFeatures {
    /// e_ego.
    pub ego: [f32; EGO_DIM],
    /// e_obj rows, nearest first; rows `num_objects..` are zero.
    pub obj: [[f32; OBJ_DIM]; N_MAX],
    /// Validity mask of the object slots (the first `num_objects`).
    pub obj_valid: [bool; N_MAX],
    /// Index of each slot's object in the scene (the `obj` of an `ObjectPerturbation`); 0 for
    /// padded slots.
    pub slot_obj: [u32; N_MAX],
    /// Valid object slots.
    pub num_objects: usize,
    /// e_risk.
    pub risk: [f32; RISK_DIM],
    /// Raw d_min (box-to-box, m) behind e_risk; +∞ without an object present at t₀.
    pub d_min_m: f32,
    /// Raw TTC_min (s) behind e_risk; +∞ when none within the horizon.
    pub ttc_min_s: f32,
    /// The ego's full policy observation at t₀ (`layout.dim()` floats), for z_π̄.
    pub obs: Vec<f32>,
    /// The observation layout of `obs`.
    pub layout: ObsLayout,
}

impl SceneFeatures {
    /// All-padding features for `layout` (no objects, a zero observation).
    pub fn empty(layout: ObsLayout) -> SceneFeatures {
        SceneFeatures {
            ego: [0.0; EGO_DIM],
            obj: [[0.0; OBJ_DIM]; N_MAX],
            obj_valid: [false; N_MAX],
            slot_obj: [0; N_MAX],
            num_objects: 0,
            risk: [0.0; RISK_DIM],
            d_min_m: f32::INFINITY,
            ttc_min_s: f32::INFINITY,
            obs: vec![0.0; layout.dim()],
            layout,
        }
    }

    /// e_road: the road slots of `obs`, `num_roads × ROAD_DIM` floats.
    pub fn road(&self) -> &[f32] {
        self.obs.get(self.layout.road_offset()..).unwrap_or(&[])
    }

    /// Road slots R.
    pub fn num_roads(&self) -> usize {
        self.layout.num_roads
    }

    /// Is road slot `slot` a real segment (any value nonzero) rather than padding?
    pub fn road_valid(&self, slot: usize) -> bool {
        self.road().chunks_exact(ROAD_DIM).nth(slot).is_some_and(|s| s.iter().any(|&v| v != 0.0))
    }
}

/// Extracts [`SceneFeatures`], reusing a world, observation scratch and key buffers across
/// scenes.
#[derive(Debug)]
pub struct FeatureExtractor {
    cfg: SimConfig,
    world: Option<World>,
    scratch: ObsScratch,
    keys: Vec<u64>,
}

/// Distance² and index packed so that integer order is distance order (d² ≥ 0), ties by index.
#[inline]
fn key(d2: f32, idx: u32) -> u64 {
    ((d2.to_bits() as u64) << 32) | idx as u64
}

#[inline]
fn clamp_pos(v: f32) -> f32 {
    v.clamp(-POS_CLAMP, POS_CLAMP)
}

impl FeatureExtractor {
    /// An extractor for scenes simulated with `cfg` (its observation layout and box scale).
    pub fn new(cfg: SimConfig) -> Result<FeatureExtractor> {
        cfg.validate().map_err(|e| PerturberError::Config(e.0))?;
        Ok(FeatureExtractor { cfg, world: None, scratch: ObsScratch::default(), keys: Vec::new() })
    }

    /// The observation layout of [`SceneFeatures::obs`].
    pub fn layout(&self) -> ObsLayout {
        self.cfg.obs
    }

    /// Features of `scene` as drawn.
    pub fn extract(&mut self, scene: &Arc<Scene>) -> Result<SceneFeatures> {
        let mut out = SceneFeatures::empty(self.cfg.obs);
        self.extract_into(scene, &mut out)?;
        Ok(out)
    }

    /// Features of `scene` as drawn, written into `out` (its buffers are reused).
    pub fn extract_into(&mut self, scene: &Arc<Scene>, out: &mut SceneFeatures) -> Result<()> {
        let init = apply(scene, &Perturbation::ZERO)?;
        let world = match &mut self.world {
            Some(w) => {
                w.reset(&init);
                w
            }
            None => self.world.insert(World::new(self.cfg, &init)),
        };
        let layout = self.cfg.obs;
        out.layout = layout;
        out.obs.resize(layout.dim(), 0.0);
        // A fresh scene may reuse a freed scene's address: never trust the road cache across calls.
        self.scratch.invalidate();
        write_obs(world, 0, &layout, &mut out.obs, &mut self.scratch);

        let o = &scene.objects;
        let ego = scene.sdc_idx;
        let (ex, ey, eh) = (world.x[ego], world.y[ego], world.heading[ego]);
        let (evx, evy, speed) = (world.vx[ego], world.vy[ego], world.speed[ego]);
        let (sn, cs) = eh.sin_cos();
        let to_ego = |dx: f32, dy: f32| (dx * cs + dy * sn, -dx * sn + dy * cs);
        let scale = self.cfg.collision_box_scale;
        let ego_box = Obb::new(ex, ey, eh, o.length[ego] * scale, o.width[ego] * scale);

        // e_ego.
        let (gx, gy) = to_ego(o.goal_x[ego] - ex, o.goal_y[ego] - ey);
        let (cos_lane, sin_lane) = lane_heading(out.road());
        out.ego = [
            speed / SPEED_NORM,
            cos_lane,
            sin_lane,
            clamp_pos(gx / POS_NORM_M),
            clamp_pos(gy / POS_NORM_M),
            (gx * gx + gy * gy).sqrt() / GOAL_DIST_NORM_M,
            o.length[ego] / LENGTH_NORM,
            o.width[ego] / WIDTH_NORM,
        ];

        // The N_MAX nearest objects valid somewhere in [t₀, end], nearest first.
        self.keys.clear();
        for j in 0..o.num_objects {
            if j == ego {
                continue;
            }
            let Some(s) = first_valid_step(o, j) else { continue };
            let i = ObjectLogs::at(j, s);
            let (dx, dy) = (o.x[i] - ex, o.y[i] - ey);
            let d2 = dx * dx + dy * dy;
            if d2.is_finite() {
                self.keys.push(key(d2, j as u32));
            }
        }
        let num = self.keys.len().min(N_MAX);
        if self.keys.len() > N_MAX {
            self.keys.select_nth_unstable(N_MAX - 1);
        }
        self.keys[..num].sort_unstable();

        out.obj = [[0.0; OBJ_DIM]; N_MAX];
        out.obj_valid = [false; N_MAX];
        out.slot_obj = [0; N_MAX];
        out.num_objects = num;
        let (mut d_min, mut ttc_min) = (f32::INFINITY, f32::INFINITY);
        for (slot, &k) in self.keys[..num].iter().enumerate() {
            let j = (k & 0xFFFF_FFFF) as usize;
            // The key was only pushed for objects with a valid step.
            let s = first_valid_step(o, j).unwrap_or(EPISODE_START_STEP);
            let i = ObjectLogs::at(j, s);
            let appear_s = (s - EPISODE_START_STEP) as f32 * DT_S;
            let (rx, ry) = to_ego(o.x[i] - ex, o.y[i] - ey);
            let (rvx, rvy) = to_ego(o.vx[i] - evx, o.vy[i] - evy);
            let (dsn, dcs) = (o.heading[i] - eh).sin_cos();
            let obj_box = Obb::new(o.x[i], o.y[i], o.heading[i], o.length[j] * scale, o.width[j] * scale);
            let dist = ego_box.distance(&obj_box);
            if s == EPISODE_START_STEP {
                d_min = d_min.min(dist);
            }
            let ttc = if appear_s < TTC_HORIZON_S {
                let moved = Obb { cx: ex + evx * appear_s, cy: ey + evy * appear_s, ..ego_box };
                time_to_overlap(&moved, [evx, evy], &obj_box, [o.vx[i], o.vy[i]], TTC_HORIZON_S - appear_s)
                    .map(|t| t + appear_s)
            } else {
                None
            };
            if let Some(t) = ttc {
                ttc_min = ttc_min.min(t);
            }
            let kind = o.kind[j];
            let hot = |t: ObjectType| if kind == t { 1.0 } else { 0.0 };
            out.obj[slot] = [
                hot(ObjectType::Vehicle),
                hot(ObjectType::Pedestrian),
                hot(ObjectType::Cyclist),
                o.length[j] / LENGTH_NORM,
                o.width[j] / WIDTH_NORM,
                clamp_pos(rx / POS_NORM_M),
                clamp_pos(ry / POS_NORM_M),
                dcs,
                dsn,
                rvx / SPEED_NORM,
                rvy / SPEED_NORM,
                ttc.map_or(0.0, |t| (1.0 - t / TTC_HORIZON_S).clamp(0.0, 1.0)),
                (dist / POS_NORM_M).min(POS_CLAMP),
                appear_s / APPEAR_NORM_S,
            ];
            out.obj_valid[slot] = true;
            out.slot_obj[slot] = j as u32;
        }
        out.d_min_m = d_min;
        out.ttc_min_s = ttc_min;
        out.risk = [
            if d_min.is_finite() { 1.0 / d_min.max(D_MIN_FLOOR_M) } else { 0.0 },
            if ttc_min.is_finite() { 1.0 / ttc_min.max(TTC_MIN_FLOOR_S) } else { 0.0 },
            num as f32 / N_MAX as f32,
        ];
        Ok(())
    }
}

/// First log step in [t₀, end] at which object `j` is valid.
fn first_valid_step(o: &ObjectLogs, j: usize) -> Option<usize> {
    (EPISODE_START_STEP..=EPISODE_END_STEP).find(|&s| o.valid[ObjectLogs::at(j, s)])
}

/// cos and sin of the ego heading relative to the nearest lane segment among the observation's
/// road slots (whose direction is stored in the ego frame); (1, 0) without a lane slot.
fn lane_heading(road: &[f32]) -> (f32, f32) {
    let lane = 6 + RoadType::Lane as usize;
    road.chunks_exact(ROAD_DIM)
        .filter(|s| s[lane] == 1.0)
        .min_by(|a, b| (a[0] * a[0] + a[1] * a[1]).total_cmp(&(b[0] * b[0] + b[1] * b[1])))
        // The slot holds (cos, sin) of (θ_lane − ψ); the ego's heading relative to the lane is
        // ψ − θ_lane.
        .map_or((1.0, 0.0), |s| (s[4], -s[5]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tpsp_sim::testkit::{Car, compile, straight_road};

    fn small_cfg() -> SimConfig {
        SimConfig { obs: ObsLayout { num_partners: 4, num_roads: 8 }, ..SimConfig::default() }
    }

    #[test]
    fn lead_car_relative_state_and_ttc() {
        // Ego at x = 0 (log step 0) at 10 m/s; lead 30 m ahead at 5 m/s, both at y = 0. At t₀
        // (step 10) ego x = 10, lead x = 35: 25 m apart centre to centre, 20.5 m box to box.
        // Closing at 5 m/s: TTC = 20.5 / 5 = 4.1 s > 4 s → no TTC. A third car in the left lane
        // (y = 3.5) at 2 m/s is at x = 32 at t₀.
        let scene =
            compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(30.0, 0.0, 5.0), Car::at(30.0, 3.5, 2.0)], 5.5));
        let mut fx = FeatureExtractor::new(small_cfg()).unwrap();
        let f = fx.extract(&scene).unwrap();
        assert_eq!(f.num_objects, 2);
        assert_eq!(f.obj_valid[..3], [true, true, false]);
        // Slot 0 is the nearer (the lead at 25 m vs the other at √(22² + 3.5²) = 22.28 m: object 2).
        assert_eq!(f.slot_obj[..2], [2, 1]);
        let lead = &f.obj[1];
        use obj_feat::*;
        assert_eq!(lead[IS_VEHICLE..=IS_CYCLIST], [1.0, 0.0, 0.0]);
        assert!((lead[REL_X] - 25.0 / 50.0).abs() < 1e-5 && lead[REL_Y].abs() < 1e-6, "{lead:?}");
        assert!((lead[REL_VX] - (-5.0 / 30.0)).abs() < 1e-6 && lead[REL_VY].abs() < 1e-6);
        assert_eq!((lead[COS_DPSI], lead[SIN_DPSI]), (1.0, 0.0));
        assert!((lead[DIST] - 20.5 / 50.0).abs() < 1e-5);
        assert_eq!(lead[TTC], 0.0, "4.1 s is beyond the horizon");
        assert_eq!(lead[APPEAR], 0.0);
        assert!((lead[LENGTH] - 0.45).abs() < 1e-6 && (lead[WIDTH] - 0.4).abs() < 1e-6);
        // The side car at y = 3.5: 1.5 m lateral gap, never overlaps at constant velocity.
        let side = &f.obj[0];
        assert!((side[REL_Y] - 3.5 / 50.0).abs() < 1e-5);
        assert_eq!(side[TTC], 0.0);
        // d_min: the side car, box to box √(17.5² + 1.5²).
        let want = (17.5f32 * 17.5 + 1.5 * 1.5).sqrt();
        assert!((f.d_min_m - want).abs() < 1e-3, "{}", f.d_min_m);
        assert_eq!(f.risk, [1.0 / f.d_min_m, 0.0, 2.0 / 32.0]);

        // A slow lead in the ego's lane: TTC = 17.5 m / 8 m/s.
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(30.0, 0.0, 2.0)], 5.5));
        let f = fx.extract(&scene).unwrap();
        let ttc = 17.5 / 8.0;
        assert!((f.ttc_min_s - ttc).abs() < 1e-4, "{}", f.ttc_min_s);
        assert!((f.obj[0][TTC] - (1.0 - ttc / 4.0)).abs() < 1e-4);
        assert!((f.risk[1] - 1.0 / ttc).abs() < 1e-3);
        assert!((f.risk[0] - 1.0 / 17.5).abs() < 1e-5);
        // e_ego: 10 m/s, on the lane, goal 80 m straight ahead, 4.5 × 2 m.
        use ego_feat as e;
        assert!((f.ego[e::SPEED] - 10.0 / 30.0).abs() < 1e-6);
        assert_eq!((f.ego[e::COS_LANE], f.ego[e::SIN_LANE]), (1.0, 0.0));
        assert!((f.ego[e::GOAL_X] - 80.0 / 50.0).abs() < 1e-4 && f.ego[e::GOAL_Y].abs() < 1e-5);
        assert!((f.ego[e::GOAL_DIST] - 0.8).abs() < 1e-4);
        assert!((f.ego[e::LENGTH] - 0.45).abs() < 1e-6 && (f.ego[e::WIDTH] - 0.4).abs() < 1e-6);
        // e_road is the observation's road part, with valid slots first.
        assert_eq!(f.road(), &f.obs[f.layout.road_offset()..]);
        assert!(f.road_valid(0));
        assert_eq!(f.road().len(), 8 * ROAD_DIM);
    }

    #[test]
    fn late_objects_padding_and_reuse() {
        // Object 1 is valid only from log step 30 (2 s after t₀); object 2 never in [t₀, 90].
        let mut file =
            straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(60.0, 0.0, 0.0), Car::at(15.0, 0.0, 10.0)], 5.5);
        for t in 0..30 {
            file.objects[1].valid[t] = false;
        }
        for t in 0..file.objects[2].valid.len() {
            file.objects[2].valid[t] = t < 5;
        }
        let scene = compile(&file);
        let mut fx = FeatureExtractor::new(small_cfg()).unwrap();
        let f = fx.extract(&scene).unwrap();
        assert_eq!(f.num_objects, 1);
        assert_eq!(f.slot_obj[0], 1);
        assert!((f.obj[0][obj_feat::APPEAR] - 2.0 / 8.0).abs() < 1e-6);
        // Ego at x = 10 at t₀ moving 10 m/s toward a parked car at x = 60 that appears at 2 s:
        // gap 50 − 4.5 = 45.5 m at t₀, closed at 10 m/s → 4.55 s > 4 s: no TTC; and no object at t₀.
        assert_eq!(f.obj[0][obj_feat::TTC], 0.0);
        assert_eq!(f.d_min_m, f32::INFINITY);
        assert_eq!(f.risk, [0.0, 0.0, 1.0 / 32.0]);
        assert!(f.obj[1..].iter().all(|r| r.iter().all(|&v| v == 0.0)));
        // Reusing the extractor gives bit-identical results, also after another scene.
        let other = compile(&straight_road(&[Car::at(0.0, 0.0, 3.0)], 4.0));
        let g = fx.extract(&other).unwrap();
        assert_eq!(g.num_objects, 0);
        let mut again = SceneFeatures::empty(small_cfg().obs);
        fx.extract_into(&scene, &mut again).unwrap();
        assert_eq!(again, f);
    }

    #[test]
    fn nearest_first_and_capped_at_n_max() {
        // 40 cars behind each other in the left lane: the 32 nearest are kept, nearest first.
        let mut cars = vec![Car::at(0.0, 0.0, 10.0)];
        cars.extend((0..40).map(|i| Car::at(200.0 - 5.0 * i as f64, 3.5, 10.0)));
        let scene = compile(&straight_road(&cars, 5.5));
        let f = FeatureExtractor::new(small_cfg()).unwrap().extract(&scene).unwrap();
        assert_eq!(f.num_objects, N_MAX);
        assert!(f.obj_valid.iter().all(|&v| v));
        let d: Vec<f32> =
            f.obj.iter().map(|r| (r[obj_feat::REL_X].powi(2) + r[obj_feat::REL_Y].powi(2)).sqrt()).collect();
        assert!(d.windows(2).all(|p| p[0] <= p[1]), "{d:?}");
        assert_eq!(f.risk[2], 1.0);
    }
}
