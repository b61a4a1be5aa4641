//! The async RWS client (I/O shell over reqwest), RWS 1.0 and 2.0 behind
//! one API.
//!
//! One `reqwest::Client` with a cookie store (it keeps `-http-session-` and
//! `ABBCX`), connections kept alive, requests serialised by the caller.
//! RWS 1.0 authentication: send; on 401 answer the Digest challenge once and
//! resend; the session cookies then carry later requests; a later 401 (a
//! controller restart) repeats the handshake once. RWS 2.0: HTTPS, Basic on
//! every request, versioned media types (`application/hal+json;v=2.0`,
//! `application/x-www-form-urlencoded;v=2.0`), moved paths
//! ([`wire::Dialect`]); a self-signed controller certificate is trusted
//! only when configured ([`super::tls`]). Idempotent GETs retry transport
//! failures twice with backoff; writes are never retried blindly.
//! Credentials never appear in errors, logs or `Debug` output.

use super::digest;
use super::wire::{self, Body, Coordinate, Dialect, Item, JointTarget, Mastership, RobTarget, WireError};
use std::time::Duration;

/// User and password (from the environment or a config file, never the
/// command line). `Debug` prints the user only.
#[derive(Clone)]
pub struct Credentials {
    /// User.
    pub user: String,
    /// Password.
    pub password: String,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Credentials").field("user", &self.user).field("password", &"<redacted>").finish()
    }
}

impl Default for Credentials {
    /// ABB's documented default user (rws.md §2.1).
    fn default() -> Self {
        Self { user: "Default User".into(), password: "robotics".into() }
    }
}

/// Errors of the client: transport, HTTP and controller apart.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RwsError {
    /// The connection failed or timed out.
    #[error("{method} {path}: transport error: {message}")]
    Transport {
        /// Method.
        method: &'static str,
        /// Path (no credentials ever appear in paths).
        path: String,
        /// What failed.
        message: String,
    },
    /// Authentication was refused.
    #[error("{path}: the controller refused the credentials of user {user:?} (HTTP {status})")]
    Auth {
        /// Path.
        path: String,
        /// User name.
        user: String,
        /// HTTP status.
        status: u16,
    },
    /// The controller refused with a return code.
    #[error("{path}: HTTP {http_status}, controller code {code} {}: {message}", name.unwrap_or("(unknown code)"))]
    Controller {
        /// Path.
        path: String,
        /// HTTP status.
        http_status: u16,
        /// Return code.
        code: i64,
        /// Symbolic name.
        name: Option<&'static str>,
        /// The controller's message.
        message: String,
    },
    /// An HTTP error without a readable status body (e.g. 503 session cap).
    #[error("{path}: HTTP {status}{}", match *status {
        503 => " (the controller has no free session: log out other clients)",
        404 => " (no such resource: a wrong path, or one this RobotWare does not have)",
        _ => "",
    })]
    Http {
        /// Path.
        path: String,
        /// Status.
        status: u16,
    },
    /// The answer could not be read.
    #[error("{path}: {source}")]
    Wire {
        /// Path.
        path: String,
        /// Why.
        source: WireError,
    },
    /// Something this client does not do (it says what).
    #[error("not supported: {what}")]
    Unsupported {
        /// What was asked.
        what: String,
    },
    /// The controller URL cannot be right (no scheme, a path, the wrong
    /// scheme for the dialect); nothing was sent.
    #[error("controller URL {url:?}: {reason}")]
    Url {
        /// As given.
        url: String,
        /// What is wrong and how to write it.
        reason: String,
    },
    /// The controller speaks the other RWS dialect (seen from the
    /// authentication it asks for).
    #[error("{path}: {message}")]
    Dialect {
        /// Path.
        path: String,
        /// What the controller asked for and what to pass.
        message: String,
    },
}

/// Body format requested.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// XHTML (RWS default).
    Xhtml,
    /// `?json=1`.
    Json,
}

/// How to talk to a controller.
#[derive(Debug, Clone)]
pub struct ClientOptions {
    /// Body format.
    pub format: Format,
    /// Per-request timeout.
    pub timeout: Duration,
    /// RWS 1.0 (IRC5) or 2.0 (OmniCore).
    pub dialect: Dialect,
    /// PEM certificate(s) to trust as they are, besides the public roots
    /// (an OmniCore's self-signed certificate). `None`: public roots only.
    pub trusted_certificate_pem: Option<Vec<u8>>,
}

impl ClientOptions {
    /// RWS 1.0 with `format` and `timeout`, public roots only.
    #[must_use]
    pub fn rws1(format: Format, timeout: Duration) -> Self {
        Self { format, timeout, dialect: Dialect::Rws1, trusted_certificate_pem: None }
    }
}

/// One request as the audit log records it: never credentials, cookies or
/// nonces (the path carries none).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Exchange {
    /// Method.
    pub method: &'static str,
    /// Path and query as sent.
    pub path: String,
    /// HTTP status of the final answer (0 = transport failure).
    pub status: u16,
    /// Controller return code of an error body, as text (empty if none).
    pub controller_code: String,
    /// Wall time, ms.
    pub duration_ms: f64,
}

/// The client.
pub struct RwsClient {
    exchanges: std::sync::Mutex<Vec<Exchange>>,
    http: reqwest::Client,
    /// The cookie jar, shared with the WebSocket handshake of subscriptions.
    jar: std::sync::Arc<reqwest::cookie::Jar>,
    base: String,
    credentials: Credentials,
    format: Format,
    dialect: Dialect,
    /// The TLS configuration, shared with the subscription socket.
    tls: std::sync::Arc<rustls::ClientConfig>,
    challenge: tokio::sync::Mutex<Option<(digest::Challenge, u32)>>,
}

impl std::fmt::Debug for RwsClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RwsClient")
            .field("base", &self.base)
            .field("user", &self.credentials.user)
            .finish_non_exhaustive()
    }
}

