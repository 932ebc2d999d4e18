//! `coordinator plot RUN_DIR`: learning curves from `metrics.csv` as PNG line charts, one
//! file per metric (`plots/<metric>.png`), x = env steps. tiny-skia draws no text, so each
//! chart's axis ranges are printed and written beside it (`plots/ranges.txt`).

use crate::rundir::{METRICS_COLUMNS, RunDir};
use std::path::{Path, PathBuf};
use tiny_skia::{Color, Paint, PathBuilder, Pixmap, Stroke, Transform};

/// Metrics drawn, by column name.
pub const PLOTTED: &[&str] = &[
    "return",
    "goal_rate",
    "collision_rate",
    "off_road_rate",
    "nc",
    "dac",
    "ttc",
    "ep",
    "sps",
    "xi_per",
    "delta_xi",
    "lambda",
    "buffer_size",
    "p_buffer",
];

/// `perturber.csv` columns drawn (as `perturber_<column>.png`), by G_φ batch.
pub const PERTURBER_PLOTTED: &[&str] = &["dxi_mean", "xi_per_mean", "xi_org_mean", "entropy", "loss"];

fn col(name: &str) -> Option<usize> {
    METRICS_COLUMNS.iter().position(|c| *c == name)
}

/// Draw every plotted metric; returns the files written and a line of ranges per metric.
pub fn plot(run_dir: &Path) -> anyhow::Result<(Vec<PathBuf>, Vec<String>)> {
    let rows = RunDir::read_metrics(&run_dir.join("metrics.csv"))?;
    anyhow::ensure!(!rows.is_empty(), "{}: metrics.csv has no rows yet", run_dir.display());
    let out_dir = run_dir.join("plots");
    std::fs::create_dir_all(&out_dir)?;
    let xi = col("env_steps").unwrap_or(1);
    let mut files = Vec::new();
    let mut ranges = Vec::new();
    for name in PLOTTED {
        let Some(yi) = col(name) else { continue };
        let pts: Vec<(f64, f64)> =
            rows.iter().filter_map(|r| Some((r.get(xi).copied().flatten()?, r.get(yi).copied().flatten()?))).collect();
        if pts.is_empty() {
            continue;
        }
        let (file, range) = chart(&pts, name, "env_steps", &out_dir)?;
        ranges.push(range);
        files.push(file);
    }
    // The perturber's batches (perturber.csv), x = batch number.
    let pcsv = run_dir.join("perturber.csv");
    if let Ok(text) = std::fs::read_to_string(&pcsv) {
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
        let rows: Vec<Vec<Option<f64>>> = lines
            .filter(|l| !l.trim().is_empty())
            .map(|l| l.split(',').map(|c| c.trim().parse().ok()).collect())
            .collect();
        let at = |n: &str| header.iter().position(|h| *h == n);
        for name in PERTURBER_PLOTTED {
            let (Some(xi), Some(yi)) = (at("batch"), at(name)) else { continue };
            let pts: Vec<(f64, f64)> = rows
                .iter()
                .filter_map(|r| Some((r.get(xi).copied().flatten()?, r.get(yi).copied().flatten()?)))
                .collect();
            if pts.is_empty() {
                continue;
            }
            let (file, range) = chart(&pts, &format!("perturber_{name}"), "batch", &out_dir)?;
            ranges.push(range);
            files.push(file);
        }
    }
    std::fs::write(out_dir.join("ranges.txt"), ranges.join("\n") + "\n")?;
    Ok((files, ranges))
}

/// One line chart of `pts` to `out_dir/<name>.png`; returns the file and its ranges line.
fn chart(pts: &[(f64, f64)], name: &str, x_name: &str, out_dir: &Path) -> anyhow::Result<(PathBuf, String)> {
    let (x0, x1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (mut y0, mut y1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
    if (y1 - y0).abs() < 1e-12 {
        y0 -= 0.5;
        y1 += 0.5;
    }
    let (w, h, m) = (640.0f32, 360.0f32, 30.0f32);
    let mut pm = Pixmap::new(w as u32, h as u32).ok_or_else(|| anyhow::anyhow!("cannot allocate a pixmap"))?;
    pm.fill(Color::from_rgba8(250, 250, 250, 255));
    let mut paint = Paint { anti_alias: true, ..Default::default() };
    // Axes.
    paint.set_color_rgba8(120, 120, 120, 255);
    let mut pb = PathBuilder::new();
    pb.move_to(m, m);
    pb.line_to(m, h - m);
    pb.line_to(w - m, h - m);
    if let Some(p) = pb.finish() {
        pm.stroke_path(&p, &paint, &Stroke { width: 1.0, ..Default::default() }, Transform::identity(), None);
    }
    let sx = |x: f64| m + ((x - x0) / (x1 - x0).max(1e-12)) as f32 * (w - 2.0 * m);
    let sy = |y: f64| h - m - ((y - y0) / (y1 - y0)) as f32 * (h - 2.0 * m);
    paint.set_color_rgba8(30, 90, 200, 255);
    let mut pb = PathBuilder::new();
    for (i, &(x, y)) in pts.iter().enumerate() {
        if i == 0 {
            pb.move_to(sx(x), sy(y));
        } else {
            pb.line_to(sx(x), sy(y));
        }
    }
    if pts.len() == 1 {
        pb.line_to(sx(pts[0].0) + 1.0, sy(pts[0].1));
    }
    if let Some(p) = pb.finish() {
        pm.stroke_path(&p, &paint, &Stroke { width: 2.0, ..Default::default() }, Transform::identity(), None);
    }
    let file = out_dir.join(format!("{name}.png"));
    pm.save_png(&file).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
    let range = format!(
        "{name}: x = {x_name} {x0:.0}..{x1:.0}, y {y0:.4}..{y1:.4} ({} points) -> {}",
        pts.len(),
        file.display()
    );
    Ok((file, range))
}
