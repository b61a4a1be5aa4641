//! What a session leaves on a controller when its task is cancelled
//! between two awaits (async shell).
//!
//! A session future can be dropped at any `.await`: `serve` stopping, a
//! caller's timeout, a test aborting it. Dropped, it sends nothing more, so
//! without help it would leave its RWS session open (the IRC5's pool is
//! about 70, rws.md §18), maybe mastership held, maybe a tooldata written
//! and not read back. The [`AbortGuard`] is armed for the whole session; on
//! drop it spawns one task that resumes the write-back the session had
//! reached from its last stage ([`writeback::resume_write_back`]: the same
//! machine, read back, verified or rolled back, a value someone else set
//! kept), releases mastership and logs out.
//! [`Aborts::settle`] waits for those tasks and says what each found.
//!
//! The session log is closed by its recorder's own drop with an
//! `interrupted` event (audit::writer); the settlement happens after the
//! log is gone, so it is reported through `tracing` and [`Aborts`].

use super::writeback::{self, Interrupted, KeepError, Settlement, StageRecord, StageSink, WriteTarget};
use crate::rapid::ToolData;
use crate::rws::client::RwsClient;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// How far a session's write-back got, as its stages said.
#[derive(Debug, Clone, Default)]
pub(crate) struct Flight {
    /// The tool being written.
    tool: Option<String>,
    /// The controller's value before (its own literal).
    backup: Option<String>,
    /// The value about to be sent (`writing`).
    new: Option<String>,
    /// The last stage recorded.
    stage: Option<writeback::Stage>,
    /// The write-back's policy (the resumed machine persists and checks as
    /// the interrupted one would have).
    policy: Option<writeback::WriteBackPolicy>,
    /// The write-back returned: what its report said the controller holds
    /// (`new`, `old`, `unknown`).
    ended: Option<writeback::Holds>,
}

/// Shared between a session and its guard.
pub(crate) type SharedFlight = Arc<Mutex<Flight>>;

fn lock(f: &Mutex<Flight>) -> std::sync::MutexGuard<'_, Flight> {
    f.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The write-back is about to start under `policy`.
pub(crate) fn starting(f: &Mutex<Flight>, policy: &writeback::WriteBackPolicy) {
    lock(f).policy = Some(policy.clone());
}

/// Mark the write-back as returned (its report is the truth from here).
pub(crate) fn ended(f: &Mutex<Flight>, report: &writeback::WriteBackReport) {
    lock(f).ended = Some(report.holds);
}

/// A [`StageSink`] that tells the flight what each stage carried, then
/// passes the stage on.
pub(crate) struct Observed<'a> {
    pub(crate) inner: &'a mut dyn StageSink,
    pub(crate) flight: &'a Mutex<Flight>,
}

impl StageSink for Observed<'_> {
    fn stage(&mut self, tool: &str, record: &StageRecord) -> Result<(), KeepError> {
        {
            let mut f = lock(self.flight);
            f.tool = Some(tool.to_string());
            f.stage = Some(record.stage);
            match record.stage {
                writeback::Stage::ReadBefore if record.ok => f.backup.clone_from(&record.value),
                writeback::Stage::Writing => f.new.clone_from(&record.value),
                _ => {}
            }
        }
        self.inner.stage(tool, record)
    }

    fn backup(&mut self, tool: &str, module: &str, value: &ToolData) -> Result<Option<String>, KeepError> {
        self.inner.backup(tool, module, value)
    }
}

/// What a guard found and did after its session was cancelled.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct AbortSettlement {
    /// The tool the write-back had reached, if it had.
    pub tool: Option<String>,
    /// The backup the write-back had recorded.
    pub backup: Option<String>,
    /// The value it was about to send or had sent.
    pub new: Option<String>,
    /// The write settled by reading back (`None`: no write had started, or
    /// the write-back had returned and its report stands).
    pub settlement: Option<Settlement>,
    /// What the resumed write-back last read the tool holding (`new`
    /// while unpersisted and not rolled back is still `new`: the
    /// settlement is then `Unknown`, and this says which value stands).
    pub holds: Option<writeback::Holds>,
    /// The write-back had returned before the cancellation: what it said
    /// the controller holds.
    pub write_back_holds: Option<writeback::Holds>,
    /// Whether the logout was answered.
    pub logged_out: bool,
}