struct Answer {
    status: u16,
    /// `WWW-Authenticate` of a 401.
    www: Option<String>,
    location: Option<String>,
    content_type: String,
    /// The body as text (lossy for binary files; see `bytes`).
    body: String,
    /// The body exactly as received.
    bytes: Vec<u8>,
}

impl RwsClient {
    /// A client for `base_url` (e.g. `http://192.168.125.1`).
    ///
    /// # Errors
    /// The HTTP client cannot be built.
    pub fn new(
        base_url: &str,
        credentials: Credentials,
        format: Format,
        timeout: Duration,
    ) -> Result<Self, RwsError> {
        Self::with_options(base_url, credentials, ClientOptions::rws1(format, timeout))
    }

    /// A client for `base_url` (`https://…` for RWS 2.0) with `options`.
    ///
    /// # Errors
    /// A trusted certificate that is not PEM, or the HTTP client cannot be built.
    pub fn with_options(
        base_url: &str,
        credentials: Credentials,
        options: ClientOptions,
    ) -> Result<Self, RwsError> {
        check_url(base_url, options.dialect)?;
        let fail = |message: String| RwsError::Transport { method: "-", path: base_url.into(), message };
        let tls = super::tls::client_config(options.trusted_certificate_pem.as_deref())
            .map_err(|e| fail(e.to_string()))?;
        let jar = std::sync::Arc::new(reqwest::cookie::Jar::default());
        let http = reqwest::Client::builder()
            .cookie_provider(jar.clone())
            .timeout(options.timeout)
            .pool_max_idle_per_host(1)
            .use_preconfigured_tls((*tls).clone())
            .build()
            .map_err(|e| fail(e.to_string()))?;
        Ok(Self {
            exchanges: std::sync::Mutex::new(Vec::new()),
            http,
            jar,
            base: base_url.trim_end_matches('/').to_string(),
            credentials,
            format: options.format,
            dialect: options.dialect,
            tls,
            challenge: tokio::sync::Mutex::new(None),
        })
    }

    /// The dialect this client speaks.
    #[must_use]
    pub fn dialect(&self) -> Dialect {
        self.dialect
    }

    fn with_format(&self, path: &str) -> String {
        match (self.dialect, self.format) {
            // RWS 2.0 selects the format by the Accept header.
            (Dialect::Rws2, _) | (_, Format::Xhtml) => path.to_string(),
            (Dialect::Rws1, Format::Json) => {
                format!("{path}{}json=1", if path.contains('?') { '&' } else { '?' })
            }
        }
    }

    /// What RWS 2.0 has no documented resource for (rws.md §15).
    fn rws1_only(&self, what: &str) -> Result<(), RwsError> {
        match self.dialect {
            Dialect::Rws1 => Ok(()),
            Dialect::Rws2 => {
                Err(RwsError::Unsupported { what: format!("{what} over RWS 2.0 (no documented resource)") })
            }
        }
    }

    fn basic(&self) -> String {
        use base64::Engine as _;
        let raw = format!("{}:{}", self.credentials.user, self.credentials.password);
        format!("Basic {}", base64::engine::general_purpose::STANDARD.encode(raw))
    }

