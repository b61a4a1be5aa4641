//! `toolcal serve`: the tool-exchange loop of one cell (async shell).
//!
//! Three tasks share one [`Shared`]:
//! * the **watcher** follows `tcRequest` with [`crate::rws::watch`] (a
//!   subscription, polling when it is refused or lost; reconnecting after a
//!   controller restart) and publishes the latest request number;
//! * the **worker** answers the robot, one session at a time: it waits for
//!   the request's measurement set in the inbox, runs the library session
//!   ([`crate::service::session::run`]: fits, gates, write-back with
//!   read-back), holds a result outside the bounds for an operator when the
//!   policy says so, and writes the answer of `docs/HANDSHAKE.md`;
//! * the **HTTP API and operator page** ([`http`]).
//!
//! Every step is journaled in the state database ([`state`]) before it is
//! taken, so a service killed at any point settles on restart
//! ([`recover`]): before the write → refused and answered; after the write
//! started → read back (verified → answered 1; otherwise the backup is
//! restored and the robot answered 2). The rules (which set, which
//! request, jumps) are pure, in [`rules`].

pub mod config;
pub mod handshake;
pub mod http;
pub mod inbox;
pub mod page;
pub mod rules;
pub mod state;

use crate::rapid::{Record as _, ToolData};
use crate::service::apply::same_at_controller_precision;
use crate::service::record::SessionLog;
use crate::service::session::{
    self, AuditOptions, ControllerTarget, MeasurementSource, PushRequest, SessionRequest,
};
use crate::service::writeback::{StageHook, StageRecord, WriteBackOutcome, WriteBackPolicy, WriteTarget};
use crate::service::{Context, Report, SessionError};
use config::{CellConfig, OutOfBounds};
use handshake::Place;
use rules::{status, Answer};
use state::{Ending, SessionRow, SessionState, StateError, Store};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{watch, Notify};

/// Why the service could not start or stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServeError {
    /// A setting is missing or invalid.
    #[error("{0}")]
    Usage(String),
    /// The state directory cannot be used (or another service holds it).
    #[error(transparent)]
    State(#[from] StateError),
    /// The API cannot listen.
    #[error("listening on {addr}: {message}")]
    Listen {
        /// The address.
        addr: String,
        /// Why.
        message: String,
    },
}

/// Everything `serve` needs, resolved (config file and command line).
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// The cell's settings (`tool`, `inbox` and `state` are required).
    pub config: CellConfig,
    /// The controller.
    pub controller: ControllerTarget,
    /// The API token (required off loopback).
    pub token: Option<String>,
    /// The log-capture registry (the binary's tracing layer).
    pub context: Context,
}

/// What the controller link is doing.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case", tag = "mode")]
pub enum Link {
    /// Not yet connected.
    Connecting,
    /// A subscription delivers changes.
    Subscription,
    /// Polling, and why.
    Polling {
        /// The subscription's refusal or loss.
        because: String,
    },
    /// The controller cannot be reached.
    Down {
        /// The last error.
        error: String,
    },
}

/// The live status (`GET /api/status`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Status {
    /// The controller's URL.
    pub controller: String,
    /// The link.
    pub link: Link,
    /// The tool served.
    pub tool: String,
    /// The latest `tcRequest` seen.
    pub tc_request: i64,
    /// The last request answered.
    pub last_answered: i64,
    /// The session being worked on.
    pub current: Option<i64>,
    /// Its stage.
    pub stage: Option<String>,
    /// The tool changer's `locked` signal, when configured.
    pub tool_locked: Option<String>,
}

/// A decision of an operator on a held session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    /// Write it.
    Approve,
    /// Refuse it.
    Reject,
}

/// State shared by the watcher, the worker and the API.
#[derive(Debug)]
pub struct Shared {
    opts: ServeOptions,
    tool: String,
    inbox: PathBuf,
    state_dir: PathBuf,
    place: Place,
    store: Mutex<Store>,
    status: Mutex<Status>,
    latest: watch::Sender<i64>,
    decisions: Mutex<Vec<(i64, Decision)>>,
    wake: Notify,
    ctx: Context,
    shutdown: watch::Sender<bool>,
}

/// A running service: its API's address and a way to stop it.
#[derive(Debug)]
pub struct Running {
    /// `http://ip:port` of the API and page.
    pub base_url: String,
    shared: Arc<Shared>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

fn now() -> String {
    session::now_utc()
}

impl Shared {
    fn store(&self) -> std::sync::MutexGuard<'_, Store> {
        self.store.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn set_status(&self, f: impl FnOnce(&mut Status)) {
        f(&mut self.status.lock().unwrap_or_else(std::sync::PoisonError::into_inner));
    }

    /// The live status.
    #[must_use]
    pub fn status(&self) -> Status {
        self.status.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone()
    }

    /// The index, newest first.
    ///
    /// # Errors
    /// The database cannot be read.
    pub fn sessions(&self, tool: Option<&str>, limit: usize) -> Result<Vec<SessionRow>, StateError> {
        self.store().sessions(tool, limit)
    }

