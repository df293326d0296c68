//! Readers of the HOI4D files (sequence list, frame-numbered files, object pose JSON, hand
//! pickles, intrinsics, action JSON) for [`super::hoi4d`]; each error is a [`Skip`] naming the file.

use super::{Skip, SkipCtx, SkipKind, read_file, skip};
use crate::hand::pickle;
use crate::motion::BETAS;
use anyhow::{Result, bail};
use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// A hand pickle's values: pose (48), betas (10), trans (3).
pub type HandValues = (Vec<f64>, [f64; BETAS], Vector3<f64>);

pub(super) fn parse_seq(rel: &str) -> Option<(String, u32, u32, u32)> {
    let p: Vec<&str> = rel.trim().trim_matches('/').split('/').collect();
    if p.len() != 7 || !p[0].starts_with("ZY") {
        return None;
    }
    let num = |s: &str, pre: char| s.strip_prefix(pre).and_then(|x| x.parse::<u32>().ok());
    Some((
        p[0].to_string(),
        num(p[2], 'C')?,
        num(p[3], 'N')?,
        num(p[6], 'T')?,
    ))
}

pub(super) fn discover(root: &Path) -> Result<Vec<String>> {
    let list = root.join("release.txt");
    if list.is_file() {
        let text = std::fs::read_to_string(&list)
            .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", list.display()))?;
        return Ok(text
            .lines()
            .map(|l| l.trim().to_string())
            .filter(|l| !l.is_empty())
            .collect());
    }
    let ann = root.join("HOI4D_annotations");
    if !ann.is_dir() {
        bail!(
            "{}: neither release.txt nor HOI4D_annotations/ exists: is this the HOI4D root (the folder holding HOI4D_release, HOI4D_annotations, handpose, camera_params and HOI4D_CAD_Model_for_release)?",
            root.display()
        );
    }
    let mut out = Vec::new();
    let mut stack = vec![(ann.clone(), 0usize)];
    while let Some((d, depth)) = stack.pop() {
        if depth == 7 {
            if let Ok(rel) = d.strip_prefix(&ann) {
                out.push(rel.to_string_lossy().replace('\\', "/"));
            }
            continue;
        }
        if let Ok(rd) = std::fs::read_dir(&d) {
            for e in rd.flatten() {
                if e.path().is_dir() && e.file_name() != "objpose" {
                    stack.push((e.path(), depth + 1));
                }
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Frame number -> file, for files named `<t>.<ext>` with or without zero padding.
pub(super) fn numbered(dir: &Path, ext: &str) -> BTreeMap<usize, PathBuf> {
    let mut m = BTreeMap::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.extension().and_then(|x| x.to_str()) == Some(ext)
                && let Some(n) = p
                    .file_stem()
                    .and_then(|s| s.to_str())
                    .and_then(|s| s.parse::<usize>().ok())
            {
                m.insert(n, p);
            }
        }
    }
    m
}

/// One part's pose entry of an objpose file.
#[derive(Clone, Debug)]
pub(super) struct PartPose {
    /// Model-to-camera pose.
    pub pose: Isometry3<f64>,
    /// Box size, metres.
    pub dims: Vector3<f64>,
}

/// `R = Rx(x) Ry(y) Rz(z)`: scipy's `from_euler('XYZ', ...)` (intrinsic X, then Y, then Z).
pub fn euler_xyz_intrinsic(x: f64, y: f64, z: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::x_axis(), x)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), y)
        * Rotation3::from_axis_angle(&Vector3::z_axis(), z)
}

