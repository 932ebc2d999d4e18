//! Hand-made scenes for the threat and metrics tests: straight constant-speed log tracks, road
//! edges, and a world built through the real compile → perturb → reset path.

use crate::config::SimConfig;
use crate::perturb::{Perturbation, apply};
use crate::scene::{DT_S, EPISODE_START_STEP, LOG_STEPS, ObjectRecord, Point, RoadRecord, Scene, SceneFile};
use crate::world::World;
use std::sync::Arc;

/// Length and width of every test car, m.
pub(crate) const CAR_L: f64 = 4.5;
pub(crate) const CAR_W: f64 = 2.0;

fn pt(x: f64, y: f64) -> Point {
    Point { x, y, z: Some(0.0) }
}

/// A vehicle driving straight at constant `speed` along `heading`: at log step s its centre is
/// (x0, y0) + speed·(s − 10)·dt·(cos, sin), so it is at (x0, y0) at the episode start. Its goal
/// is its position at step 90.
pub(crate) fn track(x0: f64, y0: f64, heading: f64, speed: f64) -> ObjectRecord {
    let (s, c) = heading.sin_cos();
    let at = |k: usize| {
        let d = speed * (k as f64 - EPISODE_START_STEP as f64) * DT_S as f64;
        pt(x0 + c * d, y0 + s * d)
    };
    ObjectRecord {
        position: (0..LOG_STEPS).map(at).collect(),
        width: CAR_W,
        length: CAR_L,
        height: Some(1.5),
        heading: vec![heading; LOG_STEPS],
        velocity: vec![[speed * c, speed * s]; LOG_STEPS],
        valid: vec![true; LOG_STEPS],
        goal: at(90),
        kind: "vehicle".into(),
        id: None,
        mark_as_expert: None,
    }
}

/// A road edge through `points`.
pub(crate) fn edge(points: &[(f64, f64)]) -> RoadRecord {
    RoadRecord {
        geometry: points.iter().map(|&(x, y)| pt(x, y)).collect(),
        kind: "road_edge".into(),
        map_element_id: None,
        id: None,
    }
}

/// A road edge far from everything (a scene needs one usable road).
pub(crate) fn far_edge() -> RoadRecord {
    edge(&[(0.0, 1000.0), (10.0, 1000.0)])
}

/// Compile a scene; object 0 is the ego.
pub(crate) fn scene(mut objects: Vec<ObjectRecord>, roads: Vec<RoadRecord>) -> Arc<Scene> {
    for (i, o) in objects.iter_mut().enumerate() {
        o.id = Some(i as i64);
    }
    let file = SceneFile {
        name: "test".into(),
        scenario_id: None,
        objects,
        roads,
        tl_states: serde_json::Value::Object(Default::default()),
        sdc_track_index: Some(0),
        metadata_extra: Default::default(),
    };
    match Scene::compile(&file, "test", "test.json") {
        Ok(s) => Arc::new(s),
        Err(e) => panic!("test scene does not compile: {e}"),
    }
}

/// A world for `scene` under `z`, reset, with the default simulator config.
pub(crate) fn world(scene: &Arc<Scene>, z: &Perturbation) -> World {
    match apply(scene, z) {
        Ok(init) => World::new(SimConfig::default(), &init),
        Err(e) => panic!("perturbation does not apply: {e}"),
    }
}

/// Raw scene coordinates → the centred simulator frame.
pub(crate) fn local(scene: &Scene, x: f64, y: f64) -> [f32; 2] {
    [(x - scene.origin[0]) as f32, (y - scene.origin[1]) as f32]
}

/// Overwrite object `j`'s state (velocity along the heading).
pub(crate) fn set_state(w: &mut World, j: usize, x: f32, y: f32, heading: f32, speed: f32) {
    let (s, c) = heading.sin_cos();
    w.x[j] = x;
    w.y[j] = y;
    w.heading[j] = heading;
    w.speed[j] = speed;
    w.vx[j] = speed * c;
    w.vy[j] = speed * s;
}
