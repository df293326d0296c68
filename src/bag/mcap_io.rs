//! MCAP storage: writing bags with `ros2msg` schemas and a rosbag2 metadata.yaml (reading is
//! `mcap_read`).

use super::metadata::TopicOut;
use super::qos::RecordedQos;
use crate::ros::types::RosMessage;
use anyhow::{Context, Result, anyhow, bail};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Writes a rosbag2 MCAP bag: `DIR/<name>_0.mcap` and `DIR/metadata.yaml`. The .mcap is written
/// under a temporary name and renamed by [`BagWriter::finish`], so an interrupted run never leaves
/// a truncated bag under the real name; on any error (a full disk included) the temporary file is
/// removed, and errors name the file.
pub struct BagWriter {
    dir: PathBuf,
    file: String,
    tmp: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channels: BTreeMap<String, (u16, String, usize)>,
    /// Schema texts given by the caller (a recovered bag keeps its own), by type.
    schemas: BTreeMap<String, (String, Vec<u8>)>,
    /// The QoS each topic's writer offered, by topic (none given: not known, recorded empty).
    qos: BTreeMap<String, Vec<RecordedQos>>,
    seq: u32,
    bounds: Option<(u64, u64)>,
}

impl Drop for BagWriter {
    fn drop(&mut self) {
        // Not finished: an error path. Close the file first (its footer write may fail on a full
        // disk; that is moot), then remove it so no partial file keeps the disk full.
        if let Some(w) = self.writer.take() {
            drop(w);
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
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
            .create(BufWriter::new(f));
        let writer = match writer {
            Ok(w) => w,
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                return Err(chain(
                    e,
                    format!("cannot start MCAP file {}", tmp.display()),
                ));
            }
        };
        Ok(BagWriter {
            dir: dir.to_path_buf(),
            file,
            tmp,
            writer: Some(writer),
            channels: BTreeMap::new(),
            schemas: BTreeMap::new(),
            qos: BTreeMap::new(),
            seq: 0,
            bounds: None,
        })
    }

    /// Uses `data` (encoding `encoding`) as the schema of type `ty` instead of sight's own
    /// message definitions, e.g. to copy a recording's types sight does not know.
    pub fn set_schema(&mut self, ty: &str, encoding: &str, data: &[u8]) {
        self.schemas
            .insert(ty.to_string(), (encoding.to_string(), data.to_vec()));
    }

    /// Records `profiles` as the QoS offered on `topic` (in its MCAP channel and metadata.yaml),
    /// so `ros2 bag play` offers it again; before the topic's first message.
    pub fn set_qos(&mut self, topic: &str, profiles: Vec<RecordedQos>) -> Result<()> {
        if self.channels.contains_key(topic) {
            bail!("the QoS of topic {topic} is set after its first message was written");
        }
        self.qos.insert(topic.to_string(), profiles);
        Ok(())
    }

    /// The file for error messages: its final name and the temporary it is written as.
    fn label(&self) -> String {
        format!(
            "{} (being written as {})",
            self.dir.join(&self.file).display(),
            self.tmp.file_name().unwrap_or_default().to_string_lossy()
        )
    }

    fn io(&mut self) -> &mut mcap::Writer<BufWriter<File>> {
        self.writer
            .as_mut()
            .expect("the writer lives until finish consumes self")
    }

    fn channel(&mut self, topic: &str, ty: &str) -> Result<u16> {
        if let Some((id, t, _)) = self.channels.get(topic) {
            if t != ty {
                bail!("topic {topic} already carries {t}, not {ty}");
            }
            return Ok(*id);
        }
        let (encoding, schema) = match self.schemas.get(ty) {
            Some((e, d)) => (e.clone(), d.clone()),
            None => (
                "ros2msg".to_string(),
                crate::ros::defs::schema_text(ty)
                    .map_err(|e| anyhow!(e))?
                    .into_bytes(),
            ),
        };
        let tmp = self.label();
        let sid = self
            .io()
            .add_schema(ty, &encoding, &schema)
            .map_err(|e| chain(e, format!("cannot write {tmp} (schema {ty})")))?;
        // As rosbag2's MCAP plugin: the offer as YAML text in the v9 layout, and the type hash
        // (empty: sight does not compute RIHS01 hashes).
        let qos = super::qos::to_yaml(self.qos.get(topic).map_or(&[][..], Vec::as_slice));
        let meta = BTreeMap::from([
            ("offered_qos_profiles".to_string(), qos),
            ("topic_type_hash".to_string(), String::new()),
        ]);
        let id = self
            .io()
            .add_channel(sid, topic, "cdr", &meta)
            .map_err(|e| chain(e, format!("cannot write {tmp} (channel {topic})")))?;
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
        let tmp = self.label();
        self.io()
            .write_to_known_channel(&header, data)
            .map_err(|e| chain(e, format!("cannot write {tmp} (a message on {topic})")))?;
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

    /// Finishes the MCAP, writes metadata.yaml, then moves the MCAP to its name; returns the
    /// .mcap path. On failure nothing partial stays behind and the error names the file.
    pub fn finish(mut self) -> Result<PathBuf> {
        let tmp = self.tmp.clone();
        let fail = |e: anyhow::Error| {
            let _ = std::fs::remove_file(&tmp);
            e
        };
        let topics: Vec<TopicOut> = self
            .channels
            .iter()
            .map(|(t, (_, ty, n))| TopicOut {
                name: t.clone(),
                ty: ty.clone(),
                count: *n,
                qos: self.qos.get(t).cloned().unwrap_or_default(),
            })
            .collect();
        let (start, end) = self.bounds.unwrap_or((0, 0));
        let (meta, inner) =
            super::metadata::mcap_metadata(&self.file, &topics, start, end).map_err(fail)?;
        // As rosbag2's MCAP plugin (update_metadata): the bag's metadata inside the file too, so
        // the .mcap alone still says its format version and the offered QoS.
        let label = self.label();
        let mut w = self.writer.take().expect("finish runs once");
        let record = mcap::records::Metadata {
            name: "rosbag2".to_string(),
            metadata: BTreeMap::from([("serialized_metadata".to_string(), inner)]),
        };
        let done = w.write_metadata(&record).and_then(|_| w.finish());
        drop(w);
        done.map_err(|e| fail(chain(e, format!("cannot finish MCAP file {label}"))))?;
        let meta_path = self.dir.join("metadata.yaml");
        crate::util::write_atomic(&meta_path, meta.as_bytes())
            .map_err(|e| fail(anyhow!("cannot write {}: {e}", meta_path.display())))?;
        let dest = self.dir.join(&self.file);
        if let Err(e) = std::fs::rename(&tmp, &dest) {
            let _ = std::fs::remove_file(&meta_path);
            return Err(fail(anyhow!(
                "cannot move {} to {}: {e}",
                tmp.display(),
                dest.display()
            )));
        }
        Ok(dest)
    }
}

/// An MCAP error with its cause (mcap says only "I/O error"; the cause says "No space left on
/// device") under `context`, which names the file.
fn chain(e: mcap::McapError, context: String) -> anyhow::Error {
    anyhow::Error::new(e).context(context)
}
