//! A uniform replay buffer that stores each LiDAR frame once.
//!
//! An observation is `[global | frame 0 … frame N−1]` (oldest frame first). Consecutive
//! observations of one environment share N−1 frames, so a transition keeps its global parts,
//! its action, reward and termination flag, and the ids of its 2N frames in a separate frame
//! ring; the stacks are rebuilt by id when sampling. Each transition also keeps its true next
//! observation (the final one at a truncation) and a termination flag (not truncation), so
//! time-limit endings bootstrap.
//!
//! Frames live in a ring of their own; a transition whose oldest frame has been overwritten is
//! dropped (from the old end) or skipped when sampled, never rebuilt from newer data.

use std::collections::HashMap;

use half::f16;
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

/// How observations split into a global part and a stack of frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObsLayout {
    pub global: usize,
    pub frames: usize,
    pub frame_len: usize,
}

impl ObsLayout {
    /// An observation without frames (e.g. Pendulum): everything is global.
    pub fn flat(len: usize) -> Self {
        Self { global: len, frames: 0, frame_len: 0 }
    }
    pub fn observation_len(&self) -> usize {
        self.global + self.frames * self.frame_len
    }
}

/// Precision of the stored frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FramePrecision {
    F32,
    /// Half precision: half the memory; the normalised LiDAR values in [0, 1] keep ~3 digits.
    F16,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
enum FrameStore {
    F32(Vec<f32>),
    F16(Vec<u16>),
}

/// A sampled mini-batch, row-major, with full observations.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    pub size: usize,
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminated: Vec<f32>,
}

/// The whole buffer, serialisable for trainer checkpoints.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ReplayBuffer {
    layout: ObsLayout,
    action_len: usize,
    capacity: usize,
    /// Slot of the next transition and number of live ones (ending just before `head`).
    head: usize,
    len: usize,
    global: Vec<f32>,
    next_global: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    /// 2N ids per transition: the observation's N frames, then the next observation's N.
    frame_ids: Vec<u64>,
    frame_capacity: usize,
    frames: FrameStore,
    /// Id the next stored frame gets; frame `id` lives in slot `id % frame_capacity`.
    next_frame_id: u64,
    /// Per stream (one environment of one actor): the frame ids of its last next observation.
    streams: HashMap<u64, Vec<u64>>,
}

impl ReplayBuffer {
    /// A flat-observation buffer (no frame sharing).
    pub fn new(capacity: usize, obs_len: usize, action_len: usize) -> Self {
        Self::with_layout(capacity, ObsLayout::flat(obs_len), action_len, FramePrecision::F32)
    }

