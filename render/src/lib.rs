//! Pictures of LegNav episodes in the style of the paper's Fig. 2: the room, obstacles, LiDAR
//! rays coloured by range (salt-and-pepper rays marked), pedestrians as coloured shoe pairs
//! with their leg discs, the robot, the goal star and remaining waypoints, and a side panel.
//!
//! Everything is drawn by tiny-skia with a bundled font, so a frame has the same pixels on
//! every machine. The renderer draws from a [`Snapshot`], which can come from a live [`Env`]
//! or from a recorded trace.

use std::collections::HashMap;
use std::io::Write;

use legnav_sim::Env;
use legnav_sim::gait::{LEFT, RIGHT};
use legnav_sim::geometry::{Circle, OrientedBox, Segment, Vec2, room_exit};
use legnav_sim::lidar::RayCorruption;
use legnav_sim::reward::RewardParts;
use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Stroke, Transform};

/// The bundled DejaVu Sans Mono, for anything that draws text (frames, charts).
pub const FONT: &[u8] = include_bytes!("../assets/DejaVuSansMono.ttf");
const FONT_PX: f32 = 13.0;
const LINE: i32 = 17;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(
        "image size {0}×{1} is not drawable: each side must be 64..=4096 px and the width more than \
         the height (the world is drawn height × height, the panel beside it)"
    )]
    Size(u32, u32),
    #[error("encoding: {0}")]
    Encode(String),
    #[error("writing: {0}")]
    Io(#[from] std::io::Error),
}

/// One pedestrian as drawn.
#[derive(Clone, Debug, PartialEq)]
pub struct PedestrianView {
    pub id: u32,
    pub body: Circle,
    pub heading: f32,
    pub shoes: [OrientedBox; 2],
    pub legs: [Circle; 2],
}

/// Everything one frame shows.
#[derive(Clone, Debug, PartialEq)]
pub struct Snapshot {
    pub room: (f32, f32),
    pub segments: Vec<Segment>,
    pub circles: Vec<Circle>,
    pub boxes: Vec<OrientedBox>,
    pub robot: Circle,
    pub robot_theta: f32,
    pub v: f32,
    pub omega: f32,
    pub v_max: f32,
    /// The current goal first, then the waypoints after it.
    pub waypoints: Vec<Vec2>,
    pub ranges: Vec<f32>,
    pub marks: Vec<RayCorruption>,
    pub range: f32,
    pub pedestrians: Vec<PedestrianView>,
    /// Draw each pedestrian's body ring and heading.
    pub show_bodies: bool,
    pub scenario: String,
    pub episode: u64,
    pub step: u32,
    pub dt: f32,
    pub goal_distance: f32,
    pub closest_gap: Option<f32>,
    pub ghost: bool,
    /// Reward terms summed over the episode so far, by name.
    pub reward_totals: Vec<(String, f32)>,
    pub outcome: Option<String>,
}

