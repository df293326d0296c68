//! The mesh database of the paper's guidance: keys are (task text feature, wrist-crop image feature)
//! of training sequences, values the object meshes; a query returns the entry whose crop feature is
//! most cosine-similar, among entries whose task text is similar enough.
//!
//! On disk (`DB/`): `db.json` (format, version, encoders, crop, thresholds, entries, meshes),
//! `features.safetensors` (`image` `(N, Di)`, `text` `(N, Dt)`), `meshes/<instance>/part<N>.obj`,
//! and `grids/<instance>.safetensors` (each part's signed-distance grid for the guidance).

use crate::data::format::{Dataset, Hinge, Split};
use crate::encode::EncoderSpec;
use crate::geometry::mesh::Mesh;
use crate::guidance::sdf::SdfGrid;
use crate::model::SightModel;
use crate::vision::CropConfig;
use anyhow::{Context, Result, anyhow, bail};
use candle_core::{D, DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// The `format` of `db.json`.
pub const DB_FORMAT: &str = "sight-retrieval-db";
/// The database format version.
pub const DB_VERSION: u32 = 1;

/// One key of the database.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Entry {
    /// The training sequence the key came from.
    pub sequence: String,
    /// Its task text.
    pub task: String,
    /// Object category.
    pub category: String,
    /// Object instance: the key into [`DbIndex::meshes`].
    pub instance: String,
}

/// A stored mesh.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DbMesh {
    /// Category.
    pub category: String,
    /// Part OBJ files relative to the database directory.
    pub parts: Vec<String>,
    /// Hinge of an articulated object.
    pub hinge: Option<Hinge>,
    /// Grid file relative to the database directory.
    pub grids: String,
}

/// `db.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DbIndex {
    /// Always "sight-retrieval-db".
    pub format: String,
    /// Format version.
    pub version: u32,
    /// Encoders the features were made with.
    pub encoders: EncoderSpec,
    /// Crop the image features were made with.
    pub crop: CropConfig,
    /// Minimum cosine similarity of task text features for an entry to be considered.
    pub text_threshold: f64,
    /// The keys, in feature-row order.
    pub entries: Vec<Entry>,
    /// Meshes by instance.
    pub meshes: BTreeMap<String, DbMesh>,
    /// SDF grid cell side, metres.
    pub grid_cell: f64,
    /// The checkpoint whose encoders made the features (used by queries by default).
    pub checkpoint: String,
}

/// An opened database.
pub struct Database {
    /// Directory.
    pub root: PathBuf,
    /// Index.
    pub index: DbIndex,
    /// Image features `(N, Di)`, centred on their mean and unit-normalised.
    pub image: Tensor,
    /// Mean of the stored image features `(1, Di)`, subtracted from queries too: a component all
    /// crops share (a jointly trained CNN's pooled activations have a large one) would otherwise
    /// push every cosine towards 1 and hide the differences retrieval needs.
    pub image_mean: Tensor,
    /// Unit-normalised pooled text features `(N, Dt)`.
    pub text: Tensor,
    /// Part meshes and grids of instances read so far: parsing them from disk on every request
    /// cost more than the retrieval itself.
    loaded: Mutex<Loaded>,
}

#[derive(Default)]
struct Loaded {
    meshes: HashMap<String, Vec<Mesh>>,
    grids: HashMap<String, Vec<SdfGrid>>,
}

/// The answer of a query.
#[derive(Clone, Debug, PartialEq)]
pub struct Hit {
    /// Row of the entry.
    pub row: usize,
    /// The entry.
    pub entry: Entry,
    /// Cosine similarity of the image features.
    pub image_score: f64,
    /// Cosine similarity of the task texts.
    pub text_score: f64,
}

/// Rows of `t` scaled to unit length (zero rows stay zero).
pub(crate) fn unit_rows(t: &Tensor) -> Result<Tensor> {
    let n = t
        .sqr()?
        .sum_keepdim(D::Minus1)?
        .sqrt()?
        .clamp(1e-12, f64::MAX)?;
    Ok(t.broadcast_div(&n)?)
}

