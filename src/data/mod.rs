//! Datasets: the on-disk format ([`format`]) and its sources, the synthetic world ([`synth`]).

pub mod converters;
pub mod format;
pub mod synth;
