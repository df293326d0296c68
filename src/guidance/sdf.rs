//! A signed-distance grid per object part: the fast path of the penetration guidance.
//!
//! Built once per mesh (in the part's frame) from exact parry queries: at every grid point the
//! signed distance to the surface (negative inside) and the nearest mesh vertex. Lookups are
//! trilinear for the distance and nearest-grid-point for the vertex, so inside/outside agrees with
//! the exact test except within about one cell of the surface.

use crate::geometry::inside::Solid;
use crate::geometry::mesh::Mesh;
use anyhow::{Result, anyhow};
use kiddo::{KdTree, SquaredEuclidean};
use nalgebra::Vector3;
use std::sync::OnceLock;

type V3 = Vector3<f64>;

/// The grid.
#[derive(Clone, Debug)]
pub struct SdfGrid {
    /// Position of grid point (0, 0, 0), metres.
    pub origin: V3,
    /// Cell side, metres.
    pub cell: f64,
    /// Grid points along x, y, z.
    pub dims: [usize; 3],
    /// Signed distance per grid point (x fastest), metres; negative inside.
    pub distance: Vec<f32>,
    /// Nearest mesh vertex per grid point.
    pub nearest: Vec<u32>,
    /// The mesh vertices, metres.
    pub vertices: Vec<V3>,
    /// The box outside which no point can test inside, computed on first use (see
    /// [`SdfGrid::may_contain`]).
    pub inside_box: OnceLock<[[f32; 3]; 2]>,
}