/// Pooled text features `(B, Dt)` of task texts: the masked mean of the encoder's token features.
pub fn text_features(model: &SightModel, texts: &[&str]) -> Result<Tensor> {
    let f = model.text.encode(texts)?;
    let m = f.mask.unsqueeze(D::Minus1)?;
    let count = m.sum(1)?.clamp(1.0, f64::MAX)?;
    Ok(f.tokens.broadcast_mul(&m)?.sum(1)?.broadcast_div(&count)?)
}

/// Image features `(B, Di)` of crops `(B, 3, S, S)`.
pub fn image_features(model: &SightModel, crops: &Tensor) -> Result<Tensor> {
    Ok(model.image.encode(crops)?)
}

/// Builds a database from the training split of `data` with `model`'s encoders.
pub fn build(
    ds: &Dataset,
    model: &SightModel,
    checkpoint: &Path,
    out: &Path,
    grid_cell: f64,
    text_threshold: f64,
) -> Result<Database> {
    let ex = crate::train::data::prepare(
        ds,
        Some(Split::Train),
        &model.cfg.layout,
        &model.cfg.crop,
        model.cfg.frames,
        None,
    )?;
    if ex.is_empty() {
        bail!(
            "{}: no training sequences to build a database from",
            ds.root.display()
        );
    }
    std::fs::create_dir_all(out.join("grids"))
        .with_context(|| format!("cannot create {}", out.display()))?;
    let s = model.cfg.crop.size as usize;
    let mut img_rows = Vec::new();
    let mut txt_rows = Vec::new();
    for chunk in ex.chunks(64) {
        let crops: Vec<f32> = chunk.iter().flat_map(|e| e.crop.iter().copied()).collect();
        let crops = Tensor::from_vec(crops, (chunk.len(), 3, s, s), &Device::Cpu)?;
        img_rows.push(image_features(model, &crops)?);
        let texts: Vec<&str> = chunk.iter().map(|e| e.info.task.as_str()).collect();
        txt_rows.push(text_features(model, &texts)?);
    }
    let image = Tensor::cat(&img_rows, 0)?;
    let text = Tensor::cat(&txt_rows, 0)?;
    let entries: Vec<Entry> = ex
        .iter()
        .map(|e| Entry {
            sequence: e.info.id.clone(),
            task: e.info.task.clone(),
            category: e.info.category.clone(),
            instance: e.info.instance.clone(),
        })
        .collect();
    let mut meshes = BTreeMap::new();
    let instances: std::collections::BTreeSet<&str> =
        ex.iter().map(|e| e.info.mesh.as_str()).collect();
    let pb = crate::util::progress(instances.len() as u64, "db meshes");
    for key in instances {
        let m = ds.load_mesh(key)?;
        let mut parts = Vec::new();
        let mut grid_tensors = HashMap::new();
        for (i, part) in m.parts.iter().enumerate() {
            let rel = format!("meshes/{key}/part{i}.obj");
            part.write_obj(&out.join(&rel))
                .with_context(|| format!("cannot write {rel}"))?;
            parts.push(rel);
            let g = SdfGrid::build(part, grid_cell, 0.02)
                .map_err(|e| anyhow!("mesh '{key}' part {i}: {e}"))?;
            grid_tensors.extend(grid_to_tensors(&g, i)?);
        }
        let grids = format!("grids/{key}.safetensors");
        crate::util::save_tensors(
            &out.join(&grids),
            &grid_tensors,
            BTreeMap::from([("format".into(), "sight-sdf-grids".into())]),
        )?;
        meshes.insert(
            key.to_string(),
            DbMesh {
                category: m.info.category.clone(),
                parts,
                hinge: m.info.hinge.clone(),
                grids,
            },
        );
        pb.inc(1);
    }
    pb.finish_and_clear();
    let checkpoint = std::fs::canonicalize(checkpoint)
        .unwrap_or_else(|_| checkpoint.to_path_buf())
        .display()
        .to_string();
    let index = DbIndex {
        format: DB_FORMAT.into(),
        version: DB_VERSION,
        encoders: model.cfg.encoders.clone(),
        crop: model.cfg.crop,
        text_threshold,
        entries,
        meshes,
        grid_cell,
        checkpoint,
    };
    let feats = HashMap::from([("image".to_string(), image), ("text".to_string(), text)]);
    crate::util::save_tensors(
        &out.join("features.safetensors"),
        &feats,
        BTreeMap::from([("format".into(), "sight-db-features".into())]),
    )?;
    crate::util::write_atomic(
        &out.join("db.json"),
        serde_json::to_string_pretty(&index)?.as_bytes(),
    )?;
    Database::open(out)
}

