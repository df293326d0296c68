//! The `paper` preset follows the code the paper cites (issue 19, item 5): each option of
//! `DenoiserConfig` that reproduces a detail of ReMoDiffuse's or MDM's public code changes the
//! network where it says, the fused sampling pass steps aside for what it does not implement,
//! the presets carry the cited configs' values, and a model with every option trains, samples
//! deterministically (dropout off outside training) and round-trips.

mod common;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::*;
use sight::denoiser::layers::{EncoderLayer, EncoderStyle};
use sight::denoiser::{Arch, Conditions, Denoiser, DenoiserConfig, Positions};
use sight::diffusion::BetaSchedule;
use sight::train::TrainConfig;

const FEATS: usize = 27;

fn small() -> DenoiserConfig {
    DenoiserConfig {
        latent: 32,
        layers: 2,
        heads: 4,
        ff: 64,
        time_embed: 64,
        text_latent: 16,
        text_layers: 1,
        max_frames: 20,
        temporal_kernel: 5,
        ..DenoiserConfig::small()
    }
}

fn conditions(seed: f32) -> Conditions {
    let dev = Device::Cpu;
    Conditions {
        text: (Tensor::rand(0f32, 1f32, (2, 4, 8), &dev).unwrap() * seed as f64).unwrap(),
        text_mask: Tensor::new(&[[1f32, 1.0, 1.0, 0.0], [1.0, 1.0, 0.0, 0.0]], &dev).unwrap(),
        image: Tensor::rand(0f32, 1f32, (2, 12), &dev).unwrap(),
        image_mask: Tensor::new(&[0f32, 0.0], &dev).unwrap(),
        retrieved: None,
        object: None,
        contact: None,
    }
}

/// Every variable of `vm` set to random values (fresh output layers are zero).
fn randomise(vm: &VarMap) {
    for var in vm.all_vars() {
        var.set(&Tensor::randn(0f32, 0.3, var.shape(), &Device::Cpu).unwrap())
            .unwrap();
    }
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// The same noisy input, timesteps and frame mask for every network here.
fn inputs() -> (Tensor, Tensor, Tensor) {
    let dev = Device::Cpu;
    (
        Tensor::rand(-1f32, 1f32, (2, 20, FEATS), &dev).unwrap(),
        Tensor::new(&[10f32, 700.0], &dev).unwrap(),
        Tensor::ones((2, 20), DType::F32, &dev).unwrap(),
    )
}

/// A network of `cfg` over `vm`'s variables (created on first use, shared after).
fn net(cfg: &DenoiserConfig, arch: Arch, vm: &VarMap) -> Denoiser {
    let vb = VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu);
    Denoiser::new(cfg, arch, FEATS, 8, 12, vb).unwrap()
}

#[test]
fn without_text_in_the_timestep_embedding_the_embedding_ignores_the_text() {
    for (text_time, ignores) in [(true, false), (false, true)] {
        let cfg = DenoiserConfig {
            text_time,
            ..small()
        };
        let vm = VarMap::new();
        let d = net(&cfg, Arch::Sight, &vm);
        randomise(&vm);
        // The image is masked, so the embedding's condition part is the text's alone.
        let a = d.encode_conditions(&conditions(1.0)).unwrap();
        let b = d.encode_conditions(&conditions(3.0)).unwrap();
        assert_eq!(
            max_diff(&a.2, &b.2) == 0.0,
            ignores,
            "text_time {text_time}"
        );
        // The text still reaches the motion through its condition tokens.
        assert!(max_diff(&a.0, &b.0) > 0.0);
    }
    let vm = VarMap::new();
    net(
        &DenoiserConfig {
            text_time: false,
            ..small()
        },
        Arch::Sight,
        &vm,
    );
    assert!(!vm.data().lock().unwrap().contains_key("text_emb.weight"));
}

