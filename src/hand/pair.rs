//! The two hand models one run uses (right and left), loaded once from `--mano DIR|FILE` or the
//! built-in pair, with the [`HandModelId`] that datasets and checkpoints are checked against.

use super::model_id::{HandModelId, ManoFiles, require_same};
use super::{HandModel, HandSource};
use crate::motion::{HAND_JOINTS, Side};
use anyhow::{Result, anyhow};
use candle_core::{DType, Device, Tensor};
use std::path::Path;

/// A right and a left hand model and where they came from.
#[derive(Clone, Debug)]
pub struct HandPair {
    /// Which model this is (recorded in datasets and checkpoints).
    pub id: HandModelId,
    /// The right hand (f64).
    pub right: HandModel,
    /// The left hand (f64).
    pub left: HandModel,
}

impl HandPair {
    /// The built-in right and left hands.
    pub fn builtin() -> HandPair {
        HandPair {
            id: HandModelId::Builtin,
            right: super::builtin::builtin(Side::Right),
            left: super::builtin::builtin(Side::Left),
        }
    }

    /// The hands of `--mano DIR|FILE`, or the built-in pair without it. A directory gives
    /// `MANO_RIGHT.pkl` and `MANO_LEFT.pkl`; one file gives the hand its name says (right unless the
    /// name says left) and that hand's mirror image as the other.
    pub fn load(mano: Option<&Path>) -> Result<HandPair> {
        let Some(path) = mano else {
            return Ok(HandPair::builtin());
        };
        let files = ManoFiles::resolve(path)?;
        let id = files.id()?;
        let (right, left) = match &files.left {
            Some(l) => {
                let right = super::mano::load(&files.right, Side::Right, true)?;
                let mut left = super::mano::load(l, Side::Left, true)?;
                // The released MANO_LEFT.pkl lacks the mirrored x of its shape blend shapes
                // (smplx issue 48); the converters pose left wrists with the fixed model, so must we.
                crate::data::converters::mano_pair::fix_left_shapedirs(&mut left, &right)?;
                (right, left)
            }
            None => {
                let name = files
                    .right
                    .file_name()
                    .and_then(|n| n.to_str())
                    .unwrap_or("")
                    .to_ascii_lowercase();
                if name.contains("left") && !name.contains("right") {
                    let l = super::mano::load(&files.right, Side::Left, true)?;
                    (l.mirrored()?, l)
                } else {
                    let r = super::mano::load(&files.right, Side::Right, true)?;
                    let l = r.mirrored()?;
                    (r, l)
                }
            }
        };
        tracing::info!("hand model: {id}");
        Ok(HandPair { id, right, left })
    }

    /// The model of one side.
    pub fn side(&self, side: Side) -> &HandModel {
        match side {
            Side::Right => &self.right,
            Side::Left => &self.left,
        }
    }

    /// A copy with both models in `dtype` on the CPU (guidance works in f32).
    pub fn to(&self, dtype: DType) -> Result<HandPair> {
        Ok(HandPair {
            id: self.id.clone(),
            right: self.right.to(dtype, &Device::Cpu)?,
            left: self.left.to(dtype, &Device::Cpu)?,
        })
    }

    /// Refuses a dataset made with another hand model; `what` names it ("the dataset data/h2o").
    pub fn require(&self, what: &str, other: &HandModelId) -> Result<()> {
        require_same((what, other), (&self.describe_source(), &self.id))
    }

    /// Where this pair came from, for mismatch messages.
    pub fn describe_source(&self) -> String {
        match &self.id {
            HandModelId::Builtin => "this run (no --mano)".into(),
            HandModelId::Mano { .. } => "--mano".into(),
        }
    }
}

