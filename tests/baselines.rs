//! The Text2HOI baseline and Table 3's per-condition models on a tiny synthetic set: Text2HOI's
//! loss falls, it samples finite motions of the model's shape from the object's point cloud, its
//! checkpoint round-trips; `--cond text|image` trains models that ignore the other condition.

mod common;
use common::*;
use sight::data::format::{Dataset, Split};
use sight::model::SightModel;
use sight::model::infer::Request;

fn ddim(steps: usize, seed: u64) -> sight::diffusion::sampler::SampleSettings {
    sight::diffusion::sampler::SampleSettings {
        kind: sight::diffusion::sampler::SamplerKind::Ddim { steps, eta: 0.0 },
        seed,
        target: sight::diffusion::sampler::GuidanceTarget::PredictedX0,
    }
}

/// Column `col` of a checkpoint's train_log.csv per epoch (3: total train loss, 4: its x0 term).
fn losses(ck: &std::path::Path, col: usize) -> Vec<f64> {
    std::fs::read_to_string(ck.join("train_log.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(col).unwrap().parse().unwrap())
        .collect()
}

fn flat(m: &sight::motion::Motion) -> Vec<f64> {
    m.hands
        .iter()
        .flat_map(|h| h.wrist.iter().flat_map(|w| [w.x, w.y, w.z]))
        .chain(m.object.iter().flat_map(|o| {
            o.parts
                .iter()
                .flat_map(|p| p.iter().flat_map(|q| q.translation.vector.iter().copied()))
        }))
        .collect()
}

#[test]
fn text2hoi_trains_samples_from_the_object_and_round_trips() {
    let data = tiny_dataset("t2h");
    let dir = data.parent().unwrap().to_path_buf();
    let ck = dir.join("text2hoi");
    // The tiny config at a learning rate that moves in a few dozen steps.
    let cfg = tiny_config(&dir, 15);
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cfg).unwrap()).unwrap();
    json["lr"] = serde_json::json!(2e-3);
    // The second stage, cut to a few steps on few-step first-stage samples.
    json["refiner"] =
        serde_json::json!({"iterations": 40, "batch": 8, "sample_steps": 2, "lr": 2e-3});
    std::fs::write(&cfg, json.to_string()).unwrap();
    train(&data, &ck, &cfg, &["--arch", "text2hoi", "--batch", "4"]);
    let (total, rec) = (losses(&ck, 3), losses(&ck, 4));
    assert_eq!(total.len(), 15);
    assert!(
        total[14] < 0.8 * total[0],
        "the loss did not fall: {total:?}"
    );
    assert!(rec[14] < 0.8 * rec[0], "the x0 loss did not fall: {rec:?}");
    let m = SightModel::load(&ck, &Default::default()).unwrap();
    assert_eq!(m.cfg.arch, sight::denoiser::Arch::Text2Hoi);
    assert_eq!(m.cfg.label(), "Text2HOI");
    // The refiner trained its steps, and its L2 to the truth fell from the first stage's samples
    // as they came (its offsets start at zero). Each step scores fresh samples of a new batch, so
    // the term is compared as means over the first and last ten steps.
    assert_eq!(m.cfg.refiner.as_ref().map(|r| r.trained), Some(40));
    let log: Vec<Vec<f64>> = std::fs::read_to_string(ck.join("refiner_log.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(log.len(), 40);
    assert!(
        log.iter().flatten().all(|v| v.is_finite() && *v >= 0.0),
        "{log:?}"
    );
    let mean = |r: &[Vec<f64>]| r.iter().map(|l| l[2]).sum::<f64>() / r.len() as f64;
    let (first, last) = (mean(&log[..10]), mean(&log[30..]));
    assert!(
        last < 0.9 * first,
        "the refiner's L2 to the truth did not fall: {first} -> {last}: {log:?}"
    );
    eprintln!("refiner L2 {first} -> {last}");
    let ds = Dataset::open(&data).unwrap();
    let s = ds.sequences(Some(Split::Test)).next().unwrap();
    let img = ds.load_image(s).unwrap();
    let points = sight::train::text2hoi::canonical_points(&ds.load_mesh(&s.mesh).unwrap()).unwrap();
    // The ground-truth contact maps mark some points of each object and not all of them.
    let hands = sight::hand::pair::HandPair::builtin();
    let maps = sight::train::text2hoi::prepare(&ds, ds.sequences(None), &hands).unwrap();
    let touched: f32 = maps.values().flat_map(|o| &o.contact).sum();
    let total = (maps.len() * sight::denoiser::text2hoi::POINTS) as f32;
    assert!(
        touched > 0.0 && touched < 0.5 * total,
        "{touched} of {total}"
    );
    let mut req = sight::eval::sequence_request(&m, s, &img);
    req.samples = 2;
    req.settings = ddim(4, 3);
    // Without the object it says what it needs.
    let e = format!(
        "{:#}",
        m.generate(&req, None, &mut |_, _| {}).err().unwrap()
    );
    assert!(e.contains("point cloud"), "{e}");
    req.object = Some(&points);
    let a = m.generate(&req, None, &mut |_, _| {}).unwrap();
    assert_eq!(a.len(), 2);
    // The refiner moves the hands of the first stage's samples and leaves the object alone.
    let first = m
        .generate(
            &Request {
                refine: false,
                ..req.clone()
            },
            None,
            &mut |_, _| {},
        )
        .unwrap();
    let wrists = |m: &sight::motion::Motion| {
        flat(&sight::motion::Motion {
            object: None,
            ..m.clone()
        })
    };
    assert_ne!(wrists(&a[0]), wrists(&first[0]));
    let obj = |m: &sight::motion::Motion| m.object.as_ref().unwrap().parts[0][5].translation.vector;
    assert!((obj(&a[0]) - obj(&first[0])).norm() < 1e-5);
    for motion in &a {
        assert_eq!(motion.frames(), m.cfg.frames);
        assert_eq!(motion.hands.len(), if req.two_hands { 2 } else { 1 });
        assert!(motion.object.is_some());
        assert!(flat(motion).iter().all(|v| v.is_finite()));
    }
    // The estimated contact map depends on the object: another mesh changes the samples.
    let other = ds
        .sequences(None)
        .find(|o| o.mesh != s.mesh)
        .expect("two meshes");
    let other_pts =
        sight::train::text2hoi::canonical_points(&ds.load_mesh(&other.mesh).unwrap()).unwrap();
    let mut req2: Request = req.clone();
    req2.object = Some(&other_pts);
    let b = m.generate(&req2, None, &mut |_, _| {}).unwrap();
    assert_ne!(flat(&a[0]), flat(&b[0]));
    // Saved and loaded again, the model samples the same motions.
    let copy = dir.join("copy");
    m.save(&copy).unwrap();
    let m2 = SightModel::load(&copy, &Default::default()).unwrap();
    assert_eq!(m2.cfg, m.cfg);
    let c = m2.generate(&req, None, &mut |_, _| {}).unwrap();
    assert_eq!(flat(&a[0]), flat(&c[0]));
    assert_eq!(flat(&a[1]), flat(&c[1]));
}

#[test]
fn one_model_per_condition_set_ignores_the_other_condition() {
    let data = tiny_dataset("cond");
    let dir = data.parent().unwrap().to_path_buf();
    let cfg = tiny_config(&dir, 1);
    let ds = Dataset::open(&data).unwrap();
    let s = ds.sequences(Some(Split::Test)).next().unwrap();
    let other = ds
        .sequences(None)
        .find(|o| o.task != s.task)
        .expect("two tasks");
    let img = ds.load_image(s).unwrap();
    let img2 = ds.load_image(other).unwrap();
    for (cond, text, image) in [("text", true, false), ("image", false, true)] {
        let ck = dir.join(cond);
        train(&data, &ck, &cfg, &["--cond", cond]);
        let m = SightModel::load(&ck, &Default::default()).unwrap();
        assert_eq!((m.cfg.text_cond, m.cfg.image_cond), (text, image), "{cond}");
        let mut req = Request::new(&m, &img, Some(sight::train::data::crop_centre(s)), &s.task);
        req.settings = ddim(3, 1);
        req.articulated = Some(s.articulated);
        let a = flat(&m.generate(&req, None, &mut |_, _| {}).unwrap()[0]);
        // Change only the condition the model was not trained on: the sample stays the same.
        let mut req2 = req.clone();
        if text {
            req2.image = &img2;
        } else {
            req2.task = &other.task;
        }
        let b = flat(&m.generate(&req2, None, &mut |_, _| {}).unwrap()[0]);
        assert_eq!(a, b, "{cond}-only model moved with the other condition");
        // Changing the condition it was trained on does move it.
        let mut req3 = req.clone();
        if text {
            req3.task = &other.task;
        } else {
            req3.image = &img2;
        }
        let c = flat(&m.generate(&req3, None, &mut |_, _| {}).unwrap()[0]);
        assert_ne!(a, c, "{cond}-only model ignores its own condition");
    }
}