#[test]
fn each_option_changes_the_network_and_sampling_matches_training() {
    // Each variant shares the default's variables (one VarMap): any difference in the output is
    // the option's. The sampler's pass (`forward_inference`, fused where it can) must equal the
    // training graph's for every variant, since the fused pass must step aside for what it does
    // not implement.
    let (x, t, m) = inputs();
    let c = conditions(1.0);
    let variants: Vec<(&str, DenoiserConfig, f32)> = vec![
        (
            "split_kv",
            DenoiserConfig {
                split_kv: true,
                ..small()
            },
            1e-3,
        ),
        (
            "gelu erf",
            DenoiserConfig {
                gelu: sight::denoiser::gelu::GeluKind::Erf,
                ..small()
            },
            1e-5,
        ),
        (
            "post_norm",
            DenoiserConfig {
                post_norm: true,
                ..small()
            },
            1e-3,
        ),
        (
            "text_final_norm",
            DenoiserConfig {
                text_final_norm: true,
                ..small()
            },
            1e-3,
        ),
    ];
    for arch in [Arch::Sight, Arch::ReMoDiffuse] {
        let vm = VarMap::new();
        let base = net(&small(), arch, &vm);
        for (_, cfg, _) in &variants {
            net(cfg, arch, &vm); // creates the variants' extra variables
        }
        randomise(&vm);
        let c = Conditions {
            retrieved: (arch == Arch::ReMoDiffuse).then(|| sight::denoiser::Retrieved {
                motions: Tensor::rand(-1f32, 1f32, (2, 2, 20, FEATS), &Device::Cpu).unwrap(),
                text: Tensor::zeros((2, 4, 8), DType::F32, &Device::Cpu).unwrap(),
                text_mask: Tensor::zeros((2, 4), DType::F32, &Device::Cpu).unwrap(),
                mask: Tensor::ones(2, DType::F32, &Device::Cpu).unwrap(),
            }),
            ..conditions(1.0)
        };
        let y0 = base.forward(&x, &t, &c, &m).unwrap();
        for (name, cfg, min) in &variants {
            let d = net(cfg, arch, &vm);
            let enc = d.encode_conditions(&c).unwrap();
            let y = d.forward_encoded(&x, &t, &enc, &m).unwrap();
            let fast = d.forward_inference(&x, &t, &enc, &m).unwrap();
            assert!(
                max_diff(&y, &fast) < 1e-4,
                "{arch:?} {name}: sampling pass differs from training graph by {}",
                max_diff(&y, &fast)
            );
            let moved = max_diff(&y, &y0);
            assert!(
                moved > *min,
                "{arch:?} {name} changed the output by {moved}"
            );
        }
    }
    let _ = c;
}

#[test]
fn a_post_norm_encoder_layer_ends_in_its_layer_norm() {
    let dev = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (2, 5, 16), &dev)
        .unwrap()
        .affine(3.0, 2.0)
        .unwrap();
    let mask = Tensor::ones((2, 5), DType::F32, &dev).unwrap();
    for post_norm in [false, true] {
        let vm = VarMap::new();
        let style = EncoderStyle {
            post_norm,
            ..EncoderStyle::default()
        };
        let l = EncoderLayer::new(
            16,
            4,
            32,
            style,
            VarBuilder::from_varmap(&vm, DType::F32, &dev),
        )
        .unwrap();
        let y = l.forward(&x, &mask, false).unwrap();
        // Fresh layer norms have unit gain and zero bias: post-norm rows are standardised,
        // pre-norm rows keep the input's offset (the residual path bypasses the norms).
        let mean = y.mean_keepdim(2).unwrap();
        let worst_mean = mean
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        if post_norm {
            assert!(worst_mean < 1e-4, "post-norm row mean {worst_mean}");
            let var = y
                .broadcast_sub(&mean)
                .unwrap()
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap();
            assert!((var.to_scalar::<f32>().unwrap() - 1.0).abs() < 1e-3);
        } else {
            assert!(worst_mean > 0.5, "pre-norm row mean {worst_mean}");
        }
    }
}

#[test]
fn the_exact_gelu_is_x_phi_x() {
    let x = Tensor::new(&[-3f32, -1.0, 0.0, 0.5, 1.0, 2.0], &Device::Cpu).unwrap();
    let y: Vec<f32> = sight::denoiser::gelu::GeluKind::Erf
        .apply(&x)
        .unwrap()
        .to_vec1()
        .unwrap();
    // x Phi(x) from scipy.stats.norm.cdf.
    let want = [
        -0.004049694,
        -0.15865525,
        0.0,
        0.34573123,
        0.8413447,
        1.9544997,
    ];
    for (a, b) in y.iter().zip(want) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
}

