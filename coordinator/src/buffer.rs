//! Buffer B (ARCHITECTURE §7): the high-threat perturbed scenes, kept as (scene id, z, ξ_per,
//! Δξ, version), at most `capacity` of them, the lowest ξ_per evicted first; and its append-only
//! log `buffer.jsonl` (§9), from which the coordinator recovers B after a restart.
//!
//! Which scenes qualify (Δξ > 0, ξ_per in the top 25% of their update batch) is the caller's
//! rule; the buffer keeps the best `capacity` of what it is given. Entries are ranked by the key
//! (ξ_per, insertion seq): the smallest key leaves first, so the lowest ξ_per goes first and, among
//! equal ξ_per, the oldest. Entries live in a slab (uniform sampling in O(1)) indexed by their key
//! in a `BTreeMap` (insert and evict in O(log n)). Replaying the accepted inserts in order
//! rebuilds the same ranking; that is what [`SceneBuffer::recover`] does with the log.

use serde::{Deserialize, Serialize};
use std::cmp::Ordering;
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use tpsp_sim::Perturbation;

/// The log's file name inside the run directory.
pub const BUFFER_LOG_FILE: &str = "buffer.jsonl";
/// The log is compacted when it holds more than this many lines per unit of capacity.
pub const COMPACT_FACTOR: usize = 4;

/// One perturbed scene in B; fully named by (scene id, z), so it is tiny.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BufferEntry {
    /// Scene id in D (`file:<stem>` or `gen/<family>/<seed>`).
    pub scene_id: String,
    /// Index of the scene in D (the scene source's order).
    pub scene_index: u64,
    /// The perturbation z applied to the scene.
    pub z: Perturbation,
    /// ξ_per: the threat of the perturbed scene.
    pub xi_per: f32,
    /// Δξ = ξ_per − ξ_ori.
    pub dxi: f32,
    /// The policy version that measured ξ.
    pub version: u64,
}

/// An entry the buffer refuses.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum EntryError {
    #[error("scene_id: must not be empty")]
    EmptySceneId,
    #[error("xi_per of {scene_id}: must be finite, got {xi_per}")]
    NonFiniteXiPer { scene_id: String, xi_per: f32 },
    #[error("dxi of {scene_id}: must be finite, got {dxi}")]
    NonFiniteDxi { scene_id: String, dxi: f32 },
}

impl BufferEntry {
    pub fn validate(&self) -> Result<(), EntryError> {
        if self.scene_id.is_empty() {
            return Err(EntryError::EmptySceneId);
        }
        if !self.xi_per.is_finite() {
            return Err(EntryError::NonFiniteXiPer { scene_id: self.scene_id.clone(), xi_per: self.xi_per });
        }
        if !self.dxi.is_finite() {
            return Err(EntryError::NonFiniteDxi { scene_id: self.scene_id.clone(), dxi: self.dxi });
        }
        Ok(())
    }
}

/// What [`SceneBuffer::insert`] did with an entry.
#[derive(Clone, Debug, PartialEq)]
pub enum Inserted {
    /// Stored; there was room.
    Stored,
    /// Stored; the held entry was evicted to make room.
    Evicted(BufferEntry),
    /// Not stored: the buffer is full and every stored ξ_per is higher.
    Rejected(BufferEntry),
}

impl Inserted {
    pub fn is_stored(&self) -> bool {
        !matches!(self, Inserted::Rejected(_))
    }
    /// The entry that left the buffer or never entered it.
    pub fn returned(self) -> Option<BufferEntry> {
        match self {
            Inserted::Stored => None,
            Inserted::Evicted(e) | Inserted::Rejected(e) => Some(e),
        }
    }
}

/// Rank of an entry: (ξ_per, insertion seq), smallest evicted first. ξ_per is finite and −0 is
/// folded into +0, so `total_cmp` agrees with `==` on ξ.
#[derive(Clone, Copy, Debug)]
struct Key {
    xi_per: f32,
    seq: u64,
}

impl Key {
    fn new(xi_per: f32, seq: u64) -> Key {
        Key { xi_per: if xi_per == 0.0 { 0.0 } else { xi_per }, seq }
    }
}

