//! The node's pipeline, shared by the live node, bag replay and the demo: one image and task
//! (plus, when known, the wrist pixel and the wrist's 3D position) -> retrieval, guided sampling,
//! and the answer as sight_msgs/HoiTrajectories plus a visualization_msgs/MarkerArray.

use super::params::Params;
use super::types::*;
use crate::diffusion::sampler::{Guidance, GuidanceTarget, SampleSettings, SamplerKind};
use crate::encode::task_match::{TaskMatch, TaskMatchError, TaskMatcher};
use crate::geometry::mesh::Mesh;
use crate::guidance::penetration::{ExactPart, PenetrationGuidance};
use crate::guidance::sdf::SdfGrid;
use crate::hand::HandModel;
use crate::hand::pair::HandPair;
use crate::model::infer::Request;
use crate::model::output::{TrajectoriesJson, to_json};
use crate::model::{PretrainedPaths, SightModel};
use crate::motion::{Motion, Side};
use crate::retrieval::Database;
use anyhow::{Context, Result, bail};
use candle_core::DType;
use image::RgbImage;
use nalgebra::Vector3;
use std::path::Path;
use std::sync::{Arc, Mutex, RwLock};
use std::time::Instant;

/// One request to the pipeline.
#[derive(Clone, Debug)]
pub struct Input {
    /// The camera image.
    pub image: RgbImage,
    /// The image's header (stamp and camera frame).
    pub header: Header,
    /// The task text.
    pub task: String,
    /// The wrist pixel that centres the crop (None: the image centre).
    pub wrist_px: Option<(f64, f64)>,
    /// The right wrist's position in the camera frame, metres (None: trajectories stay in the wrist-origin frame).
    pub wrist_position: Option<Vector3<f64>>,
    /// When the image arrived (for the latency).
    pub received: Instant,
    /// Sequence number of the request (added to the seed).
    pub sequence: u64,
}

