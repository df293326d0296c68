//! The analytic gradient of the penetration loss, back-propagated by hand in f32: from each
//! penetrating vertex's `2 (v - p)` through the part's frame, the linear blend skinning and the
//! kinematic chain ([`FastHand::backward`]), the 6D rotations' Gram-Schmidt and the object pose
//! relative to the wrist, to the standardised rows. One pass over the rows poses the hand, looks
//! the vertices up in the grids (after an exact bounding-box cull) and differentiates the rows
//! that penetrate; no autograd graph. The same gradient as autograd through
//! [`PenetrationGuidance::loss`] (tests below).

use super::fast::{
    FastHand, Hit, M3, PartFrame, V3, add_outer, apply, apply_t, mul, mul_nt, mul_tn, sub,
};
use super::penetration::PenetrationGuidance;
use crate::motion::pack::SLOT;
use crate::motion::{BETAS, HAND_JOINTS, Side};
use candle_core::{DType, Result, Tensor};
use nalgebra::Vector3;

/// Below this norm a 6D vector is degenerate (as in `motion::rotation`).
const DEGENERATE: f32 = 1e-8;

fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn scale(a: V3, s: f32) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn v3(s: &[f32]) -> V3 {
    [s[0], s[1], s[2]]
}

/// The Gram-Schmidt of a 6D rotation, kept for its backward pass.
#[derive(Clone, Copy)]
struct Rot6d {
    b1: V3,
    b2: V3,
    /// |a1|, or None when degenerate (b1 is then the x axis).
    n1: Option<f32>,
    /// The vector orthogonalised into b2 (a2, or the fallback axis when a2 is parallel to b1),
    /// its norm after the projection, and whether it is a2.
    u_src: V3,
    n2: f32,
    from_a2: bool,
}

impl Rot6d {
    /// The rotation (rows b1, b2, b1 x b2) of 6D values `a`, as `rot6d_to_matrix` computes it.
    fn new(a: &[f32]) -> Rot6d {
        let (a1, a2) = (v3(&a[0..3]), v3(&a[3..6]));
        let n1 = dot(a1, a1).sqrt();
        let (b1, n1) = if n1 >= DEGENERATE {
            ([a1[0] / n1, a1[1] / n1, a1[2] / n1], Some(n1))
        } else {
            ([1.0, 0.0, 0.0], None)
        };
        let proj = |a: V3| sub(a, scale(b1, dot(b1, a)));
        let u = proj(a2);
        let n2 = dot(u, u).sqrt();
        if n2 >= DEGENERATE {
            let b2 = [u[0] / n2, u[1] / n2, u[2] / n2];
            return Rot6d {
                b1,
                b2,
                n1,
                u_src: a2,
                n2,
                from_a2: true,
            };
        }
        let helper = if b1[1].abs() < 0.9 {
            [0.0, 1.0, 0.0]
        } else {
            [0.0, 0.0, 1.0]
        };
        let h = proj(helper);
        let n2 = dot(h, h).sqrt();
        Rot6d {
            b1,
            b2: [h[0] / n2, h[1] / n2, h[2] / n2],
            n1,
            u_src: helper,
            n2,
            from_a2: false,
        }
    }

    fn matrix(&self) -> M3 {
        let b3 = cross(self.b1, self.b2);
        let (b1, b2) = (self.b1, self.b2);
        [
            b1[0], b1[1], b1[2], b2[0], b2[1], b2[2], b3[0], b3[1], b3[2],
        ]
    }

    /// Adds the gradient w.r.t. the 6 values given the gradient `g` w.r.t. the matrix.
    fn backward(&self, g: &M3, out: &mut [f32]) {
        let (b1, b2) = (self.b1, self.b2);
        let (g1, g2, g3) = (v3(&g[0..3]), v3(&g[3..6]), v3(&g[6..9]));
        // b3 = b1 x b2
        let gb1 = add(g1, cross(b2, g3));
        let gb2 = add(g2, cross(g3, b1));
        // b2 = u / |u|, u = s - b1 (b1 . s)
        let gu = scale(sub(gb2, scale(b2, dot(b2, gb2))), 1.0 / self.n2);
        let s = self.u_src;
        let gb1 = sub(gb1, add(scale(gu, dot(b1, s)), scale(s, dot(b1, gu))));
        if self.from_a2 {
            let ga2 = sub(gu, scale(b1, dot(b1, gu)));
            for c in 0..3 {
                out[3 + c] += ga2[c];
            }
        }
        // b1 = a1 / |a1|
        if let Some(n1) = self.n1 {
            let ga1 = scale(sub(gb1, scale(b1, dot(b1, gb1))), 1.0 / n1);
            for c in 0..3 {
                out[c] += ga1[c];
            }
        }
    }
}

