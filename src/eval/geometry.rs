//! The paper's hand-object geometry metrics, with exact geometry (parry inside tests, a k-d tree
//! over object vertices), not the guidance's grid:
//!
//! - ID: the largest penetration depth of a hand vertex into the object, cm, max over all frames of
//!   all sequences.
//! - IV: the hand's volume inside the object at the sequence's frame of maximum depth, cm^3: the
//!   object is voxelised (5 mm by default) and the voxel centres inside the hand mesh are counted;
//!   averaged over sequences.
//! - CR: the fraction of hand vertices within tau (5 mm) of an object vertex, averaged over frames
//!   and sequences.

use crate::geometry::inside::Solid;
use crate::geometry::mesh::Mesh;
use anyhow::{Result, anyhow};
use kiddo::{KdTree, SquaredEuclidean};
use nalgebra::{Isometry3, Point3, Vector3};

type V3 = Vector3<f64>;

/// An object's parts prepared for the metrics, in each part's own frame.
pub struct ObjectGeometry {
    parts: Vec<PartGeometry>,
}

struct PartGeometry {
    solid: Solid,
    tree: KdTree<f64, 3>,
    voxels: Vec<V3>,
}

impl ObjectGeometry {
    /// Prepares part meshes (part frames) with voxels of side `voxel` metres for IV.
    pub fn new(parts: &[Mesh], voxel: f64) -> Result<ObjectGeometry> {
        let mut out = Vec::new();
        for (i, m) in parts.iter().enumerate() {
            let solid = Solid::new(m).map_err(|e| anyhow!("object part {i}: {e}"))?;
            let mut tree: KdTree<f64, 3> = KdTree::new();
            for (k, v) in m.vertices.iter().enumerate() {
                tree.add(&[v.x, v.y, v.z], k as u64);
            }
            let (lo, hi) = m.bounds();
            let n = ((hi - lo) / voxel).map(|x| x.ceil() as usize + 1);
            let mut voxels = Vec::new();
            for a in 0..n.x {
                for b in 0..n.y {
                    for c in 0..n.z {
                        let p =
                            lo + V3::new(a as f64 + 0.5, b as f64 + 0.5, c as f64 + 0.5) * voxel;
                        if solid.contains(&p) {
                            voxels.push(p);
                        }
                    }
                }
            }
            out.push(PartGeometry {
                solid,
                tree,
                voxels,
            });
        }
        Ok(ObjectGeometry { parts: out })
    }
}

/// Symmetric Chamfer distance between two point sets: the mean of the two directed mean
/// nearest-neighbour distances, metres.
pub fn chamfer(a: &[V3], b: &[V3]) -> f64 {
    let directed = |from: &[V3], to: &[V3]| -> f64 {
        let mut tree: KdTree<f64, 3> = KdTree::new();
        for (k, v) in to.iter().enumerate() {
            tree.add(&[v.x, v.y, v.z], k as u64);
        }
        from.iter()
            .map(|p| {
                tree.nearest_one::<SquaredEuclidean>(&[p.x, p.y, p.z])
                    .distance
                    .sqrt()
            })
            .sum::<f64>()
            / from.len().max(1) as f64
    };
    if a.is_empty() || b.is_empty() {
        return f64::NAN;
    }
    0.5 * (directed(a, b) + directed(b, a))
}

/// Metrics of one sequence.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SequenceGeometry {
    /// Largest penetration depth, metres.
    pub max_depth: f64,
    /// Frame of the largest depth.
    pub max_frame: usize,
    /// Hand volume inside the object at that frame, m^3.
    pub volume: f64,
    /// Mean over frames of the contact ratio.
    pub contact: f64,
}

