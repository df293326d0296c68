//! The evaluation suite and the baselines end to end on tiny configurations: every `--arch`
//! trains, samples and round-trips through its checkpoint; `sight eval` writes a report with the
//! paper's tables, every number, and the figures.

mod common;
use common::*;

#[test]
fn every_baseline_trains_samples_and_round_trips() {
    let data = tiny_dataset("arch");
    let dir = data.parent().unwrap().to_path_buf();
    let cfg = tiny_config(&dir, 1);
    let ds = sight::data::format::Dataset::open(&data).unwrap();
    let s = ds
        .sequences(Some(sight::data::format::Split::Test))
        .next()
        .unwrap();
    for (arch, image) in [
        ("mdm", false),
        ("motiondiffuse", true),
        ("remodiffuse", false),
    ] {
        let ck = dir.join(arch);
        let extra: &[&str] = if image {
            &["--arch", arch, "--image-cond"]
        } else {
            &["--arch", arch]
        };
        common::train(&data, &ck, &cfg, extra);
        let m = sight::model::SightModel::load(&ck, &Default::default()).unwrap();
        assert_eq!(serde_json::to_value(m.cfg.arch).unwrap(), arch);
        assert_eq!(m.cfg.image_cond, image);
        if arch == "motiondiffuse" {
            // MotionDiffuse samples without classifier-free guidance, so trains without dropout.
            assert_eq!((m.cfg.cfg_scale, m.cfg.denoiser.cond_drop), (1.0, 0.0));
        }
        if arch == "remodiffuse" {
            // The bank holds training motions only, one entry per task seen in training.
            assert!(!m.cfg.bank.is_empty());
            let train_ids: Vec<&str> = ds
                .sequences(Some(sight::data::format::Split::Train))
                .map(|s| s.id.as_str())
                .collect();
            assert!(
                m.cfg
                    .bank
                    .iter()
                    .flat_map(|b| &b.ids)
                    .all(|id| train_ids.contains(&id.as_str()))
            );
            assert_eq!(m.bank.len(), m.cfg.bank.len());
            // New models take the official retrieval path (encoder, own dropout, four-way mix).
            assert!(m.cfg.denoiser.retrieval.is_some());
        }
        let out = dir.join(format!("{arch}.json"));
        ok(&sight(&[
            "sample",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--image",
            data.join(&s.image).to_str().unwrap(),
            "--task",
            &s.task,
            "--steps",
            "4",
            "--out",
            out.to_str().unwrap(),
        ]));
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        assert_eq!(json["samples"].as_array().unwrap().len(), 1, "{arch}");
    }
    // A ReMoDiffuse checkpoint without its bank tensor names the missing tensor.
    let weights = dir.join("remodiffuse/model.safetensors");
    let (mut tensors, meta) = sight::util::load_tensors(&weights, "sight-model").unwrap();
    tensors.remove("bank.0");
    sight::util::save_tensors(&weights, &tensors, meta).unwrap();
    let e = format!(
        "{:#}",
        sight::model::SightModel::load(&dir.join("remodiffuse"), &Default::default())
            .err()
            .unwrap()
    );
    assert!(e.contains("bank.0"), "{e}");
}

