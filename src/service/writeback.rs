//! Safe write-back of a calibrated tooldata over RWS: the pure
//! [`machine::Machine`] decides every step from the controller's answers,
//! and [`write_back`], a thin async shell, carries its actions out on an
//! [`RwsClient`] and a [`StageSink`]. The thesis leaves this as its first item of future work
//! ("the errors determined should be inserted into the robot's
//! controller", §7.3); this is how toolcal does it.
//!
//! The order, and why (rws.md §4-6, §18):
//! 1. **Check before touching anything**: the result is for this tool
//!    ([`super::gate::check_request`]); the symbol exists, is a `PERS`
//!    `tooldata`, not read-only, in the expected module; the controller
//!    state is one the policy allows (AUTO, or MANUAL with RMMP granted;
//!    RAPID stopped unless allowed; motors).
//! 2. **Read the current value** — the backup — and record it durably
//!    ([`StageSink`]) before any write; a session that cannot be recorded
//!    writes nothing. The new value is the current one with the calibrated
//!    `tframe` ([`super::apply::apply`]), and the bounds are measured from
//!    the *current* value, not the nominal the calibration started from.
//! 3. **Write under mastership**: the `…Prev` backup PERS where the module
//!    declares one, then the tool, then persist (RWS 1.0 `set-syncpers`;
//!    RWS 2.0 has none, so the module is saved to the file service).
//!    Mastership is released on every path and checked afterwards, because
//!    the answer to a release can be lost.
//! 4. **Read back** at the controller's precision (`num` is f32); the
//!    persisted copy too.
//! 5. On a mismatch or any failure after the write started, **roll back**
//!    to the backup and verify the rollback. A write whose answer was lost
//!    is settled by reading the value, never by sending it again, so a
//!    write is applied once or not at all.
//!
//! The report says what the controller holds at the end: the verified new
//! value, the old one (untouched, or verified after a refused write or a
//! rollback), or — loudly — unknown, with what to check.

pub mod machine;

use super::apply::{Change, FieldChange, Proposal, Retarget};
use super::gate::{Cause, Envelope, GatePolicy, Identity};
use crate::calibration::pipeline::Bounds;
use crate::rapid::ToolData;
use crate::rws::client::{RwsClient, RwsError};
use machine::{Action, ControllerState, Event, Machine, Note, Persist, TcpReading};
pub use machine::{Interrupted, Settlement};
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

/// Which tooldata to write.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WriteTarget {
    /// RAPID task (`T_ROB1`).
    pub task: String,
    /// The module that must declare it (default: wherever the task has it).
    pub module: Option<String>,
    /// The tooldata's name.
    pub tool: String,
}

/// What a write-back may do.
#[derive(Debug, Clone, PartialEq)]
pub struct WriteBackPolicy {
    /// The largest change from the controller's *current* value (from the
    /// cell configuration or the command line; never from a result file).
    pub bounds: Bounds,
    /// Write a change beyond `bounds` (explicit, and recorded). The
    /// envelope still holds.
    pub allow_out_of_bounds: bool,
    /// The cell's hard limits ([`gate::Envelope`]); no flag widens them.
    pub envelope: Envelope,
    /// An operator's approval of one change ([`gate::change_digest`] of the
    /// current and the proposed value as shown): a change beyond the bounds
    /// is written only if it is still that change.
    pub approved: Option<String>,
    /// Write in MANUAL mode (after RMMP is granted at the FlexPendant).
    pub allow_manual: bool,
    /// Write while RAPID runs (the tool-exchange handshake does: the program
    /// waits in `WaitUntil`). The value is then current but not synced into
    /// the module, which the report says.
    pub allow_running: bool,
    /// Write while the motors are on.
    pub allow_motors_on: bool,
    /// RMMP polls before an unanswered request counts as refused (the
    /// controller drops a request not polled for about 10 s, rws.md §18).
    pub rmmp_polls: usize,
    /// Interval between RMMP polls.
    pub rmmp_interval: Duration,
    /// Check and compute everything, write nothing.
    pub dry_run: bool,
    /// Permission to write a result into a tool of another name.
    pub retarget: Option<Retarget>,
    /// RWS 2.0: the file-service directory the module is saved into
    /// (default: the dialect's home, `HOME`).
    pub save_dir: Option<String>,
    /// The mechanical unit whose robtarget checks the new TCP (`ROB_1`).
    pub mechunit: String,
}

