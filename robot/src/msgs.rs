//! The few ROS 2 messages a LegNav robot exchanges, written by hand.
//!
//! CDR is positional: a message is its fields in the order of its `.msg` file, each aligned to
//! its own size, sequences and strings prefixed with a u32 length, fixed arrays not prefixed.
//! So every struct here lists its fields exactly in the `.msg` order (Jazzy and Humble agree on
//! all of them), and the tests pin the bytes of each against a hand-computed encoding.

use serde::de::{self, SeqAccess, Visitor};
use serde::ser::SerializeTuple;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// `builtin_interfaces/Time`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn from_secs(t: f64) -> Self {
        let sec = t.floor();
        let nanosec = ((t - sec) * 1e9).round().min(999_999_999.0) as u32;
        Self { sec: sec as i32, nanosec }
    }

    /// Wall-clock time now (what `rclcpp::Clock` gives without simulated time).
    pub fn now() -> Self {
        let since = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
        Self { sec: since.as_secs() as i32, nanosec: since.subsec_nanos() }
    }
}

/// `std_msgs/Header` (ROS 2: no `seq`).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/LaserScan`. Angles are in the sensor frame, counter-clockwise from its x axis.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LaserScan {
    pub header: Header,
    pub angle_min: f32,
    pub angle_max: f32,
    pub angle_increment: f32,
    pub time_increment: f32,
    pub scan_time: f32,
    pub range_min: f32,
    pub range_max: f32,
    pub ranges: Vec<f32>,
    pub intensities: Vec<f32>,
}

/// `geometry_msgs/Vector3`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Twist`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

impl Twist {
    /// A unicycle command: forward speed and yaw rate.
    pub fn unicycle(v: f32, omega: f32) -> Self {
        Self {
            linear: Vector3 { x: f64::from(v), ..Vector3::default() },
            angular: Vector3 { z: f64::from(omega), ..Vector3::default() },
        }
    }
}

/// `geometry_msgs/TwistStamped` (what Jazzy's Nav2 and TurtleBot 4 take on `/cmd_vel`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistStamped {
    pub header: Header,
    pub twist: Twist,
}

/// `geometry_msgs/Point`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Quaternion`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self::from_yaw(0.0)
    }
}

impl Quaternion {
    /// The rotation by `yaw` about z.
    pub fn from_yaw(yaw: f64) -> Self {
        let (s, c) = (0.5 * yaw).sin_cos();
        Self { x: 0.0, y: 0.0, z: s, w: c }
    }

    /// The heading of the rotated x axis projected on the ground plane, in (−π, π]; also
    /// right for a quaternion that is not normalised or tilts a little.
    pub fn yaw(&self) -> f64 {
        let Self { x, y, z, w } = *self;
        (2.0 * (w * z + x * y)).atan2(w * w + x * x - y * y - z * z)
    }
}

/// `geometry_msgs/Pose`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

/// `geometry_msgs/PoseStamped` (what RViz's "2D Goal Pose" tool publishes on `/goal_pose`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

/// A row-major 6 × 6 covariance, `float64[36]`: a fixed array, so no length on the wire.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Covariance(pub [f64; 36]);

impl Default for Covariance {
    fn default() -> Self {
        Self([0.0; 36])
    }
}

impl Serialize for Covariance {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut t = serializer.serialize_tuple(36)?;
        for x in &self.0 {
            t.serialize_element(x)?;
        }
        t.end()
    }
}

impl<'de> Deserialize<'de> for Covariance {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Elements;
        impl<'de> Visitor<'de> for Elements {
            type Value = Covariance;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("36 float64 values")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Covariance, A::Error> {
                let mut out = [0.0; 36];
                for (i, x) in out.iter_mut().enumerate() {
                    *x = seq.next_element()?.ok_or_else(|| de::Error::invalid_length(i, &self))?;
                }
                Ok(Covariance(out))
            }
        }
        deserializer.deserialize_tuple(36, Elements)
    }
}

/// `geometry_msgs/PoseWithCovariance`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    pub covariance: Covariance,
}

/// `geometry_msgs/TwistWithCovariance`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    pub covariance: Covariance,
}

/// `nav_msgs/Odometry`: the pose in `header.frame_id` (usually `odom`), the twist in
/// `child_frame_id` (the base).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

impl ros2_client::Message for LaserScan {}
impl ros2_client::Message for Twist {}
impl ros2_client::Message for TwistStamped {}
impl ros2_client::Message for Odometry {}
impl ros2_client::Message for PoseStamped {}

#[cfg(test)]
mod tests {
    use super::*;
    use cdr_encoding::{from_bytes, to_vec};
    use serde::de::DeserializeOwned;

    type Le = byteorder::LittleEndian;

    fn encode<T: Serialize>(value: &T) -> Vec<u8> {
        to_vec::<T, Le>(value).expect("encodes")
    }

    fn round_trip<T: Serialize + DeserializeOwned + PartialEq + std::fmt::Debug>(value: &T) {
        let bytes = encode(value);
        let (back, used) = from_bytes::<T, Le>(&bytes).expect("decodes");
        assert_eq!(&back, value);
        assert_eq!(used, bytes.len());
    }

    fn header_bytes(sec: i32, nanosec: u32, frame: &str) -> Vec<u8> {
        let mut b = Vec::new();
        b.extend(sec.to_le_bytes());
        b.extend(nanosec.to_le_bytes());
        b.extend((frame.len() as u32 + 1).to_le_bytes());
        b.extend(frame.as_bytes());
        b.push(0);
        b
    }

    fn pad_to(b: &mut Vec<u8>, align: usize) {
        while !b.len().is_multiple_of(align) {
            b.push(0);
        }
    }

