"""A minimal ROS 2 robot built on Eclipse Cyclone DDS (the DDS under rmw_cyclonedds_cpp), with
ROS 2's topic and type naming, for LegNav's interoperability test (cli/tests/robot.rs).

It stands at the centre of a round room (radius 6 m), publishes rt/odom (nav_msgs/Odometry,
20 Hz) and rt/scan (sensor_msgs/LaserScan, 10 Hz: 360 rays of 1 degree from a LiDAR mounted
yawed +pi/2, as on a TurtleBot 4) and drives as a unicycle with the newest rt/cmd_vel
(geometry_msgs/Twist). It stops after --seconds, or once the commands have been zero for a
second after it moved, and prints what it received as one JSON line.
"""

import argparse
import json
import math
import time
from dataclasses import dataclass

from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int32, sequence, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic


@dataclass
class Time_(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header_(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time_
    frame_id: str


@dataclass
class LaserScan_(IdlStruct, typename="sensor_msgs::msg::dds_::LaserScan_"):
    header: Header_
    angle_min: float32
    angle_max: float32
    angle_increment: float32
    time_increment: float32
    scan_time: float32
    range_min: float32
    range_max: float32
    ranges: sequence[float32]
    intensities: sequence[float32]


@dataclass
class Vector3_(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Twist_(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3_
    angular: Vector3_


@dataclass
class Point_(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion_(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose_(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point_
    orientation: Quaternion_


@dataclass
class PoseStamped_(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header_
    pose: Pose_


@dataclass
class PoseWithCovariance_(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose_
    covariance: array[float64, 36]


@dataclass
class TwistWithCovariance_(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist_
    covariance: array[float64, 36]


@dataclass
class Odometry_(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header_
    child_frame_id: str
    pose: PoseWithCovariance_
    twist: TwistWithCovariance_


ROOM = 6.0
RAYS = 360
LIDAR_YAW = math.pi / 2


def wall_distance(x, y, heading):
    """Distance from (x, y) along `heading` to the circular wall of radius ROOM."""
    ux, uy = math.cos(heading), math.sin(heading)
    b = x * ux + y * uy
    return -b + math.sqrt(b * b - (x * x + y * y - ROOM * ROOM))


def stamp(t):
    sec = math.floor(t)
    return Time_(sec=int(sec), nanosec=int((t - sec) * 1e9))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args()

    dp = DomainParticipant(0)
    scan_w = DataWriter(dp, Topic(dp, "rt/scan", LaserScan_))
    odom_w = DataWriter(dp, Topic(dp, "rt/odom", Odometry_))
    cmd_r = DataReader(dp, Topic(dp, "rt/cmd_vel", Twist_))
    # A goal no f32 holds (finite as f64), sent three times once the driver is commanding: it
    # must be refused while the robot drives on.
    goal_w = DataWriter(dp, Topic(dp, "rt/goal_pose", PoseStamped_))
    bad_goals = 0

    x = y = theta = 0.0
    v = omega = 0.0
    dt = 0.05
    received, max_v, moved, zero_since = 0, 0.0, False, None
    first_command = None
    start = time.monotonic()
    k = 0
    while time.monotonic() - start < args.seconds:
        for c in cmd_r.take(N=100):
            # A writer that goes away sends a sample without data (its disposal).
            if not isinstance(c, Twist_):
                continue
            received += 1
            v, omega = c.linear.x, c.angular.z
            if first_command is None and v > 0:
                first_command = [v, omega]
            max_v = max(max_v, v)
            if v > 0:
                moved, zero_since = True, None
            elif moved and zero_since is None:
                zero_since = time.monotonic()
        if zero_since is not None and time.monotonic() - zero_since > 1.0:
            break
        x += v * dt * math.cos(theta + 0.5 * omega * dt)
        y += v * dt * math.sin(theta + 0.5 * omega * dt)
        theta = math.atan2(math.sin(theta + omega * dt), math.cos(theta + omega * dt))
        now = stamp(time.time())
        odom_w.write(
            Odometry_(
                header=Header_(stamp=now, frame_id="odom"),
                child_frame_id="base_link",
                pose=PoseWithCovariance_(
                    pose=Pose_(
                        position=Point_(x=x, y=y, z=0.0),
                        orientation=Quaternion_(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2)),
                    ),
                    covariance=[0.0] * 36,
                ),
                twist=TwistWithCovariance_(
                    twist=Twist_(linear=Vector3_(x=v, y=0.0, z=0.0), angular=Vector3_(x=0.0, y=0.0, z=omega)),
                    covariance=[0.0] * 36,
                ),
            )
        )
        if k % 2 == 0:
            inc = 2 * math.pi / RAYS
            angle_min = -math.pi
            ranges = [wall_distance(x, y, theta + LIDAR_YAW + angle_min + i * inc) for i in range(RAYS)]
            scan_w.write(
                LaserScan_(
                    header=Header_(stamp=now, frame_id="rplidar_link"),
                    angle_min=angle_min,
                    angle_max=angle_min + (RAYS - 1) * inc,
                    angle_increment=inc,
                    time_increment=0.0,
                    scan_time=0.1,
                    range_min=0.15,
                    range_max=12.0,
                    ranges=ranges,
                    intensities=[],
                )
            )
        if first_command is not None and bad_goals < 3 and k % 10 == 0:
            goal_w.write(
                PoseStamped_(
                    header=Header_(stamp=now, frame_id="odom"),
                    pose=Pose_(
                        position=Point_(x=1e300, y=0.0, z=0.0),
                        orientation=Quaternion_(x=0.0, y=0.0, z=0.0, w=1.0),
                    ),
                )
            )
            bad_goals += 1
        k += 1
        time.sleep(dt)
    report = {"commands": received, "max_v": max_v, "first_command": first_command, "pose": [x, y, theta]}
    report["bad_goals"] = bad_goals
    print(json.dumps(report))


if __name__ == "__main__":
    main()
