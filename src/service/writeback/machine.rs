//! The write-back as a sans-IO state machine, in the manner of the mcap
//! crate's reader and [`crate::rws::wire`]: it takes the controller's
//! answers as [`Event`]s and says what to do next as an [`Action`]. It
//! performs no I/O, keeps no clock and sleeps nowhere; the async shell
//! ([`super::write_back`]) carries each action out on an [`RwsClient`] and
//! a [`super::StageSink`] and hands the answer back.
//!
//! ```text
//!   Probe → Properties → State → ReadBefore ─record─→ gate::decide ─→ [RMMP] → KeepBackup
//!     → PrevProperties ─record writing─→ Mastership → MastershipHeld → [WritePrev] → Write
//!     → CheckWritten → Persist → Release → ReadBack → ReadPersisted → TcpCheck → Verified
//!   a write refused          → Release → SettleNotWritten (read) → NotWritten | Unknown
//!   a write's answer lost    → Release → read: old → SettleNotWritten; other → Rollback
//!   any failure after writing → Release → Rollback ×3 (mastership, write backup, persist,
//!                                          release, read, read persisted) → RolledBack | Unknown
//!
//!   resumed (Machine::resume, from the journaled stage after a crash or a cancellation):
//!     before `writing` → NotWritten (nothing was sent, nothing read)
//!     Properties [Pause while the controller restarts] → ReadValue → State →
//!       the value sent → [Mastership → Persist, unless RAPID runs] → Release → ReadBack → … → Verified | Rollback
//!       the backup     → [ReadPersisted, if the write-back had persisted: another copy → Rollback] → NotWritten
//!       anything else  → kept, changed by someone else (Unknown, nothing written)
//! ```
//!
//! Every refusal happens before the `writing` record; from that record on
//! the outcome is settled by reading the controller, never by assuming,
//! and a write is never sent twice with the same value (the rule of
//! rws.md §18, "a POST is never resent blindly").
//!
//! [`RwsClient`]: crate::rws::client::RwsClient

use super::{
    Holds, KeepError, Stage, StageRecord, TcpCheck, WriteBackOutcome, WriteBackPolicy, WriteBackReport,
    WriteTarget, TCP_CHECK_DEG, TCP_CHECK_MM,
};
use crate::rapid::module::parse_module;
use crate::rapid::{Record as _, ToolData};
use crate::rws::error::RwsError;
use crate::rws::wire::{Dialect, Item, Mastership, RobTarget};
use crate::service::apply::{same_at_controller_precision, Change, Proposal};
use crate::service::gate::{self, Cause, Identity};
use std::time::Duration;

/// The controller's return code for "mastership held by another client"
/// (`SYS_CTRL_E_MASTERSHIP_HELD`, rws.md §8).
const MASTERSHIP_HELD: i64 = -1073445862;
/// Rollback attempts, each settled by reading: a rollback meets the same
/// transient faults as the write (a 503, a lost answer, mastership busy
/// for a moment).
pub const ROLLBACK_ATTEMPTS: u32 = 3;
/// Release attempts: the answer to a release can be lost, and a lost
/// request leaves mastership held; each failure is checked by reading.
pub const RELEASE_ATTEMPTS: u32 = 3;

/// What the shell must do next. Each action but [`Action::Finish`] is
/// answered by exactly one [`Event`].
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// `GET /rw/system`: does this server answer as RWS at all.
    /// Answer: [`Event::Probed`].
    Probe,
    /// The properties of `symbol`. Answer: [`Event::Properties`].
    ReadProperties {
        /// Task.
        task: String,
        /// Module, if known.
        module: Option<String>,
        /// Symbol.
        symbol: String,
    },
    /// Operating mode, RAPID execution and controller state.
    /// Answer: [`Event::State`].
    ReadState,
    /// The tool's value as a literal. Answer: [`Event::Value`].
    ReadValue {
        /// Task.
        task: String,
        /// Module.
        module: String,
        /// Symbol.
        symbol: String,
    },
    /// Record a stage durably (the shell stamps `at_ms`).
    /// Answer: [`Event::Recorded`].
    Record(StageRecord),
    /// Keep the backup: a module file and the log. Answer: [`Event::BackedUp`].
    KeepBackup {
        /// The module declaring the tool.
        module: String,
        /// The value read before.
        value: ToolData,
    },
    /// Request RMMP (MANUAL) and poll it. Answer: [`Event::Rmmp`].
    RequestRmmp {
        /// Polls before giving up.
        polls: usize,
        /// Interval between polls.
        interval: Duration,
    },
    /// Request `rapid` mastership. Answer: [`Event::Answered`].
    RequestMastership,
    /// Who holds `rapid` mastership. Answer: [`Event::Mastership`].
    ReadMastership,
    /// Write `literal` into `symbol`. Answer: [`Event::Answered`].
    Write {
        /// Task.
        task: String,
        /// Module.
        module: String,
        /// Symbol.
        symbol: String,
        /// The RAPID literal.
        literal: String,
    },
    /// Persist the module. Answer: [`Event::Answered`].
    Persist {
        /// Task.
        task: String,
        /// Module.
        module: String,
        /// How.
        how: Persist,
    },
    /// The persisted copy of the module, as text. Answer: [`Event::PersistedCopy`].
    ReadPersisted {
        /// Task.
        task: String,
        /// Module.
        module: String,
        /// Which copy.
        how: Persist,
    },
    /// Release `rapid` mastership. Answer: [`Event::Answered`].
    Release,
    /// The flange pose and the robtarget with `tool`. Answer: [`Event::Tcp`].
    ReadTcp {
        /// Mechanical unit.
        mechunit: String,
        /// The tool.
        tool: String,
    },
    /// Wait before the next rollback attempt. Answer: [`Event::Paused`].
    Pause(Duration),
    /// Done: [`Machine::into_report`] has the report.
    Finish,
}

/// The controller's state as the write-back needs it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ControllerState {
    /// `AUTO`, `MANR`, `MANF`.
    pub opmode: String,
    /// `running` or `stopped`.
    pub execution: String,
    /// `motoron`, `motoroff`, …
    pub ctrlstate: String,
}

/// What [`Action::ReadTcp`] reads.
#[derive(Debug, Clone, PartialEq)]
pub struct TcpReading {
    /// The robtarget with `tool0` (the flange), base frame.
    pub flange: RobTarget,
    /// The robtarget with the new tool, base frame.
    pub with_tool: RobTarget,
    /// The mechanical unit's active tool, if it could be read.
    pub active_tool: Option<String>,
}

/// An answer to an [`Action`].
#[derive(Debug)]
pub enum Event {
    /// To [`Action::Probe`].
    Probed(Result<(), RwsError>),
    /// To [`Action::ReadProperties`].
    Properties(Result<Item, RwsError>),
    /// To [`Action::ReadState`].
    State(Result<ControllerState, RwsError>),
    /// To [`Action::ReadValue`]: the literal.
    Value(Result<String, RwsError>),
    /// To [`Action::Record`]: the record as stamped, and whether it was kept.
    Recorded(StageRecord, Result<(), KeepError>),
    /// To [`Action::KeepBackup`]: where the file went.
    BackedUp(Result<Option<String>, KeepError>),
    /// To [`Action::RequestRmmp`]: the last poll status.
    Rmmp(Result<String, RwsError>),
    /// To [`Action::RequestMastership`], [`Action::Write`],
    /// [`Action::Persist`], [`Action::Release`].
    Answered(Result<(), RwsError>),
    /// To [`Action::ReadMastership`].
    Mastership(Result<Mastership, RwsError>),
    /// To [`Action::ReadPersisted`]: the module text.
    PersistedCopy(Result<String, RwsError>),
    /// To [`Action::ReadTcp`].
    Tcp(Result<TcpReading, RwsError>),
    /// Instead of [`Action::Write`] or [`Action::Persist`] inside the
    /// mastership span: the client's RWS session was renewed (it
    /// re-authenticated: a new cookie) since mastership was granted, so the
    /// new session holds none. The shell sends nothing and says so.
    SessionRenewed,
    /// To [`Action::Pause`].
    Paused,
    /// Instead of waiting out an [`Action::Pause`] of a resumed machine's
    /// first read: the service is stopping.
    Cancelled,
}

/// How a value is persisted on this controller.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Persist {
    /// RWS 1.0 `set-syncpers` on the module.
    SyncPers,
    /// RWS 2.0: save the module as `dir/name`.
    Save {
        /// File-service directory.
        dir: String,
        /// File name.
        name: String,
    },
    /// Not persisted (RAPID running): the reason.
    Skip(String),
}

impl Persist {
    /// What was done, for the report.
    fn describe(&self, task: &str, module: &str) -> String {
        match self {
            Persist::SyncPers => format!("set-syncpers on {task}/{module}"),
            Persist::Save { dir, name } => format!("module {module} saved as {dir}/{name}"),
            Persist::Skip(why) => why.clone(),
        }
    }
}

/// A message for the shell's log ([`Machine::take_notes`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Note {
    /// Progress.
    Info(String),
    /// Something the operator should know.
    Warn(String),
    /// The controller's value is in doubt.
    Error(String),
}

