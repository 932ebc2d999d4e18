//! The run directory `runs/<name>/` (ARCHITECTURE §9): the resolved `config.toml`,
//! `metrics.csv` (one row per policy version), `tb/` (the same rows as TensorBoard scalars),
//! `checkpoints/`, `logs/<role>-<id>.log`, `eval/`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use tpsp_proto::tensorboard::EventWriter;

/// Columns of `metrics.csv`, in order.
pub const METRICS_COLUMNS: &[&str] = &[
    "version",
    "env_steps",
    "km",
    "sps",
    "episodes",
    "return",
    "collision_rate",
    "off_road_rate",
    "goal_rate",
    "nc",
    "dac",
    "ttc",
    "ep",
    "elapsed_s",
    "xi_per",
    "xi_org",
    "delta_xi",
    "delta_xi_std",
    "lambda",
    "buffer_size",
    "p_buffer",
    "perturber_updates",
    "infeasible_fraction",
    "selected_vehicle",
    "selected_pedestrian",
    "selected_cyclist",
    "delta_xi_hist",
    "collision_at_fault",
    "collision_not_at_fault",
    "collision_vehicle",
    "collision_vru",
    "collision_rear_ended",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clipfrac",
    "explained_variance",
    "grad_norm",
    "lr",
    "dropped_stale",
    "dropped_bad",
    "learner_samples_per_s",
    "goal_rate_original",
    "schedule_progress",
    "perturbed_share",
];

/// The TensorBoard tag of a `metrics.csv` column: `ppo/…` for the learner's diagnostics,
/// `perturber/…` for ξ, Δξ, λ and B, `collision/…` for the collision split, `train/…` for the
/// rest; `None` for the step (`env_steps`), the version and the Δξ histogram (written as a
/// TensorBoard histogram, `perturber/delta_xi_hist`).
pub fn metrics_tag(column: &str) -> Option<String> {
    let group = match column {
        "version" | "env_steps" | "delta_xi_hist" => return None,
        "policy_loss"
        | "value_loss"
        | "entropy"
        | "approx_kl"
        | "clipfrac"
        | "explained_variance"
        | "grad_norm"
        | "lr"
        | "dropped_stale"
        | "dropped_bad"
        | "learner_samples_per_s" => "ppo",
        c if c.starts_with("xi_") || c.starts_with("delta_xi") || c.starts_with("selected_") => "perturber",
        "lambda"
        | "buffer_size"
        | "p_buffer"
        | "perturber_updates"
        | "infeasible_fraction"
        | "schedule_progress"
        | "perturbed_share" => "perturber",
        c if c.starts_with("collision_") && c != "collision_rate" => "collision",
        _ => "train",
    };
    Some(format!("{group}/{column}"))
}

/// Bins of the Δξ histogram column over [−1, 1].
pub const DXI_HIST_RANGE: (f64, f64) = (-1.0, 1.0);

/// One `metrics.csv` row.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MetricsRow {
    pub version: u64,
    pub env_steps: u64,
    pub km: f64,
    pub sps: f64,
    pub episodes: u64,
    pub mean_return: f64,
    pub collision_rate: f64,
    pub off_road_rate: f64,
    pub goal_rate: f64,
    pub nc: f64,
    pub dac: f64,
    pub ttc: f64,
    pub ep: f64,
    pub elapsed_s: f64,
    /// The perturber's figures over the reports since the previous row; `None` in a run
    /// without a perturber, or when no paired report arrived.
    pub perturber: Option<PerturberRow>,
    /// |B| and p_B (0 without a perturber).
    pub buffer_size: u64,
    pub p_buffer: f64,
    /// Collision split, as rates over the episodes: at fault (NC's rule) and not, with a
    /// vehicle, with a pedestrian or cyclist, and hit from behind or while stopped.
    pub collision_at_fault: f64,
    pub collision_vehicle: f64,
    pub collision_vru: f64,
    pub collision_rear_ended: f64,
    /// The goal rate over the version's unperturbed episodes (scenes of D as drawn; `None`
    /// when there were none).
    pub goal_rate_original: Option<f64>,
    /// Where the λ and p_B schedules stand, in [0, 1] (env steps over the budget, or the
    /// schedule gate's clock; coordinator/src/gate.rs).
    pub schedule_progress: f64,
    /// The share of the version's training episodes that ran perturbed (by G_φ now, or from
    /// B); 1 − the share behind `goal_rate_original`.
    pub perturbed_share: f64,
    /// The PPO update that trained on this version's samples (`None` before the first, or
    /// when the learner is frozen).
    pub ppo: Option<tpsp_proto::v1::PpoStats>,
}

