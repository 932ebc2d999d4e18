//! Which object slots a perturbation targets: [`Selection`] (up to K = 8 slot indices, in
//! z order), [`top_k`] (the K highest-scoring valid slots, as G_φ selects them) and
//! [`random_k`] (K random valid slots, the `random_perturbation` ablation).
//!
//! Position p of a selection is the object whose (δv, δt) are z[2p], z[2p+1]
//! ([`crate::dist`]). A selection is stored with each sample, so that the REINFORCE update
//! recomputes μ and σ for exactly the objects that were perturbed.

use serde::{Deserialize, Serialize};
use tpsp_sim::perturb::MAX_SELECTED;
use tpsp_sim::rng::Rng;

use crate::dist::{EGO_Z_OFFSET, Z_DIM};
use crate::features::N_MAX;
use crate::{PerturberError, Result};

/// Up to [`MAX_SELECTED`] distinct object slots (indices into a scene's N_MAX slots), in z order.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "Vec<u8>", into = "Vec<u8>")]
pub struct Selection {
    slots: [u8; MAX_SELECTED],
    len: u8,
}

impl TryFrom<Vec<u8>> for Selection {
    type Error = PerturberError;
    fn try_from(v: Vec<u8>) -> Result<Selection> {
        Selection::new(&v)
    }
}

impl From<Selection> for Vec<u8> {
    fn from(s: Selection) -> Vec<u8> {
        s.slots().to_vec()
    }
}

impl Selection {
    /// A selection of `slots` (at most K, each < N_MAX, no repeats).
    pub fn new(slots: &[u8]) -> Result<Selection> {
        if slots.len() > MAX_SELECTED {
            return Err(PerturberError::Input(format!(
                "a selection holds at most {MAX_SELECTED} slots, got {}",
                slots.len()
            )));
        }
        let mut s = Selection::default();
        for (i, &slot) in slots.iter().enumerate() {
            if slot as usize >= N_MAX {
                return Err(PerturberError::Input(format!("selection[{i}] = {slot} is not a slot (< {N_MAX})")));
            }
            if slots[..i].contains(&slot) {
                return Err(PerturberError::Input(format!("selection[{i}]: slot {slot} is selected twice")));
            }
            s.slots[i] = slot;
        }
        s.len = slots.len() as u8;
        Ok(s)
    }

    /// The selected slots, in z order.
    pub fn slots(&self) -> &[u8] {
        &self.slots[..self.len as usize]
    }

    /// Selected objects.
    pub fn len(&self) -> usize {
        self.len as usize
    }

    /// No object selected (only the ego is perturbed).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The mask over z: 1 for the (δv, δt) of each selected position and for the four ego
    /// dimensions, 0 for unused object positions.
    pub fn z_mask(&self) -> [f32; Z_DIM] {
        let mut m = [0.0; Z_DIM];
        m[..2 * self.len()].fill(1.0);
        m[EGO_Z_OFFSET..].fill(1.0);
        m
    }
}

/// The `k` valid slots with the highest `scores` (ties: lower slot first), best first; fewer
/// when fewer are valid. NaN scores rank last. `scores` and `valid` are one scene's N_MAX slots.
pub fn top_k(scores: &[f32], valid: &[bool], k: usize) -> Selection {
    let mut idx = [0u8; N_MAX];
    let mut n = 0;
    for (slot, _) in valid.iter().enumerate().take(N_MAX).filter(|(_, v)| **v) {
        idx[n] = slot as u8;
        n += 1;
    }
    let score = |s: u8| scores.get(s as usize).copied().filter(|v| !v.is_nan()).unwrap_or(f32::NEG_INFINITY);
    // Stable sort: equal scores keep slot order.
    idx[..n].sort_by(|&a, &b| score(b).total_cmp(&score(a)));
    let k = k.min(n).min(MAX_SELECTED);
    Selection { slots: std::array::from_fn(|i| if i < k { idx[i] } else { 0 }), len: k as u8 }
}