    async fn send_once(
        &self,
        method: &'static str,
        uri: &str,
        form: Option<&[u8]>,
        auth: Option<String>,
    ) -> Result<Answer, reqwest::Error> {
        let url = format!("{}{uri}", self.base);
        let mut rb = match method {
            "POST" => self.http.post(&url),
            "PUT" => self.http.put(&url),
            "DELETE" => self.http.delete(&url),
            _ => self.http.get(&url),
        };
        if let Some(a) = auth {
            rb = rb.header(reqwest::header::AUTHORIZATION, a);
        }
        match self.dialect {
            Dialect::Rws1 => {
                if let Some(f) = form {
                    rb = rb
                        .header(reqwest::header::CONTENT_TYPE, "application/x-www-form-urlencoded")
                        .body(f.to_vec());
                }
            }
            Dialect::Rws2 => {
                let accept = match self.format {
                    Format::Json => "application/hal+json;v=2.0",
                    Format::Xhtml => "application/xhtml+xml;v=2.0",
                };
                rb = rb.header(reqwest::header::ACCEPT, accept);
                // Every body, even an empty one, needs a versioned type or
                // the answer is 406 (rws.md §15).
                let ctype = if method == "PUT" {
                    "text/plain;v=2.0"
                } else {
                    "application/x-www-form-urlencoded;v=2.0"
                };
                if form.is_some() || method == "POST" || method == "PUT" {
                    rb = rb.header(reqwest::header::CONTENT_TYPE, ctype).body(form.unwrap_or(b"").to_vec());
                }
            }
        }
        let r = rb.send().await?;
        let status = r.status().as_u16();
        let content_type = r
            .headers()
            .get(reqwest::header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string();
        let www = r
            .headers()
            .get(reqwest::header::WWW_AUTHENTICATE)
            .and_then(|v| v.to_str().ok())
            .map(String::from);
        let location =
            r.headers().get(reqwest::header::LOCATION).and_then(|v| v.to_str().ok()).map(String::from);
        let bytes = r.bytes().await?.to_vec();
        let body = String::from_utf8_lossy(&bytes).into_owned();
        if status == 401 {
            if let Some(w) = &www {
                if let Ok(c) = digest::parse_challenge(w) {
                    *self.challenge.lock().await = Some((c, 0));
                }
            }
        }
        Ok(Answer { status, www, location, content_type, body, bytes })
    }

    async fn authorization(&self, method: &str, uri: &str) -> Option<String> {
        let mut g = self.challenge.lock().await;
        let (c, nc) = g.as_mut()?;
        *nc += 1;
        let cnonce = format!("{:016x}", rand::random::<u64>());
        Some(digest::authorization(
            c,
            &self.credentials.user,
            &self.credentials.password,
            method,
            uri,
            *nc,
            &cnonce,
        ))
    }

    /// The requests made so far (drained), for the session log.
    pub fn take_exchanges(&self) -> Vec<Exchange> {
        self.exchanges.lock().map(|mut v| std::mem::take(&mut *v)).unwrap_or_default()
    }

    async fn send(&self, method: &'static str, path: &str, form: Option<&str>) -> Result<Answer, RwsError> {
        self.send_bytes(method, path, form.map(str::as_bytes)).await
    }

    async fn send_bytes(
        &self,
        method: &'static str,
        path: &str,
        form: Option<&[u8]>,
    ) -> Result<Answer, RwsError> {
        let t = std::time::Instant::now();
        let r = self.send_inner(method, path, form).await;
        let (status, controller_code) = match &r {
            Ok(a) => {
                let code = if a.status >= 400 {
                    match self.parse(path, a) {
                        Ok(Some(Body::Status(s))) => s.code.to_string(),
                        _ => String::new(),
                    }
                } else {
                    String::new()
                };
                (a.status, code)
            }
            Err(RwsError::Auth { status, .. }) => (*status, String::new()),
            Err(_) => (0, String::new()),
        };
        if let Ok(mut v) = self.exchanges.lock() {
            v.push(Exchange {
                method,
                path: self.with_format(path),
                status,
                controller_code,
                duration_ms: t.elapsed().as_secs_f64() * 1e3,
            });
        }
        r
    }

    async fn send_inner(
        &self,
        method: &'static str,
        path: &str,
        form: Option<&[u8]>,
    ) -> Result<Answer, RwsError> {
        let uri = self.with_format(path);
        let transport = |e: reqwest::Error| RwsError::Transport {
            method,
            path: path.to_string(),
            message: with_hint(&chain(&e.without_url()), self.dialect),
        };
        let offers = |a: &Answer, scheme: &str| {
            a.www.as_deref().is_some_and(|w| w.trim_start().to_ascii_lowercase().starts_with(scheme))
        };
        let retries = if method == "GET" { 2 } else { 0 };
        let mut attempt = 0;
        loop {
            let preemptive = match self.dialect {
                Dialect::Rws1 => None,
                Dialect::Rws2 => Some(self.basic()),
            };
            let first = self.send_once(method, &uri, form, preemptive).await;
            let answer = match first {
                // An RWS 1.0 controller asks for Digest, an OmniCore for
                // Basic: the other one means the other dialect, not bad
                // credentials.
                Ok(a) if a.status == 401 && self.dialect == Dialect::Rws2 && offers(&a, "digest") => {
                    return Err(RwsError::Dialect {
                        path: path.to_string(),
                        message:
                            "the controller asks for Digest authentication: it speaks RWS 1.0 (IRC5); drop \
                                  --rws2 and use its http:// URL"
                                .into(),
                    });
                }
                Ok(a) if a.status == 401 && self.dialect == Dialect::Rws1 && offers(&a, "basic") => {
                    return Err(RwsError::Dialect {
                        path: path.to_string(),
                        message: "the controller asks for Basic authentication: it speaks RWS 2.0 (OmniCore); pass \
                                  --rws2 with its https:// URL"
                            .into(),
                    });
                }
                // Basic was already sent: a 401 is a refusal.
                Ok(a) if a.status == 401 && self.dialect == Dialect::Rws2 => {
                    return Err(RwsError::Auth {
                        path: path.to_string(),
                        user: self.credentials.user.clone(),
                        status: 401,
                    });
                }
                Ok(a) if a.status == 401 => {
                    let nonce =
                        || async { self.challenge.lock().await.as_ref().map(|(c, _)| c.nonce.clone()) };
                    let used = nonce().await;
                    let auth = self.authorization(method, &uri).await;
                    let mut a = self.send_once(method, &uri, form, auth).await.map_err(transport)?;
                    // A 401 with a *new* nonce (or stale=TRUE) after our
                    // answer means the controller restarted or expired the
                    // nonce between the two requests: answer once more
                    // before calling the credentials refused.
                    let renewed = a.status == 401
                        && (nonce().await != used
                            || self.challenge.lock().await.as_ref().is_some_and(|(c, _)| c.stale));
                    if renewed {
                        let auth = self.authorization(method, &uri).await;
                        a = self.send_once(method, &uri, form, auth).await.map_err(transport)?;
                    }
                    if a.status == 401 {
                        return Err(RwsError::Auth {
                            path: path.to_string(),
                            user: self.credentials.user.clone(),
                            status: 401,
                        });
                    }
                    Ok(a)
                }
                other => other,
            };
            match answer {
                Ok(a) => return Ok(a),
                Err(e) if attempt < retries => {
                    attempt += 1;
                    // Not a warning: the final error says what failed.
                    tracing::debug!(path, attempt, "RWS GET failed ({}); retrying", e.without_url());
                    tokio::time::sleep(Duration::from_millis(50 << attempt)).await;
                }
                Err(e) => return Err(transport(e)),
            }
        }
    }

    fn parse(&self, path: &str, a: &Answer) -> Result<Option<Body>, RwsError> {
        if a.body.trim().is_empty() {
            return Ok(None);
        }
        // `application/json` (RWS 1.0) or `application/hal+json;v=2.0`.
        let body = if a.content_type.contains("json") {
            wire::parse_json(&a.body)
        } else {
            wire::parse_xhtml(&a.body)
        };
        match body {
            Ok(b) => Ok(Some(b)),
            Err(e) if a.status < 400 => Err(RwsError::Wire { path: path.into(), source: e }),
            Err(_) => Ok(None),
        }
    }

    fn check(&self, path: &str, a: &Answer) -> Result<Option<Vec<Item>>, RwsError> {
        let body = self.parse(path, a)?;
        if a.status >= 400 {
            return Err(match body {
                Some(Body::Status(s)) => RwsError::Controller {
                    path: path.into(),
                    http_status: a.status,
                    code: s.code,
                    name: s.name(),
                    message: s.message,
                },
                _ => RwsError::Http { path: path.into(), status: a.status },
            });
        }
        Ok(match body {
            Some(Body::State(items)) => Some(items),
            _ => None,
        })
    }

    async fn get_items(&self, path: &str) -> Result<Vec<Item>, RwsError> {
        let a = self.send("GET", path, None).await?;
        self.check(path, &a)?.ok_or(RwsError::Wire { path: path.into(), source: WireError::Empty })
    }

    async fn post(&self, path: &str, form: &str) -> Result<(), RwsError> {
        let a = self.send("POST", path, Some(form)).await?;
        self.check(path, &a).map(|_| ())
    }

    /// `GET /rw/motionsystem/mechunits/{mechunit}/robtarget?tool=…&wobj=…&coordinate=…`
    ///
    /// # Errors
    /// Transport, authentication, controller refusal, unreadable answer.
    pub async fn robtarget(
        &self,
        mechunit: &str,
        tool: &str,
        wobj: &str,
        coordinate: Coordinate,
    ) -> Result<RobTarget, RwsError> {
        let path = wire::robtarget_path(mechunit, tool, wobj, coordinate);
        let items = self.get_items(&path).await?;
        RobTarget::from_items(&items).map_err(|source| RwsError::Wire { path, source })
    }

    /// `GET /rw/motionsystem/mechunits/{mechunit}/jointtarget`
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn jointtarget(&self, mechunit: &str) -> Result<JointTarget, RwsError> {
        let path = wire::jointtarget_path(mechunit);
        let items = self.get_items(&path).await?;
        JointTarget::from_items(&items).map_err(|source| RwsError::Wire { path, source })
    }

    /// `GET /rw/system`: the controller's identity fields.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn system(&self) -> Result<Item, RwsError> {
        let items = self.get_items("/rw/system").await?;
        items.into_iter().find(|i| i.class == "sys-system-li").ok_or(RwsError::Wire {
            path: "/rw/system".into(),
            source: WireError::MissingItem { class: "sys-system-li" },
        })
    }