#[test]
fn the_suite_writes_a_report_for_a_tiny_run() {
    let (data, dir, ck) = tiny_trained("suite", 1);
    let (d, c, db, baseline, rep) = (
        data.to_str().unwrap(),
        ck.to_str().unwrap(),
        dir.join("db"),
        dir.join("mdm"),
        dir.join("report"),
    );
    common::train(&data, &baseline, &tiny_config(&dir, 1), &["--arch", "mdm"]);
    ok(&sight(&[
        "db",
        "build",
        "--data",
        d,
        "--checkpoint",
        c,
        "--out",
        db.to_str().unwrap(),
        "--grid-cell",
        "0.01",
    ]));
    let clf = dir.join("classifier");
    ok(&sight(&[
        "eval",
        "classifier",
        "--data",
        d,
        "--out",
        clf.to_str().unwrap(),
        "--epochs",
        "2",
    ]));
    // Without a classifier the suite says which file is missing and how to make one.
    let e = sight(&[
        "eval",
        "--checkpoint",
        c,
        "--data",
        d,
        "--classifier",
        dir.join("none").to_str().unwrap(),
    ]);
    assert!(!e.status.success());
    let msg = String::from_utf8_lossy(&e.stderr);
    assert!(
        msg.contains("classifier.json") && msg.contains("sight eval classifier"),
        "{msg}"
    );
    let args = [
        "eval",
        "--checkpoint",
        c,
        "--data",
        d,
        "--db",
        db.to_str().unwrap(),
        "--classifier",
        clf.to_str().unwrap(),
        "--baseline",
        baseline.to_str().unwrap(),
        "--runs",
        "2",
        "--per-task",
        "0",
        "--steps",
        "3",
        "--out",
        rep.to_str().unwrap(),
    ];
    ok(&sight(&args));
    let md = std::fs::read_to_string(rep.join("report.md")).unwrap();
    for needle in [
        "Table 1",
        "Table 3",
        "Table 4",
        "Chamfer",
        "Ground truth",
        "MDM (1 ep)",
        "SIGHT-Fusion (1 ep) + guidance",
        "Rand. mesh in category",
        "Retrieved mesh, gradient on the posterior mean",
        "Random (same category)",
        "detector-jittered wrist",
        "Object Img.",
        "Accuracy against the recorded future",
        "task's mean path (no image)",
        "nearest training crop, same task",
        "floor: mean of other futures of the same present",
    ] {
        assert!(md.contains(needle), "report.md lacks '{needle}':\n{md}");
    }
    assert!(rep.join("accuracy.png").exists());
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rep.join("report.json")).unwrap()).unwrap();
    let tables = json["tables"].as_array().unwrap();
    assert_eq!(tables.len(), 3);
    for t in tables {
        for row in t[1].as_array().unwrap() {
            let runs = row["runs"].as_array().unwrap();
            assert_eq!(runs.len(), 2, "one score set per run");
            for r in runs {
                for k in [
                    "acc",
                    "fid",
                    "div_halves",
                    "div_pairs",
                    "id_cm",
                    "iv_cm3",
                    "cr",
                ] {
                    let v = r[k].as_f64().unwrap_or(f64::NAN);
                    assert!(v.is_finite() && v >= -1e-9, "{k} = {v}");
                }
                assert!(r["acc"].as_f64().unwrap() <= 1.0);
            }
        }
    }
    // The ground truth's own accuracy is the classifier's on the same sequences.
    assert_eq!(json["truth"]["runs"].as_array().unwrap().len(), 2);
    assert_eq!(json["chamfer"].as_array().unwrap().len(), 3);
    for png in ["per_action.png", "trajectories.png"] {
        let img = image::open(rep.join(png)).unwrap();
        assert!(img.width() > 100 && img.height() > 100, "{png}");
    }
    // Every cell carries a bootstrap interval that holds its mean (the intervals are centred).
    for t in tables {
        for row in t[1].as_array().unwrap() {
            let runs = row["runs"].as_array().unwrap();
            let mean = runs.iter().map(|r| r["fid"].as_f64().unwrap()).sum::<f64>() / 2.0;
            let ci = row["ci"]["fid"].as_array().unwrap();
            let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
            assert!(lo <= mean + 1e-9 && mean <= hi + 1e-9, "{lo} {mean} {hi}");
        }
    }
    // Table 3 the paper's way: one model per condition set, in the order text, image, both.
    let cfg = tiny_config(&dir, 1);
    // A model of `config` trained on condition set `cond` into `name`; its path.
    let train = |name: &str, config: &std::path::Path, cond: &str| {
        let ck = dir.join(name);
        common::train(&data, &ck, config, &["--cond", cond]);
        ck.to_str().unwrap().to_string()
    };
    let mut per_cond: Vec<String> = ["text", "image"]
        .iter()
        .map(|c| train(&format!("cond-{c}"), &cfg, c))
        .collect();
    per_cond.push(c.to_string());
    let mut args2: Vec<String> = args.iter().map(|s| s.to_string()).collect();
    let at = args2.iter().position(|a| a == "--runs").unwrap();
    args2.splice(
        at..at,
        ["--cond-checkpoints".to_string(), per_cond.join(",")],
    );
    let rep2 = dir.join("report2");
    *args2.last_mut().unwrap() = rep2.to_str().unwrap().to_string();
    ok(&sight(
        &args2.iter().map(String::as_str).collect::<Vec<_>>(),
    ));
    let md = std::fs::read_to_string(rep2.join("report.md")).unwrap();
    for needle in [
        "one model per condition set",
        "| Text (1 ep) |",
        "| Object Img. (1 ep) |",
        "| Text + Object Img. (1 ep) + Guidance |",
    ] {
        assert!(md.contains(needle), "report.md lacks '{needle}':\n{md}");
    }
    // The scene rows the same way: two models trained on scene crops, in the paper's row order.
    let scene_cfg = dir.join("train_scene.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cfg).unwrap()).unwrap();
    v["crop"]["scene"] = true.into();
    v["crop"]["scale"] = 1.0.into();
    std::fs::write(&scene_cfg, v.to_string()).unwrap();
    let scene: Vec<String> = ["image", "both"]
        .iter()
        .map(|c| train(&format!("scene-{c}"), &scene_cfg, c))
        .collect();
    let mut args3 = args2.clone();
    args3.splice(
        at..at,
        ["--scene-cond-checkpoints".to_string(), scene.join(",")],
    );
    let rep3 = dir.join("report3");
    *args3.last_mut().unwrap() = rep3.to_str().unwrap().to_string();
    ok(&sight(
        &args3.iter().map(String::as_str).collect::<Vec<_>>(),
    ));
    let md = std::fs::read_to_string(rep3.join("report.md")).unwrap();
    let rows = [
        "| Text (1 ep) |",
        "| Scene Img. (1 ep) |",
        "| Object Img. (1 ep) |",
        "| Text + Scene Img. (1 ep) |",
        "| Text + Object Img. (1 ep) |",
    ];
    let at_row: Vec<usize> = rows
        .iter()
        .map(|r| {
            md.find(r)
                .unwrap_or_else(|| panic!("report.md lacks '{r}':\n{md}"))
        })
        .collect();
    assert!(
        at_row.windows(2).all(|w| w[0] < w[1]),
        "rows out of the paper's order:\n{md}"
    );
    // A wrist-crop model in a scene place is refused, naming it.
    args3[at + 1] = format!("{},{}", per_cond[1], scene[1]);
    let e = sight(&args3.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!e.status.success());
    let msg = String::from_utf8_lossy(&e.stderr);
    assert!(
        msg.contains("cond-image") && msg.contains("wrist crops"),
        "{msg}"
    );
    // In the wrong order the checkpoints are refused, naming the one that does not fit.
    per_cond.swap(0, 1);
    args2[at + 1] = per_cond.join(",");
    let e = sight(&args2.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!e.status.success());
    let msg = String::from_utf8_lossy(&e.stderr);
    assert!(msg.contains("cond-image") && msg.contains("order"), "{msg}");
}

