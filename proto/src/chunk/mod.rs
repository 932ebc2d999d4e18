//! The trajectory chunk: a self-describing, versioned, little-endian byte layout (ARCHITECTURE §9, §11).
//!
//! The same bytes travel over iceoryx2 shared memory on one host and through the `TrajectoryRelay` gRPC
//! stream across hosts, so a chunk holds no pointers and names its own shape:
//!
//! ```text
//! offset 0   ChunkHeader (64 bytes, #[repr(C)])
//!            then each column starts on a 64-byte boundary (gaps are zero):
//!            obs        [T+1][E][D] f32   row T is the bootstrap observation
//!            action     [T][E]      u16   action bin, < NUM_ACTIONS
//!            logp       [T][E]      f32   log π_θ̄(a|o) at collection time
//!            value      [T+1][E]    f32   row T is the bootstrap value
//!            reward     [T][E]      f32
//!            done       [T][E]      u8    1 = terminated at this step
//!            truncated  [T][E]      u8    1 = cut off by the time limit
//!            trunc_value [T][E]     f32   V(s_final) where truncated = 1, else 0
//! ```
//!
//! `trunc_value` (not in ARCHITECTURE §9's first list) carries the value of an episode's real last observation at
//! a time-limit cut: row t+1 of obs/value already belongs to the reset episode, so GAE needs it to bootstrap
//! truncated episodes instead of treating them as terminated.
//!
//! [`ChunkWriter`] fills a buffer in place (a loaned iceoryx2 sample, or an [`AlignedBuf`]); [`ChunkView::parse`]
//! validates every header field and every value before it exposes typed slices, and a bad chunk comes back as a
//! [`ChunkError`] whose [`ChunkError::kind`] the learner counts. Buffers must start 8-byte aligned: iceoryx2
//! samples of the trajectory service are 64-byte aligned (see `shm`), [`AlignedBuf`] is 8-byte aligned, and a
//! chunk that arrived in an arbitrary `Vec<u8>` is copied into an [`AlignedBuf`] first ([`AlignedBuf::from_bytes`]).
//!
//! ```
//! use tpsp_proto::chunk::{AlignedBuf, ChunkLayout, ChunkMeta, ChunkView, ChunkWriter, Expectation};
//!
//! let layout = ChunkLayout::new(2, 3, 4)?; // E = 2 envs, T = 3 steps, D = 4 floats
//! let mut buf = AlignedBuf::zeroed(layout.total_bytes());
//! let meta = ChunkMeta { run_id_hash: 7, actor_id: 1, policy_version: 5, seq_no: 0 };
//! let mut writer = ChunkWriter::new(buf.as_bytes_mut(), layout, &meta)?;
//! writer.obs_row_mut(3).fill(0.5); // the bootstrap row
//! writer.actions_row_mut(0).copy_from_slice(&[4, 90]);
//! writer.finish();
//!
//! let view = ChunkView::parse(buf.as_bytes(), &Expectation { run_id_hash: 7, obs_dim: 4 })?;
//! assert_eq!(view.actions()[..2], [4, 90]);
//! assert_eq!(view.obs_row(3), &[0.5; 8]);
//! # Ok::<(), tpsp_proto::chunk::ChunkError>(())
//! ```

mod error;
mod view;
mod writer;

use std::ops::Range;

pub use error::{ChunkError, ChunkErrorKind};
pub use view::{ChunkView, Expectation};
pub use writer::{ChunkMeta, ChunkWriter};

/// FNV-1a of the run id: the `run_id_hash` in chunk headers (`JoinReply.run_id_hash`).
pub fn run_id_hash(run_id: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in run_id.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    h
}

#[cfg(not(target_endian = "little"))]
compile_error!("the trajectory chunk layout is little-endian and is cast in place; big-endian hosts are unsupported");

