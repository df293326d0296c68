//! The on-disk dataset format every source (synthetic world, HOI4D, H2O) converts into.
//!
//! ```text
//! DIR/index.json                 format, version, sequences, meshes (see [`Index`])
//! DIR/motion/<id>.safetensors    hands and object over F frames (see [`write_motion`])
//! DIR/images/<id>.png            the conditioning image (first frame), RGB
//! DIR/meshes/<mesh>/part<N>.obj  object part meshes in metres, stored once per instance
//! ```
//!
//! Frames: motion poses are in the camera's optical frame (+x right, +y down, +z forward), the frame
//! of the image; each object part pose maps that part's mesh coordinates into the camera frame.
//! Hand rotations are MANO's local joint rotations; the wrist is the MANO joint-0 position.

use crate::motion::{BETAS, HAND_JOINTS, HandTrack, Motion, ObjectTrack, Side};
use crate::render::Intrinsics;
use anyhow::{Context, Result, anyhow, bail};
use candle_core::{Device, Tensor};
use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

/// The `format` value of an index.
pub const INDEX_FORMAT: &str = "sight-dataset";
/// The index format version this build reads and writes.
pub const INDEX_VERSION: u32 = 1;
/// The `format` metadata of a motion file.
pub const MOTION_FORMAT: &str = "sight-motion";

/// Train or test.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Training split.
    Train,
    /// Test split.
    Test,
}

/// A wrist's pixel position in the image.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WristPixel {
    /// Which hand.
    pub side: Side,
    /// Column, pixels.
    pub u: f64,
    /// Row, pixels.
    pub v: f64,
}

/// One sequence of the index.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceInfo {
    /// Unique id, also the motion and image file stem.
    pub id: String,
    /// Where it came from: synthetic, hoi4d or h2o.
    pub source: String,
    /// Object category (e.g. kettle).
    pub category: String,
    /// Object instance id (unique across categories).
    pub instance: String,
    /// Action verb (e.g. pour).
    pub action: String,
    /// Task text: verb and noun, e.g. "pour kettle".
    pub task: String,
    /// Hands present, right first.
    pub hands: Vec<Side>,
    /// Whether the object has a moving part.
    pub articulated: bool,
    /// Train or test.
    pub split: Split,
    /// Frames F.
    pub frames: usize,
    /// Frames per second.
    pub fps: f64,
    /// Motion file, relative to the dataset root.
    pub motion: String,
    /// Image file, relative to the dataset root.
    pub image: String,
    /// Wrist pixels in the image, one per hand.
    pub wrist_px: Vec<WristPixel>,
    /// Camera intrinsics of the image.
    pub intrinsics: Intrinsics,
    /// Key of the object mesh in [`Index::meshes`].
    pub mesh: String,
}

/// An articulated object's hinge, in the base part's frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hinge {
    /// Unit rotation axis.
    pub axis: [f64; 3],
    /// A point on the axis, metres.
    pub point: [f64; 3],
    /// Angle range `[closed, open]`, radians; the moving part's mesh is modelled at angle 0.
    pub range: [f64; 2],
}

/// An object instance's mesh: its parts and, when articulated, the hinge.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeshInfo {
    /// Object category.
    pub category: String,
    /// Instance id.
    pub instance: String,
    /// Part OBJ files relative to the root: base part first, then the moving part.
    pub parts: Vec<String>,
    /// The hinge of an articulated object.
    #[serde(default)]
    pub hinge: Option<Hinge>,
}

/// The dataset index (`index.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Index {
    /// Always "sight-dataset".
    pub format: String,
    /// Format version.
    pub version: u32,
    /// The sequences.
    pub sequences: Vec<SequenceInfo>,
    /// Object meshes by key.
    pub meshes: BTreeMap<String, MeshInfo>,
    /// The hand model the motions were made with; absent (older datasets) means the built-in hand.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hand_model: Option<crate::hand::model_id::HandModelId>,
}

impl Index {
    /// The hand model the motions were made with (the built-in hand when the index does not say).
    pub fn hand_model(&self) -> crate::hand::model_id::HandModelId {
        self.hand_model.clone().unwrap_or_default()
    }
}

/// An object's part meshes, as loaded.
#[derive(Clone, Debug)]
pub struct ObjectMesh {
    /// What the index says of it.
    pub info: MeshInfo,
    /// Part meshes (base first), each in its part frame, metres.
    pub parts: Vec<crate::geometry::mesh::Mesh>,
}

/// An opened dataset.
#[derive(Clone, Debug)]
pub struct Dataset {
    /// The dataset directory.
    pub root: PathBuf,
    /// Its index.
    pub index: Index,
}