#[test]
fn mdm_sinusoidal_positions_are_fixed_and_cover_its_token() {
    let pe = sight::denoiser::sinusoidal_positions(3, 4);
    let want = [
        0.0,
        1.0,
        0.0,
        1.0,
        1f32.sin(),
        1f32.cos(),
        0.01f32.sin(),
        0.01f32.cos(),
        2f32.sin(),
        2f32.cos(),
        0.02f32.sin(),
        0.02f32.cos(),
    ];
    for (a, b) in pe.iter().zip(want) {
        assert!((a - b).abs() < 1e-6, "{pe:?}");
    }
    let cfg = DenoiserConfig {
        positions: Positions::Sinusoidal,
        ..small()
    };
    let vm = VarMap::new();
    let d = net(&cfg, Arch::Mdm, &vm);
    assert!(
        !vm.data().lock().unwrap().contains_key("sequence_embedding"),
        "a fixed table is not a parameter"
    );
    randomise(&vm);
    let (x, t, m) = inputs();
    let y = d.forward(&x, &t, &conditions(1.0), &m).unwrap();
    assert_eq!(y.dims(), &[2, 20, FEATS]);
    assert!(
        y.flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .all(|v| v.is_finite())
    );
}

#[test]
fn dropout_acts_in_training_only() {
    let cfg = DenoiserConfig {
        dropout: 0.1,
        post_norm: true,
        ..small()
    };
    let (x, t, m) = inputs();
    let c = conditions(1.0);
    for arch in [Arch::Mdm, Arch::Sight] {
        let vm = VarMap::new();
        let d = net(&cfg, arch, &vm);
        randomise(&vm);
        let a = d.forward(&x, &t, &c, &m).unwrap();
        let b = d.forward(&x, &t, &c, &m).unwrap();
        assert_eq!(max_diff(&a, &b), 0.0, "{arch:?}: dropout outside training");
        d.set_training(true);
        let a = d.forward(&x, &t, &c, &m).unwrap();
        let b = d.forward(&x, &t, &c, &m).unwrap();
        d.set_training(false);
        assert!(max_diff(&a, &b) > 0.0, "{arch:?}: no dropout in training");
    }
}

#[test]
fn the_paper_preset_carries_the_cited_configs() {
    let preset = |arch| {
        let tc = TrainConfig {
            arch,
            preset: "paper".into(),
            ..TrainConfig::default()
        };
        (tc.denoiser_config(196).unwrap(), tc.diffusion_config())
    };
    // ReMoDiffuse's configs/remodiffuse/remodiffuse_t2m.py and its text encoder
    // (mogen/models/transformers/diffusion_transformer.py).
    for arch in [Arch::Sight, Arch::ReMoDiffuse] {
        let (d, diff) = preset(arch);
        assert_eq!(
            (
                d.latent,
                d.layers,
                d.heads,
                d.ff,
                d.time_embed,
                d.text_latent,
                d.text_layers
            ),
            (512, 4, 8, 1024, 2048, 256, 2)
        );
        assert_eq!(d.text_ff, 2048);
        assert!(!d.text_time, "use_text_proj=False");
        assert!(d.text_final_norm && d.post_norm && d.split_kv);
        assert_eq!(d.gelu, sight::denoiser::gelu::GeluKind::Erf);
        assert_eq!(d.dropout, 0.0);
        assert_eq!(diff.schedule, BetaSchedule::Linear);
    }
    // MDM's public model: 8 layers, 4 heads, dropout 0.1, sinusoidal positions, cosine betas.
    let (d, diff) = preset(Arch::Mdm);
    assert_eq!((d.layers, d.heads, d.latent, d.ff), (8, 4, 512, 1024));
    assert_eq!(
        (d.positions, d.dropout, d.text_time),
        (Positions::Sinusoidal, 0.1, true)
    );
    assert_eq!(diff.schedule, BetaSchedule::Cosine);
    // MotionDiffuse: use_text_proj=True, no condition dropout.
    let (d, _) = preset(Arch::MotionDiffuse);
    assert_eq!((d.layers, d.text_time, d.cond_drop), (8, true, 0.0));
    // The small preset keeps the shipped default's network.
    let small = TrainConfig::default().denoiser_config(48).unwrap();
    assert!(small.text_time && !small.split_kv && !small.post_norm && small.dropout == 0.0);
}

