//! ROS 2: message types mirroring msg/ and the standard interfaces, parameters, the pipeline
//! shared by the node, replay and the demo, markers, the node itself, the checks it applies to
//! what peers send and what it answers (`guard`) and log hygiene (`logsafe`).

pub mod defs;
pub mod guard;
pub mod image;
pub mod logsafe;
pub mod markers;
pub mod node;
pub mod params;
pub mod pipeline;
pub mod types;

pub use logsafe::printable;
