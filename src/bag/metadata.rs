//! rosbag2's metadata.yaml: read (the fields replay needs) and written for MCAP bags.

use super::qos::RecordedQos;
use anyhow::{Context, Result, anyhow, bail};
use serde::{Deserialize, Serialize};
use std::io::Read;
use std::path::{Component, Path, PathBuf};

/// A metadata.yaml larger than this is refused before parsing (a bag of a thousand topics and
/// files writes well under 1 MiB).
pub const MAX_METADATA_BYTES: u64 = 4 << 20;

/// Flow-collection nesting (`[`, `{`) and indentation deeper than this are refused before
/// parsing: rosbag2 writes 4 levels, and the YAML parser's time grows faster than linearly with
/// depth.
pub const MAX_METADATA_DEPTH: usize = 64;

/// The parts of `rosbag2_bagfile_information` that locate the files.
#[derive(Clone, Debug, Deserialize)]
pub struct Metadata {
    /// Format version.
    pub version: u32,
    /// "mcap" or "sqlite3".
    pub storage_identifier: String,
    /// Bag files, relative to the bag directory.
    pub relative_file_paths: Vec<String>,
    /// Messages per topic as recorded (what a recovery compares against).
    #[serde(default)]
    pub topics_with_message_count: Vec<TopicCountIn>,
}

/// One entry of `topics_with_message_count`.
#[derive(Clone, Debug, Deserialize)]
pub struct TopicCountIn {
    /// The topic.
    pub topic_metadata: TopicMetaIn,
    /// Messages recorded on it.
    pub message_count: usize,
}

/// The part of `topic_metadata` read back.
#[derive(Clone, Debug, Deserialize)]
pub struct TopicMetaIn {
    /// Topic name.
    pub name: String,
    /// The writers' offered QoS as recorded (a list in format 9, a YAML string before); parsed
    /// by [`super::qos::parse`].
    #[serde(default)]
    pub offered_qos_profiles: serde_yaml::Value,
}

#[derive(Deserialize)]
struct Top {
    rosbag2_bagfile_information: Metadata,
}

impl Metadata {
    /// Reads and checks a metadata.yaml: at most [`MAX_METADATA_BYTES`] and
    /// [`MAX_METADATA_DEPTH`] levels deep, checked before the YAML parser sees it.
    pub fn read(path: &Path) -> Result<Metadata> {
        let mut text = String::new();
        std::fs::File::open(path)
            .and_then(|f| f.take(MAX_METADATA_BYTES + 1).read_to_string(&mut text))
            .with_context(|| format!("cannot read {}", path.display()))?;
        if text.len() as u64 > MAX_METADATA_BYTES {
            bail!(
                "{}: larger than {} MiB, not a rosbag2 metadata file",
                path.display(),
                MAX_METADATA_BYTES >> 20
            );
        }
        check_depth(&text).map_err(|e| anyhow!("{}: {e}", path.display()))?;
        let top: Top = serde_yaml::from_str(&text)
            .map_err(|e| anyhow!("{}: not a rosbag2 metadata file: {e}", path.display()))?;
        Ok(top.rosbag2_bagfile_information)
    }

    /// The bag files, each inside `dir` (relative, no `..`, no symlink out of it) and listed
    /// once; errors name the metadata file and the entry.
    pub fn files(&self, dir: &Path) -> Result<Vec<PathBuf>> {
        let meta = dir.join("metadata.yaml");
        let root = dir
            .canonicalize()
            .with_context(|| format!("cannot resolve bag directory {}", dir.display()))?;
        let mut out: Vec<PathBuf> = Vec::new();
        let mut seen: Vec<PathBuf> = Vec::new();
        for f in &self.relative_file_paths {
            let rel = Path::new(f);
            if f.is_empty()
                || !rel
                    .components()
                    .all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
            {
                bail!(
                    "{}: relative_file_paths entry '{f}' is not a plain path inside the bag directory (absolute paths and '..' are refused)",
                    meta.display()
                );
            }
            let path = dir.join(rel);
            let real = path.canonicalize().with_context(|| {
                format!(
                    "bag file {} (listed in {}) does not exist",
                    path.display(),
                    meta.display()
                )
            })?;
            if !real.starts_with(&root) {
                bail!(
                    "{}: relative_file_paths entry '{f}' leads outside the bag directory (to {})",
                    meta.display(),
                    real.display()
                );
            }
            if seen.contains(&real) {
                bail!(
                    "{}: relative_file_paths lists {} twice (its messages would be read twice)",
                    meta.display(),
                    real.display()
                );
            }
            seen.push(real);
            out.push(path);
        }
        if out.is_empty() {
            bail!("{}: lists no bag files", meta.display());
        }
        Ok(out)
    }
}

