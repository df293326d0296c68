//! Standard, time-parameterised messages of an answer for planners and viewers: a
//! trajectory_msgs/MultiDOFJointTrajectory of the first sample (one transform per wrist and
//! object part per frame) and a nav_msgs/Path per tracked body; and the change of frame that
//! expresses an answer (its HoiTrajectories and markers) in another frame.

use super::pipeline::{duration, nanos, time};
use super::types::*;
use nalgebra::Isometry3;

/// Joint name of the right wrist's pose in the MultiDOFJointTrajectory (and its Path topic).
pub const RIGHT_WRIST: &str = "right_wrist";
/// Joint name of the left wrist's pose.
pub const LEFT_WRIST: &str = "left_wrist";
/// Joint name of the object's base part.
pub const OBJECT_BASE: &str = "object_base";
/// Joint name of the object's moving part (articulated objects only).
pub const OBJECT_MOVING: &str = "object_moving";
/// Every body a Path may be published for, in joint-name order.
pub const BODIES: [&str; 4] = [RIGHT_WRIST, LEFT_WRIST, OBJECT_BASE, OBJECT_MOVING];

/// The topic of `body`'s Path under the `paths_topic` prefix (before namespacing).
pub fn path_topic(prefix: &str, body: &str) -> String {
    format!("{}/{body}", prefix.trim_end_matches('/'))
}

/// The tracked bodies of the first sample of `t`: (joint name, pose per frame), right wrist,
/// left wrist, object base, object moving part, each present only when the sample has it.
pub fn bodies(t: &HoiTrajectories) -> Vec<(&'static str, &[Pose])> {
    let Some(s) = t.samples.first() else {
        return Vec::new();
    };
    let mut out: Vec<(&'static str, &[Pose])> = Vec::new();
    for side in ["right", "left"] {
        if let Some(h) = s.hands.iter().find(|h| h.side == side) {
            let name = if side == "right" {
                RIGHT_WRIST
            } else {
                LEFT_WRIST
            };
            out.push((name, &h.wrist));
        }
    }
    if !s.object.base.is_empty() {
        out.push((OBJECT_BASE, &s.object.base));
    }
    if !s.object.moving.is_empty() {
        out.push((OBJECT_MOVING, &s.object.moving));
    }
    out
}

fn transform(p: &Pose) -> Transform {
    Transform {
        translation: Vector3 {
            x: p.position.x,
            y: p.position.y,
            z: p.position.z,
        },
        rotation: p.orientation.clone(),
    }
}

/// `t`'s stamp plus `f` frame periods.
fn at_frame(t: &HoiTrajectories, f: usize) -> (Duration, Time) {
    let period = nanos(&Time {
        sec: t.frame_period.sec,
        nanosec: t.frame_period.nanosec,
    });
    let offset = period.saturating_mul(f as u64);
    (
        duration(offset as f64 * 1e-9),
        time(nanos(&t.header.stamp).saturating_add(offset)),
    )
}

/// The first sample of `t` as a MultiDOFJointTrajectory: one point per frame, `time_from_start`
/// f frame periods, one transform per body (see [`bodies`]) in `t`'s frame, no velocities.
pub fn joint_trajectory(t: &HoiTrajectories) -> MultiDofJointTrajectory {
    let bodies = bodies(t);
    let frames = bodies.iter().map(|(_, p)| p.len()).min().unwrap_or(0);
    MultiDofJointTrajectory {
        header: t.header.clone(),
        joint_names: bodies.iter().map(|(n, _)| n.to_string()).collect(),
        points: (0..frames)
            .map(|f| MultiDofJointTrajectoryPoint {
                transforms: bodies.iter().map(|(_, p)| transform(&p[f])).collect(),
                velocities: Vec::new(),
                accelerations: Vec::new(),
                time_from_start: at_frame(t, f).0,
            })
            .collect(),
    }
}

/// The Path of every body in [`BODIES`] (empty for a body the first sample lacks, so a viewer
/// drops the last answer's): poses stamped with their frame's time, in `t`'s frame.
pub fn paths(t: &HoiTrajectories) -> Vec<(&'static str, NavPath)> {
    let have = bodies(t);
    BODIES
        .iter()
        .map(|name| {
            let poses = have
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, p)| {
                    p.iter()
                        .enumerate()
                        .map(|(f, pose)| PoseStamped {
                            header: Header {
                                stamp: at_frame(t, f).1,
                                frame_id: t.header.frame_id.clone(),
                            },
                            pose: pose.clone(),
                        })
                        .collect()
                })
                .unwrap_or_default();
            (
                *name,
                NavPath {
                    header: t.header.clone(),
                    poses,
                },
            )
        })
        .collect()
}