/// One row's pose of one object part in the wrist frame, with what its backward pass needs.
struct PartPose {
    r_w: Rot6d,
    r_rel: Rot6d,
    t_rel: V3,
    /// R = R_w R_rel.
    r: M3,
    /// t = R_w t_rel + wrist.
    t: V3,
}

impl PenetrationGuidance {
    /// The gradient of [`PenetrationGuidance::loss`] w.r.t. standardised motions `x`
    /// `(K, F, feats)`, computed analytically (see the module docs); None when no hand vertex
    /// penetrates. The inside tests and nearest mesh vertices are constants of the step, as in
    /// the paper's min.
    pub fn analytic_gradient(&self, x: &Tensor) -> Result<Option<Tensor>> {
        let (k, f, feats) = x.dims3()?;
        if feats != self.layout.features() || self.stats.std.len() != feats {
            return Err(candle_core::Error::Msg(format!(
                "guidance: rows have {feats} features, the layout {} and the statistics {}",
                self.layout.features(),
                self.stats.std.len()
            )));
        }
        let n = k * f;
        let (mean, std) = (&self.stats.mean, &self.stats.std);
        let raw: Vec<f32> = x
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?
            .into_iter()
            .enumerate()
            .map(|(i, v)| v * std[i % feats] + mean[i % feats])
            .collect();
        let parts = self.parts();
        let slot_of = |side: Side| {
            self.layout.hand_slot(side).ok_or_else(|| {
                candle_core::Error::Msg(format!("layout has no {side} hand to guide"))
            })
        };
        let part_slots: Vec<usize> = (0..parts.len())
            .map_while(|p| self.layout.part_slot(p))
            .collect();
        let np = part_slots.len();
        let rs = slot_of(Side::Right)? * SLOT;
        // Object parts are stored relative to the right wrist (the reference hand).
        let mut poses = Vec::with_capacity(n * np);
        for row in 0..n {
            let r = &raw[row * feats..(row + 1) * feats];
            let r_w = Rot6d::new(&r[rs..rs + 6]);
            let wrist = v3(&r[rs + 6..rs + 9]);
            let mw = r_w.matrix();
            for s in &part_slots {
                let o = s * SLOT;
                let r_rel = Rot6d::new(&r[o..o + 6]);
                let t_rel = v3(&r[o + 6..o + 9]);
                poses.push(PartPose {
                    r: mul(&mw, &r_rel.matrix()),
                    t: add(apply(&mw, t_rel), wrist),
                    r_w,
                    r_rel,
                    t_rel,
                });
            }
        }
        let mut d_parts: Vec<(M3, V3)> = vec![([0.0; 9], [0.0; 3]); n * np];
        let mut graw = vec![0f32; n * feats];
        let mut any = false;
        let betas = Tensor::from_vec(
            self.betas.map(|b| b as f32).to_vec(),
            (1, BETAS),
            x.device(),
        )?;
        for model in &self.hands {
            let hs = slot_of(model.side)? * SLOT;
            let fh = FastHand::new(model, &betas)?;
            let nv = fh.num_vertices();
            let j0 = fh.wrist_rest();
            let mut sixd = Vec::with_capacity(n);
            let locals: Vec<[M3; HAND_JOINTS]> = (0..n)
                .map(|row| {
                    let r = &raw[row * feats + hs..row * feats + hs + HAND_JOINTS * SLOT];
                    let g: [Rot6d; HAND_JOINTS] =
                        std::array::from_fn(|j| Rot6d::new(&r[j * SLOT..j * SLOT + 6]));
                    let m = std::array::from_fn(|j| g[j].matrix());
                    sixd.push(g);
                    m
                })
                .collect();
            let blend = fh.blend(&locals)?;
            let mut hits: Vec<Hit> = Vec::new();
            for row in 0..n {
                let r = &raw[row * feats..(row + 1) * feats];
                let chain = fh.chain(&locals[row]);
                let t = sub(v3(&r[hs + 6..hs + 9]), j0);
                let b = blend.as_ref().map(|b| &b[row * nv * 3..(row + 1) * nv * 3]);
                hits.clear();
                let frames: Vec<PartFrame> = (0..np)
                    .map(|pi| PartFrame {
                        r: poses[row * np + pi].r,
                        t: poses[row * np + pi].t,
                        inside: parts[pi].inside_box(),
                    })
                    .collect();
                let d_row = &mut d_parts[row * np..(row + 1) * np];
                fh.visit(&chain, t, b, &frames, |vi, rest, _, near| {
                    let mut grad = [0f32; 3];
                    let mut hit = false;
                    for &(pi, q, local) in near {
                        let p = Vector3::new(local[0] as f64, local[1] as f64, local[2] as f64);
                        let Some(near) = parts[pi].inside_nearest(&p) else {
                            continue;
                        };
                        let near = [near.x as f32, near.y as f32, near.z as f32];
                        // L += |local - near|^2
                        let r = &frames[pi].r;
                        let gl = scale(sub(local, near), 2.0);
                        grad = add(grad, apply(r, gl));
                        let (dr, dt) = &mut d_row[pi];
                        add_outer(dr, 1.0, q, gl);
                        *dt = sub(*dt, apply(r, gl));
                        hit = true;
                    }
                    if hit {
                        hits.push(Hit {
                            vertex: vi,
                            grad,
                            rest,
                        });
                    }
                });
                if hits.is_empty() {
                    continue;
                }
                any = true;
                let (d_local, d_wrist) = fh.backward(&locals[row], &chain, &hits);
                let out = &mut graw[row * feats + hs..row * feats + hs + HAND_JOINTS * SLOT];
                for (j, g) in sixd[row].iter().enumerate() {
                    g.backward(&d_local[j], &mut out[j * SLOT..j * SLOT + 6]);
                }
                for c in 0..3 {
                    out[6 + c] += d_wrist[c];
                }
            }
        }
        if !any {
            return Ok(None);
        }
        // The parts' poses backwards: R = R_w R_rel, t = R_w t_rel + wrist.
        for row in 0..n {
            let out = &mut graw[row * feats..(row + 1) * feats];
            for (pi, s) in part_slots.iter().enumerate() {
                let (dr, dt) = &d_parts[row * np + pi];
                if dr.iter().chain(dt).all(|v| *v == 0.0) {
                    continue;
                }
                let pose = &poses[row * np + pi];
                let (mw, mrel) = (pose.r_w.matrix(), pose.r_rel.matrix());
                let mut d_w = mul_nt(dr, &mrel);
                add_outer(&mut d_w, 1.0, *dt, pose.t_rel);
                let d_rel = mul_tn(&mw, dr);
                let d_trel = apply_t(&mw, *dt);
                let o = s * SLOT;
                pose.r_rel.backward(&d_rel, &mut out[o..o + 6]);
                for c in 0..3 {
                    out[o + 6 + c] += d_trel[c];
                    out[rs + 6 + c] += dt[c];
                }
                pose.r_w.backward(&d_w, &mut out[rs..rs + 6]);
            }
        }
        for (i, g) in graw.iter_mut().enumerate() {
            *g *= std[i % feats];
        }
        Ok(Some(
            Tensor::from_vec(graw, (k, f, feats), x.device())?.to_dtype(x.dtype())?,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::tube::slab;
    use crate::guidance::sdf::SdfGrid;
    use crate::motion::normalize::NormStats;
    use crate::motion::pack::Layout;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    /// A box of half-sizes (a, b) around the x axis from `x0` to `x1`, moved by `shift`.
    fn block(x0: f64, x1: f64, a: f64, shift: [f64; 3]) -> crate::geometry::mesh::Mesh {
        let s = Vector3::new(shift[0], shift[1], shift[2]);
        slab(
            Vector3::new(x0, 0.0, 0.0) + s,
            Vector3::new(x1, 0.0, 0.0) + s,
            a,
            a,
            Vector3::z(),
            4,
        )
    }

    /// Both hands (one with MANO-like pose blend shapes), a two-part object, random poses near a
    /// grasp and random statistics: the analytic gradient equals autograd's through
    /// `PenetrationGuidance::loss` (which runs `HandModel::forward` and the candle decoding).
    #[test]
    fn the_analytic_gradient_equals_autograd_through_the_hand_model() {
        let dev = Device::Cpu;
        let layout = Layout::full();
        let feats = layout.features();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let stats = NormStats {
            mean: (0..feats).map(|_| rng.random_range(-0.05..0.05)).collect(),
            std: (0..feats).map(|_| rng.random_range(0.5..1.5)).collect(),
            spread: Vec::new(),
        };
        let hand = |s| {
            crate::hand::builtin::builtin(s)
                .to(DType::F32, &dev)
                .unwrap()
        };
        let mut left = hand(Side::Left);
        left.posedirs = Some(
            Tensor::randn(
                0f32,
                0.01,
                ((HAND_JOINTS - 1) * 9, left.num_vertices() * 3),
                &dev,
            )
            .unwrap(),
        );
        let g = PenetrationGuidance {
            stats: stats.clone(),
            layout: layout.clone(),
            hands: vec![hand(Side::Right), left],
            betas: [0.3, -0.2, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            grids: vec![
                SdfGrid::build(&block(-0.05, 0.05, 0.05, [0.0; 3]), 0.004, 0.02).unwrap(),
                SdfGrid::build(&block(-0.03, 0.03, 0.04, [0.0, 0.0, 0.01]), 0.003, 0.02).unwrap(),
            ],
            exact: vec![],
            scale: 1.0,
            start: 0.0,
        };
        // 2 samples x 5 frames: rotations near the identity, the object where both palms sink
        // into it, everything jittered.
        let (k, f) = (2, 5);
        let mut raw = vec![0f32; k * f * feats];
        for row in 0..k * f {
            let r = &mut raw[row * feats..(row + 1) * feats];
            for s in 0..layout.joints() {
                let o = s * SLOT;
                r[o] = 1.0;
                r[o + 4] = 1.0;
                for v in &mut r[o..o + 6] {
                    *v += rng.random_range(-0.15..0.15);
                }
            }
            let left = layout.hand_slot(Side::Left).unwrap() * SLOT;
            r[left + 6..left + 9].copy_from_slice(&[0.0, 0.12, 0.0]);
            for p in 0..2 {
                let o = layout.part_slot(p).unwrap() * SLOT;
                r[o + 6] = 0.05 + rng.random_range(-0.01..0.01);
                r[o + 7] = 0.063 + rng.random_range(-0.01..0.01);
                r[o + 8] = rng.random_range(-0.01..0.01);
            }
        }
        let x: Vec<f32> = raw
            .iter()
            .enumerate()
            .map(|(i, v)| (v - stats.mean[i % feats]) / stats.std[i % feats])
            .collect();
        let x = Tensor::from_vec(x, (k, f, feats), &dev).unwrap();
        let v = Var::from_tensor(&x).unwrap();
        let (loss, inside) = g.loss(v.as_tensor()).unwrap();
        assert!(inside > 100, "the hands start inside ({inside} vertices)");
        let auto: Vec<f32> = loss
            .backward()
            .unwrap()
            .get(v.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let ana: Vec<f32> = g
            .analytic_gradient(&x)
            .unwrap()
            .expect("a gradient")
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let size = auto.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = auto
            .iter()
            .zip(&ana)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        eprintln!("{inside} vertices inside; gradients differ by {worst} (max {size})");
        assert!(size > 1e-3, "a gradient of size {size}");
        assert!(
            worst <= 1e-5 * size,
            "analytic and autograd gradients differ by {worst} (max {size})"
        );
        // Every kind of value is reached: finger rotations and wrists of both hands, both parts.
        let norm = |r: std::ops::Range<usize>| r.map(|i| ana[i].abs()).sum::<f32>();
        for side in [Side::Right, Side::Left] {
            let o = layout.hand_slot(side).unwrap() * SLOT;
            assert!(
                norm(o + SLOT..o + HAND_JOINTS * SLOT) > 0.0,
                "{side} fingers"
            );
            assert!(norm(o + 6..o + 9) > 0.0, "{side} wrist");
        }
        for p in 0..2 {
            let o = layout.part_slot(p).unwrap() * SLOT;
            assert!(norm(o..o + SLOT) > 0.0, "part {p}");
        }
    }

    /// The 6D rotation's Gram-Schmidt backward against central finite differences (away from the
    /// degenerate inputs, where the fallback axes make the map discontinuous).
    #[test]
    fn the_rot6d_backward_matches_finite_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let cases: Vec<[f32; 6]> = (0..20)
            .map(|_| std::array::from_fn(|_| rng.random_range(-1.0f32..1.0)))
            .collect();
        for a in cases {
            let g: M3 = std::array::from_fn(|_| rng.random_range(-1.0f32..1.0));
            let f = |a: &[f32; 6]| -> f64 {
                let m = Rot6d::new(a).matrix();
                m.iter().zip(&g).map(|(x, y)| (x * y) as f64).sum()
            };
            let mut ana = [0f32; 6];
            Rot6d::new(&a).backward(&g, &mut ana);
            for i in 0..6 {
                let h = 1e-3;
                let (mut p, mut m) = (a, a);
                p[i] += h;
                m[i] -= h;
                let fd = (f(&p) - f(&m)) / (2.0 * h as f64);
                assert!(
                    (fd - ana[i] as f64).abs() < 2e-2 * (1.0 + fd.abs()),
                    "{a:?}[{i}]: analytic {} vs finite difference {fd}",
                    ana[i]
                );
            }
        }
    }
}
