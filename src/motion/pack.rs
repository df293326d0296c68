//! Packing a [`Motion`] into the model tensor `x` `(F, J, 9)` and back.
//!
//! Joint slots, in order: 16 per hand of the [`Layout`] (MANO joint order, hands in layout order),
//! then one per object part (base, moving part). Each slot holds `[6D rotation, translation]`.
//! Translations are meaningful in the hand's joint-0 slot (the wrist position) and in the object-part
//! slots; finger-joint slots carry zeros there, as in the paper's `R^{F x J x 3}` layout.
//! A slot whose hand or part the motion lacks (a single-hand motion in a bimanual layout, a rigid
//! object in an articulated layout) holds the identity rotation and zero translation and is marked
//! absent in [`Packed::present`], so losses can mask it.

use super::rotation::{rot6d_from_rotation, rot6d_to_matrix, rotation_from_rot6d};
use super::{BETAS, HAND_JOINTS, HandTrack, Motion, ObjectTrack, Side};
use candle_core::{Device, Tensor};
use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Values per joint slot: 6D rotation + 3D translation.
pub const SLOT: usize = 9;

/// Which hands and how many object parts a packed tensor has slots for.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Layout {
    /// Hands, in slot order.
    pub hands: Vec<Side>,
    /// Object parts: 0 (no object), 1 (rigid) or 2 (one articulated part).
    pub object_parts: usize,
}

impl Layout {
    /// The layout that holds exactly this motion.
    pub fn of(motion: &Motion) -> Layout {
        Layout {
            hands: motion.hands.iter().map(|h| h.side).collect(),
            object_parts: motion.object.as_ref().map_or(0, |o| o.parts.len()),
        }
    }

    /// Right hand, left hand, base and moving part: the layout that holds every case.
    pub fn full() -> Layout {
        Layout {
            hands: vec![Side::Right, Side::Left],
            object_parts: 2,
        }
    }

    /// J, the number of joint slots.
    pub fn joints(&self) -> usize {
        self.hands.len() * HAND_JOINTS + self.object_parts
    }

    /// Values per frame, J * 9.
    pub fn features(&self) -> usize {
        self.joints() * SLOT
    }

    /// The first slot of the given hand.
    pub fn hand_slot(&self, side: Side) -> Option<usize> {
        self.hands
            .iter()
            .position(|s| *s == side)
            .map(|i| i * HAND_JOINTS)
    }

    /// The slot of object part `p`.
    pub fn part_slot(&self, p: usize) -> Option<usize> {
        (p < self.object_parts).then(|| self.hands.len() * HAND_JOINTS + p)
    }

    /// Hand `side`'s local joint rotations `(N, 16, 3, 3)` and wrist position `(N, 3)` in
    /// de-standardised rows `raw` `(N, J, 9)`.
    pub fn hand_rows(&self, raw: &Tensor, side: Side) -> candle_core::Result<(Tensor, Tensor)> {
        let s = self
            .hand_slot(side)
            .ok_or_else(|| candle_core::Error::Msg(format!("the layout has no {side} hand")))?;
        let hand = raw.narrow(1, s, HAND_JOINTS)?;
        let rot = rot6d_to_matrix(&hand.narrow(2, 0, 6)?.contiguous()?)?;
        let wrist = hand.narrow(1, 0, 1)?.narrow(2, 6, 3)?.squeeze(1)?;
        Ok((rot, wrist))
    }

