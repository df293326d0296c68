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
    let cam = Camera {
        intrinsics,
        pose: Isometry3::identity(),
    };
    let look = Look {
        light: Vector3::new(0.3, -1.0, -0.6),
        ambient: 0.35,
        ground: None,
        checker: 0.0,
        sky: ([0.95, 0.95, 0.97], [0.85, 0.86, 0.9]),
    };
    let n = motion.frames();
    let mut tiles = Vec::new();
    for i in 0..count.max(1) {
        let f = if count <= 1 {
            0
        } else {
            i * (n - 1) / (count - 1)
        };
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
    Ok(super::text::grid(&tiles, tiles.len()))
}
