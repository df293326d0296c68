//! TF, the planner's standard messages, late subscribers and markers, against implementations
//! no one here wrote: a Python Cyclone DDS peer with tf2_ros's QoS, and RViz 2's marker rules
//! (`MarkerCommon::processMessage`) applied to a replayed `bags/demo`.

mod common;

use common::scratch;
use nalgebra::{Isometry3, Point3, Quaternion as Q, Translation3, UnitQuaternion, Vector3 as V3};
use serde_json::Value;
use sight::ros::types::*;
use std::collections::BTreeMap;
use std::path::PathBuf;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn v3(v: &Value) -> V3<f64> {
    let a: Vec<f64> = v
        .as_array()
        .unwrap_or_else(|| panic!("not a vector: {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    V3::new(a[0], a[1], a[2])
}

fn iso(t: &Value) -> Isometry3<f64> {
    let r: Vec<f64> = t["rotation"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    Isometry3::from_parts(
        Translation3::from(v3(&t["translation"])),
        UnitQuaternion::from_quaternion(Q::new(r[3], r[0], r[1], r[2])),
    )
}

fn close(a: V3<f64>, b: V3<f64>, what: &str) {
    assert!((a - b).norm() < 1e-6, "{what}: {a:?} != {b:?}");
}

#[test]
fn node_publishes_its_frame_on_tf_transforms_wrist_poses_and_keeps_the_last_answer() {
    // Test-only domain 181, every participant on 127.0.0.1.
    let domain = "181";
    let node = common::node_command(domain, &["-p", "steps:=3", "-p", "target_frame:=base_link"])
        .spawn()
        .unwrap();
    let node = common::Killed::new(node);
    let (v, node_err) = common::peer_against(node, "tf_peer.py", &[domain]);
    let got = &v["got"];
    let (s1, s2) = ("1700000001", "1700000003");

    // 1. Unanchored: the answer is in sight_wrist_origin and says how that frame was placed ...
    let a1 = &got["answers"][s1];
    assert_eq!(a1["frame_id"], "sight_wrist_origin", "{v}");
    assert_eq!(a1["anchor"], "nominal_depth", "{v}");
    close(v3(&a1["wrist0"]), V3::zeros(), "unanchored first wrist");
    // ... and /tf resolves that frame to the image's, at the answer's stamp: on the ray through
    // the detection's pixel (96, 40) of the 128 x 128 image at the nominal 0.36 m, 60 deg fov.
    let tfs: Vec<&Value> = got["tf"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["child"] == "sight_wrist_origin")
        .collect();
    assert_eq!(tfs.len(), 2, "one /tf per unanchored answer: {v}");
    let t = tfs[0];
    assert_eq!(t["parent"], "camera_color_optical_frame", "{t}");
    assert_eq!(
        t["stamp"],
        serde_json::json!([1700000001, 250000000]),
        "{t}"
    );
    let f = 64.0 / (1.05f64 / 2.0).tan();
    let origin = V3::new((96.0 - 64.0) / f * 0.36, (40.0 - 64.0) / f * 0.36, 0.36);
    close(
        v3(&t["translation"]),
        origin,
        "the wrist origin in the camera",
    );
    let wrist_in_camera = iso(t) * Point3::from(v3(&a1["wrist0"]));
    close(
        wrist_in_camera.coords,
        origin,
        "the first wrist through /tf",
    );
    // With the camera's CameraInfo (fx = fy = 100, cx = 60, cy = 70), its intrinsics place it.
    let t = tfs[1];
    assert_eq!(
        t["stamp"],
        serde_json::json!([1700000002, 250000000]),
        "{t}"
    );
    assert_eq!(got["answers"]["1700000002"]["anchor"], "nominal_depth");
    let origin = V3::new(
        (96.0 - 60.0) / 100.0 * 0.36,
        (40.0 - 70.0) / 100.0 * 0.36,
        0.36,
    );
    close(
        v3(&t["translation"]),
        origin,
        "the wrist origin from CameraInfo",
    );

    // The MultiDOFJointTrajectory: one point per answer frame, time-parameterised, in the
    // answer's frame, a transform per wrist and object part.
    let frames = a1["frames"].as_u64().unwrap();
    let period = a1["period_ns"].as_u64().unwrap();
    let j1 = &got["joint"][s1];
    assert_eq!(j1["frame_id"], "sight_wrist_origin", "{j1}");
    assert_eq!(j1["points"].as_u64(), Some(frames), "{j1}");
    assert!(frames > 100, "{frames}");
    let names = j1["joint_names"].as_array().unwrap();
    assert_eq!(names[0], "right_wrist", "{j1}");
    assert!(names.contains(&"object_base".into()), "{j1}");
    assert_eq!(
        j1["transforms_per_point"],
        serde_json::json!([names.len()]),
        "{j1}"
    );
    let tfs_ns: Vec<u64> = j1["time_from_start_ns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    assert!(
        tfs_ns
            .iter()
            .enumerate()
            .all(|(i, t)| *t == i as u64 * period),
        "time_from_start is not f * frame_period: {tfs_ns:?}"
    );
    close(
        v3(&j1["first"][0]),
        v3(&a1["wrist0"]),
        "joint 0 = right wrist",
    );
    let i_base = names.iter().position(|n| n == "object_base").unwrap();
    close(v3(&j1["first"][i_base]), v3(&a1["base0"]), "object_base");
    let p1 = &got["paths"][s1];
    assert_eq!(p1["poses"].as_u64(), Some(frames), "{p1}");
    assert_eq!(p1["frame_id"], "sight_wrist_origin", "{p1}");

    // 2. A wrist pose in `tracker`, connected to the camera only by /tf_static, anchors the
    // answer, which target_frame expresses in base_link: its first wrist is the pose's position
    // seen from base_link.
    let statics = v["statics"].as_array().unwrap();
    let tracker = statics.iter().find(|s| s["child"] == "tracker").unwrap();
    let want = iso(tracker) * Point3::new(0.05, 0.02, 0.30);
    let a2 = &got["answers"][s2];
    assert_eq!(a2["anchor"], "camera", "{v}\nnode: {node_err}");
    assert_eq!(a2["frame_id"], "base_link", "{v}");
    close(
        v3(&a2["wrist0"]),
        want.coords,
        "anchored first wrist in base_link",
    );
    let j2 = &got["joint"][s2];
    assert_eq!(j2["frame_id"], "base_link", "{j2}");
    assert_eq!(j2["points"].as_u64(), Some(frames), "{j2}");
    close(
        v3(&j2["first"][0]),
        want.coords,
        "joint trajectory of the anchored answer",
    );
    close(
        v3(&got["paths"][s2]["first"]),
        want.coords,
        "right wrist path",
    );

    // 3. A wrist pose in a frame a best-effort /tf writer moves, stamped halfway between two
    // samples: placed with the interpolated transform (x 0.1 m, yaw 45 deg, as tf2's slerp).
    let half = Isometry3::from_parts(
        Translation3::new(0.1, 0.0, 0.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_4),
    );
    let want = half * Point3::new(0.10, 0.0, 0.30);
    let a3 = &got["answers"]["1700000004"];
    assert_eq!(a3["anchor"], "camera", "{v}\nnode: {node_err}");
    close(
        v3(&a3["wrist0"]),
        want.coords,
        "wrist through an interpolated /tf",
    );

    // 4. Readers created after the last answer still get it (transient local, depth 1).
    let last = serde_json::json!([1700000004, 250000000]);
    assert_eq!(v["late"]["trajectories"], last, "{v}");
    assert_eq!(v["late"]["markers"], last, "{v}");
}

/// RViz 2's marker display (rviz_default_plugins marker_common.cpp): markers keyed by (ns, id);
/// ADD replaces, DELETE removes one, DELETEALL removes the namespace `ns` or, when `ns` is
/// empty, every marker. An array with a repeated (ns, id) is flagged as an error.
#[derive(Default)]
struct Rviz {
    shown: BTreeMap<(String, i32), (i32, u32)>,
}

impl Rviz {
    fn apply(&mut self, a: &MarkerArray) -> Result<(), String> {
        let mut seen = std::collections::BTreeSet::new();
        for m in &a.markers {
            if !seen.insert((m.ns.clone(), m.id)) {
                return Err(format!("duplicate marker ({}, {})", m.ns, m.id));
            }
        }
        for m in &a.markers {
            let key = (m.ns.clone(), m.id);
            match m.action {
                0 => {
                    self.shown
                        .insert(key, (m.header.stamp.sec, m.header.stamp.nanosec));
                }
                2 => {
                    self.shown.remove(&key);
                }
                3 if m.ns.is_empty() => self.shown.clear(),
                3 => self.shown.retain(|(ns, _), _| *ns != m.ns),
                other => return Err(format!("unknown action {other}")),
            }
        }
        Ok(())
    }
}

#[test]
fn replayed_demo_markers_replace_the_last_answer_under_rviz_rules() {
    let dir = scratch("ros-tf-replay");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_sight"))
        .current_dir(root())
        .args([
            "replay",
            "bags/demo",
            "--out",
            dir.join("bag").to_str().unwrap(),
            "--ros-args",
            "-p",
            "steps:=2",
        ])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "replay failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bag = sight::bag::read(&dir.join("bag")).unwrap();
    let arrays: Vec<MarkerArray> = bag
        .messages
        .iter()
        .filter(|m| m.topic == "/sight/markers")
        .map(|m| sight::bag::decode::<MarkerArray>(&m.data, "/sight/markers").unwrap())
        .collect();
    assert_eq!(arrays.len(), 11, "one MarkerArray per demo image");
    let mut rviz = Rviz::default();
    let mut hands = std::collections::BTreeSet::new();
    for (i, a) in arrays.iter().enumerate() {
        rviz.apply(a).unwrap_or_else(|e| panic!("answer {i}: {e}"));
        let stamp = &a.markers[0].header.stamp;
        let adds = a.markers.iter().filter(|m| m.action == 0).count();
        // Exactly this answer's markers are on screen: none of an earlier answer survives.
        let stale: Vec<_> = rviz
            .shown
            .iter()
            .filter(|(_, s)| **s != (stamp.sec, stamp.nanosec))
            .map(|(k, _)| k.clone())
            .collect();
        assert!(
            stale.is_empty(),
            "answer {i} leaves stale markers {stale:?}"
        );
        assert_eq!(rviz.shown.len(), adds, "answer {i}");
        for m in &a.markers {
            // A viewer on another machine draws everything: no file reference at all.
            assert!(
                m.mesh_resource.is_empty() && m.mesh_file.filename.is_empty(),
                "answer {i}: mesh URI {:?}",
                m.mesh_resource
            );
            hands.insert(m.ns.clone());
        }
        // The retrieved object is drawn: its triangles, in the part's frame.
        assert!(
            a.markers
                .iter()
                .any(|m| m.r#type == 11 && m.points.len() >= 3),
            "answer {i}: no TRIANGLE_LIST"
        );
    }
    assert!(hands.contains("sight/hand0") && hands.contains("sight/object0"));
}
