//! The synthetic world end to end: determinism, grasp penetration measured with a mesh inside test,
//! instance split, images that depend on the object, and the reader's errors on corrupted files.

mod common;
use common::*;
use sight::data::format::{Dataset, Split};
use sight::geometry::inside::Solid;
use sight::geometry::mesh::Mesh;
use sight::hand::builtin::builtin;
use sight::motion::Side;
use std::collections::{HashMap, HashSet};
use std::path::Path;

fn synth(dir: &Path, n: usize, seed: u64) -> Dataset {
    let out = sight(&[
        "synth",
        "--out",
        dir.to_str().unwrap(),
        "--sequences",
        &n.to_string(),
        "--seed",
        &seed.to_string(),
        "--instances",
        "8",
    ]);
    assert!(
        out.status.success(),
        "synth failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    Dataset::open(dir).unwrap()
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for sub in ["motion", "images"] {
        let mut names: Vec<_> = std::fs::read_dir(dir.join(sub))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        names.sort();
        for p in names {
            out.push((
                p.file_name().unwrap().to_string_lossy().to_string(),
                std::fs::read(&p).unwrap(),
            ));
        }
    }
    out.push((
        "index.json".into(),
        std::fs::read(dir.join("index.json")).unwrap(),
    ));
    out
}

#[test]
fn same_seed_same_dataset_other_seed_other_dataset() {
    let (a, b, c) = (scratch("synth-a"), scratch("synth-b"), scratch("synth-c"));
    synth(&a, 12, 5);
    synth(&b, 12, 5);
    synth(&c, 12, 6);
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    assert_eq!(fa.len(), fb.len());
    for (x, y) in fa.iter().zip(&fb) {
        assert!(
            x == y,
            "{} differs between two runs with the same seed",
            x.0
        );
    }
    let differing = fa.iter().zip(&fc).filter(|(x, y)| x.1 != y.1).count();
    assert!(
        differing > fa.len() / 2,
        "another seed changes the data ({differing} of {} files differ)",
        fa.len()
    );
    assert!(a.join("contact_sheet.png").is_file());
}

/// Posed hand vertices of every `step`-th frame of a sequence, in the camera frame.
fn hand_vertices(
    ds: &Dataset,
    seq: &sight::data::format::SequenceInfo,
    step: usize,
) -> Vec<(usize, Vec<nalgebra::Vector3<f64>>)> {
    let m = ds.load_motion(seq).unwrap();
    let mut out = Vec::new();
    for h in &m.hands {
        let model = builtin(h.side);
        let frames: Vec<usize> = (0..m.frames()).step_by(step).collect();
        let v: Vec<f64> = model
            .forward_track(h, Some(&frames))
            .unwrap()
            .vertices
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let nv = model.num_vertices();
        for (i, &f) in frames.iter().enumerate() {
            out.push((
                f,
                (0..nv)
                    .map(|k| {
                        nalgebra::Vector3::new(
                            v[(i * nv + k) * 3],
                            v[(i * nv + k) * 3 + 1],
                            v[(i * nv + k) * 3 + 2],
                        )
                    })
                    .collect(),
            ));
        }
    }
    out
}

#[test]
fn grasps_penetrate_the_object_by_at_most_a_few_millimetres() {
    let dir = scratch("synth-pen");
    let ds = synth(&dir, 40, 11);
    let mut per_seq = Vec::new();
    for seq in &ds.index.sequences {
        let mesh = ds.load_mesh(&seq.mesh).unwrap();
        let motion = ds.load_motion(seq).unwrap();
        let parts = &motion.object.as_ref().unwrap().parts;
        let mut worst: f64 = 0.0;
        for (f, verts) in hand_vertices(&ds, seq, 13) {
            let posed: Vec<Mesh> = mesh
                .parts
                .iter()
                .zip(parts)
                .map(|(m, p)| m.transformed(&p[f]))
                .collect();
            let solid = Solid::new(&Mesh::merged(&posed)).unwrap();
            for v in &verts {
                worst = worst.max(solid.depth(v));
            }
        }
        per_seq.push((worst, seq.task.clone()));
    }
    per_seq.sort_by(|a, b| a.0.partial_cmp(&b.0).unwrap());
    let median = per_seq[per_seq.len() / 2].0;
    let max = per_seq.last().unwrap();
    eprintln!(
        "grasp penetration over {} sequences: median of per-sequence max {:.2} mm, max {:.2} mm ({})",
        per_seq.len(),
        median * 1e3,
        max.0 * 1e3,
        max.1
    );
    assert!(median < 0.003, "median per-sequence max depth {median} m");
    assert!(
        max.0 < 0.005,
        "deepest penetration {} m in '{}'",
        max.0,
        max.1
    );
}

#[test]
fn instance_split_is_disjoint_and_covers_every_group() {
    let dir = scratch("synth-split");
    let ds = synth(&dir, 60, 3);
    let mut splits: HashMap<&str, HashSet<Split>> = HashMap::new();
    let mut groups: HashMap<(String, String), HashSet<Split>> = HashMap::new();
    for s in &ds.index.sequences {
        splits.entry(&s.instance).or_default().insert(s.split);
        let verb = if s.action == "open" || s.action == "close" {
            "open/close".to_string()
        } else {
            s.action.clone()
        };
        groups
            .entry((verb, s.category.clone()))
            .or_default()
            .insert(s.split);
    }
    for (inst, sp) in &splits {
        assert_eq!(sp.len(), 1, "instance {inst} is in both splits");
    }
    assert_eq!(groups.len(), 10, "all ten category-action groups");
    let train = ds.sequences(Some(Split::Train)).count() as f64;
    let share = train / ds.index.sequences.len() as f64;
    assert!(
        (0.6..0.9).contains(&share),
        "about 3:1 train:test, got train share {share}"
    );
    // Two-hand sequences exist and list both hands, right first.
    assert!(
        ds.index
            .sequences
            .iter()
            .any(|s| s.hands == vec![Side::Right, Side::Left])
    );
}

#[test]
fn images_depend_on_the_object_instance() {
    use rand::SeedableRng;
    use sight::data::synth::objects::{CATEGORIES, build};
    use sight::render::{Camera, Drawable, Intrinsics, Look, render};
    let k = Intrinsics::from_fov(128, 128, 1.0);
    let look = Look {
        light: nalgebra::Vector3::new(0.2, -0.4, 1.0),
        ambient: 0.35,
        ground: Some([0.6, 0.55, 0.5]),
        checker: 0.0,
        sky: ([0.8; 3], [0.7; 3]),
    };
    for c in CATEGORIES {
        let a = build(c, 0, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        let b = build(c, 1, &mut rand_chacha::ChaCha8Rng::seed_from_u64(2));
        let cam = Camera::look_at(
            k,
            nalgebra::Vector3::new(0.0, -0.45, 0.35),
            nalgebra::Vector3::new(0.0, 0.0, 0.04),
            nalgebra::Vector3::z(),
        );
        let draw = |o: &sight::data::synth::objects::ObjectModel| {
            let m = o.posed(0.0);
            // Same colour for both, so only the shape can make a difference.
            render(
                &cam,
                &look,
                &[Drawable {
                    mesh: &m,
                    colour: [0.8, 0.2, 0.2],
                }],
            )
        };
        let empty = render(&cam, &look, &[]);
        let diff = |p: &image::RgbImage, q: &image::RgbImage| {
            p.pixels()
                .zip(q.pixels())
                .filter(|(p, q)| p.0.iter().zip(q.0.iter()).any(|(x, y)| x.abs_diff(*y) > 20))
                .count()
        };
        let (ia, ib) = (draw(&a), draw(&b));
        let footprint = diff(&ia, &empty).max(diff(&ib, &empty));
        let differing = diff(&ia, &ib);
        assert!(footprint > 20, "{c:?} is visible");
        assert!(
            differing * 10 > footprint,
            "{c:?}: two instances differ in {differing} of {footprint} object pixels"
        );
        assert_eq!(draw(&a), ia, "rendering is deterministic");
    }
}

#[test]
fn the_reader_rejects_corrupted_files_with_clear_errors() {
    let dir = scratch("synth-bad");
    let ds = synth(&dir, 10, 2);
    ds.check_all().unwrap();
    let index = std::fs::read_to_string(dir.join("index.json")).unwrap();
    let expect_open_err = |text: &str, needle: &str| {
        std::fs::write(dir.join("index.json"), text).unwrap();
        let e = format!("{:#}", Dataset::open(&dir).unwrap_err());
        assert!(e.contains(needle), "'{e}' lacks '{needle}'");
        assert!(e.contains("index.json"), "error names the file: {e}");
    };
    expect_open_err(&index[..index.len() / 2], "invalid index");
    expect_open_err(
        &index.replacen("\"split\": \"train\"", "\"split\": \"tarin\"", 1),
        "tarin",
    );
    expect_open_err(
        &index.replacen("\"task\": \"", "\"task\": \"  \", \"x\": \"", 1),
        "unknown field",
    );
    expect_open_err(
        &index.replacen("\"frames\": 196", "\"frames\": 0", 1),
        "frames",
    );
    let first_motion = ds.index.sequences[0].motion.clone();
    expect_open_err(
        &index.replacen(&first_motion, "motion/missing.safetensors", 1),
        "does not exist",
    );
    std::fs::write(dir.join("index.json"), &index).unwrap();
    // A truncated motion file: loading it names the file and says what is wrong.
    let mpath = dir.join(&first_motion);
    let bytes = std::fs::read(&mpath).unwrap();
    std::fs::write(&mpath, &bytes[..bytes.len() / 2]).unwrap();
    let ds = Dataset::open(&dir).unwrap();
    let e = format!("{:#}", ds.load_motion(&ds.index.sequences[0]).unwrap_err());
    assert!(e.contains(&first_motion) && e.contains("truncated"), "{e}");
    assert!(ds.check_all().is_err());
    // A motion with the wrong frame count for its index entry.
    let mut seq = ds.index.sequences[1].clone();
    seq.frames = 100;
    let e = format!("{:#}", ds.load_motion(&seq).unwrap_err());
    assert!(e.contains("shape") && e.contains("100"), "{e}");
}

#[test]
fn synth_uses_a_mano_file_when_given() {
    let dir = scratch("synth-mano");
    let mano = dir.join("MANO_RIGHT.pkl");
    sight::hand::fake_mano::write_fake_mano_pickle(&mano, 4).unwrap();
    let out_dir = dir.join("data");
    let out = sight(&[
        "synth",
        "--out",
        out_dir.to_str().unwrap(),
        "--sequences",
        "4",
        "--instances",
        "4",
        "--mano",
        mano.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ds = Dataset::open(&out_dir).unwrap();
    ds.check_all().unwrap();
    // Without a left MANO file, no two-hand sequences are made.
    assert!(
        ds.index
            .sequences
            .iter()
            .all(|s| s.hands == vec![Side::Right])
    );
    let m = ds.load_motion(&ds.index.sequences[0]).unwrap();
    assert!(
        m.hands[0].betas[9] != 0.0,
        "MANO sequences sample all ten betas"
    );
}
