//! Validating loader for GPUDrive's JSON scene format.
//!
//! Parsing goes through `serde_json::Value` and walks it by hand, so that every error names the
//! file and the JSON path that is wrong, for example
//! `tfrecord-…_4.json: objects[3].position[17].x: expected a number, found null`.
//! The loader never panics, whatever the input (a proptest fuzzes it).

use super::MAX_OBJECT_SIZE_M;
use super::file::{LOG_STEPS, ObjectRecord, Point, RoadRecord, SceneFile};
use serde_json::{Map, Value};
use std::fmt::Write as _;
use std::path::Path;

/// A scene that could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("{file}: cannot read: {source}")]
    Io { file: String, source: std::io::Error },
    #[error("{file}: invalid JSON: {msg}")]
    Json { file: String, msg: String },
    #[error("{file}: {path}: {msg}")]
    Field { file: String, path: String, msg: String },
}

impl SceneError {
    pub(crate) fn field(file: &str, path: impl Into<String>, msg: impl Into<String>) -> Self {
        SceneError::Field { file: file.to_string(), path: path.into(), msg: msg.into() }
    }
}

/// How strict the loader is.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LoadOptions {
    /// Accept the legacy format: missing `scenario_id`, `metadata`, `id`, `height` and `z`,
    /// and logs shorter than 91 steps (padded by holding the last sample).
    pub lenient: bool,
}

fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// Walks a JSON value while keeping the current path for error messages.
struct Walker<'a> {
    file: &'a str,
    path: String,
}

impl<'a> Walker<'a> {
    fn err(&self, suffix: &str, msg: impl Into<String>) -> SceneError {
        let mut p = self.path.clone();
        p.push_str(suffix);
        SceneError::field(self.file, p.trim_start_matches('.').to_string(), msg)
    }

    fn with<T>(
        &mut self,
        seg: std::fmt::Arguments<'_>,
        f: impl FnOnce(&mut Self) -> Result<T, SceneError>,
    ) -> Result<T, SceneError> {
        let len = self.path.len();
        let _ = self.path.write_fmt(seg);
        let r = f(self);
        self.path.truncate(len);
        r
    }

    fn obj<'v>(&self, v: &'v Value) -> Result<&'v Map<String, Value>, SceneError> {
        v.as_object().ok_or_else(|| self.err("", format!("expected an object, found {}", kind_of(v))))
    }

    fn arr<'v>(&self, v: &'v Value) -> Result<&'v Vec<Value>, SceneError> {
        v.as_array().ok_or_else(|| self.err("", format!("expected an array, found {}", kind_of(v))))
    }

    fn f64(&self, v: &Value) -> Result<f64, SceneError> {
        match v {
            Value::Number(n) => match n.as_f64() {
                Some(x) if x.is_finite() => Ok(x),
                _ => Err(self.err("", "expected a finite number")),
            },
            Value::String(s) if s.starts_with(NON_FINITE) => {
                Err(self.err("", format!("expected a finite number, found {}", &s[NON_FINITE.len()..])))
            }
            _ => Err(self.err("", format!("expected a number, found {}", kind_of(v)))),
        }
    }

    fn i64(&self, v: &Value) -> Result<i64, SceneError> {
        v.as_i64().ok_or_else(|| self.err("", format!("expected an integer, found {}", kind_of(v))))
    }

    fn bool(&self, v: &Value) -> Result<bool, SceneError> {
        v.as_bool().ok_or_else(|| self.err("", format!("expected a boolean, found {}", kind_of(v))))
    }

    fn str(&self, v: &Value) -> Result<String, SceneError> {
        v.as_str().map(str::to_string).ok_or_else(|| self.err("", format!("expected a string, found {}", kind_of(v))))
    }

    fn point(&mut self, v: &Value, need_z: bool) -> Result<Point, SceneError> {
        let m = self.obj(v)?;
        let x = self.with(format_args!(".x"), |w| w.f64(w.req_here(m, "x")?))?;
        let y = self.with(format_args!(".y"), |w| w.f64(w.req_here(m, "y")?))?;
        let z = match m.get("z") {
            Some(z) => Some(self.with(format_args!(".z"), |w| w.f64(z))?),
            None if need_z => return Err(self.err(".z", LEGACY_MISSING)),
            None => None,
        };
        Ok(Point { x, y, z })
    }

    /// Like `req`, but the key is already part of the path.
    fn req_here<'v>(&self, m: &'v Map<String, Value>, key: &str) -> Result<&'v Value, SceneError> {
        m.get(key).ok_or_else(|| self.err("", "missing"))
    }

    /// A per-step array: exactly 91 entries, or (lenient) 1..=91 padded by holding the last.
    fn steps<T: Clone>(
        &mut self,
        m: &Map<String, Value>,
        key: &str,
        lenient: bool,
        mut each: impl FnMut(&mut Self, &Value) -> Result<T, SceneError>,
    ) -> Result<Vec<T>, SceneError> {
        self.with(format_args!(".{key}"), |w| {
            let a = w.arr(w.req_here(m, key)?)?;
            if a.len() != LOG_STEPS && !(lenient && !a.is_empty() && a.len() < LOG_STEPS) {
                return Err(w.err("", format!("expected {LOG_STEPS} entries, found {}", a.len())));
            }
            let mut out = Vec::with_capacity(LOG_STEPS);
            for (i, v) in a.iter().enumerate() {
                out.push(w.with(format_args!("[{i}]"), |w| each(w, v))?);
            }
            Ok(out)
        })
    }
}

