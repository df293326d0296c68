//! Converters from datasets as released (HOI4D, H2O) into the dataset format of [`super::format`].
//!
//! Each converter walks the release, turns every usable stretch of annotation into samples of
//! exactly `--frames` frames at `--fps`, each in the optical frame of its first frame's camera, and
//! writes them through an [`Output`], which builds the dataset in a hidden sibling directory and
//! renames it into place only when it is complete and passes [`super::format::Dataset::open`].
//! A file that is missing or bad costs only the samples that need it: each is recorded as a
//! [`Skip`] (file and reason) in the [`Report`]; the run fails when nothing converts, or at the
//! first skip with `--strict`.

pub mod h2o;
pub mod hinge;
pub mod hoi4d;
mod hoi4d_files;
pub mod mano_pair;
pub mod pyliteral;
pub mod windows;

use crate::data::format::{Index, MeshInfo, SequenceInfo, WristPixel};
use crate::geometry::mesh::Mesh;
use crate::motion::Motion;
use anyhow::{Context, Result, anyhow, bail};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

pub use mano_pair::ManoPair;
pub use windows::{ShortPolicy, WindowPolicy};

/// Options shared by both converters.
#[derive(Clone, Debug)]
pub struct Options {
    /// Frames per sample (the model's F).
    pub frames: usize,
    /// Frame rate of the samples (the model's rate), Hz; sources are resampled to it.
    pub fps: f64,
    /// Stop at the first skipped sample.
    pub strict: bool,
    /// Worker threads.
    pub threads: usize,
    /// Split file overriding the converter's default split.
    pub split_file: Option<PathBuf>,
    /// What a stretch shorter than one window becomes.
    pub short: ShortPolicy,
    /// Which windows of a longer stretch become samples (None: the converter's default).
    pub windows: Option<WindowPolicy>,
}

/// Why a sample was skipped (the counts of a [`Report`] are per kind).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum SkipKind {
    /// A file the sample needs does not exist.
    MissingFile,
    /// A file exists but cannot be read or holds bad values.
    BadFile,
    /// The sequence has a video but no decoded frames.
    VideoOnly,
    /// The stretch is shorter than one window and `--short skip` was given.
    TooShort,
    /// No hand is annotated in every frame of the sample.
    NoHand,
    /// The object's meshes or hinge could not be prepared.
    Mesh,
    /// The hinge of the mobility file and the one fitted from the part poses disagree.
    Hinge,
    /// The split file does not list the sample.
    NotInSplit,
}

impl std::fmt::Display for SkipKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SkipKind::MissingFile => "missing file",
            SkipKind::BadFile => "bad file",
            SkipKind::VideoOnly => "video not decoded",
            SkipKind::TooShort => "too short",
            SkipKind::NoHand => "no annotated hand",
            SkipKind::Mesh => "object mesh",
            SkipKind::Hinge => "hinge check",
            SkipKind::NotInSplit => "not in split file",
        })
    }
}

/// One skipped sample (or sequence): the file at fault and why.
#[derive(Clone, Debug, PartialEq)]
pub struct Skip {
    /// The sequence or sample it concerns.
    pub what: String,
    /// The file at fault.
    pub file: PathBuf,
    /// The kind of problem.
    pub kind: SkipKind,
    /// The problem in words.
    pub detail: String,
}

impl std::fmt::Display for Skip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: skipped ({}): {}: {}",
            self.what,
            self.kind,
            self.file.display(),
            self.detail
        )
    }
}

/// Builds a [`Skip`]; `what` is filled in by the caller that knows the sequence.
pub fn skip(kind: SkipKind, file: &Path, detail: impl std::fmt::Display) -> Skip {
    Skip {
        what: String::new(),
        file: file.to_path_buf(),
        kind,
        detail: detail.to_string(),
    }
}

/// Maps an error to a [`Skip`] naming `file`.
pub trait SkipCtx<T> {
    /// The error as a skip of `kind` at `file`.
    fn skip(self, kind: SkipKind, file: &Path) -> std::result::Result<T, Skip>;
}

impl<T, E: std::fmt::Display> SkipCtx<T> for std::result::Result<T, E> {
    fn skip(self, kind: SkipKind, file: &Path) -> std::result::Result<T, Skip> {
        self.map_err(|e| skip(kind, file, e))
    }
}

/// Reads a file, a missing one as [`SkipKind::MissingFile`].
pub fn read_file(path: &Path) -> std::result::Result<Vec<u8>, Skip> {
    std::fs::read(path).map_err(|e| {
        let kind = if e.kind() == std::io::ErrorKind::NotFound {
            SkipKind::MissingFile
        } else {
            SkipKind::BadFile
        };
        skip(kind, path, e)
    })
}

