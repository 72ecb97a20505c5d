//! `[[schedule]]` in a training preset: settings that change at given gradient-step counts.
//!
//! A recipe that lowered its learning rate or switched ghost mode part-way (the shipped
//! CALF-SAC policy's did both) is then one preset instead of a preset and edits between
//! sittings, and it does the same whether the run goes straight through or is resumed.
//!
//! ```toml
//! [[schedule]]
//! from_updates = 245_474
//! learner = { learning_rate = 1e-4 }
//!
//! [[schedule]]
//! from_updates = 280_492
//! sim = { ghost_probability = 1.0 }
//! ```
//!
//! An entry's `learner` table holds `[learner]` fields, merged over what was in force before
//! it (the preset's `[learner]`, then each earlier entry); only the fields a resumed run may
//! change ([`OffPolicyConfig::TUNABLE_ON_RESUME`]) are allowed, because the others shape the
//! networks, their optimisers or the replay buffer. `sim.ghost_probability` replaces
//! `[sim] ghost_probability` where the curriculum does not move it. The preset is checked
//! whole when it is loaded, so a bad entry is refused before a run starts, with its number.
//!
//! Counts are the learner's gradient steps, the clock the rest of a run reports in (policy
//! snapshots are named by it): the learner applies its part after each update and on a
//! resume; the orchestrator applies the ghost probability once a second from the learner's
//! count (a new curriculum version, which actors take at their next resets).

use legnav_policy::offpolicy::OffPolicyConfig;
use serde::{Deserialize, Serialize};

/// One `[[schedule]]` entry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleEntry {
    /// The gradient-step count from which the entry's settings hold.
    pub from_updates: u64,
    /// `[learner]` fields to change (tunable ones only).
    #[serde(default, skip_serializing_if = "toml::Table::is_empty")]
    pub learner: toml::Table,
    #[serde(default, skip_serializing_if = "ScheduledSim::is_empty")]
    pub sim: ScheduledSim,
}

/// The `[sim]` fields an entry may change.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduledSim {
    /// Share of episodes whose pedestrians do not see the robot, from the entry on. An f64, as
    /// the curriculum keeps it, so that 0.8 is logged and exported as 0.8; the sim rounds it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ghost_probability: Option<f64>,
}

impl ScheduledSim {
    pub fn is_empty(&self) -> bool {
        self.ghost_probability.is_none()
    }
}

/// A schedule resolved against its preset: what each part of a run follows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ResolvedSchedule {
    /// The whole learner configuration in force from each count on (entries that change it).
    pub learner: Vec<(u64, OffPolicyConfig)>,
    /// The ghost probability from each count on (entries that set it).
    pub ghost: Vec<(u64, f64)>,
}

impl ResolvedSchedule {
    /// The ghost probability in force after `updates` gradient steps, `base` before the first
    /// entry that sets one.
    pub fn ghost_at(&self, base: f32, updates: u64) -> f32 {
        self.ghost.iter().rev().find(|(from, _)| *from <= updates).map_or(base, |(_, p)| *p as f32)
    }
}

/// Resolves `entries` against the preset's `[learner]` (`base`) for observations of
/// `obs_len`: each learner entry merged over the settings before it, parsed, validated and
/// checked to change only tunable fields. `ghost_follows_curriculum`: the curriculum moves
/// the ghost probability itself, so an entry may not set it. Errors name the entry (1-based)
/// and what is wrong.
pub fn resolve(
    base: &OffPolicyConfig,
    entries: &[ScheduleEntry],
    obs_len: usize,
    ghost_follows_curriculum: bool,
) -> Result<ResolvedSchedule, String> {
    let mut resolved = ResolvedSchedule::default();
    let mut table = toml::Table::try_from(base).map_err(|e| format!("[learner] does not serialise: {e}"))?;
    let mut in_force = base.clone();
    let mut previous: Option<u64> = None;
    for (k, entry) in entries.iter().enumerate() {
        let at = |problem: String| {
            format!("schedule entry {} (from_updates {}): {problem}", k + 1, entry.from_updates)
        };
        if entry.from_updates == 0 {
            return Err(at("a schedule entry starts after update 0 (the preset's own sections are \
                           the settings from the start)"
                .into()));
        }
        if let Some(before) = previous
            && entry.from_updates <= before
        {
            return Err(at(format!("entries go in rising order, and this one is not after {before}")));
        }
        previous = Some(entry.from_updates);
        if entry.learner.is_empty() && entry.sim.is_empty() {
            return Err(at("the entry changes nothing (give it a `learner` or a `sim` table)".into()));
        }
        if let Some(p) = entry.sim.ghost_probability {
            if !(0.0..=1.0).contains(&p) {
                return Err(at(format!("sim.ghost_probability {p} is not in [0, 1]")));
            }
            if ghost_follows_curriculum {
                return Err(at("sim.ghost_probability is moved by the curriculum in this preset \
                               (curriculum.ghost_follows_curriculum): it cannot also be scheduled"
                    .into()));
            }
            resolved.ghost.push((entry.from_updates, p));
        }
        if entry.learner.is_empty() {
            continue;
        }
        merge(&mut table, &entry.learner);
        let next: OffPolicyConfig =
            table.clone().try_into().map_err(|e: toml::de::Error| at(format!("learner: {}", e.message())))?;
        next.validate(obs_len).map_err(|e| at(format!("learner: {e}")))?;
        legnav_policy::retune::tunable_changes(
            &in_force,
            &next,
            &OffPolicyConfig::TUNABLE_ON_RESUME,
            "learner",
            "it shapes the networks, their optimisers or the replay buffer",
        )
        .map_err(|e| {
            at(e.replace("set it back to resume, or start a new run", "a schedule cannot change it"))
        })?;
        in_force = next.clone();
        resolved.learner.push((entry.from_updates, next));
    }
    Ok(resolved)
}