pub(super) fn read_objpose(path: &Path) -> std::result::Result<HashMap<String, PartPose>, Skip> {
    let bytes = read_file(path)?;
    let text = String::from_utf8_lossy(&bytes);
    let v = super::pyliteral::parse(&text).skip(SkipKind::BadFile, path)?;
    let list = v
        .get("dataList")
        .or_else(|| v.get("objects"))
        .and_then(|l| l.as_array())
        .ok_or_else(|| skip(SkipKind::BadFile, path, "no 'dataList' or 'objects' list"))?;
    let mut out = HashMap::new();
    for (i, e) in list.iter().enumerate() {
        let num = |obj: &str, k: &str| -> std::result::Result<f64, Skip> {
            e.get(obj)
                .and_then(|o| o.get(k))
                .and_then(|x| x.as_f64())
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    skip(
                        SkipKind::BadFile,
                        path,
                        format!("entry {i}: field '{obj}.{k}' is missing or not a finite number"),
                    )
                })
        };
        let label = e
            .get("label")
            .and_then(|l| l.as_str())
            .ok_or_else(|| skip(SkipKind::BadFile, path, format!("entry {i}: no 'label'")))?
            .to_ascii_lowercase();
        let c = Vector3::new(
            num("center", "x")?,
            num("center", "y")?,
            num("center", "z")?,
        );
        let r = euler_xyz_intrinsic(
            num("rotation", "x")?,
            num("rotation", "y")?,
            num("rotation", "z")?,
        );
        let dims = Vector3::new(
            num("dimensions", "length")?,
            num("dimensions", "width")?,
            num("dimensions", "height")?,
        );
        out.insert(
            label,
            PartPose {
                pose: Isometry3::from_parts(
                    Translation3::from(c),
                    UnitQuaternion::from_rotation_matrix(&r),
                ),
                dims,
            },
        );
    }
    Ok(out)
}

/// The values of a hand pickle: pose (48), betas (10), trans (3).
pub fn read_hand_pickle(path: &Path) -> std::result::Result<HandValues, Skip> {
    let bytes = read_file(path)?;
    let top = pickle::decode(&bytes).skip(SkipKind::BadFile, path)?;
    let get = |k: &str, n: usize| -> std::result::Result<Vec<f64>, Skip> {
        let v = top
            .get(k)
            .ok_or_else(|| skip(SkipKind::BadFile, path, format!("no field '{k}'")))?;
        let a = pickle::array(v)
            .map_err(|e| skip(SkipKind::BadFile, path, format!("field '{k}': {e}")))?;
        if a.data.len() != n || a.data.iter().any(|x| !x.is_finite()) {
            return Err(skip(
                SkipKind::BadFile,
                path,
                format!(
                    "field '{k}' has {} values (expected {n} finite)",
                    a.data.len()
                ),
            ));
        }
        Ok(a.data)
    };
    let pose = get("poseCoeff", 48)?;
    let mut betas = [0.0; BETAS];
    betas.copy_from_slice(&get("beta", BETAS)?);
    let t = get("trans", 3)?;
    Ok((pose, betas, Vector3::new(t[0], t[1], t[2])))
}

pub(super) fn read_intrinsics(path: &Path) -> std::result::Result<[f64; 4], Skip> {
    let t = candle_core::Tensor::read_npy(path).map_err(|e| {
        let kind = if path.exists() {
            SkipKind::BadFile
        } else {
            SkipKind::MissingFile
        };
        skip(kind, path, format!("cannot read a numpy array: {e}"))
    })?;
    if t.dims() != [3, 3] {
        return Err(skip(
            SkipKind::BadFile,
            path,
            format!("shape {:?}, expected [3, 3]", t.dims()),
        ));
    }
    let k: Vec<f64> = t
        .to_dtype(candle_core::DType::F64)
        .and_then(|t| t.flatten_all()?.to_vec1())
        .skip(SkipKind::BadFile, path)?;
    if !(k[0] > 0.0 && k[4] > 0.0 && k.iter().all(|x| x.is_finite())) {
        return Err(skip(
            SkipKind::BadFile,
            path,
            "not a pinhole matrix (fx, fy must be positive)",
        ));
    }
    Ok([k[0], k[4], k[2], k[5]])
}

pub(super) fn read_fps(path: &Path, frames: usize, default: f64) -> std::result::Result<f64, Skip> {
    if !path.exists() {
        return Ok(default);
    }
    let bytes = read_file(path)?;
    let v: serde_json::Value =
        super::pyliteral::parse(&String::from_utf8_lossy(&bytes)).skip(SkipKind::BadFile, path)?;
    let info = v.get("info");
    let d = info
        .and_then(|i| i.get("duration").or_else(|| i.get("Duration")))
        .and_then(|d| d.as_f64());
    match d {
        Some(d) if d > 0.0 && d.is_finite() => Ok(frames.max(1) as f64 / d),
        Some(d) => Err(skip(
            SkipKind::BadFile,
            path,
            format!("duration {d} is not positive"),
        )),
        None => Ok(default),
    }
}
