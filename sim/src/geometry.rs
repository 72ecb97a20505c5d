//! 2D primitives, distances, closest points and ray intersections (f32, world frame, metres).

use std::f32::consts::{PI, TAU};
use std::ops::{Add, Mul, Neg, Sub};

use serde::{Deserialize, Serialize};

/// Rays do not report hits closer than this (the public code's 1e-5 root threshold).
pub const RAY_EPS: f32 = 1e-5;

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vec2 {
    pub x: f32,
    pub y: f32,
}

impl Vec2 {
    pub const ZERO: Vec2 = Vec2 { x: 0.0, y: 0.0 };

    #[inline]
    pub const fn new(x: f32, y: f32) -> Self {
        Self { x, y }
    }
    /// The unit vector at angle `a`.
    #[inline]
    pub fn from_angle(a: f32) -> Self {
        let (s, c) = a.sin_cos();
        Self { x: c, y: s }
    }
    #[inline]
    pub fn dot(self, o: Vec2) -> f32 {
        self.x * o.x + self.y * o.y
    }
    /// z-component of the 3D cross product.
    #[inline]
    pub fn cross(self, o: Vec2) -> f32 {
        self.x * o.y - self.y * o.x
    }
    #[inline]
    pub fn norm_sq(self) -> f32 {
        self.dot(self)
    }
    #[inline]
    pub fn norm(self) -> f32 {
        self.norm_sq().sqrt()
    }
    #[inline]
    pub fn angle(self) -> f32 {
        self.y.atan2(self.x)
    }
    /// Counter-clockwise rotation by the angle whose cosine and sine are given.
    #[inline]
    pub fn rotate_cs(self, c: f32, s: f32) -> Vec2 {
        Vec2 { x: c * self.x - s * self.y, y: s * self.x + c * self.y }
    }
    /// The left normal (rotated by +90°).
    #[inline]
    pub fn perp(self) -> Vec2 {
        Vec2 { x: -self.y, y: self.x }
    }
}

impl Add for Vec2 {
    type Output = Vec2;
    #[inline]
    fn add(self, o: Vec2) -> Vec2 {
        Vec2 { x: self.x + o.x, y: self.y + o.y }
    }
}
impl Sub for Vec2 {
    type Output = Vec2;
    #[inline]
    fn sub(self, o: Vec2) -> Vec2 {
        Vec2 { x: self.x - o.x, y: self.y - o.y }
    }
}
impl Mul<f32> for Vec2 {
    type Output = Vec2;
    #[inline]
    fn mul(self, k: f32) -> Vec2 {
        Vec2 { x: self.x * k, y: self.y * k }
    }
}
impl Neg for Vec2 {
    type Output = Vec2;
    #[inline]
    fn neg(self) -> Vec2 {
        Vec2 { x: -self.x, y: -self.y }
    }
}

/// Wraps an angle into (−π, π].
#[inline]
pub fn wrap_angle(a: f32) -> f32 {
    if a > -PI && a <= PI {
        return a;
    }
    if a > -3.0 * PI && a <= 3.0 * PI {
        return if a > PI { a - TAU } else { a + TAU };
    }
    let mut w = a % TAU;
    if w > PI {
        w -= TAU;
    } else if w <= -PI {
        w += TAU;
    }
    w
}

/// e^x in plain arithmetic (Cephes' expf: range reduction by ln 2 and a degree-6 polynomial,
/// relative error below 2e-7 on the clamped range), so that loops calling it vectorise and give
/// the same bits on every machine. Inputs below −87 return 0.
#[inline]
pub fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    let underflow = x < -87.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x * LOG2E + 0.5;
    // floor(t) from truncation, corrected for negative t, so no libm call is needed.
    let ti = t as i32;
    let n = ti - ((ti as f32) > t) as i32;
    let nf = n as f32;
    let r = x - nf * C1 - nf * C2;
    let r2 = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * r2 + r + 1.0;
    let scale = f32::from_bits(((n + 127) as u32) << 23);
    if underflow { 0.0 } else { y * scale }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    pub a: Vec2,
    pub b: Vec2,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Circle {
    pub c: Vec2,
    pub r: f32,
}