/// Merges `changes` into `table`, table into table (so `encoder_gradients = { actor_scale =
/// 0.1 }` keeps `from_critic`), any other value replacing the one there.
fn merge(table: &mut toml::Table, changes: &toml::Table) {
    for (key, value) in changes {
        match (table.get_mut(key), value) {
            (Some(toml::Value::Table(inner)), toml::Value::Table(more)) => merge(inner, more),
            _ => {
                table.insert(key.clone(), value.clone());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use legnav_policy::calf::CalfConfig;

    const OBS: usize = 14 + 3 * 216;

    #[test]
    fn the_paper_observation_is_what_the_tests_resolve_against() {
        assert_eq!(legnav_sim::SimConfig::profile("paper").unwrap().observation_len(), OBS);
    }

    fn base() -> OffPolicyConfig {
        OffPolicyConfig::calf_sac(CalfConfig::paper(216, 3, 14))
    }

    fn entries(text: &str) -> Vec<ScheduleEntry> {
        #[derive(Deserialize)]
        struct Doc {
            schedule: Vec<ScheduleEntry>,
        }
        toml::from_str::<Doc>(text).unwrap().schedule
    }

    /// Two learner entries and one ghost entry: each learner entry is the whole config with
    /// its changes over the one before (lr 1e-4, then τ 0.01 with lr still 1e-4), a nested
    /// table merges field by field, and the ghost probability is in force from its count, as
    /// written.
    #[test]
    fn entries_resolve_over_the_settings_before_them() {
        let steps = entries(
            "[[schedule]]\nfrom_updates = 100\nlearner = { learning_rate = 1e-4 }\n\
             [[schedule]]\nfrom_updates = 200\nsim = { ghost_probability = 0.8 }\n\
             [[schedule]]\nfrom_updates = 300\nlearner = { tau = 0.01, encoder_gradients = { actor_scale = 0.1 } }\n",
        );
        let r = resolve(&base(), &steps, OBS, false).unwrap();
        let first = OffPolicyConfig { learning_rate: 1e-4, ..base() };
        let mut third = OffPolicyConfig { tau: 0.01, ..first.clone() };
        third.encoder_gradients.actor_scale = 0.1;
        assert!(third.encoder_gradients.from_critic, "the nested table kept its other field");
        assert_eq!(r.learner, vec![(100, first), (300, third)]);
        assert_eq!(r.ghost, vec![(200, 0.8)], "0.8 as written, not 0.8 rounded to an f32 and back");
        assert_eq!((r.ghost_at(0.5, 199), r.ghost_at(0.5, 200), r.ghost_at(0.5, 10_000)), (0.5, 0.8, 0.8));
        assert_eq!(resolve(&base(), &[], OBS, true).unwrap(), ResolvedSchedule::default());
    }

    /// Every bad entry is refused with its number and the problem.
    #[test]
    fn bad_entries_are_refused_by_number() {
        let refused = |text: &str, follows: bool| resolve(&base(), &entries(text), OBS, follows).unwrap_err();
        let e = refused("[[schedule]]\nfrom_updates = 0\nlearner = { learning_rate = 1e-4 }\n", false);
        assert!(e.starts_with("schedule entry 1 (from_updates 0)") && e.contains("after update 0"), "{e}");
        let e = refused(
            "[[schedule]]\nfrom_updates = 50\nlearner = { tau = 0.01 }\n\
             [[schedule]]\nfrom_updates = 50\nlearner = { tau = 0.02 }\n",
            false,
        );
        assert!(e.starts_with("schedule entry 2 (from_updates 50)") && e.contains("rising order"), "{e}");
        let e = refused("[[schedule]]\nfrom_updates = 5\n", false);
        assert!(e.contains("changes nothing"), "{e}");
        let e = refused("[[schedule]]\nfrom_updates = 5\nlearner = { critic_hidden = [64] }\n", false);
        assert!(e.contains("learner.critic_hidden") && e.contains("a schedule cannot change it"), "{e}");
        let e = refused("[[schedule]]\nfrom_updates = 5\nlearner = { learning_rat = 1e-4 }\n", false);
        assert!(e.contains("learning_rat"), "{e}");
        let e = refused("[[schedule]]\nfrom_updates = 5\nlearner = { learning_rate = -1.0 }\n", false);
        assert!(e.contains("learning_rate -1 must be positive"), "{e}");
        let e = refused("[[schedule]]\nfrom_updates = 5\nlearner = { learning_rate = \"fast\" }\n", false);
        assert!(e.starts_with("schedule entry 1 (from_updates 5): learner:"), "{e}");
        let e = refused("[[schedule]]\nfrom_updates = 5\nsim = { ghost_probability = 1.5 }\n", false);
        assert!(e.contains("sim.ghost_probability 1.5 is not in [0, 1]"), "{e}");
        let e = refused("[[schedule]]\nfrom_updates = 5\nsim = { ghost_probability = 1.0 }\n", true);
        assert!(e.contains("ghost_follows_curriculum"), "{e}");
        // An unknown key of the entry or of its sim table is a parse error naming it.
        #[derive(Debug, Deserialize)]
        #[allow(dead_code)]
        struct Doc {
            schedule: Vec<ScheduleEntry>,
        }
        for bad in ["[[schedule]]\nfrom_update = 5\n", "[[schedule]]\nfrom_updates = 5\nsim = { envs = 4 }\n"]
        {
            let e = toml::from_str::<Doc>(bad).unwrap_err().to_string();
            assert!(e.contains("unknown field"), "{e}");
        }
    }
}
