//! Evaluation: task statistics of generated motions against ground truth ([`tasks`]).

pub mod geometry;
pub mod guidance;
pub mod tasks;
