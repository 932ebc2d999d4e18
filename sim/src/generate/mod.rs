//! The deterministic scene generator (ARCHITECTURE §3, *ours*).
//!
//! [`generate`] builds a GPUDrive-format [`SceneFile`] for a scenario [`Family`] and a seed.
//! Every scene has road edges, lane lines and lane centrelines (points every ~2 m, lane width
//! 3.5–3.8 m), an ego vehicle whose log is a collision-free expert path that reacts to the
//! family's hazard, and background traffic. Trajectories are speed profiles integrated along
//! arc-length paths (|a| ≤ 7.5 m/s², smooth headings, velocity = d position / dt). Scenes are
//! built in a local frame and then rotated and offset by a few hundred metres, so that loading
//! exercises centring. The same `(family, seed, config)` always gives a bit-identical scene.
//!
//! Layout: [`kin`] (paths, profiles, tracks), [`plan`] (the lane speed planner), [`road`]
//! (geometry), [`check`] (overlap and edge checks, background traffic), and the families in
//! [`highway`] (car following, cut-in, merge) and [`urban`] (intersection, pedestrian crossing).

mod check;
mod highway;
mod kin;
mod plan;
mod road;
mod urban;

#[cfg(test)]
mod tests;

use crate::rng::Rng;
use crate::scene::{LOG_STEPS, ObjectRecord, Point, RoadRecord, SceneFile};
use check::{EdgeIndex, LaneSpec, add_background, collide};
use kin::Track;
use road::RoadPoly;
use serde_json::{Map, Value};

/// A scenario family.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    /// A lead vehicle in the ego's lane brakes hard.
    CarFollowing,
    /// A vehicle from an adjacent lane cuts in close in front of the ego.
    CutIn,
    /// A vehicle from an on-ramp merges into the ego's lane.
    Merge,
    /// Crossing traffic passes through an intersection the ego approaches.
    Intersection,
    /// A pedestrian crosses on a crosswalk in front of the ego.
    PedestrianCrossing,
}

impl Family {
    pub const ALL: [Family; 5] =
        [Family::CarFollowing, Family::CutIn, Family::Merge, Family::Intersection, Family::PedestrianCrossing];

    /// Parse a family name (`car_following`, `cut_in`, `merge`, `intersection`,
    /// `pedestrian_crossing`).
    pub fn parse(s: &str) -> Option<Family> {
        Family::ALL.into_iter().find(|f| f.as_str() == s)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Family::CarFollowing => "car_following",
            Family::CutIn => "cut_in",
            Family::Merge => "merge",
            Family::Intersection => "intersection",
            Family::PedestrianCrossing => "pedestrian_crossing",
        }
    }

    fn salt(self) -> u64 {
        match self {
            Family::CarFollowing => 0x11,
            Family::CutIn => 0x22,
            Family::Merge => 0x33,
            Family::Intersection => 0x44,
            Family::PedestrianCrossing => 0x55,
        }
    }
}

/// Generator settings.
#[derive(Clone, Debug)]
pub struct GenConfig {
    /// number of background vehicles (default 6)
    pub num_background: usize,
}

impl Default for GenConfig {
    fn default() -> Self {
        GenConfig { num_background: 6 }
    }
}

/// What a family builder returns: the map, the ego (track 0) and its hazard tracks, and the
/// lanes open to background traffic, all in the local frame.
#[derive(Debug)]
pub(crate) struct Built {
    pub roads: Vec<RoadPoly>,
    /// `tracks[0]` is the ego; the rest are the hazard's objects.
    pub tracks: Vec<Track>,
    pub lanes: Vec<LaneSpec>,
    pub lane_widths: Vec<f64>,
}

/// Internal facts about a generated scene, for tests.
#[derive(Clone, Debug)]
#[cfg_attr(not(test), allow(dead_code))]
pub(crate) struct GenReport {
    /// Builder attempts used (1 = the first draw was collision-free).
    pub attempts: usize,
    /// Hazard objects kept.
    pub hazards: usize,
    /// Background vehicles kept.
    pub background: usize,
    pub lane_widths: Vec<f64>,
}

/// Builder attempts before falling back to dropping the conflicting hazard objects.
const MAX_ATTEMPTS: usize = 8;

fn build(family: Family, rng: &mut Rng) -> Built {
    match family {
        Family::CarFollowing => highway::car_following(rng),
        Family::CutIn => highway::cut_in(rng),
        Family::Merge => highway::merge(rng),
        Family::Intersection => urban::intersection(rng),
        Family::PedestrianCrossing => urban::pedestrian_crossing(rng),
    }
}

/// Indices of hazard tracks that overlap the ego, an earlier hazard or a road edge.
fn bad_hazards(b: &Built, edges: &EdgeIndex) -> Vec<usize> {
    let mut bad = Vec::new();
    for i in 1..b.tracks.len() {
        let tr = &b.tracks[i];
        let hit = edges.touches(tr) || (0..i).any(|j| !bad.contains(&j) && collide(&b.tracks[j], tr));
        if hit {
            bad.push(i);
        }
    }
    bad
}

