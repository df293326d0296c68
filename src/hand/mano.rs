//! Loading a MANO model: the official `MANO_RIGHT.pkl` / `MANO_LEFT.pkl`, or a converted `.npz` or
//! `.safetensors` copy with the same field names.
//!
//! Fields read (FACTS.md): `v_template` (778, 3), `shapedirs` (778, 3, 10), `posedirs` (778, 3, 135),
//! `J_regressor` (16, 778; scipy CSC in the pickle, dense in npz/safetensors), `weights` (778, 16),
//! `kintree_table` (2, 16), `f` (1538, 3), `hands_mean` (45). Chumpy objects are read through the array
//! they wrap; ones that wrap none fail with the conversion command. Units: metres, as smplx.

use super::pickle::{self, NdArray, Py};
use super::{HandModel, HandSource, MANO_TIPS_LEFT, MANO_TIPS_RIGHT, PARENTS};
use crate::motion::{BETAS, HAND_JOINTS, Side};
use anyhow::{Context, Result, anyhow, bail};
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::Path;

/// The MANO mesh's vertex count.
pub const MANO_VERTICES: usize = 778;

/// Loads a MANO model file (`.pkl`, `.npz` or `.safetensors`) of the given side.
pub fn load(path: &Path, side: Side, flat_hand_mean: bool) -> Result<HandModel> {
    let what = format!("MANO file {}", path.display());
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let other = match side {
        Side::Right => "left",
        Side::Left => "right",
    };
    if name.contains(other) && !name.contains(&side.to_string()) {
        bail!(
            "{what}: the file name says {other} but the {side} hand was requested (use --side {other} or the other file)"
        );
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let fields = match ext.as_str() {
        "pkl" | "pickle" => read_pickle(path).with_context(|| what.clone())?,
        "npz" => read_tensors(
            Tensor::read_npz(path).map_err(|e| anyhow!("{what}: not a readable .npz file: {e}"))?,
        )?,
        "safetensors" => read_tensors(
            candle_core::safetensors::load(path, &Device::Cpu)
                .map_err(|e| anyhow!("{what}: not a readable .safetensors file: {e}"))?
                .into_iter()
                .collect(),
        )?,
        _ => bail!("{what}: unknown extension '.{ext}' (expected .pkl, .npz or .safetensors)"),
    };
    from_fields(
        &fields,
        side,
        flat_hand_mean,
        &what,
        HandSource::Mano(path.to_path_buf()),
    )
}

fn read_pickle(path: &Path) -> Result<HashMap<String, NdArray>> {
    let bytes = std::fs::read(path).map_err(|e| anyhow!("cannot read: {e}"))?;
    let top = pickle::decode(&bytes).map_err(|e| anyhow!("{e}"))?;
    let Py::Dict(items) = &top else {
        bail!(
            "the pickle holds a {}, expected a dict of MANO fields",
            top.kind()
        );
    };
    let mut out = HashMap::new();
    for (k, v) in items.iter() {
        let Some(key) = k.as_str() else { continue };
        let parsed = if key == "J_regressor" {
            pickle::dense_matrix(v)
        } else {
            pickle::array(v)
        };
        match parsed {
            Ok(a) => {
                out.insert(key.to_string(), a);
            }
            // Only the fields the model needs must be arrays; strings like bs_style are skipped.
            Err(e) if NEEDED.contains(&key) => bail!("field '{key}' {e}"),
            Err(_) => {}
        }
    }
    Ok(out)
}

const NEEDED: [&str; 8] = [
    "v_template",
    "shapedirs",
    "posedirs",
    "J_regressor",
    "weights",
    "kintree_table",
    "f",
    "hands_mean",
];

fn read_tensors(tensors: Vec<(String, Tensor)>) -> Result<HashMap<String, NdArray>> {
    let mut out = HashMap::new();
    for (k, t) in tensors {
        let shape = t.dims().to_vec();
        let data: Vec<f64> = t
            .to_dtype(candle_core::DType::F64)
            .and_then(|t| t.flatten_all()?.to_vec1())
            .map_err(|e| anyhow!("field '{k}': {e}"))?;
        out.insert(k, NdArray { shape, data });
    }
    Ok(out)
}

fn field<'a>(f: &'a HashMap<String, NdArray>, name: &str, what: &str) -> Result<&'a NdArray> {
    f.get(name)
        .ok_or_else(|| anyhow!("{what}: missing field '{name}'"))
}

fn check_shape(
    a: &NdArray,
    name: &str,
    what: &str,
    ok: impl Fn(&[usize]) -> bool,
    expect: &str,
) -> Result<()> {
    if !ok(&a.shape) {
        bail!(
            "{what}: field '{name}' has shape {:?}, expected {expect}",
            a.shape
        );
    }
    Ok(())
}

