//! Hostile and damaged files (issue 17): each bad file ends in a named error or a bounded,
//! reported recovery, and nothing partial is left behind.

mod common;
use common::*;
use std::path::{Path, PathBuf};
use std::process::Command;

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

fn stdout(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stdout).to_string()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Every file under `dir`, relative, sorted.
fn files_under(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if e.file_type().unwrap().is_dir() {
                todo.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().display().to_string());
            }
        }
    }
    out.sort();
    out
}

// ---- defect 11: `sight hand` with finite but absurd values ----

#[test]
fn hand_refuses_a_pose_that_overflows_and_writes_nothing() {
    let d = scratch("integrity-hand");
    let pose = d.join("pose.json");
    let mut p = vec![0.0; 48];
    p[0] = 1e300;
    std::fs::write(&pose, serde_json::json!({ "pose": p }).to_string()).unwrap();
    let (json, obj) = (d.join("out.json"), d.join("out.obj"));
    let out = sight(&[
        "hand",
        "--pose",
        s(&pose),
        "--out",
        s(&json),
        "--obj",
        s(&obj),
    ]);
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    let e = stderr(&out);
    assert!(e.contains("pose.json") && e.contains("non-finite"), "{e}");
    assert!(!json.exists() && !obj.exists(), "nothing written");
    assert_eq!(files_under(&d), vec!["pose.json".to_string()]);
    // A finger joint of -1e200 rad, printing to stdout: refused, nothing printed.
    let finger = d.join("finger.json");
    let mut p = vec![0.0; 48];
    p[10] = -1e200;
    std::fs::write(&finger, serde_json::json!({ "pose": p }).to_string()).unwrap();
    let out = sight(&["hand", "--pose", s(&finger)]);
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr(&out).contains("non-finite"), "{}", stderr(&out));
    assert!(stdout(&out).is_empty(), "no JSON printed");
}

// ---- defect 5: metadata.yaml ----

fn small_bag(dir: &Path) -> PathBuf {
    let bag = dir.join("bag");
    let mut w = sight::bag::BagWriter::create(&bag).unwrap();
    for i in 0..3u64 {
        w.write(
            "/sight/task",
            100 + i,
            &sight::ros::types::StringMsg {
                data: format!("pour mug {i}"),
            },
        )
        .unwrap();
    }
    w.finish().unwrap();
    bag
}

fn meta_with(bag: &Path, files: &str) {
    std::fs::write(
        bag.join("metadata.yaml"),
        format!(
            "rosbag2_bagfile_information:\n  version: 8\n  storage_identifier: mcap\n  relative_file_paths: {files}\n"
        ),
    )
    .unwrap();
}

#[test]
fn metadata_is_bounded_and_confined_to_the_bag_directory() {
    let d = scratch("integrity-meta");
    let bag = small_bag(&d);
    let info = |what: &str| {
        let out = sight(&["bag", "info", s(&bag)]);
        assert_eq!(out.status.code(), Some(1), "{what}: {}", stdout(&out));
        stderr(&out)
    };
    // 100,000 levels of `[`: refused before the YAML parser sees it.
    let deep = format!(
        "rosbag2_bagfile_information: {}{}\n",
        "[".repeat(100_000),
        "]".repeat(100_000)
    );
    std::fs::write(bag.join("metadata.yaml"), deep).unwrap();
    let e = info("deep");
    assert!(
        e.contains("metadata.yaml") && e.contains("nested more than 64 levels"),
        "{e}"
    );
    std::fs::write(bag.join("metadata.yaml"), " ".repeat(5 << 20)).unwrap();
    let e = info("huge");
    assert!(
        e.contains("metadata.yaml") && e.contains("larger than 4 MiB"),
        "{e}"
    );
    // Paths out of the bag: absolute, `..`, and a symlink inside pointing out.
    std::fs::write(d.join("outside.mcap"), b"x").unwrap();
    meta_with(&bag, "[/etc/hostname]");
    let e = info("absolute");
    assert!(
        e.contains("'/etc/hostname'") && e.contains("absolute paths"),
        "{e}"
    );
    meta_with(&bag, "[../outside.mcap]");
    let e = info("dotdot");
    assert!(e.contains("'../outside.mcap'") && e.contains("'..'"), "{e}");
    std::os::unix::fs::symlink(d.join("outside.mcap"), bag.join("link.mcap")).unwrap();
    meta_with(&bag, "[link.mcap]");
    let e = info("symlink");
    assert!(
        e.contains("link.mcap") && e.contains("leads outside the bag directory"),
        "{e}"
    );
    // The same file twice (also through `./`).
    meta_with(&bag, "[bag_0.mcap, ./bag_0.mcap]");
    let e = info("duplicate");
    assert!(e.contains("bag_0.mcap") && e.contains("twice"), "{e}");
    // And the good list still reads: 3 messages, not 6.
    meta_with(&bag, "[bag_0.mcap]");
    let out = sight(&["bag", "info", s(&bag)]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stdout(&out).contains("3 messages in 1 file(s)"),
        "{}",
        stdout(&out)
    );
}

