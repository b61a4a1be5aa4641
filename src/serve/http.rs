//! The HTTP API and the operator's page (axum shell).
//!
//! Every request first passes the browser boundary ([`super::origin`]): a
//! `Host` this service answers to (else 421), and no state change from a
//! page of another origin (else 403). The page's forms carry a CSRF token
//! that a form post must return; an upload must be `application/json`
//! (else 415: a `text/plain` body is what a cross-site `no-cors` fetch can
//! send).
//!
//! Bound to loopback by default; off loopback every request needs the
//! token, compared in constant time: API clients send
//! `Authorization: Bearer …`, a browser signs in once at `/login`, which
//! sets it as an `HttpOnly`, `SameSite=Strict` cookie. The token is never
//! in a URL. Refusals are JSON `{"error": "…"}` with the status that says
//! why.

use super::page::{history, render, PageView};
use super::{Decision, Shared};
use axum::extract::{DefaultBodyLimit, Path, Query, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::json;
use std::collections::BTreeMap;
use std::sync::Arc;

type Sh = State<Arc<Shared>>;

/// The routes.
pub fn router(sh: Arc<Shared>) -> Router {
    Router::new()
        .route("/", get(page))
        .route("/api/health", get(health))
        .route("/api/status", get(status))
        .route("/api/sessions", get(sessions))
        .route("/api/sessions/{id}", get(session))
        .route("/api/sessions/{id}/approve", post(approve))
        .route("/api/sessions/{id}/reject", post(reject))
        .route("/api/measurements", post(upload))
        .route("/api/history", get(history_json))
        .route("/sessions/{id}/report", get(report_page))
        .route("/login", get(login_page).post(login))
        .layer(middleware::from_fn_with_state(sh.clone(), auth))
        .layer(middleware::from_fn_with_state(sh.clone(), boundary))
        // Forms (sign-in, approve, reject) are small: a client that has not
        // signed in cannot make the service hold megabytes per connection.
        // Uploads read their body themselves, under `[http] max_upload_mib`.
        .layer(DefaultBodyLimit::max(MAX_FORM_BYTES))
        .with_state(sh)
}

fn error(status: StatusCode, message: impl Into<String>) -> Response {
    (status, Json(json!({"error": message.into()}))).into_response()
}

fn header_str(h: &HeaderMap, name: header::HeaderName) -> Option<&str> {
    h.get(name).and_then(|v| v.to_str().ok())
}

/// The browser boundary: the Host, and the origin of a state change.
async fn boundary(State(sh): Sh, req: Request, next: Next) -> Response {
    let h = req.headers();
    let verdict = sh.hosts().check(
        req.method().as_str(),
        header_str(h, header::HOST),
        header_str(h, header::ORIGIN),
        header_str(h, header::REFERER),
    );
    match verdict {
        Ok(()) => next.run(req).await,
        Err(r) => {
            tracing::warn!(method = %req.method(), path = %req.uri().path(), "refused at the boundary: {r}");
            error(StatusCode::from_u16(r.status()).unwrap_or(StatusCode::FORBIDDEN), r.to_string())
        }
    }
}

const TOKEN_COOKIE: &str = "toolcal_token";

fn cookie_token(h: &HeaderMap) -> Option<String> {
    h.get_all(header::COOKIE).iter().filter_map(|v| v.to_str().ok()).flat_map(|v| v.split(';')).find_map(
        |c| {
            let (k, v) = c.trim().split_once('=')?;
            (k == TOKEN_COOKIE).then(|| v.to_string())
        },
    )
}

async fn auth(State(sh): Sh, req: Request, next: Next) -> Response {
    let Some(expected) = sh.token() else { return next.run(req).await };
    if req.uri().path() == "/login" {
        return next.run(req).await;
    }
    let bearer = header_str(req.headers(), header::AUTHORIZATION)
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::to_string);
    let browser = req.method() == axum::http::Method::GET && !req.uri().path().starts_with("/api/");
    match bearer.or_else(|| cookie_token(req.headers())) {
        Some(t) if super::rules::same_token(t.as_bytes(), expected.as_bytes()) => next.run(req).await,
        _ if browser => Redirect::to("/login").into_response(),
        Some(_) => error(StatusCode::UNAUTHORIZED, "wrong token"),
        None => error(StatusCode::UNAUTHORIZED, "this API needs a token: Authorization: Bearer <token>"),
    }
}

async fn login_page(State(sh): Sh) -> Response {
    Html(super::page::login(sh.csrf(), None)).into_response()
}

