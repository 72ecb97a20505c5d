//! The Kubernetes manifests in `deploy/kubernetes`: every overlay renders with kustomize and
//! validates strictly against the Kubernetes schemas (offline, `kubernetes-validate`), every
//! command-line flag the containers pass exists on that `legnav` role, and the presets they
//! mount are the built-in ones.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::process::{Command, Stdio};

mod common;

fn repo() -> PathBuf {
    common::manifest_dir().parent().unwrap().to_path_buf()
}

const OVERLAYS: [&str; 3] = ["local-kind", "gpu-cluster", "mtls"];

/// A tool, or `None` with a message (a failure when `LEGNAV_REQUIRE_KUBE` is set, as in CI).
fn tool(env: &str, name: &str) -> Option<PathBuf> {
    let path = std::env::var_os(env).map(PathBuf::from).unwrap_or_else(|| PathBuf::from(name));
    let found =
        Command::new(&path).arg("--help").stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok();
    if found {
        return Some(path);
    }
    assert!(
        std::env::var_os("LEGNAV_REQUIRE_KUBE").is_none(),
        "{name} is required (LEGNAV_REQUIRE_KUBE) but missing"
    );
    eprintln!("SKIPPED: {name} not found (set {env} or install it; CI sets LEGNAV_REQUIRE_KUBE)");
    None
}

#[test]
fn every_overlay_renders_and_validates_strictly() {
    let (Some(kubectl), Some(validate)) =
        (tool("LEGNAV_KUBECTL", "kubectl"), tool("LEGNAV_KUBERNETES_VALIDATE", "kubernetes-validate"))
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    for overlay in OVERLAYS {
        let out = Command::new(&kubectl)
            .arg("kustomize")
            .arg(repo().join("deploy/kubernetes/overlays").join(overlay))
            .output()
            .unwrap();
        assert!(out.status.success(), "{overlay}: {}", String::from_utf8_lossy(&out.stderr));
        let rendered = String::from_utf8(out.stdout).unwrap();
        for kind in [
            "kind: StatefulSet",
            "kind: Deployment",
            "kind: Service",
            "kind: ConfigMap",
            "kind: NetworkPolicy",
        ] {
            assert!(rendered.contains(kind), "{overlay} renders no {kind}");
        }
        let file = dir.path().join(format!("{overlay}.yaml"));
        std::fs::write(&file, &rendered).unwrap();
        let v = Command::new(&validate).arg("--strict").arg(&file).output().unwrap();
        assert!(
            v.status.success(),
            "{overlay} fails validation:\n{}{}",
            String::from_utf8_lossy(&v.stdout),
            String::from_utf8_lossy(&v.stderr)
        );
    }
    // The GPU overlay asks for a GPU for the learner; the local one brings its own token.
    let gpu = std::fs::read_to_string(dir.path().join("gpu-cluster.yaml")).unwrap();
    assert!(gpu.contains("nvidia.com/gpu: \"1\""), "no GPU request in the GPU overlay");
    let local = std::fs::read_to_string(dir.path().join("local-kind.yaml")).unwrap();
    assert!(local.contains("kind: Secret"), "the local overlay lacks its development token");
    // Mutual TLS: every role has its certificate, key and CA, and dials its peers over https.
    let mtls = std::fs::read_to_string(dir.path().join("mtls.yaml")).unwrap();
    let roles = container_args(&mtls);
    assert_eq!(roles.len(), 3, "{roles:?}");
    for (role, flags) in &roles {
        for flag in ["--tls-ca", "--tls-cert", "--tls-key", "--token-file"] {
            assert!(flags.iter().any(|f| f == flag), "the mtls overlay's {role} lacks {flag}");
        }
    }
    assert!(!mtls.contains("=http://legnav-"), "a peer dialled without TLS in the mtls overlay");
    assert_eq!(
        mtls.matches("=https://legnav-").count(),
        4,
        "learner→orchestrator, orchestrator→learner, actor→both"
    );
    // Every rendered flag exists on its role, the overlays' patches included.
    for overlay in OVERLAYS {
        let rendered = std::fs::read_to_string(dir.path().join(format!("{overlay}.yaml"))).unwrap();
        check_flags(&rendered, overlay);
    }
}

/// Each `args:` list of the manifests: the role and the `--flags` it passes.
fn container_args(text: &str) -> Vec<(String, Vec<String>)> {
    let mut out = Vec::new();
    let lines: Vec<&str> = text.lines().collect();
    let mut i = 0;
    while i < lines.len() {
        // `args:` as a key of its own, or (kustomize's rendering) the first key of a list item.
        let trimmed = lines[i].trim();
        if trimmed == "args:" || trimmed == "- args:" {
            let indent = lines[i].len() - trimmed.trim_start_matches("- ").len();
            let mut items = Vec::new();
            i += 1;
            while i < lines.len() {
                let l = lines[i];
                let here = l.len() - l.trim_start().len();
                match l.trim_start().strip_prefix("- ") {
                    Some(item) if here >= indent => items.push(item.trim().to_string()),
                    _ => break,
                }
                i += 1;
            }
            if let Some((role, rest)) = items.split_first() {
                let flags = rest.iter().filter_map(|a| a.split('=').next()).map(str::to_string).collect();
                out.push((role.clone(), flags));
            }
        } else {
            i += 1;
        }
    }
    out
}

/// Every `--flag` of `text`'s `args:` lists exists on its `legnav` role; returns how many.
fn check_flags(text: &str, what: &str) -> usize {
    let mut seen = 0;
    for (role, flags) in container_args(text) {
        let help =
            Command::new(env!("CARGO_BIN_EXE_legnav")).args([role.as_str(), "--help"]).output().unwrap();
        assert!(help.status.success(), "{what}: `legnav {role}` is no command");
        let help = String::from_utf8_lossy(&help.stdout);
        for flag in flags {
            assert!(
                help.contains(&format!("{flag} ")) || help.contains(&format!("{flag}\n")),
                "{what}: `legnav {role}` has no {flag}"
            );
            seen += 1;
        }
    }
    seen
}

#[test]
fn every_flag_in_the_manifests_exists_on_its_role() {
    let mut files = Vec::new();
    for sub in ["base", "overlays/local-kind", "overlays/gpu-cluster", "overlays/mtls"] {
        for e in std::fs::read_dir(repo().join("deploy/kubernetes").join(sub)).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "yaml") {
                files.push(p);
            }
        }
    }
    let mut seen = 0;
    for file in files {
        seen += check_flags(&std::fs::read_to_string(&file).unwrap(), &file.display().to_string());
    }
    assert!(seen > 20, "only {seen} flags found: the args parser missed the manifests");
}

#[test]
fn the_mounted_presets_are_the_built_in_ones() {
    for (copy, builtin) in [
        ("deploy/kubernetes/base/preset.toml", "sac"),
        ("deploy/kubernetes/overlays/local-kind/preset.toml", "smoke"),
    ] {
        let copy_text = std::fs::read_to_string(repo().join(copy)).unwrap();
        let original =
            std::fs::read_to_string(repo().join(format!("service/presets/{builtin}.toml"))).unwrap();
        assert_eq!(copy_text, original, "{copy} drifted from service/presets/{builtin}.toml");
    }
}
