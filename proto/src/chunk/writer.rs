//! [`ChunkWriter`]: writes a chunk in place into a caller's buffer (a loaned iceoryx2 sample or an
//! [`AlignedBuf`](super::AlignedBuf)), row by row as the rollout steps, without allocating.

use super::{BUFFER_ALIGN, CHUNK_MAGIC, ChunkError, ChunkHeader, ChunkLayout, Column, HEADER_BYTES, LAYOUT_VERSION};

/// Header fields of a chunk other than its shape.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ChunkMeta {
    /// Hash of the run id (`JoinReply.run_id_hash`).
    pub run_id_hash: u64,
    /// The actor's worker id.
    pub actor_id: u32,
    /// Version of π_θ̄ collecting the chunk.
    pub policy_version: u64,
    /// Per-actor sequence number.
    pub seq_no: u64,
}

/// Writes one chunk into `buf`. The header and the zero gaps between columns are written by [`ChunkWriter::new`];
/// the caller fills every row of every column (rows it skips keep whatever the buffer held).
#[derive(Debug)]
pub struct ChunkWriter<'a> {
    buf: &'a mut [u8],
    layout: ChunkLayout,
}

impl<'a> ChunkWriter<'a> {
    /// Starts a chunk of shape `layout` in `buf`, which must be exactly `layout.total_bytes()` long and start
    /// 8-byte aligned (loaned iceoryx2 samples of the trajectory service are 64-byte aligned).
    pub fn new(buf: &'a mut [u8], layout: ChunkLayout, meta: &ChunkMeta) -> Result<Self, ChunkError> {
        let addr_mod = buf.as_ptr() as usize % BUFFER_ALIGN;
        if addr_mod != 0 {
            return Err(ChunkError::Misaligned { addr_mod });
        }
        if buf.len() != layout.total_bytes() {
            return Err(ChunkError::BadLength { found: buf.len(), expected: layout.total_bytes() });
        }
        // Shapes in a layout are ≤ 2^16 (checked by ChunkLayout::new), so they fit u32.
        let header = ChunkHeader {
            magic: CHUNK_MAGIC,
            layout_version: LAYOUT_VERSION,
            flags: 0,
            run_id_hash: meta.run_id_hash,
            actor_id: meta.actor_id,
            num_envs: layout.num_envs() as u32,
            num_steps: layout.num_steps() as u32,
            obs_dim: layout.obs_dim() as u32,
            policy_version: meta.policy_version,
            seq_no: meta.seq_no,
            reserved: [0; 16],
        };
        buf[..HEADER_BYTES].copy_from_slice(bytemuck::bytes_of(&header));
        let mut prev_end = HEADER_BYTES;
        for column in Column::ALL {
            let range = layout.range(column);
            buf[prev_end..range.start].fill(0);
            prev_end = range.end;
        }
        Ok(Self { buf, layout })
    }

    /// The chunk's layout.
    pub fn layout(&self) -> &ChunkLayout {
        &self.layout
    }

    /// The header as written.
    pub fn header(&self) -> ChunkHeader {
        bytemuck::pod_read_unaligned(&self.buf[..HEADER_BYTES])
    }

    /// Observations of step `t` for all envs, `[E][D]`; `t = T` is the bootstrap observation.
    ///
    /// # Panics
    /// If `t > T`.
    pub fn obs_row_mut(&mut self, t: usize) -> &mut [f32] {
        let range = self.layout.row_range(Column::Obs, t);
        bytemuck::cast_slice_mut(&mut self.buf[range])
    }

    /// Actions of step `t`, `[E]`.
    ///
    /// # Panics
    /// If `t >= T`.
    pub fn actions_row_mut(&mut self, t: usize) -> &mut [u16] {
        let range = self.layout.row_range(Column::Action, t);
        bytemuck::cast_slice_mut(&mut self.buf[range])
    }

    /// Log-probabilities of the actions of step `t`, `[E]`.
    ///
    /// # Panics
    /// If `t >= T`.
    pub fn logp_row_mut(&mut self, t: usize) -> &mut [f32] {
        let range = self.layout.row_range(Column::Logp, t);
        bytemuck::cast_slice_mut(&mut self.buf[range])
    }

    /// Value estimates of step `t`, `[E]`; `t = T` is the bootstrap value.
    ///
    /// # Panics
    /// If `t > T`.
    pub fn value_row_mut(&mut self, t: usize) -> &mut [f32] {
        let range = self.layout.row_range(Column::Value, t);
        bytemuck::cast_slice_mut(&mut self.buf[range])
    }

    /// Rewards of step `t`, `[E]`.
    ///
    /// # Panics
    /// If `t >= T`.
    pub fn reward_row_mut(&mut self, t: usize) -> &mut [f32] {
        let range = self.layout.row_range(Column::Reward, t);
        bytemuck::cast_slice_mut(&mut self.buf[range])
    }

    /// Terminated flags (0 or 1) of step `t`, `[E]`.
    ///
    /// # Panics
    /// If `t >= T`.
    pub fn done_row_mut(&mut self, t: usize) -> &mut [u8] {
        let range = self.layout.row_range(Column::Done, t);
        &mut self.buf[range]
    }

    /// Truncated flags (0 or 1) of step `t`, `[E]`.
    ///
    /// # Panics
    /// If `t >= T`.
    pub fn truncated_row_mut(&mut self, t: usize) -> &mut [u8] {
        let range = self.layout.row_range(Column::Truncated, t);
        &mut self.buf[range]
    }

    /// Values of the real last observations of episodes cut off by the time limit at step `t`, `[E]`: V(s_final)
    /// where `truncated` is 1, 0 elsewhere.
    ///
    /// # Panics
    /// If `t >= T`.
    pub fn trunc_value_row_mut(&mut self, t: usize) -> &mut [f32] {
        let range = self.layout.row_range(Column::TruncValue, t);
        bytemuck::cast_slice_mut(&mut self.buf[range])
    }

    /// Ends writing and returns the chunk's bytes.
    pub fn finish(self) -> &'a [u8] {
        self.buf
    }
}
