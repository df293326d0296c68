//! `sight bag recover IN OUT`: copies every intact message of a damaged or truncated MCAP bag
//! into a new bag and reports what was lost (the role of `ros2 bag reindex`, which rebuilds a
//! bag's metadata from its files).

use super::mcap_read::{Damage, scan};
use super::{BagWriter, Metadata};
use anyhow::{Result, bail};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What a recovery read, kept and lost.
pub struct Recovery {
    /// The .mcap files read.
    pub files: Vec<PathBuf>,
    /// Damaged byte ranges per file.
    pub damage: Vec<(PathBuf, Damage)>,
    /// Per topic: messages recovered, and messages lost when known (from metadata.yaml's counts,
    /// else from the message indexes of damaged chunks).
    pub topics: Vec<(String, usize, Option<usize>)>,
    /// The written .mcap.
    pub written: PathBuf,
}

/// The .mcap files of `input` (a bag directory or one file); metadata.yaml's list when it reads,
/// else every .mcap in the directory (a damaged metadata.yaml must not stop a recovery).
fn inputs(input: &Path) -> Result<(Vec<PathBuf>, Option<Metadata>)> {
    if !input.is_dir() {
        if !input.is_file() {
            bail!("bag {} does not exist", input.display());
        }
        return Ok((vec![input.to_path_buf()], None));
    }
    let meta =
        Metadata::read(&input.join("metadata.yaml")).and_then(|m| m.files(input).map(|f| (f, m)));
    match meta {
        Ok((files, m)) if m.storage_identifier == "mcap" => Ok((files, Some(m))),
        Ok((_, m)) => bail!(
            "{}: storage '{}'; recovery reads MCAP bags",
            input.display(),
            m.storage_identifier
        ),
        Err(e) => {
            tracing::warn!("{e:#}; recovering every .mcap file in {}", input.display());
            let mut files: Vec<PathBuf> = std::fs::read_dir(input)?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
                .collect();
            files.sort();
            if files.is_empty() {
                bail!("{}: no .mcap file to recover", input.display());
            }
            Ok((files, None))
        }
    }
}

/// Reads every intact message of `input` into the MCAP bag directory `out`.
pub fn recover(input: &Path, out: &Path) -> Result<Recovery> {
    super::check_output_apart(input, out)?;
    let (files, meta) = inputs(input)?;
    let mut messages = Vec::new();
    let mut schemas = BTreeMap::new();
    let mut damage = Vec::new();
    let mut index_lost: BTreeMap<String, usize> = BTreeMap::new();
    let mut offers = BTreeMap::new();
    for f in &files {
        let s = scan(f, true)?;
        // The copy keeps each topic's recorded QoS offer (one that does not parse is left out).
        for (t, q) in s.qos {
            if let Ok(p) = super::qos::parse(&serde_yaml::Value::String(q)) {
                offers.entry(t).or_insert(p);
            }
        }
        messages.extend(s.messages);
        for (ty, v) in s.schemas {
            schemas.entry(ty).or_insert(v);
        }
        damage.extend(s.damage.into_iter().map(|d| (f.clone(), d)));
        for (t, n) in s.lost {
            *index_lost.entry(t).or_default() += n;
        }
    }
    messages.sort_by_key(|m| m.log_time);
    let mut w = BagWriter::create(out)?;
    for (ty, (enc, data)) in &schemas {
        w.set_schema(ty, enc, data);
    }
    for (t, p) in offers {
        w.set_qos(&t, p)?;
    }
    let mut kept: BTreeMap<String, usize> = BTreeMap::new();
    for m in &messages {
        w.write_raw(&m.topic, &m.ty, m.log_time, &m.data)?;
        *kept.entry(m.topic.clone()).or_default() += 1;
    }
    let written = w.finish()?;
    let recorded: BTreeMap<String, usize> = meta
        .map(|m| m.counts().into_iter().collect())
        .unwrap_or_default();
    let mut names: Vec<String> = kept
        .keys()
        .chain(recorded.keys())
        .chain(index_lost.keys())
        .cloned()
        .collect();
    names.sort();
    names.dedup();
    let topics = names
        .into_iter()
        .map(|t| {
            let k = kept.get(&t).copied().unwrap_or(0);
            let lost = match recorded.get(&t) {
                Some(&r) => Some(r.saturating_sub(k)),
                None => {
                    index_lost
                        .get(&t)
                        .copied()
                        .or(if damage.is_empty() { Some(0) } else { None })
                }
            };
            (t, k, lost)
        })
        .collect();
    Ok(Recovery {
        files,
        damage,
        topics,
        written,
    })
}

/// Prints a recovery's report: damaged ranges, then per topic recovered and lost.
pub fn print_report(r: &Recovery) {
    let kept: usize = r.topics.iter().map(|t| t.1).sum();
    println!(
        "recovered {kept} messages from {} file(s) into {}",
        r.files.len(),
        r.written.display()
    );
    if r.damage.is_empty() {
        println!("no damage found");
    }
    for (f, d) in &r.damage {
        println!(
            "  lost bytes {}..{} of {}: {}",
            d.start,
            d.end,
            f.display(),
            d.what
        );
    }
    println!("  {:<32} {:>9} {:>6}", "topic", "recovered", "lost");
    for (t, k, l) in &r.topics {
        let l = l.map_or("?".to_string(), |n| n.to_string());
        println!("  {t:<32} {k:>9} {l:>6}");
    }
}
