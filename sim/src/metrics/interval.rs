//! 95% percentile-bootstrap intervals over episodes (or scenes): resample the values with
//! replacement `B` times from a seeded stream, take each resample's mean, and report the 2.5%
//! and 97.5% quantiles of those means. Deterministic for a given seed.

use crate::rng::Rng;
use serde::Serialize;

/// Resamples behind every interval this crate reports.
pub const BOOTSTRAP_RESAMPLES: usize = 2000;
/// Seed of the resampling stream (fixed, so the same episodes give the same interval).
pub const BOOTSTRAP_SEED: u64 = 0xB007;

/// A mean with its 95% bootstrap interval.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Interval {
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
}

impl Interval {
    /// The interval scaled by `k` (for percentages).
    pub fn scaled(self, k: f64) -> Interval {
        Interval { mean: self.mean * k, lo: self.lo * k, hi: self.hi * k }
    }
}

impl std::fmt::Display for Interval {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let p = f.precision().unwrap_or(1);
        write!(f, "{:.p$} [{:.p$}, {:.p$}]", self.mean, self.lo, self.hi)
    }
}

/// The mean of `values` and its 95% percentile-bootstrap interval over `resamples` resamples
/// drawn from `Rng::new(seed)`. Empty input gives NaNs.
pub fn bootstrap_mean(values: &[f64], resamples: usize, seed: u64) -> Interval {
    let n = values.len();
    if n == 0 {
        return Interval { mean: f64::NAN, lo: f64::NAN, hi: f64::NAN };
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let mut rng = Rng::new(seed);
    let mut means: Vec<f64> = (0..resamples.max(1))
        .map(|_| (0..n).map(|_| values[rng.below(n as u64) as usize]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let q = |p: f64| means[((p * means.len() as f64).floor() as usize).min(means.len() - 1)];
    Interval { mean, lo: q(0.025), hi: q(0.975) }
}

/// [`bootstrap_mean`] with this crate's resample count and seed.
pub fn interval(values: &[f64]) -> Interval {
    bootstrap_mean(values, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_values_give_a_point() {
        let i = interval(&[0.5; 25]);
        assert_eq!((i.mean, i.lo, i.hi), (0.5, 0.5, 0.5));
    }

    #[test]
    fn one_in_four_by_hand() {
        // Values [0, 0, 0, 1]: a resample's mean is k/4 with k ~ Binomial(4, 1/4):
        // P(k = 0) = 0.3164, P(k ≤ 1) = 0.7383, P(k ≤ 2) = 0.9492, P(k ≤ 3) = 0.9961.
        // So the 2.5% quantile is 0 and the 97.5% quantile is 3/4 (0.9492 < 0.975 < 0.9961,
        // far enough from both for 2,000 resamples).
        let i = interval(&[0.0, 0.0, 0.0, 1.0]);
        assert_eq!(i.mean, 0.25);
        assert_eq!((i.lo, i.hi), (0.0, 0.75));
    }

    #[test]
    fn a_large_binary_sample_matches_the_normal_approximation() {
        // 400 episodes at a 30% rate: ±1.96·√(0.3·0.7/400) = ±0.0449.
        let v: Vec<f64> = (0..400).map(|i| if i % 10 < 3 { 1.0 } else { 0.0 }).collect();
        let i = interval(&v);
        assert!((i.mean - 0.3).abs() < 1e-12);
        assert!((i.hi - i.lo - 2.0 * 0.0449).abs() < 0.012, "{i}");
        assert!(i.lo < 0.3 && i.hi > 0.3);
    }

    #[test]
    fn deterministic_and_empty() {
        let v = [1.0, 5.0, 2.0, 8.0, 3.0];
        assert_eq!(interval(&v), interval(&v));
        assert!(interval(&[]).mean.is_nan());
    }
}
