//! Top-down rendering of a scene with tiny-skia: the road map, object boxes and traces.
//!
//! World coordinates are the scene's centred metres with y up; they map to pixels with one
//! uniform scale (y flipped), so geometry keeps its shape. The image is `size_px` wide and, for
//! a view wider than tall, proportionally less high (at least [`MIN_HEIGHT_PX`]); a taller view
//! is widened to a square. Map layers are drawn first (lanes, road lines, crosswalks, speed
//! bumps, road edges, stop signs), then traces, then boxes, with the ego last.

use crate::math::Obb;
use crate::scene::{LOG_STEPS, ObjectLogs, ObjectType, RoadType, Scene};
use std::path::{Path, PathBuf};
use tiny_skia::{
    FillRule, LineCap, LineJoin, Paint, PathBuilder, Pixmap, PixmapPaint, Rect, Stroke, StrokeDash, Transform,
};

/// Default image width.
pub const DEFAULT_SIZE_PX: u32 = 900;
/// Margin around the fitted view.
pub const FIT_MARGIN_M: f32 = 5.0;
/// Smallest image height.
pub const MIN_HEIGHT_PX: u32 = 100;
/// Largest image side.
pub const MAX_SIZE_PX: u32 = 8192;
/// Gap between the panels of [`side_by_side`].
pub const GAP_PX: u32 = 8;

type Rgb = [u8; 3];
const BACKGROUND: Rgb = [18, 20, 26];
const GAP: Rgb = [70, 70, 76];
const ROAD_EDGE: Rgb = [200, 200, 200];
const ROAD_LINE: Rgb = [235, 235, 235];
const LANE: Rgb = [70, 90, 130];
const CROSSWALK: Rgb = [225, 200, 90];
const SPEED_BUMP: Rgb = [235, 150, 50];
const STOP_SIGN: Rgb = [225, 45, 45];
const VEHICLE: Rgb = [60, 130, 255];
const PEDESTRIAN: Rgb = [255, 150, 40];
const CYCLIST: Rgb = [60, 205, 90];
const EGO: Rgb = [255, 40, 120];
/// Outline of highlighted boxes.
pub const HIGHLIGHT: Rgb = [255, 235, 60];
const CAPTION: Rgb = [235, 235, 235];
/// Height of one caption line, in pixels.
const CAPTION_LINE_PX: u32 = 22;
const BOX_FILL_ALPHA: u8 = 150;
const TRACE_ALPHA: u8 = 170;

/// One object box to draw.
#[derive(Clone, Copy, Debug)]
pub struct BoxMark {
    pub obb: Obb,
    pub kind: ObjectType,
    pub is_ego: bool,
    /// Drawn with a wide [`HIGHLIGHT`] outline (e.g. the objects a perturbation selects).
    pub highlight: bool,
}

/// A drawn path (e.g. the ego's or an object's trace over a rollout).
#[derive(Clone, Debug)]
pub struct Trace {
    pub points: Vec<[f32; 2]>,
    pub is_ego: bool,
}

/// What to draw over the map. The title is kept for callers; tiny-skia has no fonts, so it is
/// not drawn.
#[derive(Clone, Debug, Default)]
pub struct Frame {
    pub title: String,
    pub boxes: Vec<BoxMark>,
    pub traces: Vec<Trace>,
}

#[derive(Clone, Copy, Debug)]
pub struct RenderOptions {
    /// Image width in pixels (default [`DEFAULT_SIZE_PX`]).
    pub size_px: u32,
    /// `[min_x, min_y, max_x, max_y]` in world metres; `None` fits the map polylines, boxes and
    /// traces with a [`FIT_MARGIN_M`] margin.
    pub view: Option<[f32; 4]>,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions { size_px: DEFAULT_SIZE_PX, view: None }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("image size {width}x{height} px is invalid (1..={MAX_SIZE_PX} px per side)")]
    Size { width: u32, height: u32 },
    #[error("view {0:?} is not a finite rectangle with positive extent")]
    View([f32; 4]),
    #[error("PNG encoding failed: {0}")]
    Encode(String),
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// World → pixel mapping: uniform scale, y flipped.
#[derive(Clone, Copy, Debug)]
struct View {
    min_x: f32,
    max_y: f32,
    scale: f32,
    width: u32,
    height: u32,
}

