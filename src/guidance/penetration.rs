//! The paper's penetration loss and the guidance that lowers it while sampling:
//!
//! `L_pen = sum_frames sum_{v in hand vertices inside the object} min_{p in object vertices} |v - p|^2`
//!
//! The gradient flows from the hand vertices through the hand model (built-in or MANO) and the
//! decoding of the sample (6D rotations, the object pose relative to the wrist) back to the
//! model's prediction x0_hat. Inside tests and nearest vertices come from each part's
//! [`SdfGrid`](super::sdf::SdfGrid) and are constants of the step (as the paper's min is).

use super::sdf::SdfGrid;
use crate::diffusion::sampler::Guidance;
use crate::geometry::inside::Solid;
use crate::geometry::mesh::Mesh;
use crate::hand::HandModel;
use crate::motion::BETAS;
use crate::motion::normalize::NormStats;
use crate::motion::pack::{Layout, SLOT};
use candle_core::{DType, Result, Tensor};
use kiddo::{KdTree, SquaredEuclidean};
use nalgebra::Vector3;

/// Answers, for a point in a part's frame, whether it is inside the part and which mesh vertex is
/// nearest: from the signed-distance grid (fast, the default) or exactly ([`ExactPart`]).
pub trait Inside {
    /// The nearest mesh vertex of a point inside the part; None outside.
    fn inside_nearest(&self, p: &Vector3<f64>) -> Option<Vector3<f64>>;
    /// A box (min and max corners, part frame) outside which no point tests inside: a cheap cull
    /// before [`Self::inside_nearest`]. Unbounded unless known.
    fn inside_box(&self) -> [[f32; 3]; 2] {
        [[f32::NEG_INFINITY; 3], [f32::INFINITY; 3]]
    }
}

impl Inside for SdfGrid {
    fn inside_nearest(&self, p: &Vector3<f64>) -> Option<Vector3<f64>> {
        if self.signed_distance(p) < 0.0 {
            self.nearest_vertex(p)
        } else {
            None
        }
    }
    fn inside_box(&self) -> [[f32; 3]; 2] {
        SdfGrid::inside_box(self)
    }
}

/// The exact path: parry3d's inside test and a k-d tree over the mesh vertices (the evaluation's
/// geometry), for checking the grid or guiding without its one-cell approximation.
pub struct ExactPart {
    solid: Solid,
    tree: KdTree<f64, 3>,
    vertices: Vec<Vector3<f64>>,
}

impl ExactPart {
    /// Builds the exact queries of a closed part mesh.
    pub fn new(mesh: &Mesh) -> std::result::Result<ExactPart, String> {
        let solid = Solid::new(mesh)?;
        let mut tree: KdTree<f64, 3> = KdTree::new();
        for (i, v) in mesh.vertices.iter().enumerate() {
            tree.add(&[v.x, v.y, v.z], i as u64);
        }
        Ok(ExactPart {
            solid,
            tree,
            vertices: mesh.vertices.clone(),
        })
    }
}

impl Inside for ExactPart {
    fn inside_nearest(&self, p: &Vector3<f64>) -> Option<Vector3<f64>> {
        if !self.solid.contains(p) {
            return None;
        }
        let n = self.tree.nearest_one::<SquaredEuclidean>(&[p.x, p.y, p.z]);
        Some(self.vertices[n.item as usize])
    }
}

/// `L_pen` of points `(N, 3)` given in a part's frame, and the inside mask and nearest vertices it
/// used: points whose grid distance is negative contribute their squared distance to the nearest
/// mesh vertex. Differentiable in `points`.
pub fn penetration_loss(points: &Tensor, grid: &dyn Inside) -> Result<(Tensor, usize)> {
    let n = points.dim(0)?;
    let p: Vec<f32> = points.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let hits = inside_points(&p, grid);
    let mut mask = vec![0f32; n];
    let mut near = vec![0f32; n * 3];
    for (i, q) in &hits {
        mask[*i] = 1.0;
        near[i * 3..i * 3 + 3].copy_from_slice(q);
    }
    let dev = points.device();
    let mask = Tensor::from_vec(mask, (n, 1), dev)?.to_dtype(points.dtype())?;
    let near = Tensor::from_vec(near, (n, 3), dev)?.to_dtype(points.dtype())?;
    Ok((
        (points - near)?.sqr()?.broadcast_mul(&mask)?.sum_all()?,
        hits.len(),
    ))
}

/// The points (flat x, y, z values) inside the part, with their nearest mesh vertices.
fn inside_points(p: &[f32], part: &dyn Inside) -> Vec<(usize, [f32; 3])> {
    let mut out = Vec::new();
    for (i, c) in p.chunks_exact(3).enumerate() {
        if let Some(q) = part.inside_nearest(&Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64)) {
            out.push((i, [q.x as f32, q.y as f32, q.z as f32]));
        }
    }
    out
}

