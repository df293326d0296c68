//! A transform buffer fed from `/tf` and `/tf_static`, as tf2's `BufferCore` keeps one: each
//! frame has one parent; static links hold for all time, dynamic ones keep a bounded history
//! (`cache` seconds, at most [`MAX_HISTORY`] samples) and are interpolated between samples
//! (linear in translation, slerp in rotation); a lookup chains the links from both frames up to
//! their common ancestor. Lookups at time 0 use each link's newest sample; lookups outside a
//! dynamic link's history are refused (tf2's extrapolation error), never guessed.
//!
//! Crates with a tf2 buffer exist (`tf_r2r`, `tf2_rs` bind r2r / rclrs and a ROS install;
//! `transforms`, `schiebung` are middleware-independent): this one is a couple of hundred lines
//! over nalgebra, which the crate already uses, on the node's own message types, so it adds no
//! dependency, and the tf2 behaviour the node relies on (leading '/', re-parenting, refusing to
//! extrapolate, bounded memory under a flood) is tested below.

use super::pipeline::nanos;
use super::types::{TfMessage, TransformStamped};
use nalgebra::{Isometry3, Translation3};
use ros2_client::QosProfile;
use ros2_client::qos::{Durability, History, WhenFull};
use std::collections::{HashMap, VecDeque};

/// Samples kept per dynamic link at most (a flood of /tf cannot grow memory without bound).
pub const MAX_HISTORY: usize = 10_000;
/// Frames known at most; transforms naming further frames are refused.
pub const MAX_FRAMES: usize = 10_000;
/// Longest chain followed from a frame to its root (tf2's `MAX_GRAPH_DEPTH`).
const MAX_DEPTH: usize = 1000;
/// tf2's default cache time, seconds.
pub const DEFAULT_CACHE_SECS: f64 = 10.0;

/// Why a transform could not be stored or looked up.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum TfError {
    /// A frame id was empty.
    #[error("a transform has an empty frame id (parent '{parent}', child '{child}')")]
    EmptyFrame {
        /// The parent frame.
        parent: String,
        /// The child frame.
        child: String,
    },
    /// A frame was named its own parent.
    #[error("frame '{0}' cannot be its own parent")]
    SelfParent(String),
    /// A translation or rotation was not finite, or the rotation had no length.
    #[error("transform {parent} -> {child} is not finite or its quaternion is zero")]
    NotFinite {
        /// The parent frame.
        parent: String,
        /// The child frame.
        child: String,
    },
    /// More than [`MAX_FRAMES`] frames.
    #[error("transform {parent} -> {child} refused: already {MAX_FRAMES} frames known")]
    TooManyFrames {
        /// The parent frame.
        parent: String,
        /// The child frame.
        child: String,
    },
    /// A frame nobody published.
    #[error("frame '{0}' is not known to TF (nothing on /tf or /tf_static names it)")]
    UnknownFrame(String),
    /// Two frames in different trees.
    #[error("frames '{target}' and '{from}' are not connected by TF")]
    NotConnected {
        /// The frame looked up into.
        target: String,
        /// The frame looked up from.
        from: String,
    },
    /// A link has no sample near the time asked for.
    #[error(
        "transform {parent} -> {child} at {at:.3} s is outside its history [{oldest:.3}, {newest:.3}] s"
    )]
    Extrapolation {
        /// The parent frame.
        parent: String,
        /// The child frame.
        child: String,
        /// The time asked for, seconds since the epoch.
        at: f64,
        /// The oldest sample, seconds.
        oldest: f64,
        /// The newest sample, seconds.
        newest: f64,
    },
    /// The parent chain loops or is deeper than tf2 allows.
    #[error("the parent chain of '{0}' loops or is deeper than {MAX_DEPTH} frames")]
    Loop(String),
}

/// One frame's link to its parent.
#[derive(Clone, Debug)]
struct Link {
    parent: String,
    /// `Some` for a static link (from /tf_static).
    fixed: Option<Isometry3<f64>>,
    /// (stamp in ns, child-in-parent), in time order.
    history: VecDeque<(u64, Isometry3<f64>)>,
}

