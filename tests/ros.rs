//! The ROS 2 side: message definitions against the Rust types, CDR decoded by an independent
//! implementation (Python rosbags), bags both ways, parameters, image decoding, and the node
//! answering an independent DDS implementation (Python Cyclone DDS) on loopback.

mod common;

use common::{run_peer, scratch, sight};
use sight::bag::{BagWriter, decode, encode, read};
use sight::ros::defs::{DEFINITIONS, parse_fields};
use sight::ros::types::*;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn fields_of<T: RosMessage>() -> (&'static str, Vec<(String, String)>) {
    (
        T::NAME,
        T::fields()
            .into_iter()
            .map(|(n, t)| (n.to_string(), t))
            .collect(),
    )
}

fn all_types() -> Vec<(&'static str, Vec<(String, String)>)> {
    vec![
        fields_of::<Time>(),
        fields_of::<Duration>(),
        fields_of::<Header>(),
        fields_of::<StringMsg>(),
        fields_of::<ColorRgba>(),
        fields_of::<Point>(),
        fields_of::<Vector3>(),
        fields_of::<Quaternion>(),
        fields_of::<Pose>(),
        fields_of::<PoseStamped>(),
        fields_of::<PoseWithCovariance>(),
        fields_of::<Image>(),
        fields_of::<CompressedImage>(),
        fields_of::<Point2D>(),
        fields_of::<Pose2D>(),
        fields_of::<BoundingBox2D>(),
        fields_of::<ObjectHypothesis>(),
        fields_of::<ObjectHypothesisWithPose>(),
        fields_of::<Detection2D>(),
        fields_of::<Detection2DArray>(),
        fields_of::<UvCoordinate>(),
        fields_of::<MeshFile>(),
        fields_of::<Marker>(),
        fields_of::<MarkerArray>(),
        fields_of::<KeyValue>(),
        fields_of::<DiagnosticStatus>(),
        fields_of::<DiagnosticArray>(),
        fields_of::<ClockMsg>(),
        fields_of::<HandTrajectory>(),
        fields_of::<ObjectTrajectory>(),
        fields_of::<HoiSample>(),
        fields_of::<InferenceInfo>(),
        fields_of::<HoiTrajectories>(),
        fields_of::<Transform>(),
        fields_of::<TransformStamped>(),
        fields_of::<TfMessage>(),
        fields_of::<Twist>(),
        fields_of::<MultiDofJointTrajectoryPoint>(),
        fields_of::<MultiDofJointTrajectory>(),
        fields_of::<NavPath>(),
        fields_of::<RegionOfInterest>(),
        fields_of::<CameraInfo>(),
    ]
}

