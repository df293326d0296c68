//! Bounded fuzz test of the running node over DDS on loopback (issue 17): thousands of hostile
//! messages of every input type it subscribes to, typed (invalid encodings, sizes and steps,
//! forged JPEG/PNG headers, garbage, huge and control-character tasks, NaN / huge / other-frame
//! hints) and as random CDR under the same type names; valid images interleaved with the flood
//! must keep being answered, a valid request afterwards must be answered correctly, the node's
//! peak RSS must stay bounded and its log must hold no panic and no unescaped peer text.

mod common;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Hostile messages of each input type per phase (the issue asks for at least 2,000).
const PER_TYPE: usize = 2000;
/// Peak resident memory the node may reach, bytes.
const MAX_HWM: u64 = 1 << 30;

fn peak_rss(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: u64 = s
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap();
    kb * 1024
}

/// A node under test, killed when dropped ([`common::Killed`]), with `extra` ROS arguments.
fn start_node(domain: u32, log: &Path, extra: &[&str]) -> common::Killed {
    let model = root().join("models/default");
    let mut args = vec!["-p".to_string(), format!("checkpoint:={}", model.display())];
    args.extend(extra.iter().map(|a| a.to_string()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    common::node_command(domain, &args)
        .stderr(std::fs::File::create(log).unwrap())
        .stdout(Stdio::null())
        .spawn()
        .map(common::Killed::new)
        .unwrap()
}

fn peer(mode: &str, domain: u32, n: usize, dir: &Path) -> serde_json::Value {
    let out = Command::new(common::python())
        .arg(root().join("tests/peers/hostile_peer.py"))
        .args([
            mode,
            &domain.to_string(),
            &n.to_string(),
            dir.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "hostile_peer {mode} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "hostile_peer {mode} printed no JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn write_images(dir: &Path) {
    let img = image::RgbImage::from_fn(96, 96, |x, y| {
        image::Rgb([(x * 2) as u8, (y * 2) as u8, 128])
    });
    let d = image::DynamicImage::ImageRgb8(img);
    d.save(dir.join("valid.jpg")).unwrap();
    d.save(dir.join("valid.png")).unwrap();
}

/// The final valid request was answered as a valid one must be: its task, the camera frame of the
/// image and wrist pose, anchored at the wrist pose, every value finite.
fn assert_final_answer(v: &serde_json::Value, phase: &str) {
    let f = &v["final"];
    assert!(
        f.is_object(),
        "{phase}: the valid request got no answer: {v}"
    );
    assert_eq!(f["task"], "pour kettle", "{phase}: {v}");
    assert_eq!(f["frame_id"], "camera_color_optical_frame", "{phase}: {v}");
    assert_eq!(f["anchor"], "camera", "{phase}: {v}");
    assert_eq!(f["finite"], true, "{phase}: {v}");
    let w: Vec<f64> = f["first_wrist"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    for (a, b) in w.iter().zip([0.05, 0.02, 0.45]) {
        assert!(
            (a - b).abs() < 1e-6,
            "{phase}: first wrist {w:?} is not the hint"
        );
    }
}

#[test]
fn node_survives_hostile_peers() {
    // Test domain ids 130-149 belong to this test file; loopback only.
    let domain = 131;
    let dir = common::scratch("fuzz-node");
    write_images(&dir);
    let log = dir.join("node.log");
    let mut node = start_node(domain, &log, &[]);
    let pid = node.child().id();
    // One transport per node, as image_transport subscribers: a second node takes the
    // compressed images (its answers and diagnostics on topics of its own), so the flood covers
    // both decoders.
    let log_c = dir.join("node_compressed.log");
    let mut node_c = start_node(
        domain,
        &log_c,
        &[
            "-r",
            "__node:=sight_compressed",
            "-p",
            "image_transport:=compressed",
            "-p",
            "trajectories_topic:=sight_compressed/trajectories",
            "-p",
            "markers_topic:=sight_compressed/markers",
            "-p",
            "joint_trajectory_topic:=sight_compressed/joint_trajectory",
            "-p",
            "paths_topic:=sight_compressed/paths",
            "-p",
            "diagnostics_topic:=/diagnostics_compressed",
        ],
    );

    let typed = peer("typed", domain, PER_TYPE, &dir);
    eprintln!("typed phase: {typed}");
    let hwm_typed = peak_rss(pid);
    let raw = peer("raw", domain, PER_TYPE, &dir);
    eprintln!("raw phase: {raw}");
    let check = peer("check", domain, 0, &dir);
    eprintln!("check: {check}");
    let hwm = peak_rss(pid);
    let hwm_c = peak_rss(node_c.child().id());
    let alive = node.alive();
    let alive_c = node_c.alive();
    drop(node);
    drop(node_c);
    let mut text = String::new();
    std::fs::File::open(&log)
        .unwrap()
        .read_to_string(&mut text)
        .unwrap();
    let mut text_c = String::new();
    std::fs::File::open(&log_c)
        .unwrap()
        .read_to_string(&mut text_c)
        .unwrap();
    eprintln!(
        "node peak RSS: {:.0} MB after the typed phase, {:.0} MB at the end; log {} lines",
        hwm_typed as f64 / 1e6,
        hwm as f64 / 1e6,
        text.lines().count()
    );

    assert!(alive, "the node died: {}", tail(&text));
    assert!(
        alive_c,
        "the compressed-transport node died: {}",
        tail(&text_c)
    );
    for k in ["image", "compressed", "task", "detections", "wrist"] {
        assert!(
            typed["sent"][k].as_u64().unwrap() >= PER_TYPE as u64,
            "{typed}"
        );
        assert!(raw["sent"][k].as_u64().unwrap() >= PER_TYPE as u64, "{raw}");
    }
    assert_final_answer(&typed, "after the typed flood");
    assert_final_answer(&check, "after the random-CDR flood");
    // The node keeps answering during the flood (before the fix: no answer during it nor for 30 s
    // after it). Valid images share the newest-image mailbox with the hostile images that decode
    // (a 1 x 1 image, a corrupted scan), which outnumber them 10 to 1, so how many of the answers
    // go to valid ones depends on timing: printed, not asserted; forged headers never displace a
    // valid image: they are refused from the header before
    // they reach the mailbox (the reader thread in src/ros/node.rs).
    let during = typed["answers_during_flood_any_image"].as_u64().unwrap();
    eprintln!(
        "answers during the flood: {during}, of which to valid images: {}",
        typed["answers_during_flood"]
    );
    assert!(during >= 2, "{during} answers during the flood: {typed}");
    // Every kind of refusal is counted in the diagnostics.
    let d = &check["diagnostics"];
    let n = |k: &str| d[k].as_u64().unwrap_or_else(|| panic!("no {k} in {d}"));
    let dc = &check["diagnostics_compressed"];
    let nc = |k: &str| dc[k].as_u64().unwrap_or_else(|| panic!("no {k} in {dc}"));
    // Each node refuses the images of its own transport; together, as many as one node did when
    // it read both.
    assert!(
        n("rejected_images") + nc("rejected_images") >= PER_TYPE as u64,
        "{d} {dc}"
    );
    assert!(nc("rejected_images") > 0, "{dc}");
    assert!(
        nc("answered") > 0,
        "no valid compressed image answered: {dc}"
    );
    assert_eq!(nc("implausible_answers"), 0, "{dc}");
    assert!(
        !text_c.contains("panicked"),
        "a panic in the compressed-transport node's log: {}",
        tail(&text_c)
    );
    // Over-long and empty tasks are a quarter of the typed ones at least (the rest are odd but valid).
    assert!(n("rejected_tasks") >= PER_TYPE as u64 / 4, "{d}");
    assert!(n("rejected_hints") >= PER_TYPE as u64 / 2, "{d}");
    assert!(
        n("rejected_messages") + nc("rejected_messages") >= 3 * PER_TYPE as u64,
        "{d} {dc}"
    );
    assert_eq!(n("implausible_answers"), 0, "{d}");
    assert!(hwm < MAX_HWM, "peak RSS {hwm} bytes");
    assert!(
        hwm_c < MAX_HWM,
        "peak RSS {hwm_c} bytes (compressed-transport node)"
    );
    assert!(
        !text.contains("panicked"),
        "a panic in the node's log: {}",
        tail(&text)
    );
    // Peer text never starts a log line of its own nor carries raw control characters.
    assert!(
        !text
            .lines()
            .any(|l| l.trim_start().starts_with("FORGED-LINE")),
        "a forged log line: {}",
        tail(&text)
    );
    assert!(
        text.contains("FORGED-LINE"),
        "the hostile tasks were not logged at all"
    );
    assert!(
        !text.contains("\x1b[2J"),
        "a terminal control sequence from a peer in the log"
    );
    assert!(
        !text
            .bytes()
            .any(|b| b < 0x20 && b != b'\n' && b != b'\t' && b != 0x1b),
        "a control character in the log"
    );
    assert!(
        text.lines().all(|l| l.len() < 4096),
        "a log line over 4 KB (a task echoed in full?)"
    );
}

fn tail(s: &str) -> String {
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(30)..].join("\n")
}
