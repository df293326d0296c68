//! ROS 2: message types mirroring msg/ and the standard interfaces, parameters, the pipeline
//! shared by the node, replay and the demo, markers, and the node itself.

pub mod defs;
pub mod image;
pub mod markers;
pub mod node;
pub mod params;
pub mod pipeline;
pub mod types;
