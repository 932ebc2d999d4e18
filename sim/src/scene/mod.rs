//! Scenes: the raw GPUDrive JSON model ([`file`]), its validating loader ([`json`]), and the
//! compiled, centred structure-of-arrays [`Scene`] that the simulator reads.

pub mod file;
pub mod json;

pub use file::{LOG_STEPS, ObjectRecord, Point, RoadRecord, SceneFile};
pub use json::{LoadOptions, SceneError, load_scene_file, parse_scene};

use crate::map::{Polyline, RoadMap};
use std::sync::Arc;

/// Log step at which an episode starts (ARCHITECTURE §4): t₀ = 1.0 s.
pub const EPISODE_START_STEP: usize = 10;
/// Log step at which an episode ends.
pub const EPISODE_END_STEP: usize = 90;
/// Simulation step length.
pub const DT_S: f32 = 0.1;
/// Widest scene a side, road points and valid object positions together *(ours)*. A WOMD scene
/// spans a few hundred metres (the three real scenes of `../shared/data`: 212–336 m), the
/// legacy collision fixture 10.8 km; the map's grids grow with the square of the span (20 km:
/// 4 M cells of 10 m), so one mistyped coordinate must not take the memory of the machine.
pub const MAX_SCENE_SPAN_M: f64 = 20_000.0;
/// Most road polyline length a scene may hold *(ours)*; the map splits it into 5 m segments
/// (500 km: 100 k segments). The real scenes hold 3.3–6.4 km.
pub const MAX_ROAD_LENGTH_M: f64 = 500_000.0;
/// Largest width, length or height of an object *(ours)*: the box is looked up in the map's
/// 10 m cells every step, so a mistyped size must not make each step visit all of them.
pub const MAX_OBJECT_SIZE_M: f64 = 100.0;

/// Object types the simulator keeps (`unset` and `other` are skipped).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ObjectType {
    Vehicle,
    Pedestrian,
    Cyclist,
}

impl ObjectType {
    pub fn as_str(self) -> &'static str {
        match self {
            ObjectType::Vehicle => "vehicle",
            ObjectType::Pedestrian => "pedestrian",
            ObjectType::Cyclist => "cyclist",
        }
    }
    /// Vulnerable road user (pedestrian or cyclist).
    pub fn is_vru(self) -> bool {
        !matches!(self, ObjectType::Vehicle)
    }
}

/// The seven road types of the format (`driveway` is skipped at compile time).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum RoadType {
    RoadEdge = 0,
    RoadLine = 1,
    Lane = 2,
    Crosswalk = 3,
    SpeedBump = 4,
    StopSign = 5,
    Driveway = 6,
}

impl RoadType {
    pub const COUNT: usize = 7;
    pub fn parse(s: &str) -> Option<RoadType> {
        Some(match s {
            "road_edge" => RoadType::RoadEdge,
            "road_line" => RoadType::RoadLine,
            "lane" => RoadType::Lane,
            "crosswalk" => RoadType::Crosswalk,
            "speed_bump" => RoadType::SpeedBump,
            "stop_sign" => RoadType::StopSign,
            "driveway" => RoadType::Driveway,
            _ => return None,
        })
    }
    pub fn as_str(self) -> &'static str {
        match self {
            RoadType::RoadEdge => "road_edge",
            RoadType::RoadLine => "road_line",
            RoadType::Lane => "lane",
            RoadType::Crosswalk => "crosswalk",
            RoadType::SpeedBump => "speed_bump",
            RoadType::StopSign => "stop_sign",
            RoadType::Driveway => "driveway",
        }
    }
}

/// What compilation left out, for `sim check`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SkipCounts {
    pub unset_objects: usize,
    pub other_objects: usize,
    pub driveways: usize,
}