/// The settlements of cancelled sessions, shared by a [`super::Context`].
#[derive(Debug, Clone, Default)]
pub struct Aborts(Arc<Mutex<Vec<tokio::task::JoinHandle<AbortSettlement>>>>);

impl Aborts {
    /// Wait for every guard spawned so far; what each found, in order.
    pub async fn settle(&self) -> Vec<AbortSettlement> {
        let handles: Vec<_> =
            std::mem::take(&mut *self.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner));
        let mut out = Vec::with_capacity(handles.len());
        for h in handles {
            if let Ok(s) = h.await {
                out.push(s);
            }
        }
        out
    }
}

/// Armed for a session's life; settles the controller if dropped armed.
pub(crate) struct AbortGuard {
    client: Arc<RwsClient>,
    url: String,
    task: String,
    module: Option<String>,
    flight: SharedFlight,
    aborts: Aborts,
    armed: bool,
}

impl AbortGuard {
    pub(crate) fn new(
        client: Arc<RwsClient>,
        url: String,
        task: String,
        module: Option<String>,
        flight: SharedFlight,
        aborts: Aborts,
    ) -> Self {
        Self { client, url, task, module, flight, aborts, armed: true }
    }

    /// The session logged out itself: nothing to do on drop.
    pub(crate) fn disarm(&mut self) {
        self.armed = false;
    }
}

impl Drop for AbortGuard {
    fn drop(&mut self) {
        if !self.armed {
            return;
        }
        // Outside a runtime (a session future dropped after its runtime
        // ended) nothing can be sent; the controller's own timeouts end the
        // session.
        let Ok(rt) = tokio::runtime::Handle::try_current() else {
            tracing::warn!("a cancelled session could not log out: no runtime");
            return;
        };
        let (client, url) = (self.client.clone(), self.url.clone());
        let (task, module) = (self.task.clone(), self.module.clone());
        let flight = lock(&self.flight).clone();
        let h = rt.spawn(async move { settle(&client, &url, &task, module, flight).await });
        self.aborts.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push(h);
    }
}

async fn settle(
    client: &RwsClient,
    url: &str,
    task: &str,
    module: Option<String>,
    f: Flight,
) -> AbortSettlement {
    let mut out = AbortSettlement {
        tool: f.tool.clone(),
        backup: f.backup.clone(),
        new: f.new.clone(),
        settlement: None,
        holds: None,
        write_back_holds: f.ended,
        logged_out: false,
    };
    // Only a write that started and whose write-back had not returned is
    // in doubt; before `writing` nothing was sent.
    if let (None, Some(tool), Some(before), Some(new), Some(stage)) =
        (&f.ended, &f.tool, &f.backup, &f.new, f.stage)
    {
        let target = WriteTarget { task: task.to_string(), module, tool: tool.clone() };
        let interrupted = Interrupted { stage, before: before.clone(), new: Some(new.clone()) };
        let policy = f.policy.clone().unwrap_or_default();
        let report = writeback::resume_write_back(
            client,
            url,
            &target,
            &interrupted,
            &policy,
            &mut writeback::NoSink,
            (5, Duration::from_millis(200)),
            &|| false,
        )
        .await;
        let s = report.settlement();
        out.holds = Some(report.holds);
        match &s {
            Settlement::Unknown(why) => {
                tracing::error!(tool, "a cancelled session left {tool} unknown: {why}; check it")
            }
            other => tracing::warn!(tool, "a cancelled session's write settled: {other:?}"),
        }
        out.settlement = Some(s);
    }
    // Mastership first (a real controller frees it with the session too,
    // but a lost logout must not leave it held), then the session itself.
    if let Ok(m) = client.mastership("rapid").await {
        if m.held_by_me {
            let _ = client.release_mastership("rapid").await;
        }
    }
    out.logged_out = writeback::logout(client).await.is_ok();
    if !out.logged_out {
        tracing::warn!("a cancelled session's logout was not answered");
    }
    out
}
