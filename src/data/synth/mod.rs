//! The synthetic hand-object world (`sight synth`): procedural objects of the paper's nine categories,
//! scripted task motions with grasps closed onto the surface, and rendered first-frame images,
//! written in the dataset format of [`crate::data::format`].
//!
//! Frames: objects and scripts live in a table frame (+z up, table at z = 0); each sequence samples
//! an egocentric-like camera and stores every pose in that camera's optical frame.

pub mod actions;
pub mod grasp;
pub mod objects;

use crate::data::format::{
    Dataset, INDEX_FORMAT, INDEX_VERSION, Index, MeshInfo, SequenceInfo, Split, WristPixel,
    write_motion,
};
use crate::geometry::inside::Solid;
use crate::geometry::mesh::Mesh;
use crate::hand::HandModel;
use crate::motion::{BETAS, HandTrack, Motion, ObjectTrack, Side};
use crate::render::{Camera, Drawable, Intrinsics, Look, render};
use actions::{GROUPS, Group, script};
use anyhow::{Context, Result, anyhow};
use grasp::{HandFrame, close_fingers, palm_gap, pose_vertices};
use nalgebra::{Isometry3, Point3, Rotation3, Vector3};
use objects::{CATEGORIES, Category, ObjectModel, build};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

type V3 = Vector3<f64>;

/// Settings of a synthetic dataset (recorded as `DIR/synth.json`, [`SYNTH_RECORD`]).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthConfig {
    /// Number of sequences.
    pub sequences: usize,
    /// Master seed: the dataset is a function of it and the other settings.
    pub seed: u64,
    /// Frames per sequence.
    pub frames: usize,
    /// Frames per second.
    pub fps: f64,
    /// Image width and height, pixels.
    pub image_size: u32,
    /// Object instances per category (split about 3:1 into train and test).
    pub instances: usize,
    /// Share of two-hand sequences in the groups that have a two-hand variant.
    pub two_hand_share: f64,
    /// MANO files for the right and left hands; None: the built-in hand.
    pub mano: Option<(PathBuf, Option<PathBuf>)>,
    /// Worker threads.
    #[serde(skip, default = "default_threads")]
    pub threads: usize,
}

/// The file in a synthetic dataset's directory that records its [`SynthConfig`].
pub const SYNTH_RECORD: &str = "synth.json";

fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get())
}

impl SynthConfig {
    /// The settings recorded in a synthetic dataset's directory.
    pub fn recorded(dir: &Path) -> Result<SynthConfig> {
        let p = dir.join(SYNTH_RECORD);
        let text = std::fs::read_to_string(&p).with_context(|| {
            format!(
                "cannot read {} (only datasets written by `sight synth` record their settings)",
                p.display()
            )
        })?;
        serde_json::from_str(&text).with_context(|| format!("{}: invalid settings", p.display()))
    }
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            sequences: 2000,
            seed: 0,
            frames: crate::motion::DEFAULT_FRAMES,
            fps: crate::motion::DEFAULT_FPS,
            image_size: 256,
            instances: 16,
            two_hand_share: 0.3,
            mano: None,
            threads: default_threads(),
        }
    }
}

/// Deterministic per-purpose random streams derived from the master seed.
fn stream(seed: u64, purpose: u64, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(purpose.wrapping_mul(0x9E37_79B9).wrapping_add(index));
    rng
}

/// The instance split: per category, a seeded shuffle puts about a quarter of the instances in test.
pub fn instance_split(seed: u64, category_index: usize, instances: usize) -> Vec<Split> {
    let mut order: Vec<usize> = (0..instances).collect();
    let mut rng = stream(seed, 1, category_index as u64);
    for i in (1..order.len()).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    let test = (instances as f64 / 4.0).round().max(1.0) as usize;
    let mut split = vec![Split::Train; instances];
    for &i in &order[..test.min(instances.saturating_sub(1))] {
        split[i] = Split::Test;
    }
    split
}

