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
//! started → the write-back resumed from its journaled stage (verified →
//! answered 1; the old value kept, rolled back, or a value someone else
//! set kept → answered 2). The rules (which set, which request, jumps) are
//! pure, in [`rules`].

pub mod claim;
pub mod config;
pub mod handshake;
pub mod http;
pub mod inbox;
pub mod origin;
pub mod page;
pub mod recover;
pub mod rules;
pub mod state;
pub mod status;
mod worker;

use crate::service::session::{self, AuditOptions, ControllerTarget};
use crate::service::Context;
use config::{CellConfig, ConfigError, OutOfBounds};
use handshake::Place;
use state::{SessionRow, SessionState, StateError, Store};
pub use status::{Link, Status};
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
    /// The controller refused the credentials at start: a service that
    /// cannot log in would only ever answer "refused", so it does not start.
    #[error("{0}")]
    Credentials(String),
    /// Another service serves this controller ([`claim`]).
    #[error(transparent)]
    Claimed(#[from] claim::ClaimError),
    /// The API cannot listen.
    #[error("listening on {addr}: {message}")]
    Listen {
        /// The address.
        addr: String,
        /// Why.
        message: String,
    },
}

/// Why an operator's decision was not taken ([`Shared::decide`]).
#[derive(Debug, thiserror::Error)]
pub enum DecideError {
    /// No session of that id.
    #[error("no session {0}")]
    NoSession(i64),
    /// The session is not waiting for a decision.
    #[error("session {id} is not held (state {state:?}, outcome {outcome:?})")]
    NotHeld {
        /// The session.
        id: i64,
        /// Its state.
        state: SessionState,
        /// Its outcome, if it ended.
        outcome: Option<String>,
    },
    /// Someone decided first.
    #[error("session {0} has a decision already")]
    Decided(i64),
    /// The journal cannot be read.
    #[error(transparent)]
    State(#[from] StateError),
}

/// A name or reason an operator gave that is not kept ([`Verdict::new`]).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: at most {max} printable characters")]
pub struct VerdictError {
    /// `operator` or `reason`.
    pub field: &'static str,
    /// The longest allowed, characters.
    pub max: usize,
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

/// A decision of an operator on a held session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    /// Write it.
    Approve,
    /// Refuse it.
    Reject,
}

/// A decision with who made it and why: recorded in the journal, the
/// session log and `history`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Verdict {
    /// Approve or reject.
    pub decision: Decision,
    /// The operator's name as given (`unnamed API client` when an API
    /// client gave none; the page's form requires one).
    pub operator: String,
    /// Why, if given.
    pub reason: Option<String>,
}

impl Verdict {
    /// A decision from untrusted text: the name and reason are trimmed and
    /// checked (printable, at most 64 and 200 characters).
    ///
    /// # Errors
    /// A name or reason with control characters or too long.
    pub fn new(
        decision: Decision,
        operator: Option<&str>,
        reason: Option<&str>,
    ) -> Result<Self, VerdictError> {
        let clean = |field: &'static str, s: &str, max: usize| -> Result<String, VerdictError> {
            let t = s.trim();
            if t.chars().count() > max || t.chars().any(char::is_control) {
                return Err(VerdictError { field, max });
            }
            Ok(t.to_string())
        };
        let operator = match operator.map(|o| clean("operator", o, 64)).transpose()? {
            Some(o) if !o.is_empty() => o,
            _ => "unnamed API client".to_string(),
        };
        let reason = reason.map(|r| clean("reason", r, 200)).transpose()?.filter(|r| !r.is_empty());
        Ok(Self { decision, operator, reason })
    }

    /// `approved by NAME (REASON)` / `rejected by NAME (REASON)`.
    #[must_use]
    pub fn describe(&self) -> String {
        let verb = match self.decision {
            Decision::Approve => "approved",
            Decision::Reject => "rejected",
        };
        match &self.reason {
            Some(r) => format!("{verb} by {}: {r}", self.operator),
            None => format!("{verb} by {}", self.operator),
        }
    }
}

