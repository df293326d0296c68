//! Image conditioning: the square crop around the wrist that the paper feeds to the image encoder.

use candle_core::{Device, Tensor};
use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};

/// How the crop is taken.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CropConfig {
    /// Side of the square crop as a fraction of the image's shorter side.
    pub scale: f64,
    /// Output side, pixels (the image encoder's input size).
    pub size: u32,
    /// Centre the crop on the image centre instead of the wrist (the paper's "scene image"
    /// conditioning ablation).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub scene: bool,
}

impl Default for CropConfig {
    fn default() -> Self {
        CropConfig {
            scale: 0.6,
            size: 64,
            scene: false,
        }
    }
}

/// Grey used where the crop extends past the image border.
const PAD: Rgb<u8> = Rgb([127, 127, 127]);

/// The centre pixel `(u, v)` of `img`: where a crop goes when no wrist pixel is known.
pub fn image_centre(img: &RgbImage) -> (f64, f64) {
    (img.width() as f64 / 2.0, img.height() as f64 / 2.0)
}

/// A square crop of `img` centred on the wrist pixel `(u, v)` (on the image centre for a scene
/// crop), padded with grey past the borders and resized (bilinear) to `cfg.size`. Errors on a non-finite wrist or an empty image.
pub fn crop(img: &RgbImage, u: f64, v: f64, cfg: &CropConfig) -> Result<RgbImage, String> {
    if img.width() == 0 || img.height() == 0 {
        return Err("empty image".into());
    }
    if !(u.is_finite() && v.is_finite()) {
        return Err(format!("wrist pixel ({u}, {v}) is not finite"));
    }
    if !(cfg.scale.is_finite() && cfg.scale > 0.0) || cfg.size == 0 {
        return Err(format!(
            "crop scale {} / size {} must be positive",
            cfg.scale, cfg.size
        ));
    }
    let side = (cfg.scale * img.width().min(img.height()) as f64).max(1.0);
    let (u, v) = if cfg.scene { image_centre(img) } else { (u, v) };
    let (x0, y0) = (u - side / 2.0, v - side / 2.0);
    let n = cfg.size;
    let step = side / n as f64;
    let sample = |x: f64, y: f64| -> [f64; 3] {
        // Bilinear with grey outside the image.
        let (xf, yf) = (x - 0.5, y - 0.5);
        let (xi, yi) = (xf.floor(), yf.floor());
        let (fx, fy) = (xf - xi, yf - yi);
        let mut acc = [0.0; 3];
        for (dx, dy, w) in [
            (0.0, 0.0, (1.0 - fx) * (1.0 - fy)),
            (1.0, 0.0, fx * (1.0 - fy)),
            (0.0, 1.0, (1.0 - fx) * fy),
            (1.0, 1.0, fx * fy),
        ] {
            let (px, py) = (xi + dx, yi + dy);
            let p = if px >= 0.0
                && py >= 0.0
                && (px as u32) < img.width()
                && (py as u32) < img.height()
            {
                *img.get_pixel(px as u32, py as u32)
            } else {
                PAD
            };
            for c in 0..3 {
                acc[c] += w * p[c] as f64;
            }
        }
        acc
    };
    let mut out = RgbImage::new(n, n);
    for j in 0..n {
        for i in 0..n {
            // Average a 2x2 grid of samples per output pixel to limit aliasing when shrinking.
            let mut c = [0.0; 3];
            for (sx, sy) in [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)] {
                let s = sample(x0 + (i as f64 + sx) * step, y0 + (j as f64 + sy) * step);
                for k in 0..3 {
                    c[k] += s[k] / 4.0;
                }
            }
            out.put_pixel(i, j, Rgb(c.map(|x| x.round().clamp(0.0, 255.0) as u8)));
        }
    }
    Ok(out)
}

/// An RGB image as a `(3, H, W)` f32 tensor scaled to `[0, 1]`.
pub fn to_tensor(img: &RgbImage, device: &Device) -> candle_core::Result<Tensor> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut data = vec![0f32; 3 * w * h];
    for (x, y, p) in img.enumerate_pixels() {
        for c in 0..3 {
            data[c * w * h + y as usize * w + x as usize] = p[c] as f32 / 255.0;
        }
    }
    Tensor::from_vec(data, (3, h, w), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crop_is_centred_padded_and_resized() {
        // A 100x80 image, black except one red pixel block at (70..74, 20..24).
        let mut img = RgbImage::new(100, 80);
        for x in 70..74 {
            for y in 20..24 {
                img.put_pixel(x, y, Rgb([255, 0, 0]));
            }
        }
        let cfg = CropConfig {
            scale: 0.5,
            size: 20,
            scene: false,
        };
        let c = crop(&img, 72.0, 22.0, &cfg).unwrap();
        assert_eq!(c.dimensions(), (20, 20));
        let centre = c.get_pixel(10, 10);
        assert!(
            centre[0] > 100 && centre[1] < 40,
            "red block at the crop centre: {centre:?}"
        );
        // Near a corner, the crop pads with grey.
        let corner = crop(&img, 2.0, 2.0, &cfg).unwrap();
        assert_eq!(*corner.get_pixel(0, 0), PAD);
        assert_eq!(
            corner.get_pixel(19, 19)[0],
            0,
            "inside the image it is black"
        );
        assert!(crop(&img, f64::NAN, 1.0, &cfg).is_err());
        let t = to_tensor(&c, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[3, 20, 20]);
        // A scene crop ignores the wrist: any wrist gives the centred crop of the whole height.
        let scene = CropConfig {
            scale: 1.0,
            size: 20,
            scene: true,
        };
        let a = crop(&img, 2.0, 2.0, &scene).unwrap();
        assert_eq!(a, crop(&img, 90.0, 70.0, &scene).unwrap());
        assert_ne!(
            *a.get_pixel(0, 0),
            PAD,
            "an 80x80 centred crop of a 100x80 image needs no padding"
        );
    }
}