/// A sample decoded for the hand models: per guided hand its local joint rotations `(N, 16, 3, 3)`
/// and wrist positions `(N, 3)` and, per object part, its rotation `(N, 3, 3)` and position `(N, 3)`
/// in the wrist frame.
struct Decoded {
    hands: Vec<(Tensor, Tensor)>,
    parts: Vec<(Tensor, Tensor)>,
}

/// Penetration guidance for samples of a model with the given layout and statistics.
pub struct PenetrationGuidance {
    /// Standardisation of the motion features.
    pub stats: NormStats,
    /// Slot layout.
    pub layout: Layout,
    /// The models (f32) of the generated hands that are guided, each posed from its own slots: the
    /// right hand, and the left one too for two-hand samples.
    pub hands: Vec<HandModel>,
    /// Shape coefficients of the generated hands.
    pub betas: [f64; BETAS],
    /// One grid per object part (base, moving part), in part frames.
    pub grids: Vec<SdfGrid>,
    /// Exact queries per part; when not empty they replace the grids (slower).
    pub exact: Vec<ExactPart>,
    /// Guidance scale (the paper: 7).
    pub scale: f64,
    /// Fraction of the denoising steps before guidance starts (the paper: 100 of 1000).
    pub start: f64,
}

impl PenetrationGuidance {
    /// Guidance for samples of `model`, over `hands` (f32; the right one, and the left one for
    /// two-hand samples) posed by the model's shape coefficients.
    pub fn for_model(
        model: &crate::model::SightModel,
        hands: Vec<HandModel>,
        grids: Vec<SdfGrid>,
        exact: Vec<ExactPart>,
        scale: f64,
        start: f64,
    ) -> Self {
        PenetrationGuidance {
            stats: model.stats.clone(),
            layout: model.cfg.layout.clone(),
            hands,
            betas: model.cfg.betas,
            grids,
            exact,
            scale,
            start,
        }
    }

    /// The inside queries per part: the exact ones when given, else the grids.
    pub(super) fn parts(&self) -> Vec<&dyn Inside> {
        match self.exact.is_empty() {
            true => self.grids.iter().map(|g| g as &dyn Inside).collect(),
            false => self.exact.iter().map(|e| e as &dyn Inside).collect(),
        }
    }

    /// Decodes standardised rows `(N, feats)` (one per sample and frame).
    fn decode(&self, rows: &Tensor) -> Result<Decoded> {
        let n = rows.dim(0)?;
        let raw = self
            .stats
            .invert_tensor(rows)?
            .reshape((n, self.layout.joints(), SLOT))?;
        let hands = self
            .hands
            .iter()
            .map(|h| self.layout.hand_rows(&raw, h.side))
            .collect::<Result<Vec<_>>>()?;
        let parts = self.layout.part_poses(&raw, self.parts().len())?;
        Ok(Decoded { hands, parts })
    }

    /// Hand `h`'s model inputs for decoded rows: shape coefficients and the translation that puts
    /// the wrist joint at the decoded wrist position.
    fn hand_inputs(&self, d: &Decoded, h: usize) -> Result<(Tensor, Tensor)> {
        let (rot, wrist) = &d.hands[h];
        let n = rot.dim(0)?;
        let betas = Tensor::from_vec(
            self.betas.map(|b| b as f32).to_vec(),
            (1, BETAS),
            rot.device(),
        )?;
        let trans = self.hands[h].wrist_translation(&betas, wrist)?;
        Ok((betas.repeat((n, 1))?, trans))
    }

    /// `L_pen` summed over samples and frames of standardised motions `x` `(K, F, feats)`, with the
    /// number of penetrating hand vertices. Differentiable in `x`.
    pub fn loss(&self, x: &Tensor) -> Result<(Tensor, usize)> {
        let (k, f, feats) = x.dims3()?;
        let d = self.decode(&x.reshape((k * f, feats))?)?;
        let mut total = Tensor::zeros((), x.dtype(), x.device())?;
        let mut inside = 0;
        for (h, model) in self.hands.iter().enumerate() {
            let (betas, trans) = self.hand_inputs(&d, h)?;
            let verts = model.forward(&d.hands[h].0, &betas, &trans)?.vertices; // (KF, V, 3)
            for ((r_o, t_o), grid) in d.parts.iter().zip(self.parts()) {
                // Hand vertices in the part's frame: (v - t) R (row vectors).
                let local = verts.broadcast_sub(&t_o.unsqueeze(1)?)?.matmul(r_o)?;
                let (l, n) = penetration_loss(&local.reshape(((), 3))?, grid)?;
                total = (total + l)?;
                inside += n;
            }
        }
        Ok((total, inside))
    }