/// Metrics of one sequence: `hands[f]` the posed hand meshes of frame f, `poses[p][f]` the pose of
/// object part p at frame f (part frame -> the hands' frame), `voxel` the IV voxel side (as given
/// to [`ObjectGeometry::new`]), `tau` the contact distance, metres.
pub fn sequence(
    hands: &[Vec<Mesh>],
    poses: &[Vec<Isometry3<f64>>],
    obj: &ObjectGeometry,
    voxel: f64,
    tau: f64,
) -> Result<SequenceGeometry> {
    let mut r = SequenceGeometry::default();
    let mut contact_sum = 0.0;
    for (f, frame_hands) in hands.iter().enumerate() {
        let (mut n, mut close) = (0usize, 0usize);
        for h in frame_hands {
            for v in &h.vertices {
                n += 1;
                let mut near = false;
                for (p, part) in obj.parts.iter().enumerate() {
                    let local = poses[p][f]
                        .inverse_transform_point(&Point3::from(*v))
                        .coords;
                    let d = part.solid.depth(&local);
                    if d > r.max_depth {
                        r.max_depth = d;
                        r.max_frame = f;
                    }
                    if !near
                        && part
                            .tree
                            .nearest_one::<SquaredEuclidean>(&[local.x, local.y, local.z])
                            .distance
                            <= tau * tau
                    {
                        near = true;
                    }
                }
                close += near as usize;
            }
        }
        contact_sum += if n > 0 { close as f64 / n as f64 } else { 0.0 };
    }
    r.contact = if hands.is_empty() {
        0.0
    } else {
        contact_sum / hands.len() as f64
    };
    if r.max_depth > 0.0 {
        let f = r.max_frame;
        // Posed hands fold at flexed joints, which breaks pseudo-normal inside tests; the winding
        // number stays right for such self-intersecting surfaces.
        let bounds: Vec<(V3, V3)> = hands[f].iter().map(|h| h.bounds()).collect();
        let mut count = 0usize;
        for (p, part) in obj.parts.iter().enumerate() {
            for v in &part.voxels {
                let w = poses[p][f].transform_point(&Point3::from(*v)).coords;
                let inside = hands[f].iter().zip(&bounds).any(|(h, (lo, hi))| {
                    (0..3).all(|k| w[k] >= lo[k] && w[k] <= hi[k])
                        && crate::geometry::inside::winding_number(h, &w) > 0.5
                });
                count += inside as usize;
            }
        }
        r.volume = count as f64 * voxel.powi(3);
    }
    Ok(r)
}

/// ID / IV / CR over sequences, in the paper's units.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GeometryMetrics {
    /// Largest penetration depth over all frames of all sequences, cm.
    pub id_cm: f64,
    /// Mean over sequences of the volume inside the object at the frame of maximum depth, cm^3.
    pub iv_cm3: f64,
    /// Mean contact ratio.
    pub cr: f64,
    /// Sequences.
    pub n: usize,
}

/// Aggregates per-sequence figures.
pub fn aggregate(seqs: &[SequenceGeometry]) -> GeometryMetrics {
    let n = seqs.len().max(1) as f64;
    GeometryMetrics {
        id_cm: seqs.iter().map(|s| s.max_depth).fold(0.0, f64::max) * 100.0,
        iv_cm3: seqs.iter().map(|s| s.volume).sum::<f64>() / n * 1e6,
        cr: seqs.iter().map(|s| s.contact).sum::<f64>() / n,
        n: seqs.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::tube::slab;

    /// A closed box mesh from `lo` to `hi` (x extent via the tube axis).
    fn cube(c: V3, half: f64) -> Mesh {
        slab(
            c - V3::x() * half,
            c + V3::x() * half,
            half,
            half,
            V3::z(),
            4,
        )
    }

    #[test]
    fn metrics_on_constructed_cases() {
        // Object: a 10 cm cube at the origin. "Hand": a 2 cm cube.
        let object = cube(V3::zeros(), 0.05);
        let geom = ObjectGeometry::new(std::slice::from_ref(&object), 0.005).unwrap();
        let id = vec![vec![Isometry3::identity(); 3]];
        // Frame 0 far away, frame 1 just outside the face y = +0.05, frame 2 sunk 1 cm into it.
        // (Slabs round their ends along x, so the flat faces used here are the y faces.)
        let hands = vec![
            vec![cube(V3::new(0.5, 0.0, 0.0), 0.01)],
            vec![cube(V3::new(0.0, 0.0605, 0.0), 0.01)],
            vec![cube(V3::new(0.0, 0.05, 0.0), 0.01)],
        ];
        let s = sequence(&hands, &id, &geom, 0.005, 0.005).unwrap();
        assert_eq!(s.max_frame, 2);
        // Half the small cube is inside: its deepest vertices are 1 cm in, and about
        // 2.6 x 2 x 1 cm^3 of it (its ends are rounded caps along x) is inside.
        assert!((s.max_depth - 0.01).abs() < 0.001, "depth {}", s.max_depth);
        assert!(
            (s.volume * 1e6 - 5.0).abs() < 1.5,
            "volume {} cm^3",
            s.volume * 1e6
        );
        assert!(s.contact > 0.0 && s.contact < 1.0);
        let m = aggregate(&[s, SequenceGeometry::default()]);
        assert!((m.id_cm - s.max_depth * 100.0).abs() < 1e-12);
        assert!((m.iv_cm3 - s.volume * 1e6 / 2.0).abs() < 1e-9);
        // No penetration at all: zero depth and volume.
        let s = sequence(
            &hands[..1],
            &[vec![Isometry3::identity()]],
            &geom,
            0.005,
            0.005,
        )
        .unwrap();
        assert_eq!((s.max_depth, s.volume, s.contact), (0.0, 0.0, 0.0));
    }
}