/// Reads a text file of whitespace-separated numbers (`np.loadtxt` of one row), requiring `n`
/// finite values.
pub fn read_numbers(path: &Path, n: usize) -> std::result::Result<Vec<f64>, Skip> {
    let bytes = read_file(path)?;
    let text = String::from_utf8_lossy(&bytes);
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|w| w.parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| {
            skip(
                SkipKind::BadFile,
                path,
                format!("not a list of numbers: {e}"),
            )
        })?;
    if v.len() != n {
        return Err(skip(
            SkipKind::BadFile,
            path,
            format!("{} numbers, expected {n}", v.len()),
        ));
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(skip(SkipKind::BadFile, path, "holds a non-finite number"));
    }
    Ok(v)
}

/// What a run did: samples converted and samples skipped.
#[derive(Clone, Debug, Default)]
pub struct Report {
    /// Samples written.
    pub converted: usize,
    /// Sequences considered but outside the converter's scope (e.g. not one of the paper's groups).
    pub out_of_scope: usize,
    /// Every skip, in order of discovery.
    pub skipped: Vec<Skip>,
}

impl Report {
    /// Skips per kind.
    pub fn counts(&self) -> BTreeMap<SkipKind, usize> {
        let mut m = BTreeMap::new();
        for s in &self.skipped {
            *m.entry(s.kind).or_insert(0) += 1;
        }
        m
    }

    /// The one-line summary printed at the end of a run.
    pub fn summary(&self) -> String {
        let kinds: Vec<String> = self
            .counts()
            .iter()
            .map(|(k, n)| format!("{n} {k}"))
            .collect();
        format!(
            "converted {} samples; skipped {}{}",
            self.converted,
            self.skipped.len(),
            if kinds.is_empty() {
                String::new()
            } else {
                format!(" ({})", kinds.join(", "))
            }
        )
    }
}

/// A dataset being written: a hidden sibling of the destination, renamed into place by
/// [`Output::finish`] and removed on every other path (drop).
pub struct Output {
    dest: PathBuf,
    tmp: PathBuf,
    meshes: Mutex<BTreeMap<String, MeshInfo>>,
    sequences: Mutex<Vec<SequenceInfo>>,
    done: bool,
}

