//! sight: anticipating 3D hand-object interaction trajectories from one image and a task (SIGHT-Fusion).
//!
//! Modules in the order data flows: [`motion`] (representation, rotations, normalisation),
//! [`hand`] (MANO and the built-in hand), [`geometry`] (meshes, inside tests), [`data`] (dataset
//! format, synthetic world), [`render`] (rasteriser, previews), [`vision`] (wrist crop), [`encode`]
//! (text and image encoders), [`denoiser`], [`diffusion`] (schedule, loss, samplers); the
//! command-line front end is [`cli`].

// Numeric kernels index several arrays (joints, vertices, parents) by the same loop index;
// iterator zips over three or four of them would hide the index the maths is written in.
#![allow(clippy::needless_range_loop)]

pub mod bag;
pub mod cli;
pub mod data;
pub mod denoiser;
pub mod diffusion;
pub mod encode;
pub mod eval;
pub mod geometry;
pub mod guidance;
pub mod hand;
pub mod model;
pub mod motion;
pub mod render;
pub mod retrieval;
pub mod ros;
pub mod train;
pub mod util;
pub mod vision;
