//! 2D LiDAR: L rays over 360°, ray i at heading θ − π + i·2π/L (ray 0 points straight back,
//! ray L/2 straight ahead, rays advance counter-clockwise; no duplicated ray).
//!
//! Each primitive is tested only against the rays inside the angular interval its bounding
//! circle subtends, widened by a small margin so that the culled cast equals the brute-force
//! cast bit for bit (both run the same per-ray intersection code).

use std::f32::consts::{PI, TAU};

use rand::{Rng, RngExt};
use rand_distr::{Distribution, StandardNormal};

use crate::geometry::{Circle, OrientedBox, Segment, Vec2, room_exit, wrap_angle};

/// Extra half-width, in radians, added to every culling interval.
const CULL_MARGIN: f32 = 1e-3;

/// The geometry a scan sees. The room, when present, is the rectangle [0,w]×[0,h] the
/// sensor is inside.
#[derive(Clone, Copy, Debug, Default)]
pub struct LidarScene<'a> {
    pub room: Option<(f32, f32)>,
    pub segments: &'a [Segment],
    pub circles: &'a [Circle],
    pub boxes: &'a [OrientedBox],
    /// Leg discs (or body discs in the disc ablation); circles by another name, kept apart so
    /// callers can pass the moving geometry without copying the static one.
    pub legs: &'a [Circle],
}

/// Ray directions relative to the sensor heading, precomputed once.
#[derive(Clone, Debug)]
pub struct Lidar {
    rays: usize,
    range: f32,
    spacing: f32,
    rel_cos: Vec<f32>,
    rel_sin: Vec<f32>,
}

impl Lidar {
    pub fn new(rays: usize, range: f32) -> Self {
        let spacing = TAU / rays as f32;
        let (rel_cos, rel_sin) =
            (0..rays).map(|i| (-PI + i as f32 * spacing).sin_cos()).map(|(s, c)| (c, s)).unzip();
        Self { rays, range, spacing, rel_cos, rel_sin }
    }

    pub fn rays(&self) -> usize {
        self.rays
    }
    pub fn range(&self) -> f32 {
        self.range
    }

    /// World direction of ray `i` for a sensor with heading `(cos θ, sin θ)`.
    #[inline]
    fn dir(&self, i: usize, ct: f32, st: f32) -> Vec2 {
        Vec2::new(self.rel_cos[i], self.rel_sin[i]).rotate_cs(ct, st)
    }

    /// Noiseless ranges, clipped to [0, range], written into `out` (length `rays`).
    pub fn cast(&self, origin: Vec2, theta: f32, scene: &LidarScene<'_>, out: &mut [f32]) {
        assert_eq!(out.len(), self.rays, "output buffer length must equal the ray count");
        let (st, ct) = theta.sin_cos();
        match scene.room {
            Some((w, h)) => {
                for (i, o) in out.iter_mut().enumerate() {
                    *o = room_exit(origin, self.dir(i, ct, st), w, h).min(self.range);
                }
            }
            None => out.fill(self.range),
        }
        for seg in scene.segments {
            self.cast_culled(origin, theta, seg.bounding_circle(), ct, st, out, |o, d| seg.ray_hit(o, d));
        }
        for b in scene.boxes {
            let bound = Circle::new(b.c, b.bounding_radius());
            self.cast_culled(origin, theta, bound, ct, st, out, |o, d| b.ray_hit(o, d));
        }
        for c in scene.circles.iter().chain(scene.legs) {
            self.cast_culled(origin, theta, *c, ct, st, out, |o, d| c.ray_hit(o, d));
        }
    }

