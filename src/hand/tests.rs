//! Tests of the hand layer on the built-in hand and on a generated MANO-format pickle.

use super::builtin::builtin;
use super::fake_mano::write_fake_mano_pickle;
use super::*;
use candle_core::{DType, Device, Tensor, Var};
use std::collections::{HashMap, HashSet};
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sight-hand-tests-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn fake_mano(side: Side) -> HandModel {
    static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let p = tmp(&format!("MANO_{}_{n}.pkl", side.to_string().to_uppercase()));
    write_fake_mano_pickle(&p, 7).unwrap();
    mano::load(&p, side, true).unwrap()
}

fn vec_of(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    vec_of(a)
        .iter()
        .zip(vec_of(b))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn pose_out(m: &HandModel, pose: &[f64], trans: [f64; 3]) -> HandOutput {
    let d = Device::Cpu;
    m.forward_axis_angle(
        &Tensor::from_slice(pose, (1, 48), &d).unwrap(),
        &Tensor::zeros((1, 10), DType::F64, &d).unwrap(),
        &Tensor::from_slice(&trans, (1, 3), &d).unwrap(),
    )
    .unwrap()
}

fn signed_volume(verts: &[f64], faces: &[[u32; 3]]) -> f64 {
    let p = |i: u32| {
        nalgebra::Vector3::new(
            verts[i as usize * 3],
            verts[i as usize * 3 + 1],
            verts[i as usize * 3 + 2],
        )
    };
    faces
        .iter()
        .map(|f| p(f[0]).dot(&p(f[1]).cross(&p(f[2]))) / 6.0)
        .sum()
}

#[test]
fn builtin_mesh_is_closed_watertight_and_hand_sized() {
    for side in [Side::Right, Side::Left] {
        let m = builtin(side);
        let verts = vec_of(&m.v_template);
        assert_eq!(m.components.len(), 6);
        for c in &m.components {
            let faces = &m.faces[c.clone()];
            let mut directed: HashMap<(u32, u32), usize> = HashMap::new();
            let mut used = HashSet::new();
            for f in faces {
                for k in 0..3 {
                    *directed.entry((f[k], f[(k + 1) % 3])).or_default() += 1;
                    used.insert(f[k]);
                }
            }
            // Closed and consistently oriented: each directed edge once, and its reverse once.
            for (&(a, b), &n) in &directed {
                assert_eq!(n, 1, "edge {a}-{b} used {n} times in one direction");
                assert_eq!(
                    directed.get(&(b, a)),
                    Some(&1),
                    "edge {a}-{b} has no twin: the mesh has a hole"
                );
            }
            let euler = used.len() as i64 - (directed.len() / 2) as i64 + faces.len() as i64;
            assert_eq!(euler, 2, "each part is a sphere-like closed surface");
            assert!(signed_volume(&verts, faces) > 0.0, "faces point outward");
        }
        let out = pose_out(&m, &[0.0; 48], [0.0; 3]);
        let j = vec_of(&out.joints);
        let wrist = nalgebra::Vector3::new(j[0], j[1], j[2]);
        let middle_tip = nalgebra::Vector3::new(j[12 * 3], j[12 * 3 + 1], j[12 * 3 + 2]);
        let len = (middle_tip - wrist).norm();
        assert!(
            (0.18..=0.20).contains(&len),
            "wrist to middle fingertip {len} m"
        );
        let zs: Vec<f64> = verts.chunks_exact(3).map(|v| v[2]).collect();
        let width = zs.iter().cloned().fold(f64::MIN, f64::max)
            - zs.iter().cloned().fold(f64::MAX, f64::min);
        assert!(
            (0.08..0.16).contains(&width),
            "hand width incl. thumb {width}"
        );
        assert!(
            signed_volume(&verts, &m.faces) > 1.5e-4,
            "a hand is a few hundred cm^3"
        );
    }
}

#[test]
fn zero_pose_gives_the_template() {
    for m in [builtin(Side::Right), fake_mano(Side::Right)] {
        let out = pose_out(&m, &[0.0; 48], [0.0; 3]);
        assert!(max_diff(&out.vertices.squeeze(0).unwrap(), &m.v_template) < 1e-12);
        let j = m.j_regressor.matmul(&m.v_template).unwrap();
        assert!(max_diff(&out.mano_joints.squeeze(0).unwrap(), &j) < 1e-12);
        // Translation moves everything rigidly.
        let moved = pose_out(&m, &[0.0; 48], [0.1, -0.2, 0.3]);
        let shift = Tensor::new(&[0.1f64, -0.2, 0.3], &Device::Cpu).unwrap();
        assert!(
            max_diff(
                &moved.vertices.squeeze(0).unwrap(),
                &m.v_template.broadcast_add(&shift).unwrap()
            ) < 1e-12
        );
    }
}

fn descendants(j: usize) -> HashSet<usize> {
    let mut s: HashSet<usize> = HashSet::from([j]);
    for k in 1..16 {
        if s.contains(&PARENTS[k]) {
            s.insert(k);
        }
    }
    s
}

#[test]
fn rotating_a_finger_joint_moves_only_its_descendants() {
    for m in [builtin(Side::Right), fake_mano(Side::Right)] {
        let rest = pose_out(&m, &[0.0; 48], [0.0; 3]);
        for joint in [1, 4, 8, 13] {
            let mut pose = [0.0; 48];
            pose[joint * 3 + 2] = 0.7;
            pose[joint * 3] = 0.2;
            let out = pose_out(&m, &pose, [0.0; 3]);
            let (a, b) = (vec_of(&rest.mano_joints), vec_of(&out.mano_joints));
            let moving = descendants(joint);
            for k in 0..16 {
                let d = (0..3)
                    .map(|c| (a[k * 3 + c] - b[k * 3 + c]).abs())
                    .fold(0.0, f64::max);
                if moving.contains(&k) && k != joint {
                    assert!(d > 1e-4, "joint {k} should move when {joint} rotates");
                } else {
                    assert!(d < 1e-12, "joint {k} moved by {d} when {joint} rotated");
                }
            }
            if m.posedirs.is_none() {
                // Without pose blend shapes, a vertex moves iff it is skinned to a moving joint.
                let w = vec_of(&m.weights);
                let (va, vb) = (vec_of(&rest.vertices), vec_of(&out.vertices));
                for v in 0..m.num_vertices() {
                    let skinned: f64 = moving.iter().map(|&k| w[v * 16 + k]).sum();
                    let d = (0..3)
                        .map(|c| (va[v * 3 + c] - vb[v * 3 + c]).abs())
                        .fold(0.0, f64::max);
                    if skinned == 0.0 {
                        assert!(
                            d < 1e-12,
                            "vertex {v} moved without weight on joint {joint}'s subtree"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn vertex_gradients_match_finite_differences() {
    for m in [builtin(Side::Right), fake_mano(Side::Left)] {
        let d = Device::Cpu;
        let pose0: Vec<f64> = (0..48).map(|i| ((i as f64 * 1.7).sin()) * 0.4).collect();
        let trans0 = vec![0.05, -0.02, 0.3];
        let betas = Tensor::from_vec(
            (0..10).map(|i| i as f64 * 0.1 - 0.4).collect::<Vec<_>>(),
            (1, 10),
            &d,
        )
        .unwrap();
        let probe = Tensor::from_vec(
            (0..m.num_vertices() * 3)
                .map(|i| ((i as f64) * 0.37).cos())
                .collect::<Vec<_>>(),
            (1, m.num_vertices(), 3),
            &d,
        )
        .unwrap();
        let loss = |pose: &Tensor, trans: &Tensor| -> Tensor {
            let out = m.forward_axis_angle(pose, &betas, trans).unwrap();
            (out.vertices * &probe).unwrap().sum_all().unwrap()
        };
        let pv = Var::from_tensor(&Tensor::from_slice(&pose0, (1, 48), &d).unwrap()).unwrap();
        let tv = Var::from_tensor(&Tensor::from_slice(&trans0, (1, 3), &d).unwrap()).unwrap();
        let grads = loss(pv.as_tensor(), tv.as_tensor()).backward().unwrap();
        let gp = vec_of(grads.get(pv.as_tensor()).unwrap());
        let gt = vec_of(grads.get(tv.as_tensor()).unwrap());
        let eps = 1e-6;
        let fd = |which: usize, i: usize| -> f64 {
            let (mut p, mut t) = (pose0.clone(), trans0.clone());
            let eval = |p: &Vec<f64>, t: &Vec<f64>| {
                loss(
                    &Tensor::from_slice(p, (1, 48), &d).unwrap(),
                    &Tensor::from_slice(t, (1, 3), &d).unwrap(),
                )
                .to_scalar::<f64>()
                .unwrap()
            };
            let target = if which == 0 { &mut p[i] } else { &mut t[i] };
            *target += eps;
            let plus = eval(&p, &t);
            let target = if which == 0 { &mut p[i] } else { &mut t[i] };
            *target -= 2.0 * eps;
            let minus = eval(&p, &t);
            (plus - minus) / (2.0 * eps)
        };
        for i in 0..48 {
            let f = fd(0, i);
            assert!(
                (f - gp[i]).abs() <= 1e-5 * (1.0 + f.abs()),
                "d/dpose[{i}]: autograd {} vs finite difference {f}",
                gp[i]
            );
        }
        for i in 0..3 {
            let f = fd(1, i);
            assert!(
                (f - gt[i]).abs() <= 1e-5 * (1.0 + f.abs()),
                "d/dtrans[{i}]: autograd {} vs finite difference {f}",
                gt[i]
            );
        }
    }
}

#[test]
fn left_hand_is_the_mirror_of_the_right() {
    let (r, l) = (builtin(Side::Right), builtin(Side::Left));
    let mirror = Tensor::new(&[1.0f64, 1.0, -1.0], &Device::Cpu).unwrap();
    assert!(max_diff(&l.v_template, &r.v_template.broadcast_mul(&mirror).unwrap()) < 1e-12);
    // A mirrored pose (axis-angle (x, y, z) -> (-x, -y, z)) gives the mirrored hand.
    let pose: Vec<f64> = (0..48).map(|i| ((i as f64 * 0.9).cos()) * 0.5).collect();
    let mut mpose = pose.clone();
    for j in 0..16 {
        mpose[j * 3] *= -1.0;
        mpose[j * 3 + 1] *= -1.0;
    }
    let a = pose_out(&r, &pose, [0.01, 0.02, 0.03]);
    let b = pose_out(&l, &mpose, [0.01, 0.02, -0.03]);
    assert!(max_diff(&b.vertices, &a.vertices.broadcast_mul(&mirror).unwrap()) < 1e-12);
    assert!(
        signed_volume(&vec_of(&l.v_template), &l.faces) > 0.0,
        "left faces still point outward"
    );
    // MANO: the tips differ by side, and a side that contradicts the file name is refused.
    assert_eq!(fake_mano(Side::Left).tips, MANO_TIPS_LEFT);
    let right_file = tmp("MANO_RIGHT_sidecheck.pkl");
    write_fake_mano_pickle(&right_file, 7).unwrap();
    let err = mano::load(&right_file, Side::Left, true)
        .unwrap_err()
        .to_string();
    assert!(err.contains("file name says right"), "{err}");
}

#[test]
fn flat_hand_mean_false_adds_hands_mean() {
    let p = tmp("MANO_RIGHT_mean.pkl");
    write_fake_mano_pickle(&p, 3).unwrap();
    let curled = mano::load(&p, Side::Right, false).unwrap();
    let flat = mano::load(&p, Side::Right, true).unwrap();
    let mut pose = vec![0.0; 48];
    pose[3..].copy_from_slice(&flat.hands_mean);
    assert!(flat.hands_mean.iter().any(|x| *x != 0.0));
    let a = pose_out(&curled, &[0.0; 48], [0.0; 3]);
    let b = pose_out(&flat, &pose, [0.0; 3]);
    assert!(max_diff(&a.vertices, &b.vertices) < 1e-12);
}

#[test]
fn converted_npz_and_safetensors_copies_load_the_same_model() {
    let m = fake_mano(Side::Right);
    let v = m.num_vertices();
    // Convert back to the MANO field layout, as a user's conversion script would write it.
    let to_v3k = |rows: &Tensor, k: usize| {
        rows.reshape((k, v, 3))
            .unwrap()
            .permute((1, 2, 0))
            .unwrap()
            .contiguous()
            .unwrap()
    };
    let faces: Vec<i64> = m.faces.iter().flatten().map(|&x| x as i64).collect();
    let fields: Vec<(&str, Tensor)> = vec![
        ("v_template", m.v_template.clone()),
        ("shapedirs", to_v3k(&m.shapedirs, 10)),
        ("posedirs", to_v3k(m.posedirs.as_ref().unwrap(), 135)),
        ("J_regressor", m.j_regressor.clone()),
        ("weights", m.weights.clone()),
        (
            "f",
            Tensor::from_vec(faces, (m.faces.len(), 3), &Device::Cpu).unwrap(),
        ),
    ];
    let npz = tmp("mano_right.npz");
    Tensor::write_npz(&fields, &npz).unwrap();
    let st = tmp("mano_right.safetensors");
    let map: HashMap<String, Tensor> = fields
        .iter()
        .map(|(k, t)| (k.to_string(), t.clone()))
        .collect();
    candle_core::safetensors::save(&map, &st).unwrap();
    let pose: Vec<f64> = (0..48).map(|i| (i as f64 * 0.3).sin() * 0.3).collect();
    let reference = pose_out(&m, &pose, [0.0; 3]);
    for p in [npz, st] {
        let copy = mano::load(&p, Side::Right, true).unwrap();
        assert!(
            max_diff(
                &pose_out(&copy, &pose, [0.0; 3]).vertices,
                &reference.vertices
            ) < 1e-12,
            "{}",
            p.display()
        );
    }
}

#[test]
fn bad_mano_files_give_clear_errors() {
    let good = super::fake_mano::fake_mano_pickle(1);
    let check = |name: &str, bytes: &[u8], expect: &str| {
        let p = tmp(name);
        std::fs::write(&p, bytes).unwrap();
        let e = format!("{:#}", mano::load(&p, Side::Right, true).unwrap_err());
        assert!(e.contains(expect), "{name}: '{e}' lacks '{expect}'");
        assert!(e.contains(name), "{name}: the error names the file: {e}");
    };
    check("truncated.pkl", &good[..good.len() / 2], "truncated");
    check("garbage.pkl", b"\xff\xfe not a pickle", "pickle");
    check("empty.pkl", b"", "pickle");
    check("wrong.ext", &good, "extension");
    check("bad.npz", b"PK not a zip", ".npz");
    // A list instead of a dict.
    check("list.pkl", b"\x80\x02]q\x00.", "expected a dict");
    // A valid pickle whose v_template has the wrong shape: rewrite the (778, 3) header to (777, 3).
    let mut wrong = good.clone();
    let needle = [b'J', 0x0a, 0x03, 0, 0, b'J', 3, 0, 0, 0];
    let at = wrong
        .windows(needle.len())
        .position(|w| w == needle)
        .expect("v_template shape in the stream");
    wrong[at + 1] = 0x09;
    check("shape.pkl", &wrong, "v_template");
    // Missing field: a dict with only v_template.
    let mut w = b"\x80\x02}(U\x0av_template".to_vec();
    let start = good.windows(12).position(|x| x == b"cnumpy.core.").unwrap();
    let end = good
        .windows(11)
        .position(|x| x == b"U\x09shapedirs")
        .unwrap();
    w.extend_from_slice(&good[start..end]);
    w.extend_from_slice(b"u.");
    check("missing.pkl", &w, "missing field 'shapedirs'");
}

#[test]
fn a_batch_gives_the_same_result_as_one_at_a_time() {
    for m in [builtin(Side::Right), fake_mano(Side::Right)] {
        let d = Device::Cpu;
        let poses: Vec<Vec<f64>> = (0..3)
            .map(|b| {
                (0..48)
                    .map(|i| ((i + 7 * b) as f64 * 0.61).sin() * 0.5)
                    .collect()
            })
            .collect();
        let flat: Vec<f64> = poses.iter().flatten().copied().collect();
        let betas = Tensor::from_vec(
            (0..30)
                .map(|i| (i as f64 * 0.3).cos() * 0.5)
                .collect::<Vec<_>>(),
            (3, 10),
            &d,
        )
        .unwrap();
        let trans = Tensor::from_vec(
            (0..9).map(|i| i as f64 * 0.01).collect::<Vec<_>>(),
            (3, 3),
            &d,
        )
        .unwrap();
        let all = m
            .forward_axis_angle(
                &Tensor::from_vec(flat, (3, 48), &d).unwrap(),
                &betas,
                &trans,
            )
            .unwrap();
        for b in 0..3 {
            let one = m
                .forward_axis_angle(
                    &Tensor::from_slice(&poses[b], (1, 48), &d).unwrap(),
                    &betas.narrow(0, b, 1).unwrap(),
                    &trans.narrow(0, b, 1).unwrap(),
                )
                .unwrap();
            assert!(max_diff(&all.vertices.narrow(0, b, 1).unwrap(), &one.vertices) < 1e-12);
            assert!(max_diff(&all.joints.narrow(0, b, 1).unwrap(), &one.joints) < 1e-12);
        }
    }
}

#[test]
fn track_joints_without_skinning_equal_the_full_forward() {
    use nalgebra::{Rotation3, Vector3};
    // A MANO-format model (pose blend shapes, dense weights) and the built-in hand.
    for m in [fake_mano(Side::Right), builtin(Side::Left)] {
        let track = crate::motion::HandTrack {
            side: m.side,
            rotations: (0..3)
                .map(|f| {
                    std::array::from_fn(|j| {
                        Rotation3::from_euler_angles(0.1 * f as f64, 0.2 * (j % 4) as f64, -0.1)
                    })
                })
                .collect(),
            wrist: (0..3)
                .map(|f| Vector3::new(0.01 * f as f64, 0.2, -0.1))
                .collect(),
            betas: [0.5, -0.3, 0.2, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0],
        };
        let full = vec_of(&m.forward_track(&track, None).unwrap().joints);
        let fast: Vec<f64> = m
            .forward_track_joints(&track)
            .unwrap()
            .into_iter()
            .flatten()
            .flatten()
            .collect();
        assert_eq!(full.len(), fast.len());
        let d = full
            .iter()
            .zip(&fast)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(d < 1e-12, "{}: joints differ by {d} m", m.side);
    }
}