    /// One session and its report JSON.
    ///
    /// # Errors
    /// The database cannot be read.
    pub fn session(&self, id: i64) -> Result<Option<(SessionRow, Option<String>)>, StateError> {
        let s = self.store();
        Ok(match s.session(id)? {
            Some(r) => Some((r, s.report_json(id)?)),
            None => None,
        })
    }

    /// The served tool.
    #[must_use]
    pub fn tool(&self) -> &str {
        &self.tool
    }

    /// The cell's settings.
    #[must_use]
    pub fn config(&self) -> &CellConfig {
        &self.opts.config
    }

    /// The API token, when one is required.
    #[must_use]
    pub fn token(&self) -> Option<&str> {
        self.opts.token.as_deref()
    }

    /// Record an operator's decision on held session `id`.
    ///
    /// # Errors
    /// The session does not exist or is not held (with its state, for the caller).
    pub fn decide(&self, id: i64, d: Decision) -> Result<(), String> {
        let row = self.store().session(id).map_err(|e| e.to_string())?;
        match row {
            None => Err(format!("no session {id}")),
            Some(r) if r.state != SessionState::Held => {
                Err(format!("session {id} is not held (state {:?}, outcome {:?})", r.state, r.outcome))
            }
            Some(_) => {
                let mut ds = self.decisions.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                if ds.iter().any(|(i, _)| *i == id) {
                    return Err(format!("session {id} has a decision already"));
                }
                ds.push((id, d));
                drop(ds);
                tracing::info!(session = id, decision = ?d, "operator decision");
                self.wake.notify_one();
                Ok(())
            }
        }
    }

    /// Put an uploaded set into the inbox (then it is taken as any other).
    ///
    /// # Errors
    /// The set is refused or cannot be written.
    pub fn upload(&self, name: &str, files: &[(String, Vec<u8>)]) -> Result<PathBuf, inbox::InboxError> {
        let p = inbox::write_set(&self.inbox, name, files, &self.opts.config.ready_file)?;
        self.wake.notify_one();
        Ok(p)
    }

    /// The HTML report of session `id`, from its file.
    #[must_use]
    pub fn report_html(&self, id: i64) -> Option<String> {
        let row = self.store().session(id).ok().flatten()?;
        let path = row.report_file?;
        std::fs::read_to_string(path).ok()
    }

    fn audit(&self, command: String) -> AuditOptions {
        AuditOptions {
            dir: self.state_dir.join("sessions"),
            durability: crate::audit::Durability::Disk,
            command,
            html: true,
        }
    }

    fn latest(&self) -> i64 {
        *self.latest.borrow()
    }

    fn stopping(&self) -> bool {
        *self.shutdown.borrow()
    }
}

/// Start the service: open the state (refused if another service holds
/// it), bind the API, settle what a previous run left, and start the
/// watcher and the worker.
///
/// # Errors
/// Missing settings, the state directory, the listen address.
pub async fn start(opts: ServeOptions) -> Result<Running, ServeError> {
    let cfg = &opts.config;
    let tool = cfg
        .tool
        .clone()
        .ok_or_else(|| ServeError::Usage("serve needs --tool NAME (or [tool] name)".into()))?;
    let inbox = cfg
        .inbox
        .clone()
        .ok_or_else(|| ServeError::Usage("serve needs --inbox DIR (or [inbox] dir)".into()))?;
    let state_dir = cfg
        .state
        .clone()
        .ok_or_else(|| ServeError::Usage("serve needs --state DIR (or [state] dir)".into()))?;
    let addr = cfg.listen_addr().map_err(ServeError::Usage)?;
    if !addr.ip().is_loopback() && opts.token.as_deref().is_none_or(str::is_empty) {
        return Err(ServeError::Usage(format!(
            "listening on {addr} (not loopback) needs an API token: set TOOLCAL_SERVE_TOKEN or [http] token_file"
        )));
    }
    if !inbox.is_dir() {
        return Err(ServeError::Usage(format!("the inbox {} is not a directory", inbox.display())));
    }
    let store = Store::open(&state_dir)?;
    // Is the state writable at all? (A full disk or a read-only mount is
    // refused at start, not found at the first write to a robot.)
    let probe = state_dir.join("sessions");
    std::fs::create_dir_all(&probe)
        .and_then(|()| std::fs::write(probe.join(".write-probe"), b"ok"))
        .map_err(|e| StateError::Io { path: probe.display().to_string(), message: e.to_string() })?;
    let last = store.last_answered()?;
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| ServeError::Listen { addr: addr.to_string(), message: e.to_string() })?;
    let local = listener
        .local_addr()
        .map_err(|e| ServeError::Listen { addr: addr.to_string(), message: e.to_string() })?;
    let place = Place { task: cfg.task.clone(), module: cfg.handshake_module.clone() };
    let (latest, _) = watch::channel(last);
    let (shutdown, _) = watch::channel(false);
    let ctx = opts.context.clone();
    let shared = Arc::new(Shared {
        status: Mutex::new(Status {
            controller: opts.controller.url.clone(),
            link: Link::Connecting,
            tool: tool.clone(),
            tc_request: last,
            last_answered: last,
            current: None,
            stage: None,
            tool_locked: None,
        }),
        opts,
        tool,
        inbox,
        state_dir,
        place,
        store: Mutex::new(store),
        latest,
        decisions: Mutex::new(Vec::new()),
        wake: Notify::new(),
        ctx,
        shutdown,
    });
    let base_url = format!("http://{local}");
    let mut tasks = Vec::new();
    let router = http::router(shared.clone());
    let mut stop = shared.shutdown.subscribe();
    tasks.push(tokio::spawn(async move {
        let serve = axum::serve(listener, router).with_graceful_shutdown(async move {
            let _ = stop.wait_for(|s| *s).await;
        });
        if let Err(e) = serve.await {
            tracing::error!("the API stopped: {e}");
        }
    }));
    tasks.push(tokio::spawn(watcher(shared.clone())));
    tasks.push(tokio::spawn(worker(shared.clone())));
    tracing::info!(url = %base_url, tool = %shared.tool, controller = %shared.opts.controller.url, "toolcal serve ready");
    Ok(Running { base_url, shared, tasks })
}

