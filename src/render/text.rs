//! Text labels (an 8x8 bitmap font) and image grids, for contact sheets and previews.

use image::{Rgb, RgbImage};

/// Draws `text` with its top-left corner at `(x, y)`, each font pixel `scale` pixels wide.
pub fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: u32, colour: Rgb<u8>) {
    let mut cx = x;
    for ch in text.chars() {
        let glyph = font8x8::BASIC_UNICODE
            .get(ch as usize)
            .map_or([0u8; 8], |g| g.byte_array());
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits & (1 << col) == 0 {
                    continue;
                }
                for dy in 0..scale as i64 {
                    for dx in 0..scale as i64 {
                        let (px, py) = (
                            cx + col as i64 * scale as i64 + dx,
                            y + row as i64 * scale as i64 + dy,
                        );
                        if px >= 0
                            && py >= 0
                            && (px as u32) < img.width()
                            && (py as u32) < img.height()
                        {
                            img.put_pixel(px as u32, py as u32, colour);
                        }
                    }
                }
            }
        }
        cx += 8 * scale as i64;
    }
}

/// Lays out tiles (all the same size) in a grid with `cols` columns, each with a caption strip.
pub fn grid(tiles: &[(RgbImage, String)], cols: usize) -> RgbImage {
    let (tw, th) = tiles
        .first()
        .map_or((1, 1), |t| (t.0.width(), t.0.height()));
    let caption = 14;
    let rows = tiles.len().div_ceil(cols.max(1)).max(1);
    let mut out = RgbImage::from_pixel(
        tw * cols as u32,
        (th + caption) * rows as u32,
        Rgb([255, 255, 255]),
    );
    for (i, (tile, label)) in tiles.iter().enumerate() {
        let (c, r) = ((i % cols) as u32, (i / cols) as u32);
        let (ox, oy) = (c * tw, r * (th + caption));
        image::imageops::overlay(&mut out, tile, ox as i64, oy as i64);
        let max_chars = (tw / 8) as usize;
        let text: String = label.chars().take(max_chars).collect();
        draw_text(
            &mut out,
            ox as i64 + 2,
            (oy + th + 3) as i64,
            &text,
            1,
            Rgb([20, 20, 20]),
        );
    }
    out
}

/// `left` and `right` side by side on white, top-aligned (their heights may differ).
pub fn beside(left: &RgbImage, right: &RgbImage) -> RgbImage {
    let mut out = RgbImage::from_pixel(
        left.width() + right.width(),
        left.height().max(right.height()),
        Rgb([255, 255, 255]),
    );
    image::imageops::overlay(&mut out, left, 0, 0);
    image::imageops::overlay(&mut out, right, left.width() as i64, 0);
    out
}
