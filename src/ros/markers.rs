//! RViz / Foxglove markers of a sample: the hand skeletons and the object at a few keyframes,
//! coloured from blue (now) to red (the last frame).
//!
//! The object is drawn compactly, since a MarkerArray is sent with every answer: where the
//! retrieved part mesh is a file on disk, each keyframe is a MESH_RESOURCE marker naming it by an
//! absolute `file://` URI (RViz loads OBJ through assimp; Foxglove loads local files); otherwise
//! the part's triangles go once, at the first keyframe, and later keyframes draw its bounding box
//! as a line list. Without a mesh each part is a 5 cm cube.

use super::types::*;
use crate::geometry::mesh::Mesh;
use crate::motion::Motion;
use std::path::PathBuf;

/// Parent of each of the 21 OpenPose joints (the wrist has none).
const OPENPOSE_PARENT: [usize; 21] = [
    0, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19,
];
/// Marker types and actions of visualization_msgs/Marker.
const CUBE: i32 = 1;
const LINE_LIST: i32 = 5;
const MESH_RESOURCE: i32 = 10;
const TRIANGLE_LIST: i32 = 11;
const DELETEALL: i32 = 3;

fn colour(s: f64, alpha: f32) -> ColorRgba {
    ColorRgba {
        r: s as f32,
        g: 0.25,
        b: (1.0 - s) as f32,
        a: alpha,
    }
}

fn point(v: &nalgebra::Vector3<f64>) -> Point {
    Point {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn identity() -> Pose {
    Pose {
        orientation: Quaternion {
            w: 1.0,
            ..Default::default()
        },
        ..Default::default()
    }
}

/// The 12 edges of `part`'s axis-aligned bounding box, as line-list point pairs (part frame).
fn box_edges(part: &Mesh) -> Vec<Point> {
    let Some(first) = part.vertices.first() else {
        return Vec::new();
    };
    let (lo, hi) = part
        .vertices
        .iter()
        .fold((*first, *first), |(lo, hi), v| (lo.inf(v), hi.sup(v)));
    let corner = |i: usize| Point {
        x: if i & 1 == 0 { lo.x } else { hi.x },
        y: if i & 2 == 0 { lo.y } else { hi.y },
        z: if i & 4 == 0 { lo.z } else { hi.z },
    };
    // Corners differing in one bit share an edge.
    (0..8)
        .flat_map(|i| [1, 2, 4].map(move |b| (i, i | b)))
        .filter(|(i, j)| i != j)
        .flat_map(|(i, j)| [corner(i), corner(j)])
        .collect()
}

/// The markers of the first motion, whose posed 21 joints are `joints[hand][frame]`: a DELETEALL,
/// then per keyframe one skeleton line list per hand and one marker per object part.
/// `mesh_files[part]` is the absolute path of the part's mesh file when it exists on disk (then
/// the part is a MESH_RESOURCE marker); parts without one send their triangles once.
pub fn markers(
    header: &Header,
    motions: &[Motion],
    joints: &[Vec<Vec<[f64; 3]>>],
    mesh: &[Mesh],
    mesh_files: &[Option<PathBuf>],
    keyframes: usize,
) -> MarkerArray {
    let mut out = vec![Marker {
        header: header.clone(),
        ns: "sight".into(),
        action: DELETEALL,
        pose: identity(),
        ..Default::default()
    }];
    let Some(m) = motions.first() else {
        return MarkerArray { markers: out };
    };
    let frames = m.frames();
    if frames == 0 || keyframes == 0 {
        return MarkerArray { markers: out };
    }
    let keys: Vec<usize> = (0..keyframes)
        .map(|i| {
            if keyframes == 1 {
                0
            } else {
                i * (frames - 1) / (keyframes - 1)
            }
        })
        .collect();
    // Triangles of the parts that have no mesh file (the others never need them).
    let tris: Vec<Vec<Point>> = mesh
        .iter()
        .enumerate()
        .map(|(pi, part)| {
            if mesh_files.get(pi).is_some_and(Option::is_some) {
                return Vec::new();
            }
            part.faces
                .iter()
                .flat_map(|f| f.iter().map(|&i| point(&part.vertices[i as usize])))
                .collect()
        })
        .collect();
    let mut id = 0;
    for (k, &f) in keys.iter().enumerate() {
        let s = if keys.len() > 1 {
            k as f64 / (keys.len() - 1) as f64
        } else {
            0.0
        };
        for (hi, hand) in joints.iter().enumerate() {
            let js = &hand[f];
            let points = (1..21)
                .flat_map(|j| [js[OPENPOSE_PARENT[j]], js[j]])
                .map(|p| Point {
                    x: p[0],
                    y: p[1],
                    z: p[2],
                })
                .collect();
            out.push(Marker {
                header: header.clone(),
                ns: format!("sight/hand{hi}"),
                id,
                r#type: LINE_LIST,
                pose: identity(),
                scale: Vector3 {
                    x: 0.004,
                    ..Default::default()
                },
                color: colour(s, 1.0),
                points,
                ..Default::default()
            });
            id += 1;
        }
        if let Some(o) = &m.object {
            for (pi, part) in o.parts.iter().enumerate() {
                let mut mk = Marker {
                    header: header.clone(),
                    ns: format!("sight/object{pi}"),
                    id,
                    pose: Pose::from(&part[f]),
                    color: colour(s, 0.5),
                    ..Default::default()
                };
                let unit = Vector3 {
                    x: 1.0,
                    y: 1.0,
                    z: 1.0,
                };
                match (mesh_files.get(pi).cloned().flatten(), tris.get(pi)) {
                    (Some(file), _) => {
                        mk.r#type = MESH_RESOURCE;
                        mk.scale = unit;
                        mk.mesh_resource = format!("file://{}", file.display());
                        mk.mesh_use_embedded_materials = false;
                    }
                    (None, Some(t)) if k == 0 => {
                        mk.r#type = TRIANGLE_LIST;
                        mk.scale = unit;
                        mk.points = t.clone();
                    }
                    (None, Some(_)) => {
                        mk.r#type = LINE_LIST;
                        mk.scale = Vector3 {
                            x: 0.002,
                            ..Default::default()
                        };
                        mk.color = colour(s, 1.0);
                        mk.points = box_edges(&mesh[pi]);
                    }
                    (None, None) => {
                        mk.r#type = CUBE;
                        mk.scale = Vector3 {
                            x: 0.05,
                            y: 0.05,
                            z: 0.05,
                        };
                    }
                }
                out.push(mk);
                id += 1;
            }
        }
    }
    MarkerArray { markers: out }
}
