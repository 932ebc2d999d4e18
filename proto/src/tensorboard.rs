//! TensorBoard event files: `RUN_DIR/tb/events.out.tfevents.<secs>.<host>.<role>`.
//!
//! The record format is TensorFlow's TFRecord, written by hand: per record a little-endian
//! u64 length, the masked CRC-32C of those 8 bytes, the data, the masked CRC-32C of the data
//! (mask: `((crc >> 15) | (crc << 17)) + 0xa282_ead8`). Each record is one `tensorflow.Event`
//! protobuf: the first carries `file_version = "brain.Event:2"`, the others a `Summary` of
//! scalars (`simple_value`) or a histogram (`HistogramProto`) at a step. The messages are
//! declared here with prost's derives, field numbers as in TensorFlow's `event.proto` and
//! `summary.proto`; only the fields written are declared.
//!
//! [`EventWriter::csv_row`] turns one CSV row into scalars by parsing the row's own text, so
//! what TensorBoard shows is exactly what the CSV holds (to f32). Several writers (the
//! coordinator's `metrics.csv`, the perturber's `perturber.csv`) write their own files into the
//! same `tb/` folder; TensorBoard merges them.

use std::io::Write;
use std::path::{Path, PathBuf};

const FILE_VERSION: &str = "brain.Event:2";
const CRC32C: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);

#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(oneof = "What", tags = "3, 5")]
    what: Option<What>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum What {
    #[prost(string, tag = "3")]
    FileVersion(String),
    #[prost(message, tag = "5")]
    Summary(Summary),
}

#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(oneof = "ValueKind", tags = "2, 5")]
    value: Option<ValueKind>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum ValueKind {
    #[prost(float, tag = "2")]
    SimpleValue(f32),
    #[prost(message, tag = "5")]
    Histo(HistogramProto),
}

#[derive(Clone, PartialEq, prost::Message)]
struct HistogramProto {
    #[prost(double, tag = "1")]
    min: f64,
    #[prost(double, tag = "2")]
    max: f64,
    #[prost(double, tag = "3")]
    num: f64,
    #[prost(double, tag = "4")]
    sum: f64,
    #[prost(double, tag = "5")]
    sum_squares: f64,
    #[prost(double, repeated, tag = "6")]
    bucket_limit: Vec<f64>,
    #[prost(double, repeated, tag = "7")]
    bucket: Vec<f64>,
}