impl WriteBackPolicy {
    /// What the gate decides with.
    #[must_use]
    pub fn gate(&self) -> GatePolicy {
        GatePolicy {
            bounds: self.bounds,
            allow_out_of_bounds: self.allow_out_of_bounds,
            approved: self.approved.clone(),
            envelope: self.envelope,
        }
    }
}

impl Default for WriteBackPolicy {
    fn default() -> Self {
        Self {
            bounds: Bounds::default(),
            allow_out_of_bounds: false,
            envelope: Envelope::default(),
            approved: None,
            allow_manual: true,
            allow_running: false,
            allow_motors_on: true,
            rmmp_polls: 40,
            rmmp_interval: Duration::from_millis(250),
            dry_run: false,
            retarget: None,
            save_dir: None,
            mechunit: "ROB_1".into(),
        }
    }
}

/// The stages of a write-back, in order: one name for the session log, the
/// service's journal, its page and its recovery (serialised in snake case).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// The current value (the backup) was read and recorded.
    ReadBefore,
    /// The value about to be sent, recorded before it is sent.
    Writing,
    /// The write was answered (or its answer lost).
    Written,
    /// `set-syncpers` or the module save.
    Persisted,
    /// The value read back at the controller's precision.
    ReadBack,
    /// The controller's own TCP with the new value against toolcal's.
    TcpCheck,
    /// The backup written back after a failure.
    RolledBack,
}

impl Stage {
    /// Every stage, in order.
    pub const ALL: [Stage; 7] = [
        Stage::ReadBefore,
        Stage::Writing,
        Stage::Written,
        Stage::Persisted,
        Stage::ReadBack,
        Stage::TcpCheck,
        Stage::RolledBack,
    ];

    /// The snake-case name.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Stage::ReadBefore => "read_before",
            Stage::Writing => "writing",
            Stage::Written => "written",
            Stage::Persisted => "persisted",
            Stage::ReadBack => "read_back",
            Stage::TcpCheck => "tcp_check",
            Stage::RolledBack => "rolled_back",
        }
    }

    /// The name the session log's events and the journal use: the stage,
    /// or `STAGE_failed`.
    #[must_use]
    pub fn journal_name(self, ok: bool) -> String {
        if ok {
            self.as_str().to_string()
        } else {
            format!("{}_failed", self.as_str())
        }
    }

    /// A journal or event name back to its stage and whether it succeeded;
    /// `None` for names that are not write-back stages (`calibrating`, …).
    #[must_use]
    pub fn parse_journal(name: &str) -> Option<(Stage, bool)> {
        let (base, ok) = match name.strip_suffix("_failed") {
            Some(b) => (b, false),
            None => (name, true),
        };
        Stage::ALL.into_iter().find(|s| s.as_str() == base).map(|s| (s, ok))
    }

    /// Whether a write may have reached the controller by this stage: from
    /// `writing` on (the value is recorded just before it is sent), a
    /// recovery must read the controller back, never assume.
    #[must_use]
    pub fn write_may_have_happened(self) -> bool {
        self != Stage::ReadBefore
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One stage of a write-back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageRecord {
    /// Which stage.
    pub stage: Stage,
    /// Whether it succeeded.
    pub ok: bool,
    /// What happened, in words.
    pub detail: String,
    /// The tooldata at this stage (RAPID literal), where there is one.
    pub value: Option<String>,
    /// Wall time since the write-back started, ms.
    pub at_ms: f64,
}

/// How a write-back ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum WriteBackOutcome {
    /// The controller holds the new value, verified by read-back.
    Verified,
    /// A dry run: nothing written; `new` is what would be.
    DryRun,
    /// Refused before anything was written; the controller's value is untouched.
    Refused {
        /// The cause ([`gate::Cause`], serialised in snake case).
        cause: Cause,
        /// Why, naming the value or controller code.
        message: String,
    },
    /// A write was attempted and did not happen; the old value is verified.
    NotWritten {
        /// Why.
        message: String,
    },
    /// The write happened and was undone; the old value is verified.
    RolledBack {
        /// Why it was undone.
        message: String,
    },
    /// The controller's value is not known. Check it before running the robot.
    Unknown {
        /// What went wrong.
        message: String,
        /// What to check, and how to restore.
        check: String,
    },
}