/// A tf2-like transform buffer.
#[derive(Clone, Debug)]
pub struct TfBuffer {
    links: HashMap<String, Link>,
    cache_ns: u64,
}

impl Default for TfBuffer {
    fn default() -> Self {
        TfBuffer::new(DEFAULT_CACHE_SECS)
    }
}

/// A frame id as tf2 stores it (a leading '/' dropped, as tf2 does).
fn strip(frame: &str) -> &str {
    frame.strip_prefix('/').unwrap_or(frame)
}

fn secs(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// The interpolation of `a` (at 0) and `b` (at 1) at `s`.
fn lerp(a: &Isometry3<f64>, b: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let t = a.translation.vector.lerp(&b.translation.vector, s);
    // slerp fails only for opposite rotations; then the nearer sample stands.
    let r = a
        .rotation
        .try_slerp(&b.rotation, s, 1e-9)
        .unwrap_or(if s < 0.5 { a.rotation } else { b.rotation });
    Isometry3::from_parts(Translation3::from(t), r)
}

impl TfBuffer {
    /// An empty buffer keeping `cache_secs` of history per dynamic link.
    pub fn new(cache_secs: f64) -> TfBuffer {
        TfBuffer {
            links: HashMap::new(),
            cache_ns: (cache_secs.max(0.0) * 1e9) as u64,
        }
    }

    /// Stores every transform of a /tf (`fixed` false) or /tf_static (`fixed` true) message;
    /// returns the errors of those refused (the others are kept).
    pub fn insert_message(&mut self, m: &TfMessage, fixed: bool) -> Vec<TfError> {
        m.transforms
            .iter()
            .filter_map(|t| self.insert(t, fixed).err())
            .collect()
    }

    /// Stores one transform: the pose of `child_frame_id` in `header.frame_id` at its stamp.
    pub fn insert(&mut self, t: &TransformStamped, fixed: bool) -> Result<(), TfError> {
        let parent = strip(&t.header.frame_id).to_string();
        let child = strip(&t.child_frame_id).to_string();
        if parent.is_empty() || child.is_empty() {
            return Err(TfError::EmptyFrame { parent, child });
        }
        if parent == child {
            return Err(TfError::SelfParent(child));
        }
        let (v, q) = (&t.transform.translation, &t.transform.rotation);
        let norm = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
        if ![v.x, v.y, v.z, q.x, q.y, q.z, q.w]
            .iter()
            .all(|x| x.is_finite())
            || norm < 1e-9
        {
            return Err(TfError::NotFinite { parent, child });
        }
        let iso = Isometry3::from(&t.transform);
        if !self.links.contains_key(&child) && self.links.len() >= MAX_FRAMES {
            return Err(TfError::TooManyFrames { parent, child });
        }
        let stamp = nanos(&t.header.stamp);
        let link = self.links.entry(child).or_insert_with(|| Link {
            parent: parent.clone(),
            fixed: None,
            history: VecDeque::new(),
        });
        // A new parent (tf2 lets a frame be re-parented) starts the link afresh.
        if link.parent != parent {
            link.parent = parent;
            link.fixed = None;
            link.history.clear();
        }
        if fixed {
            link.fixed = Some(iso);
            link.history.clear();
            return Ok(());
        }
        link.fixed = None;
        let at = link.history.partition_point(|(s, _)| *s < stamp);
        match link.history.get(at) {
            Some((s, _)) if *s == stamp => link.history[at].1 = iso,
            _ => link.history.insert(at, (stamp, iso)),
        }
        let newest = link.history.back().map_or(stamp, |(s, _)| *s);
        while link.history.len() > MAX_HISTORY
            || link
                .history
                .front()
                .is_some_and(|(s, _)| newest.saturating_sub(*s) > self.cache_ns)
        {
            link.history.pop_front();
        }
        Ok(())
    }

    /// Whether `frame` is known (as a child of some link, or as the parent of one).
    pub fn knows(&self, frame: &str) -> bool {
        let f = strip(frame);
        self.links.contains_key(f) || self.links.values().any(|l| l.parent == f)
    }

    /// The pose of `child` in its parent at `stamp_ns` (0: the newest).
    fn link_at(&self, child: &str, link: &Link, stamp_ns: u64) -> Result<Isometry3<f64>, TfError> {
        if let Some(f) = link.fixed {
            return Ok(f);
        }
        let h = &link.history;
        let (Some(first), Some(last)) = (h.front(), h.back()) else {
            return Err(TfError::UnknownFrame(child.to_string()));
        };
        if stamp_ns == 0 {
            return Ok(last.1);
        }
        if stamp_ns < first.0 || stamp_ns > last.0 {
            return Err(TfError::Extrapolation {
                parent: link.parent.clone(),
                child: child.to_string(),
                at: secs(stamp_ns),
                oldest: secs(first.0),
                newest: secs(last.0),
            });
        }
        let i = h.partition_point(|(s, _)| *s < stamp_ns);
        let (s1, b) = h[i];
        if s1 == stamp_ns || i == 0 {
            return Ok(b);
        }
        let (s0, a) = h[i - 1];
        Ok(lerp(&a, &b, (stamp_ns - s0) as f64 / (s1 - s0) as f64))
    }

    /// The chain from `frame` up to its root: (frame, pose of frame in the root) for every frame
    /// on the way, the frame itself first (identity at the root).
    fn to_root(
        &self,
        frame: &str,
        stamp_ns: u64,
    ) -> Result<Vec<(String, Isometry3<f64>)>, TfError> {
        // Frames below the root, each with its pose in its parent; composed from the top.
        let mut chain: Vec<(String, Isometry3<f64>)> = Vec::new();
        let mut f = frame.to_string();
        while let Some(link) = self.links.get(&f) {
            if chain.len() >= MAX_DEPTH || chain.iter().any(|(c, _)| *c == f) {
                return Err(TfError::Loop(frame.to_string()));
            }
            chain.push((f.clone(), self.link_at(&f, link, stamp_ns)?));
            f = link.parent.clone();
        }
        // `f` is the root; poses in the root, from the root down.
        let mut out = vec![(f, Isometry3::identity())];
        for (name, in_parent) in chain.into_iter().rev() {
            let above = out.last().expect("the root is in").1;
            out.push((name, above * in_parent));
        }
        out.reverse();
        Ok(out)
    }

    /// The pose of `source` in `target` at `stamp_ns` (0: the newest of each link): the
    /// transform that maps points in `source` to points in `target`, tf2's
    /// `lookupTransform(target, source, time)`.
    pub fn lookup(
        &self,
        target: &str,
        source: &str,
        stamp_ns: u64,
    ) -> Result<Isometry3<f64>, TfError> {
        let (target, source) = (strip(target), strip(source));
        if target == source {
            return Ok(Isometry3::identity());
        }
        for f in [target, source] {
            if !self.knows(f) {
                return Err(TfError::UnknownFrame(f.to_string()));
            }
        }
        let up_s = self.to_root(source, stamp_ns)?;
        let up_t = self.to_root(target, stamp_ns)?;
        // Both chains end at their root; connected only when it is the same one.
        let (root_s, root_t) = (&up_s.last().expect("root").0, &up_t.last().expect("root").0);
        if root_s != root_t {
            return Err(TfError::NotConnected {
                target: target.to_string(),
                from: source.to_string(),
            });
        }
        let source_in_root = up_s[0].1;
        let target_in_root = up_t[0].1;
        Ok(target_in_root.inverse() * source_in_root)
    }
}

/// The QoS the node reads /tf with: tf2_ros's `DynamicListenerQoS` (keep last 100, volatile) but
/// best effort, which matches reliable publishers (tf2's broadcasters) and best-effort ones alike.
pub fn tf_listener_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability_best_effort()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 100 })
}