    /// `GET /ctrl`: the controller's identity (`ctrl-identity-info-li`:
    /// `ctrl-name`, `ctrl-type`, `ctrl-id`).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn controller_identity(&self) -> Result<Item, RwsError> {
        self.item("/ctrl", "ctrl-identity-info-li").await
    }

    /// `GET /rw/motionsystem/mechunits/{mechunit}?resource=static|dynamic`:
    /// `ms-mechunit` (static: `task-name`, `type`, `axes`…; dynamic:
    /// `tool-name`, `wobj-name`, `mode`, `coord-system`…).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn mechunit(&self, mechunit: &str, dynamic: bool) -> Result<Item, RwsError> {
        let resource = if dynamic { "dynamic" } else { "static" };
        let path = format!("/rw/motionsystem/mechunits/{}?resource={resource}", wire::encode(mechunit));
        self.item(&path, "ms-mechunit").await
    }

    /// `GET /rw/rapid/tasks`: one `rap-task-li` per task (`name`, `type`,
    /// `taskstate`, `excstate`, `active`, `motiontask`).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn tasks(&self) -> Result<Vec<Item>, RwsError> {
        let items = self.get_items("/rw/rapid/tasks").await?;
        Ok(items.into_iter().filter(|i| i.class == "rap-task-li").collect())
    }

    /// `GET /rw/iosystem/signals/{network}/{device}/{name}`: the logical
    /// value (`lvalue`) of `signal` = `network/device/name`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; an unknown signal is a controller error.
    pub async fn signal(&self, signal: &str) -> Result<String, RwsError> {
        let path = wire::signal_path(signal);
        let item = self.item(&path, "ios-signal").await?;
        item.field("lvalue").map(String::from).ok_or(RwsError::Wire {
            path,
            source: WireError::MissingField { class: item.class.clone(), field: "lvalue" },
        })
    }

    /// Set an output signal (`lvalue=N`). Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; inputs and out-of-range values are refused.
    pub async fn set_signal(&self, signal: &str, value: u64) -> Result<(), RwsError> {
        self.post(&self.dialect.set_signal(signal), &format!("lvalue={value}")).await
    }

    /// Start RAPID (`regain=continue&execmode=continue&cycle=…&condition=none&stopatbp=disabled&alltaskbytsp=false`);
    /// `once` runs the program one cycle, else `forever`. Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; a wrong state (motors off, manual mode,
    /// already running) is `SYS_CTRL_E_EXEC_STATE`.
    pub async fn start_rapid(&self, once: bool) -> Result<(), RwsError> {
        let cycle = if once { "once" } else { "forever" };
        let form = format!(
            "regain=continue&execmode=continue&cycle={cycle}&condition=none&stopatbp=disabled&alltaskbytsp=false"
        );
        self.post(&self.dialect.execution_action("start"), &form).await
    }

    /// Stop RAPID (`stopmode=stop&usetsp=normal`).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn stop_rapid(&self) -> Result<(), RwsError> {
        self.post(&self.dialect.execution_action("stop"), "stopmode=stop&usetsp=normal").await
    }

    /// Move the program pointer to main (RAPID stopped).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn reset_pp(&self) -> Result<(), RwsError> {
        self.post(&self.dialect.execution_action("resetpp"), "").await
    }

    /// Motors on or off (`ctrl-state=motoron|motoroff`).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; motors on outside AUTO is refused.
    pub async fn set_motors(&self, on: bool) -> Result<(), RwsError> {
        let state = if on { "motoron" } else { "motoroff" };
        self.post(self.dialect.set_ctrlstate(), &format!("ctrl-state={state}")).await
    }

    /// `GET /rw/panel/speedratio`: the speed override, percent.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; a value that is not 0..=100.
    pub async fn speedratio(&self) -> Result<u8, RwsError> {
        let path = "/rw/panel/speedratio";
        let item = self.item(path, "pnl-speedratio").await?;
        let raw = item.field("speedratio").unwrap_or("");
        raw.trim().parse::<u8>().ok().filter(|v| *v <= 100).ok_or_else(|| RwsError::Wire {
            path: path.into(),
            source: WireError::BadNumber {
                class: item.class.clone(),
                field: "speedratio",
                value: raw.into(),
            },
        })
    }

    /// Set the speed override (0..=100 %). Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; the controller refuses a value above 100.
    pub async fn set_speedratio(&self, percent: u8) -> Result<(), RwsError> {
        self.post(self.dialect.set_speedratio(), &format!("speed-ratio={percent}")).await
    }

    async fn item(&self, path: &str, class: &'static str) -> Result<Item, RwsError> {
        let items = self.get_items(path).await?;
        items
            .into_iter()
            .find(|i| i.class == class)
            .ok_or(RwsError::Wire { path: path.into(), source: WireError::MissingItem { class } })
    }

    /// `GET /rw/panel/opmode` → `AUTO`, `MANR`, …
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn opmode(&self) -> Result<String, RwsError> {
        let items = self.get_items("/rw/panel/opmode").await?;
        wire::op_mode(&items).map_err(|source| RwsError::Wire { path: "/rw/panel/opmode".into(), source })
    }

    /// `GET /rw/panel/ctrlstate` → `motoron`, …
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn ctrlstate(&self) -> Result<String, RwsError> {
        let path = self.dialect.ctrlstate();
        let items = self.get_items(path).await?;
        wire::ctrl_state(&items).map_err(|source| RwsError::Wire { path: path.into(), source })
    }

    /// `GET /rw/rapid/execution` → `running` or `stopped`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn execution(&self) -> Result<String, RwsError> {
        let items = self.get_items("/rw/rapid/execution").await?;
        wire::exec_state(&items)
            .map_err(|source| RwsError::Wire { path: "/rw/rapid/execution".into(), source })
    }

    /// `GET /rw/rapid/symbol/data/RAPID/{task}[/{module}]/{symbol}`: the value as a RAPID literal.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; an unknown symbol is a controller error.
    pub async fn symbol_value(
        &self,
        task: &str,
        module: Option<&str>,
        symbol: &str,
    ) -> Result<String, RwsError> {
        let path = self.dialect.symbol_data(task, module, symbol);
        let items = self.get_items(&path).await?;
        wire::symbol_value(&items).map_err(|source| RwsError::Wire { path, source })
    }

    /// `POST …/{symbol}?action=set`, `value=<literal>`. Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn set_symbol(
        &self,
        task: &str,
        module: Option<&str>,
        symbol: &str,
        literal: &str,
    ) -> Result<(), RwsError> {
        let path = self.dialect.symbol_set(task, module, symbol);
        self.post(&path, &wire::set_value_form(literal)).await
    }

    /// `GET /rw/mastership/{domain}`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn mastership(&self, domain: &str) -> Result<Mastership, RwsError> {
        let path = self.dialect.mastership(domain);
        let items = self.get_items(&path).await?;
        wire::mastership(&items).map_err(|source| RwsError::Wire { path, source })
    }

    /// `POST …/mastership/{domain}` `request` (1.0 `?action=request`, 2.0
    /// `/request`; RWS 2.0's domain for RAPID data is `edit`). Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; 403 when another client or the
    /// FlexPendant holds it, or in manual mode without RMMP.
    pub async fn request_mastership(&self, domain: &str) -> Result<(), RwsError> {
        self.post(&self.dialect.mastership_action(domain, "request"), "").await
    }

    /// `POST …/mastership/{domain}` `release`. Never retried: a caller that
    /// must be sure reads [`RwsClient::mastership`] afterwards.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; 400 when not held.
    pub async fn release_mastership(&self, domain: &str) -> Result<(), RwsError> {
        self.post(&self.dialect.mastership_action(domain, "release"), "").await
    }

    /// Run `f` while holding mastership of `domain`; mastership is released
    /// on every path, success or error, and a release failure is reported
    /// only when `f` succeeded.
    ///
    /// # Errors
    /// The request, `f`, or the release.
    pub async fn with_mastership<T, F, Fut>(&self, domain: &str, f: F) -> Result<T, RwsError>
    where
        F: FnOnce() -> Fut,
        Fut: std::future::Future<Output = Result<T, RwsError>>,
    {
        if let Err(e) = self.post(&self.dialect.mastership_action(domain, "request"), "").await {
            // A lost or unreadable answer may hide a granted request: release
            // it, so that mastership is never left held by a failed call.
            if matches!(e, RwsError::Transport { .. } | RwsError::Wire { .. }) {
                let _ = self.post(&self.dialect.mastership_action(domain, "release"), "").await;
            }
            return Err(e);
        }
        let result = f().await;
        let released = self.post(&self.dialect.mastership_action(domain, "release"), "").await;
        match (result, released) {
            (Ok(v), Ok(())) => Ok(v),
            (Ok(_), Err(e)) => Err(e),
            (Err(e), _) => Err(e),
        }
    }

    /// `POST /rw/rapid/modules/{module}?action=set-syncpers&task={task}`:
    /// copy the current PERS values into the module text, so a written tool
    /// survives a program reset or reload (rws.md §4.6).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn set_syncpers(&self, task: &str, module: &str) -> Result<(), RwsError> {
        self.rws1_only("set-syncpers")?;
        self.post(
            &format!(
                "/rw/rapid/modules/{}?action=set-syncpers&task={}",
                wire::encode(module),
                wire::encode(task)
            ),
            "",
        )
        .await
    }

    /// Save `module` with its current PERS values as `dir/name` on the
    /// controller's file service (`dir` e.g. [`Dialect::home`]). On RWS 2.0,
    /// which documents no `set-syncpers`, this is how a written value is
    /// made to survive a reload (rws.md §18). Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn save_module(&self, task: &str, module: &str, dir: &str, name: &str) -> Result<(), RwsError> {
        let form = format!("name={}&path={}", wire::encode(name), wire::encode(dir));
        self.post(&self.dialect.module_save(task, module), &form).await
    }

    /// `GET /rw/rapid/modules/{module}?task={task}&resource=module-text`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn module_text(&self, task: &str, module: &str) -> Result<String, RwsError> {
        let path = self.dialect.module_text(task, module);
        let items = self.get_items(&path).await?;
        items
            .iter()
            .find(|i| i.class == "rap-module-text")
            .and_then(|i| i.field("module-text").map(String::from))
            .ok_or(RwsError::Wire { path, source: WireError::MissingItem { class: "rap-module-text" } })
    }

    /// `GET /rw/rapid/modules?task={task}`: `(name, type)` of each module.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn modules(&self, task: &str) -> Result<Vec<(String, String)>, RwsError> {
        let items = self.get_items(&self.dialect.modules(task)).await?;
        Ok(items
            .iter()
            .filter(|i| i.class == "rap-module-info-li")
            .map(|i| (i.field("name").unwrap_or("").to_string(), i.field("type").unwrap_or("").to_string()))
            .collect())
    }

    /// `GET /rw/rapid/symbol/properties/RAPID/{task}[/{module}]/{symbol}`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn symbol_properties(
        &self,
        task: &str,
        module: Option<&str>,
        symbol: &str,
    ) -> Result<Item, RwsError> {
        let path = self.dialect.symbol_properties(task, module, symbol);
        let items = self.get_items(&path).await?;
        items
            .into_iter()
            .find(|i| i.class == "rap-sympropvar")
            .ok_or(RwsError::Wire { path, source: WireError::MissingItem { class: "rap-sympropvar" } })
    }

    /// `PUT /fileservice/{path}` (e.g. `$HOME/TcToolData.mod`). Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn upload(&self, controller_path: &str, text: &str) -> Result<(), RwsError> {
        let path = fileservice_path(controller_path);
        let a = self.send("PUT", &path, Some(text)).await?;
        self.check(&path, &a).map(|_| ())
    }

    /// `GET /fileservice/{path}`: a file's bytes, exactly as stored.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; 404 for a missing file.
    pub async fn download(&self, controller_path: &str) -> Result<Vec<u8>, RwsError> {
        let path = fileservice_path(controller_path);
        let a = self.send("GET", &path, None).await?;
        if a.status >= 400 {
            self.check(&path, &a)?;
        }
        Ok(a.bytes)
    }

    /// `PUT /fileservice/{path}` with raw bytes (a backup, a binary
    /// configuration file). Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn upload_bytes(&self, controller_path: &str, bytes: &[u8]) -> Result<(), RwsError> {
        let path = fileservice_path(controller_path);
        let a = self.send_bytes("PUT", &path, Some(bytes)).await?;
        self.check(&path, &a).map(|_| ())
    }

    /// `DELETE /fileservice/{path}`: a file, or a directory with its contents.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn delete_file(&self, controller_path: &str) -> Result<(), RwsError> {
        let path = fileservice_path(controller_path.trim_end_matches('/'));
        let a = self.send("DELETE", &path, None).await?;
        self.check(&path, &a).map(|_| ())
    }

    /// `GET /fileservice/{dir}`: the directory's entries (rws.md §7).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; 404 `SYS_CTRL_E_DIR_NOT_EXIST` for a missing directory.
    pub async fn list_dir(&self, controller_dir: &str) -> Result<Vec<DirEntry>, RwsError> {
        let path = fileservice_path(controller_dir.trim_end_matches('/'));
        let a = self.send("GET", &path, None).await?;
        let items = self.check(&path, &a)?.unwrap_or_default();
        Ok(items
            .into_iter()
            .filter(|i| i.class == "fs-dir" || i.class == "fs-file")
            .map(|i| DirEntry {
                is_dir: i.class == "fs-dir",
                size: i.field("fs-size").and_then(|v| v.parse().ok()),
                name: i.title.unwrap_or_default(),
            })
            .collect())
    }

    /// `POST /fileservice/{parent}` with `fs-action=create&fs-newname={name}`;
    /// `name` may be `a/b` (both are created).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn create_dir(&self, controller_parent: &str, name: &str) -> Result<(), RwsError> {
        let path = fileservice_path(controller_parent.trim_end_matches('/'));
        let form = format!("fs-action=create&fs-newname={}", wire::encode(name));
        let a = self.send("POST", &path, Some(&form)).await?;
        self.check(&path, &a).map(|_| ())
    }

    /// `POST /fileservice/{path}` with `fs-action=rename`: a file or a
    /// directory gets `new_name` in the same directory, or moves when
    /// `new_name` is an absolute `/fileservice/...` path.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; 409 when the target exists.
    pub async fn rename(&self, controller_path: &str, new_name: &str) -> Result<(), RwsError> {
        self.file_op(controller_path, "rename", new_name, false).await
    }

    /// `POST /fileservice/{path}` with `fs-action=copy`; `overwrite` replaces
    /// an existing file (`fs-overwrite=true`).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; 409 when the target exists and `overwrite` is false.
    pub async fn copy(&self, controller_path: &str, new_name: &str, overwrite: bool) -> Result<(), RwsError> {
        self.file_op(controller_path, "copy", new_name, overwrite).await
    }

    async fn file_op(
        &self,
        controller_path: &str,
        action: &str,
        new_name: &str,
        overwrite: bool,
    ) -> Result<(), RwsError> {
        let path = fileservice_path(controller_path.trim_end_matches('/'));
        let mut form = format!("fs-action={action}&fs-newname={}", wire::encode(new_name));
        if overwrite {
            form.push_str("&fs-overwrite=true");
        }
        let a = self.send("POST", &path, Some(&form)).await?;
        self.check(&path, &a).map(|_| ())
    }

    /// `POST /rw/rapid/tasks/{task}?action=loadmod`, `modulepath=…&replace=…`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn loadmod(&self, task: &str, modulepath: &str, replace: bool) -> Result<(), RwsError> {
        let form = format!("modulepath={}&replace={replace}", wire::encode(modulepath));
        self.post(&self.dialect.task_action(task, "loadmod"), &form).await
    }

    /// `POST /rw/rapid/tasks/{task}?action=unloadmod`, `module=…`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn unloadmod(&self, task: &str, module: &str) -> Result<(), RwsError> {
        self.post(&self.dialect.task_action(task, "unloadmod"), &format!("module={}", wire::encode(module)))
            .await
    }

    /// RMMP: `POST /users/rmmp` (`privilege=modify`), then `GET /users/rmmp/poll`
    /// until granted, denied or `attempts` polls (at least every 10 s, rws.md §2.6).
    /// Returns the final status (`GRANTED`, `DENIED`, `PENDING`).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn request_rmmp(&self, attempts: usize, interval: Duration) -> Result<String, RwsError> {
        // RWS 2.0 replaces RMMP with the control station's write access.
        self.rws1_only("RMMP")?;
        self.post("/users/rmmp", "privilege=modify").await?;
        let mut status = String::from("PENDING");
        for _ in 0..attempts.max(1) {
            let items = self.get_items("/users/rmmp/poll").await?;
            let wire = |source| RwsError::Wire { path: "/users/rmmp/poll".into(), source };
            let item = items
                .iter()
                .find(|i| i.class == "user-rmmp-poll")
                .ok_or_else(|| wire(WireError::MissingItem { class: "user-rmmp-poll" }))?;
            status = item
                .field("status")
                .ok_or_else(|| wire(WireError::MissingField { class: item.class.clone(), field: "status" }))?
                .to_string();
            if status != "PENDING" {
                break;
            }
            tokio::time::sleep(interval).await;
        }
        Ok(status)
    }

    /// `GET /rw/elog/{domain}?lang=en&limit=N`: the newest event-log messages.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn elog(&self, domain: u32, limit: usize) -> Result<Vec<Item>, RwsError> {
        let items = self.get_items(&format!("/rw/elog/{domain}?lang=en&limit={limit}")).await?;
        Ok(items.into_iter().filter(|i| i.class == "elog-message-li").collect())
    }

    /// The controller's TCP calibration (`POST /rw/rapid/tasks/{task}/motion/calib`,
    /// `method=TCP&type=POSE`): from 4 to 10 flange poses with the tip on a
    /// fixed point, the TCP and the max/min/mean error — a cross-check of
    /// toolcal's own solution.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn calib_tcp(
        &self,
        task: &str,
        flange_poses: &[crate::math::Iso3],
        tolerance_mm: f64,
    ) -> Result<Item, RwsError> {
        self.rws1_only("motion/calib")?;
        let mut form = format!("method=TCP&type=POSE&tolerance={tolerance_mm}");
        for (k, p) in flange_poses.iter().enumerate().take(10) {
            let q = crate::math::AbbQuaternion::from_unit_quat(&p.rotation).0;
            let t = p.translation.vector;
            let lit = format!("[{},{},{},{},{},{},{}]", t.x, t.y, t.z, q[0], q[1], q[2], q[3]);
            form.push_str(&format!("&point{}={}", k + 1, wire::encode(&lit)));
        }
        let path = format!("/rw/rapid/tasks/{}/motion/calib", wire::encode(task));
        let a = self.send("POST", &path, Some(&form)).await?;
        let items = self.check(&path, &a)?.unwrap_or_default();
        items
            .into_iter()
            .find(|i| i.class == "rap-calib-tcp")
            .ok_or(RwsError::Wire { path, source: WireError::MissingItem { class: "rap-calib-tcp" } })
    }

    /// `POST /subscription` for these resources (e.g.
    /// `/rw/rapid/symbol/data/RAPID/T_ROB1/user/tcp;value`), then open the
    /// group's WebSocket (`Location`, subprotocol `robapi2_subscription`)
    /// with this session's cookies (rws.md §9). Priority 1 (medium) for all.
    ///
    /// # Errors
    /// Transport, authentication, controller refusal (e.g. 503 past two
    /// groups per client), or a refused WebSocket handshake.
    pub async fn subscribe(&self, resources: &[&str]) -> Result<Subscription, RwsError> {
        let mut form = form_urlencoded::Serializer::new(String::new());
        for (i, r) in resources.iter().enumerate() {
            let id = (i + 1).to_string();
            form.append_pair("resources", &id);
            form.append_pair(&id, r);
            form.append_pair(&format!("{id}-p"), "1");
        }
        let form = form.finish();
        let a = self.send("POST", "/subscription", Some(&form)).await?;
        if a.status >= 400 {
            // The 201 body only repeats the Location link; errors carry a status.
            self.check("/subscription", &a)?;
        }
        let Some(location) = a.location else {
            return Err(RwsError::Wire {
                path: "/subscription".into(),
                source: WireError::MissingItem { class: "Location" },
            });
        };
        let ws_error =
            |message: String| RwsError::Transport { method: "WS", path: location.clone(), message };
        let group = location.rsplit('/').next().unwrap_or("").to_string();
        let mut request =
            tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(location.as_str())
                .map_err(|e| ws_error(e.to_string()))?;
        request.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            reqwest::header::HeaderValue::from_static(self.dialect.subscription_protocol()),
        );
        if self.dialect == Dialect::Rws2 {
            if let Ok(v) = reqwest::header::HeaderValue::from_str(&self.basic()) {
                request.headers_mut().insert(reqwest::header::AUTHORIZATION, v);
            }
        }
        let base: reqwest::Url = reqwest::Url::parse(&self.base).map_err(|e| ws_error(e.to_string()))?;
        if let Some(c) = reqwest::cookie::CookieStore::cookies(&*self.jar, &base) {
            request.headers_mut().insert(reqwest::header::COOKIE, c);
        }
        let connector = tokio_tungstenite::Connector::Rustls(self.tls.clone());
        match tokio_tungstenite::connect_async_tls_with_config(request, None, false, Some(connector)).await {
            Ok((socket, _)) => Ok(Subscription { socket, location, group }),
            Err(e) => {
                // The group exists on the controller: free it, or it counts
                // against the per-client limit until logout.
                let path = format!("/subscription/{group}");
                if let Err(d) = self.send("DELETE", &path, None).await {
                    tracing::warn!(error = %d, "could not free subscription group {group}");
                }
                Err(ws_error(e.to_string()))
            }
        }
    }

    /// `DELETE /subscription/{group}`: ends a subscription on the controller
    /// (the WebSocket is closed first).
    ///
    /// # Errors
    /// Transport or controller refusal.
    pub async fn unsubscribe(&self, mut subscription: Subscription) -> Result<(), RwsError> {
        // The socket may already be gone; the DELETE is what frees the group.
        let _ = subscription.socket.close(None).await;
        let path = format!("/subscription/{}", subscription.group);
        let a = self.send("DELETE", &path, None).await?;
        self.check(&path, &a).map(|_| ())
    }

    /// `GET /logout`: frees the controller session.
    ///
    /// # Errors
    /// Transport failures.
    pub async fn logout(&self) -> Result<(), RwsError> {
        let a = self.send("GET", "/logout", None).await?;
        if a.status >= 400 {
            return Err(RwsError::Http { path: "/logout".into(), status: a.status });
        }
        *self.challenge.lock().await = None;
        Ok(())
    }
}

