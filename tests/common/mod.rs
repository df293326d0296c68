//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Child, Command, Output};

/// Asserts that a command succeeded, showing its stderr if not.
pub fn ok(out: &Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Runs `sight train --data DATA --out CK --config CONFIG EXTRA...` and asserts it succeeded.
pub fn train(
    data: &std::path::Path,
    ck: &std::path::Path,
    config: &std::path::Path,
    extra: &[&str],
) {
    let mut args = vec![
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        ck.to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    ok(&sight(&args));
}

/// A child process (a node under test, a peer) killed and reaped when dropped: a failing
/// assertion or a peer that cannot start must not leave a node running (it would hold the test
/// runner's output pipe open and answer the next run's peers on the same domain).
pub struct Killed(Option<Child>);

/// `sight node` on test domain `domain`, bound to loopback, with `ros_args` after those
/// parameters, run from the crate's root with `RUST_LOG=info` and its stderr piped.
pub fn node_command(domain: impl std::fmt::Display, ros_args: &[&str]) -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_sight"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["node", "--ros-args", "-p"])
        .arg(format!("domain_id:={domain}"))
        .args(["-p", "loopback_only:=true"])
        .args(ros_args)
        .env("RUST_LOG", "info")
        .stderr(std::process::Stdio::piped());
    c
}

impl Killed {
    /// Guards `child`.
    pub fn new(child: Child) -> Killed {
        Killed(Some(child))
    }

    /// The guarded process.
    pub fn child(&mut self) -> &mut Child {
        self.0.as_mut().expect("not finished")
    }

    /// Whether the process is still running.
    pub fn alive(&mut self) -> bool {
        self.child().try_wait().unwrap().is_none()
    }

    /// Kills the process and returns what it wrote to its piped stdout / stderr.
    pub fn finish(mut self) -> Output {
        let mut child = self.0.take().expect("not finished");
        let _ = child.kill();
        child.wait_with_output().expect("reap the child")
    }
}

impl Drop for Killed {
    fn drop(&mut self) {
        if let Some(mut child) = self.0.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// A fresh scratch directory for one test.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sight-it-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs the `sight` binary with `args`.
pub fn sight(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sight"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run sight")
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

/// Runs the peer `script` of tests/peers against the running `node`, then stops the node: the
/// peer's JSON report and the node's stderr. Fails the test, showing both sides, if the peer
/// failed or the node exited while the peer ran.
pub fn peer_against(mut node: Killed, script: &str, args: &[&str]) -> (serde_json::Value, String) {
    let out = Command::new(python())
        .arg(
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("tests/peers")
                .join(script),
        )
        .args(args)
        .output()
        .expect("run the peer");
    let alive = node.alive();
    let node_err = String::from_utf8_lossy(&node.finish().stderr).into_owned();
    assert!(
        out.status.success(),
        "peer {script} failed: {}\nnode: {node_err}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(alive, "the node exited during the test: {node_err}");
    let report = serde_json::from_slice(&out.stdout).expect("the peer's report is JSON");
    (report, node_err)
}

/// Runs a peer script from tests/peers with the test Python, panicking with its stderr on failure.
pub fn run_peer(script: &str, args: &[&str]) -> Output {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/peers")
        .join(script);
    let out = Command::new(python())
        .arg(path)
        .args(args)
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "{script} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A tiny synthetic dataset (24 sequences of 16 frames, 64 px images) in a fresh scratch dir.
pub fn tiny_dataset(name: &str) -> std::path::PathBuf {
    let d = scratch(name);
    let data = d.join("data");
    let out = sight(&[
        "synth",
        "--out",
        data.to_str().unwrap(),
        "--sequences",
        "24",
        "--instances",
        "4",
        "--frames",
        "16",
        "--image-size",
        "64",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    data
}

/// A tiny training config written into `dir`.
pub fn tiny_config(dir: &std::path::Path, epochs: usize) -> std::path::PathBuf {
    let p = dir.join("train.json");
    let cfg = serde_json::json!({"denoiser": {"latent": 32, "layers": 2, "heads": 2, "ff": 64, "time_embed": 32, "text_latent": 16, "text_layers": 1, "max_frames": 16, "cond_drop": 0.1},
        "epochs": epochs, "batch": 8, "text_dim": 8, "image_dim": 8, "crop": {"scale": 0.6, "size": 16}, "val_every": 1, "warmup": 0});
    std::fs::write(&p, cfg.to_string()).unwrap();
    p
}

/// A tiny dataset and a checkpoint trained on it for `epochs`: (data, scratch dir, checkpoint).
pub fn tiny_trained(
    name: &str,
    epochs: usize,
) -> (std::path::PathBuf, std::path::PathBuf, std::path::PathBuf) {
    let data = tiny_dataset(name);
    let dir = data.parent().unwrap().to_path_buf();
    let ck = dir.join("ck");
    train(&data, &ck, &tiny_config(&dir, epochs), &[]);
    (data, dir, ck)
}

/// Builds the peer (incrementally; `.ci/run` did the first build) and returns its binary.
pub fn peer_binary(dir: &str, name: &str) -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let src = root.join("tests/peers").join(dir);
    let build = root.join("target/peers").join(dir);
    let cmake = |args: &[&str]| {
        let out = Command::new("cmake").args(args).output().unwrap_or_else(|e| {
            panic!("cannot run cmake ({e}): run .ci/run once, it installs cmake and the DDS packages")
        });
        assert!(
            out.status.success(),
            "building the {name} peer failed (are the Debian packages of .ci/run installed?):\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    };
    if !build.join("CMakeCache.txt").exists() {
        cmake(&[
            "-S",
            src.to_str().unwrap(),
            "-B",
            build.to_str().unwrap(),
            "-DCMAKE_BUILD_TYPE=Release",
        ]);
    }
    cmake(&["--build", build.to_str().unwrap()]);
    let bin = build.join(format!("sight_peer_{name}"));
    assert!(bin.exists(), "{} was not built", bin.display());
    bin
}