/// `k` distinct valid slots drawn uniformly (a partial Fisher–Yates shuffle; draws exactly
/// min(k, valid) numbers from `rng`), fewer when fewer are valid.
pub fn random_k(valid: &[bool], k: usize, rng: &mut Rng) -> Selection {
    let mut idx = [0u8; N_MAX];
    let mut n = 0;
    for (slot, _) in valid.iter().enumerate().take(N_MAX).filter(|(_, v)| **v) {
        idx[n] = slot as u8;
        n += 1;
    }
    let k = k.min(n).min(MAX_SELECTED);
    for i in 0..k {
        let j = i + rng.below((n - i) as u64) as usize;
        idx.swap(i, j);
    }
    Selection { slots: std::array::from_fn(|i| if i < k { idx[i] } else { 0 }), len: k as u8 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn valid(n: usize) -> [bool; N_MAX] {
        std::array::from_fn(|i| i < n)
    }

    #[test]
    fn top_k_on_known_scores() {
        // 10 valid slots with distinct scores, two padded slots with the highest scores.
        let mut scores = [0.0f32; N_MAX];
        let vals = [0.3, 0.9, 0.1, 0.5, 0.7, 0.2, 0.8, 0.05, 0.6, 0.4];
        scores[..10].copy_from_slice(&vals);
        scores[10] = 5.0;
        scores[11] = 6.0;
        let s = top_k(&scores, &valid(10), 8);
        assert_eq!(s.slots(), &[1, 6, 4, 8, 3, 9, 0, 5]);
        // Fewer valid than K: all of them, best first.
        let s = top_k(&scores, &valid(3), 8);
        assert_eq!(s.slots(), &[1, 0, 2]);
        assert_eq!(s.len(), 3);
        // None valid.
        assert!(top_k(&scores, &valid(0), 8).is_empty());
        // Ties keep slot order; NaN ranks last; k caps.
        let mut tie = [1.0f32; N_MAX];
        tie[2] = f32::NAN;
        tie[4] = 2.0;
        assert_eq!(top_k(&tie, &valid(5), 4).slots(), &[4, 0, 1, 3]);
        assert_eq!(top_k(&tie, &valid(5), 2).slots(), &[4, 0]);
        // Masks: two selected objects → dims 0..4 and the ego's 16..20.
        let m = top_k(&scores, &valid(2), 8).z_mask();
        assert_eq!(m.iter().sum::<f32>(), 8.0);
        assert_eq!(m[..4], [1.0; 4]);
        assert_eq!(m[4..16], [0.0; 12]);
        assert_eq!(m[16..], [1.0; 4]);
    }

    #[test]
    fn random_k_picks_distinct_valid_slots() {
        let mut rng = Rng::new(3);
        let mut v = valid(20);
        v[5] = false;
        let mut seen = [0usize; N_MAX];
        for _ in 0..200 {
            let s = random_k(&v, 8, &mut rng);
            assert_eq!(s.len(), 8);
            for (i, &a) in s.slots().iter().enumerate() {
                assert!(v[a as usize] && !s.slots()[..i].contains(&a));
                seen[a as usize] += 1;
            }
        }
        assert!(seen[..20].iter().enumerate().all(|(i, &c)| (i == 5) == (c == 0)), "{seen:?}");
        assert_eq!(random_k(&valid(3), 8, &mut rng).len(), 3);
        assert_eq!(random_k(&v, 8, &mut Rng::new(1)), random_k(&v, 8, &mut Rng::new(1)));
    }

    #[test]
    fn selection_validates_and_round_trips() {
        assert!(Selection::new(&[1, 1]).is_err());
        assert!(Selection::new(&[32]).is_err());
        assert!(Selection::new(&[0; 9]).is_err());
        let s = Selection::new(&[3, 0, 7]).unwrap();
        let json = serde_json::to_string(&s).unwrap();
        assert_eq!(json, "[3,0,7]");
        assert_eq!(serde_json::from_str::<Selection>(&json).unwrap(), s);
        assert!(serde_json::from_str::<Selection>("[2,2]").is_err());
    }
}