impl View {
    fn new(view: [f32; 4], size_px: u32) -> Result<View, RenderError> {
        let [x0, y0, x1, y1] = view;
        if !(view.iter().all(|v| v.is_finite()) && x1 > x0 && y1 > y0) {
            return Err(RenderError::View(view));
        }
        let (w, h) = (x1 - x0, y1 - y0);
        let height = ((size_px as f32 * h / w).round() as u32).clamp(MIN_HEIGHT_PX, size_px.max(MIN_HEIGHT_PX));
        if size_px == 0 || size_px > MAX_SIZE_PX || height > MAX_SIZE_PX {
            return Err(RenderError::Size { width: size_px, height });
        }
        let scale = (size_px as f32 / w).min(height as f32 / h);
        let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
        Ok(View {
            min_x: cx - 0.5 * size_px as f32 / scale,
            max_y: cy + 0.5 * height as f32 / scale,
            scale,
            width: size_px,
            height,
        })
    }

    #[inline]
    fn px(&self, p: [f32; 2]) -> (f32, f32) {
        ((p[0] - self.min_x) * self.scale, (self.max_y - p[1]) * self.scale)
    }
}

/// Bounds of the map polylines, boxes and traces, padded by [`FIT_MARGIN_M`].
fn fit_view(scene: &Scene, frame: &Frame) -> [f32; 4] {
    let mut b = [f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY];
    let mut add = |p: &[f32; 2]| {
        if p[0].is_finite() && p[1].is_finite() {
            b = [b[0].min(p[0]), b[1].min(p[1]), b[2].max(p[0]), b[3].max(p[1])];
        }
    };
    scene.map.polylines.iter().flat_map(|pl| pl.points.iter()).for_each(&mut add);
    frame.boxes.iter().flat_map(|m| m.obb.corners()).for_each(|p| add(&p));
    frame.traces.iter().flat_map(|t| t.points.iter()).for_each(&mut add);
    if !(b[0] <= b[2] && b[1] <= b[3]) {
        b = [-50.0, -50.0, 50.0, 50.0];
    }
    let m = FIT_MARGIN_M;
    [b[0] - m, b[1] - m, b[2] + m, b[3] + m]
}

/// Bounds of the boxes and traces of `frames` (not the whole map: the objects' surroundings),
/// padded by twice [`FIT_MARGIN_M`]; one view for several frames so that they compare point for
/// point. The scene's map bounds when the frames hold nothing.
pub fn fit_frames(scene: &Scene, frames: &[&Frame]) -> [f32; 4] {
    let mut b = [f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY];
    let mut add = |p: &[f32; 2]| {
        if p[0].is_finite() && p[1].is_finite() {
            b = [b[0].min(p[0]), b[1].min(p[1]), b[2].max(p[0]), b[3].max(p[1])];
        }
    };
    for f in frames {
        f.boxes.iter().flat_map(|m| m.obb.corners()).for_each(|p| add(&p));
        f.traces.iter().flat_map(|t| t.points.iter()).for_each(&mut add);
    }
    if !(b[0] <= b[2] && b[1] <= b[3]) {
        return fit_view(scene, &Frame::default());
    }
    let m = 2.0 * FIT_MARGIN_M;
    [b[0] - m, b[1] - m, b[2] + m, b[3] + m]
}

fn layout(scene: &Scene, frame: &Frame, opts: &RenderOptions) -> Result<View, RenderError> {
    View::new(opts.view.unwrap_or_else(|| fit_view(scene, frame)), opts.size_px)
}

fn paint(c: Rgb, alpha: u8) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(c[0], c[1], c[2], alpha);
    p.anti_alias = true;
    p
}

fn lighten(c: Rgb) -> Rgb {
    c.map(|v| v + ((255 - v) as f32 * 0.35) as u8)
}

