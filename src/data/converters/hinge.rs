//! Rigid fits for articulated objects: the transform between two copies of a mesh (Kabsch), the
//! hinge fitted from a moving part's poses relative to its base, and the check of a fitted hinge
//! against a declared one.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The rigid transform `T` with `b[i] ~ T a[i]` (least squares) and its RMS residual, metres.
pub fn kabsch(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> Result<(Isometry3<f64>, f64), String> {
    if a.len() != b.len() || a.len() < 3 {
        return Err(format!(
            "the two meshes have {} and {} vertices; a rigid fit needs the same vertices, at least 3",
            a.len(),
            b.len()
        ));
    }
    let n = a.len() as f64;
    let ca = a.iter().sum::<Vector3<f64>>() / n;
    let cb = b.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (p, q) in a.iter().zip(b) {
        h += (p - ca) * (q - cb).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u.ok_or("SVD failed")?, svd.v_t.ok_or("SVD failed")?);
    let mut d = Matrix3::identity();
    if (vt.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = Rotation3::from_matrix_unchecked(vt.transpose() * d * u.transpose());
    let t = cb - r * ca;
    let iso = Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&r),
    );
    let rms = (a
        .iter()
        .zip(b)
        .map(|(p, q)| (iso.transform_point(&(*p).into()).coords - q).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt();
    Ok((iso, rms))
}

/// A hinge: unit axis, a point on it, in one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Axis {
    /// Unit direction.
    pub dir: Vector3<f64>,
    /// A point on the axis, metres.
    pub point: Vector3<f64>,
}

/// The signed angle of rotation `r` about `axis` (the twist part), radians.
pub fn angle_about(r: &UnitQuaternion<f64>, axis: &Vector3<f64>) -> f64 {
    let q = r.quaternion();
    let s = q.imag().dot(axis);
    2.0 * s.atan2(q.w)
}

/// Fits a hinge from relative poses `rel[t]` (the moving part in its rest placement, expressed in
/// the base frame: a pure rotation about the hinge at every t). None when the largest rotation is
/// below `min_angle` radians (too little motion to tell an axis).
pub fn fit(rel: &[Isometry3<f64>], min_angle: f64) -> Option<Axis> {
    let (best, max) =
        rel.iter()
            .map(|p| p.rotation.scaled_axis())
            .fold((Vector3::zeros(), 0.0), |(b, m), a| {
                if a.norm() > m { (a, a.norm()) } else { (b, m) }
            });
    if max < min_angle {
        return None;
    }
    let reference = best / max;
    let mut dir = Vector3::zeros();
    for p in rel {
        let a = p.rotation.scaled_axis();
        if a.norm() >= min_angle / 2.0 {
            dir += if a.dot(&reference) < 0.0 { -a } else { a };
        }
    }
    let dir = dir.normalize();
    // (I - R) p = t for each pose; the along-axis component is free, so pin it with dir . p = 0.
    let mut ata = dir * dir.transpose();
    let mut atb = Vector3::zeros();
    for p in rel {
        let a = Matrix3::identity() - p.rotation.to_rotation_matrix().into_inner();
        ata += a.transpose() * a;
        atb += a.transpose() * p.translation.vector;
    }
    let point = ata.try_inverse()? * atb;
    Some(Axis { dir, point })
}

/// How far two hinges are apart: the angle between their axes (radians, sign ignored) and the
/// distance of `b`'s point from `a`'s axis line (metres).
pub fn disagreement(a: &Axis, b: &Axis) -> (f64, f64) {
    let c = a.dir.dot(&b.dir).abs().min(1.0);
    let d = b.point - a.point;
    (c.acos(), (d - a.dir * d.dot(&a.dir)).norm())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_a_rigid_transform_and_a_hinge() {
        let a: Vec<Vector3<f64>> = (0..10)
            .map(|i| Vector3::new(i as f64 * 0.1, (i * i) as f64 * 0.01, (i % 3) as f64 * 0.05))
            .collect();
        let t = Isometry3::new(Vector3::new(0.1, -0.2, 0.3), Vector3::new(0.2, 0.5, -0.1));
        let b: Vec<Vector3<f64>> = a
            .iter()
            .map(|p| t.transform_point(&(*p).into()).coords)
            .collect();
        let (fit_t, rms) = kabsch(&a, &b).unwrap();
        assert!(rms < 1e-9 && (fit_t.translation.vector - t.translation.vector).norm() < 1e-9);
        let axis = Vector3::new(0.0, 0.6, 0.8);
        let point = Vector3::new(0.05, 0.1, -0.2);
        let rel: Vec<Isometry3<f64>> = (0..8)
            .map(|i| {
                let r = UnitQuaternion::from_scaled_axis(axis * (0.1 * i as f64));
                Isometry3::from_parts(Translation3::from(point - r * point), r)
            })
            .collect();
        let h = fit(&rel, 0.05).unwrap();
        let (ang, dist) = disagreement(&Axis { dir: axis, point }, &h);
        assert!(ang < 1e-9 && dist < 1e-9, "{ang} {dist}");
        assert!((angle_about(&rel[5].rotation, &axis) - 0.5).abs() < 1e-9);
        assert!(fit(&rel[..1], 0.05).is_none());
    }
}