/// The named terms of [`RewardParts`], in panel order.
pub fn reward_terms(p: &RewardParts) -> [(&'static str, f32); 10] {
    [
        ("progress", p.progress),
        ("step", p.step),
        ("smooth", p.smooth),
        ("speed", p.speed),
        ("heading", p.heading),
        ("comfort", p.comfort),
        ("yield", p.yield_),
        ("rotation", p.rotation),
        ("spin", p.spin),
        ("terminal", p.terminal),
    ]
}

impl Snapshot {
    /// The current state of `env`; `totals` are the episode's summed reward terms.
    pub fn from_env(env: &Env, totals: &RewardParts) -> Self {
        let cfg = env.config();
        let crowd = env.crowd();
        let g = &env.model().gait;
        let spec = env.spec();
        let r = env.robot();
        let info = env.info();
        let pedestrians = (0..crowd.n)
            .map(|i| PedestrianView {
                id: crowd.id[i],
                body: Circle::new(crowd.position(i), cfg.pedestrians.body_radius),
                heading: crowd.theta[i],
                shoes: [env.shoe(i, LEFT), env.shoe(i, RIGHT)],
                legs: [LEFT, RIGHT]
                    .map(|f| Circle::new(crowd.gait.heel(i, f, g), cfg.pedestrians.leg_radius)),
            })
            .collect();
        let mut reward_totals: Vec<(String, f32)> =
            reward_terms(totals).iter().map(|(n, v)| (n.to_string(), *v)).collect();
        reward_totals.push(("total".into(), totals.total));
        Snapshot {
            room: (spec.width, spec.height),
            segments: spec.segments.clone(),
            circles: spec.circles.clone(),
            boxes: spec.boxes.clone(),
            robot: Circle::new(Vec2::new(r.x, r.y), cfg.robot.radius),
            robot_theta: r.theta,
            v: r.v,
            omega: r.omega,
            v_max: r.v_max,
            waypoints: env.remaining_waypoints().to_vec(),
            ranges: env.ranges().to_vec(),
            marks: env.ray_marks().to_vec(),
            range: cfg.lidar.range,
            pedestrians,
            show_bodies: true,
            scenario: env.scenario_name().to_string(),
            episode: env.episode(),
            step: env.step_count(),
            dt: cfg.dt,
            goal_distance: info.goal_distance,
            closest_gap: info.min_shoe_gap.is_finite().then_some(info.min_shoe_gap),
            ghost: env.is_ghost(),
            reward_totals,
            outcome: info.outcome.map(|o| o.name().to_string()),
        }
    }
}

/// Colours of pedestrians, by id.
const PALETTE: [(u8, u8, u8); 8] = [
    (214, 39, 40),
    (44, 160, 44),
    (148, 103, 189),
    (255, 127, 14),
    (23, 190, 207),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
];

fn paint(r: u8, g: u8, b: u8, a: u8) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(r, g, b, a);
    p.anti_alias = true;
    p
}

/// Draws snapshots into a fixed-size RGBA canvas: the world on the left (square), the panel on
/// the right.
pub struct Renderer {
    pixmap: Pixmap,
    world_px: u32,
    font: fontdue::Font,
    glyphs: HashMap<char, (fontdue::Metrics, Vec<u8>)>,
}

impl Renderer {
    /// A `width × height` canvas; the world view is `height` pixels square.
    pub fn new(width: u32, height: u32) -> Result<Self, RenderError> {
        if !(64..=4096).contains(&width) || !(64..=4096).contains(&height) || width <= height {
            return Err(RenderError::Size(width, height));
        }
        let pixmap = Pixmap::new(width, height).ok_or(RenderError::Size(width, height))?;
        let font = fontdue::Font::from_bytes(FONT, fontdue::FontSettings::default())
            .map_err(|e| RenderError::Encode(e.to_string()))?;
        Ok(Self { pixmap, world_px: height, font, glyphs: HashMap::new() })
    }

    pub fn pixmap(&self) -> &Pixmap {
        &self.pixmap
    }

    /// The frame as PNG bytes.
    pub fn png(&self) -> Result<Vec<u8>, RenderError> {
        self.pixmap.encode_png().map_err(|e| RenderError::Encode(e.to_string()))
    }

    /// World metres to pixels: y up, the room centred in the square world view.
    fn world_transform(&self, room: (f32, f32)) -> (Transform, f32) {
        let s = self.world_px as f32;
        let scale = 0.96 * (s / room.0).min(s / room.1);
        let ox = 0.5 * (s - room.0 * scale);
        let oy = 0.5 * (s + room.1 * scale);
        (Transform::from_row(scale, 0.0, 0.0, -scale, ox, oy), scale)
    }