/// An open subscription group: its WebSocket, read with [`Subscription::next`].
pub struct Subscription {
    socket: tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>,
    location: String,
    group: String,
}

impl std::fmt::Debug for Subscription {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Subscription").field("location", &self.location).finish_non_exhaustive()
    }
}

impl Subscription {
    /// The next event message, or `None` once the controller closed the socket.
    /// Pings are answered by the socket layer; non-text frames are skipped.
    ///
    /// # Errors
    /// A broken socket or an unreadable event message.
    pub async fn next(&mut self) -> Result<Option<Vec<wire::SubscriptionEvent>>, RwsError> {
        use futures_util::StreamExt;
        loop {
            let Some(m) = self.socket.next().await else { return Ok(None) };
            let m = m.map_err(|e| RwsError::Transport {
                method: "WS",
                path: self.location.clone(),
                message: e.to_string(),
            })?;
            match m {
                tokio_tungstenite::tungstenite::Message::Text(t) => {
                    return wire::parse_events(t.as_str())
                        .map(Some)
                        .map_err(|source| RwsError::Wire { path: self.location.clone(), source });
                }
                tokio_tungstenite::tungstenite::Message::Close(_) => return Ok(None),
                _ => {}
            }
        }
    }
}

/// An error and its sources, `a: b: c` (reqwest's own text stops at "error
/// sending request", hiding e.g. the certificate refusal). URLs are removed
/// by the caller, so no query reaches the text.
/// A base URL toolcal can use: a scheme, no path, and the scheme of the
/// dialect (RWS 1.0 is HTTP on an IRC5, RWS 2.0 HTTPS on an OmniCore).
fn check_url(url: &str, dialect: Dialect) -> Result<(), RwsError> {
    let bad = |reason: String| Err(RwsError::Url { url: url.into(), reason });
    let Ok(u) = reqwest::Url::parse(url) else {
        let host = url.trim_start_matches('/');
        return bad(format!(
            "not a URL with a scheme; write http://{host} (RWS 1.0, IRC5) or https://{host} with --rws2 (RWS 2.0, OmniCore)"
        ));
    };
    if u.host_str().is_none_or(str::is_empty) {
        return bad(format!("no host; write e.g. http://192.168.125.1 (scheme {:?})", u.scheme()));
    }
    match (u.scheme(), dialect) {
        ("http", Dialect::Rws1) | ("https", Dialect::Rws2) => {}
        ("https", Dialect::Rws1) => {
            return bad("https:// is RWS 2.0 (OmniCore): pass --rws2, or use http:// for an IRC5".into())
        }
        ("http", Dialect::Rws2) => {
            return bad(
                "RWS 2.0 (--rws2) runs over https://; an http:// controller is RWS 1.0 (drop --rws2)".into()
            )
        }
        (other, _) => return bad(format!("scheme {other:?}; RWS is http:// (1.0) or https:// (2.0)")),
    }
    if !matches!(u.path(), "" | "/") || u.query().is_some() {
        return bad(format!(
            "has a path {:?}; RWS resources live at the root: use {}://{}",
            u.path(),
            u.scheme(),
            u.host_str().unwrap_or("").to_string() + &u.port().map(|p| format!(":{p}")).unwrap_or_default()
        ));
    }
    Ok(())
}

