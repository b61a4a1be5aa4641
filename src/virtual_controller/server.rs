//! The virtual controller's HTTP shell: Digest authentication with the
//! IRC5's realm, the two session cookies, a session cap answered with 503,
//! `/logout`; everything else goes to the pure [`Controller`].
//!
//! With `rws2`, it speaks RWS 2.0 as an OmniCore does (rws.md §15): Basic
//! authentication (Digest refused), versioned media types (406 without
//! `;v=2.0`), moved paths mapped by [`super::rws2`], HAL JSON, the
//! `rws_subscription` socket; with `tls`, HTTPS with a self-signed
//! certificate generated at start ([`Handle::certificate_pem`]).
//!
//! Entry point takes a built listener and a shutdown future, so tests bind
//! `127.0.0.1:0` and need no sleeps (house style, after mini-redis).
//! The controller state sits behind a `std::sync::Mutex` that is never held
//! across an `.await`.

use super::controller::{Controller, Fault, Holder, Method, Request, Response, SessionId};
use super::io::Change;
use crate::rws::digest;
use axum::body::{Body, Bytes};
use axum::http::{header, HeaderMap, HeaderValue, Method as HttpMethod, StatusCode, Uri};
use axum::response::IntoResponse;
use axum::Router;
use std::collections::{HashMap, HashSet};
use std::future::Future;
use std::sync::{Arc, Mutex};

/// Server settings.
#[derive(Clone)]
pub struct ServerConfig {
    /// User name (ABB default: `Default User`).
    pub user: String,
    /// Password (ABB default: `robotics`). Never logged.
    pub password: String,
    /// Digest realm of an IRC5.
    pub realm: String,
    /// Digest opaque value.
    pub opaque: String,
    /// Maximum concurrent sessions (about 70 on RW6).
    pub max_sessions: usize,
    /// Speak RWS 2.0 (OmniCore) instead of 1.0 (IRC5).
    pub rws2: bool,
    /// Serve HTTPS with a self-signed certificate.
    pub tls: bool,
    /// Requests one kept-alive connection carries before the controller
    /// closes it (`Connection: close` on the last answer). Clients see it
    /// after about 400 calls (rws.md §19.1).
    pub keep_alive_requests: usize,
    /// RW6's stricter rule (rws.md §2.3): mastership follows the TCP
    /// connection that requested it and is gone the moment that connection
    /// closes, though the session lives on. Off: it is freed a second
    /// after the session's *last* connection went away (a killed client).
    pub mastership_follows_connection: bool,
}

impl std::fmt::Debug for ServerConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerConfig")
            .field("user", &self.user)
            .field("password", &"<redacted>")
            .field("realm", &self.realm)
            .field("max_sessions", &self.max_sessions)
            .field("rws2", &self.rws2)
            .field("tls", &self.tls)
            .field("keep_alive_requests", &self.keep_alive_requests)
            .field("mastership_follows_connection", &self.mastership_follows_connection)
            .finish()
    }
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            user: "Default User".into(),
            password: "robotics".into(),
            realm: "validusers@robapi.abb".into(),
            opaque: "799d5".into(),
            max_sessions: 70,
            rws2: false,
            tls: false,
            keep_alive_requests: 400,
            mastership_follows_connection: true,
        }
    }
}

/// A subscription group: its owner and subscribed resource paths.
struct Group {
    session: SessionId,
    resources: Vec<String>,
}

struct Shared {
    /// Changes (PERS data, signals) fanned out to WebSocket subscribers.
    events: tokio::sync::broadcast::Sender<Change>,
    /// Answers held by [`Fault::Hold`] so far, and let go so far.
    holds: tokio::sync::watch::Sender<Holds>,
    groups: HashMap<u64, Group>,
    controller: Controller,
    config: ServerConfig,
    /// `-http-session-` value → (session id, ABBCX value).
    sessions: HashMap<String, (SessionId, String)>,
    nonces: HashSet<String>,
    next: u64,
    /// The session last seen on each open connection. RW6 frees mastership
    /// when the connection it was requested on goes away (rws.md §5.2):
    /// with [`ServerConfig::mastership_follows_connection`] at once, else
    /// one second after the session's *last* open connection went away —
    /// what happens to a killed client.
    conn_session: HashMap<u64, SessionId>,
    /// Requests served on each open connection (the keep-alive limit).
    conn_requests: HashMap<u64, usize>,
    /// The connection each session's `rapid` mastership was requested on.
    mastership_conn: HashMap<SessionId, u64>,
    /// Sessions whose cookie no request has presented since the one that
    /// opened them: a client that lost that answer never learned the
    /// cookie and cannot log the session out (only the controller's own
    /// timeout ends it).
    unseen: HashSet<SessionId>,
}

