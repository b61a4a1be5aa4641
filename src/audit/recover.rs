//! `toolcal audit recover`'s rewrite: everything a damaged or truncated
//! session log still holds (as [`super::reader::read_log`] read it) into a
//! new, whole MCAP file. Nothing is invented: the schemas, channels,
//! messages, metadata and attachments read, in their order, no more.
//!
//! Pure over any `Write + Seek` (a file in the CLI, memory in the soak).

use super::reader::SessionLog;
use std::collections::BTreeMap;
use std::io::{Seek, Write};

/// Write what `log` holds to `out`; returns the number of messages kept.
///
/// # Errors
/// Writing to `out` fails.
pub fn rewrite<W: Write + Seek>(log: &SessionLog, out: W) -> Result<usize, mcap::McapError> {
    let mut w = mcap::WriteOptions::new().compression(Some(mcap::Compression::Lz4)).create(out)?;
    let mut schema_ids = BTreeMap::new();
    for (id, s) in &log.schemas {
        schema_ids.insert(*id, w.add_schema(&s.name, &s.encoding, &s.data)?);
    }
    let mut channel_ids = BTreeMap::new();
    for (id, c) in &log.channels {
        let sid = schema_ids.get(&c.schema_id).copied().unwrap_or(0);
        channel_ids.insert(*id, w.add_channel(sid, &c.topic, &c.message_encoding, &BTreeMap::new())?);
    }
    let mut kept = 0;
    for m in &log.messages {
        if let Some(cid) = channel_ids.get(&m.channel_id) {
            let h = mcap::records::MessageHeader {
                channel_id: *cid,
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.log_time,
            };
            w.write_to_known_channel(&h, &m.data)?;
            kept += 1;
        }
    }
    for (name, md) in &log.metadata {
        w.write_metadata(&mcap::records::Metadata { name: name.clone(), metadata: md.clone() })?;
    }
    for att in &log.attachments {
        w.attach(&mcap::Attachment {
            log_time: att.log_time,
            create_time: att.log_time,
            name: att.name.clone(),
            media_type: att.media_type.clone(),
            data: att.data.as_slice().into(),
        })?;
    }
    w.finish()?;
    w.into_inner().flush()?;
    Ok(kept)
}
