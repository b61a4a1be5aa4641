//! The MCAP session audit: every session recorded, viewable in Foxglove,
//! verifiable and replayable (`docs/AUDIT.md`).
//!
//! * [`schema`] (pure) — topics, vendored Foxglove schemas, message builders.
//! * [`validate`] (pure) — the JSON Schema subset the schemas use.
//! * [`reader`] (pure, on bytes) — complete or truncated session files.
//! * [`check`] (pure) — `audit verify`'s checks on a read log.
//! * [`recover`] (pure, on a writer) — `audit recover`'s rewrite of what a damaged log holds.
//! * [`writer`] (I/O shell) — the crash-safe recorder.

pub mod check;
pub mod reader;
pub mod recover;
pub mod schema;
pub mod validate;
pub mod writer;

pub use reader::{read_log, SessionLog};
pub use writer::{AuditError, Durability, Recorder};
