//! rosbag2 recordings: reading MCAP and sqlite3 (.db3) bags with their metadata.yaml, writing
//! MCAP bags that ROS 2 tools, `rosbags` and Foxglove open, and the CDR encoding of messages.

pub mod cdr;
pub mod demo;
mod mcap_io;
pub mod mcap_read;
mod metadata;
pub mod qos;
pub mod recover;
pub mod replay;
mod sqlite;

pub use cdr::{decode, encode};
pub use mcap_io::BagWriter;
pub use metadata::Metadata;

use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One recorded message: topic, type, receive time and CDR bytes (with the encapsulation header).
#[derive(Clone, Debug)]
pub struct BagMessage {
    /// Topic name, e.g. "/camera/image_raw".
    pub topic: String,
    /// Type, "pkg/msg/Name".
    pub ty: String,
    /// Log time, nanoseconds since the Unix epoch.
    pub log_time: u64,
    /// Serialised message.
    pub data: Vec<u8>,
}

/// A topic of a bag and how many messages it holds.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TopicInfo {
    /// Topic name.
    pub name: String,
    /// Type, "pkg/msg/Name".
    pub ty: String,
    /// Messages on the topic.
    pub count: usize,
}

/// A bag read into memory, its messages in log-time order.
#[derive(Clone, Debug)]
pub struct Bag {
    /// The files read.
    pub files: Vec<PathBuf>,
    /// "mcap" or "sqlite3".
    pub storage: String,
    /// Topics with their message counts.
    pub topics: Vec<TopicInfo>,
    /// All messages, by log time.
    pub messages: Vec<BagMessage>,
    /// The QoS each topic's writers offered, as recorded (metadata.yaml, else the MCAP
    /// channels); topics without a readable record are absent.
    pub qos: BTreeMap<String, Vec<qos::RecordedQos>>,
}

fn storage_of(path: &Path) -> Result<&'static str> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("mcap") => Ok("mcap"),
        Some("db3") => Ok("sqlite3"),
        _ => bail!(
            "{}: not a bag file (expected .mcap or .db3)",
            path.display()
        ),
    }
}

/// Reads a bag: a rosbag2 directory (with metadata.yaml), or one .mcap or .db3 file.
pub fn read(path: &Path) -> Result<Bag> {
    let mut recorded_qos: BTreeMap<String, Vec<qos::RecordedQos>> = BTreeMap::new();
    // A QoS record that does not parse loses only the QoS (the messages are intact): warned.
    let mut take_qos = |topic: &str, v: &serde_yaml::Value, from: &Path| {
        if recorded_qos.contains_key(topic) {
            return;
        }
        match qos::parse(v) {
            Ok(p) if p.is_empty() => {}
            Ok(p) => {
                recorded_qos.insert(topic.to_string(), p);
            }
            Err(e) => tracing::warn!(
                "{}: the offered_qos_profiles of topic {topic} are not read ({e}); recorded as unknown",
                from.display()
            ),
        }
    };
    let (files, storage): (Vec<PathBuf>, String) = if path.is_dir() {
        let meta_path = path.join("metadata.yaml");
        if meta_path.exists() {
            let meta = Metadata::read(&meta_path)?;
            for t in &meta.topics_with_message_count {
                let m = &t.topic_metadata;
                take_qos(&m.name, &m.offered_qos_profiles, &meta_path);
            }
            (meta.files(path)?, meta.storage_identifier)
        } else {
            let mut files: Vec<PathBuf> = std::fs::read_dir(path)
                .with_context(|| format!("cannot list bag directory {}", path.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| storage_of(p).is_ok())
                .collect();
            files.sort();
            let Some(first) = files.first() else {
                bail!(
                    "{}: no metadata.yaml and no .mcap or .db3 file",
                    path.display()
                )
            };
            let s = storage_of(first)?.to_string();
            (files, s)
        }
    } else if path.exists() {
        (vec![path.to_path_buf()], storage_of(path)?.to_string())
    } else {
        bail!("bag {} does not exist", path.display());
    };
    let mut messages = Vec::new();
    for f in &files {
        if !f.exists() {
            bail!("bag file {} does not exist", f.display());
        }
        let mut m = match storage.as_str() {
            "mcap" => {
                let s = mcap_read::scan(f, false)?;
                for (topic, q) in &s.qos {
                    take_qos(topic, &serde_yaml::Value::String(q.clone()), f);
                }
                s.messages
            }
            "sqlite3" => sqlite::read(f)?,
            other => bail!(
                "{}: storage '{other}' is not supported (mcap or sqlite3)",
                path.display()
            ),
        };
        messages.append(&mut m);
    }
    messages.sort_by_key(|m| m.log_time);
    let mut topics: Vec<TopicInfo> = Vec::new();
    for m in &messages {
        match topics.iter_mut().find(|t| t.name == m.topic) {
            Some(t) => t.count += 1,
            None => topics.push(TopicInfo {
                name: m.topic.clone(),
                ty: m.ty.clone(),
                count: 1,
            }),
        }
    }
    Ok(Bag {
        files,
        storage,
        topics,
        messages,
        qos: recorded_qos,
    })
}

/// `path` made absolute with symlinks resolved, for a path whose tail may not exist yet: the
/// longest existing ancestor is canonicalised and the rest appended.
fn canonical_lenient(path: &Path) -> Result<PathBuf> {
    let abs =
        std::path::absolute(path).with_context(|| format!("cannot resolve {}", path.display()))?;
    let mut tail = Vec::new();
    let mut p = abs.as_path();
    loop {
        if let Ok(c) = p.canonicalize() {
            return Ok(tail.iter().rev().fold(c, |acc: PathBuf, t| acc.join(t)));
        }
        match (p.parent(), p.file_name()) {
            (Some(parent), Some(name)) => {
                tail.push(name.to_os_string());
                p = parent;
            }
            // ".." components that do not exist: resolve them lexically.
            _ => return Ok(abs),
        }
    }
}

/// Refuses an output bag directory that overlaps the input bag (the same directory, inside it,
/// or containing it; for a one-file input, the directory holding it or one above), after
/// resolving symlinks, so writing the output can never replace or orphan the recording.
pub fn check_output_apart(input: &Path, out: &Path) -> Result<()> {
    let inp = canonical_lenient(input)?;
    let o = canonical_lenient(out)?;
    let (clash, what) = if inp.is_dir() {
        (
            o.starts_with(&inp) || inp.starts_with(&o),
            "the input bag directory",
        )
    } else {
        let dir = inp.parent().map(Path::to_path_buf).unwrap_or_default();
        (
            o == inp || dir.starts_with(&o),
            "the directory of the input bag file",
        )
    };
    if clash {
        bail!(
            "output bag {} overlaps the input {} ({what}, resolved: {} and {}); choose an output directory outside it",
            out.display(),
            input.display(),
            o.display(),
            inp.display()
        );
    }
    Ok(())
}
