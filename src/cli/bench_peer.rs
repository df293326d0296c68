//! `sight bench --peer torch`: sight's denoiser step, guidance step and matmul bound beside a
//! PyTorch re-implementation of the same network on the same CPU (`benches/torch/peer.py`, run
//! as a child process in its own venv), in interleaved rounds, at F = 48 and 196.

use super::bench::{StepCase, timed_guidance};
use crate::diffusion::sampler::Guidance;
use crate::ros::pipeline::Pipeline;
use anyhow::{Context, Result, anyhow, bail};
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::Instant;

/// Frame counts the comparison runs at: the default's own and the paper's.
const FRAMES: [usize; 2] = [48, 196];

/// Timings of one round at one frame count, ms (medians over the round's repetitions).
#[derive(Clone, Copy, Default)]
struct Round {
    sight: f64,
    sight_guidance: f64,
    candle_matmul: f64,
    eager: f64,
    compiled: f64,
    torch_matmul: f64,
    torch_guidance: f64,
}

/// The peer process and its line protocol: one frame count in, one JSON object out.
struct Peer {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    version: String,
}

impl Peer {
    fn start(script: &Path) -> Result<Peer> {
        if !script.exists() {
            bail!(
                "torch peer script {} not found (run from the repository root or pass --peer-script)",
                script.display()
            );
        }
        let python = std::env::var("SIGHT_TORCH_PYTHON").unwrap_or_else(|_| "python3".into());
        let mut child = Command::new(&python)
            .arg(script)
            .arg("--serve")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot start {python} {}", script.display()))?;
        let stdin = child.stdin.take().ok_or_else(|| anyhow!("peer stdin"))?;
        let stdout = BufReader::new(child.stdout.take().ok_or_else(|| anyhow!("peer stdout"))?);
        let mut p = Peer {
            child,
            stdin,
            stdout,
            version: String::new(),
        };
        let ready = p.read()?;
        p.version = ready["torch"].as_str().unwrap_or("?").to_string();
        Ok(p)
    }

    fn read(&mut self) -> Result<serde_json::Value> {
        let mut line = String::new();
        if self.stdout.read_line(&mut line)? == 0 {
            bail!("the torch peer exited early (its stderr above says why)");
        }
        serde_json::from_str(&line)
            .with_context(|| format!("torch peer answered '{}'", line.trim()))
    }

