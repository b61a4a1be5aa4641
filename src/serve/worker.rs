//! The worker: one session at a time, for every tool of the cell. It answers the robot's
//! latest request — waits for its measurement set, runs the library
//! session with a stage hook into the journal, holds a result outside the
//! bounds for an operator or refuses it — and writes the answer of
//! `docs/HANDSHAKE.md`, journaled before it is written.

use super::config::ServedTool;
use super::rules::{self, status, Answer, Outcome};
use super::state::{Ending, SessionRow, SessionState};
use super::{handshake, inbox};
use super::{now, Decision, OutOfBounds, Shared, Verdict};
use crate::rws::error::RwsError;
use crate::service::gate::Cause;
use crate::service::session::{self, MeasurementSource, PushRequest, SessionRequest};
use crate::service::writeback::{
    KeepError, Stage, StageHook, StageRecord, WriteBackOutcome, WriteBackPolicy, WriteTarget,
};
use crate::service::{Report, SessionError};
use std::sync::Arc;
use std::time::Duration;

/// How waiting ended.
pub(super) enum Waited<T> {
    Got(T),
    Superseded(i64),
    TimedOut,
    Stopping,
}

pub(super) async fn worker(sh: Arc<Shared>) {
    let mut latest = sh.latest.subscribe();
    let mut stop = sh.shutdown.subscribe();
    loop {
        if sh.stopping() {
            break;
        }
        // Held sessions first (at most one: one session at a time).
        let held = sh
            .db(|st| st.open_sessions())
            .unwrap_or_default()
            .into_iter()
            .find(|r| r.state == SessionState::Held);
        if let Some(h) = held {
            handle_held(&sh, h).await;
            continue;
        }
        let mut last = sh.db(|st| st.last_answered()).unwrap_or(i64::MAX);
        // The watch starts at `last`; a lower value came from the controller.
        let now_seen = sh.latest();
        if last != i64::MAX && rules::renumbered(now_seen, last) {
            tracing::warn!(
                "tcRequest went back from {last} to {now_seen}: TcExchange was reloaded or reset; counting from {now_seen}"
            );
            if sh.db(|st| st.restart_numbering(now_seen)).is_ok() {
                last = now_seen;
            }
        }
        sh.set_status(|s| s.last_answered = last);
        if let Some(n) = rules::owed(sh.latest(), last) {
            // The controller is the truth: a request it shows answered
            // (tcReply ≥ n) was answered — by an earlier run on another
            // state directory, or before this journal was lost — and is
            // never answered (nor its tool written) again.
            let Some(seen) = look(&sh).await else {
                // The controller cannot be read now (restarting, the link
                // down): the request stays owed and is looked at again; it
                // is never served on a guess of its tool.
                tokio::select! {
                    _ = stop.wait_for(|s| *s) => break,
                    () = tokio::time::sleep(Duration::from_secs(1)) => continue,
                }
            };
            {
                let &Look { request: req, reply, .. } = &seen;
                if req > n {
                    // A newer request than the watcher has published: the
                    // tool read is that one's. Serve it (n is superseded).
                    sh.latest.send_if_modified(|v| {
                        let newer = *v < req;
                        *v = (*v).max(req);
                        newer
                    });
                    continue;
                }
                if req < n {
                    // The handshake was reset (the watcher will tell us
                    // too): count from the controller's request again, and
                    // never serve n into the new numbering.
                    tracing::warn!(
                        request = n,
                        "tcRequest is {req} on the controller, below {n}: the handshake was reset"
                    );
                    let restarted = sh.db(|st| st.restart_numbering(req));
                    if let Err(e) = restarted {
                        tracing::error!("journaling the renumbering: {e}");
                    }
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    continue;
                }
                if rules::answered_on_controller(n, req, reply) {
                    tracing::warn!(
                        request = n,
                        "the controller shows request {n} answered already (tcReply = {reply}); not serving it again"
                    );
                    let raised = sh.db(|st| st.set_answered(reply));
                    if let Err(e) = raised {
                        tracing::error!("journaling the last answered request: {e}");
                        tokio::time::sleep(Duration::from_secs(1)).await;
                    }
                    continue;
                }
            }
            handle_request(&sh, n, seen).await;
            continue;
        }
        tokio::select! {
            _ = stop.wait_for(|s| *s) => break,
            _ = latest.changed() => {}
        }
    }
    tracing::info!("worker stopped");
}

fn stage(sh: &Shared, id: i64, stage: &str) {
    if let Err(e) = sh.db(|st| st.stage(id, stage, &now())) {
        tracing::error!(session = id, "journaling stage {stage}: {e}");
    }
    sh.set_status(|s| {
        s.current = Some(id);
        s.stage = Some(stage.into());
    });
}

