//! Which image topic the node subscribes to, as image_transport chooses it: one transport per
//! subscriber (`image_transport` parameter, `raw` or `compressed`), never both. A subscriber on
//! `<image>/compressed` makes the camera driver's compressed publisher encode every frame, so
//! the node only subscribes to it when told to.

use super::params::{Params, Resolved};
use anyhow::{Result, bail};

/// The transports the node decodes (image_transport's plugin names).
pub const TRANSPORTS: [&str; 2] = ["raw", "compressed"];

/// The one image subscription: its transport and resolved topic.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ImageSource {
    /// sensor_msgs/Image on this topic.
    Raw(String),
    /// sensor_msgs/CompressedImage on this topic.
    Compressed(String),
}

impl ImageSource {
    /// The resolved topic name.
    pub fn topic(&self) -> &str {
        match self {
            ImageSource::Raw(t) | ImageSource::Compressed(t) => t,
        }
    }
}

/// Refuses an `image_transport` the node has no decoder for, naming the ones it has.
pub fn check(p: &Params) -> Result<()> {
    if !TRANSPORTS.contains(&p.image_transport.as_str()) {
        bail!(
            "image_transport '{}' is not one of {} (image_transport's plugin names)",
            p.image_transport,
            TRANSPORTS.join(", ")
        );
    }
    Ok(())
}

/// The image subscription `r` asks for: `raw` reads `image_topic`; `compressed` reads
/// `compressed_image_topic`, or when that is empty image_transport's name for it, the resolved
/// `image_topic` with `/compressed` appended (so remapping or namespacing the base topic moves
/// it too, and a remap of the full name still applies after, as rclcpp applies remaps to the
/// name image_transport passes it).
pub fn image_source(r: &Resolved) -> ImageSource {
    let p = &r.params;
    if p.image_transport == "compressed" {
        let t = if p.compressed_image_topic.is_empty() {
            r.topic(&format!("{}/compressed", r.topic(&p.image_topic)))
        } else {
            r.topic(&p.compressed_image_topic)
        };
        ImageSource::Compressed(t)
    } else {
        ImageSource::Raw(r.topic(&p.image_topic))
    }
}
