//! Kinematics for the generator: arc-length paths, speed-profile integration and sampled tracks.
//!
//! Every trajectory is a path parametrised by arc length `s` plus a speed profile integrated at
//! 10 Hz with piecewise-constant acceleration, so positions, speeds and headings are mutually
//! consistent by construction (velocity is the path tangent times the speed).

use crate::math::Obb;
use crate::scene::LOG_STEPS;

/// Log step length in seconds.
pub(crate) const DT: f64 = 0.1;
/// Hardest deceleration any profile may use (the tests allow 8 m/s²).
pub(crate) const A_MIN: f64 = -7.5;
/// Strongest acceleration any profile may use.
pub(crate) const A_MAX: f64 = 3.0;

/// One integration step with constant acceleration `a` (clamped so the speed stops at zero).
#[inline]
pub(crate) fn step(s: f64, v: f64, a: f64) -> (f64, f64) {
    let a = a.clamp(A_MIN, A_MAX).max(-v / DT);
    (s + v * DT + 0.5 * a * DT * DT, (v + a * DT).max(0.0))
}

/// Integrate a speed profile from `(s0, v0)`: `accel(step, s, v)` gives the acceleration applied
/// from that step to the next. Returns arc length and speed for all 91 steps.
pub(crate) fn integrate(s0: f64, v0: f64, mut accel: impl FnMut(usize, f64, f64) -> f64) -> (Vec<f64>, Vec<f64>) {
    let mut s = Vec::with_capacity(LOG_STEPS);
    let mut v = Vec::with_capacity(LOG_STEPS);
    let (mut cs, mut cv) = (s0, v0.max(0.0));
    for t in 0..LOG_STEPS {
        s.push(cs);
        v.push(cv);
        let a = accel(t, cs, cv);
        (cs, cv) = step(cs, cv, a);
    }
    (s, v)
}

/// A local 2-D frame: origin and direction of its `u` axis (`d` points to the left).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Frame {
    pub o: [f64; 2],
    pub th: f64,
}

impl Frame {
    pub(crate) fn new(o: [f64; 2], th: f64) -> Frame {
        Frame { o, th }
    }
    /// World point at longitudinal `u` and lateral `d`.
    #[inline]
    pub(crate) fn at(&self, u: f64, d: f64) -> [f64; 2] {
        let (s, c) = self.th.sin_cos();
        [self.o[0] + u * c - d * s, self.o[1] + u * s + d * c]
    }
}

/// A lateral offset profile `d(u)`: cosine blends between knots `(u, d)`, constant outside.
#[derive(Clone, Debug)]
pub(crate) struct Offsets {
    pub knots: Vec<[f64; 2]>,
}

impl Offsets {
    /// Offset and slope `d'(u)` at `u`.
    pub(crate) fn eval(&self, u: f64) -> (f64, f64) {
        let k = &self.knots;
        let Some(first) = k.first() else { return (0.0, 0.0) };
        if u <= first[0] {
            return (first[1], 0.0);
        }
        for w in k.windows(2) {
            let (a, b) = (w[0], w[1]);
            if u < b[0] && b[0] > a[0] {
                let span = b[0] - a[0];
                let tau = (u - a[0]) / span;
                let dd = b[1] - a[1];
                let pi = std::f64::consts::PI;
                return (a[1] + dd * 0.5 * (1.0 - (pi * tau).cos()), dd * pi / (2.0 * span) * (pi * tau).sin());
            }
        }
        (k[k.len() - 1][1], 0.0)
    }
}

/// A path parametrised by arc length from its start.
#[derive(Clone, Debug)]
pub(crate) enum Path {
    /// A straight line from `o` in direction `th`.
    Line(Frame),
    /// A curve `frame.at(u, d(u))` for `u ≥ u0`, with a tabulated arc length.
    Offset(OffsetPath),
}

/// The tabulated form of an offset curve.
#[derive(Clone, Debug)]
pub(crate) struct OffsetPath {
    frame: Frame,
    offsets: Offsets,
    u0: f64,
    du: f64,
    s_tab: Vec<f64>,
}