fn grid_to_tensors(g: &SdfGrid, part: usize) -> Result<HashMap<String, Tensor>> {
    let dev = Device::Cpu;
    let verts: Vec<f32> = g
        .vertices
        .iter()
        .flat_map(|v| [v.x as f32, v.y as f32, v.z as f32])
        .collect();
    Ok(HashMap::from([
        (
            format!("part{part}.distance"),
            Tensor::from_vec(g.distance.clone(), (g.dims[2], g.dims[1], g.dims[0]), &dev)?,
        ),
        (
            format!("part{part}.nearest"),
            Tensor::from_vec(g.nearest.clone(), (g.dims[2], g.dims[1], g.dims[0]), &dev)?,
        ),
        (
            format!("part{part}.vertices"),
            Tensor::from_vec(verts, (g.vertices.len(), 3), &dev)?,
        ),
        (
            format!("part{part}.origin_cell"),
            Tensor::new(
                &[
                    g.origin.x as f32,
                    g.origin.y as f32,
                    g.origin.z as f32,
                    g.cell as f32,
                ],
                &dev,
            )?,
        ),
    ]))
}

impl Database {
    /// Errors unless the database was built with `model`'s encoders and crop.
    pub fn require_model(&self, model: &SightModel) -> Result<()> {
        model
            .cfg
            .encoders
            .require_same(&self.index.encoders)
            .map_err(|e| anyhow!("retrieval database {}: {e}", self.root.display()))?;
        if model.cfg.crop != self.index.crop {
            bail!(
                "retrieval database {}: built with crop {:?}, the model uses {:?}",
                self.root.display(),
                self.index.crop,
                model.cfg.crop
            );
        }
        Ok(())
    }

    /// Queries with an image and a task through `model`'s encoders.
    pub fn query_image(
        &self,
        model: &SightModel,
        img: &image::RgbImage,
        wrist: (f64, f64),
        task: &str,
    ) -> Result<Hit> {
        self.query_crop(model, img, wrist, &model.cfg.crop, task)
    }

    /// [`Database::query_image`] with the crop centred on `centre` and shaped by `crop` (a whole
    /// image query: the image centre and scale 1).
    pub fn query_crop(
        &self,
        model: &SightModel,
        img: &image::RgbImage,
        centre: (f64, f64),
        crop: &crate::vision::CropConfig,
        task: &str,
    ) -> Result<Hit> {
        let crop =
            crate::vision::crop(img, centre.0, centre.1, crop).map_err(|e| anyhow!("crop: {e}"))?;
        let c = crate::vision::to_tensor(&crop, &Device::Cpu)?.unsqueeze(0)?;
        let f = image_features(model, &c)?.squeeze(0)?;
        let t = text_features(model, &[task])?.squeeze(0)?;
        self.query(&f, &t)
    }