    fn round(&mut self, frames: usize) -> Result<serde_json::Value> {
        writeln!(self.stdin, "{frames}")?;
        self.stdin.flush()?;
        self.read()
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn median_ms(n: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut t = Vec::with_capacity(n);
    for _ in 0..n {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(t))
}

fn ms(v: &serde_json::Value, key: &str) -> Result<f64> {
    v[key]
        .as_f64()
        .ok_or_else(|| anyhow!("torch peer answer has no number '{key}': {v}"))
}

/// Runs the comparison with `rounds` interleaved rounds per frame count and prints its tables.
pub fn run(params: &crate::ros::params::Params, rounds: usize, script: &Path) -> Result<()> {
    let input = crate::bag::replay::first_request(Path::new("bags/demo"))?;
    let (image, task) = (input.image.clone(), input.task.clone());
    let db = crate::retrieval::Database::open(Path::new(&params.database))?;
    let centre = crate::vision::image_centre(&image);
    eprintln!("bench: starting the torch peer {}", script.display());
    let mut peer = Peer::start(script)?;
    let mut setups = Vec::new();
    for f in FRAMES {
        let mut pipeline = Pipeline::load(params)?;
        pipeline.model.cfg.frames = f;
        let case = StepCase::new(&pipeline.model, &task, pipeline.cfg_scale())?;
        // The guidance replays the last guided prediction of a real guided DDIM-20 request.
        let (hook, _, inputs) = timed_guidance(&pipeline, &db, &image, centre, &task)?;
        let x0 = inputs
            .last()
            .cloned()
            .ok_or_else(|| anyhow!("the guided request at F = {f} never penetrated"))?;
        setups.push((f, pipeline, case, hook, x0));
    }
    let mut all: Vec<Vec<Round>> = vec![Vec::new(); FRAMES.len()];
    let mut mflop = [0.0; FRAMES.len()];
    for r in 0..rounds {
        for (k, (f, pipeline, case, hook, x0)) in setups.iter().enumerate() {
            eprintln!("bench: torch peer round {}/{rounds}, F = {f}", r + 1);
            let m = &pipeline.model;
            let sight = median_ms(30, || case.step(m).map(|_| ()))?;
            let candle_matmul = median_ms(30, || case.matmul().map(|_| ()))?;
            let sight_guidance = median_ms(10, || {
                hook.gradient(x0, 19, 20, 0).map(|_| ()).map_err(Into::into)
            })?;
            let t = peer.round(*f)?;
            mflop[k] = t["mflop"].as_f64().unwrap_or(0.0);
            all[k].push(Round {
                sight,
                sight_guidance,
                candle_matmul,
                eager: ms(&t, "eager_ms")?,
                compiled: ms(&t, "compiled_ms")?,
                torch_matmul: ms(&t, "matmul_ms")?,
                torch_guidance: ms(&t, "guidance_ms")?,
            });
        }
    }
    println!(
        "Machine: {} cores; torch {} (CPU); {rounds} interleaved rounds; min / median of per-round medians, ms\n",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        peer.version
    );
    println!(
        "| per step, one row | {} |",
        FRAMES.map(|f| format!("F = {f}")).join(" | ")
    );
    println!("|---|{}", "---|".repeat(FRAMES.len()));
    let stat = |k: usize, f: &dyn Fn(&Round) -> f64| {
        let v: Vec<f64> = all[k].iter().map(f).collect();
        (v.iter().copied().fold(f64::INFINITY, f64::min), median(v))
    };
    type Col = (&'static str, fn(&Round) -> f64);
    let cols: [Col; 7] = [
        ("sight denoiser step", |r| r.sight),
        ("torch eager (inference mode)", |r| r.eager),
        ("torch.compile", |r| r.compiled),
        (
            "matmul of the step's FLOPs, gemm (candle's kernels), the step's threads",
            |r| r.candle_matmul,
        ),
        ("matmul of the step's FLOPs, torch", |r| r.torch_matmul),
        ("sight guidance (one guided step's gradient)", |r| {
            r.sight_guidance
        }),
        ("torch hand forward + backward (F x 952 vertices)", |r| {
            r.torch_guidance
        }),
    ];
    for (name, f) in cols {
        let cells: Vec<String> = (0..FRAMES.len())
            .map(|k| {
                let (lo, med) = stat(k, &f);
                format!("{lo:.2} / {med:.2}")
            })
            .collect();
        println!("| {name} | {} |", cells.join(" | "));
    }
    println!(
        "| step FLOPs (torch's FlopCounterMode / sight's count) | {} |",
        (0..FRAMES.len())
            .map(|k| format!(
                "{:.1} / {:.1} MFLOP",
                mflop[k],
                2.0 * setups[k].2.macs as f64 / 1e6
            ))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    println!("\nRatios (median of per-round ratios):\n");
    println!(
        "| ratio | {} |",
        FRAMES.map(|f| format!("F = {f}")).join(" | ")
    );
    println!("|---|{}", "---|".repeat(FRAMES.len()));
    type Ratio = (&'static str, fn(&Round) -> f64);
    let ratios: [Ratio; 5] = [
        ("sight / torch eager", |r| r.sight / r.eager),
        ("sight / torch.compile", |r| r.sight / r.compiled),
        ("sight / best matmul", |r| {
            r.sight / r.candle_matmul.min(r.torch_matmul)
        }),
        ("guided step / unguided, sight", |r| {
            (r.sight + r.sight_guidance) / r.sight
        }),
        ("sight guidance / torch hand fwd+bwd", |r| {
            r.sight_guidance / r.torch_guidance
        }),
    ];
    for (name, f) in ratios {
        let cells: Vec<String> = (0..FRAMES.len())
            .map(|k| format!("{:.2}x", median(all[k].iter().map(f).collect())))
            .collect();
        println!("| {name} | {} |", cells.join(" | "));
    }
    Ok(())
}