/// A taken set's files, or why it cannot be read.
type SetFiles = Result<Vec<(String, Vec<u8>)>, inbox::InboxError>;

/// Wait for the request's measurement set, a newer request, the timeout or a stop.
async fn wait_for_set(sh: &Shared, id: i64, n: i64, seen_ms: i64) -> Waited<(String, SetFiles)> {
    let cfg = &sh.opts.config;
    let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(cfg.set_timeout_s);
    let early_ms = (cfg.early_s * 1e3) as i64;
    let mut latest = sh.latest.subscribe();
    let mut stop = sh.shutdown.subscribe();
    // A failing scan (EMFILE, a vanished inbox) said once, not 20 times a second.
    let mut last_problem: Option<String> = None;
    loop {
        if sh.stopping() {
            return Waited::Stopping;
        }
        if sh.latest() > n {
            return Waited::Superseded(sh.latest());
        }
        let used = sh.db(|st| st.used_sets()).unwrap_or_default();
        // Directory listing is blocking file I/O: off the async threads, so
        // the API and the watcher keep answering meanwhile. The scan reads
        // listings only; the chosen set alone is read, below.
        let scanned = {
            let (dir, ready) = (sh.inbox.clone(), cfg.ready_file.clone());
            let known = used.clone();
            match tokio::task::spawn_blocking(move || inbox::scan(&dir, &ready, &known)).await {
                Ok(r) => r.map_err(|e| e.to_string()),
                Err(e) => Err(format!("{}: the scan failed: {e}", sh.inbox.display())),
            }
        };
        match scanned {
            Ok(found) => {
                last_problem = None;
                let cands: Vec<rules::Candidate> = found.iter().map(|f| f.candidate.clone()).collect();
                let pick = rules::pick_set(&cands, &used, seen_ms, early_ms);
                for (name, why) in &pick.skipped {
                    pass_over(sh, n, name, "", why);
                }
                let Some(name) = pick.chosen else {
                    // Nothing to take yet: wait below.
                    match wait_a_moment(sh, deadline, &mut latest, &mut stop).await {
                        Some(w) => return w,
                        None => continue,
                    }
                };
                // Read whole now, and only this set (one set at a time); an
                // unreadable set is taken too, and refused with its reason.
                let problem = found.into_iter().find(|f| f.candidate.name == name).and_then(|f| f.problem);
                let files = match problem {
                    Some(e) => Err(e),
                    None => match take_files(sh, &name).await {
                        Ok(f) => Ok(f),
                        // The file system failed (EMFILE, EIO): not the
                        // set's fault; left for the next scan.
                        Err(e) if e.kind == inbox::InboxErrorKind::Io => {
                            tracing::warn!(set = %name, "not read this time: {e}");
                            match wait_a_moment(sh, deadline, &mut latest, &mut stop).await {
                                Some(w) => return w,
                                None => continue,
                            }
                        }
                        Err(e) => Err(e),
                    },
                };
                let digest = files.as_ref().map(|f| inbox::digest(f)).unwrap_or_default();
                // The same files as a set already used (a digitizer that
                // sent one measurement twice) never calibrate a second exchange.
                if let Some(of) = rules::duplicate_of(&digest, &used) {
                    pass_over(sh, n, &name, &digest, &rules::Skip::Duplicate { of: of.to_string() });
                    continue;
                }
                // Claimed in the inbox (created only if absent: of two
                // services scanning one inbox, one takes it), then taken in
                // the journal before the session starts: a crash never lets
                // two sessions use it.
                match inbox::claim(
                    &sh.inbox,
                    &name,
                    &format!("taken by request {n}, session {id}, at {}", now()),
                ) {
                    Ok(true) => {}
                    Ok(false) => {
                        tracing::warn!(set = %name, "the set was taken by another service meanwhile; passed over");
                        let _ =
                            sh.db(|st| st.mark_set(&name, &digest, None, "taken by another service", &now()));
                        continue;
                    }
                    Err(e) => {
                        tracing::warn!(set = %name, "the set could not be marked consumed in the inbox ({e}); this journal still knows it")
                    }
                }
                if let Err(e) = sh.db(|st| st.mark_set(&name, &digest, Some(id), "taken", &now())) {
                    tracing::error!("journaling the set: {e}");
                }
                return Waited::Got((name, files));
            }
            Err(e) => {
                if last_problem.as_deref() != Some(e.as_str()) {
                    tracing::warn!("scanning the inbox: {e} (said once while it lasts)");
                    last_problem = Some(e);
                }
            }
        }
        if let Some(w) = wait_a_moment(sh, deadline, &mut latest, &mut stop).await {
            return w;
        }
    }
}

