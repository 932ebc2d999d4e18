//! [`PerturberError`]: every way this crate fails.

/// Errors of the perturber core.
#[derive(Debug, thiserror::Error)]
pub enum PerturberError {
    /// A tensor operation failed (shape mismatch inside candle, unsupported device, ...).
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
    /// The frozen policy π_θ̄ failed (wrong observation size, ...).
    #[error("policy: {0}")]
    Policy(#[from] tpsp_policy::PolicyError),
    /// A perturbation could not be built or applied to its scene.
    #[error("perturbation: {0}")]
    Perturb(#[from] tpsp_sim::perturb::PerturbError),
    /// An invalid configuration; lists every problem found.
    #[error("invalid perturber config: {}", .0.join("; "))]
    Config(Vec<String>),
    /// A caller passed buffers, batches or samples of the wrong size or with bad values.
    #[error("input: {0}")]
    Input(String),
    /// A training step produced a non-finite loss or gradient; the parameters were not changed.
    #[error("non-finite {what} in the G_φ update; parameters left unchanged")]
    NonFinite {
        /// Which quantity (`loss`, `gradient norm`).
        what: &'static str,
    },
    /// Checkpoint bytes that are not a readable tpsp perturber checkpoint.
    #[error("corrupt perturber checkpoint: {0}")]
    Checkpoint(String),
    /// A checkpoint whose network configuration differs from the one it is loaded into.
    #[error("perturber checkpoint config {checkpoint} does not match {expected}")]
    ConfigMismatch {
        /// The checkpoint's G_φ config (JSON).
        checkpoint: String,
        /// This trainer's G_φ config (JSON).
        expected: String,
    },
    /// A thread panicked while holding the parameter map's lock.
    #[error("G_φ parameters are poisoned: a thread panicked while holding the VarMap lock")]
    Poisoned,
}

/// The crate's result type.
pub type Result<T, E = PerturberError> = std::result::Result<T, E>;
