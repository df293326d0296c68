//! Hostile input without DDS (issue 17, defects 1, 3, 9, 10): forged image headers are refused
//! before decoding, damaged checkpoints and NaN databases are refused at open, implausible
//! answers are never written, over-long tasks and implausible wrist poses are refused.

mod common;

use common::{scratch, sight};
use sight::ros::image::{
    DEFAULT_MAX_PIXELS, from_compressed, from_compressed_limited, from_image, probe_compressed,
    probe_image,
};
use sight::ros::types::{CompressedImage, Header, Image};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 90]));
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(img)
        .write_to(
            &mut std::io::Cursor::new(&mut out),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
    out
}

/// A JPEG's headers with its SOF0 claiming `w` x `h`, and its scan replaced by 29 KB of garbage
/// (the forged image).
fn forged_jpeg(w: u16, h: u16) -> Vec<u8> {
    let mut j = jpeg(64, 64);
    let sof = j.windows(2).position(|p| p == [0xFF, 0xC0]).unwrap();
    j[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
    j[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
    let sos = j.windows(2).position(|p| p == [0xFF, 0xDA]).unwrap();
    let len = u16::from_be_bytes([j[sos + 2], j[sos + 3]]) as usize;
    j.truncate(sos + 2 + len);
    j.extend((0..29_000u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8 & 0xFE));
    j.extend([0xFF, 0xD9]);
    j
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0xEDB8_8320
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// A grey PNG whose header declares `side` x `side` (its one IDAT holds a single stored row: the
/// header alone must decide).
fn png_claiming(side: u32) -> Vec<u8> {
    let chunk = |kind: &[u8], data: &[u8]| {
        let mut c = (data.len() as u32).to_be_bytes().to_vec();
        let body: Vec<u8> = kind.iter().chain(data).copied().collect();
        c.extend(&body);
        c.extend(crc32(&body).to_be_bytes());
        c
    };
    let mut ihdr = side.to_be_bytes().to_vec();
    ihdr.extend(side.to_be_bytes());
    ihdr.extend([8, 0, 0, 0, 0]);
    // zlib: header, one final stored block of 3 zero bytes, adler32 of them.
    let idat = [
        0x78, 0x01, 0x01, 3, 0, 0xFC, 0xFF, 0, 0, 0, 0x00, 0x03, 0x00, 0x01,
    ];
    let mut p = b"\x89PNG\r\n\x1a\n".to_vec();
    p.extend(chunk(b"IHDR", &ihdr));
    p.extend(chunk(b"IDAT", &idat));
    p.extend(chunk(b"IEND", &[]));
    p
}

fn compressed(format: &str, data: Vec<u8>) -> CompressedImage {
    CompressedImage {
        header: Header::default(),
        format: format.into(),
        data,
    }
}

#[test]
fn forged_image_headers_are_refused_before_decoding() {
    // The 13000 x 13000 JPEG and a 16384^2 PNG: refused from their headers.
    for (what, m) in [
        ("forged JPEG", compressed("jpeg", forged_jpeg(13000, 13000))),
        ("16384^2 PNG", compressed("png", png_claiming(16384))),
    ] {
        let e = probe_compressed(&m, DEFAULT_MAX_PIXELS)
            .unwrap_err()
            .to_string();
        assert!(e.contains("over max_image_pixels 12582912"), "{what}: {e}");
        let e = format!("{:#}", from_compressed(&m).unwrap_err());
        assert!(e.contains("over max_image_pixels"), "{what}: {e}");
    }
    // A real camera's 1920 x 1080 frame is within the default and decodes.
    let hd = compressed("rgb8; jpeg compressed bgr8", jpeg(1920, 1080));
    assert_eq!(
        probe_compressed(&hd, DEFAULT_MAX_PIXELS).unwrap(),
        (1920, 1080)
    );
    assert_eq!(from_compressed(&hd).unwrap().dimensions(), (1920, 1080));
    // The limit is the parameter's: the same frame over a 2 MP limit is refused.
    let e = from_compressed_limited(&hd, 2_000_000)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("1920x1080 (2073600 pixels) is over max_image_pixels 2000000"),
        "{e}"
    );
    // A forged header within the limit decodes to garbage or fails, within the declared size.
    let small = compressed("jpeg", forged_jpeg(640, 480));
    if let Ok(img) = from_compressed(&small) {
        assert_eq!(img.dimensions(), (640, 480));
    }
}

fn raw(w: u32, h: u32, enc: &str, step: u32, len: usize) -> Image {
    Image {
        header: Header::default(),
        height: h,
        width: w,
        encoding: enc.into(),
        is_bigendian: 0,
        step,
        data: vec![7; len],
    }
}

#[test]
fn raw_images_must_be_consistent_and_within_the_limit() {
    probe_image(&raw(96, 64, "rgb8", 300, 300 * 64), DEFAULT_MAX_PIXELS).unwrap();
    let cases = [
        // over the limit, with consistent data (12.6 MB)
        (
            raw(4097, 3073, "mono8", 4097, 4097 * 3073),
            "over max_image_pixels",
        ),
        // data not step x height
        (raw(96, 64, "rgb8", 288, 288 * 64 + 1), "needs 18432"),
        (raw(96, 64, "rgb8", 288, 100), "has 100 bytes"),
        // step shorter than a row
        (
            raw(96, 64, "bgra8", 300, 300 * 64),
            "step 300 is less than width 96 x 4",
        ),
        // sizes whose products overflow 32 bits
        (raw(65536, 65536, "rgba8", 1 << 18, 0), "out of range"),
        (
            raw(16384, 16384, "rgba8", u32::MAX, 0),
            "over max_image_pixels",
        ),
        (raw(0, 10, "rgb8", 0, 0), "out of range"),
        (
            raw(4, 4, "rgb8\n\x1b[2J", 12, 48),
            "'rgb8\\n\\u{1b}[2J' is not supported",
        ),
    ];
    for (m, want) in cases {
        let e = probe_image(&m, DEFAULT_MAX_PIXELS).unwrap_err().to_string();
        assert!(e.contains(want), "{e} (wanted {want})");
        assert!(from_image(&m).is_err());
    }
}

/// Copies the default model's checkpoint files into `dir`.
fn copy_default_model(dir: &Path) -> PathBuf {
    let ck = dir.join("ck");
    std::fs::create_dir_all(&ck).unwrap();
    for f in ["model.safetensors", "config.json"] {
        std::fs::copy(root().join("models/default").join(f), ck.join(f)).unwrap();
    }
    ck
}

/// Flips bit `bit` of f32 number `index` of tensor `name` in a safetensors file.
fn flip_bit(file: &Path, name: &str, index: usize, bit: u32) -> (f32, f32) {
    let mut b = std::fs::read(file).unwrap();
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
    assert_eq!(header[name]["dtype"], "F32", "{name}");
    let start = header[name]["data_offsets"][0].as_u64().unwrap() as usize;
    let at = 8 + n + start + 4 * index;
    let old = f32::from_le_bytes(b[at..at + 4].try_into().unwrap());
    let new = f32::from_bits(old.to_bits() ^ (1 << bit));
    b[at..at + 4].copy_from_slice(&new.to_le_bytes());
    std::fs::write(file, b).unwrap();
    (old, new)
}

fn sample_with(ck: &Path, dir: &Path) -> std::process::Output {
    let img = dir.join("in.png");
    image::RgbImage::from_pixel(64, 64, image::Rgb([120, 90, 60]))
        .save(&img)
        .unwrap();
    sight(&[
        "sample",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--image",
        img.to_str().unwrap(),
        "--task",
        "pour kettle",
        "--steps",
        "5",
        "--out",
        dir.join("out.json").to_str().unwrap(),
    ])
}

#[test]
fn a_weight_with_a_flipped_exponent_bit_is_refused_at_load() {
    let dir = scratch("flipped-weight");
    let ck = copy_default_model(&dir);
    // The damage: one exponent bit of one weight (a small weight becomes ~1e37, finite).
    let name = "denoiser.decoder.0.ffn.linear1.weight";
    let (old, new) = flip_bit(&ck.join("model.safetensors"), name, 5, 30);
    assert!(new.is_finite() && new.abs() > 1e30, "{old} -> {new}");
    let out = sample_with(&ck, &dir);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "sample accepted the damaged checkpoint"
    );
    assert!(
        err.contains(&ck.join("model.safetensors").display().to_string()),
        "{err}"
    );
    assert!(err.contains(name) && err.contains("implausible"), "{err}");
    assert!(!dir.join("out.json").exists(), "an answer was written");
}

#[test]
fn a_checkpoint_whose_test_generation_is_implausible_is_refused_at_load() {
    let dir = scratch("flipped-stats");
    let ck = copy_default_model(&dir);
    // norm.std[6] scales the right wrist's x translation: damaged, every answer is ~1e37 m away,
    // which only a forward pass shows (the value is finite and positive, as statistics must be).
    let (_, new) = flip_bit(&ck.join("model.safetensors"), "norm.std", 6, 30);
    assert!(new.is_finite() && new > 1e30);
    let err = format!(
        "{:#}",
        sight::model::SightModel::load(&ck, &Default::default())
            .err()
            .expect("the damaged checkpoint loaded")
    );
    assert!(err.contains("a test generation for"), "{err}");
    assert!(err.contains("m from the origin"), "{err}");
    assert!(err.contains("model.safetensors"), "{err}");
    let out = sample_with(&ck, &dir);
    assert!(!out.status.success());
    assert!(!dir.join("out.json").exists());
}

#[test]
fn answers_with_non_finite_or_absurd_values_are_refused() {
    use sight::model::output::to_json;
    use sight::model::sanity::check_trajectories;
    let model = sight::model::SightModel::load(&root().join("models/default"), &Default::default())
        .unwrap();
    let img = image::RgbImage::from_pixel(64, 64, image::Rgb([120, 90, 60]));
    let mut req = sight::model::infer::Request::new(&model, &img, None, "pour kettle");
    req.settings.kind = sight::diffusion::sampler::SamplerKind::Ddim { steps: 3, eta: 0.0 };
    let motions = model.generate(&req, None, &mut |_, _| {}).unwrap();
    let right = sight::hand::builtin::builtin(sight::motion::Side::Right);
    let left = sight::hand::builtin::builtin(sight::motion::Side::Left);
    let json = |m: &[sight::motion::Motion]| {
        to_json(
            m,
            "pour kettle",
            "f",
            serde_json::Value::Null,
            &right,
            &left,
        )
        .unwrap()
    };
    check_trajectories(&json(&motions)).unwrap();
    let mut bad = motions.clone();
    bad[0].hands[0].wrist[3].y = f64::NAN;
    let e = check_trajectories(&json(&bad)).unwrap_err().to_string();
    assert!(
        e.contains("sample 0, right hand, frame 3: wrist position is not finite"),
        "{e}"
    );
    let mut far = motions.clone();
    far[0].translate(&nalgebra::Vector3::new(0.0, 0.0, 1e37));
    let e = check_trajectories(&json(&far)).unwrap_err().to_string();
    assert!(e.contains("m from the origin"), "{e}");
}

#[test]
fn a_database_with_nan_features_is_refused_at_open() {
    let dir = scratch("nan-db");
    let db = dir.join("db");
    std::fs::create_dir_all(&db).unwrap();
    let src = root().join("models/default/db");
    std::fs::copy(src.join("db.json"), db.join("db.json")).unwrap();
    let f = db.join("features.safetensors");
    std::fs::copy(src.join("features.safetensors"), &f).unwrap();
    sight::retrieval::Database::open(&db).unwrap();
    // Every image feature NaN, as the database.
    let mut b = std::fs::read(&f).unwrap();
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let h: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
    let (s, e) = (
        h["image"]["data_offsets"][0].as_u64().unwrap() as usize,
        h["image"]["data_offsets"][1].as_u64().unwrap() as usize,
    );
    assert_eq!(h["image"]["dtype"], "F32");
    for c in b[8 + n + s..8 + n + e].chunks_mut(4) {
        c.copy_from_slice(&f32::NAN.to_le_bytes());
    }
    std::fs::write(&f, b).unwrap();
    let err = format!("{:#}", sight::retrieval::Database::open(&db).err().unwrap());
    assert!(err.contains("features.safetensors"), "{err}");
    assert!(
        err.contains("tensor 'image' row 0") && err.contains("NaN"),
        "{err}"
    );
}

#[test]
fn pipeline_refuses_long_tasks_and_implausible_wrist_positions() {
    use sight::ros::pipeline::{Input, Pipeline};
    let params = sight::ros::params::Params {
        checkpoint: root().join("models/default").display().to_string(),
        database: String::new(),
        steps: 2,
        ..Default::default()
    };
    let p = Pipeline::load(&params).unwrap();
    let input = |task: &str, wrist: Option<[f64; 3]>| Input {
        image: image::RgbImage::from_pixel(64, 64, image::Rgb([120, 90, 60])),
        header: Header::default(),
        task: task.into(),
        wrist_px: None,
        wrist_position: wrist.map(nalgebra::Vector3::from),
        received: std::time::Instant::now(),
        sequence: 0,
    };
    let ok = p
        .answer(&input("pour kettle", Some([0.1, 0.0, 0.5])), 0)
        .unwrap();
    assert_eq!(ok.trajectories.info.anchor, "camera");
    let e = p
        // 300 characters, 299 once the trailing space is trimmed.
        .answer(&input(&"pour ".repeat(60), None), 0)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("299 characters, over max_task_chars 256"), "{e}");
    for w in [[1e308, 0.0, 0.0], [0.0, 0.0, 10.5], [f64::NAN, 0.0, 0.4]] {
        let e = p
            .answer(&input("pour kettle", Some(w)), 0)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("wrist position"), "{e}");
    }
}

