//! The node against compiled DDS peers no one here wrote: Eclipse Cyclone DDS (C) and eProsima
//! Fast DDS (C++), both from Debian's packages, with types generated from tests/peers/idl/ (the
//! ROS 2 mapping of msg/ and the standard types). For K = 1 and K = 4 samples at F = 196 frames,
//! each peer sends a task and 256 x 256 images; every answer's trajectories, markers and
//! diagnostics must arrive, complete and finite. The marker latency after each answer is printed
//! (not asserted: timings here are noisy), for the README.
//!
//! The peers are CMake projects under tests/peers/; `.ci/run` installs their packages and builds
//! them, and each test here runs the same (incremental) build first. `SIGHT_NODE_BIN` runs the
//! node from another `sight` binary (for example a build before a DDS fix) instead of this one.

mod common;

use common::{peer_binary, scratch, sight};
use serde_json::Value;
use sight::ros::types::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};
use std::time::{Duration as StdDuration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Frames per answer: the paper's F.
const FRAMES: u64 = 196;
/// Requests per (peer, K): enough for a p95 over both K of a peer.
const REQUESTS: usize = 6;

/// A checkpoint trained at F = 196 and its retrieval database, made once for every test here.
struct Fixture {
    ck: PathBuf,
    db: PathBuf,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = scratch("interop");
        let data = dir.join("data");
        let run = |args: &[&str]| {
            let out = sight(args);
            assert!(
                out.status.success(),
                "sight {}: {}",
                args[0],
                String::from_utf8_lossy(&out.stderr)
            );
        };
        run(&[
            "synth",
            "--out",
            data.to_str().unwrap(),
            "--sequences",
            "16",
            "--instances",
            "4",
            "--frames",
            "196",
            "--image-size",
            "256",
        ]);
        // The tiny test network, at 196 frames.
        let cfg = common::tiny_config(&dir, 1);
        let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&cfg).unwrap()).unwrap();
        v["denoiser"]["max_frames"] = FRAMES.into();
        std::fs::write(&cfg, v.to_string()).unwrap();
        let ck = dir.join("ck");
        common::train(&data, &ck, &cfg, &[]);
        let db = dir.join("db");
        run(&[
            "db",
            "build",
            "--data",
            data.to_str().unwrap(),
            "--checkpoint",
            ck.to_str().unwrap(),
            "--out",
            db.to_str().unwrap(),
            "--grid-cell",
            "0.01",
        ]);
        Fixture { ck, db }
    })
}

/// One node run against one peer: the peer's JSON and how many answers the node logged.
struct Run {
    peer: Value,
    answered: usize,
}

/// Node runs take the CPU; one at a time keeps the latencies of different runs comparable.
static SERIAL: Mutex<()> = Mutex::new(());

fn run(peer: &Path, domain: u16, samples: u32) -> Result<Run, String> {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let fx = fixture();
    let logs = scratch(&format!("interop-{domain}"));
    let log_path = logs.join("node.log");
    let log = std::fs::File::create(&log_path).unwrap();
    let bin = std::env::var_os("SIGHT_NODE_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_sight")));
    let node = Command::new(bin)
        .args([
            "node",
            "--ros-args",
            "-p",
            &format!("domain_id:={domain}"),
            "-p",
            "loopback_only:=true",
            "-p",
            &format!("samples:={samples}"),
            "-p",
            &format!("checkpoint:={}", fx.ck.display()),
            "-p",
            &format!("database:={}", fx.db.display()),
            // Penetration guidance changes the numbers, not the messages, and costs 10x the
            // CPU of the rest of an answer at F = 196: off, so the test stays within its budget.
            // Retrieval (the mesh the markers show) stays on.
            "-p",
            "guidance:=false",
        ])
        .env("RUST_LOG", "warn,sight=info")
        .stderr(log)
        .spawn()
        .unwrap();
    let mut node = common::Killed::new(node);
    // Files, not pipes: a peer logging every malformed datagram would fill a pipe and block.
    let (peer_out, peer_err) = (logs.join("peer.json"), logs.join("peer.log"));
    let mut child = Command::new(peer)
        .args([domain.to_string(), REQUESTS.to_string()])
        .stdout(std::fs::File::create(&peer_out).unwrap())
        .stderr(std::fs::File::create(&peer_err).unwrap())
        .spawn()
        .unwrap();
    // The peer bounds every wait itself; this only guards against a hung process.
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() && t0.elapsed() < StdDuration::from_secs(600) {
        std::thread::sleep(StdDuration::from_millis(100));
    }
    let _ = child.kill();
    let status = child.wait().unwrap();
    let stdout = std::fs::read(&peer_out).unwrap_or_default();
    let stderr = std::fs::read_to_string(&peer_err).unwrap_or_default();
    let alive = node.alive();
    drop(node);
    let node_log = std::fs::read_to_string(&log_path).unwrap_or_default();
    // The last lines of a log, each cut short: enough to see why, not the whole flood.
    let tail = |s: &str| {
        let lines: Vec<String> = s.lines().map(|l| l.chars().take(300).collect()).collect();
        lines[lines.len().saturating_sub(8)..].join("\n")
    };
    if !alive {
        return Err(format!(
            "the node exited during the run:\n{}",
            tail(&node_log)
        ));
    }
    if !stderr.is_empty() {
        // What the peer's DDS stack complained about (Cyclone names each malformed submessage).
        eprintln!(
            "peer on domain {domain}: {} lines on stderr ({}), the first: {}",
            stderr.lines().count(),
            peer_err.display(),
            stderr
                .lines()
                .next()
                .unwrap_or("")
                .chars()
                .take(300)
                .collect::<String>()
        );
    }
    if !status.success() {
        return Err(format!(
            "the peer failed ({status}): {}\nnode log:\n{}",
            tail(&stderr),
            tail(&node_log)
        ));
    }
    let peer: Value = serde_json::from_slice(&stdout).map_err(|e| {
        format!(
            "the peer's output is not JSON ({e}): {}",
            String::from_utf8_lossy(&stdout)
        )
    })?;
    let answered = node_log.matches("answered '").count();
    Ok(Run { peer, answered })
}

