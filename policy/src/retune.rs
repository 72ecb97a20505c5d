//! What a resumed run's `config.toml` may change in a learner's saved settings: the fields
//! read afresh at every update may move between sessions; the rest fixed the networks, their
//! optimisers or the buffers when the run started, and a change in one is refused, naming it.
//! The off-policy learners and PPO each list their movable fields; this compares.

use serde::Serialize;

/// The changes from `saved` to `now`, each as `field: old → new` in field order, if every
/// changed field is in `tunable`; otherwise an error that names the first fixed field that
/// changed, with both values, as `{section}.field` (`section` is the config's table name,
/// `learner` or `ppo`), followed by `fixed_because`.
pub fn tunable_changes<T: Serialize>(
    saved: &T,
    now: &T,
    tunable: &[&str],
    section: &str,
    fixed_because: &str,
) -> Result<Vec<String>, String> {
    let (Ok(serde_json::Value::Object(saved)), Ok(serde_json::Value::Object(now))) =
        (serde_json::to_value(saved), serde_json::to_value(now))
    else {
        return Err(format!("the {section} settings do not serialise as a table"));
    };
    let mut fields: Vec<&String> = saved.keys().chain(now.keys()).collect();
    fields.sort();
    fields.dedup();
    let shown = |v: Option<&serde_json::Value>| v.map_or_else(|| "unset".to_string(), shortest);
    let mut changes = Vec::new();
    for field in fields {
        let (before, after) = (saved.get(field), now.get(field));
        if before == after {
            continue;
        }
        let change = format!("{field}: {} → {}", shown(before), shown(after));
        if !tunable.contains(&field.as_str()) {
            return Err(format!(
                "{section}.{change}: this setting is fixed when a run starts ({fixed_because}); \
                 set it back to resume, or start a new run"
            ));
        }
        changes.push(change);
    }
    Ok(changes)
}

/// `v` as JSON, with each number that is an `f32` widened (0.2f32 is 0.20000000298023224 as
/// an f64) written as the `f32` it was.
fn shortest(v: &serde_json::Value) -> String {
    use serde_json::Value;
    match v {
        Value::Number(n) => match n.as_f64() {
            Some(x) if !n.is_i64() && !n.is_u64() && f64::from(x as f32) == x => format!("{:?}", x as f32),
            _ => n.to_string(),
        },
        Value::Array(items) => format!("[{}]", items.iter().map(shortest).collect::<Vec<_>>().join(",")),
        Value::Object(fields) => format!(
            "{{{}}}",
            fields.iter().map(|(k, v)| format!("{k:?}:{}", shortest(v))).collect::<Vec<_>>().join(",")
        ),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize)]
    struct Settings {
        rate: f64,
        width: usize,
        #[serde(skip_serializing_if = "Option::is_none")]
        target: Option<f32>,
        clip: f32,
    }

    #[test]
    fn changes_are_listed_and_fixed_fields_refused_by_name() {
        let saved = Settings { rate: 3e-4, width: 64, target: None, clip: 0.2 };
        let same = tunable_changes(&saved, &Settings { ..saved }, &["rate"], "learner", "x");
        assert_eq!(same.unwrap(), Vec::<String>::new());
        let moved = Settings { rate: 1e-4, width: 64, target: Some(-2.0), clip: 0.1 };
        let changes = tunable_changes(&saved, &moved, &["rate", "target", "clip"], "learner", "x").unwrap();
        // An f32 is written as the f32 it is (0.2, not 0.20000000298023224).
        assert_eq!(changes, ["clip: 0.2 → 0.1", "rate: 0.0003 → 0.0001", "target: unset → -2.0"]);
        let wider = Settings { rate: 1e-4, width: 128, target: None, clip: 0.2 };
        let refused = tunable_changes(&saved, &wider, &["rate"], "ppo", "it shapes the networks");
        assert_eq!(
            refused.unwrap_err(),
            "ppo.width: 64 → 128: this setting is fixed when a run starts (it shapes the networks); \
             set it back to resume, or start a new run"
        );
    }
}
