//! The live status page on the coordinator's HTTP side (`coordinator.http_addr`): `GET /` is
//! one self-contained HTML page (its script and styles are in the binary; nothing is fetched
//! from elsewhere) that polls `GET /api/status` every two seconds and draws:
//!
//! - the workers (role, name, the host their Join came from, how trajectories travel, time
//!   since they joined, lease left) and the supervisor's restarts per role;
//! - the version, env steps against the budget, env-steps/s and elapsed time;
//! - live curves of the mean return, goal rate, at-fault collision rate, Δξ and λ over env
//!   steps (the rows of `metrics.csv` this coordinator has seen, thinned to
//!   [`crate::state::HISTORY_POINTS`]);
//! - the latest Δξ histogram, and the top-ξ entries of B, each with a render of its perturbed
//!   scene at t₀ (`GET /scene/{rank}.png`: the objects z moves outlined, the ego's logged
//!   route drawn).

use std::sync::Arc;

use serde_json::{Value, json};
use tpsp_sim::perturb::apply;
use tpsp_sim::render::{Frame, RenderOptions, Trace, render, with_caption, world_boxes};
use tpsp_sim::scene::{LOG_STEPS, ObjectLogs};
use tpsp_sim::source::SceneSource;

use crate::buffer::BufferEntry;
use crate::http::role_name;
use crate::rundir::DXI_HIST_RANGE;
use crate::state::Core;

/// The page, served as it is.
pub const PAGE: &str = include_str!("status.html");

/// How many of B's top entries the page lists (and `/scene/{rank}.png` serves).
pub const TOP_ENTRIES: usize = 6;

/// The width of a scene render on the page (pixels), and half the side of the square around
/// the ego's start that it shows (m).
const RENDER_PX: u32 = 360;
const VIEW_HALF_M: f32 = 50.0;

/// How trajectories leave or reach a worker of `role` (shared memory is the only trajectory
/// transport built; the perturber takes no trajectories).
fn transport(role: tpsp_proto::v1::Role) -> &'static str {
    match role {
        tpsp_proto::v1::Role::Actor | tpsp_proto::v1::Role::Learner => "shm (iceoryx2)",
        _ => "none (gRPC only)",
    }
}

/// A finite value as JSON, `null` otherwise (JSON has no NaN).
fn num(x: f64) -> Value {
    if x.is_finite() { json!(x) } else { Value::Null }
}

/// The page's data: `/api/status`. `restarts` are the supervisor's counts per role.
pub fn status_json(core: &Core, restarts: &[(String, u64)]) -> Value {
    let lease_s = core.cfg.coordinator.lease_ms as f64 / 1000.0;
    let mut members: Vec<_> = core.members.iter().collect();
    members.sort_by_key(|(id, _)| **id);
    let workers: Vec<Value> = members
        .iter()
        .map(|(id, m)| {
            json!({
                "id": id,
                "role": role_name(m.role),
                "name": m.name,
                "host": m.peer.clone().unwrap_or_else(|| "—".into()),
                "transport": transport(m.role),
                "up_s": num(m.joined.elapsed().as_secs_f64()),
                "lease_left_s": num((lease_s - m.last_seen.elapsed().as_secs_f64()).max(0.0)),
            })
        })
        .collect();
    let history: Vec<Value> = core
        .history
        .rows
        .iter()
        .map(|r| {
            let p = r.perturber.as_ref();
            json!({
                "version": r.version,
                "env_steps": r.env_steps,
                "return": num(r.mean_return),
                "goal": num(r.goal_rate),
                "at_fault": num(r.collision_at_fault),
                "delta_xi": p.filter(|p| p.reports > 0).map_or(Value::Null, |p| num(p.delta_xi)),
                "lambda": p.map_or(Value::Null, |p| num(p.lambda)),
            })
        })
        .collect();
    let hist = core
        .history
        .rows
        .iter()
        .rev()
        .find_map(|r| r.perturber.as_ref().filter(|p| p.reports > 0 && !p.delta_xi_hist.is_empty()))
        .map_or(Value::Null, |p| {
            json!({"lo": DXI_HIST_RANGE.0, "hi": DXI_HIST_RANGE.1, "counts": p.delta_xi_hist, "reports": p.reports})
        });
    let top: Vec<Value> = core.buffer.as_ref().map_or_else(Vec::new, |b| {
        b.top(TOP_ENTRIES)
            .enumerate()
            .map(|(rank, e)| {
                json!({"rank": rank, "scene_id": e.scene_id, "xi_per": num(e.xi_per as f64), "delta_xi": num(e.dxi as f64),
                       "version": e.version, "z": e.z})
            })
            .collect()
    });
    let row = core.last_row();
    json!({
        "run_id": core.run_id,
        "version": core.latest_version(),
        "env_steps": core.env_steps,
        "budget": core.cfg.run.env_steps,
        "elapsed_s": num(core.started.elapsed().as_secs_f64()),
        "sps": num(row.sps),
        "stopping": core.stopping,
        "workers": workers,
        "restarts": restarts.iter().map(|(r, n)| json!({"role": r, "restarts": n})).collect::<Vec<_>>(),
        "history": history,
        "delta_xi_hist": hist,
        "buffer": {
            "size": core.buffer.as_ref().map_or(0, |b| b.len()),
            "capacity": core.buffer.as_ref().map_or(0, |b| b.capacity()),
            "p_buffer": num(core.p_buffer() as f64),
            "top": top,
        },
    })
}

