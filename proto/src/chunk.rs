//! Building and checking [`TrajectoryChunk`]s.
//!
//! An actor records, per step and env, the next observation's global part and newest frame
//! (the rest of the stack is the previous stack shifted by one frame), the action, reward and
//! the two flags; rows whose episode ended also record the new episode's first observation.
//! The learner rebuilds every (s, a, r, s′, terminated) from that, after [`validate`] has
//! checked every length, every flag byte and that every float is finite.

use std::sync::Arc;

use bytes::Bytes;
use half::f16;

use crate::PROTOCOL_VERSION;
use crate::v1::{FloatEncoding, TrajectoryChunk};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ChunkError {
    #[error("protocol version {found}, expected {PROTOCOL_VERSION}")]
    Version { found: u32 },
    #[error("shape: {0}")]
    Shape(String),
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    #[error("flag byte {value} in {field} (must be 0 or 1)")]
    Flag { field: &'static str, value: u8 },
    #[error("chunk too large: {0} transitions (limit {1})")]
    TooLarge(usize, usize),
    #[error("{0}")]
    Inconsistent(String),
    #[error("{field}[{index}] = {value} is outside [{low}, {high}], the range the simulator writes it in")]
    OutOfRange { field: &'static str, index: usize, value: f32, low: f32, high: f32 },
}

impl ChunkError {
    /// A short stable label for counters.
    pub fn label(&self) -> &'static str {
        match self {
            Self::Version { .. } => "version",
            Self::Shape(_) => "shape",
            Self::NonFinite(_) => "non_finite",
            Self::Flag { .. } => "flag",
            Self::TooLarge(..) => "oversize",
            Self::Inconsistent(_) => "inconsistent",
            Self::OutOfRange { .. } => "out_of_range",
        }
    }
}

/// How an observation splits into a global part and frames (mirrors the replay layout).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    pub observation_len: usize,
    pub global_len: usize,
    pub frame_len: usize,
}

impl Layout {
    pub fn frames(&self) -> usize {
        (self.observation_len.saturating_sub(self.global_len)).checked_div(self.frame_len).unwrap_or(0)
    }
    /// Values recorded per step and env for the next observation.
    fn step_global(&self) -> usize {
        if self.frame_len == 0 { self.observation_len } else { self.global_len }
    }
}

fn pack(values: &[f32], encoding: FloatEncoding) -> Bytes {
    match encoding {
        FloatEncoding::F32 => values.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>().into(),
        FloatEncoding::F16 => {
            values.iter().flat_map(|&v| f16::from_f32(v).to_le_bytes()).collect::<Vec<u8>>().into()
        }
    }
}

fn unpack(
    bytes: &[u8],
    encoding: FloatEncoding,
    field: &'static str,
    expected: usize,
) -> Result<Vec<f32>, ChunkError> {
    let width = match encoding {
        FloatEncoding::F32 => 4,
        FloatEncoding::F16 => 2,
    };
    if bytes.len() != expected * width {
        return Err(ChunkError::Shape(format!(
            "{field}: {} bytes, expected {} ({expected} values)",
            bytes.len(),
            expected * width
        )));
    }
    let values: Vec<f32> = match encoding {
        FloatEncoding::F32 => {
            bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
        }
        FloatEncoding::F16 => {
            bytes.chunks_exact(2).map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32()).collect()
        }
    };
    if values.iter().any(|v| !v.is_finite()) {
        return Err(ChunkError::NonFinite(field));
    }
    Ok(values)
}

fn flags(bytes: &[u8], field: &'static str, expected: usize) -> Result<Vec<bool>, ChunkError> {
    if bytes.len() != expected {
        return Err(ChunkError::Shape(format!("{field}: {} bytes, expected {expected}", bytes.len())));
    }
    bytes
        .iter()
        .map(|&b| match b {
            0 => Ok(false),
            1 => Ok(true),
            value => Err(ChunkError::Flag { field, value }),
        })
        .collect()
}