/// Object logs, structure-of-arrays. Per-step arrays are indexed `[obj * LOG_STEPS + step]`.
#[derive(Clone, Debug, Default)]
pub struct ObjectLogs {
    pub num_objects: usize,
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub heading: Vec<f32>,
    pub vx: Vec<f32>,
    pub vy: Vec<f32>,
    pub valid: Vec<bool>,
    pub length: Vec<f32>,
    pub width: Vec<f32>,
    pub height: Vec<f32>,
    pub goal_x: Vec<f32>,
    pub goal_y: Vec<f32>,
    pub kind: Vec<ObjectType>,
    pub id: Vec<i64>,
    pub is_expert: Vec<bool>,
    /// Index of the object in the file's `objects` array.
    pub raw_idx: Vec<u32>,
    /// The same log as array-of-structs for the replay hot path, step-major: the frames of
    /// every object at one step are adjacent (`[step * num_objects + obj]`, see
    /// [`ObjectLogs::frame`]), so a world step reads a few consecutive cache lines and the next
    /// step the ones after them.
    pub frames: Vec<LogFrame>,
}

/// One log frame of one object.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LogFrame {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
    pub vx: f32,
    pub vy: f32,
    pub valid: bool,
}

impl ObjectLogs {
    #[inline]
    pub fn at(obj: usize, step: usize) -> usize {
        obj * LOG_STEPS + step
    }

    /// Frame of object `obj` at log step `step`.
    #[inline]
    pub fn frame(&self, obj: usize, step: usize) -> &LogFrame {
        &self.frames[step * self.num_objects + obj]
    }

    /// Build `frames` from the per-step columns.
    pub fn build_frames(&mut self) {
        let n = self.num_objects;
        self.frames.clear();
        self.frames.reserve(n * LOG_STEPS);
        for t in 0..LOG_STEPS {
            for j in 0..n {
                let i = Self::at(j, t);
                self.frames.push(LogFrame {
                    x: self.x[i],
                    y: self.y[i],
                    heading: self.heading[i],
                    vx: self.vx[i],
                    vy: self.vy[i],
                    valid: self.valid[i],
                });
            }
        }
    }
    /// First and last valid log step of an object, if any.
    pub fn valid_span(&self, obj: usize) -> Option<(usize, usize)> {
        let v = &self.valid[obj * LOG_STEPS..(obj + 1) * LOG_STEPS];
        let first = v.iter().position(|&b| b)?;
        let last = v.iter().rposition(|&b| b)?;
        Some((first, last))
    }
}

/// A compiled scene: centred f32 state, ready to simulate. Shared through `Arc`.
#[derive(Clone, Debug)]
pub struct Scene {
    /// `file:<stem>` or `gen/<family>/<seed>`.
    pub id: String,
    pub name: String,
    /// The raw coordinates of the centred origin (the scene mean).
    pub origin: [f64; 2],
    pub objects: ObjectLogs,
    /// Index of the ego (sdc) among the kept objects.
    pub sdc_idx: usize,
    pub map: Arc<RoadMap>,
    pub skipped: SkipCounts,
}