/// Between two scans. Inbox changes are not pushed by the file system
/// here; a request in progress looks every 50 ms (idle, the worker does
/// not scan). `Some` when waiting ended otherwise.
async fn wait_a_moment<T>(
    sh: &Shared,
    deadline: tokio::time::Instant,
    latest: &mut tokio::sync::watch::Receiver<i64>,
    stop: &mut tokio::sync::watch::Receiver<bool>,
) -> Option<Waited<T>> {
    tokio::select! {
        () = tokio::time::sleep_until(deadline) => Some(Waited::TimedOut),
        () = tokio::time::sleep(Duration::from_millis(50)) => None,
        () = sh.wake.notified() => None,
        _ = latest.changed() => None,
        _ = stop.wait_for(|s| *s) => Some(Waited::Stopping),
    }
}

/// A set not taken, said once and remembered (journal and inbox marker).
fn pass_over(sh: &Shared, n: i64, name: &str, digest: &str, why: &rules::Skip) {
    let note = match why {
        rules::Skip::Stale => "stale: ready before the request's window".to_string(),
        rules::Skip::Duplicate { of } => format!("duplicate of {of}"),
    };
    tracing::warn!(set = %name, "measurement set passed over: {note}");
    let _ = sh.db(|st| st.mark_set(name, digest, None, &note, &now()));
    consumed(sh, name, &format!("passed over by request {n}: {note}"));
}

/// The files of the set a request chose, read off the async threads:
/// exactly the bytes the session calibrates and the journal's digest is of.
async fn take_files(sh: &Shared, name: &str) -> Result<Vec<(String, Vec<u8>)>, inbox::InboxError> {
    let (inbox_dir, ready, set) = (sh.inbox.clone(), sh.opts.config.ready_file.clone(), name.to_string());
    tokio::task::spawn_blocking(move || inbox::read_set(&inbox_dir, &set, &ready)).await.unwrap_or_else(|e| {
        Err(inbox::InboxError {
            path: sh.inbox.join(name).display().to_string(),
            message: format!("reading the set: {e}"),
            kind: inbox::InboxErrorKind::Io,
        })
    })
}

/// Mark a set consumed in the inbox too (the journal is this state
/// directory's; the marker is every service's).
fn consumed(sh: &Shared, name: &str, note: &str) {
    if let Err(e) = inbox::mark_consumed(&sh.inbox, name, note) {
        tracing::warn!(set = %name, "the set could not be marked consumed in the inbox ({e}); this journal still knows it");
    }
}

/// What the controller says of a request about to be served, read on one
/// RWS session: the handshake, the tool the robot named, and the tool
/// changer's id when one is configured.
struct Look {
    request: i64,
    reply: i64,
    named: Result<rules::Named, NameUnread>,
    /// The changer's id signal as read.
    changer_id: Option<Result<String, RwsError>>,
}

/// Why the tool the robot named is not known.
#[derive(Debug, thiserror::Error)]
enum NameUnread {
    /// `tcTool` could not be read.
    #[error("tcTool cannot be read: {0}")]
    Read(RwsError),
    /// The request changed while it was read.
    #[error("tcRequest moved while tcTool was read")]
    Moved,
}

/// `tcTool` is read between two readings of `tcRequest`: the robot sets it
/// before it raises the request, so a name read while the request stood
/// still is that request's (a newer request meanwhile: read again).
async fn look(sh: &Shared) -> Option<Look> {
    let client = sh.opts.controller.client().ok()?;
    let mut out = None;
    for _ in 0..3 {
        let (request, reply) = match handshake::read(&client, &sh.place).await {
            Ok(v) => v,
            Err(e) => {
                tracing::warn!("reading the handshake: {e}");
                break;
            }
        };
        let named = handshake::read_tool(&client, &sh.place).await.map_err(NameUnread::Read);
        let changer_id = match &sh.opts.config.tool_id_signal {
            Some(sig) => Some(client.signal(sig).await),
            None => None,
        };
        let again = handshake::read(&client, &sh.place).await.map(|(r, _)| r);
        let settled = again.as_ref().is_ok_and(|r| *r == request);
        out = Some(Look {
            request,
            reply,
            named: if settled { named } else { Err(NameUnread::Moved) },
            changer_id,
        });
        if settled {
            break;
        }
    }
    let _ = crate::service::writeback::logout(&client).await;
    out
}

