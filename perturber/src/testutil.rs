//! Synthetic features for this crate's tests.

use tpsp_sim::ObsLayout;
use tpsp_sim::rng::Rng;

use crate::features::{EGO_DIM, OBJ_DIM, RISK_DIM, ROAD_DIM, SceneFeatures};
use crate::net::GNetConfig;

/// A small observation layout (P = 2, R = 5).
pub const LAYOUT: ObsLayout = ObsLayout { num_partners: 2, num_roads: 5 };

/// A small G_φ.
pub fn tiny_cfg() -> GNetConfig {
    GNetConfig { hidden: 16, fusion: 24, policy_dim: 8, latent_in: 6, ..GNetConfig::default() }
}

/// Random features with `num_objects` valid object slots and `num_roads_valid` valid road slots;
/// slot i of the scene is object 100 + i.
pub fn random_features(num_objects: usize, num_roads_valid: usize, seed: u64) -> SceneFeatures {
    let mut rng = Rng::new(seed);
    let mut f = SceneFeatures::empty(LAYOUT);
    let mut g = || rng.normal() as f32;
    f.ego = std::array::from_fn::<f32, EGO_DIM, _>(|_| g());
    for s in 0..num_objects {
        f.obj[s] = std::array::from_fn::<f32, OBJ_DIM, _>(|_| g());
        f.obj_valid[s] = true;
        f.slot_obj[s] = 100 + s as u32;
    }
    f.num_objects = num_objects;
    f.risk = std::array::from_fn::<f32, RISK_DIM, _>(|_| g().abs());
    let off = LAYOUT.road_offset();
    for s in 0..num_roads_valid {
        for d in 0..ROAD_DIM {
            f.obs[off + s * ROAD_DIM + d] = g();
        }
    }
    f
}

/// `rows × latent_in` random z_π̄ floats.
pub fn random_z_pi(rows: usize, latent_in: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..rows * latent_in).map(|_| rng.normal() as f32).collect()
}