/// `(V, 3, K)` blend shapes -> `(K', V * 3)` rows for the first `k` components.
fn blend_rows(a: &NdArray, k: usize) -> Vec<f64> {
    let (v, kk) = (a.shape[0], a.shape[2]);
    let mut out = vec![0.0; k * v * 3];
    for vi in 0..v {
        for c in 0..3 {
            for b in 0..k {
                out[b * v * 3 + vi * 3 + c] = a.data[(vi * 3 + c) * kk + b];
            }
        }
    }
    out
}

/// Builds a validated [`HandModel`] from MANO fields.
pub fn from_fields(
    f: &HashMap<String, NdArray>,
    side: Side,
    flat_hand_mean: bool,
    what: &str,
    source: HandSource,
) -> Result<HandModel> {
    let vt = field(f, "v_template", what)?;
    check_shape(
        vt,
        "v_template",
        what,
        |s| s.len() == 2 && s[1] == 3,
        "(778, 3)",
    )?;
    let v = vt.shape[0];
    if v != MANO_VERTICES {
        bail!(
            "{what}: field 'v_template' has {v} vertices, expected {MANO_VERTICES} (the MANO mesh)"
        );
    }
    let sd = field(f, "shapedirs", what)?;
    check_shape(
        sd,
        "shapedirs",
        what,
        |s| s.len() == 3 && s[0] == v && s[1] == 3 && s[2] >= BETAS,
        "(778, 3, 10)",
    )?;
    let pd = field(f, "posedirs", what)?;
    let pose_feats = (HAND_JOINTS - 1) * 9;
    check_shape(
        pd,
        "posedirs",
        what,
        |s| s == [v, 3, pose_feats],
        "(778, 3, 135)",
    )?;
    let jr = field(f, "J_regressor", what)?;
    check_shape(
        jr,
        "J_regressor",
        what,
        |s| s == [HAND_JOINTS, v],
        "(16, 778)",
    )?;
    let w = field(f, "weights", what)?;
    check_shape(w, "weights", what, |s| s == [v, HAND_JOINTS], "(778, 16)")?;
    let faces_a = field(f, "f", what)?;
    check_shape(faces_a, "f", what, |s| s.len() == 2 && s[1] == 3, "(F, 3)")?;
    if let Some(kt) = f.get("kintree_table") {
        check_shape(
            kt,
            "kintree_table",
            what,
            |s| s == [2, HAND_JOINTS],
            "(2, 16)",
        )?;
        for j in 1..HAND_JOINTS {
            if kt.data[j] as usize != PARENTS[j] {
                bail!(
                    "{what}: field 'kintree_table' gives joint {j} the parent {}, MANO's is {}",
                    kt.data[j],
                    PARENTS[j]
                );
            }
        }
    }
    let hands_mean = match f.get("hands_mean") {
        Some(h) if h.data.len() == 45 => h.data.clone(),
        Some(h) => bail!(
            "{what}: field 'hands_mean' has {} values, expected 45",
            h.data.len()
        ),
        None if !flat_hand_mean => {
            bail!("{what}: missing field 'hands_mean' (needed when flat_hand_mean is false)")
        }
        None => vec![0.0; 45],
    };
    let mut faces = Vec::with_capacity(faces_a.shape[0]);
    for t in faces_a.data.chunks_exact(3) {
        let mut tri = [0u32; 3];
        for (d, &x) in tri.iter_mut().zip(t) {
            if !(x >= 0.0 && x.fract() == 0.0 && (x as usize) < v) {
                bail!("{what}: field 'f' holds vertex index {x}, outside 0..{v}");
            }
            *d = x as u32;
        }
        faces.push(tri);
    }
    let dev = Device::Cpu;
    let t = |d: Vec<f64>, shape: (usize, usize)| {
        Tensor::from_vec(d, shape, &dev).map_err(|e| anyhow!("{what}: {e}"))
    };
    let nfaces = faces.len();
    let model = HandModel {
        side,
        source,
        v_template: t(vt.data.clone(), (v, 3))?,
        shapedirs: t(blend_rows(sd, BETAS), (BETAS, v * 3))?,
        posedirs: Some(t(blend_rows(pd, pose_feats), (pose_feats, v * 3))?),
        j_regressor: t(jr.data.clone(), (HAND_JOINTS, v))?,
        weights: t(w.data.clone(), (v, HAND_JOINTS))?,
        faces,
        components: std::iter::once(0..nfaces).collect(),
        tips: if side == Side::Right {
            MANO_TIPS_RIGHT
        } else {
            MANO_TIPS_LEFT
        },
        hands_mean,
        flat_hand_mean,
    };
    model.validate(what).map_err(|e| anyhow!(e))?;
    Ok(model)
}