// ---- defect 6: replay onto its own input ----

#[test]
fn replay_refuses_an_output_that_overlaps_the_input() {
    let d = scratch("integrity-overlap");
    let bag = small_bag(&d);
    let before = files_under(&d);
    let meta = std::fs::read(bag.join("metadata.yaml")).unwrap();
    std::os::unix::fs::symlink(&bag, d.join("alias")).unwrap();
    for out in [
        bag.clone(),
        bag.join("sub"),
        d.clone(),
        d.join("alias"),
        d.join("alias/../bag"),
    ] {
        let o = sight(&["replay", s(&bag), "--out", s(&out)]);
        assert_eq!(o.status.code(), Some(1), "{}", out.display());
        let e = stderr(&o);
        assert!(e.contains("overlaps the input"), "{}: {e}", out.display());
    }
    // A one-file input: its own directory is refused too (it would get a metadata.yaml).
    let file = bag.join("bag_0.mcap");
    let o = sight(&["replay", s(&file), "--out", s(&bag)]);
    assert!(stderr(&o).contains("overlaps the input"), "{}", stderr(&o));
    let o = sight(&["bag", "recover", s(&bag), s(&bag.join("fixed"))]);
    assert!(stderr(&o).contains("overlaps the input"), "{}", stderr(&o));
    // Nothing was written: the recording is as it was.
    let mut after = files_under(&d);
    after.retain(|f| f != "alias");
    assert_eq!(after, before, "nothing new in or beside the bag");
    assert_eq!(std::fs::read(bag.join("metadata.yaml")).unwrap(), meta);
}

// ---- defect 4: MCAP integrity and recovery ----

/// (first byte, one past the last byte) of every chunk record of an MCAP file.
fn chunks(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if bytes[pos] == 0x06 {
            out.push((pos, pos + 9 + len));
        }
        pos += 9 + len;
    }
    out
}

fn topic_counts(text: &str) -> Vec<(String, usize)> {
    text.lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            if f.len() == 3 && f[0].starts_with('/') {
                Some((f[0].to_string(), f[2].parse().ok()?))
            } else {
                None
            }
        })
        .collect()
}

