//! Reading MCAP files record by record, so a damaged one either fails naming the byte offset of
//! the bad record (the normal read) or gives up only what is damaged (recovery, as
//! `ros2 bag reindex` rebuilds a bag from what is intact).
//!
//! Every chunk's CRC is checked (mcap's stream reader skips that by default), and a chunk that
//! declares 0 uncompressed bytes while holding data is corrupt, not empty.

use super::BagMessage;
use anyhow::{Context, Result, anyhow, bail};
use mcap::records::Record;
use std::collections::BTreeMap;
use std::path::Path;

/// A chunk that claims to decompress to more than this is refused as corrupt (sight's own chunks
/// are a few MiB; the limit keeps a forged size from reserving memory).
pub const MAX_CHUNK_BYTES: u64 = 1 << 30;

/// One damaged byte range of a file and what was wrong there.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Damage {
    /// First byte of the range.
    pub start: u64,
    /// One past its last byte.
    pub end: u64,
    /// What is wrong, e.g. "chunk: bad CRC".
    pub what: String,
}

/// What reading one MCAP file gave.
#[derive(Default)]
pub struct Scan {
    /// Intact messages, in file order.
    pub messages: Vec<BagMessage>,
    /// Schemas by type name: (encoding, definition), to write a copy with the original types.
    pub schemas: BTreeMap<String, (String, Vec<u8>)>,
    /// Damaged ranges (recovery only; the normal read fails at the first).
    pub damage: Vec<Damage>,
    /// Messages known lost per topic, from the message indexes of damaged chunks (a truncated
    /// file loses its indexes too, so this can be an undercount; compare with metadata.yaml).
    pub lost: BTreeMap<String, usize>,
    /// Each channel's `offered_qos_profiles` metadata (rosbag2's YAML text), by topic.
    pub qos: BTreeMap<String, String>,
}

/// Reads every message of an .mcap file; any damage is an error naming the file and offset.
pub fn read(path: &Path) -> Result<Vec<BagMessage>> {
    Ok(scan(path, false)?.messages)
}

struct Channel {
    topic: String,
    ty: String,
}

/// Reads `path` record by record. With `recover` false the first damaged record is an error;
/// with it set, damaged records are skipped and listed in [`Scan::damage`].
pub fn scan(path: &Path, recover: bool) -> Result<Scan> {
    let bytes =
        std::fs::read(path).with_context(|| format!("cannot read bag file {}", path.display()))?;
    let name = path.display().to_string();
    if !bytes.starts_with(mcap::MAGIC) {
        bail!("{name}: not an MCAP file (no MCAP magic at the start)");
    }
    let len = bytes.len() as u64;
    let mut out = Scan::default();
    let mut schemas: BTreeMap<u16, (String, String, Vec<u8>)> = BTreeMap::new();
    let mut channels: BTreeMap<u16, Channel> = BTreeMap::new();
    // Message indexes follow their chunk: ones after a damaged chunk count what it lost.
    let mut after_bad_chunk = false;
    let mut pos = mcap::MAGIC.len() as u64;
    let mut ended = false;
    // A damaged record: an error, or (recovering) a listed range.
    let damaged = |out: &mut Scan, start: u64, end: u64, what: String| -> Result<()> {
        if !recover {
            bail!(
                "{name}: damaged MCAP file: {what} (bytes {start}..{end}); `sight bag recover` copies what is intact"
            );
        }
        out.damage.push(Damage { start, end, what });
        Ok(())
    };
    while pos < len {
        if len - pos < 9 {
            damaged(
                &mut out,
                pos,
                len,
                format!("the file ends inside a record header at offset {pos} (truncated)"),
            )?;
            break;
        }
        let op = bytes[pos as usize];
        let rec_len = u64::from_le_bytes(
            bytes[pos as usize + 1..pos as usize + 9]
                .try_into()
                .expect("8 bytes"),
        );
        let body_start = pos + 9;
        if rec_len > len - body_start {
            // Truncated, or a corrupt length: recovery looks for the next intact chunk.
            let next = if recover {
                resync(&bytes, pos + 1)
            } else {
                None
            };
            damaged(
                &mut out,
                pos,
                next.unwrap_or(len),
                format!(
                    "record at offset {pos} (opcode 0x{op:02x}) claims {rec_len} bytes, past the end of the file (truncated, or a corrupt length)"
                ),
            )?;
            match next {
                Some(n) => {
                    pos = n;
                    continue;
                }
                None => break,
            }
        }
        let end = body_start + rec_len;
        let body = &bytes[body_start as usize..end as usize];
        let record = match mcap::read::parse_record(op, body) {
            Ok(r) => r,
            Err(e) => {
                damaged(
                    &mut out,
                    pos,
                    end,
                    format!("record at offset {pos} (opcode 0x{op:02x}) is malformed: {e}"),
                )?;
                pos = end;
                continue;
            }
        };
        match record {
            Record::Chunk { header, data } => {
                after_bad_chunk = false;
                match chunk_records(&header, &data) {
                    Ok(records) => {
                        for r in records {
                            if let Err(e) = take(r, &mut schemas, &mut channels, &mut out) {
                                damaged(&mut out, pos, end, format!("chunk at offset {pos}: {e}"))?;
                            }
                        }
                    }
                    Err(e) => {
                        after_bad_chunk = true;
                        damaged(
                            &mut out,
                            pos,
                            end,
                            format!("chunk at offset {pos} is corrupt: {e}"),
                        )?;
                    }
                }
            }
            Record::MessageIndex(mi) => {
                if after_bad_chunk {
                    let topic = channels
                        .get(&mi.channel_id)
                        .map_or_else(|| format!("channel {}", mi.channel_id), |c| c.topic.clone());
                    *out.lost.entry(topic).or_default() += mi.records.len();
                }
            }
            Record::DataEnd(_) | Record::Footer(_) => {
                // The summary section after the data end only indexes what was read.
                ended = true;
                break;
            }
            other => {
                after_bad_chunk = false;
                if let Err(e) = take(other, &mut schemas, &mut channels, &mut out) {
                    damaged(&mut out, pos, end, format!("record at offset {pos}: {e}"))?;
                }
            }
        }
        pos = end;
    }
    if !ended && out.damage.last().is_none_or(|d| d.end != len) {
        damaged(
            &mut out,
            len,
            len,
            format!("the file ends at byte {len} without its data-end record (truncated)"),
        )?;
    }
    // After the data: the summary, a footer record (opcode 0x02, 20-byte body) and the magic.
    // A file cut there lost only its index, but is still a truncated copy.
    let footer = len.checked_sub(mcap::MAGIC.len() as u64 + 29);
    let whole = bytes.ends_with(mcap::MAGIC)
        && footer.is_some_and(|f| f >= pos && bytes[f as usize] == 0x02);
    if ended && !whole {
        damaged(
            &mut out,
            pos,
            len,
            "the file ends without its footer and end magic (truncated after the data; every message is intact)".to_string(),
        )?;
    }
    for (_, (ty, enc, data)) in schemas {
        out.schemas.entry(ty).or_insert((enc, data));
    }
    Ok(out)
}

