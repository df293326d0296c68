//! `sight convert hoi4d`: the HOI4D release (see `DATASETS.md`) into the dataset format.
//!
//! Reads, under ROOT: `release.txt` (the sequence list; without it the `HOI4D_annotations` tree
//! is walked), `handpose/refinehandpose_right/<seq>/<t>.pickle` (MANO `poseCoeff`, `beta`,
//! `trans`), `HOI4D_annotations/<seq>/objpose/<t>.json` (one entry per part, matched by label),
//! `HOI4D_annotations/<seq>/action/color.json` (the duration, hence the frame rate),
//! `HOI4D_release/<seq>/align_rgb/%05d.jpg`, `camera_params/<camera>/intrin.npy` and the CAD models
//! under `HOI4D_CAD_Model_for_release/`. Only the paper's ten category-task groups are converted,
//! right hand only (the paper's choice for HOI4D).

use super::hinge::{self, Axis};
use super::hoi4d_files::{
    discover, numbered, parse_seq, read_fps, read_hand_pickle, read_intrinsics, read_objpose,
};
use super::windows::{self, HandFrame, SourceFrame, WindowPolicy};
use super::{
    ManoPair, Options, Output, Report, Skip, SkipCtx, SkipKind, read_file, run_parallel, skip,
};
use crate::data::format::{Hinge, SequenceInfo, Split};
use crate::geometry::mesh::Mesh;
use crate::motion::{BETAS, HAND_JOINTS, Side};
use crate::render::Intrinsics;
use anyhow::{Result, bail};
use nalgebra::{Isometry3, Rotation3, Vector3};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// A HOI4D object category the paper uses.
#[derive(Clone, Debug)]
pub struct Category {
    /// The `C<id>` number.
    pub id: u32,
    /// Folder name under the CAD release (`Kettle`).
    pub folder: &'static str,
    /// Name in task texts (`kettle`).
    pub name: &'static str,
    /// Pose label of the part that stays (lower case).
    pub base: String,
    /// Pose label of the moving part of an articulated object.
    pub moving: Option<String>,
}

fn categories() -> Vec<Category> {
    let c = |id, folder, name, base: &str, moving: Option<&str>| Category {
        id,
        folder,
        name,
        base: base.into(),
        moving: moving.map(Into::into),
    };
    vec![
        c(2, "Mug", "mug", "watercup", None),
        c(
            3,
            "Laptop",
            "laptop",
            "laptopkeyboard",
            Some("laptopdisplay"),
        ),
        c(5, "Bottle", "bottle", "bottleddrinks", None),
        c(8, "Bucket", "bucket", "bucket", Some("buckethandle")),
        c(
            9,
            "Scissors",
            "scissors",
            "scissorsleft",
            Some("scissorsright"),
        ),
        c(11, "Pliers", "pliers", "pliersleft", Some("pliersright")),
        c(12, "Kettle", "kettle", "kettle", None),
        c(13, "Knife", "knife", "knife", None),
        c(
            18,
            "Stapler",
            "stapler",
            "staplerbase",
            Some("staplercover"),
        ),
    ]
}

/// The paper's category-task groups: (category id, task id, action, train and test instances).
pub const GROUPS: [(u32, u32, &str, usize, usize); 10] = [
    (18, 2, "bind", 38, 11),
    (11, 4, "clamp", 27, 9),
    (9, 2, "cut", 40, 12),
    (2, 4, "fill", 24, 7),
    (3, 2, "open/close", 45, 13),
    (5, 2, "pour", 30, 8),
    (12, 2, "pour", 40, 12),
    (2, 5, "pour", 24, 7),
    (8, 2, "pour", 38, 11),
    (13, 4, "slice", 34, 9),
];

/// HOI4D-specific choices (the open points of DATASETS.md).
#[derive(Clone, Debug)]
pub struct Hoi4dOptions {
    /// The laptop group's action word (the paper's "open/close").
    pub laptop_action: String,
    /// Overrides of the part labels: `(category name, base, moving)`.
    pub labels: Vec<(String, String, Option<String>)>,
    /// Largest angle between the mobility file's hinge and the fitted one, radians.
    pub hinge_angle_tol: f64,
    /// Largest distance of the mobility hinge's point from the fitted axis, metres.
    pub hinge_dist_tol: f64,
    /// Frame rate when `action/color.json` gives no duration.
    pub default_fps: f64,
}

