//! Recovery after a crash (`kill -9`, a power cut): every session the
//! journal holds open is settled before the service serves again. Before
//! the write: refused and answered. After the write started (the backup
//! and the value sent were journaled first): the write-back machine is
//! resumed from the journaled stage — the new value found is verified as
//! after the machine's own read-back (or rolled back when its check fails),
//! the old one kept, and any other value (someone changed it since) kept
//! too and reported with both values. The new value is never sent twice;
//! a robot waiting on a request the service has seen is answered.

use super::handshake;
use super::rules::{status, Answer, Outcome};
use super::state::{SessionRow, SessionState, StateError};
use super::worker::{end_with, hook, policy, supersede};
use super::{now, Shared};
use crate::rapid::ToolData;
use crate::service::record::SessionLog;
use crate::service::writeback::{
    resume_write_back, Interrupted, KeepError, Settlement, Stage, StageHook, StageRecord, StageSink,
    WriteBackPolicy, WriteTarget,
};
use std::sync::Arc;
use std::time::Duration;

/// Settle what a previous run left open (a crash, `kill -9`): nothing is
/// written twice, and a robot waiting on a request the service has seen is
/// answered.
///
/// # Errors
/// The journal cannot be read.
pub async fn recover(sh: &Arc<Shared>) -> Result<(), StateError> {
    let open = sh.db(|st| st.open_sessions())?;
    if open.is_empty() {
        return Ok(());
    }
    // The controller's request, read directly: the watcher may not have it yet.
    let tc_request = match sh.opts.controller.client() {
        Ok(c) => {
            let r = handshake::read(&c, &sh.place).await;
            let _ = c.logout().await;
            r.ok().map(|(req, _)| req)
        }
        Err(_) => None,
    };
    for row in open {
        let (id, n) = (row.id, row.request);
        let latest = tc_request.unwrap_or(n).max(sh.latest());
        // A held session an operator approved runs its write-back while
        // still held: from `writing` on it is a write in flight, settled as
        // any other (else it would wait again, and expire over a value the
        // controller may hold).
        let in_write = Stage::parse_journal(&row.stage).is_some_and(|(s, _)| s.write_may_have_happened());
        if row.state == SessionState::Held && !in_write {
            if latest > n {
                supersede(sh, id, latest);
            }
            continue; // the worker resumes waiting for the operator
        }
        tracing::warn!(session = id, request = n, stage = %row.stage, "settling a session a previous run left open");
        let mut log = SessionLog::start(
            &sh.state_dir.join("sessions"),
            &crate::service::session::log_label("recover", &row.tool),
            crate::audit::Durability::Disk,
            &format!("serve recover request {n} session {id} tool {}", row.tool),
            None,
        )
        .ok();
        let mut step = |s: &str, d: &str| {
            if let Some(l) = log.as_mut() {
                let _ = l.step(s, d);
            }
        };
        step("interrupted", &format!("session {id} for request {n} was at stage {}", row.stage));
        // From `writing` on, the write may have reached the controller.
        let wrote = Stage::parse_journal(&row.stage).is_some_and(|(s, _)| s.write_may_have_happened());
        let (outcome, answer, why, result) = if row.stage == "answering" {
            let p = sh.db(|st| st.pending_answer_of(id)).ok().flatten();
            match p {
                Some(a) => (
                    row.outcome.as_deref().and_then(Outcome::parse).unwrap_or(Outcome::Answered),
                    a,
                    "answer re-sent after a restart".to_string(),
                    row.result.clone(),
                ),
                None => {
                    let why = "interrupted while answering; the answer was not kept".to_string();
                    (Outcome::Interrupted, Answer::refused(n, status::REFUSED, &why), why, None)
                }
            }
        } else if !wrote {
            let why = format!("toolcal restarted during {}; nothing was written", row.stage);
            (Outcome::Interrupted, Answer::refused(n, status::REFUSED, &why), why, None)
        } else {
            settle_write(sh, &row, hook(sh, id), &mut step).await
        };
        step("settled", &format!("{outcome}: {why}"));
        if let Some(l) = log.take() {
            if let Ok(p) = l.finish() {
                let _ = sh.db(|st| st.report_paths(id, &p, &now()));
            }
        }
        if latest > n {
            supersede(sh, id, latest);
        } else {
            end_with(sh, id, n, outcome, answer, &why, result).await;
        }
    }
    Ok(())
}