    /// The gradient of [`PenetrationGuidance::loss`] w.r.t. `x`: the analytic one
    /// ([`Self::analytic_gradient`]); None when nothing penetrates.
    pub fn loss_gradient(&self, x: &Tensor) -> Result<Option<Tensor>> {
        self.analytic_gradient(&x.detach())
    }
}

impl PenetrationGuidance {
    /// Whether step `step` of `total` is past the guidance start (earlier steps are not guided).
    pub fn active(&self, step: usize, total: usize) -> bool {
        step as f64 >= self.start * total as f64
    }
}

impl Guidance for PenetrationGuidance {
    fn gradient(
        &self,
        x0_hat: &Tensor,
        step: usize,
        total: usize,
        _t: usize,
    ) -> Result<Option<Tensor>> {
        if !self.active(step, total) || self.parts().is_empty() {
            return Ok(None);
        }
        self.loss_gradient(x0_hat)?
            .map(|g| g * self.scale)
            .transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::tube::slab;
    use crate::motion::pack::Layout;
    use crate::motion::{HAND_JOINTS, Side};
    use candle_core::{Device, Var};

    fn cube() -> crate::geometry::mesh::Mesh {
        // 10 cm cube centred at the origin (its ends along x are rounded caps).
        slab(
            Vector3::new(-0.05, 0.0, 0.0),
            Vector3::new(0.05, 0.0, 0.0),
            0.05,
            0.05,
            Vector3::z(),
            4,
        )
    }

    #[test]
    fn loss_and_gradient_of_a_point_inside_a_cube() {
        let mesh = cube();
        let grid = SdfGrid::build(&mesh, 0.002, 0.01).unwrap();
        // A grid point 1 cm below the top face, and one outside.
        let p_in = grid.origin + Vector3::new(30.0, 30.0, 35.0) * grid.cell;
        assert!(grid.signed_distance(&p_in) < 0.0);
        let p_out = Vector3::new(0.0, 0.0, 0.2);
        let pts = Var::from_tensor(
            &Tensor::new(
                &[
                    [p_in.x as f32, p_in.y as f32, p_in.z as f32],
                    [p_out.x as f32, p_out.y as f32, p_out.z as f32],
                ],
                &Device::Cpu,
            )
            .unwrap(),
        )
        .unwrap();
        let (l, inside) = penetration_loss(pts.as_tensor(), &grid).unwrap();
        assert_eq!(inside, 1);
        let q = grid.nearest_vertex(&p_in).unwrap();
        let expect = (p_in - q).norm_squared();
        assert!(
            (l.to_scalar::<f32>().unwrap() as f64 - expect).abs() < 1e-7,
            "L = |v - nearest vertex|^2"
        );
        let best = mesh
            .vertices
            .iter()
            .map(|v| (v - p_in).norm())
            .fold(f64::INFINITY, f64::min);
        assert!(
            (p_in - q).norm() <= best + 1e-12,
            "the grid point's nearest vertex is the true nearest"
        );
        let g: Vec<Vec<f32>> = l
            .backward()
            .unwrap()
            .get(pts.as_tensor())
            .unwrap()
            .to_vec2()
            .unwrap();
        for k in 0..3 {
            assert!(
                (g[0][k] as f64 - 2.0 * (p_in[k] - q[k])).abs() < 1e-5,
                "dL/dv = 2 (v - p)"
            );
            assert_eq!(g[1][k], 0.0, "outside points do not pull");
        }
    }

    #[test]
    fn guidance_steps_push_a_penetrating_hand_out() {
        let layout = Layout::full();
        let feats = layout.features();
        let stats = NormStats {
            mean: vec![0.0; feats],
            std: vec![1.0; feats],
            spread: Vec::new(),
        };
        let hand = crate::hand::builtin::builtin(Side::Right)
            .to(DType::F32, &Device::Cpu)
            .unwrap();
        let g = PenetrationGuidance {
            stats,
            layout: layout.clone(),
            hands: vec![hand],
            betas: [0.0; BETAS],
            grids: vec![SdfGrid::build(&cube(), 0.004, 0.02).unwrap()],
            exact: vec![],
            scale: 1.0,
            start: 0.0,
        };
        // Two frames: every rotation the identity, wrist at the origin; the cube 6 cm along the
        // palm direction (+y) and 5 cm toward the fingers, so the palm sinks about 1.5 cm into it.
        let mut x = vec![0f32; 2 * feats];
        for f in 0..2 {
            for s in 0..layout.joints() {
                let o = f * feats + s * SLOT;
                x[o] = 1.0;
                x[o + 4] = 1.0;
            }
            let o = f * feats + layout.part_slot(0).unwrap() * SLOT;
            x[o + 6] = 0.05;
            x[o + 7] = 0.063;
        }
        let mut x = Tensor::from_vec(x, (1, 2, feats), &Device::Cpu).unwrap();
        let x0 = x.clone();
        // The fast gradient (penetrating rows and vertices only) is the full autograd gradient.
        let v = Var::from_tensor(&x).unwrap();
        let full = g
            .loss(v.as_tensor())
            .unwrap()
            .0
            .backward()
            .unwrap()
            .get(v.as_tensor())
            .unwrap()
            .clone();
        let fast = g.loss_gradient(&x).unwrap().unwrap();
        let diff = (&full - &fast)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let size = full
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            size > 0.0 && diff <= 1e-5 * size.max(1.0),
            "fast gradient differs by {diff} (max {size})"
        );
        let (l0, n0) = g.loss(&x).unwrap();
        assert!(n0 > 20, "the hand starts inside the cube ({n0} vertices)");
        for _ in 0..150 {
            if let Some(grad) = g.gradient(&x, 1, 1, 0).unwrap() {
                x = (x - (grad * 0.002).unwrap()).unwrap();
            }
        }
        let (l1, n1) = g.loss(&x).unwrap();
        let (a, b) = (
            l0.to_scalar::<f32>().unwrap(),
            l1.to_scalar::<f32>().unwrap(),
        );
        eprintln!("L_pen {a} -> {b}, inside {n0} -> {n1}");
        assert!(n1 * 5 < n0, "{n0} -> {n1} vertices inside");
        assert!(b < a * 0.1, "L_pen {a} -> {b}");
        // The exact path finds about the same penetration as the grid (they differ within a cell).
        let (_, n_grid) = g.loss(&x0).unwrap();
        let exact = PenetrationGuidance {
            exact: vec![ExactPart::new(&cube()).unwrap()],
            grids: vec![],
            ..g
        };
        let (_, n_exact) = exact.loss(&x0).unwrap();
        assert!(
            n_exact > 20 && (n_exact as f64 - n_grid as f64).abs() <= 0.2 * n_grid as f64,
            "exact {n_exact} vs grid {n_grid}"
        );
        assert!(exact.loss_gradient(&x0).unwrap().is_some());
        // Before the start fraction, no gradient.
        let late = PenetrationGuidance {
            start: 0.5,
            ..exact
        };
        assert!(late.gradient(&x, 0, 10, 0).unwrap().is_none());
    }