/// Records one chunk on the actor side.
#[derive(Clone, Debug)]
pub struct ChunkBuilder {
    layout: Layout,
    action_len: usize,
    num_envs: usize,
    encoding: FloatEncoding,
    steps: usize,
    initial: Vec<f32>,
    next_globals: Vec<f32>,
    next_frames: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<u8>,
    truncated: Vec<u8>,
    reset_rows: Vec<u32>,
    reset_obs: Vec<f32>,
}

impl ChunkBuilder {
    pub fn new(layout: Layout, action_len: usize, num_envs: usize, encoding: FloatEncoding) -> Self {
        Self {
            layout,
            action_len,
            num_envs,
            encoding,
            steps: 0,
            initial: Vec::new(),
            next_globals: Vec::new(),
            next_frames: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            terminated: Vec::new(),
            truncated: Vec::new(),
            reset_rows: Vec::new(),
            reset_obs: Vec::new(),
        }
    }

    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Starts a chunk from the current observations of every env.
    pub fn start(&mut self, observations: &[f32]) {
        self.steps = 0;
        self.initial.clear();
        self.initial.extend_from_slice(observations);
        for v in [
            &mut self.next_globals,
            &mut self.next_frames,
            &mut self.actions,
            &mut self.rewards,
            &mut self.reset_obs,
        ] {
            v.clear();
        }
        self.terminated.clear();
        self.truncated.clear();
        self.reset_rows.clear();
    }

    /// One step of every env: `next_rows` is each env's next observation (the final one of an
    /// ended episode), `new_episode` the observation the env continues from (equal to the
    /// next one unless the episode ended).
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &mut self,
        actions: &[f32],
        rewards: &[f32],
        terminated: &[bool],
        truncated: &[bool],
        next_rows: &[f32],
        new_episode: &[f32],
    ) {
        let (o, g, r) = (self.layout.observation_len, self.layout.step_global(), self.layout.frame_len);
        for i in 0..self.num_envs {
            let next = &next_rows[i * o..(i + 1) * o];
            self.next_globals.extend_from_slice(&next[..g]);
            if r > 0 {
                self.next_frames.extend_from_slice(&next[o - r..]);
            }
            if terminated[i] || truncated[i] {
                self.reset_rows.push((self.steps * self.num_envs + i) as u32);
                self.reset_obs.extend_from_slice(&new_episode[i * o..(i + 1) * o]);
            }
        }
        self.actions.extend_from_slice(actions);
        self.rewards.extend_from_slice(rewards);
        self.terminated.extend(terminated.iter().map(|&b| u8::from(b)));
        self.truncated.extend(truncated.iter().map(|&b| u8::from(b)));
        self.steps += 1;
    }

    /// The finished message.
    pub fn finish(
        &self,
        actor_id: u32,
        seq: u64,
        weights_version: u64,
        curriculum_version: u64,
        env_ids: &[u32],
    ) -> TrajectoryChunk {
        let f32s = FloatEncoding::F32;
        TrajectoryChunk {
            protocol_version: PROTOCOL_VERSION,
            actor_id,
            seq,
            weights_version,
            curriculum_version,
            num_envs: self.num_envs as u32,
            steps: self.steps as u32,
            observation_len: self.layout.observation_len as u32,
            global_len: self.layout.global_len as u32,
            frame_len: self.layout.frame_len as u32,
            action_len: self.action_len as u32,
            encoding: self.encoding as i32,
            initial_observations: pack(&self.initial, self.encoding),
            next_globals: pack(&self.next_globals, self.encoding),
            next_frames: pack(&self.next_frames, self.encoding),
            actions: pack(&self.actions, f32s),
            rewards: pack(&self.rewards, f32s),
            terminated: self.terminated.clone().into(),
            truncated: self.truncated.clone().into(),
            reset_rows: self.reset_rows.clone(),
            reset_observations: pack(&self.reset_obs, self.encoding),
            env_ids: env_ids.to_vec(),
        }
    }
}