/// State shared by the watcher, the worker and the API.
#[derive(Debug)]
pub struct Shared {
    opts: ServeOptions,
    tools: Vec<config::ServedTool>,
    inbox: PathBuf,
    state_dir: PathBuf,
    place: Place,
    store: Mutex<Store>,
    status: Mutex<Status>,
    latest: watch::Sender<i64>,
    decisions: Mutex<Vec<(i64, Verdict)>>,
    wake: Notify,
    ctx: Context,
    shutdown: watch::Sender<bool>,
    /// The hosts the API answers to ([`origin::Hosts`]).
    hosts: origin::Hosts,
    /// The page's CSRF token: random per process, put in the page's forms,
    /// required of every form post (a page of another origin cannot read it).
    csrf: String,
    /// Uploads received at once (`[http] max_uploads`): each holds its
    /// body in memory until it is in the inbox.
    uploads: Arc<tokio::sync::Semaphore>,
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

    /// Run `f` on the journal without holding up the runtime's other
    /// tasks (SQLite with `synchronous = FULL` syncs on every commit): on
    /// the service's multi-thread runtime the worker thread hands its
    /// queue over while `f` runs, so the page and the API never wait on a
    /// session's sync.
    fn db<T>(&self, f: impl FnOnce(&mut Store) -> T) -> T {
        crate::service::blocking(|| f(&mut self.store()))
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
        self.db(|st| st.sessions(tool, limit))
    }

    /// One session and its report JSON.
    ///
    /// # Errors
    /// The database cannot be read.
    pub fn session(&self, id: i64) -> Result<Option<(SessionRow, Option<String>)>, StateError> {
        self.db(|s| {
            Ok(match s.session(id)? {
                Some(r) => Some((r, s.report_json(id)?)),
                None => None,
            })
        })
    }

    /// The tools served.
    #[must_use]
    pub fn tools(&self) -> &[config::ServedTool] {
        &self.tools
    }

    /// The served tool of that name (RAPID names ignore case).
    #[must_use]
    pub fn served(&self, name: &str) -> Option<&config::ServedTool> {
        self.tools.iter().find(|t| t.name.eq_ignore_ascii_case(name))
    }

    /// The cell's settings.
    #[must_use]
    pub fn config(&self) -> &CellConfig {
        &self.opts.config
    }

    /// The hosts the API answers to.
    #[must_use]
    pub fn hosts(&self) -> &origin::Hosts {
        &self.hosts
    }