/// A guidance hook that records the batch it was given and pushes every value down by 0.1.
struct Recording(std::cell::RefCell<Vec<usize>>);

impl sight::diffusion::sampler::Guidance for Recording {
    fn gradient(
        &self,
        x0: &candle_core::Tensor,
        _: usize,
        _: usize,
        _: usize,
    ) -> candle_core::Result<Option<candle_core::Tensor>> {
        self.0.borrow_mut().push(x0.dim(0)?);
        Ok(Some((x0.ones_like()? * 0.1)?))
    }
}

#[test]
fn batched_requests_match_a_single_one_and_each_hook_steers_only_its_own() {
    use sight::data::format::{Dataset, Split};
    use sight::diffusion::sampler::{Guidance, GuidanceTarget, SampleSettings, SamplerKind};
    use sight::model::infer::Request;
    let (data, _dir, ck) = tiny_trained("batch", 1);
    let model = sight::model::SightModel::load(&ck, &Default::default()).unwrap();
    let ds = Dataset::open(&data).unwrap();
    let seqs: Vec<_> = ds.sequences(Some(Split::Train)).take(2).cloned().collect();
    let images: Vec<_> = seqs.iter().map(|s| ds.load_image(s).unwrap()).collect();
    let settings = SampleSettings {
        kind: SamplerKind::Ddim { steps: 5, eta: 0.0 },
        seed: 3,
        target: GuidanceTarget::PredictedX0,
    };
    let reqs: Vec<Request> = seqs
        .iter()
        .zip(&images)
        .enumerate()
        .map(|(i, (s, img))| Request {
            samples: i + 1,
            settings: settings.clone(),
            ..Request::new(&model, img, None, &s.task)
        })
        .collect();
    let x = |m: &sight::motion::Motion| m.hands[0].wrist.iter().map(|p| p.x).collect::<Vec<f64>>();
    // One request batched alone is the same as generating it.
    let single = model.generate(&reqs[0], None, &mut |_, _| {}).unwrap();
    let alone = model
        .generate_batch(&reqs[..1], &[None], &mut |_, _| {})
        .unwrap();
    assert_eq!(x(&single[0]), x(&alone[0][0]));
    // Two requests: K = 1 and K = 2 come back as such; a hook on the second sees only its 2 rows
    // and leaves the first request's sample exactly as without it.
    let plain = model
        .generate_batch(&reqs, &[None, None], &mut |_, _| {})
        .unwrap();
    assert_eq!((plain.len(), plain[0].len(), plain[1].len()), (2, 1, 2));
    let hook = Recording(Default::default());
    let steered = model
        .generate_batch(&reqs, &[None, Some(&hook as &dyn Guidance)], &mut |_, _| {})
        .unwrap();
    assert_eq!(*hook.0.borrow(), vec![2; 5]);
    assert_eq!(x(&plain[0][0]), x(&steered[0][0]));
    assert_ne!(x(&plain[1][0]), x(&steered[1][0]));
    // Requests with different samplers cannot share a batch.
    let other = Request {
        settings: SampleSettings {
            kind: SamplerKind::Ddpm,
            ..settings.clone()
        },
        ..reqs[1].clone()
    };
    let err = model
        .generate_batch(&[reqs[0].clone(), other], &[None, None], &mut |_, _| {})
        .unwrap_err();
    assert!(err.to_string().contains("share sampler"), "{err}");
}

