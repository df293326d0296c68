//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};

/// A fresh scratch directory for one test.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sight-it-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs the `sight` binary with `args`.
pub fn sight(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sight")).args(args).env("RUST_LOG", "warn").output().expect("run sight")
}

/// The Python interpreter with the test peers installed: $SIGHT_PYTHON, else the repo's .venv.
/// Panics with set-up instructions when neither exists: these tests must not silently skip.
pub fn python() -> PathBuf {
    if let Ok(p) = std::env::var("SIGHT_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    assert!(
        venv.exists(),
        "no Python test peers: run .ci/run once (it creates .venv from tests/peers/requirements.txt) or set SIGHT_PYTHON"
    );
    venv
}

/// Runs a peer script from tests/peers with the test Python, panicking with its stderr on failure.
pub fn run_peer(script: &str, args: &[&str]) -> Output {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/peers").join(script);
    let out = Command::new(python()).arg(path).args(args).output().expect("run python");
    assert!(out.status.success(), "{script} failed: {}", String::from_utf8_lossy(&out.stderr));
    out
}