/// Load and validate a scene file.
pub fn load_scene_file(path: &Path, opts: LoadOptions) -> Result<SceneFile, SceneError> {
    let file = path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_else(|| path.display().to_string());
    let bytes = std::fs::read(path).map_err(|source| SceneError::Io { file: file.clone(), source })?;
    parse_scene(&file, &bytes, opts)
}

/// Parse and validate scene bytes; `file` is the name used in errors.
pub fn parse_scene(file: &str, bytes: &[u8], opts: LoadOptions) -> Result<SceneFile, SceneError> {
    let root: Value = match serde_json::from_slice(bytes) {
        Ok(v) => v,
        Err(e) => {
            // Python's json module writes NaN/Infinity as bare tokens. They are not JSON, but a
            // path is more useful than "line 1 column 90210": mark them and reject them below.
            let marked = mark_non_finite(bytes)
                .ok_or_else(|| SceneError::Json { file: file.to_string(), msg: e.to_string() })?;
            serde_json::from_slice(&marked)
                .map_err(|_| SceneError::Json { file: file.to_string(), msg: e.to_string() })?
        }
    };
    let lenient = opts.lenient;
    let mut w = Walker { file, path: String::new() };
    let m = w.obj(&root)?;
    let name = match m.get("name") {
        Some(v) => w.with(format_args!("name"), |w| w.str(v))?,
        None if lenient => file.to_string(),
        None => return Err(w.err("name", LEGACY_MISSING)),
    };
    let scenario_id = match m.get("scenario_id") {
        Some(v) => Some(w.with(format_args!("scenario_id"), |w| w.str(v))?),
        None if lenient => None,
        None => return Err(w.err("scenario_id", LEGACY_MISSING)),
    };
    let objects_v = w.with(format_args!("objects"), |w| w.arr(w.req_here(m, "objects")?).cloned())?;
    let mut objects = Vec::with_capacity(objects_v.len());
    for (i, ov) in objects_v.iter().enumerate() {
        objects.push(w.with(format_args!("objects[{i}]"), |w| object(w, ov, lenient))?);
    }
    let roads_v = w.with(format_args!("roads"), |w| w.arr(w.req_here(m, "roads")?).cloned())?;
    if roads_v.is_empty() {
        return Err(w.err("roads", "no roads: a scene needs at least one road element"));
    }
    let mut roads = Vec::with_capacity(roads_v.len());
    for (i, rv) in roads_v.iter().enumerate() {
        roads.push(w.with(format_args!("roads[{i}]"), |w| road(w, rv, lenient))?);
    }
    let tl_states = m.get("tl_states").cloned().unwrap_or(Value::Object(Map::new()));
    let (sdc_track_index, metadata_extra) = match m.get("metadata") {
        Some(mv) => w.with(format_args!("metadata"), |w| {
            let mm = w.obj(mv)?;
            let sdc = match mm.get("sdc_track_index") {
                Some(v) => Some(w.with(format_args!(".sdc_track_index"), |w| w.i64(v))?),
                None if lenient => None,
                None => return Err(w.err(".sdc_track_index", LEGACY_MISSING)),
            };
            let extra = mm
                .iter()
                .filter(|(k, _)| k.as_str() != "sdc_track_index")
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect();
            Ok((sdc, extra))
        })?,
        None if lenient => (None, Map::new()),
        None => return Err(w.err("metadata", "missing (use --lenient for legacy files without metadata)")),
    };
    if let Some(sdc) = sdc_track_index
        && (sdc < 0 || sdc as usize >= objects.len())
    {
        return Err(w.err(
            "metadata.sdc_track_index",
            format!("{sdc} is out of range: the scene has {} objects", objects.len()),
        ));
    }
    Ok(SceneFile { name, scenario_id, objects, roads, tl_states, sdc_track_index, metadata_extra })
}

