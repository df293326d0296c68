//! `sight convert hoi4d|h2o` on tiny releases written by Python the way the real files are
//! (tests/peers/make_hoi4d.py, make_h2o.py), checked against the truth the Python computes on its
//! own: a numpy MANO forward pass of the same files, scipy's Euler convention, H2O's camera chain.

mod common;

use common::{run_peer, scratch, sight};
use serde_json::Value;
use sight::data::converters::ManoPair;
use sight::data::format::Dataset;
use sight::motion::Side;
use std::path::{Path, PathBuf};
use std::process::Output;

fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "sight failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).to_string()
}

/// Writes a fixture: (root, MANO dir, truth).
fn fixture(dir: &Path, kind: &str) -> (PathBuf, PathBuf, Value) {
    fixture_of_length(dir, kind, 1)
}

/// A fixture whose sequences are `length` times longer (more samples).
fn fixture_of_length(dir: &Path, kind: &str, length: usize) -> (PathBuf, PathBuf, Value) {
    let (root, mano, truth) = (dir.join(kind), dir.join("mano"), dir.join("truth.json"));
    run_peer(
        &format!("make_{kind}.py"),
        &[
            root.to_str().unwrap(),
            mano.to_str().unwrap(),
            truth.to_str().unwrap(),
            &length.to_string(),
        ],
    );
    let t = serde_json::from_str(&std::fs::read_to_string(&truth).unwrap()).unwrap();
    (root, mano, t)
}

fn convert(kind: &str, root: &Path, mano: &Path, out: &Path, extra: &[&str]) -> Output {
    let fps = if kind == "hoi4d" { "15" } else { "30" };
    let mut args = vec![
        "convert",
        kind,
        root.to_str().unwrap(),
        "--mano",
        mano.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--frames",
        "16",
        "--fps",
        fps,
        "--threads",
        "2",
    ];
    args.extend_from_slice(extra);
    sight(&args)
}

fn v3(v: &Value) -> nalgebra::Vector3<f64> {
    nalgebra::Vector3::new(
        v[0].as_f64().unwrap(),
        v[1].as_f64().unwrap(),
        v[2].as_f64().unwrap(),
    )
}

/// Largest distance, metres, between the converted sample and the truth at frames 0 and 15:
/// (wrists, 21 MANO joints through sight's own forward pass, object part vertices).
fn compare(ds: &Dataset, mano: &ManoPair, id: &str, truth: &Value) -> (f64, f64, f64) {
    let s = ds
        .index
        .sequences
        .iter()
        .find(|s| s.id == id)
        .unwrap_or_else(|| panic!("no converted sample '{id}'"));
    assert_eq!(s.task, truth["task"].as_str().unwrap(), "{id}");
    assert_eq!(
        format!("{:?}", s.split).to_lowercase(),
        truth["split"].as_str().unwrap(),
        "{id}"
    );
    let m = ds.load_motion(s).unwrap();
    let mesh = ds.load_mesh(&s.mesh).unwrap();
    let (mut wrist, mut joints, mut parts) = (0f64, 0f64, 0f64);
    for f in ["0", "15"] {
        let fr = &truth["frames"][f];
        let i: usize = f.parse().unwrap();
        for h in &m.hands {
            let t = match fr.get("hands") {
                Some(hs) => &hs[h.side.to_string()],
                None => fr,
            };
            wrist = wrist.max((h.wrist[i] - v3(&t["wrist"])).norm());
            let out = mano.model(h.side).forward_track(h, Some(&[i])).unwrap();
            let j: Vec<f64> = out.joints.flatten_all().unwrap().to_vec1().unwrap();
            for (k, tj) in t["joints"].as_array().unwrap().iter().enumerate() {
                // OpenPose slots 4, 8, 12, 16, 20 are fingertip vertices, whose ids differ on the
                // left mesh (sight's MANO_TIPS_LEFT); the numpy reference uses the right ones.
                if h.side == Side::Left && k % 4 == 0 && k > 0 {
                    continue;
                }
                let p = nalgebra::Vector3::new(j[3 * k], j[3 * k + 1], j[3 * k + 2]);
                joints = joints.max((p - v3(tj)).norm());
            }
        }
        let o = m.object.as_ref().expect("object track");
        for (p, tv) in fr["parts"].as_array().unwrap().iter().enumerate() {
            let posed = mesh.parts[p].transformed(&o.parts[p][i]);
            assert_eq!(posed.vertices.len(), tv.as_array().unwrap().len());
            // The OBJ reader orders vertices by first use in the faces: match each to its nearest.
            let want: Vec<_> = tv.as_array().unwrap().iter().map(v3).collect();
            for a in &posed.vertices {
                let d = want
                    .iter()
                    .map(|b| (a - b).norm())
                    .fold(f64::INFINITY, f64::min);
                parts = parts.max(d);
            }
        }
    }
    (wrist, joints, parts)
}

