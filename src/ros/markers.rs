//! RViz / Foxglove markers of a sample: the hand skeletons and the object at a few keyframes,
//! coloured from blue (now) to red (the last frame).
//!
//! Each answer's array replaces the last one's exactly in both viewers: it starts with a
//! DELETEALL whose `ns` is empty, which RViz 2 (`MarkerCommon::processMessage`) and Foxglove
//! (`TopicMarkers`, DELETEALL) both read as "every marker of this topic" (a non-empty `ns` would
//! delete only that namespace), then adds markers under stable keys: namespace `sight/hand<i>` or
//! `sight/object<part>`, id the keyframe's index, each (ns, id) once (RViz flags duplicates).
//!
//! The object is drawn without any file reference, so a viewer on another machine draws it: the
//! retrieved part's triangles go once, as a TRIANGLE_LIST at the first keyframe, in the part's own
//! frame with the keyframe's part pose (both viewers apply a marker's pose the same way, and a
//! triangle list has no up-axis convention, unlike Foxglove's Y-up default for OBJ/STL meshes);
//! later keyframes draw the part's bounding box as a line list. Without a mesh each part is a 5 cm
//! cube.

use super::types::*;
use crate::geometry::mesh::Mesh;
use crate::motion::Motion;

/// Parent of each of the 21 OpenPose joints (the wrist has none).
const OPENPOSE_PARENT: [usize; 21] = [
    0, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19,
];
/// Marker types and actions of visualization_msgs/Marker.
const CUBE: i32 = 1;
const LINE_LIST: i32 = 5;
const TRIANGLE_LIST: i32 = 11;
/// The DELETEALL action.
pub const DELETEALL: i32 = 3;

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

/// The markers of the first motion, whose posed 21 joints are `joints[hand][frame]`: a DELETEALL
/// of the topic, then per keyframe one skeleton line list per hand and one marker per object part
/// (`mesh[part]`'s triangles at the first keyframe, its bounding box later, a cube without mesh).
pub fn markers(
    header: &Header,
    motions: &[Motion],
    joints: &[Vec<Vec<[f64; 3]>>],
    mesh: &[Mesh],
    keyframes: usize,
) -> MarkerArray {
    let mut out = vec![Marker {
        header: header.clone(),
        // Empty: every marker of the topic, in RViz 2 and Foxglove alike.
        ns: String::new(),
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
    for (k, &f) in keys.iter().enumerate() {
        let s = if keys.len() > 1 {
            k as f64 / (keys.len() - 1) as f64
        } else {
            0.0
        };
        let id = k as i32;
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
                match mesh.get(pi).filter(|p| !p.faces.is_empty()) {
                    Some(p) if k == 0 => {
                        mk.r#type = TRIANGLE_LIST;
                        mk.scale = Vector3 {
                            x: 1.0,
                            y: 1.0,
                            z: 1.0,
                        };
                        mk.points = p
                            .faces
                            .iter()
                            .flat_map(|f| f.iter().filter_map(|&i| p.vertices.get(i as usize)))
                            .map(point)
                            .collect();
                    }
                    Some(p) => {
                        mk.r#type = LINE_LIST;
                        mk.scale = Vector3 {
                            x: 0.002,
                            ..Default::default()
                        };
                        mk.color = colour(s, 1.0);
                        mk.points = box_edges(p);
                    }
                    None => {
                        mk.r#type = CUBE;
                        mk.scale = Vector3 {
                            x: 0.05,
                            y: 0.05,
                            z: 0.05,
                        };
                    }
                }
                out.push(mk);
            }
        }
    }
    MarkerArray { markers: out }
}
