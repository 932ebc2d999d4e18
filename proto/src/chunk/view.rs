//! [`ChunkView::parse`]: the learner's gate. It checks the header against the run, the length against the
//! header's shape, and every value (finite floats, 0/1 flags, actions in range) before it hands out typed slices
//! borrowed from the buffer, so nothing downstream ever reads an untrusted chunk.

use super::{
    BUFFER_ALIGN, CHUNK_MAGIC, ChunkError, ChunkHeader, ChunkLayout, Column, HEADER_BYTES, KNOWN_FLAGS, LAYOUT_VERSION,
    NUM_ACTIONS,
};

/// What the receiving run expects of every chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Expectation {
    /// The run's `run_id_hash`.
    pub run_id_hash: u64,
    /// The run's observation size D.
    pub obs_dim: u32,
}

/// A validated chunk borrowed from its bytes.
#[derive(Clone, Copy, Debug)]
pub struct ChunkView<'a> {
    bytes: &'a [u8],
    header: ChunkHeader,
    layout: ChunkLayout,
}

impl<'a> ChunkView<'a> {
    /// Validates `bytes` (which must start 8-byte aligned) and returns a view of them. Checks, in order:
    /// alignment, header length, magic, layout version, flags, run id hash, shape (E, T, D non-zero, bounded,
    /// D = `expected.obs_dim`), exact total length, then every value: obs/logp/value/reward/
    /// trunc_value finite, done/truncated ∈ {0, 1}, action < [`NUM_ACTIONS`].
    pub fn parse(bytes: &'a [u8], expected: &Expectation) -> Result<Self, ChunkError> {
        let view = Self::parse_shape(bytes, expected)?;
        view.check_values()?;
        Ok(view)
    }

    /// [`parse`](Self::parse) without the per-value checks: for bytes that passed `parse`
    /// already and have not changed since (`crate::relay::CheckedChunk` holds such bytes).
    pub(crate) fn parse_shape(bytes: &'a [u8], expected: &Expectation) -> Result<Self, ChunkError> {
        let addr_mod = bytes.as_ptr() as usize % BUFFER_ALIGN;
        if addr_mod != 0 {
            return Err(ChunkError::Misaligned { addr_mod });
        }
        if bytes.len() < HEADER_BYTES {
            return Err(ChunkError::BadLength { found: bytes.len(), expected: HEADER_BYTES });
        }
        let header: ChunkHeader = *bytemuck::from_bytes(&bytes[..HEADER_BYTES]);
        if header.magic != CHUNK_MAGIC {
            return Err(ChunkError::BadMagic { found: header.magic });
        }
        if header.layout_version != LAYOUT_VERSION {
            return Err(ChunkError::BadVersion { found: header.layout_version });
        }
        if header.flags & !KNOWN_FLAGS != 0 {
            return Err(ChunkError::UnknownFlags { found: header.flags });
        }
        if header.run_id_hash != expected.run_id_hash {
            return Err(ChunkError::WrongRun { found: header.run_id_hash, expected: expected.run_id_hash });
        }
        let layout = ChunkLayout::new(header.num_envs as usize, header.num_steps as usize, header.obs_dim as usize)?;
        if header.obs_dim != expected.obs_dim {
            return Err(ChunkError::ObsDimMismatch { found: header.obs_dim, expected: expected.obs_dim });
        }
        if bytes.len() != layout.total_bytes() {
            return Err(ChunkError::BadLength { found: bytes.len(), expected: layout.total_bytes() });
        }
        Ok(Self { bytes, header, layout })
    }

    fn check_values(&self) -> Result<(), ChunkError> {
        let num_envs = self.layout.num_envs();
        for (column, xs) in [
            (Column::Obs, self.obs()),
            (Column::Logp, self.logp()),
            (Column::Value, self.values()),
            (Column::Reward, self.rewards()),
            (Column::TruncValue, self.trunc_values()),
        ] {
            if let Some(idx) = first_non_finite(xs) {
                let per_env = if column == Column::Obs { self.layout.obs_dim() } else { 1 };
                let row_len = self.layout.row_len(column);
                return Err(ChunkError::NonFinite {
                    column: column.name(),
                    t: idx / row_len,
                    env_idx: (idx % row_len) / per_env,
                    value: xs[idx],
                });
            }
        }
        for (column, flags) in [(Column::Done, self.dones()), (Column::Truncated, self.truncated())] {
            if let Some(idx) = first_index_where(flags, |x| x > 1) {
                let (t, env_idx) = (idx / num_envs, idx % num_envs);
                return Err(ChunkError::BadFlag { column: column.name(), t, env_idx, value: flags[idx] });
            }
        }
        let actions = self.actions();
        if let Some(idx) = first_index_where(actions, |a| a >= NUM_ACTIONS) {
            return Err(ChunkError::BadAction { t: idx / num_envs, env_idx: idx % num_envs, value: actions[idx] });
        }
        Ok(())
    }