    /// Opens and validates a database directory.
    pub fn open(root: &Path) -> Result<Database> {
        let p = root.join("db.json");
        let text = std::fs::read_to_string(&p)
            .with_context(|| format!("cannot read retrieval database {}", p.display()))?;
        let index: DbIndex = serde_json::from_str(&text)
            .map_err(|e| anyhow!("{}: invalid database index: {e}", p.display()))?;
        if index.format != DB_FORMAT || index.version != DB_VERSION {
            bail!(
                "{}: a '{}' version {} file, this build reads '{DB_FORMAT}' version {DB_VERSION}",
                p.display(),
                index.format,
                index.version
            );
        }
        let (t, _) =
            crate::util::load_tensors(&root.join("features.safetensors"), "sight-db-features")?;
        let get = |k: &str| {
            t.get(k).cloned().ok_or_else(|| {
                anyhow!(
                    "{}: missing tensor '{k}'",
                    root.join("features.safetensors").display()
                )
            })
        };
        let (image, text_t) = (get("image")?, get("text")?);
        let n = index.entries.len();
        if image.dims().first() != Some(&n)
            || text_t.dims().first() != Some(&n)
            || image.rank() != 2
            || text_t.rank() != 2
        {
            bail!(
                "{}: features have shapes {:?} / {:?} but there are {n} entries",
                root.display(),
                image.dims(),
                text_t.dims()
            );
        }
        for (i, e) in index.entries.iter().enumerate() {
            if !index.meshes.contains_key(&e.instance) {
                bail!(
                    "{}: entry {i} names unknown mesh '{}'",
                    p.display(),
                    e.instance
                );
            }
        }
        let image = image.to_dtype(DType::F32)?;
        // A NaN row would make every cosine NaN and retrieval pick an arbitrary entry.
        for (name, t) in [("image", &image), ("text", &text_t)] {
            let rows = t.to_dtype(DType::F32)?.to_vec2::<f32>()?;
            if let Some(i) = rows.iter().position(|r| r.iter().any(|v| !v.is_finite())) {
                bail!(
                    "{}: tensor '{name}' row {i} (entry '{}') holds NaN or infinite values",
                    root.join("features.safetensors").display(),
                    index.entries[i].instance
                );
            }
        }
        let image_mean = image.mean_keepdim(0)?;
        let image = unit_rows(&image.broadcast_sub(&image_mean)?)?;
        Ok(Database::from_parts(
            root.to_path_buf(),
            index,
            image,
            image_mean,
            unit_rows(&text_t.to_dtype(DType::F32)?)?,
        ))
    }

    /// The best entry for an image feature `(Di,)` and a text feature `(Dt,)`: highest cosine of
    /// mean-centred image features
    /// among entries with text cosine at least the threshold (all entries if none qualifies).
    pub fn query(&self, image_feature: &Tensor, text_feature: &Tensor) -> Result<Hit> {
        let f = unit_rows(
            &image_feature
                .to_dtype(DType::F32)?
                .reshape((1, ()))?
                .broadcast_sub(&self.image_mean)?,
        )?;
        let t = unit_rows(&text_feature.to_dtype(DType::F32)?.reshape((1, ()))?)?;
        let is: Vec<f32> = self.image.matmul(&f.t()?)?.flatten_all()?.to_vec1()?;
        let ts: Vec<f32> = self.text.matmul(&t.t()?)?.flatten_all()?.to_vec1()?;
        if is.iter().chain(&ts).any(|v| !v.is_finite()) {
            bail!("the query's features are not finite (the encoders gave NaN or infinite values)");
        }
        let thr = self.index.text_threshold as f32;
        let pick = |filter: bool| -> Option<usize> {
            (0..is.len())
                .filter(|&i| !filter || ts[i] >= thr)
                .max_by(|&a, &b| is[a].total_cmp(&is[b]).then(b.cmp(&a)))
        };
        let row = pick(true)
            .or_else(|| pick(false))
            .ok_or_else(|| anyhow!("the database is empty"))?;
        Ok(Hit {
            row,
            entry: self.index.entries[row].clone(),
            image_score: is[row] as f64,
            text_score: ts[row] as f64,
        })
    }

    /// A database from its parts: image features centred and unit-normalised with their mean,
    /// unit-normalised text features (as [`Database::open`] prepares them).
    pub fn from_parts(
        root: PathBuf,
        index: DbIndex,
        image: Tensor,
        image_mean: Tensor,
        text: Tensor,
    ) -> Database {
        Database {
            root,
            index,
            image,
            image_mean,
            text,
            loaded: Default::default(),
        }
    }