type State = Arc<Mutex<Shared>>;

/// Counts of [`Fault::Hold`]: the `k`-th held answer goes out once
/// `released ≥ k` (first held, first let go).
#[derive(Debug, Default, Clone, Copy)]
struct Holds {
    held: u64,
    released: u64,
}

/// Hold this answer until it is let go (its ticket released).
async fn hold(state: &State) {
    let (ticket, mut rx) = {
        let s = lock(state);
        let mut ticket = 0;
        s.holds.send_modify(|h| {
            h.held += 1;
            ticket = h.held;
        });
        (ticket, s.holds.subscribe())
    };
    // The sender lives in the shared state as long as the server does.
    let _ = rx.wait_for(|h| h.released >= ticket).await;
}

/// The shared state, even after a panicking handler poisoned the lock: every
/// handler leaves it consistent between statements, and the simulator must
/// keep answering.
fn lock(state: &State) -> std::sync::MutexGuard<'_, Shared> {
    state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl Shared {
    fn new_state(controller: Controller, config: ServerConfig) -> State {
        Arc::new(Mutex::new(Shared {
            events: tokio::sync::broadcast::channel(256).0,
            holds: tokio::sync::watch::channel(Holds::default()).0,
            groups: HashMap::new(),
            controller,
            config,
            sessions: HashMap::new(),
            nonces: HashSet::new(),
            next: 0,
            conn_session: HashMap::new(),
            conn_requests: HashMap::new(),
            mastership_conn: HashMap::new(),
            unseen: HashSet::new(),
        }))
    }
}

fn cookies(headers: &HeaderMap) -> HashMap<String, String> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('=').map(|(k, v)| (k.to_string(), v.to_string())))
        .collect()
}

/// The session named by a matching `-http-session-` / `ABBCX` cookie pair.
fn cookie_session(s: &Shared, headers: &HeaderMap) -> Option<SessionId> {
    let c = cookies(headers);
    let (sid, abbcx) = (c.get("-http-session-")?, c.get("ABBCX")?);
    s.sessions.get(sid).filter(|(_, a)| a == abbcx).map(|(id, _)| *id)
}

fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 2 < b.len() {
            if let (Some(h), Some(l)) = (
                b.get(i + 1).and_then(|c| (*c as char).to_digit(16)),
                b.get(i + 2).and_then(|c| (*c as char).to_digit(16)),
            ) {
                out.push((h * 16 + l) as u8);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn challenge(s: &mut Shared) -> axum::response::Response {
    if s.config.rws2 {
        let mut r =
            (StatusCode::UNAUTHORIZED, "{\"status\":{\"code\":-1073445873,\"msg\":\"not logged on\"}}")
                .into_response();
        let h = format!("Basic realm=\"{}\"", s.config.realm);
        r.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_str(&h).expect("ascii header"));
        return r;
    }
    s.next += 1;
    let nonce = base64::Engine::encode(
        &base64::engine::general_purpose::STANDARD,
        format!("{:016x}:{}:{:x}:{}", rand::random::<u64>(), s.config.realm, s.next, 0),
    );
    s.nonces.insert(nonce.clone());
    let h = format!(
        "Digest realm=\"{}\", domain=\"/\", qop=\"auth\", nonce=\"{nonce}\", opaque=\"{}\", algorithm=\"MD5\", stale=\"FALSE\"",
        s.config.realm, s.config.opaque
    );
    let mut r = (StatusCode::UNAUTHORIZED, "<html><body><div class=\"status\"><span class=\"code\">-1073445873</span><span class=\"msg\">not logged on</span></div></body></html>").into_response();
    r.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_str(&h).expect("ascii header"));
    r
}

/// Check a Basic `Authorization` header (RWS 2.0).
fn basic_ok(s: &Shared, auth: &str) -> bool {
    use base64::Engine as _;
    let Some(b64) = auth.strip_prefix("Basic ") else { return false };
    let Ok(raw) = base64::engine::general_purpose::STANDARD.decode(b64.trim()) else { return false };
    let want = format!("{}:{}", s.config.user, s.config.password);
    raw == want.as_bytes()
}

