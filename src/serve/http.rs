//! The HTTP API and the operator's page (axum shell).
//!
//! Bound to loopback by default; off loopback every request needs the
//! token (`Authorization: Bearer …`, or `?token=…` for the page's links and
//! forms), compared in constant time. Refusals are JSON
//! `{"error": "…"}` with the status that says why.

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
        .layer(middleware::from_fn_with_state(sh.clone(), auth))
        .layer(DefaultBodyLimit::max(32 << 20))
        .with_state(sh)
}

fn error(status: StatusCode, message: impl Into<String>) -> Response {
    (status, Json(json!({"error": message.into()}))).into_response()
}

async fn auth(State(sh): Sh, req: Request, next: Next) -> Response {
    let Some(expected) = sh.token() else { return next.run(req).await };
    let bearer = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::to_string);
    let query = req.uri().query().and_then(|q| {
        form_urlencoded::parse(q.as_bytes()).find(|(k, _)| k == "token").map(|(_, v)| v.into_owned())
    });
    match bearer.or(query) {
        Some(t) if super::rules::same_token(t.as_bytes(), expected.as_bytes()) => next.run(req).await,
        Some(_) => error(StatusCode::UNAUTHORIZED, "wrong token"),
        None => error(StatusCode::UNAUTHORIZED, "this API needs a token: Authorization: Bearer <token>"),
    }
}

fn token_query(sh: &Shared) -> String {
    match sh.token() {
        Some(t) => format!("?token={}", form_urlencoded::byte_serialize(t.as_bytes()).collect::<String>()),
        None => String::new(),
    }
}

async fn page(State(sh): Sh) -> Response {
    let status = sh.status();
    let rows = match sh.sessions(None, 50) {
        Ok(r) => r,
        Err(e) => return error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    };
    let all = sh.sessions(Some(sh.tool()), 10_000).unwrap_or_default();
    let cfg = sh.config();
    let hist = history(&all, cfg.jump_position_mm, cfg.jump_angle_deg);
    Html(render(&PageView {
        status: &status,
        sessions: &rows,
        history: &hist,
        token_query: token_query(&sh),
    }))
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
        "tool": st.tool,
        "tool_locked": st.tool_locked,
        "current": st.current.map(|id| json!({"id": id, "stage": st.stage})),
        "held": held,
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

async fn decide(sh: Arc<Shared>, id: String, headers: HeaderMap, d: Decision) -> Response {
    let id = match parse_id(&id) {
        Ok(i) => i,
        Err(r) => return r,
    };
    // A form from the page gets the page back; an API client gets JSON.
    let from_form = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|c| c.starts_with("application/x-www-form-urlencoded"));
    match sh.decide(id, d) {
        Ok(()) if from_form => Redirect::to(&format!("/{}", token_query(&sh))).into_response(),
        Ok(()) => (
            StatusCode::ACCEPTED,
            Json(json!({"id": id, "decision": if d == Decision::Approve { "approve" } else { "reject" }})),
        )
            .into_response(),
        Err(e) if e.starts_with("no session") => error(StatusCode::NOT_FOUND, e),
        Err(e) => error(StatusCode::CONFLICT, e),
    }
}

async fn approve(State(sh): Sh, Path(id): Path<String>, headers: HeaderMap) -> Response {
    decide(sh, id, headers, Decision::Approve).await
}

async fn reject(State(sh): Sh, Path(id): Path<String>, headers: HeaderMap) -> Response {
    decide(sh, id, headers, Decision::Reject).await
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Upload {
    /// The set's name (default: `upload-<ms>`).
    name: Option<String>,
    /// File name → text.
    files: BTreeMap<String, String>,
}

async fn upload(State(sh): Sh, body: axum::body::Bytes) -> Response {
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
    let name = u.name.unwrap_or_else(|| format!("upload-{}", super::inbox::now_ms()));
    let files: Vec<(String, Vec<u8>)> = u.files.into_iter().map(|(k, v)| (k, v.into_bytes())).collect();
    match sh.upload(&name, &files) {
        Ok(p) => (StatusCode::CREATED, Json(json!({"name": name, "path": p.display().to_string()})))
            .into_response(),
        Err(e) if e.message.contains("exists already") => error(StatusCode::CONFLICT, e.to_string()),
        Err(e) => error(StatusCode::BAD_REQUEST, e.to_string()),
    }
}

async fn history_json(State(sh): Sh, Query(q): Query<ListQuery>) -> Response {
    let tool = q.tool.unwrap_or_else(|| sh.tool().to_string());
    match sh.sessions(Some(&tool), 10_000) {
        Ok(rows) => {
            let c = sh.config();
            Json(history(&rows, c.jump_position_mm, c.jump_angle_deg)).into_response()
        }
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}
