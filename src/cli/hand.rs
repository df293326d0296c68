//! `sight hand`: pose a hand model and write its mesh and joints.

use crate::hand::{HandModel, load_hand};
use crate::motion::{BETAS, Side};
use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::PathBuf;

/// Arguments of `sight hand`.
#[derive(clap::Args, Debug)]
pub struct HandArgs {
    /// JSON with `pose` (48 axis-angle values, radians: global rotation, then the 15 finger joints in
    /// MANO order), `betas` (10, default zeros) and `trans` (3, metres, default zeros).
    #[arg(long)]
    pub pose: PathBuf,
    /// A MANO model file (.pkl, .npz or .safetensors); without it the built-in hand is used.
    #[arg(long)]
    pub mano: Option<PathBuf>,
    /// Which hand.
    #[arg(long, default_value = "right")]
    pub side: Side,
    /// Write JSON (vertices, faces, joints) here instead of to stdout.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write the posed mesh as a Wavefront OBJ.
    #[arg(long)]
    pub obj: Option<PathBuf>,
}

/// The pose file.
#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
struct PoseFile {
    pose: Vec<f64>,
    #[serde(default)]
    betas: Option<Vec<f64>>,
    #[serde(default)]
    trans: Option<Vec<f64>>,
}

/// OpenPose names of the 21 output joints.
const OPENPOSE_NAMES: [&str; 21] = [
    "wrist", "thumb1", "thumb2", "thumb3", "thumb4", "index1", "index2", "index3", "index4",
    "middle1", "middle2", "middle3", "middle4", "ring1", "ring2", "ring3", "ring4", "pinky1",
    "pinky2", "pinky3", "pinky4",
];

/// What `sight hand` writes.
#[derive(Serialize)]
struct HandJson {
    model: String,
    side: Side,
    units: &'static str,
    frame: &'static str,
    vertices: Vec<[f64; 3]>,
    faces: Vec<[u32; 3]>,
    joints: Vec<[f64; 3]>,
    joint_names: [&'static str; 21],
}

fn vector(name: &str, v: Option<Vec<f64>>, len: usize, path: &std::path::Path) -> Result<Vec<f64>> {
    let v = v.unwrap_or_else(|| vec![0.0; len]);
    if v.len() != len {
        bail!(
            "{}: field '{name}' has {} values, expected {len}",
            path.display(),
            v.len()
        );
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        bail!(
            "{}: field '{name}'[{i}] is not a finite number",
            path.display()
        );
    }
    Ok(v)
}

fn rows(t: &Tensor) -> Result<Vec<[f64; 3]>> {
    let v: Vec<f64> = t.flatten_all()?.to_vec1()?;
    Ok(v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// Runs `sight hand`.
pub fn run(a: &HandArgs) -> Result<()> {
    let text = std::fs::read_to_string(&a.pose)
        .with_context(|| format!("cannot read pose file {}", a.pose.display()))?;
    let pf: PoseFile = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a valid pose file", a.pose.display()))?;
    let pose = vector("pose", Some(pf.pose), 48, &a.pose)?;
    let betas = vector("betas", pf.betas, BETAS, &a.pose)?;
    let trans = vector("trans", pf.trans, 3, &a.pose)?;
    let model: HandModel = load_hand(a.mano.as_deref(), a.side)?;
    let dev = Device::Cpu;
    let out = model.forward_axis_angle(
        &Tensor::from_vec(pose, (1, 48), &dev)?,
        &Tensor::from_vec(betas, (1, BETAS), &dev)?,
        &Tensor::from_vec(trans, (1, 3), &dev)?,
    )?;
    let vertices = rows(&out.vertices)?;
    let joints = rows(&out.joints)?;
    // Finite but absurd inputs (a pose of 1e300 rad) overflow inside the rotations: refuse the
    // result before anything is written rather than write null / NaN coordinates.
    if vertices
        .iter()
        .chain(&joints)
        .flatten()
        .any(|x| !x.is_finite())
    {
        bail!(
            "{}: the posed hand has non-finite coordinates (pose, betas or trans values too large); nothing written",
            a.pose.display()
        );
    }
    let json = HandJson {
        model: model.describe(),
        side: a.side,
        units: "metres",
        frame: "the hand model's canonical frame, rotated about the wrist joint by the global rotation, then translated by trans",
        joints,
        vertices,
        faces: model.faces.clone(),
        joint_names: OPENPOSE_NAMES,
    };
    if let Some(obj) = &a.obj {
        let mut s = format!("# sight hand: {}\n", json.model);
        for v in &json.vertices {
            writeln!(s, "v {:.6} {:.6} {:.6}", v[0], v[1], v[2])?;
        }
        for f in &json.faces {
            writeln!(s, "f {} {} {}", f[0] + 1, f[1] + 1, f[2] + 1)?;
        }
        crate::util::write_atomic(obj, s.as_bytes())
            .with_context(|| format!("cannot write {}", obj.display()))?;
    }
    let text = serde_json::to_string(&json)?;
    match &a.out {
        Some(p) => crate::util::write_atomic(p, text.as_bytes())
            .with_context(|| format!("cannot write {}", p.display()))?,
        None if a.obj.is_none() => println!("{text}"),
        None => {}
    }
    Ok(())
}
