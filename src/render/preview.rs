//! Previews of a motion: frames rendered side by side from the image's camera, so a person can look
//! at what a dataset sequence or a generated trajectory does.

use super::{Camera, Drawable, Intrinsics, Look, render};
use crate::geometry::mesh::Mesh;
use crate::hand::HandModel;
use crate::motion::{Motion, Side};
use anyhow::Result;
use image::RgbImage;
use nalgebra::{Isometry3, Vector3};

/// Posed meshes of every hand of `motion` at the given frames (all when None), in the motion's own
/// frame: `out[i]` holds the hands of the i-th requested frame.
pub fn hand_meshes(
    motion: &Motion,
    frames: Option<&[usize]>,
    right: &HandModel,
    left: &HandModel,
) -> Result<Vec<Vec<Mesh>>> {
    let all: Vec<usize> = (0..motion.frames()).collect();
    let frames = frames.unwrap_or(&all);
    let mut out = vec![Vec::new(); frames.len()];
    for h in &motion.hands {
        let model = if h.side == Side::Right { right } else { left };
        let v: Vec<f64> = model
            .forward_track(h, Some(frames))?
            .vertices
            .flatten_all()?
            .to_vec1()?;
        for (frame, chunk) in out.iter_mut().zip(v.chunks_exact(model.num_vertices() * 3)) {
            let vertices = chunk
                .chunks_exact(3)
                .map(|c| Vector3::new(c[0], c[1], c[2]))
                .collect();
            frame.push(Mesh {
                vertices,
                faces: model.faces.clone(),
                components: model.components.clone(),
            });
        }
    }
    Ok(out)
}

/// Renders `count` evenly spaced frames of `motion` (poses in the camera optical frame of
/// `intrinsics`) into one strip, with the object's part meshes if given.
pub fn strip(
    motion: &Motion,
    object_parts: &[Mesh],
    intrinsics: Intrinsics,
    count: usize,
    right: &HandModel,
    left: &HandModel,
) -> Result<RgbImage> {
    let tiles = tiles(motion, object_parts, intrinsics, count, right, left)?;
    Ok(super::text::grid(&tiles, tiles.len()))
}

/// `overlay` (a [`super::overlay::overlay`] panel) beside six frames of `motion` (poses in the
/// camera optical frame of `intrinsics`) in two rows of three, each tile half the panel's width so
/// that the frames fill the panel's height instead of one long strip beside it.
pub fn beside_overlay(
    overlay: &RgbImage,
    motion: &Motion,
    object_parts: &[Mesh],
    intrinsics: Intrinsics,
    right: &HandModel,
    left: &HandModel,
) -> Result<RgbImage> {
    let k = intrinsics;
    let s = (overlay.width() / 2).max(16) as f64 / k.width.max(1) as f64;
    let k = Intrinsics {
        fx: k.fx * s,
        fy: k.fy * s,
        cx: k.cx * s,
        cy: k.cy * s,
        width: ((k.width as f64 * s).round() as u32).max(1),
        height: ((k.height as f64 * s).round() as u32).max(1),
    };
    let tiles = tiles(motion, object_parts, k, 6, right, left)?;
    Ok(super::text::beside(overlay, &super::text::grid(&tiles, 3)))
}

/// Like [`strip`], led by the motion's first frame drawn over `first_image` (the sample's real
/// conditioning image, scaled to `intrinsics`), half transparent, with the wrists marked: the
/// picture that shows whether a conversion put the hand and object where the photo has them.
pub fn strip_over_image(
    motion: &Motion,
    object_parts: &[Mesh],
    intrinsics: Intrinsics,
    first_image: &RgbImage,
    count: usize,
    right: &HandModel,
    left: &HandModel,
) -> Result<RgbImage> {
    let cam = Camera {
        intrinsics,
        pose: Isometry3::identity(),
    };
    let meshes = frame_meshes(motion, object_parts, 0, right, left)?;
    let d: Vec<Drawable> = meshes
        .iter()
        .map(|(m, c)| Drawable {
            mesh: m,
            colour: *c,
        })
        .collect();
    let mut over = super::render_over(&cam, &look(), &d, first_image, 0.55);
    for h in &motion.hands {
        if let Some((u, v)) = intrinsics.project(&h.wrist[0]) {
            mark(&mut over, u, v, image::Rgb([255, 30, 30]));
        }
    }
    let mut all = vec![(over, "first image, frame 0".to_string())];
    all.extend(tiles(motion, object_parts, intrinsics, count, right, left)?);
    Ok(super::text::grid(&all, all.len()))
}

/// A small cross at pixel (u, v).
fn mark(img: &mut RgbImage, u: f64, v: f64, c: image::Rgb<u8>) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x, y) = (u.round() as i64, v.round() as i64);
    for d in -4i64..=4 {
        for (px, py) in [(x + d, y), (x, y + d)] {
            if (0..w).contains(&px) && (0..h).contains(&py) {
                img.put_pixel(px as u32, py as u32, c);
            }
        }
    }
}

/// The object parts (blue) and hands (skin) of one frame, posed.
fn frame_meshes(
    motion: &Motion,
    object_parts: &[Mesh],
    f: usize,
    right: &HandModel,
    left: &HandModel,
) -> Result<Vec<(Mesh, [f64; 3])>> {
    let mut meshes: Vec<(Mesh, [f64; 3])> = Vec::new();
    if let Some(o) = &motion.object {
        for (p, m) in object_parts.iter().enumerate() {
            if let Some(track) = o.parts.get(p) {
                meshes.push((m.transformed(&track[f]), [0.3, 0.55, 0.85]));
            }
        }
    }
    for m in hand_meshes(motion, Some(&[f]), right, left)?.remove(0) {
        meshes.push((m, [0.9, 0.72, 0.6]));
    }
    Ok(meshes)
}

fn look() -> Look {
    Look {
        light: Vector3::new(0.3, -1.0, -0.6),
        ambient: 0.35,
        ground: None,
        checker: 0.0,
        sky: ([0.95, 0.95, 0.97], [0.85, 0.86, 0.9]),
    }
}

fn tiles(
    motion: &Motion,
    object_parts: &[Mesh],
    intrinsics: Intrinsics,
    count: usize,
    right: &HandModel,
    left: &HandModel,
) -> Result<Vec<(RgbImage, String)>> {
    let cam = Camera {
        intrinsics,
        pose: Isometry3::identity(),
    };
    let look = look();
    let n = motion.frames();
    let mut tiles = Vec::new();
    for i in 0..count.max(1) {
        let f = if count <= 1 {
            0
        } else {
            i * (n - 1) / (count - 1)
        };
        let meshes = frame_meshes(motion, object_parts, f, right, left)?;
        let d: Vec<Drawable> = meshes
            .iter()
            .map(|(m, c)| Drawable {
                mesh: m,
                colour: *c,
            })
            .collect();
        tiles.push((
            render(&cam, &look, &d),
            format!("frame {f} ({:.1} s)", f as f64 / motion.fps),
        ));
    }
    Ok(tiles)
}
