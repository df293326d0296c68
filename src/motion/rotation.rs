//! Rotation representations: 6D (Zhou et al., CVPR 2019), matrix, quaternion and axis-angle.
//!
//! Two families live here:
//! - batched candle functions over the trailing dimensions (`(..., 6)`, `(..., 3, 3)`, `(..., 4)`,
//!   `(..., 3)`); the ones that feed the model or the hand layer (6D <-> matrix, axis-angle -> matrix,
//!   quaternion -> matrix) are built from differentiable tensor ops;
//! - nalgebra helpers for I/O on single rotations.
//!
//! Conventions: the 6D vector is the first two *rows* of the matrix, as in PyTorch3D
//! (`matrix_to_rotation_6d`), which MDM, Text2HOI and most motion-diffusion code use.
//! Quaternions are `(x, y, z, w)` as in ROS (REP-103) and nalgebra's storage order.

use candle_core::{D, DType, Result, Tensor};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// Below this norm a 6D column is treated as degenerate and replaced by a fixed direction.
const DEGENERATE: f64 = 1e-8;

fn dot_last(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    (a * b)?.sum_keepdim(D::Minus1)
}

fn cross_last(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (a0, a1, a2) = split3(a)?;
    let (b0, b1, b2) = split3(b)?;
    let c0 = ((&a1 * &b2)? - (&a2 * &b1)?)?;
    let c1 = ((&a2 * &b0)? - (&a0 * &b2)?)?;
    let c2 = ((&a0 * &b1)? - (&a1 * &b0)?)?;
    Tensor::cat(&[c0, c1, c2], D::Minus1)
}

fn split3(a: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
    Ok((
        a.narrow(D::Minus1, 0, 1)?,
        a.narrow(D::Minus1, 1, 1)?,
        a.narrow(D::Minus1, 2, 1)?,
    ))
}

/// A constant unit vector broadcast to the shape of `like` (last dim 3).
fn axis_like(like: &Tensor, axis: usize) -> Result<Tensor> {
    let mut v = [0f64; 3];
    v[axis] = 1.0;
    Tensor::new(&v, like.device())?
        .to_dtype(like.dtype())?
        .broadcast_as(like.shape())
}

/// Normalises the last dim, replacing vectors shorter than [`DEGENERATE`] by `fallback`.
fn normalize_or(v: &Tensor, fallback: &Tensor) -> Result<Tensor> {
    let norm = dot_last(v, v)?.sqrt()?;
    let ok = norm.ge(DEGENERATE)?.broadcast_as(v.shape())?;
    let safe_norm = norm.clamp(DEGENERATE, f64::MAX)?;
    let unit = v.broadcast_div(&safe_norm)?;
    ok.where_cond(&unit, fallback)
}

/// 6D rotation `(..., 6)` -> rotation matrix `(..., 3, 3)` by Gram-Schmidt.
///
/// Always returns a proper rotation (orthonormal, det +1), also for degenerate inputs:
/// a zero first vector becomes the x axis, a second vector parallel to the first is
/// replaced by a fixed perpendicular direction.
pub fn rot6d_to_matrix(x: &Tensor) -> Result<Tensor> {
    let a1 = x.narrow(D::Minus1, 0, 3)?;
    let a2 = x.narrow(D::Minus1, 3, 3)?;
    let b1 = normalize_or(&a1, &axis_like(&a1, 0)?)?;
    let proj = |a: &Tensor| -> Result<Tensor> { a - b1.broadcast_mul(&dot_last(&b1, a)?)? };
    // Fallback for a2 parallel to b1: whichever of y or z is less aligned with b1, orthogonalised.
    let ey = axis_like(&a1, 1)?;
    let ez = axis_like(&a1, 2)?;
    let use_y = dot_last(&b1, &ey)?
        .abs()?
        .lt(0.9)?
        .broadcast_as(a1.shape())?;
    let helper = use_y.where_cond(&ey, &ez)?;
    let fallback = {
        let h = proj(&helper)?;
        h.broadcast_div(&dot_last(&h, &h)?.sqrt()?)?
    };
    let b2 = normalize_or(&proj(&a2)?, &fallback)?;
    let b3 = cross_last(&b1, &b2)?;
    Tensor::stack(&[b1, b2, b3], D::Minus2)
}

