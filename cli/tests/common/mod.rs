//! Helpers shared by the CLI's integration tests.
#![allow(dead_code, clippy::unwrap_used)]

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// The `cli/` directory, as the running test sees it. Read at run time: `env!` would bake in the
/// checkout that compiled the test, and CI shares one target directory between checkouts.
pub fn manifest_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
}

/// Every scalar series of a TensorBoard log directory, read back by the `tensorboard` Python
/// package (`LEGNAV_PYTHON`, default `python3`); None when the package is missing, unless
/// `LEGNAV_REQUIRE_TENSORBOARD` is set (CI sets it).
pub fn read_tensorboard(dir: &Path) -> Option<Value> {
    let python = std::env::var("LEGNAV_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = manifest_dir().join("tests/read_tensorboard.py");
    let out = Command::new(&python).arg(script).arg(dir).output();
    match out {
        Ok(o) if o.status.success() => Some(serde_json::from_slice(&o.stdout).unwrap()),
        other => {
            assert!(
                std::env::var_os("LEGNAV_REQUIRE_TENSORBOARD").is_none(),
                "LEGNAV_REQUIRE_TENSORBOARD is set but {python} could not read the event files: {other:?}"
            );
            eprintln!("no usable `tensorboard` Python package: skipping the event-file check");
            None
        }
    }
}

/// The `legnav` binary with quiet standard streams, for long-running service processes.
pub fn quiet_legnav() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_legnav"));
    c.env("RUST_LOG", "info").stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::null());
    c
}

/// Child processes killed when the test ends, however it ends.
pub struct Killed(pub Vec<Child>);

impl Drop for Killed {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The trimmed contents of `path` once it exists (a process writes its address there).
pub fn wait_file(path: &Path, secs: u64) -> String {
    let start = Instant::now();
    loop {
        if let Ok(a) = std::fs::read_to_string(path) {
            return a.trim().to_string();
        }
        assert!(start.elapsed() < Duration::from_secs(secs), "{} never appeared", path.display());
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// `GET path` over HTTP/1.0; the body, or None if the server is not answering yet.
pub fn http_get(addr: &str, path: &str) -> Option<String> {
    let mut s = std::net::TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").ok()?;
    let mut bytes = Vec::new();
    s.read_to_end(&mut bytes).ok()?;
    // Bodies that are not text (the PNG frame) come back lossily; only the status matters then.
    let text = String::from_utf8_lossy(&bytes);
    let (head, body) = text.split_once("\r\n\r\n")?;
    head.lines().next().is_some_and(|l| l.contains(" 200 ")).then(|| body.to_string())
}

/// A policy file's tensors by name, as stored (for bit-for-bit comparisons of policies whose
/// headers differ).
pub fn policy_tensors(path: &Path) -> Vec<(String, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut all: Vec<(String, Vec<u8>)> =
        file.tensors().into_iter().map(|(name, view)| (name, view.data().to_vec())).collect();
    all.sort();
    all
}

/// The shipped CALF-SAC policy file.
pub fn shipped_calf_sac() -> PathBuf {
    manifest_dir().join("../models/calf-sac.safetensors")
}

/// The simulator profile the shipped CALF-SAC file names in its header.
pub fn shipped_calf_sac_profile() -> String {
    let (header, _) =
        legnav_policy::policy_file::load_policy_file(&shipped_calf_sac()).expect("the shipped file");
    header.profile.expect("the shipped file names its profile")
}

/// `preset` (TOML of a `profile = "paper"` preset) on the simulator profile the shipped
/// CALF-SAC file names in its header, so that a warm start from it is accepted.
pub fn on_the_shipped_profile(preset: &str) -> String {
    let profile = shipped_calf_sac_profile();
    assert!(preset.contains("profile = \"paper\"\n"), "not a paper preset:\n{preset}");
    preset.replace("profile = \"paper\"\n", &format!("profile = \"{profile}\"\n"))
}