    /// Tests every ray against every primitive: the reference the culled cast must equal.
    pub fn cast_brute_force(&self, origin: Vec2, theta: f32, scene: &LidarScene<'_>, out: &mut [f32]) {
        assert_eq!(out.len(), self.rays, "output buffer length must equal the ray count");
        let (st, ct) = theta.sin_cos();
        for (i, o) in out.iter_mut().enumerate() {
            let d = self.dir(i, ct, st);
            let mut t = match scene.room {
                Some((w, h)) => room_exit(origin, d, w, h),
                None => f32::INFINITY,
            };
            for s in scene.segments {
                t = t.min(s.ray_hit(origin, d));
            }
            for b in scene.boxes {
                t = t.min(b.ray_hit(origin, d));
            }
            for c in scene.circles.iter().chain(scene.legs) {
                t = t.min(c.ray_hit(origin, d));
            }
            *o = t.min(self.range);
        }
    }

    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn cast_culled(
        &self,
        origin: Vec2,
        theta: f32,
        bound: Circle,
        ct: f32,
        st: f32,
        out: &mut [f32],
        hit: impl Fn(Vec2, Vec2) -> f32,
    ) {
        let w = bound.c - origin;
        let dist = w.norm();
        if dist - bound.r >= self.range {
            return;
        }
        let (lo, hi) = if dist <= bound.r * 1.0001 + 1e-6 {
            (0isize, self.rays as isize - 1)
        } else {
            let half = (bound.r / dist).asin() + CULL_MARGIN;
            // Angle of the centre measured from ray 0 (θ − π), in [0, 2π).
            let a = wrap_angle(w.angle() - theta + PI).rem_euclid(TAU);
            let lo = ((a - half) / self.spacing).ceil() as isize;
            let hi = ((a + half) / self.spacing).floor() as isize;
            (lo, hi.min(lo + self.rays as isize - 1))
        };
        let n = self.rays as isize;
        for k in lo..=hi {
            let i = k.rem_euclid(n) as usize;
            let t = hit(origin, self.dir(i, ct, st));
            if t < out[i] {
                out[i] = t.min(self.range);
            }
        }
    }
}

/// What happened to one ray in the noise model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize)]
#[repr(u8)]
pub enum RayCorruption {
    #[default]
    None = 0,
    /// Salt: forced to d_max.
    Max = 1,
    /// Pepper: forced to 0.
    Zero = 2,
}

