//! ReMoDiffuse's retrieval path as its official code has it (`docs/deviations.md`): configs
//! from before it build the raw-token network unchanged; on it, the retrieved motions go through
//! their own encoder into retrieval keys and values gated by their own mask, the sampler's pass
//! equals the training graph, bad retrievals are errors, the four condition sets carry the
//! right masks, and a model trained with `--arch remodiffuse` uses it, retrieves distinct
//! motions other than the example's own, and samples reproducibly.

mod common;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::*;
use sight::denoiser::{Arch, Conditions, Denoiser, DenoiserConfig, RetrievalConfig, Retrieved};

const FEATS: usize = 27;

fn small(retrieval: Option<RetrievalConfig>) -> DenoiserConfig {
    DenoiserConfig {
        latent: 32,
        layers: 2,
        heads: 4,
        ff: 64,
        time_embed: 64,
        text_latent: 16,
        text_layers: 1,
        max_frames: 20,
        retrieval,
        ..DenoiserConfig::small()
    }
}

fn net(cfg: &DenoiserConfig, vm: &VarMap) -> Denoiser {
    let vb = VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu);
    Denoiser::new(cfg, Arch::ReMoDiffuse, FEATS, 8, 12, vb).unwrap()
}

fn rand(shape: &[usize], scale: f64) -> Tensor {
    (Tensor::rand(-1f32, 1f32, shape, &Device::Cpu).unwrap() * scale).unwrap()
}

/// Three rows: text and retrieval on, the text dropped, the retrieval dropped.
fn conditions() -> Conditions {
    let dev = Device::Cpu;
    Conditions {
        text: rand(&[3, 4, 8], 1.0),
        text_mask: Tensor::new(
            &[
                [1f32, 1.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 0.0],
                [1.0, 1.0, 0.0, 0.0],
            ],
            &dev,
        )
        .unwrap(),
        image: rand(&[3, 12], 1.0),
        image_mask: Tensor::new(&[0f32, 0.0, 0.0], &dev).unwrap(),
        retrieved: Some(Retrieved {
            motions: rand(&[3, 2, 20, FEATS], 1.0),
            text: rand(&[3, 4, 8], 1.0),
            text_mask: Tensor::new(&[[1f32, 1.0, 0.0, 0.0]; 3], &dev).unwrap(),
            mask: Tensor::new(&[1f32, 1.0, 0.0], &dev).unwrap(),
        }),
        object: None,
        contact: None,
    }
}

fn randomise(vm: &VarMap) {
    for var in vm.all_vars() {
        var.set(&Tensor::randn(0f32, 0.3, var.shape(), &Device::Cpu).unwrap())
            .unwrap();
    }
}

