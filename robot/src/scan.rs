//! A real LiDAR scan as the simulator's rays.
//!
//! The policy was trained on L rays around the robot's centre, ray i looking at −π + i·2π/L
//! in the base frame, each reading the distance to the first hit or d_max. A real scan has its
//! own ray count, field of view and mounting (the TurtleBot 4's RPLIDAR sits yawed +π/2 and
//! off the centre), and marks missing returns in REP 117's way. [`ScanResampler`] turns one
//! into the other without allocating per scan:
//!
//! 1. each return becomes a point in the base frame (mount yaw and offset applied), and falls
//!    into the simulated ray whose angle is nearest to the point's bearing from the centre;
//! 2. a simulated ray reads the *nearest* of its points (the conservative choice when the real
//!    scan is denser; a leg is never thinned away);
//! 3. a ray with no point reads d_max where the real scan looked that way and saw nothing
//!    (`+inf` or beyond `range_max`), else its nearest neighbour within the real scan's angular
//!    step (a scan coarser than L rays), else d_max: outside the LiDAR's field of view nothing
//!    is known, and the robot never drives backwards (v ≥ 0).
//!
//! REP 117: `+inf` is "no return within range", `-inf` "closer than `range_min`" (read as
//! `range_min`), `NaN` and finite values outside [`range_min`, `range_max`] are invalid.

use std::f32::consts::{PI, TAU};

use crate::RobotError;

/// Where the LiDAR sits on the robot, in the base frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LidarMount {
    /// The sensor frame's rotation about z (TurtleBot 4: +π/2).
    pub yaw: f32,
    /// The sensor's position (x ahead, y left), metres.
    pub offset: [f32; 2],
}

/// The geometry of a scan: what changes only when the driver or sensor is reconfigured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScanGeometry {
    pub angle_min: f32,
    pub angle_increment: f32,
    pub count: usize,
    pub range_min: f32,
    pub range_max: f32,
}

impl ScanGeometry {
    /// Checks what the message claims before any ray is read.
    pub fn of(scan: &crate::msgs::LaserScan) -> Result<Self, RobotError> {
        let bad = |why: String| Err(RobotError::BadScan(why));
        let g = Self {
            angle_min: scan.angle_min,
            angle_increment: scan.angle_increment,
            count: scan.ranges.len(),
            range_min: scan.range_min,
            range_max: scan.range_max,
        };
        if g.count == 0 {
            return bad("no ranges".into());
        }
        if !g.angle_min.is_finite() || !g.angle_increment.is_finite() || g.angle_increment == 0.0 {
            return bad(format!("angle_min {} / angle_increment {}", g.angle_min, g.angle_increment));
        }
        if g.angle_increment.abs() * (g.count - 1) as f32 > TAU + 1e-3 {
            return bad(format!(
                "{} rays {} rad apart span more than a full turn",
                g.count, g.angle_increment
            ));
        }
        if !(g.range_min.is_finite()
            && g.range_max.is_finite()
            && 0.0 <= g.range_min
            && g.range_min < g.range_max)
        {
            return bad(format!("range_min {} / range_max {}", g.range_min, g.range_max));
        }
        Ok(g)
    }
}

/// Resamples real scans onto `rays` simulated rays of reach `d_max`.
#[derive(Clone, Debug)]
pub struct ScanResampler {
    rays: usize,
    d_max: f32,
    mount: LidarMount,
    /// Per simulated ray: the nearest point's distance (∞ when none) and whether the real scan
    /// looked that way and saw nothing.
    hit: Vec<f32>,
    free: Vec<bool>,
}

impl ScanResampler {
    pub fn new(rays: usize, d_max: f32, mount: LidarMount) -> Self {
        Self { rays, d_max, mount, hit: vec![f32::INFINITY; rays], free: vec![false; rays] }
    }

    pub fn rays(&self) -> usize {
        self.rays
    }

    /// The simulated ray nearest to base-frame bearing `angle`.
    fn ray_of(&self, angle: f32) -> usize {
        let step = TAU / self.rays as f32;
        let k = ((angle + PI) / step).round() as i64;
        k.rem_euclid(self.rays as i64) as usize
    }