/// Refuses flow nesting or indentation deeper than [`MAX_METADATA_DEPTH`], in one pass over the
/// text (brackets inside quoted scalars do not count).
fn check_depth(text: &str) -> Result<(), String> {
    let (mut depth, mut quote) = (0usize, None::<char>);
    for (n, line) in text.lines().enumerate() {
        let indent = line.len() - line.trim_start_matches([' ', '-']).len();
        if indent > 2 * MAX_METADATA_DEPTH {
            return Err(format!(
                "line {} is indented {indent} columns, deeper than {MAX_METADATA_DEPTH} levels",
                n + 1
            ));
        }
        for c in line.chars() {
            match (quote, c) {
                (Some(q), c) if c == q => quote = None,
                (Some(_), _) => {}
                (None, '\'' | '"') => quote = Some(c),
                (None, '#') => break,
                (None, '[' | '{') => {
                    depth += 1;
                    if depth > MAX_METADATA_DEPTH {
                        return Err(format!(
                            "nested more than {MAX_METADATA_DEPTH} levels deep (line {})",
                            n + 1
                        ));
                    }
                }
                (None, ']' | '}') => depth = depth.saturating_sub(1),
                _ => {}
            }
        }
    }
    Ok(())
}

impl Metadata {
    /// Recorded message counts per topic, from `topics_with_message_count`.
    pub fn counts(&self) -> Vec<(String, usize)> {
        self.topics_with_message_count
            .iter()
            .map(|t| (t.topic_metadata.name.clone(), t.message_count))
            .collect()
    }
}

#[derive(Serialize)]
struct Nanos {
    nanoseconds: u64,
}

#[derive(Serialize)]
struct Since {
    nanoseconds_since_epoch: u64,
}

#[derive(Serialize)]
struct TopicMeta<'a> {
    name: &'a str,
    r#type: &'a str,
    serialization_format: &'static str,
    offered_qos_profiles: &'a [RecordedQos],
    type_description_hash: &'static str,
}

#[derive(Serialize)]
struct TopicCount<'a> {
    topic_metadata: TopicMeta<'a>,
    message_count: usize,
}

#[derive(Serialize)]
struct FileInfo<'a> {
    path: &'a str,
    starting_time: Since,
    duration: Nanos,
    message_count: usize,
}

#[derive(Serialize)]
struct Info<'a> {
    version: u32,
    storage_identifier: &'static str,
    duration: Nanos,
    starting_time: Since,
    message_count: usize,
    topics_with_message_count: Vec<TopicCount<'a>>,
    compression_format: &'static str,
    compression_mode: &'static str,
    relative_file_paths: Vec<&'a str>,
    files: Vec<FileInfo<'a>>,
    custom_data: std::collections::BTreeMap<String, String>,
    ros_distro: &'static str,
}

#[derive(Serialize)]
struct OutTop<'a> {
    rosbag2_bagfile_information: Info<'a>,
}

/// A topic as metadata.yaml lists it: name, type, message count and the QoS its writer offered.
pub struct TopicOut {
    /// Topic name.
    pub name: String,
    /// Type, "pkg/msg/Name".
    pub ty: String,
    /// Messages on it.
    pub count: usize,
    /// The offered QoS profiles (empty: not known).
    pub qos: Vec<RecordedQos>,
}

/// The metadata format version written: Jazzy's (rosbag2_storage's `BagMetadata::version`),
/// the first with `offered_qos_profiles` as a list of profiles with the policies by name.
pub const VERSION: u32 = 9;

/// The metadata.yaml text (format version 9) of a one-file MCAP bag, and (second) the same
/// `BagMetadata` without the `rosbag2_bagfile_information` key, which rosbag2's MCAP plugin also
/// stores in the file as the `serialized_metadata` of its `rosbag2` metadata record.
pub fn mcap_metadata(
    file: &str,
    topics: &[TopicOut],
    start: u64,
    end: u64,
) -> Result<(String, String)> {
    let count = topics.iter().map(|t| t.count).sum();
    let duration = end.saturating_sub(start);
    let info = Info {
        version: VERSION,
        storage_identifier: "mcap",
        duration: Nanos {
            nanoseconds: duration,
        },
        starting_time: Since {
            nanoseconds_since_epoch: start,
        },
        message_count: count,
        topics_with_message_count: topics
            .iter()
            .map(|t| TopicCount {
                topic_metadata: TopicMeta {
                    name: &t.name,
                    r#type: &t.ty,
                    serialization_format: "cdr",
                    offered_qos_profiles: &t.qos,
                    type_description_hash: "",
                },
                message_count: t.count,
            })
            .collect(),
        compression_format: "",
        compression_mode: "",
        relative_file_paths: vec![file],
        files: vec![FileInfo {
            path: file,
            starting_time: Since {
                nanoseconds_since_epoch: start,
            },
            duration: Nanos {
                nanoseconds: duration,
            },
            message_count: count,
        }],
        custom_data: Default::default(),
        ros_distro: "jazzy",
    };
    let inner = serde_yaml::to_string(&info)?;
    Ok((
        serde_yaml::to_string(&OutTop {
            rosbag2_bagfile_information: info,
        })?,
        inner,
    ))
}