impl Default for Hoi4dOptions {
    fn default() -> Self {
        Hoi4dOptions {
            laptop_action: "open/close".into(),
            labels: Vec::new(),
            hinge_angle_tol: 10f64.to_radians(),
            hinge_dist_tol: 0.02,
            default_fps: 15.0,
        }
    }
}

/// One sequence path, parsed.
#[derive(Clone, Debug)]
struct Seq {
    rel: String,
    camera: String,
    cat: u32,
    inst: u32,
    group: usize,
}

/// An instance's prepared object: key, whether articulated, the moving part's fix (pose of its
/// stored mesh relative to its align frame) and the hinge in the base frame.
#[derive(Clone, Debug)]
struct Prepared {
    key: String,
    moving_fix: Option<Isometry3<f64>>,
    axis: Option<Axis>,
}

fn read_mesh(path: &Path) -> std::result::Result<Mesh, Skip> {
    if !path.is_file() {
        return Err(skip(SkipKind::MissingFile, path, "no such mesh"));
    }
    Mesh::read_obj(path).skip(SkipKind::Mesh, path)
}

fn extent(m: &Mesh) -> Vector3<f64> {
    let (lo, hi) = m.bounds();
    let mut e = [hi.x - lo.x, hi.y - lo.y, hi.z - lo.z];
    e.sort_by(f64::total_cmp);
    Vector3::from(e)
}

fn sorted(v: &Vector3<f64>) -> Vector3<f64> {
    let mut e = [v.x.abs(), v.y.abs(), v.z.abs()];
    e.sort_by(f64::total_cmp);
    Vector3::from(e)
}

/// Per articulated mesh, the relative part poses of each converted sample and whether the
/// mesh's hinge came from a mobility file.
type HingeMap = HashMap<String, Vec<(Vec<Isometry3<f64>>, bool)>>;
type HingeLog = Mutex<HingeMap>;

struct Ctx<'a> {
    root: &'a Path,
    cats: Vec<Category>,
    hopts: &'a Hoi4dOptions,
    opts: &'a Options,
    mano: &'a ManoPair,
    out: &'a Output,
    prepared: Mutex<HashMap<(u32, u32), std::result::Result<Prepared, Skip>>>,
}

