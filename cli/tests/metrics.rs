//! The Prometheus `/metrics` endpoints of a running service, scraped directly and by a real
//! Prometheus server (Debian's `prometheus`, which `.ci/run` installs) on loopback.
#![allow(clippy::unwrap_used)]

mod common;

use common::{Killed, http_get as get, quiet_legnav as legnav, wait_file};

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The value of the first exposition line that starts with `series`.
fn value(text: &str, series: &str) -> Option<f64> {
    text.lines()
        .find(|l| l.starts_with(series))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn percent_encode(q: &str) -> String {
    q.bytes()
        .map(|b| match b {
            b'a'..=b'z' | b'A'..=b'Z' | b'0'..=b'9' | b'_' | b'-' | b'.' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// An actor name that is script when a page inserts it as HTML (it ran in the dashboard once).
const XSS_NAME: &str = "<img src=x onerror=document.title='pwned'>";

#[test]
fn service_metrics_scraped_directly_and_by_prometheus() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap();
    let learner = legnav()
        .args(["learner", "--preset", "smoke", "--run-dir", run_s, "--listen", "127.0.0.1:0"])
        .args(["--metrics-addr", "127.0.0.1:0"])
        .spawn()
        .unwrap();
    let mut procs = Killed(vec![learner]);
    let grpc = format!("http://{}", wait_file(&run.join("learner.addr"), 60));
    let metrics = wait_file(&run.join("metrics.addr"), 10);
    let actor_port = free_port();
    let actor = legnav()
        .args(["actor", "--learner", &grpc, "--envs", "4", "--chunk-steps", "16", "--id", "0"])
        .args(["--metrics-addr", &format!("127.0.0.1:{actor_port}")])
        // A client-chosen name the dashboard must show as text, never run as markup.
        .args(["--name", XSS_NAME])
        .spawn()
        .unwrap();
    procs.0.push(actor);

    // The learner's endpoint: every family the issue names, with values that move.
    let start = Instant::now();
    let text = loop {
        let text = get(&metrics, "/metrics").unwrap_or_default();
        let ready = value(&text, "legnav_grad_steps_total").unwrap_or(0.0) > 0.0
            && value(&text, "legnav_weights_version").unwrap_or(0.0) >= 2.0
            && text.contains("legnav_episodes_total{");
        if ready {
            break text;
        }
        assert!(start.elapsed() < Duration::from_secs(120), "metrics never showed training:\n{text}");
        std::thread::sleep(Duration::from_millis(500));
    };
    // The probes Kubernetes uses: alive and ready, learner and (once it trained) actor.
    let actor_metrics = format!("127.0.0.1:{actor_port}");
    for addr in [&metrics, &actor_metrics] {
        assert_eq!(get(addr, "/healthz").as_deref(), Some("ok\n"), "{addr}");
        assert_eq!(get(addr, "/readyz").as_deref(), Some("ready\n"), "{addr}");
    }
    for family in [
        "legnav_curriculum_level ",
        "legnav_curriculum_rolling_success ",
        "legnav_scenario_unlocked{scenario=\"random\"} 1",
        "legnav_goal_distance_max_m ",
        "legnav_ghost_probability ",
        "legnav_env_steps_total ",
        "legnav_replay_size ",
        "legnav_learning_rate ",
        "legnav_policy_lag_versions_bucket{le=\"0\"}",
        "legnav_loss{loss=\"critic\"}",
        "legnav_entropy_coefficient ",
        "legnav_actor_up{actor=\"0\"} 1",
    ] {
        assert!(text.contains(family), "{family} missing from\n{text}");
    }
    assert!(value(&text, "legnav_env_steps_total").unwrap() > 0.0);
    assert_eq!(value(&text, "legnav_learning_rate"), Some(3e-4), "the smoke preset's learning rate");
    // The actor's own endpoint.
    let actor_text = get(&format!("127.0.0.1:{actor_port}"), "/metrics").unwrap_or_default();
    assert!(value(&actor_text, "legnav_actor_env_steps_total").unwrap_or(0.0) > 0.0, "{actor_text}");

    // Every metric the Grafana dashboard in deploy/ queries is one the processes export.
    let dashboard: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(common::manifest_dir().join("../deploy/grafana/legnav-training.json"))
            .unwrap(),
    )
    .unwrap();
    let exprs: Vec<String> = dashboard["panels"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|p| {
            p["targets"].as_array().unwrap().iter().map(|t| t["expr"].as_str().unwrap().to_string())
        })
        .collect();
    assert!(exprs.len() >= 16, "{} queries", exprs.len());
    for expr in &exprs {
        for name in metric_names(expr) {
            let exported =
                |t: &str| t.lines().any(|l| l.starts_with(&name) && l[name.len()..].starts_with(['{', ' ']));
            assert!(
                exported(&text) || exported(&actor_text),
                "the dashboard queries {name}, which nothing exports"
            );
        }
    }

    // The live dashboard beside /metrics: its JSON, the newest frame, and the page itself in
    // headless Chromium (its script draws the charts from the JSON and keeps refreshing).
    let start = Instant::now();
    loop {
        let history: serde_json::Value =
            serde_json::from_str(&get(&metrics, "/api/history").unwrap()).unwrap();
        let samples = history["samples"].as_array().unwrap();
        if samples.len() >= 3 && samples.last().unwrap()["env_steps"].as_u64().unwrap() > 0 {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(20), "the history holds no training: {history}");
        std::thread::sleep(Duration::from_millis(500));
    }
    let start = Instant::now();
    while get(&metrics, "/frame.png").is_none() {
        assert!(start.elapsed() < Duration::from_secs(30), "the dashboard never rendered a frame");
        std::thread::sleep(Duration::from_millis(500));
    }
    match which("chromium") {
        Ok(chromium) => {
            let dom = || {
                let out = Command::new(&chromium)
                    .args(["--headless=new", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=4000"])
                    .arg("--dump-dom")
                    .arg(format!("http://{metrics}/"))
                    .stderr(Stdio::null())
                    .output()
                    .unwrap();
                String::from_utf8_lossy(&out.stdout).into_owned()
            };
            let counter = |dom: &str| -> u64 {
                let at = dom.find("id=\"env-steps\">").expect("the env-steps counter") + 15;
                dom[at..].split('<').next().unwrap().trim().parse().unwrap()
            };
            let first = dom();
            for series in ["success", "rolling success", "goal", "timeout", "level", "env steps/s", "critic"]
            {
                let tag = format!("data-series=\"{series}\"");
                let at = first.find(&tag).unwrap_or_else(|| panic!("no {series} line in the page:\n{first}"));
                let element = &first[first[..at].rfind('<').unwrap()..at];
                assert!(
                    element.contains("points=\"") && !element.contains("points=\"\""),
                    "empty {series} line"
                );
            }
            assert!(
                first.contains("<td>0 &lt;img src=x onerror=document.title='pwned'&gt;</td>"),
                "no actor row with the name as text:\n{first}"
            );
            assert!(
                !first.contains("<img src=\"x\"") && !first.contains("<title>pwned"),
                "markup ran:\n{first}"
            );
            assert!(first.contains("src=\"frame.png?t="), "no frame image");
            let steps = counter(&first);
            std::thread::sleep(Duration::from_secs(4));
            let later = counter(&dom());
            assert!(steps > 0 && later > steps, "the page's env-step counter went {steps} → {later}");
        }
        Err(()) => {
            assert!(
                std::env::var_os("LEGNAV_REQUIRE_CHROMIUM").is_none(),
                "LEGNAV_REQUIRE_CHROMIUM is set but no `chromium` binary is on PATH"
            );
            eprintln!("no `chromium` on PATH: skipping the browser check of the dashboard (CI installs it)");
        }
    }

    // The learner's TensorBoard scalars (written every 5 s).
    let start = Instant::now();
    while let Some(series) = common::read_tensorboard(&run.join("tensorboard")) {
        let tags = [
            "episode/return_mean",
            "episode/success_rate",
            "episode/outcome/timeout",
            "curriculum/level",
            "curriculum/ghost_probability",
            "loss/critic",
            "train/learning_rate",
            "train/alpha",
            "throughput/env_steps_per_s",
            "throughput/grad_steps_per_s",
        ];
        if tags.iter().all(|t| series[*t].as_array().is_some_and(|a| !a.is_empty())) {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "missing some of {tags:?} in {series}");
        std::thread::sleep(Duration::from_millis(500));
    }
    // `legnav report` on the running service: the curves, and its milestones from the first
    // logged point, each with the gradient steps logged beside it.
    let out =
        legnav().args(["report", run_s]).stdout(Stdio::piped()).stderr(Stdio::piped()).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let first =
        stdout.lines().find(|l| l.starts_with("| first logged |")).unwrap_or_else(|| panic!("{stdout}"));
    let cells: Vec<&str> = first.split('|').map(str::trim).collect();
    assert!(cells[2].parse::<u64>().is_ok() && cells[3].parse::<u64>().is_ok(), "{first}");
    assert!(stdout.starts_with(&std::fs::read_to_string(run.join("learning-curves.md")).unwrap()));

    // A real Prometheus scraping the learner, queried through its HTTP API.
    let Ok(prometheus) = which("prometheus") else {
        assert!(
            std::env::var_os("LEGNAV_REQUIRE_PROMETHEUS").is_none(),
            "LEGNAV_REQUIRE_PROMETHEUS is set but no `prometheus` binary is on PATH"
        );
        eprintln!("no `prometheus` on PATH: skipping the Prometheus half (CI installs it)");
        return;
    };
    let port = free_port();
    let config = dir.path().join("prometheus.yml");
    std::fs::write(
        &config,
        format!(
            "global:\n  scrape_interval: 1s\nscrape_configs:\n  - job_name: legnav\n    static_configs:\n      - targets: ['{metrics}', '127.0.0.1:{actor_port}']\n"
        ),
    )
    .unwrap();
    let server = Command::new(prometheus)
        .arg(format!("--config.file={}", config.display()))
        .arg(format!("--web.listen-address=127.0.0.1:{port}"))
        .arg(format!("--storage.tsdb.path={}", dir.path().join("tsdb").display()))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    procs.0.push(server);
    let api = format!("127.0.0.1:{port}");
    let query = |q: &str| -> Option<serde_json::Value> {
        let body = get(&api, &format!("/api/v1/query?query={}", percent_encode(q)))?;
        let v: serde_json::Value = serde_json::from_str(&body).ok()?;
        let result = v["data"]["result"].as_array()?.clone();
        (!result.is_empty()).then_some(serde_json::Value::Array(result))
    };
    let start = Instant::now();
    loop {
        let level = query("legnav_curriculum_level");
        let unlocked = query("legnav_scenario_unlocked{scenario=\"random\"} == 1");
        let steps = query("sum(legnav_actor_env_steps_total) > 0");
        if let (Some(level), Some(_), Some(_)) = (&level, &unlocked, &steps) {
            assert_eq!(level[0]["metric"]["job"], "legnav", "{level}");
            let v: f64 = level[0]["value"][1].as_str().unwrap().parse().unwrap();
            assert!(v >= 0.0);
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "Prometheus never returned the curriculum gauges: level {level:?}, unlocked {unlocked:?}, steps {steps:?}"
        );
        std::thread::sleep(Duration::from_millis(500));
    }
    // Every dashboard query is valid PromQL for this Prometheus.
    for expr in &exprs {
        let body = get(&api, &format!("/api/v1/query?query={}", percent_encode(expr)))
            .unwrap_or_else(|| panic!("Prometheus refused the dashboard query {expr}"));
        let v: serde_json::Value = serde_json::from_str(&body).unwrap();
        assert_eq!(v["status"], "success", "{expr}: {v}");
    }
    // And the scrape configuration shipped in deploy/ is one it accepts.
    let promtool = which("promtool").expect("Debian's prometheus package ships promtool");
    let checked = Command::new(promtool)
        .args(["check", "config"])
        .arg(common::manifest_dir().join("../deploy/prometheus/prometheus.yml"))
        .output()
        .unwrap();
    assert!(checked.status.success(), "{}", String::from_utf8_lossy(&checked.stdout));
}

/// The `legnav_…` metric names in a PromQL expression (histogram series by their family).
fn metric_names(expr: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = expr;
    while let Some(i) = rest.find("legnav_") {
        let tail = &rest[i..];
        let end = tail.find(|c: char| !(c.is_ascii_alphanumeric() || c == '_')).unwrap_or(tail.len());
        out.push(tail[..end].to_string());
        rest = &tail[end..];
    }
    out
}

fn which(name: &str) -> Result<std::path::PathBuf, ()> {
    std::env::var_os("PATH")
        .and_then(|paths| std::env::split_paths(&paths).map(|p| p.join(name)).find(|p| p.is_file()))
        .ok_or(())
}

/// An actor that cannot reach its learner is alive but not ready.
#[test]
fn an_actor_without_its_learner_is_alive_but_not_ready() {
    let port = free_port();
    let actor = legnav()
        .args(["actor", "--learner", &format!("http://127.0.0.1:{}", free_port()), "--envs", "1"])
        .args(["--connect-timeout", "30", "--metrics-addr", &format!("127.0.0.1:{port}")])
        .spawn()
        .unwrap();
    let _procs = Killed(vec![actor]);
    let addr = format!("127.0.0.1:{port}");
    let start = Instant::now();
    while get(&addr, "/healthz").is_none() {
        assert!(start.elapsed() < Duration::from_secs(20), "no /healthz");
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(get(&addr, "/readyz"), None, "ready without a learner");
}
