//! Safe write-back of a calibrated tooldata over RWS (async shell over
//! [`RwsClient`]). The thesis leaves this as its first item of future work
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

use super::apply::{apply, same_at_controller_precision, Change, FieldChange, Retarget};
use super::gate::{self, Cause, Envelope, GatePolicy, Identity};
use crate::calibration::pipeline::Bounds;
use crate::rapid::module::parse_module;
use crate::rapid::{Record as _, ToolData};
use crate::rws::client::{RwsClient, RwsError};
use crate::rws::wire::Dialect;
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
    /// `new`, `old` or `unknown`: what the controller holds now.
    pub holds: String,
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
            WriteBackOutcome::Refused { cause: Cause::OutOfBounds, .. } => 3,
            WriteBackOutcome::Refused { .. } | WriteBackOutcome::NotWritten { .. } => 5,
            WriteBackOutcome::RolledBack { .. } => 6,
            WriteBackOutcome::Unknown { .. } => 7,
        }
    }
}

/// Where stages and the backup are recorded, durably, as they happen.
pub trait StageSink: Send {
    /// Record a stage (the session log, synced to disk).
    ///
    /// # Errors
    /// The record could not be written; before the write this stops the
    /// write-back, after it the write is rolled back.
    fn stage(&mut self, tool: &str, record: &StageRecord) -> Result<(), String>;

    /// Keep the backup: a module file a technician can load, and the log.
    /// Returns where the file went.
    ///
    /// # Errors
    /// The backup could not be kept; nothing is written then.
    fn backup(&mut self, tool: &str, module: &str, value: &ToolData) -> Result<Option<String>, String>;
}

/// Called at every stage after the log has it (the service's state
/// database follows the write this way: a crash after `writing` is settled
/// by reading the controller back). An error stops the write-back as a
/// failed record does.
#[derive(Clone)]
pub struct StageHook(pub std::sync::Arc<StageFn>);

/// What a [`StageHook`] calls.
pub type StageFn = dyn Fn(&StageRecord) -> Result<(), String> + Send + Sync;

impl std::fmt::Debug for StageHook {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("StageHook")
    }
}

/// A sink that keeps nothing (tests, dry runs of the library API).
#[derive(Debug, Default)]
pub struct NoSink;

impl StageSink for NoSink {
    fn stage(&mut self, _: &str, _: &StageRecord) -> Result<(), String> {
        Ok(())
    }
    fn backup(&mut self, _: &str, _: &str, _: &ToolData) -> Result<Option<String>, String> {
        Ok(None)
    }
}

/// Whether a failed request certainly did nothing: the controller answered
/// and refused. A lost or unreadable answer may hide an applied write.
fn certainly_not_applied(e: &RwsError) -> bool {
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
    matches!(e, RwsError::Controller { http_status: 404, .. } | RwsError::Http { status: 404, .. })
        || matches!(e, RwsError::Controller { code: -1073442816, .. })
}

struct Run<'a> {
    client: &'a RwsClient,
    // In a Mutex so that `Run` is Sync (a session's future must be Send to
    // run on the service's multi-thread runtime; an MCAP writer is not Sync).
    // Only `get_mut` is used: never locked, never contended.
    sink: std::sync::Mutex<&'a mut dyn StageSink>,
    report: WriteBackReport,
    started: Instant,
}