/// The pipeline's answer.
pub struct Output {
    /// The trajectory message.
    pub trajectories: HoiTrajectories,
    /// Markers of the first sample.
    pub markers: MarkerArray,
    /// For an answer no wrist pose anchored: the pose of its frame in the image's frame at the
    /// image's stamp (see [`nominal_wrist`]), for /tf.
    pub origin: Option<TransformStamped>,
    /// The samples, in the frame of `trajectories.header.frame_id`.
    pub motions: Vec<Motion>,
    /// Parts of the retrieved mesh (empty without retrieval).
    pub mesh: Vec<Mesh>,
    /// Where the answer's time went, in order: (phase, milliseconds).
    pub phases: Vec<(&'static str, f64)>,
}

/// The name of the sampling loop's phase in [`Output::phases`].
pub const SAMPLING_LOOP: &str = "sampling loop (denoiser + guidance)";

/// Model, database and hand models, loaded once.
pub struct Pipeline {
    /// The model.
    pub model: SightModel,
    db: Option<Database>,
    hands: HandPair,
    hands32: HandPair,
    // Replaced whole by `set_params` (the node's dynamic parameters); a request reads one
    // snapshot, so a change mid-request applies from the next one.
    params: RwLock<Arc<Params>>,
    matcher: TaskMatcher,
    /// The last text matched: the node answers the same task image after image, and CLIP would
    /// encode it again each time.
    last_match: Mutex<Option<TaskMatch>>,
}

fn pose_msg(p: &crate::model::output::PoseJson) -> Pose {
    Pose {
        position: Point {
            x: p.position[0],
            y: p.position[1],
            z: p.position[2],
        },
        orientation: Quaternion {
            x: p.orientation[0],
            y: p.orientation[1],
            z: p.orientation[2],
            w: p.orientation[3],
        },
    }
}

/// `info.anchor` of an answer a wrist pose anchored in the image's frame.
pub const ANCHORED: &str = "camera";
/// `info.anchor` of an answer without a wrist pose: its frame is `wrist_origin_frame`, placed on
/// /tf at [`nominal_wrist`].
pub const NOMINAL_DEPTH: &str = "nominal_depth";

/// Where the right wrist of an unanchored answer is taken to be, in the image's optical frame: on
/// the ray through the wrist pixel `px` of a `w` x `h` image at `depth` metres, with the
/// horizontal field of view the demo's overlay assumes (about 60 degrees; the node uses the
/// camera's CameraInfo instead when it has one, [`nominal_wrist_with`]).
pub fn nominal_wrist(px: (f64, f64), w: u32, h: u32, depth: f64) -> Vector3<f64> {
    let k = crate::render::Intrinsics::from_fov(w, h, crate::render::overlay::DEFAULT_FOV_X);
    nominal_wrist_with(&k, px, depth)
}

/// [`nominal_wrist`] with the camera's own intrinsics `k` (from its CameraInfo).
pub fn nominal_wrist_with(
    k: &crate::render::Intrinsics,
    px: (f64, f64),
    depth: f64,
) -> Vector3<f64> {
    Vector3::new(
        (px.0 - k.cx) / k.fx * depth,
        (px.1 - k.cy) / k.fy * depth,
        depth,
    )
}

/// The intrinsics of `info` when it describes the `w` x `h` image in `frame` (same frame, or
/// either unset; same size) and its focal lengths are positive and finite.
pub fn intrinsics_from(
    info: &CameraInfo,
    frame: &str,
    w: u32,
    h: u32,
) -> Option<crate::render::Intrinsics> {
    let strip = |f: &str| f.trim_start_matches('/').to_string();
    let (a, b) = (strip(&info.header.frame_id), strip(frame));
    let k = &info.k.0;
    let (fx, fy, cx, cy) = (k[0], k[4], k[2], k[5]);
    let ok = (a.is_empty() || b.is_empty() || a == b)
        && (info.width, info.height) == (w, h)
        && [fx, fy, cx, cy].iter().all(|x| x.is_finite())
        && fx > 0.0
        && fy > 0.0;
    ok.then_some(crate::render::Intrinsics {
        fx,
        fy,
        cx,
        cy,
        width: w,
        height: h,
    })
}

/// Seconds as a builtin_interfaces/Duration.
pub fn duration(secs: f64) -> Duration {
    let s = secs.max(0.0);
    Duration {
        sec: s.floor() as i32,
        nanosec: ((s - s.floor()) * 1e9).round().min(999_999_999.0) as u32,
    }
}

/// Nanoseconds since the epoch as a builtin_interfaces/Time.
pub fn time(ns: u64) -> Time {
    Time {
        sec: (ns / 1_000_000_000) as i32,
        nanosec: (ns % 1_000_000_000) as u32,
    }
}

/// A builtin_interfaces/Time as nanoseconds since the epoch.
pub fn nanos(t: &Time) -> u64 {
    (t.sec.max(0) as u64) * 1_000_000_000 + t.nanosec as u64
}

/// The samples of a trajectories JSON as messages.
pub fn samples_msg(json: &TrajectoriesJson) -> Vec<HoiSample> {
    json.samples
        .iter()
        .map(|s| HoiSample {
            hands: s
                .hands
                .iter()
                .map(|h| HandTrajectory {
                    side: if h.side == Side::Right {
                        "right"
                    } else {
                        "left"
                    }
                    .into(),
                    wrist: h.frames.iter().map(|f| pose_msg(&f.wrist)).collect(),
                    joint_rotations: h
                        .frames
                        .iter()
                        .flat_map(|f| {
                            f.joint_rotations.iter().map(|q| Quaternion {
                                x: q[0],
                                y: q[1],
                                z: q[2],
                                w: q[3],
                            })
                        })
                        .collect(),
                    joints: h
                        .frames
                        .iter()
                        .flat_map(|f| {
                            f.joints.iter().map(|p| Point {
                                x: p[0],
                                y: p[1],
                                z: p[2],
                            })
                        })
                        .collect(),
                    betas: h.betas.iter().map(|b| *b as f32).collect(),
                })
                .collect(),
            object: ObjectTrajectory {
                base: s
                    .object
                    .as_ref()
                    .and_then(|o| o.parts.first())
                    .map(|p| p.iter().map(pose_msg).collect())
                    .unwrap_or_default(),
                moving: s
                    .object
                    .as_ref()
                    .and_then(|o| o.parts.get(1))
                    .map(|p| p.iter().map(pose_msg).collect())
                    .unwrap_or_default(),
                ..Default::default()
            },
            max_penetration: 0.0,
        })
        .collect()
}

/// The hand models penetration guidance covers: every generated hand (the right one, and the left
/// one when both are generated).
pub fn guided_hands(hands: &HandPair, two_hands: bool) -> Vec<HandModel> {
    let mut out = vec![hands.right.clone()];
    if two_hands {
        out.push(hands.left.clone());
    }
    out
}

/// The wrist pixel from the best-scoring detection whose class is `class` (any when empty); an
/// error when it lies outside the `w` x `h` image.
pub fn wrist_from_detections(
    d: &Detection2DArray,
    class: &str,
    w: u32,
    h: u32,
) -> Result<Option<(f64, f64)>> {
    let best = d
        .detections
        .iter()
        .filter_map(|det| {
            let top = det
                .results
                .iter()
                .max_by(|a, b| a.hypothesis.score.total_cmp(&b.hypothesis.score));
            let ok = class.is_empty() || top.is_some_and(|t| t.hypothesis.class_id == class);
            ok.then(|| (top.map_or(0.0, |t| t.hypothesis.score), det))
        })
        .max_by(|a, b| a.0.total_cmp(&b.0));
    let Some((_, det)) = best else {
        return Ok(None);
    };
    let (x, y) = (det.bbox.center.position.x, det.bbox.center.position.y);
    if !(x.is_finite() && y.is_finite()) || x < 0.0 || y < 0.0 || x >= w as f64 || y >= h as f64 {
        anyhow::bail!("detection centre ({x:.1}, {y:.1}) is outside the {w}x{h} image");
    }
    Ok(Some((x, y)))
}

impl Pipeline {
    /// Loads the checkpoint and (unless `params.database` is "") the retrieval database.
    pub fn load(params: &Params) -> Result<Pipeline> {
        let ck = Path::new(&params.checkpoint);
        if !ck.exists() {
            bail!(
                "no checkpoint at {}: set the 'checkpoint' parameter (models/README.md says how to train one)",
                ck.display()
            );
        }
        let model = SightModel::load(ck, &PretrainedPaths::default())?;
        let db = match params.database.as_str() {
            "" => None,
            d => {
                let db = Database::open(Path::new(d))
                    .with_context(|| format!("retrieval database {d}"))?;
                db.require_model(&model)?;
                Some(db)
            }
        };
        let mano = (!params.mano.is_empty()).then(|| Path::new(&params.mano));
        let hands = crate::hand::pair::for_run(mano, Some((ck, &model)), None)
            .context("parameter 'mano'")?;
        let hands32 = hands.to(DType::F32)?;
        let threshold = (params.task_match_threshold >= 0.0).then_some(params.task_match_threshold);
        let matcher = TaskMatcher::for_model(&model, threshold).context("cannot match tasks")?;
        Ok(Pipeline {
            model,
            db,
            hands,
            hands32,
            params: RwLock::new(Arc::new(params.clone())),
            matcher,
            last_match: Mutex::new(None),
        })
    }

