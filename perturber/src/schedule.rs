//! [`LinearSchedule`]: a value that moves linearly from `start` to `end` over a run's progress
//! in [0, 1]. The perturbation scale λ uses it (0.2 → 1.0, *ours*: the paper gives only the
//! initial 0.2), and the coordinator uses the same type for the buffer share p_B (0 → 0.5).

use serde::{Deserialize, Serialize};

/// `start + (end − start)·progress`, with progress clamped to [0, 1]. `Default` is the λ
/// schedule; when written out, both ends are required (a partial table would silently mix in
/// λ's defaults, wrong for p_B).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinearSchedule {
    /// Value at progress 0 (default 0.2, the paper's initial λ).
    pub start: f32,
    /// Value at progress 1 (default 1.0).
    pub end: f32,
}

impl Default for LinearSchedule {
    fn default() -> Self {
        LinearSchedule::LAMBDA
    }
}

impl LinearSchedule {
    /// The perturbation scale λ: 0.2 → 1.0.
    pub const LAMBDA: LinearSchedule = LinearSchedule { start: 0.2, end: 1.0 };
    /// The probability p_B of drawing a scene from buffer B: 0 → 0.5.
    pub const BUFFER_SHARE: LinearSchedule = LinearSchedule { start: 0.0, end: 0.5 };

    /// The value at `progress` (clamped to [0, 1]; NaN counts as 0). Exact at both ends.
    pub fn at(&self, progress: f32) -> f32 {
        let p = if progress.is_nan() { 0.0 } else { progress.clamp(0.0, 1.0) };
        if p >= 1.0 { self.end } else { self.start + (self.end - self.start) * p }
    }

    /// The value after `done` of `total` units (env steps, iterations); `total = 0` gives `end`.
    pub fn at_fraction(&self, done: u64, total: u64) -> f32 {
        if total == 0 { self.end } else { self.at((done as f64 / total as f64) as f32) }
    }

    /// Check that both ends are finite and within [lo, hi]; `name` prefixes the messages
    /// (e.g. `perturber.lambda`). Every problem is reported.
    pub fn validate(&self, name: &str, lo: f32, hi: f32) -> Result<(), Vec<String>> {
        let mut errs = Vec::new();
        for (k, v) in [("start", self.start), ("end", self.end)] {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                errs.push(format!("{name}.{k} must be finite and in [{lo}, {hi}], got {v}"));
            }
        }
        if errs.is_empty() { Ok(()) } else { Err(errs) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lambda_schedule_is_linear_and_clamped() {
        let s = LinearSchedule::default();
        assert_eq!(s, LinearSchedule { start: 0.2, end: 1.0 });
        assert_eq!(s.at(0.0), 0.2);
        assert!((s.at(0.25) - 0.4).abs() < 1e-6);
        assert!((s.at(0.5) - 0.6).abs() < 1e-6);
        assert_eq!(s.at(1.0), 1.0);
        assert_eq!(s.at(-3.0), 0.2);
        assert_eq!(s.at(7.0), 1.0);
        assert_eq!(s.at(f32::NAN), 0.2);
        assert!((s.at_fraction(3, 4) - 0.8).abs() < 1e-6);
        assert_eq!(s.at_fraction(5, 0), 1.0);
        let p = LinearSchedule::BUFFER_SHARE;
        assert_eq!((p.at(0.0), p.at(0.5), p.at(2.0)), (0.0, 0.25, 0.5));
        // A decreasing schedule works the same way.
        assert!((LinearSchedule { start: 1.0, end: 0.0 }.at(0.3) - 0.7).abs() < 1e-6);
    }

    #[test]
    fn validate_and_serde() {
        assert!(LinearSchedule::LAMBDA.validate("lambda", 0.0, 1.0).is_ok());
        let bad = LinearSchedule { start: -0.1, end: f32::NAN };
        assert_eq!(bad.validate("lambda", 0.0, 1.0).unwrap_err().len(), 2);
        let s: LinearSchedule = serde_json::from_str(r#"{"start": 0.0, "end": 0.5}"#).unwrap();
        assert_eq!(s, LinearSchedule::BUFFER_SHARE);
        assert!(serde_json::from_str::<LinearSchedule>(r#"{"end": 0.5}"#).is_err());
        assert!(serde_json::from_str::<LinearSchedule>(r#"{"start": 0, "end": 1, "stop": 1}"#).is_err());
    }
}
