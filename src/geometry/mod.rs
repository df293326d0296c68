//! Geometry shared by the hand, the synthetic objects and the guidance: meshes, tubes, inside tests.

pub mod inside;
pub mod mesh;
pub mod tube;