    /// The whole chunk.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// The header.
    pub fn header(&self) -> &ChunkHeader {
        &self.header
    }

    /// Version of π_θ̄ that collected the chunk.
    pub fn policy_version(&self) -> u64 {
        self.header.policy_version
    }

    /// The publishing actor's id.
    pub fn actor_id(&self) -> u32 {
        self.header.actor_id
    }

    /// The actor's sequence number of this chunk.
    pub fn seq_no(&self) -> u64 {
        self.header.seq_no
    }

    /// The layout of this chunk's shape.
    pub fn layout(&self) -> &ChunkLayout {
        &self.layout
    }

    /// E.
    pub fn num_envs(&self) -> usize {
        self.layout.num_envs()
    }

    /// T.
    pub fn num_steps(&self) -> usize {
        self.layout.num_steps()
    }

    /// D.
    pub fn obs_dim(&self) -> usize {
        self.layout.obs_dim()
    }

    fn column<T: bytemuck::AnyBitPattern>(&self, column: Column) -> &'a [T] {
        // Aligned: the buffer start is 8-aligned (checked in parse) and every column offset is a multiple of 64.
        let bytes: &'a [u8] = self.bytes;
        bytemuck::cast_slice(&bytes[self.layout.range(column)])
    }

    /// Observations, `[T+1][E][D]`.
    pub fn obs(&self) -> &'a [f32] {
        self.column(Column::Obs)
    }

    /// Observations of step `t`, `[E][D]`; `t = T` is the bootstrap observation.
    ///
    /// # Panics
    /// If `t > T`.
    pub fn obs_row(&self, t: usize) -> &'a [f32] {
        let bytes: &'a [u8] = self.bytes;
        bytemuck::cast_slice(&bytes[self.layout.row_range(Column::Obs, t)])
    }

    /// Actions, `[T][E]`, each `< NUM_ACTIONS`.
    pub fn actions(&self) -> &'a [u16] {
        self.column(Column::Action)
    }

    /// Log-probabilities of the actions under π_θ̄, `[T][E]`.
    pub fn logp(&self) -> &'a [f32] {
        self.column(Column::Logp)
    }

    /// Value estimates, `[T+1][E]`; row T is the bootstrap value.
    pub fn values(&self) -> &'a [f32] {
        self.column(Column::Value)
    }

    /// Rewards, `[T][E]`.
    pub fn rewards(&self) -> &'a [f32] {
        self.column(Column::Reward)
    }

    /// Terminated flags, `[T][E]`, each 0 or 1.
    pub fn dones(&self) -> &'a [u8] {
        self.column(Column::Done)
    }

    /// Truncated flags, `[T][E]`, each 0 or 1.
    pub fn truncated(&self) -> &'a [u8] {
        self.column(Column::Truncated)
    }

    /// V(s_final) at time-limit cuts (where `truncated` is 1), `[T][E]`.
    pub fn trunc_values(&self) -> &'a [f32] {
        self.column(Column::TruncValue)
    }
}

/// Values are scanned in blocks with a branch-free test (which vectorises); only a block that holds a bad value
/// is searched again for its first position.
const SCAN_BLOCK: usize = 4096;

fn first_non_finite(xs: &[f32]) -> Option<usize> {
    // Exponent all ones = NaN or ±∞.
    const EXP_MASK: u32 = 0x7f80_0000;
    first_index_where(xs, |x| x.to_bits() & EXP_MASK == EXP_MASK)
}

fn first_index_where<T: Copy>(xs: &[T], is_bad: impl Fn(T) -> bool) -> Option<usize> {
    for (block_idx, block) in xs.chunks(SCAN_BLOCK).enumerate() {
        if block.iter().fold(false, |any, &x| any | is_bad(x)) {
            return block.iter().position(|&x| is_bad(x)).map(|idx| block_idx * SCAN_BLOCK + idx);
        }
    }
    None
}
