//! The run's recent past, for the live dashboard: one sample per second of the run's headline
//! numbers, and the curriculum's events (scenario unlocks), bounded in memory.

use serde::Serialize;

/// One moment of a run.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Sample {
    /// Seconds since the learner started.
    pub t: f64,
    pub env_steps: u64,
    pub updates: u64,
    pub env_steps_per_s: f64,
    pub grad_steps_per_s: f64,
    pub episodes: u64,
    /// Outcome shares of the recent episodes: goal, obstacle, wall, active, passive, timeout.
    pub outcomes: [f64; 6],
    pub mean_return: f64,
    pub rolling_success: f64,
    pub level: u32,
    pub goal_distance: f64,
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub weights_version: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Event {
    pub t: f64,
    pub env_steps: u64,
    pub text: String,
}

/// Samples (thinned to every other one when full, so the whole run stays visible) and events.
#[derive(Clone, Debug, Serialize)]
pub struct History {
    pub samples: Vec<Sample>,
    pub events: Vec<Event>,
    #[serde(skip)]
    capacity: usize,
}

impl History {
    pub fn new(capacity: usize) -> Self {
        Self { samples: Vec::new(), events: Vec::new(), capacity: capacity.max(2) }
    }

    /// Appends a sample; a higher curriculum level than the previous sample's becomes an event
    /// naming the newly unlocked scenarios.
    pub fn push(&mut self, sample: Sample, unlocked: &[String]) {
        if let Some(last) = self.samples.last()
            && sample.level > last.level
        {
            let new: Vec<&str> = unlocked.iter().skip(last.level as usize + 1).map(String::as_str).collect();
            self.events.push(Event {
                t: sample.t,
                env_steps: sample.env_steps,
                text: format!("level {}: unlocked {}", sample.level, new.join(", ")),
            });
        }
        if self.samples.len() >= self.capacity {
            let mut k = 0;
            self.samples.retain(|_| {
                k += 1;
                k % 2 == 1
            });
        }
        self.samples.push(sample);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unlocks_become_events_and_a_full_history_thins_out() {
        let mut h = History::new(4);
        let names: Vec<String> = ["random", "static-groups", "parallel-traffic"].map(String::from).to_vec();
        for (i, level) in [0, 0, 2, 2, 2].into_iter().enumerate() {
            h.push(Sample { t: i as f64, level, ..Default::default() }, &names[..=level as usize]);
        }
        assert_eq!(h.events.len(), 1);
        assert_eq!(h.events[0].text, "level 2: unlocked static-groups, parallel-traffic");
        assert_eq!(h.events[0].t, 2.0);
        // Four samples filled it; the fifth halved it first: t = 0, 2, then 4.
        let ts: Vec<f64> = h.samples.iter().map(|s| s.t).collect();
        assert_eq!(ts, vec![0.0, 2.0, 4.0]);
    }
}