/// Adds N(0, σ²) to every ray, then forces `fraction/2` of the rays to `range` and
/// `fraction/2` to 0 (one uniform draw per ray), then clips to [0, range].
pub fn apply_noise<R: Rng + ?Sized>(
    ranges: &mut [f32],
    marks: &mut [RayCorruption],
    range: f32,
    sigma: f32,
    fraction: f32,
    rng: &mut R,
) {
    let half = fraction * 0.5;
    for (d, m) in ranges.iter_mut().zip(marks.iter_mut()) {
        let n: f32 = StandardNormal.sample(rng);
        let u: f32 = rng.random();
        let (v, mark) = if u < half {
            (range, RayCorruption::Max)
        } else if u < fraction {
            (0.0, RayCorruption::Zero)
        } else {
            (*d + sigma * n, RayCorruption::None)
        };
        *d = v.clamp(0.0, range);
        *m = mark;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    fn lidar() -> Lidar {
        Lidar::new(216, 12.0)
    }

    #[test]
    fn ray_directions_follow_the_documented_convention() {
        let l = lidar();
        let d0 = l.dir(0, 1.0, 0.0);
        assert!((d0.x + 1.0).abs() < 1e-6, "ray 0 points backwards");
        let d108 = l.dir(108, 1.0, 0.0);
        assert!((d108.x - 1.0).abs() < 1e-6 && d108.y.abs() < 1e-6, "ray L/2 points forwards");
        let d162 = l.dir(162, 1.0, 0.0);
        assert!((d162.y - 1.0).abs() < 1e-6, "rays advance counter-clockwise");
    }

    #[test]
    fn empty_room_ranges_are_analytic() {
        let l = lidar();
        let mut out = vec![0.0; 216];
        let scene = LidarScene { room: Some((12.0, 12.0)), ..Default::default() };
        l.cast(Vec2::new(6.0, 6.0), 0.0, &scene, &mut out);
        assert!((out[108] - 6.0).abs() < 1e-5);
        assert!((out[0] - 6.0).abs() < 1e-5);
        // Ray 135 is 45° to the left of ahead: it reaches the corner at 6√2 ≈ 8.485.
        assert!((out[135] - 6.0 * 2f32.sqrt()).abs() < 1e-4);
        let scene = LidarScene::default();
        l.cast(Vec2::new(6.0, 6.0), 0.0, &scene, &mut out);
        assert!(out.iter().all(|&d| d == 12.0), "no geometry: every ray reads d_max");
    }

    #[test]
    fn inside_a_disc_reads_zero() {
        let l = lidar();
        let mut out = vec![0.0; 216];
        let legs = [Circle::new(Vec2::new(0.01, 0.0), 0.08)];
        l.cast(Vec2::ZERO, 0.3, &LidarScene { legs: &legs, ..Default::default() }, &mut out);
        assert!(out.iter().all(|&d| d == 0.0));
    }

    #[test]
    fn noise_rates_and_marks() {
        let mut rng = Pcg64Mcg::seed_from_u64(7);
        let n = 216 * 500;
        let mut r = vec![5.0f32; n];
        let mut m = vec![RayCorruption::None; n];
        apply_noise(&mut r, &mut m, 12.0, 0.05, 0.06, &mut rng);
        let max = m.iter().filter(|&&k| k == RayCorruption::Max).count() as f32 / n as f32;
        let zero = m.iter().filter(|&&k| k == RayCorruption::Zero).count() as f32 / n as f32;
        assert!((max - 0.03).abs() < 0.003 && (zero - 0.03).abs() < 0.003, "{max} {zero}");
        let clean: Vec<f32> =
            r.iter().zip(&m).filter(|(_, k)| **k == RayCorruption::None).map(|(d, _)| d - 5.0).collect();
        let mean = clean.iter().sum::<f32>() / clean.len() as f32;
        let sd = (clean.iter().map(|e| (e - mean).powi(2)).sum::<f32>() / clean.len() as f32).sqrt();
        assert!(mean.abs() < 0.002 && (sd - 0.05).abs() < 0.002, "mean {mean} sd {sd}");
        for (d, k) in r.iter().zip(&m) {
            match k {
                RayCorruption::Max => assert_eq!(*d, 12.0),
                RayCorruption::Zero => assert_eq!(*d, 0.0),
                RayCorruption::None => assert!((0.0..=12.0).contains(d)),
            }
        }
    }

    fn circle_strategy() -> impl Strategy<Value = Circle> {
        (-13f32..13.0, -13f32..13.0, 0.02f32..1.5).prop_map(|(x, y, r)| Circle::new(Vec2::new(x, y), r))
    }
    fn box_strategy() -> impl Strategy<Value = OrientedBox> {
        (-13f32..13.0, -13f32..13.0, 0.02f32..1.5, 0.02f32..1.5, -4f32..4.0)
            .prop_map(|(x, y, w, h, a)| OrientedBox::new(Vec2::new(x, y), Vec2::new(w, h), a))
    }
    fn segment_strategy() -> impl Strategy<Value = Segment> {
        (-13f32..13.0, -13f32..13.0, -13f32..13.0, -13f32..13.0)
            .prop_map(|(a, b, c, d)| Segment::new(Vec2::new(a, b), Vec2::new(c, d)))
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]

        /// Culling never changes a range: random scenes with primitives all around the
        /// sensor, behind it, across the ±π seam, overlapping it and beyond the range.
        #[test]
        fn culled_cast_equals_brute_force(
            circles in prop::collection::vec(circle_strategy(), 0..8),
            boxes in prop::collection::vec(box_strategy(), 0..6),
            segments in prop::collection::vec(segment_strategy(), 0..6),
            legs in prop::collection::vec(circle_strategy(), 0..10),
            theta in -7f32..7.0, room in any::<bool>(),
        ) {
            let l = lidar();
            let origin = Vec2::new(0.3, -0.2);
            let scene = LidarScene {
                room: None, segments: &segments, circles: &circles, boxes: &boxes, legs: &legs,
            };
            let mut fast = vec![0.0; 216];
            let mut slow = vec![0.0; 216];
            l.cast(origin, theta, &scene, &mut fast);
            l.cast_brute_force(origin, theta, &scene, &mut slow);
            prop_assert_eq!(&fast, &slow);
            if room {
                let o = Vec2::new(6.3, 5.1);
                let scene = LidarScene { room: Some((12.0, 12.0)), ..scene };
                l.cast(o, theta, &scene, &mut fast);
                l.cast_brute_force(o, theta, &scene, &mut slow);
                prop_assert_eq!(&fast, &slow);
            }
        }

        /// A disc centred on ray k at distance D reads D − r on that ray, whatever the heading,
        /// including ray 0 (the seam straight behind the sensor).
        #[test]
        fn disc_on_a_ray_reads_analytic_distance(k in 0usize..216, theta in -7f32..7.0,
                dist in 0.5f32..11.0, r in 0.03f32..0.45, offset in -0.9f32..0.9) {
            let l = lidar();
            let a = theta - PI + k as f32 * TAU / 216.0;
            let dir = Vec2::from_angle(a);
            // Move the centre sideways by offset·r: the chord formula gives the range.
            let centre = dir * dist + dir.perp() * (offset * r);
            let legs = [Circle::new(centre, r)];
            let mut out = vec![0.0; 216];
            l.cast(Vec2::ZERO, theta, &LidarScene { legs: &legs, ..Default::default() }, &mut out);
            let expected = (dist - r * (1.0 - offset * offset).sqrt()).min(12.0);
            prop_assert!((out[k] - expected).abs() < 2e-3, "ray {} got {} expected {}", k, out[k], expected);
        }

        /// A box face perpendicular to ray k at distance D reads D; a wall segment crossing
        /// ray k perpendicularly at D reads D.
        #[test]
        fn box_face_and_wall_read_analytic_distance(k in 0usize..216, theta in -7f32..7.0,
                dist in 0.5f32..10.0, hw in 0.05f32..1.0, hh in 0.2f32..1.0) {
            let l = lidar();
            let a = theta - PI + k as f32 * TAU / 216.0;
            let dir = Vec2::from_angle(a);
            let boxes = [OrientedBox::new(dir * (dist + hw), Vec2::new(hw, hh), a)];
            let mut out = vec![0.0; 216];
            l.cast(Vec2::ZERO, theta, &LidarScene { boxes: &boxes, ..Default::default() }, &mut out);
            prop_assert!((out[k] - dist).abs() < 2e-3, "box: got {} expected {}", out[k], dist);
            let p = dir * dist;
            let segments = [Segment::new(p + dir.perp() * hh, p - dir.perp() * hh)];
            l.cast(Vec2::ZERO, theta, &LidarScene { segments: &segments, ..Default::default() }, &mut out);
            prop_assert!((out[k] - dist).abs() < 2e-3, "wall: got {} expected {}", out[k], dist);
        }

        /// A ray grazing a disc just outside its radius misses; just inside, it hits near the
        /// tangent point.
        #[test]
        fn grazing_rays(k in 0usize..216, theta in -4f32..4.0, dist in 1.0f32..10.0, r in 0.05f32..0.5) {
            let l = lidar();
            let a = theta - PI + k as f32 * TAU / 216.0;
            let dir = Vec2::from_angle(a);
            let mut out = vec![0.0; 216];
            let outside = [Circle::new(dir * dist + dir.perp() * (r * 1.01), r)];
            l.cast(Vec2::ZERO, theta, &LidarScene { legs: &outside, ..Default::default() }, &mut out);
            prop_assert_eq!(out[k], 12.0);
            let inside = [Circle::new(dir * dist + dir.perp() * (r * 0.99), r)];
            l.cast(Vec2::ZERO, theta, &LidarScene { legs: &inside, ..Default::default() }, &mut out);
            let expected = dist - r * (1.0f32 - 0.99 * 0.99).sqrt();
            prop_assert!((out[k] - expected).abs() < 5e-3, "got {} expected {}", out[k], expected);
        }
    }
}
