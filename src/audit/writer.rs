//! The session recorder: one MCAP file per session (I/O shell over the
//! `mcap` crate's synchronous writer).
//!
//! Crash safety (mcap-foxglove.md §1.4): chunks are LZ4-compressed (zstd
//! costs 10% more time per session for 14% fewer bytes, and its C build
//! was the third-largest compile of a fresh build: the `mcap` crate is
//! built with LZ4 only, so `toolcal audit` reads LZ4 and uncompressed
//! chunks, not another writer's zstd ones); every
//! [`Recorder::step`] closes the open chunk and writes it out to the
//! operating system (and, with [`Durability::Disk`], syncs it to the disk),
//! so a process killed at any point — `kill -9` included — leaves a file
//! whose completed steps can be read and recovered (`toolcal audit
//! recover`). Nothing is kept only in the process's memory across a step.
//! `finish` writes the summary and footer (and syncs with `Durability::Disk`).
//!
//! Every write error is returned: a session whose log cannot be written must
//! stop before anything is written to a robot.

use super::schema::{self, Channel, LogLevel};
use mcap::{records::MessageHeader, Attachment, WriteOptions, Writer};
use serde_json::Value;
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Errors of the recorder.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AuditError {
    /// The audit directory or file could not be created or written.
    #[error("cannot record the session in {path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The MCAP writer failed.
    #[error("cannot record the session in {path}: {source}")]
    Mcap {
        /// The path.
        path: PathBuf,
        /// Why.
        source: mcap::McapError,
    },
    /// A message could not be serialised.
    #[error("cannot encode a {topic} message: {source}")]
    Encode {
        /// Topic.
        topic: String,
        /// Why.
        source: serde_json::Error,
    },
}

/// A file whose `flush` also syncs to disk, so that a flushed step survives
/// a crash of the process or of the machine.
#[derive(Debug)]
struct SyncFile(BufWriter<File>, bool);

impl Write for SyncFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.0.flush()?;
        if self.1 {
            self.0.get_ref().sync_data()?;
        }
        Ok(())
    }
}

impl Seek for SyncFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.0.seek(pos)
    }
}

/// How durable each step is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Durability {
    /// Each step reaches the operating system: survives `kill -9` and any
    /// crash of the process, not a power loss before the OS writes back.
    /// Default for offline sessions.
    #[default]
    Process,
    /// Each step and the end are also synced to disk (survive a power loss),
    /// at about 0.2-0.6 ms per sync on the CI machine (`docs/BENCHMARKS.md`).
    /// For sessions that write to a robot.
    Disk,
}

/// Nanoseconds since the Unix epoch, now.
#[must_use]
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Records one session.
pub struct Recorder {
    /// `None` only once the file is finished (by [`Recorder::finish`] or on drop).
    writer: Option<Writer<SyncFile>>,
    path: PathBuf,
    channels: HashMap<&'static str, u16>,
    sequence: u32,
    step: u32,
    digests: BTreeMap<String, String>,
    last_ns: u64,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder").field("path", &self.path).field("step", &self.step).finish_non_exhaustive()
    }
}

fn file_stem_safe(s: &str) -> String {
    s.chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
        .take(40)
        .collect()
}

