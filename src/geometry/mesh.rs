//! Triangle meshes: the hand's and the objects' surfaces, their OBJ I/O and closedness checks.

use nalgebra::{Isometry3, Point3, Vector3};
use std::collections::HashMap;
use std::fmt::Write as _;
use std::ops::Range;
use std::path::Path;

/// A triangle mesh made of one or more closed parts.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions, metres.
    pub vertices: Vec<Vector3<f64>>,
    /// Triangles, counter-clockwise seen from outside.
    pub faces: Vec<[u32; 3]>,
    /// Face ranges of the closed parts (possibly overlapping solids whose union is the object).
    pub components: Vec<Range<usize>>,
}

impl Mesh {
    /// Appends `other`'s vertices, faces and parts.
    pub fn append(&mut self, other: &Mesh) {
        let off = self.vertices.len() as u32;
        let foff = self.faces.len();
        self.vertices.extend_from_slice(&other.vertices);
        self.faces.extend(
            other
                .faces
                .iter()
                .map(|f| [f[0] + off, f[1] + off, f[2] + off]),
        );
        self.components.extend(
            other
                .components
                .iter()
                .map(|r| r.start + foff..r.end + foff),
        );
    }

    /// The union of several meshes.
    pub fn merged(parts: &[Mesh]) -> Mesh {
        let mut m = Mesh::default();
        parts.iter().for_each(|p| m.append(p));
        m
    }

    /// A copy moved by `pose`.
    pub fn transformed(&self, pose: &Isometry3<f64>) -> Mesh {
        Mesh {
            vertices: self
                .vertices
                .iter()
                .map(|v| pose.transform_point(&Point3::from(*v)).coords)
                .collect(),
            ..self.clone()
        }
    }

    /// A copy with every vertex mapped by `f`.
    pub fn mapped(&self, f: impl Fn(&Vector3<f64>) -> Vector3<f64>) -> Mesh {
        Mesh {
            vertices: self.vertices.iter().map(f).collect(),
            ..self.clone()
        }
    }

    /// Axis-aligned bounding box `(min, max)`.
    pub fn bounds(&self) -> (Vector3<f64>, Vector3<f64>) {
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for v in &self.vertices {
            lo = lo.inf(v);
            hi = hi.sup(v);
        }
        (lo, hi)
    }

    /// Signed volume of the faces in `range` (positive for outward-facing closed parts), m^3.
    pub fn signed_volume_of(&self, range: Range<usize>) -> f64 {
        self.faces[range]
            .iter()
            .map(|f| {
                let p = |i: u32| self.vertices[i as usize];
                p(f[0]).dot(&p(f[1]).cross(&p(f[2]))) / 6.0
            })
            .sum()
    }

    /// Checks that every part is closed and consistently oriented (each directed edge once, with its
    /// reverse once) and has positive volume; the error names the first problem found.
    pub fn check_closed(&self) -> Result<(), String> {
        if let Some(i) = self
            .faces
            .iter()
            .flatten()
            .find(|&&i| i as usize >= self.vertices.len())
        {
            return Err(format!(
                "face refers to vertex {i} but there are {} vertices",
                self.vertices.len()
            ));
        }
        if self.components.is_empty() && !self.faces.is_empty() {
            return Err("mesh has faces but no parts".into());
        }
        for (ci, c) in self.components.iter().enumerate() {
            if c.end > self.faces.len() || c.start >= c.end {
                return Err(format!(
                    "part {ci} has an empty or out-of-range face range {c:?}"
                ));
            }
            let mut directed: HashMap<(u32, u32), usize> = HashMap::new();
            for f in &self.faces[c.clone()] {
                for k in 0..3 {
                    *directed.entry((f[k], f[(k + 1) % 3])).or_default() += 1;
                }
            }
            for (&(a, b), &n) in &directed {
                if n != 1 {
                    return Err(format!(
                        "part {ci}: edge {a}-{b} is used {n} times in one direction (inconsistent orientation)"
                    ));
                }
                if !directed.contains_key(&(b, a)) {
                    return Err(format!(
                        "part {ci}: edge {a}-{b} has no twin (the surface has a hole)"
                    ));
                }
            }
            if self.signed_volume_of(c.clone()) <= 0.0 {
                return Err(format!(
                    "part {ci} has non-positive volume (faces point inward)"
                ));
            }
        }
        Ok(())
    }

    /// The mesh as Wavefront OBJ text, one `o part_N` group per part.
    pub fn to_obj(&self) -> String {
        let mut s = String::with_capacity(self.vertices.len() * 40 + self.faces.len() * 24);
        s.push_str("# sight mesh, metres\n");
        for v in &self.vertices {
            let _ = writeln!(s, "v {:.6} {:.6} {:.6}", v.x, v.y, v.z);
        }
        for (ci, c) in self.components.iter().enumerate() {
            let _ = writeln!(s, "o part_{ci}");
            for f in &self.faces[c.clone()] {
                let _ = writeln!(s, "f {} {} {}", f[0] + 1, f[1] + 1, f[2] + 1);
            }
        }
        s
    }