    /// The first `parts` object parts' rotations `(N, 3, 3)` and positions `(N, 3)` in the frame
    /// of de-standardised rows `raw` `(N, J, 9)`. In a model's rows (a normalised motion, see
    /// [`super::normalize`]) part slots hold the pose relative to the right wrist (the reference
    /// hand): R = R_w R_rel, t = R_w t_rel + wrist.
    pub fn part_poses(
        &self,
        raw: &Tensor,
        parts: usize,
    ) -> candle_core::Result<Vec<(Tensor, Tensor)>> {
        let (rot, wrist) = self.hand_rows(raw, Side::Right)?;
        let r_w = rot.narrow(1, 0, 1)?.squeeze(1)?;
        (0..parts.min(self.object_parts))
            .map(|p| {
                let slot = raw
                    .narrow(1, self.part_slot(p).expect("p < parts"), 1)?
                    .squeeze(1)?;
                let r_rel = rot6d_to_matrix(&slot.narrow(1, 0, 6)?.contiguous()?)?;
                let t_rel = slot.narrow(1, 6, 3)?;
                let t = (r_w.matmul(&t_rel.unsqueeze(2)?)?.squeeze(2)? + &wrist)?;
                Ok((r_w.matmul(&r_rel)?, t))
            })
            .collect()
    }

    /// Per value `(features,)`: whether it belongs to a trajectory slot (each hand's wrist, every
    /// object part) rather than a finger joint.
    pub fn trajectory_values(&self) -> Vec<bool> {
        (0..self.features())
            .map(|i| {
                let slot = i / SLOT;
                slot >= self.hands.len() * HAND_JOINTS || slot.is_multiple_of(HAND_JOINTS)
            })
            .collect()
    }

    /// Per-value weights `(features,)`: `w` for the trajectory values, 1 for the finger joints.
    pub fn trajectory_weights(&self, w: f32) -> Vec<f32> {
        self.trajectory_values()
            .into_iter()
            .map(|t| if t { w } else { 1.0 })
            .collect()
    }
}

/// A packed motion: `data` is `(frames, J, 9)` row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Packed {
    /// Frames F.
    pub frames: usize,
    /// The slot layout.
    pub layout: Layout,
    /// `frames * J * 9` values.
    pub data: Vec<f32>,
    /// Per slot: whether the motion has that hand or part.
    pub present: Vec<bool>,
}

impl Packed {
    /// The data as a `(F, J, 9)` f32 tensor.
    pub fn to_tensor(&self, device: &Device) -> candle_core::Result<Tensor> {
        Tensor::from_slice(
            &self.data,
            (self.frames, self.layout.joints(), SLOT),
            device,
        )
    }

    fn slot_mut(&mut self, f: usize, j: usize) -> &mut [f32] {
        let o = (f * self.layout.joints() + j) * SLOT;
        &mut self.data[o..o + SLOT]
    }

    fn slot(&self, f: usize, j: usize) -> &[f32] {
        let o = (f * self.layout.joints() + j) * SLOT;
        &self.data[o..o + SLOT]
    }
}

fn write_slot(dst: &mut [f32], r: &Rotation3<f64>, t: &Vector3<f64>) {
    for (d, v) in dst[..6].iter_mut().zip(rot6d_from_rotation(r)) {
        *d = v as f32;
    }
    for k in 0..3 {
        dst[6 + k] = t[k] as f32;
    }
}

fn read_slot(src: &[f32]) -> (Rotation3<f64>, Vector3<f64>) {
    let mut v = [0f64; 6];
    for k in 0..6 {
        v[k] = src[k] as f64;
    }
    (
        rotation_from_rot6d(&v),
        Vector3::new(src[6] as f64, src[7] as f64, src[8] as f64),
    )
}