/// What is wrong with one run, one line per problem (empty: all good), and per request the arrival
/// of its markers in ms after its trajectories were published (the node's source timestamp; same
/// clock, same machine), after the markers themselves were, and the trajectories' own delivery time.
fn check(r: &Run, samples: u64) -> (Vec<String>, Vec<(f64, f64, f64)>) {
    let mut bad = Vec::new();
    let mut lat = Vec::new();
    let reqs = r.peer["requests"].as_array().cloned().unwrap_or_default();
    if reqs.len() != REQUESTS {
        bad.push(format!("{} requests reported, not {REQUESTS}", reqs.len()));
    }
    let total = |k: &str| -> usize {
        reqs.iter()
            .map(|q| q[k]["count"].as_u64().unwrap_or(0) as usize)
            .sum()
    };
    for k in ["trajectories", "markers", "diagnostics"] {
        let got = total(k);
        if got != r.answered || r.answered < REQUESTS {
            bad.push(format!(
                "{k}: {got} received of {} the node published ({REQUESTS} images sent)",
                r.answered
            ));
        }
    }
    if r.peer["unexpected"].as_u64() != Some(0) {
        bad.push(format!(
            "{} messages with unknown stamps",
            r.peer["unexpected"]
        ));
    }
    for q in &reqs {
        let stamp = &q["stamp"];
        let (t, m, d) = (&q["trajectories"], &q["markers"], &q["diagnostics"]);
        for (k, v) in [("trajectories", t), ("markers", m), ("diagnostics", d)] {
            if v.is_null() {
                bad.push(format!("request {stamp}: no {k}"));
            }
        }
        if !t.is_null() {
            let s = &t["summary"];
            let want = |what: &str, ok: bool| {
                if !ok {
                    Some(format!("request {stamp}: trajectories {what}: {s}"))
                } else {
                    None
                }
            };
            let samples_v = s["samples"].as_array().cloned().unwrap_or_default();
            let counts_ok = samples_v.iter().all(|x| {
                let h = &x["hands"][0];
                x["hands"].as_array().map(|a| a.len()) == Some(1)
                    && h["side"] == "right"
                    && h["wrist"].as_u64() == Some(FRAMES)
                    && h["joint_rotations"].as_u64() == Some(15 * FRAMES)
                    && h["joints"].as_u64() == Some(21 * FRAMES)
                    && h["betas"].as_u64() == Some(10)
                    && x["base"].as_u64() == Some(FRAMES)
                    && matches!(x["moving"].as_u64(), Some(0) | Some(FRAMES))
                    && !x["mesh_id"].as_str().unwrap_or("").is_empty()
                    && x["mesh_uri"].as_str().unwrap_or("").starts_with("file://")
            });
            bad.extend(
                [
                    want("stamp is not the image's", &s["stamp"] == stamp),
                    want("task", s["task"] == "pour kettle"),
                    want("frame", s["frame_id"] == "sight_wrist_origin"),
                    want("frames", s["frames"].as_u64() == Some(FRAMES)),
                    want(
                        "frame period",
                        s["frame_period_ns"].as_u64().is_some_and(|p| p > 0),
                    ),
                    want("sample count", samples_v.len() as u64 == samples),
                    want("array counts", counts_ok),
                    want("non-finite values", s["finite"] == true),
                    want(
                        "quaternions not unit",
                        s["max_quat_norm_error"].as_f64().is_some_and(|e| e < 1e-4),
                    ),
                    want(
                        "info",
                        s["info"]["sampler"] == "ddim" && s["info"]["guidance"] == "none",
                    ),
                    want(
                        "matched task",
                        s["info"]["matched_task"] == "pour kettle"
                            && s["info"]["task_score"].as_f64() == Some(1.0),
                    ),
                ]
                .into_iter()
                .flatten(),
            );
        }
        if !m.is_null() {
            let s = &m["summary"];
            let n = s["markers"].as_u64().unwrap_or(0);
            if !(s["same_stamp"] == true
                && &s["stamp"] == stamp
                && s["finite"] == true
                && n >= 2
                && s["first_action"] == 3)
            {
                bad.push(format!(
                    "request {stamp}: markers (stamp, DELETEALL first, finite): {s}"
                ));
            }
        }
        if !d.is_null() {
            let s = &d["summary"];
            let st = &s["status"][0];
            if !(&s["stamp"] == stamp && st["level"] == 0 && st["message"] == "answered") {
                bad.push(format!("request {stamp}: diagnostics: {s}"));
            }
        }
        if !(t.is_null() || m.is_null()) {
            let ts = t["source"].as_f64().unwrap_or(-1.0);
            let base = if ts > 0.0 {
                ts
            } else {
                t["arrival"].as_f64().unwrap_or(0.0)
            };
            let arrival = m["arrival"].as_f64().unwrap_or(0.0);
            let own = m["source"].as_f64().filter(|s| *s > 0.0).unwrap_or(base);
            let traj = (t["arrival"].as_f64().unwrap_or(0.0) - base) * 1e3;
            lat.push(((arrival - base) * 1e3, (arrival - own) * 1e3, traj));
        }
    }
    (bad, lat)
}

