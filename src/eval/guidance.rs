//! The guidance ablation (the paper's Table 4): ID / IV / CR of samples generated with no guidance
//! and with penetration guidance on the retrieved mesh, a random mesh of the same category, and the
//! ground-truth mesh. The metrics always use the ground-truth mesh, posed by the generated object
//! trajectory, with exact geometry.

use super::geometry::{GeometryMetrics, ObjectGeometry, SequenceGeometry, aggregate, sequence};
use crate::data::format::{Dataset, ObjectMesh, SequenceInfo, Split};
use crate::diffusion::sampler::{Guidance, SampleSettings};
use crate::geometry::mesh::Mesh;
use crate::guidance::penetration::{ExactPart, PenetrationGuidance};
use crate::guidance::sdf::SdfGrid;
use crate::hand::HandModel;
use crate::hand::pair::HandPair;
use crate::model::SightModel;
use crate::motion::{Motion, Side};
use crate::retrieval::Database;
use crate::train::data::crop_centre;
use anyhow::Result;
use candle_core::DType;
use rand::{Rng, SeedableRng};
use std::collections::{BTreeMap, HashMap};

/// Which mesh guides the sampler.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum MeshSource {
    /// No guidance.
    None,
    /// The mesh the database retrieves for the image and task.
    Retrieved,
    /// A random database mesh of the ground truth's category.
    Random,
    /// The ground-truth mesh.
    Truth,
}

impl MeshSource {
    /// All four, in table order.
    pub const ALL: [MeshSource; 4] = [
        MeshSource::None,
        MeshSource::Random,
        MeshSource::Retrieved,
        MeshSource::Truth,
    ];

    /// Row label.
    pub fn label(self) -> &'static str {
        match self {
            MeshSource::None => "no guidance",
            MeshSource::Retrieved => "retrieved mesh",
            MeshSource::Random => "random mesh of the category",
            MeshSource::Truth => "ground-truth mesh",
        }
    }
}

/// Settings of the ablation.
#[derive(Clone, Debug)]
pub struct AblationConfig {
    /// Sequences per task.
    pub per_task: usize,
    /// Sampler.
    pub settings: SampleSettings,
    /// Guidance scale.
    pub scale: f64,
    /// Fraction of steps before guidance starts.
    pub start: f64,
    /// IV voxel and CR distance, metres.
    pub voxel: f64,
    /// Guide with exact inside tests instead of the grids.
    pub exact: bool,
}

/// Results: per source the metrics, plus ground truth and retrieval accuracy.
#[derive(Clone, Debug, Default)]
pub struct Ablation {
    /// Metrics per mesh source.
    pub rows: BTreeMap<MeshSource, GeometryMetrics>,
    /// Metrics of the ground-truth motions.
    pub truth: GeometryMetrics,
    /// Share of queries that retrieved the right category, and the right instance.
    pub retrieval: (f64, f64),
    /// Mean seconds per denoising step, unguided and guided.
    pub step_seconds: (f64, f64),
}

/// Builds the penetration guidance of each mesh source for a test sequence, caching the
/// ground-truth grids and drawing random meshes from a seeded generator.
pub struct GuidanceBuilder<'a> {
    model: &'a SightModel,
    db: &'a Database,
    hands32: HandPair,
    by_cat: HashMap<String, Vec<String>>,
    rng: rand_chacha::ChaCha8Rng,
    gt_grids: HashMap<String, Vec<SdfGrid>>,
    scale: f64,
    start: f64,
    exact: bool,
}

impl<'a> GuidanceBuilder<'a> {
    /// A builder with the guidance `scale`, the fraction of steps before it `start`s, and the
    /// `exact` inside tests or the database's grids.
    pub fn new(
        model: &'a SightModel,
        db: &'a Database,
        hands: &HandPair,
        scale: f64,
        start: f64,
        exact: bool,
    ) -> Result<GuidanceBuilder<'a>> {
        let mut by_cat: HashMap<String, Vec<String>> = HashMap::new();
        for (k, m) in &db.index.meshes {
            by_cat
                .entry(m.category.clone())
                .or_default()
                .push(k.clone());
        }
        Ok(GuidanceBuilder {
            model,
            db,
            hands32: hands.to(DType::F32)?,
            by_cat,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(7),
            gt_grids: HashMap::new(),
            scale,
            start,
            exact,
        })
    }

    /// The guidance from `src` for sequence `s` whose ground-truth mesh is `gt` and for which the
    /// database retrieved instance `retrieved` (None for no guidance or an empty category); it
    /// covers every hand the sequence has (both for a two-hand sequence).
    pub fn build(
        &mut self,
        src: MeshSource,
        s: &SequenceInfo,
        gt: &ObjectMesh,
        retrieved: &str,
    ) -> Result<Option<PenetrationGuidance>> {
        let exact = self.exact;
        let (grids, meshes): (Vec<SdfGrid>, Vec<Mesh>) = match src {
            MeshSource::None => return Ok(None),
            MeshSource::Retrieved => (
                self.db.grids(retrieved)?,
                if exact {
                    self.db.meshes(retrieved)?
                } else {
                    vec![]
                },
            ),
            MeshSource::Random => {
                let pool = self
                    .by_cat
                    .get(s.category.as_str())
                    .cloned()
                    .unwrap_or_default();
                if pool.is_empty() {
                    return Ok(None);
                }
                let pick = &pool[self.rng.random_range(0..pool.len())];
                (
                    self.db.grids(pick)?,
                    if exact { self.db.meshes(pick)? } else { vec![] },
                )
            }
            MeshSource::Truth => {
                if !self.gt_grids.contains_key(&s.mesh) {
                    let g = gt
                        .parts
                        .iter()
                        .map(|p| SdfGrid::build(p, self.db.index.grid_cell, 0.02))
                        .collect::<Result<Vec<_>>>()?;
                    self.gt_grids.insert(s.mesh.clone(), g);
                }
                (
                    self.gt_grids[&s.mesh].clone(),
                    if exact { gt.parts.clone() } else { vec![] },
                )
            }
        };
        let exact = meshes
            .iter()
            .map(ExactPart::new)
            .collect::<std::result::Result<Vec<_>, String>>()
            .map_err(|e| anyhow::anyhow!(e))?;
        Ok(Some(PenetrationGuidance::for_model(
            self.model,
            crate::ros::pipeline::guided_hands(&self.hands32, two_hands(s)),
            grids,
            exact,
            self.scale,
            self.start,
        )))
    }
}