    /// The page's CSRF token.
    #[must_use]
    pub fn csrf(&self) -> &str {
        &self.csrf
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
    pub fn decide(&self, id: i64, d: Verdict) -> Result<(), DecideError> {
        let row = self.db(|st| st.session(id))?;
        match row {
            None => Err(DecideError::NoSession(id)),
            Some(r) if r.state != SessionState::Held => {
                Err(DecideError::NotHeld { id, state: r.state, outcome: r.outcome })
            }
            Some(_) => {
                let mut ds = self.decisions.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                if ds.iter().any(|(i, _)| *i == id) {
                    return Err(DecideError::Decided(id));
                }
                tracing::info!(session = id, "operator decision: {}", d.describe());
                ds.push((id, d));
                drop(ds);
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
        let c = &self.opts.config;
        let p = inbox::write_set(&self.inbox, name, files, &c.ready_file, c.max_pending_bytes)?;
        self.wake.notify_one();
        Ok(p)
    }

    /// The HTML report of session `id`, from its file.
    #[must_use]
    pub fn report_html(&self, id: i64) -> Option<String> {
        let row = self.db(|st| st.session(id)).ok().flatten()?;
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
    let tools = cfg.served_tools().map_err(|e| ServeError::Usage(e.to_string()))?;
    let inbox = cfg
        .inbox
        .clone()
        .ok_or_else(|| ServeError::Usage("serve needs --inbox DIR (or [inbox] dir)".into()))?;
    let state_dir = cfg
        .state
        .clone()
        .ok_or_else(|| ServeError::Usage("serve needs --state DIR (or [state] dir)".into()))?;
    let addr = cfg.listen_addr().map_err(|e| ServeError::Usage(e.to_string()))?;
    if !addr.ip().is_loopback() && opts.token.as_deref().is_none_or(str::is_empty) {
        return Err(ServeError::Usage(format!(
            "listening on {addr} (not loopback) needs an API token: set TOOLCAL_SERVE_TOKEN or [http] token_file"
        )));
    }
    if !inbox.is_dir() {
        return Err(ServeError::Usage(format!("the inbox {} is not a directory", inbox.display())));
    }
    // Can it log in at all? Wrong credentials stop the service here, named
    // (the password never is); an unreachable controller does not (it may be
    // restarting: the watcher reconnects).
    let place = Place { task: cfg.task.clone(), module: cfg.handshake_module.clone() };
    let mut holder = claim::Holder::new(Duration::from_secs_f64(cfg.claim_heartbeat_s));
    if let Ok(c) = opts.controller.client() {
        let probe = c.system().await;
        if let Err(e @ crate::rws::client::RwsError::Auth { .. }) = probe {
            let _ = c.logout().await;
            return Err(ServeError::Credentials(format!(
                "{e}; set TOOLCAL_RWS_USER / TOOLCAL_RWS_PASSWORD or [controller] credentials_file"
            )));
        }
        let _ = c.logout().await;
    }
    let store = Store::open(&state_dir)?;
    // Is the state writable at all? (A full disk or a read-only mount is
    // refused at start, not found at the first write to a robot.)
    let probe = state_dir.join("sessions");
    std::fs::create_dir_all(&probe)
        .and_then(|()| std::fs::write(probe.join(".write-probe"), b"ok"))
        .map_err(|e| StateError::Io { path: probe.display().to_string(), message: e.to_string() })?;
    // One service per controller: a live claim of another stops us here
    // (after the state directory's own lock, which is local and immediate).
    if let Ok(c) = opts.controller.client() {
        let taken = holder.take(&c, &place).await;
        let _ = c.logout().await;
        taken?;
    }
    let last = store.last_answered()?;
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| ServeError::Listen { addr: addr.to_string(), message: e.to_string() })?;
    let local = listener
        .local_addr()
        .map_err(|e| ServeError::Listen { addr: addr.to_string(), message: e.to_string() })?;
    let hosts = origin::Hosts::new(local, &cfg.http_hosts);
    let cfg_uploads = cfg.max_uploads;
    let (latest, _) = watch::channel(last);
    let (shutdown, _) = watch::channel(false);
    let ctx = opts.context.clone();
    let shared = Arc::new(Shared {
        status: Mutex::new(Status {
            controller: opts.controller.url.clone(),
            link: Link::Connecting,
            tools: tools.iter().map(|t| t.name.clone()).collect(),
            tool: None,
            tc_request: last,
            last_answered: last,
            current: None,
            stage: None,
            tool_locked: None,
        }),
        opts,
        tools,
        inbox,
        state_dir,
        place,
        store: Mutex::new(store),
        latest,
        decisions: Mutex::new(Vec::new()),
        wake: Notify::new(),
        ctx,
        shutdown,
        hosts,
        csrf: {
            let b: [u8; 24] = rand::random();
            b.iter().map(|x| format!("{x:02x}")).collect()
        },
        uploads: Arc::new(tokio::sync::Semaphore::new(cfg_uploads)),
    });
    let base_url = format!("http://{local}");
    let mut tasks = Vec::new();
    let router = http::router(shared.clone());
    let header_timeout = Duration::from_secs_f64(shared.opts.config.header_timeout_s);
    tasks.push(tokio::spawn(http::serve_api(listener, router, header_timeout, shared.shutdown.subscribe())));
    tasks.push(tokio::spawn(watcher(shared.clone())));
    tasks.push(tokio::spawn(heartbeat(shared.clone(), holder)));
    let sh = shared.clone();
    tasks.push(tokio::spawn(async move {
        // What a previous run left open is settled before anything new.
        if let Err(e) = recover::recover(&sh).await {
            tracing::error!("recovery: {e}");
        }
        worker::worker(sh).await;
    }));
    let names = shared.tools.iter().map(|t| t.name.as_str()).collect::<Vec<_>>().join(", ");
    tracing::info!(url = %base_url, tools = %names, controller = %shared.opts.controller.url, "toolcal serve ready");
    Ok(Running { base_url, shared, tasks })
}

impl Running {
    /// Resolves when the service stops by itself (it yielded its claim on
    /// the controller to another service), not by [`Running::stop`].
    pub async fn stopped(&self) {
        let mut stop = self.shared.shutdown.subscribe();
        let _ = stop.wait_for(|s| *s).await;
    }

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

// -------------------------------------------------------------- heartbeat

/// Keep this service's claim on the controller ([`claim`]) and release it
/// at the end. A live claim of another service that this one yields to
/// stops the service: two services never both answer.
async fn heartbeat(sh: Arc<Shared>, mut holder: claim::Holder) {
    let mut stop = sh.shutdown.subscribe();
    let Ok(client) = sh.opts.controller.client() else { return };
    loop {
        tokio::select! {
            _ = stop.wait_for(|s| *s) => break,
            () = tokio::time::sleep(holder.interval()) => {}
        }
        if let Err(e) = holder.beat(&client, &sh.place).await {
            tracing::error!("{e}; this service stops");
            let _ = sh.shutdown.send(true);
            sh.wake.notify_waiters();
            let _ = client.logout().await;
            return;
        }
    }
    holder.release(&client, &sh.place).await;
    let _ = client.logout().await;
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

/// Why `serve`'s secrets could not be had. No message quotes a secret.
#[derive(Debug, thiserror::Error)]
pub enum SecretsError {
    /// A credentials or token file that cannot be read.
    #[error("{path}: {cause}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        cause: std::io::Error,
    },
    /// A credentials file that does not parse (only its line is said).
    #[error(transparent)]
    Credentials(#[from] ConfigError),
    /// A token shorter than 16 characters.
    #[error("{from}: the token must have at least 16 characters")]
    ShortToken {
        /// The token file, or `TOOLCAL_SERVE_TOKEN`.
        from: String,
    },
}

/// Resolve `serve`'s settings: read the token and credentials files named
/// in `cfg` (or the environment).
///
/// # Errors
/// A file that cannot be read or parsed, or a token too short (never
/// quoting a secret).
pub fn secrets(cfg: &CellConfig) -> Result<(crate::rws::client::Credentials, Option<String>), SecretsError> {
    let read = |p: &std::path::Path| {
        std::fs::read_to_string(p)
            .map_err(|cause| SecretsError::Read { path: p.display().to_string(), cause })
    };
    let credentials = match &cfg.credentials_file {
        Some(p) => {
            let (user, password) = config::credentials_from_toml(&read(p)?, &p.display().to_string())?;
            crate::rws::client::Credentials { user, password }
        }
        None => crate::rws::client::Credentials::from_env(),
    };
    let (token, from) = match (&cfg.token_file, std::env::var("TOOLCAL_SERVE_TOKEN")) {
        (Some(p), _) => (Some(read(p)?), p.display().to_string()),
        // An empty variable is no token; an empty token file is refused.
        (None, Ok(t)) if !t.trim().is_empty() => (Some(t), "TOOLCAL_SERVE_TOKEN".to_string()),
        (None, _) => (None, String::new()),
    };
    let token = token.map(|t| t.trim().to_string());
    if token.as_ref().is_some_and(|t| t.len() < 16) {
        return Err(SecretsError::ShortToken { from });
    }
    Ok((credentials, token))
}

/// The controller target of `cfg` with `credentials`.
///
/// # Errors
/// No URL, or a certificate file that cannot be read ([`ServeError::Usage`]).
pub fn target(
    cfg: &CellConfig,
    credentials: crate::rws::client::Credentials,
) -> Result<ControllerTarget, ServeError> {
    use crate::rws::client::{ClientOptions, Format};
    use crate::rws::wire::Dialect;
    let url = cfg
        .controller_url
        .clone()
        .ok_or_else(|| ServeError::Usage("serve needs --controller URL (or [controller] url)".into()))?;
    let trusted = match &cfg.trust_cert {
        Some(p) => Some(std::fs::read(p).map_err(|e| ServeError::Usage(format!("{}: {e}", p.display())))?),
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
