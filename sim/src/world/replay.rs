//! Log replay on a warped clock (ARCHITECTURE §3).
//!
//! Object i at episode step k (time t = t₀ + k·dt) is the log interpolated at log time
//! τ = t₀ + (t − t₀ − δt_i)·(1 + δv_i), with velocity scaled by (1 + δv_i), present while τ
//! lies in its valid log span and both log frames around τ are valid (ARCHITECTURE §3 as
//! written). The span includes the log's history before t₀ (1 s in WOMD and in the generated
//! scenes), so a positive δt runs an object that is there at t₀ that much behind its schedule
//! — where the log had it δt earlier — and only an object whose log starts later (or a δt past
//! the history) spawns later. All arithmetic is in log-step units, so with δ = 0 the replay
//! hits log frames exactly and reproduces the log bit for bit.
//!
//! *(An earlier reading clipped the span at t₀, so any δt > 0, however small, took an object
//! that was there at t₀ away until its clock reached t₀, and the spawn gate then kept it out
//! while the ego was within 50 m: small random perturbations (λ = 0.2, σ = e⁻¹) removed 1.55
//! of the 2.9 selected objects at t₀ and lowered ξ by 0.041 on average over 200 generated
//! scenes — G_φ was rewarded for perturbations that delete threats, not create them; issue #16
//! note, `results/issue16/dxi_probe/`.)*

use crate::scene::{EPISODE_START_STEP, LOG_STEPS, ObjectLogs};

/// Replayed state of one object.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ReplayState {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
    pub vx: f32,
    pub vy: f32,
}

/// Log time (in log steps) of episode step `k` for an object with speed scale `dv` and spawn
/// shift `dt_steps` (= δt / dt).
#[inline]
pub fn warped_log_step(k: usize, dv: f32, dt_steps: f32) -> f32 {
    EPISODE_START_STEP as f32 + (k as f32 - dt_steps) * (1.0 + dv)
}

/// Replay object `obj` at episode step `k`. `None` when absent.
#[inline]
pub fn replay(logs: &ObjectLogs, obj: usize, k: usize, dv: f32, dt_steps: f32) -> Option<ReplayState> {
    let tau = warped_log_step(k, dv, dt_steps);
    if !(0.0..=(LOG_STEPS - 1) as f32).contains(&tau) {
        return None;
    }
    log_at(logs, obj, tau, 1.0 + dv)
}

/// The log of object `obj` interpolated at log time `tau` (in log steps, `0 ≤ tau ≤ 90`),
/// velocity scaled by `scale`. `None` unless both frames around `tau` are valid.
#[inline]
pub fn log_at(logs: &ObjectLogs, obj: usize, tau: f32, scale: f32) -> Option<ReplayState> {
    // τ ≥ 0 here, so the truncating cast is the floor.
    let i0 = tau as usize;
    let frac = tau - i0 as f32;
    let fa = logs.frame(obj, i0);
    if !fa.valid {
        return None;
    }
    if frac == 0.0 || i0 + 1 >= LOG_STEPS {
        return Some(ReplayState { x: fa.x, y: fa.y, heading: fa.heading, vx: fa.vx * scale, vy: fa.vy * scale });
    }
    let fb = logs.frame(obj, i0 + 1);
    if !fb.valid {
        return None;
    }
    let lerp = |p: f32, q: f32| p + (q - p) * frac;
    let dh = crate::math::wrap_angle(fb.heading - fa.heading);
    Some(ReplayState {
        x: lerp(fa.x, fb.x),
        y: lerp(fa.y, fb.y),
        heading: crate::math::wrap_angle(fa.heading + dh * frac),
        vx: lerp(fa.vx, fb.vx) * scale,
        vy: lerp(fa.vy, fb.vy) * scale,
    })
}