#[test]
fn accuracy_scores_forecasts_against_the_recorded_future() {
    let (data, dir, ck) = tiny_trained("accuracy", 1);
    let d = data.to_str().unwrap();
    // A model with the present-state head in object axes, which starts every sample where it
    // reads the first frame off the image and turns it into camera axes by the object's
    // orientation it reads there.
    let present = dir.join("present");
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tiny_config(&dir, 1)).unwrap()).unwrap();
    let mut cfg = cfg.as_object().unwrap().clone();
    cfg.insert("image_spatial".into(), serde_json::json!(true));
    cfg.insert(
        "present".into(),
        serde_json::json!({"weight": 1.0, "hidden": 16}),
    );
    cfg.insert("axes".into(), serde_json::json!("object"));
    let pcfg = dir.join("present.json");
    std::fs::write(&pcfg, serde_json::Value::Object(cfg).to_string()).unwrap();
    common::train(&data, &present, &pcfg, &[]);
    let read = |out: &std::path::Path| -> Vec<serde_json::Value> {
        serde_json::from_str::<serde_json::Value>(
            &std::fs::read_to_string(out.join("accuracy.json")).unwrap(),
        )
        .unwrap()
        .as_array()
        .unwrap()
        .clone()
    };
    let run = |split: &str, out: &std::path::Path| {
        ok(&sight(&[
            "eval",
            "accuracy",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--baseline",
            present.to_str().unwrap(),
            "--data",
            d,
            "--split",
            split,
            "--samples",
            "3",
            "--steps",
            "3",
            "--floor-futures",
            "4",
            "--out",
            out.to_str().unwrap(),
        ]));
        read(out)
    };
    let out = dir.join("acc-test");
    let rows = run("test", &out);
    let labels: Vec<&str> = rows.iter().map(|r| r["label"].as_str().unwrap()).collect();
    // Each model's row (named by its checkpoint), the object-axes model's diagnostic, then the
    // rows that ignore or look up the image.
    assert_eq!(labels.len(), 7, "{labels:?}");
    assert_eq!(labels[0], "SIGHT-Fusion (1 ep) ck", "{labels:?}");
    assert_eq!(labels[1], "SIGHT-Fusion (1 ep) present", "{labels:?}");
    for want in [
        "diagnostic: task's mean path in the object's axes, SIGHT-Fusion (1 ep) present's head",
        "task's mean path (no image)",
        "diagnostic: task's mean path in the object's axes, true first frame",
        "nearest training crop, same task",
        "floor: mean of other futures of the same present",
    ] {
        assert!(labels.contains(&want), "{want} not in {labels:?}");
    }
    for r in &rows {
        let obj = &r["bodies"]["Object"];
        for k in ["first", "min_ade", "min_fde", "mean_ade", "mean_fde"] {
            let v = obj[k]["mean"].as_f64().unwrap();
            assert!(v.is_finite() && v >= 0.0, "{k} = {v} in {r}");
        }
        // The best of K samples is never worse than the average sample.
        let ade_all = obj["ade"].as_array().unwrap().last().unwrap()["mean"]
            .as_f64()
            .unwrap();
        assert!(
            obj["min_ade"]["mean"].as_f64().unwrap() <= ade_all + 1e-9,
            "{r}"
        );
    }
    let by = |label: &str| rows.iter().find(|r| r["label"] == label).unwrap().clone();
    // The floor knows the present: its first frame is the recorded one (to rounding, mm).
    let floor = by("floor: mean of other futures of the same present");
    assert!(
        floor["bodies"]["Object"]["first"]["mean"].as_f64().unwrap() < 1e-3,
        "{floor}"
    );
    // Samples are scored as the node publishes them, the right wrist starting at the answer
    // frame's origin, as every recorded one does.
    let wrist0 =
        |r: &serde_json::Value| r["bodies"]["RightWrist"]["first"]["mean"].as_f64().unwrap();
    assert!(
        wrist0(&rows[0]) < 1e-6 && wrist0(&rows[1]) < 1e-6,
        "{rows:?}"
    );
    assert!(out.join("accuracy.png").exists() && out.join("accuracy.md").exists());
    // On the training split, the nearest training crop of a sequence is its own: no error.
    let rows = run("train", &dir.join("acc-train"));
    let nn = rows
        .iter()
        .find(|r| r["label"] == "nearest training crop, same task")
        .unwrap();
    for b in ["RightWrist", "Object"] {
        let v = nn["bodies"][b]["mean_ade"]["mean"].as_f64().unwrap();
        assert!(v < 1e-6, "{b}: {v}");
    }
}