impl HandModel {
    /// The mirror image of this hand in the canonical frame's x = 0 plane (MANO's left and right
    /// hands are mirror images in x): vertices, shape and pose blend shapes mirrored, faces
    /// reversed so they still face outward. A pose `(ax, ay, az)` of one gives the mirrored mesh
    /// when given as `(ax, -ay, -az)` to the other.
    pub fn mirrored(&self) -> Result<HandModel> {
        let dev = self.v_template.device();
        let v = self.num_vertices();
        let s = [-1.0f64, 1.0, 1.0];
        let sx = Tensor::new(&s, dev)?.to_dtype(self.dtype())?;
        let v_template = self.v_template.broadcast_mul(&sx)?;
        let per_value = sx.repeat(v)?; // (V*3): the x value of each vertex negated
        let shapedirs = self.shapedirs.broadcast_mul(&per_value)?;
        // A pose feature (R - I)_ij of one hand is s_i s_j times the mirrored hand's, and the
        // offset it makes is mirrored too: P'_ij = s_i s_j s_c P_ij.
        let posedirs = match &self.posedirs {
            None => None,
            Some(p) => {
                let rows: Vec<f64> = (0..(HAND_JOINTS - 1) * 9)
                    .map(|r| s[(r % 9) / 3] * s[r % 3])
                    .collect();
                let rows = Tensor::from_vec(rows, ((HAND_JOINTS - 1) * 9, 1), dev)?
                    .to_dtype(self.dtype())?;
                Some(p.broadcast_mul(&rows)?.broadcast_mul(&per_value)?)
            }
        };
        let mut hands_mean = self.hands_mean.clone();
        for j in hands_mean.chunks_exact_mut(3) {
            j[1] = -j[1];
            j[2] = -j[2];
        }
        let side = match self.side {
            Side::Right => Side::Left,
            Side::Left => Side::Right,
        };
        let source = match &self.source {
            HandSource::Mano(p) => HandSource::Mano(p.clone()),
            HandSource::BuiltIn => HandSource::BuiltIn,
        };
        let m = HandModel {
            side,
            source,
            v_template,
            shapedirs,
            posedirs,
            faces: self.faces.iter().map(|f| [f[0], f[2], f[1]]).collect(),
            hands_mean,
            ..self.clone()
        };
        m.validate("mirrored hand model").map_err(|e| anyhow!(e))?;
        Ok(m)
    }
}

/// Loads the hands of `--mano` for a run and refuses any mismatch between the hand model of the
/// checkpoint (`model`, named by its path), the dataset (`data`) and `--mano`: each pair is
/// compared, and the message names both sides.
pub fn for_run(
    mano: Option<&Path>,
    model: Option<(&Path, &crate::model::SightModel)>,
    data: Option<&crate::data::format::Dataset>,
) -> Result<HandPair> {
    let pair = HandPair::load(mano)?;
    let ck = model.map(|(p, m)| {
        (
            format!("the checkpoint {}", p.display()),
            m.cfg.hand_model(),
        )
    });
    let ds = data.map(|d| {
        (
            format!("the dataset {}", d.root.display()),
            d.index.hand_model(),
        )
    });
    if let (Some(c), Some(d)) = (&ck, &ds) {
        require_same((&c.0, &c.1), (&d.0, &d.1))?;
    }
    for (what, id) in ck.iter().chain(&ds) {
        pair.require(what, id)?;
    }
    if let Some((_, m)) = model
        && m.refiner.is_some()
    {
        // Text2HOI's refiner poses the hands of the run.
        m.set_hands(&pair)?;
    }
    Ok(pair)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::BETAS;

    #[test]
    fn a_mirrored_model_poses_the_mirror_image() {
        let dir = std::env::temp_dir().join(format!("sight-pair-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("MANO_RIGHT.pkl");
        crate::hand::fake_mano::write_fake_mano_pickle(&file, 3).unwrap();
        let pair = HandPair::load(Some(&file)).unwrap();
        assert_eq!(pair.left.side, Side::Left);
        let dev = Device::Cpu;
        let pose: Vec<f64> = (0..48).map(|i| ((i as f64) * 0.61).sin() * 0.6).collect();
        // The mirror of a pose in x = 0: axis-angle (x, y, z) -> (x, -y, -z).
        let mirrored: Vec<f64> = pose
            .iter()
            .enumerate()
            .map(|(i, &a)| if i % 3 == 0 { a } else { -a })
            .collect();
        let betas = Tensor::from_vec(
            (0..BETAS).map(|i| i as f64 * 0.3 - 1.0).collect::<Vec<_>>(),
            (1, BETAS),
            &dev,
        )
        .unwrap();
        let trans = Tensor::zeros((1, 3), DType::F64, &dev).unwrap();
        let r = pair
            .right
            .forward_axis_angle(
                &Tensor::from_vec(pose, (1, 48), &dev).unwrap(),
                &betas,
                &trans,
            )
            .unwrap();
        let l = pair
            .left
            .forward_axis_angle(
                &Tensor::from_vec(mirrored, (1, 48), &dev).unwrap(),
                &betas,
                &trans,
            )
            .unwrap();
        let flip = Tensor::new(&[-1.0f64, 1.0, 1.0], &dev).unwrap();
        let diff = (l.vertices - r.vertices.broadcast_mul(&flip).unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert!(
            diff < 1e-12,
            "left mesh differs from the mirrored right by {diff} m"
        );
        // The one-file fingerprint is that file's; a missing path is named.
        assert!(
            matches!(pair.id, HandModelId::Mano { ref files, .. } if files == &["MANO_RIGHT.pkl"])
        );
        let e = HandPair::load(Some(&dir.join("nope")))
            .unwrap_err()
            .to_string();
        assert!(e.contains("nope") && e.contains("no such file"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
