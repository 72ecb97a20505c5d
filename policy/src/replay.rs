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
//!
//! For n-step returns the buffer follows an episode forward from a sampled transition: the
//! transition that continues it is the one whose observation is this one's next observation,
//! which the frame ids tell exactly (a continuing step reuses the ids of the frames it shares).
//! Those links are derived, not stored: built from the ids on the first n-step sample (so a
//! buffer read back from a checkpoint has them too) and kept up to date by `push` after that.

use std::collections::HashMap;
use std::sync::OnceLock;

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
    /// Per row, the factor of the bootstrapped value in the target: γᵐ·(1 − terminated) for
    /// an m-step return. Empty for one-step batches, where it is γ·(1 − terminated).
    pub discounts: Vec<f32>,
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
    /// Which transition continues which, for n-step returns (see the module's comment).
    #[serde(skip)]
    links: OnceLock<Links>,
}

/// No transition (yet) continues this one's episode.
const NO_SLOT: u32 = u32::MAX;

/// The successor links of the transitions, derived from their frame ids.
#[derive(Clone, Debug, Default)]
struct Links {
    /// Per slot: the slot of the transition that continues its episode, or [`NO_SLOT`]. A link
    /// may outlive its target (overwritten since): [`ReplayBuffer::successor`] checks the ids.
    next: Vec<u32>,
    /// Newest frame id of a next observation → the not terminated transition that ends with
    /// it and whose successor has not arrived (one per live stream, plus truncated episodes'
    /// last steps until they are overwritten).
    pending: HashMap<u64, u32>,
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
            links: OnceLock::new(),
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
        let mut links = self.links.take();
        if let Some(links) = &mut links
            && i < self.rewards.len()
            && n > 0
        {
            // The transition overwritten here waits for no successor any more.
            let key = self.frame_ids[i * 2 * n + 2 * n - 1];
            if links.pending.get(&key) == Some(&(i as u32)) {
                links.pending.remove(&key);
            }
        }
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
        if let Some(mut links) = links {
            self.link(&mut links, i);
            self.links = OnceLock::from(links);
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
            let tail = self.oldest_slot();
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

    /// The slot of the oldest transition held (of the next one to be written when empty).
    fn oldest_slot(&self) -> usize {
        (self.head + self.capacity - self.len) % self.capacity
    }

    /// Records slot `i`, just written: it continues the transition waiting for its observation,
    /// if any, and waits for its own successor unless it terminated.
    fn link(&self, links: &mut Links, i: usize) {
        let n = self.layout.frames;
        if n == 0 {
            return;
        }
        if links.next.len() <= i {
            links.next.resize(i + 1, NO_SLOT);
        }
        links.next[i] = NO_SLOT;
        let ids = &self.frame_ids[i * 2 * n..(i + 1) * 2 * n];
        if let Some(before) = links.pending.remove(&ids[n - 1])
            && self.continues(before as usize, i)
        {
            links.next[before as usize] = i as u32;
        }
        if !self.terminated[i] {
            links.pending.insert(ids[2 * n - 1], i as u32);
        }
    }

    /// Whether the transition in `slot` starts from the next observation of the one in
    /// `before`: the same frames (by id) and the same global part.
    fn continues(&self, before: usize, slot: usize) -> bool {
        let (g, n) = (self.layout.global, self.layout.frames);
        let next_ids = &self.frame_ids[before * 2 * n + n..(before + 1) * 2 * n];
        let obs_ids = &self.frame_ids[slot * 2 * n..slot * 2 * n + n];
        next_ids == obs_ids
            && self.next_global[before * g..(before + 1) * g] == self.global[slot * g..(slot + 1) * g]
    }

    /// The links of the transitions held, in the order they were pushed.
    fn build_links(&self) -> Links {
        let mut links = Links::default();
        let oldest = self.oldest_slot();
        for k in 0..self.len {
            self.link(&mut links, (oldest + k) % self.capacity);
        }
        links
    }

    /// The live transition that continues the episode of the one in `slot`, if the buffer
    /// holds it.
    fn successor(&self, links: &Links, slot: usize) -> Option<usize> {
        let next = *links.next.get(slot)?;
        if next == NO_SLOT {
            return None;
        }
        let next = next as usize;
        let live = (next + self.capacity - self.oldest_slot()) % self.capacity;
        (live < self.len && self.transition_alive(next) && self.continues(slot, next)).then_some(next)
    }

    /// The (population) variance of the rewards of the transitions the buffer holds, 0 when it
    /// is empty. One pass in f64 over at most `capacity` values (≈ 0.2 ms for 300 k), so it is
    /// exact for any buffer and needs nothing in a checkpoint.
    pub fn reward_variance(&self) -> f64 {
        if self.len == 0 {
            return 0.0;
        }
        let oldest = self.oldest_slot();
        let end = oldest + self.len;
        let (first, wrapped) = if end <= self.capacity {
            (&self.rewards[oldest..end], &self.rewards[..0])
        } else {
            (&self.rewards[oldest..], &self.rewards[..end - self.capacity])
        };
        let (mut sum, mut squares) = (0.0f64, 0.0f64);
        for &r in first.iter().chain(wrapped) {
            let r = f64::from(r);
            sum += r;
            squares += r * r;
        }
        let n = self.len as f64;
        let mean = sum / n;
        (squares / n - mean * mean).max(0.0)
    }

    /// `size` transitions drawn uniformly with replacement, written into `out`.
    pub fn sample<R: Rng + ?Sized>(&self, size: usize, rng: &mut R, out: &mut Batch) {
        self.draw(size, rng, out, None);
    }

    /// `size` transitions drawn uniformly with replacement, each followed through its episode
    /// for up to `steps` transitions: the reward is Σₖ γᵏ·rₖ over the m ≤ `steps` it took
    /// (fewer where the episode terminated, was truncated or the buffer does not hold the
    /// continuation), the next observation the m-th one's, and `out.discounts` γᵐ, or 0 where
    /// it terminated. Draws the same transitions as [`sample`](Self::sample) from the same
    /// generator. Needs a frame-stacked layout (the links are frame ids).
    pub fn sample_n_step<R: Rng + ?Sized>(
        &self,
        size: usize,
        steps: usize,
        gamma: f32,
        rng: &mut R,
        out: &mut Batch,
    ) {
        assert!(
            self.layout.frames > 0,
            "n-step returns follow episodes by frame ids: a flat layout has none"
        );
        self.draw(size, rng, out, Some((steps.max(1), gamma)));
    }

    fn draw<R: Rng + ?Sized>(&self, size: usize, rng: &mut R, out: &mut Batch, n_step: Option<(usize, f32)>) {
        assert!(self.len > 0, "sampling an empty buffer");
        let a = self.action_len;
        out.size = size;
        out.obs.clear();
        out.next_obs.clear();
        out.actions.clear();
        out.rewards.clear();
        out.terminated.clear();
        out.discounts.clear();
        let n_step =
            n_step.map(|(steps, gamma)| (steps, gamma, self.links.get_or_init(|| self.build_links())));
        let oldest = self.oldest_slot();
        let mut drawn = 0;
        while drawn < size {
            let slot = (oldest + rng.random_range(0..self.len)) % self.capacity;
            // Rare: a transition inside the live range whose frames expired (an environment
            // whose stack reaches further back than the ring's slack). Draw again.
            if self.layout.frames > 0 && !self.transition_alive(slot) {
                continue;
            }
            self.write_observation(slot, false, &mut out.obs);
            out.actions.extend_from_slice(&self.actions[slot * a..(slot + 1) * a]);
            let (last, reward) = match n_step {
                Some((steps, gamma, links)) => {
                    let (mut last, mut reward, mut discount) = (slot, self.rewards[slot], gamma);
                    for _ in 1..steps {
                        if self.terminated[last] {
                            break;
                        }
                        let Some(next) = self.successor(links, last) else { break };
                        reward += discount * self.rewards[next];
                        discount *= gamma;
                        last = next;
                    }
                    out.discounts.push(if self.terminated[last] { 0.0 } else { discount });
                    (last, reward)
                }
                None => (slot, self.rewards[slot]),
            };
            self.write_observation(last, true, &mut out.next_obs);
            out.rewards.push(reward);
            out.terminated.push(if self.terminated[last] { 1.0 } else { 0.0 });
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

    /// The variance is that of the transitions still held: 1 and 2 give ¼; after 3, 4 and 5
    /// overwrite the ring of three, 3, 4, 5 give ⅔ (mean 4); an empty buffer gives 0.
    #[test]
    fn reward_variance_is_that_of_the_live_rewards() {
        let mut b = ReplayBuffer::new(3, 1, 1);
        assert_eq!(b.reward_variance(), 0.0);
        let push = |b: &mut ReplayBuffer, r: f32| b.push(0, &[0.0], &[0.0], r, &[0.0], false);
        push(&mut b, 1.0);
        push(&mut b, 2.0);
        assert!((b.reward_variance() - 0.25).abs() < 1e-12, "{}", b.reward_variance());
        for r in [3.0, 4.0, 5.0] {
            push(&mut b, r);
        }
        assert!((b.reward_variance() - 2.0 / 3.0).abs() < 1e-12, "{}", b.reward_variance());
        // The live range wraps the ring's end (oldest at slot 2): the same three values.
        push(&mut b, 6.0);
        assert!((b.reward_variance() - 2.0 / 3.0).abs() < 1e-12, "{}", b.reward_variance());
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

    /// Two interleaved streams: stream 0's episodes last 5 steps and terminate, rewards 1…5;
    /// stream 1's last 2 and are truncated (not terminated), rewards 10, 11. Pushed through a
    /// ring of 16 (the oldest overwritten), each ending at an episode's end. A 3-step return
    /// at γ = ½, by hand: stream 0, t = 0: 1 + ½·2 + ¼·3 = 2.75, γ³ = 0.125, next observation
    /// that of t = 3; t = 1: 2 + 1.5 + 1 = 4.5, 0.125; t = 2: 3 + 2 + 1.25 = 6.25, then the
    /// episode terminated: 0; t = 3: 4 + 2.5 = 6.5, 0; t = 4: 5, 0. Stream 1, t = 0: 10 + 5.5
    /// = 15.5, γ² = 0.25, next that of t = 2 (the truncated episode's final observation, not
    /// the next episode's first); t = 1: 11, 0.5.
    fn n_step_buffer() -> ReplayBuffer {
        let mut buffer = ReplayBuffer::with_layout(16, LAYOUT, 1, FramePrecision::F32);
        push_n_step_rounds(&mut buffer, |_, _| {});
        buffer
    }

    /// Pushes [`n_step_buffer`]'s ten rounds, calling `before_round` before each.
    fn push_n_step_rounds(buffer: &mut ReplayBuffer, mut before_round: impl FnMut(&mut ReplayBuffer, usize)) {
        let mut envs: Vec<FakeEnv> =
            (0..2).map(|k| FakeEnv { k, episode: 0, t: 0, stack: Vec::new() }).collect();
        for e in &mut envs {
            e.reset();
        }
        for round in 0..10 {
            before_round(buffer, round);
            for (k, env) in envs.iter_mut().enumerate() {
                let (obs, t) = (env.obs(), env.t);
                env.step();
                let (reward, length) = if k == 0 { (t as f32 + 1.0, 5) } else { (10.0 + t as f32, 2) };
                let ended = env.t == length;
                buffer.push(k as u64, &obs, &[0.0], reward, &env.obs(), ended && k == 0);
                if ended {
                    env.episode += 1;
                    env.reset();
                }
            }
        }
    }

    /// (return, discount, t of the next observation).
    type NStepRow = (f32, f32, usize);

    /// (stream, t) → its row, as in [`n_step_buffer`].
    const N_STEP_BY_HAND: [((usize, usize), NStepRow); 7] = [
        ((0, 0), (2.75, 0.125, 3)),
        ((0, 1), (4.5, 0.125, 4)),
        ((0, 2), (6.25, 0.0, 5)),
        ((0, 3), (6.5, 0.0, 5)),
        ((0, 4), (5.0, 0.0, 5)),
        ((1, 0), (15.5, 0.25, 2)),
        ((1, 1), (11.0, 0.5, 2)),
    ];

    fn check_n_step_rows(batch: &Batch) {
        let o = LAYOUT.observation_len();
        let expected: HashMap<(usize, usize), NStepRow> = N_STEP_BY_HAND.into_iter().collect();
        let mut seen = std::collections::HashSet::new();
        for i in 0..batch.size {
            // The global part holds 1000·k + 100·episode + t.
            let value = batch.obs[i * o] as usize;
            let (k, episode, t) = (value / 1000, value % 1000 / 100, value % 100);
            let (reward, discount, next_t) = expected[&(k, t)];
            assert_eq!(batch.rewards[i], reward, "stream {k}, t = {t}");
            assert_eq!(batch.discounts[i], discount, "stream {k}, t = {t}");
            assert_eq!(batch.terminated[i], if discount == 0.0 { 1.0 } else { 0.0 });
            let next = (1000 * k + 100 * episode + next_t) as f32;
            assert_eq!(batch.next_obs[i * o], next, "stream {k}, t = {t}: the next observation");
            assert_eq!(batch.next_obs[(i + 1) * o - 1], next, "its newest frame too");
            seen.insert((k, t));
        }
        assert_eq!(seen.len(), 7, "every step of both episodes was drawn: {seen:?}");
    }

    #[test]
    fn n_step_returns_follow_each_episode_to_its_end_by_hand() {
        let buffer = n_step_buffer();
        let mut batch = Batch::default();
        buffer.sample_n_step(400, 3, 0.5, &mut Pcg64Mcg::seed_from_u64(2), &mut batch);
        check_n_step_rows(&batch);
        // The same draws as one-step sampling, from the same generator.
        let mut one = Batch::default();
        buffer.sample(400, &mut Pcg64Mcg::seed_from_u64(2), &mut one);
        assert_eq!(one.obs, batch.obs);
        assert!(one.discounts.is_empty());
        // n = 1 is the one-step batch, with its discounts written out.
        let mut n1 = Batch::default();
        buffer.sample_n_step(400, 1, 0.5, &mut Pcg64Mcg::seed_from_u64(2), &mut n1);
        assert_eq!(
            (&n1.next_obs, &n1.rewards, &n1.terminated),
            (&one.next_obs, &one.rewards, &one.terminated)
        );
        let by_flag: Vec<f32> = one.terminated.iter().map(|&d| 0.5 * (1.0 - d)).collect();
        assert_eq!(n1.discounts, by_flag);
    }

    /// The links are derived: a buffer read back from a checkpoint (which does not store them)
    /// rebuilds them on its first n-step sample, and one whose links were built early and kept
    /// up by later pushes, through overwrites, has the same.
    #[test]
    fn n_step_links_are_rebuilt_after_a_checkpoint_and_kept_by_pushes() {
        let buffer = n_step_buffer();
        let restored: ReplayBuffer = postcard::from_bytes(&postcard::to_stdvec(&buffer).unwrap()).unwrap();
        let mut from_disk = Batch::default();
        restored.sample_n_step(400, 3, 0.5, &mut Pcg64Mcg::seed_from_u64(5), &mut from_disk);
        check_n_step_rows(&from_disk);
        // Links built after two rounds, then kept up through eight more (and four overwrites).
        let mut early = ReplayBuffer::with_layout(16, LAYOUT, 1, FramePrecision::F32);
        push_n_step_rounds(&mut early, |b, round| {
            if round == 2 {
                b.sample_n_step(8, 3, 0.5, &mut Pcg64Mcg::seed_from_u64(0), &mut Batch::default());
            }
        });
        let full = n_step_buffer();
        let mut kept = Batch::default();
        early.sample_n_step(400, 3, 0.5, &mut Pcg64Mcg::seed_from_u64(5), &mut kept);
        check_n_step_rows(&kept);
        let mut fresh = Batch::default();
        full.sample_n_step(400, 3, 0.5, &mut Pcg64Mcg::seed_from_u64(5), &mut fresh);
        assert_eq!((kept.rewards, kept.discounts), (fresh.rewards, fresh.discounts));
    }
}