fn box_colour(kind: ObjectType, is_ego: bool) -> Rgb {
    match (is_ego, kind) {
        (true, _) => EGO,
        (false, ObjectType::Vehicle) => VEHICLE,
        (false, ObjectType::Pedestrian) => PEDESTRIAN,
        (false, ObjectType::Cyclist) => CYCLIST,
    }
}

/// A pixel-space path through the finite points; `None` for fewer than two.
fn path(view: &View, pts: &[[f32; 2]], close: bool) -> Option<tiny_skia::Path> {
    let mut pb = PathBuilder::new();
    for p in pts.iter().filter(|p| p[0].is_finite() && p[1].is_finite()) {
        let (x, y) = view.px(*p);
        if pb.is_empty() {
            pb.move_to(x, y);
        } else {
            pb.line_to(x, y);
        }
    }
    if close && pb.len() > 2 {
        pb.close();
    }
    pb.finish()
}

/// Stroke colour, alpha and width in pixels.
type Pen = (Rgb, u8, f32);

fn stroke_line(pm: &mut Pixmap, view: &View, pts: &[[f32; 2]], close: bool, (c, alpha, width): Pen, dashed: bool) {
    if let Some(p) = path(view, pts, close) {
        let dash = if dashed { StrokeDash::new(vec![6.0, 5.0], 0.0) } else { None };
        let stroke = Stroke { width, line_cap: LineCap::Round, line_join: LineJoin::Round, dash, ..Stroke::default() };
        pm.stroke_path(&p, &paint(c, alpha), &stroke, Transform::identity(), None);
    }
}

fn dot(pm: &mut Pixmap, view: &View, p: [f32; 2], radius_px: f32, c: Rgb) {
    let (x, y) = view.px(p);
    if let Some(circle) = PathBuilder::from_circle(x, y, radius_px) {
        pm.fill_path(&circle, &paint(c, 255), FillRule::Winding, Transform::identity(), None);
    }
}

fn draw_map(pm: &mut Pixmap, view: &View, scene: &Scene) {
    use RoadType::*;
    let marker_r = (0.8 * view.scale).max(3.0);
    for pass in [Lane, RoadLine, Crosswalk, SpeedBump, RoadEdge, StopSign] {
        for pl in scene.map.polylines.iter().filter(|pl| pl.kind == pass) {
            let pts = &pl.points;
            match pass {
                Lane => stroke_line(pm, view, pts, false, (LANE, 255, 1.0), false),
                RoadLine => stroke_line(pm, view, pts, false, (ROAD_LINE, 200, 1.0), true),
                Crosswalk => stroke_line(pm, view, pts, true, (CROSSWALK, 220, 1.5), false),
                SpeedBump if pts.len() > 1 => stroke_line(pm, view, pts, true, (SPEED_BUMP, 230, 2.0), false),
                SpeedBump => pts.iter().for_each(|p| dot(pm, view, *p, marker_r, SPEED_BUMP)),
                RoadEdge => stroke_line(pm, view, pts, false, (ROAD_EDGE, 255, 2.0), false),
                StopSign => pts.iter().for_each(|p| dot(pm, view, *p, marker_r, STOP_SIGN)),
                // Compilation drops driveways.
                Driveway => {}
            }
        }
    }
}

fn draw_box(pm: &mut Pixmap, view: &View, m: &BoxMark) {
    let c = box_colour(m.kind, m.is_ego);
    let outline = lighten(c);
    if let Some(p) = path(view, &m.obb.corners(), true) {
        if m.highlight {
            let halo = Stroke { width: 5.0, line_join: LineJoin::Round, ..Stroke::default() };
            pm.stroke_path(&p, &paint(HIGHLIGHT, 255), &halo, Transform::identity(), None);
        }
        pm.fill_path(&p, &paint(c, BOX_FILL_ALPHA), FillRule::Winding, Transform::identity(), None);
        let stroke = Stroke { width: 1.5, line_join: LineJoin::Round, ..Stroke::default() };
        pm.stroke_path(&p, &paint(outline, 255), &stroke, Transform::identity(), None);
    }
    let o = &m.obb;
    let (s, co) = o.heading.sin_cos();
    let front = [o.cx + co * o.half_len, o.cy + s * o.half_len];
    stroke_line(pm, view, &[[o.cx, o.cy], front], false, (outline, 255, 1.5), false);
}