/// One rebuilt transition.
pub struct Transition<'a> {
    pub env_id: u32,
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub reward: f32,
    pub next_obs: &'a [f32],
    pub terminated: bool,
    pub truncated: bool,
}

/// A chunk that passed [`validate`], decoded to f32.
#[derive(Debug)]
pub struct DecodedChunk {
    pub actor_id: u32,
    pub seq: u64,
    pub weights_version: u64,
    pub layout: Layout,
    pub action_len: usize,
    pub num_envs: usize,
    pub steps: usize,
    pub env_ids: Vec<u32>,
    initial: Vec<f32>,
    next_globals: Vec<f32>,
    next_frames: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    reset_rows: Vec<u32>,
    reset_obs: Vec<f32>,
}

/// What the receiver expects.
#[derive(Clone, Debug)]
pub struct Expect {
    pub layout: Layout,
    pub action_len: usize,
    pub max_transitions: usize,
    /// The ranges every value must lie in (`None`: finite is enough).
    pub ranges: Option<Arc<ValueRanges>>,
}

/// The closed range of each value a chunk carries: per index of an observation row, and one
/// for every action value and one for the rewards.
#[derive(Clone, Debug, PartialEq)]
pub struct ValueRanges {
    pub observation: Vec<[f32; 2]>,
    pub action: [f32; 2],
    pub reward: [f32; 2],
}

/// Checks that `values`, rows of `ranges.len()` values each, lie in `ranges` index by index.
fn check_rows(values: &[f32], ranges: &[[f32; 2]], field: &'static str) -> Result<(), ChunkError> {
    if ranges.is_empty() {
        return Ok(());
    }
    for (k, (&value, [low, high])) in values.iter().zip(ranges.iter().cycle()).enumerate() {
        if !(*low..=*high).contains(&value) {
            return Err(ChunkError::OutOfRange { field, index: k, value, low: *low, high: *high });
        }
    }
    Ok(())
}