    /// Writes `ranges` (the real scan, `geometry`'s layout) as the simulator's rays into `out`.
    pub fn resample(&mut self, geometry: &ScanGeometry, ranges: &[f32], out: &mut [f32]) {
        assert_eq!(ranges.len(), geometry.count, "ranges of the scan");
        assert_eq!(out.len(), self.rays, "simulated rays");
        self.hit.fill(f32::INFINITY);
        self.free.fill(false);
        let LidarMount { yaw, offset: [ox, oy] } = self.mount;
        let centred = ox == 0.0 && oy == 0.0;
        let (sy, cy) = yaw.sin_cos();
        for (j, &r) in ranges.iter().enumerate() {
            let a = geometry.angle_min + j as f32 * geometry.angle_increment;
            let r = if r == f32::NEG_INFINITY { geometry.range_min } else { r };
            if r == f32::INFINITY || (r.is_finite() && r > geometry.range_max) {
                let k = self.ray_of(yaw + a);
                self.free[k] = true;
                continue;
            }
            if !(r.is_finite() && r >= geometry.range_min) {
                continue;
            }
            // A centred sensor's range is already the distance from the centre: keep its bits.
            let (k, d) = if centred {
                (self.ray_of(yaw + a), r)
            } else {
                let (sa, ca) = a.sin_cos();
                let (px, py) = (r * ca, r * sa);
                let (x, y) = (ox + cy * px - sy * py, oy + sy * px + cy * py);
                (self.ray_of(y.atan2(x)), x.hypot(y))
            };
            self.hit[k] = self.hit[k].min(d);
        }
        // How far (in simulated rays) a coarser real scan leaves between its rays.
        let gap = ((geometry.angle_increment.abs() / (TAU / self.rays as f32)).ceil() as usize).max(1);
        for (k, o) in out.iter_mut().enumerate() {
            *o = if self.hit[k].is_finite() {
                self.hit[k].min(self.d_max)
            } else if self.free[k] {
                self.d_max
            } else {
                self.nearest_within(k, gap / 2).unwrap_or(self.d_max)
            };
        }
    }

