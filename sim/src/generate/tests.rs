//! Generator tests: every family × 100 seeds parses strictly, round-trips exactly, compiles,
//! and its logs are feasible and collision-free; generation is deterministic.

use super::*;
use crate::math::Obb;
use crate::scene::{LoadOptions, Scene, parse_scene};
use rayon::prelude::*;

const SEEDS: u64 = 100;
const DT: f32 = 0.1;

fn wrap(a: f32) -> f32 {
    crate::math::wrap_angle(a)
}

/// A bounding box and the road-edge segments inside it.
type EdgeChunk = ([f32; 4], Vec<([f32; 2], [f32; 2])>);

/// Road-edge segments of the raw file, centred like the compiled scene, in chunks with boxes.
fn edge_chunks(file: &SceneFile, origin: [f64; 2]) -> Vec<EdgeChunk> {
    let mut out = Vec::new();
    for r in file.roads.iter().filter(|r| r.kind == "road_edge") {
        let pts: Vec<[f32; 2]> =
            r.geometry.iter().map(|p| [(p.x - origin[0]) as f32, (p.y - origin[1]) as f32]).collect();
        for chunk in pts.windows(2).collect::<Vec<_>>().chunks(8) {
            let mut bb = [f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY];
            for w in chunk {
                for p in w.iter() {
                    bb = [bb[0].min(p[0]), bb[1].min(p[1]), bb[2].max(p[0]), bb[3].max(p[1])];
                }
            }
            out.push((bb, chunk.iter().map(|w| (w[0], w[1])).collect()));
        }
    }
    out
}

fn obb(s: &Scene, i: usize, t: usize) -> Obb {
    let o = &s.objects;
    let k = crate::scene::ObjectLogs::at(i, t);
    Obb::new(o.x[k], o.y[k], o.heading[k], o.length[i], o.width[i])
}

/// What one scene looked like.
#[derive(Clone, Copy, Debug)]
struct Stats {
    attempts: usize,
    background: usize,
    /// The ego's lowest speed over its initial speed.
    min_speed_ratio: f32,
    /// The ego's hardest deceleration.
    max_decel: f32,
}