/// Whether a failed request certainly did nothing: the controller answered
/// and refused. A lost or unreadable answer may hide an applied write.
#[must_use]
pub fn certainly_not_applied(e: &RwsError) -> bool {
    match e {
        RwsError::Controller { http_status, .. } | RwsError::Http { status: http_status, .. } => {
            (400..500).contains(http_status)
        }
        RwsError::Auth { .. }
        | RwsError::Unsupported { .. }
        | RwsError::Url { .. }
        | RwsError::Dialect { .. } => true,
        RwsError::Transport { .. } | RwsError::Wire { .. } => false,
    }
}

fn is_unknown_symbol(e: &RwsError) -> bool {
    crate::rws::error::unknown_symbol(e)
}

/// The mechanical unit of a task: `T_ROB2` → `ROB_2` (ABB's default
/// naming), else the policy's (`ROB_1`).
#[must_use]
pub fn mechunit_of(task: &str, default: &str) -> String {
    match task.strip_prefix("T_ROB") {
        Some(n) if !n.is_empty() && n.chars().all(|c| c.is_ascii_digit()) => format!("ROB_{n}"),
        _ => default.to_string(),
    }
}

/// A tframe whose quaternion gives no rotation (zero or not finite).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("the tframe of {tool} has no usable rotation")]
pub struct NoRotation {
    /// The tooldata's name.
    pub tool: String,
}

/// Compare the robtarget with the new tool against the flange pose composed
/// with `sent`'s `tframe` (thesis Eq. 3.12: base_from_tool =
/// base_from_flange · flange_from_tool).
///
/// # Errors
/// `sent`'s `tframe` has no usable rotation.
pub fn tcp_check(reading: &TcpReading, sent: &ToolData, tool: &str) -> Result<TcpCheck, NoRotation> {
    let flange_from_tool = sent.tframe.to_iso().ok_or_else(|| NoRotation { tool: tool.to_string() })?;
    let expected = reading.flange.to_iso() * flange_from_tool;
    let reported = reading.with_tool.to_iso();
    let d = reported.translation.vector - expected.translation.vector;
    let angle = reported.rotation.angle_to(&expected.rotation).to_degrees();
    let v = |i: &crate::math::Iso3| [i.translation.x, i.translation.y, i.translation.z];
    Ok(TcpCheck {
        reported_mm: v(&reported),
        expected_mm: v(&expected),
        position_mm: d.norm(),
        angle_deg: angle,
        active_tool: reading.active_tool.clone(),
    })
}

/// The tool's value in a persisted module's text.
/// The module a symbol's properties say declares it (`symburl`
/// `RAPID/T_ROB1/TcToolData/tRivetGun` → `TcToolData`).
fn declaring_module(props: &Item) -> Option<&str> {
    match props.field("symburl")?.split('/').collect::<Vec<_>>().as_slice() {
        [_, _, m, _] => Some(m),
        _ => None,
    }
}

/// Why a tool's value could not be taken from what the controller gave:
/// its current value, or its persisted module copy.
#[derive(Debug, Clone, thiserror::Error)]
enum ValueError {
    /// The read itself failed.
    #[error(transparent)]
    Rws(std::sync::Arc<RwsError>),
    /// The controller's literal is not a tooldata.
    #[error("the controller's {tool} {text:?} is not a tooldata: {cause}")]
    NotTooldata {
        /// The tooldata's name.
        tool: String,
        /// The literal.
        text: String,
        /// Why (boxed: the error stays small on the common path).
        cause: Box<crate::rapid::RecordError>,
    },
    /// The persisted module does not parse.
    #[error("the persisted module does not parse: {0}")]
    Module(crate::rapid::module::ModuleError),
    /// The persisted module does not declare the tool.
    #[error("the persisted module has no {0}")]
    NoTool(String),
    /// The persisted tool has no value.
    #[error("the persisted {0} has no value")]
    NoValue(String),
    /// The persisted value is not a tooldata.
    #[error("{0}")]
    Record(Box<crate::rapid::RecordError>),
}

impl From<RwsError> for ValueError {
    fn from(e: RwsError) -> Self {
        ValueError::Rws(std::sync::Arc::new(e))
    }
}

fn persisted_value(text: Result<String, RwsError>, tool: &str) -> Result<ToolData, ValueError> {
    let m = parse_module(&text?).map_err(ValueError::Module)?;
    let d = m.find(tool).ok_or_else(|| ValueError::NoTool(tool.to_string()))?;
    let v = d.value.as_ref().ok_or_else(|| ValueError::NoValue(tool.to_string()))?;
    ToolData::from_value(v, tool).map_err(|e| ValueError::Record(Box::new(e)))
}

/// What an operator does about a module copy that a running task keeps
/// from being persisted.
fn save_at_pendant(module: &str) -> String {
    format!(
        "stop RAPID and save {module} from the FlexPendant (its copy then takes the value the tool holds) \
         before a restart loads it"
    )
}

/// A release whose answer failed and whose check did not show mastership
/// free (the last error said).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("mastership may still be held by this session ({last}); logging out frees it")]
struct MaybeHeld {
    /// The last error of the release or of its check.
    last: String,
}

/// Where a recorded stage leads, and whether its record must be kept.
#[derive(Debug, Clone, PartialEq)]
enum Then {
    /// `read_before` (must be kept: a session that cannot be recorded
    /// writes nothing) → the gate.
    Decide,
    /// `writing` (must be kept) → mastership.
    Mastership,
    /// `written` (must be kept, else rolled back) → check under mastership.
    CheckWritten,
    /// `persisted` (must be kept, else rolled back) → release.
    Persisted,
    /// A failed stage whose failure is already known → release, then `After`.
    Release(After),
    /// `read_back` → the controller's own TCP.
    TcpCheck,
    /// `tcp_check` → verified, unless it failed.
    Verify,
    /// A failed check → roll back.
    Rollback,
    /// The last record of an outcome already decided.
    Finish,
}

/// What follows a release.
#[derive(Debug, Clone, PartialEq)]
enum After {
    /// Mastership was refused: refuse with these words.
    Refuse(Cause, String),
    /// A write refused by the controller: read to confirm the old value.
    SettleNotWritten(String),
    /// A write whose answer was lost: read to learn its fate.
    LostAnswer(String),
    /// The write's mastership span is over: read back, or roll back.
    WriteSpan,
    /// A rollback attempt's span is over: read.
    RollbackRead,
}

#[derive(Debug, Clone, PartialEq)]
enum Phase {
    Start,
    Probe,
    Properties,
    State,
    ReadBefore,
    Record(Then),
    Rmmp,
    Backup,
    PrevProperties,
    Mastership { again: bool },
    MastershipHeld { again: bool },
    WritePrev,
    Write,
    CheckWritten,
    Persist,
    Release { tries: u32, after: After },
    ReleaseCheck { tries: u32, after: After, error: String },
    ReadBack,
    ReadPersisted(ToolData),
    TcpCheck,
    SettleNotWritten(String),
    LostAnswer(String),
    RbMastership,
    RbWrite,
    RbPersist,
    RbRead,
    RbReadPersisted,
    RbPause,
    Resume,
    ResumeProperties { tries: u32 },
    ResumePause { tries: u32 },
    ResumeValue,
    ResumeState(ToolData),
    ResumeOldPersisted,
    Done,
}

/// One rollback's progress.
#[derive(Debug, Clone, Default)]
struct Rollback {
    why: String,
    attempt: u32,
    problem: Option<String>,
    value: Option<Result<ToolData, ValueError>>,
    persisted: Option<Result<ToolData, ValueError>>,
}

/// The write-back of one tooldata. Build with [`Machine::new`], then feed
/// [`Machine::start`]'s action's answer to [`Machine::step`] until it says
/// [`Action::Finish`].
#[derive(Debug, Clone)]
pub struct Machine {
    target: WriteTarget,
    calibrated_for: Option<String>,
    calibrated: ToolData,
    position_only: bool,
    policy: WriteBackPolicy,
    dialect: Dialect,
    phase: Phase,
    report: WriteBackReport,
    notes: Vec<Note>,
    // Known as the machine goes.
    module: String,
    state: Option<ControllerState>,
    before: Option<(ToolData, String)>,
    sent: Option<ToolData>,
    persist: Persist,
    prev_ok: bool,
    failure: Option<String>,
    released: Result<(), MaybeHeld>,
    rollback: Rollback,
    /// The write or persist that a renewed session interrupted, resumed
    /// once mastership is held again (at most once).
    resume: Option<Phase>,
    renewed: bool,
    /// A resumed machine ([`Machine::resume`]): what the journal kept, and
    /// how often, how far apart, the first read is asked.
    interrupted: Option<Interrupted>,
    reads: (u32, Duration),
}