/// The controller's `(tcRequest, tcReply)`, read now (the truth of the
/// handshake: the journal may be new, or another service's).
async fn controller_handshake(sh: &Shared) -> Option<(i64, i64)> {
    let client = sh.opts.controller.client().ok()?;
    let r = handshake::read(&client, &sh.place).await;
    let _ = crate::service::writeback::logout(&client).await;
    match r {
        Ok(v) => Some(v),
        Err(e) => {
            tracing::warn!("reading the handshake: {e}");
            None
        }
    }
}

pub(super) fn hook(sh: &Arc<Shared>, id: i64) -> StageHook {
    let sh = sh.clone();
    StageHook(Arc::new(move |r: &StageRecord| {
        let t = now();
        let mut s = sh.store();
        let result = match (r.stage, r.ok) {
            (Stage::ReadBefore, true) => {
                s.values(id, r.value.as_deref(), None, Stage::ReadBefore.as_str(), &t)
            }
            (Stage::Writing, true) => s.values(id, None, r.value.as_deref(), Stage::Writing.as_str(), &t),
            (stage, ok) => s.stage(id, &stage.journal_name(ok), &t),
        };
        drop(s);
        sh.set_status(|st| st.stage = Some(r.stage.as_str().to_string()));
        result.map_err(|e| KeepError::Hook { store: "the state database", source: Box::new(e) })
    }))
}

pub(super) fn policy(sh: &Shared, tool: &ServedTool) -> WriteBackPolicy {
    WriteBackPolicy {
        bounds: tool.bounds,
        envelope: sh.opts.config.envelope,
        // The robot program waits in WaitUntil: RAPID runs during the write.
        allow_running: true,
        ..WriteBackPolicy::default()
    }
}

/// The tool request `n` is for: the one the robot named in `tcTool`
/// ([`rules::tool_for_request`]), checked against the tool changer's id
/// when one is configured. `Err((name journaled, why))`.
fn requested_tool(sh: &Shared, look: Look) -> Result<ServedTool, (String, String)> {
    // A failed read is never taken for "no name": even with one tool
    // served, the robot may have mounted another (only a module without
    // tcTool means the one tool).
    let journaled = |n: &rules::Named| match n {
        rules::Named::Tool(t) if crate::rapid::module::check_identifier(t).is_ok() => t.clone(),
        _ => String::new(),
    };
    let named = look.named.map_err(|e| (String::new(), e.to_string()))?;
    let tool =
        rules::tool_for_request(&named, &sh.tools).map_err(|e| (journaled(&named), e.to_string()))?.clone();
    if let Some(id) = look.changer_id {
        let sig = sh.opts.config.tool_id_signal.as_deref().unwrap_or_default();
        let id = id.map_err(|e| format!("the tool changer's {sig}: {e}")).and_then(|v| {
            v.trim().parse::<u32>().map_err(|_| format!("the tool changer's {sig} reads {v:?}, not an id"))
        });
        id.and_then(|id| rules::check_changer_id(&tool, id, &sh.tools).map_err(|e| e.to_string()))
            .map_err(|e| (tool.name.clone(), e))?;
    }
    Ok(tool)
}

