//! MANO through every stage (issue 15): with a fake MANO file, the joints `sight sample --mano M`
//! writes and the node publishes over DDS (`-p mano:=M`) are those `sight hand --mano M` gives for
//! the same pose; a checkpoint records its dataset's hand model and a mismatch is refused; a
//! two-hand test sequence is sampled with two hands.

mod common;
use common::*;
use nalgebra::{Quaternion, UnitQuaternion};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// A tiny dataset made with the fake MANO file `mano` and a checkpoint trained on it.
fn mano_trained(name: &str) -> (PathBuf, PathBuf, PathBuf, PathBuf) {
    let dir = scratch(name);
    let mano = dir.join("MANO_RIGHT.pkl");
    sight::hand::fake_mano::write_fake_mano_pickle(&mano, 11).unwrap();
    let data = dir.join("data");
    let out = sight(&[
        "synth",
        "--out",
        data.to_str().unwrap(),
        "--sequences",
        "16",
        "--instances",
        "4",
        "--frames",
        "16",
        "--image-size",
        "64",
        "--mano",
        mano.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ck = dir.join("ck");
    train(
        &data,
        &ck,
        &tiny_config(&dir, 1),
        &["--mano", mano.to_str().unwrap()],
    );
    (dir, mano, data, ck)
}

fn xyz(v: &Value) -> [f64; 3] {
    let a: Vec<f64> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    [a[0], a[1], a[2]]
}

fn axis_angle(q: [f64; 4]) -> [f64; 3] {
    let u = UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]));
    u.scaled_axis().into()
}

/// One frame of one hand as the outputs give it: wrist position and orientation (x, y, z, w),
/// 15 local joint rotations, betas, and the 21 joints to check.
struct Frame {
    wrist: [f64; 3],
    orientation: [f64; 4],
    rotations: Vec<[f64; 4]>,
    betas: Vec<f64>,
    joints: Vec<[f64; 3]>,
}

