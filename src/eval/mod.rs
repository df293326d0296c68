//! Evaluation: task statistics of generated motions against ground truth ([`tasks`]), the
//! hand-object geometry metrics ([`geometry`]), the guidance ablation ([`guidance`]), the action
//! classifier ([`classifier`]) and the distribution metrics over its features ([`metrics`]).

pub mod classifier;
pub mod geometry;
pub mod guidance;
pub mod metrics;
pub mod report;
pub mod suite;
pub mod tasks;

use crate::data::format::{Dataset, SequenceInfo, Split};
use std::collections::BTreeMap;

/// Up to `per_task` sequences of each task of `split`, in index order, grouped by task.
pub fn pick_per_task(
    ds: &Dataset,
    split: Split,
    per_task: usize,
) -> BTreeMap<String, Vec<&SequenceInfo>> {
    let mut chosen: BTreeMap<String, Vec<&SequenceInfo>> = BTreeMap::new();
    for s in ds.sequences(Some(split)) {
        let v = chosen.entry(s.task.clone()).or_default();
        if v.len() < per_task {
            v.push(s);
        }
    }
    chosen
}