/// Render the map of `scene` with the boxes and traces of `frame`.
pub fn render(scene: &Scene, frame: &Frame, opts: &RenderOptions) -> Result<Pixmap, RenderError> {
    let view = layout(scene, frame, opts)?;
    let mut pm =
        Pixmap::new(view.width, view.height).ok_or(RenderError::Size { width: view.width, height: view.height })?;
    pm.fill(tiny_skia::Color::from_rgba8(BACKGROUND[0], BACKGROUND[1], BACKGROUND[2], 255));
    draw_map(&mut pm, &view, scene);
    // Non-ego traces carry no object type; they take the vehicle colour.
    for t in frame.traces.iter().filter(|t| !t.is_ego).chain(frame.traces.iter().filter(|t| t.is_ego)) {
        let c = if t.is_ego { EGO } else { VEHICLE };
        stroke_line(&mut pm, &view, &t.points, false, (c, TRACE_ALPHA, 1.5), false);
    }
    for m in frame.boxes.iter().filter(|m| !m.is_ego).chain(frame.boxes.iter().filter(|m| m.is_ego)) {
        draw_box(&mut pm, &view, m);
    }
    Ok(pm)
}

/// Two images side by side (e.g. original | perturbed), top-aligned, [`GAP_PX`] apart; the
/// result is as high as the higher one.
pub fn side_by_side(left: &Pixmap, right: &Pixmap) -> Result<Pixmap, RenderError> {
    let width = left.width().saturating_add(GAP_PX).saturating_add(right.width());
    let height = left.height().max(right.height());
    let mut pm = Pixmap::new(width, height).ok_or(RenderError::Size { width, height })?;
    pm.fill(tiny_skia::Color::from_rgba8(BACKGROUND[0], BACKGROUND[1], BACKGROUND[2], 255));
    if let Some(r) = Rect::from_xywh(left.width() as f32, 0.0, GAP_PX as f32, height as f32) {
        pm.fill_rect(r, &paint(GAP, 255), Transform::identity(), None);
    }
    let pp = PixmapPaint::default();
    pm.draw_pixmap(0, 0, left.as_ref(), &pp, Transform::identity(), None);
    pm.draw_pixmap((left.width() + GAP_PX) as i32, 0, right.as_ref(), &pp, Transform::identity(), None);
    Ok(pm)
}

/// `img` below a caption band of `lines`, drawn with [`crate::text`], as wide as the wider of
/// the two.
pub fn with_caption(img: &Pixmap, lines: &[String]) -> Result<Pixmap, RenderError> {
    let text_w = lines.iter().map(|l| crate::text::text_width(l)).fold(0.0f32, f32::max).ceil() as u32 + 24;
    let band = CAPTION_LINE_PX * lines.len() as u32 + 12;
    let (width, height) = (img.width().max(text_w), img.height().saturating_add(band));
    if width > MAX_SIZE_PX || height > MAX_SIZE_PX {
        return Err(RenderError::Size { width, height });
    }
    let mut pm = Pixmap::new(width, height).ok_or(RenderError::Size { width, height })?;
    pm.fill(tiny_skia::Color::from_rgba8(BACKGROUND[0], BACKGROUND[1], BACKGROUND[2], 255));
    let ink = paint(CAPTION, 255);
    for (k, l) in lines.iter().enumerate() {
        crate::text::draw_text(&mut pm, &ink, 12.0, 8.0 + (k as u32 * CAPTION_LINE_PX) as f32, l);
    }
    pm.draw_pixmap(0, band as i32, img.as_ref(), &PixmapPaint::default(), Transform::identity(), None);
    Ok(pm)
}

/// Write `p` as a PNG file.
pub fn save_png(p: &Pixmap, path: &Path) -> Result<(), RenderError> {
    let bytes = p.encode_png().map_err(|e| RenderError::Encode(e.to_string()))?;
    std::fs::write(path, bytes).map_err(|source| RenderError::Io { path: path.to_path_buf(), source })
}