impl Run<'_> {
    fn refuse(mut self, cause: Cause, message: String) -> WriteBackReport {
        tracing::warn!(cause = cause.as_str(), "write-back refused: {message}");
        self.report.holds = "old".into();
        self.report.outcome = WriteBackOutcome::Refused { cause, message };
        self.report
    }

    fn refuse_by(self, r: &gate::Refusal) -> WriteBackReport {
        self.refuse(r.cause(), r.to_string())
    }

    fn stage(&mut self, stage: Stage, ok: bool, detail: String, value: Option<String>) -> Result<(), String> {
        let r = StageRecord { stage, ok, detail, value, at_ms: self.started.elapsed().as_secs_f64() * 1e3 };
        let tool = self.report.target.tool.clone();
        let result = match self.sink.get_mut() {
            Ok(s) => s.stage(&tool, &r),
            Err(p) => p.into_inner().stage(&tool, &r),
        };
        self.report.stages.push(r);
        result
    }

    /// A read-back that is not the value sent: recorded, and the failure's words.
    fn differs(&mut self, sent: &str, read: &ToolData) -> String {
        let _ = self.stage(
            Stage::ReadBack,
            false,
            "differs from the value written".into(),
            Some(read.to_string()),
        );
        format!("read-back differs: wrote {sent}, the controller holds {read}")
    }

    /// Read the tool's value, retrying a lost answer (reads are idempotent).
    async fn read(&self, task: &str, module: &str, tool: &str) -> Result<ToolData, String> {
        self.read_raw(task, module, tool).await.map(|(t, _)| t)
    }

    /// The value and the literal exactly as the controller returned it.
    async fn read_raw(&self, task: &str, module: &str, tool: &str) -> Result<(ToolData, String), String> {
        let mut last = String::new();
        for attempt in 0..3 {
            match self.client.symbol_value(task, Some(module), tool).await {
                Ok(text) => {
                    return ToolData::parse(&text)
                        .map(|t| (t, text.clone()))
                        .map_err(|e| format!("the controller's {tool} {text:?} is not a tooldata: {e}"))
                }
                Err(e) => last = e.to_string(),
            }
            tokio::time::sleep(Duration::from_millis(100 << attempt)).await;
        }
        Err(last)
    }

    /// Release mastership and make sure it is not held afterwards: the
    /// answer to a release can be lost, and a lost request leaves it held.
    async fn release(&self) -> Result<(), String> {
        let mut last = String::new();
        for _ in 0..3 {
            match self.client.release_mastership("rapid").await {
                Ok(()) => return Ok(()),
                Err(e) => last = e.to_string(),
            }
            match self.client.mastership("rapid").await {
                Ok(m) if !m.held_by_me => return Ok(()),
                Ok(_) | Err(_) => {}
            }
        }
        Err(format!("mastership may still be held by this session ({last}); logging out frees it"))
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

/// The mechanical unit of a task: `T_ROB2` → `ROB_2` (ABB's default
/// naming), else the policy's (`ROB_1`).
fn mechunit_of(task: &str, default: &str) -> String {
    match task.strip_prefix("T_ROB") {
        Some(n) if !n.is_empty() && n.chars().all(|c| c.is_ascii_digit()) => format!("ROB_{n}"),
        _ => default.to_string(),
    }
}

/// Read the flange pose and the robtarget with `tool`, and compare the
/// latter with the former composed with `sent`'s `tframe` (thesis Eq. 3.12:
/// base_from_tool = base_from_flange · flange_from_tool).
async fn controller_tcp(
    client: &RwsClient,
    mechunit: &str,
    tool: &str,
    sent: &ToolData,
) -> Result<TcpCheck, String> {
    use crate::rws::client::read_retried;
    use crate::rws::wire::Coordinate;
    let flange = read_retried(|| client.robtarget(mechunit, "tool0", "wobj0", Coordinate::Base))
        .await
        .map_err(|e| e.to_string())?;
    let with_tool = read_retried(|| client.robtarget(mechunit, tool, "wobj0", Coordinate::Base))
        .await
        .map_err(|e| e.to_string())?;
    let flange_from_tool =
        sent.tframe.to_iso().ok_or_else(|| format!("the tframe of {tool} has no usable rotation"))?;
    let expected = flange.to_iso() * flange_from_tool;
    let reported = with_tool.to_iso();
    let d = reported.translation.vector - expected.translation.vector;
    let angle = reported.rotation.angle_to(&expected.rotation).to_degrees();
    let active_tool =
        client.mechunit(mechunit, true).await.ok().and_then(|i| i.field("tool-name").map(str::to_string));
    let v = |i: &crate::math::Iso3| [i.translation.x, i.translation.y, i.translation.z];
    Ok(TcpCheck {
        reported_mm: v(&reported),
        expected_mm: v(&expected),
        position_mm: d.norm(),
        angle_deg: angle,
        active_tool,
    })
}

/// How a value is persisted on this controller.
#[derive(Debug, Clone)]
enum Persist {
    /// RWS 1.0 `set-syncpers` on the module.
    SyncPers,
    /// RWS 2.0: save the module as `dir/name`.
    Save { dir: String, name: String },
    /// Not persisted (RAPID running): the reason.
    Skip(String),
}

impl Persist {
    async fn run(&self, client: &RwsClient, task: &str, module: &str) -> Result<String, RwsError> {
        match self {
            Persist::SyncPers => {
                client.set_syncpers(task, module).await?;
                Ok(format!("set-syncpers on {task}/{module}"))
            }
            Persist::Save { dir, name } => {
                client.save_module(task, module, dir, name).await?;
                Ok(format!("module {module} saved as {dir}/{name}"))
            }
            Persist::Skip(why) => Ok(why.clone()),
        }
    }

    /// The persisted copy's value of `tool`, if this persistence leaves one to check.
    async fn read(
        &self,
        client: &RwsClient,
        task: &str,
        module: &str,
        tool: &str,
    ) -> Option<Result<ToolData, String>> {
        let text = match self {
            Persist::SyncPers => client.module_text(task, module).await.map_err(|e| e.to_string()),
            Persist::Save { dir, name } => client
                .download(&format!("{dir}/{name}"))
                .await
                .map(|b| String::from_utf8_lossy(&b).into_owned())
                .map_err(|e| e.to_string()),
            Persist::Skip(_) => return None,
        };
        Some(text.and_then(|t| {
            let m = parse_module(&t).map_err(|e| format!("the persisted module does not parse: {e}"))?;
            let d = m.find(tool).ok_or_else(|| format!("the persisted module has no {tool}"))?;
            let v = d.value.as_ref().ok_or_else(|| format!("the persisted {tool} has no value"))?;
            ToolData::from_value(v, tool).map_err(|e| e.to_string())
        }))
    }
}

/// Write `calibrated`'s `tframe` into `target` on the controller behind
/// `client`, following the module documentation's order. The client must
/// be logged in or able to; logging out is the caller's (a session logs
/// out on every path).
pub async fn write_back(
    client: &RwsClient,
    url: &str,
    target: &WriteTarget,
    calibrated_for: Option<&str>,
    calibrated: &ToolData,
    policy: &WriteBackPolicy,
    sink: &mut dyn StageSink,
) -> WriteBackReport {
    let dialect = client.dialect();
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
        allow_out_of_bounds: policy.allow_out_of_bounds,
        prev_symbol: None,
        persisted: None,
        backup_file: None,
        stages: Vec::new(),
        written: false,
        verified: false,
        rolled_back: false,
        holds: "old".into(),
        outcome: WriteBackOutcome::Refused { cause: Cause::Internal, message: "not run".into() },
    };
    let mut run = Run { client, sink: std::sync::Mutex::new(sink), report, started: Instant::now() };
    let (task, tool) = (target.task.as_str(), target.tool.as_str());

    // 1. Checks that touch nothing: names (they go into RWS paths and file
    // names), whose result it is, the proposed tframe (service::gate).
    match gate::check_request(
        (task, target.module.as_deref(), tool),
        calibrated_for,
        policy.retarget.as_ref(),
        calibrated,
        &policy.envelope,
    ) {
        Ok(identity) => {
            if identity == Identity::Adopted {
                tracing::warn!(
                    tool,
                    "the result names no tool; it is written into {tool}, the tool asked for"
                );
            }
            run.report.identity = Some(identity);
        }
        Err(r) => return run.refuse_by(&r),
    }
    // 2. Is this Robot Web Services at all? A server that is not (another
    // service's port, a web page) is named as such before any tool is
    // looked up.
    if let Err(e) = crate::rws::client::read_retried(|| client.system()).await {
        let (cause, what) = if crate::rws::error::not_rws(&e) {
            (Cause::NotRws, format!("{url} does not answer as an ABB Robot Web Services controller ({e})"))
        } else {
            (Cause::Controller, format!("reading the controller's identity: {e}"))
        };
        return run.refuse(cause, what);
    }
    let props = match client.symbol_properties(task, target.module.as_deref(), tool).await {
        Ok(p) => p,
        Err(e) if is_unknown_symbol(&e) => {
            let place = target.module.as_deref().map_or(task.to_string(), |m| format!("{task}/{m}"));
            return run
                .refuse(Cause::UnknownTool, format!("no data {tool} in {place} on the controller ({e})"));
        }
        Err(e) => return run.refuse(Cause::Controller, format!("reading the properties of {tool}: {e}")),
    };
    let symtyp = props.field("symtyp").unwrap_or("");
    let dattyp = props.field("dattyp").unwrap_or("");
    if !dattyp.eq_ignore_ascii_case("tooldata") {
        return run.refuse(Cause::NotTooldata, format!("{tool} is a {dattyp}, not a tooldata"));
    }
    if symtyp != "per" {
        let kind = match symtyp {
            "con" => "a CONST",
            "var" => "a VAR (its value is lost at the next program reset)",
            other => other,
        };
        return run.refuse(Cause::NotPers, format!("{tool} is {kind}; toolcal writes only PERS tooldata"));
    }
    if props.field("ro") == Some("TRUE") {
        return run.refuse(Cause::ReadOnly, format!("{tool} is read-only on the controller"));
    }
    // symburl: RAPID/T_ROB1/TcToolData/tRivetGun
    let url_parts: Vec<&str> = props.field("symburl").unwrap_or("").split('/').collect();
    let module = match (url_parts.as_slice(), &target.module) {
        ([_, _, m, _], Some(want)) if !m.eq_ignore_ascii_case(want) => {
            return run.refuse(Cause::WrongModule, format!("{tool} is declared in module {m}, not {want}"));
        }
        ([_, _, m, _], _) => (*m).to_string(),
        (_, Some(want)) => want.clone(),
        _ => {
            return run.refuse(
                Cause::Controller,
                format!(
                    "the controller did not say which module declares {tool} (symburl {:?}); pass --module",
                    props.field("symburl")
                ),
            )
        }
    };
    run.report.module = Some(module.clone());
    let (opmode, execution, ctrlstate) =
        match tokio::try_join!(client.opmode(), client.execution(), client.ctrlstate()) {
            Ok(s) => s,
            Err(e) => return run.refuse(Cause::Controller, format!("reading the controller state: {e}")),
        };
    let running = execution == "running";

    // 2. The backup, recorded before anything is written.
    // The backup is the controller's own literal, kept verbatim: writing
    // it back restores exactly what was there.
    let (before, before_text) = match run.read_raw(task, &module, tool).await {
        Ok(t) => t,
        Err(e) => return run.refuse(Cause::Controller, format!("reading {tool}: {e}")),
    };
    run.report.before = Some(before_text.clone());
    if let Err(e) =
        run.stage(Stage::ReadBefore, true, format!("{task}/{module}/{tool}"), Some(before_text.clone()))
    {
        return run.refuse(Cause::Audit, format!("the backup could not be recorded: {e}"));
    }
    let applied = apply(calibrated, &before);
    let new_text = applied.after.to_string();
    // What the controller is sent: the read-back is compared with this, not
    // with `applied.after` (the text re-picks the quaternion's last digit
    // so that it stays normalised, rapid::number::format_orient).
    let sent = match ToolData::parse(&new_text) {
        Ok(t) => t,
        Err(e) => {
            return run.refuse(Cause::Internal, format!("the new value {new_text:?} does not parse: {e}"))
        }
    };
    run.report.new = Some(new_text.clone());
    run.report.diff = applied.diff.clone();
    let (dp, da) = applied.change_from_current;
    let change = Change { position_mm: dp, angle_deg: da };
    run.report.change_from_current = Some(change);
    run.report.change_digest = Some(gate::change_digest(&before_text, &new_text));
    // The gate, on the value as it will be sent and the change from the
    // value as read: the envelope, the bounds, an approval's change.
    // The value as applied, before printing: the printer keeps a
    // quaternion normalised, so a non-unit `tload.aom` read from the
    // controller is refused here rather than normalised in silence.
    match gate::decide((&before_text, &new_text), &applied.after, change, &policy.gate()) {
        Ok(d) if d.beyond_bounds => {
            tracing::warn!(tool, "writing a change beyond the bounds ({dp:.3} mm, {da:.3}°): allowed by the policy or an approval");
        }
        Ok(_) => {}
        Err(r) => return run.refuse_by(&r),
    }
    if policy.dry_run {
        run.report.outcome = WriteBackOutcome::DryRun;
        return run.report;
    }

    // 3. The controller state the policy allows.
    if running && !policy.allow_running {
        return run.refuse(
            Cause::ControllerState,
            "RAPID is running; stop it, or allow writing while running (the value is then not synced into the module)"
                .into(),
        );
    }
    if ctrlstate == "motoron" && !policy.allow_motors_on {
        return run
            .refuse(Cause::ControllerState, "the motors are on and the policy requires them off".into());
    }
    if opmode != "AUTO" {
        if !policy.allow_manual {
            return run.refuse(
                Cause::ControllerState,
                format!("the controller is in {opmode}; the policy writes in AUTO only"),
            );
        }
        match client.request_rmmp(policy.rmmp_polls, policy.rmmp_interval).await {
            Ok(s) if s == "GRANTED" => {}
            Ok(s) if s == "DENIED" => {
                return run.refuse(
                    Cause::RmmpDenied,
                    format!("{opmode}: the operator denied RMMP at the FlexPendant"),
                )
            }
            Ok(s) => {
                return run.refuse(
                    Cause::RmmpUnanswered,
                    format!("{opmode}: RMMP was not answered at the FlexPendant (last status {s:?})"),
                )
            }
            Err(RwsError::Unsupported { .. }) => {
                // RobotWare 8 has no RMMP over RWS: a remote client writes
                // in MANUAL only after the operator grants it write access
                // on the FlexPendant (rws.md §19).
                return run.refuse(
                    Cause::WriteAccess,
                    format!(
                        "{opmode} on RobotWare 8 (RWS 2.0): on the FlexPendant grant this client write access \
                         (Settings › Write access / the request prompt), or switch to AUTO, then run it again"
                    ),
                );
            }
            Err(e) => return run.refuse(Cause::Controller, format!("requesting RMMP: {e}")),
        }
    }
    let persist = if running {
        Persist::Skip(
            "not persisted: RAPID is running (set-syncpers and module save wait for a stopped task)".into(),
        )
    } else if dialect == Dialect::Rws2 {
        Persist::Save {
            dir: policy.save_dir.clone().unwrap_or_else(|| dialect.home().into()),
            name: format!("{module}.modx"),
        }
    } else {
        Persist::SyncPers
    };
    let backed = match run.sink.get_mut() {
        Ok(s) => s.backup(tool, &module, &before),
        Err(p) => p.into_inner().backup(tool, &module, &before),
    };
    match backed {
        Ok(path) => run.report.backup_file = path,
        Err(e) => return run.refuse(Cause::Audit, format!("the backup module could not be written: {e}")),
    }
    let prev = format!("{tool}Prev");
    let prev_ok = match client.symbol_properties(task, Some(&module), &prev).await {
        Ok(p) => {
            p.field("symtyp") == Some("per")
                && p.field("dattyp").is_some_and(|d| d.eq_ignore_ascii_case("tooldata"))
        }
        Err(_) => false,
    };

    // What is about to be sent, recorded before it is: a service that dies
    // between here and the read-back settles the write from this record
    // (the backup above and the new value here), never by guessing.
    if let Err(e) = run.stage(Stage::Writing, true, format!("{task}/{module}/{tool}"), Some(new_text.clone()))
    {
        return run.refuse(Cause::Audit, format!("the write could not be recorded before it was sent: {e}"));
    }

    // 4. Write under mastership.
    if let Err(e) = client.request_mastership("rapid").await {
        let _ = run.release().await;
        let cause = if matches!(e, RwsError::Controller { code: -1073445862, .. }) {
            "mastership is held by another client or the FlexPendant"
        } else {
            "mastership was refused"
        };
        return run.refuse(Cause::ControllerState, format!("{cause}: {e}"));
    }
    if prev_ok {
        if let Err(e) = client.set_symbol(task, Some(&module), &prev, &before_text).await {
            tracing::warn!(
                "the backup PERS {prev} could not be written ({e}); continuing with the backup file"
            );
        } else {
            run.report.prev_symbol = Some(prev.clone());
        }
    }
    let wrote = client.set_symbol(task, Some(&module), tool, &new_text).await;
    let mut failure: Option<String> = None;
    match wrote {
        Ok(()) => {
            run.report.written = true;
            if let Err(e) =
                run.stage(Stage::Written, true, format!("{task}/{module}/{tool}"), Some(new_text.clone()))
            {
                failure = Some(format!("the write could not be recorded: {e}"));
            }
        }
        Err(e) if certainly_not_applied(&e) => {
            let _ = run.stage(Stage::Written, false, e.to_string(), None);
            let released = run.release().await;
            return settle_not_written(
                run,
                task,
                &module,
                tool,
                (&before, &before_text),
                e.to_string(),
                released,
            )
            .await;
        }
        Err(e) => {
            // The answer was lost: read, never resend.
            let _ = run.stage(Stage::Written, false, format!("answer lost: {e}"), None);
            let _ = run.release().await;
            match run.read(task, &module, tool).await {
                Ok(v) if same_at_controller_precision(&v, &before) => {
                    return settle_not_written(
                        run,
                        task,
                        &module,
                        tool,
                        (&before, &before_text),
                        format!("the write's answer was lost ({e}) and it was not applied"),
                        Ok(()),
                    )
                    .await;
                }
                Ok(v) => {
                    run.report.written = true;
                    failure = Some(format!(
                        "the write's answer was lost ({e}); the controller holds {}",
                        if same_at_controller_precision(&v, &sent) {
                            "the new value, unpersisted"
                        } else {
                            "another value"
                        }
                    ));
                }
                Err(r) => {
                    return unknown(
                        run,
                        format!("the write's answer was lost ({e}) and {tool} cannot be read ({r})"),
                        &before_text,
                        None,
                    );
                }
            }
        }
    }
    // The value is checked while this session still holds mastership and
    // before it is persisted: a controller that stored something else is
    // rolled back before the module file holds the wrong value and before
    // another client can take mastership away (found by the soak: the
    // pendant took mastership at `set-syncpers`, and the rollback of an
    // altered value could not write). A read that fails here is settled by
    // the read-back after persisting.
    if failure.is_none() {
        if let Ok(v) = run.read(task, &module, tool).await {
            if !same_at_controller_precision(&v, &sent) {
                failure = Some(run.differs(&new_text, &v));
            }
        }
    }
    if failure.is_none() {
        match persist.run(client, task, &module).await {
            Ok(how) => {
                run.report.persisted = Some(how.clone());
                let ok = !matches!(persist, Persist::Skip(_));
                if let Err(e) = run.stage(Stage::Persisted, ok, how, None) {
                    failure = Some(format!("persistence could not be recorded: {e}"));
                }
            }
            Err(e) => {
                let _ = run.stage(Stage::Persisted, false, e.to_string(), None);
                failure = Some(format!("persisting {module} failed: {e}"));
            }
        }
    }
    let released = run.release().await;

    // 5. Read back.
    if failure.is_none() {
        match run.read(task, &module, tool).await {
            Ok(v) if same_at_controller_precision(&v, &sent) => {
                let persisted = persist.read(client, task, &module, tool).await;
                match persisted {
                    Some(Ok(p)) if !same_at_controller_precision(&p, &sent) => {
                        failure = Some(format!("the persisted {module} holds {p}, not the value written"));
                    }
                    Some(Err(e)) => failure = Some(format!("the persisted {module} cannot be checked: {e}")),
                    _ => {}
                }
                if failure.is_none() {
                    let _ = run.stage(
                        Stage::ReadBack,
                        true,
                        "equal at the controller's precision".into(),
                        Some(v.to_string()),
                    );
                    // 6. The controller's own reading of the new TCP. A
                    // stationary tool (robhold FALSE) has no flange TCP
                    // to compare: its tframe is in world coordinates.
                    let mechunit = mechunit_of(task, &policy.mechunit);
                    let checked = if sent.robhold {
                        controller_tcp(client, &mechunit, tool, &sent).await
                    } else {
                        Err("skipped: a stationary tool (robhold FALSE)".to_string())
                    };
                    match checked {
                        Err(e) if e.starts_with("skipped") => {
                            let _ = run.stage(Stage::TcpCheck, true, e, None);
                        }
                        Ok(c) => {
                            let ok = c.position_mm <= TCP_CHECK_MM && c.angle_deg <= TCP_CHECK_DEG;
                            let detail = format!(
                                "robtarget with {tool}: {:.4} mm, {:.5}° from the flange pose composed with the new \
                                 tframe (active tool {})",
                                c.position_mm,
                                c.angle_deg,
                                c.active_tool.as_deref().unwrap_or("?")
                            );
                            let _ = run.stage(Stage::TcpCheck, ok, detail.clone(), None);
                            if !ok {
                                failure = Some(format!(
                                    "the controller reads {tool} otherwise than toolcal (a frame or quaternion \
                                     convention): {detail}, above {TCP_CHECK_MM} mm / {TCP_CHECK_DEG}°"
                                ));
                            }
                            run.report.tcp_check = Some(c);
                        }
                        Err(e) => {
                            let _ = run.stage(Stage::TcpCheck, false, e.clone(), None);
                            failure =
                                Some(format!("the controller's TCP with {tool} could not be checked: {e}"));
                        }
                    }
                }
                if failure.is_none() {
                    if let Err(e) = released {
                        tracing::warn!("{e}");
                    }
                    run.report.verified = true;
                    run.report.holds = "new".into();
                    run.report.outcome = WriteBackOutcome::Verified;
                    tracing::info!(tool, "tooldata written and verified");
                    return run.report;
                }
            }
            Ok(v) => failure = Some(run.differs(&new_text, &v)),
            Err(e) => {
                let _ = run.stage(Stage::ReadBack, false, e.clone(), None);
                failure = Some(format!("the read-back failed: {e}"));
            }
        }
    }
    let why = failure.unwrap_or_default();
    rollback(run, task, &module, tool, &before, &before_text, &persist, why).await
}

