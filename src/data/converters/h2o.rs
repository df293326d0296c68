//! `sight convert h2o`: the H2O release (see `DATASETS.md`) into the dataset format.
//!
//! Reads, under ROOT: the split files `label_split/action_{train,val}.txt` (one row per sample:
//! sequence path, action id, first and last frame; train -> train, val -> test, the unlabelled
//! test file is skipped), and per sequence the egocentric camera `cam4/`: `rgb/%06d.png`,
//! `cam_intrinsics.txt`, `cam_pose/%06d.txt` (camera to world), `hand_pose_mano/%06d.txt` (both
//! hands, left first) and `obj_pose_rt/%06d.txt` (object class and mesh-to-camera pose), and the
//! object meshes `object/<name>/<name>.obj`. Every pose of a sample is moved into the optical frame
//! of its first frame's camera: `inv(C_start) C_t p_t`.

use super::windows::{self, HandFrame, SourceFrame, WindowPolicy};
use super::{
    ManoPair, Options, Output, Report, Skip, SkipCtx, SkipKind, read_numbers, run_parallel, skip,
};
use crate::data::format::{SequenceInfo, Split};
use crate::geometry::mesh::Mesh;
use crate::motion::{BETAS, HAND_JOINTS, Side};
use crate::render::Intrinsics;
use anyhow::{Result, bail};
use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Object class id (1-8) -> name, as the mesh folders are named.
pub const OBJECTS: [&str; 8] = [
    "book",
    "espresso",
    "lotion",
    "spray",
    "milk",
    "cocoa",
    "chips",
    "cappuccino",
];

/// The 36 action names (id 1-36), which are the task texts.
pub fn action_name(id: usize) -> Option<String> {
    let o = |i: usize| OBJECTS[i - 1];
    let name = match id {
        1..=8 => format!("grab {}", o(id)),
        9..=16 => format!("place {}", o(id - 8)),
        17..=19 => format!("open {}", ["lotion", "milk", "chips"][id - 17]),
        20..=22 => format!("close {}", ["lotion", "milk", "chips"][id - 20]),
        23 => "pour milk".into(),
        24..=27 => format!(
            "take out {}",
            ["espresso", "cocoa", "chips", "cappuccino"][id - 24]
        ),
        28..=30 => format!("put in {}", ["espresso", "cocoa", "cappuccino"][id - 28]),
        31 => "apply lotion".into(),
        32 => "apply spray".into(),
        33 => "read book".into(),
        34 => "read espresso".into(),
        35 => "spray spray".into(),
        36 => "squeeze lotion".into(),
        _ => return None,
    };
    Some(name)
}

/// H2O-specific choices.
#[derive(Clone, Debug)]
pub struct H2oOptions {
    /// Frame rate of the recordings (30 fps, DATASETS.md: likely).
    pub source_fps: f64,
}

impl Default for H2oOptions {
    fn default() -> Self {
        H2oOptions { source_fps: 30.0 }
    }
}

/// One row of a split file.
#[derive(Clone, Debug)]
struct Row {
    file: PathBuf,
    id: usize,
    path: String,
    action: usize,
    start: usize,
    end: usize,
    split: Split,
}

fn read_split(file: &Path, split: Split) -> Result<Vec<Row>> {
    let text = std::fs::read_to_string(file)
        .map_err(|e| anyhow::anyhow!("cannot read split file {}: {e}", file.display()))?;
    let mut rows = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let w: Vec<&str> = line.split_whitespace().collect();
        if w.is_empty() || (n == 0 && w[0].parse::<usize>().is_err()) {
            continue; // the header
        }
        let num = |i: usize| -> Result<usize> {
            w.get(i).and_then(|x| x.parse().ok()).ok_or_else(|| {
                anyhow::anyhow!(
                    "split file {} line {}: column {} is not a number (expected 'id path action_label start_act end_act start_frame end_frame')",
                    file.display(),
                    n + 1,
                    i + 1
                )
            })
        };
        let (start, end) = (num(3)?, num(4)?);
        if end < start {
            bail!(
                "split file {} line {}: end_act {end} is before start_act {start}",
                file.display(),
                n + 1
            );
        }
        rows.push(Row {
            file: file.to_path_buf(),
            id: num(0)?,
            path: w.get(1).unwrap_or(&"").trim_matches('/').to_string(),
            action: num(2)?,
            start,
            end,
            split,
        });
    }
    Ok(rows)
}