/// The boxes of every object present in `w` now, the ego flagged and the objects in
/// `highlight` (scene object indices) outlined.
pub fn world_boxes(w: &crate::world::World, highlight: &[u32]) -> Vec<BoxMark> {
    let o = &w.scene.objects;
    let ego = w.ego_obj();
    (0..o.num_objects)
        .filter(|&j| w.present[j])
        .map(|j| BoxMark {
            obb: w.obb(j, false),
            kind: o.kind[j],
            is_ego: j == ego,
            highlight: highlight.contains(&(j as u32)),
        })
        .collect()
}

/// The boxes of all objects valid at log step `step` (none past the log), the ego flagged.
pub fn log_boxes(scene: &Scene, step: usize) -> Vec<BoxMark> {
    let o = &scene.objects;
    if step >= LOG_STEPS {
        return Vec::new();
    }
    (0..o.num_objects)
        .filter(|&obj| o.valid[ObjectLogs::at(obj, step)])
        .map(|obj| {
            let i = ObjectLogs::at(obj, step);
            let obb = Obb::new(o.x[i], o.y[i], o.heading[i], o.length[obj], o.width[obj]);
            BoxMark { obb, kind: o.kind[obj], is_ego: obj == scene.sdc_idx, highlight: false }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{ObjectRecord, Point, RoadRecord, SceneFile};

    fn object(x0: f64, vx: f64) -> ObjectRecord {
        let p = |t: usize| Point { x: x0 + vx * 0.1 * t as f64, y: 0.0, z: Some(0.0) };
        ObjectRecord {
            position: (0..LOG_STEPS).map(p).collect(),
            width: 2.0,
            length: 4.5,
            height: Some(1.5),
            heading: vec![0.0; LOG_STEPS],
            velocity: vec![[vx, 0.0]; LOG_STEPS],
            valid: vec![true; LOG_STEPS],
            goal: p(LOG_STEPS - 1),
            kind: "vehicle".into(),
            id: None,
            mark_as_expert: None,
        }
    }

    fn road(kind: &str, y: f64) -> RoadRecord {
        let geometry = (0..=20).map(|i| Point { x: -50.0 + 5.0 * i as f64, y, z: None }).collect();
        RoadRecord { geometry, kind: kind.into(), map_element_id: None, id: None }
    }

    fn scene() -> Scene {
        let file = SceneFile {
            name: "test".into(),
            scenario_id: None,
            objects: vec![object(-30.0, 5.0), object(10.0, 3.0)],
            roads: vec![road("road_edge", -5.0), road("road_edge", 5.0), road("lane", 0.0)],
            tl_states: serde_json::Value::Object(Default::default()),
            sdc_track_index: Some(0),
            metadata_extra: Default::default(),
        };
        Scene::compile(&file, "test", "test.json").expect("compile")
    }

    fn frame(scene: &Scene) -> Frame {
        let o = &scene.objects;
        let points = (0..LOG_STEPS).map(|t| ObjectLogs::at(scene.sdc_idx, t)).map(|i| [o.x[i], o.y[i]]).collect();
        Frame { title: "t".into(), boxes: log_boxes(scene, 10), traces: vec![Trace { points, is_ego: true }] }
    }

    fn rgb(pm: &Pixmap, view: &View, p: [f32; 2]) -> [u8; 3] {
        let (x, y) = view.px(p);
        let c = pm.pixel(x as u32, y as u32).expect("pixel inside").demultiply();
        [c.red(), c.green(), c.blue()]
    }

    fn blend(c: Rgb, a: u8, bg: Rgb) -> Rgb {
        let a = a as f32 / 255.0;
        [0, 1, 2].map(|k| (c[k] as f32 * a + bg[k] as f32 * (1.0 - a)).round() as u8)
    }

    fn close(a: Rgb, b: Rgb, tol: u8) -> bool {
        a.iter().zip(&b).all(|(x, y)| x.abs_diff(*y) <= tol)
    }

    #[test]
    fn render_draws_ego_edges_and_background() {
        let (scene, opts) = (scene(), RenderOptions::default());
        let frame = frame(&scene);
        assert_eq!(frame.boxes.iter().map(|m| m.is_ego).collect::<Vec<_>>(), [true, false]);
        let view = layout(&scene, &frame, &opts).expect("view");
        let pm = render(&scene, &frame, &opts).expect("render");
        assert_eq!((pm.width(), pm.height()), (900, view.height));
        assert!(view.height >= MIN_HEIGHT_PX && view.height < 900, "wide road → short image: {}", view.height);
        // Inside each box near its centre (off the heading tick and the lane line).
        for m in &frame.boxes {
            let got = rgb(&pm, &view, [m.obb.cx - 1.0, m.obb.cy + 0.6]);
            let want = blend(if m.is_ego { EGO } else { VEHICLE }, BOX_FILL_ALPHA, BACKGROUND);
            assert!(close(got, want, 3), "box (ego={}) pixel {got:?}, want {want:?}", m.is_ego);
        }
        let ego = frame.boxes.iter().find(|m| m.is_ego).expect("ego box");
        assert!(close(
            rgb(&pm, &view, [ego.obb.cx - 1.0, ego.obb.cy + 0.6]),
            blend(EGO, BOX_FILL_ALPHA, BACKGROUND),
            3
        ));
        // A road edge: a 2 px line fully covers at least one pixel row.
        let edge = scene.map.polylines.iter().find(|p| p.kind == RoadType::RoadEdge).expect("edge");
        let (x, y) = view.px(edge.points[2]);
        let column: Vec<Rgb> = (-2..=2)
            .filter_map(|d| pm.pixel(x as u32, (y as i32 + d) as u32))
            .map(|c| [c.red(), c.green(), c.blue()])
            .collect();
        assert!(column.iter().any(|&c| close(c, ROAD_EDGE, 2)), "no edge colour in {column:?}");
        // Far from everything: the margin corners.
        for (x, y) in [(2, 2), (pm.width() - 3, pm.height() - 3)] {
            let c = pm.pixel(x, y).expect("pixel");
            assert_eq!([c.red(), c.green(), c.blue(), c.alpha()], [BACKGROUND[0], BACKGROUND[1], BACKGROUND[2], 255]);
        }
    }

    #[test]
    fn side_by_side_adds_gap() {
        let scene = scene();
        let frame = frame(&scene);
        let a = render(&scene, &frame, &RenderOptions { size_px: 300, view: None }).expect("a");
        let b =
            render(&scene, &frame, &RenderOptions { size_px: 200, view: Some([-20.0, -20.0, 20.0, 20.0]) }).expect("b");
        let s = side_by_side(&a, &b).expect("side by side");
        assert_eq!(s.width(), a.width() + GAP_PX + b.width());
        assert_eq!(s.height(), a.height().max(b.height()));
        let g = s.pixel(a.width() + GAP_PX / 2, 1).expect("gap pixel");
        assert_eq!([g.red(), g.green(), g.blue()], GAP);
        assert_eq!(s.pixel(a.width() + GAP_PX + 5, 5), b.pixel(5, 5));
    }

    #[test]
    fn view_sizes_and_errors() {
        let v = View::new([0.0, 0.0, 100.0, 10.0], 200).expect("wide");
        assert_eq!((v.width, v.height), (200, MIN_HEIGHT_PX));
        let v = View::new([0.0, 0.0, 10.0, 40.0], 200).expect("tall");
        assert_eq!((v.width, v.height), (200, 200));
        assert!((v.scale - 5.0).abs() < 1e-5);
        let (x, y) = v.px([5.0, 20.0]);
        assert!((x - 100.0).abs() < 1e-3 && (y - 100.0).abs() < 1e-3);
        assert!(v.px([5.0, 40.0]).1 < v.px([5.0, 0.0]).1, "y up");
        assert!(matches!(View::new([0.0, 0.0, 10.0, 10.0], 0), Err(RenderError::Size { .. })));
        assert!(matches!(View::new([0.0, 0.0, 0.0, 10.0], 200), Err(RenderError::View(_))));
        assert!(matches!(View::new([f32::NAN, 0.0, 1.0, 10.0], 200), Err(RenderError::View(_))));
        assert!(log_boxes(&scene(), LOG_STEPS).is_empty());
    }

    #[test]
    fn png_round_trip() {
        let scene = scene();
        let pm = render(&scene, &frame(&scene), &RenderOptions { size_px: 320, view: None }).expect("render");
        let dir = std::env::temp_dir().join(format!("tpsp_render_test_{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("scene.png");
        save_png(&pm, &path).expect("save");
        let back = Pixmap::load_png(&path).expect("load");
        assert_eq!((back.width(), back.height()), (pm.width(), pm.height()));
        let _ = std::fs::remove_dir_all(&dir);
        assert!(matches!(save_png(&pm, &dir.join("missing").join("x.png")), Err(RenderError::Io { .. })));
    }

    #[test]
    fn highlighted_boxes_get_a_halo_and_frames_fit_their_objects() {
        let scene = scene();
        let mut f = frame(&scene);
        let plain = f.clone();
        f.boxes[1].highlight = true;
        // The frames' bounds, not the map's (the map runs from x = −50 to 50): the boxes at log
        // step 10 and the ego's trace, padded by 2 × FIT_MARGIN_M.
        let v = fit_frames(&scene, &[&f]);
        let o = &scene.objects;
        let ego_x: Vec<f32> = (0..LOG_STEPS).map(|t| o.x[ObjectLogs::at(scene.sdc_idx, t)]).collect();
        let box_x1 = f.boxes[1].obb.corners().iter().map(|p| p[0]).fold(f32::NEG_INFINITY, f32::max);
        let right = box_x1.max(ego_x.iter().copied().fold(f32::NEG_INFINITY, f32::max));
        assert!((v[2] - (right + 2.0 * FIT_MARGIN_M)).abs() < 1e-4, "{v:?}");
        assert!(v[0] > -50.0 - FIT_MARGIN_M, "{v:?}");
        let opts = RenderOptions { view: Some(v), ..RenderOptions::default() };
        let view = View::new(v, opts.size_px).unwrap();
        let (a, b) = (render(&scene, &f, &opts).unwrap(), render(&scene, &plain, &opts).unwrap());
        // 1.5 px behind the highlighted box's rear edge (the halo reaches 2.5 px out).
        let m = &f.boxes[1].obb;
        let p = [m.cx - m.half_len - 1.5 / view.scale, m.cy + 0.5];
        assert!(view.scale > 2.0, "a few pixels per metre: {}", view.scale);
        let (x, y) = view.px(p);
        let at = |pm: &Pixmap| {
            let c = pm.pixel(x as u32, y as u32).unwrap().demultiply();
            [c.red(), c.green(), c.blue()]
        };
        assert!(close(at(&a), HIGHLIGHT, 40), "halo pixel {:?}", at(&a));
        assert!(!close(at(&b), HIGHLIGHT, 40), "no halo without highlight: {:?}", at(&b));
    }

    #[test]
    fn captions_go_in_a_band_above_the_image() {
        let img = render(&scene(), &frame(&scene()), &RenderOptions::default()).unwrap();
        let lines = vec!["\u{394}\u{3BE} = +0.41".to_string(), "left: original".to_string()];
        let c = with_caption(&img, &lines).unwrap();
        let band = CAPTION_LINE_PX * 2 + 12;
        assert_eq!((c.width(), c.height()), (img.width(), img.height() + band));
        let lit = |y0: u32, y1: u32| {
            (y0..y1).any(|y| (0..c.width()).any(|x| c.pixel(x, y).is_some_and(|p| p.red() > 200 && p.blue() > 200)))
        };
        assert!(lit(0, band), "caption text is drawn in the band");
        // The image below is the image, unchanged.
        assert_eq!(c.pixel(5, band + 5), img.pixel(5, 5));
        let wide = vec!["x".repeat(MAX_SIZE_PX as usize)];
        assert!(with_caption(&img, &wide).is_err(), "a caption wider than any image is refused");
    }
}
