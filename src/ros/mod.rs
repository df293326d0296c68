//! ROS 2: message types mirroring msg/ and the standard interfaces, ROS names and arguments as
//! rcl reads them (`names`, `args`), the node's clock (`clock`), parameters, the pipeline
//! shared by the node, replay and the demo, markers, TF (`tf`), the planner's standard messages
//! (`planner`), the node itself, the checks it applies to
//! what peers send and what it answers (`guard`) log hygiene (`logsafe`) and SROS2 (`security`, `keystore`),
//! the parameters ROS 2 tools read and set (`node_params`) and `/rosout` (`rosout`).

pub mod args;
pub mod clock;
pub mod defs;
pub mod guard;
pub mod image;
#[cfg(feature = "security")]
pub mod keystore;
pub mod logsafe;
pub mod markers;
pub mod names;
pub mod node;
pub mod node_params;
pub mod params;
pub mod pipeline;
pub mod planner;
pub mod rosout;
pub mod security;
pub mod tf;
pub mod transport;
pub mod types;

pub use logsafe::printable;