/// The first existing spelling of a folder.
fn either(dir: &Path, names: &[&str]) -> PathBuf {
    names
        .iter()
        .map(|n| dir.join(n))
        .find(|p| p.is_dir())
        .unwrap_or_else(|| dir.join(names[0]))
}

/// `subjectN/...` or `subjectN_ego/...`.
fn sequence_dir(root: &Path, path: &str) -> PathBuf {
    let direct = root.join(path);
    if direct.is_dir() {
        return direct;
    }
    let mut parts: Vec<String> = path.split('/').map(String::from).collect();
    if let Some(first) = parts.first_mut() {
        *first = match first.strip_suffix("_ego") {
            Some(s) => s.to_string(),
            None => format!("{first}_ego"),
        };
    }
    let alt = root.join(parts.join("/"));
    if alt.is_dir() { alt } else { direct }
}

fn matrix(v: &[f64], file: &Path) -> std::result::Result<Isometry3<f64>, Skip> {
    let m = Matrix4::from_row_slice(v);
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if err > 1e-3
        || r.determinant() < 0.0
        || (m.row(3) - nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0))
            .abs()
            .max()
            > 1e-6
    {
        return Err(skip(
            SkipKind::BadFile,
            file,
            "not a rigid 4x4 transform (rotation not orthonormal or last row not 0 0 0 1)",
        ));
    }
    let rot = Rotation3::from_matrix(&r);
    Ok(Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

struct Frame {
    cam: Isometry3<f64>,
    hands: Vec<(HandFrame, [f64; BETAS])>,
    object: Isometry3<f64>,
    class: usize,
}

fn read_frame(cam4: &Path, t: usize, mano: &ManoPair) -> std::result::Result<Frame, Skip> {
    let name = format!("{t:06}.txt");
    let cp = cam4.join("cam_pose").join(&name);
    let cam = matrix(&read_numbers(&cp, 16)?, &cp)?;
    let hp = either(cam4, &["hand_pose_mano", "hand_pose_MANO"]).join(&name);
    let h = read_numbers(&hp, 124)?;
    let mut hands = Vec::new();
    for (side, o) in [(Side::Left, 0), (Side::Right, 62)] {
        let v = &h[o..o + 62];
        if v[0] < 0.5 {
            continue; // not annotated
        }
        let trans = Vector3::new(v[1], v[2], v[3]);
        let pose = &v[4..52];
        let mut betas = [0.0; BETAS];
        betas.copy_from_slice(&v[52..62]);
        let j0 = mano.rest_wrist(side, &betas).skip(SkipKind::BadFile, &hp)?;
        let rotations: [Rotation3<f64>; HAND_JOINTS] = std::array::from_fn(|j| {
            Rotation3::from_scaled_axis(Vector3::new(pose[3 * j], pose[3 * j + 1], pose[3 * j + 2]))
        });
        hands.push((
            HandFrame {
                side,
                rotations,
                wrist: j0 + trans,
            },
            betas,
        ));
    }
    let op = either(cam4, &["obj_pose_rt", "obj_pose_RT"]).join(&name);
    let o = read_numbers(&op, 17)?;
    let class = o[0].round() as usize;
    if !(1..=OBJECTS.len()).contains(&class) || (o[0] - class as f64).abs() > 1e-6 {
        return Err(skip(
            SkipKind::BadFile,
            &op,
            format!("object class {} is not one of 1-8", o[0]),
        ));
    }
    Ok(Frame {
        cam,
        hands,
        object: matrix(&o[1..], &op)?,
        class,
    })
}

struct Ctx<'a> {
    root: &'a Path,
    opts: &'a Options,
    hopts: &'a H2oOptions,
    mano: &'a ManoPair,
    out: &'a Output,
    meshes: HashMap<usize, std::result::Result<String, Skip>>,
}