async fn handle_request(sh: &Arc<Shared>, n: i64, look: Look) {
    let seen_ms = inbox::now_ms();
    let tool = match requested_tool(sh, look) {
        Ok(t) => t,
        Err((name, why)) => {
            tracing::warn!(request = n, "request refused: {why}");
            return match sh.db(|st| st.begin(&name, n, &now())) {
                Ok(id) => end(sh, id, n, Outcome::Refused, &why).await,
                Err(e) => {
                    tracing::error!(request = n, "journaling the request: {e}");
                    let _ = send_answer(sh, None, &Answer::refused(n, status::REFUSED, &why)).await;
                    let _ = sh.db(|st| st.set_answered(n));
                }
            };
        }
    };
    sh.set_status(|s| s.tool = Some(tool.name.clone()));
    let begun = sh.db(|st| st.begin(&tool.name, n, &now()));
    let id = match begun {
        Ok(id) => id,
        Err(e) => {
            // No journal, no session: tell the robot why.
            tracing::error!(request = n, "journaling the request: {e}");
            let a = Answer::refused(n, status::REFUSED, &format!("toolcal state not writable: {e}"));
            let _ = send_answer(sh, None, &a).await;
            let _ = sh.db(|st| st.set_answered(n));
            // Do not spin on a broken disk.
            tokio::time::sleep(Duration::from_secs(1)).await;
            return;
        }
    };
    tracing::info!(request = n, session = id, tool = %tool.name, "request seen; waiting for its measurement set");
    stage(sh, id, "waiting_for_set");
    if let Some(sig) = &sh.opts.config.tool_locked_signal {
        if sh.status().tool_locked.as_deref() == Some("0") {
            let why = format!("tool changer: {sig} is 0 (tool not locked)");
            return end(sh, id, n, Outcome::Refused, &why).await;
        }
    }
    let (name, files) = match wait_for_set(sh, id, n, seen_ms).await {
        Waited::Got(x) => x,
        Waited::Superseded(m) => return supersede(sh, id, m),
        Waited::TimedOut => {
            let why = format!("no measurement set arrived within {} s", sh.opts.config.set_timeout_s);
            return end(sh, id, n, Outcome::Refused, &why).await;
        }
        Waited::Stopping => {
            let why = "toolcal stopped before the measurement arrived".to_string();
            return end(sh, id, n, Outcome::Refused, &why).await;
        }
    };
    let files = match files {
        Ok(f) => f,
        Err(e) => {
            let why = format!("measurement set refused: {}", e.within(&sh.inbox));
            return end(sh, id, n, Outcome::Refused, &why).await;
        }
    };
    // A set for another tool is refused, never calibrated into this one.
    let lookup: std::collections::BTreeMap<&str, &Vec<u8>> =
        files.iter().map(|(f, b)| (f.as_str(), b)).collect();
    if let Ok(set) = crate::service::measurement::MeasurementSet::from_files(
        &name,
        |f| lookup.get(f).map(|b| Ok((*b).clone())),
        false,
    ) {
        if let Some(other) = set.config.tool.name.as_deref().filter(|t| !t.eq_ignore_ascii_case(&tool.name)) {
            let why = format!("set {name} is for tool {other}, not {}", tool.name);
            return end(sh, id, n, Outcome::Refused, &why).await;
        }
    }
    stage(sh, id, "calibrating");
    let mut req = SessionRequest::offline(MeasurementSource::Files {
        // The set's name, not its path: tcMessage has 80 characters, and
        // the reason must fit (the path is in the log and the index).
        source: name.clone(),
        files,
    });
    req.tool = Some(tool.name.clone());
    req.task.clone_from(&sh.opts.config.task);
    req.module.clone_from(&tool.module);
    req.controller = Some(sh.opts.controller.clone());
    req.bounds = Some(tool.bounds);
    req.write_back = Some(policy(sh, &tool));
    req.audit = Some(sh.audit(format!("serve request {n} session {id} set {name} tool {}", tool.name)));
    req.stage_hook = Some(hook(sh, id));
    let result = session::run(req, &sh.ctx).await;
    let report = match result {
        Ok(r) => r,
        Err(f) => {
            let outcome = match &f.error {
                SessionError::Calibration { error, .. }
                    if matches!(**error, crate::calibration::pipeline::CalibrationError::Quality { .. }) =>
                {
                    Outcome::Quality
                }
                _ => Outcome::Refused,
            };
            let why = f.error.to_string();
            tracing::warn!(request = n, "session refused: {why}");
            if let Some(a) = &f.audit_file {
                let _ = sh.db(|st| st.report_paths(id, a, &now()));
            }
            // tcMessage has 80 characters: a log that cannot be written is said
            // without its path (the index and the service's log have it).
            let robot = match &f.error {
                SessionError::Audit(_) | SessionError::File(_) => {
                    "toolcal cannot write its session log; nothing was written".to_string()
                }
                _ => why.clone(),
            };
            return end_with(sh, id, n, outcome, Answer::refused(n, outcome.status(), &robot), &why, None)
                .await;
        }
    };
    let _ = sh.db(|st| st.report(id, &report, &now()));
    let Some(wb) = report.write_back.clone() else {
        let why = "internal: the session did not write back".to_string();
        return end(sh, id, n, Outcome::Refused, &why).await;
    };
    match &wb.outcome {
        WriteBackOutcome::Verified => {
            let v = wb.new.clone().unwrap_or_default();
            end_with(sh, id, n, Outcome::Verified, Answer::verified(n, v.clone()), "", Some(v)).await;
        }
        WriteBackOutcome::Refused { cause: Cause::OutOfBounds, message } => {
            match sh.opts.config.out_of_bounds {
                OutOfBounds::Refuse => {
                    end(sh, id, n, Outcome::OutOfBounds, message).await;
                }
                OutOfBounds::Hold => {
                    let b = tool.bounds;
                    let message = &match &wb.change_from_current {
                        Some(c) => format!(
                            "the change from the controller's current {} is {:.3} mm, {:.3}° (bounds {} mm, {}°): \
                             approve to write it, or reject",
                            tool.name, c.position_mm, c.angle_deg, b.position_mm, b.angle_deg
                        ),
                        None => message.clone(),
                    };
                    let until = inbox::now_ms() + (sh.opts.config.approval_timeout_s * 1e3) as i64;
                    let change = wb.change_from_current.as_ref().map(|c| (c.position_mm, c.angle_deg));
                    let proposal = wb.new.clone().unwrap_or_else(|| report.tooldata.clone());
                    let held = sh.db(|st| st.hold(id, &proposal, change, message, until, &report, &now()));
                    if let Err(e) = held {
                        let why = format!("could not hold for an operator: {e}");
                        return end(sh, id, n, Outcome::OutOfBounds, &why).await;
                    }
                    tracing::warn!(request = n, session = id, "held for an operator: {message}");
                    sh.set_status(|s| s.stage = Some("held".into()));
                    // The worker's loop takes held sessions next.
                }
            }
        }
        other => {
            let why = wb.summary();
            end(sh, id, n, rules::journal_outcome(other), &why).await;
        }
    }
}

