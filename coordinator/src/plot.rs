//! `coordinator plot RUN_DIR`: learning curves from `metrics.csv` as PNG line charts, one
//! file per metric (`plots/<metric>.png`), x = env steps. tiny-skia draws no text, so the
//! title and the axis ranges are drawn with a small built-in 5×7 bitmap font, and also written
//! beside the charts (`plots/ranges.txt`).

use crate::rundir::{METRICS_COLUMNS, RunDir};
use std::path::{Path, PathBuf};
use tiny_skia::{Color, Paint, PathBuilder, Pixmap, Stroke, Transform};
use tpsp_sim::text::{GLYPH_H, PX, draw_text, text_width};

/// Metrics drawn, by column name.
pub const PLOTTED: &[&str] = &[
    "return",
    "goal_rate",
    "goal_rate_original",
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
    "schedule_progress",
    "perturbed_share",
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

/// One line of an overlay chart: a mean and, optionally, a band (lo, hi) at each x.
#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub band: Option<Vec<(f64, f64)>>,
}

/// One panel of an overlay chart.
#[derive(Clone, Debug)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub series: Vec<Series>,
}

/// Line colours of overlay series, in order (then repeated).
const PALETTE: [(u8, u8, u8); 6] =
    [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207)];

/// Round tick positions covering [lo, hi]: about `n` steps of 1, 2 or 5 × 10^k.
pub fn ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if !lo.is_finite() || !hi.is_finite() || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

