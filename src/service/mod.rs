//! The cell service: one library session that every command uses.
//!
//! A session takes a typed [`session::SessionRequest`] (where the
//! measurement and the nominal come from, the controller and its dialect,
//! the tool, the method, the write-back policy, the audit options) and
//! returns a typed [`report::Report`]. `toolcal calibrate`, `push`, `demo`,
//! `register`, `audit replay` and `serve` are thin callers.
//!
//! Pure: [`measurement`] (a set from named bytes), [`report`], [`result`]
//! (the results `push` and `export` accept: a calibration or a pivot TCP),
//! [`apply`] (a proposal → tooldata, the one rule), [`gate`] (the write
//! policy), [`writeback::machine`] (the write-back's state machine),
//! [`html`] (the session report page). Shells: [`session`] (async, over
//! `rws::client` and the recorder), [`writeback`] (the machine's shell),
//! [`record`] (what goes into the MCAP log), [`files`], [`guard`] (what a
//! cancelled session leaves on a controller). [`logcapture`] routes
//! `tracing` events to the session they belong to. `demo` and `soak` live
//! in [`crate::sim`]: nothing here depends on the virtual controller.

pub mod apply;
pub mod files;
pub mod gate;
pub mod guard;
pub mod html;
pub mod logcapture;
pub mod measurement;
pub mod method;
pub mod record;
pub mod report;
pub mod result;
pub mod session;
pub mod writeback;

pub use report::Report;

/// Run `f` (a sync of a session log, a journal commit, a file write)
/// without holding up the runtime's other tasks: on a multi-thread runtime
/// the worker hands its queue to another thread while `f` blocks (`serve`'s
/// page never waits on a session's fsync); on a current-thread runtime (a
/// one-shot command, which runs nothing else) it just runs.
pub(crate) fn blocking<T>(f: impl FnOnce() -> T) -> T {
    match tokio::runtime::Handle::try_current().map(|h| h.runtime_flavor()) {
        Ok(tokio::runtime::RuntimeFlavor::MultiThread) => tokio::task::block_in_place(f),
        _ => f(),
    }
}
pub use result::ToolResult;
pub use session::{Context, SessionFailure, SessionRequest};

/// Why a session stopped. Each variant maps to one exit code of the CLI
/// (`docs/cli.md`).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SessionError {
    /// An input was refused (file, value, line): exit 4.
    #[error("{0}")]
    Input(String),
    /// A setting or argument is invalid: exit 2.
    #[error("{0}")]
    Usage(String),
    /// The calibration refused the data (geometry, fits): exit 4.
    #[error("calibrating {source_label}: {error}")]
    Calibration {
        /// The measurement set.
        source_label: String,
        /// Why (in the message, not a chained source: said once).
        error: Box<crate::calibration::pipeline::CalibrationError>,
    },
    /// The session could not be recorded; nothing was written to a robot: exit 1.
    #[error("{0}; nothing was written to the controller")]
    Audit(#[from] crate::audit::AuditError),
    /// The controller could not be read or refused: exit 4.
    #[error("{context}: {error}")]
    Controller {
        /// What was being done.
        context: String,
        /// The client's error (names the path and controller code).
        error: Box<crate::rws::client::RwsError>,
    },
    /// The write gate refused before any request was sent ([`gate`]): exit 5.
    #[error("refused ({cause}): {message}")]
    Refused {
        /// The cause.
        cause: gate::Cause,
        /// Why, naming the value or tool.
        message: String,
    },
    /// A file could not be written: exit 1.
    #[error(transparent)]
    File(#[from] files::FileError),
}