/// Rotation matrix `(..., 3, 3)` -> 6D `(..., 6)`: its first two rows.
pub fn matrix_to_rot6d(m: &Tensor) -> Result<Tensor> {
    let dims = m.dims();
    let mut out: Vec<usize> = dims[..dims.len() - 2].to_vec();
    out.push(6);
    m.narrow(D::Minus2, 0, 2)?.contiguous()?.reshape(out)
}

/// Axis-angle `(..., 3)` (angle = norm, radians) -> rotation matrix `(..., 3, 3)` (Rodrigues).
///
/// Differentiable everywhere: near zero angle the Taylor series of sin(t)/t and (1-cos t)/t^2 is used.
pub fn axis_angle_to_matrix(aa: &Tensor) -> Result<Tensor> {
    let dtype = aa.dtype();
    let aa64 = aa.to_dtype(DType::F64)?;
    let theta2 = dot_last(&aa64, &aa64)?;
    let small = theta2.lt(1e-8)?;
    let theta = theta2.clamp(1e-12, f64::MAX)?.sqrt()?;
    // a = sin t / t, b = (1 - cos t) / t^2, with series near zero.
    let a_exact = (theta.sin()? / &theta)?;
    let b_exact = ((1.0 - theta.cos()?)? / &theta2.clamp(1e-12, f64::MAX)?)?;
    let a_series = (1.0 - (&theta2 / 6.0)?)?;
    let b_series = (0.5 - (&theta2 / 24.0)?)?;
    let a = small.where_cond(&a_series, &a_exact)?;
    let b = small.where_cond(&b_series, &b_exact)?;
    let k = skew(&aa64)?;
    let k2 = k.matmul(&k)?;
    let eye = eye_like(&k)?;
    let a = a.unsqueeze(D::Minus1)?;
    let b = b.unsqueeze(D::Minus1)?;
    let r = ((eye + k.broadcast_mul(&a)?)? + k2.broadcast_mul(&b)?)?;
    r.to_dtype(dtype)
}

/// Skew-symmetric cross-product matrix `(..., 3, 3)` of vectors `(..., 3)`.
fn skew(v: &Tensor) -> Result<Tensor> {
    let (x, y, z) = split3(v)?;
    let zero = x.zeros_like()?;
    let r0 = Tensor::cat(&[&zero, &z.neg()?, &y], D::Minus1)?;
    let r1 = Tensor::cat(&[&z, &zero, &x.neg()?], D::Minus1)?;
    let r2 = Tensor::cat(&[&y.neg()?, &x, &zero], D::Minus1)?;
    Tensor::stack(&[r0, r1, r2], D::Minus2)
}

/// Identity matrices with the shape, dtype and device of `m` `(..., 3, 3)`.
pub fn eye_like(m: &Tensor) -> Result<Tensor> {
    Tensor::eye(3, m.dtype(), m.device())?.broadcast_as(m.shape())
}

/// Unit quaternion `(..., 4)` as `(x, y, z, w)` -> rotation matrix `(..., 3, 3)`.
///
/// The input is normalised first, so any non-zero quaternion is accepted.
pub fn quaternion_to_matrix(q: &Tensor) -> Result<Tensor> {
    let n = dot_last(q, q)?.sqrt()?.clamp(DEGENERATE, f64::MAX)?;
    let q = q.broadcast_div(&n)?;
    let x = q.narrow(D::Minus1, 0, 1)?;
    let y = q.narrow(D::Minus1, 1, 1)?;
    let z = q.narrow(D::Minus1, 2, 1)?;
    let w = q.narrow(D::Minus1, 3, 1)?;
    let two = |a: &Tensor, b: &Tensor| -> Result<Tensor> { (a * b)? * 2.0 };
    let one_minus =
        |a: &Tensor, b: &Tensor| -> Result<Tensor> { 1.0 - ((two(a, a)? + two(b, b)?)?) };
    let r0 = Tensor::cat(
        &[
            one_minus(&y, &z)?,
            (two(&x, &y)? - two(&z, &w)?)?,
            (two(&x, &z)? + two(&y, &w)?)?,
        ],
        D::Minus1,
    )?;
    let r1 = Tensor::cat(
        &[
            (two(&x, &y)? + two(&z, &w)?)?,
            one_minus(&x, &z)?,
            (two(&y, &z)? - two(&x, &w)?)?,
        ],
        D::Minus1,
    )?;
    let r2 = Tensor::cat(
        &[
            (two(&x, &z)? - two(&y, &w)?)?,
            (two(&y, &z)? + two(&x, &w)?)?,
            one_minus(&x, &y)?,
        ],
        D::Minus1,
    )?;
    Tensor::stack(&[r0, r1, r2], D::Minus2)
}

