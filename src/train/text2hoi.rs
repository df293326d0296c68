//! Text2HOI's inputs from a dataset: the object's canonical point cloud and, for training, the
//! ground-truth contact map (which of its points a hand touches during the sequence).

use crate::data::format::{Dataset, ObjectMesh, SequenceInfo};
use crate::denoiser::text2hoi::{POINT_DIM, POINTS};
use crate::hand::pair::HandPair;
use crate::motion::Motion;
use anyhow::{Result, bail};
use candle_core::{Device, Tensor};
use nalgebra::{Point3, Vector3};
use std::collections::HashMap;

/// A point is in contact when a hand vertex comes this close in any frame, metres.
pub const CONTACT_DISTANCE: f64 = 0.01;

/// One object's inputs: points `(P * 4)` and the contact map `(P)`.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectInputs {
    /// x, y, z in the part's frame (metres) and the part index, per point.
    pub points: Vec<f32>,
    /// 1 where a hand touches the point in the sequence, else 0.
    pub contact: Vec<f32>,
}

/// The canonical point cloud `(P * 4)` of a mesh: [`POINTS`] vertices evenly spaced over the
/// vertex list of all parts (base first), each in its part's frame, with the part index.
pub fn canonical_points(mesh: &ObjectMesh) -> Result<Vec<f32>> {
    let all: Vec<(usize, Vector3<f64>)> = mesh
        .parts
        .iter()
        .enumerate()
        .flat_map(|(p, m)| m.vertices.iter().map(move |v| (p, *v)))
        .collect();
    if all.is_empty() {
        bail!("object mesh '{}' has no vertices", mesh.info.instance);
    }
    let mut out = Vec::with_capacity(POINTS * POINT_DIM);
    for i in 0..POINTS {
        let (p, v) = all[i * all.len() / POINTS];
        out.extend([v.x as f32, v.y as f32, v.z as f32, p as f32]);
    }
    Ok(out)
}

/// The contact map of `points` (from [`canonical_points`]) in `motion`: 1 where any hand vertex
/// (every 4th) comes within [`CONTACT_DISTANCE`] in any frame (every 2nd).
pub fn contact_map(points: &[f32], motion: &Motion, hands: &HandPair) -> Result<Vec<f32>> {
    let Some(obj) = &motion.object else {
        return Ok(vec![0.0; points.len() / POINT_DIM]);
    };
    let frames: Vec<usize> = (0..motion.frames()).step_by(2).collect();
    let meshes =
        crate::render::preview::hand_meshes(motion, Some(&frames), &hands.right, &hands.left)?;
    let d2 = CONTACT_DISTANCE * CONTACT_DISTANCE;
    let mut out = vec![0f32; points.len() / POINT_DIM];
    for (k, p) in points.chunks(POINT_DIM).enumerate() {
        let part = (p[3] as usize).min(obj.parts.len().saturating_sub(1));
        let local = Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        'frames: for (i, &f) in frames.iter().enumerate() {
            let w = obj.parts[part][f].transform_point(&local).coords;
            for h in &meshes[i] {
                if h.vertices
                    .iter()
                    .step_by(4)
                    .any(|v| (v - w).norm_squared() <= d2)
                {
                    out[k] = 1.0;
                    break 'frames;
                }
            }
        }
    }
    Ok(out)
}

/// Inputs of every sequence, keyed by id, with a progress bar; meshes are loaded once each.
pub fn prepare<'a>(
    ds: &Dataset,
    seqs: impl Iterator<Item = &'a SequenceInfo>,
    hands: &HandPair,
) -> Result<HashMap<String, ObjectInputs>> {
    let seqs: Vec<&SequenceInfo> = seqs.collect();
    let pb = crate::util::progress(seqs.len() as u64, "contact maps");
    let mut meshes: HashMap<String, Vec<f32>> = HashMap::new();
    let mut out = HashMap::new();
    for s in seqs {
        if !meshes.contains_key(&s.mesh) {
            meshes.insert(s.mesh.clone(), canonical_points(&ds.load_mesh(&s.mesh)?)?);
        }
        let points = meshes[&s.mesh].clone();
        let contact = contact_map(&points, &ds.load_motion(s)?, hands)?;
        out.insert(s.id.clone(), ObjectInputs { points, contact });
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(out)
}

/// Points `(B, P, 4)` and contact maps `(B, P)` of a batch, in `ids` order.
pub fn batch(
    inputs: &HashMap<String, ObjectInputs>,
    ids: &[&str],
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let (mut p, mut c): (Vec<f32>, Vec<f32>) = (Vec::new(), Vec::new());
    for id in ids {
        let Some(o) = inputs.get(*id) else {
            bail!("no object point cloud for sequence '{id}'");
        };
        p.extend(&o.points);
        c.extend(&o.contact);
    }
    let b = ids.len();
    Ok((
        Tensor::from_vec(p, (b, POINTS, POINT_DIM), device)?,
        Tensor::from_vec(c, (b, POINTS), device)?,
    ))
}