    pub fn with_layout(
        capacity: usize,
        layout: ObsLayout,
        action_len: usize,
        precision: FramePrecision,
    ) -> Self {
        assert!(capacity > 0, "a replay buffer needs room for one transition");
        let n = layout.frames;
        // Steady state: one new frame per transition; an episode start adds one more (identical
        // frames of a reset stack are stored once). A quarter of slack covers episodes of ≥ 4
        // steps; shorter ones make the oldest transitions expire early, never wrongly.
        let frame_capacity = if n == 0 { 0 } else { capacity + capacity / 4 + 4 * n };
        // Storage grows with the first pass through the ring (so a checkpoint of a young
        // buffer is small), then stays put.
        Self {
            layout,
            action_len,
            capacity,
            head: 0,
            len: 0,
            global: Vec::new(),
            next_global: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            terminated: Vec::new(),
            frame_ids: Vec::new(),
            frame_capacity,
            frames: match precision {
                FramePrecision::F32 => FrameStore::F32(Vec::new()),
                FramePrecision::F16 => FrameStore::F16(Vec::new()),
            },
            next_frame_id: 0,
            streams: HashMap::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    pub fn layout(&self) -> ObsLayout {
        self.layout
    }
    pub fn action_len(&self) -> usize {
        self.action_len
    }
    /// Frames stored so far (including overwritten ones).
    pub fn frames_stored(&self) -> u64 {
        self.next_frame_id
    }

    /// Bytes of storage per transition slot, frame ring included.
    pub fn bytes_per_transition(&self) -> f64 {
        let fixed = 4 * (2 * self.layout.global + self.action_len + 1) + 1 + 8 * 2 * self.layout.frames;
        let frame_bytes = match self.frames {
            FrameStore::F32(_) => 4,
            FrameStore::F16(_) => 2,
        } * self.layout.frame_len
            * self.frame_capacity;
        fixed as f64 + frame_bytes as f64 / self.capacity as f64
    }

    /// Bytes per transition of a buffer storing both observations in full as f32.
    pub fn naive_bytes_per_transition(&self) -> usize {
        4 * (2 * self.layout.observation_len() + self.action_len + 1) + 1
    }

    fn frame_slot(&self, id: u64) -> usize {
        (id % self.frame_capacity as u64) as usize
    }

    fn frame_alive(&self, id: u64) -> bool {
        id + self.frame_capacity as u64 >= self.next_frame_id
    }

    fn frame_equals(&self, id: u64, values: &[f32]) -> bool {
        let l = self.layout.frame_len;
        let s = self.frame_slot(id) * l;
        match &self.frames {
            FrameStore::F32(v) => v[s..s + l] == *values,
            FrameStore::F16(v) => {
                v[s..s + l].iter().zip(values).all(|(&h, &x)| h == f16::from_f32(x).to_bits())
            }
        }
    }

    fn store_frame(&mut self, values: &[f32]) -> u64 {
        let id = self.next_frame_id;
        let l = self.layout.frame_len;
        let s = self.frame_slot(id) * l;
        match &mut self.frames {
            FrameStore::F32(v) => {
                if v.len() < s + l {
                    v.resize(s + l, 0.0);
                }
                v[s..s + l].copy_from_slice(values)
            }
            FrameStore::F16(v) => {
                if v.len() < s + l {
                    v.resize(s + l, 0);
                }
                for (h, &x) in v[s..s + l].iter_mut().zip(values) {
                    *h = f16::from_f32(x).to_bits();
                }
            }
        }
        self.next_frame_id += 1;
        id
    }

    fn read_frame(&self, id: u64, out: &mut Vec<f32>) {
        let l = self.layout.frame_len;
        let s = self.frame_slot(id) * l;
        match &self.frames {
            FrameStore::F32(v) => out.extend_from_slice(&v[s..s + l]),
            FrameStore::F16(v) => out.extend(v[s..s + l].iter().map(|&h| f16::from_bits(h).to_f32())),
        }
    }

    fn frame<'a>(&self, obs: &'a [f32], f: usize) -> &'a [f32] {
        let (g, l) = (self.layout.global, self.layout.frame_len);
        &obs[g + f * l..g + (f + 1) * l]
    }

    /// Ids for the frames of `obs`, reusing `known` (ids of frames this stream stored before,
    /// in stack order) where the values match, storing the rest. A frame equal to the one just
    /// before it in the stack shares its id (reset stacks repeat the first scan).
    fn stack_ids(&mut self, obs: &[f32], known: &[u64], out: &mut [u64]) {
        for f in 0..self.layout.frames {
            let values = self.frame(obs, f);
            let reuse = known
                .get(f)
                .copied()
                .filter(|&id| self.frame_alive(id) && self.frame_equals(id, values))
                .or_else(|| {
                    (f > 0)
                        .then(|| out[f - 1])
                        .filter(|&id| self.frame_alive(id) && self.frame_equals(id, values))
                });
            out[f] = match reuse {
                Some(id) => id,
                None => self.store_frame(values),
            };
        }
    }