/// Overlay panels side by side in one PNG: each with its series (a line per series, a shaded
/// band where given), ticks with labels and a grid on both axes, and one legend below.
pub fn overlay(panels: &[Panel], file: &Path) -> anyhow::Result<()> {
    anyhow::ensure!(!panels.is_empty(), "nothing to draw");
    let (pw, ph) = (520.0f32, 360.0f32);
    let names: Vec<&str> = panels[0].series.iter().map(|s| s.name.as_str()).collect();
    let legend_h = 24.0 * names.len().div_ceil(3) as f32 + 12.0;
    let (w, h) = (pw * panels.len() as f32, ph + legend_h);
    let mut pm = Pixmap::new(w as u32, h as u32).ok_or_else(|| anyhow::anyhow!("cannot allocate a pixmap"))?;
    pm.fill(Color::from_rgba8(255, 255, 255, 255));
    let mut paint = Paint { anti_alias: true, ..Default::default() };
    let (ml, mr, mt, mb) = (84.0f32, 16.0f32, 34.0f32, 52.0f32);
    for (pi, panel) in panels.iter().enumerate() {
        let ox = pi as f32 * pw;
        let all = panel.series.iter().flat_map(|s| {
            s.points
                .iter()
                .copied()
                .chain(s.band.iter().flatten().zip(&s.points).flat_map(|(&(lo, hi), &(x, _))| [(x, lo), (x, hi)]))
        });
        let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for (x, y) in all.filter(|p| p.0.is_finite() && p.1.is_finite()) {
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        }
        if !x0.is_finite() {
            continue;
        }
        if y1 - y0 < 1e-12 {
            (y0, y1) = (y0 - 0.5, y1 + 0.5);
        }
        let pad = 0.05 * (y1 - y0);
        (y0, y1) = (y0 - pad, y1 + pad);
        if x1 - x0 < 1e-12 {
            x1 = x0 + 1.0;
        }
        let sx = |x: f64| ox + ml + ((x - x0) / (x1 - x0)) as f32 * (pw - ml - mr);
        let sy = |y: f64| ph - mb - ((y - y0) / (y1 - y0)) as f32 * (ph - mt - mb);
        // Grid and ticks.
        for (is_x, ts) in [(true, ticks(x0, x1, 5)), (false, ticks(y0, y1, 5))] {
            let step = if ts.len() >= 2 { ts[1] - ts[0] } else { 1.0 };
            for t in ts {
                let mut pb = PathBuilder::new();
                if is_x {
                    pb.move_to(sx(t), mt);
                    pb.line_to(sx(t), ph - mb + 4.0);
                } else {
                    pb.move_to(ox + ml - 4.0, sy(t));
                    pb.line_to(ox + pw - mr, sy(t));
                }
                paint.set_color_rgba8(225, 225, 225, 255);
                if let Some(p) = pb.finish() {
                    pm.stroke_path(
                        &p,
                        &paint,
                        &Stroke { width: 1.0, ..Default::default() },
                        Transform::identity(),
                        None,
                    );
                }
                paint.set_color_rgba8(60, 60, 60, 255);
                let label = fmt_tick(t, step);
                if is_x {
                    draw_text(&mut pm, &paint, sx(t) - 0.5 * text_width(&label), ph - mb + 8.0, &label);
                } else {
                    draw_text(&mut pm, &paint, ox + ml - 8.0 - text_width(&label), sy(t) - 7.0, &label);
                }
            }
        }
        // Axes, title, x label.
        paint.set_color_rgba8(90, 90, 90, 255);
        let mut pb = PathBuilder::new();
        pb.move_to(ox + ml, mt);
        pb.line_to(ox + ml, ph - mb);
        pb.line_to(ox + pw - mr, ph - mb);
        if let Some(p) = pb.finish() {
            pm.stroke_path(&p, &paint, &Stroke { width: 1.0, ..Default::default() }, Transform::identity(), None);
        }
        paint.set_color_rgba8(30, 30, 30, 255);
        draw_text(&mut pm, &paint, ox + ml, 10.0, &panel.title);
        draw_text(
            &mut pm,
            &paint,
            ox + ml + 0.5 * (pw - ml - mr - text_width(&panel.x_label)),
            ph - mb + 28.0,
            &panel.x_label,
        );
        // Bands, then lines.
        for (si, s) in panel.series.iter().enumerate() {
            let (r, g, b) = PALETTE[si % PALETTE.len()];
            if let Some(band) = &s.band {
                let mut pb = PathBuilder::new();
                for (i, (&(x, _), &(_, hi))) in s.points.iter().zip(band).enumerate() {
                    if i == 0 {
                        pb.move_to(sx(x), sy(hi));
                    } else {
                        pb.line_to(sx(x), sy(hi));
                    }
                }
                for (&(x, _), &(lo, _)) in s.points.iter().zip(band).rev() {
                    pb.line_to(sx(x), sy(lo));
                }
                pb.close();
                paint.set_color_rgba8(r, g, b, 50);
                if let Some(p) = pb.finish() {
                    pm.fill_path(&p, &paint, tiny_skia::FillRule::Winding, Transform::identity(), None);
                }
            }
            let mut pb = PathBuilder::new();
            for (i, &(x, y)) in s.points.iter().enumerate() {
                if i == 0 {
                    pb.move_to(sx(x), sy(y));
                } else {
                    pb.line_to(sx(x), sy(y));
                }
            }
            paint.set_color_rgba8(r, g, b, 255);
            if let Some(p) = pb.finish() {
                pm.stroke_path(&p, &paint, &Stroke { width: 2.0, ..Default::default() }, Transform::identity(), None);
            }
        }
    }
    // Legend: a colour swatch and the name of each series, three per row.
    for (i, name) in names.iter().enumerate() {
        let (r, g, b) = PALETTE[i % PALETTE.len()];
        let (x, y) = (16.0 + (i % 3) as f32 * (w / 3.0).max(200.0), ph + 6.0 + (i / 3) as f32 * 24.0);
        paint.set_color_rgba8(r, g, b, 255);
        if let Some(rect) = tiny_skia::Rect::from_xywh(x, y + 3.0, 24.0, 8.0) {
            pm.fill_rect(rect, &paint, Transform::identity(), None);
        }
        paint.set_color_rgba8(30, 30, 30, 255);
        draw_text(&mut pm, &paint, x + 32.0, y, name);
    }
    pm.save_png(file).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
    Ok(())
}