impl Ord for Key {
    fn cmp(&self, other: &Key) -> Ordering {
        self.xi_per.total_cmp(&other.xi_per).then(self.seq.cmp(&other.seq))
    }
}
impl PartialOrd for Key {
    fn partial_cmp(&self, other: &Key) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl PartialEq for Key {
    fn eq(&self, other: &Key) -> bool {
        self.cmp(other) == Ordering::Equal
    }
}
impl Eq for Key {}

#[derive(Clone, Debug)]
struct Slot {
    key: Key,
    entry: BufferEntry,
}

/// Buffer B. Two buffers are equal when they have the same capacity and the same entries in
/// the same eviction order.
#[derive(Clone, Debug)]
pub struct SceneBuffer {
    capacity: usize,
    slab: Vec<Slot>,
    /// Key → index into `slab`.
    order: BTreeMap<Key, usize>,
    next_seq: u64,
}

impl PartialEq for SceneBuffer {
    fn eq(&self, other: &SceneBuffer) -> bool {
        self.capacity == other.capacity && self.iter_by_rank().eq(other.iter_by_rank())
    }
}

/// Counts of [`SceneBuffer::insert_batch`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BatchOutcome {
    /// The stored entries, in order: what goes to [`BufferLog::append_batch`].
    pub accepted: Vec<BufferEntry>,
    pub num_evicted: usize,
    pub num_rejected: usize,
    /// Entries refused as invalid, with their index in the batch.
    pub errors: Vec<(usize, EntryError)>,
}

impl SceneBuffer {
    pub fn new(capacity: usize) -> SceneBuffer {
        SceneBuffer { capacity, slab: Vec::with_capacity(capacity.min(1 << 16)), order: BTreeMap::new(), next_seq: 0 }
    }

    /// Insert `entry`. When full, the lowest ξ_per (the oldest among equals) is evicted; an entry
    /// whose ξ_per is below every stored one is rejected instead.
    pub fn insert(&mut self, entry: BufferEntry) -> Result<Inserted, EntryError> {
        entry.validate()?;
        let key = Key::new(entry.xi_per, self.next_seq);
        let mut evicted = None;
        if self.slab.len() >= self.capacity {
            match self.order.first_key_value() {
                Some((min, _)) if *min < key => evicted = self.evict_min(),
                _ => return Ok(Inserted::Rejected(entry)),
            }
        }
        self.next_seq += 1;
        self.order.insert(key, self.slab.len());
        self.slab.push(Slot { key, entry });
        Ok(evicted.map_or(Inserted::Stored, Inserted::Evicted))
    }

    /// Insert a batch in order, collecting the accepted entries for the log.
    pub fn insert_batch(&mut self, entries: impl IntoIterator<Item = BufferEntry>) -> BatchOutcome {
        let mut out = BatchOutcome::default();
        for (idx, entry) in entries.into_iter().enumerate() {
            let copy = entry.clone();
            match self.insert(entry) {
                Ok(Inserted::Stored) => out.accepted.push(copy),
                Ok(Inserted::Evicted(_)) => {
                    out.accepted.push(copy);
                    out.num_evicted += 1;
                }
                Ok(Inserted::Rejected(_)) => out.num_rejected += 1,
                Err(e) => out.errors.push((idx, e)),
            }
        }
        out
    }

    fn evict_min(&mut self) -> Option<BufferEntry> {
        let (_, idx) = self.order.pop_first()?;
        let slot = self.slab.swap_remove(idx);
        if let Some(moved) = self.slab.get(idx)
            && let Some(moved_idx) = self.order.get_mut(&moved.key)
        {
            *moved_idx = idx;
        }
        Some(slot.entry)
    }

    /// A uniformly drawn entry; `u` is a uniform u64 from the caller's rng.
    pub fn sample(&self, u: u64) -> Option<&BufferEntry> {
        let idx = ((u as u128 * self.slab.len() as u128) >> 64) as usize;
        self.slab.get(idx).map(|s| &s.entry)
    }