pub(super) fn supersede(sh: &Shared, id: i64, by: i64) {
    let why = format!("superseded by request {by}: the robot no longer waits for this one");
    tracing::warn!(session = id, "{why}");
    close_unanswered(sh, id, Outcome::Superseded, why, None);
}

/// End a session that wrote nothing new: the robot is told `outcome`'s
/// `tcStatus` and why.
async fn end(sh: &Arc<Shared>, id: i64, n: i64, outcome: Outcome, why: &str) {
    end_with(sh, id, n, outcome, Answer::refused(n, outcome.status(), why), why, None).await;
}

/// Answer the robot (unless a newer request overtook this one) and close
/// the session in the journal.
pub(super) async fn end_with(
    sh: &Arc<Shared>,
    id: i64,
    n: i64,
    outcome: Outcome,
    a: Answer,
    why: &str,
    result: Option<String>,
) {
    if sh.latest() > n {
        let why = format!("{why} (not answered: superseded by request {})", sh.latest());
        return close_unanswered(sh, id, outcome, why, result);
    }
    // Before every answer, the controller's handshake: never answer a
    // request it shows answered, nor into a numbering that was reset.
    if let Some((req, reply)) = controller_handshake(sh).await {
        if rules::answered_on_controller(n, req, reply) {
            let why = format!(
                "{why} (not answered: the controller shows request {n} answered already, tcReply = {reply})"
            );
            return close_unanswered(sh, id, outcome, why, result);
        }
        if req < n {
            let why = format!("{why} (not answered: the handshake was reset, tcRequest = {req}; an answer to {n} would fall into the new numbering)");
            return close_unanswered(sh, id, outcome, why, result);
        }
    }
    stage(sh, id, "answering");
    let _ = sh.db(|st| st.pending_answer(id, &a, &now()));
    // The answer is owed until the controller confirms it: retry while the
    // link is down (a restart), unless a newer request arrives or we stop.
    let mut tries = 0u32;
    loop {
        match send_answer(sh, Some(id), &a).await {
            Ok(()) => break,
            Err(e) => {
                tries += 1;
                tracing::warn!(request = n, "answer not confirmed ({tries}): {e}");
                if sh.latest() > n || (sh.stopping() && tries >= 3) {
                    return close_unanswered(
                        sh,
                        id,
                        outcome,
                        format!("{why} (answer not delivered: {e})"),
                        result,
                    );
                }
                tokio::time::sleep(Duration::from_millis(500)).await;
                // The controller may have come back reset (a restart that
                // reloaded TcExchange, tcRequest 0): the answer owed to the
                // old numbering is dropped, never written into the new one.
                if let Some((req, reply)) = controller_handshake(sh).await {
                    if reply == n && req >= n {
                        // The last try landed; only its confirmation was
                        // lost (the robot may have asked again since).
                        break;
                    }
                    if req < n || rules::answered_on_controller(n, req, reply) {
                        let why = format!(
                            "{why} (not answered: the controller's handshake moved on while the answer was owed:                              tcRequest {req}, tcReply {reply})"
                        );
                        tracing::warn!(request = n, "{why}");
                        return close_unanswered(sh, id, outcome, why, result);
                    }
                }
            }
        }
    }
    let e = Ending { outcome, status: Some(a.status), message: why.into(), result };
    if let Err(err) = sh.db(|st| st.finish(id, &e, Some(n), &now())) {
        tracing::error!("journaling the answer: {err}");
    }
    tracing::info!(request = n, status = a.status, outcome = outcome.as_str(), "answered");
    sh.set_status(|s| {
        s.current = None;
        s.stage = None;
        s.tool = None;
        s.last_answered = n;
    });
}