impl Machine {
    /// A write-back of `proposal`'s `tframe` into `target` on the
    /// controller at `url` (for the report), which speaks `dialect`.
    #[must_use]
    pub fn new(
        url: &str,
        dialect: Dialect,
        target: &WriteTarget,
        proposal: &Proposal<'_>,
        policy: &WriteBackPolicy,
    ) -> Self {
        let report = WriteBackReport {
            controller: url.into(),
            rws: dialect.version().into(),
            target: target.clone(),
            module: None,
            before: None,
            new: None,
            diff: Vec::new(),
            change_from_current: None,
            identity: None,
            change_digest: None,
            tcp_check: None,
            changed_by_other: None,
            allow_out_of_bounds: policy.allow_out_of_bounds,
            prev_symbol: None,
            persisted: None,
            backup_file: None,
            stages: Vec::new(),
            written: false,
            verified: false,
            rolled_back: false,
            holds: Holds::Old,
            outcome: WriteBackOutcome::Refused { cause: Cause::Internal, message: "not run".into() },
        };
        Self {
            target: target.clone(),
            calibrated_for: proposal.calibrated_for.map(str::to_string),
            calibrated: proposal.tooldata,
            position_only: proposal.position_only,
            policy: policy.clone(),
            dialect,
            phase: Phase::Start,
            report,
            notes: Vec::new(),
            module: String::new(),
            state: None,
            before: None,
            sent: None,
            persist: Persist::SyncPers,
            prev_ok: false,
            failure: None,
            released: Ok(()),
            rollback: Rollback::default(),
            resume: None,
            renewed: false,
            interrupted: None,
            reads: (1, Duration::ZERO),
        }
    }

    /// The write-back of `interrupted`'s value into `target`, resumed after
    /// the process was killed or the session's task cancelled at the stage
    /// the journal kept. It takes up where the interrupted machine stood,
    /// with what it knew then (the backup, the value it was sending), and
    /// learns the rest from the controller:
    ///
    /// - before `writing` nothing was sent: the old value stands, unread;
    /// - the tool holds the value sent: the machine goes on as after its own
    ///   read-back (the persisted copy, the controller's TCP check) and is
    ///   verified, or rolled back on a failure as the uninterrupted write
    ///   would have been;
    /// - it holds the backup: nothing to restore (a persisted copy that
    ///   holds otherwise is made the backup again, by the rollback);
    /// - it holds anything else: someone else set it since. That value is
    ///   kept — nothing is written — and the report names it
    ///   ([`WriteBackReport::changed_by_other`]).
    ///
    /// The new value is never sent again. The first read is asked `reads.0`
    /// times, `reads.1` apart (a controller restarting with the service
    /// needs tens of seconds; the shell answers a pause with
    /// [`Event::Cancelled`] to stop early).
    #[must_use]
    pub fn resume(
        url: &str,
        dialect: Dialect,
        target: &WriteTarget,
        interrupted: &Interrupted,
        policy: &WriteBackPolicy,
        reads: (u32, Duration),
    ) -> Self {
        let parse = |t: &str| ToolData::parse(t).ok();
        let before = parse(&interrupted.before);
        let sent = interrupted.new.as_deref().and_then(parse);
        let tooldata = sent.or(before).unwrap_or_else(crate::rapid::records::tool0);
        let proposal = Proposal { calibrated_for: Some(&target.tool), tooldata, position_only: false };
        let mut m = Self::new(url, dialect, target, &proposal, policy);
        m.before = before.map(|b| (b, interrupted.before.clone()));
        m.sent = sent;
        m.report.before = Some(interrupted.before.clone());
        m.report.new.clone_from(&interrupted.new);
        m.report.holds = Holds::Unknown;
        m.interrupted = Some(interrupted.clone());
        m.reads = (reads.0.max(1), reads.1);
        m.phase = Phase::Resume;
        m
    }

    /// The report so far (complete once [`Action::Finish`] was returned).
    #[must_use]
    pub fn report(&self) -> &WriteBackReport {
        &self.report
    }

    /// The report.
    #[must_use]
    pub fn into_report(self) -> WriteBackReport {
        self.report
    }

    /// Whether the machine has finished.
    #[must_use]
    pub fn is_done(&self) -> bool {
        self.phase == Phase::Done
    }

    /// Whether the pending [`Action::Pause`] is a resumed machine's wait
    /// for a controller to come back, which the shell may cut short with
    /// [`Event::Cancelled`] (a service stopping). No other pause is.
    #[must_use]
    pub fn waiting_for_controller(&self) -> bool {
        matches!(self.phase, Phase::ResumePause { .. })
    }

    /// The messages for the log since the last call.
    pub fn take_notes(&mut self) -> Vec<Note> {
        std::mem::take(&mut self.notes)
    }

    /// The first action. The checks that touch nothing come first: names
    /// (they go into RWS paths and file names), whose result it is, and the
    /// proposed `tframe` ([`gate::check_request`]).
    pub fn start(&mut self) -> Action {
        if self.phase == Phase::Resume {
            return self.resume_start();
        }
        if self.phase != Phase::Start {
            // Started already: the outcome (or the run) is not overwritten.
            return if self.phase == Phase::Done {
                Action::Finish
            } else {
                self.protocol("start called twice")
            };
        }
        let t = &self.target;
        match gate::check_request(
            (&t.task, t.module.as_deref(), &t.tool),
            self.calibrated_for.as_deref(),
            self.policy.retarget.as_ref(),
            &self.calibrated,
            &self.policy.envelope,
        ) {
            Ok(identity) => {
                if identity == Identity::Adopted {
                    self.notes.push(Note::Warn(format!(
                        "the result names no tool; it is written into {}, the tool asked for",
                        t.tool
                    )));
                }
                self.report.identity = Some(identity);
            }
            Err(r) => return self.refuse(r.cause(), r.to_string()),
        }
        // Is this Robot Web Services at all? A server that is not (another
        // service's port, a web page) is named as such before any tool is
        // looked up.
        self.phase = Phase::Probe;
        Action::Probe
    }

    /// The next action, given the answer to the last.
    pub fn step(&mut self, event: Event) -> Action {
        // A finished machine stays finished: its outcome is final.
        if self.phase == Phase::Done {
            return Action::Finish;
        }
        let phase = std::mem::replace(&mut self.phase, Phase::Done);
        match (phase, event) {
            (Phase::Probe, Event::Probed(r)) => self.on_probed(r),
            (Phase::Properties, Event::Properties(r)) => self.on_properties(r),
            (Phase::State, Event::State(r)) => self.on_state(r),
            (Phase::ReadBefore, Event::Value(r)) => self.on_read_before(r),
            (Phase::Record(then), Event::Recorded(rec, r)) => {
                self.report.stages.push(rec);
                self.on_recorded(then, r)
            }
            (Phase::Rmmp, Event::Rmmp(r)) => self.on_rmmp(r),
            (Phase::Backup, Event::BackedUp(r)) => self.on_backup(r),
            (Phase::PrevProperties, Event::Properties(r)) => self.on_prev_properties(r),
            (Phase::Mastership { again }, Event::Answered(r)) => self.on_mastership(again, r),
            (Phase::MastershipHeld { again }, Event::Mastership(r)) => self.on_mastership_held(again, r),
            (phase @ (Phase::WritePrev | Phase::Write | Phase::Persist), Event::SessionRenewed) => {
                self.on_session_renewed(phase)
            }
            (Phase::WritePrev, Event::Answered(r)) => self.on_write_prev(r),
            (Phase::Write, Event::Answered(r)) => self.on_write(r),
            (Phase::CheckWritten, Event::Value(r)) => self.on_check_written(r),
            (Phase::Persist, Event::Answered(r)) => self.on_persist(r),
            (Phase::Release { tries, after }, Event::Answered(r)) => self.on_release(tries, after, r),
            (Phase::ReleaseCheck { tries, after, error }, Event::Mastership(r)) => {
                self.on_release_check(tries, after, error, r)
            }
            (Phase::ReadBack, Event::Value(r)) => self.on_read_back(r),
            (Phase::ReadPersisted(v), Event::PersistedCopy(r)) => self.on_read_persisted(v, r),
            (Phase::TcpCheck, Event::Tcp(r)) => self.on_tcp(r),
            (Phase::SettleNotWritten(why), Event::Value(r)) => self.on_settle_not_written(why, r),
            (Phase::LostAnswer(e), Event::Value(r)) => self.on_lost_answer(e, r),
            (Phase::RbMastership, Event::Answered(r)) => self.on_rb_mastership(r),
            (Phase::RbWrite | Phase::RbPersist, Event::SessionRenewed) => {
                // Nothing sent: the rollback's read says what the tool holds.
                self.rollback.problem = Some(
                    "the RWS session was renewed inside the rollback's mastership span; the rollback was not sent"
                        .into(),
                );
                self.release(After::RollbackRead)
            }
            (Phase::RbWrite, Event::Answered(r)) => self.on_rb_write(r),
            (Phase::RbPersist, Event::Answered(r)) => {
                if let Err(e) = r {
                    self.rollback.problem = Some(format!("persisting the rollback: {e}"));
                }
                self.release(After::RollbackRead)
            }
            (Phase::RbRead, Event::Value(r)) => self.on_rb_read(r),
            (Phase::RbReadPersisted, Event::PersistedCopy(r)) => {
                self.rollback.persisted = Some(persisted_value(r, &self.target.tool));
                self.rb_attempted()
            }
            // A stop asked while the rollback waits does not abandon it.
            (Phase::RbPause, Event::Paused | Event::Cancelled) => self.rb_attempt(),
            (Phase::ResumeProperties { tries }, Event::Properties(r)) => self.on_resume_properties(tries, r),
            (Phase::ResumePause { tries }, Event::Paused) => {
                self.phase = Phase::ResumeProperties { tries: tries + 1 };
                self.resume_properties_action()
            }
            (Phase::ResumePause { .. }, Event::Cancelled) => {
                let (tool, backup) = (self.tool().to_string(), self.backup_text());
                self.unknown(format!("the service stopped before {tool} could be read"), &backup, None)
            }
            (Phase::ResumeValue, Event::Value(r)) => self.on_resume_value(r),
            (Phase::ResumeState(v), Event::State(r)) => self.on_resume_state(v, r),
            (Phase::ResumeOldPersisted, Event::PersistedCopy(r)) => self.on_resume_old_persisted(r),
            (phase, event) => {
                self.phase = phase.clone();
                self.protocol(&format!("{event:?} does not answer the action of {phase:?}"))
            }
        }
    }