/// Learning curves of several runs overlaid (`coordinator plot A B …`): goal, at-fault
/// collision, return and entropy against env steps, one line per run, to `out`.
pub fn overlay_runs(run_dirs: &[PathBuf], out: &Path) -> anyhow::Result<()> {
    let mut runs = Vec::new();
    for d in run_dirs {
        let rows = RunDir::read_metrics(&d.join("metrics.csv"))
            .map_err(|e| anyhow::anyhow!("{}/metrics.csv: {e}", d.display()))?;
        let name = d.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| d.display().to_string());
        runs.push((name, rows));
    }
    let xi = col("env_steps").unwrap_or(1);
    let panels: Vec<Panel> = ["goal_rate", "collision_at_fault", "return", "entropy"]
        .iter()
        .filter_map(|m| {
            let yi = col(m)?;
            Some(Panel {
                title: m.to_string(),
                x_label: "env steps".into(),
                series: runs
                    .iter()
                    .map(|(name, rows)| Series {
                        name: name.clone(),
                        points: rows
                            .iter()
                            .filter_map(|r| Some((r.get(xi).copied().flatten()?, r.get(yi).copied().flatten()?)))
                            .collect(),
                        band: None,
                    })
                    .collect(),
            })
        })
        .collect();
    overlay(&panels, out)
}

/// A tick label with as many decimals as the tick step needs (large values as k or M).
pub fn fmt_tick(v: f64, step: f64) -> String {
    if v.abs() >= 1e4 || step >= 1e4 {
        return fmt_num(v);
    }
    let decimals = if step >= 1.0 { 0 } else { (-step.log10().floor()) as usize }.min(4);
    let s = format!("{v:.decimals$}");
    if s.starts_with('-') && s[1..].chars().all(|c| c == '0' || c == '.') { s[1..].to_string() } else { s }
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
    fn tick_labels_carry_the_decimals_of_their_step() {
        assert_eq!(fmt_tick(5.0, 5.0), "5");
        assert_eq!(fmt_tick(-0.2, 0.2), "-0.2");
        assert_eq!(fmt_tick(0.25, 0.05), "0.25");
        assert_eq!(fmt_tick(-0.0, 0.1), "0.0");
        assert_eq!(fmt_tick(20000.0, 5000.0), "20k");
    }

    #[test]
    fn ticks_are_round() {
        assert_eq!(ticks(0.0, 1.0, 5), [0.0, 0.2, 0.4, 0.6000000000000001, 0.8, 1.0]);
        // (47 − 3)/4 = 11 per step: the next round step is 20.
        assert_eq!(ticks(3.0, 47.0, 4), [20.0, 40.0]);
        assert_eq!(ticks(2.0, 2.0, 5), [2.0]);
    }

    #[test]
    fn overlay_draws_each_series_in_its_colour_with_a_legend() {
        let dir = std::env::temp_dir().join(format!("tpsp-overlay-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let line = |k: f64| (0..20).map(|i| (i as f64, k * i as f64)).collect::<Vec<_>>();
        let panel = Panel {
            title: "rate".into(),
            x_label: "km".into(),
            series: vec![
                Series {
                    name: "a".into(),
                    points: line(1.0),
                    band: Some(line(1.0).iter().map(|p| (p.1 - 2.0, p.1 + 2.0)).collect()),
                },
                Series { name: "b".into(), points: line(0.5), band: None },
            ],
        };
        let file = dir.join("o.png");
        overlay(&[panel.clone(), panel], &file).unwrap();
        let pm = Pixmap::load_png(&file).unwrap();
        assert_eq!((pm.width(), pm.height()), (1040, 360 + 36));
        let has = |(r, g, b): (u8, u8, u8)| {
            (0..pm.height()).any(|y| {
                (0..pm.width()).any(|x| {
                    let p = pm.pixel(x, y).unwrap();
                    (p.red(), p.green(), p.blue()) == (r, g, b)
                })
            })
        };
        assert!(has(PALETTE[0]) && has(PALETTE[1]), "both series' colours are drawn");
        assert!(!has(PALETTE[2]), "no third series");
        std::fs::remove_dir_all(&dir).unwrap();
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
