//! The vertex clusters of [`super::fast::FastHand`]: vertices grouped by the joints that skin
//! them, so that a whole group is skipped when it cannot reach an object part's box, with the
//! group's skinning weights laid out per joint and the box test over arrays.

use super::fast::{PartFrame, V3, sub};
use crate::motion::HAND_JOINTS;

/// Vertices that share their skinning joints, with how far each can lie from each joint.
pub(super) struct Cluster {
    pub(super) verts: Vec<u32>,
    /// Per joint that moves a vertex of the cluster: the joint, and the largest distance of such a
    /// vertex from that joint's posed position in any pose (rest offset plus pose blend shapes).
    pub(super) reach: Vec<(usize, f32)>,
    /// The cluster's joints in ascending order, and per joint the weight of each of `verts` (0
    /// where it does not move one): the skinning weights laid out for loops over the vertices.
    pub(super) skin: Vec<(usize, Vec<f32>)>,
}

/// Groups vertices by the joints that move them (at most 64 groups; past that by their heaviest
/// joint), with each group's reach from each of its joints. A vertex skinned by convex weights
/// lies in the convex hull of its joints' rigid motions of it, each within |rest - J_k| (plus the
/// largest pose blend offset, |R - I| entries being at most 2) of joint k's posed position; for
/// weights that are not convex, one group that is never culled.
pub(super) fn clusters(
    verts: &[V3],
    joints: &[V3; HAND_JOINTS],
    weights: &[Vec<(usize, f32)>],
    posedirs: Option<&[f32]>,
) -> Vec<Cluster> {
    let convex = weights.iter().all(|w| {
        w.iter().all(|(_, x)| *x >= 0.0)
            && (w.iter().map(|(_, x)| x).sum::<f32>() - 1.0).abs() < 1e-4
    });
    if !convex {
        let mut c = Cluster {
            verts: (0..verts.len() as u32).collect(),
            reach: (0..HAND_JOINTS).map(|k| (k, f32::INFINITY)).collect(),
            skin: Vec::new(),
        };
        c.skin = skin_weights(&c.verts, weights);
        return vec![c];
    }
    let nv3 = verts.len() * 3;
    let blend_bound = |vi: usize| -> f32 {
        posedirs.map_or(0.0, |pd| {
            (0..(HAND_JOINTS - 1) * 9)
                .map(|m| {
                    let r = &pd[m * nv3 + vi * 3..m * nv3 + vi * 3 + 3];
                    (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt()
                })
                .sum::<f32>()
                * 2.0
        })
    };
    let support = |w: &Vec<(usize, f32)>| -> u32 { w.iter().fold(0u32, |m, (k, _)| m | 1 << k) };
    let mut keys: Vec<u32> = weights.iter().map(support).collect();
    let mut distinct = keys.clone();
    distinct.sort_unstable();
    distinct.dedup();
    if distinct.len() > 64 {
        keys = weights
            .iter()
            .map(|w| {
                let top = w
                    .iter()
                    .max_by(|a, b| a.1.total_cmp(&b.1))
                    .map_or(0, |x| x.0);
                1u32 << top
            })
            .collect();
    }
    let mut groups: std::collections::BTreeMap<u32, Cluster> = Default::default();
    for (vi, key) in keys.iter().enumerate() {
        let c = groups.entry(*key).or_insert(Cluster {
            verts: Vec::new(),
            reach: Vec::new(),
            skin: Vec::new(),
        });
        c.verts.push(vi as u32);
        let b = blend_bound(vi);
        for &(k, _) in &weights[vi] {
            let d = sub(verts[vi], joints[k]);
            let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() * 1.0001 + b + 1e-5;
            match c.reach.iter_mut().find(|x| x.0 == k) {
                Some(x) => x.1 = x.1.max(r),
                None => c.reach.push((k, r)),
            }
        }
    }
    groups
        .into_values()
        .map(|mut c| {
            c.skin = skin_weights(&c.verts, weights);
            c
        })
        .collect()
}

/// Whether each of the `posed` points (one array per axis) lies inside the box of any of the
/// `live` parts: the test of [`FastHand::visit`] over arrays, which vectorises, with the same
/// arithmetic (so the same answer) as its per-vertex form, which then runs on the hits alone.
pub(super) fn any_inside(
    posed: &[Vec<f32>; 3],
    live: &[usize],
    parts: &[PartFrame],
    hit: &mut Vec<bool>,
) {
    let [px, py, pz] = posed;
    hit.clear();
    hit.resize(px.len(), false);
    crate::util::wide(
        #[inline(always)]
        || {
            for &pi in live {
                let p = &parts[pi];
                let (r, [lo, hi]) = (&p.r, p.inside);
                for (((h, x), y), z) in hit.iter_mut().zip(px).zip(py).zip(pz) {
                    let q = [x - p.t[0], y - p.t[1], z - p.t[2]];
                    let l0 = r[0] * q[0] + r[3] * q[1] + r[6] * q[2];
                    let l1 = r[1] * q[0] + r[4] * q[1] + r[7] * q[2];
                    let l2 = r[2] * q[0] + r[5] * q[1] + r[8] * q[2];
                    let inside = (l0 >= lo[0])
                        & (l0 <= hi[0])
                        & (l1 >= lo[1])
                        & (l1 <= hi[1])
                        & (l2 >= lo[2])
                        & (l2 <= hi[2]);
                    *h |= inside;
                }
            }
        },
    )
}

/// The weights of `verts` per joint that moves any of them, joints ascending ([`Cluster::skin`]).
fn skin_weights(verts: &[u32], weights: &[Vec<(usize, f32)>]) -> Vec<(usize, Vec<f32>)> {
    let mut ks: Vec<usize> = verts
        .iter()
        .flat_map(|&vi| weights[vi as usize].iter().map(|x| x.0))
        .collect();
    ks.sort_unstable();
    ks.dedup();
    ks.into_iter()
        .map(|k| {
            let w = verts
                .iter()
                .map(|&vi| {
                    weights[vi as usize]
                        .iter()
                        .find(|x| x.0 == k)
                        .map_or(0.0, |x| x.1)
                })
                .collect();
            (k, w)
        })
        .collect()
}
