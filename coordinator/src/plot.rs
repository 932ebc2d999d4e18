//! `coordinator plot RUN_DIR`: learning curves from `metrics.csv` as PNG line charts, one
//! file per metric (`plots/<metric>.png`), x = env steps. tiny-skia draws no text, so the
//! title and the axis ranges are drawn with a small built-in 5×7 bitmap font, and also written
//! beside the charts (`plots/ranges.txt`).

use crate::rundir::{METRICS_COLUMNS, RunDir};
use std::path::{Path, PathBuf};
use tiny_skia::{Color, Paint, PathBuilder, Pixmap, Stroke, Transform};

/// Metrics drawn, by column name.
pub const PLOTTED: &[&str] = &[
    "return",
    "goal_rate",
    "collision_rate",
    "collision_at_fault",
    "collision_rear_ended",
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
    "entropy",
    "value_loss",
    "approx_kl",
    "explained_variance",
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
    let (w, h) = (640.0f32, 360.0f32);
    // Margins: left room for the y labels, top for the title, bottom for the x labels.
    let (ml, mr, mt, mb) = (84.0f32, 20.0f32, 34.0f32, 36.0f32);
    let mut pm = Pixmap::new(w as u32, h as u32).ok_or_else(|| anyhow::anyhow!("cannot allocate a pixmap"))?;
    pm.fill(Color::from_rgba8(250, 250, 250, 255));
    let mut paint = Paint { anti_alias: true, ..Default::default() };
    // Axes.
    paint.set_color_rgba8(120, 120, 120, 255);
    let mut pb = PathBuilder::new();
    pb.move_to(ml, mt);
    pb.line_to(ml, h - mb);
    pb.line_to(w - mr, h - mb);
    if let Some(p) = pb.finish() {
        pm.stroke_path(&p, &paint, &Stroke { width: 1.0, ..Default::default() }, Transform::identity(), None);
    }
    // Title and axis labels.
    paint.set_color_rgba8(40, 40, 40, 255);
    draw_text(&mut pm, &paint, ml, 8.0, name);
    let (top, bottom) = (fmt_num(y1), fmt_num(y0));
    draw_text(&mut pm, &paint, ml - 6.0 - text_width(&top), mt, &top);
    draw_text(&mut pm, &paint, ml - 6.0 - text_width(&bottom), h - mb - GLYPH_H as f32 * PX, &bottom);
    draw_text(&mut pm, &paint, ml, h - mb + 8.0, &fmt_num(x0));
    let right = fmt_num(x1);
    draw_text(&mut pm, &paint, w - mr - text_width(&right), h - mb + 8.0, &right);
    draw_text(&mut pm, &paint, 0.5 * (w - text_width(x_name)), h - mb + 8.0, x_name);
    let sx = |x: f64| ml + ((x - x0) / (x1 - x0).max(1e-12)) as f32 * (w - ml - mr);
    let sy = |y: f64| h - mb - ((y - y0) / (y1 - y0)) as f32 * (h - mt - mb);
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

/// A compact label for an axis end: 3.04M, 41k, 123, 0.192, -36.2.
fn fmt_num(v: f64) -> String {
    let a = v.abs();
    if a >= 1e6 {
        format!("{:.2}M", v / 1e6)
    } else if a >= 1e4 {
        format!("{:.0}k", v / 1e3)
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.3}")
    }
}

/// Glyph cell of the bitmap font, in font pixels, and the size of one font pixel.
const GLYPH_W: usize = 5;
const GLYPH_H: usize = 7;
const PX: f32 = 2.0;

