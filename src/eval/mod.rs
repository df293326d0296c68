//! Evaluation: task statistics of generated motions against ground truth ([`tasks`]), the
//! hand-object geometry metrics ([`geometry`]), the guidance ablation ([`guidance`]), the action
//! classifier ([`classifier`]) and the distribution metrics over its features ([`metrics`]).

pub mod accuracy;
pub mod classifier;
pub mod geometry;
pub mod guidance;
pub mod metrics;
pub mod probe;
pub mod report;
pub mod stats;
pub mod suite;
pub mod tasks;

use crate::data::format::{Dataset, SequenceInfo, Split};
use std::collections::BTreeMap;

/// The request every evaluation samples test sequence `s` with: its image cropped at its wrist, its
/// task, whether its object is articulated, and its hands (a two-hand sequence is sampled with two,
/// so that samples and ground truth are comparable).
pub fn sequence_request<'a>(
    model: &crate::model::SightModel,
    s: &'a SequenceInfo,
    image: &'a image::RgbImage,
) -> crate::model::infer::Request<'a> {
    let mut req = crate::model::infer::Request::new(
        model,
        image,
        Some(crate::train::data::crop_centre(s)),
        &s.task,
    );
    req.articulated = Some(s.articulated);
    req.two_hands = guidance::two_hands(s);
    req
}

/// Up to `per_task` sequences of each task of `split` (0: all of them), in index order, grouped
/// by task.
pub fn pick_per_task(
    ds: &Dataset,
    split: Split,
    per_task: usize,
) -> BTreeMap<String, Vec<&SequenceInfo>> {
    let per_task = if per_task == 0 { usize::MAX } else { per_task };
    let mut chosen: BTreeMap<String, Vec<&SequenceInfo>> = BTreeMap::new();
    for s in ds.sequences(Some(split)) {
        let v = chosen.entry(s.task.clone()).or_default();
        if v.len() < per_task {
            v.push(s);
        }
    }
    chosen
}
