//! MCAP storage: reading every message, and writing bags with `ros2msg` schemas and a
//! rosbag2 metadata.yaml.

use super::BagMessage;
use crate::ros::types::RosMessage;
use anyhow::{Context, Result, anyhow, bail};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Reads every message of an .mcap file.
pub fn read(path: &Path) -> Result<Vec<BagMessage>> {
    let bytes =
        std::fs::read(path).with_context(|| format!("cannot read bag file {}", path.display()))?;
    let stream = mcap::MessageStream::new(&bytes)
        .map_err(|e| anyhow!("{}: not an MCAP file: {e}", path.display()))?;
    let mut out = Vec::new();
    for m in stream {
        let m = m.map_err(|e| anyhow!("{}: corrupt MCAP data: {e}", path.display()))?;
        if m.channel.message_encoding != "cdr" {
            bail!(
                "{}: topic {} is encoded as '{}', not cdr",
                path.display(),
                m.channel.topic,
                m.channel.message_encoding
            );
        }
        let ty = m
            .channel
            .schema
            .as_ref()
            .map(|s| s.name.clone())
            .unwrap_or_default();
        out.push(BagMessage {
            topic: m.channel.topic.clone(),
            ty,
            log_time: m.log_time,
            data: m.data.into_owned(),
        });
    }
    Ok(out)
}

/// Writes a rosbag2 MCAP bag: `DIR/<name>_0.mcap` and `DIR/metadata.yaml`. The .mcap is written
/// under a temporary name and renamed by [`BagWriter::finish`], so an interrupted run never leaves
/// a truncated bag under the real name.
pub struct BagWriter {
    dir: PathBuf,
    file: String,
    tmp: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    channels: BTreeMap<String, (u16, String, usize)>,
    seq: u32,
    bounds: Option<(u64, u64)>,
}

impl BagWriter {
    /// Starts a bag in directory `dir` (created; files of the same names are replaced).
    pub fn create(dir: &Path) -> Result<BagWriter> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create bag directory {}", dir.display()))?;
        let name = dir
            .file_name()
            .and_then(|n| n.to_str())
            .filter(|n| !n.is_empty())
            .unwrap_or("bag");
        let file = format!("{name}_0.mcap");
        let tmp = dir.join(format!(".{file}.partial-{}", std::process::id()));
        let f = File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        let writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("sight ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .create(BufWriter::new(f))
            .map_err(|e| anyhow!("cannot start MCAP {}: {e}", tmp.display()))?;
        Ok(BagWriter {
            dir: dir.to_path_buf(),
            file,
            tmp,
            writer,
            channels: BTreeMap::new(),
            seq: 0,
            bounds: None,
        })
    }

    fn channel(&mut self, topic: &str, ty: &str) -> Result<u16> {
        if let Some((id, t, _)) = self.channels.get(topic) {
            if t != ty {
                bail!("topic {topic} already carries {t}, not {ty}");
            }
            return Ok(*id);
        }
        let schema = crate::ros::defs::schema_text(ty).map_err(|e| anyhow!(e))?;
        let sid = self
            .writer
            .add_schema(ty, "ros2msg", schema.as_bytes())
            .map_err(|e| anyhow!("MCAP schema {ty}: {e}"))?;
        let meta = BTreeMap::from([("offered_qos_profiles".to_string(), String::new())]);
        let id = self
            .writer
            .add_channel(sid, topic, "cdr", &meta)
            .map_err(|e| anyhow!("MCAP channel {topic}: {e}"))?;
        self.channels
            .insert(topic.to_string(), (id, ty.to_string(), 0));
        Ok(id)
    }

    /// Appends CDR bytes of type `ty` ("pkg/msg/Name") on `topic` at `log_time` (ns since epoch).
    pub fn write_raw(&mut self, topic: &str, ty: &str, log_time: u64, data: &[u8]) -> Result<()> {
        let id = self.channel(topic, ty)?;
        self.seq += 1;
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: self.seq,
            log_time,
            publish_time: log_time,
        };
        self.writer
            .write_to_known_channel(&header, data)
            .map_err(|e| anyhow!("MCAP write on {topic}: {e}"))?;
        if let Some(c) = self.channels.get_mut(topic) {
            c.2 += 1;
        }
        self.bounds = Some(self.bounds.map_or((log_time, log_time), |(a, b)| {
            (a.min(log_time), b.max(log_time))
        }));
        Ok(())
    }

    /// Appends a message on `topic` at `log_time` (ns since epoch).
    pub fn write<T: RosMessage + Serialize>(
        &mut self,
        topic: &str,
        log_time: u64,
        msg: &T,
    ) -> Result<()> {
        let data = super::encode(msg)?;
        self.write_raw(topic, T::NAME, log_time, &data)
    }

    /// Finishes the MCAP, moves it to its name and writes metadata.yaml; returns the .mcap path.
    pub fn finish(mut self) -> Result<PathBuf> {
        self.writer
            .finish()
            .map_err(|e| anyhow!("cannot finish MCAP {}: {e}", self.tmp.display()))?;
        drop(self.writer);
        let dest = self.dir.join(&self.file);
        std::fs::rename(&self.tmp, &dest)
            .with_context(|| format!("cannot move {} to {}", self.tmp.display(), dest.display()))?;
        let topics: Vec<(String, String, usize)> = self
            .channels
            .iter()
            .map(|(t, (_, ty, n))| (t.clone(), ty.clone(), *n))
            .collect();
        let (start, end) = self.bounds.unwrap_or((0, 0));
        let meta = super::metadata::mcap_metadata(&self.file, &topics, start, end)?;
        crate::util::write_atomic(&self.dir.join("metadata.yaml"), meta.as_bytes())?;
        Ok(dest)
    }
}