#[test]
fn a_model_with_every_cited_option_trains_samples_deterministically_and_round_trips() {
    let data = tiny_dataset("cited");
    let dir = data.parent().unwrap().to_path_buf();
    for arch in ["sight", "mdm"] {
        let ck = dir.join(format!("ck-{arch}"));
        let cfg = dir.join(format!("{arch}.json"));
        let json = serde_json::json!({
            "denoiser": {"latent": 32, "layers": 2, "heads": 2, "ff": 64, "time_embed": 32,
                "text_latent": 16, "text_layers": 1, "max_frames": 16, "cond_drop": 0.1,
                "text_time": arch == "mdm", "text_ff": 48, "text_final_norm": true,
                "post_norm": true, "split_kv": arch == "sight", "gelu": "erf",
                "positions": if arch == "mdm" { "sinusoidal" } else { "learned" },
                "dropout": 0.1},
            "diffusion": {"schedule": if arch == "mdm" { "cosine" } else { "linear" }},
            "epochs": 2, "batch": 8, "text_dim": 8, "image_dim": 8,
            "crop": {"scale": 0.6, "size": 16}, "val_every": 1, "warmup": 0});
        std::fs::write(&cfg, json.to_string()).unwrap();
        train(&data, &ck, &cfg, &["--arch", arch]);
        let model =
            sight::model::SightModel::load(&ck, &sight::model::PretrainedPaths::default()).unwrap();
        assert_eq!(model.cfg.denoiser.dropout, 0.1, "{arch}: options stored");
        assert_eq!(
            model.cfg.diffusion.schedule,
            if arch == "mdm" {
                BetaSchedule::Cosine
            } else {
                BetaSchedule::Linear
            }
        );
        let ds = sight::data::format::Dataset::open(&data).unwrap();
        let seq = ds.sequences(None).next().unwrap();
        let sample = |seed: u64| {
            let path = dir.join(format!("{arch}-{seed}-{}.json", rand_tag()));
            let out = sight(&[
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
                &seed.to_string(),
                "--out",
                path.to_str().unwrap(),
            ]);
            ok(&out);
            let json: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            json["samples"].clone()
        };
        let (a, b) = (sample(3), sample(3));
        assert_eq!(a.as_array().map(Vec::len), Some(1), "{arch}: {a}");
        assert_eq!(
            a, b,
            "{arch}: the same seed gave two samples (dropout at sampling?)"
        );
    }
}

/// A distinct file-name tag per call.
fn rand_tag() -> u64 {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

#[test]
fn the_sampling_pass_follows_weights_changed_after_it_ran() {
    // The fused pass keeps transposed copies of the weights from its first call; a trainer that
    // sets the weights afterwards (and says so, as the optimiser's step and a checkpoint load do)
    // must get the new network's prediction, not the old one's.
    let (x, t, m) = inputs();
    let c = conditions(1.0);
    let vm = VarMap::new();
    let d = net(&small(), Arch::Sight, &vm);
    randomise(&vm);
    let enc = d.encode_conditions(&c).unwrap();
    let before = d.forward_inference(&x, &t, &enc, &m).unwrap();
    randomise(&vm);
    d.weights_changed();
    let enc = d.encode_conditions(&c).unwrap();
    let graph = d.forward_encoded(&x, &t, &enc, &m).unwrap();
    let after = d.forward_inference(&x, &t, &enc, &m).unwrap();
    assert!(
        max_diff(&before, &graph) > 1e-2,
        "the new weights changed nothing"
    );
    assert!(
        max_diff(&after, &graph) < 1e-4,
        "sampling after new weights differs from the graph by {}",
        max_diff(&after, &graph)
    );
}