impl Output {
    /// Starts a dataset at `dest`, which must not exist yet.
    pub fn create(dest: &Path) -> Result<Output> {
        if dest.exists() {
            bail!(
                "output {} already exists: remove it or choose another --out (a conversion never writes into an existing directory)",
                dest.display()
            );
        }
        let parent = dest
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
        let name = dest
            .file_name()
            .and_then(|n| n.to_str())
            .ok_or_else(|| anyhow!("output {} has no directory name", dest.display()))?;
        let tmp = parent.join(format!(".{name}.partial-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        for sub in ["motion", "images", "meshes"] {
            std::fs::create_dir_all(tmp.join(sub))
                .with_context(|| format!("cannot create {}", tmp.join(sub).display()))?;
        }
        Ok(Output {
            dest: dest.to_path_buf(),
            tmp,
            meshes: Mutex::new(BTreeMap::new()),
            sequences: Mutex::new(Vec::new()),
            done: false,
        })
    }

    /// The directory being written (for tests and messages).
    pub fn partial_dir(&self) -> &Path {
        &self.tmp
    }

    /// Whether mesh `key` has been written.
    pub fn has_mesh(&self, key: &str) -> bool {
        self.meshes.lock().expect("mesh lock").contains_key(key)
    }

    /// Writes an object's part meshes (base first) under `meshes/<key>/part<N>.obj`.
    pub fn write_mesh(
        &self,
        key: &str,
        category: &str,
        instance: &str,
        parts: &[Mesh],
        hinge: Option<crate::data::format::Hinge>,
    ) -> Result<()> {
        let mut rels = Vec::new();
        for (i, p) in parts.iter().enumerate() {
            let rel = format!("meshes/{key}/part{i}.obj");
            p.write_obj(&self.tmp.join(&rel))
                .with_context(|| format!("cannot write {rel}"))?;
            rels.push(rel);
        }
        self.meshes.lock().expect("mesh lock").insert(
            key.to_string(),
            MeshInfo {
                category: category.to_string(),
                instance: instance.to_string(),
                parts: rels,
                hinge,
            },
        );
        Ok(())
    }

    /// Changes the hinge recorded for mesh `key` (a no-op for an unknown or rigid mesh).
    pub fn update_hinge(&self, key: &str, f: impl FnOnce(&mut crate::data::format::Hinge)) {
        if let Some(h) = self
            .meshes
            .lock()
            .expect("mesh lock")
            .get_mut(key)
            .and_then(|m| m.hinge.as_mut())
        {
            f(h);
        }
    }

    /// Writes one sample's motion and image and records its index entry; `info`'s `motion`,
    /// `image` and `frames` are filled in here.
    pub fn write_sample(
        &self,
        mut info: SequenceInfo,
        motion: &Motion,
        image: &image::RgbImage,
    ) -> Result<()> {
        info.motion = format!("motion/{}.safetensors", info.id);
        info.image = format!("images/{}.png", info.id);
        info.frames = motion.frames();
        crate::data::format::write_motion(&self.tmp.join(&info.motion), motion)?;
        crate::util::write_png(&self.tmp.join(&info.image), image)?;
        self.sequences.lock().expect("sequence lock").push(info);
        Ok(())
    }

    /// Number of samples written so far.
    pub fn samples(&self) -> usize {
        self.sequences.lock().expect("sequence lock").len()
    }

    /// Writes the index (recording the hand model), validates the whole dataset and renames it
    /// into place.
    pub fn finish(mut self, hand_model: crate::hand::model_id::HandModelId) -> Result<PathBuf> {
        let mut sequences = std::mem::take(&mut *self.sequences.lock().expect("sequence lock"));
        sequences.sort_by(|a, b| a.id.cmp(&b.id));
        let used: std::collections::BTreeSet<&str> =
            sequences.iter().map(|s| s.mesh.as_str()).collect();
        let meshes: BTreeMap<String, MeshInfo> =
            std::mem::take(&mut *self.meshes.lock().expect("mesh lock"))
                .into_iter()
                .filter(|(k, _)| used.contains(k.as_str()))
                .collect();
        let index = Index {
            format: crate::data::format::INDEX_FORMAT.into(),
            version: crate::data::format::INDEX_VERSION,
            sequences,
            meshes,
            hand_model: Some(hand_model),
        };
        crate::data::format::Dataset::write_index(&self.tmp, &index)?;
        crate::data::format::Dataset::open(&self.tmp)
            .context("the converted dataset failed its own check (a converter bug)")?;
        std::fs::rename(&self.tmp, &self.dest).with_context(|| {
            format!(
                "cannot rename {} to {}",
                self.tmp.display(),
                self.dest.display()
            )
        })?;
        self.done = true;
        Ok(self.dest.clone())
    }
}

impl Drop for Output {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

/// The wrist pixel of every hand of `motion` at its first frame.
pub fn wrist_pixels(
    motion: &Motion,
    k: &crate::render::Intrinsics,
) -> std::result::Result<Vec<WristPixel>, String> {
    motion
        .hands
        .iter()
        .map(|h| {
            let (u, v) = k.project(&h.wrist[0]).ok_or_else(|| {
                format!(
                    "the {} wrist is behind the camera in the first frame (z = {:.3} m)",
                    h.side, h.wrist[0].z
                )
            })?;
            Ok(WristPixel { side: h.side, u, v })
        })
        .collect()
}

/// Runs `job` over `items` on `threads` workers with a progress bar, collecting each item's
/// skips into the report (and stopping early with `strict`).
pub fn run_parallel<T: Sync>(
    items: &[T],
    threads: usize,
    label: &str,
    report: &mut Report,
    strict: bool,
    job: impl Fn(&T) -> Vec<Skip> + Sync,
) -> Result<()> {
    let pb = crate::util::progress(items.len() as u64, label);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let stop = std::sync::atomic::AtomicBool::new(false);
    let skips = Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..threads.max(1).min(items.len().max(1)) {
            s.spawn(|| {
                loop {
                    if stop.load(std::sync::atomic::Ordering::Relaxed) {
                        break;
                    }
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(item) = items.get(i) else { break };
                    let found = job(item);
                    for sk in &found {
                        crate::util::say(&pb, &sk.to_string());
                    }
                    if strict && !found.is_empty() {
                        stop.store(true, std::sync::atomic::Ordering::Relaxed);
                    }
                    skips.lock().expect("skip lock").extend(found);
                    pb.inc(1);
                }
            });
        }
    });
    pb.finish_and_clear();
    report
        .skipped
        .extend(skips.into_inner().expect("skip lock"));
    if strict && let Some(first) = report.skipped.first() {
        bail!("--strict: {first}");
    }
    Ok(())
}

/// Ends a run: fails when nothing converted, else finishes the output.
pub fn finish(out: Output, report: &mut Report, mano: &ManoPair) -> Result<PathBuf> {
    report.converted = out.samples();
    if report.converted == 0 {
        bail!(
            "nothing converted ({}); see the skipped samples above",
            report.summary()
        );
    }
    out.finish(mano.id.clone())
}
