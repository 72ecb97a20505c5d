//! Policy averaging: the uniform mean of several policy files of one network, tensor by tensor
//! (`legnav model average`).
//!
//! Why: the test score of an off-policy run moves by several points from one snapshot to the
//! next (models/README.md), so a file picked as the best snapshot on one evaluation seed is
//! partly picked for its luck. The weight average of a run's late snapshots (stochastic weight
//! averaging, Izmailov et al. 2018, used for RL by Nikishin et al. 2018) scores at least about
//! the mean of those snapshots, at times a few points more, without the luck of a pick
//! (models/README.md has the measurements). Only files of one network can be averaged: the same header
//! in everything but the counters, the same tensor names and shapes. The mean is taken in f64
//! and every value must be finite; the result is checked to load as a policy before it is
//! returned, so a file this module writes is always usable.

use crate::policy_file::{
    CheckpointError, HEADER_KEY, NamedTensor, PolicyHeader, f32_values, load_policy, parse,
    read_policy_header, serialise,
};
use safetensors::Dtype;
use std::collections::HashMap;

pub use crate::policy_file::MAX_AVERAGED;

#[derive(Debug, thiserror::Error)]
pub enum AverageError {
    #[error("averaging needs at least two policy files, {0} given")]
    TooFew(usize),
    #[error("averaging takes at most {MAX_AVERAGED} policy files, {0} given")]
    TooMany(usize),
    #[error(transparent)]
    File(#[from] CheckpointError),
    #[error("{other}: not the network of {first}: {what}")]
    Differ { first: String, other: String, what: String },
}

/// The network a header describes, without the counters that differ between snapshots.
fn network_of(h: &PolicyHeader) -> PolicyHeader {
    PolicyHeader { updates: 0, weights_version: 0, averaged_from: None, ..h.clone() }
}

/// The uniform mean of `inputs` (name, policy file bytes), as a policy file. Its header is that
/// of the input with the most updates, with `averaged_from` listing every input's updates in
/// ascending order.
pub fn average_policies(inputs: &[(&str, &[u8])]) -> Result<(PolicyHeader, Vec<u8>), AverageError> {
    if inputs.len() < 2 {
        return Err(AverageError::TooFew(inputs.len()));
    }
    if inputs.len() > MAX_AVERAGED {
        return Err(AverageError::TooMany(inputs.len()));
    }
    let (first_name, first_bytes) = inputs[0];
    let first_header = read_policy_header(first_bytes, first_name)?;
    let network = network_of(&first_header);
    let (first_file, _) = parse(first_bytes, first_name)?;
    let mut names: Vec<String> = first_file.names().into_iter().map(str::to_string).collect();
    names.sort();
    let mut sums: Vec<(Vec<usize>, Vec<f64>)> = Vec::with_capacity(names.len());
    for name in &names {
        let view = first_file.tensor(name).map_err(|e| CheckpointError::Safetensors(first_name.into(), e))?;
        let n = view.shape().iter().product();
        sums.push((view.shape().to_vec(), vec![0.0; n]));
    }
    let mut headers = Vec::with_capacity(inputs.len());
    for &(what, bytes) in inputs {
        let header = read_policy_header(bytes, what)?;
        let differ =
            |why: String| AverageError::Differ { first: first_name.into(), other: what.into(), what: why };
        if network_of(&header) != network {
            return Err(differ(header_difference(&network, &network_of(&header))));
        }
        let (file, _) = parse(bytes, what)?;
        if file.len() != names.len() {
            return Err(differ(format!("{} tensors, not {}", file.len(), names.len())));
        }
        for (name, (shape, sum)) in names.iter().zip(&mut sums) {
            let view = file
                .tensor(name)
                .map_err(|_| CheckpointError::Missing { what: what.into(), name: name.clone() })?;
            if view.dtype() != Dtype::F32 || view.shape() != shape.as_slice() {
                return Err(CheckpointError::Shape {
                    what: what.into(),
                    name: name.clone(),
                    expected: shape.clone(),
                    found: view.shape().to_vec(),
                    dtype: format!("{:?}", view.dtype()),
                }
                .into());
            }
            for (s, v) in sum.iter_mut().zip(f32_values(&view)) {
                if !v.is_finite() {
                    return Err(CheckpointError::NonFinite { what: what.into(), name: name.clone() }.into());
                }
                *s += f64::from(v);
            }
        }
        headers.push(header);
    }
    let count = inputs.len() as f64;
    let tensors: Vec<NamedTensor> = names
        .into_iter()
        .zip(sums)
        .map(|(name, (shape, sum))| NamedTensor {
            name,
            id: 0,
            shape,
            values: sum.into_iter().map(|s| (s / count) as f32).collect(),
        })
        .collect();
    let mut averaged_from: Vec<u64> = headers.iter().map(|h| h.updates).collect();
    averaged_from.sort_unstable();
    let latest = headers.into_iter().max_by_key(|h| h.updates).expect("at least two inputs");
    let header = PolicyHeader { averaged_from: Some(averaged_from), ..latest };
    let json = serde_json::to_string(&header)
        .map_err(|e| CheckpointError::Header("average".into(), e.to_string()))?;
    let bytes = serialise(&tensors, HashMap::from([(HEADER_KEY.to_string(), json)]))
        .map_err(|e| CheckpointError::Header("average".into(), e))?;
    load_policy(&bytes, "the average")?;
    Ok((header, bytes))
}

/// The first field in which two networks differ, for the error message.
fn header_difference(a: &PolicyHeader, b: &PolicyHeader) -> String {
    let field = |name: &str, x: String, y: String| (x != y).then(|| format!("{name} {y}, not {x}"));
    [
        field("model", format!("{:?}", a.model), format!("{:?}", b.model)),
        field("actor_hidden", format!("{:?}", a.actor_hidden), format!("{:?}", b.actor_hidden)),
        field("algo", a.algo.clone(), b.algo.clone()),
        field("observation_len", a.observation_len.to_string(), b.observation_len.to_string()),
        field("action_len", a.action_len.to_string(), b.action_len.to_string()),
        field("profile", format!("{:?}", a.profile), format!("{:?}", b.profile)),
        field(
            "observation_layout",
            format!("{:?}", a.observation_layout),
            format!("{:?}", b.observation_layout),
        ),
        field("action_squashing", a.action_squashing.clone(), b.action_squashing.clone()),
        field("actor_activation", format!("{:?}", a.actor_activation), format!("{:?}", b.actor_activation)),
    ]
    .into_iter()
    .flatten()
    .next()
    .unwrap_or_else(|| "the headers differ".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calf::CalfConfig;
    use crate::offpolicy::{OffPolicy, OffPolicyConfig};
    use crate::policy_file::load_policy;

    fn small_learner(seed: u64, actor_hidden: Vec<usize>) -> OffPolicy {
        let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(24, 3, 5) };
        let cfg = OffPolicyConfig {
            critic_hidden: vec![16],
            actor_hidden,
            batch_size: 8,
            ..OffPolicyConfig::calf_sac(calf)
        };
        OffPolicy::new(cfg, 77, 2, seed).unwrap()
    }

    /// A policy file of the small network at `updates` whose every value is `value`.
    fn constant_file(updates: u64, value: f32) -> Vec<u8> {
        let mut learner = small_learner(1, vec![]);
        learner.updates = updates;
        let bytes = learner.policy_bytes(updates, Some("paper")).unwrap();
        rewrite(&bytes, |_, v| *v = value)
    }

    /// `bytes` rebuilt: each tensor renamed by `rename` and each value passed through
    /// `f(name, value)`, under `header` (JSON) or the file's own.
    fn rebuilt(
        bytes: &[u8],
        rename: impl Fn(String) -> String,
        f: impl Fn(&str, &mut f32),
        header: Option<String>,
    ) -> Vec<u8> {
        let (file, own) = parse(bytes, "test").unwrap();
        let tensors: Vec<NamedTensor> = file
            .tensors()
            .into_iter()
            .map(|(name, view)| {
                let mut values: Vec<f32> = f32_values(&view).collect();
                values.iter_mut().for_each(|v| f(&name, v));
                NamedTensor { name: rename(name), id: 0, shape: view.shape().to_vec(), values }
            })
            .collect();
        serialise(&tensors, HashMap::from([(HEADER_KEY.to_string(), header.unwrap_or(own))])).unwrap()
    }

    fn rewrite(bytes: &[u8], f: impl Fn(&str, &mut f32)) -> Vec<u8> {
        rebuilt(bytes, |name| name, f, None)
    }

    fn values(bytes: &[u8]) -> Vec<(String, Vec<f32>)> {
        let (file, _) = parse(bytes, "test").unwrap();
        let mut out: Vec<(String, Vec<f32>)> = file
            .tensors()
            .into_iter()
            .map(|(name, view)| {
                let values = f32_values(&view).collect();
                (name, values)
            })
            .collect();
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    /// Files holding 1, 2 and 6 everywhere average to 3 everywhere; the header is the latest
    /// file's, with the three update counts; the result loads as a policy.
    #[test]
    fn the_average_of_constant_files_by_hand() {
        let files = [constant_file(200, 1.0), constant_file(100, 2.0), constant_file(300, 6.0)];
        let inputs: Vec<(&str, &[u8])> =
            files.iter().enumerate().map(|(i, b)| (["a", "b", "c"][i], b.as_slice())).collect();
        let (header, bytes) = average_policies(&inputs).unwrap();
        assert_eq!(header.updates, 300);
        assert_eq!(header.weights_version, 300);
        assert_eq!(header.averaged_from, Some(vec![100, 200, 300]));
        assert_eq!(read_policy_header(&bytes, "avg").unwrap(), header);
        let all = values(&bytes);
        assert_eq!(all.len(), values(&files[0]).len());
        for (name, v) in &all {
            assert!(v.iter().all(|&x| x == 3.0), "{name}: {v:?}");
        }
        load_policy(&bytes, "avg").unwrap();
        // A header claiming an average of one policy is refused on reading.
        let one = PolicyHeader { averaged_from: Some(vec![300]), ..header };
        let forged = rebuilt(&bytes, |name| name, |_, _| {}, Some(serde_json::to_string(&one).unwrap()));
        let e = read_policy_header(&forged, "forged").unwrap_err().to_string();
        assert_eq!(e, "forged: bad header: averaged_from lists 1 policies, not 2..=1000");
    }

    /// Two trained-like files (different seeds): each value of the average is the mean of the
    /// two values at its place.
    #[test]
    fn each_value_is_the_mean_of_its_place() {
        let a = small_learner(3, vec![]).policy_bytes(5, None).unwrap();
        let b = small_learner(4, vec![]).policy_bytes(9, None).unwrap();
        let (_, avg) = average_policies(&[("a", &a), ("b", &b)]).unwrap();
        let (va, vb, vm) = (values(&a), values(&b), values(&avg));
        let mut compared = 0;
        for ((ta, xa), ((tb, xb), (tm, xm))) in va.iter().zip(vb.iter().zip(&vm)) {
            assert!(ta == tb && tb == tm);
            for ((x, y), m) in xa.iter().zip(xb).zip(xm) {
                assert_eq!(*m, ((f64::from(*x) + f64::from(*y)) / 2.0) as f32, "{ta}");
                compared += 1;
            }
        }
        assert!(compared > 1000, "{compared} values compared");
    }

    #[test]
    fn files_that_cannot_be_averaged_are_named_errors() {
        let a = constant_file(1, 1.0);
        let err = |inputs: &[(&str, &[u8])]| average_policies(inputs).unwrap_err().to_string();
        assert_eq!(err(&[("a", &a)]), "averaging needs at least two policy files, 1 given");
        let wider = small_learner(1, vec![32]).policy_bytes(2, None).unwrap();
        let e = err(&[("a", &a), ("wide.safetensors", &wider)]);
        assert!(e.starts_with("wide.safetensors: not the network of a: actor_hidden [32], not []"), "{e}");
        let nan = rewrite(&a, |name, v| {
            if name == "actor.mean.bias" {
                *v = f32::NAN;
            }
        });
        let e = err(&[("a", &a), ("nan.safetensors", &nan)]);
        assert_eq!(e, "nan.safetensors: tensor `actor.mean.bias` holds a non-finite value");
        let e = err(&[("a", &a), ("junk.safetensors", b"not a policy")]);
        assert!(e.starts_with("junk.safetensors: not a safetensors file"), "{e}");
        // One tensor renamed: the file has all the counts but not the network's names.
        let renamed = rebuilt(
            &a,
            |name| if name == "actor.mean.bias" { "actor.other.bias".into() } else { name },
            |_, _| {},
            None,
        );
        let e = err(&[("a", &a), ("renamed.safetensors", &renamed)]);
        assert_eq!(e, "renamed.safetensors: tensor `actor.mean.bias` is missing");
    }
}