/// Refuse a scene wider than [`MAX_SCENE_SPAN_M`] a side (naming the point farthest from the
/// centre, the likely typo) or with more than [`MAX_ROAD_LENGTH_M`] of road, before the map
/// sizes its grids by it.
fn check_extent(src: &SceneFile, origin: [f64; 2], file: &str) -> Result<(), SceneError> {
    let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    // The farthest point: its distance, whether it is a road point, and its two indices.
    let mut far = (0.0f64, false, 0usize, 0usize);
    let mut see = |p: &Point, road: bool, i: usize, k: usize| {
        b = [b[0].min(p.x), b[1].min(p.y), b[2].max(p.x), b[3].max(p.y)];
        let d = (p.x - origin[0]).abs().max((p.y - origin[1]).abs());
        if d > far.0 {
            far = (d, road, i, k);
        }
    };
    for (i, o) in src.objects.iter().enumerate() {
        for (t, (p, _)) in o.position.iter().zip(&o.valid).enumerate().filter(|(_, (_, v))| **v) {
            see(p, false, i, t);
        }
    }
    let mut road_len = 0.0;
    for (i, r) in src.roads.iter().enumerate() {
        for (k, p) in r.geometry.iter().enumerate() {
            see(p, true, i, k);
        }
        road_len += r.geometry.windows(2).map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y)).sum::<f64>();
    }
    let (w, h) = (b[2] - b[0], b[3] - b[1]);
    if w > MAX_SCENE_SPAN_M || h > MAX_SCENE_SPAN_M {
        let (d, road, i, k) = far;
        let path = if road { format!("roads[{i}].geometry[{k}]") } else { format!("objects[{i}].position[{k}]") };
        return Err(SceneError::field(
            file,
            path,
            format!(
                "the scene spans {w:.0} m × {h:.0} m, more than {MAX_SCENE_SPAN_M:.0} m a side; this point lies \
                 {d:.0} m from the scene's centre"
            ),
        ));
    }
    if road_len > MAX_ROAD_LENGTH_M {
        return Err(SceneError::field(
            file,
            "roads",
            format!("{road_len:.0} m of road in all, more than {MAX_ROAD_LENGTH_M:.0} m"),
        ));
    }
    Ok(())
}

impl Scene {
    /// Compile a validated scene file. `file` names the source in errors.
    pub fn compile(src: &SceneFile, id: impl Into<String>, file: &str) -> Result<Scene, SceneError> {
        // Centre on the mean of valid object positions and road points.
        let (mut sx, mut sy, mut n) = (0.0f64, 0.0f64, 0usize);
        for o in &src.objects {
            for (p, &v) in o.position.iter().zip(&o.valid) {
                if v {
                    sx += p.x;
                    sy += p.y;
                    n += 1;
                }
            }
        }
        for r in &src.roads {
            for p in &r.geometry {
                sx += p.x;
                sy += p.y;
                n += 1;
            }
        }
        let origin = if n > 0 { [sx / n as f64, sy / n as f64] } else { [0.0, 0.0] };
        check_extent(src, origin, file)?;
        let cx = |x: f64| (x - origin[0]) as f32;
        let cy = |y: f64| (y - origin[1]) as f32;

        let mut skipped = SkipCounts::default();
        let mut logs = ObjectLogs::default();
        let mut sdc_idx = None;
        for (raw_idx, o) in src.objects.iter().enumerate() {
            let kind = match o.kind.as_str() {
                "vehicle" => ObjectType::Vehicle,
                "pedestrian" => ObjectType::Pedestrian,
                "cyclist" => ObjectType::Cyclist,
                "unset" => {
                    skipped.unset_objects += 1;
                    continue;
                }
                _ => {
                    skipped.other_objects += 1;
                    continue;
                }
            };
            if src.sdc_track_index == Some(raw_idx as i64) {
                sdc_idx = Some(logs.num_objects);
            }
            let n = o.position.len();
            for t in 0..LOG_STEPS {
                // Lenient legacy logs shorter than 91 steps hold their last sample.
                let s = t.min(n - 1);
                logs.x.push(cx(o.position[s].x));
                logs.y.push(cy(o.position[s].y));
                logs.heading.push(crate::math::wrap_angle(o.heading[s] as f32));
                logs.vx.push(o.velocity[s][0] as f32);
                logs.vy.push(o.velocity[s][1] as f32);
                logs.valid.push(o.valid[s]);
            }
            logs.length.push(o.length as f32);
            logs.width.push(o.width as f32);
            logs.height.push(o.height.unwrap_or(1.5) as f32);
            logs.goal_x.push(cx(o.goal.x));
            logs.goal_y.push(cy(o.goal.y));
            logs.kind.push(kind);
            logs.id.push(o.id.unwrap_or(raw_idx as i64));
            logs.is_expert.push(o.mark_as_expert.unwrap_or(false));
            logs.raw_idx.push(raw_idx as u32);
            logs.num_objects += 1;
        }
        logs.build_frames();
        let sdc_idx = match (src.sdc_track_index, sdc_idx) {
            (Some(_), Some(i)) => i,
            (Some(i), None) => {
                return Err(SceneError::field(
                    file,
                    "metadata.sdc_track_index",
                    format!("object {i} is of type {:?}, which the simulator skips", src.objects[i as usize].kind),
                ));
            }
            // Lenient files without metadata: the first vehicle is the ego.
            (None, _) => logs
                .kind
                .iter()
                .position(|&k| k == ObjectType::Vehicle)
                .ok_or_else(|| SceneError::field(file, "objects", "no vehicle to serve as the ego"))?,
        };
        if logs.kind[sdc_idx] != ObjectType::Vehicle {
            return Err(SceneError::field(file, "metadata.sdc_track_index", "the ego must be a vehicle"));
        }
        if !logs.valid[ObjectLogs::at(sdc_idx, EPISODE_START_STEP)] {
            return Err(SceneError::field(
                file,
                format!("objects[{}].valid[{EPISODE_START_STEP}]", logs.raw_idx[sdc_idx]),
                "the ego is not valid at the episode start step",
            ));
        }

        let mut polylines = Vec::new();
        for (i, r) in src.roads.iter().enumerate() {
            let Some(kind) = RoadType::parse(&r.kind) else { continue };
            if kind == RoadType::Driveway {
                skipped.driveways += 1;
                continue;
            }
            polylines.push(Polyline {
                kind,
                id: r.id.unwrap_or(i as i64),
                points: r.geometry.iter().map(|p| [cx(p.x), cy(p.y)]).collect(),
            });
        }
        if polylines.is_empty() {
            return Err(SceneError::field(file, "roads", "no usable roads (all are driveways)"));
        }
        let mut b = [f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY];
        for i in 0..logs.x.len() {
            if logs.valid[i] {
                b = [b[0].min(logs.x[i]), b[1].min(logs.y[i]), b[2].max(logs.x[i]), b[3].max(logs.y[i])];
            }
        }
        let map = RoadMap::build(polylines, b);
        Ok(Scene { id: id.into(), name: src.name.clone(), origin, objects: logs, sdc_idx, map: Arc::new(map), skipped })
    }