    pub fn draw(&mut self, s: &Snapshot) -> &Pixmap {
        self.pixmap.fill(Color::from_rgba8(255, 255, 255, 255));
        let (t, scale) = self.world_transform(s.room);
        let px = 1.0 / scale;
        let fill = |pm: &mut Pixmap, path: Option<tiny_skia::Path>, p: &Paint| {
            if let Some(path) = path {
                pm.fill_path(&path, p, FillRule::Winding, t, None);
            }
        };
        let stroke = |pm: &mut Pixmap, path: Option<tiny_skia::Path>, p: &Paint, w: f32| {
            if let Some(path) = path {
                pm.stroke_path(&path, p, &Stroke { width: w, ..Stroke::default() }, t, None);
            }
        };
        let pm = &mut self.pixmap;
        // Floor and walls.
        fill(pm, rect_path(0.0, 0.0, s.room.0, s.room.1), &paint(246, 246, 242, 255));
        stroke(pm, rect_path(0.0, 0.0, s.room.0, s.room.1), &paint(40, 40, 40, 255), 3.0 * px);
        let obstacle = paint(90, 90, 96, 255);
        for c in &s.circles {
            fill(pm, PathBuilder::from_circle(c.c.x, c.c.y, c.r), &obstacle);
        }
        for b in &s.boxes {
            fill(pm, polygon(&b.corners()), &obstacle);
        }
        for w in &s.segments {
            stroke(pm, line(w.a, w.b), &obstacle, 4.0 * px);
        }
        // Rays, coloured from red (near) to green (far); salt rays magenta, pepper rays as a
        // magenta tick next to the robot.
        let n = s.ranges.len().max(1);
        let origin = s.robot.c;
        for (i, (&d, mark)) in s.ranges.iter().zip(&s.marks).enumerate() {
            let a = s.robot_theta - std::f32::consts::PI + i as f32 * std::f32::consts::TAU / n as f32;
            let dir = Vec2::from_angle(a);
            match mark {
                RayCorruption::Max => {
                    // A salt ray reads d_max; draw it up to the room's edge.
                    let shown = d.min(room_exit(origin, dir, s.room.0, s.room.1));
                    stroke(pm, line(origin, origin + dir * shown), &paint(200, 0, 200, 150), 1.2 * px)
                }
                RayCorruption::Zero => stroke(
                    pm,
                    line(origin + dir * 0.25, origin + dir * 0.45),
                    &paint(200, 0, 200, 255),
                    2.0 * px,
                ),
                RayCorruption::None => {
                    let k = (d / s.range).clamp(0.0, 1.0);
                    let col = mix((225, 55, 40), (70, 175, 95), k);
                    stroke(pm, line(origin, origin + dir * d), &paint(col.0, col.1, col.2, 90), 1.0 * px);
                }
            }
        }
        // Waypoints: the goal as a star, later waypoints as rings joined by a path.
        let mut prev = origin;
        for (k, &w) in s.waypoints.iter().enumerate() {
            stroke(pm, line(prev, w), &paint(230, 160, 0, 140), 1.5 * px);
            if k > 0 {
                stroke(pm, PathBuilder::from_circle(w.x, w.y, 0.18), &paint(230, 140, 0, 255), 2.0 * px);
            }
            prev = w;
        }
        if let Some(&goal) = s.waypoints.first() {
            fill(pm, star(goal, 0.32, 0.14), &paint(255, 200, 0, 255));
            stroke(pm, star(goal, 0.32, 0.14), &paint(150, 110, 0, 255), 1.0 * px);
        }
        // Pedestrians.
        for ped in &s.pedestrians {
            let (r, g, b) = PALETTE[ped.id as usize % PALETTE.len()];
            if s.show_bodies {
                stroke(
                    pm,
                    PathBuilder::from_circle(ped.body.c.x, ped.body.c.y, ped.body.r),
                    &paint(r, g, b, 90),
                    1.5 * px,
                );
                let tip = ped.body.c + Vec2::from_angle(ped.heading) * ped.body.r;
                stroke(pm, line(ped.body.c, tip), &paint(r, g, b, 120), 1.5 * px);
            }
            for shoe in &ped.shoes {
                fill(pm, polygon(&shoe.corners()), &paint(r, g, b, 235));
            }
            for leg in &ped.legs {
                fill(pm, PathBuilder::from_circle(leg.c.x, leg.c.y, leg.r), &paint(r / 2, g / 2, b / 2, 255));
            }
        }
        // The robot.
        fill(pm, PathBuilder::from_circle(origin.x, origin.y, s.robot.r), &paint(31, 119, 180, 255));
        let nose = origin + Vec2::from_angle(s.robot_theta) * (s.robot.r * 1.6);
        stroke(pm, line(origin, nose), &paint(10, 40, 90, 255), 3.0 * px);
        self.draw_panel(s);
        &self.pixmap
    }