/// The perturber's part of a `metrics.csv` row.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PerturberRow {
    /// Paired reports behind the means; 0 leaves the ξ / Δξ / infeasible columns empty.
    pub reports: u64,
    pub xi_per: f64,
    pub xi_org: f64,
    pub delta_xi: f64,
    pub delta_xi_std: f64,
    pub lambda: f64,
    pub updates: u64,
    pub infeasible_fraction: f64,
    /// Objects selected so far, by type: vehicle, pedestrian, cyclist.
    pub selected_types: [u64; 3],
    /// Δξ histogram over [-1, 1] of the reports since the previous row (written `a;b;…`).
    pub delta_xi_hist: Vec<u64>,
}

impl MetricsRow {
    fn csv(&self) -> String {
        // Rates over zero episodes are unknown, not zero: leave them empty.
        let rate = |v: f64| if self.episodes == 0 { String::new() } else { format!("{v:.6}") };
        format!(
            "{},{},{:.4},{:.1},{},{},{},{},{},{},{},{},{},{:.2},{},{},{},{},{},{},{},{},{:.6},{}\n",
            self.version,
            self.env_steps,
            self.km,
            self.sps,
            self.episodes,
            rate(self.mean_return),
            rate(self.collision_rate),
            rate(self.off_road_rate),
            rate(self.goal_rate),
            rate(self.nc),
            rate(self.dac),
            rate(self.ttc),
            rate(self.ep),
            self.elapsed_s,
            self.perturber_csv(),
            rate(self.collision_at_fault),
            rate(self.collision_rate - self.collision_at_fault),
            rate(self.collision_vehicle),
            rate(self.collision_vru),
            rate(self.collision_rear_ended),
            self.ppo_csv(),
            self.goal_rate_original.map_or(String::new(), |g| format!("{g:.6}")),
            self.schedule_progress,
            rate(self.perturbed_share)
        )
    }

    fn ppo_csv(&self) -> String {
        match &self.ppo {
            None => ",,,,,,,,,,".to_string(),
            Some(p) => format!(
                "{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:e},{},{},{:.1}",
                p.policy_loss,
                p.value_loss,
                p.entropy,
                p.approx_kl,
                p.clipfrac,
                p.explained_variance,
                p.grad_norm,
                p.lr,
                p.dropped_stale,
                p.dropped_bad,
                p.samples_per_s
            ),
        }
    }

    fn perturber_csv(&self) -> String {
        // Means over zero reports are unknown, not zero.
        let mean = |p: &PerturberRow, v: f64| if p.reports == 0 { String::new() } else { format!("{v:.6}") };
        match &self.perturber {
            None => format!(",,,,,{},{:.4},,,,,,", self.buffer_size, self.p_buffer),
            Some(p) => format!(
                "{},{},{},{},{:.4},{},{:.4},{},{},{},{},{},{}",
                mean(p, p.xi_per),
                mean(p, p.xi_org),
                mean(p, p.delta_xi),
                mean(p, p.delta_xi_std),
                p.lambda,
                self.buffer_size,
                self.p_buffer,
                p.updates,
                mean(p, p.infeasible_fraction),
                p.selected_types[0],
                p.selected_types[1],
                p.selected_types[2],
                p.delta_xi_hist.iter().map(|c| c.to_string()).collect::<Vec<_>>().join(";")
            ),
        }
    }
}

/// An open run directory.
#[derive(Debug, Clone)]
pub struct RunDir {
    pub root: PathBuf,
    /// `tb/`'s event file for the metrics rows (`None` when it could not be created; the run
    /// goes on without it, with a warning).
    tb: Option<Arc<Mutex<EventWriter>>>,
}

/// Where a run's `metrics.csv` stopped ([`RunDir::resume_point`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ResumePoint {
    /// The last version with a row.
    pub version: u64,
    pub env_steps: u64,
    pub km: f64,
    /// Episodes over every row.
    pub episodes: u64,
    pub elapsed_s: f64,
    /// The last row's `schedule_progress` (`None` in a run from before that column).
    pub schedule_progress: Option<f64>,
}

