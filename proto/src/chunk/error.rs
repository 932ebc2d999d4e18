//! Why a chunk was rejected: [`ChunkError`] says what and where, [`ChunkErrorKind`] is the coarse class the
//! learner counts dropped chunks by.

use super::{BUFFER_ALIGN, CHUNK_MAGIC, LAYOUT_VERSION, NUM_ACTIONS};

/// A chunk that cannot be written or trusted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ChunkError {
    /// The first four bytes are not [`CHUNK_MAGIC`].
    #[error("bad magic {found:#010x} (expected {CHUNK_MAGIC:#010x}, b\"TPSC\")")]
    BadMagic {
        /// The magic found.
        found: u32,
    },
    /// A layout version this build does not read.
    #[error("unsupported layout version {found} (this build reads version {LAYOUT_VERSION})")]
    BadVersion {
        /// The version found.
        found: u16,
    },
    /// Header flag bits this build does not understand.
    #[error("unknown header flags {found:#06x}")]
    UnknownFlags {
        /// The flags found.
        found: u16,
    },
    /// The chunk belongs to another run.
    #[error("chunk is for run hash {found:#018x}, this run is {expected:#018x}")]
    WrongRun {
        /// `run_id_hash` in the header.
        found: u64,
        /// The run's hash.
        expected: u64,
    },
    /// E, T or D is zero, too large, or overflows.
    #[error("bad shape E={num_envs} T={num_steps} D={obs_dim}: {reason}")]
    BadShape {
        /// E as given.
        num_envs: usize,
        /// T as given.
        num_steps: usize,
        /// D as given.
        obs_dim: usize,
        /// What is wrong.
        reason: &'static str,
    },
    /// D differs from the run's observation size.
    #[error("obs_dim {found} does not match the run's {expected}")]
    ObsDimMismatch {
        /// D in the header.
        found: u32,
        /// The run's D.
        expected: u32,
    },
    /// The buffer length differs from what the header's shape needs.
    #[error("chunk is {found} bytes, its header's shape needs exactly {expected}")]
    BadLength {
        /// Bytes given.
        found: usize,
        /// Bytes the layout needs (or the header size, when even that is missing).
        expected: usize,
    },
    /// NaN or ±∞ in a float column.
    #[error("non-finite {column} value {value} at step {t}, env {env_idx}")]
    NonFinite {
        /// `obs`, `logp`, `value`, `reward` or `trunc_value`.
        column: &'static str,
        /// Row (step) index.
        t: usize,
        /// Environment index within the row.
        env_idx: usize,
        /// The value.
        value: f32,
    },
    /// A done or truncated byte other than 0 or 1.
    #[error("{column} at step {t}, env {env_idx} is {value}, expected 0 or 1")]
    BadFlag {
        /// `done` or `truncated`.
        column: &'static str,
        /// Step index.
        t: usize,
        /// Environment index.
        env_idx: usize,
        /// The byte.
        value: u8,
    },
    /// An action outside `0..NUM_ACTIONS`.
    #[error("action at step {t}, env {env_idx} is {value}, expected < {NUM_ACTIONS}")]
    BadAction {
        /// Step index.
        t: usize,
        /// Environment index.
        env_idx: usize,
        /// The action.
        value: u16,
    },
    /// The buffer does not start on an 8-byte boundary, so its columns cannot be cast in place.
    #[error(
        "chunk buffer starts at address ≡ {addr_mod} (mod {BUFFER_ALIGN}); it must be {BUFFER_ALIGN}-byte aligned (copy into an AlignedBuf)"
    )]
    Misaligned {
        /// Start address modulo [`BUFFER_ALIGN`].
        addr_mod: usize,
    },
}

/// Coarse class of a [`ChunkError`], for counting dropped chunks (`chunks/dropped_<kind>`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ChunkErrorKind {
    /// [`ChunkError::BadMagic`].
    BadMagic,
    /// [`ChunkError::BadVersion`], [`ChunkError::UnknownFlags`].
    BadVersion,
    /// [`ChunkError::WrongRun`].
    WrongRun,
    /// [`ChunkError::BadShape`], [`ChunkError::ObsDimMismatch`].
    BadShape,
    /// [`ChunkError::BadLength`].
    BadLength,
    /// [`ChunkError::NonFinite`].
    NonFinite,
    /// [`ChunkError::BadFlag`].
    BadFlag,
    /// [`ChunkError::BadAction`].
    BadAction,
    /// [`ChunkError::Misaligned`].
    Misaligned,
}

impl ChunkErrorKind {
    /// Every kind, e.g. to size a counter array indexed by `kind as usize`.
    pub const ALL: [ChunkErrorKind; 9] = [
        ChunkErrorKind::BadMagic,
        ChunkErrorKind::BadVersion,
        ChunkErrorKind::WrongRun,
        ChunkErrorKind::BadShape,
        ChunkErrorKind::BadLength,
        ChunkErrorKind::NonFinite,
        ChunkErrorKind::BadFlag,
        ChunkErrorKind::BadAction,
        ChunkErrorKind::Misaligned,
    ];

    /// Snake-case name for metrics.
    pub fn as_str(self) -> &'static str {
        match self {
            ChunkErrorKind::BadMagic => "bad_magic",
            ChunkErrorKind::BadVersion => "bad_version",
            ChunkErrorKind::WrongRun => "wrong_run",
            ChunkErrorKind::BadShape => "bad_shape",
            ChunkErrorKind::BadLength => "bad_length",
            ChunkErrorKind::NonFinite => "non_finite",
            ChunkErrorKind::BadFlag => "bad_flag",
            ChunkErrorKind::BadAction => "bad_action",
            ChunkErrorKind::Misaligned => "misaligned",
        }
    }
}

impl ChunkError {
    /// The class to count this error under.
    pub fn kind(&self) -> ChunkErrorKind {
        match self {
            ChunkError::BadMagic { .. } => ChunkErrorKind::BadMagic,
            ChunkError::BadVersion { .. } | ChunkError::UnknownFlags { .. } => ChunkErrorKind::BadVersion,
            ChunkError::WrongRun { .. } => ChunkErrorKind::WrongRun,
            ChunkError::BadShape { .. } | ChunkError::ObsDimMismatch { .. } => ChunkErrorKind::BadShape,
            ChunkError::BadLength { .. } => ChunkErrorKind::BadLength,
            ChunkError::NonFinite { .. } => ChunkErrorKind::NonFinite,
            ChunkError::BadFlag { .. } => ChunkErrorKind::BadFlag,
            ChunkError::BadAction { .. } => ChunkErrorKind::BadAction,
            ChunkError::Misaligned { .. } => ChunkErrorKind::Misaligned,
        }
    }
}