fn object(w: &mut Walker<'_>, v: &Value, lenient: bool) -> Result<ObjectRecord, SceneError> {
    let m = w.obj(v)?;
    let position = w.steps(m, "position", lenient, |w, v| w.point(v, !lenient))?;
    let heading = w.steps(m, "heading", lenient, |w, v| w.f64(v))?;
    let velocity = w.steps(m, "velocity", lenient, |w, v| {
        let p = w.point(v, false)?;
        Ok([p.x, p.y])
    })?;
    let valid = w.steps(m, "valid", lenient, |w, v| w.bool(v))?;
    let n = position.len();
    if heading.len() != n || velocity.len() != n || valid.len() != n {
        return Err(w.err(
            "",
            format!(
                "position, heading, velocity and valid differ in length ({n}, {}, {}, {})",
                heading.len(),
                velocity.len(),
                valid.len()
            ),
        ));
    }
    let dim = |key: &str, w: &mut Walker<'_>| -> Result<f64, SceneError> {
        w.with(format_args!(".{key}"), |w| {
            let x = w.f64(w.req_here(m, key)?)?;
            if x < 0.0 {
                Err(w.err("", format!("must be ≥ 0, found {x}")))
            } else if x > MAX_OBJECT_SIZE_M {
                Err(w.err("", format!("must be ≤ {MAX_OBJECT_SIZE_M:.0} m (a long bus is about 25 m), found {x}")))
            } else {
                Ok(x)
            }
        })
    };
    let width = dim("width", w)?;
    let length = dim("length", w)?;
    let height = match m.get("height") {
        Some(_) => Some(dim("height", w)?),
        None if lenient => None,
        None => return Err(w.err(".height", LEGACY_MISSING)),
    };
    let goal = w.with(format_args!(".goalPosition"), |w| {
        let g = w.req_here(m, "goalPosition")?;
        w.point(g, false)
    })?;
    let kind = w.with(format_args!(".type"), |w| w.str(w.req_here(m, "type")?))?;
    if !matches!(kind.as_str(), "vehicle" | "pedestrian" | "cyclist" | "unset" | "other") {
        return Err(w.err(
            ".type",
            format!("unknown object type {kind:?} (expected vehicle, pedestrian, cyclist, unset or other)"),
        ));
    }
    let id = match m.get("id") {
        Some(v) => Some(w.with(format_args!(".id"), |w| w.i64(v))?),
        None if lenient => None,
        None => return Err(w.err(".id", LEGACY_MISSING)),
    };
    let mark_as_expert = match m.get("mark_as_expert") {
        Some(v) => Some(w.with(format_args!(".mark_as_expert"), |w| w.bool(v))?),
        None => None,
    };
    Ok(ObjectRecord { position, width, length, height, heading, velocity, valid, goal, kind, id, mark_as_expert })
}

fn road(w: &mut Walker<'_>, v: &Value, lenient: bool) -> Result<RoadRecord, SceneError> {
    let m = w.obj(v)?;
    let geometry = w.with(format_args!(".geometry"), |w| {
        let a = w.arr(w.req_here(m, "geometry")?)?;
        if a.is_empty() {
            return Err(w.err("", "empty geometry"));
        }
        let mut out = Vec::with_capacity(a.len());
        for (i, p) in a.iter().enumerate() {
            out.push(w.with(format_args!("[{i}]"), |w| w.point(p, false))?);
        }
        Ok(out)
    })?;
    let kind = w.with(format_args!(".type"), |w| w.str(w.req_here(m, "type")?))?;
    if super::RoadType::parse(&kind).is_none() {
        return Err(w.err(".type", format!("unknown road type {kind:?}")));
    }
    let opt_i64 = |key: &str, w: &mut Walker<'_>| -> Result<Option<i64>, SceneError> {
        match m.get(key) {
            Some(v) => Ok(Some(w.with(format_args!(".{key}"), |w| w.i64(v))?)),
            None if lenient => Ok(None),
            None => Err(w.err(&format!(".{key}"), LEGACY_MISSING)),
        }
    };
    let map_element_id = opt_i64("map_element_id", w)?;
    let id = opt_i64("id", w)?;
    Ok(RoadRecord { geometry, kind, map_element_id, id })
}

const NON_FINITE: &str = "\u{1}non-finite:";

/// Replace bare `NaN`, `Infinity` and `-Infinity` tokens outside strings by marker strings.
/// Returns `None` when there are none (the JSON error stands as it is).
fn mark_non_finite(bytes: &[u8]) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(bytes.len() + 64);
    let (mut i, mut in_str, mut found) = (0, false, false);
    while i < bytes.len() {
        let b = bytes[i];
        if in_str {
            out.push(b);
            if b == b'\\' && i + 1 < bytes.len() {
                out.push(bytes[i + 1]);
                i += 1;
            } else if b == b'"' {
                in_str = false;
            }
            i += 1;
            continue;
        }
        if b == b'"' {
            in_str = true;
            out.push(b);
            i += 1;
            continue;
        }
        let rest = &bytes[i..];
        let token = [&b"NaN"[..], b"Infinity", b"-Infinity"].into_iter().find(|t| rest.starts_with(t));
        if let Some(t) = token {
            found = true;
            out.extend_from_slice(b"\"\\u0001non-finite:");
            out.extend_from_slice(t);
            out.push(b'"');
            i += t.len();
        } else {
            out.push(b);
            i += 1;
        }
    }
    found.then_some(out)
}

/// The message for a key that only the legacy format may omit.
const LEGACY_MISSING: &str = "missing (legacy-format files without it load with --lenient)";