impl Ctx<'_> {
    fn cat(&self, id: u32) -> &Category {
        self.cats
            .iter()
            .find(|c| c.id == id)
            .expect("grouped category")
    }

    fn cad(&self) -> PathBuf {
        self.root.join("HOI4D_CAD_Model_for_release")
    }

    fn prepare(&self, cat: u32, inst: u32, first: &Seq) -> std::result::Result<Prepared, Skip> {
        let c = self.cat(cat);
        let key = format!("hoi4d-{}-{inst:03}", c.name);
        let instance = key.clone();
        let Some(moving) = &c.moving else {
            let p = self.cad().join(format!("rigid/{}/{inst:03}.obj", c.folder));
            let m = read_mesh(&p)?;
            let pose_file = first_objpose(self.root, first)?;
            if let Some(pp) = read_objpose(&pose_file)?.get(&c.base) {
                check_units(&m, &pp.dims, &p)?;
            }
            self.out
                .write_mesh(&key, c.name, &instance, &[m], None)
                .skip(SkipKind::Mesh, &p)?;
            return Ok(Prepared {
                key,
                moving_fix: None,
                axis: None,
            });
        };
        let dir = self
            .cad()
            .join(format!("articulated/{}/{inst:03}", c.folder));
        let objs = dir.join("objs");
        let mut ks: Vec<String> = std::fs::read_dir(&objs)
            .map_err(|e| skip(SkipKind::MissingFile, &objs, e))?
            .flatten()
            .filter_map(|e| {
                let n = e.file_name().to_string_lossy().to_string();
                n.strip_prefix("new-")
                    .and_then(|r| r.strip_suffix("-align.obj"))
                    .map(String::from)
            })
            .collect();
        ks.sort();
        if ks.len() != 2 {
            return Err(skip(
                SkipKind::Mesh,
                &objs,
                format!("{} new-<k>-align.obj parts, expected 2", ks.len()),
            ));
        }
        let align: Vec<Mesh> = ks
            .iter()
            .map(|k| read_mesh(&objs.join(format!("new-{k}-align.obj"))))
            .collect::<std::result::Result<_, _>>()?;
        let whole: Vec<Mesh> = ks
            .iter()
            .map(|k| read_mesh(&objs.join(format!("new-{k}.obj"))))
            .collect::<std::result::Result<_, _>>()?;
        // Which mesh is which label: the one whose sorted extents match that part's box.
        let pose_file = first_objpose(self.root, first)?;
        let poses = read_objpose(&pose_file)?;
        let dims = |label: &str| {
            poses.get(label).map(|p| sorted(&p.dims)).ok_or_else(|| {
                skip(
                    SkipKind::BadFile,
                    &pose_file,
                    format!("no part labelled '{label}'"),
                )
            })
        };
        let (db, dm) = (dims(&c.base)?, dims(moving)?);
        let cost = |m: &Mesh, d: &Vector3<f64>| (extent(m) - d).norm();
        let straight = cost(&align[0], &db) + cost(&align[1], &dm);
        let crossed = cost(&align[1], &db) + cost(&align[0], &dm);
        let (b, m) = if straight <= crossed { (0, 1) } else { (1, 0) };
        let fit = |i: usize| -> std::result::Result<Isometry3<f64>, Skip> {
            let file = objs.join(format!("new-{}-align.obj", ks[i]));
            let (t, rms) = hinge::kabsch(&whole[i].vertices, &align[i].vertices)
                .skip(SkipKind::Mesh, &file)?;
            if rms > 1e-3 {
                return Err(skip(
                    SkipKind::Mesh,
                    &file,
                    format!(
                        "is not a rigid copy of new-{}.obj (residual {:.1} mm)",
                        ks[i],
                        rms * 1e3
                    ),
                ));
            }
            Ok(t)
        };
        let (a_b, a_m) = (fit(b)?, fit(m)?);
        check_units(&align[b], &db, &objs)?;
        let moving_mesh = whole[m].transformed(&a_b);
        let moving_fix = a_m * a_b.inverse();
        let mob = dir.join("mobility_v2.json");
        let axis = if mob.is_file() {
            let v: serde_json::Value =
                serde_json::from_slice(&read_file(&mob)?).skip(SkipKind::BadFile, &mob)?;
            let j = v
                .as_array()
                .and_then(|l| l.first())
                .and_then(|e| e.get("jointData"))
                .and_then(|d| d.get("axis"))
                .ok_or_else(|| skip(SkipKind::BadFile, &mob, "entry 0 has no jointData.axis"))?;
            let vec3 = |k: &str| -> std::result::Result<Vector3<f64>, Skip> {
                let a = j.get(k).and_then(|x| x.as_array()).filter(|a| a.len() == 3);
                let a = a.ok_or_else(|| {
                    skip(
                        SkipKind::BadFile,
                        &mob,
                        format!("jointData.axis.{k} is not 3 numbers"),
                    )
                })?;
                let x: Vec<f64> = a.iter().filter_map(|x| x.as_f64()).collect();
                if x.len() != 3 || x.iter().any(|x| !x.is_finite()) {
                    return Err(skip(
                        SkipKind::BadFile,
                        &mob,
                        format!("jointData.axis.{k} is not 3 finite numbers"),
                    ));
                }
                Ok(Vector3::new(x[0], x[1], x[2]))
            };
            let (o, d) = (vec3("origin")?, vec3("direction")?);
            if d.norm() < 1e-9 {
                return Err(skip(
                    SkipKind::BadFile,
                    &mob,
                    "jointData.axis.direction is zero",
                ));
            }
            Some(Axis {
                dir: (a_b.rotation * d).normalize(),
                point: a_b.transform_point(&o.into()).coords,
            })
        } else {
            None
        };
        let hinge = axis.map(|a| Hinge {
            axis: a.dir.into(),
            point: a.point.into(),
            range: [0.0, 0.0],
        });
        // Without a mobility file the hinge is fitted from the sequences, then written at finish.
        self.out
            .write_mesh(
                &key,
                c.name,
                &instance,
                &[align[b].clone(), moving_mesh],
                hinge.or(Some(Hinge {
                    axis: [1.0, 0.0, 0.0],
                    point: [0.0; 3],
                    range: [0.0, 0.0],
                })),
            )
            .skip(SkipKind::Mesh, &dir)?;
        Ok(Prepared {
            key,
            moving_fix: Some(moving_fix),
            axis,
        })
    }
}

