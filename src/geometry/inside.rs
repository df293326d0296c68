//! Exact inside and depth queries against closed meshes, through parry3d.
//!
//! A [`Solid`] is the union of a mesh's closed parts. parry's triangle meshes answer inside tests
//! only with `TriMeshFlags::ORIENTED` (pseudo-normals), hence one oriented TriMesh per part.

use super::mesh::Mesh;
use nalgebra::Vector3;
use parry3d::math::Vector;
use parry3d::query::PointQuery;
use parry3d::shape::{TriMesh, TriMeshFlags};

/// The union of a mesh's closed parts, for point queries in the mesh's frame.
pub struct Solid {
    parts: Vec<TriMesh>,
}

fn v(p: &Vector3<f64>) -> Vector {
    Vector::new(p.x as f32, p.y as f32, p.z as f32)
}

impl Solid {
    /// Builds the solid; errors on a part parry rejects (empty, degenerate or non-manifold).
    pub fn new(mesh: &Mesh) -> Result<Solid, String> {
        let mut parts = Vec::with_capacity(mesh.components.len());
        for (ci, c) in mesh.components.iter().enumerate() {
            // Compact each part's vertices so parry sees no unreferenced vertices.
            let mut remap = std::collections::HashMap::new();
            let mut verts = Vec::new();
            let mut faces = Vec::new();
            for f in &mesh.faces[c.clone()] {
                let mut t = [0u32; 3];
                for k in 0..3 {
                    t[k] = *remap.entry(f[k]).or_insert_with(|| {
                        verts.push(v(&mesh.vertices[f[k] as usize]));
                        (verts.len() - 1) as u32
                    });
                }
                faces.push(t);
            }
            let tm = TriMesh::with_flags(verts, faces, TriMeshFlags::ORIENTED)
                .map_err(|e| format!("part {ci}: {e}"))?;
            parts.push(tm);
        }
        Ok(Solid { parts })
    }

    /// Whether `p` is inside any part.
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        let q = v(p);
        self.parts
            .iter()
            .any(|m| m.project_local_point(q, false).is_inside)
    }

    /// Penetration depth of `p`, metres: the largest distance to the surface of a part containing
    /// it (a lower bound of the distance to the union's surface), 0 outside.
    pub fn depth(&self, p: &Vector3<f64>) -> f64 {
        let q = v(p);
        self.parts
            .iter()
            .filter_map(|m| {
                let pr = m.project_local_point(q, false);
                pr.is_inside.then(|| (pr.point - q).length() as f64)
            })
            .fold(0.0, f64::max)
    }

    /// Distance from `p` to the nearest surface point of any part, metres (0 inside a part).
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        let q = v(p);
        let mut best = f64::INFINITY;
        for m in &self.parts {
            // parry's solid flag does not zero the distance inside a TriMesh: test inside first.
            let pr = m.project_local_point(q, false);
            if pr.is_inside {
                return 0.0;
            }
            best = best.min((pr.point - q).length() as f64);
        }
        best
    }

    /// Signed distance: negative [`Solid::depth`] inside, [`Solid::distance`] outside.
    pub fn signed_distance(&self, p: &Vector3<f64>) -> f64 {
        let d = self.depth(p);
        if d > 0.0 { -d } else { self.distance(p) }
    }
}

/// The generalised winding number of a closed mesh around `p` (Jacobson et al. 2013): about 1
/// inside, 0 outside, robust to folds and overlapping parts (it sums over all faces).
pub fn winding_number(mesh: &Mesh, p: &Vector3<f64>) -> f64 {
    let mut total = 0.0;
    for f in &mesh.faces {
        let a = mesh.vertices[f[0] as usize] - p;
        let b = mesh.vertices[f[1] as usize] - p;
        let c = mesh.vertices[f[2] as usize] - p;
        let (la, lb, lc) = (a.norm(), b.norm(), c.norm());
        // Van Oosterom and Strackee's solid angle of a triangle.
        let num = a.dot(&b.cross(&c));
        let den = la * lb * lc + a.dot(&b) * lc + b.dot(&c) * la + c.dot(&a) * lb;
        total += 2.0 * num.atan2(den);
    }
    total / (4.0 * std::f64::consts::PI)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::tube::slab;

    #[test]
    fn inside_and_depth_of_a_box() {
        // 10 x 10 x 10 cm box centred at the origin (ends are rounded by small caps).
        let m = slab(
            Vector3::new(-0.05, 0.0, 0.0),
            Vector3::new(0.05, 0.0, 0.0),
            0.05,
            0.05,
            Vector3::z(),
            4,
        );
        let s = Solid::new(&m).unwrap();
        assert!(s.contains(&Vector3::zeros()));
        assert!(!s.contains(&Vector3::new(0.0, 0.2, 0.0)));
        let d = s.depth(&Vector3::new(0.0, 0.0, 0.04));
        assert!((d - 0.01).abs() < 2e-3, "depth {d}");
        assert_eq!(s.depth(&Vector3::new(0.0, 0.0, 0.2)), 0.0);
        assert!((s.distance(&Vector3::new(0.0, 0.0, 0.1)) - 0.05).abs() < 2e-3);
        assert_eq!(
            s.distance(&Vector3::new(0.0, 0.0, 0.04)),
            0.0,
            "inside is distance 0"
        );
        assert!((s.signed_distance(&Vector3::new(0.0, 0.0, 0.04)) + 0.01).abs() < 2e-3);
        assert!((winding_number(&m, &Vector3::zeros()) - 1.0).abs() < 1e-9);
        assert!(winding_number(&m, &Vector3::new(0.0, 0.2, 0.0)).abs() < 1e-9);
    }
}