/// What one generated sequence holds before it is written.
pub struct Generated {
    /// Index entry (paths filled in).
    pub info: SequenceInfo,
    /// Motion in the camera frame.
    pub motion: Motion,
    /// First-frame image.
    pub image: image::RgbImage,
}

/// The hand models a dataset uses.
pub struct Hands {
    /// Right hand.
    pub right: HandModel,
    /// Left hand, if available (needed for two-hand sequences).
    pub left: Option<HandModel>,
}

impl Hands {
    /// Built-in hands, or the configured MANO files.
    pub fn load(mano: &Option<(PathBuf, Option<PathBuf>)>) -> Result<Hands> {
        let f32 = |m: HandModel| m.to(candle_core::DType::F32, &candle_core::Device::Cpu);
        Ok(match mano {
            None => Hands {
                right: f32(crate::hand::builtin::builtin(Side::Right))?,
                left: Some(f32(crate::hand::builtin::builtin(Side::Left))?),
            },
            Some((r, l)) => Hands {
                right: f32(crate::hand::mano::load(r, Side::Right, true)?)?,
                left: l
                    .as_ref()
                    .map(|p| crate::hand::mano::load(p, Side::Left, true).and_then(|m| Ok(f32(m)?)))
                    .transpose()?,
            },
        })
    }
}

fn skin_colour(rng: &mut impl Rng) -> [f64; 3] {
    let t = rng.random_range(0.0..1.0);
    let light = [0.93, 0.76, 0.64];
    let dark = [0.42, 0.27, 0.19];
    std::array::from_fn(|i| light[i] * (1.0 - t) + dark[i] * t)
}

fn random_look(rng: &mut impl Rng) -> Look {
    let g = |rng: &mut ChaCha8Rng| -> [f64; 3] {
        let base = [
            [0.55, 0.4, 0.28],
            [0.75, 0.75, 0.72],
            [0.35, 0.35, 0.38],
            [0.85, 0.8, 0.7],
            [0.3, 0.45, 0.35],
        ][rng.random_range(0..5)];
        base.map(|c| (c + rng.random_range(-0.08..0.08f64)).clamp(0.0, 1.0))
    };
    let mut r = ChaCha8Rng::seed_from_u64(rng.random());
    let ground = g(&mut r);
    let wall = g(&mut r).map(|c| (c * 1.1).min(1.0));
    Look {
        light: V3::new(
            r.random_range(-1.0..1.0),
            r.random_range(-1.0..1.0),
            r.random_range(0.6..1.5),
        ),
        ambient: r.random_range(0.25..0.5),
        ground: Some(ground),
        checker: if r.random_bool(0.5) {
            r.random_range(0.04..0.1)
        } else {
            0.0
        },
        sky: (wall, wall.map(|c| c * 0.85)),
    }
}

/// One hand's grasp, resolved in the held part's frame.
struct HandPlan {
    side: Side,
    part: usize,
    frame: HandFrame,
    r0: Rotation3<f64>,
    wrist: V3,
    flex_start: [f64; 5],
    flex_end: [f64; 5],
}