    #[test]
    fn guidance_reaches_the_left_hand_of_a_two_hand_sample() {
        let layout = Layout::full();
        let feats = layout.features();
        let stats = NormStats {
            mean: vec![0.0; feats],
            std: vec![1.0; feats],
            spread: Vec::new(),
        };
        let f32 = |s| {
            crate::hand::builtin::builtin(s)
                .to(DType::F32, &Device::Cpu)
                .unwrap()
        };
        let both = PenetrationGuidance {
            stats,
            layout: layout.clone(),
            hands: vec![f32(Side::Right), f32(Side::Left)],
            betas: [0.0; BETAS],
            grids: vec![SdfGrid::build(&cube(), 0.004, 0.02).unwrap()],
            exact: vec![],
            scale: 1.0,
            start: 0.0,
        };
        // The cube half a metre from the right wrist, so the right hand is far outside it; the left
        // wrist where the palm sinks about 1.5 cm into it.
        let mut x = vec![0f32; feats];
        for s in 0..layout.joints() {
            x[s * SLOT] = 1.0;
            x[s * SLOT + 4] = 1.0;
        }
        let part = layout.part_slot(0).unwrap() * SLOT;
        x[part + 6..part + 9].copy_from_slice(&[0.5, 0.5, 0.5]);
        let left = layout.hand_slot(Side::Left).unwrap() * SLOT;
        x[left + 6..left + 9].copy_from_slice(&[0.45, 0.437, 0.5]);
        let x = Tensor::from_vec(x, (1, 1, feats), &Device::Cpu).unwrap();
        let (_, inside) = both.loss(&x).unwrap();
        assert!(
            inside > 20,
            "the left hand starts inside ({inside} vertices)"
        );
        let g: Vec<f32> = both
            .loss_gradient(&x)
            .unwrap()
            .expect("a gradient")
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let norm = |r: std::ops::Range<usize>| g[r].iter().map(|v| v.abs()).sum::<f32>();
        let right = layout.hand_slot(Side::Right).unwrap() * SLOT;
        assert!(
            norm(left..left + HAND_JOINTS * SLOT) > 1e-3,
            "the gradient reaches the left hand's values"
        );
        assert_eq!(
            norm(right + SLOT..right + HAND_JOINTS * SLOT),
            0.0,
            "the right hand's fingers, far outside, get none"
        );
        // Guiding the right hand only (one-hand samples) leaves this penetration alone.
        let right_only = PenetrationGuidance {
            hands: vec![f32(Side::Right)],
            ..both
        };
        assert!(right_only.loss_gradient(&x).unwrap().is_none());
    }
}