    /// The reading of the nearest ray within `reach` of ray `k` that has a point or a free look.
    fn nearest_within(&self, k: usize, reach: usize) -> Option<f32> {
        let n = self.rays;
        for s in 1..=reach.min(n / 2) {
            for j in [(k + s) % n, (k + n - s) % n] {
                if self.hit[j].is_finite() {
                    return Some(self.hit[j].min(self.d_max));
                }
                if self.free[j] {
                    return Some(self.d_max);
                }
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use legnav_sim::observation::ray_angle;
    use proptest::prelude::*;

    /// A scan laid out exactly like the simulator's (−π, step 2π/L, centred, unrotated).
    fn native(l: usize) -> ScanGeometry {
        ScanGeometry {
            angle_min: -PI,
            angle_increment: TAU / l as f32,
            count: l,
            range_min: 0.0,
            range_max: 12.0,
        }
    }

    #[test]
    fn a_native_scan_is_copied_bit_for_bit() {
        let l = 216;
        let ranges: Vec<f32> = (0..l).map(|i| 0.3 + (i as f32 * 0.37).sin().abs() * 11.0).collect();
        let mut out = vec![0.0; l];
        let mut r = ScanResampler::new(l, 12.0, LidarMount::default());
        r.resample(&native(l), &ranges, &mut out);
        assert_eq!(out, ranges);
    }

    /// A sensor yawed +π/2 (TurtleBot 4): its ray at angle 0 looks left in the base frame,
    /// which is simulated ray 3L/4 (−π + 3/4·2π = +π/2).
    #[test]
    fn mount_yaw_rotates_rays() {
        let l = 8;
        let mut g = native(l);
        g.angle_min = 0.0;
        g.count = 1;
        let mut r = ScanResampler::new(l, 12.0, LidarMount { yaw: PI / 2.0, offset: [0.0, 0.0] });
        let mut out = vec![0.0; l];
        r.resample(&g, &[2.0], &mut out);
        assert_eq!(out, [12.0, 12.0, 12.0, 12.0, 12.0, 12.0, 2.0, 12.0]);
    }

    /// A sensor 0.1 m ahead of the centre sees a point 1 m ahead of itself at 1.1 m from the
    /// centre; one 1 m to its left is at (0.1, 1), bearing atan2(1, 0.1) = 1.4711 rad, distance
    /// √1.01 = 1.00499, which falls into ray round((1.4711 + π)/(2π/16)) = round(11.75) = 12.
    #[test]
    fn mount_offset_by_hand() {
        let l = 16;
        let g = ScanGeometry {
            angle_min: 0.0,
            angle_increment: PI / 2.0,
            count: 2,
            range_min: 0.1,
            range_max: 12.0,
        };
        let mut r = ScanResampler::new(l, 12.0, LidarMount { yaw: 0.0, offset: [0.1, 0.0] });
        let mut out = vec![0.0; l];
        r.resample(&g, &[1.0, 1.0], &mut out);
        assert!((out[8] - 1.1).abs() < 1e-6, "{out:?}");
        assert!((out[12] - 1.004_987_5).abs() < 1e-6, "{out:?}");
        // The real rays are π/2 apart (4 simulated rays): rays within 2 of a point take its
        // reading; ray 10, two from both, takes the nearer-indexed one it finds first (+2: 12).
        assert!((out[7] - 1.1).abs() < 1e-6 && (out[6] - 1.1).abs() < 1e-6);
        assert!((out[10] - 1.004_987_5).abs() < 1e-6);
        assert_eq!(out[0], 12.0, "outside the field of view");
    }

    /// REP 117's special values, one per ray of a native 8-ray scan.
    #[test]
    fn special_values_follow_rep_117() {
        let mut g = native(8);
        g.range_min = 0.2;
        g.range_max = 10.0;
        let mut r = ScanResampler::new(8, 12.0, LidarMount::default());
        let mut out = vec![0.0; 8];
        let ranges = [f32::INFINITY, f32::NEG_INFINITY, f32::NAN, 0.1, 11.0, 3.0, 13.0, 10.0];
        r.resample(&g, &ranges, &mut out);
        // +inf: free → d_max. −inf: too close → range_min. NaN, 0.1 < range_min: invalid; the
        // real step equals the simulated one, so no neighbour fills them → d_max. 11 and 13 >
        // range_max: nothing seen → d_max. 10 = range_max is a return.
        assert_eq!(out, [12.0, 0.2, 12.0, 12.0, 12.0, 3.0, 12.0, 10.0]);
    }

    /// A denser scan: four real rays per simulated one; the simulated ray reads the nearest.
    #[test]
    fn denser_scans_keep_the_nearest_return() {
        let l = 4;
        let g = ScanGeometry {
            angle_min: -PI,
            angle_increment: TAU / 16.0,
            count: 16,
            range_min: 0.0,
            range_max: 12.0,
        };
        let mut ranges = [5.0f32; 16];
        ranges[7] = 1.5; // bearing −π + 7·π/8 = −π/8: nearest simulated ray is 2 (angle 0).
        let mut r = ScanResampler::new(l, 12.0, LidarMount::default());
        let mut out = vec![0.0; l];
        r.resample(&g, &ranges, &mut out);
        assert_eq!(out, [5.0, 5.0, 1.5, 5.0]);
    }

    #[test]
    fn bad_geometry_is_named() {
        let mut scan = crate::msgs::LaserScan {
            ranges: vec![1.0; 10],
            angle_increment: 0.1,
            range_max: 5.0,
            ..Default::default()
        };
        assert!(ScanGeometry::of(&scan).is_ok());
        scan.range_max = 0.0;
        let e = ScanGeometry::of(&scan).unwrap_err().to_string();
        assert!(e.contains("range_max"), "{e}");
        scan.range_max = 5.0;
        scan.angle_increment = 1.0;
        let e = ScanGeometry::of(&scan).unwrap_err().to_string();
        assert!(e.contains("full turn"), "{e}");
        scan.ranges.clear();
        assert!(ScanGeometry::of(&scan).unwrap_err().to_string().contains("no ranges"));
    }

    proptest! {
        /// Any mounting: every point lands on the simulated ray nearest its true bearing, and
        /// no simulated ray reads less than the nearest real point or more than d_max.
        #[test]
        fn points_land_on_their_nearest_ray(
            yaw in -PI..PI, ox in -0.3f32..0.3, oy in -0.3f32..0.3,
            a in -PI..PI, r in 0.2f32..11.0,
        ) {
            let l = 216;
            let g = ScanGeometry { angle_min: a, angle_increment: 0.01, count: 1, range_min: 0.1, range_max: 12.0 };
            let mut s = ScanResampler::new(l, 12.0, LidarMount { yaw, offset: [ox, oy] });
            let mut out = vec![0.0; l];
            s.resample(&g, &[r], &mut out);
            let (x, y) = (ox + r * (yaw + a).cos(), oy + r * (yaw + a).sin());
            let (bearing, d) = (y.atan2(x), x.hypot(y));
            let hits: Vec<usize> = (0..l).filter(|&k| out[k] < 12.0).collect();
            if d < 12.0 {
                prop_assert_eq!(hits.len(), 1);
                let k = hits[0];
                prop_assert!((out[k] - d).abs() < 1e-4);
                let off = legnav_sim::geometry::wrap_angle(ray_angle(k, l) - bearing).abs();
                prop_assert!(off <= 0.5 * TAU / l as f32 + 1e-4, "ray {} is {} rad off", k, off);
            }
        }
    }
}
