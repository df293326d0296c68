//! rosbag2's metadata.yaml: read (the fields replay needs) and written for MCAP bags.

use anyhow::{Context, Result, anyhow};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The parts of `rosbag2_bagfile_information` that locate the files.
#[derive(Clone, Debug, Deserialize)]
pub struct Metadata {
    /// Format version.
    pub version: u32,
    /// "mcap" or "sqlite3".
    pub storage_identifier: String,
    /// Bag files, relative to the bag directory.
    pub relative_file_paths: Vec<String>,
}

#[derive(Deserialize)]
struct Top {
    rosbag2_bagfile_information: Metadata,
}

impl Metadata {
    /// Reads and checks a metadata.yaml.
    pub fn read(path: &Path) -> Result<Metadata> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let top: Top = serde_yaml::from_str(&text)
            .map_err(|e| anyhow!("{}: not a rosbag2 metadata file: {e}", path.display()))?;
        Ok(top.rosbag2_bagfile_information)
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
    offered_qos_profiles: &'static str,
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

/// The metadata.yaml text (format version 8) of a one-file MCAP bag.
pub fn mcap_metadata(
    file: &str,
    topics: &[(String, String, usize)],
    start: u64,
    end: u64,
) -> Result<String> {
    let count = topics.iter().map(|t| t.2).sum();
    let duration = end.saturating_sub(start);
    let info = Info {
        version: 8,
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
            .map(|(name, ty, n)| TopicCount {
                topic_metadata: TopicMeta {
                    name,
                    r#type: ty,
                    serialization_format: "cdr",
                    offered_qos_profiles: "",
                    type_description_hash: "",
                },
                message_count: *n,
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
    Ok(serde_yaml::to_string(&OutTop {
        rosbag2_bagfile_information: info,
    })?)
}