#[test]
fn pipeline_answers_the_matched_task_and_refuses_unknown_ones() {
    use sight::encode::task_match::TaskMatchError;
    use sight::ros::pipeline::{Input, Pipeline};
    let params = sight::ros::params::Params {
        checkpoint: root().join("models/default").display().to_string(),
        database: String::new(),
        steps: 2,
        ..Default::default()
    };
    let input = |task: &str| Input {
        image: image::RgbImage::from_pixel(64, 64, image::Rgb([120, 90, 60])),
        header: Header::default(),
        task: task.into(),
        wrist_px: None,
        wrist_position: None,
        received: std::time::Instant::now(),
        sequence: 0,
    };
    let p = Pipeline::load(&params).unwrap();
    assert_eq!(
        p.matcher().threshold(),
        0.75,
        "the built-in encoder's default"
    );
    let ok = p.answer(&input("Open the laptop, please"), 0).unwrap();
    let t = &ok.trajectories;
    assert_eq!(t.task, "Open the laptop, please");
    assert_eq!(
        (t.info.matched_task.as_str(), t.info.task_score),
        ("open laptop", 1.0)
    );
    // The model was asked for the known task, so the laptop's hinge (recorded for "open
    // laptop" in training) moves: the raw text would have been taken as a rigid object.
    assert!(!t.samples[0].object.moving.is_empty());
    for text in ["a b c d e f", "kettle"] {
        let e = p.answer(&input(text), 0).err().unwrap();
        assert!(
            matches!(
                e.downcast_ref::<TaskMatchError>(),
                Some(TaskMatchError::Unknown { .. })
            ),
            "{text}: {e:#}"
        );
    }
    // task_match_threshold lowers the bar.
    let lax = Pipeline::load(&sight::ros::params::Params {
        task_match_threshold: 0.6,
        ..params
    })
    .unwrap();
    let ok = lax.answer(&input("kettle"), 0).unwrap();
    assert_eq!(ok.trajectories.info.matched_task, "pour kettle");
}
