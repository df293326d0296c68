//! The model end to end on tiny configurations: CLIP and SigLIP loading from files in the real
//! layout, checkpoint round trip and refusal of corrupted files or other encoders, and a short
//! training run with resume.

mod common;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::*;
use sight::encode::pretrained::{ClipText, SiglipImage, resolve};
use sight::encode::{ImageEncoder, TextEncoder};
use sight::model::{PretrainedPaths, SightModel};
use std::collections::HashMap;
use std::path::Path;

const VOCAB: [&str; 8] = [
    "<|startoftext|>",
    "<|endoftext|>",
    "pour",
    "kettle",
    "open",
    "laptop",
    "mug",
    "fill",
];

/// A tiny CLIP text checkpoint: HF config.json, model.safetensors with the real tensor names
/// (`text_model.…`, written from candle-transformers' own module tree), a word-level tokenizer.json.
fn write_tiny_clip(dir: &Path, seed: u64) {
    std::fs::create_dir_all(dir).unwrap();
    let cfg = serde_json::json!({"architectures": ["CLIPModel"], "text_config": {
        "vocab_size": VOCAB.len(), "hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 2,
        "num_attention_heads": 2, "max_position_embeddings": 8, "hidden_act": "quick_gelu", "projection_dim": 16}});
    std::fs::write(dir.join("config.json"), cfg.to_string()).unwrap();
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let c = candle_transformers::models::clip::text_model::ClipTextConfig {
        vocab_size: VOCAB.len(),
        embed_dim: 16,
        activation: candle_transformers::models::clip::text_model::Activation::QuickGelu,
        intermediate_size: 32,
        max_position_embeddings: 8,
        pad_with: None,
        num_hidden_layers: 2,
        num_attention_heads: 2,
        projection_dim: 16,
    };
    candle_transformers::models::clip::text_model::ClipTextTransformer::new(
        vb.pp("text_model"),
        &c,
    )
    .unwrap();
    // Distinct weights per seed, so fingerprints differ.
    for (i, v) in vm.all_vars().iter().enumerate() {
        v.set(&(v.as_tensor() + (seed as f64 * 0.01 + i as f64 * 1e-4)).unwrap())
            .unwrap();
    }
    vm.save(dir.join("model.safetensors")).unwrap();
    let vocab: HashMap<String, u32> = VOCAB
        .iter()
        .enumerate()
        .map(|(i, w)| (w.to_string(), i as u32))
        .collect();
    let model = tokenizers::models::wordlevel::WordLevel::builder()
        .vocab(vocab.into_iter().collect())
        .unk_token("<|endoftext|>".into())
        .build()
        .unwrap();
    let mut tok = tokenizers::Tokenizer::new(model);
    tok.with_pre_tokenizer(Some(tokenizers::pre_tokenizers::whitespace::Whitespace {}));
    tok.save(dir.join("tokenizer.json"), false).unwrap();
}

/// A tiny SigLIP checkpoint with `vision_model.…` tensor names.
fn write_tiny_siglip(dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    let vision = serde_json::json!({"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2,
        "num_channels": 3, "image_size": 32, "patch_size": 8, "hidden_act": "gelu_pytorch_tanh", "layer_norm_eps": 1e-6});
    std::fs::write(
        dir.join("config.json"),
        serde_json::json!({"vision_config": vision, "text_config": {}}).to_string(),
    )
    .unwrap();
    let vc: candle_transformers::models::siglip::VisionConfig =
        serde_json::from_value(vision).unwrap();
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    candle_transformers::models::siglip::VisionModel::new(&vc, true, vb.pp("vision_model"))
        .unwrap();
    vm.save(dir.join("model.safetensors")).unwrap();
}

