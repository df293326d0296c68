//! Camera images from ROS messages: sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) and
//! sensor_msgs/CompressedImage (jpeg, png) to RGB, with clear errors for anything else.

use super::types::{CompressedImage, Image};
use anyhow::{Result, bail};
use image::RgbImage;

/// Largest accepted width or height, pixels (a guard against absurd headers).
const MAX_SIDE: u32 = 16384;

/// Decodes a raw image message.
pub fn from_image(m: &Image) -> Result<RgbImage> {
    let channels = match m.encoding.as_str() {
        "rgb8" | "bgr8" => 3usize,
        "rgba8" | "bgra8" => 4,
        "mono8" | "8UC1" => 1,
        other => {
            bail!("image encoding '{other}' is not supported (rgb8, bgr8, rgba8, bgra8, mono8)")
        }
    };
    if m.width == 0 || m.height == 0 || m.width > MAX_SIDE || m.height > MAX_SIDE {
        bail!("image size {}x{} is out of range", m.width, m.height);
    }
    let (w, h, step) = (m.width as usize, m.height as usize, m.step as usize);
    if step < w * channels {
        bail!("image step {step} is less than width {w} x {channels} bytes");
    }
    if m.data.len() < step * (h - 1) + w * channels {
        bail!(
            "image data has {} bytes; {w}x{h} {} with step {step} needs {}",
            m.data.len(),
            m.encoding,
            step * h
        );
    }
    let mut out = RgbImage::new(m.width, m.height);
    for y in 0..h {
        let row = &m.data[y * step..y * step + w * channels];
        for x in 0..w {
            let p = &row[x * channels..(x + 1) * channels];
            let rgb = match m.encoding.as_str() {
                "rgb8" | "rgba8" => [p[0], p[1], p[2]],
                "bgr8" | "bgra8" => [p[2], p[1], p[0]],
                _ => [p[0], p[0], p[0]],
            };
            out.put_pixel(x as u32, y as u32, image::Rgb(rgb));
        }
    }
    Ok(out)
}

/// Decodes a compressed image message (format "jpeg" or "png", possibly with a prefix such as
/// "bgr8; jpeg compressed bgr8").
pub fn from_compressed(m: &CompressedImage) -> Result<RgbImage> {
    let f = m.format.to_ascii_lowercase();
    let fmt = if f.contains("png") {
        image::ImageFormat::Png
    } else if f.contains("jpeg") || f.contains("jpg") {
        image::ImageFormat::Jpeg
    } else {
        bail!(
            "compressed image format '{}' is not supported (jpeg or png)",
            m.format
        );
    };
    let img = image::load_from_memory_with_format(&m.data, fmt)
        .map_err(|e| anyhow::anyhow!("compressed image ({}) does not decode: {e}", m.format))?;
    if img.width() > MAX_SIDE || img.height() > MAX_SIDE {
        bail!(
            "image size {}x{} is out of range",
            img.width(),
            img.height()
        );
    }
    Ok(img.to_rgb8())
}

/// An rgb8 image message of `img`.
pub fn to_image(img: &RgbImage, header: super::types::Header) -> Image {
    Image {
        header,
        height: img.height(),
        width: img.width(),
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: img.width() * 3,
        data: img.as_raw().clone(),
    }
}
