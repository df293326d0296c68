//! Which hand model a dataset, a checkpoint or a run uses: the built-in hand, or MANO identified by a
//! SHA-256 fingerprint of its files' bytes (file names and paths may differ between machines; the
//! bytes may not).
//!
//! `--mano` takes a directory holding `MANO_RIGHT.pkl` and `MANO_LEFT.pkl` (the fingerprint hashes the
//! right file's bytes, then the left's) or one model file (the fingerprint hashes that file; the left
//! hand is then that model's mirror image, see [`super::HandModel::mirrored`]).

use anyhow::{Context, Result, anyhow, bail};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// The right-hand file a MANO directory must hold.
pub const MANO_RIGHT_FILE: &str = "MANO_RIGHT.pkl";
/// The left-hand file a MANO directory must hold.
pub const MANO_LEFT_FILE: &str = "MANO_LEFT.pkl";

/// The identity of a hand model, as recorded in dataset indexes and checkpoints.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", tag = "kind")]
pub enum HandModelId {
    /// The procedural built-in hand (no MANO file configured).
    #[default]
    Builtin,
    /// MANO model files.
    Mano {
        /// Lower-case hex SHA-256 over the files' bytes, right file first.
        sha256: String,
        /// The files' names (informational: only `sha256` is compared).
        files: Vec<String>,
    },
}

impl std::fmt::Display for HandModelId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            HandModelId::Builtin => f.write_str("the built-in hand (no MANO file)"),
            HandModelId::Mano { sha256, files } => write!(
                f,
                "MANO {} (sha256 {})",
                files.join(" + "),
                &sha256[..sha256.len().min(12)]
            ),
        }
    }
}

/// The model files `--mano` names.
#[derive(Clone, Debug, PartialEq)]
pub struct ManoFiles {
    /// The right-hand model file.
    pub right: PathBuf,
    /// The left-hand model file; None when one file was given (the left hand is its mirror).
    pub left: Option<PathBuf>,
}

impl ManoFiles {
    /// Resolves `--mano DIR|FILE`: a directory must hold [`MANO_RIGHT_FILE`] and [`MANO_LEFT_FILE`].
    pub fn resolve(path: &Path) -> Result<ManoFiles> {
        if path.is_dir() {
            let right = path.join(MANO_RIGHT_FILE);
            let left = path.join(MANO_LEFT_FILE);
            for p in [&right, &left] {
                if !p.is_file() {
                    bail!(
                        "MANO directory {}: {} is missing (a MANO directory holds {MANO_RIGHT_FILE} and {MANO_LEFT_FILE}; or give one model file)",
                        path.display(),
                        p.file_name().and_then(|n| n.to_str()).unwrap_or("?")
                    );
                }
            }
            Ok(ManoFiles {
                right,
                left: Some(left),
            })
        } else if path.is_file() {
            Ok(ManoFiles {
                right: path.to_path_buf(),
                left: None,
            })
        } else {
            bail!(
                "MANO path {}: no such file or directory (give a directory with {MANO_RIGHT_FILE} and {MANO_LEFT_FILE}, or one model file)",
                path.display()
            )
        }
    }

    /// The files in fingerprint order (right first).
    pub fn paths(&self) -> Vec<&Path> {
        std::iter::once(self.right.as_path())
            .chain(self.left.as_deref())
            .collect()
    }

    /// The fingerprint of these files.
    pub fn id(&self) -> Result<HandModelId> {
        let mut h = Sha256::new();
        let mut files = Vec::new();
        for p in self.paths() {
            let mut f = std::fs::File::open(p)
                .with_context(|| format!("cannot read MANO file {}", p.display()))?;
            // Streamed: bounded memory whatever the file's size.
            std::io::copy(&mut f, &mut h)
                .with_context(|| format!("cannot read MANO file {}", p.display()))?;
            files.push(
                p.file_name()
                    .and_then(|n| n.to_str())
                    .unwrap_or("?")
                    .to_string(),
            );
        }
        let sha256 = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
        Ok(HandModelId::Mano { sha256, files })
    }
}

impl HandModelId {
    /// The id of `--mano DIR|FILE`, or [`HandModelId::Builtin`] when none is given.
    pub fn of(mano: Option<&Path>) -> Result<HandModelId> {
        match mano {
            None => Ok(HandModelId::Builtin),
            Some(p) => ManoFiles::resolve(p)?.id(),
        }
    }

    /// Whether two ids name the same model (MANO: the same fingerprint, whatever the file names).
    pub fn same(&self, other: &HandModelId) -> bool {
        match (self, other) {
            (HandModelId::Builtin, HandModelId::Builtin) => true,
            (HandModelId::Mano { sha256: a, .. }, HandModelId::Mano { sha256: b, .. }) => a == b,
            _ => false,
        }
    }
}

/// Refuses to go on when two recorded hand models differ; `a` and `b` say where each came from
/// ("the dataset data/h2o", "checkpoint model.safetensors", "--mano"), so the message says which is which.
pub fn require_same(a: (&str, &HandModelId), b: (&str, &HandModelId)) -> Result<()> {
    if a.1.same(b.1) {
        return Ok(());
    }
    Err(anyhow!(
        "hand model mismatch: {} uses {}, but {} uses {}; poses made for one hand surface are wrong on \
         the other, so use the same hand model for both (pass the same --mano, or none for the built-in hand)",
        a.0,
        a.1,
        b.0,
        b.1
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fingerprints_hash_the_bytes_right_file_first() {
        let dir = std::env::temp_dir().join(format!("sight-model-id-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(MANO_RIGHT_FILE), b"a").unwrap();
        std::fs::write(dir.join(MANO_LEFT_FILE), b"bc").unwrap();
        let both = HandModelId::of(Some(&dir)).unwrap();
        let HandModelId::Mano { sha256, files } = &both else {
            panic!("expected a MANO id")
        };
        // The right file's bytes, then the left's: sha256("abc") (FIPS 180-2 test vector).
        assert_eq!(
            sha256,
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        assert_eq!(files, &[MANO_RIGHT_FILE, MANO_LEFT_FILE]);
        let one = HandModelId::of(Some(&dir.join(MANO_RIGHT_FILE))).unwrap();
        assert!(!one.same(&both));
        assert!(!one.same(&HandModelId::Builtin));
        let err = require_same(("the dataset D", &HandModelId::Builtin), ("--mano", &both))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("the dataset D uses the built-in hand"),
            "{err}"
        );
        assert!(
            err.contains("--mano uses MANO MANO_RIGHT.pkl + MANO_LEFT.pkl"),
            "{err}"
        );
        std::fs::remove_file(dir.join(MANO_LEFT_FILE)).unwrap();
        let err = HandModelId::of(Some(&dir)).unwrap_err().to_string();
        assert!(err.contains("MANO_LEFT.pkl is missing"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
