//! [`PolicyError`]: every way this crate fails.

/// Errors of the policy crate.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A tensor operation failed (shape mismatch inside candle, unsupported dtype, ...).
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
    /// An invalid [`crate::PolicyConfig`]; lists every problem found.
    #[error("invalid policy config: {}", .0.join("; "))]
    Config(Vec<String>),
    /// A caller passed buffers or tensors of the wrong size.
    #[error("shape: {0}")]
    Shape(String),
    /// Snapshot bytes that are not a readable tpsp policy snapshot.
    #[error("corrupt policy snapshot: {0}")]
    Snapshot(String),
    /// A snapshot built for another observation layout.
    #[error(
        "policy snapshot is for observation layout hash {snapshot:#018x}, expected {expected:#018x} \
         (snapshot layout {snapshot_layout}, expected {expected_layout})"
    )]
    LayoutMismatch { snapshot: u64, expected: u64, snapshot_layout: String, expected_layout: String },
    /// A thread panicked while holding the parameter map's lock.
    #[error("policy parameters are poisoned: a thread panicked while holding the VarMap lock")]
    Poisoned,
    /// A snapshot whose network configuration differs from the one it is loaded into.
    #[error("policy snapshot config {snapshot} does not match {expected}")]
    ConfigMismatch { snapshot: String, expected: String },
}

/// The crate's result type.
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;
