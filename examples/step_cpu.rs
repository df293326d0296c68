//! CPU time of the fused denoiser step on the embedded default, per step, on one thread:
//! `CANDLE_NUM_THREADS=1 cargo run --release --example step_cpu -- [FRAMES] [STEPS]`.
//! Thread CPU time, not wall time, so that A/B comparisons of two builds hold on a loaded
//! machine (wall time there measures the scheduler); prints the median and quartiles in ms.

use sight::cli::bench::StepCase;
use sight::ros::params::Params;
use sight::ros::pipeline::Pipeline;
use std::path::Path;

/// This thread's CPU time in seconds.
fn thread_cpu() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid timespec pointer for the calling thread's clock.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("FRAMES and STEPS are numbers"))
        .collect();
    let (frames, steps) = (*args.first().unwrap_or(&196), *args.get(1).unwrap_or(&200));
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let params = Params {
        checkpoint: root.join("models/default").to_string_lossy().into_owned(),
        database: root
            .join("models/default/db")
            .to_string_lossy()
            .into_owned(),
        ..Params::default()
    };
    let input = sight::bag::replay::first_request(&root.join("bags/demo")).expect("demo bag");
    let mut pipeline = Pipeline::load(&params).expect("default model");
    pipeline.model.cfg.frames = frames;
    let m = &pipeline.model;
    let case = StepCase::new(m, &input.task, pipeline.cfg_scale()).expect("step");
    for _ in 0..10 {
        case.step(m).expect("step");
    }
    let mut t: Vec<f64> = (0..steps)
        .map(|_| {
            let s = thread_cpu();
            std::hint::black_box(case.step(m).expect("step"));
            (thread_cpu() - s) * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    let q = |p: f64| t[((t.len() - 1) as f64 * p) as usize];
    println!(
        "F = {frames}: step CPU time median {:.3} ms (quartiles {:.3} / {:.3}) over {steps}",
        q(0.5),
        q(0.25),
        q(0.75)
    );
}
