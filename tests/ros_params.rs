//! What the usual ROS 2 tools see of a running node, checked with compiled DDS peers no one here
//! wrote (Debian's Cyclone DDS C and Fast DDS C++, built from tests/peers/ by `.ci/run`), each
//! speaking its RMW's service mapping as `ros2 param` would: rmw_fastrtps's (correlation in the
//! related sample identity) and rmw_cyclonedds's (a request header in the payload). One node
//! answers both: parameters listed, read, described and set (a set applies from the next
//! request, a read-only one is refused with rclcpp's reason), log records on `/rosout` under
//! rcl's logger name and at the log level, each change on `/parameter_events`, and
//! diagnostic_updater's 1 Hz status on `/diagnostics`, STALE without images. Loopback only, test
//! domain ids 171-179.

mod common;

use common::{Killed, peer_binary};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Starts `sight node` on `domain` (loopback) with the committed default model, logging at
/// `log` into `log_file`.
fn node(domain: u16, log: &str, log_file: &Path, extra: &[&str]) -> Killed {
    let model = root().join("models/default");
    assert!(
        model.join("model.safetensors").exists(),
        "models/default is missing"
    );
    let mut args = vec![
        "node".to_string(),
        "--ros-args".into(),
        "-p".into(),
        format!("domain_id:={domain}"),
        "-p".into(),
        "loopback_only:=true".into(),
        "-p".into(),
        format!("checkpoint:={}", model.display()),
        "-p".into(),
        "steps:=10".into(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    Killed::new(
        Command::new(env!("CARGO_BIN_EXE_sight"))
            .current_dir(root())
            .args(&args)
            .env("RUST_LOG", log)
            .stderr(std::fs::File::create(log_file).unwrap())
            .spawn()
            .unwrap(),
    )
}

/// Runs a peer to completion (each bounds its own waits; this only guards a hung process) and
/// returns its JSON.
fn run_peer(bin: &Path, args: &[&str], node_log: &Path) -> Value {
    let mut child = Command::new(bin)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > Duration::from_secs(120) {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().unwrap();
    let log = std::fs::read_to_string(node_log).unwrap_or_default();
    assert!(
        out.status.success(),
        "{} failed: {}\nnode: {log}",
        bin.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{}: not JSON ({e}): {}",
            bin.display(),
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn names(v: &Value) -> Vec<String> {
    v.as_array()
        .unwrap_or_else(|| panic!("no list: {v}"))
        .iter()
        .map(|n| n.as_str().unwrap().to_string())
        .collect()
}

#[test]
fn parameters_rosout_and_diagnostics_for_fastdds_and_cyclone_clients() {
    let fastdds = peer_binary("fastdds", "fastdds_params");
    let cyclone = peer_binary("cyclone_c", "cyclone_params");
    let interop = peer_binary("cyclone_c", "cyclone");
    let dir = common::scratch("ros-params");
    let log = dir.join("node.log");
    let domain = 171;
    let mut node = node(domain, "info", &log, &[]);
    let d = domain.to_string();

    // rmw_fastrtps's mapping: list, get, set (one dynamic, one invalid value), describe, get,
    // types, atomic sets.
    let f = run_peer(&fastdds, &[&d, "sight_node", "4"], &log);
    let listed = names(&f["list"]);
    for n in [
        "steps",
        "samples",
        "sampler",
        "checkpoint",
        "use_sim_time",
        "output_fps",
    ] {
        assert!(listed.iter().any(|l| l == n), "{n} not listed: {listed:?}");
    }
    assert_eq!(f["get_before"]["steps"]["type"], 2, "integer: {f}");
    assert_eq!(f["get_before"]["steps"]["integer"], 10);
    assert_eq!(f["set"][0]["successful"], true, "{f}");
    assert_eq!(f["set"][1]["successful"], false, "{f}");
    assert!(
        f["set"][1]["reason"]
            .as_str()
            .unwrap()
            .contains("sampler 'euler' is not ddim or ddpm"),
        "{f}"
    );
    assert_eq!(f["describe"][0]["read_only"], false);
    assert_eq!(
        f["describe"][0]["integer_range"],
        serde_json::json!([1, 64, 0])
    );
    assert_eq!(f["get_after"]["steps"]["integer"], 4, "{f}");
    assert_eq!(f["get_after"]["sampler"]["string"], "ddim", "{f}");
    // get_parameter_types: INTEGER, DOUBLE, STRING, BOOL, NOT_SET.
    assert_eq!(f["types"], serde_json::json!([2, 3, 4, 1, 0]), "{f}");
    // set_parameters_atomically: all or nothing.
    assert_eq!(f["atomic_refused"]["successful"], false, "{f}");
    assert_eq!(
        f["atomic_refused"]["reason"],
        "Parameter {steps} doesn't comply with integer range."
    );
    assert_eq!(f["after_refused"]["samples"]["integer"], 1, "{f}");
    assert_eq!(f["after_refused"]["steps"]["integer"], 4, "{f}");
    assert_eq!(f["atomic"]["successful"], true, "{f}");
    assert_eq!(f["after_atomic"]["samples"]["integer"], 2, "{f}");
    assert_eq!(f["after_atomic"]["steps"]["integer"], 5, "{f}");
    assert_eq!(f["atomic_back"]["successful"], true, "{f}");
    assert_eq!(f["foreign_replies"], 0);

    // Long enough without images for the status to be STALE while the next peer reads it.
    std::thread::sleep(Duration::from_secs(5));

    // rmw_cyclonedds's mapping, against the same node: it sees the Fast DDS client's set.
    let c = run_peer(
        &cyclone,
        &[&d, "sight_node", "3", "juggle flaming torches"],
        &log,
    );
    assert_eq!(names(&c["list"]), listed, "both mappings list the same");
    assert_eq!(c["get_before"]["steps"]["integer"], 4, "{c}");
    assert_eq!(c["get_before"]["checkpoint"]["type"], 4);
    assert!(
        c["get_before"]["checkpoint"]["string"]
            .as_str()
            .unwrap()
            .ends_with("models/default")
    );
    assert_eq!(
        c["get_before"]["no_such_parameter"]["type"], 0,
        "an unknown name is NOT_SET"
    );
    let desc = c["describe"].as_array().unwrap();
    assert_eq!(desc[0]["name"], "steps");
    assert_eq!(desc[0]["integer_range"], serde_json::json!([1, 1000, 0]));
    assert_eq!(
        desc[1]["additional_constraints"],
        "ddim or ddpm (all 1000 steps)"
    );
    assert_eq!(desc[2]["read_only"], true, "checkpoint: {c}");
    assert!(!desc[2]["description"].as_str().unwrap().is_empty());
    assert_eq!(c["set"][0]["successful"], true, "{c}");
    assert_eq!(
        c["set"][1],
        serde_json::json!({"successful": false,
            "reason": "parameter 'checkpoint' cannot be set because it is read-only"})
    );
    assert_eq!(c["get_after"]["steps"]["integer"], 3, "{c}");
    assert_eq!(c["foreign_replies"], 0);
    // The successful set, on /parameter_events (the refused one changed nothing).
    assert_eq!(
        c["parameter_events"],
        serde_json::json!([{"node": "/sight_node", "changed": {"steps": {
            "type": 2, "bool": false, "integer": 3, "double": 0, "string": ""}}}]),
        "{c}"
    );

    // /rosout: rcl's logger name, the records stderr got (transient local: the start-up line
    // too), a set logged at INFO and the refused task at WARN.
    let logs = c["rosout"].as_array().unwrap();
    assert!(!logs.is_empty(), "no /rosout record: {c}");
    assert!(logs.iter().all(|l| l["name"] == "sight_node"), "{logs:?}");
    let has = |level: u64, text: &str| {
        logs.iter()
            .any(|l| l["level"] == level && l["msg"].as_str().unwrap().contains(text))
    };
    assert!(has(20, &format!("on domain {domain}")), "{logs:?}");
    assert!(has(20, "parameter steps set to 4"), "{logs:?}");
    assert!(
        has(30, "refused a task: task 'juggle flaming torches'"),
        "{logs:?}"
    );

    // /diagnostics: once a second, diagnostic_updater's naming, STALE without images.
    let diag = c["diagnostics"].as_array().unwrap();
    assert!(diag.len() >= 3, "{diag:?}");
    for s in diag {
        assert_eq!(s["name"], "sight_node: pipeline");
        assert_eq!(s["hardware_id"], "sight");
        assert_eq!(s["level"], 3, "no image arrived: STALE: {s}");
        assert!(s["message"].as_str().unwrap().contains("no image"), "{s}");
    }
    let t: Vec<f64> = diag
        .iter()
        .map(|s| s["arrival"].as_f64().unwrap())
        .collect();
    for w in t.windows(2) {
        assert!((0.5..1.5).contains(&(w[1] - w[0])), "periods {t:?}");
    }

    // The set applies from the next request: an answer to an independent peer says 3 steps.
    let a = run_peer(&interop, &[&d, "1"], &log);
    let info = &a["requests"][0]["trajectories"]["summary"]["info"];
    assert_eq!(info["steps"], 3, "{a}");
    assert!(
        a["periodic_diagnostics"].as_u64().unwrap() >= 1,
        "the 1 Hz status kept coming while answering: {a}"
    );
    assert_eq!(a["unexpected"], 0, "{a}");
    assert!(node.alive(), "the node exited");
}

#[test]
fn rosout_honours_the_log_level_and_names_a_namespaced_node_as_rcl_does() {
    let cyclone = peer_binary("cyclone_c", "cyclone_params");
    let dir = common::scratch("ros-params-level");
    let log = dir.join("node.log");
    let domain = 172;
    // launch_ros's name and namespace; `--log-level warn` (not RUST_LOG) for both outputs.
    let mut node = node(
        domain,
        "info",
        &log,
        &[
            "-r",
            "__ns:=/arm1",
            "-r",
            "__node:=anticipator",
            "--log-level",
            "warn",
        ],
    );
    let c = run_peer(
        &cyclone,
        &[
            &domain.to_string(),
            "arm1/anticipator",
            "5",
            "juggle flaming torches",
            "/arm1/sight/task",
        ],
        &log,
    );
    // The services live under the node's name.
    assert_eq!(c["get_after"]["steps"]["integer"], 5, "{c}");
    assert_eq!(c["parameter_events"][0]["node"], "/arm1/anticipator", "{c}");
    let logs = c["rosout"].as_array().unwrap();
    assert!(
        logs.iter().any(|l| l["level"] == 30),
        "the refused task's warning: {logs:?}"
    );
    assert!(
        logs.iter()
            .all(|l| l["level"].as_u64().unwrap() >= 30 && l["name"] == "arm1.anticipator"),
        "--log-level warn: no INFO record on /rosout, all from arm1.anticipator: {logs:?}"
    );
    let diag = c["diagnostics"].as_array().unwrap();
    assert!(
        diag.iter().all(|s| s["name"] == "anticipator: pipeline"),
        "diagnostic_updater names a status by the node's name: {diag:?}"
    );
    assert!(node.alive(), "the node exited");
}

#[test]
fn disable_rosout_logs_publishes_no_record() {
    let cyclone = peer_binary("cyclone_c", "cyclone_params");
    let dir = common::scratch("ros-params-off");
    let log = dir.join("node.log");
    let domain = 173;
    let mut node = node(domain, "info", &log, &["--disable-rosout-logs"]);
    let c = run_peer(
        &cyclone,
        &[
            &domain.to_string(),
            "sight_node",
            "5",
            "juggle flaming torches",
        ],
        &log,
    );
    assert_eq!(c["get_after"]["steps"]["integer"], 5, "{c}");
    assert_eq!(c["rosout"], serde_json::json!([]), "{c}");
    assert!(
        std::fs::read_to_string(&log)
            .unwrap()
            .contains("refused a task"),
        "stderr still logs"
    );
    assert!(node.alive(), "the node exited");
}
