//! TAGD, the spatio-temporal attention baseline of the paper's table (de Heuvel et al., RA-L
//! 2024), as the public LegNav code builds it.
//!
//! The scan is cut into sectors. Each sector gives two inputs:
//! - **spatial**: its rays as points (x, y) in the robot frame, followed by the waypoints;
//! - **temporal**: the descriptor `[c^{t−1}, c^t]`: the centroids of the returns of the previous
//!   scan (moved into the current robot frame by odometry) and of the current scan that lie
//!   within `group_radius` of the sector's closest current return, followed by the waypoints.
//!   A static object gives c^{t−1} ≈ c^t; a mover shows its displacement.
//!
//! Each stream embeds every sector with a shared MLP, scores it (softmax over the sectors) and
//! sums the sectors' feature vectors with those weights (SARL-style soft attention); the two
//! stream outputs concatenate into the embedding the heads read.
//!
//! The descriptor is computed from the observation row alone: odometry is the applied velocity
//! of the kin vector over one control period (exact unicycle), and the waypoints are virtual,
//! `waypoints` points `waypoint_spacing` apart on the straight line to the goal (the public
//! code's stand-in for the paper's A* path, which the policy's observation does not hold).

use burn::module::Module;
use burn::prelude::*;
use burn::tensor::activation::{relu, softmax};
use legnav_sim::geometry::Vec2;
use legnav_sim::observation::{ObservationScale, ray_angle};
use legnav_sim::robot::unicycle_step;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::nets::Mlp;
use crate::tensors::{matrix, to_vec};

/// How the previous scan is moved into the current robot frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Alignment {
    /// By the applied velocity over one control period (the public code's odometry).
    Odometry,
    /// Not at all: the robot's own motion shows up in every descriptor.
    None,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TagdConfig {
    /// How to read the observation row in physical units.
    pub scale: ObservationScale,
    /// Sectors the scan is cut into (they must divide the rays).
    pub sectors: usize,
    /// Returns within this distance (m) of a sector's closest return form its group.
    pub group_radius: f32,
    pub alignment: Alignment,
    pub waypoints: usize,
    pub waypoint_spacing: f32,
    /// Hidden and output widths of each stream's embedding MLP (ReLU after every layer).
    pub embedding: Vec<usize>,
    /// Hidden widths of the score MLP (its output is one logit per sector).
    pub score: Vec<usize>,
    /// Hidden widths of the feature MLP.
    pub feature: Vec<usize>,
    /// Width of each stream's output (the embedding is twice this).
    pub output: usize,
}

impl TagdConfig {
    /// The public LegNav code's TAGD for this observation: 36 sectors of 6 rays on 216, group
    /// radius 0.25 m, 5 waypoints 0.3 m apart, embedding 256-128-64, score 50-1, feature 50-30.
    pub fn public_code(scale: ObservationScale) -> Self {
        Self {
            scale,
            sectors: 36,
            group_radius: 0.25,
            alignment: Alignment::Odometry,
            waypoints: 5,
            waypoint_spacing: 0.3,
            embedding: vec![256, 128, 64],
            score: vec![50],
            feature: vec![50],
            output: 30,
        }
    }

    pub fn rays_per_sector(&self) -> usize {
        self.scale.rays / self.sectors.max(1)
    }
    /// Spatial input per sector: its points and the waypoints.
    pub fn spatial_len(&self) -> usize {
        2 * self.rays_per_sector() + 2 * self.waypoints
    }
    /// Temporal input per sector: the two centroids and the waypoints.
    pub fn temporal_len(&self) -> usize {
        4 + 2 * self.waypoints
    }
    pub fn embedding_len(&self) -> usize {
        2 * self.output
    }

