//! Camera images from ROS messages: sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) and
//! sensor_msgs/CompressedImage (jpeg, png) to RGB, with clear errors for anything else.
//!
//! Every image is sized before it is decoded: a raw image by its width, height, step and data
//! length, a compressed one by the size its JPEG/PNG header declares (read without decoding).
//! Images over a pixel limit are refused there, so a forged header (a 30 KB JPEG claiming
//! 13000 x 13000) costs a header parse, not gigabytes; the decoder then runs with the image
//! crate's limits set to the declared size.

use super::types::{CompressedImage, Image};
use anyhow::{Result, bail};
use image::RgbImage;
use std::io::Cursor;

/// Largest accepted width or height, pixels (a guard against absurd headers).
const MAX_SIDE: u32 = 16384;

/// The default pixel limit (the `max_image_pixels` parameter): 4096 x 3072, 12.6 MP, above
/// every usual camera mode (1920 x 1080 is 2.1 MP, 4K UHD 8.3 MP).
pub const DEFAULT_MAX_PIXELS: u64 = 4096 * 3072;

fn check_size(w: u32, h: u32, max_pixels: u64, what: &str) -> Result<()> {
    if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
        bail!("{what} size {w}x{h} is out of range");
    }
    let n = w as u64 * h as u64;
    if n > max_pixels {
        bail!("{what} size {w}x{h} ({n} pixels) is over max_image_pixels {max_pixels}");
    }
    Ok(())
}

fn channels(encoding: &str) -> Result<usize> {
    Ok(match encoding {
        "rgb8" | "bgr8" => 3usize,
        "rgba8" | "bgra8" => 4,
        "mono8" | "8UC1" => 1,
        other => bail!(
            "image encoding '{}' is not supported (rgb8, bgr8, rgba8, bgra8, mono8)",
            crate::ros::printable(other, 64)
        ),
    })
}

/// Checks a raw image message without touching its pixels: a supported encoding, a size within
/// `max_pixels`, a step of at least width x bytes per pixel and data of exactly step x height
/// bytes (sensor_msgs/Image's contract). Returns (width, height).
pub fn probe_image(m: &Image, max_pixels: u64) -> Result<(u32, u32)> {
    let ch = channels(&m.encoding)?;
    check_size(m.width, m.height, max_pixels, "image")?;
    let (w, h, step) = (m.width as u64, m.height as u64, m.step as u64);
    if step < w * ch as u64 {
        bail!("image step {step} is less than width {w} x {ch} bytes");
    }
    if m.data.len() as u64 != step * h {
        bail!(
            "image data has {} bytes; {w}x{h} {} with step {step} needs {}",
            m.data.len(),
            crate::ros::printable(&m.encoding, 64),
            step * h
        );
    }
    Ok((m.width, m.height))
}

/// Decodes a raw image message, refusing images over the default pixel limit.
pub fn from_image(m: &Image) -> Result<RgbImage> {
    from_image_limited(m, DEFAULT_MAX_PIXELS)
}

/// Decodes a raw image message of at most `max_pixels` pixels.
pub fn from_image_limited(m: &Image, max_pixels: u64) -> Result<RgbImage> {
    probe_image(m, max_pixels)?;
    let channels = channels(&m.encoding)?;
    let (w, h, step) = (m.width as usize, m.height as usize, m.step as usize);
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

fn compressed_format(m: &CompressedImage) -> Result<image::ImageFormat> {
    let f = m.format.to_ascii_lowercase();
    Ok(if f.contains("png") {
        image::ImageFormat::Png
    } else if f.contains("jpeg") || f.contains("jpg") {
        image::ImageFormat::Jpeg
    } else {
        bail!(
            "compressed image format '{}' is not supported (jpeg or png)",
            crate::ros::printable(&m.format, 64)
        );
    })
}

/// The size a compressed image's header declares, read without decoding its pixels; an error
/// when the format is unsupported, the header unreadable or the size over `max_pixels`.
pub fn probe_compressed(m: &CompressedImage, max_pixels: u64) -> Result<(u32, u32)> {
    let fmt = compressed_format(m)?;
    let (w, h) = image::ImageReader::with_format(Cursor::new(&m.data), fmt)
        .into_dimensions()
        .map_err(|e| {
            anyhow::anyhow!(
                "compressed image ({}) does not decode: header: {e}",
                crate::ros::printable(&m.format, 64)
            )
        })?;
    check_size(w, h, max_pixels, "compressed image")?;
    Ok((w, h))
}

/// Decodes a compressed image message (format "jpeg" or "png", possibly with a prefix such as
/// "bgr8; jpeg compressed bgr8"), refusing images over the default pixel limit.
pub fn from_compressed(m: &CompressedImage) -> Result<RgbImage> {
    from_compressed_limited(m, DEFAULT_MAX_PIXELS)
}

/// Decodes a compressed image message of at most `max_pixels` pixels: the header's size is
/// checked first, and the decoder may allocate no more than that size needs.
pub fn from_compressed_limited(m: &CompressedImage, max_pixels: u64) -> Result<RgbImage> {
    let (w, h) = probe_compressed(m, max_pixels)?;
    let fmt = compressed_format(m)?;
    let mut reader = image::ImageReader::with_format(Cursor::new(&m.data), fmt);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(w);
    limits.max_image_height = Some(h);
    // Up to 16-bit RGBA output plus the decoder's working rows.
    limits.max_alloc = Some(w as u64 * h as u64 * 8 + (16 << 20));
    reader.limits(limits);
    let img = reader.decode().map_err(|e| {
        anyhow::anyhow!(
            "compressed image ({}) does not decode: {e}",
            crate::ros::printable(&m.format, 64)
        )
    })?;
    if (img.width(), img.height()) != (w, h) {
        bail!(
            "compressed image decoded to {}x{}, its header declared {w}x{h}",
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