async fn settle_not_written(
    mut run: Run<'_>,
    task: &str,
    module: &str,
    tool: &str,
    (before, backup): (&ToolData, &str),
    why: String,
    released: Result<(), String>,
) -> WriteBackReport {
    match run.read(task, module, tool).await {
        Ok(v) if same_at_controller_precision(&v, before) => {
            let _ = run.stage(Stage::ReadBack, true, "the old value, unchanged".into(), Some(v.to_string()));
            if let Err(e) = released {
                tracing::warn!("{e}");
            }
            tracing::warn!(tool, "write-back did not happen: {why}");
            run.report.holds = "old".into();
            run.report.outcome = WriteBackOutcome::NotWritten { message: why };
            run.report
        }
        Ok(v) => {
            unknown(run, format!("{why}, yet {tool} now holds {v}, not the old value"), backup, Some(&v))
        }
        Err(e) => unknown(run, format!("{why}, and {tool} cannot be read back ({e})"), backup, None),
    }
}

/// The outcome is not what was wanted and the write-back cannot say more
/// than `message`. `read` is the tool's value as last read, if a read
/// answered: when it is the value sent (or the backup), `holds` says so —
/// that read verified it — and the operator is still asked to check,
/// because the persisted module copy or the rollback did not verify.
fn unknown(mut run: Run<'_>, message: String, backup: &str, read: Option<&ToolData>) -> WriteBackReport {
    let tool = run.report.target.tool.clone();
    let is = |text: &Option<String>| {
        let t = text.as_deref().and_then(|t| ToolData::parse(t).ok());
        matches!((read, t), (Some(r), Some(t)) if same_at_controller_precision(r, &t))
    };
    let holds = if is(&run.report.new) {
        "new"
    } else if is(&run.report.before) {
        "old"
    } else {
        "unknown"
    };
    let check = format!(
        "Check {tool} on the FlexPendant (Program Data › tooldata) before running the robot; the value before \
         this session was {backup}{}",
        run.report.backup_file.as_ref().map(|f| format!(" (backup module {f})")).unwrap_or_default()
    );
    tracing::error!(tool, holds, "write-back state unknown: {message}");
    run.report.holds = holds.into();
    run.report.outcome = WriteBackOutcome::Unknown { message, check };
    run.report
}