    // ---- helpers -------------------------------------------------------

    fn tool(&self) -> &str {
        &self.target.tool
    }

    fn task(&self) -> &str {
        &self.target.task
    }

    /// A shell that answers out of turn is a bug: nothing more is sent.
    fn protocol(&mut self, what: &str) -> Action {
        let message = format!("internal: the write-back shell broke the protocol ({what})");
        let resumed = self.interrupted.as_ref().is_some_and(|i| i.stage.write_may_have_happened());
        if resumed || self.report.stages.iter().any(|s| s.stage.write_may_have_happened()) {
            let backup = self.before.as_ref().map(|b| b.1.clone()).unwrap_or_default();
            self.unknown(message, &backup, None)
        } else {
            self.refuse(Cause::Internal, message)
        }
    }

    fn refuse(&mut self, cause: Cause, message: String) -> Action {
        self.notes.push(Note::Warn(format!("write-back refused ({}): {message}", cause.as_str())));
        self.report.holds = Holds::Old;
        self.report.outcome = WriteBackOutcome::Refused { cause, message };
        self.finish()
    }

    fn finish(&mut self) -> Action {
        self.warn_released();
        self.phase = Phase::Done;
        Action::Finish
    }

    fn record(
        &mut self,
        stage: Stage,
        ok: bool,
        detail: String,
        value: Option<String>,
        then: Then,
    ) -> Action {
        self.phase = Phase::Record(then);
        Action::Record(StageRecord { stage, ok, detail, value, at_ms: 0.0 })
    }

    fn write_action(&self, symbol: String, literal: String) -> Action {
        Action::Write { task: self.task().into(), module: self.module.clone(), symbol, literal }
    }

    fn persist_action(&self, how: Persist) -> Action {
        Action::Persist { task: self.task().into(), module: self.module.clone(), how }
    }

    fn read_persisted_action(&self, how: Persist) -> Action {
        Action::ReadPersisted { task: self.task().into(), module: self.module.clone(), how }
    }

    fn read_value(&self) -> Action {
        Action::ReadValue {
            task: self.task().into(),
            module: self.module.clone(),
            symbol: self.tool().into(),
        }
    }

    fn parse_value(&self, r: Result<String, RwsError>) -> Result<(ToolData, String), ValueError> {
        let text = r?;
        match ToolData::parse(&text) {
            Ok(t) => Ok((t, text)),
            Err(cause) => {
                Err(ValueError::NotTooldata { tool: self.tool().to_string(), text, cause: Box::new(cause) })
            }
        }
    }

    fn release(&mut self, after: After) -> Action {
        self.phase = Phase::Release { tries: 1, after };
        Action::Release
    }

    fn new_text(&self) -> String {
        self.report.new.clone().unwrap_or_default()
    }

    fn backup_text(&self) -> String {
        self.before.as_ref().map(|b| b.1.clone()).unwrap_or_default()
    }

    fn is_backup(&self, v: &ToolData) -> bool {
        self.before.as_ref().is_some_and(|(b, _)| same_at_controller_precision(v, b))
    }

    /// The tool holds a value that is neither the backup nor the value
    /// sent, read when this session did not hold mastership: someone else
    /// (a technician at the FlexPendant, another program) set it since. It
    /// is kept — never overwritten with the backup — and the operator is
    /// told all three values (the rule a resumed machine follows too, [`Machine::resume`]).
    fn changed_by_someone_else(&mut self, v: &ToolData, when: String) -> Action {
        let (backup, new) = (self.backup_text(), self.new_text());
        let tool = self.tool().to_string();
        let message = format!(
            "{when} {tool} holds {v}, neither the value written ({new}) nor the backup ({backup}): changed by \
             someone else since the write; kept as it is, nothing written over it"
        );
        self.unknown(message, &backup, Some(v));
        self.report.changed_by_other = Some(v.to_string());
        self.record(
            Stage::ReadBack,
            false,
            "changed by someone else".into(),
            Some(v.to_string()),
            Then::Finish,
        )
    }

    /// A read-back that is not the value sent: recorded, and the failure's words.
    fn differs(&mut self, read: &ToolData, then: Then) -> Action {
        self.failure =
            Some(format!("read-back differs: wrote {}, the controller holds {read}", self.new_text()));
        self.record(
            Stage::ReadBack,
            false,
            "differs from the value written".into(),
            Some(read.to_string()),
            then,
        )
    }

    fn warn_released(&mut self) {
        if let Err(e) = std::mem::replace(&mut self.released, Ok(())) {
            self.notes.push(Note::Warn(e.to_string()));
        }
    }

    // ---- before anything is written ------------------------------------

    fn on_probed(&mut self, r: Result<(), RwsError>) -> Action {
        if let Err(e) = r {
            let (cause, what) = if crate::rws::error::not_rws(&e) {
                (
                    Cause::NotRws,
                    format!(
                        "{} does not answer as an ABB Robot Web Services controller ({e})",
                        self.report.controller
                    ),
                )
            } else {
                (Cause::Controller, format!("reading the controller's identity: {e}"))
            };
            return self.refuse(cause, what);
        }
        self.phase = Phase::Properties;
        Action::ReadProperties {
            task: self.task().into(),
            module: self.target.module.clone(),
            symbol: self.tool().into(),
        }
    }

    fn on_properties(&mut self, r: Result<Item, RwsError>) -> Action {
        let tool = self.tool().to_string();
        let props = match r {
            Ok(p) => p,
            Err(e) if is_unknown_symbol(&e) => {
                let place = self
                    .target
                    .module
                    .as_deref()
                    .map_or(self.task().to_string(), |m| format!("{}/{m}", self.task()));
                return self.refuse(
                    Cause::UnknownTool,
                    format!("no data {tool} in {place} on the controller ({e})"),
                );
            }
            Err(e) => {
                return self.refuse(Cause::Controller, format!("reading the properties of {tool}: {e}"))
            }
        };
        let symtyp = props.field("symtyp").unwrap_or("");
        let dattyp = props.field("dattyp").unwrap_or("");
        if !dattyp.eq_ignore_ascii_case("tooldata") {
            return self.refuse(Cause::NotTooldata, format!("{tool} is a {dattyp}, not a tooldata"));
        }
        if symtyp != "per" {
            let kind = match symtyp {
                "con" => "a CONST",
                "var" => "a VAR (its value is lost at the next program reset)",
                other => other,
            };
            return self
                .refuse(Cause::NotPers, format!("{tool} is {kind}; toolcal writes only PERS tooldata"));
        }
        if props.field("ro") == Some("TRUE") {
            return self.refuse(Cause::ReadOnly, format!("{tool} is read-only on the controller"));
        }
        let module = match (declaring_module(&props), &self.target.module) {
            (Some(m), Some(want)) if !m.eq_ignore_ascii_case(want) => {
                return self
                    .refuse(Cause::WrongModule, format!("{tool} is declared in module {m}, not {want}"));
            }
            (Some(m), _) => m.to_string(),
            (_, Some(want)) => want.clone(),
            _ => {
                return self.refuse(
                    Cause::Controller,
                    format!(
                    "the controller did not say which module declares {tool} (symburl {:?}); pass --module",
                    props.field("symburl")
                ),
                )
            }
        };
        // The module goes into RWS paths and file names too.
        if let Err(r) = gate::check_name("module", &module) {
            return self.refuse(r.cause(), r.to_string());
        }
        self.report.module = Some(module.clone());
        self.module = module;
        self.phase = Phase::State;
        Action::ReadState
    }

    fn on_state(&mut self, r: Result<ControllerState, RwsError>) -> Action {
        match r {
            Ok(s) => self.state = Some(s),
            Err(e) => return self.refuse(Cause::Controller, format!("reading the controller state: {e}")),
        }
        self.phase = Phase::ReadBefore;
        self.read_value()
    }

    /// The backup, recorded before anything is written. It is the
    /// controller's own literal, kept verbatim: writing it back restores
    /// exactly what was there.
    fn on_read_before(&mut self, r: Result<String, RwsError>) -> Action {
        let (before, text) = match self.parse_value(r) {
            Ok(v) => v,
            Err(e) => return self.refuse(Cause::Controller, format!("reading {}: {e}", self.tool())),
        };
        self.report.before = Some(text.clone());
        self.before = Some((before, text.clone()));
        let place = format!("{}/{}/{}", self.task(), self.module, self.tool());
        self.record(Stage::ReadBefore, true, place, Some(text), Then::Decide)
    }