impl Running {
    /// The shared state (tests, benches).
    #[must_use]
    pub fn shared(&self) -> &Arc<Shared> {
        &self.shared
    }

    /// Stop: the worker finishes or aborts its session and answers the
    /// robot, the watcher ends its subscription and logs out, the API stops.
    pub async fn stop(self) {
        let _ = self.shared.shutdown.send(true);
        self.shared.wake.notify_waiters();
        for t in self.tasks {
            let _ = t.await;
        }
    }
}

// ---------------------------------------------------------------- watcher

async fn watcher(sh: Arc<Shared>) {
    let mut stop = sh.shutdown.subscribe();
    let poll = Duration::from_millis(sh.opts.config.poll_ms);
    let mut resources = vec![sh.place.request_resource()];
    if let Some(sig) = &sh.opts.config.tool_locked_signal {
        resources.push(format!("/rw/iosystem/signals/{sig};state"));
    }
    let refs: Vec<&str> = resources.iter().map(String::as_str).collect();
    while !sh.stopping() {
        let client = match sh.opts.controller.client() {
            Ok(c) => c,
            Err(e) => {
                sh.set_status(|s| s.link = Link::Down { error: e.to_string() });
                tokio::select! { _ = stop.wait_for(|s| *s) => break, () = tokio::time::sleep(Duration::from_secs(1)) => continue }
            }
        };
        let w = tokio::select! {
            _ = stop.wait_for(|s| *s) => break,
            w = client.watch(&refs, poll) => w,
        };
        let mut w = match w {
            Ok(w) => w,
            Err(e) => {
                tracing::warn!("watching tcRequest: {e}");
                sh.set_status(|s| s.link = Link::Down { error: e.to_string() });
                let _ = client.logout().await;
                // A setting that cannot work (an unknown signal, wrong credentials) is
                // said every 2 s, not at the polling rate.
                tokio::select! { _ = stop.wait_for(|s| *s) => break, () = tokio::time::sleep(poll.max(Duration::from_secs(2))) => continue }
            }
        };
        let publish = |sh: &Shared, values: &[String], w_link: Link| {
            if let Ok(n) = handshake::request_number(&values[0]) {
                sh.latest.send_if_modified(|v| {
                    let changed = *v != n;
                    *v = n;
                    changed
                });
                sh.set_status(|s| s.tc_request = n);
            }
            let locked = values.get(1).cloned();
            sh.set_status(|s| {
                s.link = w_link;
                s.tool_locked = locked;
            });
        };
        let link_of = |w: &crate::rws::watch::Watch<'_>| match w.polling_because() {
            Some(b) => Link::Polling { because: b.to_string() },
            None => Link::Subscription,
        };
        publish(&sh, w.values(), link_of(&w));
        loop {
            let ev = tokio::select! {
                _ = stop.wait_for(|s| *s) => break,
                ev = w.next() => ev,
            };
            match ev {
                Ok(_) => publish(&sh, w.values(), link_of(&w)),
                Err(e) => {
                    sh.set_status(|s| s.link = Link::Down { error: e.to_string() });
                    tokio::select! { _ = stop.wait_for(|s| *s) => break, () = tokio::time::sleep(poll) => {} }
                }
            }
        }
        let _ = w.close().await;
        let _ = client.logout().await;
    }
    tracing::info!("watcher stopped");
}

// ----------------------------------------------------------------- worker

/// How waiting ended.
enum Waited<T> {
    Got(T),
    Superseded(i64),
    TimedOut,
    Stopping,
}