fn moved(x: &Isometry3<f64>, p: &Pose) -> Pose {
    Pose::from(&(x * Isometry3::from(p)))
}

fn moved_point(x: &Isometry3<f64>, p: &Point) -> Point {
    let q = x * nalgebra::Point3::new(p.x, p.y, p.z);
    Point {
        x: q.x,
        y: q.y,
        z: q.z,
    }
}

/// Expresses an answer given in its header's frame in `frame`, where `x` is the pose of the
/// answer's frame in `frame`: every wrist, joint and object pose of `t`, and every marker (through
/// its pose, so line and triangle points need not change). Joint rotations are relative to their
/// parent joint and stay.
pub fn express_in(frame: &str, x: &Isometry3<f64>, t: &mut HoiTrajectories, m: &mut MarkerArray) {
    t.header.frame_id = frame.to_string();
    for s in &mut t.samples {
        for h in &mut s.hands {
            h.wrist.iter_mut().for_each(|p| *p = moved(x, p));
            h.joints.iter_mut().for_each(|p| *p = moved_point(x, p));
        }
        let o = &mut s.object;
        o.base.iter_mut().for_each(|p| *p = moved(x, p));
        o.moving.iter_mut().for_each(|p| *p = moved(x, p));
    }
    for mk in &mut m.markers {
        mk.header.frame_id = frame.to_string();
        mk.pose = moved(x, &mk.pose);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn answer() -> HoiTrajectories {
        let pose = |x: f64| Pose {
            position: Point { x, y: 0.0, z: 0.0 },
            orientation: Quaternion {
                w: 1.0,
                ..Default::default()
            },
        };
        HoiTrajectories {
            header: Header {
                stamp: Time {
                    sec: 10,
                    nanosec: 900_000_000,
                },
                frame_id: "cam".into(),
            },
            frame_period: duration(0.1),
            frames: 3,
            samples: vec![HoiSample {
                hands: vec![HandTrajectory {
                    side: "right".into(),
                    wrist: (0..3).map(|f| pose(f as f64)).collect(),
                    joints: vec![Point::default(); 63],
                    ..Default::default()
                }],
                object: ObjectTrajectory {
                    base: (0..3).map(|f| pose(10.0 + f as f64)).collect(),
                    ..Default::default()
                },
                max_penetration: 0.0,
            }],
            ..Default::default()
        }
    }

    #[test]
    fn one_point_per_frame_and_a_path_per_body() {
        let t = answer();
        let j = joint_trajectory(&t);
        assert_eq!(j.joint_names, [RIGHT_WRIST, OBJECT_BASE]);
        assert_eq!(j.points.len(), 3);
        assert_eq!(
            (
                j.points[2].time_from_start.sec,
                j.points[2].time_from_start.nanosec
            ),
            (0, 200_000_000)
        );
        assert_eq!(j.points[1].transforms[1].translation.x, 11.0);
        let p = paths(&t);
        assert_eq!(p.len(), 4);
        assert_eq!(p[0].1.poses.len(), 3);
        // The last pose is stamped 0.2 s after the answer (carrying into the next second).
        assert_eq!(
            (
                p[0].1.poses[2].header.stamp.sec,
                p[0].1.poses[2].header.stamp.nanosec
            ),
            (11, 100_000_000)
        );
        assert!(p[1].1.poses.is_empty() && p[3].1.poses.is_empty());
    }

    #[test]
    fn express_in_moves_poses_joints_and_markers() {
        let mut t = answer();
        let mut m = MarkerArray {
            markers: vec![Marker {
                pose: Pose {
                    orientation: Quaternion {
                        w: 1.0,
                        ..Default::default()
                    },
                    ..Default::default()
                },
                ..Default::default()
            }],
        };
        let x = Isometry3::translation(0.0, 0.0, 1.0);
        express_in("base_link", &x, &mut t, &mut m);
        assert_eq!(t.header.frame_id, "base_link");
        assert_eq!(t.samples[0].hands[0].wrist[2].position.z, 1.0);
        assert_eq!(t.samples[0].hands[0].joints[5].z, 1.0);
        assert_eq!(t.samples[0].object.base[0].position.x, 10.0);
        assert_eq!(m.markers[0].pose.position.z, 1.0);
        assert_eq!(m.markers[0].header.frame_id, "base_link");
    }
}