/// RWS 2.0's media-type rule (rws.md §15): a body (and every POST or PUT,
/// even an empty one) needs a `;v=2.0` Content-Type, and an Accept that
/// names a type must name a versioned one. `Some(reason)` when refused.
fn rws2_media_refusal(method: &HttpMethod, headers: &HeaderMap) -> Option<&'static str> {
    let versioned = |v: &str| v.replace(' ', "").contains(";v=2.0");
    let ctype = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("");
    if (method == HttpMethod::POST || method == HttpMethod::PUT) && !versioned(ctype) {
        return Some("Content-Type needs ;v=2.0");
    }
    let accept = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()).unwrap_or("*/*");
    if !accept.split(',').any(|a| a.trim().starts_with("*/*") || versioned(a)) {
        return Some("Accept needs ;v=2.0");
    }
    None
}

/// Check a Digest `Authorization` header against an issued nonce.
fn digest_ok(s: &Shared, auth: &str, method: &str, uri: &str) -> bool {
    let Some(p) = digest::parse_authorization(auth) else { return false };
    let get = |k: &str| p.get(k).map(String::as_str).unwrap_or("");
    if get("username") != s.config.user
        || get("realm") != s.config.realm
        || !s.nonces.contains(get("nonce"))
        || get("uri") != uri
    {
        return false;
    }
    let Ok(nc) = u32::from_str_radix(get("nc"), 16) else { return false };
    let want = digest::expected_response(
        &s.config.user,
        &s.config.realm,
        &s.config.password,
        method,
        uri,
        get("nonce"),
        nc,
        get("cnonce"),
    );
    want == get("response")
}