async fn worker(sh: Arc<Shared>) {
    if let Err(e) = recover(&sh).await {
        tracing::error!("recovery: {e}");
    }
    let mut latest = sh.latest.subscribe();
    let mut stop = sh.shutdown.subscribe();
    loop {
        if sh.stopping() {
            break;
        }
        // Held sessions first (at most one: one session at a time per tool).
        let held = sh
            .store()
            .open_sessions()
            .unwrap_or_default()
            .into_iter()
            .find(|r| r.state == SessionState::Held);
        if let Some(h) = held {
            handle_held(&sh, h).await;
            continue;
        }
        let last = sh.store().last_answered().unwrap_or(i64::MAX);
        sh.set_status(|s| s.last_answered = last);
        if let Some(n) = rules::owed(sh.latest(), last) {
            handle_request(&sh, n).await;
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
    if let Err(e) = sh.store().stage(id, stage, &now()) {
        tracing::error!(session = id, "journaling stage {stage}: {e}");
    }
    sh.set_status(|s| {
        s.current = Some(id);
        s.stage = Some(stage.into());
    });
}

/// A taken set's files, or why it cannot be read.
type SetFiles = Result<Vec<(String, Vec<u8>)>, String>;

/// Wait for the request's measurement set, a newer request, the timeout or a stop.
async fn wait_for_set(sh: &Shared, id: i64, n: i64, seen_ms: i64) -> Waited<(String, SetFiles)> {
    let cfg = &sh.opts.config;
    let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(cfg.set_timeout_s);
    let early_ms = (cfg.early_s * 1e3) as i64;
    let mut latest = sh.latest.subscribe();
    let mut stop = sh.shutdown.subscribe();
    loop {
        if sh.stopping() {
            return Waited::Stopping;
        }
        if sh.latest() > n {
            return Waited::Superseded(sh.latest());
        }
        let used = sh.store().used_sets().unwrap_or_default();
        match inbox::scan(&sh.inbox, &cfg.ready_file, &used) {
            Ok((cands, bad)) => {
                let pick = rules::pick_set(&cands, &used, seen_ms, early_ms);
                for (name, why) in &pick.skipped {
                    let digest =
                        cands.iter().find(|c| c.name == *name).map(|c| c.digest.clone()).unwrap_or_default();
                    let note = match why {
                        rules::Skip::Stale => "stale: ready before the request's window".to_string(),
                        rules::Skip::Duplicate { of } => format!("duplicate of {of}"),
                    };
                    tracing::warn!(set = %name, "measurement set passed over: {note}");
                    let _ = sh.store().mark_set(name, &digest, None, &note, &now());
                }
                if let Some(name) = pick.chosen {
                    let digest =
                        cands.iter().find(|c| c.name == name).map(|c| c.digest.clone()).unwrap_or_default();
                    // Taken before it is read: a crash never lets two sessions use it.
                    if let Err(e) = sh.store().mark_set(&name, &digest, Some(id), "taken", &now()) {
                        tracing::error!("journaling the set: {e}");
                    }
                    // An unreadable set is taken too, and refused with its reason.
                    if let Some((_, e)) = bad.iter().find(|(b, _)| *b == name) {
                        return Waited::Got((name, Err(e.to_string())));
                    }
                    let files =
                        inbox::read_set(&sh.inbox.join(&name), &cfg.ready_file).map_err(|e| e.to_string());
                    return Waited::Got((name, files));
                }
            }
            Err(e) => tracing::warn!("scanning the inbox: {e}"),
        }
        // Inbox changes are not pushed by the file system here; a request
        // in progress looks every 50 ms (idle, the worker does not scan).
        tokio::select! {
            () = tokio::time::sleep_until(deadline) => return Waited::TimedOut,
            () = tokio::time::sleep(Duration::from_millis(50)) => {}
            () = sh.wake.notified() => {}
            _ = latest.changed() => {}
            _ = stop.wait_for(|s| *s) => return Waited::Stopping,
        }
    }
}

fn hook(sh: &Arc<Shared>, id: i64) -> StageHook {
    let sh = sh.clone();
    StageHook(Arc::new(move |r: &StageRecord| {
        let t = now();
        let mut s = sh.store();
        let result = match (r.stage.as_str(), r.ok) {
            ("read_before", true) => s.values(id, r.value.as_deref(), None, "read_before", &t),
            ("writing", true) => s.values(id, None, r.value.as_deref(), "writing", &t),
            (stage, ok) => s.stage(id, &if ok { stage.to_string() } else { format!("{stage}_failed") }, &t),
        };
        drop(s);
        sh.set_status(|st| st.stage = Some(r.stage.clone()));
        result.map_err(|e| e.to_string())
    }))
}

fn policy(sh: &Shared) -> WriteBackPolicy {
    WriteBackPolicy {
        bounds: sh.opts.config.bounds,
        // The robot program waits in WaitUntil: RAPID runs during the write.
        allow_running: true,
        ..WriteBackPolicy::default()
    }
}

async fn handle_request(sh: &Arc<Shared>, n: i64) {
    let seen_ms = inbox::now_ms();
    let begun = sh.store().begin(&sh.tool, n, &now());
    let id = match begun {
        Ok(id) => id,
        Err(e) => {
            // No journal, no session: tell the robot why.
            tracing::error!(request = n, "journaling the request: {e}");
            let a = Answer::refused(n, status::REFUSED, &format!("toolcal state not writable: {e}"));
            let _ = send_answer(sh, None, &a).await;
            let _ = sh.store().set_answered(n);
            // Do not spin on a broken disk.
            tokio::time::sleep(Duration::from_secs(1)).await;
            return;
        }
    };
    tracing::info!(request = n, session = id, "request seen; waiting for its measurement set");
    stage(sh, id, "waiting_for_set");
    if let Some(sig) = &sh.opts.config.tool_locked_signal {
        if sh.status().tool_locked.as_deref() == Some("0") {
            let why = format!("tool changer: {sig} is 0 (tool not locked)");
            return end(sh, id, n, "refused", Answer::refused(n, status::REFUSED, &why), &why).await;
        }
    }
    let (name, files) = match wait_for_set(sh, id, n, seen_ms).await {
        Waited::Got(x) => x,
        Waited::Superseded(m) => return supersede(sh, id, m),
        Waited::TimedOut => {
            let why = format!("no measurement set arrived within {} s", sh.opts.config.set_timeout_s);
            return end(sh, id, n, "refused", Answer::refused(n, status::REFUSED, &why), &why).await;
        }
        Waited::Stopping => {
            let why = "toolcal stopped before the measurement arrived".to_string();
            return end(sh, id, n, "refused", Answer::refused(n, status::REFUSED, &why), &why).await;
        }
    };
    let files = match files {
        Ok(f) => f,
        Err(e) => {
            let why = format!("measurement set {name}: {e}");
            return end(sh, id, n, "refused", Answer::refused(n, status::REFUSED, &why), &why).await;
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
        if let Some(other) = set.config.tool.name.as_deref().filter(|t| !t.eq_ignore_ascii_case(&sh.tool)) {
            let why = format!("set {name} is for tool {other}, not {}", sh.tool);
            return end(sh, id, n, "refused", Answer::refused(n, status::REFUSED, &why), &why).await;
        }
    }
    stage(sh, id, "calibrating");
    let mut req = SessionRequest::offline(MeasurementSource::Files {
        // The set's name, not its path: tcMessage has 80 characters, and
        // the reason must fit (the path is in the log and the index).
        source: name.clone(),
        files,
    });
    req.tool = Some(sh.tool.clone());
    req.task.clone_from(&sh.opts.config.task);
    req.module.clone_from(&sh.opts.config.module);
    req.controller = Some(sh.opts.controller.clone());
    req.bounds = Some(sh.opts.config.bounds);
    req.write_back = Some(policy(sh));
    req.audit = Some(sh.audit(format!("serve request {n} session {id} set {name}")));
    req.stage_hook = Some(hook(sh, id));
    let result = session::run(req, &sh.ctx).await;
    let report = match result {
        Ok(r) => r,
        Err(f) => {
            let (outcome, st) = match &f.error {
                SessionError::Calibration { error, .. }
                    if matches!(**error, crate::calibration::pipeline::CalibrationError::Quality { .. }) =>
                {
                    ("quality", status::REFUSED)
                }
                _ => ("refused", status::REFUSED),
            };
            let why = f.error.to_string();
            tracing::warn!(request = n, "session refused: {why}");
            if let Some(a) = &f.audit_file {
                let _ = sh.store().report_paths(id, a, &now());
            }
            return end(sh, id, n, outcome, Answer::refused(n, st, &why), &why).await;
        }
    };
    let _ = sh.store().report(id, &report, &now());
    let Some(wb) = report.write_back.clone() else {
        let why = "internal: the session did not write back".to_string();
        return end(sh, id, n, "refused", Answer::refused(n, status::REFUSED, &why), &why).await;
    };
    match &wb.outcome {
        WriteBackOutcome::Verified => {
            let v = wb.new.clone().unwrap_or_default();
            end_with(sh, id, n, "verified", Answer::verified(n, v.clone()), "", Some(v)).await;
        }
        WriteBackOutcome::Refused { cause, message } if cause == "out_of_bounds" => {
            match sh.opts.config.out_of_bounds {
                OutOfBounds::Refuse => {
                    end(
                        sh,
                        id,
                        n,
                        "out_of_bounds",
                        Answer::refused(n, status::OUT_OF_BOUNDS, message),
                        message,
                    )
                    .await;
                }
                OutOfBounds::Hold => {
                    let b = sh.opts.config.bounds;
                    let message = &match &wb.change_from_current {
                        Some(c) => format!(
                            "the change from the controller's current {} is {:.3} mm, {:.3}° (bounds {} mm, {}°): \
                             approve to write it, or reject",
                            sh.tool, c.position_mm, c.angle_deg, b.position_mm, b.angle_deg
                        ),
                        None => message.clone(),
                    };
                    let until = inbox::now_ms() + (sh.opts.config.approval_timeout_s * 1e3) as i64;
                    let change = wb.change_from_current.as_ref().map(|c| (c.position_mm, c.angle_deg));
                    let proposal = wb.new.clone().unwrap_or_else(|| report.tooldata.clone());
                    let held = sh.store().hold(id, &proposal, change, message, until, &report, &now());
                    if let Err(e) = held {
                        let why = format!("could not hold for an operator: {e}");
                        return end(
                            sh,
                            id,
                            n,
                            "out_of_bounds",
                            Answer::refused(n, status::OUT_OF_BOUNDS, &why),
                            &why,
                        )
                        .await;
                    }
                    tracing::warn!(request = n, session = id, "held for an operator: {message}");
                    sh.set_status(|s| s.stage = Some("held".into()));
                    // The worker's loop takes held sessions next.
                }
            }
        }
        other => {
            let why = wb.summary();
            let outcome = match other {
                WriteBackOutcome::RolledBack { .. } => "rolled_back",
                WriteBackOutcome::Unknown { .. } => "unknown",
                _ => "refused",
            };
            end(sh, id, n, outcome, Answer::refused(n, status::REFUSED, &why), &why).await;
        }
    }
}

fn supersede(sh: &Shared, id: i64, by: i64) {
    let why = format!("superseded by request {by}: the robot no longer waits for this one");
    tracing::warn!(session = id, "{why}");
    close_unanswered(sh, id, "superseded", why, None);
}

async fn end(sh: &Arc<Shared>, id: i64, n: i64, outcome: &str, a: Answer, why: &str) {
    end_with(sh, id, n, outcome, a, why, None).await;
}

/// Answer the robot (unless a newer request overtook this one) and close
/// the session in the journal.
async fn end_with(
    sh: &Arc<Shared>,
    id: i64,
    n: i64,
    outcome: &str,
    a: Answer,
    why: &str,
    result: Option<String>,
) {
    if sh.latest() > n {
        let why = format!("{why} (not answered: superseded by request {})", sh.latest());
        return close_unanswered(sh, id, outcome, why, result);
    }
    stage(sh, id, "answering");
    let _ = sh.store().pending_answer(id, &a, &now());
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
            }
        }
    }
    let e = Ending { outcome: outcome.into(), status: Some(a.status), message: why.into(), result };
    if let Err(err) = sh.store().finish(id, &e, Some(n), &now()) {
        tracing::error!("journaling the answer: {err}");
    }
    tracing::info!(request = n, status = a.status, outcome, "answered");
    sh.set_status(|s| {
        s.current = None;
        s.stage = None;
        s.last_answered = n;
    });
}

