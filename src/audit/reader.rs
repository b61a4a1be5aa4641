//! Reading a session log, complete or truncated.
//!
//! Pure: works on the file's bytes. Records are read in file order until the
//! end or the first record that cannot be read (a crashed writer leaves an
//! open chunk whose length field is still `u64::MAX`, mcap-foxglove.md §1.4);
//! everything before that point is returned, with the reason reading stopped.

use mcap::read::parse_record;
use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use std::collections::BTreeMap;

/// A schema record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaInfo {
    /// Name (e.g. `foxglove.PointCloud`).
    pub name: String,
    /// Encoding (`jsonschema`).
    pub encoding: String,
    /// Schema text.
    pub data: Vec<u8>,
}

/// A channel record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// Topic.
    pub topic: String,
    /// Schema id (0 = none).
    pub schema_id: u16,
    /// Message encoding (`json`).
    pub message_encoding: String,
}

/// A message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoggedMessage {
    /// Channel id.
    pub channel_id: u16,
    /// Sequence number.
    pub sequence: u32,
    /// Log time, ns since the Unix epoch.
    pub log_time: u64,
    /// Payload.
    pub data: Vec<u8>,
}

/// An attachment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoggedAttachment {
    /// Name (the input file's name).
    pub name: String,
    /// Media type.
    pub media_type: String,
    /// Log time, ns.
    pub log_time: u64,
    /// Bytes.
    pub data: Vec<u8>,
}

/// Everything readable in a session file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SessionLog {
    /// Whether the file starts with an MCAP header.
    pub has_header: bool,
    /// Schemas by id.
    pub schemas: BTreeMap<u16, SchemaInfo>,
    /// Channels by id.
    pub channels: BTreeMap<u16, ChannelInfo>,
    /// Messages in file order.
    pub messages: Vec<LoggedMessage>,
    /// Attachments in file order.
    pub attachments: Vec<LoggedAttachment>,
    /// Metadata records `(name, key → value)`.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Whether the data section end and the footer were read.
    pub complete: bool,
    /// Why reading stopped early, if it did.
    pub stopped: Option<String>,
    /// Records that were read whole but could not be parsed (an attachment
    /// whose CRC fails, a damaged metadata record): skipped, each named
    /// here, and reading went on — one damaged attachment does not lose
    /// the records after it (the write-back's among them).
    pub damaged: Vec<String>,
}

impl SessionLog {
    /// The topic of a message.
    #[must_use]
    pub fn topic(&self, m: &LoggedMessage) -> Option<&str> {
        self.channels.get(&m.channel_id).map(|c| c.topic.as_str())
    }

    /// Messages on a topic, parsed as JSON (unparsable ones skipped).
    #[must_use]
    pub fn json_on(&self, topic: &str) -> Vec<serde_json::Value> {
        self.messages
            .iter()
            .filter(|m| self.topic(m) == Some(topic))
            .filter_map(|m| serde_json::from_slice(&m.data).ok())
            .collect()
    }

    /// A metadata record by name.
    #[must_use]
    pub fn metadata(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata.iter().find(|(n, _)| n == name).map(|(_, m)| m)
    }
}

/// Drives the sans-I/O reader over an in-memory file, as `mcap::read` does,
/// but with our options.
struct Records<'a> {
    buf: &'a [u8],
    reader: LinearReader,
}

/// What the record stream yields: a record, a record read whole that does
/// not parse (its boundary is known: reading can go on past it), or a
/// failure of the stream itself (reading stops).
enum Read {
    Record(Record<'static>),
    Damaged { opcode: u8, error: mcap::McapError },
    Stopped(mcap::McapError),
}

impl<'a> Iterator for Records<'a> {
    type Item = Read;