    fn draw_panel(&mut self, s: &Snapshot) {
        let x0 = self.world_px as f32;
        let (w, h) = (self.pixmap.width() as f32, self.pixmap.height() as f32);
        if let Some(r) = tiny_skia::Rect::from_ltrb(x0, 0.0, w, h) {
            self.pixmap.fill_rect(r, &paint(236, 238, 242, 255), Transform::identity(), None);
        }
        let mut lines: Vec<(String, (u8, u8, u8))> = vec![
            (format!("{}  ep {}", s.scenario, s.episode), (0, 0, 0)),
            (format!("step {:>4}   t {:6.2} s", s.step, s.step as f32 * s.dt), (0, 0, 0)),
            (format!("v     {:+6.2} m/s", s.v), (0, 0, 0)),
            (format!("ω     {:+6.2} rad/s", s.omega), (0, 0, 0)),
            (format!("v_max {:4.2} m/s{}", s.v_max, if s.ghost { "  ghost" } else { "" }), (0, 0, 0)),
            (format!("goal  {:6.2} m", s.goal_distance), (0, 0, 0)),
            (
                match s.closest_gap {
                    Some(g) => format!("human {:6.2} m gap", g),
                    None => "human      -".to_string(),
                },
                (0, 0, 0),
            ),
            (format!("waypoints left {}", s.waypoints.len()), (0, 0, 0)),
            (String::new(), (0, 0, 0)),
            ("reward (episode sum)".to_string(), (60, 60, 60)),
        ];
        for (name, v) in &s.reward_totals {
            let col = if *v < 0.0 { (170, 30, 30) } else { (20, 110, 40) };
            lines.push((format!("  {name:<9} {v:+8.3}"), col));
        }
        if let Some(o) = &s.outcome {
            lines.push((String::new(), (0, 0, 0)));
            lines.push((format!("outcome: {o}"), if o == "goal" { (20, 110, 40) } else { (170, 30, 30) }));
        }
        for (k, (text, col)) in lines.iter().enumerate() {
            self.text(x0 as i32 + 10, 20 + k as i32 * LINE, text, *col);
        }
    }

    /// Draws `text` with its baseline at `y`.
    fn text(&mut self, x: i32, y: i32, text: &str, (r, g, b): (u8, u8, u8)) {
        let (width, height) = (self.pixmap.width() as i32, self.pixmap.height() as i32);
        let mut pen = x as f32;
        for ch in text.chars() {
            let font = &self.font;
            let (m, bitmap) = self.glyphs.entry(ch).or_insert_with(|| font.rasterize(ch, FONT_PX));
            let gx = pen.round() as i32 + m.xmin;
            let gy = y - (m.height as i32 + m.ymin);
            let data = self.pixmap.data_mut();
            for row in 0..m.height as i32 {
                for col in 0..m.width as i32 {
                    let (px, py) = (gx + col, gy + row);
                    if px < 0 || py < 0 || px >= width || py >= height {
                        continue;
                    }
                    let a = bitmap[(row * m.width as i32 + col) as usize] as u32;
                    let i = 4 * (py * width + px) as usize;
                    for (c, v) in [r, g, b].iter().enumerate() {
                        let dst = data[i + c] as u32;
                        data[i + c] = ((*v as u32 * a + dst * (255 - a) + 127) / 255) as u8;
                    }
                }
            }
            pen += m.advance_width;
        }
    }
}

fn mix(a: (u8, u8, u8), b: (u8, u8, u8), k: f32) -> (u8, u8, u8) {
    let f = |x: u8, y: u8| (x as f32 + (y as f32 - x as f32) * k).round() as u8;
    (f(a.0, b.0), f(a.1, b.1), f(a.2, b.2))
}

fn rect_path(x0: f32, y0: f32, x1: f32, y1: f32) -> Option<tiny_skia::Path> {
    tiny_skia::Rect::from_ltrb(x0, y0, x1, y1).map(PathBuilder::from_rect)
}

fn line(a: Vec2, b: Vec2) -> Option<tiny_skia::Path> {
    let mut pb = PathBuilder::new();
    pb.move_to(a.x, a.y);
    pb.line_to(b.x, b.y);
    pb.finish()
}

fn polygon(points: &[Vec2]) -> Option<tiny_skia::Path> {
    let mut pb = PathBuilder::new();
    pb.move_to(points[0].x, points[0].y);
    for p in &points[1..] {
        pb.line_to(p.x, p.y);
    }
    pb.close();
    pb.finish()
}

