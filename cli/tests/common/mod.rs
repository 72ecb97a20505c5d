//! Helpers shared by the CLI's integration tests.
#![allow(dead_code, clippy::unwrap_used)]

use std::path::Path;
use std::process::Command;

use serde_json::Value;

/// Every scalar series of a TensorBoard log directory, read back by the `tensorboard` Python
/// package (`LEGNAV_PYTHON`, default `python3`); None when the package is missing, unless
/// `LEGNAV_REQUIRE_TENSORBOARD` is set (CI sets it).
pub fn read_tensorboard(dir: &Path) -> Option<Value> {
    let python = std::env::var("LEGNAV_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/read_tensorboard.py");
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
