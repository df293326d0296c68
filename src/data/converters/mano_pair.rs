//! The two MANO hands a conversion needs (`--mano DIR` with `MANO_RIGHT.pkl` and `MANO_LEFT.pkl`),
//! the left one with the known fix of its shape blend shapes, and the rest wrist `J0(betas)`.

use crate::hand::HandModel;
use crate::hand::model_id::{HandModelId, ManoFiles};
use crate::motion::{BETAS, Side};
use anyhow::{Context, Result, anyhow, bail};
use candle_core::{DType, Device, Tensor};
use nalgebra::Vector3;
use std::path::Path;

/// Right and left MANO models (f64, CPU) and their fingerprint.
#[derive(Clone, Debug)]
pub struct ManoPair {
    /// The right hand.
    pub right: HandModel,
    /// The left hand (shapedirs fixed when needed, see [`fix_left_shapedirs`]).
    pub left: HandModel,
    /// Whether the left model's shapedirs were fixed.
    pub left_fixed: bool,
    /// The fingerprint recorded in the converted index.
    pub id: HandModelId,
}

/// Why a converter needs `--mano`, for the refusal message.
pub const WHY_MANO: &str = "the datasets give each hand as MANO parameters (pose, betas, trans); the wrist \
     position sight stores is J0(betas) + trans, and J0 comes from the MANO model's template, shape \
     blend shapes and joint regressor, so it cannot be computed without the MANO files (the \
     built-in hand is a different surface); download MANO_RIGHT.pkl and MANO_LEFT.pkl from the \
     MANO website and pass their directory";

impl ManoPair {
    /// Loads `dir/MANO_RIGHT.pkl` and `dir/MANO_LEFT.pkl` (flat hand mean, as HOI4D and H2O use).
    pub fn load(dir: Option<&Path>) -> Result<ManoPair> {
        let Some(dir) = dir else {
            bail!("--mano DIR is required: {WHY_MANO}");
        };
        if !dir.is_dir() {
            bail!(
                "--mano {}: expected a directory holding MANO_RIGHT.pkl and MANO_LEFT.pkl",
                dir.display()
            );
        }
        let files = ManoFiles::resolve(dir)?;
        let left_path = files
            .left
            .clone()
            .ok_or_else(|| anyhow!("--mano {}: MANO_LEFT.pkl is missing", dir.display()))?;
        let f64 = |m: HandModel| m.to(DType::F64, &Device::Cpu);
        let right = f64(crate::hand::mano::load(&files.right, Side::Right, true)?)?;
        let mut left = f64(crate::hand::mano::load(&left_path, Side::Left, true)?)?;
        let left_fixed = fix_left_shapedirs(&mut left, &right)?;
        if left_fixed {
            tracing::info!(
                "{}: negated the x component of the left model's shapedirs (the known MANO_LEFT fix, smplx issue 48)",
                left_path.display()
            );
        }
        Ok(ManoPair {
            right,
            left,
            left_fixed,
            id: files.id().context("cannot fingerprint the MANO files")?,
        })
    }

    /// The model of one side.
    pub fn model(&self, side: Side) -> &HandModel {
        match side {
            Side::Right => &self.right,
            Side::Left => &self.left,
        }
    }

    /// The rest wrist `J0(betas)` of one side, metres: a hand with translation `trans` has its
    /// wrist at `J0 + trans` whatever its pose (MANO's global rotation turns about joint 0).
    pub fn rest_wrist(&self, side: Side, betas: &[f64; BETAS]) -> Result<Vector3<f64>> {
        let b = Tensor::from_slice(betas, (1, BETAS), &Device::Cpu)?;
        let j: Vec<f64> = self.model(side).rest_joints(&b)?.flatten_all()?.to_vec1()?;
        Ok(Vector3::new(j[0], j[1], j[2]))
    }
}

/// The released `MANO_LEFT.pkl` carries the right model's x component of `shapedirs` instead of
/// its mirror image (smplx issue 48), so nonzero betas deform the left hand into the wrong shape.
/// As the common fix does (e.g. ARCTIC's), the x component is negated when it is (almost) equal to
/// the right model's; a model whose x component already mirrors the right one is left alone.
/// Returns whether it changed the model.
pub fn fix_left_shapedirs(left: &mut HandModel, right: &HandModel) -> Result<bool> {
    let v = left.num_vertices();
    if right.num_vertices() != v {
        return Ok(false);
    }
    let l: Vec<f64> = left
        .shapedirs
        .to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1()?;
    let r: Vec<f64> = right
        .shapedirs
        .to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1()?;
    // Rows are betas, columns vertex * 3 + coordinate: x is every third column.
    let x = |d: &[f64]| -> Vec<f64> {
        d.iter()
            .enumerate()
            .filter(|(i, _)| (i % (v * 3)).is_multiple_of(3))
            .map(|(_, x)| *x)
            .collect()
    };
    let (lx, rx) = (x(&l), x(&r));
    let same: f64 = lx.iter().zip(&rx).map(|(a, b)| (a - b).abs()).sum();
    let mirrored: f64 = lx.iter().zip(&rx).map(|(a, b)| (a + b).abs()).sum();
    // smplx's test is `sum |left_x - right_x| < 1` on the real files; relative to the mirrored
    // difference it also works on scaled or synthetic models.
    if !(same < 1.0 && same < mirrored) {
        return Ok(false);
    }
    let fixed: Vec<f64> = l
        .iter()
        .enumerate()
        .map(|(i, x)| {
            if (i % (v * 3)).is_multiple_of(3) {
                -x
            } else {
                *x
            }
        })
        .collect();
    left.shapedirs =
        Tensor::from_vec(fixed, (BETAS, v * 3), &Device::Cpu)?.to_dtype(left.shapedirs.dtype())?;
    Ok(true)
}