/// Check one generated scene.
fn check_scene(family: Family, seed: u64, cfg: &GenConfig) -> Stats {
    let (file, report) = generate_detailed(family, seed, cfg);
    let name = format!("gen/{}/{seed}", family.as_str());
    assert_eq!(file.name, name);
    assert_eq!(file.scenario_id.as_deref(), Some(name.as_str()));
    assert_eq!(file.tl_states, Value::Object(Map::new()));
    let json = file.to_json_string();
    let parsed = parse_scene(&name, json.as_bytes(), LoadOptions::default()).unwrap_or_else(|e| panic!("{name}: {e}"));
    assert!(parsed == file, "{name}: round trip differs");
    let scene = Scene::compile(&parsed, name.clone(), &name).unwrap_or_else(|e| panic!("{name}: {e}"));
    let sdc = file.sdc_track_index.unwrap() as usize;
    assert_eq!(scene.sdc_idx, sdc, "{name}: every object is kept");
    let ego = &file.objects[sdc];
    assert_eq!(ego.kind, "vehicle");
    assert!((4.5..=5.0).contains(&ego.length) && (1.9..=2.1).contains(&ego.width), "{name}: ego size");
    assert!(report.hazards >= 1, "{name}: hazard dropped");
    assert!(report.background <= cfg.num_background);
    for &w in &report.lane_widths {
        assert!((3.5..=3.8).contains(&w), "{name}: lane width {w}");
    }

    // Records: ids, lengths, z, heights, goals.
    let mut ids: Vec<i64> = file.objects.iter().map(|o| o.id.unwrap()).collect();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), file.objects.len(), "{name}: object ids unique");
    let mut rids: Vec<i64> = file.roads.iter().map(|r| r.id.unwrap()).collect();
    rids.sort_unstable();
    rids.dedup();
    assert_eq!(rids.len(), file.roads.len(), "{name}: road ids unique");
    for o in &file.objects {
        assert!(o.position.len() == 91 && o.heading.len() == 91 && o.velocity.len() == 91 && o.valid.len() == 91);
        assert!(o.valid.iter().all(|&v| v) && o.position.iter().all(|p| p.z == Some(0.0)) && o.height.is_some());
        assert_eq!(o.goal, o.position[90 - super::GOAL_LEAD_STEPS]);
        if o.kind == "pedestrian" {
            assert!((0.6..=0.9).contains(&o.length) && (0.6..=0.9).contains(&o.width));
        }
    }
    for r in &file.roads {
        assert!(r.map_element_id.is_some() && r.geometry.len() >= 2);
        if r.kind != "crosswalk" {
            for w in r.geometry.windows(2) {
                let d = (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
                assert!(d <= 2.1 && d > 0.1, "{name}: road point spacing {d}");
            }
        }
    }
    let kinds = |k: &str| file.roads.iter().filter(|r| r.kind == k).count();
    assert!(kinds("road_edge") >= 2 && kinds("lane") >= 1, "{name}: map");
    if family == Family::PedestrianCrossing {
        assert_eq!(kinds("crosswalk"), 1);
        assert!(file.objects.iter().any(|o| o.kind == "pedestrian"));
    }

    // Kinematics of every object, from the compiled (centred f32) logs.
    let o = &scene.objects;
    for i in 0..o.num_objects {
        let vehicle = o.kind[i] == crate::scene::ObjectType::Vehicle;
        for t in 0..90 {
            let (a, b) = (crate::scene::ObjectLogs::at(i, t), crate::scene::ObjectLogs::at(i, t + 1));
            let (va, vb) = (o.vx[a].hypot(o.vy[a]), o.vx[b].hypot(o.vy[b]));
            assert!(((vb - va) / DT).abs() <= 8.0 + 0.05, "{name}: object {i} step {t}: accel {}", (vb - va) / DT);
            let yaw = wrap(o.heading[b] - o.heading[a]) / DT;
            if vehicle {
                assert!(yaw.abs() <= 1.0 + 1e-3, "{name}: object {i} step {t}: yaw rate {yaw}");
            }
            // Velocity is the derivative of position: the chord speed is the mean speed.
            let (dx, dy) = ((o.x[b] - o.x[a]) / DT, (o.y[b] - o.y[a]) / DT);
            let (mx, my) = (0.5 * (o.vx[a] + o.vx[b]), 0.5 * (o.vy[a] + o.vy[b]));
            assert!((dx - mx).hypot(dy - my) < 0.1, "{name}: object {i} step {t}: velocity vs position");
            if va > 0.5 {
                let dir = o.vy[a].atan2(o.vx[a]);
                assert!(wrap(dir - o.heading[a]).abs() < 1e-3, "{name}: object {i} step {t}: heading vs motion");
            }
        }
    }

    // Overlaps: the ego against every object, and every pair of objects (the generator keeps
    // background traffic clear of everything), with a bounding-circle prefilter.
    let n = o.num_objects;
    for t in 0..91 {
        let boxes: Vec<Obb> = (0..n).map(|i| obb(&scene, i, t)).collect();
        for i in 0..n {
            for j in i + 1..n {
                let (a, b) = (&boxes[i], &boxes[j]);
                let r = a.radius() + b.radius();
                let (dx, dy) = (a.cx - b.cx, a.cy - b.cy);
                if dx * dx + dy * dy <= r * r {
                    assert!(!a.intersects(b), "{name}: objects {i} and {j} overlap at step {t} (ego {sdc})");
                }
            }
        }
    }
    // Road edges: no vehicle box touches a road-edge segment.
    let edges = edge_chunks(&file, scene.origin);
    for i in (0..n).filter(|&i| o.kind[i] == crate::scene::ObjectType::Vehicle) {
        for t in 0..91 {
            let b = obb(&scene, i, t);
            let r = b.radius();
            for (bb, segs) in &edges {
                if b.cx + r < bb[0] || b.cx - r > bb[2] || b.cy + r < bb[1] || b.cy - r > bb[3] {
                    continue;
                }
                for &(p, q) in segs {
                    assert!(
                        !b.intersects_segment(p, q),
                        "{name}: object {i} (ego {sdc}) touches a road edge at step {t}"
                    );
                }
            }
        }
    }
    // Lane widths from the geometry: a point 10 % along each lane centreline lies half a lane
    // width from the nearest edge or line.
    let lines: Vec<[[f64; 2]; 2]> = file
        .roads
        .iter()
        .filter(|r| r.kind == "road_edge" || r.kind == "road_line")
        .flat_map(|r| r.geometry.windows(2).map(|w| [[w[0].x, w[0].y], [w[1].x, w[1].y]]).collect::<Vec<_>>())
        .collect();
    for lane in file.roads.iter().filter(|r| r.kind == "lane") {
        let p = lane.geometry[lane.geometry.len() / 10];
        let d = lines.iter().map(|s| seg_dist([p.x, p.y], s[0], s[1])).fold(f64::INFINITY, f64::min);
        assert!((1.74..=1.91).contains(&d), "{name}: half lane width {d}");
    }
    let k0 = crate::scene::ObjectLogs::at(scene.sdc_idx, 0);
    let v0 = o.vx[k0].hypot(o.vy[k0]);
    let vmin = (0..91).map(|t| {
        let k = crate::scene::ObjectLogs::at(scene.sdc_idx, t);
        o.vx[k].hypot(o.vy[k])
    });
    let min_speed_ratio = vmin.fold(f32::INFINITY, f32::min) / v0;
    let max_decel = (0..90)
        .map(|t| {
            let (a, b) =
                (crate::scene::ObjectLogs::at(scene.sdc_idx, t), crate::scene::ObjectLogs::at(scene.sdc_idx, t + 1));
            (o.vx[a].hypot(o.vy[a]) - o.vx[b].hypot(o.vy[b])) / DT
        })
        .fold(0.0f32, f32::max);
    Stats { attempts: report.attempts, background: report.background, min_speed_ratio, max_decel }
}