/// The CAD models are in metres [likely]: a mesh more than 5 times larger or smaller than its
/// pose box (e.g. millimetres) is refused rather than converted at the wrong scale.
fn check_units(m: &Mesh, dims: &Vector3<f64>, file: &Path) -> std::result::Result<(), Skip> {
    let (e, d) = (extent(m).z, sorted(dims).z);
    if d > 0.0 && !(0.2..=5.0).contains(&(e / d)) {
        return Err(skip(
            SkipKind::Mesh,
            file,
            format!("the mesh is {e:.3} units across but its pose box {d:.3} m: not in metres?"),
        ));
    }
    Ok(())
}

fn first_objpose(root: &Path, s: &Seq) -> std::result::Result<PathBuf, Skip> {
    let dir = root.join("HOI4D_annotations").join(&s.rel).join("objpose");
    numbered(&dir, "json")
        .into_values()
        .next()
        .ok_or_else(|| skip(SkipKind::MissingFile, &dir, "no object pose files"))
}

/// The instance split: `--split-file` lines `<C<cat>/N<inst> or a sequence path> <train|test>`,
/// else per group the last `ceil(n * test / (train + test))` of the sorted instances are test
/// (all train when a group has one instance).
fn splits(seqs: &[Seq], file: Option<&Path>) -> Result<HashMap<String, Option<Split>>> {
    let mut out = HashMap::new();
    if let Some(f) = file {
        let text = std::fs::read_to_string(f)
            .map_err(|e| anyhow::anyhow!("cannot read split file {}: {e}", f.display()))?;
        let mut by_key = HashMap::new();
        for (n, line) in text.lines().enumerate() {
            let w: Vec<&str> = line.split_whitespace().collect();
            if w.is_empty() || w[0].starts_with('#') {
                continue;
            }
            let split = match w.get(1).map(|s| s.to_ascii_lowercase()) {
                Some(s) if s == "train" => Split::Train,
                Some(s) if s == "test" => Split::Test,
                _ => bail!(
                    "split file {} line {}: expected '<key> train|test'",
                    f.display(),
                    n + 1
                ),
            };
            by_key.insert(w[0].trim_matches('/').to_string(), split);
        }
        for s in seqs {
            let inst = format!("C{}/N{:02}", s.cat, s.inst);
            let v = by_key.get(&s.rel).or_else(|| by_key.get(&inst)).copied();
            out.insert(s.rel.clone(), v);
        }
        return Ok(out);
    }
    for (g, &(_, _, _, train, test)) in GROUPS.iter().enumerate() {
        let insts: BTreeSet<u32> = seqs
            .iter()
            .filter(|s| s.group == g)
            .map(|s| s.inst)
            .collect();
        let n = insts.len();
        let n_test = if n >= 2 {
            ((n * test) as f64 / (train + test) as f64).ceil() as usize
        } else {
            0
        };
        let test_set: BTreeSet<u32> = insts.iter().rev().take(n_test).copied().collect();
        for s in seqs.iter().filter(|s| s.group == g) {
            let sp = if test_set.contains(&s.inst) {
                Split::Test
            } else {
                Split::Train
            };
            out.insert(s.rel.clone(), Some(sp));
        }
    }
    Ok(out)
}

