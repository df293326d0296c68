//! rosbag2's sqlite3 storage (.db3): tables `topics` and `messages`.

use super::BagMessage;
use anyhow::{Context, Result};
use rusqlite::{Connection, OpenFlags};
use std::collections::HashMap;
use std::path::Path;

/// Reads every message of a .db3 file.
pub fn read(path: &Path) -> Result<Vec<BagMessage>> {
    let what = || format!("{}: not a rosbag2 sqlite3 file", path.display());
    let db =
        Connection::open_with_flags(path, OpenFlags::SQLITE_OPEN_READ_ONLY).with_context(what)?;
    let mut topics: HashMap<i64, (String, String)> = HashMap::new();
    let mut st = db
        .prepare("SELECT id, name, type, serialization_format FROM topics")
        .with_context(what)?;
    let rows = st
        .query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, String>(1)?,
                r.get::<_, String>(2)?,
                r.get::<_, String>(3)?,
            ))
        })
        .with_context(what)?;
    for row in rows {
        let (id, name, ty, fmt) = row.with_context(what)?;
        if fmt != "cdr" {
            anyhow::bail!(
                "{}: topic {name} is serialised as '{fmt}', not cdr",
                path.display()
            );
        }
        topics.insert(id, (name, ty));
    }
    let mut st = db
        .prepare("SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp")
        .with_context(what)?;
    let rows = st
        .query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, i64>(1)?,
                r.get::<_, Vec<u8>>(2)?,
            ))
        })
        .with_context(what)?;
    let mut out = Vec::new();
    for row in rows {
        let (tid, t, data) = row.with_context(what)?;
        let (name, ty) = topics.get(&tid).with_context(|| {
            format!(
                "{}: a message refers to unknown topic id {tid}",
                path.display()
            )
        })?;
        out.push(BagMessage {
            topic: name.clone(),
            ty: ty.clone(),
            log_time: t.max(0) as u64,
            data,
        });
    }
    Ok(out)
}