impl OffsetPath {
    /// Tabulate the arc length of the curve over `[u0, u1]`; beyond `u1` it runs straight.
    pub(crate) fn new(frame: Frame, offsets: Offsets, u0: f64, u1: f64) -> OffsetPath {
        let du = 0.25;
        let n = (((u1 - u0) / du).ceil().max(1.0)) as usize;
        let mut s_tab = Vec::with_capacity(n + 1);
        let mut s = 0.0;
        s_tab.push(0.0);
        for k in 0..n {
            let (_, sl) = offsets.eval(u0 + (k as f64 + 0.5) * du);
            s += du * (1.0 + sl * sl).sqrt();
            s_tab.push(s);
        }
        OffsetPath { frame, offsets, u0, du, s_tab }
    }

    /// Arc length at parameter `u`.
    pub(crate) fn s_of_u(&self, u: f64) -> f64 {
        let x = (u - self.u0) / self.du;
        if x <= 0.0 {
            return x * self.du;
        }
        let n = self.s_tab.len() - 1;
        let i = x.floor() as usize;
        if i >= n {
            return self.s_tab[n] + (x - n as f64) * self.du;
        }
        let f = x - i as f64;
        self.s_tab[i] + f * (self.s_tab[i + 1] - self.s_tab[i])
    }

    fn u_of_s(&self, s: f64) -> f64 {
        let n = self.s_tab.len() - 1;
        if s <= 0.0 {
            return self.u0 + s;
        }
        if s >= self.s_tab[n] {
            return self.u0 + n as f64 * self.du + (s - self.s_tab[n]);
        }
        let i = self.s_tab.partition_point(|&x| x <= s).saturating_sub(1).min(n - 1);
        let span = self.s_tab[i + 1] - self.s_tab[i];
        let f = if span > 0.0 { (s - self.s_tab[i]) / span } else { 0.0 };
        self.u0 + (i as f64 + f) * self.du
    }
}

impl Path {
    /// Position and heading at arc length `s`.
    pub(crate) fn pose(&self, s: f64) -> [f64; 3] {
        match self {
            Path::Line(f) => {
                let p = f.at(s, 0.0);
                [p[0], p[1], f.th]
            }
            Path::Offset(op) => {
                let u = op.u_of_s(s);
                let (d, sl) = op.offsets.eval(u);
                let p = op.frame.at(u, d);
                [p[0], p[1], op.frame.th + sl.atan()]
            }
        }
    }
}

/// Object dimensions.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Dims {
    pub length: f64,
    pub width: f64,
    pub height: f64,
}

/// A sampled 91-step trajectory in the local (generation) frame.
#[derive(Clone, Debug)]
pub(crate) struct Track {
    /// Pedestrian (a vulnerable road user) rather than a vehicle.
    pub vru: bool,
    pub dims: Dims,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub h: Vec<f64>,
    pub v: Vec<f64>,
}

impl Track {
    /// Sample `path` at the arc lengths `s` with speeds `v`.
    pub(crate) fn new(path: &Path, s: &[f64], v: &[f64], dims: Dims, vru: bool) -> Track {
        let n = s.len();
        let (mut x, mut y, mut h) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
        for &si in s {
            let p = path.pose(si);
            x.push(p[0]);
            y.push(p[1]);
            h.push(p[2]);
        }
        Track { vru, dims, x, y, h, v: v.to_vec() }
    }

    /// Bounding-circle radius.
    pub(crate) fn radius(&self) -> f64 {
        0.5 * self.dims.length.hypot(self.dims.width)
    }

    /// The oriented box at step `t`, grown by `inflate` metres in length and width.
    pub(crate) fn obb(&self, t: usize, inflate: f64) -> Obb {
        Obb::new(
            self.x[t] as f32,
            self.y[t] as f32,
            self.h[t] as f32,
            (self.dims.length + inflate) as f32,
            (self.dims.width + inflate) as f32,
        )
    }

    /// Box corners at step `t` (f64).
    pub(crate) fn corners(&self, t: usize) -> [[f64; 2]; 4] {
        let (s, c) = self.h[t].sin_cos();
        let (hl, hw) = (0.5 * self.dims.length, 0.5 * self.dims.width);
        let (fx, fy) = (c * hl, s * hl);
        let (lx, ly) = (-s * hw, c * hw);
        let (x, y) = (self.x[t], self.y[t]);
        [[x + fx + lx, y + fy + ly], [x - fx + lx, y - fy + ly], [x - fx - lx, y - fy - ly], [x + fx - lx, y + fy - ly]]
    }
}