/// Converts a HOI4D release at `root` into a dataset at `out`.
pub fn convert(
    root: &Path,
    mano: &ManoPair,
    out_dir: &Path,
    opts: &Options,
    hopts: &Hoi4dOptions,
) -> Result<(PathBuf, Report)> {
    let mut cats = categories();
    for (name, base, moving) in &hopts.labels {
        let Some(c) = cats
            .iter_mut()
            .find(|c| c.name == name.to_ascii_lowercase())
        else {
            bail!("--labels: unknown category '{name}'");
        };
        c.base = base.to_ascii_lowercase();
        if c.moving.is_some() {
            c.moving = moving.as_ref().map(|m| m.to_ascii_lowercase());
        }
    }
    let mut report = Report::default();
    let mut seqs = Vec::new();
    for rel in discover(root)? {
        let Some((camera, cat, inst, task)) = parse_seq(&rel) else {
            report.out_of_scope += 1;
            continue;
        };
        match GROUPS.iter().position(|g| g.0 == cat && g.1 == task) {
            Some(group) => seqs.push(Seq {
                rel: rel.trim().trim_matches('/').into(),
                camera,
                cat,
                inst,
                group,
            }),
            None => report.out_of_scope += 1,
        }
    }
    if seqs.is_empty() {
        bail!(
            "{}: no sequence of the paper's ten category-task groups found",
            root.display()
        );
    }
    let split = splits(&seqs, opts.split_file.as_deref())?;
    let out = Output::create(out_dir)?;
    let ctx = Ctx {
        root,
        cats,
        hopts,
        opts,
        mano,
        out: &out,
        prepared: Mutex::new(HashMap::new()),
    };
    let mut instances: BTreeMap<(u32, u32), Seq> = BTreeMap::new();
    for s in &seqs {
        instances
            .entry((s.cat, s.inst))
            .or_insert_with(|| s.clone());
    }
    let inst_list: Vec<((u32, u32), Seq)> = instances.into_iter().collect();
    run_parallel(
        &inst_list,
        opts.threads,
        "meshes",
        &mut report,
        opts.strict,
        |(k, s)| {
            let r = ctx.prepare(k.0, k.1, s).map_err(|mut e| {
                e.what = format!("instance C{}/N{:02} (all its sequences)", k.0, k.1);
                e
            });
            let sk = r.as_ref().err().cloned();
            ctx.prepared.lock().expect("lock").insert(*k, r);
            sk.into_iter().collect()
        },
    )?;
    let hinges: HingeLog = Mutex::new(HashMap::new());
    run_parallel(
        &seqs,
        opts.threads,
        "hoi4d",
        &mut report,
        opts.strict,
        |s| {
            let prep = ctx
                .prepared
                .lock()
                .expect("lock")
                .get(&(s.cat, s.inst))
                .cloned();
            let Some(Ok(prep)) = prep else {
                return Vec::new();
            };
            let Some(sp) = split.get(&s.rel).copied().flatten() else {
                return vec![Skip {
                    what: s.rel.clone(),
                    file: opts.split_file.clone().unwrap_or_default(),
                    kind: SkipKind::NotInSplit,
                    detail: "neither the sequence nor its instance is listed".into(),
                }];
            };
            let mut skips = Vec::new();
            if let Err(mut e) = sequence(&ctx, s, &prep, sp, &mut skips, &hinges) {
                e.what = s.rel.clone();
                skips.push(e);
            }
            skips
        },
    )?;
    fit_hinges(&out, hinges.into_inner().expect("lock"));
    let path = super::finish(out, &mut report, mano)?;
    Ok((path, report))
}

/// Writes each articulated mesh's hinge range (and, without a mobility file, its fitted axis)
/// from the relative part poses of the samples converted.
fn fit_hinges(out: &Output, rels: HingeMap) {
    for (key, list) in rels {
        let declared = list.iter().any(|(_, d)| *d);
        let all: Vec<Isometry3<f64>> = list.into_iter().flat_map(|(r, _)| r).collect();
        out.update_hinge(&key, |h| {
            if !declared && let Some(a) = hinge::fit(&all, 2f64.to_radians()) {
                h.axis = a.dir.into();
                h.point = a.point.into();
            }
            let axis = Vector3::from(h.axis);
            let angles: Vec<f64> = all
                .iter()
                .map(|p| hinge::angle_about(&p.rotation, &axis))
                .collect();
            let lo = angles.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = angles.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            if !(lo.is_finite() && hi.is_finite()) {
                return;
            }
            h.range = [lo, hi];
        });
    }
}