fn plan_hand(
    model: &HandModel,
    obj: &ObjectModel,
    site: &objects::GraspSite,
    a0: f64,
    a_far: f64,
    betas: [f64; BETAS],
) -> Result<HandPlan> {
    let frame = HandFrame::new(model, &betas)?;
    let holder = obj.part_pose(site.part, a0);
    // The site is defined in the part's frame; move it into the object frame at the start angle.
    let site_obj = objects::GraspSite {
        part: site.part,
        point: holder.transform_point(&Point3::from(site.point)).coords,
        normal: holder.rotation * site.normal,
        fingers: holder.rotation * site.fingers,
    };
    let solid0 = Solid::new(&obj.posed(a0)).map_err(|e| anyhow!("{}: {e}", obj.instance))?;
    let gap = palm_gap(model, &frame, &site_obj, &solid0, Some(0.0))?;
    let (r0_obj, w_obj) = frame.place(&site_obj, gap);
    let flex_start = close_fingers(model, &frame, &r0_obj, &w_obj, &solid0, Some(0.0))?;
    let flex_end = if (a_far - a0).abs() > 1e-6 {
        // The hand moves with its part; close again at the far angle, in the object frame there.
        let far = obj.part_pose(site.part, a_far) * holder.inverse();
        let solid1 = Solid::new(&obj.posed(a_far)).map_err(|e| anyhow!("{}: {e}", obj.instance))?;
        let r1 = far.rotation.to_rotation_matrix() * r0_obj;
        let w1 = far.transform_point(&Point3::from(w_obj)).coords;
        let f1 = close_fingers(model, &frame, &r1, &w1, &solid1, Some(0.0))?;
        std::array::from_fn(|i| f1[i].min(flex_start[i] + 0.6))
    } else {
        flex_start
    };
    // Store the wrist in the held part's frame (at angle 0).
    let to_part = holder.inverse();
    Ok(HandPlan {
        side: model.side,
        part: site.part,
        frame,
        r0: to_part.rotation.to_rotation_matrix() * r0_obj,
        wrist: to_part.transform_point(&Point3::from(w_obj)).coords,
        flex_start,
        flex_end,
    })
}

/// Generates sequence `index` of the dataset (deterministic in the seed and the index).
pub fn generate_one(
    cfg: &SynthConfig,
    index: usize,
    objects: &[Vec<ObjectModel>],
    splits: &[Vec<Split>],
    hands: &Hands,
) -> Result<Generated> {
    generate_with_future(cfg, index, objects, splits, hands, None)
}

/// `n` other futures of sequence `index`: the same object, grasp, hand, camera and first frame,
/// with the task script's random draws (timing, amplitude, path) drawn anew from streams of
/// their own. Their mean is the best a forecast that sees everything but those draws can do,
/// which puts a floor under any forecast's error. Motions in the camera frame.
pub fn alternate_futures(
    cfg: &SynthConfig,
    index: usize,
    objects: &[Vec<ObjectModel>],
    splits: &[Vec<Split>],
    hands: &Hands,
    n: usize,
) -> Result<Vec<Motion>> {
    (0..n as u64)
        .map(|f| Ok(generate_with_future(cfg, index, objects, splits, hands, Some(f))?.motion))
        .collect()
}

