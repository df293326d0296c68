//! Distribution metrics over action-classifier features (FID, DIV) and the mean with a 95%
//! confidence interval over repeated evaluations, as in the action2motion / MDM protocol.

use nalgebra::{DMatrix, DVector};
use rand::Rng;

fn mean_cov(x: &[Vec<f64>]) -> (DVector<f64>, DMatrix<f64>) {
    let d = x.first().map_or(0, Vec::len);
    let n = x.len() as f64;
    let mut mu = DVector::zeros(d);
    for v in x {
        mu += DVector::from_column_slice(v);
    }
    mu /= n.max(1.0);
    let mut cov = DMatrix::zeros(d, d);
    for v in x {
        let c = DVector::from_column_slice(v) - &mu;
        cov += &c * c.transpose();
    }
    cov /= (n - 1.0).max(1.0);
    (mu, cov)
}

/// Square root of a symmetric positive semi-definite matrix (negative eigenvalues clamped to 0).
fn sqrt_psd(m: &DMatrix<f64>) -> DMatrix<f64> {
    let e = nalgebra::SymmetricEigen::new((m + m.transpose()) * 0.5);
    let s = e.eigenvalues.map(|l| l.max(0.0).sqrt());
    &e.eigenvectors * DMatrix::from_diagonal(&s) * e.eigenvectors.transpose()
}

/// Frechet distance `|mu1 - mu2|^2 + Tr(S1 + S2 - 2 sqrt(S1 S2))` between two feature sets.
/// `Tr sqrt(S1 S2)` is computed as `Tr sqrt(sqrt(S1) S2 sqrt(S1))`, which is symmetric, so no
/// imaginary part arises; 1e-6 I is added to both covariances if the result is not finite;
/// NaN when either set is empty.
pub fn fid(a: &[Vec<f64>], b: &[Vec<f64>]) -> f64 {
    if a.is_empty() || b.is_empty() {
        return f64::NAN;
    }
    let (m1, s1) = mean_cov(a);
    let (m2, s2) = mean_cov(b);
    let trace_sqrt = |s1: &DMatrix<f64>, s2: &DMatrix<f64>| {
        let r = sqrt_psd(s1);
        sqrt_psd(&(&r * s2 * &r)).trace()
    };
    let mut t = trace_sqrt(&s1, &s2);
    if !t.is_finite() {
        let eye = DMatrix::identity(s1.nrows(), s1.ncols()) * 1e-6;
        t = trace_sqrt(&(&s1 + &eye), &(&s2 + &eye));
    }
    (&m1 - &m2).norm_squared() + s1.trace() + s2.trace() - 2.0 * t
}

fn shuffled<R: Rng>(n: usize, rng: &mut R) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        idx.swap(i, rng.random_range(0..=i));
    }
    idx
}

/// DIV as the SIGHT paper words it: the FID between two random halves of a set.
pub fn div_halves<R: Rng>(x: &[Vec<f64>], rng: &mut R) -> f64 {
    let idx = shuffled(x.len(), rng);
    let (a, b) = idx.split_at(x.len() / 2);
    let pick = |s: &[usize]| s.iter().map(|&i| x[i].clone()).collect::<Vec<_>>();
    fid(&pick(a), &pick(b))
}

/// DIV as action2motion defines it: the mean Euclidean distance between the features of `pairs`
/// random pairs (two random index sets of that size; with fewer items, as many as there are).
pub fn div_pairs<R: Rng>(x: &[Vec<f64>], pairs: usize, rng: &mut R) -> f64 {
    let n = pairs.min(x.len());
    if n == 0 {
        return 0.0;
    }
    let a = shuffled(x.len(), rng);
    let b = shuffled(x.len(), rng);
    let d: f64 = (0..n)
        .map(|i| {
            x[a[i]]
                .iter()
                .zip(&x[b[i]])
                .map(|(p, q)| (p - q) * (p - q))
                .sum::<f64>()
                .sqrt()
        })
        .sum();
    d / n as f64
}

/// Mean and 95% confidence half-width `1.96 std / sqrt(n)` (the MDM evaluation's formula; std
/// over runs with the n denominator, as numpy's default).
pub fn mean_ci(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n;
    (m, 1.96 * var.sqrt() / n.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    fn gaussian(n: usize, d: usize, shift: f64, scale: f64, seed: u64) -> Vec<Vec<f64>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                (0..d)
                    .map(|_| {
                        let z: f64 = StandardNormal.sample(&mut rng);
                        shift + scale * z
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn fid_is_zero_on_itself_and_grows_with_a_shift() {
        let a = gaussian(400, 8, 0.0, 1.0, 1);
        assert!(fid(&a, &a).abs() < 1e-6, "{}", fid(&a, &a));
        // A mean shift of s in every one of d dims adds d s^2.
        let shifted: Vec<Vec<f64>> = a
            .iter()
            .map(|v| v.iter().map(|x| x + 0.5).collect())
            .collect();
        assert!((fid(&a, &shifted) - 8.0 * 0.25).abs() < 1e-6);
        let f1 = fid(&a, &gaussian(400, 8, 1.0, 1.0, 2));
        let f2 = fid(&a, &gaussian(400, 8, 2.0, 1.0, 3));
        assert!(f1 > 4.0 && f2 > 3.0 * f1, "{f1} {f2}");
        // Covariances: N(0, I) vs N(0, 4 I) gives d (1 + 4 - 2 * 2) = d.
        let wide = fid(
            &gaussian(4000, 4, 0.0, 1.0, 4),
            &gaussian(4000, 4, 0.0, 2.0, 5),
        );
        assert!((wide - 4.0).abs() < 0.5, "{wide}");
    }

    #[test]
    fn div_on_constructed_sets() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        // Identical items: no diversity either way.
        let same = vec![vec![1.0, 2.0, 3.0]; 100];
        assert!(div_pairs(&same, 200, &mut rng).abs() < 1e-12);
        assert!(div_halves(&same, &mut rng).abs() < 1e-9);
        // Two points a distance 2 apart, half each: pairs differ with probability 1/2.
        let two: Vec<Vec<f64>> = (0..1000)
            .map(|i| vec![if i % 2 == 0 { 1.0 } else { -1.0 }, 0.0])
            .collect();
        let d = div_pairs(&two, 1000, &mut rng);
        assert!((d - 1.0).abs() < 0.15, "{d}");
        // N(0, I) in d dims: E|x - y| ~ sqrt(2 d); halves of one distribution have small FID.
        let g = gaussian(4000, 16, 0.0, 1.0, 7);
        let d = div_pairs(&g, 200, &mut rng);
        assert!((d - (32f64).sqrt()).abs() < 0.5, "{d}");
        assert!(div_halves(&g, &mut rng) < 0.2);
    }

    #[test]
    fn mean_and_interval() {
        let (m, ci) = mean_ci(&[1.0, 3.0]);
        assert_eq!(m, 2.0);
        assert!((ci - 1.96 / 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(mean_ci(&[5.0]), (5.0, 0.0));
    }
}
