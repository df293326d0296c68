//! Evaluation: task statistics of generated motions against ground truth ([`tasks`]).

pub mod tasks;