impl SdfGrid {
    /// Builds the grid of `mesh` with cells of `cell` metres and `margin` metres around it.
    pub fn build(mesh: &Mesh, cell: f64, margin: f64) -> Result<SdfGrid> {
        if !(cell > 0.0 && cell.is_finite()) {
            return Err(anyhow!("grid cell {cell} must be positive"));
        }
        let solid = Solid::new(mesh).map_err(|e| anyhow!("mesh: {e}"))?;
        let mut tree: KdTree<f64, 3> = KdTree::new();
        for (k, v) in mesh.vertices.iter().enumerate() {
            tree.add(&[v.x, v.y, v.z], k as u64);
        }
        let (lo, hi) = mesh.bounds();
        let origin = lo - V3::repeat(margin);
        let size = hi - lo + V3::repeat(2.0 * margin);
        let dims = [0, 1, 2].map(|k| (size[k] / cell).ceil() as usize + 1);
        let n = dims[0] * dims[1] * dims[2];
        if n > 20_000_000 {
            return Err(anyhow!(
                "grid of {dims:?} points is too large; use larger cells"
            ));
        }
        let mut distance = Vec::with_capacity(n);
        let mut nearest = Vec::with_capacity(n);
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let p = origin + V3::new(i as f64, j as f64, k as f64) * cell;
                    distance.push(solid.signed_distance(&p) as f32);
                    nearest
                        .push(tree.nearest_one::<SquaredEuclidean>(&[p.x, p.y, p.z]).item as u32);
                }
            }
        }
        Ok(SdfGrid {
            origin,
            cell,
            dims,
            distance,
            nearest,
            vertices: mesh.vertices.clone(),
            inside_box: OnceLock::new(),
        })
    }

    fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.dims[1] + j) * self.dims[0] + i
    }

    /// Trilinear signed distance at `p`, metres; points outside the grid count as outside (the
    /// distance to the grid box plus the margin's value is not tracked: a positive constant).
    pub fn signed_distance(&self, p: &V3) -> f64 {
        let g = (p - self.origin) / self.cell;
        if (0..3).any(|a| g[a] < 0.0 || g[a] > (self.dims[a] - 1) as f64) {
            return self.cell * 4.0;
        }
        let b = [0, 1, 2].map(|a| (g[a].floor() as usize).min(self.dims[a] - 2));
        let f = [0, 1, 2].map(|a| g[a] - b[a] as f64);
        let mut acc = 0.0;
        for dz in 0..2 {
            for dy in 0..2 {
                for dx in 0..2 {
                    let w = (if dx == 1 { f[0] } else { 1.0 - f[0] })
                        * (if dy == 1 { f[1] } else { 1.0 - f[1] })
                        * (if dz == 1 { f[2] } else { 1.0 - f[2] });
                    acc += w * self.distance[self.index(b[0] + dx, b[1] + dy, b[2] + dz)] as f64;
                }
            }
        }
        acc
    }

    /// The box (part frame, metres: min and max corners) outside which no point tests inside
    /// ([`SdfGrid::signed_distance`] < 0): the cells that have a grid point with negative distance
    /// as a corner, with 0.1 mm to spare for rounding; empty (min > max) when no grid point is
    /// inside. Computed on first use. A cull before the trilinear lookup, exact by construction.
    pub fn inside_box(&self) -> [[f32; 3]; 2] {
        *self.inside_box.get_or_init(|| {
            let mut lo = [usize::MAX; 3];
            let mut hi = [0usize; 3];
            let mut any = false;
            for (i, d) in self.distance.iter().enumerate() {
                if *d < 0.0 {
                    any = true;
                    let ijk = [
                        i % self.dims[0],
                        (i / self.dims[0]) % self.dims[1],
                        i / (self.dims[0] * self.dims[1]),
                    ];
                    for a in 0..3 {
                        lo[a] = lo[a].min(ijk[a]);
                        hi[a] = hi[a].max(ijk[a]);
                    }
                }
            }
            if !any {
                return [[f32::INFINITY; 3], [f32::NEG_INFINITY; 3]];
            }
            let at = |a: usize, g: f64, pad: f64| (self.origin[a] + g * self.cell + pad) as f32;
            [
                [0, 1, 2].map(|a| at(a, lo[a] as f64 - 1.0, -1e-4)),
                [0, 1, 2].map(|a| at(a, hi[a] as f64 + 1.0, 1e-4)),
            ]
        })
    }

    /// False when `p` certainly tests outside: it lies outside [`SdfGrid::inside_box`].
    pub fn may_contain(&self, p: &[f32; 3]) -> bool {
        let [lo, hi] = self.inside_box();
        (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a])
    }

    /// The mesh vertex nearest to the grid point nearest to `p` (None outside the grid).
    pub fn nearest_vertex(&self, p: &V3) -> Option<V3> {
        let g = (p - self.origin) / self.cell;
        let idx = [0, 1, 2].map(|a| g[a].round());
        if (0..3).any(|a| idx[a] < 0.0 || idx[a] > (self.dims[a] - 1) as f64) {
            return None;
        }
        let i = self.index(idx[0] as usize, idx[1] as usize, idx[2] as usize);
        Some(self.vertices[self.nearest[i] as usize])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::tube::lathe;
    use rand::{Rng, SeedableRng};

    #[test]
    fn grid_and_exact_test_agree_away_from_the_surface() {
        let mesh = lathe(
            &[(0.04, 0.0), (0.05, 0.05), (0.03, 0.12)],
            24,
            (0.01, 0.005),
        );
        let cell = 0.004;
        let grid = SdfGrid::build(&mesh, cell, 0.01).unwrap();
        let solid = Solid::new(&mesh).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (mut checked, mut inside, mut culled) = (0, 0, 0);
        for _ in 0..4000 {
            let p = V3::new(
                rng.random_range(-0.07..0.07),
                rng.random_range(-0.07..0.07),
                rng.random_range(-0.02..0.15),
            );
            let exact_in = solid.contains(&p);
            // The cull never drops a point the grid calls inside.
            let pf = [p.x as f32, p.y as f32, p.z as f32];
            culled += !grid.may_contain(&pf) as usize;
            assert!(
                grid.may_contain(&pf) || grid.signed_distance(&pf.map(|v| v as f64).into()) >= 0.0,
                "the cull drops {p:?}, which is inside"
            );
            let d = solid.signed_distance(&p).abs();
            if d < cell * 3f64.sqrt() {
                continue; // within about one cell of the surface
            }
            checked += 1;
            inside += exact_in as usize;
            assert_eq!(
                grid.signed_distance(&p) < 0.0,
                exact_in,
                "disagreement at {p:?} ({d} m from the surface)"
            );
        }
        assert!(
            checked > 2000 && inside > 200 && culled > 500,
            "{checked} checked, {inside} inside, {culled} culled"
        );
        // The nearest vertex is a mesh vertex close to the true nearest one.
        let p = V3::new(0.0, 0.0, 0.06);
        let q = grid.nearest_vertex(&p).unwrap();
        let best = mesh
            .vertices
            .iter()
            .map(|v| (v - p).norm())
            .fold(f64::INFINITY, f64::min);
        assert!(
            (q - p).norm() <= best + cell,
            "{} vs {best}",
            (q - p).norm()
        );
    }
}