    /// The new value is the current one with the proposed `tframe`
    /// ([`Proposal::apply_to`]); the gate decides on the value as it will be sent and
    /// the change from the value as read.
    fn decide(&mut self) -> Action {
        let Some((before, before_text)) = self.before.clone() else {
            return self.protocol("no value read before");
        };
        let proposal = Proposal {
            calibrated_for: self.calibrated_for.as_deref(),
            tooldata: self.calibrated,
            position_only: self.position_only,
        };
        let applied = proposal.apply_to(&before);
        let new_text = applied.after.to_string();
        // What the controller is sent: the read-back is compared with this,
        // not with `applied.after` (the text re-picks the quaternion's last
        // digit so that it stays normalised, rapid::number::format_orient).
        let sent = match ToolData::parse(&new_text) {
            Ok(t) => t,
            Err(e) => {
                return self
                    .refuse(Cause::Internal, format!("the new value {new_text:?} does not parse: {e}"))
            }
        };
        self.report.new = Some(new_text.clone());
        self.report.diff = applied.diff.clone();
        let (dp, da) = applied.change_from_current;
        let change = Change { position_mm: dp, angle_deg: da };
        self.report.change_from_current = Some(change);
        self.report.change_digest = Some(gate::change_digest(&before_text, &new_text));
        // The value as applied, before printing: the printer keeps a
        // quaternion normalised, so a non-unit `tload.aom` read from the
        // controller is refused here rather than normalised in silence.
        match gate::decide((&before_text, &new_text), &applied.after, change, &self.policy.gate()) {
            Ok(d) if d.beyond_bounds => self.notes.push(Note::Warn(format!(
                "writing a change beyond the bounds ({dp:.3} mm, {da:.3}°): allowed by the policy or an approval"
            ))),
            Ok(_) => {}
            Err(r) => return self.refuse(r.cause(), r.to_string()),
        }
        self.sent = Some(sent);
        if self.policy.dry_run {
            self.report.outcome = WriteBackOutcome::DryRun;
            return self.finish();
        }
        // The controller state the policy allows.
        let s = self.state.clone().unwrap_or(ControllerState {
            opmode: String::new(),
            execution: String::new(),
            ctrlstate: String::new(),
        });
        let running = s.execution == "running";
        if running && !self.policy.allow_running {
            return self.refuse(
                Cause::ControllerState,
                "RAPID is running; stop it, or allow writing while running (the value is then not synced into the module)"
                    .into(),
            );
        }
        if s.ctrlstate == "motoron" && !self.policy.allow_motors_on {
            return self
                .refuse(Cause::ControllerState, "the motors are on and the policy requires them off".into());
        }
        self.persist = self.persist_for(running);
        if s.opmode != "AUTO" {
            if !self.policy.allow_manual {
                return self.refuse(
                    Cause::ControllerState,
                    format!("the controller is in {}; the policy writes in AUTO only", s.opmode),
                );
            }
            self.phase = Phase::Rmmp;
            return Action::RequestRmmp {
                polls: self.policy.rmmp_polls,
                interval: self.policy.rmmp_interval,
            };
        }
        self.keep_backup()
    }

    /// How a value is persisted on this controller, RAPID running or not.
    fn persist_for(&self, running: bool) -> Persist {
        if running {
            Persist::Skip(
                "not persisted: RAPID is running (set-syncpers and module save wait for a stopped task)"
                    .into(),
            )
        } else if self.dialect == Dialect::Rws2 {
            Persist::Save {
                dir: self.policy.save_dir.clone().unwrap_or_else(|| self.dialect.home().into()),
                name: format!("{}.modx", self.module),
            }
        } else {
            Persist::SyncPers
        }
    }

    fn on_rmmp(&mut self, r: Result<String, RwsError>) -> Action {
        let opmode = self.state.as_ref().map(|s| s.opmode.clone()).unwrap_or_default();
        match r {
            Ok(s) if s == "GRANTED" => self.keep_backup(),
            Ok(s) if s == "DENIED" => self
                .refuse(Cause::RmmpDenied, format!("{opmode}: the operator denied RMMP at the FlexPendant")),
            Ok(s) => self.refuse(
                Cause::RmmpUnanswered,
                format!("{opmode}: RMMP was not answered at the FlexPendant (last status {s:?})"),
            ),
            // RobotWare 8 has no RMMP over RWS: a remote client writes in
            // MANUAL only after the operator grants it write access on the
            // FlexPendant (rws.md §19).
            Err(RwsError::Unsupported { .. }) => self.refuse(
                Cause::WriteAccess,
                format!(
                    "{opmode} on RobotWare 8 (RWS 2.0): on the FlexPendant grant this client write access \
                     (Settings › Write access / the request prompt), or switch to AUTO, then run it again"
                ),
            ),
            Err(e) => self.refuse(Cause::Controller, format!("requesting RMMP: {e}")),
        }
    }

    fn keep_backup(&mut self) -> Action {
        let Some((before, _)) = self.before.clone() else {
            return self.protocol("no value read before");
        };
        self.phase = Phase::Backup;
        Action::KeepBackup { module: self.module.clone(), value: before }
    }

    fn on_backup(&mut self, r: Result<Option<String>, KeepError>) -> Action {
        match r {
            Ok(path) => self.report.backup_file = path,
            Err(e) => {
                return self.refuse(Cause::Audit, format!("the backup module could not be written: {e}"))
            }
        }
        let prev = format!("{}Prev", self.tool());
        if gate::check_name("tool", &prev).is_err() {
            // No RAPID data can have that name (longer than 32): no Prev.
            return self
                .on_prev_properties(Err(RwsError::Unsupported { what: format!("a PERS named {prev}") }));
        }
        self.phase = Phase::PrevProperties;
        Action::ReadProperties { task: self.task().into(), module: Some(self.module.clone()), symbol: prev }
    }

    /// What is about to be sent is recorded before it is: a service that
    /// dies between here and the read-back settles the write from this
    /// record (the backup and the new value), never by guessing.
    fn on_prev_properties(&mut self, r: Result<Item, RwsError>) -> Action {
        self.prev_ok = match r {
            Ok(p) => {
                p.field("symtyp") == Some("per")
                    && p.field("dattyp").is_some_and(|d| d.eq_ignore_ascii_case("tooldata"))
            }
            Err(_) => false,
        };
        let place = format!("{}/{}/{}", self.task(), self.module, self.tool());
        let new = self.new_text();
        self.record(Stage::Writing, true, place, Some(new), Then::Mastership)
    }

    fn on_mastership(&mut self, again: bool, r: Result<(), RwsError>) -> Action {
        match r {
            Err(e) => {
                let cause = if matches!(e, RwsError::Controller { code: MASTERSHIP_HELD, .. }) {
                    "mastership is held by another client or the FlexPendant"
                } else {
                    "mastership was refused"
                };
                self.release(After::Refuse(Cause::ControllerState, format!("{cause}: {e}")))
            }
            Ok(()) => {
                self.phase = Phase::MastershipHeld { again };
                Action::ReadMastership
            }
        }
    }

    /// The session was renewed inside the mastership span (rws.md §2.3:
    /// mastership belongs to the session that asked for it): nothing was
    /// sent. Mastership is asked for again on the new session and the
    /// interrupted write or persist resumed, once; a second renewal refuses.
    fn on_session_renewed(&mut self, phase: Phase) -> Action {
        if self.renewed {
            return self.release(After::Refuse(
                Cause::ControllerState,
                "the RWS session was renewed twice inside the mastership span (the controller keeps ending \
                 it): nothing more is written"
                    .into(),
            ));
        }
        self.renewed = true;
        self.notes.push(Note::Warn(format!(
            "the RWS session was renewed (re-authenticated) inside the mastership span, before {phase:?}: \
             the new session holds no mastership; asking for it again"
        )));
        self.resume = Some(phase);
        self.phase = Phase::Mastership { again: true };
        Action::RequestMastership
    }

    /// Mastership granted is confirmed before any write: a controller that
    /// ties it to the connection (RW6) drops it when a kept-alive
    /// connection closes, and a re-authenticated session never held it
    /// (rws.md §2.3, §19.1). Lost once, it is asked for once more.
    fn on_mastership_held(&mut self, again: bool, r: Result<Mastership, RwsError>) -> Action {
        match r {
            Ok(m) if m.held_by_me => match self.resume.take() {
                Some(Phase::Write) => self.write_tool(),
                Some(Phase::Persist) => {
                    self.phase = Phase::Persist;
                    self.persist_action(self.persist.clone())
                }
                _ => self.write_prev_or_tool(),
            },
            Ok(m) if !again => {
                self.notes.push(Note::Warn(format!(
                    "mastership was granted but is not held by this session (mastership {:?}); asking again",
                    m.mastership
                )));
                self.phase = Phase::Mastership { again: true };
                Action::RequestMastership
            }
            Ok(m) => self.release(After::Refuse(
                Cause::ControllerState,
                format!(
                    "mastership was granted twice and lost both times before the write (mastership {:?}): another \
                     client or the connection took it",
                    m.mastership
                ),
            )),
            Err(e) => {
                self.release(After::Refuse(Cause::Controller, format!("confirming mastership before the write: {e}")))
            }
        }
    }

    fn write_prev_or_tool(&mut self) -> Action {
        if self.prev_ok {
            self.phase = Phase::WritePrev;
            return self.write_action(format!("{}Prev", self.tool()), self.backup_text());
        }
        self.write_tool()
    }