/// The laptop: keyboard is the base part, the hinge (in the base frame) lies on the true axis in
/// the camera, and its range covers the annotated angles. Returns the laptop sample.
fn check_hinge<'a>(ds: &'a Dataset, truth: &Value) -> &'a sight::data::format::SequenceInfo {
    // The laptop: keyboard is the base part, the hinge (from mobility_v2.json, in the base frame)
    // lies on the true axis in the camera, and its range covers the annotated angles.
    let lap = ds
        .index
        .meshes
        .get("hoi4d-laptop-003")
        .expect("laptop mesh");
    let h = lap.hinge.as_ref().expect("hinge");
    let s = ds
        .index
        .sequences
        .iter()
        .find(|s| s.category == "laptop")
        .unwrap();
    let m = ds.load_motion(s).unwrap();
    let base0 = m.object.as_ref().unwrap().parts[0][0];
    let axis_cam = base0.rotation * nalgebra::Vector3::from(h.axis);
    let want = v3(&truth["hinge_cam"]["axis"]);
    assert!(axis_cam.cross(&want).norm() < 1e-4, "{axis_cam} vs {want}");
    let p_cam = base0
        .transform_point(&nalgebra::Point3::from(nalgebra::Vector3::from(h.point)))
        .coords;
    let d = p_cam - v3(&truth["hinge_cam"]["point"]);
    assert!(
        (d - want * d.dot(&want)).norm() < 1e-4,
        "hinge point off the axis by {d}"
    );
    let (lo, hi) = (
        h.range[0].abs().min(h.range[1].abs()),
        h.range[0].abs().max(h.range[1].abs()),
    );
    let th: Vec<f64> = truth["hinge_cam"]["angles"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert!(
        (lo - th[0]).abs() < 1e-4 && (hi - th[1]).abs() < 1e-4,
        "range {:?} vs {th:?}",
        h.range
    );
    s
}