/// [`generate_one`]; with `future`, the motion continues the sequence's first frame with a
/// script drawn from that future's own stream (see [`alternate_futures`]) and no image is drawn.
fn generate_with_future(
    cfg: &SynthConfig,
    index: usize,
    objects: &[Vec<ObjectModel>],
    splits: &[Vec<Split>],
    hands: &Hands,
    future: Option<u64>,
) -> Result<Generated> {
    let mut rng = stream(cfg.seed, 2, index as u64);
    let group: Group = GROUPS[index % GROUPS.len()];
    let ci = CATEGORIES
        .iter()
        .position(|c| *c == group.category)
        .expect("groups use known categories");
    let inst = rng.random_range(0..cfg.instances);
    let obj = &objects[ci][inst];
    let mut sc = script(group, obj, cfg.frames, cfg.fps, &mut rng);
    if let Some(f) = future {
        // The main stream's draws stay as they were, so the camera, hand and noise that follow
        // are the sequence's own; a script of the same verb (the task names it) is drawn apart.
        let mut alt_rng = stream(cfg.seed, 9, (index as u64) << 16 | f);
        let mut alt = script(group, obj, cfg.frames, cfg.fps, &mut alt_rng);
        for _ in 0..64 {
            if alt.verb == sc.verb {
                break;
            }
            alt = script(group, obj, cfg.frames, cfg.fps, &mut alt_rng);
        }
        let range = obj.hinge.as_ref().map_or([0.0, 0.0], |h| h.range);
        sc = actions::rebase(&sc, &alt, range);
    }
    let two_hands = group.has_two_hand_variant()
        && hands.left.is_some()
        && obj.second_grasp.is_some()
        && rng.random_bool(cfg.two_hand_share);
    let a0 = sc.angle[0];
    let a_far = sc.angle.iter().copied().fold(a0, |m, a| {
        if (a - a0).abs() > (m - a0).abs() {
            a
        } else {
            m
        }
    });
    let mut betas = [0.0; BETAS];
    let nb = if cfg.mano.is_some() { BETAS } else { 4 };
    let bd = Normal::<f64>::new(0.0, 0.6).expect("valid normal");
    for b in betas.iter_mut().take(nb) {
        *b = f64::clamp(bd.sample(&mut rng), -1.8, 1.8);
    }
    let mut plans = vec![plan_hand(&hands.right, obj, &obj.grasp, a0, a_far, betas)?];
    if two_hands {
        let site = obj.second_grasp.as_ref().expect("checked above");
        let left = hands.left.as_ref().expect("checked above");
        plans.push(plan_hand(left, obj, site, a0, a_far, betas)?);
    }
    // Camera: behind the right hand, looking down at hand and object.
    let hp = &plans[0];
    let wrist0 = (sc.base[0] * obj.part_pose(hp.part, a0))
        .transform_point(&Point3::from(hp.wrist))
        .coords;
    let centre = sc.base[0]
        .transform_point(&Point3::new(0.0, 0.0, obj.height * 0.4))
        .coords;
    let mut away = wrist0 - centre;
    away.z = 0.0;
    if away.norm() < 0.02 {
        away = -(hp.r0 * hp.frame.axes.matrix().column(0).into_owned());
        away.z = 0.0;
    }
    let az = away.y.atan2(away.x) + rng.random_range(-0.7..0.7);
    let el: f64 = rng.random_range(0.6..1.15);
    let extra = if matches!(group.category, Category::Laptop | Category::Bucket) {
        0.12
    } else {
        0.0
    };
    let dist = rng.random_range(0.26..0.38) + 0.7 * obj.height.max(0.05) + extra;
    let target = centre * 0.5
        + wrist0 * 0.5
        + V3::new(
            rng.random_range(-0.02..0.02),
            rng.random_range(-0.02..0.02),
            rng.random_range(-0.02..0.02),
        );
    let eye = target + V3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * dist;
    let fov: f64 = rng.random_range(0.9..1.2);
    let k = Intrinsics::from_fov(cfg.image_size, cfg.image_size, fov);
    let cam = Camera::look_at(k, eye, target, V3::z());
    let to_cam = cam.pose.inverse();
    // Per-frame hand tracks in the camera frame.
    let noise =
        |rng: &mut ChaCha8Rng, s: f64| Normal::new(0.0, s).expect("valid normal").sample(rng);
    let span = (a_far - a0).abs();
    let mut tracks = Vec::new();
    for p in &plans {
        let mut rotations = Vec::with_capacity(cfg.frames);
        let mut wrist = Vec::with_capacity(cfg.frames);
        for f in 0..cfg.frames {
            let part = sc.base[f] * obj.part_pose(p.part, sc.angle[f]);
            let frac = if span > 1e-6 {
                ((sc.angle[f] - a0).abs() / span).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let flex: [f64; 5] = std::array::from_fn(|i| {
                p.flex_start[i] + (p.flex_end[i] - p.flex_start[i]) * frac + noise(&mut rng, 0.012)
            });
            let mut rs = p.frame.finger_rotations(&flex);
            let jitter = Rotation3::from_scaled_axis(V3::new(
                noise(&mut rng, 0.004),
                noise(&mut rng, 0.004),
                noise(&mut rng, 0.004),
            ));
            rs[0] = jitter
                * to_cam.rotation.to_rotation_matrix()
                * part.rotation.to_rotation_matrix()
                * p.r0;
            rotations.push(rs);
            let w = (to_cam * part)
                .transform_point(&Point3::from(p.wrist))
                .coords;
            wrist.push(
                w + V3::new(
                    noise(&mut rng, 0.0006),
                    noise(&mut rng, 0.0006),
                    noise(&mut rng, 0.0006),
                ),
            );
        }
        tracks.push(HandTrack {
            side: p.side,
            rotations,
            wrist,
            betas,
        });
    }
    let parts: Vec<Vec<Isometry3<f64>>> = (0..obj.parts.len())
        .map(|pi| {
            (0..cfg.frames)
                .map(|f| to_cam * sc.base[f] * obj.part_pose(pi, sc.angle[f]))
                .collect()
        })
        .collect();
    let motion = Motion {
        fps: cfg.fps,
        hands: tracks,
        object: Some(ObjectTrack { parts }),
    };
    // Image of the first frame.
    let look = random_look(&mut rng);
    let skin = skin_colour(&mut rng);
    let mut meshes: Vec<(Mesh, [f64; 3])> = obj
        .parts
        .iter()
        .enumerate()
        .map(|(pi, m)| {
            (
                m.transformed(
                    &(cam.pose * motion.object.as_ref().expect("set above").parts[pi][0]),
                ),
                obj.colours[pi],
            )
        })
        .collect();
    let mut wrist_px = Vec::new();
    for (h, p) in motion.hands.iter().zip(&plans) {
        let model = if h.side == Side::Right {
            &hands.right
        } else {
            hands.left.as_ref().expect("left planned only when present")
        };
        let r0 = cam.pose.rotation.to_rotation_matrix() * h.rotations[0][0];
        let w = cam.pose.transform_point(&Point3::from(h.wrist[0])).coords;
        let flex0: [f64; 5] = p.flex_start;
        let verts = pose_vertices(model, &p.frame, &r0, &w, &[flex0])?.remove(0);
        meshes.push((
            Mesh {
                vertices: verts,
                faces: model.faces.clone(),
                components: model.components.clone(),
            },
            skin,
        ));
        let (u, v) = k.project(&h.wrist[0]).unwrap_or((k.cx, k.cy));
        wrist_px.push(WristPixel { side: h.side, u, v });
    }
    let drawables: Vec<Drawable> = meshes
        .iter()
        .map(|(m, c)| Drawable {
            mesh: m,
            colour: *c,
        })
        .collect();
    let image = if future.is_none() {
        render(&cam, &look, &drawables)
    } else {
        image::RgbImage::new(1, 1)
    };
    let id = format!("syn_{index:05}");
    let task = format!("{} {}", sc.verb, group.category.name());
    let info = SequenceInfo {
        id: id.clone(),
        source: "synthetic".into(),
        category: group.category.name().into(),
        instance: obj.instance.clone(),
        action: sc.verb.into(),
        task,
        hands: motion.hands.iter().map(|h| h.side).collect(),
        articulated: obj.hinge.is_some(),
        split: splits[ci][inst],
        frames: cfg.frames,
        fps: cfg.fps,
        motion: format!("motion/{id}.safetensors"),
        image: format!("images/{id}.png"),
        wrist_px,
        intrinsics: k,
        mesh: obj.instance.clone(),
    };
    Ok(Generated {
        info,
        motion,
        image,
    })
}

/// Builds every object instance of every category.
pub fn build_objects(cfg: &SynthConfig) -> Vec<Vec<ObjectModel>> {
    CATEGORIES
        .iter()
        .enumerate()
        .map(|(ci, &c)| {
            (0..cfg.instances)
                .map(|i| build(c, i, &mut stream(cfg.seed, 3, (ci * 10_000 + i) as u64)))
                .collect()
        })
        .collect()
}

/// Writes a synthetic dataset to `out` with a progress bar; returns the opened dataset.
pub fn generate(out: &Path, cfg: &SynthConfig) -> Result<Dataset> {
    if cfg.sequences == 0 || cfg.instances < 2 || cfg.frames < 2 {
        anyhow::bail!("synth needs at least 1 sequence, 2 instances per category and 2 frames");
    }
    std::fs::create_dir_all(out.join("motion"))
        .with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::create_dir_all(out.join("images"))?;
    let hands = Hands::load(&cfg.mano)?;
    if hands.left.is_none() {
        tracing::warn!("no left MANO file: two-hand sequences are left out");
    }
    tracing::info!("hands: {}", hands.right.describe());
    let objects = build_objects(cfg);
    let splits: Vec<Vec<Split>> = (0..CATEGORIES.len())
        .map(|ci| instance_split(cfg.seed, ci, cfg.instances))
        .collect();
    let mut meshes = BTreeMap::new();
    for cat in &objects {
        for o in cat {
            let dir = format!("meshes/{}", o.instance);
            let mut parts = Vec::new();
            for (pi, m) in o.parts.iter().enumerate() {
                let rel = format!("{dir}/part{pi}.obj");
                m.write_obj(&out.join(&rel))
                    .with_context(|| format!("cannot write {rel}"))?;
                parts.push(rel);
            }
            meshes.insert(
                o.instance.clone(),
                MeshInfo {
                    category: o.category.name().into(),
                    instance: o.instance.clone(),
                    parts,
                    hinge: o.hinge.clone(),
                },
            );
        }
    }
    let pb = crate::util::progress(cfg.sequences as u64, "synth");
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<SequenceInfo>>> = Mutex::new(vec![None; cfg.sequences]);
    let first_error: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    let sheet: Mutex<Vec<(usize, image::RgbImage, String)>> = Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..cfg.threads.max(1) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= cfg.sequences || first_error.lock().expect("no poisoned lock").is_some()
                    {
                        break;
                    }
                    let r = generate_one(cfg, i, &objects, &splits, &hands).and_then(|g| {
                        write_motion(&out.join(&g.info.motion), &g.motion)?;
                        crate::util::write_png(&out.join(&g.info.image), &g.image)?;
                        if i < 24 {
                            sheet.lock().expect("no poisoned lock").push((
                                i,
                                g.image.clone(),
                                g.info.task.clone(),
                            ));
                        }
                        Ok(g.info)
                    });
                    match r {
                        Ok(info) => results.lock().expect("no poisoned lock")[i] = Some(info),
                        Err(e) => {
                            *first_error.lock().expect("no poisoned lock") =
                                Some(e.context(format!("sequence {i}")));
                        }
                    }
                    pb.inc(1);
                }
            });
        }
    });
    pb.finish();
    if let Some(e) = first_error.into_inner().expect("no poisoned lock") {
        return Err(e);
    }
    let sequences: Vec<SequenceInfo> = results
        .into_inner()
        .expect("no poisoned lock")
        .into_iter()
        .map(|s| s.expect("every sequence ran"))
        .collect();
    let index = Index {
        format: INDEX_FORMAT.into(),
        version: INDEX_VERSION,
        sequences,
        meshes,
        hand_model: Some(match &cfg.mano {
            None => crate::hand::model_id::HandModelId::Builtin,
            Some((r, l)) => crate::hand::model_id::ManoFiles {
                right: r.clone(),
                left: l.clone(),
            }
            .id()?,
        }),
    };
    // Contact sheet: a dozen images spread over the groups, with their task text.
    let mut tiles = sheet.into_inner().expect("no poisoned lock");
    tiles.sort_by_key(|t| t.0);
    let tiles: Vec<(image::RgbImage, String)> = tiles
        .into_iter()
        .take(12)
        .map(|(_, img, t)| (img, t))
        .collect();
    let grid = crate::render::text::grid(&tiles, 4);
    crate::util::write_png(&out.join("contact_sheet.png"), &grid)?;
    crate::util::write_atomic(
        &out.join(SYNTH_RECORD),
        serde_json::to_string_pretty(cfg)?.as_bytes(),
    )?;
    Dataset::write_index(out, &index)?;
    Dataset::open(out)
}
