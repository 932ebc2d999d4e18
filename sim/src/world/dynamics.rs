//! Actions and the classic kinematic bicycle (GPUDrive "classic", ARCHITECTURE §4).
//!
//! 13 steering bins × 7 acceleration bins = 91 discrete actions; index = accel_idx·13 +
//! steer_idx. Steering is linspace(−0.6, 0.6, 13) rad *(ours: GPUDrive's ±π grid is
//! degenerate under tan)*; acceleration is linspace(−4, 4, 7) m/s².

use crate::scene::DT_S;

pub const NUM_STEER: usize = 13;
pub const NUM_ACCEL: usize = 7;
pub const NUM_ACTIONS: usize = NUM_STEER * NUM_ACCEL;
pub const MAX_STEER_RAD: f32 = 0.6;
pub const MAX_ACCEL_MPS2: f32 = 4.0;

/// Steering angle of steer bin `i`.
#[inline]
pub fn steer_of(i: usize) -> f32 {
    -MAX_STEER_RAD + 2.0 * MAX_STEER_RAD * i as f32 / (NUM_STEER - 1) as f32
}

/// Acceleration of accel bin `i`.
#[inline]
pub fn accel_of(i: usize) -> f32 {
    -MAX_ACCEL_MPS2 + 2.0 * MAX_ACCEL_MPS2 * i as f32 / (NUM_ACCEL - 1) as f32
}

/// Acceleration of accel bin `i` when the lowest bin brakes at `max_brake` m/s²
/// (`sim.max_brake_mps2`; at [`MAX_ACCEL_MPS2`] this is [`accel_of`]).
#[inline]
pub fn accel_of_with(i: usize, max_brake: f32) -> f32 {
    if i == 0 { -max_brake } else { accel_of(i) }
}

/// (accel m/s², steering rad) of an action index; out-of-range indices clamp to the last.
#[inline]
pub fn decode_action(a: u16) -> (f32, f32) {
    let a = (a as usize).min(NUM_ACTIONS - 1);
    (accel_of(a / NUM_STEER), steer_of(a % NUM_STEER))
}

/// [`decode_action`] with the lowest acceleration bin braking at `max_brake` m/s²
/// (`sim.max_brake_mps2`; see [`accel_of_with`]).
#[inline]
pub fn decode_action_with(a: u16, max_brake: f32) -> (f32, f32) {
    let a = (a as usize).min(NUM_ACTIONS - 1);
    (accel_of_with(a / NUM_STEER, max_brake), steer_of(a % NUM_STEER))
}

/// The action index nearest to (accel, steer).
pub fn encode_action(accel: f32, steer: f32) -> u16 {
    let ai = (((accel + MAX_ACCEL_MPS2) / (2.0 * MAX_ACCEL_MPS2) * (NUM_ACCEL - 1) as f32).round() as i64)
        .clamp(0, NUM_ACCEL as i64 - 1) as usize;
    let si = (((steer + MAX_STEER_RAD) / (2.0 * MAX_STEER_RAD) * (NUM_STEER - 1) as f32).round() as i64)
        .clamp(0, NUM_STEER as i64 - 1) as usize;
    (ai * NUM_STEER + si) as u16
}

/// Kinematic state of a controlled agent.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct KinState {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
    pub speed: f32,
}

/// One classic bicycle step with wheelbase `length`:
/// v̄ = v + ½a·dt; β = atan(½ tan δ); pos += v̄(cos(ψ+β), sin(ψ+β))·dt;
/// ψ += v̄·cos β·tan δ / L · dt; v += a·dt, clamped to ≥ 0.
#[inline]
pub fn bicycle_step(s: &mut KinState, accel: f32, steer: f32, length: f32) {
    // When braking would stop the car within the step, integrate only up to the stop: the
    // mean speed over the step is then v·t_stop / (2·dt), never negative (a fix over the plain
    // formula, which would roll the car backwards).
    let v_end = s.speed + accel * DT_S;
    let v_mid = if v_end >= 0.0 { s.speed + 0.5 * accel * DT_S } else { 0.5 * s.speed * (s.speed / -accel) / DT_S };
    let tan_d = steer.tan();
    let beta = (0.5 * tan_d).atan();
    let (sb, cb) = (s.heading + beta).sin_cos();
    s.x += v_mid * cb * DT_S;
    s.y += v_mid * sb * DT_S;
    s.heading = crate::math::wrap_angle(s.heading + v_mid * beta.cos() * tan_d / length.max(0.1) * DT_S);
    s.speed = (s.speed + accel * DT_S).max(0.0);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_grid() {
        assert_eq!(NUM_ACTIONS, 91);
        assert_eq!(steer_of(0), -0.6);
        assert!((steer_of(6)).abs() < 1e-7);
        assert_eq!(accel_of(6), 4.0);
        for a in 0..NUM_ACTIONS as u16 {
            let (acc, st) = decode_action(a);
            assert_eq!(encode_action(acc, st), a);
        }
    }

    #[test]
    fn straight_line_constant_accel() {
        let mut s = KinState { x: 0.0, y: 0.0, heading: 0.0, speed: 10.0 };
        for _ in 0..10 {
            bicycle_step(&mut s, 2.0, 0.0, 4.5);
        }
        // x = v t + ½ a t² = 10 + 1 = 11
        assert!((s.x - 11.0).abs() < 1e-4, "{}", s.x);
        assert!((s.speed - 12.0).abs() < 1e-5);
        assert_eq!(s.y, 0.0);
    }

    #[test]
    fn speed_never_negative_and_braking_stops_forward() {
        let mut s = KinState { speed: 0.2, ..Default::default() };
        bicycle_step(&mut s, -4.0, 0.0, 4.5);
        assert_eq!(s.speed, 0.0);
        // Stops after 0.05 s having covered ½·0.2·0.05 = 0.005 m.
        assert!((s.x - 0.005).abs() < 1e-6, "{}", s.x);
        let x = s.x;
        bicycle_step(&mut s, -4.0, 0.3, 4.5);
        assert_eq!(s.x, x, "a stopped car braking stays put");
    }
}