#[derive(Debug, Deserialize)]
struct LoginForm {
    token: String,
    csrf: String,
}

async fn login(State(sh): Sh, req: Request) -> Response {
    let body = match small_body(&sh, req).await {
        Ok((_, b)) => b,
        Err(r) => return r,
    };
    let Ok(f) = serde_urlencoded_form::<LoginForm>(&body) else {
        return error(StatusCode::BAD_REQUEST, "expected a form with token and csrf");
    };
    if !super::rules::same_token(f.csrf.as_bytes(), sh.csrf().as_bytes()) {
        return error(StatusCode::FORBIDDEN, "the form's CSRF token is not this page's");
    }
    match sh.token() {
        Some(t) if super::rules::same_token(f.token.as_bytes(), t.as_bytes()) => {
            let cookie = format!("{TOKEN_COOKIE}={t}; HttpOnly; SameSite=Strict; Path=/");
            let mut r = Redirect::to("/").into_response();
            if let Ok(v) = header::HeaderValue::from_str(&cookie) {
                r.headers_mut().insert(header::SET_COOKIE, v);
            }
            r
        }
        Some(_) => (StatusCode::UNAUTHORIZED, Html(super::page::login(sh.csrf(), Some("wrong token"))))
            .into_response(),
        None => Redirect::to("/").into_response(),
    }
}

/// A form body, `application/x-www-form-urlencoded`.
fn serde_urlencoded_form<T: serde::de::DeserializeOwned>(body: &[u8]) -> Result<T, serde_json::Error> {
    let pairs: Vec<(String, String)> = form_urlencoded::parse(body).into_owned().collect();
    let v = serde_json::Value::Object(
        pairs.into_iter().map(|(k, v)| (k, serde_json::Value::String(v))).collect(),
    );
    serde_json::from_value(v)
}

async fn page(State(sh): Sh) -> Response {
    let status = sh.status();
    let rows = match sh.sessions(None, 50) {
        Ok(r) => r,
        Err(e) => return error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    };
    let cfg = sh.config();
    let histories: Vec<(String, Vec<_>)> = sh
        .tools()
        .iter()
        .map(|t| {
            let all = sh.sessions(Some(&t.name), 10_000).unwrap_or_default();
            (t.name.clone(), history(&all, cfg.jump_position_mm, cfg.jump_angle_deg))
        })
        .collect();
    Html(render(&PageView { status: &status, sessions: &rows, histories: &histories, csrf: sh.csrf() }))
        .into_response()
}

async fn health() -> Response {
    Json(json!({"ok": true, "version": env!("CARGO_PKG_VERSION")})).into_response()
}

async fn status(State(sh): Sh) -> Response {
    let st = sh.status();
    let held = sh
        .sessions(None, 50)
        .unwrap_or_default()
        .into_iter()
        .filter(|r| r.state == super::state::SessionState::Held)
        .map(|r| r.id)
        .collect::<Vec<_>>();
    Json(json!({
        "controller": {"url": st.controller, "link": st.link},
        "handshake": {"tc_request": st.tc_request, "last_answered": st.last_answered,
                      "robot_waiting": st.tc_request > st.last_answered},
        "tools": st.tools,
        "tool_locked": st.tool_locked,
        "current": st.current.map(|id| json!({"id": id, "stage": st.stage, "tool": st.tool})),
        "held": held,
        "uploads_receiving": sh.config().max_uploads - sh.uploads.available_permits(),
    }))
    .into_response()
}

#[derive(Debug, Deserialize)]
struct ListQuery {
    tool: Option<String>,
    limit: Option<usize>,
}