impl Recorder {
    /// Create `<dir>/<UTC time>_<label>.mcap` (the directory is created if
    /// needed) and write the session's first event.
    ///
    /// # Errors
    /// The directory or file cannot be created, or the writer fails.
    pub fn create(dir: &Path, label: &str, durability: Durability) -> Result<Self, AuditError> {
        std::fs::create_dir_all(dir).map_err(|source| AuditError::Io { path: dir.to_path_buf(), source })?;
        let ns = now_ns();
        let stamp = crate::rapid::export::utc_from_unix((ns / 1_000_000_000) as i64).replace([':', '-'], "");
        // create_new never clobbers; a name taken (even by a concurrent
        // session) moves on to the next suffix.
        let mut k = 0;
        let (path, file) = loop {
            let name = if k == 0 {
                format!("{stamp}_{}.mcap", file_stem_safe(label))
            } else {
                format!("{stamp}_{}_{k}.mcap", file_stem_safe(label))
            };
            let path = dir.join(name);
            match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(f) => break (path, f),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && k < 10_000 => k += 1,
                Err(source) => return Err(AuditError::Io { path, source }),
            }
        };
        let writer = WriteOptions::new()
            // LZ4 compresses on the calling thread (the crate's worker
            // threads are zstd's only).
            .compression(Some(mcap::Compression::Lz4))
            .library(concat!("toolcal/", env!("CARGO_PKG_VERSION")))
            .create(SyncFile(BufWriter::new(file), durability == Durability::Disk))
            .map_err(|source| AuditError::Mcap { path: path.clone(), source })?;
        Ok(Self {
            writer: Some(writer),
            path,
            channels: HashMap::new(),
            sequence: 0,
            step: 0,
            digests: BTreeMap::new(),
            last_ns: ns,
        })
    }

    /// The file being written.
    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn mcap<T>(&self, r: Result<T, mcap::McapError>) -> Result<T, AuditError> {
        r.map_err(|source| AuditError::Mcap { path: self.path.clone(), source })
    }

    /// Log times must not go backwards (readers warn otherwise).
    fn tick(&mut self) -> u64 {
        self.last_ns = now_ns().max(self.last_ns);
        self.last_ns
    }

    /// Write a message on a channel (registered on first use).
    ///
    /// # Errors
    /// Encoding or writing fails.
    pub fn publish(&mut self, channel: Channel, value: &Value) -> Result<(), AuditError> {
        let id = match self.channels.get(channel.topic) {
            Some(id) => *id,
            None => {
                let sid = self.w().add_schema(channel.schema_name, "jsonschema", channel.schema.as_bytes());
                let sid = self.mcap(sid)?;
                let cid = self.w().add_channel(sid, channel.topic, "json", &BTreeMap::new());
                let cid = self.mcap(cid)?;
                self.channels.insert(channel.topic, cid);
                cid
            }
        };
        let data = serde_json::to_vec(value)
            .map_err(|source| AuditError::Encode { topic: channel.topic.into(), source })?;
        let ns = self.tick();
        self.sequence += 1;
        let header =
            MessageHeader { channel_id: id, sequence: self.sequence, log_time: ns, publish_time: ns };
        let r = self.w().write_to_known_channel(&header, &data);
        self.mcap(r)
    }

    /// Write a `foxglove.Log` message.
    ///
    /// # Errors
    /// As [`Recorder::publish`].
    pub fn log(&mut self, level: LogLevel, message: &str) -> Result<(), AuditError> {
        let ns = self.tick();
        self.publish(schema::LOG, &schema::log(ns, level, "toolcal", message, "", 0))
    }

    /// Attach a file byte for byte; its SHA-256 is recorded for `audit verify`.
    ///
    /// # Errors
    /// Writing fails.
    pub fn attach(&mut self, name: &str, media_type: &str, data: &[u8]) -> Result<(), AuditError> {
        let ns = self.tick();
        self.digests.insert(name.to_string(), format!("sha256:{:x}", Sha256::digest(data)));
        let a = Attachment {
            log_time: ns,
            create_time: ns,
            name: name.into(),
            media_type: media_type.into(),
            data: data.into(),
        };
        let r = self.w().attach(&a);
        self.mcap(r)
    }

    /// Write a metadata record.
    ///
    /// # Errors
    /// Writing fails.
    pub fn metadata(&mut self, name: &str, values: BTreeMap<String, String>) -> Result<(), AuditError> {
        let r = self.w().write_metadata(&mcap::records::Metadata { name: name.into(), metadata: values });
        self.mcap(r)
    }

    /// Record a session state transition and make everything so far durable.
    ///
    /// # Errors
    /// Writing or flushing fails.
    pub fn step(&mut self, state: &str, detail: &str) -> Result<(), AuditError> {
        let e = schema::event(self.step, state, detail);
        self.step += 1;
        self.publish(schema::EVENTS, &e)?;
        let r = self.w().flush();
        self.mcap(r)?;
        if std::env::var("TOOLCAL_TEST_ABORT_AFTER").is_ok_and(|s| s == state) {
            // Test hook: die like `kill -9` right after this step is durable.
            std::process::abort();
        }
        Ok(())
    }

    /// The writer; present from `create` until the file is finished, and
    /// finishing takes `self` (or happens in `drop`), so it is always here.
    fn w(&mut self) -> &mut Writer<SyncFile> {
        self.writer.as_mut().expect("the writer is present until the recorder is finished")
    }

    /// Write the attachment digests, the final event, the summary and the
    /// footer; sync the file; return its path.
    ///
    /// # Errors
    /// Writing or syncing fails.
    pub fn finish(mut self) -> Result<PathBuf, AuditError> {
        self.close("session_finished", "")?;
        Ok(self.path.clone())
    }

    /// Digests, the last event (`state`), summary and footer, then sync.
    fn close(&mut self, state: &str, detail: &str) -> Result<(), AuditError> {
        let digests = std::mem::take(&mut self.digests);
        self.metadata("attachments", digests)?;
        self.step(state, detail)?;
        // Taken first: a failure below is not retried by `drop`.
        let Some(mut writer) = self.writer.take() else { return Ok(()) };
        let r = writer.finish();
        self.mcap(r)?;
        let mut inner = writer.into_inner();
        inner.flush().map_err(|source| AuditError::Io { path: self.path.clone(), source })
    }
}

/// A recorder dropped before [`Recorder::finish`] (its session's task was
/// cancelled, or it panicked) still leaves a whole, verifiable file: the
/// digests, an `interrupted` event as the last state, the summary and the
/// footer. What was recorded before stays; nothing is invented after it.
impl Drop for Recorder {
    fn drop(&mut self) {
        if self.writer.is_some() {
            if let Err(e) =
                self.close("interrupted", "the session stopped before it finished (cancelled or crashed)")
            {
                tracing::warn!(path = %self.path.display(), "closing an interrupted session log: {e}");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::audit::{check::verify, read_log};

    #[test]
    fn a_recorder_dropped_midway_leaves_a_whole_file_that_says_interrupted() {
        let dir = std::env::temp_dir().join(format!("toolcal-rec-drop-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = {
            let mut r = Recorder::create(&dir, "dropped", Durability::Process).unwrap();
            r.step("session_started", "").unwrap();
            r.attach("measurement.toml", "text/plain", b"sigma_mm = 0.1\n").unwrap();
            r.step("inputs_recorded", "").unwrap();
            r.path().to_path_buf()
            // dropped here, as a cancelled session's future drops it
        };
        let log = read_log(&std::fs::read(&path).unwrap(), true);
        assert!(log.complete && log.stopped.is_none(), "{:?}", log.stopped);
        let v = verify(&log);
        assert!(v.problems.is_empty(), "{:?}", v.problems);
        assert_eq!(v.steps, ["session_started", "inputs_recorded", "interrupted"]);
        assert_eq!(v.attachments_ok, 1);
        // A finished one is not marked interrupted.
        let mut r = Recorder::create(&dir, "finished", Durability::Process).unwrap();
        r.step("session_started", "").unwrap();
        let path = r.finish().unwrap();
        let v = verify(&read_log(&std::fs::read(&path).unwrap(), true));
        assert_eq!(v.steps, ["session_started", "session_finished"]);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