fn percentile(v: &[f64], p: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((p * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1]
}

/// Runs K = 1 and K = 4 against one peer, prints the figures, and fails with every problem found.
fn interop(dir: &str, name: &str, domains: [u16; 2]) {
    let peer = peer_binary(dir, name);
    let mut problems = Vec::new();
    let mut all = Vec::new();
    for (domain, k) in domains.into_iter().zip([1u32, 4]) {
        match run(&peer, domain, k) {
            Err(e) => problems.push(format!("K = {k}: {e}")),
            Ok(r) => {
                let (bad, lat) = check(&r, k as u64);
                let reqs = r.peer["requests"].as_array().cloned().unwrap_or_default();
                let bytes: Vec<String> = reqs
                    .iter()
                    .filter_map(|q| q["markers"]["summary"]["bytes"].as_u64())
                    .map(|b| b.to_string())
                    .collect();
                let count = |k2: &str| reqs.iter().filter(|q| !q[k2].is_null()).count();
                eprintln!(
                    "{name} K={k} F={FRAMES}: node answered {}; received trajectories {}/{REQUESTS}, markers {}/{REQUESTS}, diagnostics {}/{REQUESTS}; marker bytes [{}]",
                    r.answered,
                    count("trajectories"),
                    count("markers"),
                    count("diagnostics"),
                    bytes.join(", ")
                );
                if !lat.is_empty() {
                    let after: Vec<f64> = lat.iter().map(|l| l.0).collect();
                    let own: Vec<f64> = lat.iter().map(|l| l.1).collect();
                    let traj: Vec<f64> = lat.iter().map(|l| l.2).collect();
                    let tenth = |v: &[f64]| {
                        v.iter()
                            .map(|x| (x * 10.0).round() / 10.0)
                            .collect::<Vec<_>>()
                    };
                    eprintln!(
                        "{name} K={k}: markers after their answer's publication (ms): p50 {:.1}, p95 {:.1}, max {:.1} over {}: {:?}; after their own publication: {:?}; trajectories after theirs: {:?}",
                        percentile(&after, 0.5),
                        percentile(&after, 0.95),
                        percentile(&after, 1.0),
                        after.len(),
                        tenth(&after),
                        tenth(&own),
                        tenth(&traj),
                    );
                }
                all.extend(lat.iter().map(|l| l.0));
                problems.extend(bad.into_iter().map(|b| format!("K = {k}: {b}")));
            }
        }
    }
    if !all.is_empty() {
        eprintln!(
            "{name}: marker latency p95 {:.1} ms over {} requests (K = 1 and 4)",
            percentile(&all, 0.95),
            all.len()
        );
    }
    assert!(problems.is_empty(), "{name}:\n{}", problems.join("\n"));
}

#[test]
fn cyclone_dds_c_receives_every_answer() {
    interop("cyclone_c", "cyclone", [111, 112]);
}

#[test]
fn fast_dds_cpp_receives_every_answer() {
    interop("fastdds", "fastdds", [113, 114]);
}

/// The IDL the peers are built from declares every member of the Rust types, in order, with the
/// ROS 2 DDS mapping's names (`pkg::msg::dds_::Name_`, members with a trailing underscore) and
/// types (float64 as double, uint8 as octet, T[] as sequence<T>, ...).
#[test]
fn peer_idl_matches_the_rust_types() {
    /// The IDL type ROS 2 maps a .msg type of package `pkg` to.
    fn idl_type(pkg: &str, ros: &str) -> String {
        if let Some(inner) = ros.strip_suffix("[]") {
            return format!("sequence<{}>", idl_type(pkg, inner));
        }
        let prim = match ros {
            "bool" => "boolean",
            "uint8" | "byte" => "octet",
            "int32" => "long",
            "uint32" => "unsigned long",
            "uint64" => "unsigned long long",
            "float32" => "float",
            "float64" => "double",
            "string" => "string",
            _ => "",
        };
        if !prim.is_empty() {
            return prim.to_string();
        }
        // A message: fully qualified, or its bare name inside its own package's module.
        let (p, n) = ros.split_once('/').unwrap_or((pkg, ros));
        if p == pkg {
            format!("{n}_")
        } else {
            format!("{p}::msg::dds_::{n}_")
        }
    }
    fn fields<T: RosMessage>() -> (&'static str, Vec<String>) {
        let pkg = T::NAME.split('/').next().unwrap();
        let f = T::fields().into_iter();
        (
            T::NAME,
            f.map(|(n, t)| format!("{} {n}_", idl_type(pkg, &t)))
                .collect(),
        )
    }
    let mut idl = String::new();
    for e in std::fs::read_dir(root().join("tests/peers/idl")).unwrap() {
        idl.push_str(&std::fs::read_to_string(e.unwrap().path()).unwrap());
    }
    // Comments out, then "struct Name_ { TYPE member_; ... };" per type.
    let idl: String = idl
        .lines()
        .map(|l| l.split("//").next().unwrap())
        .collect::<Vec<_>>()
        .join("\n");
    let members = |name: &str| -> Option<Vec<String>> {
        let start = idl.find(&format!("struct {name} {{"))?;
        let body = &idl[start..];
        let body = &body[body.find('{')? + 1..body.find('}')?];
        Some(
            body.split(';')
                .map(|m| m.split_whitespace().collect::<Vec<_>>().join(" "))
                .filter(|m| !m.is_empty())
                .collect(),
        )
    };
    for (full, want) in [
        fields::<Time>(),
        fields::<Duration>(),
        fields::<Header>(),
        fields::<StringMsg>(),
        fields::<ColorRgba>(),
        fields::<Point>(),
        fields::<Vector3>(),
        fields::<Quaternion>(),
        fields::<Pose>(),
        fields::<PoseStamped>(),
        fields::<Image>(),
        fields::<CompressedImage>(),
        fields::<UvCoordinate>(),
        fields::<MeshFile>(),
        fields::<Marker>(),
        fields::<MarkerArray>(),
        fields::<KeyValue>(),
        fields::<DiagnosticStatus>(),
        fields::<DiagnosticArray>(),
        fields::<HandTrajectory>(),
        fields::<ObjectTrajectory>(),
        fields::<HoiSample>(),
        fields::<InferenceInfo>(),
        fields::<HoiTrajectories>(),
    ] {
        let (pkg, name) = (
            full.split('/').next().unwrap(),
            full.rsplit('/').next().unwrap(),
        );
        assert!(
            idl.contains(&format!("module {pkg} {{ module msg {{ module dds_ {{")),
            "no module {pkg}::msg::dds_ in tests/peers/idl"
        );
        let got = members(&format!("{name}_"))
            .unwrap_or_else(|| panic!("no struct {name}_ in tests/peers/idl"));
        assert_eq!(got, want, "members of {full} in tests/peers/idl");
    }
}
