//! Running a LegNav controller on a robot: a real one over ROS 2, or the simulator posing as
//! one.
//!
//! The layers, from the inside out: [`scan`] turns a real `LaserScan` into the simulator's rays;
//! [`drive`] keeps one episode's state and writes the observation with the simulator's own
//! frame stack, so a policy reads the row it was trained on; [`node`] is the ROS 2 node around
//! it (RustDDS through `ros2-client`: no ROS installation needed); [`sim_robot`] is a LegNav
//! environment publishing `/scan` and `/odom` and obeying `/cmd_vel`, for trying the node (and
//! the whole ROS 2 setup of a robot) without the robot. [`msgs`] holds the messages.

pub mod drive;
pub mod msgs;
pub mod node;
pub mod scan;
pub mod sim_robot;

/// What can go wrong between a robot and its controller.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("bad robot configuration: {0}")]
    Config(String),
    #[error("bad LaserScan: {0}")]
    BadScan(String),
    #[error("ROS 2 / DDS: {0}")]
    Ros(String),
    #[error(transparent)]
    Control(#[from] legnav_control::ControlError),
    #[error(transparent)]
    Sim(#[from] legnav_sim::SimError),
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
}