/// Generate a scene and report how it went.
pub(crate) fn generate_detailed(family: Family, seed: u64, cfg: &GenConfig) -> (SceneFile, GenReport) {
    let base = seed ^ family.salt().wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut attempt = 0;
    let (mut built, edges) = loop {
        let mut rng = Rng::stream(base, attempt as u64);
        let mut b = build(family, &mut rng);
        let edges = EdgeIndex::new(&b.roads);
        let bad = bad_hazards(&b, &edges);
        attempt += 1;
        if bad.is_empty() {
            break (b, edges);
        }
        if attempt >= MAX_ATTEMPTS {
            for &i in bad.iter().rev() {
                b.tracks.remove(i);
            }
            break (b, edges);
        }
    };
    let hazards = built.tracks.len() - 1;
    let mut rng = Rng::stream(base, 1000);
    add_background(&mut rng, cfg.num_background, &built.lanes, &mut built.tracks, &edges);
    let report = GenReport {
        attempts: attempt,
        hazards,
        background: built.tracks.len() - 1 - hazards,
        lane_widths: built.lane_widths.clone(),
    };
    // The placement has its own stream, so it does not depend on the background draws.
    (to_file(family, seed, &built, hazards, &mut Rng::stream(base, 2000)), report)
}

/// Generate the scene of `family` for `seed`: `gen/<family>/<seed>`.
pub fn generate(family: Family, seed: u64, cfg: &GenConfig) -> SceneFile {
    generate_detailed(family, seed, cfg).0
}

/// The goal is where the log is this many steps (1 s) before its end *(ours)*. With the goal at
/// the log's last position (as in the real scenes) the expert itself enters the 2 m goal radius
/// only at step 74–80 of the episode's 80, so a policy a few per cent slower than its log over
/// the whole episode never reaches it (issue #15 note). The logged route (EP) still runs to
/// the end.
pub const GOAL_LEAD_STEPS: usize = 10;

/// Round to `1/scale` so the JSON stays short (values are still exact after a round trip).
fn q(x: f64, scale: f64) -> f64 {
    (x * scale).round() / scale
}

fn wrap(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let r = a.rem_euclid(tau);
    if r > std::f64::consts::PI { r - tau } else { r }
}

/// Place the local scene in raw coordinates (rotation plus an offset of a few hundred metres),
/// order the objects and write the records.
fn to_file(family: Family, seed: u64, b: &Built, hazards: usize, rng: &mut Rng) -> SceneFile {
    let rot = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
    let sign = |r: &mut Rng| if r.below(2) == 0 { -1.0 } else { 1.0 };
    let off = [sign(rng) * rng.range(200.0, 900.0), sign(rng) * rng.range(200.0, 900.0)];
    let (sn, cs) = rot.sin_cos();
    let place = |x: f64, y: f64| Point {
        x: q(off[0] + cs * x - sn * y, 1e4),
        y: q(off[1] + sn * x + cs * y, 1e4),
        z: Some(0.0),
    };

    // A random order of the objects, so the ego is not always first.
    let mut order: Vec<usize> = (0..b.tracks.len()).collect();
    for i in (1..order.len()).rev() {
        order.swap(i, rng.below(i as u64 + 1) as usize);
    }
    let id_base = 1 + rng.below(5000) as i64;
    let mut objects = Vec::with_capacity(order.len());
    let mut sdc = 0;
    let mut interest = Vec::new();
    for (k, &i) in order.iter().enumerate() {
        let tr = &b.tracks[i];
        let id = id_base + k as i64;
        if i == 0 {
            sdc = k;
        } else if i <= hazards {
            interest.push(Value::from(id));
        }
        let position: Vec<Point> = (0..LOG_STEPS).map(|t| place(tr.x[t], tr.y[t])).collect();
        let heading: Vec<f64> = tr.h.iter().map(|&h| q(wrap(h + rot), 1e6)).collect();
        let velocity: Vec<[f64; 2]> = (0..LOG_STEPS)
            .map(|t| [q(tr.v[t] * (tr.h[t] + rot).cos(), 1e4), q(tr.v[t] * (tr.h[t] + rot).sin(), 1e4)])
            .collect();
        let goal = position[LOG_STEPS - 1 - GOAL_LEAD_STEPS];
        objects.push(ObjectRecord {
            position,
            width: q(tr.dims.width, 1e3),
            length: q(tr.dims.length, 1e3),
            height: Some(q(tr.dims.height, 1e3)),
            heading,
            velocity,
            valid: vec![true; LOG_STEPS],
            goal,
            kind: if tr.vru { "pedestrian" } else { "vehicle" }.to_string(),
            id: Some(id),
            mark_as_expert: None,
        });
    }
    let roads = b
        .roads
        .iter()
        .enumerate()
        .map(|(i, r)| RoadRecord {
            geometry: r.pts.iter().map(|p| place(p[0], p[1])).collect(),
            kind: r.kind.as_str().to_string(),
            map_element_id: Some(r.elem),
            id: Some(10_000 + i as i64),
        })
        .collect();
    let name = format!("gen/{}/{}", family.as_str(), seed);
    let mut metadata_extra = Map::new();
    metadata_extra.insert("objects_of_interest".into(), Value::Array(interest));
    SceneFile {
        name: name.clone(),
        scenario_id: Some(name),
        objects,
        roads,
        tl_states: Value::Object(Map::new()),
        sdc_track_index: Some(sdc as i64),
        metadata_extra,
    }
}