    pub fn validate(&self) -> Result<(), String> {
        let s = &self.scale;
        if self.sectors == 0 || !s.rays.is_multiple_of(self.sectors) {
            return Err(format!("tagd: {} sectors do not divide {} rays", self.sectors, s.rays));
        }
        if s.frames < 2 {
            return Err(format!("tagd needs at least 2 stacked frames, the observation has {}", s.frames));
        }
        if self.embedding.is_empty() || self.output == 0 {
            return Err("tagd: the embedding MLP and the output need at least one width".into());
        }
        if !(self.group_radius > 0.0 && self.waypoint_spacing > 0.0 && s.dt > 0.0) {
            return Err("tagd: group_radius, waypoint_spacing and dt must be positive".into());
        }
        Ok(())
    }

    /// Writes one observation row's spatial (`sectors × spatial_len`) and temporal
    /// (`sectors × temporal_len`) inputs.
    pub fn sector_inputs(&self, obs: &[f32], spatial: &mut [f32], temporal: &mut [f32]) {
        let s = &self.scale;
        let (n, rays, per) = (s.frames, s.rays, self.rays_per_sector());
        let mut ranges = vec![0.0; rays];
        let points_in = |k: usize, ranges: &mut Vec<f32>| -> Vec<(Vec2, bool)> {
            s.frame_ranges(obs, k, ranges);
            ranges
                .iter()
                .enumerate()
                .map(|(i, &r)| {
                    let (sin, cos) = ray_angle(i, rays).sin_cos();
                    // A ray at d_max saw nothing: it keeps its place in the spatial input but is
                    // no return for the groups.
                    (Vec2::new(r * cos, r * sin), r < s.range - 1e-4)
                })
                .collect()
        };
        let now = points_in(n - 1, &mut ranges);
        let mut before = points_in(n - 2, &mut ranges);
        let view = s.view(obs);
        if self.alignment == Alignment::Odometry {
            // The robot's motion from frame t−1 to t, expressed in frame t−1.
            let (dx, dy, dtheta) = unicycle_step(0.0, 0.0, 0.0, view.v, view.omega, s.dt);
            let (sin, cos) = dtheta.sin_cos();
            for (p, _) in &mut before {
                let q = *p - Vec2::new(dx, dy);
                *p = Vec2::new(cos * q.x + sin * q.y, -sin * q.x + cos * q.y);
            }
        }
        let waypoints = self.virtual_waypoints(view.goal);
        let centroid = |points: &[(Vec2, bool)], centre: Vec2| -> Option<Vec2> {
            let (mut sum, mut count) = (Vec2::new(0.0, 0.0), 0usize);
            for &(p, hit) in points {
                if hit && (p - centre).norm() <= self.group_radius {
                    sum = sum + p;
                    count += 1;
                }
            }
            (count > 0).then(|| sum * (1.0 / count as f32))
        };
        let (ls, lt) = (self.spatial_len(), self.temporal_len());
        for k in 0..self.sectors {
            let sector = &now[k * per..(k + 1) * per];
            let sp = &mut spatial[k * ls..(k + 1) * ls];
            for (j, (p, _)) in sector.iter().enumerate() {
                sp[2 * j] = p.x;
                sp[2 * j + 1] = p.y;
            }
            sp[2 * per..].copy_from_slice(&waypoints);
            // The closest point of the sector (a return if it has any).
            let closest = sector
                .iter()
                .min_by(|a, b| a.0.norm().total_cmp(&b.0.norm()))
                .map_or(Vec2::new(0.0, 0.0), |(p, _)| *p);
            let current = centroid(&now, closest).unwrap_or(closest);
            // No previous return near it: no evidence of motion, so the descriptor says static.
            let previous = centroid(&before, closest).unwrap_or(current);
            let tp = &mut temporal[k * lt..(k + 1) * lt];
            tp[..4].copy_from_slice(&[previous.x, previous.y, current.x, current.y]);
            tp[4..].copy_from_slice(&waypoints);
        }
    }