/// Max absolute difference per row of two `(B, ...)` tensors.
fn row_diff(a: &Tensor, b: &Tensor) -> Vec<f32> {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_from(1)
        .unwrap()
        .max(1)
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn names(vm: &VarMap) -> Vec<String> {
    vm.data().lock().unwrap().keys().cloned().collect()
}

#[test]
fn a_config_without_the_option_builds_the_raw_token_network_and_nothing_new() {
    let old = VarMap::new();
    let d = net(&small(None), &old);
    let n = names(&old);
    assert!(n.iter().any(|k| k.starts_with("retrieved_embed")));
    assert!(
        !n.iter()
            .any(|k| k.contains("retrieval") || k.contains(".retr.")),
        "{n:?}"
    );
    // The old path's tokens: 4 text + 1 image + 2 motions x 10 frames (every second of 20).
    let enc = d.encode_conditions(&conditions()).unwrap();
    assert_eq!(enc.0.dims(), &[3, 25, 32]);
    assert!(enc.3.is_none());
    // A config file from before the option has no `retrieval` key and keeps None.
    let json = serde_json::to_value(small(None)).unwrap();
    assert!(json.get("retrieval").is_none());
    let back: DenoiserConfig = serde_json::from_value(json).unwrap();
    assert_eq!(back, small(None));

    let new = VarMap::new();
    let d = net(&small(Some(RetrievalConfig::default())), &new);
    let n = names(&new);
    assert!(!n.iter().any(|k| k.starts_with("retrieved_embed")), "{n:?}");
    for k in [
        "retrieval.motion_proj.weight",
        "retrieval.motion_pos_embedding",
        "retrieval.blocks.1.sa.query.weight",
        "retrieval.blocks.1.ffn.linear2.weight",
        "retrieval.text_proj.weight",
        "decoder.1.sa.retr.key.weight",
        "decoder.1.sa.retr.value.weight",
    ] {
        assert!(n.iter().any(|x| x == k), "{k} missing from {n:?}");
    }
    // 4 text + 1 image condition tokens; 2 motions x 5 frames (stride 4 of 20) retrieved ones,
    // whose keys see motion and text side by side.
    let enc = d.encode_conditions(&conditions()).unwrap();
    assert_eq!(enc.0.dims(), &[3, 5, 32]);
    let r = enc.3.unwrap();
    assert_eq!(
        (r.0.dims(), r.1.dims(), r.2.dims()),
        (&[3, 10, 64][..], &[3, 10, 32][..], &[3, 10][..])
    );
    assert_eq!(
        r.2.to_vec2::<f32>().unwrap(),
        vec![vec![1f32; 10], vec![1f32; 10], vec![0f32; 10]]
    );
    // Other families ignore the option.
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    Denoiser::new(
        &small(Some(RetrievalConfig::default())),
        Arch::Sight,
        FEATS,
        8,
        12,
        vb,
    )
    .unwrap();
    assert!(!names(&vm).iter().any(|k| k.contains("retr")));
}

#[test]
fn the_retrieval_reaches_the_motion_only_where_its_mask_is_on() {
    let vm = VarMap::new();
    let d = net(&small(Some(RetrievalConfig::default())), &vm);
    let (x, t, m) = (
        rand(&[3, 20, FEATS], 1.0),
        Tensor::new(&[10f32, 500.0, 900.0], &Device::Cpu).unwrap(),
        Tensor::ones((3, 20), DType::F32, &Device::Cpu).unwrap(),
    );
    let c = conditions();
    randomise(&vm);
    let base = d.forward(&x, &t, &c, &m).unwrap();
    let r = c.retrieved.as_ref().unwrap();
    let other_motions = Conditions {
        retrieved: Some(Retrieved {
            motions: rand(&[3, 2, 20, FEATS], 2.0),
            ..r.clone()
        }),
        ..clone(&c)
    };
    let other_text = Conditions {
        retrieved: Some(Retrieved {
            text: rand(&[3, 4, 8], 2.0),
            ..r.clone()
        }),
        ..clone(&c)
    };
    let other_query = Conditions {
        text: rand(&[3, 4, 8], 2.0),
        ..clone(&c)
    };
    for (what, alt) in [("motions", other_motions), ("retrieved text", other_text)] {
        let moved = row_diff(&d.forward(&x, &t, &alt, &m).unwrap(), &base);
        // Rows 0 and 1 keep the retrieval (row 1 without its query text); row 2 drops it.
        assert!(moved[0] > 1e-4 && moved[1] > 1e-4, "{what}: {moved:?}");
        assert_eq!(
            moved[2], 0.0,
            "{what}: a dropped retrieval moved the output"
        );
    }
    // The query text reaches rows 0 and 2, not row 1, whose text is dropped while its
    // retrieval (with the retrieved text) stays.
    let moved = row_diff(&d.forward(&x, &t, &other_query, &m).unwrap(), &base);
    assert!(moved[0] > 1e-4 && moved[2] > 1e-4, "{moved:?}");
    assert_eq!(moved[1], 0.0, "{moved:?}");
}

fn clone(c: &Conditions) -> Conditions {
    Conditions {
        text: c.text.clone(),
        text_mask: c.text_mask.clone(),
        image: c.image.clone(),
        image_mask: c.image_mask.clone(),
        retrieved: c.retrieved.clone(),
        object: None,
        contact: None,
    }
}

#[test]
fn the_sampling_pass_equals_the_training_graph_on_the_retrieval_path() {
    // With the shipped preset's tanh GELU and shared key / value, the fused pass would run; it
    // must step aside for the retrieval path, so the sampler's pass is the graph.
    let vm = VarMap::new();
    let cfg = small(Some(RetrievalConfig::default()));
    let d = net(&cfg, &vm);
    randomise(&vm);
    let c = conditions();
    let x = rand(&[3, 20, FEATS], 1.0);
    let t = Tensor::new(&[10f32, 500.0, 900.0], &Device::Cpu).unwrap();
    let m = Tensor::ones((3, 20), DType::F32, &Device::Cpu).unwrap();
    let enc = d.encode_conditions(&c).unwrap();
    let graph = d.forward_encoded(&x, &t, &enc, &m).unwrap();
    let fast = d.forward_inference(&x, &t, &enc, &m).unwrap();
    assert!(row_diff(&graph, &fast).iter().all(|v| *v < 1e-5));
    // The same variables without the retrieval's own: the raw-token network (fused) still runs.
    let old = net(&small(None), &vm);
    randomise(&vm);
    let enc = old.encode_conditions(&c).unwrap();
    let graph = old.forward_encoded(&x, &t, &enc, &m).unwrap();
    let fast = old.forward_inference(&x, &t, &enc, &m).unwrap();
    assert!(row_diff(&graph, &fast).iter().all(|v| *v < 1e-4));
}

#[test]
fn a_bad_retrieval_is_an_error() {
    let vm = VarMap::new();
    let d = net(&small(Some(RetrievalConfig::default())), &vm);
    let c = conditions();
    let r = c.retrieved.clone().unwrap();
    let bad = [
        (
            "batch",
            Retrieved {
                motions: rand(&[2, 2, 20, FEATS], 1.0),
                ..r.clone()
            },
        ),
        (
            "features",
            Retrieved {
                motions: rand(&[3, 2, 20, FEATS + 1], 1.0),
                ..r.clone()
            },
        ),
        (
            "frames",
            Retrieved {
                motions: rand(&[3, 2, 21, FEATS], 1.0),
                ..r.clone()
            },
        ),
        (
            "rank",
            Retrieved {
                motions: rand(&[3, 20, FEATS], 1.0),
                ..r.clone()
            },
        ),
        (
            "text width",
            Retrieved {
                text: rand(&[3, 4, 9], 1.0),
                ..r.clone()
            },
        ),
        (
            "text mask",
            Retrieved {
                text_mask: Tensor::ones((3, 5), DType::F32, &Device::Cpu).unwrap(),
                ..r.clone()
            },
        ),
        (
            "mask",
            Retrieved {
                mask: Tensor::ones(2, DType::F32, &Device::Cpu).unwrap(),
                ..r.clone()
            },
        ),
        (
            "no motions",
            Retrieved {
                motions: rand(&[3, 0, 20, FEATS], 1.0),
                ..r.clone()
            },
        ),
    ];
    for (what, r) in bad {
        let c = Conditions {
            retrieved: Some(r),
            ..clone(&c)
        };
        assert!(d.encode_conditions(&c).is_err(), "{what}");
    }
    let none = Conditions {
        retrieved: None,
        ..clone(&c)
    };
    assert!(
        d.encode_conditions(&none).is_err(),
        "the path needs a retrieval"
    );
    // A config that would panic in training fails when the network is built.
    for rc in [
        RetrievalConfig {
            stride: 0,
            ..Default::default()
        },
        RetrievalConfig {
            drop: 1.5,
            ..Default::default()
        },
    ] {
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        assert!(Denoiser::new(&small(Some(rc)), Arch::ReMoDiffuse, FEATS, 8, 12, vb).is_err());
    }
}

#[test]
fn the_four_condition_sets_carry_the_official_masks() {
    let c = conditions();
    let four = sight::model::infer::four_way(&c).unwrap();
    let tm: Vec<f32> = c.text_mask.max(1).unwrap().to_vec1().unwrap(); // [1, 0, 1]
    let z = vec![0f32; 3];
    let cat = |a: &[f32], b: &[f32]| [a, b, a, b].concat();
    assert_eq!(
        four.text_mask.max(1).unwrap().to_vec1::<f32>().unwrap(),
        cat(&tm, &z)
    );
    let im = vec![0.5f32, 1.0, 0.0];
    let with_image = Conditions {
        image_mask: Tensor::new(im.as_slice(), &Device::Cpu).unwrap(),
        ..clone(&c)
    };
    let four_i = sight::model::infer::four_way(&with_image).unwrap();
    assert_eq!(four_i.image_mask.to_vec1::<f32>().unwrap(), cat(&im, &z));
    // [both, retrieval only, text only, none], each set times the rows' own retrieval mask.
    let rm: Vec<f32> = c.retrieved.as_ref().unwrap().mask.to_vec1().unwrap();
    let r = four.retrieved.unwrap();
    assert_eq!(
        r.mask.to_vec1::<f32>().unwrap(),
        [rm.as_slice(), &rm, &z, &z].concat()
    );
    assert_eq!(r.motions.dims(), &[12, 2, 20, FEATS]);
    assert_eq!(four.text.dims(), &[12, 4, 8]);
    let missing = Conditions {
        retrieved: None,
        ..clone(&c)
    };
    assert!(sight::model::infer::four_way(&missing).is_err());
}

#[test]
fn a_trained_remodiffuse_uses_the_path_retrieves_distinct_motions_and_samples_reproducibly() {
    let data = tiny_dataset("remo");
    let dir = data.parent().unwrap().to_path_buf();
    let cfg = tiny_config(&dir, 1);
    let train = |name: &str, extra: &[(&str, serde_json::Value)]| {
        let mut json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&cfg).unwrap()).unwrap();
        for (k, v) in extra {
            json[*k] = v.clone();
        }
        let path = dir.join(format!("{name}.json"));
        std::fs::write(&path, json.to_string()).unwrap();
        let ck = dir.join(name);
        common::train(&data, &ck, &path, &["--arch", "remodiffuse"]);
        ck
    };
    let ck = train("new", &[]);
    let m = sight::model::SightModel::load(&ck, &Default::default()).unwrap();
    assert_eq!(m.cfg.denoiser.retrieval, Some(RetrievalConfig::default()));
    assert!(m.condition_mix().is_some());

    // Training draws: two distinct bank motions, never the example's own; inference: the first
    // two. The text row is the query's own for a task in the bank.
    let e0 = (0..m.bank.len())
        .max_by_key(|&e| m.cfg.bank[e].ids.len())
        .unwrap();
    let entry = &m.cfg.bank[e0];
    assert!(entry.ids.len() >= 2, "{entry:?}");
    let task = entry.task.as_str();
    let q = m.text.encode(&[task, task]).unwrap();
    let which = |r: &Retrieved, row: usize, e: usize| -> Vec<usize> {
        (0..2)
            .map(|j| {
                let got = r
                    .motions
                    .get(row)
                    .unwrap()
                    .get(j)
                    .unwrap()
                    .unsqueeze(0)
                    .unwrap();
                let diffs = row_diff(&m.bank[e], &got.broadcast_as(m.bank[e].shape()).unwrap());
                diffs.iter().position(|d| *d == 0.0).expect("a bank row")
            })
            .collect()
    };
    // The first two, or the only one twice.
    let first_two = |e: usize| {
        let n = m.bank[e].dim(0).unwrap() as u32;
        let idx = Tensor::new(&[0u32, 1 % n], &Device::Cpu).unwrap();
        m.bank[e].index_select(&idx, 0).unwrap()
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for _ in 0..20 {
        let own = entry.ids[1].as_str();
        let r = m
            .retrieve(
                &[task, task],
                &q.tokens,
                &q.mask,
                &[own, "none"],
                Some(&mut rng),
            )
            .unwrap()
            .unwrap();
        // Row 0 excludes its own motion (the pool may then hold one, which repeats); row 1
        // excludes nothing.
        let picks = which(&r, 0, e0);
        assert!(!picks.contains(&1), "the example's own motion");
        if entry.ids.len() >= 3 {
            assert_ne!(picks[0], picks[1], "distinct");
        }
        let picks = which(&r, 1, e0);
        assert_ne!(picks[0], picks[1], "distinct");
        assert_eq!(row_diff(&r.text, &q.tokens), vec![0.0, 0.0]);
        assert_eq!(r.mask.to_vec1::<f32>().unwrap(), vec![1.0, 1.0]);
    }
    let r = m
        .retrieve(&[task, task], &q.tokens, &q.mask, &[], None)
        .unwrap()
        .unwrap();
    assert_eq!(
        row_diff(&r.motions.get(0).unwrap(), &first_two(e0)),
        vec![0.0, 0.0]
    );
    // A task not in the bank: the nearest entry's motions with that entry's text.
    let unseen = "zz qq never seen";
    let u = m.text.encode(&[unseen]).unwrap();
    let r = m
        .retrieve(&[unseen], &u.tokens, &u.mask, &[], None)
        .unwrap()
        .unwrap();
    // (Compared by content: two entries' texts, or two motions, may coincide in the tiny data.)
    let t = |e: usize| {
        m.text
            .encode(&[m.cfg.bank[e].task.as_str()])
            .unwrap()
            .tokens
    };
    assert!(
        (0..m.bank.len()).any(|e| row_diff(&r.text, &t(e)) == vec![0.0]
            && row_diff(&r.motions.get(0).unwrap(), &first_two(e)) == vec![0.0, 0.0]),
        "the first two motions and the text of one bank entry"
    );
    assert!(
        m.retrieve(&[task], &q.tokens, &q.mask, &[], None).is_err(),
        "two token rows for one text"
    );

    // Two runs of one seed give the same samples (the mix's coin follows the seed); 4 DDIM
    // steps (t = 750, 500, 250, 0) take the coarse and the fine branch.
    let ds = sight::data::format::Dataset::open(&data).unwrap();
    let seq = ds.sequences(None).next().unwrap();
    let sample = |ck: &std::path::Path, seed: &str, tag: &str| {
        let path = dir.join(format!("sample-{tag}.json"));
        ok(&sight(&[
            "sample",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--image",
            data.join(&seq.image).to_str().unwrap(),
            "--task",
            &seq.task,
            "--steps",
            "4",
            "--seed",
            seed,
            "--out",
            path.to_str().unwrap(),
        ]));
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        json["samples"].clone()
    };
    let (a, b) = (sample(&ck, "5", "a"), sample(&ck, "5", "b"));
    assert_eq!(a.as_array().map(Vec::len), Some(1));
    assert_eq!(a, b, "one seed, two samples");

    // The switch off trains the raw-token path, which loads without the new variables.
    let ck = train("old", &[("retrieval_encoder", false.into())]);
    let m = sight::model::SightModel::load(&ck, &Default::default()).unwrap();
    assert_eq!(m.cfg.denoiser.retrieval, None);
    assert!(m.condition_mix().is_none());
    let n = names(&m.varmap);
    assert!(n.iter().any(|k| k.contains("retrieved_embed")));
    assert!(
        !n.iter()
            .any(|k| k.contains("retrieval") || k.contains(".retr."))
    );
    assert_eq!(sample(&ck, "5", "c"), sample(&ck, "5", "d"));
}

use rand::SeedableRng;