/// A rectangle centred at `c` with half-extents `half`, rotated by `angle` (radians, CCW).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OrientedBox {
    pub c: Vec2,
    pub half: Vec2,
    pub angle: f32,
}

impl Segment {
    pub fn new(a: Vec2, b: Vec2) -> Self {
        Self { a, b }
    }
    /// The closest point of the segment to `p`.
    #[inline]
    pub fn closest_point(&self, p: Vec2) -> Vec2 {
        let e = self.b - self.a;
        let len2 = e.norm_sq();
        let s = if len2 > 0.0 { ((p - self.a).dot(e) / len2).clamp(0.0, 1.0) } else { 0.0 };
        self.a + e * s
    }
    #[inline]
    pub fn distance(&self, p: Vec2) -> f32 {
        (p - self.closest_point(p)).norm()
    }
    /// Ray parameter t of the first crossing, or +∞. `dir` must be a unit vector.
    #[inline]
    pub fn ray_hit(&self, o: Vec2, dir: Vec2) -> f32 {
        let e = self.b - self.a;
        let denom = dir.cross(e);
        if denom.abs() < 1e-12 {
            return f32::INFINITY;
        }
        let ao = self.a - o;
        let t = ao.cross(e) / denom;
        let s = ao.cross(dir) / denom;
        if t > RAY_EPS && (0.0..=1.0).contains(&s) { t } else { f32::INFINITY }
    }
    /// Centre and radius of a circle that contains the segment.
    pub fn bounding_circle(&self) -> Circle {
        Circle { c: (self.a + self.b) * 0.5, r: (self.b - self.a).norm() * 0.5 }
    }
}

impl Circle {
    pub fn new(c: Vec2, r: f32) -> Self {
        Self { c, r }
    }
    /// Signed distance from `p` to the circle's edge (negative inside).
    #[inline]
    pub fn signed_distance(&self, p: Vec2) -> f32 {
        (p - self.c).norm() - self.r
    }
    /// Ray parameter of the first hit: 0 when the origin is inside the disc, +∞ on a miss.
    #[inline]
    pub fn ray_hit(&self, o: Vec2, dir: Vec2) -> f32 {
        let w = self.c - o;
        let c2 = w.norm_sq() - self.r * self.r;
        if c2 <= 0.0 {
            return 0.0;
        }
        let b = w.dot(dir);
        let disc = b * b - c2;
        if disc < 0.0 {
            return f32::INFINITY;
        }
        let t = b - disc.sqrt();
        if t > RAY_EPS { t } else { f32::INFINITY }
    }
}