/// Converts an H2O release at `root` into a dataset at `out`.
pub fn convert(
    root: &Path,
    mano: &ManoPair,
    out_dir: &Path,
    opts: &Options,
    hopts: &H2oOptions,
) -> Result<(PathBuf, Report)> {
    let split_dir = match &opts.split_file {
        Some(p) if p.is_dir() => p.clone(),
        Some(p) => bail!(
            "--split-file {}: for H2O, give the folder holding action_train.txt and action_val.txt",
            p.display()
        ),
        None => {
            let d = either(root, &["label_split", "action_labels"]);
            if !d.is_dir() {
                bail!(
                    "{}: no label_split/ folder with action_train.txt and action_val.txt (the official split files); is this the H2O root, or pass --split-file DIR",
                    root.display()
                );
            }
            d
        }
    };
    let mut rows = read_split(&split_dir.join("action_train.txt"), Split::Train)?;
    rows.extend(read_split(&split_dir.join("action_val.txt"), Split::Test)?);
    let mut report = Report::default();
    let test = split_dir.join("action_test.txt");
    if test.is_file() {
        // Its labels are withheld, so it cannot give task texts: counted, not converted.
        report.out_of_scope += std::fs::read_to_string(&test)
            .map(|t| t.lines().count().saturating_sub(1))
            .unwrap_or(0);
    }
    let out = Output::create(out_dir)?;
    let mut meshes = HashMap::new();
    for (i, name) in OBJECTS.iter().enumerate() {
        let p = root.join("object").join(name).join(format!("{name}.obj"));
        let r = if p.is_file() {
            Mesh::read_obj(&p).skip(SkipKind::Mesh, &p).and_then(|m| {
                let key = format!("h2o-{name}");
                out.write_mesh(&key, name, &key, &[m], None)
                    .skip(SkipKind::Mesh, &p)?;
                Ok(key)
            })
        } else {
            Err(skip(SkipKind::MissingFile, &p, "no object mesh"))
        };
        meshes.insert(i + 1, r);
    }
    let ctx = Ctx {
        root,
        opts,
        hopts,
        mano,
        out: &out,
        meshes,
    };
    run_parallel(
        &rows,
        opts.threads,
        "h2o",
        &mut report,
        opts.strict,
        |row| {
            let what = format!(
                "{} row {} ({})",
                row.file
                    .file_name()
                    .and_then(|n| n.to_str())
                    .unwrap_or("split"),
                row.id,
                row.path
            );
            match sample(&ctx, row) {
                Ok(skips) => skips,
                Err(mut e) => {
                    e.what = what;
                    vec![e]
                }
            }
        },
    )?;
    let path = super::finish(out, &mut report, mano)?;
    Ok((path, report))
}