    pub fn len(&self) -> usize {
        self.slab.len()
    }
    pub fn is_empty(&self) -> bool {
        self.slab.is_empty()
    }
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    /// The entries in no particular order.
    pub fn iter(&self) -> impl Iterator<Item = &BufferEntry> {
        self.slab.iter().map(|s| &s.entry)
    }
    /// The entries in eviction order: lowest ξ_per first, the oldest first among equals.
    pub fn iter_by_rank(&self) -> impl Iterator<Item = &BufferEntry> {
        self.order.values().filter_map(|&idx| self.slab.get(idx)).map(|s| &s.entry)
    }
    /// The `n` entries of highest ξ_per, highest first (the newest first among equals).
    pub fn top(&self, n: usize) -> impl Iterator<Item = &BufferEntry> {
        self.order.values().rev().filter_map(|&idx| self.slab.get(idx)).map(|s| &s.entry).take(n)
    }
    /// The ξ_per that the next evicted entry has.
    pub fn min_xi_per(&self) -> Option<f32> {
        self.order.first_key_value().map(|(k, _)| k.xi_per)
    }
    /// Mean ξ_per over the stored entries.
    pub fn mean_xi_per(&self) -> Option<f32> {
        self.mean(|e| e.xi_per)
    }
    /// Mean Δξ over the stored entries.
    pub fn mean_dxi(&self) -> Option<f32> {
        self.mean(|e| e.dxi)
    }
    fn mean(&self, f: impl Fn(&BufferEntry) -> f32) -> Option<f32> {
        let sum: f64 = self.iter().map(|e| f(e) as f64).sum();
        (!self.is_empty()).then(|| (sum / self.len() as f64) as f32)
    }
}

/// A `buffer.jsonl` that cannot be read or written.
#[derive(Debug, thiserror::Error)]
pub enum BufferLogError {
    #[error("{}: {source}", .path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: batch entry {idx}: {source}", .path.display())]
    Entry { path: PathBuf, idx: usize, source: EntryError },
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> BufferLogError + '_ {
    move |source| BufferLogError::Io { path: path.to_path_buf(), source }
}

/// A line of the log that was skipped on recovery.
#[derive(Clone, Debug, PartialEq)]
pub struct InvalidLine {
    /// 1-based line number in the file.
    pub line_no: usize,
    pub reason: String,
}

/// What [`SceneBuffer::recover`] found in the log.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RecoverReport {
    /// Non-blank lines read.
    pub num_lines: usize,
    /// Lines replayed into the buffer (stored by the insert rule, maybe evicted later).
    pub num_replayed: usize,
    /// Lines rejected by the insert rule (only when the capacity shrank since they were logged).
    pub num_rejected: usize,
    /// Invalid lines skipped, the rest being recovered.
    pub invalid_lines: Vec<InvalidLine>,
    /// Line number of an unparsable last line without its newline (a write torn by a crash):
    /// skipped and truncated away.
    pub torn_tail: Option<usize>,
    /// Whether the log was rewritten with just the live entries.
    pub compacted: bool,
}

impl RecoverReport {
    /// Nothing was skipped.
    pub fn is_clean(&self) -> bool {
        self.invalid_lines.is_empty() && self.torn_tail.is_none()
    }
}

impl std::fmt::Display for RecoverReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} lines, {} replayed, {} rejected", self.num_lines, self.num_replayed, self.num_rejected)?;
        for l in &self.invalid_lines {
            write!(f, "; line {} skipped: {}", l.line_no, l.reason)?;
        }
        if let Some(line_no) = self.torn_tail {
            write!(f, "; torn last line {line_no} dropped")?;
        }
        if self.compacted {
            write!(f, "; compacted")?;
        }
        Ok(())
    }
}

impl SceneBuffer {
    /// Rebuild B from the log at `path` by replaying its lines through [`SceneBuffer::insert`];
    /// a missing file is an empty buffer. Compacts the log when it holds more than
    /// [`COMPACT_FACTOR`] × `capacity` lines.
    pub fn recover(path: &Path, capacity: usize) -> Result<(SceneBuffer, RecoverReport), BufferLogError> {
        let mut buffer = SceneBuffer::new(capacity);
        let mut report = RecoverReport::default();
        let file = match File::open(path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok((buffer, report)),
            Err(e) => return Err(io_err(path)(e)),
        };
        let mut reader = BufReader::new(file);
        let (mut line, mut line_no, mut offset, mut torn_offset) = (Vec::new(), 0, 0u64, None);
        loop {
            line.clear();
            let n = reader.read_until(b'\n', &mut line).map_err(io_err(path))?;
            if n == 0 {
                break;
            }
            line_no += 1;
            let text = line.trim_ascii();
            if !text.is_empty() {
                report.num_lines += 1;
                let replayed = serde_json::from_slice::<BufferEntry>(text)
                    .map_err(|e| e.to_string())
                    .and_then(|e| buffer.insert(e).map_err(|e| e.to_string()));
                match replayed {
                    Ok(inserted) if inserted.is_stored() => report.num_replayed += 1,
                    Ok(_) => report.num_rejected += 1,
                    Err(_) if line.last() != Some(&b'\n') => {
                        report.torn_tail = Some(line_no);
                        torn_offset = Some(offset);
                    }
                    Err(reason) => report.invalid_lines.push(InvalidLine { line_no, reason }),
                }
            }
            offset += n as u64;
        }
        if report.num_lines > COMPACT_FACTOR * capacity.max(1) {
            compact(path, &buffer)?;
            report.compacted = true;
        } else if let Some(len) = torn_offset {
            let f = OpenOptions::new().write(true).open(path).map_err(io_err(path))?;
            f.set_len(len).map_err(io_err(path))?;
        }
        Ok((buffer, report))
    }
}