/// End a session without an answer (superseded, or the answer could not be
/// delivered before a stop): recorded, and the robot is not waiting for it
/// or will time out.
fn close_unanswered(sh: &Shared, id: i64, outcome: &str, message: String, result: Option<String>) {
    let e = Ending { outcome: outcome.into(), status: None, message, result };
    if let Err(err) = sh.store().finish(id, &e, None, &now()) {
        tracing::error!("journaling: {err}");
    }
    sh.set_status(|s| {
        s.current = None;
        s.stage = None;
    });
}

async fn send_answer(sh: &Shared, id: Option<i64>, a: &Answer) -> Result<(), String> {
    let client = sh.opts.controller.client().map_err(|e| e.to_string())?;
    let r = handshake::answer(&client, &sh.place, a).await;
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
        Waited::Got(Decision::Reject) => {
            let why = "rejected by the operator (outside the bounds)";
            end(sh, id, n, "rejected", Answer::refused(n, status::OUT_OF_BOUNDS, why), why).await;
        }
        Waited::Got(Decision::Approve) => approve(sh, id, n).await,
        Waited::Superseded(m) => {
            // Held, never written: refuse it so that nobody approves it later.
            supersede(sh, id, m);
        }
        Waited::TimedOut => {
            let why =
                format!("held {} s for an operator; nobody answered", sh.opts.config.approval_timeout_s);
            end(sh, id, n, "expired", Answer::refused(n, status::OUT_OF_BOUNDS, &why), &why).await;
        }
        Waited::Stopping => {
            let why = "toolcal stopped while the result was held for an operator";
            end(sh, id, n, "stopped", Answer::refused(n, status::OUT_OF_BOUNDS, why), why).await;
        }
    }
}