#[allow(clippy::too_many_arguments)]
fn sequence(
    ctx: &Ctx,
    s: &Seq,
    prep: &Prepared,
    split: Split,
    skips: &mut Vec<Skip>,
    hinges: &HingeLog,
) -> std::result::Result<(), Skip> {
    let root = ctx.root;
    let cat = ctx.cat(s.cat);
    let hand_dir = root.join("handpose/refinehandpose_right").join(&s.rel);
    let ann = root.join("HOI4D_annotations").join(&s.rel);
    let rgb = root.join("HOI4D_release").join(&s.rel).join("align_rgb");
    let hands = numbered(&hand_dir, "pickle");
    if hands.is_empty() {
        return Err(skip(
            SkipKind::MissingFile,
            &hand_dir,
            "no hand pose pickles",
        ));
    }
    let poses = numbered(&ann.join("objpose"), "json");
    if poses.is_empty() {
        return Err(skip(
            SkipKind::MissingFile,
            &ann.join("objpose"),
            "no object pose files",
        ));
    }
    let jpgs = numbered(&rgb, "jpg");
    if jpgs.is_empty() {
        let mp4 = rgb.join("image.mp4");
        if mp4.is_file() {
            return Err(skip(
                SkipKind::VideoOnly,
                &mp4,
                "only the video: decode it first with the official step (HOI4D-Instructions): \
                 ffmpeg -i align_rgb/image.mp4 -f image2 -start_number 0 -vf fps=fps=15 -qscale:v 2 align_rgb/%05d.jpg",
            ));
        }
        return Err(skip(
            SkipKind::MissingFile,
            &rgb,
            "no align_rgb/%05d.jpg frames",
        ));
    }
    let intr = root
        .join("camera_params")
        .join(&s.camera)
        .join("intrin.npy");
    let k = read_intrinsics(&intr)?;
    let src_fps = read_fps(
        &ann.join("action/color.json"),
        jpgs.len(),
        ctx.hopts.default_fps,
    )?;
    let labels: Vec<&str> = std::iter::once(cat.base.as_str())
        .chain(cat.moving.as_deref())
        .collect();
    let mut frames: Vec<SourceFrame> = Vec::new();
    let mut betas = None;
    for (&n, hp) in &hands {
        let Some(pp) = poses.get(&n) else { continue };
        let loaded = (|| {
            let (pose, b, trans) = read_hand_pickle(hp)?;
            let obj = read_objpose(pp)?;
            let mut parts = Vec::new();
            for (i, l) in labels.iter().enumerate() {
                let p = obj.get(*l).ok_or_else(|| {
                    skip(
                        SkipKind::BadFile,
                        pp,
                        format!(
                            "no part labelled '{l}' (labels: {:?})",
                            obj.keys().collect::<Vec<_>>()
                        ),
                    )
                })?;
                parts.push(if i == 1 {
                    p.pose * prep.moving_fix.expect("articulated")
                } else {
                    p.pose
                });
            }
            let j0 = ctx
                .mano
                .rest_wrist(Side::Right, &b)
                .skip(SkipKind::BadFile, hp)?;
            let rotations: [Rotation3<f64>; HAND_JOINTS] = std::array::from_fn(|j| {
                Rotation3::from_scaled_axis(Vector3::new(
                    pose[3 * j],
                    pose[3 * j + 1],
                    pose[3 * j + 2],
                ))
            });
            Ok::<_, Skip>((
                SourceFrame {
                    number: n,
                    hands: vec![HandFrame {
                        side: Side::Right,
                        rotations,
                        wrist: j0 + trans,
                    }],
                    parts,
                },
                b,
            ))
        })();
        match loaded {
            Ok((f, b)) => {
                betas.get_or_insert(b);
                frames.push(f);
            }
            Err(mut e) => {
                // A bad frame costs only itself: it becomes a gap.
                e.what = format!("{} frame {n} (dropped: the sequence is split there)", s.rel);
                skips.push(e);
            }
        }
    }
    let Some(betas) = betas else {
        return Err(skip(
            SkipKind::MissingFile,
            &hand_dir,
            "no frame has both a hand pose and an object pose",
        ));
    };
    let numbers: Vec<usize> = frames.iter().map(|f| f.number).collect();
    let policy = ctx.opts.windows.unwrap_or(WindowPolicy::All);
    for st in windows::stretches(&numbers) {
        let stretch = &frames[st.clone()];
        let wins = windows::windows(
            stretch.len(),
            src_fps,
            ctx.opts.frames,
            ctx.opts.fps,
            ctx.opts.short,
            policy,
        );
        if wins.is_empty() {
            skips.push(Skip {
                what: format!("{} frames {}-{}", s.rel, stretch[0].number, stretch[stretch.len() - 1].number),
                file: hand_dir.clone(),
                kind: SkipKind::TooShort,
                detail: format!("{} frames at {src_fps:.1} fps is shorter than one window of {} frames at {} fps", stretch.len(), ctx.opts.frames, ctx.opts.fps),
            });
            continue;
        }
        for pos in wins {
            let start = stretch[pos[0].round() as usize].number;
            let what = format!("{} from frame {start}", s.rel);
            let r = window(
                ctx, s, prep, split, stretch, &pos, start, &jpgs, k, src_fps, betas, hinges,
            );
            if let Err(mut e) = r {
                e.what = what;
                skips.push(e);
            }
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn window(
    ctx: &Ctx,
    s: &Seq,
    prep: &Prepared,
    split: Split,
    stretch: &[SourceFrame],
    pos: &[f64],
    start: usize,
    jpgs: &BTreeMap<usize, PathBuf>,
    k: [f64; 4],
    _src_fps: f64,
    betas: [f64; BETAS],
    hinges: &HingeLog,
) -> std::result::Result<(), Skip> {
    let cat = ctx.cat(s.cat);
    let hand_dir = ctx.root.join("handpose/refinehandpose_right").join(&s.rel);
    let motion = windows::resample(stretch, pos, ctx.opts.fps, |_| betas)
        .map_err(|e| skip(SkipKind::NoHand, &hand_dir, e))?;
    if let Some(o) = &motion.object
        && o.parts.len() == 2
    {
        let rel: Vec<Isometry3<f64>> = o.parts[0]
            .iter()
            .zip(&o.parts[1])
            .map(|(b, m)| b.inverse() * m)
            .collect();
        if let (Some(declared), Some(fitted)) = (prep.axis, hinge::fit(&rel, 5f64.to_radians())) {
            let (ang, dist) = hinge::disagreement(&declared, &fitted);
            if ang > ctx.hopts.hinge_angle_tol || dist > ctx.hopts.hinge_dist_tol {
                let mob = ctx.cad().join(format!(
                    "articulated/{}/{:03}/mobility_v2.json",
                    cat.folder, s.inst
                ));
                return Err(skip(
                    SkipKind::Hinge,
                    &mob,
                    format!(
                        "the hinge fitted from the part poses is {:.1} deg and {:.1} cm from the file's",
                        ang.to_degrees(),
                        dist * 100.0
                    ),
                ));
            }
        }
        hinges
            .lock()
            .expect("lock")
            .entry(prep.key.clone())
            .or_default()
            .push((rel, prep.axis.is_some()));
    }
    let img_path = jpgs.get(&start).ok_or_else(|| {
        skip(
            SkipKind::MissingFile,
            &ctx.root
                .join("HOI4D_release")
                .join(&s.rel)
                .join(format!("align_rgb/{start:05}.jpg")),
            "no image for the sample's first frame",
        )
    })?;
    let img = image::open(img_path)
        .skip(SkipKind::BadFile, img_path)?
        .to_rgb8();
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
    let (_, _, action, _, _) = GROUPS[s.group];
    let action = if s.cat == 3 {
        ctx.hopts.laptop_action.clone()
    } else {
        action.to_string()
    };
    let info = SequenceInfo {
        id: format!("hoi4d-{}-f{start:05}", s.rel.replace('/', "-")),
        source: "hoi4d".into(),
        category: cat.name.into(),
        instance: prep.key.clone(),
        task: format!("{action} {}", cat.name),
        action,
        hands: motion.hands.iter().map(|h| h.side).collect(),
        articulated: cat.moving.is_some(),
        split,
        frames: 0,
        fps: ctx.opts.fps,
        motion: String::new(),
        image: String::new(),
        wrist_px,
        intrinsics,
        mesh: prep.key.clone(),
    };
    ctx.out
        .write_sample(info, &motion, &img)
        .skip(SkipKind::BadFile, img_path)
}