fn check_rel(root: &Path, rel: &str, what: &str) -> Result<()> {
    let p = Path::new(rel);
    if p.is_absolute()
        || p.components()
            .any(|c| matches!(c, std::path::Component::ParentDir))
    {
        bail!("{what}: path '{rel}' must be relative to the dataset directory, without '..'");
    }
    if !root.join(p).is_file() {
        bail!("{what}: file '{rel}' does not exist");
    }
    Ok(())
}

impl Dataset {
    /// Opens `root/index.json` and validates it: format and version, unique ids, known meshes,
    /// consistent fields, and that every referenced file exists. Errors name the field.
    pub fn open(root: &Path) -> Result<Dataset> {
        let path = root.join("index.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read dataset index {}", path.display()))?;
        let index: Index = serde_json::from_str(&text)
            .map_err(|e| anyhow!("{}: invalid index: {e}", path.display()))?;
        let ds = Dataset {
            root: root.to_path_buf(),
            index,
        };
        ds.validate_index()
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        Ok(ds)
    }

    fn validate_index(&self) -> Result<()> {
        let ix = &self.index;
        if ix.format != INDEX_FORMAT {
            bail!(
                "field 'format' is '{}', expected '{INDEX_FORMAT}'",
                ix.format
            );
        }
        if ix.version != INDEX_VERSION {
            bail!(
                "field 'version' is {}, this build reads version {INDEX_VERSION}",
                ix.version
            );
        }
        for (key, m) in &ix.meshes {
            let what = format!("mesh '{key}'");
            if m.parts.is_empty() || m.parts.len() > 2 {
                bail!(
                    "{what}: field 'parts' has {} entries, expected 1 or 2",
                    m.parts.len()
                );
            }
            if (m.parts.len() == 2) != m.hinge.is_some() {
                bail!("{what}: an articulated mesh needs exactly two parts and a hinge");
            }
            if let Some(h) = &m.hinge {
                let n = Vector3::from(h.axis).norm();
                if !((n - 1.0).abs() < 1e-3
                    && h.point.iter().chain(&h.range).all(|x| x.is_finite()))
                {
                    bail!("{what}: field 'hinge' needs a unit axis and finite point and range");
                }
            }
            for p in &m.parts {
                check_rel(&self.root, p, &what)?;
            }
        }
        let mut ids = HashSet::new();
        for (i, s) in ix.sequences.iter().enumerate() {
            let what = format!("sequence {i} ('{}')", s.id);
            if s.id.is_empty() || s.id.contains(['/', '\\']) {
                bail!("{what}: field 'id' must be a non-empty file-name-safe string");
            }
            if !ids.insert(&s.id) {
                bail!("{what}: field 'id' is a duplicate");
            }
            if s.task.trim().is_empty() {
                bail!("{what}: field 'task' is empty");
            }
            if s.hands.is_empty()
                || s.hands.len() > 2
                || (s.hands.len() == 2 && s.hands[0] == s.hands[1])
            {
                bail!("{what}: field 'hands' must list one or two distinct hands");
            }
            if s.frames == 0 || !(s.fps.is_finite() && s.fps > 0.0) {
                bail!("{what}: fields 'frames' and 'fps' must be positive");
            }
            let k = &s.intrinsics;
            if k.width == 0
                || k.height == 0
                || ![k.fx, k.fy, k.cx, k.cy].iter().all(|x| x.is_finite())
                || k.fx <= 0.0
                || k.fy <= 0.0
            {
                bail!("{what}: field 'intrinsics' is invalid");
            }
            let sides: Vec<Side> = s.wrist_px.iter().map(|w| w.side).collect();
            if sides.len() != s.hands.len() || s.hands.iter().any(|h| !sides.contains(h)) {
                bail!("{what}: field 'wrist_px' must give one pixel per hand");
            }
            if s.wrist_px
                .iter()
                .any(|w| !(w.u.is_finite() && w.v.is_finite()))
            {
                bail!("{what}: field 'wrist_px' is not finite");
            }
            let mesh = ix
                .meshes
                .get(&s.mesh)
                .ok_or_else(|| anyhow!("{what}: field 'mesh' names unknown mesh '{}'", s.mesh))?;
            if mesh.hinge.is_some() != s.articulated {
                bail!(
                    "{what}: field 'articulated' disagrees with mesh '{}'",
                    s.mesh
                );
            }
            if mesh.instance != s.instance || mesh.category != s.category {
                bail!(
                    "{what}: fields 'category'/'instance' disagree with mesh '{}'",
                    s.mesh
                );
            }
            check_rel(&self.root, &s.motion, &what)?;
            check_rel(&self.root, &s.image, &what)?;
        }
        Ok(())
    }

    /// Sequences of one split, or all.
    pub fn sequences(&self, split: Option<Split>) -> impl Iterator<Item = &SequenceInfo> {
        self.index
            .sequences
            .iter()
            .filter(move |s| split.is_none_or(|x| s.split == x))
    }

    /// Loads and validates a sequence's motion.
    pub fn load_motion(&self, s: &SequenceInfo) -> Result<Motion> {
        let parts = self.index.meshes.get(&s.mesh).map_or(1, |m| m.parts.len());
        read_motion(&self.root.join(&s.motion), s, parts)
    }

    /// Loads a sequence's image and checks its size against the intrinsics.
    pub fn load_image(&self, s: &SequenceInfo) -> Result<image::RgbImage> {
        let p = self.root.join(&s.image);
        let img = image::open(&p)
            .map_err(|e| anyhow!("image {}: cannot decode: {e}", p.display()))?
            .to_rgb8();
        if img.width() != s.intrinsics.width || img.height() != s.intrinsics.height {
            bail!(
                "image {}: {}x{} pixels, but the index says {}x{}",
                p.display(),
                img.width(),
                img.height(),
                s.intrinsics.width,
                s.intrinsics.height
            );
        }
        Ok(img)
    }

    /// Loads an object's part meshes.
    pub fn load_mesh(&self, key: &str) -> Result<ObjectMesh> {
        let info = self
            .index
            .meshes
            .get(key)
            .ok_or_else(|| anyhow!("unknown mesh '{key}'"))?
            .clone();
        let parts = info
            .parts
            .iter()
            .map(|p| {
                crate::geometry::mesh::Mesh::read_obj(&self.root.join(p)).map_err(|e| anyhow!(e))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(ObjectMesh { info, parts })
    }

    /// Loads every motion, image and mesh once, returning the first error.
    pub fn check_all(&self) -> Result<()> {
        for key in self.index.meshes.keys() {
            self.load_mesh(key)?;
        }
        for s in &self.index.sequences {
            self.load_motion(s)?;
            self.load_image(s)?;
        }
        Ok(())
    }

    /// Writes the index atomically.
    pub fn write_index(root: &Path, index: &Index) -> Result<()> {
        let text = serde_json::to_string_pretty(index)?;
        crate::util::write_atomic(&root.join("index.json"), text.as_bytes())
            .with_context(|| format!("cannot write {}", root.join("index.json").display()))
    }
}

fn quat_rows(rots: impl Iterator<Item = Rotation3<f64>>) -> Vec<f32> {
    rots.flat_map(|r| {
        crate::motion::rotation::quat_xyzw(&UnitQuaternion::from_rotation_matrix(&r))
            .map(|x| x as f32)
    })
    .collect()
}

/// Writes a motion as safetensors (f32): per hand `hand.<side>.rotations` `(F, 16, 4)` local joint
/// quaternions (x, y, z, w), `hand.<side>.wrist` `(F, 3)`, `hand.<side>.betas` `(10)`; per object part
/// `object.part<N>.rotation` `(F, 4)` and `object.part<N>.translation` `(F, 3)`.
pub fn write_motion(path: &Path, m: &Motion) -> Result<()> {
    m.validate()
        .map_err(|e| anyhow!("motion for {}: {e}", path.display()))?;
    let f = m.frames();
    let dev = Device::Cpu;
    let mut t: HashMap<String, Tensor> = HashMap::new();
    for h in &m.hands {
        let rot = quat_rows(h.rotations.iter().flat_map(|r| r.iter().copied()));
        t.insert(
            format!("hand.{}.rotations", h.side),
            Tensor::from_vec(rot, (f, HAND_JOINTS, 4), &dev)?,
        );
        let w: Vec<f32> = h
            .wrist
            .iter()
            .flat_map(|w| [w.x as f32, w.y as f32, w.z as f32])
            .collect();
        t.insert(
            format!("hand.{}.wrist", h.side),
            Tensor::from_vec(w, (f, 3), &dev)?,
        );
        t.insert(
            format!("hand.{}.betas", h.side),
            Tensor::from_vec(h.betas.map(|b| b as f32).to_vec(), BETAS, &dev)?,
        );
    }
    if let Some(o) = &m.object {
        for (i, part) in o.parts.iter().enumerate() {
            let r = quat_rows(part.iter().map(|p| p.rotation.to_rotation_matrix()));
            t.insert(
                format!("object.part{i}.rotation"),
                Tensor::from_vec(r, (f, 4), &dev)?,
            );
            let tr: Vec<f32> = part
                .iter()
                .flat_map(|p| {
                    p.translation
                        .vector
                        .iter()
                        .map(|x| *x as f32)
                        .collect::<Vec<_>>()
                })
                .collect();
            t.insert(
                format!("object.part{i}.translation"),
                Tensor::from_vec(tr, (f, 3), &dev)?,
            );
        }
    }
    let meta = BTreeMap::from([
        ("format".to_string(), MOTION_FORMAT.to_string()),
        ("version".to_string(), "1".to_string()),
        ("fps".to_string(), m.fps.to_string()),
        ("frame".to_string(), "camera_optical".to_string()),
    ]);
    crate::util::save_tensors(path, &t, meta)
}

fn tensor_rows(
    t: &HashMap<String, Tensor>,
    name: &str,
    shape: &[usize],
    what: &str,
) -> Result<Vec<f64>> {
    let x = t
        .get(name)
        .ok_or_else(|| anyhow!("{what}: missing tensor '{name}'"))?;
    if x.dims() != shape {
        bail!(
            "{what}: tensor '{name}' has shape {:?}, expected {shape:?}",
            x.dims()
        );
    }
    let v: Vec<f64> = x
        .to_dtype(candle_core::DType::F64)?
        .flatten_all()?
        .to_vec1()?;
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        bail!("{what}: tensor '{name}' has a non-finite value at flat index {i}");
    }
    Ok(v)
}

