//! `toolcal soak`: whole calibrate-and-write-back sessions against
//! in-process virtual controllers with faults injected, then every
//! controller and every session log checked (async shell).
//!
//! Each session gets its own virtual IRC5 (the thesis cell's
//! `TcToolData/tRivetGun`), the virtual cell's measurement set, and a
//! [`plan::Scenario`] drawn from the run's seed and its number. It runs
//! exactly what `toolcal calibrate --write-back` runs ([`crate::service::session::run`]
//! with the session log on disk), in a task that the scenario may cancel.
//! Afterwards, with the cancelled sessions' guards settled
//! ([`crate::service::guard`]), the checks read the controller's own state, not
//! the session's report:
//!
//! * the tooldata is the backup or the value a clean session writes, and
//!   it is the one the session (or its guard) said it verified;
//! * no session of ours is open; no remote session holds mastership or RMMP;
//! * every session log verifies, or verifies after `audit recover`'s rewrite.

pub mod plan;

use crate::audit::{check::verify, read_log};
use crate::cell::Scene;
use crate::rapid::{Record as _, ToolData};
use crate::rws::client::{ClientOptions, Credentials, Format};
use crate::service::apply::same_at_controller_precision;
use crate::service::guard::AbortSettlement;
use crate::service::session::{self, AuditOptions, ControllerTarget, MeasurementSource, SessionRequest};
use crate::service::writeback::{Holds, Settlement, StageHook, WriteBackOutcome, WriteBackPolicy};
use crate::service::{Context, Report, SessionError, SessionFailure};
use crate::virtual_controller::controller::{Holder, OpMode};
use crate::virtual_controller::{Controller, Handle, ServerConfig, DEFAULT_MODULES};
use plan::{Abort, Checked, Condition, Scenario, Tally};
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

/// The tool every soak session calibrates and writes.
const TOOL: &str = "tRivetGun";

/// A soak run.
#[derive(Debug, Clone)]
pub struct SoakOptions {
    /// Sessions to run.
    pub sessions: u64,
    /// The run's seed (scenarios and the digitizer noise).
    pub seed: u64,
    /// Sessions at once, each with its own controller.
    pub concurrency: usize,
    /// Where the session logs go while they are checked.
    pub work_dir: PathBuf,
    /// Keep every session's log (else only those of sessions with a loss).
    pub keep: bool,
    /// Run only this session of the run (replaying one scenario).
    pub only: Option<u64>,
}