#[test]
fn hoi4d_fixture_converts_and_agrees_with_numpy_mano_and_scipy_euler() {
    let dir = scratch("convert-hoi4d");
    let (root, mano_dir, truth) = fixture(&dir, "hoi4d");
    let out = dir.join("data");
    let stdout = ok(&convert("hoi4d", &root, &mano_dir, &out, &[]));
    assert!(
        stdout.contains("converted 4 samples; skipped 0"),
        "{stdout}"
    );
    assert!(stdout.contains("1 sequences or rows outside"), "{stdout}");
    ok(&sight(&["data", "check", out.to_str().unwrap()]));
    let ds = Dataset::open(&out).unwrap();
    let mano = ManoPair::load(Some(&mano_dir)).unwrap();
    assert!(
        ds.index.hand_model().same(&mano.id),
        "the index records the MANO files"
    );
    let mut worst = (0f64, 0f64, 0f64);
    for (id, t) in truth["samples"].as_object().unwrap() {
        let (w, j, p) = compare(&ds, &mano, id, t);
        eprintln!(
            "{id}: wrist {:.4} mm, joints {:.4} mm, parts {:.4} mm",
            w * 1e3,
            j * 1e3,
            p * 1e3
        );
        worst = (worst.0.max(w), worst.1.max(j), worst.2.max(p));
        let s = ds.index.sequences.iter().find(|s| &s.id == id).unwrap();
        let px = &t["wrist_px"];
        assert!(
            (s.wrist_px[0].u - px[0].as_f64().unwrap()).abs() < 0.05,
            "{id}"
        );
        assert!(
            (s.wrist_px[0].v - px[1].as_f64().unwrap()).abs() < 0.05,
            "{id}"
        );
    }
    assert!(
        worst.0 < 1e-3 && worst.1 < 1e-3 && worst.2 < 1e-3,
        "{worst:?}"
    );
    let s = check_hinge(&ds, &truth);
    // The preview draws the MANO hand and the object over the real first image.
    let png = dir.join("preview.png");
    let id = &s.id;
    let o = sight(&[
        "data",
        "preview",
        "--data",
        out.to_str().unwrap(),
        "--id",
        id,
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--mano"));
    ok(&sight(&[
        "data",
        "preview",
        "--data",
        out.to_str().unwrap(),
        "--id",
        id,
        "--out",
        png.to_str().unwrap(),
        "--mano",
        mano_dir.to_str().unwrap(),
        "--frames",
        "2",
    ]));
    let img = image::open(&png).unwrap().to_rgb8();
    let first = image::open(out.join(&s.image)).unwrap().to_rgb8();
    let (u, v) = (s.wrist_px[0].u as u32, s.wrist_px[0].v as u32);
    assert_ne!(
        img.get_pixel(u, v),
        first.get_pixel(u, v),
        "the overlay marks the wrist"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn h2o_fixture_converts_through_the_head_camera_chain_with_both_hands() {
    let dir = scratch("convert-h2o");
    let (root, mano_dir, truth) = fixture(&dir, "h2o");
    let out = dir.join("data");
    let o = sight(&[
        "convert",
        "h2o",
        root.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("--mano DIR is required") && e.contains("J0(betas)"),
        "{e}"
    );
    let stdout = ok(&convert("h2o", &root, &mano_dir, &out, &[]));
    assert!(
        stdout.contains("converted 3 samples; skipped 0"),
        "{stdout}"
    );
    assert!(
        stdout.contains("1 sequences or rows outside"),
        "the unlabelled test row: {stdout}"
    );
    ok(&sight(&["data", "check", out.to_str().unwrap()]));
    let ds = Dataset::open(&out).unwrap();
    let mano = ManoPair::load(Some(&mano_dir)).unwrap();
    assert!(
        mano.left_fixed,
        "the fixture's MANO_LEFT has the released file's shapedirs flaw"
    );
    let mut worst = (0f64, 0f64, 0f64);
    for (id, t) in truth["samples"].as_object().unwrap() {
        let s = ds.index.sequences.iter().find(|s| &s.id == id).unwrap();
        let hands: Vec<String> = s.hands.iter().map(|h| h.to_string()).collect();
        assert_eq!(
            hands,
            t["hands"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_str().unwrap().to_string())
                .collect::<Vec<_>>()
        );
        let (w, j, p) = compare(&ds, &mano, id, t);
        eprintln!(
            "{id}: wrist {:.4} mm, joints {:.4} mm, parts {:.4} mm",
            w * 1e3,
            j * 1e3,
            p * 1e3
        );
        worst = (worst.0.max(w), worst.1.max(j), worst.2.max(p));
        for wp in &s.wrist_px {
            let px = &t["wrist_px"][wp.side.to_string()];
            assert!(
                (wp.u - px[0].as_f64().unwrap()).abs() < 0.05
                    && (wp.v - px[1].as_f64().unwrap()).abs() < 0.05,
                "{id}"
            );
        }
    }
    assert!(
        worst.0 < 1e-3 && worst.1 < 1e-3 && worst.2 < 1e-3,
        "{worst:?}"
    );
    let s = ds
        .index
        .sequences
        .iter()
        .find(|s| s.task == "take out cocoa")
        .unwrap();
    assert_eq!(
        (s.action.as_str(), s.category.as_str()),
        ("take out", "cocoa")
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_left_mano_hand_mirrors_the_right_one_after_the_shapedirs_fix() {
    let dir = scratch("convert-mirror");
    let (_, mano_dir, _) = fixture(&dir, "h2o");
    let pair = ManoPair::load(Some(&mano_dir)).unwrap();
    assert!(pair.left_fixed);
    let raw = sight::hand::mano::load(&mano_dir.join("MANO_LEFT.pkl"), Side::Left, true).unwrap();
    let pose: Vec<f64> = (0..48)
        .map(|i| ((i * 37 % 11) as f64 - 5.0) * 0.07)
        .collect();
    let betas = [1.5, -1.0, 0.8, 0.3, -0.6, 1.1, -0.2, 0.4, 0.9, -1.3];
    let trans = [0.05, -0.02, 0.4];
    let mirror_pose: Vec<f64> = pose.chunks(3).flat_map(|a| [a[0], -a[1], -a[2]]).collect();
    let verts = |m: &sight::hand::HandModel, p: &[f64], t: [f64; 3]| -> Vec<f64> {
        let dev = candle_core::Device::Cpu;
        let m = m.to(candle_core::DType::F64, &dev).unwrap();
        let out = m
            .forward_axis_angle(
                &candle_core::Tensor::from_slice(p, (1, 48), &dev).unwrap(),
                &candle_core::Tensor::from_slice(&betas, (1, 10), &dev).unwrap(),
                &candle_core::Tensor::from_slice(&t, (1, 3), &dev).unwrap(),
            )
            .unwrap();
        out.vertices.flatten_all().unwrap().to_vec1().unwrap()
    };
    let r = verts(&pair.right, &pose, trans);
    let err = |l: &[f64]| -> f64 {
        r.chunks(3)
            .zip(l.chunks(3))
            .map(|(a, b)| {
                ((-a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
            })
            .fold(0.0, f64::max)
    };
    let mtrans = [-trans[0], trans[1], trans[2]];
    let fixed = err(&verts(&pair.left, &mirror_pose, mtrans));
    let unfixed = err(&verts(&raw, &mirror_pose, mtrans));
    eprintln!(
        "left vs mirrored right: {:.2e} m fixed, {:.2e} m as released",
        fixed, unfixed
    );
    assert!(fixed < 1e-9, "{fixed}");
    assert!(
        unfixed > 1e-4,
        "the flaw must show for nonzero betas: {unfixed}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_hoi4d_files_are_reported_by_name_and_the_rest_converts() {
    let dir = scratch("convert-bad");
    let (root, mano_dir, _) = fixture(&dir, "hoi4d");
    let k1 = "ZY20210800001/H1/C12/N01/S10/s01/T2";
    let k2 = "ZY20210800001/H1/C12/N02/S11/s01/T2";
    let hands = root.join("handpose/refinehandpose_right");
    // A truncated pickle: that frame is dropped (and reported), which splits its stretch.
    let p5 = hands.join(k1).join("5.pickle");
    let b = std::fs::read(&p5).unwrap();
    std::fs::write(&p5, &b[..b.len() / 2]).unwrap();
    // A pose file with code in it: an error, and nothing is run.
    let marker = dir.join("PWNED");
    let code = format!(
        "{{'dataList': [__import__('os').system('touch {}')]}}",
        marker.display()
    );
    std::fs::write(
        root.join("HOI4D_annotations")
            .join(k1)
            .join("objpose/00030.json"),
        code,
    )
    .unwrap();
    // A sequence with only its video.
    let rgb = root.join("HOI4D_release").join(k2).join("align_rgb");
    std::fs::remove_dir_all(&rgb).unwrap();
    std::fs::create_dir_all(&rgb).unwrap();
    std::fs::write(rgb.join("image.mp4"), b"not decoded").unwrap();
    // The laptop's camera has no intrinsics.
    std::fs::remove_file(root.join("camera_params/ZY20210800002/intrin.npy")).unwrap();
    let out = dir.join("data");
    let o = convert("hoi4d", &root, &mano_dir, &out, &[]);
    let stdout = ok(&o);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!marker.exists(), "the pose file's code must never run");
    for needle in [
        "5.pickle",
        "truncated",
        "00030.json",
        "'__import__' is code",
        "image.mp4",
        "ffmpeg -i align_rgb/image.mp4",
        "intrin.npy",
    ] {
        assert!(
            stderr.contains(needle),
            "the report names '{needle}':\n{stderr}"
        );
    }
    // Kettle N01 keeps the stretches 0-4, 6-19, 22-29 and 31-39: each shorter than 16 frames,
    // so each becomes one sample that holds its last frame (the default --short hold).
    assert!(
        stdout.contains(
            "converted 4 samples; skipped 4 (1 missing file, 2 bad file, 1 video not decoded)"
        ),
        "{stdout}"
    );
    ok(&sight(&["data", "check", out.to_str().unwrap()]));
    let o = convert(
        "hoi4d",
        &root,
        &mano_dir,
        &dir.join("short"),
        &["--short", "skip"],
    );
    assert!(
        !o.status.success(),
        "with --short skip nothing is left to convert"
    );
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("too short")
            || String::from_utf8_lossy(&o.stderr).contains("too short")
    );
    // With --strict the first problem fails the run and nothing is left at --out or beside it.
    let strict = dir.join("strict");
    let o = convert("hoi4d", &root, &mano_dir, &strict, &["--strict"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--strict"));
    assert!(!strict.exists());
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains(".partial"))
        .collect();
    assert!(
        leftovers.is_empty(),
        "partial output left behind: {leftovers:?}"
    );
    // When nothing converts the run fails, also without leftovers.
    std::fs::remove_dir_all(&hands).unwrap();
    let none = dir.join("none");
    let o = convert("hoi4d", &root, &mano_dir, &none, &[]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("nothing converted"));
    assert!(!none.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_h2o_files_are_reported_by_name_and_the_rest_converts() {
    let dir = scratch("convert-bad-h2o");
    let (root, mano_dir, _) = fixture(&dir, "h2o");
    std::fs::remove_file(root.join("subject1/h1/0/cam4/cam_pose/000007.txt")).unwrap();
    std::fs::write(
        root.join("subject1/h2/1/cam4/obj_pose_RT/000004.txt"),
        "5 1 0 0",
    )
    .unwrap();
    let out = dir.join("data");
    let o = convert("h2o", &root, &mano_dir, &out, &[]);
    let stdout = ok(&o);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stdout.contains("converted 1 samples; skipped 2 (1 missing file, 1 bad file)"),
        "{stdout}"
    );
    assert!(
        stderr.contains("cam_pose/000007.txt")
            && stderr.contains("obj_pose_RT/000004.txt: 4 numbers, expected 17"),
        "{stderr}"
    );
    ok(&sight(&["data", "check", out.to_str().unwrap()]));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_tiny_train_and_eval_run_end_to_end_on_each_converted_fixture() {
    for (kind, length, extra) in [("hoi4d", 4, &[][..]), ("h2o", 5, &["--windows", "all"][..])] {
        let dir = scratch(&format!("convert-e2e-{kind}"));
        let (root, mano_dir, _) = fixture_of_length(&dir, kind, length);
        let data = dir.join("data");
        ok(&convert(kind, &root, &mano_dir, &data, extra));
        let ds = Dataset::open(&data).unwrap();
        let tasks: std::collections::BTreeSet<&str> =
            ds.index.sequences.iter().map(|s| s.task.as_str()).collect();
        let test = ds.sequences(Some(sight::data::format::Split::Test)).count();
        assert!(test >= 4, "{kind}: {test} test samples");
        let (d, m) = (data.to_str().unwrap(), mano_dir.to_str().unwrap());
        let (ck, db, clf, rep) = (
            dir.join("ck"),
            dir.join("db"),
            dir.join("clf"),
            dir.join("report"),
        );
        let cfg = common::tiny_config(&dir, 1);
        common::train(&data, &ck, &cfg, &["--mano", m]);
        ok(&sight(&[
            "db",
            "build",
            "--data",
            d,
            "--checkpoint",
            ck.to_str().unwrap(),
            "--out",
            db.to_str().unwrap(),
            "--grid-cell",
            "0.01",
            "--mano",
            m,
        ]));
        // The action classifier is trained on this dataset's own train split.
        let c = ok(&sight(&[
            "eval",
            "classifier",
            "--data",
            d,
            "--out",
            clf.to_str().unwrap(),
            "--epochs",
            "2",
        ]));
        assert!(
            c.contains(&format!("{} classes", tasks.len())),
            "{kind}: {c}"
        );
        ok(&sight(&[
            "eval",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--data",
            d,
            "--db",
            db.to_str().unwrap(),
            "--classifier",
            clf.to_str().unwrap(),
            "--runs",
            "1",
            "--per-task",
            "0",
            "--steps",
            "3",
            "--out",
            rep.to_str().unwrap(),
            "--mano",
            m,
        ]));
        let md = std::fs::read_to_string(rep.join("report.md")).unwrap();
        // The paper's numbering: HOI4D's baselines are Table 1, H2O's Table 2.
        let table = if kind == "h2o" {
            "Table 2: baselines (H2O)"
        } else {
            "Table 1: baselines (HOI4D)"
        };
        assert!(
            md.contains(table) && md.contains("SIGHT-Fusion"),
            "{kind}:\n{md}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn the_hinge_is_checked_against_the_part_poses_and_fitted_without_a_mobility_file() {
    let dir = scratch("convert-hinge");
    let (root, mano_dir, truth) = fixture(&dir, "hoi4d");
    let mob = root.join("HOI4D_CAD_Model_for_release/articulated/Laptop/003/mobility_v2.json");
    let text = std::fs::read_to_string(&mob).unwrap();
    std::fs::write(
        &mob,
        text.replace(
            "\"direction\": [1.0, 0.0, 0.0]",
            "\"direction\": [0.0, 1.0, 0.0]",
        ),
    )
    .unwrap();
    let o = convert("hoi4d", &root, &mano_dir, &dir.join("tilted"), &[]);
    let stdout = ok(&o);
    assert!(
        stdout.contains("converted 3 samples; skipped 1 (1 hinge check)"),
        "{stdout}"
    );
    assert!(
        String::from_utf8_lossy(&o.stderr)
            .contains("mobility_v2.json: the hinge fitted from the part poses is 90.0 deg")
    );
    std::fs::remove_file(&mob).unwrap();
    let out = dir.join("fitted");
    let stdout = ok(&convert("hoi4d", &root, &mano_dir, &out, &[]));
    assert!(
        stdout.contains("converted 4 samples; skipped 0"),
        "{stdout}"
    );
    check_hinge(&Dataset::open(&out).unwrap(), &truth);
    std::fs::remove_dir_all(&dir).unwrap();
}