async fn handle(
    axum::extract::State(state): axum::extract::State<State>,
    axum::extract::ConnectInfo(conn): axum::extract::ConnectInfo<ConnId>,
    method: HttpMethod,
    uri: Uri,
    headers: HeaderMap,
    body: Bytes,
) -> axum::response::Response {
    let path_and_query =
        uri.path_and_query().map(|p| p.as_str().to_string()).unwrap_or_else(|| uri.path().to_string());
    // The lock is taken and released inside this block: never held across an .await.
    let (mut response, location, new_cookies, fault, raw, close) = {
        let mut s = lock(&state);
        let vc_method = match method {
            HttpMethod::GET => Some(Method::Get),
            HttpMethod::POST => Some(Method::Post),
            HttpMethod::PUT => Some(Method::Put),
            HttpMethod::DELETE => Some(Method::Delete),
            _ => None,
        };
        let mut new_cookies: Option<(String, String)> = None;
        if s.config.rws2 {
            if let Some(why) = rws2_media_refusal(&method, &headers) {
                return (StatusCode::NOT_ACCEPTABLE, why).into_response();
            }
        }
        let session = match cookie_session(&s, &headers) {
            Some(id) => {
                s.unseen.remove(&id);
                id
            }
            None => {
                let auth = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).unwrap_or("");
                let ok = if s.config.rws2 {
                    basic_ok(&s, auth)
                } else {
                    digest_ok(&s, auth, method.as_str(), &path_and_query)
                };
                if !ok {
                    return challenge(&mut s);
                }
                if s.sessions.len() >= s.config.max_sessions {
                    return (StatusCode::SERVICE_UNAVAILABLE, "too many sessions").into_response();
                }
                s.next += 1;
                let id = s.next;
                let sid = format!(
                    "{id}::http.session::{:016x}{:016x}",
                    rand::random::<u64>(),
                    rand::random::<u64>()
                );
                let abbcx = (id % 100).to_string();
                s.sessions.insert(sid.clone(), (id, abbcx.clone()));
                s.unseen.insert(id);
                new_cookies = Some((sid, abbcx));
                id
            }
        };
        // Faults fire on authenticated requests only, so a handshake never
        // swallows one.
        // Rules match the path and the action (`…/T_ROB1?action=unloadmod`),
        // not the rest of the query, so `json=1` or a value never selects one.
        let action = uri
            .query()
            .and_then(|q| form_urlencoded::parse(q.as_bytes()).find(|(k, _)| k == "action").map(|(_, v)| v));
        let target = match action {
            Some(a) => format!("{}?action={a}", uri.path()),
            None => uri.path().to_string(),
        };
        let fault = vc_method.and_then(|m| s.controller.take_fault(m, &target));
        match fault {
            Some(Fault::Restart) => {
                // Every session is gone; remote mastership and RMMP with them.
                let ids: Vec<SessionId> = s.sessions.values().map(|(id, _)| *id).collect();
                for id in ids {
                    s.controller.end_session(id);
                }
                s.sessions.clear();
                s.unseen.clear();
                s.nonces.clear();
                // Subscription groups die with the sessions; wake their
                // sockets so that they close now, not on the next event.
                s.groups.clear();
                let _ = s.events.send(Change::Restart);
                return challenge(&mut s);
            }
            Some(Fault::MastershipTaken) => {
                s.controller.mastership.insert("rapid".into(), Holder::Pendant);
            }
            Some(Fault::DropBefore) => {
                // The request never reached the controller: it opened no session.
                if new_cookies.take().is_some() {
                    s.sessions.retain(|_, (id, _)| *id != session);
                    s.unseen.remove(&session);
                }
                return aborted();
            }
            Some(Fault::StoreAltered) => s.controller.alter_next_write(),
            _ => {}
        }
        let Some(method) = vc_method else {
            return (StatusCode::METHOD_NOT_ALLOWED, "").into_response();
        };
        let query: Vec<(String, String)> = form_urlencoded::parse(uri.query().unwrap_or("").as_bytes())
            .map(|(a, b)| (a.into_owned(), b.into_owned()))
            .collect();
        let form: Vec<(String, String)> =
            form_urlencoded::parse(&body).map(|(a, b)| (a.into_owned(), b.into_owned())).collect();
        let secs = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs() as i64)
            .unwrap_or(0);
        let now =
            crate::rapid::export::utc_from_unix(secs).replace('T', " T ").trim_end_matches('Z').to_string();
        let mut req = Request {
            method,
            path: percent_decode(uri.path()),
            query,
            form,
            body: body.to_vec(),
            now,
            session,
            rws2: s.config.rws2,
        };
        let mut refusal = None;
        if s.config.rws2 {
            match super::rws2::to_rws1(method, &req.path, &req.query) {
                Ok((path, query)) => {
                    req.path = path;
                    req.query = query;
                }
                Err(e) => refusal = Some(e),
            }
            // RWS 2.0 picks the format by Accept, not by ?json=1.
            req.query.retain(|(k, _)| k != "json");
            let accept = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()).unwrap_or("");
            if accept.contains("json") {
                req.query.push(("json".into(), "1".into()));
            }
        }
        let group = uri.path().strip_prefix("/subscription/").and_then(|n| n.parse::<u64>().ok());
        let holds = |s: &Shared| s.controller.mastership.get("rapid") == Some(&Holder::Session(session));
        let held_before = holds(&s);
        let (response, location) = if let Some((status, code, msg)) = refusal {
            (s.controller.error(&req, status, code, &msg), None)
        } else if let Some(Fault::Status(code)) = fault {
            (s.controller.error(&req, code, super::controller::code::FAIL, "injected fault"), None)
        } else if uri.path() == "/subscription" && method == Method::Post {
            subscribe(&mut s, &req, &headers)
        } else if let (Some(n), Method::Delete) = (group, method) {
            let ok = s.groups.get(&n).is_some_and(|g| g.session == session);
            if ok {
                s.groups.remove(&n);
            }
            let r = if ok {
                Response {
                    status: 200,
                    content_type: "application/xhtml+xml;charset=utf-8",
                    body: String::new(),
                }
            } else {
                s.controller.error(&req, 404, super::controller::code::FAIL, "no such subscription group")
            };
            (r, None)
        } else if uri.path() == "/logout" {
            s.controller.end_session(session);
            s.sessions.retain(|_, (id, _)| *id != session);
            s.unseen.remove(&session);
            let r = if s.config.rws2 {
                // RW 7 answers 204 (rws.md §15).
                Response { status: 204, content_type: "application/xhtml+xml;v=2.0", body: String::new() }
            } else {
                Response {
                status: 200,
                content_type: "application/xhtml+xml;charset=utf-8",
                body: "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<html xmlns=\"http://www.w3.org/1999/xhtml\"><head><title>logout</title></head><body><div class=\"state\"></div></body></html>\n".into(),
                }
            };
            (r, None)
        } else {
            (s.controller.handle(&req), None)
        };
        s.conn_session.insert(conn.0, session);
        match (held_before, holds(&s)) {
            (false, true) => {
                s.mastership_conn.insert(session, conn.0);
            }
            (_, false) => {
                s.mastership_conn.remove(&session);
            }
            (true, true) => {}
        }
        let served = s.conn_requests.entry(conn.0).or_insert(0);
        *served += 1;
        let close = *served >= s.config.keep_alive_requests.max(1);
        // A downloaded file goes out byte for byte, not through the text body.
        let raw = (method == Method::Get && response.content_type == "application/octet-stream")
            .then(|| s.controller.file_content(&req.path).map(<[u8]>::to_vec))
            .flatten();
        for e in s.controller.take_events() {
            // No subscriber is not an error.
            let _ = s.events.send(e);
        }
        (response, location, new_cookies, fault, raw, close)
    };
    if response.status == 204 {
        response.body.clear();
    }
    match fault {
        Some(Fault::Latency(ms)) => tokio::time::sleep(std::time::Duration::from_millis(ms)).await,
        Some(Fault::Hold) => hold(&state).await,
        Some(Fault::DropAfter) => return aborted(),
        Some(Fault::Malformed) => {
            response.body = "<html><body><div class=\"state\"><ul><li class=\"rap-".into()
        }
        Some(Fault::Truncated) => {
            let mut cut = response.body.len() / 2;
            while !response.body.is_char_boundary(cut) {
                cut -= 1;
            }
            response.body.truncate(cut);
        }
        _ => {}
    }
    let body = match fault {
        Some(Fault::SlowDrip(ms)) => {
            let chunks: Vec<Bytes> =
                response.body.into_bytes().chunks(16).map(Bytes::copy_from_slice).collect();
            let stream = futures_util::stream::unfold(chunks.into_iter(), move |mut it| async move {
                let next = it.next()?;
                tokio::time::sleep(std::time::Duration::from_millis(ms)).await;
                Some((Ok::<_, std::io::Error>(next), it))
            });
            Body::from_stream(stream)
        }
        // Broken-body faults work on the text; otherwise a file is exact.
        Some(Fault::Malformed | Fault::Truncated) => Body::from(response.body),
        _ => match raw {
            Some(bytes) => Body::from(bytes),
            None => Body::from(response.body),
        },
    };
    let mut r = (StatusCode::from_u16(response.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR), body)
        .into_response();
    r.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static(response.content_type));
    if let Some(v) = location.and_then(|l| HeaderValue::from_str(&l).ok()) {
        r.headers_mut().insert(header::LOCATION, v);
    }
    if let Some((sid, abbcx)) = new_cookies {
        for c in [format!("-http-session-={sid}; Path=/; httponly"), format!("ABBCX={abbcx}; Path=/")] {
            if let Ok(v) = HeaderValue::from_str(&c) {
                r.headers_mut().append(header::SET_COOKIE, v);
            }
        }
    }
    if close {
        // hyper closes the connection after this answer.
        r.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    r
}