/// Why a soak could not run (a loss is not an error: it is in the tally).
#[derive(Debug, thiserror::Error)]
pub enum SoakError {
    /// A virtual controller could not start.
    #[error("starting a virtual controller: {0}")]
    Controller(String),
    /// The fault-free reference session did not verify.
    #[error("the fault-free reference session did not write and verify: {0}")]
    Reference(String),
    /// The work directory is unusable.
    #[error("{path}: {source}")]
    Io {
        /// The directory.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// What one session left, read from its controller.
struct Ended {
    result: Result<Result<Report, SessionFailure>, tokio::task::JoinError>,
    aborts: Vec<AbortSettlement>,
    value: String,
    open_sessions: usize,
    orphaned: usize,
    held: Option<String>,
    fired: Vec<String>,
}

fn files(seed: u64) -> Vec<(String, Vec<u8>)> {
    super::demo::virtual_cell_files(&Scene::thesis_like(), seed)
}

async fn start(scenario: Option<&Scenario>, seed: u64) -> Result<(Handle, String), SoakError> {
    let mut c = Controller::new("IRB4400-toolcal", &DEFAULT_MODULES)
        .map_err(|e| SoakError::Controller(e.to_string()))?;
    let mut config = ServerConfig::default();
    if let Some(sc) = scenario {
        c.seed_faults(seed ^ sc.index.wrapping_mul(0x2545_F491_4F6C_DD1D));
        c.faults = sc.faults.iter().map(|(_, r)| r.clone()).collect();
        if let Some(p) = sc.rmmp() {
            c.set_opmode(OpMode::Manr);
            c.rmmp_policy = p;
        }
        if sc.condition == Some(Condition::SessionCap) {
            config.max_sessions = 0;
        }
    }
    let backup =
        c.symbol(TOOL).map(String::from).ok_or_else(|| SoakError::Controller(format!("no {TOOL}")))?;
    let h = Handle::start(c, config).await.map_err(|e| SoakError::Controller(e.to_string()))?;
    Ok((h, backup))
}

fn request(h: &Handle, files: Vec<(String, Vec<u8>)>, dir: &Path) -> SessionRequest {
    let mut req = SessionRequest::offline(MeasurementSource::Files { source: "virtual cell".into(), files });
    req.tool = Some(TOOL.into());
    req.controller = Some(ControllerTarget {
        url: h.base_url.clone(),
        options: ClientOptions::rws1(Format::Xhtml, Duration::from_millis(plan::TIMEOUT_MS)),
        credentials: Credentials::default(),
    });
    req.write_back = Some(WriteBackPolicy {
        rmmp_polls: 4,
        rmmp_interval: Duration::from_millis(20),
        ..WriteBackPolicy::default()
    });
    req.audit = Some(AuditOptions {
        dir: dir.to_path_buf(),
        durability: crate::audit::Durability::Disk,
        command: "soak".into(),
        html: false,
    });
    req
}

/// The value a clean session writes: the run's reference.
async fn reference(seed: u64, dir: &Path) -> Result<String, SoakError> {
    let (h, _) = start(None, seed).await?;
    let r = session::run(request(&h, files(seed), dir), &Context::default()).await;
    h.stop().await;
    let r = r.map_err(|e| SoakError::Reference(e.to_string()))?;
    match r.write_back {
        Some(wb) if wb.verified => wb.new.ok_or_else(|| SoakError::Reference("no new value".into())),
        Some(wb) => Err(SoakError::Reference(wb.summary())),
        None => Err(SoakError::Reference("no write-back".into())),
    }
}

async fn run_one(
    sc: &Scenario,
    seed: u64,
    files: Vec<(String, Vec<u8>)>,
    dir: &Path,
) -> Result<(Ended, String), SoakError> {
    let (h, backup) = start(Some(sc), seed).await?;
    let initial = h.with_controller(|c| c.faults.clone());
    let ctx = Context::default();
    let mut req = request(&h, files, dir);
    // The task's own abort handle, set before it may run.
    let slot: Arc<OnceLock<tokio::task::AbortHandle>> = Arc::default();
    if let Some(Abort::AtStage(stage)) = sc.abort {
        let slot = slot.clone();
        req.stage_hook = Some(StageHook(Arc::new(move |r| {
            if r.stage.as_str() == stage {
                if let Some(a) = slot.get() {
                    a.abort();
                }
            }
            Ok(())
        })));
    }
    let (go, ready) = tokio::sync::oneshot::channel::<()>();
    let ctx2 = ctx.clone();
    let task = tokio::spawn(async move {
        let _ = ready.await;
        session::run(req, &ctx2).await
    });
    let _ = slot.set(task.abort_handle());
    let _ = go.send(());
    let result = match sc.abort {
        Some(Abort::AfterMs(ms)) => {
            let abort = task.abort_handle();
            let timer = tokio::spawn(async move {
                tokio::time::sleep(Duration::from_millis(ms)).await;
                abort.abort();
            });
            let r = task.await;
            timer.abort();
            r
        }
        _ => task.await,
    };
    // A cancelled task's future is dropped before its join completes, so
    // its guard has registered by now.
    let aborts = ctx.aborts.settle().await;
    let (value, held, now) = h.with_controller(|c| {
        let held: Vec<String> = c
            .mastership
            .iter()
            .filter(|(_, h)| matches!(h, Holder::Session(_)))
            .map(|(d, h)| format!("{d} by {h:?}"))
            .chain(c.rmmp.iter().map(|s| format!("rmmp by session {s}")))
            .collect();
        (c.symbol(TOOL).unwrap_or_default().to_string(), held, c.faults.clone())
    });
    let mut fired = Vec::new();
    for ((kind, _), (a, b)) in sc.faults.iter().zip(initial.iter().zip(now.iter())) {
        let n = a.remaining.unwrap_or(0).saturating_sub(b.remaining.unwrap_or(0));
        fired.extend(std::iter::repeat_n((*kind).to_string(), n as usize));
    }
    if let Some(c) = sc.condition {
        fired.push(c.name().into());
    }
    if result.as_ref().is_err_and(tokio::task::JoinError::is_cancelled) {
        fired.push(plan::CANCELLED.into());
    }
    let ended = Ended {
        result,
        aborts,
        value,
        // A session whose opening answer was lost is one the client never
        // knew; counted apart (plan::Checked::orphaned).
        open_sessions: h.sessions() - h.sessions_never_seen_again(),
        orphaned: h.sessions_never_seen_again(),
        held: (!held.is_empty()).then(|| held.join(", ")),
        fired,
    };
    h.stop().await;
    Ok((ended, backup))
}

fn kind_of(e: &SessionError) -> &'static str {
    match e {
        SessionError::Input(_) => "input",
        SessionError::Usage(_) => "usage",
        SessionError::Calibration { .. } => "calibration",
        SessionError::Audit(_) => "audit",
        SessionError::Controller { .. } => "controller",
        SessionError::File(_) => "file",
        SessionError::Refused { .. } => "refused",
    }
}

/// The outcome's name and what the controller may hold afterwards
/// (`new`, `old`, `new_or_old` when the session said it does not know).
fn outcome(e: &Ended) -> (String, &'static str) {
    match &e.result {
        Ok(Ok(r)) => match &r.write_back {
            None => ("no_write_back".into(), "old"),
            Some(wb) => {
                let name = match &wb.outcome {
                    WriteBackOutcome::Verified => "verified".into(),
                    WriteBackOutcome::DryRun => "dry_run".into(),
                    WriteBackOutcome::Refused { cause, .. } => format!("refused:{cause}"),
                    WriteBackOutcome::NotWritten { .. } => "not_written".into(),
                    WriteBackOutcome::RolledBack { .. } => "rolled_back".into(),
                    WriteBackOutcome::Unknown { .. } => "unknown".into(),
                };
                let holds = match wb.holds {
                    Holds::New => "new",
                    Holds::Old => "old",
                    Holds::Unknown => "new_or_old",
                };
                (name, holds)
            }
        },
        Ok(Err(f)) => (format!("failed:{}", kind_of(&f.error)), "old"),
        Err(_) => {
            let a = e.aborts.first();
            match (a.and_then(|a| a.settlement.as_ref()), a.and_then(|a| a.write_back_holds)) {
                (Some(Settlement::New(_)), _) => ("aborted:settled_new".into(), "new"),
                (Some(Settlement::Old), _) => ("aborted:settled_old".into(), "old"),
                (Some(Settlement::RolledBack(_)), _) => ("aborted:rolled_back".into(), "old"),
                (Some(Settlement::Changed(_)), _) => ("aborted:changed".into(), "changed"),
                // Unknown, and yet what the guard's last read showed (a value
                // it could neither persist nor roll back is still `new`).
                (Some(Settlement::Unknown(_)), _) => (
                    "aborted:unknown".into(),
                    match a.and_then(|a| a.holds) {
                        Some(Holds::New) => "new",
                        Some(Holds::Old) => "old",
                        _ => "new_or_old",
                    },
                ),
                (None, Some(Holds::New)) => ("aborted:after_write_back".into(), "new"),
                (None, Some(Holds::Old)) => ("aborted:after_write_back".into(), "old"),
                (None, Some(Holds::Unknown)) => ("aborted:after_write_back".into(), "new_or_old"),
                (None, None) if a.is_some() => ("aborted:before_write".into(), "old"),
                // No controller client yet: nothing was sent.
                (None, None) => ("aborted:before_connect".into(), "old"),
            }
        }
    }
}

fn check(e: &Ended, backup: &str, new: &str, dir: &Path) -> Checked {
    let (name, claim) = outcome(e);
    let parse = |s: &str| ToolData::parse(s).ok();
    let (now, old, nw) = (parse(&e.value), parse(backup), parse(new));
    let same = |a: &Option<ToolData>, b: &Option<ToolData>| match (a, b) {
        (Some(a), Some(b)) => same_at_controller_precision(a, b),
        _ => false,
    };
    let (is_old, is_new) = (same(&now, &old), same(&now, &nw));
    // A guard that found a third value kept it and said which: that is
    // truthful if the controller still holds exactly what it reported.
    let changed_as_reported = claim == "changed"
        && e.aborts.first().and_then(|a| a.settlement.as_ref()).is_some_and(|s| match s {
            Settlement::Changed(text) => same(&now, &parse(text)),
            _ => false,
        });
    let corrupted = match (claim, is_old, is_new) {
        ("changed", _, _) if changed_as_reported => None,
        ("changed", _, _) => {
            Some(format!("the guard said {TOOL} was changed by someone else; it holds {}", e.value))
        }
        (_, false, false) => Some(format!("{TOOL} holds {}, neither the backup nor the new value", e.value)),
        ("new", _, false) => {
            Some(format!("the session said it verified the new value; {TOOL} holds the backup"))
        }
        ("old", false, _) => {
            Some(format!("the session said the old value stays; {TOOL} holds the new value"))
        }
        ("new_or_old", _, true) => {
            Some(format!("{TOOL} holds the new value, but neither the session nor its guard verified it"))
        }
        _ => None,
    };
    let mut unrecoverable = Vec::new();
    let mut logs = 0;
    let entries =
        std::fs::read_dir(dir).map(|d| d.flatten().map(|e| e.path()).collect::<Vec<_>>()).unwrap_or_default();
    for path in entries.iter().filter(|p| p.extension().is_some_and(|x| x == "mcap")) {
        logs += 1;
        let name = path.display().to_string();
        let bytes = match std::fs::read(path) {
            Ok(b) => b,
            Err(err) => {
                unrecoverable.push(format!("{name}: {err}"));
                continue;
            }
        };
        if verify(&read_log(&bytes, true)).problems.is_empty() {
            continue;
        }
        // As `toolcal audit recover` then `audit verify` would.
        let log = read_log(&bytes, false);
        let mut out = std::io::Cursor::new(Vec::new());
        let problem = match crate::audit::recover::rewrite(&log, &mut out) {
            Err(err) => Some(format!("recover: {err}")),
            Ok(_) => verify(&read_log(out.get_ref(), true)).problems.into_iter().next(),
        };
        if let Some(p) = problem {
            unrecoverable.push(format!("{name}: {p}"));
        }
    }
    if logs == 0 {
        unrecoverable.push(format!("{}: no session log", dir.display()));
    }
    Checked {
        outcome: name,
        fired: e.fired.clone(),
        corrupted,
        open_sessions: e.open_sessions,
        orphaned: e.orphaned,
        mastership_held: e.held.clone(),
        unrecoverable,
        logs,
    }
}

/// Run the soak; `progress` is told the tally after each session.
///
/// # Errors
/// The work directory or a virtual controller is unusable, or the
/// fault-free reference session does not verify.
pub async fn run(opts: &SoakOptions, progress: &(dyn Fn(&Tally) + Send + Sync)) -> Result<Tally, SoakError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| SoakError::Io { path, source }
    };
    std::fs::create_dir_all(&opts.work_dir).map_err(io(&opts.work_dir))?;
    let ref_dir = opts.work_dir.join("reference");
    let new = reference(opts.seed, &ref_dir).await?;
    let _ = std::fs::remove_dir_all(&ref_dir);
    let files = files(opts.seed);
    let indices: Vec<u64> = match opts.only {
        Some(i) => vec![i],
        None => (0..opts.sessions).collect(),
    };
    let mut tally = Tally { seed: opts.seed, ..Tally::default() };
    let mut set = tokio::task::JoinSet::new();
    let mut next = indices.into_iter();
    let spawn = |set: &mut tokio::task::JoinSet<_>, i: u64| {
        let (files, new, dir, seed, keep) =
            (files.clone(), new.clone(), opts.work_dir.join(format!("session-{i:06}")), opts.seed, opts.keep);
        set.spawn(async move {
            let sc = Scenario::draw(seed, i);
            let (ended, backup) = run_one(&sc, seed, files, &dir).await?;
            let checked = check(&ended, &backup, &new, &dir);
            if !keep && !checked.lost_something() {
                let _ = std::fs::remove_dir_all(&dir);
            }
            Ok::<_, SoakError>((sc, checked))
        });
    };
    for i in next.by_ref().take(opts.concurrency.max(1)) {
        spawn(&mut set, i);
    }
    while let Some(done) = set.join_next().await {
        let (sc, checked) = match done {
            Ok(r) => r?,
            Err(e) => return Err(SoakError::Controller(format!("a soak task failed: {e}"))),
        };
        tally.add(&sc, &checked);
        progress(&tally);
        if let Some(i) = next.next() {
            spawn(&mut set, i);
        }
    }
    Ok(tally)
}