fn sample(ctx: &Ctx, row: &Row) -> std::result::Result<Vec<Skip>, Skip> {
    let seq = sequence_dir(ctx.root, &row.path);
    let cam4 = seq.join("cam4");
    if !cam4.is_dir() {
        return Err(skip(
            SkipKind::MissingFile,
            &cam4,
            "no egocentric camera folder (cam4)",
        ));
    }
    let task = action_name(row.action).ok_or_else(|| {
        skip(
            SkipKind::BadFile,
            &row.file,
            format!("action label {} is not one of 1-36", row.action),
        )
    })?;
    let ki = cam4.join("cam_intrinsics.txt");
    let k = read_numbers(&ki, 6)?;
    let mut frames = Vec::new();
    let mut first_cam: Option<Isometry3<f64>> = None;
    let mut class = None;
    for t in row.start..=row.end {
        let f = read_frame(&cam4, t, ctx.mano)?;
        let c0 = *first_cam.get_or_insert(f.cam);
        if *class.get_or_insert(f.class) != f.class {
            return Err(skip(
                SkipKind::BadFile,
                &either(&cam4, &["obj_pose_rt", "obj_pose_RT"]).join(format!("{t:06}.txt")),
                "the object class changes within the sample",
            ));
        }
        // Into the first frame's camera: p0 = inv(C_start) C_t p_t.
        let m = c0.inverse() * f.cam;
        let hands = f
            .hands
            .into_iter()
            .map(|(mut h, b)| {
                h.wrist = m.transform_point(&h.wrist.into()).coords;
                h.rotations[0] = m.rotation.to_rotation_matrix() * h.rotations[0];
                (h, b)
            })
            .collect::<Vec<_>>();
        frames.push((
            SourceFrame {
                number: t,
                hands: hands.iter().map(|(h, _)| h.clone()).collect(),
                parts: vec![m * f.object],
            },
            hands
                .into_iter()
                .map(|(h, b)| (h.side, b))
                .collect::<Vec<_>>(),
        ));
    }
    let class = class.expect("at least one frame");
    let mesh = match ctx.meshes.get(&class) {
        Some(Ok(k)) => k.clone(),
        Some(Err(e)) => return Err(e.clone()),
        None => unreachable!("class checked"),
    };
    let src: Vec<SourceFrame> = frames.iter().map(|(f, _)| f.clone()).collect();
    let betas_of = |side: Side| -> [f64; BETAS] {
        frames
            .iter()
            .find_map(|(_, bs)| bs.iter().find(|(s, _)| *s == side).map(|(_, b)| *b))
            .unwrap_or([0.0; BETAS])
    };
    let policy = ctx.opts.windows.unwrap_or(WindowPolicy::First);
    let wins = windows::windows(
        src.len(),
        ctx.hopts.source_fps,
        ctx.opts.frames,
        ctx.opts.fps,
        ctx.opts.short,
        policy,
    );
    if wins.is_empty() {
        return Err(skip(
            SkipKind::TooShort,
            &row.file,
            format!(
                "{} frames at {} fps is shorter than one window of {} frames at {} fps",
                src.len(),
                ctx.hopts.source_fps,
                ctx.opts.frames,
                ctx.opts.fps
            ),
        ));
    }
    let hand_dir = either(&cam4, &["hand_pose_mano", "hand_pose_MANO"]);
    let mut skips = Vec::new();
    let n_wins = wins.len();
    for (wi, pos) in wins.into_iter().enumerate() {
        let start_i = pos[0].round() as usize;
        let start = src[start_i].number;
        let r = (|| {
            // Re-express the window in its own first camera when it does not start the row.
            let mut part = src.clone();
            if start_i > 0 {
                let c = ctx_cam(&cam4, start)?;
                let c0 = ctx_cam(&cam4, row.start)?;
                let m = c.inverse() * c0;
                for f in &mut part {
                    for h in &mut f.hands {
                        h.wrist = m.transform_point(&h.wrist.into()).coords;
                        h.rotations[0] = m.rotation.to_rotation_matrix() * h.rotations[0];
                    }
                    for p in &mut f.parts {
                        *p = m * *p;
                    }
                }
            }
            let motion = windows::resample(&part, &pos, ctx.opts.fps, betas_of)
                .map_err(|e| skip(SkipKind::NoHand, &hand_dir, e))?;
            let img_path = cam4.join("rgb").join(format!("{start:06}.png"));
            if !img_path.is_file() {
                return Err(skip(
                    SkipKind::MissingFile,
                    &img_path,
                    "no image for the sample's first frame",
                ));
            }
            let img = image::open(&img_path)
                .skip(SkipKind::BadFile, &img_path)?
                .to_rgb8();
            if k[4].round() as u32 != img.width() || k[5].round() as u32 != img.height() {
                return Err(skip(
                    SkipKind::BadFile,
                    &ki,
                    format!(
                        "says {}x{} but {} is {}x{}",
                        k[4],
                        k[5],
                        img_path.display(),
                        img.width(),
                        img.height()
                    ),
                ));
            }
            let intrinsics = Intrinsics {
                fx: k[0],
                fy: k[1],
                cx: k[2],
                cy: k[3],
                width: img.width(),
                height: img.height(),
            };
            let wrist_px = super::wrist_pixels(&motion, &intrinsics)
                .map_err(|e| skip(SkipKind::BadFile, &hand_dir, e))?;
            let words: Vec<&str> = task.split(' ').collect();
            let split_name = if row.split == Split::Train {
                "train"
            } else {
                "val"
            };
            let suffix = if n_wins > 1 {
                format!("-w{wi}")
            } else {
                String::new()
            };
            let info = SequenceInfo {
                id: format!(
                    "h2o-{split_name}-{:04}-{}{suffix}",
                    row.id,
                    row.path.replace('/', "-")
                ),
                source: "h2o".into(),
                category: OBJECTS[class - 1].into(),
                instance: mesh.clone(),
                action: words[..words.len() - 1].join(" "),
                task: task.clone(),
                hands: motion.hands.iter().map(|h| h.side).collect(),
                articulated: false,
                split: row.split,
                frames: 0,
                fps: ctx.opts.fps,
                motion: String::new(),
                image: String::new(),
                wrist_px,
                intrinsics,
                mesh: mesh.clone(),
            };
            ctx.out
                .write_sample(info, &motion, &img)
                .skip(SkipKind::BadFile, &img_path)
        })();
        if let Err(mut e) = r {
            e.what = format!(
                "{} row {} ({}) from frame {start}",
                row.file
                    .file_name()
                    .and_then(|n| n.to_str())
                    .unwrap_or("split"),
                row.id,
                row.path
            );
            skips.push(e);
        }
    }
    Ok(skips)
}

fn ctx_cam(cam4: &Path, t: usize) -> std::result::Result<Isometry3<f64>, Skip> {
    let cp = cam4.join("cam_pose").join(format!("{t:06}.txt"));
    matrix(&read_numbers(&cp, 16)?, &cp)
}