/// `POST /subscription`: `resources=1&1=/rw/…&1-p=1…` (keys in any order,
/// ids from 0 or 1) → 201 with `Location: ws://HOST/poll/N` and an XHTML
/// body linking it with a non-self-closing `<a … rel="self">` (rws.md §9).
fn subscribe(s: &mut Shared, req: &Request, headers: &HeaderMap) -> (Response, Option<String>) {
    let ids: Vec<&str> = req.form.iter().filter(|(k, _)| k == "resources").map(|(_, v)| v.as_str()).collect();
    let resources: Vec<String> =
        ids.iter().filter_map(|id| req.form.iter().find(|(k, _)| k == id).map(|(_, v)| v.clone())).collect();
    if resources.is_empty() {
        return (s.controller.error(req, 400, super::controller::code::INVALIDARG, "no resources"), None);
    }
    let owned = s.groups.values().filter(|g| g.session == req.session).count();
    if owned >= 2 {
        let r =
            s.controller.error(req, 503, super::controller::code::FAIL, "two subscription groups per client");
        return (r, None);
    }
    s.next += 1;
    let n = s.next;
    s.groups.insert(n, Group { session: req.session, resources });
    let host = headers.get(header::HOST).and_then(|h| h.to_str().ok()).unwrap_or("127.0.0.1");
    let scheme = if s.config.tls { "wss" } else { "ws" };
    let url = format!("{scheme}://{host}/poll/{n}");
    let body = format!(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<html xmlns=\"http://www.w3.org/1999/xhtml\"><head><title>subscription</title></head><body><div class=\"state\"><a href=\"{url}\" rel=\"self\"></a></div></body></html>\n"
    );
    (Response { status: 201, content_type: "application/xhtml+xml;charset=utf-8", body }, Some(url))
}