/// Packs `motion` into `layout`. Errors if the motion has a hand or part the layout lacks.
pub fn pack(motion: &Motion, layout: &Layout) -> Result<Packed, String> {
    motion.validate()?;
    let frames = motion.frames();
    let j = layout.joints();
    let mut p = Packed {
        frames,
        layout: layout.clone(),
        data: vec![0.0; frames * j * SLOT],
        present: vec![false; j],
    };
    for f in 0..frames {
        for s in 0..j {
            write_slot(p.slot_mut(f, s), &Rotation3::identity(), &Vector3::zeros());
        }
    }
    for h in &motion.hands {
        let base = layout
            .hand_slot(h.side)
            .ok_or_else(|| format!("layout has no slot for the {} hand", h.side))?;
        p.present[base..base + HAND_JOINTS]
            .iter_mut()
            .for_each(|x| *x = true);
        for f in 0..frames {
            for k in 0..HAND_JOINTS {
                let t = if k == 0 { h.wrist[f] } else { Vector3::zeros() };
                write_slot(p.slot_mut(f, base + k), &h.rotations[f][k], &t);
            }
        }
    }
    if let Some(o) = &motion.object {
        for (pi, part) in o.parts.iter().enumerate() {
            let s = layout
                .part_slot(pi)
                .ok_or_else(|| format!("layout has no slot for object part {pi}"))?;
            p.present[s] = true;
            for (f, pose) in part.iter().enumerate() {
                write_slot(
                    p.slot_mut(f, s),
                    &pose.rotation.to_rotation_matrix(),
                    &pose.translation.vector,
                );
            }
        }
    }
    Ok(p)
}

/// What [`unpack`] needs besides the tensor: which slots hold a hand or part, betas, frame rate.
#[derive(Clone, Debug)]
pub struct UnpackInfo<'a> {
    /// Per slot presence, as in [`Packed::present`].
    pub present: &'a [bool],
    /// Betas per layout hand (the tensor does not carry shape).
    pub betas: &'a [[f64; BETAS]],
    /// Frames per second.
    pub fps: f64,
}