/// Applies `f` to every 3x3 matrix of `m` `(..., 3, 3)` on the CPU, producing `width` values each.
fn map_matrices(
    m: &Tensor,
    width: usize,
    f: impl Fn(&Rotation3<f64>) -> Vec<f64>,
) -> Result<Tensor> {
    let dims = m.dims().to_vec();
    let flat: Vec<f64> = m.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
    let mut out = Vec::with_capacity(flat.len() / 9 * width);
    for chunk in flat.chunks_exact(9) {
        let r = Rotation3::from_matrix_unchecked(Matrix3::from_row_slice(chunk));
        out.extend(f(&r));
    }
    let mut shape = dims[..dims.len() - 2].to_vec();
    shape.push(width);
    Tensor::from_vec(out, shape, m.device())?.to_dtype(m.dtype())
}

/// Rotation matrix `(..., 3, 3)` -> unit quaternion `(..., 4)` `(x, y, z, w)` with w >= 0.
///
/// Batched but not differentiable (it runs on the CPU through nalgebra); it serves I/O, not the model.
pub fn matrix_to_quaternion(m: &Tensor) -> Result<Tensor> {
    map_matrices(m, 4, |r| {
        quat_xyzw(&UnitQuaternion::from_rotation_matrix(r)).to_vec()
    })
}

/// Rotation matrix `(..., 3, 3)` -> axis-angle `(..., 3)`, angle in [0, pi].
///
/// Batched but not differentiable, like [`matrix_to_quaternion`].
pub fn matrix_to_axis_angle(m: &Tensor) -> Result<Tensor> {
    map_matrices(m, 3, |r| r.scaled_axis().as_slice().to_vec())
}

/// A quaternion's `(x, y, z, w)` with the sign chosen so that w >= 0.
pub fn quat_xyzw(q: &UnitQuaternion<f64>) -> [f64; 4] {
    let c = q.coords; // nalgebra stores (i, j, k, w)
    let s = if c.w < 0.0 { -1.0 } else { 1.0 };
    [s * c.x, s * c.y, s * c.z, s * c.w]
}

/// A unit quaternion from `(x, y, z, w)`, normalising the input.
pub fn quat_from_xyzw(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]))
}

/// A rotation's 6D vector (first two rows).
pub fn rot6d_from_rotation(r: &Rotation3<f64>) -> [f64; 6] {
    let m = r.matrix();
    [
        m[(0, 0)],
        m[(0, 1)],
        m[(0, 2)],
        m[(1, 0)],
        m[(1, 1)],
        m[(1, 2)],
    ]
}

/// A rotation from its 6D vector, by the same Gram-Schmidt rule as [`rot6d_to_matrix`].
pub fn rotation_from_rot6d(v: &[f64; 6]) -> Rotation3<f64> {
    let a1 = Vector3::new(v[0], v[1], v[2]);
    let a2 = Vector3::new(v[3], v[4], v[5]);
    let b1 = if a1.norm() >= DEGENERATE {
        a1.normalize()
    } else {
        Vector3::x()
    };
    let orth = |a: Vector3<f64>| a - b1 * b1.dot(&a);
    let b2 = {
        let c = orth(a2);
        if c.norm() >= DEGENERATE {
            c.normalize()
        } else {
            let helper = if b1.dot(&Vector3::y()).abs() < 0.9 {
                Vector3::y()
            } else {
                Vector3::z()
            };
            orth(helper).normalize()
        }
    };
    let b3 = b1.cross(&b2);
    Rotation3::from_matrix_unchecked(Matrix3::from_rows(&[
        b1.transpose(),
        b2.transpose(),
        b3.transpose(),
    ]))
}