    /// A LaserScan as `sensor_msgs/msg/LaserScan.msg` lays it out: header, seven float32,
    /// then two float32 sequences with u32 counts.
    #[test]
    fn laser_scan_bytes_by_hand() {
        let scan = LaserScan {
            header: Header { stamp: Time { sec: 7, nanosec: 500 }, frame_id: "rplidar_link".into() },
            angle_min: -1.5,
            angle_max: 1.5,
            angle_increment: 1.0,
            time_increment: 0.0,
            scan_time: 0.125,
            range_min: 0.15,
            range_max: 12.0,
            ranges: vec![1.0, f32::INFINITY, 2.5, 0.5],
            intensities: vec![],
        };
        let mut want = header_bytes(7, 500, "rplidar_link");
        // "rplidar_link\0" is 13 bytes after 12: 25, padded to 28 for the float32 fields.
        pad_to(&mut want, 4);
        assert_eq!(want.len(), 28);
        for x in [-1.5f32, 1.5, 1.0, 0.0, 0.125, 0.15, 12.0] {
            want.extend(x.to_le_bytes());
        }
        want.extend(4u32.to_le_bytes());
        for x in [1.0f32, f32::INFINITY, 2.5, 0.5] {
            want.extend(x.to_le_bytes());
        }
        want.extend(0u32.to_le_bytes());
        assert_eq!(encode(&scan), want);
        round_trip(&scan);
    }

    /// Twist is six float64 with no padding; TwistStamped pads its header to 8 first.
    #[test]
    fn twist_bytes_by_hand() {
        let cmd = Twist::unicycle(0.5, -0.25);
        let mut want = Vec::new();
        for x in [0.5f64, 0.0, 0.0, 0.0, 0.0, -0.25] {
            want.extend(x.to_le_bytes());
        }
        assert_eq!(encode(&cmd), want);
        let stamped = TwistStamped {
            header: Header { stamp: Time { sec: 1, nanosec: 2 }, frame_id: "base_link".into() },
            twist: cmd,
        };
        let mut want_stamped = header_bytes(1, 2, "base_link");
        // 12 + 10 = 22 bytes, padded to 24 for the first float64.
        pad_to(&mut want_stamped, 8);
        assert_eq!(want_stamped.len(), 24);
        want_stamped.extend(&want);
        assert_eq!(encode(&stamped), want_stamped);
        round_trip(&stamped);
    }

    /// Odometry: header, child frame string, then pose (7 float64), 36 covariance float64
    /// without a length, twist (6 float64) and another 36: 85 float64 in all.
    #[test]
    fn odometry_bytes_by_hand() {
        let mut odom = Odometry {
            header: Header { stamp: Time { sec: 3, nanosec: 4 }, frame_id: "odom".into() },
            child_frame_id: "base_link".into(),
            ..Odometry::default()
        };
        odom.pose.pose.position = Point { x: 1.0, y: 2.0, z: 0.0 };
        odom.pose.pose.orientation = Quaternion { x: 0.0, y: 0.0, z: 0.6, w: 0.8 };
        odom.pose.covariance.0[0] = 0.01;
        odom.twist.twist = Twist::unicycle(0.3, 0.1);
        odom.twist.covariance.0[35] = 0.02;
        let mut want = header_bytes(3, 4, "odom");
        // 12 + 5 = 17, padded to 20 for the child frame's length.
        pad_to(&mut want, 4);
        want.extend(10u32.to_le_bytes());
        want.extend(b"base_link\0");
        pad_to(&mut want, 8);
        assert_eq!(want.len(), 40);
        let mut floats = vec![1.0, 2.0, 0.0, 0.0, 0.0, 0.6, 0.8];
        let mut pose_cov = [0.0f64; 36];
        pose_cov[0] = 0.01;
        floats.extend(pose_cov);
        floats.extend([0.3f32 as f64, 0.0, 0.0, 0.0, 0.0, 0.1f32 as f64]);
        let mut twist_cov = [0.0f64; 36];
        twist_cov[35] = 0.02;
        floats.extend(twist_cov);
        assert_eq!(floats.len(), 85);
        for x in floats {
            want.extend(x.to_le_bytes());
        }
        assert_eq!(encode(&odom), want);
        round_trip(&odom);
    }

    #[test]
    fn pose_stamped_round_trips() {
        let goal = PoseStamped {
            header: Header { stamp: Time::from_secs(12.25), frame_id: "odom".into() },
            pose: Pose {
                position: Point { x: 4.0, y: -1.0, z: 0.0 },
                orientation: Quaternion::from_yaw(1.0),
            },
        };
        assert_eq!(goal.header.stamp, Time { sec: 12, nanosec: 250_000_000 });
        round_trip(&goal);
    }

    #[test]
    fn yaw_by_hand() {
        // z = sin(θ/2), w = cos(θ/2): (0.6, 0.8) is θ = 2·atan2(0.6, 0.8) = 1.2870022 rad.
        let q = Quaternion { x: 0.0, y: 0.0, z: 0.6, w: 0.8 };
        assert!((q.yaw() - 1.287_002_217_586_573).abs() < 1e-12);
        for yaw in [-3.0, -1.0, 0.0, 0.5, 3.1] {
            assert!((Quaternion::from_yaw(yaw).yaw() - yaw).abs() < 1e-12);
        }
        // Not normalised (×2): the same heading.
        let q2 = Quaternion { x: 0.0, y: 0.0, z: 1.2, w: 1.6 };
        assert!((q2.yaw() - q.yaw()).abs() < 1e-12);
    }
}