/// A transport error with what to do about it.
fn with_hint(message: &str, dialect: Dialect) -> String {
    let hint = if message.contains("UnknownIssuer") || message.contains("invalid peer certificate") {
        Some("the controller's certificate is not trusted: pass --trust-cert PEM with the OmniCore's own certificate")
    } else if message.contains("InvalidContentType")
        || message.contains("corrupt message")
        || message.contains("wrong version number")
    {
        Some("the controller did not answer TLS: an http:// controller speaks RWS 1.0 (drop --rws2)")
    } else if message.contains("invalid HTTP version") {
        Some(
            "the controller answered TLS to plain HTTP: it speaks RWS 2.0; pass --rws2 with its https:// URL",
        )
    } else if message.contains("Connection refused") {
        Some("nothing listens there: check the address and port, and that the controller's RWS service is up")
    } else if message.contains("timed out") || message.contains("operation timed out") {
        Some("no answer in time: check the network path to the controller")
    } else if dialect == Dialect::Rws1 && message.contains("error sending request") && message.contains("tls")
    {
        Some("a TLS error on an http:// URL")
    } else {
        None
    };
    match hint {
        Some(h) => format!("{message} — {h}"),
        None => message.to_string(),
    }
}

fn chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let more = s.to_string();
        if !text.contains(&more) {
            text = format!("{text}: {more}");
        }
        source = s.source();
    }
    text
}

/// `/fileservice/…` for a controller path such as `$HOME/toolcal/x.mod`:
/// environment variables kept, other segments percent-encoded.
fn fileservice_path(controller_path: &str) -> String {
    format!(
        "/fileservice/{}",
        controller_path
            .split('/')
            .map(|p| if p.starts_with('$') { p.to_string() } else { wire::encode(p) })
            .collect::<Vec<_>>()
            .join("/")
    )
}

/// One entry of a controller directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DirEntry {
    /// Name as the controller shows it.
    pub name: String,
    /// A directory (`fs-dir`) rather than a file (`fs-file`).
    pub is_dir: bool,
    /// File size in bytes, when given.
    pub size: Option<u64>,
}