/// Rewrite the log at `path` with just the live entries of `buffer`, in insertion order (which
/// keeps their eviction order on replay), through a temporary file and a rename.
pub fn compact(path: &Path, buffer: &SceneBuffer) -> Result<(), BufferLogError> {
    let mut live: Vec<&Slot> = buffer.slab.iter().collect();
    live.sort_by_key(|s| s.key.seq);
    let bytes = encode_lines(path, live.into_iter().map(|s| &s.entry))?;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let mut f = File::create(&tmp).map_err(io_err(&tmp))?;
    f.write_all(&bytes).and_then(|()| f.sync_all()).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))?;
    // Make the rename durable; best effort, not every platform can sync a directory.
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
        && let Ok(d) = File::open(dir)
    {
        let _ = d.sync_all();
    }
    Ok(())
}

/// One JSON line per entry, each validated first.
fn encode_lines<'a>(path: &Path, entries: impl Iterator<Item = &'a BufferEntry>) -> Result<Vec<u8>, BufferLogError> {
    let mut bytes = Vec::new();
    for (idx, e) in entries.enumerate() {
        e.validate().map_err(|source| BufferLogError::Entry { path: path.to_path_buf(), idx, source })?;
        serde_json::to_writer(&mut bytes, e).map_err(|e| io_err(path)(std::io::Error::other(e)))?;
        bytes.push(b'\n');
    }
    Ok(bytes)
}

/// The append-only `buffer.jsonl`: one JSON line per accepted insert.
#[derive(Debug)]
pub struct BufferLog {
    path: PathBuf,
    file: File,
    num_lines: usize,
}

impl BufferLog {
    /// Open (creating) the log at `path` for appending. A last line left without its newline
    /// gets one, so the next batch starts on a line of its own.
    pub fn open(path: &Path) -> Result<BufferLog, BufferLogError> {
        let mut file = OpenOptions::new().read(true).append(true).create(true).open(path).map_err(io_err(path))?;
        let (mut num_lines, mut last) = (0, b'\n');
        let mut reader = BufReader::new(&file);
        loop {
            let chunk = reader.fill_buf().map_err(io_err(path))?;
            let Some(&end) = chunk.last() else { break };
            num_lines += chunk.iter().filter(|&&b| b == b'\n').count();
            last = end;
            let n = chunk.len();
            reader.consume(n);
        }
        if last != b'\n' {
            file.write_all(b"\n").map_err(io_err(path))?;
            num_lines += 1;
        }
        Ok(BufferLog { path: path.to_path_buf(), file, num_lines })
    }

