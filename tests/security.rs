//! SROS2 (issue 20): the node on a secured graph, against eProsima Fast DDS 2.9 (C++, Debian's
//! libfastrtps-dev, built with its security plugins) running the builtin PKI-DH authentication,
//! Access-Permissions and AES-GCM-GMAC plugins from enclaves that `sight security` made.
//!
//! Each run happens in a network namespace of its own that holds only `lo` (so the node may
//! join without `loopback_only` and tcpdump sees exactly this test's traffic), on test domains
//! 140-149.

mod common;

use common::{peer_binary, scratch, sight};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Runs `sight security ...`, panicking with its stderr on failure.
fn security(args: &[&str]) {
    let mut a = vec!["security"];
    a.extend_from_slice(args);
    let out = sight(&a);
    assert!(
        out.status.success(),
        "sight {}: {}",
        a.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A keystore for `domain` with the node's enclave and a peer's (`/peer`, the peer profile).
fn keystore(dir: &Path, domain: u16) {
    let (ks, d) = (dir.to_str().unwrap(), domain.to_string());
    security(&["create-keystore", ks, "--domain-id", &d]);
    security(&["create-enclave", ks, "/sight_node", "--domain-id", &d]);
    security(&[
        "create-enclave",
        ks,
        "/peer",
        "--profile",
        "peer",
        "--domain-id",
        &d,
    ]);
}

/// 30 bytes of row 5 of the peers' 256 x 256 rgb8 test image (r = x, g = y, b = 128).
fn image_row_bytes() -> Vec<u8> {
    (0u8..10).flat_map(|x| [x, 5, 128]).collect()
}

fn contains(hay: &[u8], needle: &[u8]) -> bool {
    hay.windows(needle.len()).any(|w| w == needle)
}

/// What a scenario left behind: the node's log, each peer's JSON, and the loopback capture.
struct Outcome {
    node_log: String,
    peers: Vec<Value>,
    pcap: Vec<u8>,
}

/// Runs, in a fresh network namespace: tcpdump on lo, `sight node` with `node_env` (the node's
/// model: models/default, guidance off to save CPU), the `background` peers (each an environment
/// for the Fast DDS peer, one request), then after `delay_s` the `main` peer with `requests`.
fn scenario(
    name: &str,
    domain: u16,
    node_env: &[(&str, &str)],
    background: &[Vec<(&str, String)>],
    delay_s: u32,
    main: &[(&str, String)],
    requests: usize,
) -> Outcome {
    let peer = peer_binary("fastdds", "fastdds");
    let dir = scratch(&format!("security-{name}"));
    let q = |s: &str| format!("'{}'", s.replace('\'', "'\\''"));
    let envs = |e: &[(&str, String)]| {
        e.iter()
            .map(|(k, v)| format!("{k}={} ", q(v)))
            .collect::<String>()
    };
    let node_envs: String = node_env
        .iter()
        .map(|(k, v)| format!("{k}={} ", q(v)))
        .collect();
    let ck = root().join("models/default");
    let mut script = format!(
        "ip link set lo up || exit 97\n\
         tcpdump -Z root -i lo -U -s 0 -w {pcap} udp 2> {dir}/tcpdump.log &\n\
         tcp=$!\n\
         for i in $(seq 50); do grep -q listening {dir}/tcpdump.log && break; sleep 0.1; done\n\
         {node_envs} RUST_LOG=info {sight} node --ros-args -p domain_id:={domain} \
           -p checkpoint:={ck} -p database:={ck}/db -p guidance:=false > {dir}/node.log 2>&1 &\n\
         node=$!\n",
        pcap = q(&dir.join("lo.pcap").display().to_string()),
        dir = q(&dir.display().to_string()),
        sight = env!("CARGO_BIN_EXE_sight"),
        ck = q(&ck.display().to_string()),
    );
    let peer_cmd = |i: usize, e: &[(&str, String)], n: usize| {
        format!(
            "{}{} {domain} {n} > {d}/peer{i}.json 2> {d}/peer{i}.log",
            envs(e),
            q(&peer.display().to_string()),
            d = q(&dir.display().to_string())
        )
    };
    for (i, e) in background.iter().enumerate() {
        script += &format!("{} &\nbg{i}=$!\n", peer_cmd(i + 1, e, 1));
    }
    script += &format!(
        "sleep {delay_s}\n{}\nstatus=$?\n",
        peer_cmd(0, main, requests)
    );
    for i in 0..background.len() {
        script += &format!("wait $bg{i} || status=$((status + 10))\n");
    }
    script += "kill $node; wait $node\nkill -INT $tcp; wait $tcp\nexit $status\n";
    let t0 = Instant::now();
    let out = Command::new("unshare")
        .args(["-n", "sh", "-c", &script])
        .output()
        .expect("run unshare (util-linux)");
    let node_log = std::fs::read_to_string(dir.join("node.log")).unwrap_or_default();
    let tail = |s: &str| {
        let l: Vec<&str> = s.lines().collect();
        l[l.len().saturating_sub(12)..].join("\n")
    };
    let peer_logs: String = (0..=background.len())
        .map(|i| {
            let log = std::fs::read_to_string(dir.join(format!("peer{i}.log"))).unwrap_or_default();
            format!("peer{i}: {}\n", tail(&log))
        })
        .collect();
    assert!(
        out.status.success(),
        "{name}: a peer failed ({}, after {:.0?}): {}\n{peer_logs}node:\n{}",
        out.status,
        t0.elapsed(),
        String::from_utf8_lossy(&out.stderr),
        tail(&node_log)
    );
    let peers = (0..=background.len())
        .map(|i| {
            let p = dir.join(format!("peer{i}.json"));
            let text = std::fs::read_to_string(&p).unwrap_or_default();
            serde_json::from_str(&text)
                .unwrap_or_else(|e| panic!("{}: not JSON ({e}): {text}", p.display()))
        })
        .collect();
    let pcap = std::fs::read(dir.join("lo.pcap")).expect("tcpdump wrote no capture");
    Outcome {
        node_log,
        peers,
        pcap,
    }
}

/// Problems with the answers the main peer got: every request answered with trajectories
/// (`task`, 196 frames, finite), markers and diagnostics.
fn answered(peer: &Value, requests: usize, task: &str) -> Vec<String> {
    let reqs = peer["requests"].as_array().cloned().unwrap_or_default();
    let mut bad = Vec::new();
    if reqs.len() != requests {
        bad.push(format!("{} requests reported, not {requests}", reqs.len()));
    }
    for r in &reqs {
        let t = &r["trajectories"]["summary"];
        if !(t["task"] == task && t["frames"] == 196 && t["finite"] == true) {
            bad.push(format!("request {}: trajectories {t}", r["stamp"]));
        }
        for k in ["markers", "diagnostics"] {
            if r[k].is_null() {
                bad.push(format!("request {}: no {k}", r["stamp"]));
            }
        }
    }
    bad
}

/// Problems with a peer the node must have refused: any endpoint matched, anything received.
fn refused(peer: &Value) -> Vec<String> {
    let mut bad = Vec::new();
    let m = &peer["matched"];
    for k in ["task", "image", "trajectories", "markers", "diagnostics"] {
        if m[k] != false {
            bad.push(format!("{k} endpoint matched the node: {m}"));
        }
    }
    for r in peer["requests"].as_array().cloned().unwrap_or_default() {
        if r["sends"].as_u64().unwrap_or(0) == 0 {
            bad.push(format!("request {} was never sent", r["stamp"]));
        }
        for k in ["trajectories", "markers", "diagnostics"] {
            if !r[k].is_null() {
                bad.push(format!("received {k}: {}", r[k]));
            }
        }
    }
    bad
}

#[test]
fn enforce_serves_its_enclave_refuses_the_rest_and_encrypts() {
    let dir = scratch("security-keystores");
    let (ks, other) = (dir.join("keystore"), dir.join("other-ca"));
    keystore(&ks, 140);
    keystore(&other, 140); // the same layout and names, another CA
    let enclave = |k: &Path| k.join("enclaves/peer").display().to_string();
    let env = |task: &str| {
        vec![
            ("SIGHT_PEER_REFUSED", "1".to_string()),
            ("SIGHT_PEER_TASK", task.to_string()),
        ]
    };
    let mut other_ca = env("intruder other ca");
    other_ca.push(("SIGHT_PEER_ENCLAVE", enclave(&other)));
    let ks_s = ks.display().to_string();
    // The intruders wait 15 s for a match, then send their task and image three times, 2 s
    // apart: the valid peer, started after 14 s, is served meanwhile.
    let o = scenario(
        "enforce",
        140,
        &[
            ("ROS_SECURITY_ENABLE", "true"),
            ("ROS_SECURITY_STRATEGY", "Enforce"),
            ("ROS_SECURITY_KEYSTORE", &ks_s),
        ],
        &[env("intruder plain"), other_ca],
        14,
        &[("SIGHT_PEER_ENCLAVE", enclave(&ks))],
        2,
    );
    let mut bad = answered(&o.peers[0], 2, "pour kettle");
    for (who, p) in [("plain peer", &o.peers[1]), ("other-CA peer", &o.peers[2])] {
        bad.extend(refused(p).into_iter().map(|b| format!("{who}: {b}")));
    }
    if !o
        .node_log
        .contains("with DDS Security (enclave /sight_node)")
    {
        bad.push("the node's log does not say it runs with DDS Security".into());
    }
    // Every answer the node gave was the valid peer's (it counts duplicates and answers to
    // resent images too): no intruder's task or image reached the node.
    let answers = o.node_log.matches("answered '").count();
    let received = o.peers[0]["requests"]
        .as_array()
        .map(|r| {
            r.iter()
                .map(|q| q["trajectories"]["count"].as_u64().unwrap_or(0) as usize)
                .sum()
        })
        .unwrap_or(0);
    if o.node_log.contains("intruder") || answers != received {
        bad.push(format!(
            "the node answered {answers} images (the valid peer got {received}) or saw an intruder's task"
        ));
    }
    // The governance encrypts: the capture holds the traffic (two images, two answers of over
    // 200 KB each) but neither the task text nor the image's pixels in plain text.
    if o.pcap.len() < 800_000 {
        bad.push(format!(
            "the capture holds only {} bytes: it missed the traffic",
            o.pcap.len()
        ));
    }
    if contains(&o.pcap, b"pour kettle") || contains(&o.pcap, &image_row_bytes()) {
        bad.push("the capture shows the task or the image in plain text".into());
    }
    assert!(bad.is_empty(), "{}\nnode log tail: {}", bad.join("\n"), {
        let l: Vec<&str> = o.node_log.lines().collect();
        l[l.len().saturating_sub(6)..].join("\n")
    });
}

#[test]
fn permissive_without_a_keystore_falls_back_to_plain_dds_which_the_capture_shows() {
    let missing = scratch("security-permissive").join("no-keystore");
    let m = missing.display().to_string();
    let o = scenario(
        "permissive",
        141,
        &[
            ("ROS_SECURITY_ENABLE", "true"),
            ("ROS_SECURITY_STRATEGY", "Permissive"),
            ("ROS_SECURITY_KEYSTORE", &m),
        ],
        &[],
        0,
        &[],
        1,
    );
    let bad = answered(&o.peers[0], 1, "pour kettle");
    assert!(bad.is_empty(), "{}", bad.join("\n"));
    assert!(
        o.node_log.contains("runs on plain, unauthenticated DDS") && o.node_log.contains(&m),
        "no fallback warning naming the keystore: {}",
        o.node_log
    );
    // The control of the encryption check above: plain DDS carries both in the clear.
    assert!(contains(&o.pcap, b"pour kettle"), "task not in the capture");
    assert!(
        contains(&o.pcap, &image_row_bytes()),
        "image not in the capture"
    );
}

/// Runs `sight node` with `env`; it must exit non-zero within a minute, before joining DDS;
/// returns its stderr.
fn refuses(env: &[(&str, &str)]) -> String {
    let mut child = Command::new(env!("CARGO_BIN_EXE_sight"))
        .args([
            "node",
            "--ros-args",
            "-p",
            "domain_id:=149",
            "-p",
            "loopback_only:=true",
        ])
        .env("RUST_LOG", "info")
        .env_remove("ROS_SECURITY_ENCLAVE_OVERRIDE")
        .env_remove("ROS_SECURITY_KEYSTORE")
        .envs(env.iter().copied())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("the node did not refuse to start with {env:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "exit {}: {err}", out.status);
    assert!(
        !err.contains("sight_node on domain"),
        "it joined DDS: {err}"
    );
    err
}

#[test]
fn enforce_with_a_missing_keystore_or_enclave_exits_non_zero_naming_it() {
    let dir = scratch("security-enforce-missing");
    let missing = dir.join("missing");
    let m = missing.display().to_string();
    let enforce = [
        ("ROS_SECURITY_ENABLE", "true"),
        ("ROS_SECURITY_STRATEGY", "Enforce"),
    ];
    fn with<'a>(
        enforce: &[(&'a str, &'a str)],
        extra: &[(&'a str, &'a str)],
    ) -> Vec<(&'a str, &'a str)> {
        let mut v = enforce.to_vec();
        v.extend_from_slice(extra);
        v
    }
    let e = refuses(&with(&enforce, &[("ROS_SECURITY_KEYSTORE", &m)]));
    assert!(
        e.contains(&m) && e.contains("ROS_SECURITY_KEYSTORE") && e.contains("refusing to start"),
        "{e}"
    );
    let e = refuses(&with(&enforce, &[]));
    assert!(e.contains("ROS_SECURITY_KEYSTORE is not set"), "{e}");
    // A keystore without the node's enclave (default: the node's name), or without the
    // override's; an enclave missing its permissions.
    let ks = dir.join("ks");
    let ks_s = ks.display().to_string();
    security(&["create-keystore", &ks_s, "--domain-id", "149"]);
    let e = refuses(&with(&enforce, &[("ROS_SECURITY_KEYSTORE", &ks_s)]));
    assert!(e.contains("no enclave /sight_node"), "{e}");
    security(&[
        "create-enclave",
        &ks_s,
        "/robot/sight",
        "--domain-id",
        "149",
    ]);
    let e = refuses(&with(
        &enforce,
        &[
            ("ROS_SECURITY_KEYSTORE", &ks_s),
            ("ROS_SECURITY_ENCLAVE_OVERRIDE", "/robot/other"),
        ],
    ));
    assert!(e.contains("no enclave /robot/other"), "{e}");
    std::fs::remove_file(ks.join("enclaves/robot/sight/permissions.p7s")).unwrap();
    let e = refuses(&with(
        &enforce,
        &[
            ("ROS_SECURITY_KEYSTORE", &ks_s),
            ("ROS_SECURITY_ENCLAVE_OVERRIDE", "/robot/sight"),
        ],
    ));
    assert!(e.contains("lacks permissions.p7s"), "{e}");
    // Files that are there but wrong: DDS Security refuses them, and so does the node.
    security(&[
        "create-enclave",
        &ks_s,
        "/robot/sight",
        "--domain-id",
        "149",
    ]);
    std::fs::write(
        ks.join("enclaves/robot/sight/cert.pem"),
        "not a certificate",
    )
    .unwrap();
    let e = refuses(&with(
        &enforce,
        &[
            ("ROS_SECURITY_KEYSTORE", &ks_s),
            ("ROS_SECURITY_ENCLAVE_OVERRIDE", "/robot/sight"),
        ],
    ));
    assert!(e.contains("was refused"), "{e}");
}

/// The keystore matches what `ros2 security` makes and what OpenSSL verifies: the links, the
/// certificates' chain and subject, the S/MIME signatures, and permissions for the node's topics
/// after remapping.
#[test]
fn keystore_layout_signatures_and_permissions() {
    let dir = scratch("security-layout");
    let ks = dir.join("ks");
    let k = ks.display().to_string();
    security(&["create-keystore", &k, "--domain-id", "142"]);
    security(&[
        "create-enclave",
        &k,
        "/sight_node",
        "--domain-id",
        "142",
        "--ros-args",
        "-r",
        "/sight/task:=/robot/task",
        "-p",
        "detections_topic:=''",
    ]);
    let e = ks.join("enclaves/sight_node");
    for (link, target) in [
        ("public/identity_ca.cert.pem", "ca.cert.pem"),
        ("public/permissions_ca.cert.pem", "ca.cert.pem"),
        ("private/identity_ca.key.pem", "ca.key.pem"),
        ("private/permissions_ca.key.pem", "ca.key.pem"),
        (
            "enclaves/sight_node/identity_ca.cert.pem",
            "../../public/identity_ca.cert.pem",
        ),
        (
            "enclaves/sight_node/governance.p7s",
            "../../enclaves/governance.p7s",
        ),
    ] {
        assert_eq!(
            std::fs::read_link(ks.join(link)).unwrap(),
            Path::new(target),
            "{link}"
        );
    }
    let openssl = |args: &[&str]| {
        let out = Command::new("openssl")
            .args(args)
            .output()
            .expect("openssl");
        assert!(
            out.status.success(),
            "openssl {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).to_string()
    };
    let p = |f: &Path| f.display().to_string();
    let ca = p(&ks.join("public/ca.cert.pem"));
    openssl(&["verify", "-CAfile", &ca, &p(&e.join("cert.pem"))]);
    let subject = openssl(&["x509", "-in", &p(&e.join("cert.pem")), "-noout", "-subject"]);
    assert!(subject.contains("CN = /sight_node"), "{subject}");
    let text = openssl(&["x509", "-in", &p(&e.join("cert.pem")), "-noout", "-text"]);
    assert!(
        text.contains("prime256v1") && text.contains("ecdsa-with-SHA256"),
        "{text}"
    );
    for signed in [
        ks.join("enclaves/governance.p7s"),
        e.join("permissions.p7s"),
    ] {
        let content = openssl(&[
            "smime",
            "-verify",
            "-in",
            &p(&signed),
            "-CAfile",
            &ca,
            "-text",
        ]);
        assert!(content.contains("<dds"), "{content}");
    }
    let perms = std::fs::read_to_string(e.join("permissions.xml")).unwrap();
    let section = |tag: &str| {
        let s = perms.find(&format!("<{tag}>")).unwrap();
        let t = perms.find(&format!("</{tag}>")).unwrap();
        perms[s..t].to_string()
    };
    let (publish, subscribe) = (section("publish"), section("subscribe"));
    assert!(
        subscribe.contains("<topic>rt/robot/task</topic>"),
        "{perms}"
    );
    assert!(
        subscribe.contains("<topic>rt/camera/image_raw</topic>"),
        "{perms}"
    );
    assert!(
        !perms.contains("sight/task") && !perms.contains("hand_detections"),
        "{perms}"
    );
    assert!(
        publish.contains("<topic>rt/sight/trajectories</topic>"),
        "{perms}"
    );
    assert!(!publish.contains("image_raw"), "{perms}");
    assert!(perms.contains("<subject_name>CN=/sight_node</subject_name>"));
    assert!(perms.contains("<id>142</id>"));
    // A second keystore in the same place is refused; the key is its owner's only.
    let again = sight(&["security", "create-keystore", &k]);
    assert!(!again.status.success());
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(e.join("key.pem"))
        .unwrap()
        .permissions()
        .mode();
    assert_eq!(mode & 0o077, 0, "key.pem mode {mode:o}");
}
