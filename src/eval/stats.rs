//! The suite's statistics: scores of a set of samples under the held-out protocol, and bootstrap
//! confidence intervals over test sequences and seeds.
//!
//! **Held-out FID.** Each task's test sequences are split into two halves (alternately, in index
//! order). A method's FID is the mean of FID(samples of half A, ground truth of half B) and
//! FID(samples of B, ground truth of A): a sample is never compared with the motion of its own
//! sequence (whose first frame it saw). The ground-truth row is computed the same way, with the
//! ground-truth motions as the "samples": FID(ground truth of A, ground truth of B), the floor that
//! two independent draws of the same task mix give.
//!
//! **Bootstrap.** A replicate draws, within each half, as many sequences as it has, with
//! replacement, and for each drawn sequence one of the runs (seeds) at random, then scores that
//! set. Resampling with replacement repeats samples, which inflates FID and DIV (halves) (a
//! repeated row is a distribution with less spread), so the interval is the replicates' 2.5 to
//! 97.5 percentile range moved to be centred, at its median, on the estimate (the mean over runs):
//! `[estimate + q2.5 - median, estimate + q97.5 - median]`, clamped at 0 for metrics that cannot be
//! negative.

use super::geometry::{SequenceGeometry, aggregate};
use super::metrics::{div_halves, div_pairs, fid};
use super::suite::Scores;
use rand::{Rng, SeedableRng};
use serde::Serialize;

/// One run (seed) of one method: per test sequence, the sample's classifier features, predicted
/// class and geometry.
#[derive(Clone, Debug, Default)]
pub struct RunData {
    /// Classifier features per sequence.
    pub feats: Vec<Vec<f64>>,
    /// Predicted class per sequence.
    pub preds: Vec<usize>,
    /// ID / IV / CR inputs per sequence.
    pub geos: Vec<SequenceGeometry>,
}

/// What the scores are computed against: per sequence its class, ground-truth features and half.
pub struct Reference<'a> {
    /// Task class per sequence.
    pub labels: &'a [usize],
    /// Ground-truth features per sequence.
    pub truth: &'a [Vec<f64>],
    /// Half (false: A, true: B) per sequence; see [`halves`].
    pub half: &'a [bool],
}

/// Alternating halves within each task: the k-th sequence (from 0) of a task goes to half B when
/// k is odd. When that leaves a half with fewer than two sequences (tasks with one sequence
/// each), the sequences alternate regardless of task.
pub fn halves(labels: &[usize]) -> Vec<bool> {
    let mut seen = std::collections::HashMap::new();
    let h: Vec<bool> = labels
        .iter()
        .map(|l| {
            let k = seen.entry(*l).or_insert(0usize);
            *k += 1;
            *k % 2 == 0
        })
        .collect();
    let b = h.iter().filter(|x| **x).count();
    if b < 2 || h.len() - b < 2 {
        return (0..labels.len()).map(|i| i % 2 == 1).collect();
    }
    h
}

/// Bootstrap 95% interval of each metric: (low, high).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Intervals {
    /// Accuracy.
    pub acc: (f64, f64),
    /// Held-out FID.
    pub fid: (f64, f64),
    /// DIV (halves).
    pub div_halves: (f64, f64),
    /// DIV (pairs).
    pub div_pairs: (f64, f64),
    /// ID, cm.
    pub id_cm: (f64, f64),
    /// IV, cm^3.
    pub iv_cm3: (f64, f64),
    /// CR.
    pub cr: (f64, f64),
}

/// Scores of a set of samples: `picks[i] = (sequence, run)`, each sample's features, prediction
/// and geometry taken from `runs[run]` at `sequence`.
pub fn score(
    runs: &[RunData],
    picks: &[(usize, usize)],
    r: &Reference,
    rng: &mut impl Rng,
) -> Scores {
    let feats: Vec<Vec<f64>> = picks
        .iter()
        .map(|&(s, k)| runs[k].feats[s].clone())
        .collect();
    let acc = picks
        .iter()
        .filter(|&&(s, k)| runs[k].preds[s] == r.labels[s])
        .count() as f64
        / picks.len().max(1) as f64;
    let side = |b: bool| -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
        let own: Vec<Vec<f64>> = picks
            .iter()
            .zip(&feats)
            .filter(|((s, _), _)| r.half[*s] == b)
            .map(|(_, f)| f.clone())
            .collect();
        let other: Vec<Vec<f64>> = picks
            .iter()
            .filter(|(s, _)| r.half[*s] != b)
            .map(|&(s, _)| r.truth[s].clone())
            .collect();
        (own, other)
    };
    let (a, b) = (side(false), side(true));
    let geo = aggregate(
        &picks
            .iter()
            .map(|&(s, k)| runs[k].geos[s])
            .collect::<Vec<_>>(),
    );
    Scores {
        acc,
        fid: 0.5 * (fid(&a.0, &a.1) + fid(&b.0, &b.1)),
        div_halves: div_halves(&feats, rng),
        div_pairs: div_pairs(&feats, 200, rng),
        id_cm: geo.id_cm,
        iv_cm3: geo.iv_cm3,
        cr: geo.cr,
    }
}