    /// Append one line per entry with a single write, then flush.
    pub fn append_batch(&mut self, entries: &[BufferEntry]) -> Result<(), BufferLogError> {
        if entries.is_empty() {
            return Ok(());
        }
        let bytes = encode_lines(&self.path, entries.iter())?;
        self.file.write_all(&bytes).and_then(|()| self.file.flush()).map_err(io_err(&self.path))?;
        self.num_lines += entries.len();
        Ok(())
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
    /// Lines in the file.
    pub fn num_lines(&self) -> usize {
        self.num_lines
    }
    /// Whether the file holds more than [`COMPACT_FACTOR`] × `capacity` lines.
    pub fn needs_compaction(&self, capacity: usize) -> bool {
        self.num_lines > COMPACT_FACTOR * capacity.max(1)
    }
    /// Rewrite the file with just the live entries of `buffer` and reopen it.
    pub fn compact(&mut self, buffer: &SceneBuffer) -> Result<(), BufferLogError> {
        compact(&self.path, buffer)?;
        *self = BufferLog::open(&self.path)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering as AtomicOrdering};
    use tpsp_sim::perturb::{EgoPerturbation, ObjectPerturbation};
    use tpsp_sim::rng::Rng;

    fn entry(id: &str, xi_per: f32) -> BufferEntry {
        let z = Perturbation::new(
            &[ObjectPerturbation { obj: 3, dv: 0.25, dt_s: -0.5 }],
            EgoPerturbation { ds_m: 1.5, dd_m: -0.25, dpsi_rad: 0.1, dv_mps: 2.0 },
        )
        .unwrap();
        BufferEntry { scene_id: id.into(), scene_index: 4, z, xi_per, dxi: xi_per / 2.0, version: 7 }
    }

    fn ids<'a>(it: impl Iterator<Item = &'a BufferEntry>) -> Vec<&'a str> {
        it.map(|e| e.scene_id.as_str()).collect()
    }

    /// A fresh log path under the system temp dir; the caller removes its folder.
    fn temp_log(name: &str) -> PathBuf {
        static NEXT: AtomicUsize = AtomicUsize::new(0);
        let n = NEXT.fetch_add(1, AtomicOrdering::Relaxed);
        let dir = std::env::temp_dir().join(format!("tpsp-buffer-{}-{n}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(BUFFER_LOG_FILE)
    }

    /// `num` inserts with ξ drawn from a few values (many ties) into `buffer`, logged per batch.
    fn fill(buffer: &mut SceneBuffer, log: &mut BufferLog, num: usize, seed: u64) {
        let mut rng = Rng::new(seed);
        let batch: Vec<_> =
            (0..num).map(|i| entry(&format!("gen/cut_in/{seed}-{i}"), rng.below(12) as f32 * 0.5)).collect();
        for chunk in batch.chunks(16) {
            let out = buffer.insert_batch(chunk.to_vec());
            assert!(out.errors.is_empty());
            log.append_batch(&out.accepted).unwrap();
        }
    }

    #[test]
    fn evicts_lowest_xi_first_and_oldest_among_ties() {
        let mut b = SceneBuffer::new(3);
        for (id, xi) in [("a", 2.0), ("b", 1.0), ("c", 1.0)] {
            assert_eq!(b.insert(entry(id, xi)).unwrap(), Inserted::Stored);
        }
        assert_eq!(ids(b.iter_by_rank()), ["b", "c", "a"]);
        assert_eq!(b.insert(entry("d", 3.0)).unwrap(), Inserted::Evicted(entry("b", 1.0)));
        // ξ equal to the lowest: the oldest of the equals ("c") goes, the newcomer stays.
        assert_eq!(b.insert(entry("e", 1.0)).unwrap(), Inserted::Evicted(entry("c", 1.0)));
        assert_eq!(b.insert(entry("f", 1.0)).unwrap().returned(), Some(entry("e", 1.0)));
        assert_eq!(ids(b.iter_by_rank()), ["f", "a", "d"]);
        assert_eq!(b.min_xi_per(), Some(1.0));
        assert_eq!(b.mean_xi_per(), Some(2.0));
        assert_eq!(b.mean_dxi(), Some(1.0));
        // −0 and +0 are the same ξ: ties, not an order.
        let mut z = SceneBuffer::new(1);
        z.insert(entry("p", 0.0)).unwrap();
        assert_eq!(z.insert(entry("m", -0.0)).unwrap(), Inserted::Evicted(entry("p", 0.0)));
    }

    #[test]
    fn full_buffer_rejects_an_entry_below_everything() {
        let mut b = SceneBuffer::new(2);
        b.insert(entry("a", 1.0)).unwrap();
        b.insert(entry("b", 2.0)).unwrap();
        let out = b.insert(entry("low", 0.5)).unwrap();
        assert!(!out.is_stored());
        assert_eq!(out, Inserted::Rejected(entry("low", 0.5)));
        assert_eq!(ids(b.iter_by_rank()), ["a", "b"]);
        let mut none = SceneBuffer::new(0);
        assert_eq!(none.insert(entry("x", 9.0)).unwrap(), Inserted::Rejected(entry("x", 9.0)));
        assert!(none.is_empty() && none.sample(0).is_none() && none.mean_xi_per().is_none());
    }

    #[test]
    fn non_finite_and_empty_ids_are_errors() {
        let mut b = SceneBuffer::new(4);
        for xi in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            assert!(matches!(b.insert(entry("s", xi)), Err(EntryError::NonFiniteXiPer { .. })));
        }
        let e = BufferEntry { dxi: f32::NAN, ..entry("s", 1.0) };
        assert!(matches!(b.insert(e.clone()), Err(EntryError::NonFiniteDxi { .. })));
        assert_eq!(b.insert(entry("", 1.0)), Err(EntryError::EmptySceneId));
        assert!(b.is_empty());
        let out = b.insert_batch([entry("ok", 1.0), e.clone()]);
        assert_eq!((out.accepted.len(), out.errors.len(), out.errors[0].0), (1, 1, 1));
        let path = temp_log("nonfinite");
        let mut log = BufferLog::open(&path).unwrap();
        let err = log.append_batch(&[entry("ok", 1.0), e]).unwrap_err();
        assert!(matches!(err, BufferLogError::Entry { idx: 1, .. }), "{err}");
        assert!(err.to_string().contains("dxi of s"), "{err}");
        assert_eq!(std::fs::read(&path).unwrap(), b"", "nothing of a bad batch is written");
        let _ = std::fs::remove_dir_all(path.parent().unwrap());
    }

    #[test]
    fn sample_covers_every_entry() {
        let num = 10usize;
        let mut b = SceneBuffer::new(num);
        for i in 0..num {
            b.insert(entry(&format!("s{i}"), i as f32)).unwrap();
        }
        // The midpoint of each of the n equal slices of u64 picks a different entry.
        let mut picked: Vec<&str> = (0..num)
            .map(|i| (((2 * i + 1) as u128) << 64) / (2 * num) as u128)
            .map(|u| b.sample(u as u64).unwrap().scene_id.as_str())
            .collect();
        picked.sort();
        picked.dedup();
        assert_eq!(picked.len(), num);
        assert!(b.sample(0).is_some() && b.sample(u64::MAX).is_some());
        let mut rng = Rng::new(3);
        let mut hits = vec![0usize; num];
        for _ in 0..10_000 {
            let e = b.sample(rng.next_u64()).unwrap();
            hits[e.scene_id[1..].parse::<usize>().unwrap()] += 1;
        }
        assert!(hits.iter().all(|&h| h > 800 && h < 1200), "{hits:?}");
    }

    #[test]
    fn recovery_equals_the_original_after_evictions() {
        let path = temp_log("recover");
        let (mut buffer, mut log) = (SceneBuffer::new(64), BufferLog::open(&path).unwrap());
        fill(&mut buffer, &mut log, 200, 1);
        assert_eq!(buffer.len(), 64);
        let (mut recovered, report) = SceneBuffer::recover(&path, 64).unwrap();
        assert_eq!(recovered, buffer);
        assert_eq!(ids(recovered.iter()), ids(buffer.iter()), "same slab, so the same samples");
        assert_eq!((report.num_lines, report.num_replayed), (log.num_lines(), log.num_lines()));
        assert!(report.is_clean() && !report.compacted, "{report}");
        // Both go on identically.
        let next = [entry("n1", 5.5), entry("n2", 0.0), entry("n3", 3.0)];
        assert_eq!(buffer.insert_batch(next.clone()), recovered.insert_batch(next));
        assert_eq!(recovered, buffer);
        assert_eq!(SceneBuffer::recover(&path.with_file_name("missing.jsonl"), 64).unwrap().0, SceneBuffer::new(64));
        let _ = std::fs::remove_dir_all(path.parent().unwrap());
    }

    #[test]
    fn a_long_log_is_compacted_on_recovery() {
        let path = temp_log("compact");
        let (mut buffer, mut log) = (SceneBuffer::new(16), BufferLog::open(&path).unwrap());
        fill(&mut buffer, &mut log, 1500, 2);
        assert!(log.needs_compaction(16));
        let (mut recovered, report) = SceneBuffer::recover(&path, 16).unwrap();
        assert!(report.compacted);
        assert_eq!(recovered, buffer);
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text.lines().count(), 16);
        let (again, report) = SceneBuffer::recover(&path, 16).unwrap();
        assert!(!report.compacted && report.num_lines == 16);
        assert_eq!(again, buffer);
        let next = [entry("n1", 5.5), entry("n2", 5.5), entry("n3", 0.0)];
        assert_eq!(buffer.insert_batch(next.clone()), recovered.insert_batch(next));
        assert_eq!(recovered, buffer);
        // Compaction through an open log reopens it on the new file.
        let mut log = BufferLog::open(&path).unwrap();
        fill(&mut buffer, &mut log, 100, 3);
        log.compact(&buffer).unwrap();
        fill(&mut buffer, &mut log, 10, 4);
        assert_eq!(log.num_lines(), std::fs::read_to_string(&path).unwrap().lines().count());
        assert_eq!(SceneBuffer::recover(&path, 16).unwrap().0, buffer);
        let _ = std::fs::remove_dir_all(path.parent().unwrap());
    }

    #[test]
    fn a_torn_last_line_is_skipped_reported_and_truncated() {
        let path = temp_log("torn");
        let (mut buffer, mut log) = (SceneBuffer::new(32), BufferLog::open(&path).unwrap());
        fill(&mut buffer, &mut log, 40, 5);
        let num_lines = log.num_lines();
        let line = serde_json::to_string(&entry("torn", 99.0)).unwrap();
        log.file.write_all(&line.as_bytes()[..line.len() / 2]).unwrap();
        drop(log);
        let (recovered, report) = SceneBuffer::recover(&path, 32).unwrap();
        assert_eq!(recovered, buffer);
        assert_eq!(report.torn_tail, Some(num_lines + 1));
        assert!(!report.is_clean() && report.to_string().contains("torn last line"), "{report}");
        assert!(report.invalid_lines.is_empty());
        let mut log = BufferLog::open(&path).unwrap();
        assert_eq!(log.num_lines(), num_lines, "the torn bytes were truncated away");
        fill(&mut buffer, &mut log, 20, 6);
        let (recovered, report) = SceneBuffer::recover(&path, 32).unwrap();
        assert_eq!((recovered == buffer, report.torn_tail, report.invalid_lines.len()), (true, None, 0));
        let _ = std::fs::remove_dir_all(path.parent().unwrap());
    }

    #[test]
    fn a_complete_last_line_without_newline_is_kept() {
        let path = temp_log("unterminated");
        let mut text = serde_json::to_string(&entry("a", 1.0)).unwrap();
        text.push('\n');
        text.push_str(&serde_json::to_string(&entry("b", 2.0)).unwrap());
        std::fs::write(&path, text).unwrap();
        let (mut buffer, report) = SceneBuffer::recover(&path, 8).unwrap();
        assert_eq!((ids(buffer.iter_by_rank()), report.torn_tail), (vec!["a", "b"], None));
        let mut log = BufferLog::open(&path).unwrap();
        assert_eq!(log.num_lines(), 2);
        let out = buffer.insert_batch([entry("c", 3.0)]);
        log.append_batch(&out.accepted).unwrap();
        let (recovered, report) = SceneBuffer::recover(&path, 8).unwrap();
        assert_eq!((recovered, report.num_replayed), (buffer, 3));
        let _ = std::fs::remove_dir_all(path.parent().unwrap());
    }

    #[test]
    fn a_corrupt_middle_line_is_reported_and_the_rest_recovered() {
        let path = temp_log("corrupt");
        let all: Vec<_> = (0..10).map(|i| entry(&format!("s{i}"), (i % 4) as f32)).collect();
        let mut lines: Vec<String> = all.iter().map(|e| serde_json::to_string(e).unwrap()).collect();
        lines[3] = r#"{"scene_id": "s3", "xi_per": "#.into();
        lines[6] = serde_json::to_string(&entry("", 1.0)).unwrap();
        std::fs::write(&path, lines.join("\n") + "\n\n").unwrap();
        let (recovered, report) = SceneBuffer::recover(&path, 6).unwrap();
        let mut expected = SceneBuffer::new(6);
        for (i, e) in all.into_iter().enumerate() {
            if i != 3 && i != 6 {
                expected.insert(e).unwrap();
            }
        }
        assert_eq!(recovered, expected);
        let bad: Vec<usize> = report.invalid_lines.iter().map(|l| l.line_no).collect();
        assert_eq!(bad, [4, 7]);
        assert!(report.invalid_lines[1].reason.contains("scene_id"), "{:?}", report.invalid_lines);
        assert_eq!((report.num_lines, report.num_replayed, report.torn_tail), (10, 8, None));
        assert!(!report.is_clean() && report.to_string().contains("line 4 skipped"), "{report}");
        let _ = std::fs::remove_dir_all(path.parent().unwrap());
    }
}