#[allow(clippy::too_many_arguments)]
async fn rollback(
    mut run: Run<'_>,
    task: &str,
    module: &str,
    tool: &str,
    before: &ToolData,
    backup_text: &str,
    persist: &Persist,
    why: String,
) -> WriteBackReport {
    tracing::warn!(tool, "rolling back: {why}");
    let client = run.client;
    let backup = backup_text.to_string();
    let mut problem;
    // Up to three attempts: a rollback meets the same transient faults as
    // the write (a 503, a lost answer, mastership busy for a moment). Each
    // attempt is settled by reading, never by assuming.
    let (mut value, mut persisted);
    let mut attempt = 0u32;
    loop {
        problem = None;
        if let Err(e) = client.request_mastership("rapid").await {
            problem = Some(format!("mastership for the rollback: {e}"));
        } else {
            match client.set_symbol(task, Some(module), tool, &backup).await {
                Ok(()) => {
                    if let Err(e) = persist.run(client, task, module).await {
                        problem = Some(format!("persisting the rollback: {e}"));
                    }
                }
                // Settled by reading below, not by sending again.
                Err(e) => problem = Some(format!("writing the backup: {e}")),
            }
        }
        let _ = run.release().await;
        value = run.read(task, module, tool).await;
        persisted = persist.read(client, task, module, tool).await;
        let done = matches!(&value, Ok(v) if same_at_controller_precision(v, before))
            && !matches!(&persisted, Some(Ok(p)) if !same_at_controller_precision(p, before))
            && !matches!(&persisted, Some(Err(_)));
        attempt += 1;
        if done || attempt >= 3 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100 << attempt)).await;
    }
    match (value, persisted) {
        (Ok(v), p) if same_at_controller_precision(&v, before) => {
            let persisted_ok = match &p {
                None => true,
                Some(Ok(p)) => same_at_controller_precision(p, before),
                Some(Err(_)) => false,
            };
            if persisted_ok {
                let _ = run.stage(Stage::RolledBack, true, why.clone(), Some(v.to_string()));
                run.report.rolled_back = true;
                run.report.holds = "old".into();
                run.report.outcome = WriteBackOutcome::RolledBack { message: why };
                run.report
            } else {
                let _ = run.stage(
                    Stage::RolledBack,
                    false,
                    "value restored, module copy not".into(),
                    Some(v.to_string()),
                );
                let m = format!(
                    "{why}; {tool} was restored but the persisted module {module} may still hold the new value{}",
                    problem.map(|p| format!(" ({p})")).unwrap_or_default()
                );
                unknown(run, m, &backup, Some(&v))
            }
        }
        (v, _) => {
            let _ = run.stage(
                Stage::RolledBack,
                false,
                problem.clone().unwrap_or_default(),
                v.as_ref().ok().map(ToString::to_string),
            );
            let (now, read) = match v {
                Ok(v) => (format!("holds {v}"), Some(v)),
                Err(e) => (format!("cannot be read ({e})"), None),
            };
            unknown(
                run,
                format!(
                    "{why}; the rollback did not verify: {tool} {now}{}",
                    problem.map(|p| format!(" ({p})")).unwrap_or_default()
                ),
                &backup,
                read.as_ref(),
            )
        }
    }
}