/// Checks a chunk against the receiver's layout and limits and decodes it.
pub fn validate(chunk: &TrajectoryChunk, expect: &Expect) -> Result<DecodedChunk, ChunkError> {
    if chunk.protocol_version != PROTOCOL_VERSION {
        return Err(ChunkError::Version { found: chunk.protocol_version });
    }
    let layout = Layout {
        observation_len: chunk.observation_len as usize,
        global_len: chunk.global_len as usize,
        frame_len: chunk.frame_len as usize,
    };
    if layout != expect.layout || chunk.action_len as usize != expect.action_len {
        return Err(ChunkError::Shape(format!(
            "observation {}/{}/{} and {} actions; the learner expects {}/{}/{} and {}",
            layout.observation_len,
            layout.global_len,
            layout.frame_len,
            chunk.action_len,
            expect.layout.observation_len,
            expect.layout.global_len,
            expect.layout.frame_len,
            expect.action_len
        )));
    }
    let (b, t) = (chunk.num_envs as usize, chunk.steps as usize);
    if b == 0 || t == 0 {
        return Err(ChunkError::Shape(format!("{b} envs × {t} steps is empty")));
    }
    if b.saturating_mul(t) > expect.max_transitions {
        return Err(ChunkError::TooLarge(b.saturating_mul(t), expect.max_transitions));
    }
    if chunk.env_ids.len() != b {
        return Err(ChunkError::Shape(format!("{} env ids for {b} envs", chunk.env_ids.len())));
    }
    let encoding = FloatEncoding::try_from(chunk.encoding)
        .map_err(|_| ChunkError::Shape(format!("unknown float encoding {}", chunk.encoding)))?;
    let (o, a, n) = (layout.observation_len, expect.action_len, b * t);
    let frames = if layout.frame_len == 0 { 0 } else { layout.frame_len };
    let initial = unpack(&chunk.initial_observations, encoding, "initial_observations", b * o)?;
    let next_globals = unpack(&chunk.next_globals, encoding, "next_globals", n * layout.step_global())?;
    let next_frames = unpack(&chunk.next_frames, encoding, "next_frames", n * frames)?;
    let actions = unpack(&chunk.actions, FloatEncoding::F32, "actions", n * a)?;
    let rewards = unpack(&chunk.rewards, FloatEncoding::F32, "rewards", n)?;
    let terminated = flags(&chunk.terminated, "terminated", n)?;
    let truncated = flags(&chunk.truncated, "truncated", n)?;
    let ended: Vec<u32> =
        (0..n as u32).filter(|&k| terminated[k as usize] || truncated[k as usize]).collect();
    if ended != chunk.reset_rows {
        return Err(ChunkError::Inconsistent(format!(
            "reset_rows lists {} rows, the flags end {} episodes",
            chunk.reset_rows.len(),
            ended.len()
        )));
    }
    if let Some(k) = (0..n).find(|&k| terminated[k] && truncated[k]) {
        return Err(ChunkError::Inconsistent(format!("row {k} is both terminated and truncated")));
    }
    let reset_obs = unpack(&chunk.reset_observations, encoding, "reset_observations", ended.len() * o)?;
    if let Some(r) = &expect.ranges {
        if r.observation.len() != o {
            return Err(ChunkError::Shape(format!(
                "the receiver has ranges for {} observation values, the layout has {o}",
                r.observation.len()
            )));
        }
        check_rows(&initial, &r.observation, "initial_observations")?;
        // Each step records the next observation's global part and its newest frame.
        check_rows(&next_globals, &r.observation[..layout.step_global()], "next_globals")?;
        check_rows(&next_frames, &r.observation[o - frames..], "next_frames")?;
        check_rows(&reset_obs, &r.observation, "reset_observations")?;
        check_rows(&actions, &[r.action], "actions")?;
        check_rows(&rewards, &[r.reward], "rewards")?;
    }
    Ok(DecodedChunk {
        actor_id: chunk.actor_id,
        seq: chunk.seq,
        weights_version: chunk.weights_version,
        layout,
        action_len: a,
        num_envs: b,
        steps: t,
        env_ids: chunk.env_ids.clone(),
        initial,
        next_globals,
        next_frames,
        actions,
        rewards,
        terminated,
        truncated,
        reset_rows: chunk.reset_rows.clone(),
        reset_obs,
    })
}

impl DecodedChunk {
    pub fn transitions(&self) -> usize {
        self.num_envs * self.steps
    }
    pub fn episodes_ended(&self) -> usize {
        self.reset_rows.len()
    }

