//! The ROS 2 environment (`ROS_DOMAIN_ID`, `ROS_AUTOMATIC_DISCOVERY_RANGE`, `ROS_LOCALHOST_ONLY`)
//! against parameters, and the node joining the domain the environment names; and the compact
//! markers (the retrieved mesh's triangles once, no file reference).

mod common;

use sight::ros::params::{Params, resolve_with_env};
use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn args(a: &[&str]) -> Vec<String> {
    a.iter().map(|s| s.to_string()).collect()
}

/// Resolves `ros_args` with exactly the environment `env`.
fn with_env(env: &[(&str, &str)], ros_args: &[&str]) -> anyhow::Result<Params> {
    let env: Vec<(String, String)> = env
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    let var = move |name: &str| env.iter().find(|(k, _)| k == name).map(|(_, v)| v.clone());
    resolve_with_env(None, &args(ros_args), &var).map(|r| r.params)
}

#[test]
fn ros_environment_sets_defaults_and_parameters_win() {
    let p = with_env(&[], &[]).unwrap();
    assert_eq!((p.domain_id, p.loopback_only), (0, false));
    let p = with_env(&[("ROS_DOMAIN_ID", "65")], &[]).unwrap();
    assert_eq!((p.domain_id, p.loopback_only), (65, false));
    // Empty means unset, as in rcl.
    assert_eq!(
        with_env(&[("ROS_DOMAIN_ID", "")], &[]).unwrap().domain_id,
        0
    );
    // -p wins over the environment.
    let p = with_env(&[("ROS_DOMAIN_ID", "65")], &["-p", "domain_id:=7"]).unwrap();
    assert_eq!(p.domain_id, 7);
    // A params file wins too.
    let dir = common::scratch("ros-env");
    let file = dir.join("p.yaml");
    std::fs::write(&file, "sight_node:\n  ros__parameters:\n    domain_id: 9\n").unwrap();
    let var = |name: &str| (name == "ROS_DOMAIN_ID").then(|| "65".to_string());
    assert_eq!(
        resolve_with_env(Some(&file), &[], &var)
            .unwrap()
            .params
            .domain_id,
        9
    );
    // Jazzy's and the older localhost switch both mean loopback; -p can turn it off again.
    for env in [
        ("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST"),
        ("ROS_LOCALHOST_ONLY", "1"),
    ] {
        assert!(with_env(&[env], &[]).unwrap().loopback_only, "{env:?}");
        assert!(
            !with_env(&[env], &["-p", "loopback_only:=false"])
                .unwrap()
                .loopback_only
        );
    }
    for env in [
        ("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET"),
        ("ROS_AUTOMATIC_DISCOVERY_RANGE", "SYSTEM_DEFAULT"),
        ("ROS_LOCALHOST_ONLY", "0"),
    ] {
        assert!(!with_env(&[env], &[]).unwrap().loopback_only, "{env:?}");
    }
    // Bad values name the variable.
    for (env, says) in [
        (("ROS_DOMAIN_ID", "sixty"), "ROS_DOMAIN_ID 'sixty'"),
        (("ROS_DOMAIN_ID", "233"), "ROS_DOMAIN_ID '233'"),
        (
            ("ROS_AUTOMATIC_DISCOVERY_RANGE", "OFF"),
            "ROS_AUTOMATIC_DISCOVERY_RANGE 'OFF'",
        ),
        (("ROS_LOCALHOST_ONLY", "yes"), "ROS_LOCALHOST_ONLY 'yes'"),
    ] {
        let e = format!("{:#}", with_env(&[env], &[]).unwrap_err());
        assert!(e.contains(says), "{e}");
    }
}

/// Runs `sight node` with `env` and `ros_args` (no loopback_only: the environment decides), and
/// the Python Cyclone DDS peer on `peer_domain`, both inside a fresh network namespace that
/// holds only `lo`, so a node that is not bound to loopback reaches no one else. Returns the
/// peer's JSON.
fn node_and_peer_in_netns(
    env: &[(&str, &str)],
    ros_args: &[&str],
    peer_domain: u16,
) -> serde_json::Value {
    let mut node_cmd = format!("exec {} node --ros-args", env!("CARGO_BIN_EXE_sight"));
    for a in ros_args {
        node_cmd.push(' ');
        node_cmd.push_str(a);
    }
    let script = format!(
        "ip link set lo up || exit 97\n\
         {node_cmd} > \"$NODE_LOG\" 2>&1 &\n\
         node=$!\n\
         {python} {peer} {peer_domain} 1 128\n\
         status=$?\n\
         kill $node\n\
         wait $node\n\
         exit $status",
        python = common::python().display(),
        peer = root().join("tests/peers/markers_peer.py").display(),
    );
    let log = common::scratch(&format!("ros-env-{peer_domain}")).join("node.log");
    let out = Command::new("unshare")
        .args(["-n", "sh", "-c", &script])
        .current_dir(root())
        .envs(env.iter().copied())
        .env("NODE_LOG", &log)
        .env("RUST_LOG", "info")
        .output()
        .expect("run unshare (util-linux)");
    let node_log = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(
        out.status.success(),
        "peer on domain {peer_domain} failed ({}): {}\nnode: {node_log}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let mut v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v["node_log"] = node_log.into();
    v
}

#[test]
fn node_joins_the_domain_of_ros_domain_id_and_p_overrides_it() {
    // ROS_DOMAIN_ID alone (test domain 101): the node joins 101, on every interface of a
    // namespace that has only lo.
    let v = node_and_peer_in_netns(&[("ROS_DOMAIN_ID", "101")], &[], 101);
    let r = &v["requests"][0];
    assert_eq!(r["answer"], true, "{v}");
    // The markers carry the retrieved mesh's triangles once (TRIANGLE_LIST, 11) and name no
    // file, so a viewer on another machine draws the object too.
    assert_eq!(r["markers"], true, "{v}");
    assert!(
        r["marker_types"].as_array().unwrap().contains(&11.into()),
        "{v}"
    );
    assert_eq!(r["mesh_resources"], serde_json::json!([]), "{v}");
    assert!(r["marker_bytes"].as_u64().unwrap() < 150_000, "{v}");
    assert!(
        v["node_log"]
            .as_str()
            .unwrap()
            .contains("sight_node on domain 101:"),
        "{v}"
    );
    // -p domain_id wins over ROS_DOMAIN_ID (102): the peer on 103 gets the answer.
    let v = node_and_peer_in_netns(&[("ROS_DOMAIN_ID", "102")], &["-p", "domain_id:=103"], 103);
    assert_eq!(v["requests"][0]["answer"], true, "{v}");
    assert!(
        v["node_log"]
            .as_str()
            .unwrap()
            .contains("sight_node on domain 103:"),
        "{v}"
    );
    // ROS_LOCALHOST_ONLY=1 binds the node to loopback (the log says so).
    let v = node_and_peer_in_netns(
        &[("ROS_DOMAIN_ID", "104"), ("ROS_LOCALHOST_ONLY", "1")],
        &[],
        104,
    );
    assert_eq!(v["requests"][0]["answer"], true, "{v}");
    assert!(
        v["node_log"]
            .as_str()
            .unwrap()
            .contains("sight_node on domain 104 (loopback):"),
        "{v}"
    );
}