/// The recovery log and the journal take the resumed write-back's stages
/// (best effort: recovery goes on if its own log cannot be written; a
/// journal that cannot be written leaves the session open for the next
/// start, which resumes it again).
struct StepSink<'a, F>(&'a mut F, StageHook);

impl<F: FnMut(&str, &str) + Send> StageSink for StepSink<'_, F> {
    fn stage(&mut self, _tool: &str, r: &StageRecord) -> Result<(), KeepError> {
        (self.0)(&r.stage.journal_name(r.ok), &r.detail);
        if let Err(e) = (self.1 .0)(r) {
            tracing::warn!("the journal did not take the resumed stage {}: {e}", r.stage);
        }
        Ok(())
    }
    fn backup(&mut self, _: &str, _: &str, _: &ToolData) -> Result<Option<String>, KeepError> {
        Ok(None)
    }
}

/// A session interrupted after its write started: the same write-back
/// machine, resumed from the journaled stage.
async fn settle_write(
    sh: &Shared,
    row: &SessionRow,
    journal: StageHook,
    step: &mut (impl FnMut(&str, &str) + Send),
) -> (Outcome, Answer, String, Option<String>) {
    let n = row.request;
    let refuse = |why: String| (Answer::refused(n, status::REFUSED, &why), why);
    let (Some(before), Some((stage, _))) = (row.before.clone(), Stage::parse_journal(&row.stage)) else {
        let (a, why) = refuse("interrupted during the write; no backup was journaled; check the tool".into());
        return (Outcome::Unknown, a, why, None);
    };
    let client = match sh.opts.controller.client() {
        Ok(c) => c,
        Err(e) => {
            let (a, why) = refuse(format!("interrupted during the write; controller unusable: {e}"));
            return (Outcome::Unknown, a, why, None);
        }
    };
    // The session's own tool, declared where this service finds it (a tool
    // no longer configured is looked for wherever the task has it), under
    // the policy it was written with.
    let served = sh.served(&row.tool);
    let target = WriteTarget {
        task: sh.opts.config.task.clone(),
        module: served.and_then(|t| t.module.clone()),
        tool: row.tool.clone(),
    };
    let policy = served.map_or_else(
        || WriteBackPolicy {
            allow_running: true,
            envelope: sh.opts.config.envelope,
            ..WriteBackPolicy::default()
        },
        |t| policy(sh, t),
    );
    let interrupted = Interrupted { stage, before: before.clone(), new: row.new.clone() };
    let tool = row.tool.as_str();
    // A controller restarting with the service gets 30 s to come back.
    let report = resume_write_back(
        &client,
        &sh.opts.controller.url,
        &target,
        &interrupted,
        &policy,
        &mut StepSink(step, journal),
        (75, Duration::from_millis(400)),
        &|| sh.stopping(),
    )
    .await;
    let out = match report.settlement() {
        Settlement::Unknown(e) => {
            let (a, why) = refuse(format!("interrupted during the write and {e}; check it"));
            (Outcome::Unknown, a, why, None)
        }
        Settlement::New(text) => (
            Outcome::Verified,
            Answer::verified(n, text.clone()),
            "verified by read-back after a restart".into(),
            Some(text),
        ),
        Settlement::Old => {
            let (a, why) = refuse("interrupted during the write; the old tool is kept".into());
            (Outcome::NotWritten, a, why, None)
        }
        Settlement::RolledBack(why) => {
            let (a, why) = refuse(format!("interrupted during the write, then rolled back: {why}"));
            (Outcome::RolledBack, a, why, None)
        }
        Settlement::Changed(text) => {
            // Neither the backup nor the value sent: someone else set it
            // since. Kept as it is, never overwritten; the operator is told
            // both values (the robot gets the short form).
            let (a, _) = refuse(format!("{tool} changed by someone else; kept; check it"));
            let why = format!(
                "interrupted during the write; {tool} changed by someone else since: it holds {text} (backup \
                 {before}); kept, nothing written"
            );
            (Outcome::Changed, a, why, Some(text))
        }
    };
    let _ = crate::service::writeback::logout(&client).await;
    out
}