fn rotation_of(q: &[f64], name: &str, what: &str) -> Result<Rotation3<f64>> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if (n - 1.0).abs() > 1e-3 {
        bail!("{what}: tensor '{name}' holds a quaternion of norm {n}, expected 1");
    }
    Ok(crate::motion::rotation::quat_from_xyzw([q[0], q[1], q[2], q[3]]).to_rotation_matrix())
}

/// Reads and validates a motion file against its index entry (hands, frames) and part count.
pub fn read_motion(path: &Path, s: &SequenceInfo, parts: usize) -> Result<Motion> {
    let what = format!("motion {}", path.display());
    let (t, _meta) = crate::util::load_tensors(path, MOTION_FORMAT)?;
    let f = s.frames;
    let mut hands = Vec::new();
    for &side in &s.hands {
        let rname = format!("hand.{side}.rotations");
        let rot = tensor_rows(&t, &rname, &[f, HAND_JOINTS, 4], &what)?;
        let wrist = tensor_rows(&t, &format!("hand.{side}.wrist"), &[f, 3], &what)?;
        let betas = tensor_rows(&t, &format!("hand.{side}.betas"), &[BETAS], &what)?;
        let mut rotations = Vec::with_capacity(f);
        for fr in 0..f {
            let mut rs = [Rotation3::identity(); HAND_JOINTS];
            for (j, r) in rs.iter_mut().enumerate() {
                *r = rotation_of(&rot[(fr * HAND_JOINTS + j) * 4..][..4], &rname, &what)?;
            }
            rotations.push(rs);
        }
        let mut b = [0.0; BETAS];
        b.copy_from_slice(&betas);
        hands.push(HandTrack {
            side,
            rotations,
            wrist: wrist
                .chunks_exact(3)
                .map(|c| Vector3::new(c[0], c[1], c[2]))
                .collect(),
            betas: b,
        });
    }
    let mut tracks = Vec::new();
    for i in 0..parts {
        let rname = format!("object.part{i}.rotation");
        let r = tensor_rows(&t, &rname, &[f, 4], &what)?;
        let tr = tensor_rows(&t, &format!("object.part{i}.translation"), &[f, 3], &what)?;
        let mut poses = Vec::with_capacity(f);
        for fr in 0..f {
            let rot = rotation_of(&r[fr * 4..fr * 4 + 4], &rname, &what)?;
            let tv = Vector3::new(tr[fr * 3], tr[fr * 3 + 1], tr[fr * 3 + 2]);
            poses.push(Isometry3::from_parts(
                Translation3::from(tv),
                UnitQuaternion::from_rotation_matrix(&rot),
            ));
        }
        tracks.push(poses);
    }
    if let Some(extra) = t.keys().find(|k| {
        k.starts_with("object.part")
            && !(0..parts).any(|i| k.starts_with(&format!("object.part{i}.")))
    }) {
        bail!("{what}: tensor '{extra}' is for a part the mesh does not have");
    }
    Ok(Motion {
        fps: s.fps,
        hands,
        object: (!tracks.is_empty()).then_some(ObjectTrack { parts: tracks }),
    })
}
