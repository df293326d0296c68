//! A training checkpoint as one unit: `model.safetensors` (weights, config with epoch and step),
//! `optimizer.safetensors` (moments, step, and the epoch's log row) and `config.json`.
//!
//! Each file is replaced atomically, but a kill can fall between two files. So the optimiser
//! state is first written complete as `optimizer.pending.safetensors`, then the model (the
//! commit point), then the pending file is renamed over the old one. On resume, a pending file
//! at the model's step finishes an interrupted commit, one ahead of the model is an abandoned
//! save and is removed, and the optimiser must then carry the model's step or resume refuses.
//! The CSV row of an epoch is written after its checkpoint and also stored in it, so resume
//! neither repeats nor loses a row.

use super::adamw::AdamW;
use crate::model::SightModel;
use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::path::Path;

/// The optimiser state of the current checkpoint.
pub const OPTIMIZER: &str = "optimizer.safetensors";
/// The optimiser state of a checkpoint being saved.
pub const PENDING: &str = "optimizer.pending.safetensors";
/// The training log.
pub const LOG: &str = "train_log.csv";
const LOG_HEADER: &str =
    "epoch,step,lr,train_loss,train_rec,train_vel,val_loss,val_rec,val_vel,seconds";
const ROW_KEY: &str = "log_row";

/// Test hook: `SIGHT_TEST_ABORT_AT=<point>:<epoch>` aborts the process at that point of that
/// epoch's save (points `optimizer`, after the pending optimiser state; `model`, after the
/// model), as a SIGKILL would. Only the tests set it.
fn abort_point(point: &str, epoch: usize) {
    if std::env::var("SIGHT_TEST_ABORT_AT").is_ok_and(|v| v == format!("{point}:{epoch}")) {
        eprintln!("SIGHT_TEST_ABORT_AT: aborting after the {point} file of epoch {epoch}");
        std::process::abort();
    }
}

/// Saves the checkpoint of `epoch` (the model's config already carries its epoch and step),
/// then appends `row` to the log.
pub fn save(out: &Path, model: &SightModel, opt: &AdamW, epoch: usize, row: &str) -> Result<()> {
    let pending = out.join(PENDING);
    opt.save_with(
        &pending,
        BTreeMap::from([(ROW_KEY.to_string(), row.to_string())]),
    )?;
    abort_point("optimizer", epoch);
    model.save(out)?;
    abort_point("model", epoch);
    let dest = out.join(OPTIMIZER);
    std::fs::rename(&pending, &dest)
        .with_context(|| format!("cannot move {} to {}", pending.display(), dest.display()))?;
    append_row(&out.join(LOG), row)
}

fn append_row(log: &Path, row: &str) -> Result<()> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(log)
        .with_context(|| format!("cannot open {}", log.display()))?;
    writeln!(f, "{row}")
        .and_then(|_| f.flush())
        .with_context(|| format!("cannot write {}", log.display()))
}

/// Removes what an interrupted run left in `out`: the atomic writers' temporaries
/// (`.NAME.tmp-PID-N`) and an abandoned pending optimiser state (unless `keep_pending`: resume
/// decides about it). Returns how many files were removed.
pub fn clean(out: &Path, keep_pending: bool) -> Result<usize> {
    let Ok(dir) = std::fs::read_dir(out) else {
        return Ok(0);
    };
    let mut n = 0;
    for e in dir.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        let stale =
            (name.starts_with('.') && name.contains(".tmp-")) || (name == PENDING && !keep_pending);
        if stale && e.path().is_file() {
            std::fs::remove_file(e.path())
                .with_context(|| format!("cannot remove stale {}", e.path().display()))?;
            n += 1;
        }
    }
    if n > 0 {
        tracing::info!(
            "removed {n} file(s) an interrupted run left in {}",
            out.display()
        );
    }
    Ok(n)
}

/// Resume: settles an interrupted save, loads the optimiser state into `opt` and checks it
/// carries the model's step; then trims the log to the checkpoint's epochs (one row each).
pub fn resume(out: &Path, model: &SightModel, opt: &mut AdamW) -> Result<()> {
    let step = model.cfg.step;
    let pending = out.join(PENDING);
    let dest = out.join(OPTIMIZER);
    if pending.is_file() {
        match opt.load_with(&pending) {
            Ok(_) if opt.step == step => {
                // The kill fell after the model: finish the commit.
                std::fs::rename(&pending, &dest).with_context(|| {
                    format!("cannot move {} to {}", pending.display(), dest.display())
                })?;
                tracing::info!("completed the interrupted checkpoint of step {step}");
            }
            // Ahead of the model (the kill fell before it) or unreadable: an abandoned save.
            _ => {
                tracing::info!("discarding {} of an interrupted save", pending.display());
                std::fs::remove_file(&pending)
                    .with_context(|| format!("cannot remove {}", pending.display()))?;
            }
        }
    }
    let meta = opt
        .load_with(&dest)
        .context("resuming needs the optimiser state next to the checkpoint")?;
    if opt.step != step {
        bail!(
            "checkpoint {} is inconsistent: model.safetensors is at step {step} (epoch {}) but {} at step {}: \
             the files come from different saves. Train afresh without --resume, or restore both files from one save",
            out.display(),
            model.cfg.epoch,
            dest.display(),
            opt.step
        );
    }
    trim_log(
        &out.join(LOG),
        model.cfg.epoch,
        meta.get(ROW_KEY).map(String::as_str),
    )
}

/// Rewrites the log atomically with one row per epoch up to `epoch` (the last row of each
/// wins), taking the checkpoint's own `row` for `epoch` when the log lacks it.
fn trim_log(log: &Path, epoch: usize, row: Option<&str>) -> Result<()> {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let mut rows: BTreeMap<usize, String> = BTreeMap::new();
    for line in text.lines().skip(1) {
        if let Some(e) = line.split(',').next().and_then(|e| e.parse::<usize>().ok())
            && (1..=epoch).contains(&e)
        {
            rows.insert(e, line.to_string());
        }
    }
    if let Some(r) = row {
        rows.entry(epoch).or_insert_with(|| r.to_string());
    }
    let mut out = format!("{LOG_HEADER}\n");
    for r in rows.values() {
        out.push_str(r);
        out.push('\n');
    }
    crate::util::write_atomic(log, out.as_bytes())
        .with_context(|| format!("cannot write {}", log.display()))
}

/// Starts a fresh log (header only), atomically.
pub fn new_log(out: &Path) -> Result<()> {
    let log = out.join(LOG);
    crate::util::write_atomic(&log, format!("{LOG_HEADER}\n").as_bytes())
        .with_context(|| format!("cannot write {}", log.display()))
}