    fn on_write_prev(&mut self, r: Result<(), RwsError>) -> Action {
        let prev = format!("{}Prev", self.tool());
        match r {
            Ok(()) => self.report.prev_symbol = Some(prev),
            Err(e) => self.notes.push(Note::Warn(format!(
                "the backup PERS {prev} could not be written ({e}); continuing with the backup file"
            ))),
        }
        self.write_tool()
    }

    fn write_tool(&mut self) -> Action {
        self.phase = Phase::Write;
        self.write_action(self.tool().into(), self.new_text())
    }

    // ---- the write and its fate -----------------------------------------

    fn on_write(&mut self, r: Result<(), RwsError>) -> Action {
        let place = format!("{}/{}/{}", self.task(), self.module, self.tool());
        match r {
            Ok(()) => {
                self.report.written = true;
                let new = self.new_text();
                self.record(Stage::Written, true, place, Some(new), Then::CheckWritten)
            }
            Err(e) if certainly_not_applied(&e) => self.record(
                Stage::Written,
                false,
                e.to_string(),
                None,
                Then::Release(After::SettleNotWritten(e.to_string())),
            ),
            // The answer was lost: read, never resend.
            Err(e) => self.record(
                Stage::Written,
                false,
                format!("answer lost: {e}"),
                None,
                Then::Release(After::LostAnswer(e.to_string())),
            ),
        }
    }

    fn on_recorded(&mut self, then: Then, r: Result<(), KeepError>) -> Action {
        match then {
            Then::Decide => match r {
                Ok(()) => self.decide(),
                Err(e) => self.refuse(Cause::Audit, format!("the backup could not be recorded: {e}")),
            },
            Then::Mastership => match r {
                Ok(()) => {
                    self.phase = Phase::Mastership { again: false };
                    Action::RequestMastership
                }
                Err(e) => self
                    .refuse(Cause::Audit, format!("the write could not be recorded before it was sent: {e}")),
            },
            // The value is checked while this session still holds
            // mastership and before it is persisted: a controller that
            // stored something else is rolled back before the module file
            // holds the wrong value and before another client can take
            // mastership away (found by the soak: the pendant took
            // mastership at `set-syncpers`, and the rollback of an altered
            // value could not write). A read that fails here is settled by
            // the read-back after persisting.
            Then::CheckWritten => match r {
                Ok(()) => {
                    self.phase = Phase::CheckWritten;
                    self.read_value()
                }
                Err(e) => {
                    self.failure = Some(format!("the write could not be recorded: {e}"));
                    self.release(After::WriteSpan)
                }
            },
            Then::Persisted => {
                if let Err(e) = r {
                    self.failure.get_or_insert(format!("persistence could not be recorded: {e}"));
                }
                self.release(After::WriteSpan)
            }
            Then::Release(after) => self.release(after),
            Then::TcpCheck => self.tcp_check_start(),
            Then::Verify => self.verify_or_rollback(),
            Then::Rollback => self.rollback_start(),
            Then::Finish => self.finish(),
        }
    }

    fn on_check_written(&mut self, r: Result<String, RwsError>) -> Action {
        if let (Ok((v, _)), Some(sent)) = (self.parse_value(r), self.sent) {
            if !same_at_controller_precision(&v, &sent) {
                return self.differs(&v, Then::Release(After::WriteSpan));
            }
        }
        self.phase = Phase::Persist;
        match &self.persist {
            Persist::Skip(why) => {
                let why = why.clone();
                self.report.persisted = Some(why.clone());
                self.record(Stage::Persisted, false, why, None, Then::Persisted)
            }
            how => self.persist_action(how.clone()),
        }
    }

    fn on_persist(&mut self, r: Result<(), RwsError>) -> Action {
        match r {
            Ok(()) => {
                let how = self.persist.describe(self.task(), &self.module);
                self.report.persisted = Some(how.clone());
                self.record(Stage::Persisted, true, how, None, Then::Persisted)
            }
            Err(e) => {
                self.failure = Some(format!("persisting {} failed: {e}", self.module));
                self.record(Stage::Persisted, false, e.to_string(), None, Then::Release(After::WriteSpan))
            }
        }
    }

    fn on_release(&mut self, tries: u32, after: After, r: Result<(), RwsError>) -> Action {
        match r {
            Ok(()) => self.released(Ok(()), after),
            Err(e) => {
                self.phase = Phase::ReleaseCheck { tries, after, error: e.to_string() };
                Action::ReadMastership
            }
        }
    }

    /// A release that failed is checked by reading who holds mastership.
    fn on_release_check(
        &mut self,
        tries: u32,
        after: After,
        error: String,
        r: Result<Mastership, RwsError>,
    ) -> Action {
        if matches!(r, Ok(Mastership { held_by_me: false, .. })) {
            return self.released(Ok(()), after);
        }
        if tries < RELEASE_ATTEMPTS {
            self.phase = Phase::Release { tries: tries + 1, after };
            return Action::Release;
        }
        self.released(Err(MaybeHeld { last: error }), after)
    }

    fn released(&mut self, r: Result<(), MaybeHeld>, after: After) -> Action {
        match after {
            // A resumed machine asks for mastership only to persist a value
            // the controller already holds: not getting it is a failure
            // after the write, and rolls back (which says what it holds).
            After::Refuse(_, message) if self.interrupted.is_some() => {
                self.released = r;
                self.failure = Some(format!("persisting after the interruption: {message}"));
                self.rollback_start()
            }
            After::Refuse(cause, message) => {
                if let Err(e) = r {
                    self.notes.push(Note::Warn(e.to_string()));
                }
                self.refuse(cause, message)
            }
            After::SettleNotWritten(why) => {
                self.released = r;
                self.phase = Phase::SettleNotWritten(why);
                self.read_value()
            }
            After::LostAnswer(e) => {
                self.released = r;
                self.phase = Phase::LostAnswer(e);
                self.read_value()
            }
            After::WriteSpan => {
                self.released = r;
                if self.failure.is_some() {
                    return self.rollback_start();
                }
                self.phase = Phase::ReadBack;
                self.read_value()
            }
            After::RollbackRead => {
                if let Err(e) = r {
                    self.released = Err(e);
                }
                self.phase = Phase::RbRead;
                self.read_value()
            }
        }
    }

    fn on_read_back(&mut self, r: Result<String, RwsError>) -> Action {
        let Some(sent) = self.sent else { return self.protocol("nothing sent") };
        match self.parse_value(r) {
            Ok((v, _)) if same_at_controller_precision(&v, &sent) => match &self.persist {
                Persist::Skip(_) => self.read_back_ok(&v),
                how => {
                    let how = how.clone();
                    self.phase = Phase::ReadPersisted(v);
                    self.read_persisted_action(how)
                }
            },
            // After the release another client may have written: a value
            // that is neither ours nor the backup is theirs, and kept.
            Ok((v, _)) if !self.is_backup(&v) => {
                self.changed_by_someone_else(&v, "the read-back after the write".into())
            }
            Ok((v, _)) => self.differs(&v, Then::Rollback),
            Err(e) => {
                self.failure = Some(format!("the read-back failed: {e}"));
                self.record(Stage::ReadBack, false, e.to_string(), None, Then::Rollback)
            }
        }
    }

    fn on_read_persisted(&mut self, v: ToolData, r: Result<String, RwsError>) -> Action {
        let Some(sent) = self.sent else { return self.protocol("nothing sent") };
        let module = self.module.clone();
        match persisted_value(r, self.tool()) {
            Ok(p) if !same_at_controller_precision(&p, &sent) => {
                self.failure = Some(format!("the persisted {module} holds {p}, not the value written"));
                self.rollback_start()
            }
            Err(e) => {
                self.failure = Some(format!("the persisted {module} cannot be checked: {e}"));
                self.rollback_start()
            }
            Ok(_) => self.read_back_ok(&v),
        }
    }

    fn read_back_ok(&mut self, v: &ToolData) -> Action {
        self.record(
            Stage::ReadBack,
            true,
            "equal at the controller's precision".into(),
            Some(v.to_string()),
            Then::TcpCheck,
        )
    }

    /// The controller's own reading of the new TCP. A stationary tool
    /// (robhold FALSE) has no flange TCP to compare: its tframe is in
    /// world coordinates.
    fn tcp_check_start(&mut self) -> Action {
        let Some(sent) = self.sent else { return self.protocol("nothing sent") };
        if !sent.robhold {
            return self.record(
                Stage::TcpCheck,
                true,
                "skipped: a stationary tool (robhold FALSE)".into(),
                None,
                Then::Verify,
            );
        }
        self.phase = Phase::TcpCheck;
        Action::ReadTcp {
            mechunit: mechunit_of(self.task(), &self.policy.mechunit),
            tool: self.tool().into(),
        }
    }

    fn on_tcp(&mut self, r: Result<TcpReading, RwsError>) -> Action {
        let Some(sent) = self.sent else { return self.protocol("nothing sent") };
        let tool = self.tool().to_string();
        match r
            .map_err(|e| e.to_string())
            .and_then(|reading| tcp_check(&reading, &sent, &tool).map_err(|e| e.to_string()))
        {
            Ok(c) => {
                let ok = c.position_mm <= TCP_CHECK_MM && c.angle_deg <= TCP_CHECK_DEG;
                let detail = format!(
                    "robtarget with {tool}: {:.4} mm, {:.5}° from the flange pose composed with the new tframe \
                     (active tool {})",
                    c.position_mm,
                    c.angle_deg,
                    c.active_tool.as_deref().unwrap_or("?")
                );
                if !ok {
                    self.failure = Some(format!(
                        "the controller reads {tool} otherwise than toolcal (a frame or quaternion convention): \
                         {detail}, above {TCP_CHECK_MM} mm / {TCP_CHECK_DEG}°"
                    ));
                }
                self.report.tcp_check = Some(c);
                self.record(Stage::TcpCheck, ok, detail, None, Then::Verify)
            }
            Err(e) => {
                self.failure = Some(format!("the controller's TCP with {tool} could not be checked: {e}"));
                self.record(Stage::TcpCheck, false, e, None, Then::Verify)
            }
        }
    }

