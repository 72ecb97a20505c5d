//! Several hosts on one machine: Linux network namespaces created by the test, joined by veth
//! pairs, with no route anywhere else. Learner (orchestrator embedded) in one, two actors in
//! one each, gRPC between them, the run token on every call. One actor's link is cut for a
//! few seconds and restored: it carries on. An actor with a wrong token is refused. The
//! learner is stopped and restarted from its checkpoint: both actors come back by themselves.
//! Needs root (CAP_NET_ADMIN and CAP_SYS_ADMIN); skips with a message otherwise, fails instead
//! when `LEGNAV_REQUIRE_NETNS` is set (CI sets it where it can create namespaces).
#![allow(clippy::unwrap_used)]

mod common;

use std::fs::OpenOptions;
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::Killed;
use serde_json::Value;

const TOKEN: &str = "netns-test-token-7d41";

fn ip(args: &[&str]) -> Output {
    Command::new("ip").args(args).output().unwrap()
}

fn ok(args: &[&str]) {
    let out = ip(args);
    assert!(out.status.success(), "ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
}

/// The namespaces of one test, removed when it ends.
struct Hosts {
    hub: String,
    actors: Vec<String>,
}

impl Hosts {
    /// `hub` plus one namespace per actor, actor k reaching the hub at 10.77.k.1.
    fn create(actors: usize) -> Option<Self> {
        let tag = std::process::id() % 100_000;
        let hub = format!("lnhub{tag}");
        if !ip(&["netns", "add", &hub]).status.success() {
            assert!(
                std::env::var_os("LEGNAV_REQUIRE_NETNS").is_none(),
                "network namespaces are required (LEGNAV_REQUIRE_NETNS) but cannot be created"
            );
            eprintln!("SKIPPED: creating network namespaces needs root (CAP_SYS_ADMIN, CAP_NET_ADMIN)");
            let _ = ip(&["netns", "del", &hub]);
            return None;
        }
        let hosts =
            Self { hub: hub.clone(), actors: (1..=actors).map(|k| format!("lna{k}x{tag}")).collect() };
        ok(&["-n", &hub, "link", "set", "lo", "up"]);
        for (k, ns) in hosts.actors.iter().enumerate() {
            let k = k + 1;
            ok(&["netns", "add", ns]);
            ok(&["-n", ns, "link", "set", "lo", "up"]);
            let (h, a) = (format!("h{k}x{tag}"), format!("a{k}x{tag}"));
            ok(&["link", "add", &h, "netns", &hub, "type", "veth", "peer", "name", &a, "netns", ns]);
            ok(&["-n", &hub, "addr", "add", &format!("10.77.{k}.1/24"), "dev", &h]);
            ok(&["-n", ns, "addr", "add", &format!("10.77.{k}.2/24"), "dev", &a]);
            ok(&["-n", &hub, "link", "set", &h, "up"]);
            ok(&["-n", ns, "link", "set", &a, "up"]);
        }
        Some(hosts)
    }

    fn actor_link(&self, k: usize) -> String {
        format!("a{k}x{}", std::process::id() % 100_000)
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in self.actors.iter().chain(std::iter::once(&self.hub)) {
            let _ = ip(&["netns", "del", ns]);
        }
    }
}

/// `legnav ARGS` inside namespace `ns`, with the run token in its environment.
fn legnav_in(ns: &str, token: &str) -> Command {
    let mut c = Command::new("ip");
    c.args(["netns", "exec", ns, env!("CARGO_BIN_EXE_legnav")])
        .env("LEGNAV_TOKEN", token)
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    c
}

/// `command` with its log appended to `logs/name.log`, which a failed wait prints.
fn logged(mut command: Command, logs: &Path, name: &str) -> Command {
    let file = OpenOptions::new().create(true).append(true).open(logs.join(format!("{name}.log"))).unwrap();
    command.stderr(file);
    command
}

/// The last lines of every log in `logs`, for a failure message.
fn log_tails(logs: &Path) -> String {
    let mut names: Vec<_> = std::fs::read_dir(logs).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    let mut out = String::new();
    for path in names {
        let text = std::fs::read_to_string(&path).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        out += &format!("\n--- {} (last 15 lines)\n", path.display());
        out += &lines[lines.len().saturating_sub(15)..].join("\n");
    }
    out
}

fn status(hosts: &Hosts) -> Option<Value> {
    let out = legnav_in(&hosts.hub, TOKEN)
        .args(["status", "--addr", "http://127.0.0.1:50051", "--json"])
        .stdout(Stdio::piped())
        .output()
        .ok()?;
    out.status.success().then(|| serde_json::from_slice(&out.stdout).ok()).flatten()
}

fn wait(hosts: &Hosts, logs: &Path, secs: u64, what: &str, done: impl Fn(&Value) -> bool) -> Value {
    let start = Instant::now();
    let mut last = Value::Null;
    while start.elapsed() < Duration::from_secs(secs) {
        if let Some(s) = status(hosts) {
            if done(&s) {
                return s;
            }
            last = s;
        }
        std::thread::sleep(Duration::from_millis(300));
    }
    panic!("{what}: not reached in {secs} s; last status {last}{}", log_tails(logs));
}

fn actor_steps(s: &Value, id: u64) -> u64 {
    s["actors"]
        .as_array()
        .and_then(|a| a.iter().find(|x| x["actor_id"] == id))
        .and_then(|x| x["env_steps"].as_u64())
        .unwrap_or(0)
}

fn learner(hosts: &Hosts, run: &Path, logs: &Path, resume: bool) -> Child {
    let mut c = logged(legnav_in(&hosts.hub, TOKEN), logs, "learner");
    c.args(["learner", "--preset", "smoke", "--run-dir", run.to_str().unwrap(), "--listen", "0.0.0.0:50051"])
        .args(["--transport", "grpc", "--metrics-addr", "off"]);
    if resume {
        c.arg("--resume");
    }
    c.spawn().unwrap()
}

#[test]
fn actors_on_other_hosts_survive_a_cut_link_and_a_learner_restart() {
    let Some(hosts) = Hosts::create(2) else { return };
    let dir = tempfile::tempdir().unwrap();
    let (run, logs) = (dir.path().join("run"), dir.path().join("logs"));
    std::fs::create_dir(&logs).unwrap();
    let mut procs = Killed(vec![learner(&hosts, &run, &logs, false)]);
    for (k, ns) in hosts.actors.iter().enumerate() {
        let actor = logged(legnav_in(ns, TOKEN), &logs, &format!("actor-{k}"))
            .args(["actor", "--learner", &format!("http://10.77.{}.1:50051", k + 1), "--id", &k.to_string()])
            .args(["--envs", "4", "--transport", "grpc", "--connect-timeout", "90", "--metrics-addr", "off"])
            .spawn()
            .unwrap();
        procs.0.push(actor);
    }
    let s = wait(&hosts, &logs, 90, "both actors training", |s| {
        u(s, "learner_updates") > 0 && actor_steps(s, 0) > 0 && actor_steps(s, 1) > 0
    });
    assert_eq!(s["rejected_messages"], 0, "{s}");

    // A wrong token from actor 1's host: refused at registration, counted.
    let wrong = legnav_in(&hosts.actors[1], "a-wrong-token")
        .args(["actor", "--learner", "http://10.77.2.1:50051", "--envs", "1", "--connect-timeout", "10"])
        .args(["--metrics-addr", "off"])
        .status()
        .unwrap();
    assert!(!wrong.success(), "an actor with a wrong token was let in");

    // Cut actor 0's link for 4 s; the other trains on; actor 0 resumes after.
    let link = hosts.actor_link(1);
    ok(&["-n", &hosts.actors[0], "link", "set", &link, "down"]);
    let cut = status(&hosts).unwrap();
    std::thread::sleep(Duration::from_secs(4));
    let during = status(&hosts).unwrap();
    assert!(actor_steps(&during, 1) > actor_steps(&cut, 1), "actor 1 stalled while actor 0 was cut off");
    // At most the chunk in flight when the link went down got through.
    assert!(actor_steps(&during, 0) <= actor_steps(&cut, 0) + 64, "the cut did not cut: {cut} → {during}");
    ok(&["-n", &hosts.actors[0], "link", "set", &link, "up"]);
    let before = actor_steps(&during, 0);
    let s = wait(&hosts, &logs, 60, "actor 0 back after its link returned", |s| actor_steps(s, 0) > before);
    assert!(u(&s["rejected_by_reason"], "auth") >= 1, "the refusal was not counted: {s}");

    // Stop the learner (final checkpoint) and restart it: the actors reconnect by themselves.
    let updates = u(&s, "learner_updates");
    let version = u(&s, "weights_version");
    let pid = nix::unistd::Pid::from_raw(procs.0[0].id() as i32);
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).unwrap();
    let _ = procs.0[0].wait();
    procs.0[0] = learner(&hosts, &run, &logs, true);
    let s = wait(&hosts, &logs, 90, "both actors back with the restarted learner", |s| {
        u(s, "learner_updates") > updates && actor_steps(s, 0) > 0 && actor_steps(s, 1) > 0
    });
    assert!(u(&s, "weights_version") >= version, "weights version went back: {s}");
}

fn u(v: &Value, k: &str) -> u64 {
    v[k].as_u64().unwrap_or(0)
}