/// `GET /poll/N`: the WebSocket of a subscription group (subprotocol
/// `robapi2_subscription`, authenticated by the session cookies).
async fn poll(
    axum::extract::State(state): axum::extract::State<State>,
    axum::extract::Path(n): axum::extract::Path<u64>,
    headers: HeaderMap,
    ws: axum::extract::ws::WebSocketUpgrade,
) -> axum::response::Response {
    let (resources, mut rx, protocol) = {
        let s = lock(&state);
        // RW 7 answers robapi2_subscription with 400 (rws.md §15).
        let protocol = if s.config.rws2 { "rws_subscription" } else { "robapi2_subscription" };
        let Some(session) = cookie_session(&s, &headers) else {
            return (StatusCode::UNAUTHORIZED, "subscribe with the session cookies").into_response();
        };
        match s.groups.get(&n) {
            Some(g) if g.session == session => (g.resources.clone(), s.events.subscribe(), protocol),
            _ => return (StatusCode::NOT_FOUND, "no such subscription group").into_response(),
        }
    };
    let ws = ws.protocols([protocol]);
    if ws.selected_protocol().is_none() {
        return (StatusCode::BAD_REQUEST, "Unsupported Sec-WebSocket-Protocol").into_response();
    }
    ws.on_upgrade(move |mut socket| async move {
        use axum::extract::ws::Message;
        loop {
            tokio::select! {
                e = rx.recv() => {
                    let change = match e {
                        Ok(e) => e,
                        // A slow reader lost events: keep going, as a real IRC5 does.
                        Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                        Err(tokio::sync::broadcast::error::RecvError::Closed) => break,
                    };
                    let alive = lock(&state).groups.contains_key(&n);
                    if !alive {
                        break;
                    }
                    for r in resources.iter().filter(|r| change.matches(r)) {
                        let text = change.event(n, r);
                        if socket.send(Message::Text(text.into())).await.is_err() {
                            return;
                        }
                    }
                }
                m = socket.recv() => match m {
                    // The client closed or the connection dropped.
                    None | Some(Err(_)) | Some(Ok(Message::Close(_))) => return,
                    Some(Ok(_)) => {}
                },
            }
        }
        let _ = socket.send(Message::Close(None)).await;
    })
}

/// A response whose body fails at once: hyper closes the connection
/// without a complete answer (a dropped connection, as the client sees it).
fn aborted() -> axum::response::Response {
    let stream = futures_util::stream::once(async {
        Err::<Bytes, _>(std::io::Error::other("injected connection drop"))
    });
    let mut r = (StatusCode::OK, Body::from_stream(stream)).into_response();
    r.headers_mut().insert(header::CONTENT_LENGTH, HeaderValue::from_static("100"));
    r
}

/// A self-signed certificate for `localhost` and `127.0.0.1` (an
/// OmniCore's is self-signed too): the rustls server configuration and
/// the certificate's PEM, for clients to trust.
fn self_signed() -> std::io::Result<(Arc<rustls::ServerConfig>, String)> {
    let io = |e: String| std::io::Error::other(e);
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string(), "127.0.0.1".to_string()])
        .map_err(|e| io(e.to_string()))?;
    let key = rustls::pki_types::PrivateKeyDer::Pkcs8(ck.key_pair.serialize_der().into());
    // ring, as on the client side (see rws::tls).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| io(e.to_string()))?
        .with_no_client_auth()
        .with_single_cert(vec![ck.cert.der().clone()], key)
        .map_err(|e| io(e.to_string()))?;
    Ok((Arc::new(config), ck.cert.pem()))
}

/// TLS connections, each handshake in its own task (a client that stalls
/// its handshake, or refuses the certificate, holds up no one else).
struct TlsListener {
    local: std::net::SocketAddr,
    ready: tokio::sync::mpsc::Receiver<(
        tokio_rustls::server::TlsStream<tokio::net::TcpStream>,
        std::net::SocketAddr,
    )>,
}

impl TlsListener {
    fn new(tcp: tokio::net::TcpListener, config: Arc<rustls::ServerConfig>) -> std::io::Result<Self> {
        let local = tcp.local_addr()?;
        let acceptor = tokio_rustls::TlsAcceptor::from(config);
        let (tx, ready) = tokio::sync::mpsc::channel(64);
        tokio::spawn(async move {
            loop {
                let Ok((stream, addr)) = tcp.accept().await else {
                    // Out of descriptors or similar: back off, keep serving.
                    tokio::time::sleep(std::time::Duration::from_millis(10)).await;
                    continue;
                };
                let (acceptor, each) = (acceptor.clone(), tx.clone());
                tokio::spawn(async move {
                    let hs =
                        tokio::time::timeout(std::time::Duration::from_secs(10), acceptor.accept(stream));
                    if let Ok(Ok(tls)) = hs.await {
                        let _ = each.send((tls, addr)).await;
                    }
                });
                if tx.is_closed() {
                    return;
                }
            }
        });
        Ok(Self { local, ready })
    }
}

