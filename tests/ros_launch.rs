//! The node as launch files start it: the command line launch_ros's `Node(name=, namespace=,
//! parameters=, remappings=)` builds, names and namespaces seen by an independent DDS
//! implementation (Python Cyclone DDS reading discovery and `ros_discovery_info`, as `ros2 topic
//! list` / `ros2 node list` do), malformed ROS arguments refused by name, SIGINT/SIGTERM
//! (the participant leaves the graph at once, exit 0), and use_sim_time following `/clock`.
//! Test domains 162-166, loopback only.

mod common;

use common::{Killed, python, scratch, sight};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The command launch_ros (launch_ros/actions/node.py) runs for
/// `Node(executable=sight, arguments=['node'], name=NAME, namespace=NS, parameters=[PARAMS],
/// remappings=REMAPS)`: `exe args --ros-args -r __node:=NAME -r __ns:=/NS --params-file F -r
/// FROM:=TO...`, F a `launch_params_*` file holding PARAMS under the node's full name (as
/// `yaml.dump(..., default_flow_style=False)` writes it: keys sorted, block style).
fn launch_ros_command(
    name: &str,
    namespace: &str,
    params: &[(&str, &str)],
    remaps: &[(&str, &str)],
    dir: &std::path::Path,
) -> Vec<String> {
    // make_namespace_absolute, then prefix_namespace(ns, name) for the params file's key.
    let ns = if namespace.starts_with('/') {
        namespace.to_string()
    } else {
        format!("/{namespace}")
    };
    let mut sorted = params.to_vec();
    sorted.sort();
    let mut yaml = format!("{ns}/{name}:\n  ros__parameters:\n");
    for (k, v) in sorted {
        yaml.push_str(&format!("    {k}: {v}\n"));
    }
    let file = dir.join("launch_params_sight");
    std::fs::write(&file, yaml).unwrap();
    let mut cmd: Vec<String> = ["node", "--ros-args", "-r"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    cmd.push(format!("__node:={name}"));
    cmd.extend(["-r".into(), format!("__ns:={ns}")]);
    cmd.extend(["--params-file".into(), file.display().to_string()]);
    for (from, to) in remaps {
        cmd.extend(["-r".into(), format!("{from}:={to}")]);
    }
    cmd
}

/// Starts `sight ARGS` from the repo root with `env`; with `sigint_ignored`, SIGINT is ignored
/// in the child as a script's `cmd &` leaves it (the node must install its own handler).
fn start_node(args: &[String], env: &[(&str, &str)], sigint_ignored: bool) -> Killed {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sight"));
    c.current_dir(root())
        .args(args)
        .envs(env.iter().copied())
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    if sigint_ignored {
        // SAFETY: only async-signal-safe calls between fork and exec.
        unsafe {
            c.pre_exec(|| {
                libc::signal(libc::SIGINT, libc::SIG_IGN);
                Ok(())
            });
        }
    }
    Killed::new(c.spawn().unwrap())
}

/// The names peer: the graph it saw, then (after `signal` ran) how fast the node left it.
struct Graph {
    seen: serde_json::Value,
    left_after: Option<f64>,
    participant_gone: bool,
}

fn watch_graph(domain: &str, node: &mut Killed, signal: i32) -> (Graph, Option<i32>, f64) {
    let mut peer: Child = Command::new(python())
        .current_dir(root().join("tests/peers"))
        .args(["names_peer.py", domain, "3"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(peer.stdout.take().unwrap()).lines();
    let first = lines
        .next()
        .expect("the names peer printed nothing")
        .unwrap();
    let seen: serde_json::Value = serde_json::from_str(&first).unwrap();
    assert!(node.alive(), "the node exited before the signal");
    let pid = node.child().id() as i32;
    let t0 = Instant::now();
    // SAFETY: signalling our own child.
    assert_eq!(unsafe { libc::kill(pid, signal) }, 0);
    writeln!(peer.stdin.as_mut().unwrap(), "go").unwrap();
    let mut code = None;
    while t0.elapsed() < Duration::from_secs(5) {
        if let Some(s) = node.child().try_wait().unwrap() {
            code = Some(s.code().unwrap_or(-1));
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let exited_after = t0.elapsed().as_secs_f64();
    let second: serde_json::Value = serde_json::from_str(
        &lines
            .next()
            .expect("the names peer did not report the node leaving")
            .unwrap(),
    )
    .unwrap();
    let _ = peer.wait();
    (
        Graph {
            seen,
            left_after: second["left_after"].as_f64(),
            participant_gone: second["participant_gone"] == true,
        },
        code,
        exited_after,
    )
}

/// Every ROS topic (`rt/...`) the node reads or writes, with the kind.
fn ros_topics(seen: &serde_json::Value) -> Vec<(String, &'static str)> {
    let mut out = Vec::new();
    for (kind, key) in [("writes", "publications"), ("reads", "subscriptions")] {
        for e in seen[key].as_array().unwrap() {
            let t = e["topic"].as_str().unwrap();
            if let Some(t) = t.strip_prefix("rt") {
                out.push((t.to_string(), kind));
            }
        }
    }
    out
}

/// Asserts that every topic lies under `ns` but the graph-wide ones rclcpp nodes share.
fn assert_all_under(seen: &serde_json::Value, ns: &str, node_err: &str) {
    let topics = ros_topics(seen);
    assert!(topics.len() >= 8, "{seen}\nnode: {node_err}");
    for (t, kind) in &topics {
        let shared = [
            "/tf",
            "/tf_static",
            "/rosout",
            "/diagnostics",
            "/parameter_events",
        ]
        .contains(&t.as_str());
        assert!(
            shared || t.starts_with(&format!("{ns}/")),
            "the node {kind} {t}, outside {ns}: {seen}"
        );
    }
}

fn has(seen: &serde_json::Value, key: &str, topic: &str) -> bool {
    seen[key]
        .as_array()
        .unwrap()
        .iter()
        .any(|e| e["topic"] == topic)
}

#[test]
fn launch_ros_command_line_names_the_node_and_puts_its_topics_under_the_namespace() {
    let dir = scratch("launch-ros");
    let args = launch_ros_command(
        "anticipator",
        "arm1",
        &[
            ("domain_id", "162"),
            ("loopback_only", "true"),
            ("steps", "5"),
            ("use_sim_time", "false"),
        ],
        &[
            ("camera/image_raw", "camera/color/image_raw"),
            ("sight/task", "/planner/task"),
        ],
        &dir,
    );
    // Started as `sight ... &` in a script would be: SIGINT ignored, the handler must win.
    let mut node = start_node(&args, &[], true);
    let (g, code, exited_after) = watch_graph("162", &mut node, libc::SIGINT);
    let node_err = String::from_utf8_lossy(&node.finish().stderr).into_owned();
    let seen = &g.seen;
    // `ros2 node list` would show /arm1/anticipator.
    assert!(
        seen["nodes"]
            .as_array()
            .unwrap()
            .contains(&serde_json::json!({"namespace": "/arm1", "name": "anticipator"})),
        "{seen}\nnode: {node_err}"
    );
    // Relative remaps resolve in the namespace; an absolute one goes where it says.
    assert!(
        has(seen, "subscriptions", "rt/arm1/camera/color/image_raw"),
        "{seen}"
    );
    assert!(has(seen, "subscriptions", "rt/planner/task"), "{seen}");
    assert!(
        has(seen, "publications", "rt/arm1/sight/trajectories"),
        "{seen}"
    );
    assert!(
        !has(seen, "subscriptions", "rt/arm1/camera/image_raw"),
        "{seen}"
    );
    let topics: Vec<_> = ros_topics(seen)
        .into_iter()
        .filter(|(t, _)| t != "/planner/task")
        .collect();
    for (t, kind) in &topics {
        let shared = [
            "/rosout",
            "/diagnostics",
            "/parameter_events",
            "/tf",
            "/tf_static",
        ]
        .contains(&t.as_str());
        assert!(shared || t.starts_with("/arm1/"), "{kind} {t}: {seen}");
    }
    // The params file's section for /arm1/anticipator applied (steps 5 on domain 162).
    assert!(
        node_err.contains("/arm1/anticipator on domain 162 (loopback)"),
        "{node_err}"
    );
    // SIGINT (inherited as ignored): gone from the graph at once, exit 0 within a second.
    assert_eq!(code, Some(0), "{node_err}");
    assert!(
        exited_after < 1.0,
        "exited {exited_after:.2} s after SIGINT"
    );
    assert!(
        g.participant_gone && g.left_after.is_some_and(|s| s < 1.0),
        "the peer saw the node leave after {:?} s (participant gone: {})",
        g.left_after,
        g.participant_gone
    );
}

#[test]
fn the_done_when_command_starts_and_every_topic_lies_under_arm1() {
    // The exact command; the domain and loopback come from the ROS environment.
    let args: Vec<String> = [
        "node",
        "--ros-args",
        "-r",
        "__ns:=/arm1",
        "-r",
        "__node:=anticipator",
        "-p",
        "use_sim_time:=false",
        "--log-level",
        "info",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let env = [
        ("ROS_DOMAIN_ID", "163"),
        ("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST"),
    ];
    let mut node = start_node(&args, &env, false);
    let (g, code, exited_after) = watch_graph("163", &mut node, libc::SIGTERM);
    let node_err = String::from_utf8_lossy(&node.finish().stderr).into_owned();
    assert_all_under(&g.seen, "/arm1", &node_err);
    for (key, t) in [
        ("subscriptions", "rt/arm1/camera/image_raw"),
        ("subscriptions", "rt/arm1/sight/task"),
        ("subscriptions", "rt/arm1/hand_detections"),
        ("subscriptions", "rt/arm1/hand/wrist_pose"),
        ("publications", "rt/arm1/sight/trajectories"),
        ("publications", "rt/arm1/sight/markers"),
    ] {
        assert!(has(&g.seen, key, t), "no {t} in {}", g.seen);
    }
    // use_sim_time false: no /clock subscription.
    assert!(!has(&g.seen, "subscriptions", "rt/clock"), "{}", g.seen);
    assert_eq!(code, Some(0), "SIGTERM: {node_err}");
    assert!(
        exited_after < 1.0,
        "exited {exited_after:.2} s after SIGTERM"
    );
    assert!(g.participant_gone && g.left_after.is_some_and(|s| s < 1.0));
}

#[test]
fn malformed_ros_arguments_are_refused_naming_them() {
    let dir = scratch("bad-ros-args");
    let bad_file = dir.join("bad.yaml");
    std::fs::write(&bad_file, "bad-node:\n  ros__parameters:\n    steps: 3\n").unwrap();
    let bad_file = bad_file.display().to_string();
    for (args, says) in [
        (vec!["-r", "__ns:=arm1"], "__ns:=arm1"),
        (vec!["-r", "__ns:=/arm1/"], "must not end with a '/'"),
        (vec!["-r", "__ns:=/arm1//x"], "__ns:=/arm1//x"),
        (vec!["-r", "__node:=2nd"], "__node:=2nd"),
        (vec!["-r", "__node:=my-node"], "__node:=my-node"),
        (vec!["-r", "image"], "-r image"),
        (vec!["-r", "sight/task:=/a//b"], "sight/task:=/a//b"),
        (vec!["-r"], "trailing -r"),
        (vec!["--log-level", "loud"], "'loud'"),
        (vec!["--log-level", ":=info"], ":=info"),
        (vec!["-p", "use_sim_time:=maybe"], "use_sim_time"),
        (vec!["-p", "stepz:=3"], "unknown parameter 'stepz'"),
        (vec!["-e", "relative"], "enclave 'relative'"),
        (vec!["--params-file", &bad_file], "bad-node"),
        (vec!["--frobnicate"], "'--frobnicate'"),
        (vec!["-p", "image_topic:=~camera"], "image_topic"),
    ] {
        let mut full = vec!["node", "--ros-args"];
        full.extend(args.iter().copied());
        let t0 = Instant::now();
        let out = sight(&full);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?} should name '{says}': {err}");
        assert!(!err.contains("panicked"), "{err}");
        // Refused before the model loads.
        assert!(t0.elapsed() < Duration::from_secs(5), "{args:?}");
    }
}

#[test]
fn params_files_apply_by_node_name_as_rclcpp_applies_them() {
    use sight::ros::params::resolve;
    let dir = scratch("params-by-node");
    let f = dir.join("bringup.yaml");
    // A bringup file for several nodes: /** for all, others' sections, a wildcard namespace.
    std::fs::write(
        &f,
        "/**:\n  ros__parameters:\n    use_sim_time: true\n    robot_description: \"<robot/>\"\n\
         camera_driver:\n  ros__parameters:\n    steps: 99\n    fps: 30\n\
         /arm1/*:\n  ros__parameters:\n    steps: 4\n\
         arm1:\n  anticipator:\n    ros__parameters:\n      samples: 3\n",
    )
    .unwrap();
    let words = |a: &[&str]| a.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let file = f.to_str().unwrap();
    let r = resolve(
        None,
        &words(&[
            "-r",
            "__ns:=/arm1",
            "-r",
            "__node:=anticipator",
            "--params-file",
            file,
        ]),
    )
    .unwrap();
    assert_eq!(r.names.fqn(), "/arm1/anticipator");
    assert!(r.params.use_sim_time);
    assert_eq!((r.params.steps, r.params.samples), (4, 3));
    // The same file for the default /sight_node: only /** applies.
    let r = resolve(None, &words(&["--params-file", file])).unwrap();
    assert!(r.params.use_sim_time);
    assert_eq!(r.params.steps, sight::ros::params::Params::default().steps);
    // -p after the file wins over its /** value; a node-prefixed -p for another node does not apply.
    let r = resolve(
        None,
        &words(&[
            "--params-file",
            file,
            "-p",
            "use_sim_time:=false",
            "-p",
            "other:steps:=7",
        ]),
    )
    .unwrap();
    assert!(!r.params.use_sim_time);
    assert_eq!(r.params.steps, sight::ros::params::Params::default().steps);
    // An unknown parameter in this node's own section is a typo, and refused.
    std::fs::write(&f, "/arm1/anticipator:\n  ros__parameters:\n    stepz: 3\n").unwrap();
    let e = format!(
        "{:#}",
        resolve(
            None,
            &words(&[
                "-r",
                "__ns:=/arm1",
                "-r",
                "__node:=anticipator",
                "--params-file",
                file
            ])
        )
        .unwrap_err()
    );
    assert!(e.contains("stepz") && e.contains("bringup.yaml"), "{e}");
    // Log levels: the node's logger name is arm1.anticipator.
    let r = resolve(
        None,
        &words(&[
            "-r",
            "__ns:=/arm1",
            "-r",
            "__node:=anticipator",
            "--log-level",
            "warn",
            "--log-level",
            "arm1:=debug",
        ]),
    )
    .unwrap();
    assert_eq!(r.names.logger_name(), "arm1.anticipator");
    assert_eq!(r.log_level(), Some(sight::ros::names::LogLevel::Debug));
}

#[test]
fn log_level_sets_what_the_node_prints() {
    // The start-up line is logged at info on the node's logger (sight_node): --log-level warn
    // hides it, a logger-specific sight_node:=info brings it back.
    let run = |extra: &[&str]| {
        let mut a: Vec<String> = [
            "node",
            "--ros-args",
            "-p",
            "domain_id:=164",
            "-p",
            "loopback_only:=true",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        a.extend(extra.iter().map(|s| s.to_string()));
        let mut node = start_node(&a, &[], false);
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(4) && node.alive() {
            std::thread::sleep(Duration::from_millis(50));
        }
        // SAFETY: signalling our own child.
        unsafe { libc::kill(node.child().id() as i32, libc::SIGTERM) };
        let status = node.child().wait().unwrap();
        let out = node.finish();
        assert!(status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let quiet = run(&["--log-level", "warn"]);
    assert!(!quiet.contains("on domain 164"), "{quiet}");
    assert!(!quiet.contains("INFO"), "{quiet}");
    let node_info = run(&["--log-level", "warn", "--log-level", "sight_node:=info"]);
    assert!(
        node_info.contains("/sight_node on domain 164"),
        "{node_info}"
    );
}

#[test]
fn use_sim_time_measures_hint_ages_on_clock() {
    let model = root().join("models/default");
    let args: Vec<String> = [
        "node",
        "--ros-args",
        "-p",
        "domain_id:=165",
        "-p",
        "loopback_only:=true",
        "-p",
        &format!("checkpoint:={}", model.display()),
        "-p",
        "steps:=2",
        "-p",
        "use_sim_time:=true",
        "-p",
        "hint_max_age:=1.0",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let node = start_node(&args, &[], false);
    let (v, node_err) = common::peer_against(node, "clock_peer.py", &["165"]);
    assert!(node_err.contains("time from /clock"), "{node_err}");
    // A pose 0 s old on /clock anchors the answer; 4 s old on /clock (0.4 s on the wall) is
    // stale; 0 s on /clock but 1.5 s on the wall is fresh: ages are /clock's.
    assert_eq!(v["fresh"]["anchor"], "camera", "{v}");
    assert_eq!(v["fresh"]["frame_id"], "camera_optical", "{v}");
    assert_eq!(v["sim_stale"]["anchor"], "nominal_depth", "{v}");
    assert_eq!(v["wall_stale"]["anchor"], "camera", "{v}");
}

#[test]
fn replay_with_use_sim_time_writes_clock_from_the_bag_times() {
    let dir = scratch("replay-clock");
    let out_bag = dir.join("out");
    let out = sight(&[
        "replay",
        "bags/demo",
        "--out",
        out_bag.to_str().unwrap(),
        "--every",
        "1000",
        "--ros-args",
        "-p",
        "use_sim_time:=true",
        "-p",
        "steps:=2",
    ]);
    common::ok(&out);
    let input = sight::bag::read(&root().join("bags/demo")).unwrap();
    let mut times: Vec<u64> = input.messages.iter().map(|m| m.log_time).collect();
    times.dedup();
    // Read back by an independent reader (rosbags, with its own rosgraph_msgs/Clock).
    let peer = common::run_peer("rosbags_peer.py", &["read", out_bag.to_str().unwrap()]);
    let msgs: Vec<serde_json::Value> = String::from_utf8_lossy(&peer.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let clocks: Vec<&serde_json::Value> = msgs.iter().filter(|m| m["topic"] == "/clock").collect();
    assert_eq!(
        clocks.len(),
        times.len(),
        "one /clock per input message time"
    );
    for (c, t) in clocks.iter().zip(&times) {
        assert_eq!(c["type"], "rosgraph_msgs/msg/Clock");
        assert_eq!(c["time"].as_u64(), Some(*t));
        let ns = c["msg"]["clock"]["sec"].as_u64().unwrap() * 1_000_000_000
            + c["msg"]["clock"]["nanosec"].as_u64().unwrap();
        assert_eq!(ns, *t, "/clock carries the bag's time");
    }
    // Without use_sim_time, no /clock.
    let plain = dir.join("plain");
    common::ok(&sight(&[
        "replay",
        "bags/demo",
        "--out",
        plain.to_str().unwrap(),
        "--every",
        "1000",
        "--ros-args",
        "-p",
        "steps:=2",
    ]));
    assert!(
        !sight::bag::read(&plain)
            .unwrap()
            .topics
            .iter()
            .any(|t| t.name == "/clock")
    );
}

#[test]
fn a_best_effort_wrist_pose_from_compiled_cyclone_dds_anchors_the_answer() {
    // Cyclone DDS C (compiled, Debian's cyclonedds-dev) publishes the wrist pose best effort, as
    // pose estimators commonly do; a reliable subscription would never match it.
    let peer = common::peer_binary("cyclone_c", "cyclone");
    let model = root().join("models/default");
    let args: Vec<String> = [
        "node",
        "--ros-args",
        "-p",
        "domain_id:=166",
        "-p",
        "loopback_only:=true",
        "-p",
        &format!("checkpoint:={}", model.display()),
        "-p",
        "steps:=2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let node = start_node(&args, &[], false);
    let out = Command::new(peer)
        .args(["166", "2"])
        .env("SIGHT_PEER_WRIST", "best_effort")
        .output()
        .unwrap();
    let node_err = String::from_utf8_lossy(&node.finish().stderr).into_owned();
    assert!(
        out.status.success(),
        "peer: {}\nnode: {node_err}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for r in v["requests"].as_array().unwrap() {
        let t = &r["trajectories"]["summary"];
        assert_eq!(t["info"]["anchor"], "camera", "{v}");
        assert_eq!(t["frame_id"], "camera_color_optical_frame", "{v}");
    }
}