#[test]
fn a_chunk_claiming_zero_bytes_fails_and_recover_reports_the_loss() {
    let d = scratch("integrity-mcap-zero");
    let bag = d.join("rb");
    run_peer("bag_damage_peer.py", &["rosbag2", s(&bag), "11"]);
    let file = bag.join("rb.mcap");
    let good = std::fs::read(&file).unwrap();
    let ch = chunks(&good);
    assert_eq!(ch.len(), 4, "rosbags writes 1 MiB chunks: 3 images each");
    let out = sight(&["bag", "info", s(&bag)]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(
        topic_counts(&stdout(&out)),
        vec![
            ("/sight/task".to_string(), 11),
            ("/camera/image_raw".to_string(), 11)
        ]
    );
    // The repro: uncompressed_size of the second chunk set to 0.
    let mut bad = good.clone();
    let at = ch[1].0 + 9 + 16;
    bad[at..at + 8].copy_from_slice(&0u64.to_le_bytes());
    std::fs::write(&file, &bad).unwrap();
    let out = sight(&["bag", "info", s(&bag)]);
    assert_eq!(out.status.code(), Some(1), "{}", stdout(&out));
    let e = stderr(&out);
    assert!(
        e.contains("rb.mcap")
            && e.contains(&format!("chunk at offset {}", ch[1].0))
            && e.contains("0 uncompressed bytes"),
        "{e}"
    );
    let out = sight(&["replay", s(&bag), "--out", s(&d.join("replayed"))]);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr(&out).contains(&format!("chunk at offset {}", ch[1].0)),
        "{}",
        stderr(&out)
    );
    assert!(!d.join("replayed").exists(), "nothing written");
    // Recovery keeps the other chunks' 8 + 8 messages and says which 3 + 3 went.
    let fixed = d.join("fixed");
    let out = sight(&["bag", "recover", s(&bag), s(&fixed)]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r = stdout(&out);
    assert!(r.contains("recovered 16 messages"), "{r}");
    assert!(
        r.contains(&format!("lost bytes {}..{}", ch[1].0, ch[1].1)),
        "{r}"
    );
    let mut counts = vec![];
    for l in r.lines() {
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() == 3 && f[0].starts_with('/') {
            counts.push((f[0].to_string(), f[1].to_string(), f[2].to_string()));
        }
    }
    assert_eq!(
        counts,
        vec![
            ("/camera/image_raw".into(), "8".into(), "3".into()),
            ("/sight/task".into(), "8".into(), "3".into())
        ],
        "{r}"
    );
    // The recovered bag reads (in sight and in rosbags) with its original types.
    let out = sight(&["bag", "info", s(&fixed)]);
    assert!(stdout(&out).contains("16 messages"), "{}", stdout(&out));
    let peer = run_peer("rosbags_peer.py", &["read", s(&fixed)]);
    let lines = String::from_utf8_lossy(&peer.stdout).lines().count();
    assert_eq!(lines, 16);
}

#[test]
fn chunk_crcs_are_checked_and_a_truncated_bag_is_recovered() {
    let d = scratch("integrity-mcap-crc");
    let file = d.join("m.mcap");
    run_peer("bag_damage_peer.py", &["mcap", s(&file), "11"]);
    let good = std::fs::read(&file).unwrap();
    let ch = chunks(&good);
    assert!(ch.len() >= 5, "2 KiB chunks: {}", ch.len());
    // One flipped byte in the third chunk's data: the CRC (the mcap library writes them) fails.
    let mut bad = good.clone();
    bad[ch[2].1 - 10] ^= 0x5a;
    std::fs::write(&file, &bad).unwrap();
    let out = sight(&["bag", "info", s(&file)]);
    assert_eq!(out.status.code(), Some(1));
    let e = stderr(&out);
    assert!(
        e.contains("m.mcap") && e.contains(&format!("chunk at offset {}", ch[2].0)),
        "{e}"
    );
    let out = sight(&["bag", "recover", s(&file), s(&d.join("fixed"))]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r = stdout(&out);
    assert!(
        r.contains(&format!("lost bytes {}..{}", ch[2].0, ch[2].1))
            && r.contains("recovered 20 messages"),
        "{r}"
    );
    // A corrupt record length between chunks (a message index's) breaks the framing: the normal
    // read fails there, recovery finds the next intact chunk and loses no message.
    let mut bad = good.clone();
    bad[ch[2].1 + 7] = 0x7f;
    std::fs::write(&file, &bad).unwrap();
    let out = sight(&["bag", "info", s(&file)]);
    assert!(
        stderr(&out).contains(&format!("record at offset {}", ch[2].1)),
        "{}",
        stderr(&out)
    );
    let out = sight(&["bag", "recover", s(&file), s(&d.join("fixed-len"))]);
    let r = stdout(&out);
    assert!(
        r.contains(&format!("lost bytes {}..{}", ch[2].1, ch[3].0))
            && r.contains("recovered 22 messages"),
        "{r}"
    );
    // Truncated in the middle of a chunk: the normal read says so; recovery keeps what precedes.
    let cut = d.join("cut.mcap");
    let at = ch[4].0;
    std::fs::write(&cut, &good[..at + 50]).unwrap();
    let out = sight(&["bag", "info", s(&cut)]);
    assert_eq!(out.status.code(), Some(1));
    let e = stderr(&out);
    assert!(
        e.contains("cut.mcap") && e.contains("truncated") && e.contains(&format!("offset {at}")),
        "{e}"
    );
    let fixed = d.join("fixed-cut");
    let out = sight(&["bag", "recover", s(&cut), s(&fixed)]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r = stdout(&out);
    assert!(r.contains(&format!("lost bytes {at}..{}", at + 50)), "{r}");
    let b = sight::bag::read(&fixed).unwrap();
    assert_eq!(
        b.messages.len(),
        8,
        "four whole chunks of 2 messages before the cut"
    );
    let times: Vec<u64> = b.messages.iter().map(|m| m.log_time).collect();
    assert_eq!(times, vec![1000, 1001, 1010, 1011, 1020, 1021, 1030, 1031]);
}

// ---- defect 7: a full disk ----

/// Runs `script` with `DIR` mounted as a tmpfs of `kib` KiB in a private mount namespace.
fn in_tiny_tmpfs(dir: &Path, kib: usize, script: &str) -> std::process::Output {
    std::fs::create_dir_all(dir).unwrap();
    let full = format!(
        "mount -t tmpfs -o size={kib}k tmpfs '{}' && {script}",
        dir.display()
    );
    Command::new("unshare")
        .args(["-m", "sh", "-c", &full])
        .env("RUST_LOG", "warn")
        .output()
        .expect("unshare (needs root, as CI has)")
}

#[test]
fn a_full_disk_leaves_no_partial_file_and_names_the_file() {
    let d = scratch("integrity-enospc");
    let exe = env!("CARGO_BIN_EXE_sight");
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("bags/demo");
    let tiny = d.join("tiny");
    // Replay of the 105 KB demo recording into 64 KiB: fails while copying.
    let o = in_tiny_tmpfs(
        &tiny,
        64,
        &format!(
            "'{exe}' replay '{}' --out '{}/out' --every 100; echo rc=$?; ls -A '{}/out'",
            demo.display(),
            tiny.display(),
            tiny.display()
        ),
    );
    let (out, err) = (stdout(&o), stderr(&o));
    assert!(out.contains("rc=1"), "{out} {err}");
    assert!(err.contains("No space left on device"), "{err}");
    assert!(
        err.contains("out_0.mcap"),
        "the error names the file: {err}"
    );
    assert_eq!(
        out.lines().filter(|l| !l.starts_with("rc=")).count(),
        0,
        "left behind: {out}"
    );
    // When the .mcap fits but metadata.yaml does not: fill the tmpfs to exactly the .mcap's pages.
    let src = d.join("src");
    let bag = small_bag(&src);
    let reference = d.join("reference");
    assert!(
        sight(&["bag", "recover", s(&bag), s(&reference)])
            .status
            .success()
    );
    let mcap_len = std::fs::metadata(reference.join("reference_0.mcap"))
        .unwrap()
        .len() as usize;
    let pages = mcap_len.div_ceil(4096);
    let total = 64 * 1024 / 4096;
    let filler = (total - pages) * 4096;
    let o = in_tiny_tmpfs(
        &tiny,
        64,
        &format!(
            "mkdir '{t}/reference' && head -c {filler} /dev/zero > '{t}/filler' && '{exe}' bag recover '{}' '{t}/reference'; echo rc=$?; ls -A '{t}/reference'",
            bag.display(),
            t = tiny.display()
        ),
    );
    let (out, err) = (stdout(&o), stderr(&o));
    assert!(out.contains("rc=1"), "{out} {err}");
    assert!(
        err.contains("metadata.yaml") && err.contains("No space left on device"),
        "{err}"
    );
    let left: Vec<&str> = out
        .lines()
        .filter(|l| !l.starts_with("rc=") && !l.starts_with("recovered"))
        .collect();
    assert!(left.is_empty(), "left behind: {left:?} ({out})");
}

// ---- defect 8: checkpoints as one unit ----

fn train(
    data: &Path,
    ck: &Path,
    cfg: &Path,
    resume: bool,
    abort_at: Option<&str>,
) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sight"));
    c.args([
        "train",
        "--data",
        s(data),
        "--out",
        s(ck),
        "--config",
        s(cfg),
    ])
    .env("RUST_LOG", "warn");
    if resume {
        c.arg("--resume");
    }
    if let Some(a) = abort_at {
        c.env("SIGHT_TEST_ABORT_AT", a);
    }
    c.output().unwrap()
}

fn log_epochs(ck: &Path) -> Vec<usize> {
    std::fs::read_to_string(ck.join("train_log.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect()
}

fn step_of(ck: &Path) -> u64 {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ck.join("config.json")).unwrap()).unwrap();
    v["step"].as_u64().unwrap()
}

#[test]
fn a_kill_between_checkpoint_files_resumes_exactly_once_per_epoch() {
    let data = tiny_dataset("integrity-ckpt");
    let dir = data.parent().unwrap().to_path_buf();
    let cfg = tiny_config(&dir, 3);
    // The uninterrupted run, for the final step count.
    let whole = dir.join("whole");
    assert!(train(&data, &whole, &cfg, false, None).status.success());
    let steps = step_of(&whole);
    assert_eq!(log_epochs(&whole), vec![1, 2, 3]);
    for point in ["optimizer", "model"] {
        let ck = dir.join(format!("ck-{point}"));
        let o = train(&data, &ck, &cfg, false, Some(&format!("{point}:2")));
        assert!(!o.status.success(), "the hook aborts");
        assert!(stderr(&o).contains("SIGHT_TEST_ABORT_AT"), "{}", stderr(&o));
        // A stale temporary of another killed writer, as a SIGKILL mid-write leaves.
        std::fs::write(ck.join(".model.safetensors.tmp-99999-0"), b"half").unwrap();
        let o = train(&data, &ck, &cfg, true, None);
        assert!(o.status.success(), "{point}: {}", stderr(&o));
        assert_eq!(log_epochs(&ck), vec![1, 2, 3], "{point}: one row per epoch");
        assert_eq!(
            step_of(&ck),
            steps,
            "{point}: ends at the uninterrupted step"
        );
        let mut names = files_under(&ck);
        names.retain(|n| n.starts_with('.') || n.contains("pending"));
        assert!(names.is_empty(), "{point}: stale files {names:?}");
    }
    // Files of two different saves: refused with a message, not silently mixed.
    let ck = dir.join("ck-mixed");
    assert!(
        !train(&data, &ck, &cfg, false, Some("optimizer:2"))
            .status
            .success()
    );
    std::fs::rename(
        ck.join("optimizer.pending.safetensors"),
        ck.join("optimizer.safetensors"),
    )
    .unwrap();
    let o = train(&data, &ck, &cfg, true, None);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("inconsistent") && e.contains("model.safetensors is at step"),
        "{e}"
    );
}