impl axum::serve::Listener for TlsListener {
    type Io = tokio_rustls::server::TlsStream<tokio::net::TcpStream>;
    type Addr = std::net::SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.ready.recv().await {
            Some(c) => c,
            // The acceptor task is gone: serve nothing more.
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        Ok(self.local)
    }
}

/// Serve `state` on `listener` (HTTPS when `tls` holds a configuration)
/// until `shutdown` completes.
async fn serve(
    listener: tokio::net::TcpListener,
    tls: Option<Arc<rustls::ServerConfig>>,
    state: State,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app =
        Router::new().route("/poll/{n}", axum::routing::get(poll)).fallback(handle).with_state(state.clone());
    let (closed_tx, mut closed) = tokio::sync::mpsc::unbounded_channel::<u64>();
    // A session whose last connection closed loses its mastership.
    tokio::spawn(async move {
        while let Some(id) = closed.recv().await {
            let sess = {
                let mut s = lock(&state);
                s.conn_requests.remove(&id);
                // RW6: the mastership requested on this connection goes with it.
                let bound: Vec<SessionId> =
                    s.mastership_conn.iter().filter(|(_, c)| **c == id).map(|(sess, _)| *sess).collect();
                for sess in bound {
                    s.mastership_conn.remove(&sess);
                    if s.config.mastership_follows_connection {
                        s.controller.release_mastership_of(sess);
                    }
                }
                s.conn_session.remove(&id)
            };
            let Some(sess) = sess else { continue };
            // A client's connection pool replaces a connection within
            // milliseconds; a killed client never comes back.
            let state = state.clone();
            tokio::spawn(async move {
                tokio::time::sleep(std::time::Duration::from_millis(1000)).await;
                let mut s = lock(&state);
                if !s.conn_session.values().any(|v| *v == sess) {
                    s.controller.release_mastership_of(sess);
                }
            });
        }
    });
    let app = app.into_make_service_with_connect_info::<ConnId>();
    match tls {
        None => {
            axum::serve(Tracked { inner: listener, next: 0, closed: closed_tx }, app)
                .with_graceful_shutdown(shutdown)
                .await
        }
        Some(config) => {
            let l = Tracked { inner: TlsListener::new(listener, config)?, next: 0, closed: closed_tx };
            axum::serve(l, app).with_graceful_shutdown(shutdown).await
        }
    }
}

/// A connection's number (the request extension `ConnectInfo<ConnId>`).
#[derive(Debug, Clone, Copy)]
struct ConnId(u64);

/// A listener whose connections say when they close.
struct Tracked<L> {
    inner: L,
    next: u64,
    closed: tokio::sync::mpsc::UnboundedSender<u64>,
}

struct TrackedIo<T> {
    io: T,
    id: u64,
    closed: tokio::sync::mpsc::UnboundedSender<u64>,
}

impl<T> Drop for TrackedIo<T> {
    fn drop(&mut self) {
        let _ = self.closed.send(self.id);
    }
}

impl<T: tokio::io::AsyncRead + Unpin> tokio::io::AsyncRead for TrackedIo<T> {
    fn poll_read(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().io).poll_read(cx, buf)
    }
}

impl<T: tokio::io::AsyncWrite + Unpin> tokio::io::AsyncWrite for TrackedIo<T> {
    fn poll_write(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        std::pin::Pin::new(&mut self.get_mut().io).poll_write(cx, buf)
    }
    fn poll_flush(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().io).poll_flush(cx)
    }
    fn poll_shutdown(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().io).poll_shutdown(cx)
    }
}

impl<L> axum::serve::Listener for Tracked<L>
where
    L: axum::serve::Listener,
    L::Io: Unpin,
{
    type Io = TrackedIo<L::Io>;
    type Addr = L::Addr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        let (io, addr) = self.inner.accept().await;
        self.next += 1;
        (TrackedIo { io, id: self.next, closed: self.closed.clone() }, addr)
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        self.inner.local_addr()
    }
}

impl<L> axum::extract::connect_info::Connected<axum::serve::IncomingStream<'_, Tracked<L>>> for ConnId
where
    L: axum::serve::Listener,
    L::Io: Unpin,
{
    fn connect_info(stream: axum::serve::IncomingStream<'_, Tracked<L>>) -> Self {
        ConnId(stream.io().id)
    }
}