impl OrientedBox {
    pub fn new(c: Vec2, half: Vec2, angle: f32) -> Self {
        Self { c, half, angle }
    }
    pub fn axis_aligned(c: Vec2, half: Vec2) -> Self {
        Self { c, half, angle: 0.0 }
    }
    /// `p` in the box frame.
    #[inline]
    fn local_point(&self, p: Vec2) -> Vec2 {
        let (s, c) = self.angle.sin_cos();
        (p - self.c).rotate_cs(c, -s)
    }
    #[inline]
    fn world_point(&self, q: Vec2) -> Vec2 {
        let (s, c) = self.angle.sin_cos();
        q.rotate_cs(c, s) + self.c
    }
    /// Distance from `p` to the box (0 inside).
    #[inline]
    pub fn distance(&self, p: Vec2) -> f32 {
        let q = self.local_point(p);
        let dx = (q.x.abs() - self.half.x).max(0.0);
        let dy = (q.y.abs() - self.half.y).max(0.0);
        (dx * dx + dy * dy).sqrt()
    }
    /// The closest point on the box's boundary to `p` (from inside: the nearest face).
    pub fn closest_boundary_point(&self, p: Vec2) -> Vec2 {
        let q = self.local_point(p);
        let inside = q.x.abs() <= self.half.x && q.y.abs() <= self.half.y;
        let local = if inside {
            if self.half.x - q.x.abs() < self.half.y - q.y.abs() {
                Vec2::new(self.half.x.copysign(q.x), q.y)
            } else {
                Vec2::new(q.x, self.half.y.copysign(q.y))
            }
        } else {
            Vec2::new(q.x.clamp(-self.half.x, self.half.x), q.y.clamp(-self.half.y, self.half.y))
        };
        self.world_point(local)
    }
    /// Ray parameter of the first hit: 0 when the origin is inside, +∞ on a miss (slab method).
    #[inline]
    pub fn ray_hit(&self, o: Vec2, dir: Vec2) -> f32 {
        let (s, c) = self.angle.sin_cos();
        let q = (o - self.c).rotate_cs(c, -s);
        let d = dir.rotate_cs(c, -s);
        let mut t_near = f32::NEG_INFINITY;
        let mut t_far = f32::INFINITY;
        for (qo, dd, h) in [(q.x, d.x, self.half.x), (q.y, d.y, self.half.y)] {
            if dd.abs() < 1e-12 {
                if qo.abs() > h {
                    return f32::INFINITY;
                }
            } else {
                let t1 = (-h - qo) / dd;
                let t2 = (h - qo) / dd;
                t_near = t_near.max(t1.min(t2));
                t_far = t_far.min(t1.max(t2));
            }
        }
        if t_far < t_near || t_far < RAY_EPS {
            f32::INFINITY
        } else if t_near <= 0.0 {
            0.0
        } else {
            t_near
        }
    }
    /// The four corners, counter-clockwise in the box frame.
    pub fn corners(&self) -> [Vec2; 4] {
        let h = self.half;
        [Vec2::new(-h.x, -h.y), Vec2::new(h.x, -h.y), Vec2::new(h.x, h.y), Vec2::new(-h.x, h.y)]
            .map(|q| self.world_point(q))
    }
    pub fn bounding_radius(&self) -> f32 {
        self.half.norm()
    }
}