/// Asserts that `f.joints` are what `sight hand --mano M` gives for the frame's pose: posed with
/// trans = 0, then moved so that its wrist joint is at the frame's wrist (wrist = J0 + trans).
fn check_against_sight_hand(dir: &Path, mano: &Path, f: &Frame, what: &str) {
    let mut pose: Vec<f64> = axis_angle(f.orientation).to_vec();
    for q in &f.rotations {
        pose.extend(axis_angle(*q));
    }
    assert_eq!(pose.len(), 48);
    let pf = dir.join("pose.json");
    std::fs::write(
        &pf,
        serde_json::json!({"pose": pose, "betas": f.betas}).to_string(),
    )
    .unwrap();
    let out = sight(&[
        "hand",
        "--pose",
        pf.to_str().unwrap(),
        "--mano",
        mano.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["model"].as_str().unwrap().contains("MANO"));
    let hj: Vec<[f64; 3]> = v["joints"].as_array().unwrap().iter().map(xyz).collect();
    assert_eq!(f.joints.len(), 21, "{what}");
    let mut worst: f64 = 0.0;
    for (got, h) in f.joints.iter().zip(&hj) {
        for k in 0..3 {
            worst = worst.max((got[k] - (h[k] - hj[0][k] + f.wrist[k])).abs());
        }
    }
    // f32 betas in the message and f32 sampling: agreement far below a millimetre. The built-in
    // hand's joints differ from the fake MANO's by centimetres, so this tells them apart.
    assert!(
        worst < 2e-5,
        "{what}: joints differ from sight hand by {worst} m"
    );
}

fn sample_frames(v: &Value, f: usize) -> Frame {
    let h = &v["samples"][0]["hands"][0];
    assert_eq!(h["side"], "right");
    let fr = &h["frames"][f];
    let q: Vec<f64> = fr["wrist"]["orientation"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    Frame {
        wrist: xyz(&fr["wrist"]["position"]),
        orientation: [q[0], q[1], q[2], q[3]],
        rotations: fr["joint_rotations"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| {
                let a: Vec<f64> = r
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect();
                [a[0], a[1], a[2], a[3]]
            })
            .collect(),
        betas: h["betas"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect(),
        joints: fr["joints"].as_array().unwrap().iter().map(xyz).collect(),
    }
}

#[test]
fn sample_and_node_joints_are_the_configured_mano_hand() {
    let (dir, mano, data, ck) = mano_trained("mano-joints");
    let ck_s = ck.to_str().unwrap();
    let ds = sight::data::format::Dataset::open(&data).unwrap();
    let img = data.join(&ds.index.sequences[0].image);
    let sample = |extra: &[&str]| {
        let mut args = vec![
            "sample",
            "--checkpoint",
            ck_s,
            "--image",
            img.to_str().unwrap(),
            "--task",
            &ds.index.sequences[0].task,
            "--steps",
            "4",
        ];
        args.extend_from_slice(extra);
        sight(&args)
    };
    // The checkpoint recorded the dataset's MANO fingerprint.
    let cfg: Value =
        serde_json::from_str(&std::fs::read_to_string(ck.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["hand_model"]["kind"], "mano");
    assert_eq!(
        cfg["hand_model"],
        serde_json::to_value(&ds.index.hand_model).unwrap()
    );

    let out = sample(&["--mano", mano.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let frames = v["frames"].as_u64().unwrap() as usize;
    for f in [0, frames - 1] {
        check_against_sight_hand(
            &dir,
            &mano,
            &sample_frames(&v, f),
            &format!("sample frame {f}"),
        );
    }

    // Mismatches are refused, naming both sides.
    let out = sample(&[]);
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        e.contains("hand model mismatch")
            && e.contains(&format!("the checkpoint {ck_s} uses MANO MANO_RIGHT.pkl"))
            && e.contains("uses the built-in hand"),
        "{e}"
    );
    let other = dir.join("other").join("MANO_RIGHT.pkl");
    std::fs::create_dir_all(other.parent().unwrap()).unwrap();
    sight::hand::fake_mano::write_fake_mano_pickle(&other, 12).unwrap();
    let out = sample(&["--mano", other.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && e.contains("--mano uses MANO MANO_RIGHT.pkl (sha256"),
        "{e}"
    );
    let bdata = tiny_dataset("mano-mismatch-builtin");
    let out = sight(&[
        "train",
        "--data",
        bdata.to_str().unwrap(),
        "--out",
        dir.join("ck2").to_str().unwrap(),
        "--config",
        tiny_config(&dir, 1).to_str().unwrap(),
        "--mano",
        mano.to_str().unwrap(),
    ]);
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && e.contains("the dataset") && e.contains("uses the built-in hand"),
        "{e}"
    );

    // The node, over DDS on loopback (test domain 150), with -p mano:=M.
    let domain = "150";
    let node = common::node_command(
        domain,
        &[
            "-p",
            &format!("checkpoint:={ck_s}"),
            "-p",
            "database:=''",
            "-p",
            &format!("mano:={}", mano.display()),
            "-p",
            "steps:=4",
        ],
    )
    .env("RUST_LOG", "warn")
    .spawn()
    .unwrap();
    let node = common::Killed::new(node);
    let out = std::process::Command::new(python())
        .arg(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/peers/dds_peer.py"))
        .args([domain])
        .output()
        .unwrap();
    let node_out = node.finish();
    assert!(
        out.status.success(),
        "peer failed: {}\nnode: {}",
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&node_out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let h = &v["hands"][0];
    assert_eq!(h["side"], "right");
    let n = h["wrist"].as_array().unwrap().len();
    let betas: Vec<f64> = h["betas"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let vecs = |key: &str| -> Vec<Vec<f64>> {
        h[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| {
                r.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect()
            })
            .collect()
    };
    let (wrist, rots, joints) = (vecs("wrist"), vecs("joint_rotations"), vecs("joints"));
    for f in [0, n - 1] {
        let w = &wrist[f];
        check_against_sight_hand(
            &dir,
            &mano,
            &Frame {
                wrist: [w[0], w[1], w[2]],
                orientation: [w[3], w[4], w[5], w[6]],
                rotations: rots[f * 15..(f + 1) * 15]
                    .iter()
                    .map(|q| [q[0], q[1], q[2], q[3]])
                    .collect(),
                betas: betas.clone(),
                joints: joints[f * 21..(f + 1) * 21]
                    .iter()
                    .map(|p| [p[0], p[1], p[2]])
                    .collect(),
            },
            &format!("node frame {f}"),
        );
    }

    // A node whose mano parameter differs from the checkpoint's refuses to start, saying why.
    let out = sight(&[
        "node",
        "--ros-args",
        "-p",
        "domain_id:=151",
        "-p",
        "loopback_only:=true",
        "-p",
        &format!("checkpoint:={ck_s}"),
        "-p",
        "database:=''",
    ]);
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && e.contains("hand model mismatch"),
        "{e}"
    );
}

#[test]
fn two_hand_test_sequences_are_sampled_with_two_hands() {
    let (data, _dir, ck) = tiny_trained("mano-two-hands", 1);
    let ds = sight::data::format::Dataset::open(&data).unwrap();
    let model = sight::model::SightModel::load(&ck, &Default::default()).unwrap();
    let mut s = ds.index.sequences[0].clone();
    let img = ds.load_image(&s).unwrap();
    for (hands, expect) in [
        (vec![sight::motion::Side::Right], 1),
        (
            vec![sight::motion::Side::Right, sight::motion::Side::Left],
            2,
        ),
    ] {
        s.hands = hands;
        let mut req = sight::eval::sequence_request(&model, &s, &img);
        req.settings = sight::diffusion::sampler::SampleSettings {
            kind: sight::diffusion::sampler::SamplerKind::Ddim { steps: 4, eta: 0.0 },
            seed: 0,
            target: sight::diffusion::sampler::GuidanceTarget::PosteriorMean,
        };
        let m = model.generate(&req, None, &mut |_, _| {}).unwrap();
        assert_eq!(
            m[0].hands.len(),
            expect,
            "hands of a sample of {:?}",
            s.hands
        );
    }
}