    fn next(&mut self) -> Option<Self::Item> {
        while let Some(event) = self.reader.next_event() {
            match event {
                Ok(LinearReadEvent::ReadRequest(need)) => {
                    let len = need.min(self.buf.len());
                    self.reader.insert(len).copy_from_slice(&self.buf[..len]);
                    self.reader.notify_read(len);
                    self.buf = &self.buf[len..];
                }
                Ok(LinearReadEvent::Record { data, opcode }) => {
                    return Some(match parse_record(opcode, data) {
                        Ok(r) => Read::Record(r.into_owned()),
                        Err(error) => Read::Damaged { opcode, error },
                    });
                }
                Err(e) => return Some(Read::Stopped(e)),
            }
        }
        None
    }
}

/// Read what can be read. With `validate_crcs`, chunk CRCs are checked
/// (attachment CRCs always are) and a mismatch stops reading.
#[must_use]
pub fn read_log(buf: &[u8], validate_crcs: bool) -> SessionLog {
    let mut log = SessionLog::default();
    if !buf.starts_with(b"\x89MCAP0\r\n") {
        log.stopped = Some(if buf.is_empty() {
            "the file is empty".into()
        } else {
            "not an MCAP file (bad magic at offset 0)".into()
        });
        return log;
    }
    // A hostile length field must not make the reader allocate it: cap every
    // record, and every chunk's compressed and decompressed size, at 64 MiB
    // or 64 times the file, whichever is larger (sessions are ~100 kB).
    let limit = (64usize << 20).max(buf.len().saturating_mul(64));
    let options = LinearReaderOptions::default()
        .with_skip_end_magic(true)
        .with_validate_chunk_crcs(validate_crcs)
        .with_prevalidate_chunk_crcs(true)
        .with_record_length_limit(limit);
    let reader = Records { buf, reader: LinearReader::new_with_options(options) };
    let mut data_end = false;
    for read in reader {
        let rec = match read {
            Read::Record(r) => Ok(r),
            Read::Stopped(e) => Err(e),
            Read::Damaged { opcode, error } => {
                let what = match opcode {
                    mcap::records::op::ATTACHMENT => "an attachment",
                    mcap::records::op::METADATA => "a metadata record",
                    mcap::records::op::MESSAGE => "a message",
                    _ => "a record",
                };
                // Only records whose loss leaves the rest readable are
                // skipped; a damaged header, schema or channel stops.
                if matches!(
                    opcode,
                    mcap::records::op::ATTACHMENT | mcap::records::op::METADATA | mcap::records::op::MESSAGE
                ) {
                    log.damaged.push(format!(
                        "{what} after {} attachment(s) and {} message(s), skipped: {error}",
                        log.attachments.len(),
                        log.messages.len()
                    ));
                    continue;
                }
                Err(error)
            }
        };
        match rec {
            Err(e) => {
                log.stopped = Some(e.to_string());
                break;
            }
            Ok(Record::Header(_)) => log.has_header = true,
            Ok(Record::Schema { header, data }) => {
                log.schemas.insert(
                    header.id,
                    SchemaInfo { name: header.name, encoding: header.encoding, data: data.into_owned() },
                );
            }
            Ok(Record::Channel(c)) => {
                log.channels.insert(
                    c.id,
                    ChannelInfo {
                        topic: c.topic,
                        schema_id: c.schema_id,
                        message_encoding: c.message_encoding,
                    },
                );
            }
            Ok(Record::Message { header, data }) => log.messages.push(LoggedMessage {
                channel_id: header.channel_id,
                sequence: header.sequence,
                log_time: header.log_time,
                data: data.into_owned(),
            }),
            Ok(Record::Attachment { header, data, .. }) => log.attachments.push(LoggedAttachment {
                name: header.name,
                media_type: header.media_type,
                log_time: header.log_time,
                data: data.into_owned(),
            }),
            Ok(Record::Metadata(m)) => log.metadata.push((m.name, m.metadata)),
            Ok(Record::DataEnd(_)) => data_end = true,
            Ok(Record::Footer(_)) => log.complete = data_end,
            Ok(_) => {}
        }
    }
    if log.stopped.is_none() && !log.complete {
        log.stopped = Some("the file ends before the footer (truncated)".into());
    }
    log
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn garbage_and_empty_never_panic() {
        assert!(read_log(b"", true).stopped.unwrap().contains("empty"));
        assert!(read_log(b"hello world", true).stopped.unwrap().contains("not an MCAP"));
        let mut fake = b"\x89MCAP0\r\n".to_vec();
        fake.extend_from_slice(&[0x01, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff]);
        let l = read_log(&fake, true);
        assert!(l.stopped.is_some() && !l.complete);
    }
}
