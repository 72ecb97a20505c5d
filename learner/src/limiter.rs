//! The samples-per-insert rate limiter, counted in gradient steps.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct RateLimiter {
    /// Gradient steps per inserted transition (ρ / batch size in Reverb's terms).
    pub updates_per_transition: f64,
    /// Slack in gradient steps either way; 0 is lock-step.
    pub tolerance: f64,
    /// Transitions inserted before the first update is allowed.
    pub warmup: u64,
    pub inserted: u64,
    pub updates: u64,
}

impl RateLimiter {
    pub fn new(updates_per_transition: f64, tolerance: f64, warmup: u64) -> Self {
        Self { updates_per_transition, tolerance, warmup, inserted: 0, updates: 0 }
    }

    /// Gradient steps the inserted data pays for that have not been taken.
    pub fn owed(&self) -> f64 {
        self.inserted.saturating_sub(self.warmup) as f64 * self.updates_per_transition - self.updates as f64
    }

    pub fn may_update(&self) -> bool {
        self.inserted > self.warmup && self.owed() >= 1.0 - self.tolerance
    }

    /// Whether a chunk may go in now (otherwise its sender waits: back-pressure).
    pub fn may_insert(&self) -> bool {
        self.inserted <= self.warmup || self.owed() < 1.0 + self.tolerance
    }

    pub fn inserted(&mut self, n: u64) {
        self.inserted += n;
    }
    pub fn updated(&mut self) {
        self.updates += 1;
    }

    /// Samples drawn per transition inserted, so far.
    pub fn samples_per_insert(&self, batch: usize) -> f64 {
        if self.inserted == 0 { 0.0 } else { (self.updates * batch as u64) as f64 / self.inserted as f64 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lock_step_alternates_inserts_and_updates() {
        // 0.25 updates per transition, chunks of 8: each chunk pays for exactly 2 updates.
        let mut l = RateLimiter::new(0.25, 0.0, 16);
        let mut log = String::new();
        for _ in 0..5 {
            assert!(l.may_insert());
            l.inserted(8);
            while l.may_update() {
                l.updated();
                log.push('u');
            }
            log.push('|');
            assert!(l.may_insert(), "after catching up the next chunk is welcome");
        }
        // Two warm-up chunks (16 transitions) pay nothing; then 2 updates per chunk.
        assert_eq!(log, "||uu|uu|uu|");
        assert_eq!(l.updates, 6);
        assert!((l.samples_per_insert(32) - 6.0 * 32.0 / 40.0).abs() < 1e-12);
    }

    #[test]
    fn back_pressure_when_the_learner_is_behind() {
        let mut l = RateLimiter::new(0.5, 2.0, 0);
        l.inserted(4); // owes 2
        assert!(l.may_insert());
        l.inserted(4); // owes 4 ≥ 1 + 2: the next chunk waits
        assert!(!l.may_insert());
        l.updated();
        l.updated(); // owes 2
        assert!(l.may_insert());
        // The learner may run ahead by the tolerance, not more.
        for _ in 0..4 {
            assert!(l.may_update());
            l.updated();
        }
        assert!((l.owed() + 2.0).abs() < 1e-12);
        assert!(!l.may_update(), "owing −2 is more than the tolerance ahead");
    }
}