#[test]
fn clip_and_siglip_load_from_files_in_the_real_layout() {
    let d = scratch("pretrained");
    let clip = d.join("clip");
    write_tiny_clip(&clip, 0);
    let (enc, spec) = ClipText::load(clip.to_str().unwrap(), &Device::Cpu).unwrap();
    let f = enc.encode(&["pour kettle", "open laptop now"]).unwrap();
    assert_eq!(f.tokens.dims(), &[2, 8, 16]);
    assert_eq!(f.mask.to_vec2::<f32>().unwrap()[0][..3], [1.0, 1.0, 0.0]);
    assert!(matches!(
        spec,
        sight::encode::TextSpec::Clip { dim: 16, .. }
    ));
    let sig = d.join("siglip");
    write_tiny_siglip(&sig);
    let (img, spec) = SiglipImage::load(sig.to_str().unwrap(), &Device::Cpu).unwrap();
    assert_eq!(img.input_size(), 32);
    let x = Tensor::rand(0f32, 1f32, (3, 3, 32, 32), &Device::Cpu).unwrap();
    assert_eq!(img.encode(&x).unwrap().dims(), &[3, 16]);
    assert!(matches!(
        spec,
        sight::encode::ImageSpec::Siglip { size: 32, .. }
    ));
    // The Hugging Face cache layout: models--ORG--NAME/snapshots/<rev>, rev from refs/main.
    let cache = d.join("hub");
    let repo = cache.join("models--openai--clip-vit-base-patch32");
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), "abc123").unwrap();
    std::fs::create_dir_all(repo.join("snapshots")).unwrap();
    std::fs::rename(&clip, repo.join("snapshots/abc123")).unwrap();
    // SAFETY: only this test reads HF_HUB_CACHE.
    unsafe { std::env::set_var("HF_HUB_CACHE", &cache) };
    assert_eq!(
        resolve("openai/clip-vit-base-patch32").unwrap(),
        repo.join("snapshots/abc123")
    );
    assert!(ClipText::load("openai/clip-vit-base-patch32", &Device::Cpu).is_ok());
    let e = format!("{:#}", resolve("google/not-here").err().unwrap());
    assert!(e.contains("cannot be downloaded"), "{e}");
    // A truncated weights file is a clear error, not a panic.
    let bad = d.join("bad");
    write_tiny_siglip(&bad);
    let w = std::fs::read(bad.join("model.safetensors")).unwrap();
    std::fs::write(bad.join("model.safetensors"), &w[..w.len() / 3]).unwrap();
    let e = format!(
        "{:#}",
        SiglipImage::load(bad.to_str().unwrap(), &Device::Cpu)
            .err()
            .unwrap()
    );
    assert!(e.contains("model.safetensors"), "{e}");
}