fn seg_dist(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (abx, aby) = (b[0] - a[0], b[1] - a[1]);
    let len2 = abx * abx + aby * aby;
    let t = if len2 > 0.0 { (((p[0] - a[0]) * abx + (p[1] - a[1]) * aby) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (p[0] - a[0] - t * abx).hypot(p[1] - a[1] - t * aby)
}

#[test]
fn every_family_is_valid_feasible_and_collision_free() {
    for family in Family::ALL {
        let st: Vec<Stats> =
            (0..SEEDS).into_par_iter().map(|seed| check_scene(family, seed, &GenConfig::default())).collect();
        let n = st.len() as f32;
        let retried = st.iter().filter(|s| s.attempts > 1).count();
        let background = st.iter().map(|s| s.background).sum::<usize>() as f32 / n;
        let mean_ratio = st.iter().map(|s| s.min_speed_ratio).sum::<f32>() / n;
        // How much the hazard must slow the expert down, at least, in most scenes.
        let ratio = match family {
            Family::CutIn | Family::Merge => 0.95,
            _ => 0.8,
        };
        let slowed = st.iter().filter(|s| s.min_speed_ratio < ratio).count();
        let decel = st.iter().map(|s| s.max_decel).sum::<f32>() / n;
        eprintln!(
            "{:20} retried {retried:3}  background {background:.2}  ego min/initial speed {mean_ratio:.2}  slowed {slowed:3}  mean max decel {decel:.2}",
            family.as_str()
        );
        // The hazard makes the expert slow down in most scenes.
        assert!(slowed as u64 >= SEEDS / 2, "{}: the ego slowed in only {slowed} of {SEEDS} scenes", family.as_str());
    }
}

#[test]
fn generation_is_deterministic() {
    let cfg = GenConfig::default();
    for family in Family::ALL {
        for seed in [0u64, 1, 17, 12345, u64::MAX] {
            let a = generate(family, seed, &cfg);
            let b = generate(family, seed, &cfg);
            assert!(a == b, "{} {seed}", family.as_str());
            assert_eq!(a.to_json_string(), b.to_json_string());
        }
        assert!(generate(family, 1, &cfg) != generate(family, 2, &cfg));
    }
}

#[test]
fn family_names_and_background_count() {
    for f in Family::ALL {
        assert_eq!(Family::parse(f.as_str()), Some(f));
    }
    assert_eq!(Family::parse("highway"), None);
    for family in Family::ALL {
        let (bare, none) = generate_detailed(family, 3, &GenConfig { num_background: 0 });
        assert_eq!(none.background, 0);
        // The ego's expert log and the placement do not depend on the background traffic.
        let full = generate(family, 3, &GenConfig::default());
        let ego = |f: &SceneFile| {
            let o = &f.objects[f.sdc_track_index.unwrap() as usize];
            (o.position.clone(), o.heading.clone(), o.velocity.clone(), o.length, o.width)
        };
        assert!(ego(&bare) == ego(&full), "{}", family.as_str());
        assert!(bare.roads == full.roads);
        let total: usize = (0..10).map(|s| generate_detailed(family, s, &GenConfig::default()).1.background).sum();
        assert!(total >= 30, "{}: only {total} background vehicles in 10 scenes", family.as_str());
    }
}

#[test]
fn dense_traffic_stays_collision_free() {
    let cfg = GenConfig { num_background: 16 };
    let jobs: Vec<(Family, u64)> = Family::ALL.into_iter().flat_map(|f| (0..3).map(move |s| (f, s))).collect();
    let bg: usize = jobs.into_par_iter().map(|(f, s)| check_scene(f, s, &cfg).background).sum();
    assert!(bg >= 15 * 12, "only {bg} background vehicles in 15 dense scenes");
}