/// `b"TPSC"` read as a little-endian u32.
pub const CHUNK_MAGIC: u32 = u32::from_le_bytes(*b"TPSC");
/// The layout this build writes and reads. Bump it on any change to the header or the columns.
pub const LAYOUT_VERSION: u16 = 1;
/// Header flag bits this build understands (none yet; a reader rejects unknown bits).
pub const KNOWN_FLAGS: u16 = 0;
/// Size of [`ChunkHeader`] in bytes.
pub const HEADER_BYTES: usize = 64;
/// Every column starts on a multiple of this many bytes (a cache line).
pub const COLUMN_ALIGN: usize = 64;
/// The start of a chunk buffer must be aligned to this many bytes (the header holds u64 fields).
pub const BUFFER_ALIGN: usize = 8;
/// Number of discrete action bins of π_θ (ARCHITECTURE §7): a valid action is `< NUM_ACTIONS`.
pub const NUM_ACTIONS: u16 = 91;
/// Upper bound on E (envs per chunk).
pub const MAX_NUM_ENVS: usize = 1 << 16;
/// Upper bound on T (steps per chunk).
pub const MAX_NUM_STEPS: usize = 1 << 16;
/// Upper bound on D (floats per observation).
pub const MAX_OBS_DIM: usize = 1 << 16;
/// Upper bound on a whole chunk, 2 GiB.
pub const MAX_CHUNK_BYTES: usize = 1 << 31;

/// The 64-byte chunk header, little-endian, at offset 0.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ChunkHeader {
    /// [`CHUNK_MAGIC`].
    pub magic: u32,
    /// [`LAYOUT_VERSION`].
    pub layout_version: u16,
    /// Flag bits; only [`KNOWN_FLAGS`] may be set.
    pub flags: u16,
    /// Hash of the run id (`JoinReply.run_id_hash`): chunks of another run are rejected.
    pub run_id_hash: u64,
    /// The publishing actor's worker id.
    pub actor_id: u32,
    /// E, environments (rows per step).
    pub num_envs: u32,
    /// T, steps.
    pub num_steps: u32,
    /// D, floats per observation.
    pub obs_dim: u32,
    /// Version of π_θ̄ that collected the chunk.
    pub policy_version: u64,
    /// Per-actor sequence number, starting at 0 and incremented by one per chunk.
    pub seq_no: u64,
    /// Zero; room for later versions.
    pub reserved: [u8; 16],
}

const _: () = assert!(size_of::<ChunkHeader>() == HEADER_BYTES);

/// One of the eight columns after the header.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Column {
    /// `[T+1][E][D] f32`.
    Obs,
    /// `[T][E] u16`.
    Action,
    /// `[T][E] f32`.
    Logp,
    /// `[T+1][E] f32`.
    Value,
    /// `[T][E] f32`.
    Reward,
    /// `[T][E] u8`.
    Done,
    /// `[T][E] u8`.
    Truncated,
    /// `[T][E] f32`.
    TruncValue,
}

impl Column {
    /// All columns in layout order.
    pub const ALL: [Column; 8] = [
        Column::Obs,
        Column::Action,
        Column::Logp,
        Column::Value,
        Column::Reward,
        Column::Done,
        Column::Truncated,
        Column::TruncValue,
    ];

    /// Column name as used in error messages.
    pub fn name(self) -> &'static str {
        match self {
            Column::Obs => "obs",
            Column::Action => "action",
            Column::Logp => "logp",
            Column::Value => "value",
            Column::Reward => "reward",
            Column::Done => "done",
            Column::Truncated => "truncated",
            Column::TruncValue => "trunc_value",
        }
    }

    fn elem_bytes(self) -> usize {
        match self {
            Column::Obs | Column::Logp | Column::Value | Column::Reward | Column::TruncValue => 4,
            Column::Action => 2,
            Column::Done | Column::Truncated => 1,
        }
    }
}

/// Byte offsets of a chunk of shape (E, T, D); built only through [`ChunkLayout::new`], so every shape it holds
/// is within the bounds above and its arithmetic cannot overflow.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChunkLayout {
    num_envs: usize,
    num_steps: usize,
    obs_dim: usize,
    offsets: [usize; 8],
    total_bytes: usize,
}

