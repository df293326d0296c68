//! sight: anticipating 3D hand-object interaction trajectories from one image and a task (SIGHT-Fusion).
//!
//! Modules in the order data flows: [`motion`] (representation, rotations, normalisation) and
//! [`hand`] (MANO and the built-in hand); the command-line front end is [`cli`].

pub mod cli;
pub mod data;
pub mod geometry;
pub mod hand;
pub mod motion;
pub mod render;
pub mod util;
