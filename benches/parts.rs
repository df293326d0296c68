//! `cargo bench`: the parts of one request on the embedded default, each timed by criterion:
//! the denoiser step (classifier-free-guidance pair in one forward) at F = 48 (the default's
//! length) and F = 196 (the paper's), a plain matmul with the same multiply-accumulates, the
//! penetration guidance of one step (on the predictions a real guided DDIM-20 request made),
//! the retrieval query, the encoders and the wrist crop. End-to-end figures: `sight bench`.

use candle_core::{DType, Device, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use sight::cli::bench::{StepCase, timed_guidance};
use sight::diffusion::sampler::Guidance;
use sight::ros::params::Params;
use sight::ros::pipeline::Pipeline;
use std::hint::black_box;
use std::path::Path;

fn parts(c: &mut Criterion) {
    sight::util::keep_workers_spinning();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let params = Params {
        checkpoint: root.join("models/default").to_string_lossy().into_owned(),
        database: root
            .join("models/default/db")
            .to_string_lossy()
            .into_owned(),
        ..Params::default()
    };
    let input = sight::bag::replay::first_request(&root.join("bags/demo")).expect("demo recording");
    let (image, task) = (&input.image, input.task.as_str());
    let centre = sight::vision::image_centre(image);
    let db = sight::retrieval::Database::open(Path::new(&params.database)).expect("database");
    for frames in [48, 196] {
        let mut pipeline = Pipeline::load(&params).expect("default model");
        pipeline.model.cfg.frames = frames;
        let m = &pipeline.model;
        let case = StepCase::new(m, task, pipeline.cfg_scale()).unwrap();
        c.bench_function(
            &format!("denoiser step, {} row(s), F = {frames}", case.rows),
            |b| b.iter(|| black_box(case.step(m).unwrap())),
        );
        c.bench_function(
            &format!(
                "matmul with the step's {:.0} MFLOP, F = {frames}",
                2.0 * case.macs as f64 / 1e6
            ),
            |b| b.iter(|| black_box(case.matmul().unwrap())),
        );
        // Guidance: record the predictions of a real guided request, then replay its last one.
        let (hook, _, inputs) = timed_guidance(&pipeline, &db, image, centre, task).unwrap();
        if let Some(x0) = inputs.last() {
            c.bench_function(
                &format!("penetration guidance, one step, F = {frames}"),
                |b| b.iter(|| black_box(hook.gradient(x0, 19, 20, 0).unwrap())),
            );
        }
    }
    let pipeline = Pipeline::load(&params).expect("default model");
    let m = &pipeline.model;
    let s = m.cfg.crop.size as usize;
    let crop = Tensor::zeros((1, 3, s, s), DType::F32, &Device::Cpu).unwrap();
    c.bench_function("retrieval query incl. crop and encoding", |b| {
        b.iter(|| black_box(db.query_image(m, image, centre, task).unwrap()))
    });
    c.bench_function("text encoder", |b| {
        b.iter(|| black_box(m.text.encode(&[task]).unwrap()))
    });
    c.bench_function("image encoder", |b| {
        b.iter(|| black_box(m.image.encode(&crop).unwrap()))
    });
    c.bench_function("wrist crop", |b| {
        b.iter(|| black_box(sight::vision::crop(image, centre.0, centre.1, &m.cfg.crop).unwrap()))
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).warm_up_time(std::time::Duration::from_secs(1)).measurement_time(std::time::Duration::from_secs(3));
    targets = parts
}
criterion_main!(benches);
