//! The learner's intake: every chunk, from shared memory or from the trajectory relay, passes
//! the same gate ([`ChunkView::parse`]) and the same staleness rule (a chunk collected more than
//! `learner.max_policy_lag` versions ago is dropped), and is counted by where it came from.

use crate::batcher::{Batcher, Returns};
use crate::ppo::Batch;
use tpsp_proto::chunk::{ChunkView, Expectation};

/// Where a chunk came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    /// iceoryx2 shared memory (actors on the learner's host).
    Shm,
    /// `tpsp.v1.TrajectoryRelay` (actors anywhere).
    Relay,
}

/// Counts by source: [shm, relay].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BySource {
    pub shm: u64,
    pub relay: u64,
}

impl BySource {
    fn add(&mut self, s: Source) {
        match s {
            Source::Shm => self.shm += 1,
            Source::Relay => self.relay += 1,
        }
    }
}

/// What became of the chunks so far.
#[derive(Debug)]
pub struct Intake {
    pub expect: Expectation,
    pub returns: Returns,
    pub max_policy_lag: u64,
    pub batcher: Batcher,
    /// Chunks taken into batches, by source.
    pub taken: BySource,
    /// Chunks dropped as too old, by source.
    pub stale: BySource,
    /// Chunks that failed the gate, by source.
    pub bad: BySource,
    /// The policy versions of the chunks taken since [`Intake::reset_versions`].
    pub version_min: u64,
    pub version_max: u64,
}

impl Intake {
    pub fn new(expect: Expectation, returns: Returns, max_policy_lag: u64) -> Self {
        Intake {
            expect,
            returns,
            max_policy_lag,
            batcher: Batcher::default(),
            taken: BySource::default(),
            stale: BySource::default(),
            bad: BySource::default(),
            version_min: u64::MAX,
            version_max: 0,
        }
    }

    /// Check `bytes` and, unless it is bad or too old for the learner at `version`, append it to
    /// `batch`. Returns the gate's error for a bad chunk.
    pub fn take(
        &mut self,
        bytes: &[u8],
        source: Source,
        version: u64,
        batch: &mut Batch,
    ) -> Result<(), tpsp_proto::chunk::ChunkError> {
        let c = match ChunkView::parse(bytes, &self.expect) {
            Ok(c) => c,
            Err(e) => {
                self.bad.add(source);
                return Err(e);
            }
        };
        self.take_view(&c, source, version, batch);
        Ok(())
    }

    /// [`Intake::take`] for a chunk the relay's handler has checked already.
    pub fn take_checked(&mut self, chunk: &tpsp_proto::relay::CheckedChunk, version: u64, batch: &mut Batch) {
        self.take_view(&chunk.view(), Source::Relay, version, batch);
    }

    fn take_view(&mut self, c: &ChunkView<'_>, source: Source, version: u64, batch: &mut Batch) {
        if c.policy_version() + self.max_policy_lag < version {
            self.stale.add(source);
            return;
        }
        self.version_min = self.version_min.min(c.policy_version());
        self.version_max = self.version_max.max(c.policy_version());
        self.batcher.push(c, self.returns, batch);
        self.taken.add(source);
    }

    pub fn reset_versions(&mut self) {
        (self.version_min, self.version_max) = (u64::MAX, 0);
    }

    /// Bad chunks from either source.
    pub fn dropped_bad(&self) -> u64 {
        self.bad.shm + self.bad.relay
    }

    /// Stale chunks from either source.
    pub fn dropped_stale(&self) -> u64 {
        self.stale.shm + self.stale.relay
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tpsp_proto::chunk::{AlignedBuf, ChunkLayout, ChunkMeta, ChunkWriter};

    fn chunk(version: u64, layout: ChunkLayout) -> AlignedBuf {
        let mut buf = AlignedBuf::zeroed(layout.total_bytes());
        let meta = ChunkMeta { run_id_hash: 7, actor_id: 1, policy_version: version, seq_no: 0 };
        let w = ChunkWriter::new(buf.as_bytes_mut(), layout, &meta).unwrap();
        w.finish();
        buf
    }

    /// One gate and one staleness rule for both sources, and counts by source.
    #[test]
    fn both_sources_pass_the_same_gate_and_are_counted_apart() {
        let layout = ChunkLayout::new(2, 3, 4).unwrap();
        let returns = Returns { gamma: 0.99, lambda: 0.95, bootstrap_time_limit: true };
        let mut intake = Intake::new(Expectation { run_id_hash: 7, obs_dim: 4 }, returns, 1);
        let mut batch = Batch::default();
        // Learner at v5 with lag 1: a v4 chunk is taken, a v3 chunk is stale.
        intake.take(chunk(4, layout).as_bytes(), Source::Shm, 5, &mut batch).unwrap();
        intake.take(chunk(4, layout).as_bytes(), Source::Relay, 5, &mut batch).unwrap();
        intake.take(chunk(3, layout).as_bytes(), Source::Relay, 5, &mut batch).unwrap();
        assert_eq!(batch.len(), 2 * 6, "two chunks of 2 envs × 3 steps");
        assert_eq!(intake.taken, BySource { shm: 1, relay: 1 });
        assert_eq!(intake.stale, BySource { shm: 0, relay: 1 });
        // Another run's chunk fails the gate, whatever carried it.
        let mut wrong = Intake::new(Expectation { run_id_hash: 8, obs_dim: 4 }, returns, 1);
        assert!(wrong.take(chunk(5, layout).as_bytes(), Source::Relay, 5, &mut batch).is_err());
        assert_eq!((wrong.bad, wrong.dropped_bad()), (BySource { shm: 0, relay: 1 }, 1));
        assert_eq!((intake.version_min, intake.version_max), (4, 4));
    }
}