async fn sessions(State(sh): Sh, Query(q): Query<ListQuery>) -> Response {
    match sh.sessions(q.tool.as_deref(), q.limit.unwrap_or(100).min(10_000)) {
        Ok(rows) => Json(rows).into_response(),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

fn parse_id(id: &str) -> Result<i64, Response> {
    id.parse::<i64>()
        .map_err(|_| error(StatusCode::BAD_REQUEST, format!("session id {id:?} is not a number")))
}

async fn session(State(sh): Sh, Path(id): Path<String>) -> Response {
    let id = match parse_id(&id) {
        Ok(i) => i,
        Err(r) => return r,
    };
    match sh.session(id) {
        Ok(Some((row, report))) => {
            let report = report.and_then(|r| serde_json::from_str::<serde_json::Value>(&r).ok());
            let mut v = serde_json::to_value(&row).unwrap_or_default();
            v["report"] = report.unwrap_or(serde_json::Value::Null);
            Json(v).into_response()
        }
        Ok(None) => error(StatusCode::NOT_FOUND, format!("no session {id}")),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

async fn report_page(State(sh): Sh, Path(id): Path<String>) -> Response {
    let id = match parse_id(&id) {
        Ok(i) => i,
        Err(r) => return r,
    };
    match sh.report_html(id) {
        Some(h) => Html(h).into_response(),
        None => error(StatusCode::NOT_FOUND, format!("session {id} has no report")),
    }
}

async fn decide(sh: Arc<Shared>, id: String, headers: HeaderMap, body: &[u8], d: Decision) -> Response {
    let id = match parse_id(&id) {
        Ok(i) => i,
        Err(r) => return r,
    };
    // A form from the page gets the page back; an API client gets JSON. A
    // form must carry the page's CSRF token; any other body is refused.
    let content_type = header_str(&headers, header::CONTENT_TYPE);
    let from_form = super::origin::is_content_type(content_type, "application/x-www-form-urlencoded");
    // A person at the page gets a page back, errors included (an approval
    // that comes after the session ended, a missing name); a client, JSON.
    let error = |status: StatusCode, message: String| {
        if from_form {
            (status, Html(super::page::notice(&format!("session {id}"), &message))).into_response()
        } else {
            error(status, message)
        }
    };
    // Who decides, and why: the page's form fields, or a JSON body
    // {"operator": "…", "reason": "…"} from an API client.
    let (operator, reason) = if from_form {
        let field =
            |name: &str| form_urlencoded::parse(body).find(|(k, _)| k == name).map(|(_, v)| v.into_owned());
        if !field("csrf").is_some_and(|c| super::rules::same_token(c.as_bytes(), sh.csrf().as_bytes())) {
            return error(
                StatusCode::FORBIDDEN,
                "the form's CSRF token is missing or not this page's: reload the page".into(),
            );
        }
        if field("operator").is_none_or(|o| o.trim().is_empty()) {
            return error(StatusCode::BAD_REQUEST, "the form needs the operator's name".into());
        }
        (field("operator"), field("reason"))
    } else if body.is_empty() {
        (None, None)
    } else if super::origin::is_content_type(content_type, "application/json") {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Body {
            operator: Option<String>,
            reason: Option<String>,
        }
        match serde_json::from_slice::<Body>(body) {
            Ok(b) => (b.operator, b.reason),
            Err(e) => {
                return error(
                    StatusCode::BAD_REQUEST,
                    format!("the body is not {{\"operator\": \"…\", \"reason\": \"…\"}}: {e}"),
                )
            }
        }
    } else {
        return error(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "approve and reject take no body, a JSON body or the page's form".into(),
        );
    };
    let verdict = match super::Verdict::new(d, operator.as_deref(), reason.as_deref()) {
        Ok(v) => v,
        Err(e) => return error(StatusCode::BAD_REQUEST, e.to_string()),
    };
    match sh.decide(id, verdict) {
        Ok(()) if from_form => Redirect::to("/").into_response(),
        Ok(()) => (
            StatusCode::ACCEPTED,
            Json(json!({"id": id, "decision": if d == Decision::Approve { "approve" } else { "reject" }})),
        )
            .into_response(),
        Err(e @ super::DecideError::NoSession(_)) => error(StatusCode::NOT_FOUND, e.to_string()),
        Err(e @ super::DecideError::State(_)) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
        Err(e) => error(StatusCode::CONFLICT, e.to_string()),
    }
}

async fn approve(State(sh): Sh, Path(id): Path<String>, req: Request) -> Response {
    let (headers, body) = match small_body(&sh, req).await {
        Ok(x) => x,
        Err(r) => return r,
    };
    decide(sh, id, headers, &body, Decision::Approve).await
}

async fn reject(State(sh): Sh, Path(id): Path<String>, req: Request) -> Response {
    let (headers, body) = match small_body(&sh, req).await {
        Ok(x) => x,
        Err(r) => return r,
    };
    decide(sh, id, headers, &body, Decision::Reject).await
}

/// Largest form or decision body, bytes.
pub const MAX_FORM_BYTES: usize = 64 << 10;

/// A form's or a decision's body: at most [`MAX_FORM_BYTES`], arrived
/// within `[http] body_timeout_s` (a client that sends it a byte at a time
/// is cut off with 408, as an upload is).
async fn small_body(sh: &Shared, req: Request) -> Result<(HeaderMap, axum::body::Bytes), Response> {
    let (parts, body) = req.into_parts();
    let declared = header_str(&parts.headers, header::CONTENT_LENGTH).and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > MAX_FORM_BYTES as u64) {
        // Refused before a byte of it is read.
        return Err(error(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!("a form is at most {MAX_FORM_BYTES} bytes"),
        ));
    }
    let timeout = std::time::Duration::from_secs_f64(sh.config().body_timeout_s);
    match tokio::time::timeout(timeout, axum::body::to_bytes(body, MAX_FORM_BYTES)).await {
        Err(_) => Err(error(
            StatusCode::REQUEST_TIMEOUT,
            format!("the body did not arrive within {} s", timeout.as_secs_f64()),
        )),
        Ok(Err(e)) if is_length_limit(&e) => {
            Err(error(StatusCode::PAYLOAD_TOO_LARGE, format!("a form is at most {MAX_FORM_BYTES} bytes")))
        }
        Ok(Err(e)) => Err(error(StatusCode::BAD_REQUEST, format!("reading the body: {e}"))),
        Ok(Ok(b)) => Ok((parts.headers, b)),
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Upload {
    /// The set's name (default: `upload-<ms>`).
    name: Option<String>,
    /// File name → text.
    files: BTreeMap<String, String>,
}

/// Uploads received at once by default (`[http] max_uploads`); one more
/// is answered 503 with `Retry-After`.
pub const MAX_UPLOADS: usize = 2;
/// Largest upload body by default, bytes (`[http] max_upload_mib`; 413 above).
pub const MAX_UPLOAD_BYTES: usize = 32 << 20;

async fn upload(State(sh): Sh, req: Request) -> Response {
    // The declared type only: a cross-site `no-cors` fetch can send
    // `text/plain` without a preflight, never `application/json`.
    if !super::origin::is_content_type(header_str(req.headers(), header::CONTENT_TYPE), "application/json") {
        return error(StatusCode::UNSUPPORTED_MEDIA_TYPE, "an upload is application/json");
    }
    let (max, uploads) = (sh.config().max_upload_bytes, sh.config().max_uploads);
    let declared = header_str(req.headers(), header::CONTENT_LENGTH).and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > max as u64) {
        return error(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!("an upload is at most {max} bytes (http.max_upload_mib)"),
        );
    }
    // The permit before the body: at most `uploads` bodies in memory.
    let Ok(permit) = sh.uploads.clone().try_acquire_owned() else {
        let mut r = error(
            StatusCode::SERVICE_UNAVAILABLE,
            format!(
                "{uploads} uploads are being received (http.max_uploads); send this one again in a moment"
            ),
        );
        r.headers_mut().insert(header::RETRY_AFTER, axum::http::HeaderValue::from_static("1"));
        return r;
    };
    let body_timeout = std::time::Duration::from_secs_f64(sh.config().body_timeout_s);
    let body = match tokio::time::timeout(body_timeout, axum::body::to_bytes(req.into_body(), max)).await {
        Err(_) => {
            return error(
                StatusCode::REQUEST_TIMEOUT,
                format!("the body did not arrive within {} s", body_timeout.as_secs_f64()),
            )
        }
        Ok(Err(e)) if is_length_limit(&e) => {
            return error(
                StatusCode::PAYLOAD_TOO_LARGE,
                format!("an upload is at most {max} bytes (http.max_upload_mib)"),
            )
        }
        Ok(Err(e)) => return error(StatusCode::BAD_REQUEST, format!("reading the body: {e}")),
        Ok(Ok(b)) => b,
    };
    let u: Upload = match serde_json::from_slice(&body) {
        Ok(u) => u,
        Err(e) => {
            return error(
                StatusCode::BAD_REQUEST,
                format!(
                    "the body is not {{\"name\": \"…\", \"files\": {{\"measurement.toml\": \"…\", …}}}}: {e}"
                ),
            )
        }
    };
    drop(body);
    let name = u.name.unwrap_or_else(|| format!("upload-{}", super::inbox::now_ms()));
    let files: Vec<(String, Vec<u8>)> = u.files.into_iter().map(|(k, v)| (k, v.into_bytes())).collect();
    // File writes and the inbox's listing: off the async threads.
    // The permit goes with the write: a client that hangs up does not free
    // it while its files are still being written.
    let (sh2, n) = (sh.clone(), name.clone());
    let written = tokio::task::spawn_blocking(move || {
        let _permit = permit;
        sh2.upload(&n, &files)
    })
    .await;
    use super::inbox::InboxErrorKind as K;
    match written {
        Ok(Ok(p)) => (StatusCode::CREATED, Json(json!({"name": name, "path": p.display().to_string()})))
            .into_response(),
        Ok(Err(e)) => {
            let status = match e.kind {
                K::Exists => StatusCode::CONFLICT,
                K::Full => StatusCode::INSUFFICIENT_STORAGE,
                K::Refused => StatusCode::BAD_REQUEST,
                K::Io => StatusCode::INTERNAL_SERVER_ERROR,
            };
            error(status, e.to_string())
        }
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, format!("the upload's task failed: {e}")),
    }
}

fn is_length_limit(e: &axum::Error) -> bool {
    let mut source: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(s) = source {
        if s.is::<http_body_util::LengthLimitError>() {
            return true;
        }
        source = s.source();
    }
    false
}

/// Most connections served at once; more wait in the listen backlog, so
/// the service never runs out of file descriptors of its own making.
pub const MAX_CONNECTIONS: usize = 64;
/// Serve `router` on `listener` until `stop`: at most [`MAX_CONNECTIONS`]
/// at once, each request's headers within `header_timeout` (a client
/// that sends them a byte at a time is cut off), an accept error (EMFILE
/// under a low descriptor limit) said once while it lasts and waited out,
/// not spun on. Connections in flight finish at a stop.
pub async fn serve_api(
    listener: tokio::net::TcpListener,
    router: Router,
    header_timeout: std::time::Duration,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    use hyper_util::rt::{TokioIo, TokioTimer};
    let slots = Arc::new(tokio::sync::Semaphore::new(MAX_CONNECTIONS));
    // The accept error last said, and when: said again only when it
    // changes or a minute on (under EMFILE accepts fail and succeed in turns).
    let mut failing: Option<(String, std::time::Instant)> = None;
    let mut open = tokio::task::JoinSet::new();
    loop {
        let slot = tokio::select! {
            s = slots.clone().acquire_owned() => match s { Ok(s) => s, Err(_) => break },
            _ = stop.wait_for(|s| *s) => break,
        };
        let accepted = tokio::select! {
            a = listener.accept() => a,
            _ = stop.wait_for(|s| *s) => break,
        };
        let stream = match accepted {
            Ok((stream, _)) => stream,
            // The client went away before it was accepted: nothing to wait out.
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::ConnectionAborted | std::io::ErrorKind::ConnectionReset
                ) =>
            {
                continue
            }
            Err(e) => {
                let said = e.to_string();
                let again = failing.as_ref().is_none_or(|(m, at)| *m != said || at.elapsed().as_secs() >= 60);
                if again {
                    tracing::warn!("accepting a connection: {said} (said once a minute while it lasts)");
                    failing = Some((said, std::time::Instant::now()));
                }
                tokio::time::sleep(std::time::Duration::from_millis(100)).await;
                continue;
            }
        };
        let service = hyper_util::service::TowerToHyperService::new(router.clone());
        let mut stop = stop.clone();
        while open.try_join_next().is_some() {}
        open.spawn(async move {
            let _slot = slot;
            let conn = hyper::server::conn::http1::Builder::new()
                .timer(TokioTimer::new())
                .header_read_timeout(header_timeout)
                .serve_connection(TokioIo::new(stream), service);
            let mut conn = std::pin::pin!(conn);
            let stopped = tokio::select! {
                _ = conn.as_mut() => false,
                r = stop.wait_for(|s| *s) => r.is_ok(),
            };
            if stopped {
                conn.as_mut().graceful_shutdown();
                let _ = conn.await;
            }
        });
    }
    // New clients are refused at once, not left in the backlog; those in
    // flight get a moment to finish, then are cut (a client that never
    // reads its answer does not hold up a stop).
    drop(listener);
    let drained = tokio::time::timeout(std::time::Duration::from_secs(5), async {
        while open.join_next().await.is_some() {}
    })
    .await;
    if drained.is_err() {
        tracing::warn!("{} connections still open 5 s after the stop: closed", open.len());
        open.abort_all();
    }
}

async fn history_json(State(sh): Sh, Query(q): Query<ListQuery>) -> Response {
    let tool = match (q.tool, sh.tools()) {
        (Some(t), _) => t,
        (None, [one]) => one.name.clone(),
        (None, many) => {
            let names = many.iter().map(|t| t.name.as_str()).collect::<Vec<_>>().join(", ");
            return error(
                StatusCode::BAD_REQUEST,
                format!("name the tool: ?tool=NAME (this service serves {names})"),
            );
        }
    };
    match sh.sessions(Some(&tool), 10_000) {
        Ok(rows) => {
            let c = sh.config();
            Json(history(&rows, c.jump_position_mm, c.jump_angle_deg)).into_response()
        }
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}