#[test]
fn msg_files_match_the_rust_types() {
    let types = all_types();
    // Every definition has a Rust mirror with the same fields, names, types and order.
    for (name, text) in DEFINITIONS {
        let pkg = name.split('/').next().unwrap();
        let parsed: Vec<(String, String)> = parse_fields(pkg, text)
            .unwrap()
            .into_iter()
            .map(|f| (f.name, f.ty))
            .collect();
        let rust = types
            .iter()
            .find(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("no Rust type for {name}"));
        assert_eq!(&parsed, &rust.1, "{name}");
    }
    // The interface package: every .msg file on disk is a known type and listed in CMakeLists.txt.
    let pkg = root().join("msg/sight_msgs");
    let cmake = std::fs::read_to_string(pkg.join("CMakeLists.txt")).unwrap();
    let mut files: Vec<String> = std::fs::read_dir(pkg.join("msg"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    let ours: Vec<&&str> = types
        .iter()
        .map(|(n, _)| n)
        .filter(|n| n.starts_with("sight_msgs/"))
        .collect();
    assert_eq!(files.len(), ours.len());
    for f in &files {
        let stem = f.trim_end_matches(".msg");
        let text = std::fs::read_to_string(pkg.join("msg").join(f)).unwrap();
        let parsed: Vec<(String, String)> = parse_fields("sight_msgs", &text)
            .unwrap()
            .into_iter()
            .map(|f| (f.name, f.ty))
            .collect();
        let rust = types
            .iter()
            .find(|(n, _)| *n == format!("sight_msgs/msg/{stem}"))
            .unwrap_or_else(|| panic!("{f} has no Rust type"));
        assert_eq!(parsed, rust.1, "{f}");
        assert!(
            cmake.contains(&format!("\"msg/{f}\"")),
            "CMakeLists.txt does not list msg/{f}"
        );
    }
}

fn pose(x: f64) -> Pose {
    Pose {
        position: Point {
            x,
            y: -x,
            z: 2.0 * x,
        },
        orientation: Quaternion {
            x: 0.0,
            y: 0.6,
            z: 0.0,
            w: 0.8,
        },
    }
}

fn sample_trajectories() -> HoiTrajectories {
    let hand = HandTrajectory {
        side: "right".into(),
        wrist: vec![pose(0.1), pose(0.2)],
        joint_rotations: (0..30)
            .map(|i| Quaternion {
                x: i as f64 * 0.01,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            })
            .collect(),
        joints: (0..42)
            .map(|i| Point {
                x: i as f64 * 0.001,
                y: 0.5,
                z: -0.25,
            })
            .collect(),
        betas: vec![0.5; 10],
    };
    HoiTrajectories {
        header: Header {
            stamp: Time {
                sec: 1_700_000_000,
                nanosec: 123,
            },
            frame_id: "camera_color_optical_frame".into(),
        },
        task: "pour kettle".into(),
        frame_period: Duration {
            sec: 0,
            nanosec: 133_333_333,
        },
        frames: 2,
        samples: vec![HoiSample {
            hands: vec![hand],
            object: ObjectTrajectory {
                base: vec![pose(0.3), pose(0.4)],
                moving: vec![],
                mesh_id: "kettle_003".into(),
                mesh_uri: "file:///m.obj".into(),
                category: "kettle".into(),
                retrieval_score: 0.875,
            },
            max_penetration: 0.0025,
        }],
        info: InferenceInfo {
            sampler: "ddim".into(),
            steps: 20,
            cfg_scale: 2.5,
            guidance: "retrieved".into(),
            guidance_scale: 7.0,
            latency: 0.5,
            dropped_images: 3,
            anchor: "camera".into(),
            matched_task: "pour kettle".into(),
            task_score: 0.8,
        },
    }
}

/// Recursive equality of JSON values with a tolerance for numbers (f32 fields print differently).
fn same(a: &serde_json::Value, b: &serde_json::Value, path: &str) {
    use serde_json::Value::*;
    match (a, b) {
        (Number(x), Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!(
                (x - y).abs() <= 1e-6 * (1.0 + x.abs()),
                "{path}: {x} vs {y}"
            );
        }
        (Bool(x), Number(y)) | (Number(y), Bool(x)) => {
            assert_eq!(*x as i64 as f64, y.as_f64().unwrap(), "{path}")
        }
        (Array(x), Array(y)) => {
            assert_eq!(x.len(), y.len(), "{path}: lengths");
            x.iter()
                .zip(y)
                .enumerate()
                .for_each(|(i, (p, q))| same(p, q, &format!("{path}[{i}]")));
        }
        (Object(x), Object(y)) => {
            let mut kx: Vec<_> = x.keys().collect();
            let mut ky: Vec<_> = y.keys().collect();
            kx.sort();
            ky.sort();
            assert_eq!(kx, ky, "{path}: fields");
            x.iter()
                .for_each(|(k, v)| same(v, &y[k], &format!("{path}.{k}")));
        }
        _ => assert_eq!(a, b, "{path}"),
    }
}

#[test]
fn rosbags_decodes_every_message_the_rust_side_writes() {
    let dir = scratch("rosbags-decode");
    let bag = dir.join("out");
    let traj = sample_trajectories();
    let markers = sight::ros::markers::markers(&traj.header, &[], &[], &[], 3);
    let mut marker = markers.markers[0].clone();
    marker.points = vec![Point {
        x: 1.0,
        y: 2.0,
        z: 3.0,
    }];
    marker.colors = vec![ColorRgba {
        r: 0.25,
        g: 0.5,
        b: 0.75,
        a: 1.0,
    }];
    marker.r#type = 11;
    let markers = MarkerArray {
        markers: vec![markers.markers[0].clone(), marker],
    };
    let det = Detection2DArray {
        header: traj.header.clone(),
        detections: vec![Detection2D {
            header: traj.header.clone(),
            results: vec![ObjectHypothesisWithPose {
                hypothesis: ObjectHypothesis {
                    class_id: "right_hand".into(),
                    score: 0.9,
                },
                pose: PoseWithCovariance {
                    pose: pose(1.0),
                    covariance: Fixed(std::array::from_fn(|i| i as f64)),
                },
            }],
            bbox: BoundingBox2D {
                center: Pose2D {
                    position: Point2D { x: 10.5, y: 20.25 },
                    theta: 0.1,
                },
                size_x: 30.0,
                size_y: 40.0,
            },
            id: "7".into(),
        }],
    };
    let diag = DiagnosticArray {
        header: traj.header.clone(),
        status: vec![DiagnosticStatus {
            level: 1,
            name: "n".into(),
            message: "m".into(),
            hardware_id: "h".into(),
            values: vec![KeyValue {
                key: "k".into(),
                value: "v".into(),
            }],
        }],
    };
    let img = sight::ros::image::to_image(
        &image::RgbImage::from_fn(3, 2, |x, y| image::Rgb([x as u8, y as u8, 7])),
        traj.header.clone(),
    );
    let mut w = BagWriter::create(&bag).unwrap();
    w.write("/sight/trajectories", 10, &traj).unwrap();
    w.write("/sight/markers", 11, &markers).unwrap();
    w.write("/hand_detections", 12, &det).unwrap();
    w.write("/diagnostics", 13, &diag).unwrap();
    w.write("/camera/image_raw", 14, &img).unwrap();
    w.write(
        "/hand/wrist_pose",
        15,
        &PoseStamped {
            header: traj.header.clone(),
            pose: pose(0.7),
        },
    )
    .unwrap();
    w.finish().unwrap();
    let out = run_peer("rosbags_peer.py", &["read", bag.to_str().unwrap()]);
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 6);
    let expect = [
        serde_json::to_value(&traj).unwrap(),
        serde_json::to_value(&markers).unwrap(),
        serde_json::to_value(&det).unwrap(),
        serde_json::to_value(&diag).unwrap(),
        serde_json::to_value(&img).unwrap(),
        serde_json::to_value(PoseStamped {
            header: traj.header.clone(),
            pose: pose(0.7),
        })
        .unwrap(),
    ];
    for (l, e) in lines.iter().zip(&expect) {
        let topic = l["topic"].as_str().unwrap();
        // Fixed arrays serialise as JSON arrays on both sides once unwrapped.
        let mut e = e.clone();
        if topic == "/hand_detections" {
            e["detections"][0]["results"][0]["pose"]["covariance"] =
                serde_json::json!((0..36).map(|i| i as f64).collect::<Vec<_>>());
        }
        same(&l["msg"], &e, topic);
    }
    assert_eq!(lines[0]["type"], "sight_msgs/msg/HoiTrajectories");
    // And our own decoder reads back what it wrote.
    let back = read(&bag).unwrap();
    assert_eq!(
        decode::<HoiTrajectories>(&back.messages[0].data, "t").unwrap(),
        traj
    );
}

/// rclcpp's SensorDataQoS as rosbags_peer.py records it (and rosbags reads it back).
fn sensor_data_qos() -> serde_json::Value {
    let inf = serde_json::json!([9223372036u64, 854775807u64]);
    serde_json::json!([{
        "history": "keep_last", "depth": 5, "reliability": "best_effort",
        "durability": "volatile", "deadline": inf, "lifespan": inf,
        "liveliness": "automatic", "liveliness_lease_duration": inf,
    }])
}

/// `rosbags_peer.py qos BAG`: the metadata version and each topic's offered QoS, as rosbags
/// reads them.
fn rosbags_qos(bag: &Path) -> serde_json::Value {
    let out = run_peer("rosbags_peer.py", &["qos", bag.to_str().unwrap()]);
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn reads_mcap_and_sqlite3_bags_written_by_rosbags() {
    let dir = scratch("rosbags-write");
    for (fmt, version) in [
        ("mcap", "9"),
        ("sqlite3", "9"),
        ("mcap", "8"),
        ("sqlite3", "8"),
    ] {
        let bag = dir.join(format!("{fmt}-v{version}"));
        run_peer(
            "rosbags_peer.py",
            &["write", bag.to_str().unwrap(), fmt, version],
        );
        let b = read(&bag).unwrap();
        assert_eq!(b.storage, fmt);
        // The recorded offer is read in both layouts (a list in 9, a YAML string in 8).
        let image_qos = &b.qos["/camera/image_raw"];
        assert_eq!(image_qos.len(), 1, "{fmt} v{version}");
        let q = &image_qos[0];
        assert_eq!(
            (
                q.history,
                q.depth,
                q.reliability,
                q.durability,
                q.liveliness
            ),
            ("keep_last", 5, "best_effort", "volatile", "automatic"),
            "{fmt} v{version}"
        );
        assert_eq!(q.deadline, sight::bag::qos::INFINITE);
        assert!(!b.qos.contains_key("/sight/task"), "recorded without QoS");
        let topics: Vec<(&str, &str, usize)> = b
            .topics
            .iter()
            .map(|t| (t.name.as_str(), t.ty.as_str(), t.count))
            .collect();
        assert_eq!(
            topics,
            vec![
                ("/sight/task", "std_msgs/msg/String", 2),
                ("/camera/image_raw", "sensor_msgs/msg/Image", 1)
            ],
            "{fmt}"
        );
        assert_eq!(
            b.messages.iter().map(|m| m.log_time).collect::<Vec<_>>(),
            vec![1000, 2000, 3000]
        );
        let task: StringMsg = decode(&b.messages[0].data, "task").unwrap();
        assert_eq!(task.data, "pour kettle");
        let img: Image = decode(&b.messages[1].data, "image").unwrap();
        assert_eq!(
            (img.width, img.height, img.encoding.as_str(), img.step),
            (3, 2, "bgr8", 12)
        );
        let rgb = sight::ros::image::from_image(&img).unwrap();
        // bgr8 pixel (x, y) = (b, g, r) = (10x + y, 100 + x, 200 + y).
        assert_eq!(rgb.get_pixel(1, 1).0, [201, 101, 11], "{fmt}");
        assert_eq!(rgb.get_pixel(2, 0).0, [200, 102, 20], "{fmt}");
    }
    // A replay copies the recording with its writers' offer, in metadata format 9, as rosbags
    // reads it (the pipeline may refuse the 3 x 2 image; the copy is what is checked).
    default_model();
    let out = dir.join("replayed");
    let o = sight(&[
        "replay",
        dir.join("sqlite3-v8").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let q = rosbags_qos(&out);
    assert_eq!(q["version"], 9);
    assert_eq!(q["topics"]["/camera/image_raw"], sensor_data_qos());
    assert_eq!(q["topics"]["/sight/task"], serde_json::json!([]));
}

#[test]
fn corrupt_bags_give_clear_errors() {
    let dir = scratch("corrupt-bags");
    let good = dir.join("good");
    let mut w = BagWriter::create(&good).unwrap();
    w.write(
        "/sight/task",
        1,
        &StringMsg {
            data: "pour mug".into(),
        },
    )
    .unwrap();
    let mcap = w.finish().unwrap();
    let bytes = std::fs::read(&mcap).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = format!("{:#}", read(&cut).unwrap_err());
    assert!(
        e.contains("cut.mcap") && (e.contains("MCAP") || e.contains("corrupt")),
        "{e}"
    );
    let junk = dir.join("junk.db3");
    std::fs::write(&junk, b"this is not sqlite").unwrap();
    let e = format!("{:#}", read(&junk).unwrap_err());
    assert!(e.contains("junk.db3") && e.contains("sqlite3"), "{e}");
    let missing = dir.join("missing");
    std::fs::create_dir_all(&missing).unwrap();
    std::fs::write(missing.join("metadata.yaml"), "rosbag2_bagfile_information:\n  version: 8\n  storage_identifier: mcap\n  relative_file_paths: [gone_0.mcap]\n").unwrap();
    let e = format!("{:#}", read(&missing).unwrap_err());
    assert!(
        e.contains("gone_0.mcap") && e.contains("does not exist"),
        "{e}"
    );
    std::fs::write(
        missing.join("metadata.yaml"),
        "rosbag2_bagfile_information: [1, 2]\n",
    )
    .unwrap();
    let e = format!("{:#}", read(&missing).unwrap_err());
    assert!(
        e.contains("metadata.yaml") && e.contains("not a rosbag2 metadata file"),
        "{e}"
    );
    // A message that is not the CDR of its type.
    let e = format!(
        "{:#}",
        decode::<HoiTrajectories>(
            &encode(&StringMsg { data: "x".into() }).unwrap(),
            "/sight/trajectories"
        )
        .unwrap_err()
    );
    assert!(
        e.contains("/sight/trajectories") && e.contains("malformed CDR"),
        "{e}"
    );
    let e = format!("{:#}", decode::<StringMsg>(&[7, 7], "/t").unwrap_err());
    assert!(e.contains("shorter than the CDR header"), "{e}");
    // The CLI says the same and exits 1.
    let out = sight(&["bag", "info", cut.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cut.mcap"));
}

#[test]
fn params_file_and_ros_args() {
    use sight::ros::params::{Params, resolve};
    // The shipped file documents every parameter with its default.
    let shipped = resolve(Some(&root().join("config/sight_node.yaml")), &[]).unwrap();
    assert_eq!(shipped.params, Params::default());
    let args: Vec<String> = [
        "--ros-args",
        "-p",
        "steps:=7",
        "-p",
        "guidance:=false",
        "-p",
        "sight_node:eta:=0.5",
        "-p",
        "detection_class:=right_hand",
        "-r",
        "/camera/image_raw:=/cam/left/image",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let r = resolve(Some(&root().join("config/sight_node.yaml")), &args).unwrap();
    assert_eq!(
        (
            r.params.steps,
            r.params.guidance,
            r.params.eta,
            r.params.detection_class.as_str()
        ),
        (7, false, 0.5, "right_hand")
    );
    assert_eq!(r.topic("/camera/image_raw"), "/cam/left/image");
    // The default (relative) image topic resolves to /camera/image_raw, so the rule applies.
    assert_eq!(r.topic(&r.params.image_topic), "/cam/left/image");
    assert_eq!(r.topic("/sight/task"), "/sight/task");
    let err = |a: &[&str]| {
        format!(
            "{:#}",
            resolve(None, &a.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap_err()
        )
    };
    assert!(err(&["-p", "stepz:=3"]).contains("unknown parameter 'stepz'"));
    assert!(err(&["-p", "steps:=many"]).contains("parameter 'steps'"));
    assert!(err(&["-p", "sampler:=euler"]).contains("sampler 'euler'"));
    assert!(err(&["-r", "/a"]).contains("FROM:=TO"));
    let dir = scratch("params");
    std::fs::write(
        dir.join("p.yaml"),
        "other_node:\n  ros__parameters:\n    steps: 3\n",
    )
    .unwrap();
    // Another node's section is not for this node (rclcpp ignores it too), and not an error.
    assert_eq!(
        resolve(Some(&dir.join("p.yaml")), &[]).unwrap().params,
        Params::default()
    );
    std::fs::write(
        dir.join("q.yaml"),
        "/**:\n  ros__parameters:\n    domain_id: 42\n",
    )
    .unwrap();
    assert_eq!(
        resolve(Some(&dir.join("q.yaml")), &[])
            .unwrap()
            .params
            .domain_id,
        42
    );
}

#[test]
fn image_messages_decode_or_explain() {
    use sight::ros::image::{from_compressed, from_image};
    let rgb =
        image::RgbImage::from_fn(5, 3, |x, y| image::Rgb([(x * 40) as u8, (y * 70) as u8, 9]));
    let header = Header::default();
    let base = sight::ros::image::to_image(&rgb, header.clone());
    let with = |enc: &str, ch: usize, f: &dyn Fn([u8; 3]) -> Vec<u8>| {
        let step = 5 * ch as u32 + 3; // padded rows
        let mut data = Vec::new();
        for y in 0..3 {
            for x in 0..5 {
                data.extend(f(rgb.get_pixel(x, y).0));
            }
            data.extend([0u8; 3]);
        }
        Image {
            encoding: enc.into(),
            step,
            data,
            ..base.clone()
        }
    };
    assert_eq!(from_image(&base).unwrap(), rgb);
    assert_eq!(
        from_image(&with("bgr8", 3, &|p| vec![p[2], p[1], p[0]])).unwrap(),
        rgb
    );
    assert_eq!(
        from_image(&with("rgba8", 4, &|p| vec![p[0], p[1], p[2], 255])).unwrap(),
        rgb
    );
    assert_eq!(
        from_image(&with("bgra8", 4, &|p| vec![p[2], p[1], p[0], 255])).unwrap(),
        rgb
    );
    let mono = from_image(&with("mono8", 1, &|p| vec![p[0]])).unwrap();
    assert_eq!(mono.get_pixel(2, 1).0, [80, 80, 80]);
    let e = from_image(&Image {
        encoding: "yuv422".into(),
        ..base.clone()
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("'yuv422' is not supported"), "{e}");
    let e = from_image(&Image {
        data: vec![0; 10],
        ..base.clone()
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("10 bytes"), "{e}");
    let e = from_image(&Image {
        step: 4,
        ..base.clone()
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("step 4"), "{e}");
    let mut png = Vec::new();
    image::DynamicImage::ImageRgb8(rgb.clone())
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    assert_eq!(
        from_compressed(&CompressedImage {
            header: header.clone(),
            format: "png".into(),
            data: png
        })
        .unwrap(),
        rgb
    );
    let e = from_compressed(&CompressedImage {
        header: header.clone(),
        format: "jpeg".into(),
        data: vec![1, 2, 3],
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("does not decode"), "{e}");
    let e = from_compressed(&CompressedImage {
        header,
        format: "webp".into(),
        data: vec![],
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("'webp'"), "{e}");
}

fn default_model() -> PathBuf {
    let m = root().join("models/default");
    assert!(
        m.join("model.safetensors").exists(),
        "models/default is missing: the embedded default model must be committed"
    );
    m
}

#[test]
fn node_answers_an_independent_dds_implementation_on_loopback() {
    let model = default_model();
    // Test-only domain id; every participant is bound to 127.0.0.1. The task topic is remapped.
    // 256 x 256 images and K = 2 samples: the image and every answer are fragmented on the wire.
    let domain = "110";
    let node = common::node_command(
        domain,
        &[
            "-p",
            &format!("checkpoint:={}", model.display()),
            "-p",
            "steps:=10",
            "-p",
            "samples:=2",
            "-r",
            "/sight/task:=/test/task",
        ],
    )
    .env("RUST_LOG", "warn")
    .spawn()
    .unwrap();
    let node = common::Killed::new(node);
    let (v, _) = common::peer_against(node, "dds_peer.py", &[domain, "/test/task"]);
    let frames = v["frames"].as_u64().unwrap();
    assert_eq!(v["task"], "pour kettle");
    assert!(frames >= 2);
    assert_eq!(
        v["stamp"],
        serde_json::json!([1700000000, 42]),
        "the answer carries its image's stamp"
    );
    assert_eq!(
        v["frame_id"], "sight_wrist_origin",
        "no wrist pose was given"
    );
    assert_eq!(v["info"]["anchor"], "nominal_depth");
    assert_eq!(v["info"]["matched_task"], "pour kettle");
    assert_eq!(v["info"]["task_score"].as_f64(), Some(1.0));
    assert_eq!(v["samples"], 2);
    assert_eq!(v["sides"], serde_json::json!(["right"]));
    assert_eq!(v["wrist"].as_u64().unwrap(), frames);
    assert_eq!(v["joint_rotations"].as_u64().unwrap(), 15 * frames);
    assert_eq!(v["joints"].as_u64().unwrap(), 21 * frames);
    assert_eq!(v["base"].as_u64().unwrap(), frames);
    assert!((v["quat_norm"].as_f64().unwrap() - 1.0).abs() < 1e-6);
    assert_eq!(v["info"]["sampler"], "ddim");
    assert_eq!(v["info"]["steps"], 10);
    assert!(
        !v["mesh_id"].as_str().unwrap().is_empty(),
        "the default database retrieves a mesh"
    );
    // The first wrist joint of a wrist-origin answer is at the origin.
    let j: Vec<f64> = v["first_joint"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert!(j.iter().all(|c| c.abs() < 1e-6), "{j:?}");
    // The two malformed images were rejected, not fatal; the burst was mostly dropped and the
    // newest image of it answered.
    let d = &v["diagnostics"];
    let n = |k: &str| d[k].as_str().unwrap_or("0").parse::<u64>().unwrap();
    assert!(n("rejected_messages") >= 2, "{d}");
    assert_eq!(
        v["last_stamp"],
        serde_json::json!([1700000001, 5]),
        "the newest image of the burst is answered"
    );
    let after = v["answers_after_burst"].as_u64().unwrap();
    assert!(after <= 3, "{after} answers to a burst of 6 images");
    assert!(n("dropped_images") >= 2, "{d}");
    // Every answer's markers and diagnostics arrived too, the first answer's with its stamp.
    let got = &v["received"];
    assert!(got["trajectories"].as_u64().unwrap() >= 2, "{got}");
    assert_eq!(
        got["markers"], got["trajectories"],
        "markers received: {got}"
    );
    assert_eq!(
        got["diagnostics"], got["trajectories"],
        "diagnostics received: {got}"
    );
    let m = &v["first_markers"];
    assert!(
        m["count"].as_u64().is_some_and(|c| c >= 2)
            && m["deleteall_first"] == true
            && m["same_stamp"] == true,
        "the first answer's markers: {m}"
    );
}

#[test]
fn node_refuses_unknown_tasks_and_keeps_answering_the_known_one() {
    let model = default_model();
    // Test-only domain id 120, on loopback.
    let domain = "120";
    let node = common::node_command(
        domain,
        &[
            "-p",
            &format!("checkpoint:={}", model.display()),
            "-p",
            "steps:=3",
        ],
    )
    .env("RUST_LOG", "warn")
    .spawn()
    .unwrap();
    let node = common::Killed::new(node);
    let (v, node_err) = common::peer_against(
        node,
        "task_peer.py",
        &[domain, "please pour the kettle", "a b c d e f"],
    );
    // A paraphrase is answered as the known task it matched, and says so.
    let first = &v["first"];
    assert_eq!(first["task"], "please pour the kettle", "{v}");
    assert_eq!(first["matched_task"], "pour kettle", "{v}");
    assert_eq!(first["task_score"].as_f64(), Some(1.0), "{v}");
    // The unknown task was refused: the next image is still answered as the known one.
    let second = &v["second"];
    assert_eq!(second["task"], "please pour the kettle", "{v}");
    assert_eq!(second["matched_task"], "pour kettle", "{v}");
    assert!(second["frames"].as_u64().is_some_and(|f| f > 1), "{v}");
    let d = &v["diagnostics"];
    let n = |k: &str| {
        d[k].as_str()
            .unwrap_or_else(|| panic!("no {k} in {d}"))
            .parse::<u64>()
            .unwrap()
    };
    assert_eq!(n("unknown_tasks"), 1, "{d}");
    assert_eq!(n("rejected_tasks"), 0, "{d}");
    assert!(n("rejected_messages") >= 1, "{d}");
    // The warning names the text and the known tasks to choose from.
    let warned = node_err
        .lines()
        .find(|l| l.contains("refused a task"))
        .unwrap_or_else(|| panic!("no refusal in the node's log: {node_err}"));
    assert!(
        warned.contains("'a b c d e f'")
            && warned.contains("'pour kettle'")
            && warned.contains("still answering 'please pour the kettle'"),
        "{warned}"
    );
}

fn rosbags_reads(bag: &Path) -> Vec<serde_json::Value> {
    let out = run_peer("rosbags_peer.py", &["read", bag.to_str().unwrap()]);
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn demo_replays_the_recording_into_a_bag_rosbags_opens() {
    default_model();
    let dir = scratch("demo");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_sight"))
        .current_dir(root())
        .args([
            "demo",
            "--out",
            dir.to_str().unwrap(),
            "--ros-args",
            "-p",
            "steps:=10",
        ])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "demo failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let input = read(&root().join("bags/demo")).unwrap();
    let images = input
        .topics
        .iter()
        .find(|t| t.ty == "sensor_msgs/msg/Image")
        .unwrap()
        .count;
    assert!(
        text.contains(&format!("{images} images: {images} answered")),
        "{text}"
    );
    assert!(dir.join("preview.png").exists());
    let msgs = rosbags_reads(&dir.join("bag"));
    let answers: Vec<&serde_json::Value> = msgs
        .iter()
        .filter(|m| m["type"] == "sight_msgs/msg/HoiTrajectories")
        .collect();
    assert_eq!(answers.len(), images);
    assert_eq!(
        msgs.iter()
            .filter(|m| m["type"] == "visualization_msgs/msg/MarkerArray")
            .count(),
        images
    );
    assert_eq!(
        msgs.len(),
        input.messages.len() + 2 * images,
        "inputs are copied beside the answers"
    );
    let tasks: Vec<String> = input
        .messages
        .iter()
        .filter(|m| m.ty == "std_msgs/msg/String")
        .map(|m| decode::<StringMsg>(&m.data, "t").unwrap().data)
        .collect();
    // The schemas embedded in the MCAP alone decode it (mcap-ros2-support, as Foxglove).
    let mcap = std::fs::read_dir(dir.join("bag"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "mcap"))
        .unwrap();
    let out = run_peer("mcap_peer.py", &[mcap.to_str().unwrap()]);
    let m: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // Metadata format 9 with the offer the node makes for its answers (reliable, transient
    // local, keep last 1), as rosbags reads metadata.yaml and as rosbag2's MCAP plugin reads
    // the channels and the file's own `rosbag2` record; the recording's copies keep its
    // (unknown, empty) offer.
    let inf = serde_json::json!([9223372036u64, 854775807u64]);
    let answer = serde_json::json!([{
        "history": "keep_last", "depth": 1, "reliability": "reliable",
        "durability": "transient_local", "deadline": inf, "lifespan": inf,
        "liveliness": "automatic", "liveliness_lease_duration": inf,
    }]);
    let q = rosbags_qos(&dir.join("bag"));
    assert_eq!(q["version"], 9);
    assert_eq!(q["topics"]["/sight/trajectories"], answer);
    assert_eq!(q["topics"]["/sight/markers"], answer);
    assert_eq!(q["topics"]["/camera/image_raw"], serde_json::json!([]));
    let timed = |p: &serde_json::Value, k: &str| {
        serde_json::json!([p[k]["sec"].clone(), p[k]["nsec"].clone()])
    };
    for t in ["/sight/trajectories", "/sight/markers"] {
        let p = &m["qos"][t][0];
        assert_eq!(
            (
                &p["history"],
                &p["depth"],
                &p["reliability"],
                &p["durability"]
            ),
            (
                &serde_json::json!("keep_last"),
                &serde_json::json!(1),
                &serde_json::json!("reliable"),
                &serde_json::json!("transient_local")
            ),
            "{t}: {m}"
        );
        assert_eq!(timed(p, "deadline"), inf);
        assert_eq!(timed(p, "liveliness_lease_duration"), inf);
    }
    let r = &m["rosbag2"];
    assert_eq!(r["version"], 9, "{m}");
    let listed = r["topics_with_message_count"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["topic_metadata"]["name"] == "/sight/trajectories")
        .unwrap();
    assert_eq!(
        listed["topic_metadata"]["offered_qos_profiles"][0]["durability"],
        "transient_local"
    );
    assert_eq!(m["counts"]["/sight/trajectories"], images);
    assert_eq!(m["counts"]["/sight/markers"], images);
    assert_eq!(m["tasks"], serde_json::json!(tasks));
    let frames = answers[0]["msg"]["frames"].as_u64().unwrap();
    assert!(
        m["joints"]
            .as_array()
            .unwrap()
            .iter()
            .all(|j| j.as_u64() == Some(21 * frames))
    );
    for (a, t) in answers.iter().zip(&tasks) {
        assert_eq!(a["msg"]["task"], t.as_str());
        assert_eq!(
            a["msg"]["info"]["anchor"], "camera",
            "the recording has wrist poses"
        );
        assert_eq!(a["msg"]["header"]["frame_id"], "camera_color_optical_frame");
    }
}