/// Rows of a 5×7 glyph, top first; bit 4 is the leftmost column. Unknown characters are blank.
fn glyph(c: char) -> [u8; GLYPH_H] {
    match c.to_ascii_lowercase() {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        'a' => [0x00, 0x00, 0x0E, 0x01, 0x0F, 0x11, 0x0F],
        'b' => [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x1E],
        'c' => [0x00, 0x00, 0x0E, 0x10, 0x10, 0x11, 0x0E],
        'd' => [0x01, 0x01, 0x0D, 0x13, 0x11, 0x11, 0x0F],
        'e' => [0x00, 0x00, 0x0E, 0x11, 0x1F, 0x10, 0x0E],
        'f' => [0x06, 0x09, 0x08, 0x1C, 0x08, 0x08, 0x08],
        'g' => [0x00, 0x0F, 0x11, 0x11, 0x0F, 0x01, 0x0E],
        'h' => [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x11],
        'i' => [0x04, 0x00, 0x0C, 0x04, 0x04, 0x04, 0x0E],
        'j' => [0x02, 0x00, 0x06, 0x02, 0x02, 0x12, 0x0C],
        'k' => [0x10, 0x10, 0x12, 0x14, 0x18, 0x14, 0x12],
        'l' => [0x0C, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'm' => [0x00, 0x00, 0x1A, 0x15, 0x15, 0x11, 0x11],
        'n' => [0x00, 0x00, 0x16, 0x19, 0x11, 0x11, 0x11],
        'o' => [0x00, 0x00, 0x0E, 0x11, 0x11, 0x11, 0x0E],
        'p' => [0x00, 0x00, 0x1E, 0x11, 0x1E, 0x10, 0x10],
        'q' => [0x00, 0x00, 0x0D, 0x13, 0x0F, 0x01, 0x01],
        'r' => [0x00, 0x00, 0x16, 0x19, 0x10, 0x10, 0x10],
        's' => [0x00, 0x00, 0x0E, 0x10, 0x0E, 0x01, 0x1E],
        't' => [0x08, 0x08, 0x1C, 0x08, 0x08, 0x09, 0x06],
        'u' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x13, 0x0D],
        'v' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'w' => [0x00, 0x00, 0x11, 0x11, 0x15, 0x15, 0x0A],
        'x' => [0x00, 0x00, 0x11, 0x0A, 0x04, 0x0A, 0x11],
        'y' => [0x00, 0x00, 0x11, 0x11, 0x0F, 0x01, 0x0E],
        'z' => [0x00, 0x00, 0x1F, 0x02, 0x04, 0x08, 0x1F],
        _ => [0; GLYPH_H],
    }
}

/// Width in image pixels of `text` drawn by [`draw_text`].
fn text_width(text: &str) -> f32 {
    text.chars().count() as f32 * (GLYPH_W + 1) as f32 * PX
}

/// Draw `text` with its top-left corner at (x, y). 'M' (millions) is drawn as a capital.
fn draw_text(pm: &mut Pixmap, paint: &Paint, x: f32, y: f32, text: &str) {
    const CAPITAL_M: [u8; GLYPH_H] = [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11];
    for (k, c) in text.chars().enumerate() {
        let rows = if c == 'M' { CAPITAL_M } else { glyph(c) };
        let cx = x + k as f32 * (GLYPH_W + 1) as f32 * PX;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..GLYPH_W {
                if bits & (1 << (GLYPH_W - 1 - col)) != 0
                    && let Some(rect) = tiny_skia::Rect::from_xywh(cx + col as f32 * PX, y + r as f32 * PX, PX, PX)
                {
                    pm.fill_rect(rect, paint, Transform::identity(), None);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_labels_are_compact() {
        let got: Vec<String> = [3_039_232.0, 40_960.0, 123.4, 12.34, -36.1955, 0.19147].map(fmt_num).to_vec();
        assert_eq!(got, ["3.04M", "41k", "123", "12.3", "-36.2", "0.191"]);
        assert_eq!(text_width("0.191"), 5.0 * 6.0 * PX);
    }

    #[test]
    fn charts_carry_their_title_and_ranges() {
        let dir = std::env::temp_dir().join(format!("tpsp-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let pts: Vec<(f64, f64)> = (0..50).map(|i| (i as f64 * 1000.0, (i as f64).sqrt())).collect();
        let (file, range) = chart(&pts, "goal_rate", "env_steps", &dir).unwrap();
        assert!(range.starts_with("goal_rate: x = env_steps 0..49000, y 0.0000..7.0000"), "{range}");
        let pm = Pixmap::load_png(&file).unwrap();
        // Dark text pixels in the title band above the plot, none in an empty corner.
        let dark = |x0: u32, y0: u32, x1: u32, y1: u32| {
            (y0..y1)
                .flat_map(|y| (x0..x1).map(move |x| (x, y)))
                .filter(|&(x, y)| pm.pixel(x, y).unwrap().red() < 100)
                .count()
        };
        assert!(dark(84, 8, 200, 22) > 40, "title drawn");
        assert_eq!(dark(400, 8, 630, 22), 0, "nothing right of the title");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