fn take_decision(sh: &Shared, id: i64) -> Option<Decision> {
    let mut ds = sh.decisions.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let i = ds.iter().position(|(s, _)| *s == id)?;
    Some(ds.remove(i).1)
}

async fn approve(sh: &Arc<Shared>, id: i64, n: i64) {
    stage(sh, id, "approved");
    let json = sh.store().report_json(id).ok().flatten().unwrap_or_default();
    let report = match Report::parse(&json, &format!("held session {id}")) {
        Ok(r) => r,
        Err(e) => {
            let why = format!("approved, but the held result cannot be read back: {e}");
            return end(sh, id, n, "refused", Answer::refused(n, status::REFUSED, &why), &why).await;
        }
    };
    let mut policy = policy(sh);
    policy.allow_out_of_bounds = true;
    let req = PushRequest {
        report_bytes: json.clone().into_bytes(),
        report,
        source: format!("held session {id}"),
        controller: sh.opts.controller.clone(),
        target: WriteTarget {
            task: sh.opts.config.task.clone(),
            module: sh.opts.config.module.clone(),
            tool: sh.tool.clone(),
        },
        policy,
        audit: sh.audit(format!("serve approve request {n} session {id}")),
        stage_hook: Some(hook(sh, id)),
    };
    match session::push(req, &sh.ctx).await {
        Ok(r) => {
            let _ = sh.store().report(id, &r, &now());
            let wb = r.write_back.clone();
            match wb.as_ref().map(|w| &w.outcome) {
                Some(WriteBackOutcome::Verified) => {
                    let v = wb.and_then(|w| w.new).unwrap_or_default();
                    end_with(
                        sh,
                        id,
                        n,
                        "verified",
                        Answer::verified(n, v.clone()),
                        "approved by the operator",
                        Some(v),
                    )
                    .await;
                }
                _ => {
                    let why = wb.map(|w| w.summary()).unwrap_or_else(|| "not written".into());
                    end(sh, id, n, "refused", Answer::refused(n, status::REFUSED, &why), &why).await;
                }
            }
        }
        Err(f) => {
            let why = format!("approved, but the write-back failed: {}", f.error);
            end(sh, id, n, "refused", Answer::refused(n, status::REFUSED, &why), &why).await;
        }
    }
}