    /// `waypoints` points `waypoint_spacing` apart from the robot towards `goal` (robot frame),
    /// none beyond the goal, flattened as (x, y) pairs.
    pub fn virtual_waypoints(&self, goal: Vec2) -> Vec<f32> {
        let distance = goal.norm();
        let direction = if distance > 1e-6 { goal * (1.0 / distance) } else { Vec2::new(0.0, 0.0) };
        (1..=self.waypoints)
            .flat_map(|j| {
                let w = direction * (j as f32 * self.waypoint_spacing).min(distance);
                [w.x, w.y]
            })
            .collect()
    }
}

/// One attention stream: embedding, softmax scores over the sectors, weighted feature sum.
#[derive(Module, Debug)]
pub struct AttentionStream {
    embed: Mlp,
    score: Mlp,
    feature: Mlp,
}

impl AttentionStream {
    fn new(input: usize, cfg: &TagdConfig, device: &Device) -> Self {
        let sizes = |first: usize, hidden: &[usize], last: usize| {
            let mut v = vec![first];
            v.extend_from_slice(hidden);
            v.push(last);
            v
        };
        let (embedded_hidden, embedded) = cfg.embedding.split_at(cfg.embedding.len() - 1);
        let e = embedded[0];
        Self {
            embed: Mlp::new(&sizes(input, embedded_hidden, e), device),
            score: Mlp::new(&sizes(e, &cfg.score, 1), device),
            feature: Mlp::new(&sizes(e, &cfg.feature, cfg.output), device),
        }
    }

    /// `x`: [B·S, input] → [B, output].
    fn forward(&self, x: Tensor<2>, rows: usize, sectors: usize) -> Tensor<2> {
        let e = relu(self.embed.forward(x));
        let weights = softmax(self.score.forward(e.clone()).reshape([rows, sectors]), 1);
        let features = self.feature.forward(e);
        let out = features.dims()[1];
        (features.reshape([rows, sectors, out]) * weights.unsqueeze_dim::<3>(2))
            .sum_dim(1)
            .reshape([rows, out])
    }
}

#[derive(Module, Debug)]
pub struct Tagd {
    spatial: AttentionStream,
    temporal: AttentionStream,
    #[module(skip)]
    cfg: TagdConfig,
}

impl Tagd {
    pub fn new(cfg: &TagdConfig, device: &Device) -> Self {
        Self {
            spatial: AttentionStream::new(cfg.spatial_len(), cfg, device),
            temporal: AttentionStream::new(cfg.temporal_len(), cfg, device),
            cfg: cfg.clone(),
        }
    }

