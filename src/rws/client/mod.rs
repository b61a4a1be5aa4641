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
//! only when configured ([`super::tls`]). One retry rule, in one place
//! ([`RwsClient::read`]): an idempotent GET whose answer was lost, garbled
//! or a 5xx is asked again, [`super::error::READ_TRIES`] tries in all;
//! nothing above the client retries a read again, and a POST or PUT is
//! never resent (the write-back learns a write's fate by reading back).
//! Credentials never appear in errors, logs or `Debug` output.

mod files;
mod mastership;
mod motion;
mod panel;
mod rapid;
mod subscription;

use super::digest;
pub use super::error::RwsError;

use super::error::{chain, check_url, with_hint};
use super::wire::{self, Body, Coordinate, Dialect, Item, JointTarget, Mastership, RobTarget, WireError};
pub use files::DirEntry;
use std::time::{Duration, Instant};
pub use subscription::Subscription;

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

impl Credentials {
    /// `TOOLCAL_RWS_USER` / `TOOLCAL_RWS_PASSWORD`, each falling back to
    /// ABB's default user. The one place the environment is read for them.
    #[must_use]
    pub fn from_env() -> Self {
        let d = Self::default();
        Self {
            user: std::env::var("TOOLCAL_RWS_USER").unwrap_or(d.user),
            password: std::env::var("TOOLCAL_RWS_PASSWORD").unwrap_or(d.password),
        }
    }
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
    /// Held while a request authenticates (RWS 1.0): every Digest answer
    /// the controller accepts opens a session, so requests that find their
    /// session gone at the same moment (a restart under `try_join!`) must
    /// not each open one — the cookie jar keeps only the last, and the
    /// others could never be logged out (found by the soak).
    login: tokio::sync::Mutex<()>,
    /// Sessions this client has opened; a request that waited for `login`
    /// and sees it changed retries with the new cookie first.
    logins: std::sync::atomic::AtomicU64,
}

impl RwsClient {
    /// How many RWS sessions this client has opened (Digest logins) so
    /// far: a change between two requests means the second ran under a new
    /// session, which holds none of the first's mastership.
    #[must_use]
    pub fn logins(&self) -> u64 {
        self.logins.load(std::sync::atomic::Ordering::Acquire)
    }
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
            login: tokio::sync::Mutex::new(()),
            logins: std::sync::atomic::AtomicU64::new(0),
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
        let t = Instant::now();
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
        self.record(method, self.with_format(path), status, controller_code, t);
        r
    }

    /// Add one request to the exchange log.
    fn record(&self, method: &'static str, path: String, status: u16, controller_code: String, t: Instant) {
        if let Ok(mut v) = self.exchanges.lock() {
            v.push(Exchange {
                method,
                path,
                status,
                controller_code,
                duration_ms: t.elapsed().as_secs_f64() * 1e3,
            });
        }
    }

    /// The credentials sent with the first request: Basic on RWS 2.0;
    /// none on RWS 1.0, whose Digest needs the controller's challenge.
    fn preemptive(&self) -> Option<String> {
        match self.dialect {
            Dialect::Rws1 => None,
            Dialect::Rws2 => Some(self.basic()),
        }
    }

    fn transport_error(&self, method: &'static str, path: &str, e: reqwest::Error) -> RwsError {
        RwsError::Transport {
            method,
            path: path.to_string(),
            message: with_hint(&chain(&e.without_url()), self.dialect),
        }
    }

    async fn send_inner(
        &self,
        method: &'static str,
        path: &str,
        form: Option<&[u8]>,
    ) -> Result<Answer, RwsError> {
        let uri = self.with_format(path);
        let transport = |e: reqwest::Error| self.transport_error(method, path, e);
        let offers = |a: &Answer, scheme: &str| {
            a.www.as_deref().is_some_and(|w| w.trim_start().to_ascii_lowercase().starts_with(scheme))
        };
        {
            let logins_before = self.logins.load(std::sync::atomic::Ordering::Acquire);
            let first = self.send_once(method, &uri, form, self.preemptive()).await;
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
                    // One authentication at a time; a request that waited
                    // while another opened a session uses that one.
                    let _login = self.login.lock().await;
                    if self.logins.load(std::sync::atomic::Ordering::Acquire) != logins_before {
                        let again = self.send_once(method, &uri, form, None).await.map_err(transport)?;
                        if again.status != 401 {
                            return Ok(again);
                        }
                    }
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
                    self.logins.fetch_add(1, std::sync::atomic::Ordering::AcqRel);
                    Ok(a)
                }
                other => other,
            };
            answer.map_err(transport)
        }
    }

    /// The client's one retry rule for idempotent reads (GETs): a
    /// [`super::error::transient`] failure (a lost, garbled or 5xx answer)
    /// is asked again, [`super::error::READ_TRIES`] tries in all, 100 and
    /// 200 ms apart; a refusal (4xx, credentials, a URL) is final at once.
    async fn read<T, F, Fut>(&self, mut f: F) -> Result<T, RwsError>
    where
        F: FnMut() -> Fut,
        Fut: std::future::Future<Output = Result<T, RwsError>>,
    {
        let mut attempt = 0u32;
        loop {
            match f().await {
                Ok(v) => return Ok(v),
                Err(e) if attempt + 1 < super::error::READ_TRIES && super::error::transient(&e) => {
                    // Not a warning: the final error says what failed.
                    tracing::debug!(attempt, "RWS read failed ({e}); asking again");
                    tokio::time::sleep(Duration::from_millis(100 << attempt)).await;
                    attempt += 1;
                }
                Err(e) => return Err(e),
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

    /// A GET under the one retry rule ([`RwsClient::read`]).
    async fn get_items(&self, path: &str) -> Result<Vec<Item>, RwsError> {
        self.read(|| async {
            let a = self.send("GET", path, None).await?;
            self.check(path, &a)?.ok_or(RwsError::Wire { path: path.into(), source: WireError::Empty })
        })
        .await
    }

    async fn post(&self, path: &str, form: &str) -> Result<(), RwsError> {
        let a = self.send("POST", path, Some(form)).await?;
        self.check(path, &a).map(|_| ())
    }

    /// `GET /logout`: frees the controller session.
    ///
    /// # Errors
    /// Transport failures.
    pub async fn logout(&self) -> Result<(), RwsError> {
        // Not through `send`: a 401 here means the controller holds no
        // session for our cookie (it ended, the controller restarted, a
        // lost answer of an earlier logout) — done. Authenticating again
        // would open a session only to close it, and a lost answer to
        // that would leak one (found by the soak).
        // A lost answer is asked again under the one read rule: logging
        // out twice is harmless, a session left open is not.
        self.read(|| async {
            let t = Instant::now();
            let sent = self.send_once("GET", "/logout", None, self.preemptive()).await;
            self.record("GET", "/logout".into(), sent.as_ref().map_or(0, |a| a.status), String::new(), t);
            let a = sent.map_err(|e| self.transport_error("GET", "/logout", e))?;
            if a.status >= 400 && a.status != 401 {
                return Err(RwsError::Http { path: "/logout".into(), status: a.status });
            }
            Ok(())
        })
        .await?;
        *self.challenge.lock().await = None;
        Ok(())
    }
}