    fn verify_or_rollback(&mut self) -> Action {
        if self.failure.is_some() {
            return self.rollback_start();
        }
        self.warn_released();
        self.report.verified = true;
        self.report.holds = Holds::New;
        self.report.outcome = WriteBackOutcome::Verified;
        self.notes.push(Note::Info(format!("{} written and verified", self.tool())));
        self.finish()
    }

    fn on_settle_not_written(&mut self, why: String, r: Result<String, RwsError>) -> Action {
        let Some((before, backup)) = self.before.clone() else {
            return self.protocol("no value read before");
        };
        let tool = self.tool().to_string();
        match self.parse_value(r) {
            Ok((v, _)) if same_at_controller_precision(&v, &before) => {
                self.warn_released();
                self.notes.push(Note::Warn(format!("write-back of {tool} did not happen: {why}")));
                self.report.holds = Holds::Old;
                self.report.outcome = WriteBackOutcome::NotWritten { message: why };
                self.record(
                    Stage::ReadBack,
                    true,
                    "the old value, unchanged".into(),
                    Some(v.to_string()),
                    Then::Finish,
                )
            }
            Ok((v, _)) => {
                self.unknown(format!("{why}, yet {tool} now holds {v}, not the old value"), &backup, Some(&v))
            }
            Err(e) => self.unknown(format!("{why}, and {tool} cannot be read back ({e})"), &backup, None),
        }
    }

    fn on_lost_answer(&mut self, e: String, r: Result<String, RwsError>) -> Action {
        let Some((before, backup)) = self.before.clone() else {
            return self.protocol("no value read before");
        };
        let Some(sent) = self.sent else { return self.protocol("nothing sent") };
        let tool = self.tool().to_string();
        match self.parse_value(r) {
            Ok((v, _)) if same_at_controller_precision(&v, &before) => {
                let why = format!("the write's answer was lost ({e}) and it was not applied");
                self.on_settle_not_written(why, Ok(v.to_string()))
            }
            Ok((v, _)) if same_at_controller_precision(&v, &sent) => {
                self.report.written = true;
                self.failure = Some(format!(
                    "the write's answer was lost ({e}); the controller holds the new value, unpersisted"
                ));
                self.rollback_start()
            }
            Ok((v, _)) => {
                self.changed_by_someone_else(&v, format!("the write's answer was lost ({e}), and then"))
            }
            Err(r) => self.unknown(
                format!("the write's answer was lost ({e}) and {tool} cannot be read ({r})"),
                &backup,
                None,
            ),
        }
    }

    // ---- resumed after an interruption ---------------------------------

    fn resume_start(&mut self) -> Action {
        let Some(i) = self.interrupted.clone() else { return self.protocol("resumed without a journal") };
        let tool = self.tool().to_string();
        if !i.stage.write_may_have_happened() {
            // The `writing` record comes before anything is sent.
            self.report.holds = Holds::Old;
            self.report.outcome = WriteBackOutcome::NotWritten {
                message: format!("interrupted at {}, before anything was sent to {tool}", i.stage),
            };
            return self.finish();
        }
        if self.before.is_none() {
            let m = format!("interrupted at {}; the journaled backup {:?} does not parse", i.stage, i.before);
            return self.unknown(m, &i.before, None);
        }
        // The names go into RWS paths; the value was gated when it was sent.
        let names = gate::check_name("tool", &tool)
            .and_then(|()| gate::check_name("task", self.task()))
            .and_then(|()| self.target.module.as_deref().map_or(Ok(()), |m| gate::check_name("module", m)));
        if let Err(r) = names {
            let backup = self.backup_text();
            return self.unknown(format!("the journaled write cannot be resumed: {r}"), &backup, None);
        }
        self.notes.push(Note::Warn(format!(
            "resuming the write-back of {tool} interrupted at {}: reading what the controller holds",
            i.stage
        )));
        self.phase = Phase::ResumeProperties { tries: 1 };
        self.resume_properties_action()
    }

    fn resume_properties_action(&self) -> Action {
        Action::ReadProperties {
            task: self.task().into(),
            module: self.target.module.clone(),
            symbol: self.tool().into(),
        }
    }

    /// Which module declares the tool (the value and the persisted copy are
    /// read there); a controller still starting is asked again.
    fn on_resume_properties(&mut self, tries: u32, r: Result<Item, RwsError>) -> Action {
        let (tool, backup) = (self.tool().to_string(), self.backup_text());
        let props = match r {
            Ok(p) => p,
            Err(e) if tries < self.reads.0 && !is_unknown_symbol(&e) => {
                self.phase = Phase::ResumePause { tries };
                return Action::Pause(self.reads.1);
            }
            Err(e) => return self.unknown(format!("{tool} cannot be read ({e})"), &backup, None),
        };
        let module = match (declaring_module(&props), &self.target.module) {
            (Some(m), _) => m.to_string(),
            (_, Some(want)) => want.clone(),
            _ => {
                return self.unknown(
                    format!("the controller did not say which module declares {tool}"),
                    &backup,
                    None,
                )
            }
        };
        if let Err(r) = gate::check_name("module", &module) {
            return self.unknown(r.to_string(), &backup, None);
        }
        self.report.module = Some(module.clone());
        self.module = module;
        self.phase = Phase::ResumeValue;
        self.read_value()
    }

    fn on_resume_value(&mut self, r: Result<String, RwsError>) -> Action {
        let backup = self.backup_text();
        let v = match self.parse_value(r) {
            Ok((v, _)) => v,
            Err(e) => return self.unknown(format!("{} cannot be read ({e})", self.tool()), &backup, None),
        };
        let ours = self.sent.is_some_and(|s| same_at_controller_precision(&v, &s));
        if !ours && !self.is_backup(&v) {
            if self.sent.is_none() {
                let m = format!("{} holds {v}, and the value being written was not journaled", self.tool());
                return self.unknown(m, &backup, Some(&v));
            }
            return self.changed_by_someone_else(&v, "after the interruption,".into());
        }
        // The state decides how the value is persisted, and so which copy
        // the uninterrupted machine would have checked.
        self.phase = Phase::ResumeState(v);
        Action::ReadState
    }

    fn on_resume_state(&mut self, v: ToolData, r: Result<ControllerState, RwsError>) -> Action {
        let (tool, backup) = (self.tool().to_string(), self.backup_text());
        match r {
            Ok(s) => {
                self.persist = self.persist_for(s.execution == "running");
                self.state = Some(s);
            }
            Err(e) => {
                let m = format!("{tool} holds {v}, and the controller state cannot be read ({e})");
                return self.unknown(m, &backup, Some(&v));
            }
        }
        let stage = self.interrupted.as_ref().map_or(Stage::Writing, |i| i.stage);
        if self.sent.is_some_and(|s| same_at_controller_precision(&v, &s)) {
            // The write was applied. Where the interrupted machine stood
            // between the write and its persist (or persisted under a state
            // that is not this one), the module copy is made to hold it now —
            // `set-syncpers` or the save sends no value — under mastership,
            // and the machine goes on from its own persist: release, read
            // back, the persisted copy, the TCP check.
            self.report.written = true;
            if let Persist::Skip(why) = &self.persist {
                // As the uninterrupted machine says: not persisted here.
                self.report.persisted = Some(why.clone());
                return self.on_read_back(Ok(v.to_string()));
            }
            self.resume = Some(Phase::Persist);
            self.phase = Phase::Mastership { again: false };
            return Action::RequestMastership;
        }
        // The backup. Only a write-back that got as far as persisting can
        // have left the new value in the module copy (a rollback
        // interrupted before its own persist).
        let persisted_once =
            matches!(stage, Stage::Persisted | Stage::ReadBack | Stage::TcpCheck | Stage::RolledBack);
        match &self.persist {
            _ if !persisted_once => self.resume_not_written(&v),
            // RAPID runs now: the copy cannot be persisted again, but it can
            // be read where it was persisted (as a stopped task is), so a
            // module that still holds the new value is named, not passed
            // over (a review found it was).
            Persist::Skip(_) => {
                let how = self.persist_for(false);
                self.phase = Phase::ResumeOldPersisted;
                self.read_persisted_action(how)
            }
            how => {
                let how = how.clone();
                self.phase = Phase::ResumeOldPersisted;
                self.read_persisted_action(how)
            }
        }
    }