/// End a session without an answer (superseded, or the answer could not be
/// delivered before a stop): recorded, and the robot is not waiting for it
/// or will time out.
pub(super) fn close_unanswered(
    sh: &Shared,
    id: i64,
    outcome: Outcome,
    message: String,
    result: Option<String>,
) {
    let e = Ending { outcome, status: None, message, result };
    if let Err(err) = sh.db(|st| st.finish(id, &e, None, &now())) {
        tracing::error!("journaling: {err}");
    }
    sh.set_status(|s| {
        s.current = None;
        s.stage = None;
        s.tool = None;
    });
}

/// Why an answer was not confirmed.
#[derive(Debug, thiserror::Error)]
enum AnswerError {
    /// No client for the controller.
    #[error(transparent)]
    Connect(#[from] SessionError),
    /// The handshake did not take the answer.
    #[error(transparent)]
    Handshake(#[from] handshake::HandshakeError),
}

async fn send_answer(sh: &Shared, id: Option<i64>, a: &Answer) -> Result<(), AnswerError> {
    let client = sh.opts.controller.client()?;
    // The session's tool: its answer goes only to a request for that tool.
    let tool = id.and_then(|id| sh.db(|st| st.session(id)).ok().flatten()).map(|r| r.tool);
    let tool = tool.filter(|t| !t.is_empty());
    let r = handshake::answer(&client, &sh.place, a, tool.as_deref()).await.map_err(AnswerError::from);
    let _ = crate::service::writeback::logout(&client).await;
    if let (Ok(()), Some(id)) = (&r, id) {
        tracing::debug!(session = id, "answer confirmed");
    }
    r
}

async fn handle_held(sh: &Arc<Shared>, h: SessionRow) {
    let (id, n) = (h.id, h.request);
    sh.set_status(|s| {
        s.current = Some(id);
        s.stage = Some("held".into());
        s.tool = Some(h.tool.clone());
    });
    let until = h.held_until_ms.unwrap_or(0);
    let mut latest = sh.latest.subscribe();
    let mut stop = sh.shutdown.subscribe();
    let decision = loop {
        if let Some(d) = take_decision(sh, id) {
            break Waited::Got(d);
        }
        if sh.latest() > n {
            break Waited::Superseded(sh.latest());
        }
        if sh.stopping() {
            break Waited::Stopping;
        }
        let left = until - inbox::now_ms();
        if left <= 0 {
            break Waited::TimedOut;
        }
        tokio::select! {
            () = sh.wake.notified() => {}
            () = tokio::time::sleep(Duration::from_millis(left as u64)) => {}
            _ = latest.changed() => {}
            _ = stop.wait_for(|s| *s) => {}
        }
    };
    match decision {
        Waited::Got(v) if v.decision == Decision::Reject => {
            let why = format!("{} (outside the bounds)", v.describe());
            record_decision(sh, id, n, &h.tool, &v, &why);
            end(sh, id, n, Outcome::Rejected, &why).await;
        }
        Waited::Got(v) => approve(sh, id, n, &h.tool, &v).await,
        Waited::Superseded(m) => {
            // Held, never written: refuse it so that nobody approves it later.
            supersede(sh, id, m);
        }
        Waited::TimedOut => {
            let why =
                format!("held {} s for an operator; nobody answered", sh.opts.config.approval_timeout_s);
            record_held_end(sh, id, n, &h.tool, Outcome::Expired, &why, None);
            end(sh, id, n, Outcome::Expired, &why).await;
        }
        Waited::Stopping => {
            let why = "toolcal stopped while the result was held for an operator";
            end(sh, id, n, Outcome::Stopped, why).await;
        }
    }
}

/// A rejection writes nothing, so no session log would hold it: it gets a
/// log of its own, as an approval's write-back does.
fn record_decision(sh: &Shared, id: i64, n: i64, tool: &str, v: &Verdict, why: &str) {
    record_held_end(sh, id, n, tool, Outcome::Rejected, why, Some(v));
}

/// The end of a held session that wrote nothing (rejected, expired), in a
/// log of its own: `history --rebuild` reads it back as the journal had it.
fn record_held_end(
    sh: &Shared,
    id: i64,
    n: i64,
    tool: &str,
    outcome: Outcome,
    detail: &str,
    v: Option<&Verdict>,
) {
    // `history --rebuild` reads the outcome back from the command's word
    // (rules::decision_outcome) and the step of that name.
    let (verb, step) = (rules::held_end_verb(outcome).unwrap_or("end"), outcome.as_str());
    let log = crate::service::record::SessionLog::start(
        &sh.state_dir.join("sessions"),
        &crate::service::session::log_label(verb, tool),
        crate::audit::Durability::Disk,
        &format!("serve {verb} request {n} session {id} tool {tool}"),
        None,
    );
    let recorded = log.and_then(|mut l| {
        if let Some(v) = v {
            l.rec.metadata("operator", {
                let mut m = std::collections::BTreeMap::new();
                m.insert("operator".to_string(), v.operator.clone());
                m.insert("reason".to_string(), v.reason.clone().unwrap_or_default());
                m.insert("session".to_string(), id.to_string());
                m
            })?;
        }
        l.step(step, detail)?;
        l.finish()
    });
    match recorded {
        Ok(p) => {
            let _ = sh.db(|st| st.report_paths(id, &p, &now()));
        }
        Err(e) => tracing::error!(session = id, "the {step} session could not be logged: {e}"),
    }
}

fn take_decision(sh: &Shared, id: i64) -> Option<Verdict> {
    let mut ds = sh.decisions.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let i = ds.iter().position(|(s, _)| *s == id)?;
    Some(ds.remove(i).1)
}

async fn approve(sh: &Arc<Shared>, id: i64, n: i64, tool: &str, verdict: &Verdict) {
    stage(sh, id, "approved");
    // Held under another configuration that served it, and no longer served.
    let Some(tool) = sh.served(tool).cloned() else {
        let why =
            format!("{}, but this service no longer serves {tool}; nothing written", verdict.describe());
        return end(sh, id, n, Outcome::Refused, &why).await;
    };
    // Does the robot still wait for this request? An approval that comes
    // after the robot gave up (or after a reset) must not write its tool.
    if let Some((req, reply)) = controller_handshake(sh).await {
        if req != n || rules::answered_on_controller(n, req, reply) {
            let why = format!(
                "{}, but the robot no longer waits for request {n} (tcRequest {req}, tcReply {reply}); nothing written",
                verdict.describe()
            );
            record_held_end(sh, id, n, &tool.name, Outcome::Expired, &why, Some(verdict));
            return close_unanswered(sh, id, Outcome::Expired, why, None);
        }
    }
    let json = sh.db(|st| st.report_json(id)).ok().flatten().unwrap_or_default();
    let mut report = match Report::parse(&json, &format!("held session {id}")) {
        Ok(r) => r,
        Err(e) => {
            let why = format!("approved, but the held result cannot be read back: {e}");
            return end(sh, id, n, Outcome::Refused, &why).await;
        }
    };
    // The approval is of the change the operator was shown: the value read
    // before and the proposal, by their digest. If the controller's value
    // has changed since, the gate finds another digest and refuses.
    let Some(digest) = report.write_back.as_ref().and_then(|w| w.change_digest.clone()) else {
        let why =
            "approved, but the held result does not say which change was shown; nothing written".to_string();
        return end(sh, id, n, Outcome::Refused, &why).await;
    };
    let mut policy = policy(sh, &tool);
    policy.approved = Some(digest);
    // The report the engineer files says who approved it (its page too).
    report.approval = Some(crate::service::report::Approval {
        operator: verdict.operator.clone(),
        approved_utc: now(),
        reason: verdict.reason.clone(),
        session: id,
    });
    let req = PushRequest {
        report_bytes: json.clone().into_bytes(),
        result: crate::service::ToolResult::Calibration(Box::new(report)),
        source: format!("held session {id}"),
        controller: sh.opts.controller.clone(),
        target: WriteTarget {
            task: sh.opts.config.task.clone(),
            module: tool.module.clone(),
            tool: tool.name.clone(),
        },
        policy,
        audit: sh.audit(format!(
            "serve approve request {n} session {id} tool {}: {}",
            tool.name,
            verdict.describe()
        )),
        stage_hook: Some(hook(sh, id)),
    };
    match session::push(req, &sh.ctx).await {
        Ok(r) => {
            let wb = r.write_back().cloned();
            if let Some(r) = r.into_calibration() {
                let _ = sh.db(|st| st.report(id, &r, &now()));
            }
            match wb.as_ref().map(|w| &w.outcome) {
                Some(WriteBackOutcome::Verified) => {
                    let new = wb.and_then(|w| w.new).unwrap_or_default();
                    end_with(
                        sh,
                        id,
                        n,
                        Outcome::Verified,
                        Answer::verified(n, new.clone()),
                        &verdict.describe(),
                        Some(new),
                    )
                    .await;
                }
                _ => {
                    let why = wb.map(|w| w.summary()).unwrap_or_else(|| "not written".into());
                    end(sh, id, n, Outcome::Refused, &why).await;
                }
            }
        }
        Err(f) => {
            let why = format!("approved, but the write-back failed: {}", f.error);
            end(sh, id, n, Outcome::Refused, &why).await;
        }
    }
}