/// The most candidate positions [`resync`] tries, so hostile data cannot make it quadratic.
const MAX_RESYNC_TRIES: usize = 10_000;

/// The offset of the next intact chunk record at or after `from`: a chunk opcode whose length
/// fits the file and whose records decompress, parse and pass the CRC.
fn resync(bytes: &[u8], from: u64) -> Option<u64> {
    let mut tries = 0;
    for p in from as usize..bytes.len().saturating_sub(9) {
        if bytes[p] != 0x06 {
            continue;
        }
        let l = u64::from_le_bytes(bytes[p + 1..p + 9].try_into().expect("8 bytes"));
        if l > (bytes.len() - p - 9) as u64 {
            continue;
        }
        tries += 1;
        if tries > MAX_RESYNC_TRIES {
            return None;
        }
        let body = &bytes[p + 9..p + 9 + l as usize];
        if let Ok(Record::Chunk { header, data }) = mcap::read::parse_record(0x06, body)
            && chunk_records(&header, &data).is_ok_and(|r| !r.is_empty())
        {
            return Some(p as u64);
        }
    }
    None
}

/// The records of a chunk, decompressed, its CRC checked; any problem is an error.
fn chunk_records<'a>(
    header: &mcap::records::ChunkHeader,
    data: &'a [u8],
) -> Result<Vec<Record<'a>>> {
    if header.uncompressed_size == 0 && !data.is_empty() {
        bail!(
            "it declares 0 uncompressed bytes but holds {} compressed bytes",
            data.len()
        );
    }
    if header.uncompressed_size > MAX_CHUNK_BYTES {
        bail!(
            "it declares {} uncompressed bytes, more than sight reads ({MAX_CHUNK_BYTES})",
            header.uncompressed_size
        );
    }
    let reader = mcap::read::ChunkReader::new(header.clone(), data).map_err(|e| anyhow!("{e}"))?;
    let mut out = Vec::new();
    for r in reader {
        out.push(r.map_err(|e| anyhow!("{e}"))?);
    }
    Ok(out)
}

/// Takes in a schema, channel or message record.
fn take(
    r: Record<'_>,
    schemas: &mut BTreeMap<u16, (String, String, Vec<u8>)>,
    channels: &mut BTreeMap<u16, Channel>,
    out: &mut Scan,
) -> Result<()> {
    match r {
        Record::Schema { header, data } => {
            schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
        }
        Record::Channel(c) => {
            let ty = match c.schema_id {
                0 => String::new(),
                id => schemas.get(&id).map(|s| s.0.clone()).ok_or_else(|| {
                    anyhow!("channel {} ({}) names unknown schema {id}", c.id, c.topic)
                })?,
            };
            if c.message_encoding != "cdr" {
                bail!(
                    "topic {} is encoded as '{}', not cdr",
                    c.topic,
                    c.message_encoding
                );
            }
            if let Some(q) = c.metadata.get("offered_qos_profiles") {
                out.qos.insert(c.topic.clone(), q.clone());
            }
            channels.insert(c.id, Channel { topic: c.topic, ty });
        }
        Record::Message { header, data } => {
            let c = channels
                .get(&header.channel_id)
                .ok_or_else(|| anyhow!("a message on unknown channel {}", header.channel_id))?;
            out.messages.push(BagMessage {
                topic: c.topic.clone(),
                ty: c.ty.clone(),
                log_time: header.log_time,
                data: data.into_owned(),
            });
        }
        _ => {}
    }
    Ok(())
}