    /// The same entries keyed by other image features `(N, Di)`, one row per entry (for example
    /// whole-image features, to compare query kinds on equal terms), centred on their own mean.
    pub fn with_image_keys(&self, image: &Tensor) -> Result<Database> {
        let image = image.to_dtype(DType::F32)?;
        if image.dims().first() != Some(&self.index.entries.len()) || image.rank() != 2 {
            bail!(
                "retrieval database {}: {:?} image keys for {} entries",
                self.root.display(),
                image.dims(),
                self.index.entries.len()
            );
        }
        let mean = image.mean_keepdim(0)?;
        Ok(Database::from_parts(
            self.root.clone(),
            self.index.clone(),
            unit_rows(&image.broadcast_sub(&mean)?)?,
            mean,
            self.text.clone(),
        ))
    }

    fn loaded(&self) -> Result<std::sync::MutexGuard<'_, Loaded>> {
        self.loaded
            .lock()
            .map_err(|_| anyhow!("retrieval database cache poisoned by an earlier panic"))
    }

    /// The part meshes of an instance (read once, then from memory).
    pub fn meshes(&self, instance: &str) -> Result<Vec<Mesh>> {
        if let Some(m) = self.loaded()?.meshes.get(instance) {
            return Ok(m.clone());
        }
        let m = self
            .index
            .meshes
            .get(instance)
            .ok_or_else(|| anyhow!("no mesh '{instance}' in the database"))?;
        let parts: Vec<Mesh> = m
            .parts
            .iter()
            .map(|p| Mesh::read_obj(&self.root.join(p)).map_err(|e| anyhow!(e)))
            .collect::<Result<_>>()?;
        self.loaded()?
            .meshes
            .insert(instance.to_string(), parts.clone());
        Ok(parts)
    }

    /// The signed-distance grids of an instance's parts (read once, then from memory).
    pub fn grids(&self, instance: &str) -> Result<Vec<SdfGrid>> {
        if let Some(g) = self.loaded()?.grids.get(instance) {
            return Ok(g.clone());
        }
        let g = self.read_grids(instance)?;
        self.loaded()?.grids.insert(instance.to_string(), g.clone());
        Ok(g)
    }

    fn read_grids(&self, instance: &str) -> Result<Vec<SdfGrid>> {
        let m = self
            .index
            .meshes
            .get(instance)
            .ok_or_else(|| anyhow!("no mesh '{instance}' in the database"))?;
        let path = self.root.join(&m.grids);
        let (t, _) = crate::util::load_tensors(&path, "sight-sdf-grids")?;
        let what = path.display().to_string();
        let mut out = Vec::new();
        for part in 0..m.parts.len() {
            let get = |k: &str| {
                t.get(&format!("part{part}.{k}"))
                    .ok_or_else(|| anyhow!("{what}: missing tensor 'part{part}.{k}'"))
            };
            let dist = get("distance")?;
            let dims = dist.dims().to_vec();
            if dims.len() != 3 {
                bail!("{what}: part {part} distance grid is not 3-D");
            }
            let oc: Vec<f32> = get("origin_cell")?.to_vec1()?;
            let verts: Vec<f32> = get("vertices")?.flatten_all()?.to_vec1()?;
            let nearest: Vec<u32> = get("nearest")?.flatten_all()?.to_vec1()?;
            let vertices: Vec<nalgebra::Vector3<f64>> = verts
                .chunks_exact(3)
                .map(|c| nalgebra::Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64))
                .collect();
            if oc.len() != 4 || nearest.iter().any(|&i| i as usize >= vertices.len()) {
                bail!("{what}: part {part} grid is inconsistent");
            }
            out.push(SdfGrid {
                origin: nalgebra::Vector3::new(oc[0] as f64, oc[1] as f64, oc[2] as f64),
                cell: oc[3] as f64,
                dims: [dims[2], dims[1], dims[0]],
                distance: dist.flatten_all()?.to_vec1()?,
                nearest,
                vertices,
                inside_box: Default::default(),
            });
        }
        Ok(out)
    }
}