/// B's entry of `rank` (0 = highest ξ_per) and the scene source, taken under the core's lock
/// so that the render runs without it.
pub fn entry_for_render(core: &Core, rank: usize) -> Option<(BufferEntry, Arc<SceneSource>)> {
    let e = core.buffer.as_ref()?.top(rank + 1).nth(rank)?.clone();
    Some((e, core.source()))
}

/// A PNG of `entry`'s perturbed scene at t₀: every present object's box, the objects z moves
/// outlined, the ego's logged route, and a caption with the scene id, ξ_per, Δξ and z.
pub fn render_entry(entry: &BufferEntry, source: &SceneSource) -> anyhow::Result<Vec<u8>> {
    let scene = source.get(entry.scene_index as usize)?;
    let init = apply(&scene, &entry.z)?;
    let w = tpsp_sim::world::World::new(tpsp_sim::SimConfig::default(), &init);
    let o = &scene.objects;
    let ego = w.ego_obj();
    let moved: Vec<u32> = entry.z.objects().iter().map(|p| p.obj).collect();
    let boxes = world_boxes(&w, &moved);
    let route: Vec<[f32; 2]> =
        (0..LOG_STEPS).map(|k| ObjectLogs::at(ego, k)).filter(|&i| o.valid[i]).map(|i| [o.x[i], o.y[i]]).collect();
    let frame = Frame { title: entry.scene_id.clone(), boxes, traces: vec![Trace { points: route, is_ego: true }] };
    // A square window around the ego's start: the scene near the ego, at a legible scale.
    let (ex, ey) = (w.x[ego], w.y[ego]);
    let view = Some([ex - VIEW_HALF_M, ey - VIEW_HALF_M, ex + VIEW_HALF_M, ey + VIEW_HALF_M]);
    let img = render(&scene, &frame, &RenderOptions { size_px: RENDER_PX, view })?;
    let objs = entry.z.objects();
    let range = |f: &dyn Fn(&tpsp_sim::perturb::ObjectPerturbation) -> f32| {
        let lo = objs.iter().map(f).fold(f32::INFINITY, f32::min);
        let hi = objs.iter().map(f).fold(f32::NEG_INFINITY, f32::max);
        (lo, hi)
    };
    let ((dv0, dv1), (dt0, dt1)) = (range(&|p| 100.0 * p.dv), range(&|p| p.dt_s));
    let e = &entry.z.ego;
    let caption = [
        entry.scene_id.clone(),
        format!("xi_per {:.3}  dxi {:+.3}  (v{})", entry.xi_per, entry.dxi, entry.version),
        if objs.is_empty() {
            "z moves no object".to_string()
        } else {
            format!("z: {} objects, dv {dv0:+.0}..{dv1:+.0}%, dt {dt0:+.1}..{dt1:+.1} s", objs.len())
        },
        format!("ego: ds {:+.1} m, dd {:+.1} m, dv {:+.1} m/s", e.ds_m, e.dd_m, e.dv_mps),
    ];
    let img = with_caption(&img, &caption)?;
    Ok(img.encode_png()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tpsp_sim::perturb::{EgoPerturbation, ObjectPerturbation, Perturbation};

    #[test]
    fn an_entry_renders_as_a_png() {
        let source = SceneSource::parse("gen:car_following@0..2").unwrap();
        let z = Perturbation::new(&[ObjectPerturbation { obj: 1, dv: -0.2, dt_s: 0.5 }], EgoPerturbation::default())
            .unwrap();
        let e = BufferEntry { scene_id: source.id(1).unwrap(), scene_index: 1, z, xi_per: 0.8, dxi: 0.2, version: 7 };
        let png = render_entry(&e, &source).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        // An index past the source is an error, not a panic.
        assert!(render_entry(&BufferEntry { scene_index: 99, ..e }, &source).is_err());
    }
}