/// Whether a test sequence has two hands: it is then sampled with two, so that samples and ground
/// truth are comparable, and guided on both.
pub fn two_hands(s: &SequenceInfo) -> bool {
    s.hands.contains(&Side::Left) && s.hands.contains(&Side::Right)
}

/// ID / IV / CR of a motion against the ground-truth object geometry.
pub fn metrics_of(
    m: &Motion,
    geom: &ObjectGeometry,
    right: &HandModel,
    left: &HandModel,
    voxel: f64,
) -> Result<SequenceGeometry> {
    let hands = crate::render::preview::hand_meshes(m, None, right, left)?;
    let poses = m
        .object
        .as_ref()
        .map(|o| o.parts.clone())
        .unwrap_or_default();
    sequence(&hands, &poses, geom, voxel, 0.005)
}

/// Runs the ablation on the test split.
pub fn run(
    model: &SightModel,
    ds: &Dataset,
    db: &Database,
    hands: &HandPair,
    cfg: &AblationConfig,
) -> Result<Ablation> {
    let (right, left) = (&hands.right, &hands.left);
    let chosen = super::pick_per_task(ds, Split::Test, cfg.per_task);
    let seqs: Vec<&SequenceInfo> = chosen.values().flatten().copied().collect();
    let mut builder = GuidanceBuilder::new(model, db, hands, cfg.scale, cfg.start, cfg.exact)?;
    let pb = crate::util::progress((seqs.len() * MeshSource::ALL.len()) as u64, "ablation");
    let mut per: BTreeMap<MeshSource, Vec<SequenceGeometry>> = BTreeMap::new();
    let mut truth = Vec::new();
    let (mut cat_ok, mut inst_ok) = (0usize, 0usize);
    let (mut t_plain, mut n_plain, mut t_guided, mut n_guided) = (0.0, 0usize, 0.0, 0usize);
    for (i, s) in seqs.iter().enumerate() {
        let gt_mesh = ds.load_mesh(&s.mesh)?;
        let geom = ObjectGeometry::new(&gt_mesh.parts, cfg.voxel)?;
        truth.push(metrics_of(
            &ds.load_motion(s)?,
            &geom,
            right,
            left,
            cfg.voxel,
        )?);
        let img = ds.load_image(s)?;
        let wrist = crop_centre(s);
        let hit = db.query_image(model, &img, wrist, &s.task)?;
        cat_ok += (hit.entry.category == s.category) as usize;
        inst_ok += (hit.entry.instance == s.instance) as usize;
        for src in MeshSource::ALL {
            let guidance = builder.build(src, s, &gt_mesh, &hit.entry.instance)?;
            let mut req = super::sequence_request(model, s, &img);
            req.settings = SampleSettings {
                seed: cfg.settings.seed + i as u64,
                ..cfg.settings.clone()
            };
            let start = std::time::Instant::now();
            let mut steps = 0usize;
            let m = model.generate(
                &req,
                guidance.as_ref().map(|g| g as &dyn Guidance),
                &mut |_, _| steps += 1,
            )?;
            let secs = start.elapsed().as_secs_f64();
            if guidance.is_some() {
                t_guided += secs;
                n_guided += steps;
            } else {
                t_plain += secs;
                n_plain += steps;
            }
            per.entry(src)
                .or_default()
                .push(metrics_of(&m[0], &geom, right, left, cfg.voxel)?);
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    let n = seqs.len().max(1) as f64;
    Ok(Ablation {
        rows: per.iter().map(|(k, v)| (*k, aggregate(v))).collect(),
        truth: aggregate(&truth),
        retrieval: (cat_ok as f64 / n, inst_ok as f64 / n),
        step_seconds: (
            t_plain / n_plain.max(1) as f64,
            t_guided / n_guided.max(1) as f64,
        ),
    })
}

/// The ablation as a Markdown table.
pub fn markdown(a: &Ablation) -> String {
    let mut s = String::from("| guidance mesh | ID (cm) | IV (cm^3) | CR |\n|---|---|---|---|\n");
    s += &format!(
        "| ground-truth motion | {:.3} | {:.3} | {:.3} |\n",
        a.truth.id_cm, a.truth.iv_cm3, a.truth.cr
    );
    for (k, m) in &a.rows {
        s += &format!(
            "| {} | {:.3} | {:.3} | {:.3} |\n",
            k.label(),
            m.id_cm,
            m.iv_cm3,
            m.cr
        );
    }
    s += &format!(
        "\nretrieval: right category {:.0}%, right instance {:.0}% of {} queries; denoising step {:.1} ms unguided, {:.1} ms guided ({:.2}x)\n",
        a.retrieval.0 * 100.0,
        a.retrieval.1 * 100.0,
        a.truth.n,
        a.step_seconds.0 * 1e3,
        a.step_seconds.1 * 1e3,
        a.step_seconds.1 / a.step_seconds.0.max(1e-12)
    );
    s
}