    /// Adds one transition of stream `stream` (any id unique per environment, e.g. actor and
    /// env index), overwriting the oldest when full.
    pub fn push(
        &mut self,
        stream: u64,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        next_obs: &[f32],
        terminated: bool,
    ) {
        let (g, a, n, i) = (self.layout.global, self.action_len, self.layout.frames, self.head);
        debug_assert_eq!(obs.len(), self.layout.observation_len());
        debug_assert_eq!(next_obs.len(), self.layout.observation_len());
        if self.rewards.len() == i {
            self.global.resize((i + 1) * g, 0.0);
            self.next_global.resize((i + 1) * g, 0.0);
            self.actions.resize((i + 1) * a, 0.0);
            self.rewards.push(0.0);
            self.terminated.push(false);
            self.frame_ids.resize((i + 1) * 2 * n, 0);
        }
        self.global[i * g..(i + 1) * g].copy_from_slice(&obs[..g]);
        self.next_global[i * g..(i + 1) * g].copy_from_slice(&next_obs[..g]);
        self.actions[i * a..(i + 1) * a].copy_from_slice(action);
        self.rewards[i] = reward;
        self.terminated[i] = terminated;
        if n > 0 {
            let mut ids = std::mem::take(&mut self.frame_ids);
            let known = self.streams.remove(&stream).unwrap_or_default();
            let (obs_ids, next_ids) = ids[i * 2 * n..(i + 1) * 2 * n].split_at_mut(n);
            self.stack_ids(obs, &known, obs_ids);
            // The next stack is the FIFO shift of this one plus a new frame.
            self.stack_ids(next_obs, &obs_ids[1..], next_ids);
            let mut known = known;
            known.clear();
            known.extend_from_slice(next_ids);
            self.streams.insert(stream, known);
            self.frame_ids = ids;
        }
        self.head = (self.head + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.drop_expired_tail();
        if self.head == 0 {
            self.forget_expired_streams();
        }
    }

    /// Drops the streams whose last frames have all left the frame ring: their actor is gone
    /// (or restarted under new streams), and nothing of theirs could be shared again. Run once
    /// per lap of the transition ring, so the map stays as large as the live streams, not as
    /// every stream the run has seen.
    fn forget_expired_streams(&mut self) {
        let oldest_alive = self.next_frame_id.saturating_sub(self.frame_capacity as u64);
        self.streams.retain(|_, ids| ids.iter().any(|&id| id >= oldest_alive));
    }

    /// The streams whose frame history is kept (for tests and diagnostics).
    pub fn tracked_streams(&self) -> usize {
        self.streams.len()
    }

    fn transition_alive(&self, slot: usize) -> bool {
        let n2 = 2 * self.layout.frames;
        self.frame_ids[slot * n2..(slot + 1) * n2].iter().all(|&id| self.frame_alive(id))
    }

    fn drop_expired_tail(&mut self) {
        if self.layout.frames == 0 {
            return;
        }
        while self.len > 0 {
            let tail = (self.head + self.capacity - self.len) % self.capacity;
            if self.transition_alive(tail) {
                break;
            }
            self.len -= 1;
        }
    }

    /// Forgets the frame history of a stream (e.g. an actor that restarted).
    pub fn end_stream(&mut self, stream: u64) {
        self.streams.remove(&stream);
    }

    fn write_observation(&self, slot: usize, next: bool, out: &mut Vec<f32>) {
        let (g, n) = (self.layout.global, self.layout.frames);
        let global = if next { &self.next_global } else { &self.global };
        out.extend_from_slice(&global[slot * g..(slot + 1) * g]);
        let base = slot * 2 * n + if next { n } else { 0 };
        for f in 0..n {
            self.read_frame(self.frame_ids[base + f], out);
        }
    }

    /// `size` transitions drawn uniformly with replacement, written into `out`.
    pub fn sample<R: Rng + ?Sized>(&self, size: usize, rng: &mut R, out: &mut Batch) {
        assert!(self.len > 0, "sampling an empty buffer");
        let a = self.action_len;
        out.size = size;
        out.obs.clear();
        out.next_obs.clear();
        out.actions.clear();
        out.rewards.clear();
        out.terminated.clear();
        let oldest = self.head + self.capacity - self.len;
        let mut drawn = 0;
        while drawn < size {
            let slot = (oldest + rng.random_range(0..self.len)) % self.capacity;
            // Rare: a transition inside the live range whose frames expired (an environment
            // whose stack reaches further back than the ring's slack). Draw again.
            if self.layout.frames > 0 && !self.transition_alive(slot) {
                continue;
            }
            self.write_observation(slot, false, &mut out.obs);
            self.write_observation(slot, true, &mut out.next_obs);
            out.actions.extend_from_slice(&self.actions[slot * a..(slot + 1) * a]);
            out.rewards.push(self.rewards[slot]);
            out.terminated.push(if self.terminated[slot] { 1.0 } else { 0.0 });
            drawn += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    #[test]
    fn ring_overwrites_oldest_and_samples_only_filled_slots() {
        let mut b = ReplayBuffer::new(3, 2, 1);
        for k in 0..5 {
            let x = k as f32;
            b.push(0, &[x, x], &[x], x, &[x + 1.0, x + 1.0], k == 4);
        }
        assert_eq!(b.len(), 3);
        let mut rng = Pcg64Mcg::seed_from_u64(0);
        let mut batch = Batch::default();
        b.sample(300, &mut rng, &mut batch);
        let mut seen: Vec<i32> = batch.rewards.iter().map(|&r| r as i32).collect();
        seen.sort();
        seen.dedup();
        assert_eq!(seen, vec![2, 3, 4], "only the three newest transitions remain");
        for k in 0..300 {
            let r = batch.rewards[k];
            assert_eq!(batch.obs[2 * k], r);
            assert_eq!(batch.next_obs[2 * k], r + 1.0);
            assert_eq!(batch.terminated[k], if r == 4.0 { 1.0 } else { 0.0 });
        }
        assert_eq!(b.bytes_per_transition(), (4 * 6 + 1) as f64);
    }

    /// A fake environment with N = 3 frames of 4 values: the frame pushed at step t of
    /// episode e of env k is filled with 1000·k + 100·e + t; a reset stack repeats frame 0.
    struct FakeEnv {
        k: usize,
        episode: usize,
        t: usize,
        stack: Vec<f32>,
    }

    const LAYOUT: ObsLayout = ObsLayout { global: 2, frames: 3, frame_len: 4 };

    impl FakeEnv {
        fn value(&self) -> f32 {
            (1000 * self.k + 100 * self.episode + self.t) as f32
        }
        fn reset(&mut self) {
            self.t = 0;
            self.stack = vec![self.value(); 12];
        }
        fn obs(&self) -> Vec<f32> {
            let mut o = vec![self.value(), -self.value()];
            o.extend_from_slice(&self.stack);
            o
        }
        fn step(&mut self) {
            self.t += 1;
            self.stack.drain(..4);
            self.stack.extend(std::iter::repeat_n(self.value(), 4));
        }
    }

    /// The streams of an actor that went away are forgotten once their frames have left the
    /// ring; live streams are kept.
    #[test]
    fn streams_of_gone_actors_are_forgotten() {
        let mut buffer = ReplayBuffer::with_layout(16, LAYOUT, 1, FramePrecision::F32);
        let mut envs: Vec<FakeEnv> =
            (0..4).map(|k| FakeEnv { k, episode: 0, t: 0, stack: Vec::new() }).collect();
        for e in &mut envs {
            e.reset();
        }
        let step = |buffer: &mut ReplayBuffer, envs: &mut [FakeEnv], streams: std::ops::Range<usize>| {
            for k in streams {
                let obs = envs[k].obs();
                envs[k].step();
                buffer.push(k as u64, &obs, &[0.0], 0.0, &envs[k].obs(), false);
            }
        };
        for _ in 0..8 {
            step(&mut buffer, &mut envs, 0..4);
        }
        assert_eq!(buffer.tracked_streams(), 4);
        // Streams 2 and 3 (a second actor) go silent; 0 and 1 go on for several laps.
        for _ in 0..64 {
            step(&mut buffer, &mut envs, 0..2);
        }
        assert_eq!(buffer.tracked_streams(), 2, "the silent streams are still tracked");
    }

    /// Interleaved environments with short and long episodes: every sampled stack is exactly
    /// the observation that was pushed, frames are shared, and episode boundaries never mix.
    #[test]
    fn stacks_are_rebuilt_exactly_across_episode_boundaries() {
        let mut buffer = ReplayBuffer::with_layout(64, LAYOUT, 1, FramePrecision::F32);
        let mut envs: Vec<FakeEnv> =
            (0..3).map(|k| FakeEnv { k, episode: 0, t: 0, stack: Vec::new() }).collect();
        let mut pushed: HashMap<u32, (Vec<f32>, Vec<f32>)> = HashMap::new();
        let mut key = 0u32;
        for e in &mut envs {
            e.reset();
        }
        for step in 0..200 {
            for (k, env) in envs.iter_mut().enumerate() {
                let obs = env.obs();
                env.step();
                let next = env.obs();
                // Episode lengths 2, 5 and 9 for envs 0, 1, 2.
                let done = env.t == [2, 5, 9][k];
                buffer.push(k as u64, &obs, &[key as f32], step as f32, &next, done);
                pushed.insert(key, (obs, next));
                key += 1;
                if done {
                    env.episode += 1;
                    env.reset();
                }
            }
        }
        // Episodes of 2 steps use more than the ring's slack, so a few of the oldest slots may
        // have expired; most are live.
        assert!(buffer.len() > 48, "{} live", buffer.len());
        // One frame per transition plus one per episode start, not 2N = 6.
        let per_transition = buffer.frames_stored() as f64 / key as f64;
        assert!(per_transition < 1.6, "{per_transition} frames stored per transition");
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        let mut batch = Batch::default();
        buffer.sample(500, &mut rng, &mut batch);
        let o = LAYOUT.observation_len();
        for i in 0..500 {
            let (obs, next) = &pushed[&(batch.actions[i] as u32)];
            assert_eq!(&batch.obs[i * o..(i + 1) * o], &obs[..]);
            assert_eq!(&batch.next_obs[i * o..(i + 1) * o], &next[..]);
        }
        // LegNav's layout: a quarter of the memory of storing both stacks in full, an eighth in f16.
        let legnav = ObsLayout { global: 14, frames: 3, frame_len: 216 };
        let full = ReplayBuffer::with_layout(1000, legnav, 2, FramePrecision::F32);
        let half = ReplayBuffer::with_layout(1000, legnav, 2, FramePrecision::F16);
        assert!(full.bytes_per_transition() < 0.25 * full.naive_bytes_per_transition() as f64);
        assert!(half.bytes_per_transition() < 0.14 * full.naive_bytes_per_transition() as f64);
    }

    #[test]
    fn half_precision_frames_round_trip_within_half_ulp() {
        let mut buffer = ReplayBuffer::with_layout(8, LAYOUT, 1, FramePrecision::F16);
        let obs: Vec<f32> = (0..14).map(|i| i as f32 / 13.0).collect();
        let mut next = obs.clone();
        next[2..10].copy_from_slice(&obs[6..14]);
        for v in &mut next[10..14] {
            *v = 0.123_456;
        }
        buffer.push(0, &obs, &[0.0], 0.0, &next, false);
        let mut batch = Batch::default();
        buffer.sample(1, &mut Pcg64Mcg::seed_from_u64(0), &mut batch);
        for (a, b) in batch.obs.iter().zip(&obs).chain(batch.next_obs.iter().zip(&next)) {
            assert!((a - b).abs() <= 1e-3 * b.abs().max(1e-3), "{a} vs {b}");
        }
        // Global values stay f32 exactly.
        assert_eq!(batch.obs[..2], obs[..2]);
        assert_eq!(buffer.frames_stored(), 4, "3 distinct frames plus the new one");
    }

    /// When the frame ring wraps faster than the transition ring (every step a new episode), the
    /// oldest transitions expire instead of being rebuilt from overwritten frames.
    #[test]
    fn expired_frames_drop_transitions_instead_of_corrupting_them() {
        let mut buffer = ReplayBuffer::with_layout(16, LAYOUT, 1, FramePrecision::F32);
        for t in 0..100 {
            let distinct = |base: f32| {
                let mut o = vec![base, base];
                for f in 0..3 {
                    o.extend(std::iter::repeat_n(base + f as f32 * 0.25, 4));
                }
                o
            };
            let obs = distinct(t as f32);
            let next = distinct(t as f32 + 0.5);
            buffer.push(t, &obs, &[t as f32], 0.0, &next, true);
        }
        assert!(buffer.len() < 16 && !buffer.is_empty(), "{} live", buffer.len());
        let mut batch = Batch::default();
        buffer.sample(100, &mut Pcg64Mcg::seed_from_u64(2), &mut batch);
        let o = LAYOUT.observation_len();
        for i in 0..100 {
            let t = batch.actions[i];
            assert_eq!(batch.obs[i * o], t);
            assert_eq!(batch.obs[i * o + 2 + 8], t + 0.5, "oldest frame of the stack is intact");
            assert_eq!(batch.next_obs[i * o + 2], t + 0.5);
        }
    }
}