    /// The tool holds the backup; so must its persisted copy, or the
    /// rollback makes it so.
    fn on_resume_old_persisted(&mut self, r: Result<String, RwsError>) -> Action {
        let Some((before, _)) = self.before.clone() else { return self.protocol("no backup") };
        let module = self.module.clone();
        match persisted_value(r, self.tool()) {
            Ok(p) if same_at_controller_precision(&p, &before) => self.resume_not_written(&before),
            Ok(p) if matches!(self.persist, Persist::Skip(_)) => {
                let (tool, backup) = (self.tool().to_string(), self.backup_text());
                let m = format!(
                    "{tool} holds the old value, but the persisted {module} holds {p}, and RAPID is running, so it \
                     cannot be persisted now: {}",
                    save_at_pendant(&module)
                );
                self.unknown(m, &backup, Some(&before))
            }
            Ok(p) => {
                self.failure = Some(format!(
                    "after the interruption the persisted {module} holds {p}, not the value the tool holds"
                ));
                self.rollback_start()
            }
            // The tool holds the backup (read): that stands; the copy is
            // named for the operator, not taken for a doubt about the tool.
            Err(e) => {
                self.notes.push(Note::Warn(format!(
                    "{} holds the old value; the persisted {module} could not be checked ({e})",
                    self.tool()
                )));
                self.resume_not_written(&before)
            }
        }
    }

    fn resume_not_written(&mut self, v: &ToolData) -> Action {
        let stage = self.interrupted.as_ref().map_or(Stage::Writing, |i| i.stage);
        let why = format!("interrupted at {stage}; {} holds the old value, nothing to restore", self.tool());
        self.on_settle_not_written(why, Ok(v.to_string()))
    }

    // ---- rollback -------------------------------------------------------

    fn rollback_start(&mut self) -> Action {
        let why = self.failure.clone().unwrap_or_default();
        self.notes.push(Note::Warn(format!("rolling back {}: {why}", self.tool())));
        self.rollback = Rollback { why, ..Rollback::default() };
        self.rb_attempt()
    }

    fn rb_attempt(&mut self) -> Action {
        self.rollback.problem = None;
        self.phase = Phase::RbMastership;
        Action::RequestMastership
    }

    fn on_rb_mastership(&mut self, r: Result<(), RwsError>) -> Action {
        match r {
            Err(e) => {
                self.rollback.problem = Some(format!("mastership for the rollback: {e}"));
                self.release(After::RollbackRead)
            }
            Ok(()) => {
                self.phase = Phase::RbWrite;
                self.write_action(self.tool().into(), self.backup_text())
            }
        }
    }

    fn on_rb_write(&mut self, r: Result<(), RwsError>) -> Action {
        match r {
            Ok(()) => match &self.persist {
                Persist::Skip(_) => self.release(After::RollbackRead),
                how => {
                    let how = how.clone();
                    self.phase = Phase::RbPersist;
                    self.persist_action(how)
                }
            },
            // Settled by reading below, not by sending again.
            Err(e) => {
                self.rollback.problem = Some(format!("writing the backup: {e}"));
                self.release(After::RollbackRead)
            }
        }
    }

    fn on_rb_read(&mut self, r: Result<String, RwsError>) -> Action {
        self.rollback.value = Some(self.parse_value(r).map(|(v, _)| v));
        self.rollback.persisted = None;
        // A resumed machine under a running task rolls back without
        // persisting, but the interrupted run may have persisted the new
        // value while the task was stopped: that copy is read where it was
        // kept, so a restored tool over a module still holding the new value
        // ends unknown, not rolled back.
        let persisted_before = self.interrupted.as_ref().is_some_and(|i| i.stage.write_may_have_happened());
        match &self.persist {
            Persist::Skip(_) if persisted_before => {
                let how = self.persist_for(false);
                self.phase = Phase::RbReadPersisted;
                self.read_persisted_action(how)
            }
            Persist::Skip(_) => self.rb_attempted(),
            how => {
                let how = how.clone();
                self.phase = Phase::RbReadPersisted;
                self.read_persisted_action(how)
            }
        }
    }

    fn rb_attempted(&mut self) -> Action {
        let Some((before, _)) = self.before.clone() else { return self.protocol("no value read before") };
        let rb = &self.rollback;
        let value_ok = matches!(&rb.value, Some(Ok(v)) if same_at_controller_precision(v, &before));
        let persisted_ok = match &rb.persisted {
            None => true,
            Some(Ok(p)) => same_at_controller_precision(p, &before),
            Some(Err(_)) => false,
        };
        self.rollback.attempt += 1;
        // Under a running task no attempt can persist: a restored tool over
        // a copy that is not the backup is concluded at once, not written
        // again into the running program.
        let futile = value_ok && matches!(self.persist, Persist::Skip(_));
        if (value_ok && persisted_ok) || futile || self.rollback.attempt >= ROLLBACK_ATTEMPTS {
            return self.rb_conclude(value_ok, persisted_ok);
        }
        // Another attempt writes the backup again. The read between attempts
        // comes after this session's own rollback write: a value that is
        // neither ours nor the backup is most likely that write stored
        // otherwise (the soak's `store_altered`), so it is written over;
        // a third party's change in that moment is not told apart (noted
        // in docs/RELIABILITY.md).
        self.phase = Phase::RbPause;
        Action::Pause(Duration::from_millis(100 << self.rollback.attempt))
    }

    fn rb_conclude(&mut self, value_ok: bool, persisted_ok: bool) -> Action {
        let backup = self.backup_text();
        let tool = self.tool().to_string();
        let module = self.module.clone();
        let rb = std::mem::take(&mut self.rollback);
        let why = rb.why.clone();
        let raw_problem = rb.problem.clone().unwrap_or_default();
        let problem = rb.problem.map(|p| format!(" ({p})")).unwrap_or_default();
        match rb.value {
            Some(Ok(v)) if value_ok && persisted_ok => {
                self.report.rolled_back = true;
                self.report.holds = Holds::Old;
                self.report.outcome = WriteBackOutcome::RolledBack { message: why.clone() };
                self.record(Stage::RolledBack, true, why, Some(v.to_string()), Then::Finish)
            }
            Some(Ok(v)) if value_ok => {
                let advice = if matches!(self.persist, Persist::Skip(_)) {
                    format!("; RAPID is running: {}", save_at_pendant(&module))
                } else {
                    String::new()
                };
                let m = format!(
                    "{why}; {tool} was restored but the persisted module {module} may still hold the new \
                     value{problem}{advice}"
                );
                self.unknown(m, &backup, Some(&v));
                self.record(
                    Stage::RolledBack,
                    false,
                    "value restored, module copy not".into(),
                    Some(v.to_string()),
                    Then::Finish,
                )
            }
            v => {
                let (now, read) = match v {
                    Some(Ok(v)) => (format!("holds {v}"), Some(v)),
                    Some(Err(e)) => (format!("cannot be read ({e})"), None),
                    None => ("was not read".to_string(), None),
                };
                self.unknown(
                    format!("{why}; the rollback did not verify: {tool} {now}{problem}"),
                    &backup,
                    read.as_ref(),
                );
                self.record(Stage::RolledBack, false, raw_problem, read.map(|v| v.to_string()), Then::Finish)
            }
        }
    }

    /// The outcome is not what was wanted and the write-back cannot say
    /// more than `message`. `read` is the tool's value as last read, if a
    /// read answered: when it is the value sent (or the backup), `holds`
    /// says so — that read verified it — and the operator is still asked
    /// to check, because the persisted module copy or the rollback did not
    /// verify.
    fn unknown(&mut self, message: String, backup: &str, read: Option<&ToolData>) -> Action {
        let tool = self.tool().to_string();
        let is = |text: &Option<String>| {
            let t = text.as_deref().and_then(|t| ToolData::parse(t).ok());
            matches!((read, t), (Some(r), Some(t)) if same_at_controller_precision(r, &t))
        };
        let holds = if is(&self.report.new) {
            Holds::New
        } else if is(&self.report.before) {
            Holds::Old
        } else {
            Holds::Unknown
        };
        let check = format!(
            "Check {tool} on the FlexPendant (Program Data › tooldata) before running the robot; the value before \
             this session was {backup}{}",
            self.report.backup_file.as_ref().map(|f| format!(" (backup module {f})")).unwrap_or_default()
        );
        self.notes.push(Note::Error(format!("write-back state of {tool} unknown ({holds}): {message}")));
        self.report.holds = holds;
        self.report.outcome = WriteBackOutcome::Unknown { message, check };
        self.finish()
    }
}

/// How an interrupted write was settled by reading the controller back.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "holds", content = "detail", rename_all = "snake_case")]
pub enum Settlement {
    /// The controller holds the new value (read back: verified); the literal read.
    New(String),
    /// It holds the backup; nothing to restore.
    Old,
    /// It holds neither the backup nor the value this session wrote (the
    /// literal it holds): someone else changed it since. Nothing is
    /// written: that value is kept, and the operator told both.
    Changed(String),
    /// It held the value sent, and a check after the interruption failed
    /// (the persisted copy, the controller's TCP): rolled back to the
    /// backup, verified; why.
    RolledBack(String),
    /// It could not be read, or the backup could not be restored: why.
    Unknown(String),
}

/// What the journal kept of a write-back that was interrupted (the process
/// killed, the session's task cancelled): enough for [`Machine::resume`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Interrupted {
    /// The last stage recorded.
    pub stage: Stage,
    /// The controller's value before (its own literal), from `read_before`.
    pub before: String,
    /// The value being written, from `writing`.
    pub new: Option<String>,
}

#[cfg(test)]
mod tests;