/// Unpacks `(F, J, 9)` data back into a motion with the hands and parts marked present.
pub fn unpack(
    data: &[f32],
    frames: usize,
    layout: &Layout,
    info: &UnpackInfo,
) -> Result<Motion, String> {
    let j = layout.joints();
    if data.len() != frames * j * SLOT {
        return Err(format!(
            "packed data has {} values, expected {frames} x {j} x {SLOT}",
            data.len()
        ));
    }
    if info.present.len() != j {
        return Err(format!(
            "presence mask has {} slots, expected {j}",
            info.present.len()
        ));
    }
    let p = Packed {
        frames,
        layout: layout.clone(),
        data: data.to_vec(),
        present: info.present.to_vec(),
    };
    let mut hands = Vec::new();
    for (hi, side) in layout.hands.iter().enumerate() {
        let base = hi * HAND_JOINTS;
        if !info.present[base] {
            continue;
        }
        let mut rotations = Vec::with_capacity(frames);
        let mut wrist = Vec::with_capacity(frames);
        for f in 0..frames {
            let mut rs = [Rotation3::identity(); HAND_JOINTS];
            for (k, r) in rs.iter_mut().enumerate() {
                let (rot, t) = read_slot(p.slot(f, base + k));
                *r = rot;
                if k == 0 {
                    wrist.push(t);
                }
            }
            rotations.push(rs);
        }
        let betas = *info.betas.get(hi).unwrap_or(&[0.0; BETAS]);
        hands.push(HandTrack {
            side: *side,
            rotations,
            wrist,
            betas,
        });
    }
    let mut parts = Vec::new();
    for pi in 0..layout.object_parts {
        let s = layout.part_slot(pi).expect("pi < object_parts");
        if !info.present[s] {
            continue;
        }
        parts.push(
            (0..frames)
                .map(|f| {
                    let (r, t) = read_slot(p.slot(f, s));
                    Isometry3::from_parts(
                        Translation3::from(t),
                        UnitQuaternion::from_rotation_matrix(&r),
                    )
                })
                .collect(),
        );
    }
    let object = (!parts.is_empty()).then_some(ObjectTrack { parts });
    Ok(Motion {
        fps: info.fps,
        hands,
        object,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    #[test]
    fn trajectory_weights_cover_wrists_and_object_parts() {
        let w = Layout::full().trajectory_weights(4.0);
        assert_eq!(w.len(), 34 * SLOT);
        let slot = |s: usize| w[s * SLOT..(s + 1) * SLOT].to_vec();
        for s in [0, 16, 32, 33] {
            assert_eq!(slot(s), vec![4.0; SLOT], "slot {s}");
        }
        for s in [1, 15, 17, 31] {
            assert_eq!(slot(s), vec![1.0; SLOT], "slot {s}");
        }
    }

    use super::*;

    #[test]
    fn hand_rows_and_part_poses_decode_packed_rows() {
        let m = test_motion(&[Side::Right, Side::Left], 2, 3);
        let layout = Layout::full();
        let raw = pack(&m, &layout).unwrap().to_tensor(&Device::Cpu).unwrap();
        let close = |t: &Tensor, want: &[f64], what: &str| {
            let got: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(got.len(), want.len(), "{what}");
            for (g, w) in got.iter().zip(want) {
                assert!((*g as f64 - w).abs() < 1e-5, "{what}: {got:?} vs {want:?}");
            }
        };
        for (h, side) in [(0, Side::Right), (1, Side::Left)] {
            let (rot, wrist) = layout.hand_rows(&raw, side).unwrap();
            let track = &m.hands[h];
            let want: Vec<f64> = (0..3)
                .flat_map(|f| {
                    track.rotations[f]
                        .iter()
                        .flat_map(|r| r.matrix().transpose().iter().copied().collect::<Vec<_>>())
                })
                .collect();
            close(&rot, &want, "rotations");
            let want: Vec<f64> = (0..3)
                .flat_map(|f| track.wrist[f].iter().copied())
                .collect();
            close(&wrist, &want, "wrist");
        }
        // The object slots read as poses relative to the right wrist.
        let poses = layout.part_poses(&raw, 5).unwrap();
        assert_eq!(poses.len(), 2, "capped at the layout's parts");
        let right = &m.hands[0];
        for (p, (r, t)) in poses.iter().enumerate() {
            let world: Vec<Isometry3<f64>> = (0..3)
                .map(|f| {
                    let w = Isometry3::from_parts(
                        Translation3::from(right.wrist[f]),
                        UnitQuaternion::from_rotation_matrix(&right.rotations[f][0]),
                    );
                    w * m.object.as_ref().unwrap().parts[p][f]
                })
                .collect();
            let want: Vec<f64> = world
                .iter()
                .flat_map(|i| {
                    let m = i.rotation.to_rotation_matrix();
                    m.matrix().transpose().iter().copied().collect::<Vec<_>>()
                })
                .collect();
            close(r, &want, "part rotation");
            let want: Vec<f64> = world
                .iter()
                .flat_map(|i| i.translation.vector.iter().copied())
                .collect();
            close(t, &want, "part position");
        }
        let one = Layout {
            hands: vec![Side::Left],
            object_parts: 1,
        };
        assert!(one.hand_rows(&raw, Side::Right).is_err());
    }

    /// A deterministic motion with the given hands and object parts, for tests across the crate.
    pub fn test_motion(sides: &[Side], parts: usize, frames: usize) -> Motion {
        let rnd = |i: usize| ((i as f64 * 12.9898).sin() * 43758.5453).fract();
        let mut n = 0usize;
        let mut next = || {
            n += 1;
            rnd(n)
        };
        let hands = sides
            .iter()
            .map(|&side| {
                let mut rotations = Vec::new();
                let mut wrist = Vec::new();
                for _ in 0..frames {
                    let mut rs = [Rotation3::identity(); HAND_JOINTS];
                    for r in rs.iter_mut() {
                        *r =
                            Rotation3::from_scaled_axis(Vector3::new(next(), next(), next()) * 2.0);
                    }
                    rotations.push(rs);
                    wrist.push(Vector3::new(next(), next(), next()) * 0.5);
                }
                let mut betas = [0.0; BETAS];
                betas.iter_mut().for_each(|b| *b = next());
                HandTrack {
                    side,
                    rotations,
                    wrist,
                    betas,
                }
            })
            .collect();
        let object = (parts > 0).then(|| ObjectTrack {
            parts: (0..parts)
                .map(|_| {
                    (0..frames)
                        .map(|_| {
                            Isometry3::new(
                                Vector3::new(next(), next(), next()),
                                Vector3::new(next(), next(), next()) * 2.0,
                            )
                        })
                        .collect()
                })
                .collect(),
        });
        Motion {
            fps: 30.0,
            hands,
            object,
        }
    }

    pub fn assert_motion_close(a: &Motion, b: &Motion, tol: f64) {
        assert_eq!(a.hands.len(), b.hands.len());
        for (ha, hb) in a.hands.iter().zip(&b.hands) {
            assert_eq!(ha.side, hb.side);
            for f in 0..ha.wrist.len() {
                assert!(
                    (ha.wrist[f] - hb.wrist[f]).abs().max() < tol,
                    "wrist frame {f}"
                );
                for k in 0..HAND_JOINTS {
                    let d = (ha.rotations[f][k].matrix() - hb.rotations[f][k].matrix())
                        .abs()
                        .max();
                    assert!(d < tol, "rotation frame {f} joint {k}: {d}");
                }
            }
        }
        assert_eq!(a.object.is_some(), b.object.is_some());
        if let (Some(oa), Some(ob)) = (&a.object, &b.object) {
            assert_eq!(oa.parts.len(), ob.parts.len());
            for (pa, pb) in oa.parts.iter().zip(&ob.parts) {
                for (x, y) in pa.iter().zip(pb) {
                    assert!((x.to_homogeneous() - y.to_homogeneous()).abs().max() < tol);
                }
            }
        }
    }

    #[test]
    fn pack_roundtrip_every_case() {
        let cases: &[(&[Side], usize)] = &[
            (&[Side::Right], 1),
            (&[Side::Right], 2),
            (&[Side::Right, Side::Left], 1),
            (&[Side::Right, Side::Left], 2),
            (&[Side::Left], 1),
            (&[Side::Right], 0),
        ];
        for &(sides, parts) in cases {
            let m = test_motion(sides, parts, 7);
            for layout in [Layout::of(&m), Layout::full()] {
                let p = pack(&m, &layout).unwrap();
                assert_eq!(p.data.len(), 7 * layout.joints() * SLOT);
                let betas: Vec<[f64; BETAS]> = layout
                    .hands
                    .iter()
                    .map(|s| m.hand(*s).map_or([0.0; BETAS], |h| h.betas))
                    .collect();
                let info = UnpackInfo {
                    present: &p.present,
                    betas: &betas,
                    fps: 30.0,
                };
                let back = unpack(&p.data, p.frames, &layout, &info).unwrap();
                let mut expect = m.clone();
                for h in &mut expect.hands {
                    h.betas = m.hand(h.side).unwrap().betas;
                }
                // Unpacking orders hands by layout; the test motions already list right first.
                assert_motion_close(&back, &expect, 1e-6);
                // The f32 storage keeps betas exact only through `info`; check hands' betas made it.
                for h in &back.hands {
                    assert_eq!(h.betas, m.hand(h.side).unwrap().betas);
                }
                let t = p.to_tensor(&Device::Cpu).unwrap();
                assert_eq!(t.dims(), &[7, layout.joints(), SLOT]);
            }
        }
    }

    #[test]
    fn pack_rejects_missing_slots_and_bad_lengths() {
        let m = test_motion(&[Side::Right, Side::Left], 2, 3);
        let small = Layout {
            hands: vec![Side::Right],
            object_parts: 2,
        };
        assert!(pack(&m, &small).unwrap_err().contains("left"));
        let no_part = Layout {
            hands: vec![Side::Right, Side::Left],
            object_parts: 1,
        };
        assert!(pack(&m, &no_part).unwrap_err().contains("part 1"));
        let mut bad = m.clone();
        bad.hands[1].wrist.pop();
        assert!(pack(&bad, &Layout::full()).is_err());
        let info = UnpackInfo {
            present: &[true; 34],
            betas: &[],
            fps: 30.0,
        };
        assert!(unpack(&[0.0; 10], 3, &Layout::full(), &info).is_err());
    }
}