    /// Writes the mesh as OBJ, atomically.
    pub fn write_obj(&self, path: &Path) -> std::io::Result<()> {
        crate::util::write_atomic(path, self.to_obj().as_bytes())
    }

    /// Reads an OBJ file (each `o`/`g` group a part; polygons are fan-triangulated) and validates
    /// it: indices in range, coordinates finite.
    pub fn read_obj(path: &Path) -> Result<Mesh, String> {
        let what = format!("mesh {}", path.display());
        let opts = tobj::LoadOptions {
            triangulate: true,
            single_index: false,
            ignore_points: true,
            ignore_lines: true,
        };
        let (models, _) = tobj::load_obj(path, &opts)
            .map_err(|e| format!("{what}: not a readable OBJ file: {e}"))?;
        if models.is_empty() {
            return Err(format!("{what}: no geometry"));
        }
        // tobj re-bases each group's vertex list; merge them back into one list.
        let mut mesh = Mesh::default();
        for m in &models {
            let p = &m.mesh.positions;
            if p.len() % 3 != 0 || p.iter().any(|x| !x.is_finite()) {
                return Err(format!(
                    "{what}: group '{}' has malformed or non-finite vertex coordinates",
                    m.name
                ));
            }
            let part = Mesh {
                vertices: p
                    .chunks_exact(3)
                    .map(|c| Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64))
                    .collect(),
                faces: m
                    .mesh
                    .indices
                    .chunks_exact(3)
                    .map(|c| [c[0], c[1], c[2]])
                    .collect(),
                components: std::iter::once(0..m.mesh.indices.len() / 3).collect(),
            };
            if let Some(i) = part
                .faces
                .iter()
                .flatten()
                .find(|&&i| i as usize >= part.vertices.len())
            {
                return Err(format!(
                    "{what}: group '{}' refers to vertex {} of {}",
                    m.name,
                    i + 1,
                    part.vertices.len()
                ));
            }
            if !part.faces.is_empty() {
                mesh.append(&part);
            }
        }
        if mesh.faces.is_empty() {
            return Err(format!("{what}: no faces"));
        }
        Ok(mesh)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::tube::{lathe, slab};

    #[test]
    fn primitives_are_closed_and_obj_roundtrips() {
        let cup = lathe(
            &[(0.03, 0.0), (0.035, 0.05), (0.04, 0.1)],
            16,
            (0.01, 0.005),
        );
        let plate = slab(
            Vector3::zeros(),
            Vector3::new(0.2, 0.0, 0.0),
            0.05,
            0.01,
            Vector3::z(),
            4,
        );
        let both = Mesh::merged(&[cup.clone(), plate]);
        both.check_closed().unwrap();
        assert_eq!(both.components.len(), 2);
        let v = both.signed_volume_of(0..cup.faces.len());
        let cylinder = std::f64::consts::PI * 0.035f64.powi(2) * 0.1;
        assert!(
            (v - cylinder).abs() / cylinder < 0.25,
            "lathe volume {v} vs cylinder {cylinder}"
        );
        let p = std::env::temp_dir().join(format!("sight-mesh-{}.obj", std::process::id()));
        both.write_obj(&p).unwrap();
        let back = Mesh::read_obj(&p).unwrap();
        assert_eq!(back.faces.len(), both.faces.len());
        assert_eq!(back.components.len(), 2);
        back.check_closed().unwrap();
        // tobj re-indexes vertices per group, so compare geometry rather than order.
        let vol = |m: &Mesh| m.signed_volume_of(0..m.faces.len());
        assert!(
            (vol(&back) - vol(&both)).abs() < 1e-4 * vol(&both),
            "OBJ keeps micrometres"
        );
        assert!(
            (back.bounds().0 - both.bounds().0).norm() < 1e-6
                && (back.bounds().1 - both.bounds().1).norm() < 1e-6
        );
        // A broken file names itself and the problem.
        std::fs::write(&p, "v 0 0 0\nv 1 0 0\nf 1 2 9\n").unwrap();
        let e = Mesh::read_obj(&p).unwrap_err();
        assert!(e.contains(p.to_str().unwrap()), "{e}");
        let mut holed = both.clone();
        holed.faces.remove(3);
        holed.components[0].end -= 1;
        for c in holed.components.iter_mut().skip(1) {
            *c = c.start - 1..c.end - 1;
        }
        assert!(holed.check_closed().unwrap_err().contains("hole"));
        std::fs::remove_file(&p).unwrap();
    }
}
