//! The raw GPUDrive JSON scene, as written on disk, and its writer.
//!
//! [`SceneFile`] keeps every value exactly as parsed (f64, optional keys stay optional, skipped
//! object and road types are kept), so load → write → load is exact. The simulator never reads
//! it directly: [`super::Scene::compile`] turns it into centred structure-of-arrays state.

use serde_json::{Map, Value};

/// Number of log steps in a scene (9.1 s at 10 Hz).
pub const LOG_STEPS: usize = 91;

/// One log point. `z` is optional because the legacy format omits it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: Option<f64>,
}

/// One object record (`objects[i]`).
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectRecord {
    pub position: Vec<Point>,
    pub width: f64,
    pub length: f64,
    pub height: Option<f64>,
    pub heading: Vec<f64>,
    pub velocity: Vec<[f64; 2]>,
    pub valid: Vec<bool>,
    pub goal: Point,
    /// The raw `type` string: vehicle | pedestrian | cyclist | unset | other.
    pub kind: String,
    pub id: Option<i64>,
    pub mark_as_expert: Option<bool>,
}

/// One road record (`roads[i]`).
#[derive(Clone, Debug, PartialEq)]
pub struct RoadRecord {
    pub geometry: Vec<Point>,
    /// The raw `type` string: road_edge | road_line | lane | crosswalk | speed_bump | stop_sign | driveway.
    pub kind: String,
    pub map_element_id: Option<i64>,
    pub id: Option<i64>,
}

/// A whole scene file.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneFile {
    pub name: String,
    pub scenario_id: Option<String>,
    pub objects: Vec<ObjectRecord>,
    pub roads: Vec<RoadRecord>,
    /// `tl_states`, kept verbatim (always `{}` in the converted WOMD scenes).
    pub tl_states: Value,
    /// `metadata.sdc_track_index`; `None` only for lenient legacy files.
    pub sdc_track_index: Option<i64>,
    /// Any other `metadata` keys (`objects_of_interest`, `tracks_to_predict`, …), kept verbatim.
    pub metadata_extra: Map<String, Value>,
}

fn num(v: f64) -> Value {
    // The loader rejects non-finite values, so this never yields null for a loaded scene.
    serde_json::Number::from_f64(v).map(Value::Number).unwrap_or(Value::Null)
}

fn point(p: &Point) -> Value {
    let mut m = Map::new();
    m.insert("x".into(), num(p.x));
    m.insert("y".into(), num(p.y));
    if let Some(z) = p.z {
        m.insert("z".into(), num(z));
    }
    Value::Object(m)
}

impl SceneFile {
    /// The scene as a JSON value in GPUDrive's format.
    pub fn to_json(&self) -> Value {
        let mut root = Map::new();
        root.insert("name".into(), Value::String(self.name.clone()));
        if let Some(s) = &self.scenario_id {
            root.insert("scenario_id".into(), Value::String(s.clone()));
        }
        let objects = self
            .objects
            .iter()
            .map(|o| {
                let mut m = Map::new();
                m.insert("position".into(), Value::Array(o.position.iter().map(point).collect()));
                m.insert("width".into(), num(o.width));
                m.insert("length".into(), num(o.length));
                if let Some(h) = o.height {
                    m.insert("height".into(), num(h));
                }
                m.insert("heading".into(), Value::Array(o.heading.iter().map(|&h| num(h)).collect()));
                m.insert(
                    "velocity".into(),
                    Value::Array(
                        o.velocity
                            .iter()
                            .map(|v| {
                                let mut vm = Map::new();
                                vm.insert("x".into(), num(v[0]));
                                vm.insert("y".into(), num(v[1]));
                                Value::Object(vm)
                            })
                            .collect(),
                    ),
                );
                m.insert("valid".into(), Value::Array(o.valid.iter().map(|&b| Value::Bool(b)).collect()));
                m.insert("goalPosition".into(), point(&o.goal));
                m.insert("type".into(), Value::String(o.kind.clone()));
                if let Some(id) = o.id {
                    m.insert("id".into(), Value::from(id));
                }
                if let Some(e) = o.mark_as_expert {
                    m.insert("mark_as_expert".into(), Value::Bool(e));
                }
                Value::Object(m)
            })
            .collect();
        root.insert("objects".into(), Value::Array(objects));
        let roads = self
            .roads
            .iter()
            .map(|r| {
                let mut m = Map::new();
                m.insert("geometry".into(), Value::Array(r.geometry.iter().map(point).collect()));
                m.insert("type".into(), Value::String(r.kind.clone()));
                if let Some(id) = r.map_element_id {
                    m.insert("map_element_id".into(), Value::from(id));
                }
                if let Some(id) = r.id {
                    m.insert("id".into(), Value::from(id));
                }
                Value::Object(m)
            })
            .collect();
        root.insert("roads".into(), Value::Array(roads));
        root.insert("tl_states".into(), self.tl_states.clone());
        if self.sdc_track_index.is_some() || !self.metadata_extra.is_empty() {
            let mut meta = Map::new();
            if let Some(i) = self.sdc_track_index {
                meta.insert("sdc_track_index".into(), Value::from(i));
            }
            for (k, v) in &self.metadata_extra {
                meta.insert(k.clone(), v.clone());
            }
            root.insert("metadata".into(), Value::Object(meta));
        }
        Value::Object(root)
    }

    /// Serialise to a JSON string. Floats are written in their shortest exact form, so reading
    /// the result back gives bit-identical values.
    pub fn to_json_string(&self) -> String {
        // Serialising a `Value` cannot fail.
        serde_json::to_string(&self.to_json()).unwrap_or_default()
    }

    /// Write the scene to `path`.
    pub fn write(&self, path: &std::path::Path) -> std::io::Result<()> {
        std::fs::write(path, self.to_json_string())
    }
}
