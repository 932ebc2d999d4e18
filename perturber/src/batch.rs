//! [`FeatureBatch`]: B scenes' [`SceneFeatures`] packed into the contiguous row-major buffers
//! that G_φ reads (`ego [B, 8]`, `obj [B, N_MAX, 14]`, `obj_mask [B, N_MAX]`,
//! `road [B, R, 13]`, `road_mask [B, R]`, `risk [B, 3]`). The buffers are cleared and refilled,
//! never reallocated once they have reached the largest batch seen.

use candle_core::{Device, Tensor};

use crate::features::{EGO_DIM, N_MAX, OBJ_DIM, RISK_DIM, ROAD_DIM, SceneFeatures};
use crate::{PerturberError, Result};

/// A packed batch of scene features (see the module docs for the shapes).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FeatureBatch {
    /// Scenes B.
    pub batch: usize,
    /// Road slots R (the same for every scene of the batch).
    pub num_roads: usize,
    /// `[B, EGO_DIM]`.
    pub ego: Vec<f32>,
    /// `[B, N_MAX, OBJ_DIM]`.
    pub obj: Vec<f32>,
    /// `[B, N_MAX]`, 1 for a valid object slot, 0 for padding.
    pub obj_mask: Vec<f32>,
    /// `[B, R, ROAD_DIM]`.
    pub road: Vec<f32>,
    /// `[B, R]`, 1 for a real road segment, 0 for padding.
    pub road_mask: Vec<f32>,
    /// `[B, RISK_DIM]`.
    pub risk: Vec<f32>,
}

/// The batch as tensors on one device.
#[derive(Clone, Debug)]
pub(crate) struct BatchTensors {
    pub ego: Tensor,
    pub obj: Tensor,
    pub obj_mask: Tensor,
    pub road: Tensor,
    pub road_mask: Tensor,
    pub risk: Tensor,
}

impl FeatureBatch {
    /// A batch of `feats` (at least one scene, all with the same number of road slots).
    pub fn from_features(feats: &[SceneFeatures]) -> Result<FeatureBatch> {
        let mut b = FeatureBatch::default();
        b.fill(feats)?;
        Ok(b)
    }

    /// Refill from `feats`, reusing the buffers.
    pub fn fill(&mut self, feats: &[SceneFeatures]) -> Result<()> {
        let Some(first) = feats.first() else {
            return Err(PerturberError::Input("a feature batch needs at least one scene".into()));
        };
        let num_roads = first.num_roads();
        for (i, f) in feats.iter().enumerate() {
            if f.num_roads() != num_roads || f.road().len() != num_roads * ROAD_DIM {
                return Err(PerturberError::Input(format!(
                    "scene {i} has {} road slots ({} floats), scene 0 has {num_roads}",
                    f.num_roads(),
                    f.road().len()
                )));
            }
            if f.num_objects > N_MAX {
                return Err(PerturberError::Input(format!("scene {i} has num_objects {} > {N_MAX}", f.num_objects)));
            }
        }
        self.batch = feats.len();
        self.num_roads = num_roads;
        for v in [&mut self.ego, &mut self.obj, &mut self.obj_mask, &mut self.road, &mut self.road_mask, &mut self.risk]
        {
            v.clear();
        }
        for f in feats {
            self.ego.extend_from_slice(&f.ego);
            for row in &f.obj {
                self.obj.extend_from_slice(row);
            }
            self.obj_mask.extend(f.obj_valid.iter().map(|&v| if v { 1.0 } else { 0.0 }));
            self.road.extend_from_slice(f.road());
            self.road_mask
                .extend(f.road().chunks_exact(ROAD_DIM).map(|s| if s.iter().any(|&v| v != 0.0) { 1.0 } else { 0.0 }));
            self.risk.extend_from_slice(&f.risk);
        }
        Ok(())
    }

    /// Is object slot `slot` of scene `b` valid?
    pub fn obj_valid(&self, b: usize, slot: usize) -> bool {
        slot < N_MAX && self.obj_mask.get(b * N_MAX + slot).is_some_and(|&m| m > 0.0)
    }

    pub(crate) fn tensors(&self, dev: &Device) -> Result<BatchTensors> {
        let (b, r) = (self.batch, self.num_roads);
        Ok(BatchTensors {
            ego: Tensor::from_slice(&self.ego, (b, EGO_DIM), dev)?,
            obj: Tensor::from_slice(&self.obj, (b, N_MAX, OBJ_DIM), dev)?,
            obj_mask: Tensor::from_slice(&self.obj_mask, (b, N_MAX), dev)?,
            road: Tensor::from_slice(&self.road, (b, r, ROAD_DIM), dev)?,
            road_mask: Tensor::from_slice(&self.road_mask, (b, r), dev)?,
            risk: Tensor::from_slice(&self.risk, (b, RISK_DIM), dev)?,
        })
    }
}