    /// Calls `f` with every transition in step-major order, rebuilding the stacks.
    pub fn for_each(&self, mut f: impl FnMut(Transition<'_>)) {
        let (b, o, a) = (self.num_envs, self.layout.observation_len, self.action_len);
        let (g, r) = (self.layout.step_global(), self.layout.frame_len);
        let mut current = self.initial.clone();
        let mut next = vec![0.0; o];
        let mut resets = 0;
        for t in 0..self.steps {
            for i in 0..b {
                let k = t * b + i;
                let obs = &current[i * o..(i + 1) * o];
                next[..g].copy_from_slice(&self.next_globals[k * g..(k + 1) * g]);
                if r > 0 {
                    // Shift the frames by one and append the newest.
                    next[g..o - r].copy_from_slice(&obs[g + r..]);
                    next[o - r..].copy_from_slice(&self.next_frames[k * r..(k + 1) * r]);
                }
                f(Transition {
                    env_id: self.env_ids[i],
                    obs,
                    action: &self.actions[k * a..(k + 1) * a],
                    reward: self.rewards[k],
                    next_obs: &next,
                    terminated: self.terminated[k],
                    truncated: self.truncated[k],
                });
                let row = &mut current[i * o..(i + 1) * o];
                if self.terminated[k] || self.truncated[k] {
                    row.copy_from_slice(&self.reset_obs[resets * o..(resets + 1) * o]);
                    resets += 1;
                } else {
                    row.copy_from_slice(&next);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LAYOUT: Layout = Layout { observation_len: 8, global_len: 2, frame_len: 2 };

    /// Two envs with FIFO stacks of 3 frames of 2 values; env 1's episode ends at step 1.
    /// (obs, next obs, terminated, truncated) of every recorded transition.
    type Expected = Vec<(Vec<f32>, Vec<f32>, bool, bool)>;

    fn recorded() -> (TrajectoryChunk, Expected) {
        let mut b = ChunkBuilder::new(LAYOUT, 1, 2, FloatEncoding::F32);
        let obs_of = |env: usize, t: usize| -> Vec<f32> {
            let v = |k: usize| (100 * env + 10 * t + k) as f32;
            vec![v(0), -v(0), v(1), v(1), v(2), v(2), v(3), v(3)]
        };
        // Stacks: frames are v(1), v(2), v(3) at time t; the next stack at t+1 holds v(2),
        // v(3) of t and a new frame. Build consistent observations by shifting.
        let mut current: Vec<Vec<f32>> = vec![obs_of(0, 0), obs_of(1, 0)];
        b.start(&current.concat());
        let mut expected = Vec::new();
        for t in 0..3 {
            let mut next_rows = Vec::new();
            let mut continue_rows = Vec::new();
            let (mut term, mut trunc) = (vec![false; 2], vec![false; 2]);
            for (i, obs) in current.iter().enumerate() {
                let mut next = obs.clone();
                next[0] = (1000 + 100 * i + t) as f32;
                next.copy_within(4..8, 2);
                next[6] = (500 + t) as f32;
                next[7] = (600 + t) as f32;
                let ended = i == 1 && t == 1;
                term[i] = ended;
                trunc[i] = i == 0 && t == 2;
                expected.push((obs.clone(), next.clone(), term[i], trunc[i]));
                next_rows.extend_from_slice(&next);
                continue_rows.extend_from_slice(&if ended || trunc[i] {
                    obs_of(i, 50)
                } else {
                    next.clone()
                });
            }
            b.record(&[t as f32, t as f32 + 0.5], &[1.0, 2.0], &term, &trunc, &next_rows, &continue_rows);
            current = continue_rows.chunks(8).map(|c| c.to_vec()).collect();
        }
        (b.finish(7, 3, 11, 2, &[40, 41]), expected)
    }

    fn expect() -> Expect {
        Expect { layout: LAYOUT, action_len: 1, max_transitions: 64, ranges: None }
    }

    #[test]
    fn chunks_rebuild_every_transition_exactly() {
        let (chunk, expected) = recorded();
        // Frames once: 6 next values per transition (2 global + 1 frame of 2)... not 2 × 8.
        assert_eq!(chunk.next_globals.len() + chunk.next_frames.len(), 6 * 4 * 4);
        let decoded = validate(&chunk, &expect()).unwrap();
        assert_eq!((decoded.transitions(), decoded.episodes_ended()), (6, 2));
        let mut k = 0;
        decoded.for_each(|tr| {
            let (obs, next, term, trunc) = &expected[k];
            assert_eq!(tr.obs, &obs[..], "transition {k}");
            assert_eq!(tr.next_obs, &next[..], "transition {k}");
            assert_eq!((tr.terminated, tr.truncated), (*term, *trunc));
            assert_eq!(tr.env_id, [40, 41][k % 2]);
            k += 1;
        });
        assert_eq!(k, 6);
    }

    #[test]
    fn malformed_chunks_are_rejected_with_a_reason() {
        let (good, _) = recorded();
        let check = |c: TrajectoryChunk| validate(&c, &expect()).unwrap_err().label();
        assert_eq!(check(TrajectoryChunk { protocol_version: 9, ..good.clone() }), "version");
        assert_eq!(check(TrajectoryChunk { observation_len: 9, ..good.clone() }), "shape");
        assert_eq!(check(TrajectoryChunk { rewards: good.rewards.slice(0..4), ..good.clone() }), "shape");
        let mut nan = good.rewards.to_vec();
        nan[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(check(TrajectoryChunk { rewards: nan.into(), ..good.clone() }), "non_finite");
        let mut flag = good.terminated.to_vec();
        flag[0] = 7;
        assert_eq!(check(TrajectoryChunk { terminated: flag.into(), ..good.clone() }), "flag");
        assert_eq!(check(TrajectoryChunk { reset_rows: vec![], ..good.clone() }), "inconsistent");
        assert_eq!(check(TrajectoryChunk { num_envs: 1000, steps: 1000, ..good.clone() }), "oversize");
        assert_eq!(check(TrajectoryChunk { env_ids: vec![1], ..good.clone() }), "shape");
        assert_eq!(check(TrajectoryChunk { encoding: 5, ..good }), "shape");
    }

    /// With ranges, a finite value the simulator cannot write (a reward of 3e38) is refused as
    /// `out_of_range`, naming the field, the index and the range.
    #[test]
    fn values_outside_their_ranges_are_refused_as_out_of_range() {
        let (good, _) = recorded();
        let wide =
            ValueRanges { observation: vec![[-1e4, 1e4]; 8], action: [-5.0, 5.0], reward: [-5.0, 5.0] };
        let with = |r: ValueRanges| Expect { ranges: Some(Arc::new(r)), ..expect() };
        assert!(validate(&good, &with(wide.clone())).is_ok());
        let refused = |c: &TrajectoryChunk, r: ValueRanges| match validate(c, &with(r)) {
            Err(e @ ChunkError::OutOfRange { field, .. }) => (e.label(), field, e.to_string()),
            other => panic!("{other:?}"),
        };
        let mut huge = good.rewards.to_vec();
        huge[4..8].copy_from_slice(&3e38f32.to_le_bytes());
        let poisoned = TrajectoryChunk { rewards: huge.into(), ..good.clone() };
        let (label, field, text) = refused(&poisoned, wide.clone());
        assert_eq!((label, field), ("out_of_range", "rewards"));
        assert!(text.contains("rewards[1] = 300000000000000000000000000000000000000"), "{text}");
        // Actions t and t + 0.5 for t < 3: 2.5 is beyond ±2.
        assert_eq!(refused(&good, ValueRanges { action: [-2.0, 2.0], ..wide.clone() }).1, "actions");
        // Index 7 holds 3 and 103 in the first observations, 600 + t in the newest frames.
        let mut obs = wide.observation.clone();
        obs[7] = [0.0, 200.0];
        assert_eq!(refused(&good, ValueRanges { observation: obs.clone(), ..wide.clone() }).1, "next_frames");
        obs[7] = [0.0, 50.0];
        assert_eq!(
            refused(&good, ValueRanges { observation: obs, ..wide.clone() }).1,
            "initial_observations"
        );
        // Ranges for another layout are a shape error, not a silent pass.
        let short = ValueRanges { observation: vec![[-1e4, 1e4]; 5], ..wide };
        assert_eq!(validate(&good, &with(short)).unwrap_err().label(), "shape");
    }

    #[test]
    fn half_precision_observations_round_trip() {
        let mut b = ChunkBuilder::new(LAYOUT, 1, 1, FloatEncoding::F16);
        let obs = [0.5f32, 0.25, 0.1, 0.2, 0.3, 0.4, 0.6, 0.7];
        b.start(&obs);
        let next = [0.5f32, 0.25, 0.3, 0.4, 0.6, 0.7, 0.8, 0.9];
        b.record(&[0.0], &[1.0], &[false], &[false], &next, &next);
        let c = b.finish(0, 0, 0, 0, &[0]);
        let d = validate(&c, &expect()).unwrap();
        d.for_each(|tr| {
            for (x, y) in tr.next_obs.iter().zip(&next) {
                assert!((x - y).abs() < 1e-3);
            }
        });
    }
}
