//! `legnav scan`: noiseless LiDAR ranges for a scene described in JSON.

use std::path::PathBuf;

use std::path::Path;

use anyhow::{Context, Result, bail};
use legnav_sim::geometry::{Circle, OrientedBox, Segment, Vec2};
use legnav_sim::lidar::{Lidar, LidarScene};
use serde::{Deserialize, Serialize};

/// A scene file. Ray i points at theta − π + i·2π/rays (ray 0 straight back, ray rays/2
/// straight ahead, counter-clockwise). There is no room: only the listed geometry is hit.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SceneFile {
    pub rays: usize,
    pub range: f32,
    pub robot: Pose,
    #[serde(default)]
    pub walls: Vec<[f32; 4]>,
    #[serde(default)]
    pub circles: Vec<[f32; 3]>,
    #[serde(default)]
    pub boxes: Vec<[f32; 5]>,
    #[serde(default)]
    pub legs: Vec<[f32; 3]>,
}

#[derive(Clone, Copy, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    pub x: f32,
    pub y: f32,
    pub theta: f32,
}

#[derive(Debug, Serialize)]
pub struct ScanOutput {
    pub ranges: Vec<f32>,
}

impl SceneFile {
    pub fn parse(text: &str) -> Result<Self> {
        let scene: SceneFile = serde_json::from_str(text).context("not a valid scene")?;
        scene.validate()?;
        Ok(scene)
    }

    fn validate(&self) -> Result<()> {
        if self.rays == 0 || self.rays > 65_536 {
            bail!("\"rays\" must be between 1 and 65536 (got {})", self.rays);
        }
        if !(self.range.is_finite() && self.range > 0.0) {
            bail!("\"range\" must be a positive number (got {})", self.range);
        }
        let r = self.robot;
        if ![r.x, r.y, r.theta].iter().all(|v| v.is_finite()) {
            bail!("\"robot\" must have finite x, y and theta");
        }
        let finite = |name: &str, k: usize, v: &[f32]| -> Result<()> {
            if v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                bail!("{name}[{k}] has a non-finite number")
            }
        };
        for (k, w) in self.walls.iter().enumerate() {
            finite("walls", k, w)?;
        }
        for (name, list) in [("circles", &self.circles), ("legs", &self.legs)] {
            for (k, c) in list.iter().enumerate() {
                finite(name, k, c)?;
                if c[2] <= 0.0 {
                    bail!("{name}[{k}] has radius {} (must be > 0)", c[2]);
                }
            }
        }
        for (k, b) in self.boxes.iter().enumerate() {
            finite("boxes", k, b)?;
            if b[2] <= 0.0 || b[3] <= 0.0 {
                bail!("boxes[{k}] has half extents {} × {} (both must be > 0)", b[2], b[3]);
            }
        }
        Ok(())
    }

    pub fn scan(&self) -> ScanOutput {
        let walls: Vec<Segment> =
            self.walls.iter().map(|w| Segment::new(Vec2::new(w[0], w[1]), Vec2::new(w[2], w[3]))).collect();
        let circle = |c: &[f32; 3]| Circle::new(Vec2::new(c[0], c[1]), c[2]);
        let circles: Vec<Circle> = self.circles.iter().map(circle).collect();
        let legs: Vec<Circle> = self.legs.iter().map(circle).collect();
        let boxes: Vec<OrientedBox> = self
            .boxes
            .iter()
            .map(|b| OrientedBox::new(Vec2::new(b[0], b[1]), Vec2::new(b[2], b[3]), b[4]))
            .collect();
        let scene =
            LidarScene { room: None, segments: &walls, circles: &circles, boxes: &boxes, legs: &legs };
        let mut ranges = vec![0.0; self.rays];
        Lidar::new(self.rays, self.range).cast(
            Vec2::new(self.robot.x, self.robot.y),
            self.robot.theta,
            &scene,
            &mut ranges,
        );
        ScanOutput { ranges }
    }
}

pub fn print_ranges(path: &Path) -> Result<()> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading scene {}", path.display()))?;
    let scene = SceneFile::parse(&text).with_context(|| format!("in scene file {}", path.display()))?;
    println!("{}", serde_json::to_string(&scene.scan())?);
    Ok(())
}

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, value_name = "FILE")]
    pub scene: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    let Args { scene } = args;
    print_ranges(&scene)
}