/// What the controller holds at the end of a write-back, as last read
/// (serialised `new`, `old`, `unknown`: one name for the report, the
/// journal, the page and recovery).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Holds {
    /// The value this write-back sent, verified by reading it.
    New,
    /// The value before it (the backup).
    Old,
    /// Neither could be confirmed.
    Unknown,
}

impl Holds {
    /// The snake-case name.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Holds::New => "new",
            Holds::Old => "old",
            Holds::Unknown => "unknown",
        }
    }
}

impl std::fmt::Display for Holds {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The write-back part of a session report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WriteBackReport {
    /// Controller base URL.
    pub controller: String,
    /// `1.0` or `2.0`.
    pub rws: String,
    /// What was targeted.
    pub target: WriteTarget,
    /// The module the symbol lives in, as the controller reported it.
    pub module: Option<String>,
    /// The value read before (the backup).
    pub before: Option<String>,
    /// The value to write.
    pub new: Option<String>,
    /// What changes.
    pub diff: Vec<FieldChange>,
    /// The change from the current value.
    pub change_from_current: Option<Change>,
    /// Whose result was written: its own tool's, adopted by a result that
    /// named none, or retargeted (the log says which).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub identity: Option<Identity>,
    /// [`gate::change_digest`] of the change from the value read before:
    /// what an operator's approval binds to.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub change_digest: Option<String>,
    /// Whether `--allow-out-of-bounds` was given.
    pub allow_out_of_bounds: bool,
    /// The controller's own TCP with the new value against toolcal's (read
    /// after the read-back; a mismatch rolls back).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tcp_check: Option<TcpCheck>,
    /// The value the tool was found holding that is neither the backup nor
    /// the value sent: someone else set it (kept, never written over).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub changed_by_other: Option<String>,
    /// The `…Prev` PERS the backup was also written to.
    pub prev_symbol: Option<String>,
    /// How the value was persisted (or why not).
    pub persisted: Option<String>,
    /// The backup module file.
    pub backup_file: Option<String>,
    /// Stages in order.
    pub stages: Vec<StageRecord>,
    /// A write of the tool was applied at some point.
    pub written: bool,
    /// The controller holds the new value, verified.
    pub verified: bool,
    /// The write was undone and the old value verified.
    pub rolled_back: bool,
    /// What the controller holds now, as last read.
    pub holds: Holds,
    /// How it ended.
    pub outcome: WriteBackOutcome,
}

impl WriteBackReport {
    /// Whether the controller may hold something this write-back sent:
    /// every outcome but a refusal, a dry run or a write verified not to
    /// have happened. Past this point the report is what must reach the
    /// user, whatever happens to the session log (an `Unknown` outcome
    /// whose write's answer was lost has `written` false and still counts).
    #[must_use]
    pub fn may_have_written(&self) -> bool {
        !matches!(
            self.outcome,
            WriteBackOutcome::Refused { .. } | WriteBackOutcome::DryRun | WriteBackOutcome::NotWritten { .. }
        )
    }

    /// What a resumed write-back ([`Machine::resume`]) found and left:
    /// the short form recovery and the session guard report.
    #[must_use]
    pub fn settlement(&self) -> Settlement {
        match &self.outcome {
            WriteBackOutcome::Verified => Settlement::New(self.new.clone().unwrap_or_default()),
            WriteBackOutcome::NotWritten { .. } | WriteBackOutcome::DryRun => Settlement::Old,
            WriteBackOutcome::RolledBack { message } => Settlement::RolledBack(message.clone()),
            WriteBackOutcome::Unknown { message, .. } => match &self.changed_by_other {
                Some(v) => Settlement::Changed(v.clone()),
                None => Settlement::Unknown(message.clone()),
            },
            WriteBackOutcome::Refused { message, .. } => Settlement::Unknown(message.clone()),
        }
    }