    /// Observations [B, obs_len] → embedding [B, 2·output]. The sector inputs are computed on
    /// the CPU from the rows (nothing to differentiate there).
    pub fn forward(&self, obs: Tensor<2>) -> Tensor<2> {
        let [rows, len] = obs.dims();
        let device = obs.device();
        let values = to_vec(obs);
        let c = &self.cfg;
        let (ls, lt, sectors) = (c.sectors * c.spatial_len(), c.sectors * c.temporal_len(), c.sectors);
        let mut spatial = vec![0.0; rows * ls];
        let mut temporal = vec![0.0; rows * lt];
        values
            .par_chunks(len)
            .zip(spatial.par_chunks_mut(ls))
            .zip(temporal.par_chunks_mut(lt))
            .for_each(|((row, sp), tp)| c.sector_inputs(row, sp, tp));
        let s =
            self.spatial.forward(matrix(&spatial, rows * sectors, c.spatial_len(), &device), rows, sectors);
        let t = self.temporal.forward(
            matrix(&temporal, rows * sectors, c.temporal_len(), &device),
            rows,
            sectors,
        );
        Tensor::cat(vec![s, t], 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 8 rays (ray 4 straight ahead), 3 frames, d_max 5 m, robot radius 0.2 m, D = 10 m.
    fn scale() -> ObservationScale {
        ObservationScale {
            frames: 3,
            rays: 8,
            range: 5.0,
            robot_radius: 0.2,
            distance_scale: 10.0,
            vmax_span: 1.8,
            vmax_offset: 0.2,
            omega_max: 1.0,
            dt: 0.1,
        }
    }

    fn config() -> TagdConfig {
        TagdConfig { sectors: 4, ..TagdConfig::public_code(scale()) }
    }

    /// An observation row: the goal (robot frame, every frame), the applied (v, ω) at
    /// v_max 1.1, and per-frame ranges.
    fn row(goal: Vec2, v: f32, omega: f32, frames: [[f32; 8]; 3]) -> Vec<f32> {
        let s = scale();
        let mut obs = Vec::new();
        for _ in 0..3 {
            obs.extend([goal.x / 10.0, goal.y / 10.0, 0.0]);
        }
        let v_max = 1.1;
        obs.extend([v / v_max, omega, (v_max - 0.2) / 1.8, goal.norm() / 10.0, 0.0]);
        for f in frames {
            obs.extend(f.iter().map(|d| (s.range - d) / (s.range - s.robot_radius)));
        }
        assert_eq!(obs.len(), s.observation_len());
        obs
    }

    #[test]
    fn waypoints_by_hand() {
        let c = config();
        let w = c.virtual_waypoints(Vec2::new(0.0, 1.0));
        let expected = [0.0, 0.3, 0.0, 0.6, 0.0, 0.9, 0.0, 1.0, 0.0, 1.0];
        assert!(w.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-6), "{w:?}");
        assert!(c.virtual_waypoints(Vec2::new(0.0, 0.0)).iter().all(|x| *x == 0.0));
    }

    #[test]
    fn a_static_wall_ahead_has_no_displacement_once_odometry_is_applied() {
        // Driving at 1 m/s for 0.1 s towards a return 2.0 m ahead: it reads 1.9 m now.
        let free = [5.0; 8];
        let mut before = free;
        before[4] = 2.0;
        let mut now = free;
        now[4] = 1.9;
        let obs = row(Vec2::new(3.0, 0.0), 1.0, 0.0, [before, before, now]);
        let c = config();
        let (mut sp, mut tp) = (vec![0.0; 4 * c.spatial_len()], vec![0.0; 4 * c.temporal_len()]);
        c.sector_inputs(&obs, &mut sp, &mut tp);
        // Sector 2 holds rays 4 (ahead) and 5 (45° left, nothing seen).
        let t2 = &tp[2 * c.temporal_len()..3 * c.temporal_len()];
        for (got, want) in t2[..4].iter().zip([1.9, 0.0, 1.9, 0.0]) {
            assert!((got - want).abs() < 1e-4, "{:?}", &t2[..4]);
        }
        assert!((t2[4] - 0.3).abs() < 1e-6 && t2[5].abs() < 1e-6, "first waypoint 0.3 m ahead");
        let s2 = &sp[2 * c.spatial_len()..3 * c.spatial_len()];
        let far = 5.0 * std::f32::consts::FRAC_1_SQRT_2;
        for (got, want) in s2[..4].iter().zip([1.9, 0.0, far, far]) {
            assert!((got - want).abs() < 1e-4, "{:?}", &s2[..4]);
        }
        // Without alignment the robot's own motion looks like the wall moving 0.1 m closer.
        let raw = TagdConfig { alignment: Alignment::None, ..c.clone() };
        raw.sector_inputs(&obs, &mut sp, &mut tp);
        assert!((tp[2 * c.temporal_len()] - 2.0).abs() < 1e-4);
    }

    #[test]
    fn turning_is_compensated_and_a_mover_shows_its_displacement() {
        // The robot turns in place at 1 rad/s: over 0.1 s a static return at ray 4 (ahead) moves
        // to −0.1 rad in the new frame.
        let c = config();
        let (sin, cos) = (-0.1f32).sin_cos();
        let aligned = Vec2::new(2.0 * cos, 2.0 * sin);
        let free = [5.0; 8];
        let mut before = free;
        before[4] = 2.0;
        let mut now = free;
        now[4] = 2.0;
        let obs = row(Vec2::new(3.0, 0.0), 0.0, 1.0, [before, before, now]);
        let (mut sp, mut tp) = (vec![0.0; 4 * c.spatial_len()], vec![0.0; 4 * c.temporal_len()]);
        c.sector_inputs(&obs, &mut sp, &mut tp);
        let t2 = &tp[2 * c.temporal_len()..2 * c.temporal_len() + 4];
        // The centroid of the previous returns near the current one: the aligned point.
        for (got, want) in t2.iter().zip([aligned.x, aligned.y, 2.0, 0.0]) {
            assert!((got - want).abs() < 1e-4, "{t2:?} vs {aligned:?}");
        }
        // Standing still, a return that was 2.15 m ahead and is 2.0 m now came 0.15 m closer.
        let mut further = free;
        further[4] = 2.15;
        let obs = row(Vec2::new(3.0, 0.0), 0.0, 0.0, [further, further, now]);
        c.sector_inputs(&obs, &mut sp, &mut tp);
        let t2 = &tp[2 * c.temporal_len()..2 * c.temporal_len() + 4];
        for (got, want) in t2.iter().zip([2.15, 0.0, 2.0, 0.0]) {
            assert!((got - want).abs() < 1e-4, "{t2:?}");
        }
        // Nothing near it before: the descriptor says "static" instead of inventing a motion.
        let mut nothing_before = free;
        nothing_before[0] = 4.0;
        let obs = row(Vec2::new(3.0, 0.0), 0.0, 0.0, [nothing_before, nothing_before, now]);
        c.sector_inputs(&obs, &mut sp, &mut tp);
        let t2 = &tp[2 * c.temporal_len()..2 * c.temporal_len() + 4];
        assert_eq!(t2, &[2.0, 0.0, 2.0, 0.0]);
    }

    #[test]
    fn parameter_count_by_hand() {
        let device = crate::cpu_device();
        let c = TagdConfig::public_code(ObservationScale { rays: 216, ..scale() });
        assert_eq!((c.spatial_len(), c.temporal_len(), c.embedding_len()), (22, 14, 60));
        let tagd = Tagd::new(&c, &device);
        // Per stream: embedding in→256→128→64, score 64→50→1, feature 64→50→30.
        let tail =
            (256 * 128 + 128) + (128 * 64 + 64) + (64 * 50 + 50 + 50 + 1) + (64 * 50 + 50 + 50 * 30 + 30);
        let expected = (22 * 256 + 256 + tail) + (14 * 256 + 256 + tail);
        assert_eq!(tagd.num_params(), expected);
        let out = tagd.forward(Tensor::<2>::zeros([3, c.scale.observation_len()], &device));
        assert_eq!(out.dims(), [3, 60]);
    }

    /// On real LegNav rows (a robot driving an arc in a room with walls), aligning the previous
    /// scan by odometry shrinks the apparent motion of what it sees: mostly static walls.
    #[test]
    fn odometry_alignment_on_simulated_scans() {
        let mut cfg = legnav_sim::SimConfig::profile("paper").unwrap();
        cfg.lidar.noise = false;
        let model = legnav_sim::SimModel::new(cfg).unwrap();
        let settings = model.settings_for(&["random"], 6.0).unwrap();
        let mut env = legnav_sim::Env::new(model.clone(), 11, 0);
        let mut obs = vec![0.0; model.cfg.observation_len()];
        env.reset(&settings, &mut obs).unwrap();
        let aligned = TagdConfig::public_code(ObservationScale::of(&model.cfg));
        let raw = TagdConfig { alignment: Alignment::None, ..aligned.clone() };
        let (mut sp, mut tp) = (vec![0.0; 36 * 22], vec![0.0; 36 * 14]);
        let motion = |c: &TagdConfig, obs: &[f32], sp: &mut [f32], tp: &mut [f32]| -> f32 {
            c.sector_inputs(obs, sp, tp);
            tp.chunks(14).map(|t| Vec2::new(t[2] - t[0], t[3] - t[1]).norm()).sum::<f32>()
        };
        let (mut with, mut without) = (0.0, 0.0);
        for _ in 0..6 {
            env.step([0.8, 0.6], &mut obs);
            with += motion(&aligned, &obs, &mut sp, &mut tp);
            without += motion(&raw, &obs, &mut sp, &mut tp);
        }
        assert!(with < 0.5 * without, "apparent motion {with} aligned vs {without} raw");
    }

    /// TAGD trains under SAC, its policy file loads back to the same actions, and acting with
    /// the token-cache entry point falls back to the plain pass.
    #[test]
    fn tagd_trains_and_round_trips_through_a_policy_file() {
        use crate::acting::{ActMode, TokenCache};
        use crate::offpolicy::{OffPolicy, OffPolicyConfig};
        use crate::replay::Batch;
        use rand::SeedableRng;
        let small = TagdConfig {
            embedding: vec![16, 8],
            score: vec![4],
            feature: vec![4],
            output: 4,
            ..TagdConfig::public_code(ObservationScale { rays: 24, ..scale() })
        };
        let small = TagdConfig { sectors: 4, ..small };
        assert_eq!(small.rays_per_sector(), 6, "24 rays in 4 sectors");
        let obs_len = small.scale.observation_len();
        let cfg = OffPolicyConfig {
            actor_hidden: vec![8],
            critic_hidden: vec![8],
            batch_size: 4,
            ..OffPolicyConfig::tagd_sac(small)
        };
        let mut learner = OffPolicy::new(cfg, obs_len, 2, 3).unwrap();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
        let mut v =
            |n: usize| (0..n).map(|_| rand::RngExt::random_range(&mut rng, 0.0f32..1.0)).collect::<Vec<_>>();
        let batch = Batch {
            size: 4,
            obs: v(4 * obs_len),
            next_obs: v(4 * obs_len),
            actions: v(8),
            rewards: v(4),
            terminated: vec![0.0; 4],
            discounts: Vec::new(),
        };
        let before = learner.policy().act(
            &batch.obs,
            4,
            ActMode::Deterministic,
            &mut rand_pcg::Pcg64Mcg::seed_from_u64(0),
        );
        for _ in 0..5 {
            let l = learner.update(&batch);
            assert!(l.critic.is_finite() && l.actor.is_finite(), "{l:?}");
        }
        let mut r = rand_pcg::Pcg64Mcg::seed_from_u64(0);
        let after = learner.policy().act(&batch.obs, 4, ActMode::Deterministic, &mut r);
        assert_ne!(before, after, "five updates moved nothing");
        let bytes = learner.policy_bytes(2, Some("paper")).unwrap();
        let (header, loaded) = crate::policy_file::load_policy(&bytes, "mem").unwrap();
        assert_eq!(header.model.name(), "tagd");
        assert_eq!(loaded.act(&batch.obs, 4, ActMode::Deterministic, &mut r), after);
        let cached = loaded.act_cached(
            &mut TokenCache::default(),
            &batch.obs,
            &[true; 4],
            ActMode::Deterministic,
            &mut r,
        );
        assert_eq!(cached, after);
    }

    #[test]
    fn attention_weights_sum_to_one_over_sectors() {
        // With identical sectors the weighted sum equals any one sector's feature vector.
        let device = crate::cpu_device();
        let c = config();
        let stream = AttentionStream::new(3, &c, &device);
        let one = Tensor::<2>::from_data(TensorData::new(vec![0.3f32, -1.0, 2.0], [1, 3]), &device);
        let four = one.clone().repeat_dim(0, 4);
        let pooled = to_vec(stream.forward(four, 1, 4));
        let single = to_vec(stream.feature.forward(relu(stream.embed.forward(one))));
        assert!(pooled.iter().zip(&single).all(|(a, b)| (a - b).abs() < 1e-5), "{pooled:?} vs {single:?}");
    }
}