/// tf2_ros's `StaticListenerQoS`: reliable, transient local, keep last 100, so the static
/// transforms published before the node started arrive too.
pub fn tf_static_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 100 })
}

/// tf2_ros's `DynamicBroadcasterQoS`: reliable, volatile, keep last 100.
pub fn tf_broadcaster_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 100 })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::pipeline::time;
    use crate::ros::types::*;
    use nalgebra::UnitQuaternion;

    fn tf(parent: &str, child: &str, ns: u64, xyz: [f64; 3], yaw: f64) -> TransformStamped {
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        TransformStamped {
            header: Header {
                stamp: time(ns),
                frame_id: parent.into(),
            },
            child_frame_id: child.into(),
            transform: Transform::from(&Isometry3::from_parts(
                Translation3::new(xyz[0], xyz[1], xyz[2]),
                q,
            )),
        }
    }

    #[test]
    fn chains_through_the_common_ancestor_and_interpolates() {
        let mut b = TfBuffer::default();
        let s = 1_000_000_000_000;
        b.insert(&tf("base_link", "camera", 0, [0.1, 0.0, 0.5], 0.0), true)
            .unwrap();
        b.insert(&tf("/base_link", "tool", s, [1.0, 0.0, 0.0], 0.0), false)
            .unwrap();
        b.insert(
            &tf("base_link", "tool", s + 1_000_000_000, [2.0, 0.0, 0.0], 1.0),
            false,
        )
        .unwrap();
        // Halfway: x 1.5, yaw 0.5 (slerp).
        let t = b.lookup("camera", "tool", s + 500_000_000).unwrap();
        assert!((t.translation.vector - nalgebra::Vector3::new(1.4, 0.0, -0.5)).norm() < 1e-9);
        assert!((t.rotation.angle() - 0.5).abs() < 1e-9);
        // The inverse lookup is the inverse.
        let back = b.lookup("tool", "camera", s + 500_000_000).unwrap();
        assert!((back * t).translation.vector.norm() < 1e-9);
        // Outside the history: refused, naming the link.
        let e = b.lookup("camera", "tool", s + 2_000_000_000).unwrap_err();
        assert!(matches!(e, TfError::Extrapolation { .. }), "{e}");
        assert!(e.to_string().contains("base_link -> tool"), "{e}");
        // Time 0: the newest.
        let t = b.lookup("base_link", "tool", 0).unwrap();
        assert!((t.translation.vector.x - 2.0).abs() < 1e-12);
        // Unknown and unconnected frames are named.
        b.insert(&tf("map", "odom", 0, [0.0; 3], 0.0), true)
            .unwrap();
        assert_eq!(
            b.lookup("camera", "elsewhere", 0).unwrap_err(),
            TfError::UnknownFrame("elsewhere".into())
        );
        assert!(matches!(
            b.lookup("camera", "odom", 0).unwrap_err(),
            TfError::NotConnected { .. }
        ));
    }

    #[test]
    fn history_is_bounded_and_bad_transforms_refused() {
        let mut b = TfBuffer::new(1.0);
        for i in 0..100u64 {
            b.insert(
                &tf("a", "b", i * 100_000_000, [i as f64, 0.0, 0.0], 0.0),
                false,
            )
            .unwrap();
        }
        // 1 s of history at 10 Hz: 11 samples.
        assert_eq!(b.links["b"].history.len(), 11);
        let mut bad = tf("a", "c", 5, [f64::NAN, 0.0, 0.0], 0.0);
        assert!(matches!(
            b.insert(&bad, false),
            Err(TfError::NotFinite { .. })
        ));
        bad.transform.translation.x = 0.0;
        bad.transform.rotation = Quaternion::default();
        assert!(matches!(
            b.insert(&bad, false),
            Err(TfError::NotFinite { .. })
        ));
        assert!(matches!(
            b.insert(&tf("a", "a", 0, [0.0; 3], 0.0), false),
            Err(TfError::SelfParent(_))
        ));
        // A loop is reported, not followed forever.
        b.insert(&tf("b", "x", 0, [0.0; 3], 0.0), true).unwrap();
        b.insert(&tf("x", "a", 0, [0.0; 3], 0.0), true).unwrap();
        assert!(matches!(
            b.lookup("x", "q", 0),
            Err(TfError::UnknownFrame(_))
        ));
        assert!(matches!(b.lookup("x", "b", 0), Err(TfError::Loop(_))));
    }
}