    /// One line for people.
    #[must_use]
    pub fn summary(&self) -> String {
        let t = &self.target.tool;
        match &self.outcome {
            WriteBackOutcome::Verified => {
                format!("{t} written and verified by read-back; the controller holds the new value")
            }
            WriteBackOutcome::DryRun => {
                format!("dry run: {t} would change {} field(s); nothing written", self.diff.len())
            }
            WriteBackOutcome::Refused { cause, message } => {
                format!("refused ({cause}): {message}; {t} on the controller is unchanged")
            }
            WriteBackOutcome::NotWritten { message } => {
                format!("not written: {message}; the controller holds the old {t} (verified)")
            }
            WriteBackOutcome::RolledBack { message } => {
                format!("rolled back: {message}; the controller holds the old {t} again (verified)")
            }
            WriteBackOutcome::Unknown { message, check } => {
                format!("UNKNOWN STATE of {t}: {message}. {check}")
            }
        }
    }

    /// The process exit code for this outcome (`docs/cli.md`): 0 verified
    /// or dry run, 3 outside the bounds, 5 refused or not written (old value
    /// held), 6 rolled back, 7 unknown.
    #[must_use]
    pub fn exit_code(&self) -> u8 {
        match &self.outcome {
            WriteBackOutcome::Verified | WriteBackOutcome::DryRun => 0,
            WriteBackOutcome::Refused { cause, .. } => cause.exit_code(),
            WriteBackOutcome::NotWritten { .. } => 5,
            WriteBackOutcome::RolledBack { .. } => 6,
            WriteBackOutcome::Unknown { .. } => 7,
        }
    }
}

/// A record the write-back needs was not kept. Before the write this stops
/// the write-back (nothing is sent); after it the write is rolled back.
#[derive(Debug, thiserror::Error)]
pub enum KeepError {
    /// The session log (MCAP) did not take the stage or the backup.
    #[error("the session log: {0}")]
    Log(#[from] crate::audit::AuditError),
    /// The backup module file could not be written (the message names the
    /// file; the machine's refusal says it was the backup).
    #[error("{0}")]
    BackupFile(#[from] super::files::FileError),
    /// A [`StageHook`]'s own store (the service's state database) did not
    /// take the stage.
    #[error("{store}: {source}")]
    Hook {
        /// What the hook keeps (`the state database`).
        store: &'static str,
        /// Why it did not.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// Where stages and the backup are recorded, durably, as they happen.
pub trait StageSink: Send {
    /// Record a stage (the session log, synced to disk).
    ///
    /// # Errors
    /// The record could not be written; before the write this stops the
    /// write-back, after it the write is rolled back.
    fn stage(&mut self, tool: &str, record: &StageRecord) -> Result<(), KeepError>;

    /// Keep the backup: a module file a technician can load, and the log.
    /// Returns where the file went.
    ///
    /// # Errors
    /// The backup could not be kept; nothing is written then.
    fn backup(&mut self, tool: &str, module: &str, value: &ToolData) -> Result<Option<String>, KeepError>;
}

/// Called at every stage after the log has it (the service's state
/// database follows the write this way: a crash after `writing` is settled
/// by reading the controller back). An error stops the write-back as a
/// failed record does.
#[derive(Clone)]
pub struct StageHook(pub std::sync::Arc<StageFn>);

/// What a [`StageHook`] calls.
pub type StageFn = dyn Fn(&StageRecord) -> Result<(), KeepError> + Send + Sync;

impl std::fmt::Debug for StageHook {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("StageHook")
    }
}

/// A sink that keeps nothing (tests, dry runs of the library API).
#[derive(Debug, Default)]
pub struct NoSink;

impl StageSink for NoSink {
    fn stage(&mut self, _: &str, _: &StageRecord) -> Result<(), KeepError> {
        Ok(())
    }
    fn backup(&mut self, _: &str, _: &str, _: &ToolData) -> Result<Option<String>, KeepError> {
        Ok(None)
    }
}

/// The largest difference between the controller's TCP with the new tool
/// and the one computed here, mm and degrees: well above the controller's
/// printing (7 significant digits of mm and of the quaternion) and far below
/// any convention error (a conjugated quaternion or a swapped frame moves
/// the TCP by the tool's length times the angle).
pub const TCP_CHECK_MM: f64 = 0.01;
/// See [`TCP_CHECK_MM`].
pub const TCP_CHECK_DEG: f64 = 0.001;

/// The controller's own TCP with the new tooldata against toolcal's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TcpCheck {
    /// The robtarget the controller reports with `tool=NAME` (base frame), mm.
    pub reported_mm: [f64; 3],
    /// The flange pose (`tool0`) composed with the new `tframe`, mm.
    pub expected_mm: [f64; 3],
    /// Distance between them, mm.
    pub position_mm: f64,
    /// Angle between their orientations, degrees.
    pub angle_deg: f64,
    /// The mechanical unit's active tool (`?resource=dynamic` `tool-name`).
    pub active_tool: Option<String>,
}

/// The flange pose, the robtarget with `tool` and the active tool.
async fn read_tcp(client: &RwsClient, mechunit: &str, tool: &str) -> Result<TcpReading, RwsError> {
    use crate::rws::wire::Coordinate;
    let flange = client.robtarget(mechunit, "tool0", "wobj0", Coordinate::Base).await?;
    let with_tool = client.robtarget(mechunit, tool, "wobj0", Coordinate::Base).await?;
    let active_tool =
        client.mechunit(mechunit, true).await.ok().and_then(|i| i.field("tool-name").map(str::to_string));
    Ok(TcpReading { flange, with_tool, active_tool })
}

/// Carry out one [`Action`] on the controller and the sink, and say what
/// came of it.
async fn perform(
    client: &RwsClient,
    sink: &mut dyn StageSink,
    tool: &str,
    started: Instant,
    action: Action,
) -> Event {
    match action {
        Action::Probe => Event::Probed(client.system().await.map(|_| ())),
        Action::ReadProperties { task, module, symbol } => {
            Event::Properties(client.symbol_properties(&task, module.as_deref(), &symbol).await)
        }
        Action::ReadState => Event::State(
            tokio::try_join!(client.opmode(), client.execution(), client.ctrlstate())
                .map(|(opmode, execution, ctrlstate)| ControllerState { opmode, execution, ctrlstate }),
        ),
        Action::ReadValue { task, module, symbol } => {
            Event::Value(client.symbol_value(&task, Some(&module), &symbol).await)
        }
        Action::Record(mut record) => {
            record.at_ms = started.elapsed().as_secs_f64() * 1e3;
            let kept = super::blocking(|| sink.stage(tool, &record));
            Event::Recorded(record, kept)
        }
        Action::KeepBackup { module, value } => {
            Event::BackedUp(super::blocking(|| sink.backup(tool, &module, &value)))
        }
        Action::RequestRmmp { polls, interval } => Event::Rmmp(client.request_rmmp(polls, interval).await),
        Action::RequestMastership => Event::Answered(client.request_mastership("rapid").await),
        Action::ReadMastership => Event::Mastership(client.mastership("rapid").await),
        Action::Release => Event::Answered(client.release_mastership("rapid").await),
        Action::Write { task, module, symbol, literal } => {
            Event::Answered(client.set_symbol(&task, Some(&module), &symbol, &literal).await)
        }
        Action::Persist { task, module, how } => Event::Answered(match how {
            Persist::SyncPers => client.set_syncpers(&task, &module).await,
            Persist::Save { dir, name } => client.save_module(&task, &module, &dir, &name).await,
            Persist::Skip(_) => Ok(()),
        }),
        Action::ReadPersisted { task, module, how } => Event::PersistedCopy(match how {
            Persist::SyncPers => client.module_text(&task, &module).await,
            Persist::Save { dir, name } => client
                .download(&format!("{dir}/{name}"))
                .await
                .map(|b| String::from_utf8_lossy(&b).into_owned()),
            // The machine never asks for a Skip copy: under a running task it
            // reads the copy where a stopped task keeps it.
            Persist::Skip(why) => Err(RwsError::Unsupported { what: format!("a persisted copy ({why})") }),
        }),
        Action::ReadTcp { mechunit, tool } => Event::Tcp(read_tcp(client, &mechunit, &tool).await),
        Action::Pause(d) => {
            tokio::time::sleep(d).await;
            Event::Paused
        }
        // The loop in `write_back` stops before this.
        Action::Finish => Event::Paused,
    }
}

fn log_notes(machine: &mut Machine, tool: &str) {
    for note in machine.take_notes() {
        match note {
            Note::Info(m) => tracing::info!(tool, "{m}"),
            Note::Warn(m) => tracing::warn!(tool, "{m}"),
            Note::Error(m) => tracing::error!(tool, "{m}"),
        }
    }
}

/// Write `proposal`'s `tframe` into `target` on the controller behind
/// `client`: the [`machine::Machine`] decides, this shell carries its
/// actions out. The client must be logged in or able to; logging out is
/// the caller's (a session logs out on every path).
pub async fn write_back(
    client: &RwsClient,
    url: &str,
    target: &WriteTarget,
    proposal: &Proposal<'_>,
    policy: &WriteBackPolicy,
    sink: &mut dyn StageSink,
) -> WriteBackReport {
    let machine = Machine::new(url, client.dialect(), target, proposal, policy);
    drive(machine, client, sink, &|| false).await
}

/// Resume the write-back `interrupted` describes (the process was killed,
/// the session's task cancelled): the same machine, [`Machine::resume`]d
/// from the journaled stage, carried out by the same shell. The first read
/// is asked `reads.0` times, `reads.1` apart, unless `give_up` says stop.
/// The new value is never sent again; the backup only by the rollback the
/// uninterrupted write-back would have made.
#[allow(clippy::too_many_arguments)] // the write-back's five, and how long to wait for the controller
pub async fn resume_write_back(
    client: &RwsClient,
    url: &str,
    target: &WriteTarget,
    interrupted: &Interrupted,
    policy: &WriteBackPolicy,
    sink: &mut dyn StageSink,
    reads: (u32, Duration),
    give_up: &(dyn Fn() -> bool + Send + Sync),
) -> WriteBackReport {
    let machine = Machine::resume(url, client.dialect(), target, interrupted, policy, reads);
    let report = drive(machine, client, sink, give_up).await;
    if let Some(text) = &report.changed_by_other {
        tracing::warn!(
            tool = %target.tool,
            "{} holds {text}, neither the backup {} nor the value written: changed by someone else; kept",
            target.tool,
            interrupted.before
        );
    }
    report
}

/// The shell: carry out the machine's actions until it finishes.
async fn drive(
    mut machine: Machine,
    client: &RwsClient,
    sink: &mut dyn StageSink,
    give_up: &(dyn Fn() -> bool + Send + Sync),
) -> WriteBackReport {
    let tool = machine.report().target.tool.clone();
    let started = Instant::now();
    let mut action = machine.start();
    // The client's session count when mastership was last granted: a write
    // or persist under a session opened since (a re-authentication) would
    // go out without mastership, so it is not sent (rws.md §2.3, §19.1).
    let mut granted_at: Option<u64> = None;
    loop {
        log_notes(&mut machine, &tool);
        if action == Action::Finish {
            return machine.into_report();
        }
        let renewed = granted_at.is_some_and(|n| n != client.logins());
        let event = match &action {
            Action::Write { .. } | Action::Persist { .. } if renewed => Event::SessionRenewed,
            Action::Pause(_) if machine.waiting_for_controller() && give_up() => Event::Cancelled,
            Action::RequestMastership => {
                let e = perform(client, sink, &tool, started, action).await;
                if matches!(e, Event::Answered(Ok(()))) {
                    granted_at = Some(client.logins());
                }
                e
            }
            Action::Release => {
                granted_at = None;
                perform(client, sink, &tool, started, action).await
            }
            _ => perform(client, sink, &tool, started, action).await,
        };
        action = machine.step(event);
    }
}

/// Log out, so the controller's session pool (about 70 on an IRC5,
/// rws.md §18) does not fill with this service's sessions; a lost answer is
/// asked again under the client's one read rule. A session that has logged
/// out also holds no mastership.
///
/// # Errors
/// The controller could not be reached in [`crate::rws::error::READ_TRIES`] tries.
pub async fn logout(client: &RwsClient) -> Result<(), RwsError> {
    client.logout().await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_names_round_trip_through_the_journal_and_json() {
        for s in Stage::ALL {
            for ok in [true, false] {
                assert_eq!(Stage::parse_journal(&s.journal_name(ok)), Some((s, ok)));
            }
            assert_eq!(serde_json::to_string(&s).unwrap(), format!("\"{}\"", s.as_str()));
        }
        assert_eq!(Stage::parse_journal("calibrating"), None);
        assert_eq!(Stage::parse_journal("answering"), None);
        // Recovery reads the controller back from `writing` on.
        assert!(!Stage::ReadBefore.write_may_have_happened());
        assert!(Stage::ALL[1..].iter().all(|s| s.write_may_have_happened()));
    }
}