    /// The known task `text` asks for (see [`crate::encode::task_match`]), or why none.
    pub fn match_task(&self, text: &str) -> Result<TaskMatch, TaskMatchError> {
        let lock = || self.last_match.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(m) = lock().as_ref().filter(|m| m.text == text) {
            return Ok(m.clone());
        }
        // Not under the lock: the reader and inference threads both match, and CLIP takes time.
        let m = self.matcher.find(&*self.model.text, text)?;
        *lock() = Some(m.clone());
        Ok(m)
    }

    /// The task matcher, with the threshold in force.
    pub fn matcher(&self) -> &TaskMatcher {
        &self.matcher
    }

    /// The hand models its joints, markers and guidance use.
    pub fn hands(&self) -> &HandPair {
        &self.hands
    }

    /// The parameters it answers with (a snapshot).
    pub fn params(&self) -> Arc<Params> {
        self.params
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// Answers later requests with `params`. The checkpoint, database and hand model stay those
    /// loaded; only request-time settings (sampler, steps, samples, scales, rate) change.
    pub fn set_params(&self, params: Params) {
        *self.params.write().unwrap_or_else(|e| e.into_inner()) = Arc::new(params);
    }

    /// The penetration guidance of the database's `instance` with this pipeline's parameters
    /// (None without a database or when the instance has no grids).
    pub fn guidance_for(&self, instance: &str) -> Result<Option<PenetrationGuidance>> {
        let Some(db) = &self.db else { return Ok(None) };
        let p = self.params();
        let meshes = if p.guidance_exact {
            db.meshes(instance)?
        } else {
            Vec::new()
        };
        Ok(self.guidance_from(&p, db.grids(instance)?, &meshes))
    }

    /// The penetration guidance of an instance's `grids` (and part `meshes`, used for exact
    /// queries when `guidance_exact` is set); None without grids.
    fn guidance_from(
        &self,
        p: &Params,
        grids: Vec<SdfGrid>,
        meshes: &[Mesh],
    ) -> Option<PenetrationGuidance> {
        self.guidance_params(p, grids, meshes, p.two_hands)
    }

    /// [`Pipeline::guidance_from`] over the right hand, and the left one when `two_hands`.
    pub fn guidance_with(
        &self,
        grids: Vec<SdfGrid>,
        meshes: &[Mesh],
        two_hands: bool,
    ) -> Option<PenetrationGuidance> {
        self.guidance_params(&self.params(), grids, meshes, two_hands)
    }

    fn guidance_params(
        &self,
        p: &Params,
        grids: Vec<SdfGrid>,
        meshes: &[Mesh],
        two_hands: bool,
    ) -> Option<PenetrationGuidance> {
        if grids.is_empty() {
            return None;
        }
        let exact = match p.guidance_exact {
            true => meshes
                .iter()
                .map(ExactPart::new)
                .collect::<std::result::Result<Vec<_>, String>>()
                .unwrap_or_else(|e| {
                    tracing::warn!("exact guidance unavailable ({e}); using the grids");
                    Vec::new()
                }),
            false => Vec::new(),
        };
        Some(PenetrationGuidance::for_model(
            &self.model,
            guided_hands(&self.hands32, two_hands),
            grids,
            exact,
            p.guidance_scale,
            p.guidance_start,
        ))
    }

    /// The classifier-free guidance scale requests run at: the `cfg_scale` parameter, or the
    /// checkpoint's when it is 0.
    pub fn cfg_scale(&self) -> f64 {
        self.cfg_scale_of(&self.params())
    }

    fn cfg_scale_of(&self, p: &Params) -> f64 {
        if p.cfg_scale > 0.0 {
            p.cfg_scale
        } else {
            self.model.cfg.cfg_scale
        }
    }

    /// Answers one request; `dropped` is the node's count of superseded images so far.
    pub fn answer(&self, input: &Input, dropped: u64) -> Result<Output> {
        let start = Instant::now();
        let mut marks: Vec<(&'static str, Instant)> = Vec::new();
        let snapshot = self.params();
        let p = &*snapshot;
        let task = super::guard::check_task(&input.task, p.max_task_chars)?;
        // The model is asked for the known task the text matched: its training texts are the
        // only ones it has seen (and their recorded articulation applies).
        let matched = self.match_task(task)?;
        let known = matched.task.as_str();
        if let Some(w) = &input.wrist_position {
            let pt = Point {
                x: w.x,
                y: w.y,
                z: w.z,
            };
            super::guard::check_wrist_position(&pt, p.max_wrist_distance)?;
        }
        let (w, h) = (input.image.width() as f64, input.image.height() as f64);
        let wrist = input.wrist_px.unwrap_or((w / 2.0, h / 2.0));
        if !(0.0..w).contains(&wrist.0) || !(0.0..h).contains(&wrist.1) {
            bail!(
                "wrist pixel ({:.1}, {:.1}) is outside the {w}x{h} image",
                wrist.0,
                wrist.1
            );
        }
        let hit = match &self.db {
            Some(db) => Some(db.query_image(&self.model, &input.image, wrist, known)?),
            None => None,
        };
        let (grids, mesh) = match (&self.db, &hit) {
            (Some(db), Some(hit)) => (
                db.grids(&hit.entry.instance)?,
                db.meshes(&hit.entry.instance)?,
            ),
            _ => (Vec::new(), Vec::new()),
        };
        // The grids and meshes just read serve the guidance too, rather than being read again.
        let guidance = if p.guidance {
            self.guidance_from(p, grids.clone(), &mesh)
        } else {
            None
        };
        let mut req = Request::new(&self.model, &input.image, Some(wrist), known);
        req.samples = p.samples as usize;
        let kind = if p.sampler == "ddpm" {
            SamplerKind::Ddpm
        } else {
            SamplerKind::Ddim {
                steps: p.steps as usize,
                eta: p.eta,
            }
        };
        let target = if p.guidance_target == "mean" {
            GuidanceTarget::PosteriorMean
        } else {
            GuidanceTarget::PredictedX0
        };
        req.settings = SampleSettings {
            kind,
            seed: p.seed.wrapping_add(input.sequence),
            target,
        };
        req.cfg_scale = self.cfg_scale_of(p);
        req.two_hands = p.two_hands;
        let mut steps = 0u32;
        marks.push(("checks, retrieval, grids", Instant::now()));
        let mut loop_start = None;
        let mut last_step = None;
        let mut motions = self
            .model
            .generate_batch_with(
                std::slice::from_ref(&req),
                &[guidance.as_ref().map(|g| g as &dyn Guidance)],
                &mut |_, _| {
                    steps += 1;
                    last_step = Some(Instant::now());
                },
                &mut || loop_start = Some(Instant::now()),
            )?
            .remove(0);
        if let (Some(a), Some(b)) = (loop_start, last_step) {
            marks.push(("crop, encoders", a));
            marks.push((SAMPLING_LOOP, b));
        }
        marks.push(("decoding the sample", Instant::now()));
        // The paper's horizon at the planner's rate (docs/speed.md: why this interpolation).
        if p.output_fps > 0.0 {
            let n = crate::motion::resample::horizon_frames(p.output_fps);
            let interp = crate::motion::resample::Interp::default();
            motions = motions
                .iter()
                .map(|m| crate::motion::resample::resample(m, n, p.output_fps, interp))
                .collect();
        }
        // The normalised frame puts the right wrist at the origin in frame 0; a sample does so only
        // approximately, so move it there exactly: the answer starts where the observed wrist is.
        let mut motions: Vec<Motion> = motions
            .iter()
            .map(crate::motion::normalize::answer_frame)
            .collect();
        let (frame_id, anchor) = match &input.wrist_position {
            Some(t) => {
                motions.iter_mut().for_each(|m| m.translate(t));
                (input.header.frame_id.clone(), ANCHORED)
            }
            None => (p.wrist_origin_frame.clone(), NOMINAL_DEPTH),
        };
        // An unanchored answer's frame, placed in the image's frame where the crop's wrist pixel
        // and a nominal depth put the wrist (the node publishes it on /tf).
        let origin = input.wrist_position.is_none().then(|| {
            let at = nominal_wrist(wrist, w as u32, h as u32, p.nominal_wrist_depth);
            TransformStamped {
                header: input.header.clone(),
                child_frame_id: frame_id.clone(),
                transform: Transform::from(&nalgebra::Isometry3::translation(at.x, at.y, at.z)),
            }
        });
        marks.push(("resampling to output_fps", Instant::now()));
        let json = to_json(
            &motions,
            task,
            &frame_id,
            serde_json::Value::Null,
            &self.hands.right,
            &self.hands.left,
        )?;
        // Nothing non-finite or absurd leaves the pipeline (a damaged model gives such values).
        let implausible = |e: anyhow::Error| {
            anyhow::Error::new(crate::model::sanity::Implausible(format!("{e:#}")))
        };
        crate::model::sanity::check_trajectories(&json).map_err(implausible)?;
        marks.push(("JSON (poses the joints), sanity check", Instant::now()));
        let mut samples = samples_msg(&json);
        for (s, m) in samples.iter_mut().zip(&motions) {
            if let (Some(hit), Some(db)) = (&hit, &self.db) {
                s.object.mesh_id = hit.entry.instance.clone();
                s.object.category = hit.entry.category.clone();
                s.object.retrieval_score = hit.image_score as f32;
                if let Some(first) = db
                    .index
                    .meshes
                    .get(&hit.entry.instance)
                    .and_then(|dm| dm.parts.first())
                {
                    let abs = std::fs::canonicalize(db.root.join(first))
                        .unwrap_or_else(|_| db.root.join(first));
                    s.object.mesh_uri = format!("file://{}", abs.display());
                }
            }
            if !grids.is_empty() {
                s.max_penetration = crate::guidance::fast::max_penetration(
                    m,
                    &grids,
                    &self.hands.right,
                    &self.hands.left,
                )? as f32;
            }
        }
        for (i, s) in samples.iter().enumerate() {
            if !(s.max_penetration.is_finite() && s.object.retrieval_score.is_finite()) {
                return Err(implausible(anyhow::anyhow!(
                    "sample {i}: penetration {} or retrieval score {} is not finite",
                    s.max_penetration,
                    s.object.retrieval_score
                )));
            }
        }
        marks.push(("message, penetration figure", Instant::now()));
        let fps = motions.first().map_or(30.0, |m| m.fps);
        let header = Header {
            stamp: input.header.stamp.clone(),
            frame_id,
        };
        // The first sample's joints, posed once by to_json.
        let joints: Vec<Vec<Vec<[f64; 3]>>> = json
            .samples
            .first()
            .map(|s| {
                s.hands
                    .iter()
                    .map(|h| h.frames.iter().map(|f| f.joints.clone()).collect())
                    .collect()
            })
            .unwrap_or_default();
        let markers = super::markers::markers(
            &header,
            &motions,
            &joints,
            &mesh,
            p.marker_keyframes as usize,
        );
        let trajectories = HoiTrajectories {
            header,
            task: task.to_string(),
            frame_period: duration(1.0 / fps),
            frames: json.frames as u32,
            samples,
            info: InferenceInfo {
                sampler: p.sampler.clone(),
                steps,
                cfg_scale: req.cfg_scale as f32,
                guidance: if guidance.is_some() {
                    "retrieved"
                } else {
                    "none"
                }
                .into(),
                guidance_scale: if guidance.is_some() {
                    p.guidance_scale as f32
                } else {
                    0.0
                },
                latency: input.received.elapsed().as_secs_f32(),
                dropped_images: dropped,
                anchor: anchor.into(),
                matched_task: matched.task.clone(),
                task_score: matched.score as f32,
            },
        };
        marks.push(("markers", Instant::now()));
        let mut phases = Vec::with_capacity(marks.len());
        let mut prev = start;
        for (name, t) in marks {
            phases.push((name, t.duration_since(prev).as_secs_f64() * 1e3));
            prev = t;
        }
        Ok(Output {
            trajectories,
            markers,
            origin,
            motions,
            mesh,
            phases,
        })
    }
}
