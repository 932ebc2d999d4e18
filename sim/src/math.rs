//! Math aliases and small geometry helpers shared by the simulator (one place, as in parry).
//!
//! World coordinates are metres in f32, centred on the scene mean (raw WOMD values reach
//! ±8000 m, which f32 cannot hold to centimetres). Angles are radians.

use parry2d::math::{Pose, Vec2};
use parry2d::query::details::{
    distance_cuboid_cuboid, intersection_test_cuboid_cuboid, intersection_test_cuboid_segment,
};
use parry2d::shape::{Cuboid, Segment};

/// Wrap an angle to (−π, π].
#[inline]
pub fn wrap_angle(a: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    // Fast path: one add or subtract covers every angle the dynamics produce.
    if a > -PI && a <= PI {
        return a;
    }
    if a > PI && a <= PI + TAU {
        return a - TAU;
    }
    if a <= -PI && a > -PI - TAU {
        return a + TAU;
    }
    let two_pi = TAU;
    let mut r = a % two_pi;
    if r > std::f32::consts::PI {
        r -= two_pi;
    } else if r <= -std::f32::consts::PI {
        r += two_pi;
    }
    r
}

/// An oriented box: centre, heading and half extents (length along the heading).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Obb {
    pub cx: f32,
    pub cy: f32,
    pub heading: f32,
    pub half_len: f32,
    pub half_wid: f32,
}

impl Obb {
    #[inline]
    pub fn new(cx: f32, cy: f32, heading: f32, length: f32, width: f32) -> Self {
        Self { cx, cy, heading, half_len: 0.5 * length, half_wid: 0.5 * width }
    }

    /// Radius of the bounding circle.
    #[inline]
    pub fn radius(&self) -> f32 {
        (self.half_len * self.half_len + self.half_wid * self.half_wid).sqrt()
    }

    #[inline]
    fn pose(&self) -> Pose {
        Pose::new(Vec2::new(self.cx, self.cy), self.heading)
    }

    #[inline]
    fn cuboid(&self) -> Cuboid {
        Cuboid::new(Vec2::new(self.half_len, self.half_wid))
    }

    /// The four corners, counter-clockwise from front-left.
    pub fn corners(&self) -> [[f32; 2]; 4] {
        let (s, c) = self.heading.sin_cos();
        let (fx, fy) = (c * self.half_len, s * self.half_len);
        let (lx, ly) = (-s * self.half_wid, c * self.half_wid);
        [
            [self.cx + fx + lx, self.cy + fy + ly],
            [self.cx - fx + lx, self.cy - fy + ly],
            [self.cx - fx - lx, self.cy - fy - ly],
            [self.cx + fx - lx, self.cy + fy - ly],
        ]
    }

    /// Exact overlap test (parry2d SAT on cuboids).
    #[inline]
    pub fn intersects(&self, other: &Obb) -> bool {
        let dx = other.cx - self.cx;
        let dy = other.cy - self.cy;
        let r = self.radius() + other.radius();
        if dx * dx + dy * dy > r * r {
            return false;
        }
        let pos12 = self.pose().inv_mul(&other.pose());
        intersection_test_cuboid_cuboid(&pos12, &self.cuboid(), &other.cuboid())
    }

    /// Box-to-box distance, 0 when they overlap (parry2d).
    #[inline]
    pub fn distance(&self, other: &Obb) -> f32 {
        let pos12 = self.pose().inv_mul(&other.pose());
        distance_cuboid_cuboid(&pos12, &self.cuboid(), &other.cuboid()).max(0.0)
    }

    /// Does the box touch the segment a–b (a zero-width segment)?
    #[inline]
    pub fn intersects_segment(&self, a: [f32; 2], b: [f32; 2]) -> bool {
        let pose = self.pose();
        let la = pose.inverse_transform_point(Vec2::new(a[0], a[1]));
        let lb = pose.inverse_transform_point(Vec2::new(b[0], b[1]));
        intersection_test_cuboid_segment(&Pose::IDENTITY, &self.cuboid(), &Segment::new(la, lb))
    }
}

/// Distance from point p to segment a–b.
#[inline]
pub fn point_segment_distance(p: [f32; 2], a: [f32; 2], b: [f32; 2]) -> f32 {
    let (abx, aby) = (b[0] - a[0], b[1] - a[1]);
    let (apx, apy) = (p[0] - a[0], p[1] - a[1]);
    let len2 = abx * abx + aby * aby;
    let t = if len2 > 0.0 { ((apx * abx + apy * aby) / len2).clamp(0.0, 1.0) } else { 0.0 };
    let (dx, dy) = (apx - t * abx, apy - t * aby);
    (dx * dx + dy * dy).sqrt()
}

/// Distance from an oriented box to a segment: 0 when they touch, otherwise the smallest
/// distance between the segment and the box outline (corners against the segment, segment
/// ends against the box edges).
pub fn obb_segment_distance(obb: &Obb, a: [f32; 2], b: [f32; 2]) -> f32 {
    if obb.intersects_segment(a, b) {
        return 0.0;
    }
    let c = obb.corners();
    let mut d = f32::INFINITY;
    for i in 0..4 {
        d = d.min(point_segment_distance(c[i], a, b));
        let (e0, e1) = (c[i], c[(i + 1) % 4]);
        d = d.min(point_segment_distance(a, e0, e1));
        d = d.min(point_segment_distance(b, e0, e1));
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_range() {
        for a in [-10.0f32, -3.2, 0.0, 3.2, 7.0, 100.0] {
            let w = wrap_angle(a);
            assert!(w > -std::f32::consts::PI - 1e-6 && w <= std::f32::consts::PI + 1e-6);
            assert!(
                ((w - a) / std::f32::consts::TAU).fract().abs() < 1e-4
                    || ((w - a) / std::f32::consts::TAU).fract().abs() > 1.0 - 1e-4
            );
        }
    }

    #[test]
    fn obb_overlap_and_distance() {
        let a = Obb::new(0.0, 0.0, 0.0, 4.0, 2.0);
        let b = Obb::new(5.0, 0.0, 0.0, 4.0, 2.0);
        assert!(!a.intersects(&b));
        assert!((a.distance(&b) - 1.0).abs() < 1e-5);
        let c = Obb::new(3.9, 0.0, 0.3, 4.0, 2.0);
        assert!(a.intersects(&c));
        assert_eq!(a.distance(&c), 0.0);
        // rotated 90°: extends 1 m along x
        let d = Obb::new(3.5, 0.0, std::f32::consts::FRAC_PI_2, 4.0, 2.0);
        assert!(!a.intersects(&d));
        assert!((a.distance(&d) - 0.5).abs() < 1e-5);
    }

    #[test]
    fn obb_segment() {
        let a = Obb::new(0.0, 0.0, 0.0, 4.0, 2.0);
        assert!(a.intersects_segment([-5.0, 0.5], [5.0, 0.5]));
        assert!(!a.intersects_segment([-5.0, 1.5], [5.0, 1.5]));
        assert!((obb_segment_distance(&a, [-5.0, 1.5], [5.0, 1.5]) - 0.5).abs() < 1e-5);
        assert!((obb_segment_distance(&a, [3.0, -5.0], [3.0, 5.0]) - 1.0).abs() < 1e-5);
    }
}
