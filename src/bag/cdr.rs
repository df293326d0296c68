//! CDR (de)serialisation of ROS 2 messages as rosbag2 stores them: a 4-byte encapsulation header
//! (CDR little- or big-endian) and the body.

use anyhow::{Result, anyhow, bail};
use byteorder::{BigEndian, LittleEndian};
use serde::Serialize;
use serde::de::DeserializeOwned;

/// Serialises `msg` as little-endian CDR with its encapsulation header.
pub fn encode<T: Serialize>(msg: &T) -> Result<Vec<u8>> {
    let mut out = vec![0x00, 0x01, 0x00, 0x00];
    out.extend(
        cdr_encoding::to_vec::<T, LittleEndian>(msg)
            .map_err(|e| anyhow!("cannot serialise: {e}"))?,
    );
    Ok(out)
}

/// Deserialises CDR bytes with their encapsulation header; `what` names the message in errors.
pub fn decode<T: DeserializeOwned>(bytes: &[u8], what: &str) -> Result<T> {
    if bytes.len() < 4 {
        bail!("{what}: {} bytes, shorter than the CDR header", bytes.len());
    }
    let body = &bytes[4..];
    let r = match (bytes[0], bytes[1]) {
        (0x00, 0x01) => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        (0x00, 0x00) => cdr_encoding::from_bytes::<T, BigEndian>(body),
        (a, b) => bail!("{what}: unknown CDR encapsulation {a:#04x} {b:#04x}"),
    };
    r.map(|(v, _)| v)
        .map_err(|e| anyhow!("{what}: malformed CDR: {e}"))
}
