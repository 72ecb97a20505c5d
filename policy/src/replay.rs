//! A uniform replay buffer over flat observations. Each transition keeps its true next
//! observation (the final one at a truncation) and a termination flag (not truncation), so
//! time-limit endings bootstrap.

use rand::{Rng, RngExt};

pub struct ReplayBuffer {
    obs_len: usize,
    action_len: usize,
    capacity: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<f32>,
}

/// A sampled mini-batch, row-major.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    pub size: usize,
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminated: Vec<f32>,
}

impl ReplayBuffer {
    pub fn new(capacity: usize, obs_len: usize, action_len: usize) -> Self {
        assert!(capacity > 0);
        Self {
            obs_len,
            action_len,
            capacity,
            len: 0,
            next: 0,
            obs: vec![0.0; capacity * obs_len],
            next_obs: vec![0.0; capacity * obs_len],
            actions: vec![0.0; capacity * action_len],
            rewards: vec![0.0; capacity],
            terminated: vec![0.0; capacity],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Bytes of storage per transition.
    pub fn bytes_per_transition(&self) -> usize {
        4 * (2 * self.obs_len + self.action_len + 2)
    }

    /// Adds one transition, overwriting the oldest when full.
    pub fn push(&mut self, obs: &[f32], action: &[f32], reward: f32, next_obs: &[f32], terminated: bool) {
        let (o, a, i) = (self.obs_len, self.action_len, self.next);
        self.obs[i * o..(i + 1) * o].copy_from_slice(obs);
        self.next_obs[i * o..(i + 1) * o].copy_from_slice(next_obs);
        self.actions[i * a..(i + 1) * a].copy_from_slice(action);
        self.rewards[i] = reward;
        self.terminated[i] = if terminated { 1.0 } else { 0.0 };
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// `size` transitions drawn uniformly with replacement, written into `out`.
    pub fn sample<R: Rng + ?Sized>(&self, size: usize, rng: &mut R, out: &mut Batch) {
        assert!(self.len > 0, "sampling an empty buffer");
        let (o, a) = (self.obs_len, self.action_len);
        out.size = size;
        for v in [&mut out.obs, &mut out.next_obs, &mut out.actions, &mut out.rewards, &mut out.terminated] {
            v.clear();
        }
        for _ in 0..size {
            let i = rng.random_range(0..self.len);
            out.obs.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            out.next_obs.extend_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            out.actions.extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            out.rewards.push(self.rewards[i]);
            out.terminated.push(self.terminated[i]);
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
            b.push(&[x, x], &[x], x, &[x + 1.0, x + 1.0], k == 4);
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
        assert_eq!(b.bytes_per_transition(), 4 * 7);
    }
}