#[test]
fn training_writes_a_checkpoint_log_and_resumes() {
    let (data, dir, ck) = tiny_trained("train", 2);
    let log = std::fs::read_to_string(ck.join("train_log.csv")).unwrap();
    assert_eq!(log.lines().count(), 3, "header + 2 epochs:\n{log}");
    let m = SightModel::load(&ck, &PretrainedPaths::default()).unwrap();
    assert_eq!(m.cfg.epoch, 2);
    // Resume to 3 epochs: continues from 2, appends one line.
    train(&data, &ck, &tiny_config(&dir, 3), &["--resume"]);
    let log = std::fs::read_to_string(ck.join("train_log.csv")).unwrap();
    assert_eq!(log.lines().count(), 4, "{log}");
    assert!(log.lines().last().unwrap().starts_with("3,"), "{log}");
    let m = SightModel::load(&ck, &PretrainedPaths::default()).unwrap();
    assert_eq!(m.cfg.epoch, 3);
    // Sampling from the checkpoint writes the documented JSON and a preview; seeds reproduce.
    let img = data.join("images/syn_00000.png");
    let run = |seed: &str, out: &Path| {
        let o = sight(&[
            "sample",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--image",
            img.to_str().unwrap(),
            "--task",
            "pour kettle",
            "--wrist",
            "32,32",
            "--samples",
            "2",
            "--steps",
            "5",
            "--seed",
            seed,
            "--out",
            out.to_str().unwrap(),
            "--preview",
            dir.join("p.png").to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read_to_string(out).unwrap()
    };
    let a = run("1", &dir.join("a.json"));
    let b = run("1", &dir.join("b.json"));
    let c = run("2", &dir.join("c.json"));
    let strip = |s: &str| {
        s.split("\"sampler\"").next().unwrap().to_string() + s.split("\"samples\"").nth(1).unwrap()
    };
    assert_eq!(strip(&a), strip(&b), "same seed, same trajectories");
    assert_ne!(strip(&a), strip(&c));
    let v: serde_json::Value = serde_json::from_str(&a).unwrap();
    assert_eq!(v["samples"].as_array().unwrap().len(), 2);
    let f0 = &v["samples"][0]["hands"][0]["frames"][0];
    assert_eq!(f0["joints"].as_array().unwrap().len(), 21);
    assert_eq!(f0["joint_rotations"].as_array().unwrap().len(), 15);
    // The model's 16 frames, resampled to the paper's horizon at the default --output-fps 30.
    assert_eq!(v["frames"].as_u64(), Some(196));
    assert_eq!(
        v["samples"][0]["hands"][0]["frames"]
            .as_array()
            .unwrap()
            .len(),
        196
    );
    assert!(dir.join("p.png").is_file());
    // The preview leads with the sample over its input image (drawn at twice a small image's
    // size), beside six frames in two rows; a dataset sequence (--data, --id) supplies the image,
    // wrist pixel, intrinsics and the ground truth.
    let t = dir.join("t.png");
    let o = sight(&[
        "sample",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--id",
        "syn_00000",
        "--task",
        "pour kettle",
        "--steps",
        "2",
        "--out",
        dir.join("t.json").to_str().unwrap(),
        "--preview",
        t.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (shown, input) = (image::open(&t).unwrap(), image::open(&img).unwrap());
    assert_eq!(
        shown.width(),
        input.width() * 5,
        "overlay at 2x, then 3 columns of frames at 1x"
    );
    for bad in [
        ["--intrinsics", "500,500,32"],
        ["--intrinsics", "0,500,32,32"],
        ["--wrist-depth", "0"],
    ] {
        let o = sight(&[
            "sample",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--image",
            img.to_str().unwrap(),
            "--task",
            "pour kettle",
            bad[0],
            bad[1],
            "--preview",
            t.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{bad:?} was accepted");
        assert!(
            err.contains("FX,FY,CX,CY") || err.contains("intrinsics") || err.contains("depth"),
            "{bad:?}: {err}"
        );
    }
    // Bad input to sample fails clearly.
    let o = sight(&[
        "sample",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--image",
        img.to_str().unwrap(),
        "--task",
        " ",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("task text is empty"));
    let o = sight(&[
        "sample",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--image",
        data.join("index.json").to_str().unwrap(),
        "--task",
        "pour kettle",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("cannot decode image"));
}

#[test]
fn checkpoints_roundtrip_and_refuse_corruption_and_other_encoders() {
    let data = tiny_dataset("ckpt");
    let dir = data.parent().unwrap().to_path_buf();
    let ck = dir.join("ck");
    train(&data, &ck, &tiny_config(&dir, 1), &[]);
    let a = SightModel::load(&ck, &PretrainedPaths::default()).unwrap();
    // Save to another place and load again: same config, same outputs.
    let ck2 = dir.join("ck2");
    a.save(&ck2).unwrap();
    let b = SightModel::load(&ck2, &PretrainedPaths::default()).unwrap();
    assert_eq!(a.cfg, b.cfg);
    let feats = a.cfg.features();
    let x = Tensor::rand(-1f32, 1f32, (1, 16, feats), &Device::Cpu).unwrap();
    let crops = Tensor::rand(0f32, 1f32, (1, 3, 16, 16), &Device::Cpu).unwrap();
    let t = Tensor::new(&[500f32], &Device::Cpu).unwrap();
    let fm = Tensor::ones((1, 16), DType::F32, &Device::Cpu).unwrap();
    let ya = a
        .denoiser
        .forward(
            &x,
            &t,
            &a.conditions(&["pour kettle"], &crops).unwrap(),
            &fm,
        )
        .unwrap();
    let yb = b
        .denoiser
        .forward(
            &x,
            &t,
            &b.conditions(&["pour kettle"], &crops).unwrap(),
            &fm,
        )
        .unwrap();
    assert_eq!(ya.dims(), &[1, 16, feats]);
    assert_eq!(
        ya.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        yb.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    );
    // Truncated weights.
    let w = ck2.join("model.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let e = format!(
        "{:#}",
        SightModel::load(&ck2, &PretrainedPaths::default())
            .err()
            .unwrap()
    );
    assert!(
        e.contains("model.safetensors") && e.contains("truncated"),
        "{e}"
    );
    // Some other safetensors file.
    let other = dir.join("other.safetensors");
    candle_core::safetensors::save(
        &HashMap::from([(
            "x".to_string(),
            Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
        )]),
        &other,
    )
    .unwrap();
    let e = format!(
        "{:#}",
        SightModel::load(&other, &PretrainedPaths::default())
            .err()
            .unwrap()
    );
    assert!(e.contains("sight-model"), "{e}");
    // A checkpoint made with one CLIP refuses another CLIP.
    let (c1, c2, sig) = (dir.join("clip1"), dir.join("clip2"), dir.join("sig"));
    write_tiny_clip(&c1, 1);
    write_tiny_clip(&c2, 2);
    write_tiny_siglip(&sig);
    let mut cfg = a.cfg.clone();
    let (_, tspec) = ClipText::load(c1.to_str().unwrap(), &Device::Cpu).unwrap();
    let (_, ispec) = SiglipImage::load(sig.to_str().unwrap(), &Device::Cpu).unwrap();
    cfg.encoders = sight::encode::EncoderSpec {
        text: tspec,
        image: ispec,
    };
    cfg.crop.size = 32;
    let paths = PretrainedPaths {
        clip: Some(c1.to_str().unwrap().into()),
        siglip: Some(sig.to_str().unwrap().into()),
    };
    let m = SightModel::new(cfg, a.stats.clone(), &paths).unwrap();
    let ck3 = dir.join("ck3");
    m.save(&ck3).unwrap();
    assert!(SightModel::load(&ck3, &paths).is_ok());
    let wrong = PretrainedPaths {
        clip: Some(c2.to_str().unwrap().into()),
        ..paths.clone()
    };
    let e = format!("{:#}", SightModel::load(&ck3, &wrong).err().unwrap());
    assert!(e.contains("was trained with"), "{e}");
    let _ = VarMap::new();
}

#[test]
fn a_fresh_denoiser_predicts_zero_and_has_the_documented_shapes() {
    use sight::denoiser::{Arch, Conditions, Denoiser, DenoiserConfig};
    let dev = Device::Cpu;
    let cfg = DenoiserConfig {
        latent: 32,
        layers: 2,
        heads: 4,
        ff: 64,
        time_embed: 64,
        text_latent: 16,
        text_layers: 1,
        max_frames: 20,
        cond_drop: 0.1,
        ..DenoiserConfig::small()
    };
    for arch in [
        Arch::Sight,
        Arch::Mdm,
        Arch::MotionDiffuse,
        Arch::ReMoDiffuse,
    ] {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let d = Denoiser::new(&cfg, arch, 27, 8, 12, vb).unwrap();
        let c = Conditions {
            text: Tensor::rand(0f32, 1f32, (3, 4, 8), &dev).unwrap(),
            text_mask: Tensor::new(
                &[
                    [1f32, 1.0, 0.0, 0.0],
                    [1.0, 0.0, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 0.0],
                ],
                &dev,
            )
            .unwrap(),
            image: Tensor::rand(0f32, 1f32, (3, 12), &dev).unwrap(),
            image_mask: Tensor::new(&[1f32, 0.0, 1.0], &dev).unwrap(),
            // The raw-token path (no `retrieval` in the config) reads only the motions.
            retrieved: (arch == Arch::ReMoDiffuse).then(|| sight::denoiser::Retrieved {
                motions: Tensor::rand(-1f32, 1f32, (3, 2, 20, 27), &dev).unwrap(),
                text: Tensor::zeros((3, 4, 8), DType::F32, &dev).unwrap(),
                text_mask: Tensor::zeros((3, 4), DType::F32, &dev).unwrap(),
                mask: Tensor::ones(3, DType::F32, &dev).unwrap(),
            }),
            object: None,
            contact: None,
        };
        let x = Tensor::rand(-1f32, 1f32, (3, 20, 27), &dev).unwrap();
        let t = Tensor::new(&[0f32, 10.0, 999.0], &dev).unwrap();
        let y = d
            .forward(
                &x,
                &t,
                &c,
                &Tensor::ones((3, 20), DType::F32, &dev).unwrap(),
            )
            .unwrap();
        assert_eq!(y.dims(), &[3, 20, 27], "{arch:?}");
        assert_eq!(
            y.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
            0.0,
            "{arch:?}: zero-initialised output layer"
        );
        if arch == Arch::ReMoDiffuse {
            // Two retrieved motions of 20 frames add 2 x 10 condition tokens to 4 text + 1 image.
            assert_eq!(d.encode_conditions(&c).unwrap().0.dims(), &[3, 25, 32]);
        }
        let too_long = Tensor::rand(-1f32, 1f32, (3, 21, 27), &dev).unwrap();
        assert!(
            d.forward(
                &too_long,
                &t,
                &c,
                &Tensor::ones((3, 21), DType::F32, &dev).unwrap()
            )
            .is_err()
        );
    }
    let d = Denoiser::new(
        &cfg,
        Arch::Sight,
        27,
        8,
        12,
        VarBuilder::from_varmap(&VarMap::new(), DType::F32, &dev),
    )
    .unwrap();
    assert!(d.macs(27, 20, 5) > 0);
}

#[test]
fn the_step_flop_count_includes_the_temporal_convolution() {
    // The embedded default at F = 196 with 5 condition tokens (4 text + 1 image): 304.7 MFLOP,
    // as torch's FlopCounterMode counts the same network (benches/torch/peer.py prints it);
    // without the temporal convolution's stylization block and taps it was 277.5.
    let m = SightModel::load(Path::new("models/default"), &PretrainedPaths::default()).unwrap();
    let feats = m.cfg.features();
    assert_eq!(2 * m.denoiser.macs(feats, 196, 5), 304_701_440);
    let mut paper = m.denoiser.config().clone();
    paper.temporal_kernel = 0;
    let d = sight::denoiser::Denoiser::new(
        &paper,
        sight::denoiser::Arch::Sight,
        feats,
        64,
        64,
        VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu),
    )
    .unwrap();
    assert_eq!(2 * d.macs(feats, 196, 5), 277_483_520);
}

#[test]
fn the_fused_sampling_forward_equals_the_candle_graph() {
    // The sampler's fused pass (denoiser::fast) must predict what the trained graph predicts, for
    // a batch with absent frames, a dropped text and dropped image, at both lengths used.
    let m = SightModel::load(Path::new("models/default"), &PretrainedPaths::default()).unwrap();
    let dev = Device::Cpu;
    let crop = Tensor::rand(0f32, 1f32, (2, 3, 64, 64), &dev).unwrap();
    let mut c = m
        .conditions(&["pour kettle", "open laptop"], &crop)
        .unwrap();
    c.text_mask = c
        .text_mask
        .slice_assign(
            &[1..2, 0..c.text_mask.dim(1).unwrap()],
            &Tensor::zeros((1, c.text_mask.dim(1).unwrap()), DType::F32, &dev).unwrap(),
        )
        .unwrap();
    c.image_mask = Tensor::new(&[0f32, 1.0], &dev).unwrap();
    let enc = m.denoiser.encode_conditions(&c).unwrap();
    for f in [48, 196] {
        let x = Tensor::randn(0f32, 1.0, (2, f, m.cfg.features()), &dev).unwrap();
        let t = Tensor::new(&[999f32, 37.0], &dev).unwrap();
        let mut mask = vec![1f32; 2 * f];
        mask[2 * f - 5..].iter_mut().for_each(|v| *v = 0.0); // the second sample is shorter
        let mask = Tensor::from_vec(mask, (2, f), &dev).unwrap();
        let graph = m.denoiser.forward_encoded(&x, &t, &enc, &mask).unwrap();
        let fused = m.denoiser.forward_inference(&x, &t, &enc, &mask).unwrap();
        let scale = graph
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let diff = (&graph - &fused)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(scale > 0.1, "the trained output is not zero");
        assert!(
            diff <= 1e-4 * scale,
            "F = {f}: fused differs by {diff} (output scale {scale})"
        );
    }
}

#[test]
fn training_with_frozen_clip_and_siglip_caches_their_features() {
    let data = tiny_dataset("frozen");
    let dir = data.parent().unwrap().to_path_buf();
    let (clip, sig) = (dir.join("clip"), dir.join("siglip"));
    write_tiny_clip(&clip, 0);
    write_tiny_siglip(&sig);
    let cfg = dir.join("frozen.json");
    let write_cfg = |epochs: usize| {
        let c = serde_json::json!({"denoiser": {"latent": 32, "layers": 1, "heads": 2, "ff": 64, "time_embed": 32, "text_latent": 16, "text_layers": 1, "max_frames": 16, "cond_drop": 0.1},
            "epochs": epochs, "batch": 8, "crop": {"scale": 0.6, "size": 32}, "val_every": 1, "warmup": 0,
            "clip": clip.to_str().unwrap(), "siglip": sig.to_str().unwrap()});
        std::fs::write(&cfg, c.to_string()).unwrap();
    };
    write_cfg(1);
    let ck = dir.join("ck");
    common::train(&data, &ck, &cfg, &[]);
    let caches: Vec<_> = std::fs::read_dir(data.join("cache"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(caches.len(), 1, "one feature cache for this encoder pair");
    let before = std::fs::read(&caches[0]).unwrap();
    write_cfg(2);
    common::train(&data, &ck, &cfg, &["--resume"]);
    assert_eq!(
        std::fs::read(&caches[0]).unwrap(),
        before,
        "the second run reads the cache and encodes nothing new"
    );
    let paths = PretrainedPaths {
        clip: Some(clip.to_str().unwrap().into()),
        siglip: Some(sig.to_str().unwrap().into()),
    };
    let m = SightModel::load(&ck, &paths).unwrap();
    assert_eq!(m.cfg.epoch, 2);
    assert!(matches!(
        m.cfg.encoders.image,
        sight::encode::ImageSpec::Siglip { .. }
    ));
    // Without the encoders it was trained with, the checkpoint does not load.
    assert!(SightModel::load(&ck, &PretrainedPaths::default()).is_err());
}

#[test]
fn retrieval_database_round_trip_finds_the_instance_and_refuses_corruption() {
    let (data, dir, ck) = tiny_trained("db", 1);
    let db = dir.join("db");
    let out = sight(&[
        "db",
        "build",
        "--data",
        data.to_str().unwrap(),
        "--checkpoint",
        ck.to_str().unwrap(),
        "--out",
        db.to_str().unwrap(),
        "--grid-cell",
        "0.01",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Querying with a training image, its wrist pixel and task finds that sequence's instance.
    let ds = sight::data::format::Dataset::open(&data).unwrap();
    let opened = sight::retrieval::Database::open(&db).unwrap();
    let mut right = 0;
    let train: Vec<_> = ds
        .sequences(Some(sight::data::format::Split::Train))
        .take(6)
        .collect();
    for s in &train {
        let (u, v) = sight::train::data::crop_centre(s);
        let o = sight(&[
            "db",
            "query",
            "--db",
            db.to_str().unwrap(),
            "--image",
            data.join(&s.image).to_str().unwrap(),
            "--task",
            &s.task,
            "--wrist",
            &format!("{u},{v}"),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let hit: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(
            hit["category"],
            s.category.as_str(),
            "the task filter keeps the category"
        );
        right += (hit["instance"] == s.instance.as_str()) as usize;
    }
    assert_eq!(
        right,
        train.len(),
        "an image that is in the database retrieves its own instance"
    );
    // `sight sample --db` previews the motion with the retrieved mesh and says which one.
    let s = train[0];
    let (u, v) = sight::train::data::crop_centre(s);
    let png = dir.join("mesh_preview.png");
    let o = sight(&[
        "sample",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--image",
        data.join(&s.image).to_str().unwrap(),
        "--task",
        &s.task,
        "--wrist",
        &format!("{u},{v}"),
        "--steps",
        "2",
        "--out",
        dir.join("s.json").to_str().unwrap(),
        "--preview",
        png.to_str().unwrap(),
        "--db",
        db.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains(&format!("preview mesh: {}", s.instance)),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(image::open(&png).is_ok());
    assert_eq!(
        opened.index.entries.len(),
        ds.sequences(Some(sight::data::format::Split::Train))
            .count()
    );
    // Corruption is reported with the file's name.
    let broken = dir.join("broken");
    std::fs::create_dir_all(&broken).unwrap();
    for e in std::fs::read_dir(&db).unwrap() {
        let e = e.unwrap();
        if e.path().is_file() {
            std::fs::copy(e.path(), broken.join(e.file_name())).unwrap();
        }
    }
    std::fs::write(
        broken.join("features.safetensors"),
        b"\x08\x00\x00\x00\x00\x00\x00\x00{bad json",
    )
    .unwrap();
    let e = format!(
        "{:#}",
        sight::retrieval::Database::open(&broken).err().unwrap()
    );
    assert!(e.contains("features.safetensors"), "{e}");
    std::fs::write(broken.join("db.json"), b"{\"format\": 3}").unwrap();
    let e = format!(
        "{:#}",
        sight::retrieval::Database::open(&broken).err().unwrap()
    );
    assert!(e.contains("db.json"), "{e}");
}

#[test]
fn the_default_model_does_what_the_task_says_for_objects_it_never_saw() {
    // A fresh synthetic world (another seed: other instances, images and motions than the ones
    // the default was trained on), 48 frames at 7.5 fps as the default's data.
    let data = scratch("default-tasks").join("data");
    let out = sight(&[
        "synth",
        "--out",
        data.to_str().unwrap(),
        "--sequences",
        "160",
        "--seed",
        "5",
        "--instances",
        "4",
        "--frames",
        "48",
        "--fps",
        "7.5",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let model = SightModel::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default"),
        &PretrainedPaths::default(),
    )
    .unwrap();
    let ds = sight::data::format::Dataset::open(&data).unwrap();
    use sight::diffusion::sampler::{GuidanceTarget, SampleSettings, SamplerKind};
    let settings = SampleSettings {
        kind: SamplerKind::Ddim {
            steps: 10,
            eta: 0.0,
        },
        seed: 0,
        target: GuidanceTarget::PosteriorMean,
    };
    let rows = sight::eval::tasks::evaluate(
        &model,
        &ds,
        sight::data::format::Split::Test,
        4,
        &settings,
        None,
        Default::default(),
    )
    .unwrap();
    let report: Vec<String> = rows
        .iter()
        .map(|(t, r)| format!("{t}: {:?} vs {:?}", r.generated, r.truth))
        .collect();
    let report = report.join("\n");
    let mut checked = 0;
    for (task, r) in &rows {
        // The quantity the task is about reaches at least 60% of the ground truth's and at most
        // 135%: an overshoot is as wrong as a shortfall (CFG 1.5 tilts the kettle 1.4x, 2.5 1.6x).
        let (got, want) = match task.split(' ').next().unwrap() {
            "pour" | "slice" => (r.generated.tilt_deg, r.truth.tilt_deg),
            "open" | "close" => (r.generated.hinge_deg, r.truth.hinge_deg),
            _ => continue,
        };
        assert!(
            want > 30.0,
            "{task}: the ground truth moves ({want:.0} deg)\n{report}"
        );
        assert!(
            got > 0.6 * want && got < 1.35 * want,
            "{task}: {got:.0} of {want:.0} deg (bounds 60-135%)\n{report}"
        );
        checked += 1;
    }
    assert!(
        checked >= 5,
        "pour, slice and open/close tasks in the test split\n{report}"
    );
}

#[test]
fn sample_refuses_a_task_the_model_does_not_know_and_names_the_match() {
    let dir = scratch("sample-task");
    let ck = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default");
    let img = dir.join("in.png");
    image::RgbImage::from_pixel(64, 64, image::Rgb([120, 90, 60]))
        .save(&img)
        .unwrap();
    let out = dir.join("out.json");
    let run = |task: &str, extra: &[&str]| {
        let mut args = vec![
            "sample",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--image",
            img.to_str().unwrap(),
            "--task",
            task,
            "--steps",
            "2",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        sight(&args)
    };
    // Nothing of the text is known: refused, listing the known tasks, nothing written.
    let o = run("a b c d e f", &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "an unknown task was answered");
    assert!(
        err.contains("'a b c d e f' is not one the model knows")
            && err.contains("'pour kettle'")
            && err.contains("'open laptop'"),
        "{err}"
    );
    assert!(!out.exists(), "an answer was written");
    // Half a task: refused, naming the nearest known task and its score.
    let o = run("kettle", &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("nearest known tasks: 'pour kettle' (0.67)"),
        "{err}"
    );
    // ... which a lower --task-threshold accepts.
    let o = run("kettle", &["--task-threshold", "0.6"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(v["task"], "kettle");
    assert_eq!(v["matched_task"], "pour kettle");
    assert!(
        (v["task_score"].as_f64().unwrap() - 2.0 / 3.0).abs() < 1e-9,
        "{v}"
    );
    // A paraphrase is answered as the task it names, with score 1.
    let o = run("Please pour the kettle", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(v["matched_task"], "pour kettle");
    assert_eq!(v["task_score"].as_f64(), Some(1.0));
    let o = run("pour kettle", &["--task-threshold", "1.5"]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("1.5 is not in [0, 1]"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn clip_task_matching_scores_by_feature_cosine() {
    use sight::encode::task_match::{CLIP_THRESHOLD, TaskMatchError, TaskMatcher};
    let d = scratch("clip-match");
    let clip = d.join("clip");
    write_tiny_clip(&clip, 0);
    let (enc, spec) = ClipText::load(clip.to_str().unwrap(), &Device::Cpu).unwrap();
    let tasks = ["pour kettle", "open laptop", "fill mug"];
    let m = TaskMatcher::new(tasks, &spec, &enc, None).unwrap();
    assert_eq!(m.threshold(), CLIP_THRESHOLD);
    // Every known task matches itself, at cosine 1, above the others.
    for t in tasks {
        let got = m.find(&enc, t).unwrap();
        assert_eq!(got.task, t);
        assert!((got.score - 1.0).abs() < 1e-5, "{t}: {}", got.score);
        assert!(got.nearest[1].score < got.score, "{t}: {:?}", got.nearest);
    }
    // A score is the cosine of the last real token's features (the tiny CLIP's weights are
    // random, so only the arithmetic is checked here, not which paraphrase wins).
    let last = |text: &str| -> Vec<f32> {
        let f = enc.encode(&[text]).unwrap();
        let n = f.mask.sum_all().unwrap().to_scalar::<f32>().unwrap() as usize;
        f.tokens
            .get(0)
            .unwrap()
            .get(n - 1)
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    let (a, b) = (last("pour the kettle"), last("pour kettle"));
    let dot = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| p * q).sum::<f32>();
    let cos = (dot(&a, &b) / (dot(&a, &a) * dot(&b, &b)).sqrt()).max(0.0) as f64;
    let scores = m.scores(&enc, "pour the kettle").unwrap();
    let got = scores.iter().find(|s| s.task == "pour kettle").unwrap();
    assert!((got.score - cos).abs() < 1e-5, "{} vs {cos}", got.score);
    assert!(
        scores.windows(2).all(|w| w[0].score >= w[1].score),
        "{scores:?}"
    );
    // At a threshold of 1 only the exact texts pass.
    let strict = TaskMatcher::new(tasks, &spec, &enc, Some(1.0 - 1e-5)).unwrap();
    match strict.find(&enc, "a b c d e f") {
        Err(TaskMatchError::Unknown { nearest, .. }) => assert_eq!(nearest.len(), 3),
        other => panic!("{other:?}"),
    }
}