impl RunDir {
    /// Create (or reopen, with `resume`) `root` and its sub-folders.
    pub fn create(root: &Path, config_toml: &str, resume: bool) -> std::io::Result<RunDir> {
        if root.join("metrics.csv").exists() && !resume {
            return Err(std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                format!(
                    "{} already holds a run; pass --resume {} to continue it, or choose another --run-dir",
                    root.display(),
                    root.display()
                ),
            ));
        }
        for sub in ["checkpoints", "logs", "eval"] {
            std::fs::create_dir_all(root.join(sub))?;
        }
        std::fs::write(root.join("config.toml"), config_toml)?;
        let metrics = root.join("metrics.csv");
        if !metrics.exists() {
            std::fs::write(&metrics, format!("{}\n", METRICS_COLUMNS.join(",")))?;
        }
        let tb = match EventWriter::create(&root.join("tb"), "coordinator") {
            Ok(w) => Some(Arc::new(Mutex::new(w))),
            Err(e) => {
                tracing::warn!("no TensorBoard events for this run: cannot create {}/tb: {e}", root.display());
                None
            }
        };
        Ok(RunDir { root: root.to_path_buf(), tb })
    }

    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }

    pub fn log_path(&self, role: &str, id: u32) -> PathBuf {
        self.root.join("logs").join(format!("{role}-{id}.log"))
    }

    /// Append one row to `metrics.csv`, and the same row's scalars (parsed from the CSV text)
    /// and Δξ histogram to `tb/` at step = env steps. A TensorBoard write error is logged, not
    /// returned: the CSV is the record.
    pub fn append_metrics(&self, row: &MetricsRow) -> std::io::Result<()> {
        let line = row.csv();
        let mut f = std::fs::OpenOptions::new().append(true).open(self.root.join("metrics.csv"))?;
        f.write_all(line.as_bytes())?;
        if let Some(tb) = &self.tb {
            let mut w = tb.lock().unwrap_or_else(|p| p.into_inner());
            let step = row.env_steps.min(i64::MAX as u64) as i64;
            let hist = row.perturber.as_ref().map(|p| p.delta_xi_hist.as_slice()).unwrap_or(&[]);
            let res = w
                .csv_row(METRICS_COLUMNS, &line, "env_steps", metrics_tag)
                .and_then(|_| w.histogram(step, "perturber/delta_xi_hist", DXI_HIST_RANGE.0, DXI_HIST_RANGE.1, hist));
            if let Err(e) = res {
                tracing::warn!("TensorBoard event write to {} failed: {e}", w.path().display());
            }
        }
        Ok(())
    }

    /// Where a resumed run's `metrics.csv` stopped, after cutting a torn last line (a
    /// coordinator killed mid-append): the counters the resumed coordinator continues.
    pub fn resume_point(&self) -> std::io::Result<ResumePoint> {
        let path = self.root.join("metrics.csv");
        let torn = tpsp_proto::lifetime::drop_torn_tail(&path)?;
        if torn > 0 {
            tracing::warn!("{}: dropped a torn last line ({torn} bytes)", path.display());
        }
        let rows = Self::read_metrics(&path)?;
        let col = |name: &str| METRICS_COLUMNS.iter().position(|c| *c == name);
        let get = |row: &[Option<f64>], name: &str| col(name).and_then(|i| row.get(i).copied().flatten());
        let Some(last) = rows.iter().rev().find(|r| get(r, "version").is_some()) else {
            return Ok(ResumePoint::default());
        };
        Ok(ResumePoint {
            version: get(last, "version").unwrap_or(0.0) as u64,
            env_steps: get(last, "env_steps").unwrap_or(0.0) as u64,
            km: get(last, "km").unwrap_or(0.0),
            episodes: rows.iter().filter_map(|r| get(r, "episodes")).sum::<f64>() as u64,
            elapsed_s: get(last, "elapsed_s").unwrap_or(0.0),
            schedule_progress: get(last, "schedule_progress"),
        })
    }

    /// Read `metrics.csv` back (for plots and resume): one `Vec<Option<f64>>` per row, in
    /// [`METRICS_COLUMNS`] order.
    pub fn read_metrics(path: &Path) -> std::io::Result<Vec<Vec<Option<f64>>>> {
        let text = std::fs::read_to_string(path)?;
        Ok(text
            .lines()
            .skip(1)
            .filter(|l| !l.trim().is_empty())
            .map(|l| l.split(',').map(|c| c.trim().parse::<f64>().ok()).collect())
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_rows_append_and_read_back() {
        let dir = std::env::temp_dir().join(format!("tpsp-rundir-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let rd = RunDir::create(&dir, "x = 1\n", false).unwrap();
        rd.append_metrics(&MetricsRow { version: 1, env_steps: 100, episodes: 0, ..Default::default() }).unwrap();
        rd.append_metrics(&MetricsRow {
            version: 2,
            env_steps: 200,
            episodes: 4,
            goal_rate: 0.5,
            ..Default::default()
        })
        .unwrap();
        let rows = RunDir::read_metrics(&dir.join("metrics.csv")).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0][8], None, "no episodes: the goal rate is unknown, not 0");
        assert_eq!(rows[1][8], Some(0.5));
        assert!(RunDir::create(&dir, "", false).is_err(), "an existing run is not overwritten");
        assert!(RunDir::create(&dir, "", true).is_ok());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
