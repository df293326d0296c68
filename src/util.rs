//! Small shared helpers: atomic file writes and progress bars.

use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically: a temporary file in the same directory, fsync, then rename,
/// so a reader never sees a half-written file and a failed write leaves the old file intact.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    // Unique per call, not just per process: two threads may write the same path at once.
    static SEQ: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let seq = SEQ.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = dir.join(format!(".{name}.tmp-{}-{seq}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// A progress bar with the project's style (hidden when stderr is not a terminal).
pub fn progress(len: u64, what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(len);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg:>12} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {per_sec}",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// Spin budget of candle's CPU worker threads before they park, unless the user set
/// `CANDLE_BARRIER_POOL_SPIN_LIMIT`.
pub const WORKER_SPIN_LIMIT: &str = "5000000";

/// Keeps candle's CPU worker threads spinning between the operations of a request instead of
/// parking after candle's default 25,000 spins (tens of microseconds): on this project's 2-core VMs
/// waking a parked worker for each of a denoising step's many small operations cost more than the
/// operations (`sight bench --frames 196`: step 35-46 ms parked, 16-24 ms spinning; README, Speed).
/// Must run before the first tensor operation, while the process has one thread.
///
/// Also fixes `RAYON_NUM_THREADS` (unless set) to the cores available: candle reads it on every
/// matmul, and without it re-counts the cores from /proc/cpuinfo each time (9,593 opens in a 2 s
/// `sight bench` run; issue 18).
pub fn keep_workers_spinning() {
    if std::env::var_os("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        // SAFETY: called first thing in main (and in the benchmarks), before any thread exists.
        unsafe { std::env::set_var("CANDLE_BARRIER_POOL_SPIN_LIMIT", WORKER_SPIN_LIMIT) };
    }
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        // SAFETY: as above.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", n.to_string()) };
    }
}

/// Runs candle's barrier pool (the fused sampling step's row splits and candle's element-wise
/// work) on the calling thread alone, unless the user set `CANDLE_NUM_THREADS`: for the commands
/// that answer requests (node, replay, demo, sample, bench). On a shared machine a second,
/// spinning pool thread made every split wait for a descheduled thread: a guided DDIM-10 request
/// at F = 196 took 1472 ms p50 with it and 203 ms without, interleaved under load 14
/// (docs/speed.md). Must run before the first tensor operation, while the process has one thread.
pub fn one_pool_thread_for_requests() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: called in main before any tensor operation, before any thread exists.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
}

/// Encodes `img` as PNG and writes it atomically; the error names the file.
pub fn write_png(path: &Path, img: &image::RgbImage) -> anyhow::Result<()> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| anyhow::anyhow!("cannot encode {} as PNG: {e}", path.display()))?;
    write_atomic(path, &bytes).map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))
}

/// 64-bit FNV-1a of `bytes`, continuing from `state` (start with [`FNV_OFFSET`]).
pub fn fnv1a(state: u64, bytes: &[u8]) -> u64 {
    bytes
        .iter()
        .fold(state, |h, b| (h ^ *b as u64).wrapping_mul(0x100_0000_01b3))
}

/// The FNV-1a offset basis, the starting state of [`fnv1a`].
pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// Prints a line above a progress bar, or to stderr when the bar is hidden (not a terminal).
pub fn say(pb: &indicatif::ProgressBar, msg: &str) {
    if pb.is_hidden() {
        eprintln!("{msg}");
    } else {
        pb.println(msg);
    }
}

/// A safetensors file's tensors and its string metadata.
pub type TensorFile = (
    std::collections::HashMap<String, candle_core::Tensor>,
    std::collections::BTreeMap<String, String>,
);

/// The one safetensors metadata key sight writes: a JSON object of sorted key-value pairs.
/// (A single key keeps the header byte-for-byte deterministic; safetensors orders a map's keys
/// by hash.)
const META_KEY: &str = "sight";

/// Writes named tensors and metadata as a safetensors file, atomically. `metadata` must hold
/// `format`; output bytes depend only on the inputs.
pub fn save_tensors(
    path: &Path,
    tensors: &std::collections::HashMap<String, candle_core::Tensor>,
    metadata: std::collections::BTreeMap<String, String>,
) -> anyhow::Result<()> {
    let mut sorted: Vec<(&String, &candle_core::Tensor)> = tensors.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    let meta = std::collections::HashMap::from([(
        META_KEY.to_string(),
        serde_json::to_string(&metadata)?,
    )]);
    let bytes = safetensors::serialize(sorted, Some(meta))
        .map_err(|e| anyhow::anyhow!("{}: cannot serialise tensors: {e}", path.display()))?;
    write_atomic(path, &bytes).map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))
}

/// Reads a safetensors file written by [`save_tensors`], requiring metadata `format` = `format`.
/// Errors name the file: unreadable, truncated or corrupted, or of another format.
pub fn load_tensors(path: &Path, format: &str) -> anyhow::Result<TensorFile> {
    use candle_core::safetensors::Load;
    let bytes =
        std::fs::read(path).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
        anyhow::anyhow!(
            "{}: not a valid safetensors file (truncated or corrupted?): {e}",
            path.display()
        )
    })?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let raw = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY).cloned());
    let meta: std::collections::BTreeMap<String, String> = match raw {
        Some(j) => serde_json::from_str(&j).map_err(|e| {
            anyhow::anyhow!("{}: malformed '{META_KEY}' metadata: {e}", path.display())
        })?,
        None => anyhow::bail!(
            "{}: no sight metadata, expected a '{format}' file",
            path.display()
        ),
    };
    match meta.get("format") {
        Some(f) if f == format => {}
        Some(f) => anyhow::bail!("{}: a '{f}' file, expected '{format}'", path.display()),
        None => anyhow::bail!(
            "{}: no 'format' metadata, expected a '{format}' file",
            path.display()
        ),
    }
    let mut out = std::collections::HashMap::new();
    for name in st.names() {
        let view = st
            .tensor(name)
            .map_err(|e| anyhow::anyhow!("{}: tensor '{name}': {e}", path.display()))?;
        let t = view
            .load(&candle_core::Device::Cpu)
            .map_err(|e| anyhow::anyhow!("{}: tensor '{name}': {e}", path.display()))?;
        out.insert(name.to_string(), t);
    }
    Ok((out, meta))
}

/// Runs `f` compiled for AVX2 where the CPU has it. The crate is built for the x86-64 baseline
/// (SSE2, 4 lanes), so element-wise loops (the denoiser step's layer norms, softmaxes, GELU and
/// SiLU; the guidance's skinning) vectorise 4-wide; inlined into this function, 8-wide.
/// Only AVX2 is enabled, not FMA, so every a * b + c stays two roundings and results are the
/// same bit for bit. (`is_x86_feature_detected!` caches its answer.)
#[inline(always)]
pub fn wide<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        fn run<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has the features `run` is compiled for (checked above).
            return unsafe { run(f) };
        }
    }
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temp() {
        let dir = std::env::temp_dir().join(format!("sight-atomic-{}", std::process::id()));
        let p = dir.join("a.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let entries: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
        assert_eq!(entries.len(), 1, "no temporary file left behind");
        // A write into a path whose parent is a file fails and leaves the old file alone.
        assert!(write_atomic(&p.join("x"), b"three").is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