fn star(c: Vec2, outer: f32, inner: f32) -> Option<tiny_skia::Path> {
    let points: Vec<Vec2> = (0..10)
        .map(|k| {
            let r = if k % 2 == 0 { outer } else { inner };
            c + Vec2::from_angle(std::f32::consts::FRAC_PI_2 + k as f32 * std::f32::consts::PI / 5.0) * r
        })
        .collect();
    polygon(&points)
}

/// Index of `(r, g, b)` in [`gif_palette`]: a 6×7×6 colour cube, mapped without search.
#[inline]
fn cube_index(r: u8, g: u8, b: u8) -> u8 {
    let q = |v: u8, levels: u32| ((v as u32 * (levels - 1) + 127) / 255) as u8;
    (q(r, 6) * 7 + q(g, 7)) * 6 + q(b, 6)
}

/// The fixed GIF palette (252 colours of a 6×7×6 cube, padded to 256).
pub fn gif_palette() -> Vec<u8> {
    let mut p = Vec::with_capacity(256 * 3);
    let level = |i: u32, levels: u32| ((i * 255 + (levels - 1) / 2) / (levels - 1)) as u8;
    for r in 0..6 {
        for g in 0..7 {
            for b in 0..6 {
                p.extend_from_slice(&[level(r, 6), level(g, 7), level(b, 6)]);
            }
        }
    }
    p.resize(256 * 3, 0);
    p
}

/// Writes frames into an animated, looping GIF.
pub struct GifWriter<W: Write> {
    encoder: gif::Encoder<W>,
    indices: Vec<u8>,
    width: u16,
    height: u16,
    frames: usize,
}

impl<W: Write> GifWriter<W> {
    pub fn new(out: W, width: u32, height: u32) -> Result<Self, RenderError> {
        let (w, h) = (
            u16::try_from(width).map_err(|_| RenderError::Size(width, height))?,
            u16::try_from(height).map_err(|_| RenderError::Size(width, height))?,
        );
        let mut encoder =
            gif::Encoder::new(out, w, h, &gif_palette()).map_err(|e| RenderError::Encode(e.to_string()))?;
        encoder.set_repeat(gif::Repeat::Infinite).map_err(|e| RenderError::Encode(e.to_string()))?;
        Ok(Self {
            encoder,
            indices: vec![0; width as usize * height as usize],
            width: w,
            height: h,
            frames: 0,
        })
    }

    /// Adds a frame shown for `delay_cs` hundredths of a second.
    pub fn add(&mut self, pixmap: &Pixmap, delay_cs: u16) -> Result<(), RenderError> {
        if pixmap.width() != self.width as u32 || pixmap.height() != self.height as u32 {
            return Err(RenderError::Size(pixmap.width(), pixmap.height()));
        }
        for (dst, px) in self.indices.iter_mut().zip(pixmap.data().chunks_exact(4)) {
            *dst = cube_index(px[0], px[1], px[2]);
        }
        let mut frame = gif::Frame::from_indexed_pixels(self.width, self.height, self.indices.clone(), None);
        frame.delay = delay_cs;
        self.encoder.write_frame(&frame).map_err(|e| RenderError::Encode(e.to_string()))?;
        self.frames += 1;
        Ok(())
    }

    pub fn frames(&self) -> usize {
        self.frames
    }
}

/// FNV-1a over the frame's bytes: a stable fingerprint for snapshot tests.
pub fn fingerprint(pixmap: &Pixmap) -> u64 {
    pixmap
        .data()
        .iter()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn palette_round_trip_is_close() {
        let p = gif_palette();
        for (r, g, b) in [(0u8, 0u8, 0u8), (255, 255, 255), (31, 119, 180), (246, 246, 242), (214, 39, 40)] {
            let i = cube_index(r, g, b) as usize;
            let (pr, pg, pb) = (p[3 * i], p[3 * i + 1], p[3 * i + 2]);
            assert!(
                (pr as i32 - r as i32).abs() <= 26
                    && (pg as i32 - g as i32).abs() <= 22
                    && (pb as i32 - b as i32).abs() <= 26
            );
        }
        assert_eq!(cube_index(255, 255, 255), 251);
    }

    #[test]
    fn sizes_are_checked() {
        assert!(Renderer::new(10, 10).is_err());
        let square = Renderer::new(480, 480).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(square.contains("width more than"), "the panel needs width > height, and says so: {square}");
        assert!(Renderer::new(720, 480).is_ok());
    }
}