/// The scores of run `k` on every sequence.
pub fn score_run(runs: &[RunData], k: usize, r: &Reference, seed: u64) -> Scores {
    let picks: Vec<(usize, usize)> = (0..r.labels.len()).map(|s| (s, k)).collect();
    score(
        runs,
        &picks,
        r,
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed),
    )
}

/// The mean of each metric over runs.
pub fn mean_scores(runs: &[Scores]) -> Scores {
    let n = runs.len().max(1) as f64;
    let m = |f: fn(&Scores) -> f64| runs.iter().map(f).sum::<f64>() / n;
    Scores {
        acc: m(|s| s.acc),
        fid: m(|s| s.fid),
        div_halves: m(|s| s.div_halves),
        div_pairs: m(|s| s.div_pairs),
        id_cm: m(|s| s.id_cm),
        iv_cm3: m(|s| s.iv_cm3),
        cr: m(|s| s.cr),
    }
}

/// Bootstrap intervals over sequences (within each half) and runs, from `reps` replicates,
/// centred on `estimate` (see the module doc).
pub fn bootstrap(
    runs: &[RunData],
    r: &Reference,
    estimate: &Scores,
    reps: usize,
    seed: u64,
) -> Intervals {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let groups: [Vec<usize>; 2] = [false, true].map(|b| {
        (0..r.half.len())
            .filter(|&s| r.half[s] == b)
            .collect::<Vec<_>>()
    });
    let mut all: Vec<Scores> = Vec::with_capacity(reps);
    for _ in 0..reps {
        let mut picks = Vec::with_capacity(r.half.len());
        for g in &groups {
            for _ in 0..g.len() {
                let s = g[rng.random_range(0..g.len())];
                picks.push((s, rng.random_range(0..runs.len())));
            }
        }
        all.push(score(runs, &picks, r, &mut rng));
    }
    let ci = |f: fn(&Scores) -> f64| -> (f64, f64) {
        let mut v: Vec<f64> = all.iter().map(f).filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return (f64::NAN, f64::NAN);
        }
        v.sort_by(|a, b| a.total_cmp(b));
        let at = |q: f64| v[((q * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)];
        let (c, med) = (f(estimate), at(0.5));
        (
            (c + at(0.025) - med).max(0.0),
            (c + at(0.975) - med).max(0.0),
        )
    };
    Intervals {
        acc: ci(|s| s.acc),
        fid: ci(|s| s.fid),
        div_halves: ci(|s| s.div_halves),
        div_pairs: ci(|s| s.div_pairs),
        id_cm: ci(|s| s.id_cm),
        iv_cm3: ci(|s| s.iv_cm3),
        cr: ci(|s| s.cr),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, StandardNormal};

    fn gauss(n: usize, d: usize, shift: f64, rng: &mut impl Rng) -> Vec<Vec<f64>> {
        (0..n)
            .map(|_| {
                (0..d)
                    .map(|_| {
                        let v: f64 = StandardNormal.sample(rng);
                        v + shift
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn halves_alternate_within_each_task() {
        assert_eq!(
            halves(&[0, 0, 1, 0, 1, 1]),
            vec![false, true, false, false, true, false]
        );
        // One sequence per task: alternate over all.
        assert_eq!(halves(&[0, 1, 2, 3]), vec![false, true, false, true]);
    }

    #[test]
    fn held_out_fid_separates_a_shifted_method_and_intervals_cover_it() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let n = 200;
        let labels: Vec<usize> = (0..n).map(|i| i % 4).collect();
        let half = halves(&labels);
        let truth = gauss(n, 3, 0.0, &mut rng);
        let r = Reference {
            labels: &labels,
            truth: &truth,
            half: &half,
        };
        let run = |shift: f64, rng: &mut rand_chacha::ChaCha8Rng| RunData {
            feats: gauss(n, 3, shift, rng),
            preds: labels.clone(),
            geos: vec![SequenceGeometry::default(); n],
        };
        let good = vec![run(0.0, &mut rng), run(0.0, &mut rng)];
        let bad = vec![run(1.0, &mut rng), run(1.0, &mut rng)];
        let (g, b) = (score_run(&good, 0, &r, 1), score_run(&bad, 0, &r, 1));
        // A shift of 1 in each of 3 dimensions adds about 3 to the FID.
        assert!(
            g.fid < 0.5 && (b.fid - 3.0).abs() < 1.0,
            "{} {}",
            g.fid,
            b.fid
        );
        assert_eq!(g.acc, 1.0);
        let est =
            |runs: &[RunData]| mean_scores(&[score_run(runs, 0, &r, 1), score_run(runs, 1, &r, 1)]);
        let ig = bootstrap(&good, &r, &est(&good), 100, 2);
        let ib = bootstrap(&bad, &r, &est(&bad), 100, 2);
        let g = est(&good);
        assert!(
            ig.fid.0 <= g.fid && g.fid <= ig.fid.1,
            "{:?} {}",
            ig.fid,
            g.fid
        );
        assert!(ig.fid.1 < ib.fid.0, "{:?} {:?}", ig.fid, ib.fid);
        // The ground truth scored as its own sample: independent halves, a small positive FID.
        let gt = vec![RunData {
            feats: truth.clone(),
            preds: labels.clone(),
            geos: vec![SequenceGeometry::default(); n],
        }];
        let f = score_run(&gt, 0, &r, 1).fid;
        assert!(f > 0.0 && f < 0.5, "{f}");
    }
}
