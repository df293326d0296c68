//! `sight hand` end to end: the built-in hand, MANO pickles written by Python's own pickler and
//! checked against an independent numpy forward pass, and bad input.

mod common;
use common::*;
use serde_json::Value;

fn write_pose(dir: &std::path::Path, pose: &[f64], betas: &[f64], trans: &[f64]) -> String {
    let p = dir.join("pose.json");
    std::fs::write(
        &p,
        serde_json::json!({"pose": pose, "betas": betas, "trans": trans}).to_string(),
    )
    .unwrap();
    p.to_str().unwrap().to_string()
}

fn rows(v: &Value) -> Vec<Vec<f64>> {
    v.as_array()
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
}

fn test_pose() -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let pose: Vec<f64> = (0..48).map(|i| ((i as f64) * 0.77).sin() * 0.5).collect();
    let betas: Vec<f64> = (0..10).map(|i| (i as f64 - 4.5) * 0.2).collect();
    (pose, betas, vec![0.1, -0.05, 0.4])
}

#[test]
fn builtin_hand_writes_json_and_obj() {
    let d = scratch("hand-builtin");
    let (pose, betas, trans) = test_pose();
    let pose_file = write_pose(&d, &pose, &betas, &trans);
    let (json, obj) = (d.join("out.json"), d.join("out.obj"));
    let out = sight(&[
        "hand",
        "--pose",
        &pose_file,
        "--out",
        json.to_str().unwrap(),
        "--obj",
        obj.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let verts = rows(&v["vertices"]);
    let joints = rows(&v["joints"]);
    assert_eq!(joints.len(), 21);
    assert!(verts.len() > 500);
    assert_eq!(v["units"], "metres");
    assert!(v["model"].as_str().unwrap().contains("built-in"));
    // The wrist sits at the translation plus the rest wrist (the built-in wrist is the origin).
    for k in 0..3 {
        assert!((joints[0][k] - trans[k]).abs() < 1e-9);
    }
    let text = std::fs::read_to_string(&obj).unwrap();
    assert_eq!(
        text.lines().filter(|l| l.starts_with("v ")).count(),
        verts.len()
    );
    assert_eq!(
        text.lines().filter(|l| l.starts_with("f ")).count(),
        v["faces"].as_array().unwrap().len()
    );
    // Left hand works too and mirrors the thumb side.
    let out = sight(&["hand", "--pose", &pose_file, "--side", "left"]);
    assert!(out.status.success());
    let left: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(left["side"], "left");
}

#[test]
fn mano_pickles_from_python_match_a_numpy_forward_pass() {
    let d = scratch("hand-mano");
    let (pose, betas, trans) = test_pose();
    let pose_file = write_pose(&d, &pose, &betas, &trans);
    for protocol in ["2", "4", "5"] {
        let pkl = d.join(format!("MANO_RIGHT_p{protocol}.pkl"));
        let expected = d.join(format!("expected_p{protocol}.json"));
        run_peer(
            "mano_reference.py",
            &[
                pkl.to_str().unwrap(),
                protocol,
                &pose_file,
                expected.to_str().unwrap(),
            ],
        );
        let out_json = d.join(format!("out_p{protocol}.json"));
        let out = sight(&[
            "hand",
            "--pose",
            &pose_file,
            "--mano",
            pkl.to_str().unwrap(),
            "--out",
            out_json.to_str().unwrap(),
        ]);
        assert!(
            out.status.success(),
            "protocol {protocol}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let got: Value =
            serde_json::from_str(&std::fs::read_to_string(&out_json).unwrap()).unwrap();
        let want: Value =
            serde_json::from_str(&std::fs::read_to_string(&expected).unwrap()).unwrap();
        for key in ["vertices", "joints"] {
            let (g, w) = (rows(&got[key]), rows(&want[key]));
            assert_eq!(g.len(), w.len(), "{key}");
            let err = g
                .iter()
                .flatten()
                .zip(w.iter().flatten())
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(err < 1e-9, "protocol {protocol} {key}: max error {err}");
        }
        assert_eq!(rows(&got["vertices"]).len(), 778);
    }
}

#[test]
fn bad_pose_files_and_paths_fail_clearly() {
    let d = scratch("hand-bad");
    let short = d.join("short.json");
    std::fs::write(&short, r#"{"pose": [0, 0, 0]}"#).unwrap();
    let typo = d.join("typo.json");
    std::fs::write(&typo, r#"{"pose": [], "beta": []}"#).unwrap();
    let broken = d.join("broken.json");
    std::fs::write(&broken, "{ not json").unwrap();
    let cases: &[(&str, &[&str], &str)] = &[
        (
            "short",
            &["hand", "--pose", short.to_str().unwrap()],
            "'pose' has 3 values, expected 48",
        ),
        (
            "typo",
            &["hand", "--pose", typo.to_str().unwrap()],
            "unknown field `beta`",
        ),
        (
            "broken",
            &["hand", "--pose", broken.to_str().unwrap()],
            "not a valid pose file",
        ),
        (
            "missing",
            &["hand", "--pose", "/nonexistent/pose.json"],
            "cannot read pose file",
        ),
    ];
    for (name, args, expect) in cases {
        let out = sight(args);
        assert!(!out.status.success(), "{name} should fail");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(expect), "{name}: '{err}' lacks '{expect}'");
        assert!(!err.contains("panicked"), "{name} panicked");
    }
    let zeros = write_pose(&d, &[0.0; 48], &[0.0; 10], &[0.0; 3]);
    let out = sight(&[
        "hand",
        "--pose",
        &zeros,
        "--mano",
        "/nonexistent/MANO_RIGHT.pkl",
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot read"));
}

#[test]
fn help_lists_subcommands_and_demo_names_a_missing_recording() {
    let out = sight(&["--help"]);
    let text = String::from_utf8_lossy(&out.stdout);
    for c in [
        "hand", "synth", "train", "sample", "node", "replay", "bag", "demo",
    ] {
        assert!(text.contains(c), "{c} missing from: {text}");
    }
    let out = sight(&["demo", "--bag", "/nonexistent/bag"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no recording at /nonexistent/bag"));
}