/// A rotation from an axis-angle vector (radians).
pub fn rotation_from_axis_angle(aa: [f64; 3]) -> Rotation3<f64> {
    Rotation3::from_scaled_axis(Vector3::from(aa))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    fn random_aa(n: usize, scale: f64) -> Tensor {
        // A fixed pseudo-random pattern: deterministic, covers all directions and angles up to ~pi.
        let v: Vec<f64> = (0..n * 3)
            .map(|i| ((i as f64 * 12.9898).sin() * 43758.5453).fract() * scale)
            .collect();
        Tensor::from_vec(v, (n, 3), &Device::Cpu).unwrap()
    }

    fn assert_proper(m: &Tensor) {
        let rows: Vec<f64> = m.flatten_all().unwrap().to_vec1().unwrap();
        for c in rows.chunks_exact(9) {
            let r = Matrix3::from_row_slice(c);
            assert!(
                (r.determinant() - 1.0).abs() < 1e-9,
                "det {}",
                r.determinant()
            );
            assert!((r * r.transpose() - Matrix3::identity()).abs().max() < 1e-9);
        }
    }

    #[test]
    fn rot6d_roundtrip() {
        let r = axis_angle_to_matrix(&random_aa(200, 3.0)).unwrap();
        let back = rot6d_to_matrix(&matrix_to_rot6d(&r).unwrap()).unwrap();
        assert!(max_abs(&r, &back) < 1e-6);
    }

    #[test]
    fn rot6d_degenerate_inputs_give_proper_rotations() {
        let cases: Vec<f64> = vec![
            0., 0., 0., 0., 0., 0., // all zero
            1., 0., 0., 2., 0., 0., // parallel
            0., 1., 0., 0., -3., 0., // anti-parallel along y (fallback must avoid y)
            1e-12, 0., 0., 0., 1., 0., // tiny first vector
            3., 4., 0., 1., 1., 1., // unnormalised
            1e9, -2e9, 5e8, 1., 0., 0., // huge
        ];
        let t = Tensor::from_vec(cases, (6, 6), &Device::Cpu).unwrap();
        assert_proper(&rot6d_to_matrix(&t).unwrap());
        assert_proper(&rot6d_to_matrix(&random_aa(64, 5.0).reshape((32, 6)).unwrap()).unwrap());
        let v = Tensor::from_vec(vec![0f64; 6], (1, 6), &Device::Cpu).unwrap();
        let m: Vec<f64> = rot6d_to_matrix(&v)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let nal = rotation_from_rot6d(&[0.0; 6]);
        assert!(
            (Matrix3::from_row_slice(&m) - nal.matrix()).abs().max() < 1e-12,
            "candle and nalgebra agree"
        );
    }

    #[test]
    fn quaternion_and_axis_angle_roundtrips() {
        let aa = random_aa(100, 1.0); // angles below pi so axis-angle is unique
        let r = axis_angle_to_matrix(&aa).unwrap();
        let q = matrix_to_quaternion(&r).unwrap();
        assert!(max_abs(&quaternion_to_matrix(&q).unwrap(), &r) < 1e-6);
        assert!(max_abs(&matrix_to_axis_angle(&r).unwrap(), &aa) < 1e-6);
        // Against nalgebra, element by element.
        let aas: Vec<f64> = aa.flatten_all().unwrap().to_vec1().unwrap();
        let ms: Vec<f64> = r.flatten_all().unwrap().to_vec1().unwrap();
        for (a, m) in aas.chunks_exact(3).zip(ms.chunks_exact(9)) {
            let nal = rotation_from_axis_angle([a[0], a[1], a[2]]);
            assert!((Matrix3::from_row_slice(m) - nal.matrix()).abs().max() < 1e-9);
            let back = rotation_from_rot6d(&rot6d_from_rotation(&nal));
            assert!((back.matrix() - nal.matrix()).abs().max() < 1e-9);
            let q = quat_from_xyzw(quat_xyzw(&UnitQuaternion::from_rotation_matrix(&nal)));
            assert!((q.to_rotation_matrix().matrix() - nal.matrix()).abs().max() < 1e-9);
        }
    }

    #[test]
    fn axis_angle_small_angles_and_gradient() {
        let aa =
            Tensor::from_vec(vec![0.0, 0.0, 0.0, 1e-6, -2e-6, 3e-7], (2, 3), &Device::Cpu).unwrap();
        let r = axis_angle_to_matrix(&aa).unwrap();
        assert_proper(&r);
        // Gradient at zero exists and is finite (the series branch).
        let v = candle_core::Var::from_tensor(&aa).unwrap();
        let loss = axis_angle_to_matrix(v.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap();
        let g = loss.backward().unwrap();
        let grad: Vec<f64> = g
            .get(v.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(grad.iter().all(|x| x.is_finite()));
    }
}