/// Distance a ray from `o` (inside the room [0,w]×[0,h]) travels before leaving it.
#[inline]
pub fn room_exit(o: Vec2, dir: Vec2, w: f32, h: f32) -> f32 {
    let tx = if dir.x > 0.0 {
        (w - o.x) / dir.x
    } else if dir.x < 0.0 {
        -o.x / dir.x
    } else {
        f32::INFINITY
    };
    let ty = if dir.y > 0.0 {
        (h - o.y) / dir.y
    } else if dir.y < 0.0 {
        -o.y / dir.y
    } else {
        f32::INFINITY
    };
    tx.min(ty).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn fast_exp_matches_std() {
        let mut x = -80.0f32;
        while x < 80.0 {
            let (a, b) = (fast_exp(x), x.exp());
            assert!(((a - b) / b).abs() < 4e-7, "x={x} fast={a} std={b}");
            x += 0.0137;
        }
        assert_eq!(fast_exp(-200.0), 0.0);
        assert_eq!(fast_exp(0.0), 1.0);
    }

    #[test]
    fn wrap_angle_range() {
        assert_eq!(wrap_angle(PI), PI);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-6);
        assert!((wrap_angle(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-6);
        assert!((wrap_angle(-7.0) - (-7.0 + TAU)).abs() < 1e-5);
    }

    #[test]
    fn hand_computed_distances() {
        let s = Segment::new(Vec2::new(0.0, 0.0), Vec2::new(4.0, 0.0));
        assert_eq!(s.distance(Vec2::new(2.0, 3.0)), 3.0);
        assert_eq!(s.distance(Vec2::new(7.0, 4.0)), 5.0);
        let b = OrientedBox::new(Vec2::new(1.0, 1.0), Vec2::new(1.0, 0.5), PI / 2.0);
        // Rotated by 90°: it spans x ∈ [0.5, 1.5], y ∈ [0, 2].
        assert!((b.distance(Vec2::new(3.5, 1.0)) - 2.0).abs() < 1e-6);
        assert!((b.distance(Vec2::new(1.0, 5.0)) - 3.0).abs() < 1e-6);
        assert_eq!(b.distance(Vec2::new(1.0, 1.0)), 0.0);
        let cp = b.closest_boundary_point(Vec2::new(1.2, 1.0));
        assert!((cp.x - 1.5).abs() < 1e-6 && (cp.y - 1.0).abs() < 1e-6, "{cp:?}");
    }

    #[test]
    fn hand_computed_ray_hits() {
        let o = Vec2::new(0.0, 0.0);
        let x = Vec2::new(1.0, 0.0);
        assert!((Circle::new(Vec2::new(5.0, 0.0), 1.0).ray_hit(o, x) - 4.0).abs() < 1e-6);
        // Offset 0.6 from the axis with r = 1: t = 5 − sqrt(1 − 0.36) = 4.2.
        assert!((Circle::new(Vec2::new(5.0, 0.6), 1.0).ray_hit(o, x) - 4.2).abs() < 1e-5);
        assert_eq!(Circle::new(Vec2::new(5.0, 1.2), 1.0).ray_hit(o, x), f32::INFINITY);
        assert_eq!(Circle::new(Vec2::new(-5.0, 0.0), 1.0).ray_hit(o, x), f32::INFINITY);
        let b = OrientedBox::new(Vec2::new(5.0, 0.0), Vec2::new(1.0, 1.0), PI / 4.0);
        assert!((b.ray_hit(o, x) - (5.0 - 2f32.sqrt())).abs() < 1e-5);
        let s = Segment::new(Vec2::new(3.0, -1.0), Vec2::new(3.0, 1.0));
        assert!((s.ray_hit(o, x) - 3.0).abs() < 1e-6);
        assert_eq!(s.ray_hit(o, -x), f32::INFINITY);
        assert!((room_exit(Vec2::new(2.0, 3.0), Vec2::from_angle(PI / 2.0), 12.0, 12.0) - 9.0).abs() < 1e-5);
    }

    proptest! {
        #[test]
        fn closest_point_of_segment_is_nearest(ax in -5f32..5.0, ay in -5f32..5.0, bx in -5f32..5.0,
                by in -5f32..5.0, px in -8f32..8.0, py in -8f32..8.0, s in 0f32..=1.0) {
            let seg = Segment::new(Vec2::new(ax, ay), Vec2::new(bx, by));
            let p = Vec2::new(px, py);
            let d = seg.distance(p);
            let other = seg.a + (seg.b - seg.a) * s;
            prop_assert!(d <= (p - other).norm() + 1e-4);
        }

        #[test]
        fn box_distance_matches_boundary_point(cx in -3f32..3.0, cy in -3f32..3.0, hw in 0.1f32..2.0,
                hh in 0.1f32..2.0, ang in -4f32..4.0, px in -6f32..6.0, py in -6f32..6.0) {
            let b = OrientedBox::new(Vec2::new(cx, cy), Vec2::new(hw, hh), ang);
            let p = Vec2::new(px, py);
            let d = b.distance(p);
            if d > 0.0 {
                let q = b.closest_boundary_point(p);
                prop_assert!(((p - q).norm() - d).abs() < 1e-4);
            }
        }

        /// A hit point lies on the primitive's boundary and along the ray.
        #[test]
        fn ray_hits_lie_on_the_boundary(cx in -6f32..6.0, cy in -6f32..6.0, r in 0.05f32..2.0,
                hw in 0.05f32..2.0, ang in -4f32..4.0, dir in -4f32..4.0) {
            let o = Vec2::ZERO;
            let d = Vec2::from_angle(dir);
            let c = Circle::new(Vec2::new(cx, cy), r);
            let t = c.ray_hit(o, d);
            if t.is_finite() && t > 0.0 {
                prop_assert!(c.signed_distance(o + d * t).abs() < 1e-3);
            }
            let b = OrientedBox::new(Vec2::new(cx, cy), Vec2::new(hw, r), ang);
            let t = b.ray_hit(o, d);
            if t.is_finite() && t > 0.0 {
                let p = o + d * t;
                prop_assert!((b.closest_boundary_point(p) - p).norm() < 1e-3);
            }
        }
    }
}