/// A bound virtual controller, ready to serve: its base URL and, with TLS,
/// the certificate clients must trust.
#[derive(Debug)]
pub struct Bound {
    /// `http://ADDR` or `https://ADDR`.
    pub base_url: String,
    /// The self-signed certificate (PEM) when serving HTTPS.
    pub certificate_pem: Option<String>,
    listener: tokio::net::TcpListener,
    tls: Option<Arc<rustls::ServerConfig>>,
    state: State,
}

impl std::fmt::Debug for Shared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared").field("sessions", &self.sessions.len()).finish_non_exhaustive()
    }
}

impl Bound {
    /// Prepare `controller` on `listener` (and a certificate if `config.tls`).
    ///
    /// # Errors
    /// The listener has no address, or the certificate cannot be made.
    pub fn new(
        listener: tokio::net::TcpListener,
        controller: Controller,
        config: ServerConfig,
    ) -> std::io::Result<Self> {
        let (tls, certificate_pem) = if config.tls {
            let (c, pem) = self_signed()?;
            (Some(c), Some(pem))
        } else {
            (None, None)
        };
        let scheme = if config.tls { "https" } else { "http" };
        let base_url = format!("{scheme}://{}", listener.local_addr()?);
        Ok(Self { base_url, certificate_pem, listener, tls, state: Shared::new_state(controller, config) })
    }

    /// Serve until `shutdown` completes.
    ///
    /// # Errors
    /// The listener fails.
    pub async fn run(self, shutdown: impl Future<Output = ()> + Send + 'static) -> std::io::Result<()> {
        serve(self.listener, self.tls, self.state, shutdown).await
    }
}

/// A running virtual controller handle for tests and the demo: its base URL
/// and a way to reach into the simulated cell (e.g. to let the "FlexPendant"
/// take mastership).
pub struct Handle {
    /// `http://127.0.0.1:PORT` (`https://` with TLS).
    pub base_url: String,
    /// The self-signed certificate (PEM) when serving HTTPS.
    pub certificate_pem: Option<String>,
    state: State,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<std::io::Result<()>>>,
}

impl std::fmt::Debug for Handle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Handle").field("base_url", &self.base_url).finish_non_exhaustive()
    }
}

impl Handle {
    /// Start on `127.0.0.1:0`.
    ///
    /// # Errors
    /// Binding fails, or the certificate cannot be made.
    pub async fn start(controller: Controller, config: ServerConfig) -> std::io::Result<Self> {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let bound = Bound::new(listener, controller, config)?;
        let (base_url, certificate_pem, state) =
            (bound.base_url.clone(), bound.certificate_pem.clone(), bound.state.clone());
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(bound.run(async {
            let _ = rx.await;
        }));
        Ok(Self { base_url, certificate_pem, state, stop: Some(tx), task: Some(task) })
    }

    /// Run `f` on the simulated controller (no `.await` inside).
    /// Changes it makes (an input set by the simulated tool changer, a
    /// symbol value) reach subscribers as a request's would.
    pub fn with_controller<T>(&self, f: impl FnOnce(&mut Controller) -> T) -> T {
        let mut g = lock(&self.state);
        let out = f(&mut g.controller);
        for e in g.controller.take_events() {
            let _ = g.events.send(e);
        }
        out
    }

    /// Number of open sessions.
    #[must_use]
    pub fn sessions(&self) -> usize {
        lock(&self.state).sessions.len()
    }

    /// Open sessions whose cookie no request presented after the one that
    /// opened them: their client lost that answer (dropped after handling,
    /// or answered after its timeout), never learned the cookie, and
    /// cannot log them out.
    #[must_use]
    pub fn sessions_never_seen_again(&self) -> usize {
        let s = lock(&self.state);
        s.sessions.values().filter(|(id, _)| s.unseen.contains(id)).count()
    }

    /// Wait until [`Fault::Hold`] has held `n` answers in all since the
    /// server started: the `n`-th held request has been handled (a write
    /// applied) and its answer is owed.
    pub async fn held(&self, n: u64) {
        let mut rx = lock(&self.state).holds.subscribe();
        let _ = rx.wait_for(|h| h.held >= n).await;
    }

    /// Let the oldest answer still held go out (nothing when none is).
    pub fn release_held(&self) {
        lock(&self.state).holds.send_modify(|h| h.released = h.released.saturating_add(1).min(h.held));
    }

    /// Stop and wait for the server; held answers are let go first, so
    /// that no request is left waiting on a test that has finished.
    pub async fn stop(mut self) {
        lock(&self.state).holds.send_modify(|h| h.released = u64::MAX);
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.task.take() {
            let _ = t.await;
        }
    }
}