// --------------------------------------------------------------- recovery

/// Settle what a previous run left open (a crash, `kill -9`): nothing is
/// written twice, and a robot waiting on a request the service has seen is
/// answered.
///
/// # Errors
/// The journal cannot be read.
pub async fn recover(sh: &Arc<Shared>) -> Result<(), StateError> {
    let open = sh.store().open_sessions()?;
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
        if row.state == SessionState::Held {
            if latest > n {
                supersede(sh, id, latest);
            }
            continue; // the worker resumes waiting for the operator
        }
        tracing::warn!(session = id, request = n, stage = %row.stage, "settling a session a previous run left open");
        let mut log = SessionLog::start(
            &sh.state_dir.join("sessions"),
            &format!("recover_{}", sh.tool),
            crate::audit::Durability::Disk,
            &format!("serve recover request {n} session {id}"),
            None,
        )
        .ok();
        let mut step = |s: &str, d: &str| {
            if let Some(l) = log.as_mut() {
                let _ = l.step(s, d);
            }
        };
        step("interrupted", &format!("session {id} for request {n} was at stage {}", row.stage));
        let wrote = matches!(
            row.stage.as_str(),
            "writing"
                | "written"
                | "written_failed"
                | "persisted"
                | "persisted_failed"
                | "read_back"
                | "read_back_failed"
                | "rolled_back"
                | "rolled_back_failed"
        );
        let (outcome, answer, why, result) = if row.stage == "answering" {
            let p = sh.store().pending_answer_of(id).ok().flatten();
            match p {
                Some(a) => (
                    row.outcome.clone().unwrap_or_else(|| "answered".into()),
                    a,
                    "answer re-sent after a restart".to_string(),
                    row.result.clone(),
                ),
                None => {
                    let why = "interrupted while answering; the answer was not kept".to_string();
                    ("interrupted".into(), Answer::refused(n, status::REFUSED, &why), why, None)
                }
            }
        } else if !wrote {
            let why = format!("toolcal restarted during {}; nothing was written", row.stage);
            ("interrupted".into(), Answer::refused(n, status::REFUSED, &why), why, None)
        } else {
            settle_write(sh, &row, &mut step).await
        };
        step("settled", &format!("{outcome}: {why}"));
        if let Some(l) = log.take() {
            if let Ok(p) = l.finish() {
                let _ = sh.store().report_paths(id, &p, &now());
            }
        }
        if latest > n {
            supersede(sh, id, latest);
        } else {
            end_with(sh, id, n, &outcome, answer, &why, result).await;
        }
    }
    Ok(())
}