impl ChunkLayout {
    /// The layout of a chunk with `num_envs` E, `num_steps` T and `obs_dim` D, each in `1..=` its `MAX_*` bound,
    /// of at most [`MAX_CHUNK_BYTES`].
    pub fn new(num_envs: usize, num_steps: usize, obs_dim: usize) -> Result<Self, ChunkError> {
        let bad = |reason| ChunkError::BadShape { num_envs, num_steps, obs_dim, reason };
        if num_envs == 0 || num_steps == 0 || obs_dim == 0 {
            return Err(bad("E, T and D must be non-zero"));
        }
        if num_envs > MAX_NUM_ENVS || num_steps > MAX_NUM_STEPS || obs_dim > MAX_OBS_DIM {
            return Err(bad("E, T or D exceeds its bound (65536)"));
        }
        // Each factor is ≤ 2^16, so every product below is < 2^52 + small and fits u64; checked anyway for 32-bit.
        let mut offsets = [0usize; 8];
        let mut end = HEADER_BYTES as u64;
        for (idx, column) in Column::ALL.into_iter().enumerate() {
            let rows = match column {
                Column::Obs | Column::Value => num_steps as u64 + 1,
                _ => num_steps as u64,
            };
            let per_row = match column {
                Column::Obs => num_envs as u64 * obs_dim as u64,
                _ => num_envs as u64,
            };
            let start = end.next_multiple_of(COLUMN_ALIGN as u64);
            offsets[idx] = usize::try_from(start).map_err(|_| bad("chunk does not fit in memory"))?;
            end = start + rows * per_row * column.elem_bytes() as u64;
        }
        if end > MAX_CHUNK_BYTES as u64 {
            return Err(bad("chunk exceeds 2 GiB"));
        }
        let total_bytes = usize::try_from(end).map_err(|_| bad("chunk does not fit in memory"))?;
        Ok(Self { num_envs, num_steps, obs_dim, offsets, total_bytes })
    }

    /// E.
    pub fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// T.
    pub fn num_steps(&self) -> usize {
        self.num_steps
    }

    /// D.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Exact size of the chunk in bytes (header, columns and the zero gaps between them).
    pub fn total_bytes(&self) -> usize {
        self.total_bytes
    }

    /// Number of rows of `column`: T+1 for obs and value, T otherwise.
    pub fn rows(&self, column: Column) -> usize {
        match column {
            Column::Obs | Column::Value => self.num_steps + 1,
            _ => self.num_steps,
        }
    }

    /// Elements per row of `column`: E·D for obs, E otherwise.
    pub fn row_len(&self, column: Column) -> usize {
        match column {
            Column::Obs => self.num_envs * self.obs_dim,
            _ => self.num_envs,
        }
    }

    /// Byte range of `column` within the chunk.
    pub fn range(&self, column: Column) -> Range<usize> {
        let start = self.offsets[column as usize];
        start..start + self.rows(column) * self.row_len(column) * column.elem_bytes()
    }

    /// Byte range of row `t` of `column`.
    ///
    /// # Panics
    /// If `t >= self.rows(column)`.
    pub fn row_range(&self, column: Column, t: usize) -> Range<usize> {
        assert!(t < self.rows(column), "{} row {t} out of range (rows = {})", column.name(), self.rows(column));
        let row_bytes = self.row_len(column) * column.elem_bytes();
        let start = self.offsets[column as usize] + t * row_bytes;
        start..start + row_bytes
    }
}

/// An owned, zero-initialised chunk buffer whose start is 8-byte aligned (backed by `Vec<u64>`): the copying
/// fallback for chunk bytes that arrive in memory of unknown alignment (e.g. a gRPC `bytes` field).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct AlignedBuf {
    words: Vec<u64>,
    len: usize,
}

impl AlignedBuf {
    /// `len` zero bytes.
    pub fn zeroed(len: usize) -> Self {
        Self { words: vec![0; len.div_ceil(8)], len }
    }

    /// A copy of `bytes`.
    pub fn from_bytes(bytes: &[u8]) -> Self {
        let mut buf = Self::zeroed(bytes.len());
        buf.as_bytes_mut().copy_from_slice(bytes);
        buf
    }

    /// Length in bytes.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when the buffer holds no bytes.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The bytes.
    pub fn as_bytes(&self) -> &[u8] {
        &bytemuck::cast_slice::<u64, u8>(&self.words)[..self.len]
    }

    /// The bytes, mutably.
    pub fn as_bytes_mut(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut::<u64, u8>(&mut self.words)[..self.len]
    }
}

impl AsRef<[u8]> for AlignedBuf {
    fn as_ref(&self) -> &[u8] {
        self.as_bytes()
    }
}

impl From<AlignedBuf> for bytes::Bytes {
    /// Without a copy: the words move into the `Bytes`, which stays 8-byte aligned.
    fn from(buf: AlignedBuf) -> Self {
        bytes::Bytes::from_owner(buf)
    }
}

#[cfg(test)]
mod tests;