/// TFRecord's masked CRC-32C.
pub fn masked_crc32c(bytes: &[u8]) -> u32 {
    let c = CRC32C.checksum(bytes);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// Frame `data` as one TFRecord.
pub fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

fn now_s() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// One event file, appended record by record and flushed after each.
#[derive(Debug)]
pub struct EventWriter {
    path: PathBuf,
    file: std::fs::File,
}

impl EventWriter {
    /// Create `dir` (if needed) and a new event file in it, named
    /// `events.out.tfevents.<unix secs>.<host>.<role>`, holding the file-version record.
    pub fn create(dir: &Path, role: &str) -> std::io::Result<EventWriter> {
        std::fs::create_dir_all(dir)?;
        let host = std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_string()).unwrap_or_default();
        let host = if host.is_empty() { "localhost".to_string() } else { host };
        let secs = now_s() as u64;
        let mut n = 0;
        let path = loop {
            let p = dir.join(if n == 0 {
                format!("events.out.tfevents.{secs}.{host}.{role}")
            } else {
                format!("events.out.tfevents.{secs}.{host}.{role}.{n}")
            });
            if !p.exists() {
                break p;
            }
            n += 1;
        };
        let file = std::fs::OpenOptions::new().create_new(true).append(true).open(&path)?;
        let mut w = EventWriter { path, file };
        w.write(&Event { wall_time: now_s(), step: 0, what: Some(What::FileVersion(FILE_VERSION.into())) })?;
        Ok(w)
    }

    /// The file written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, ev: &Event) -> std::io::Result<()> {
        self.file.write_all(&record(&prost::Message::encode_to_vec(ev)))?;
        self.file.flush()
    }

    /// Scalars `(tag, value)` at `step`, in one event. Non-finite values are left out.
    pub fn scalars(&mut self, step: i64, values: &[(String, f32)]) -> std::io::Result<()> {
        let value: Vec<SummaryValue> = values
            .iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(t, v)| SummaryValue { tag: t.clone(), value: Some(ValueKind::SimpleValue(*v)) })
            .collect();
        if value.is_empty() {
            return Ok(());
        }
        self.write(&Event { wall_time: now_s(), step, what: Some(What::Summary(Summary { value })) })
    }

    /// A histogram of `counts` over equal bins of [lo, hi] at `step`. min, max, sum and the sum
    /// of squares are taken from the centres of the non-empty bins (only the counts are known).
    /// Nothing is written when every count is 0.
    pub fn histogram(&mut self, step: i64, tag: &str, lo: f64, hi: f64, counts: &[u64]) -> std::io::Result<()> {
        let num: u64 = counts.iter().sum();
        if num == 0 || counts.is_empty() || hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) {
            return Ok(());
        }
        let width = (hi - lo) / counts.len() as f64;
        let centre = |i: usize| lo + (i as f64 + 0.5) * width;
        let nonempty = || counts.iter().enumerate().filter(|(_, c)| **c > 0);
        let (first, last) = (nonempty().next().map_or(0, |x| x.0), nonempty().next_back().map_or(0, |x| x.0));
        let h = HistogramProto {
            min: lo + first as f64 * width,
            max: lo + (last + 1) as f64 * width,
            num: num as f64,
            sum: nonempty().map(|(i, &c)| c as f64 * centre(i)).sum(),
            sum_squares: nonempty().map(|(i, &c)| c as f64 * centre(i) * centre(i)).sum(),
            bucket_limit: (0..counts.len()).map(|i| lo + (i + 1) as f64 * width).collect(),
            bucket: counts.iter().map(|&c| c as f64).collect(),
        };
        let value = vec![SummaryValue { tag: tag.into(), value: Some(ValueKind::Histo(h)) }];
        self.write(&Event { wall_time: now_s(), step, what: Some(What::Summary(Summary { value })) })
    }

    /// The scalars of one CSV `line` under `header`: every cell that parses as a finite number,
    /// tagged `tag_of(column)` (`None` skips the column), at the step in column `step_column`.
    /// Returns the step, or `None` (nothing written) when the step cell is not an integer.
    pub fn csv_row(
        &mut self,
        header: &[&str],
        line: &str,
        step_column: &str,
        tag_of: impl Fn(&str) -> Option<String>,
    ) -> std::io::Result<Option<i64>> {
        let cells: Vec<&str> = line.trim_end().split(',').collect();
        let Some(step) = header
            .iter()
            .position(|h| *h == step_column)
            .and_then(|i| cells.get(i))
            .and_then(|c| c.trim().parse::<i64>().ok())
        else {
            return Ok(None);
        };
        let values: Vec<(String, f32)> = header
            .iter()
            .zip(&cells)
            .filter_map(|(h, c)| Some((tag_of(h)?, c.trim().parse::<f64>().ok()? as f32)))
            .collect();
        self.scalars(step, &values)?;
        Ok(Some(step))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_and_record_framing_golden() {
        // CRC-32C check value of "123456789" (RFC 3720): 0xE3069283.
        assert_eq!(CRC32C.checksum(b"123456789"), 0xE306_9283);
        assert_eq!(masked_crc32c(b"123456789"), 0xE306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8));
        let r = record(b"abc");
        assert_eq!(r.len(), 8 + 4 + 3 + 4);
        assert_eq!(&r[..8], &3u64.to_le_bytes());
        assert_eq!(&r[12..15], b"abc");
        assert_eq!(&r[15..], &masked_crc32c(b"abc").to_le_bytes());
    }

    /// Read the records back with the framing checked, and decode the events.
    fn read_events(path: &Path) -> Vec<Event> {
        let bytes = std::fs::read(path).unwrap();
        let mut out = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len_b = &bytes[at..at + 8];
            let len = u64::from_le_bytes(len_b.try_into().unwrap()) as usize;
            assert_eq!(u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()), masked_crc32c(len_b));
            let data = &bytes[at + 12..at + 12 + len];
            let crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(crc, masked_crc32c(data));
            out.push(<Event as prost::Message>::decode(data).unwrap());
            at += 16 + len;
        }
        out
    }

    #[test]
    fn csv_rows_become_scalars_and_histograms_round_trip() {
        let dir = std::env::temp_dir().join(format!("tpsp-tb-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut w = EventWriter::create(&dir, "test").unwrap();
        let header = ["version", "env_steps", "return", "note", "goal_rate"];
        let tag = |h: &str| (h != "version" && h != "env_steps").then(|| format!("train/{h}"));
        assert_eq!(w.csv_row(&header, "3,4096,-1.25,,0.5\n", "env_steps", tag).unwrap(), Some(4096));
        assert_eq!(w.csv_row(&header, "4,,1,2,3", "env_steps", tag).unwrap(), None);
        w.histogram(4096, "perturber/delta_xi", -1.0, 1.0, &[0, 2, 0, 1]).unwrap();
        w.histogram(4096, "perturber/delta_xi", -1.0, 1.0, &[0, 0]).unwrap();
        let evs = read_events(w.path());
        assert_eq!(evs.len(), 3, "{evs:?}");
        assert_eq!(evs[0].what, Some(What::FileVersion("brain.Event:2".into())));
        assert_eq!(evs[1].step, 4096);
        let Some(What::Summary(s)) = &evs[1].what else { panic!("{:?}", evs[1]) };
        let got: Vec<(String, Option<ValueKind>)> = s.value.iter().map(|v| (v.tag.clone(), v.value.clone())).collect();
        assert_eq!(
            got,
            vec![
                ("train/return".into(), Some(ValueKind::SimpleValue(-1.25))),
                ("train/goal_rate".into(), Some(ValueKind::SimpleValue(0.5)))
            ]
        );
        let Some(What::Summary(s)) = &evs[2].what else { panic!("{:?}", evs[2]) };
        let Some(ValueKind::Histo(h)) = &s.value[0].value else { panic!("{s:?}") };
        // Bins of width 0.5: counts 2 at centre −0.25 and 1 at 0.75.
        assert_eq!((h.min, h.max, h.num), (-0.5, 1.0, 3.0));
        assert!(
            (h.sum - (2.0 * -0.25 + 0.75)).abs() < 1e-12 && (h.sum_squares - (2.0 * 0.0625 + 0.5625)).abs() < 1e-12
        );
        assert_eq!(h.bucket_limit, vec![-0.5, 0.0, 0.5, 1.0]);
        assert_eq!(h.bucket, vec![0.0, 2.0, 0.0, 1.0]);
        // A second writer in the same second gets its own file.
        let w2 = EventWriter::create(&dir, "test").unwrap();
        assert_ne!(w2.path(), w.path());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