/// A session interrupted after its write started: read the controller.
async fn settle_write(
    sh: &Shared,
    row: &SessionRow,
    step: &mut impl FnMut(&str, &str),
) -> (String, Answer, String, Option<String>) {
    let n = row.request;
    let refuse = |why: String| (Answer::refused(n, status::REFUSED, &why), why);
    let parse = |s: &Option<String>| s.as_deref().and_then(|t| ToolData::parse(t).ok());
    let (Some(before), new) = (parse(&row.before), parse(&row.new)) else {
        let (a, why) = refuse("interrupted during the write; no backup was journaled; check the tool".into());
        return ("unknown".into(), a, why, None);
    };
    let client = match sh.opts.controller.client() {
        Ok(c) => c,
        Err(e) => {
            let (a, why) = refuse(format!("interrupted during the write; controller unusable: {e}"));
            return ("unknown".into(), a, why, None);
        }
    };
    let (task, module, tool) = (&sh.opts.config.task, sh.opts.config.module.as_deref(), sh.tool.as_str());
    async fn read(
        c: &crate::rws::client::RwsClient,
        (task, module, tool): (&str, Option<&str>, &str),
    ) -> Result<(ToolData, String), String> {
        let v = c.symbol_value(task, module, tool).await.map_err(|e| e.to_string())?;
        ToolData::parse(&v).map(|t| (t, v.clone())).map_err(|e| format!("{v:?}: {e}"))
    }
    let at = (task.as_str(), module, tool);
    let mut tries = 0;
    let current = loop {
        match read(&client, at).await {
            Ok(v) => break Ok(v),
            // A controller restarting with the service gets 30 s to come back.
            Err(e) if tries >= 75 || sh.stopping() => break Err(e),
            Err(_) => {
                tries += 1;
                tokio::time::sleep(Duration::from_millis(400)).await;
            }
        }
    };
    let out = match current {
        Err(e) => {
            let (a, why) =
                refuse(format!("interrupted during the write and {tool} cannot be read ({e}); check it"));
            ("unknown".into(), a, why, None)
        }
        Ok((cur, text)) if new.as_ref().is_some_and(|nw| same_at_controller_precision(&cur, nw)) => {
            step("read_back", &format!("{tool} holds the new value: verified"));
            (
                "verified".into(),
                Answer::verified(n, text.clone()),
                "verified by read-back after a restart".into(),
                Some(text),
            )
        }
        Ok((cur, _)) if same_at_controller_precision(&cur, &before) => {
            step("read_back", &format!("{tool} holds the old value; nothing to restore"));
            let (a, why) = refuse("interrupted during the write; the old tool is kept".into());
            ("not_written".into(), a, why, None)
        }
        Ok((_, text)) => {
            step("read_back", &format!("{tool} holds neither value ({text}); restoring the backup"));
            let b = before.to_string();
            let restore = client.with_mastership("rapid", || client.set_symbol(task, module, tool, &b)).await;
            match (restore, read(&client, at).await) {
                (_, Ok((cur, _))) if same_at_controller_precision(&cur, &before) => {
                    step("rolled_back", "backup restored and verified");
                    let (a, why) = refuse("interrupted during the write; backup restored".into());
                    ("rolled_back".into(), a, why, None)
                }
                (r, _) => {
                    let (a, why) = refuse(format!(
                        "interrupted during the write; restoring the backup failed ({r:?}); load the backup module"
                    ));
                    ("unknown".into(), a, why, None)
                }
            }
        }
    };
    let _ = crate::service::writeback::logout(&client).await;
    out
}

/// Resolve `serve`'s settings: read the token and credentials files named
/// in `cfg` (or the environment).
///
/// # Errors
/// A file that cannot be read or parsed (never quoting a secret).
pub fn secrets(cfg: &CellConfig) -> Result<(crate::rws::client::Credentials, Option<String>), String> {
    let d = crate::rws::client::Credentials::default();
    let credentials = match &cfg.credentials_file {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            let (user, password) =
                config::credentials_from_toml(&text, &p.display().to_string()).map_err(|e| e.to_string())?;
            crate::rws::client::Credentials { user, password }
        }
        None => crate::rws::client::Credentials {
            user: std::env::var("TOOLCAL_RWS_USER").unwrap_or(d.user),
            password: std::env::var("TOOLCAL_RWS_PASSWORD").unwrap_or(d.password),
        },
    };
    let token = match (&cfg.token_file, std::env::var("TOOLCAL_SERVE_TOKEN")) {
        (Some(p), _) => {
            let t = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            let t = t.trim().to_string();
            if t.len() < 16 {
                return Err(format!("{}: the token must have at least 16 characters", p.display()));
            }
            Some(t)
        }
        (None, Ok(t)) if !t.trim().is_empty() => {
            let t = t.trim().to_string();
            if t.len() < 16 {
                return Err("TOOLCAL_SERVE_TOKEN must have at least 16 characters".into());
            }
            Some(t)
        }
        _ => None,
    };
    Ok((credentials, token))
}

/// The controller target of `cfg` with `credentials`.
///
/// # Errors
/// No URL, or a certificate file that cannot be read.
pub fn target(
    cfg: &CellConfig,
    credentials: crate::rws::client::Credentials,
) -> Result<ControllerTarget, String> {
    use crate::rws::client::{ClientOptions, Format};
    use crate::rws::wire::Dialect;
    let url = cfg.controller_url.clone().ok_or("serve needs --controller URL (or [controller] url)")?;
    let trusted = match &cfg.trust_cert {
        Some(p) => Some(std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()))?),
        None => None,
    };
    Ok(ControllerTarget {
        url,
        options: ClientOptions {
            format: Format::Xhtml,
            timeout: Duration::from_secs_f64(cfg.timeout_s),
            dialect: if cfg.rws2 { Dialect::Rws2 } else { Dialect::Rws1 },
            trusted_certificate_pem: trusted,
        },
        credentials,
    })
}