    /// Load, validate and compile a scene file; its id is `file:<stem>`.
    pub fn load(path: &std::path::Path, opts: LoadOptions) -> Result<Scene, SceneError> {
        let file = path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
        let raw = load_scene_file(path, opts)?;
        let stem = path.file_stem().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
        Scene::compile(&raw, format!("file:{stem}"), &file)
    }

    /// The same scene with object `obj` as the ego (its log as the expert route, its goal as the
    /// goal); the id gains `@obj<N>` with N the object's index in the file. For evaluating on
    /// every vehicle of a real scene (`actor eval --all-egos`). Copies the object logs.
    pub fn with_ego(&self, obj: usize) -> Scene {
        let mut s = self.clone();
        s.sdc_idx = obj.min(self.objects.num_objects.saturating_sub(1));
        s.id = format!("{}@obj{}", self.id, self.objects.raw_idx.get(obj).copied().unwrap_or(obj as u32));
        s
    }

    /// Vehicles controlled under `control = "all_vehicles"`: valid at t₀, not expert, and not
    /// static (goal farther than the goal radius from the start, or moving in the log).
    pub fn controllable(&self, obj: usize) -> bool {
        let o = &self.objects;
        if obj == self.sdc_idx {
            return true;
        }
        if o.kind[obj] != ObjectType::Vehicle || o.is_expert[obj] {
            return false;
        }
        let i0 = ObjectLogs::at(obj, EPISODE_START_STEP);
        if !o.valid[i0] {
            return false;
        }
        let (gx, gy) = (o.goal_x[obj] - o.x[i0], o.goal_y[obj] - o.y[i0]);
        (gx * gx + gy * gy).sqrt() > crate::world::GOAL_RADIUS_M
    }
}