/// Log out, retrying a lost request, so the controller's session pool
/// (about 70 on an IRC5, rws.md §18) does not fill with this service's
/// sessions. A session that has logged out also holds no mastership.
pub async fn logout(client: &RwsClient) -> Result<(), RwsError> {
    let mut last = None;
    for attempt in 0..3u32 {
        match client.logout().await {
            Ok(()) => return Ok(()),
            Err(e) => last = Some(e),
        }
        tokio::time::sleep(Duration::from_millis(50 << attempt)).await;
    }
    Err(last.expect("three attempts"))
}

/// How an interrupted write was settled by reading the controller back.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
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
    /// It could not be read, or the backup could not be restored: why.
    Unknown(String),
}

/// Settle a write that was interrupted (the process was killed, the
/// session's task cancelled) after the backup was recorded: read the tool;
/// the new value is verified by that read, the backup needs nothing, and
/// any other value was set by someone else since (a technician at the
/// FlexPendant, another program): it is kept, never overwritten with the
/// backup, and reported with both values ([`Settlement::Changed`]).
/// Reads are retried `read_attempts` times `pause` apart (a controller
/// restarting with the service needs tens of seconds) unless `give_up`
/// says stop.
///
/// Nothing is written here: recovery reads, it never writes twice.
#[allow(clippy::too_many_arguments)]
pub async fn settle_interrupted(
    client: &RwsClient,
    (task, module, tool): (&str, Option<&str>, &str),
    backup: &ToolData,
    backup_text: &str,
    new: Option<&ToolData>,
    read_attempts: u32,
    pause: Duration,
    give_up: &(dyn Fn() -> bool + Send + Sync),
) -> Settlement {
    async fn read(
        c: &RwsClient,
        task: &str,
        module: Option<&str>,
        tool: &str,
    ) -> Result<(ToolData, String), String> {
        let v = c.symbol_value(task, module, tool).await.map_err(|e| e.to_string())?;
        ToolData::parse(&v).map(|t| (t, v.clone())).map_err(|e| format!("{v:?}: {e}"))
    }
    let mut tries = 1;
    let current = loop {
        match read(client, task, module, tool).await {
            Ok(v) => break Ok(v),
            Err(e) if tries >= read_attempts.max(1) || give_up() => break Err(e),
            Err(_) => {
                tries += 1;
                tokio::time::sleep(pause).await;
            }
        }
    };
    let (cur, text) = match current {
        Err(e) => return Settlement::Unknown(format!("{tool} cannot be read ({e})")),
        Ok(v) => v,
    };
    if new.is_some_and(|nw| same_at_controller_precision(&cur, nw)) {
        return Settlement::New(text);
    }
    if same_at_controller_precision(&cur, backup) {
        return Settlement::Old;
    }
    tracing::warn!(
        tool,
        "{tool} holds {text}, neither the backup {backup_text} nor the value written: changed by someone else; kept"
    );
    Settlement::Changed(text)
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
