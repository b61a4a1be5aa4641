//! `toolcal serve` end to end: the test plays the robot program
//! by writing `tcRequest` over RWS to an in-process virtual IRC5, drops
//! measurement sets into the inbox as a digitizer would, and runs the
//! service as a real process (so that it can be killed with SIGKILL). Each
//! test asserts what the robot was told (`tcReply`, `tcStatus`,
//! `tcNewTool`), what the controller holds, how many writes it applied,
//! who holds mastership, and what the service's index says.

use crate::cli::toolcal;
use std::io::BufRead as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use toolcal::cell::Scene;
use toolcal::rapid::{Record as _, ToolData};
use toolcal::rws::client::{ClientOptions, Credentials, Format, RwsClient};
use toolcal::service::apply::same_at_controller_precision;
use toolcal::virtual_controller::controller::{Fault, FaultRule, Method};
use toolcal::virtual_controller::{Controller, Handle, ServerConfig, DEFAULT_MODULES};

pub(crate) const TOOL: &str = "tRivetGun";

pub(crate) fn temp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("toolcal-serve-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A virtual IRC5 with RAPID running (the robot program waits in `WaitUntil`).
pub(crate) async fn vc() -> Handle {
    let mut c = Controller::new("IRB4400-toolcal", &DEFAULT_MODULES).unwrap();
    c.running = true;
    Handle::start(c, ServerConfig::default()).await.unwrap()
}

/// The service, killed when dropped.
pub(crate) struct Serve {
    pub(crate) child: std::process::Child,
    pub(crate) url: String,
    pub(crate) log: PathBuf,
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Serve {
    pub(crate) fn stderr(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

/// Start `toolcal serve`; `Err(stderr)` when it exits instead of printing its URL.
pub(crate) fn spawn(
    vc_url: &str,
    inbox: &Path,
    state: &Path,
    extra: &[&str],
    env: &[(&str, &str)],
) -> Result<Serve, String> {
    spawn_serving(vc_url, inbox, state, &["--tool", TOOL], extra, env)
}

/// Start `toolcal serve` with `tools` (`--tool NAME`… or nothing, for the
/// tools of a `--config` in `extra`).
pub(crate) fn spawn_serving(
    vc_url: &str,
    inbox: &Path,
    state: &Path,
    tools: &[&str],
    extra: &[&str],
    env: &[(&str, &str)],
) -> Result<Serve, String> {
    let log = std::env::temp_dir().join(format!("toolcal-serve-{}-{}.log", std::process::id(), rand_tag()));
    let mut cmd = toolcal();
    cmd.args(["serve", "--controller", vc_url])
        .args(tools)
        .arg("--inbox")
        .arg(inbox)
        .arg("--state")
        .arg(state)
        .args(["--poll-ms", "50"])
        // A service killed by a test leaves its claim; the next one takes
        // it over after three still heartbeats.
        .args(["--claim-heartbeat", "0.1"])
        .args(extra)
        .env("RUST_LOG", "toolcal=info")
        .stdout(std::process::Stdio::piped())
        .stderr(std::fs::File::create(&log).unwrap());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    if line.trim().is_empty() {
        let _ = child.wait();
        return Err(std::fs::read_to_string(&log).unwrap_or_default());
    }
    Ok(Serve { child, url: line.trim().to_string(), log })
}

fn rand_tag() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::Relaxed)
}

/// A measurement set of the virtual cell with `scene`, as the digitizer writes it: files, then `ready`.
pub(crate) fn drop_set(inbox: &Path, name: &str, scene: &Scene, seed: u64) {
    let files = toolcal::sim::demo::virtual_cell_files(scene, seed);
    let tmp = inbox.join(format!(".{name}.partial"));
    std::fs::create_dir_all(&tmp).unwrap();
    for (f, b) in &files {
        std::fs::write(tmp.join(f), b).unwrap();
    }
    std::fs::rename(&tmp, inbox.join(name)).unwrap();
    std::fs::write(inbox.join(name).join("ready"), b"").unwrap();
}

/// A tool mounted `dx` mm further along flange x than the thesis' scene.
pub(crate) fn shifted(dx: f64) -> Scene {
    let mut s = Scene::thesis_like();
    s.flange_from_tool.translation.vector.x += dx;
    s
}

pub(crate) fn client(url: &str) -> RwsClient {
    RwsClient::with_options(
        url,
        Credentials::default(),
        ClientOptions::rws1(Format::Xhtml, Duration::from_secs(3)),
    )
    .unwrap()
}

/// The robot raises `tcRequest := n` (as `TcAfterToolChange` does).
pub(crate) async fn raise(c: &RwsClient, n: i64) {
    robot_sets(c, &[("tcStatus", "0"), ("tcRequest", &n.to_string())]).await;
}

/// The robot program sets handshake data, in order. The program writes it
/// from RAPID; the test writes it over RWS, which needs mastership — held
/// for a moment by the service while it answers, so a refusal with "held
/// by another client" is retried. The controller closes a kept-alive
/// connection every 400 requests and the mastership requested on it goes
/// with it (the release then answers "not held"): what was written is
/// settled by reading the last value back, as the service does.
pub(crate) async fn robot_sets(c: &RwsClient, values: &[(&str, &str)]) {
    let module = Some("TcExchange");
    let (last, last_value) = *values.last().expect("something to set");
    for attempt in 0.. {
        let r = c
            .with_mastership("rapid", || async {
                for (symbol, value) in values {
                    c.set_symbol("T_ROB1", module, symbol, value).await?;
                }
                Ok(())
            })
            .await;
        match r {
            Ok(()) => return,
            Err(toolcal::rws::client::RwsError::Controller { code: -1073445862, .. }) if attempt < 100 => {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            Err(toolcal::rws::client::RwsError::Controller { code: -1073445880, .. })
                if c.symbol_value("T_ROB1", module, last).await.ok().as_deref() == Some(last_value) =>
            {
                return
            }
            Err(e) => panic!("setting {values:?}: {e}"),
        }
    }
}

pub(crate) fn sym(h: &Handle, name: &str) -> String {
    h.with_controller(|c| c.symbol(name).map(String::from)).unwrap_or_default()
}

fn num(h: &Handle, name: &str) -> i64 {
    sym(h, name).parse::<f64>().map(|v| v as i64).unwrap_or(-1)
}

/// Wait until the robot's `tcReply` is `n`; panics with the service's log after `secs`.
pub(crate) async fn wait_reply(h: &Handle, n: i64, secs: u64, s: &Serve) {
    let t = Instant::now();
    while num(h, "tcReply") != n {
        assert!(
            t.elapsed() < Duration::from_secs(secs),
            "no tcReply {n} within {secs} s (tcReply {}, tcStatus {}); service log:\n{}",
            num(h, "tcReply"),
            num(h, "tcStatus"),
            s.stderr()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

pub(crate) async fn get_json(url: &str) -> serde_json::Value {
    let body = reqwest::get(url).await.unwrap().bytes().await.unwrap();
    serde_json::from_slice(&body).unwrap_or_else(|e| panic!("{url}: {e}: {}", String::from_utf8_lossy(&body)))
}

pub(crate) async fn wait_for(what: &str, secs: u64, s: &Serve, mut f: impl AsyncFnMut() -> bool) {
    let t = Instant::now();
    while !f().await {
        assert!(
            t.elapsed() < Duration::from_secs(secs),
            "{what} not within {secs} s; service log:\n{}",
            s.stderr()
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

async fn sessions(s: &Serve) -> Vec<serde_json::Value> {
    get_json(&format!("{}/api/sessions", s.url)).await.as_array().cloned().unwrap_or_default()
}

async fn session_of(s: &Serve, request: i64) -> Option<serde_json::Value> {
    sessions(s).await.into_iter().find(|v| v["request"] == request)
}

/// The id of the session of `request`, once it is held for an operator.
async fn held_session(s: &Serve, request: i64) -> i64 {
    let mut held = 0;
    wait_for("a held session", 30, s, async || match session_of(s, request).await {
        Some(v) if v["state"] == "held" => {
            held = v["id"].as_i64().unwrap();
            true
        }
        _ => false,
    })
    .await;
    held
}

/// The controller applies the next write of the tool at once and holds its
/// answer until the test lets it go: a service killed while it is held
/// dies with the write's answer owed, however slow the machine.
fn hold_the_answer_to_the_next_tool_write(h: &Handle) {
    h.with_controller(|c| {
        c.faults.push(FaultRule {
            path_contains: format!("TcToolData/{TOOL}?action=set"),
            method: Some(Method::Post),
            fault: Fault::Hold,
            probability: 1.0,
            remaining: Some(1),
        })
    });
}

/// Wait until the controller holds its `n`-th answer (since it started):
/// that request has been handled and its answer is owed.
async fn answer_held(h: &Handle, n: u64, s: &Serve) {
    if tokio::time::timeout(Duration::from_secs(30), h.held(n)).await.is_err() {
        panic!("no answer held within 30 s; service log:\n{}", s.stderr());
    }
}

/// The session of `request` once it has ended: the journal closes it just
/// after the robot's `tcReply` is confirmed.
async fn ended(s: &Serve, request: i64) -> serde_json::Value {
    let t = Instant::now();
    loop {
        if let Some(v) = session_of(s, request).await.filter(|v| v["state"] == "done") {
            return v;
        }
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "session of request {request} not ended; log:\n{}",
            s.stderr()
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

fn tool_of(h: &Handle) -> ToolData {
    ToolData::parse(&sym(h, TOOL)).unwrap()
}

/// Nobody holds mastership once the service is done: it releases it just
/// after writing `tcReply`, so the robot may see the reply a moment before
/// the release lands.
async fn nobody_holds_mastership(h: &Handle) -> bool {
    let t = Instant::now();
    while !h.with_controller(|c| c.mastership.is_empty()) {
        if t.elapsed() > Duration::from_secs(5) {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    true
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_whole_exchange_cycle_then_a_held_one_rejected_then_a_kill_mid_session() {
    let h = vc().await;
    let (inbox, state) = (temp("cycle-inbox"), temp("cycle-state"));
    let robot = client(&h.base_url);
    let before = tool_of(&h);
    let s = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    assert_eq!(get_json(&format!("{}/api/health", s.url)).await["ok"], true);

    // 1. Request → set already in the inbox → verified write → reply.
    drop_set(&inbox, "set-001", &Scene::thesis_like(), 1);
    raise(&robot, 1).await;
    wait_reply(&h, 1, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1, "{}", s.stderr());
    let new = tool_of(&h);
    assert!(!same_at_controller_precision(&new, &before), "the tool changed");
    assert!(same_at_controller_precision(&ToolData::parse(&sym(&h, "tcNewTool")).unwrap(), &new));
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 1);
    assert!(nobody_holds_mastership(&h).await);
    let v = ended(&s, 1).await;
    assert_eq!(
        (v["state"].as_str(), v["outcome"].as_str(), v["status"].as_i64()),
        (Some("done"), Some("verified"), Some(1))
    );
    assert_eq!(v["set_name"], "set-001");
    let id = v["id"].as_i64().unwrap();
    let one = get_json(&format!("{}/api/sessions/{id}", s.url)).await;
    assert_eq!(one["report"]["format"], "toolcal.report/1");
    assert!(Path::new(one["audit_file"].as_str().unwrap()).is_file());

    // 2. Outside the bounds (8 mm): held, never written on its own; rejected → status 3.
    drop_set(&inbox, "set-002", &shifted(8.0), 2);
    raise(&robot, 2).await;
    let held = held_session(&s, 2).await;
    assert_eq!(num(&h, "tcReply"), 1, "not answered while held");
    assert!(same_at_controller_precision(&tool_of(&h), &new), "not written while held");
    let st = get_json(&format!("{}/api/status", s.url)).await;
    assert_eq!(st["held"], serde_json::json!([held]));
    assert_eq!(st["handshake"]["robot_waiting"], true);
    let http = reqwest::Client::new();
    let r = http
        .post(format!("{}/api/sessions/{held}/reject", s.url))
        .header("content-type", "application/json")
        .body(serde_json::json!({"operator": "B. Okafor", "reason": "gun not seated"}).to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    wait_reply(&h, 2, 10, &s).await;
    assert_eq!(num(&h, "tcStatus"), 3);
    assert!(sym(&h, "tcMessage").contains("rejected"), "{}", sym(&h, "tcMessage"));
    assert!(same_at_controller_precision(&tool_of(&h), &new));
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 1);
    // Who rejected it and why: in the journal, and in a session log of its own.
    let v = ended(&s, 2).await;
    assert_eq!(v["message"], "rejected by B. Okafor: gun not seated (outside the bounds)", "{v}");
    let logs: Vec<PathBuf> = std::fs::read_dir(state.join("sessions"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.to_string_lossy().contains("reject_") && p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    assert_eq!(logs.len(), 1, "{logs:?}");
    let log = toolcal::audit::read_log(&std::fs::read(&logs[0]).unwrap(), true);
    let said: Vec<String> =
        log.json_on("/events").iter().map(|e| format!("{} {}", e["state"], e["detail"])).collect();
    assert!(
        said.iter()
            .any(|e| e.contains("rejected") && e.contains("B. Okafor") && e.contains("gun not seated")),
        "{said:?}"
    );
    // A decision on a session that is no longer held is refused.
    let again = http.post(format!("{}/api/sessions/{held}/approve", s.url)).send().await.unwrap();
    assert_eq!(again.status(), 409);
    assert_eq!(ended(&s, 2).await["outcome"], "rejected");

    // 3. kill -9 while the write is in flight: the controller applies the
    // write at once and holds its answer until the test lets it go; the
    // service is killed while it is owed (an event, not a guess), so there
    // is one right outcome: the restarted service reads the new value back
    // and answers "verified", and nothing is written twice.
    hold_the_answer_to_the_next_tool_write(&h);
    drop_set(&inbox, "set-003", &Scene::thesis_like(), 3);
    let writes_before = h.with_controller(|c| c.writes_of(TOOL));
    raise(&robot, 3).await;
    let mut s = s;
    answer_held(&h, 1, &s).await;
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), writes_before + 1, "the write applied");
    assert_eq!(
        get_json(&format!("{}/api/status", s.url)).await["current"]["stage"],
        "writing",
        "killed while the write's answer is owed"
    );
    s.child.kill().unwrap(); // SIGKILL
    s.child.wait().unwrap();
    // Let the held answer go (to a closed connection, or already dropped
    // with it), so that nothing waits on the test.
    h.release_held();
    assert_eq!(num(&h, "tcReply"), 2, "the killed service did not answer");
    let written = tool_of(&h);
    // The killed service's connections are gone; the controller frees the
    // mastership they held a moment later.
    wait_for("the killed service's mastership freed", 10, &s, async || nobody_holds_mastership(&h).await)
        .await;
    let s2 = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    wait_reply(&h, 3, 30, &s2).await;
    assert_eq!(num(&h, "tcStatus"), 1, "verified by reading back: {}", sym(&h, "tcMessage"));
    assert!(same_at_controller_precision(&tool_of(&h), &written), "recovery wrote nothing over it");
    assert!(same_at_controller_precision(&ToolData::parse(&sym(&h, "tcNewTool")).unwrap(), &written));
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)) - writes_before, 1, "written once, never twice");
    assert!(nobody_holds_mastership(&h).await);
    let v = ended(&s2, 3).await;
    assert_eq!((v["state"].as_str(), v["outcome"].as_str()), (Some("done"), Some("verified")), "{v}");
    // The recovery is in the audit trail too.
    let logs: Vec<_> = std::fs::read_dir(state.join("sessions"))
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().contains("recover_"))
        .collect();
    assert_eq!(logs.len(), 1);
    // The index rebuilt from the session logs says what the live journal
    // says: verified, rejected, recovered-verified, each under its tool,
    // with ISO times.
    let live = sessions(&s2).await;
    drop(s2);
    let out = toolcal()
        .args(["history", "--state", state.to_str().unwrap(), "--rebuild", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let tools = v["tools"].as_array().unwrap();
    assert_eq!(tools.len(), 1, "one tool, no \"\": {v}");
    assert_eq!(tools[0]["tool"], TOOL);
    let rebuilt = tools[0]["sessions"].as_array().unwrap();
    assert_eq!(rebuilt.len(), live.len(), "{rebuilt:?}");
    for l in &live {
        let r = rebuilt.iter().find(|r| r["id"] == l["id"]).unwrap_or_else(|| panic!("{l} not rebuilt"));
        for k in ["outcome", "status", "tool", "request"] {
            assert_eq!(r[k], l[k], "session {}: {k}: rebuilt {r} live {l}", l["id"]);
        }
        let t = r["updated"].as_str().unwrap();
        assert!(t.len() == 20 && t.ends_with('Z') && t.as_bytes()[10] == b'T', "an ISO time: {t}");
    }
    let outcomes: Vec<&str> = live.iter().filter_map(|l| l["outcome"].as_str()).collect();
    assert!(outcomes.contains(&"rejected") && outcomes.contains(&"verified"), "{outcomes:?}");
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn killed_before_the_write_is_refused_and_answered_and_nothing_is_written() {
    let h = vc().await;
    let (inbox, state) = (temp("prewrite-inbox"), temp("prewrite-state"));
    let robot = client(&h.base_url);
    let before = sym(&h, TOOL);
    // The flange pose's answer is held: the session is calibrating when killed.
    h.with_controller(|c| {
        c.faults.push(FaultRule {
            path_contains: "/rw/motionsystem/mechunits/ROB_1/robtarget".into(),
            method: Some(Method::Get),
            fault: Fault::Hold,
            probability: 1.0,
            remaining: Some(1),
        })
    });
    let mut s = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    drop_set(&inbox, "set-a", &Scene::thesis_like(), 5);
    raise(&robot, 1).await;
    answer_held(&h, 1, &s).await;
    assert_eq!(get_json(&format!("{}/api/status", s.url)).await["current"]["stage"], "calibrating");
    s.child.kill().unwrap();
    s.child.wait().unwrap();
    h.release_held();
    let s2 = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    wait_reply(&h, 1, 30, &s2).await;
    assert_eq!(num(&h, "tcStatus"), 2);
    assert!(sym(&h, "tcMessage").contains("restarted"), "{}", sym(&h, "tcMessage"));
    assert_eq!(sym(&h, TOOL), before);
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 0);
    // The set was taken by the interrupted session: not used again.
    let v = ended(&s2, 1).await;
    assert_eq!(v["outcome"], "interrupted");
    drop(s2);
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_newer_request_supersedes_a_waiting_one_and_each_request_is_answered_once() {
    let h = vc().await;
    let (inbox, state) = (temp("busy-inbox"), temp("busy-state"));
    let robot = client(&h.base_url);
    let s = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    // Request 1 waits for a set that never comes; the robot program is
    // restarted and raises 2: 1 is superseded, never answered.
    raise(&robot, 1).await;
    wait_for("session 1 waiting", 20, &s, async || session_of(&s, 1).await.is_some()).await;
    raise(&robot, 2).await;
    drop_set(&inbox, "set-x", &Scene::thesis_like(), 9);
    wait_reply(&h, 2, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1);
    let one = ended(&s, 1).await;
    assert_eq!((one["outcome"].as_str(), one["status"].as_i64()), (Some("superseded"), None));
    // The same files again under another name are a duplicate: request 3
    // passes over them and waits for a real set.
    let files = toolcal::sim::demo::virtual_cell_files(&Scene::thesis_like(), 9);
    let copy = inbox.join("set-x-again");
    std::fs::create_dir_all(&copy).unwrap();
    for (f, b) in &files {
        std::fs::write(copy.join(f), b).unwrap();
    }
    std::fs::write(copy.join("ready"), b"").unwrap();
    raise(&robot, 3).await;
    // The decision is an event: the copy is marked passed over in the inbox.
    let marker = copy.join(".toolcal-consumed");
    wait_for("the copy passed over", 20, &s, async || {
        std::fs::read_to_string(&marker)
            .is_ok_and(|m| m.contains("passed over by request 3: duplicate of set-x"))
    })
    .await;
    assert_eq!(num(&h, "tcReply"), 2, "a duplicate set is not calibrated");
    assert_eq!(session_of(&s, 3).await.unwrap()["state"], "running", "request 3 still waits for a set");
    drop_set(&inbox, "set-y", &Scene::thesis_like(), 10);
    wait_reply(&h, 3, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1);
    assert_eq!(ended(&s, 3).await["set_name"], "set-y");
    // The robot's module is reloaded: tcRequest and tcReply are 0 again, and
    // the next request (1) is served, not ignored as an old one.
    robot_sets(&robot, &[("tcReply", "0"), ("tcRequest", "0")]).await;
    wait_for("the numbering restarted", 20, &s, async || {
        get_json(&format!("{}/api/status", s.url)).await["handshake"]["last_answered"] == 0
    })
    .await;
    drop_set(&inbox, "set-z", &Scene::thesis_like(), 11);
    raise(&robot, 1).await;
    wait_reply(&h, 1, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1);
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 3, "{}", s.stderr());
    drop(s);
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_sets_are_refused_with_the_reason_and_the_tool_is_untouched() {
    let h = vc().await;
    let (inbox, state) = (temp("bad-inbox"), temp("bad-state"));
    let robot = client(&h.base_url);
    let before = sym(&h, TOOL);
    let s = spawn(&h.base_url, &inbox, &state, &["--set-timeout", "1.5"], &[]).unwrap();
    let good = toolcal::sim::demo::virtual_cell_files(&Scene::thesis_like(), 4);
    let write = |name: &str, files: &[(String, Vec<u8>)], ready: bool| {
        let d = inbox.join(name);
        std::fs::create_dir_all(&d).unwrap();
        for (f, b) in files {
            std::fs::write(d.join(f), b).unwrap();
        }
        if ready {
            std::fs::write(d.join("ready"), b"").unwrap();
        }
    };
    let mut n = 0;
    type Files = Vec<(String, Vec<u8>)>;
    let cases: Vec<(&str, Files, bool, &str)> = vec![
        ("no-ready", good.clone(), false, "no measurement set arrived"),
        (
            "garbage",
            good.iter()
                .map(|(f, b)| {
                    if f == "barrel_cylinder.csv" {
                        (f.clone(), b"x,y,z\n1,2\n\0\0garbage".to_vec())
                    } else {
                        (f.clone(), b.clone())
                    }
                })
                .collect(),
            true,
            "barrel_cylinder",
        ),
        (
            "missing",
            good.iter().filter(|(f, _)| f != "flange_circle.csv").cloned().collect(),
            true,
            "flange_circle",
        ),
        (
            "other-tool",
            good.iter()
                .map(|(f, b)| {
                    if f == "measurement.toml" {
                        (f.clone(), String::from_utf8_lossy(b).replace("tRivetGun", "tWeldGun1").into_bytes())
                    } else {
                        (f.clone(), b.clone())
                    }
                })
                .collect(),
            true,
            "tWeldGun1",
        ),
    ];
    for (name, files, ready, want) in cases {
        n += 1;
        write(name, &files, ready);
        raise(&robot, n).await;
        wait_reply(&h, n, 30, &s).await;
        assert_eq!(num(&h, "tcStatus"), 2, "{name}");
        let msg = sym(&h, "tcMessage");
        assert!(msg.contains(want), "{name}: tcMessage {msg}");
        assert!(msg.len() <= 82, "{name}: {msg}");
        assert_eq!(sym(&h, TOOL), before, "{name}");
        let v = ended(&s, n).await;
        assert_eq!(v["status"], 2, "{name}: {v}");
        // Out of the way of the next case (it would still be skipped: its
        // ready time is now before the next request's window? not
        // necessarily), so remove it.
        if name == "no-ready" {
            std::fs::remove_dir_all(inbox.join(name)).unwrap();
        }
    }
    // Sets refused from their listing, each with its own reason (once, a
    // set refused for a link made the next ones "duplicates" of it), and
    // nothing is written where a link points.
    let outside = temp("bad-outside");
    std::fs::create_dir_all(outside.join("real")).unwrap();
    for (f, b) in &good {
        std::fs::write(outside.join("real").join(f), b).unwrap();
    }
    std::fs::write(outside.join("real/ready"), b"").unwrap();
    #[cfg(unix)]
    std::os::unix::fs::symlink(outside.join("real"), inbox.join("via-link")).unwrap();
    let mut nested = good.clone();
    nested.push(("sub".into(), Vec::new()));
    let huge_file = |d: &Path| {
        let f = std::fs::File::create(d.join("scan.ply")).unwrap();
        f.set_len(toolcal::serve::inbox::MAX_FILE_BYTES + 1).unwrap(); // sparse
    };
    for (name, want) in [
        ("via-link", "via-link: a link"),
        ("nested", "nested/sub: not a regular file"),
        ("huge", "huge/scan.ply: 67108865 bytes"),
    ] {
        match name {
            "nested" => {
                write(name, &good, false);
                std::fs::create_dir_all(inbox.join("nested/sub")).unwrap();
                std::fs::write(inbox.join("nested/ready"), b"").unwrap();
            }
            "huge" => {
                write(name, &good, false);
                huge_file(&inbox.join("huge"));
                std::fs::write(inbox.join("huge/ready"), b"").unwrap();
            }
            _ => {}
        }
        n += 1;
        raise(&robot, n).await;
        wait_reply(&h, n, 30, &s).await;
        assert_eq!(num(&h, "tcStatus"), 2, "{name}");
        let msg = sym(&h, "tcMessage");
        assert!(msg.contains(want), "{name}: tcMessage {msg}");
        assert!(!msg.contains("duplicate"), "{name}: {msg}");
        let v = ended(&s, n).await;
        assert_eq!(v["set_name"], name, "{name}: {v}");
        assert_eq!(sym(&h, TOOL), before, "{name}");
    }
    assert!(!outside.join("real").join(".toolcal-consumed").exists(), "a marker written through the link");
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 0);
    assert!(nobody_holds_mastership(&h).await);
    drop(s);
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_controller_restart_while_waiting_misses_no_request() {
    let h = vc().await;
    let (inbox, state) = (temp("restart-inbox"), temp("restart-state"));
    let robot = client(&h.base_url);
    let s = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    wait_for("the subscription", 20, &s, async || {
        get_json(&format!("{}/api/status", s.url)).await["controller"]["link"]["mode"] == "subscription"
    })
    .await;
    // The controller restarts: every session and subscription is gone.
    h.with_controller(|c| {
        c.faults.push(FaultRule {
            path_contains: "/rw/system".into(),
            method: Some(Method::Get),
            fault: Fault::Restart,
            probability: 1.0,
            remaining: Some(1),
        })
    });
    let _ = robot.system().await;
    drop_set(&inbox, "set-r", &Scene::thesis_like(), 12);
    raise(&robot, 1).await;
    wait_reply(&h, 1, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1, "{}", s.stderr());
    drop(s);
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_service_refuses_what_would_make_it_unsafe() {
    let h = vc().await;
    let (inbox, state) = (temp("refuse-inbox"), temp("refuse-state"));
    let s = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    // One service per state directory.
    let e = spawn(&h.base_url, &inbox, &state, &[], &[]).err().expect("a second service is refused");
    assert!(e.contains("another toolcal serve holds this state directory"), "{e}");
    drop(s);
    // Off loopback without a token: refused at start.
    let e =
        spawn(&h.base_url, &inbox, &temp("refuse-state2"), &["--listen", "0.0.0.0:0"], &[]).err().unwrap();
    assert!(e.contains("needs an API token"), "{e}");
    // An unwritable state directory: refused at start.
    let file = temp("refuse-file").join("f");
    std::fs::write(&file, b"x").unwrap();
    let e = spawn(&h.base_url, &inbox, &file.join("state"), &[], &[]).err().unwrap();
    assert!(e.contains("error"), "{e}");
    // With a token: every request needs it; the token never appears in the log.
    let token = "k7Qw9-toolcal-test-token-3301";
    let s = spawn(
        &h.base_url,
        &inbox,
        &temp("refuse-state3"),
        &["--listen", "0.0.0.0:0"],
        // Every crate at debug: whatever logs requests, logs them here.
        &[("TOOLCAL_SERVE_TOKEN", token), ("RUST_LOG", "debug")],
    )
    .unwrap();
    let port = s.url.rsplit(':').next().unwrap();
    let base = format!("http://127.0.0.1:{port}");
    let http = reqwest::Client::new();
    assert_eq!(http.get(format!("{base}/api/status")).send().await.unwrap().status(), 401);
    assert_eq!(
        http.get(format!("{base}/api/status")).bearer_auth("wrong").send().await.unwrap().status(),
        401
    );
    // A browser without the cookie is sent to the sign-in page; the token
    // in a URL is no way in (it would sit in logs and histories).
    let no_redirect = reqwest::Client::builder().redirect(reqwest::redirect::Policy::none()).build().unwrap();
    let r = no_redirect.get(format!("{base}/")).send().await.unwrap();
    assert_eq!((r.status().as_u16(), r.headers()["location"].to_str().unwrap()), (303, "/login"));
    let r = no_redirect.get(format!("{base}/?token={token}")).send().await.unwrap();
    assert_eq!(r.status(), 303, "the token in the URL does not sign in");
    assert_eq!(http.get(format!("{base}/api/status")).bearer_auth(token).send().await.unwrap().status(), 200);
    // Signing in: the form's CSRF token, then an HttpOnly SameSite=Strict cookie.
    let login = no_redirect.get(format!("{base}/login")).send().await.unwrap().text().await.unwrap();
    let csrf = login.split("name=\"csrf\" value=\"").nth(1).unwrap().split('"').next().unwrap().to_string();
    let r = no_redirect
        .post(format!("{base}/login"))
        .form(&[("token", "wrong-token-000000"), ("csrf", csrf.as_str())])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    let r = no_redirect
        .post(format!("{base}/login"))
        .form(&[("token", token), ("csrf", csrf.as_str())])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 303);
    let cookie = r.headers()["set-cookie"].to_str().unwrap().to_string();
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"), "{cookie}");
    let jar = cookie.split(';').next().unwrap().to_string();
    let page = no_redirect.get(format!("{base}/")).header("cookie", &jar).send().await.unwrap();
    assert_eq!(page.status(), 200);
    assert!(!page.text().await.unwrap().contains(token), "the page never carries the token");
    // A request the service logs, with the token in its query and its
    // header: the log says the request (the positive control), never the token.
    let r = http
        .get(format!("{base}/api/health?token={token}"))
        .header("host", "evil.example")
        .bearer_auth(token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 421);
    wait_for("the refusal in the log", 10, &s, async || s.stderr().contains("refused at the boundary")).await;
    let log = s.stderr();
    assert!(log.contains("/api/health"), "the refused request is logged by its path");
    assert!(!log.contains(token), "the token is never logged");
    // The browser boundary, without a browser: a foreign Host (DNS
    // rebinding) on any route, even with the token; a foreign Origin on a
    // state change; an upload that is not JSON.
    let r = http
        .get(format!("{base}/api/health"))
        .bearer_auth(token)
        .header("host", "rebind.evil.example")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 421);
    let r = http
        .post(format!("{base}/api/sessions/1/approve"))
        .bearer_auth(token)
        .header("origin", "http://127.0.0.5:8080")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403);
    let r = http
        .post(format!("{base}/api/measurements"))
        .bearer_auth(token)
        .header("content-type", "text/plain")
        .body(r#"{"name":"x","files":{"a.csv":"1"}}"#)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 415);
    assert!(!inbox.join("x").exists(), "nothing planted");
    // Hostile API input: clear refusals, no crash.
    let post = |path: &str, body: &'static str| {
        http.post(format!("{base}{path}"))
            .bearer_auth(token)
            .header("content-type", "application/json")
            .body(body)
            .send()
    };
    assert_eq!(post("/api/measurements", "{not json").await.unwrap().status(), 400);
    assert_eq!(
        post("/api/measurements", r#"{"name":"../x","files":{"a.csv":"1"}}"#).await.unwrap().status(),
        400
    );
    assert_eq!(post("/api/sessions/abc/approve", "").await.unwrap().status(), 400);
    assert_eq!(post("/api/sessions/999/approve", "").await.unwrap().status(), 404);
    assert_eq!(get_status(&http, &format!("{base}/api/sessions/1"), token).await, 404);
    assert_eq!(get_status(&http, &format!("{base}/api/health"), token).await, 200);
    drop(s);
    h.stop().await;
}

async fn get_status(http: &reqwest::Client, url: &str, token: &str) -> u16 {
    http.get(url).bearer_auth(token).send().await.unwrap().status().as_u16()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_uploaded_set_is_taken_and_the_history_shows_a_jump() {
    let h = vc().await;
    let (inbox, state) = (temp("upload-inbox"), temp("upload-state"));
    let robot = client(&h.base_url);
    let s = spawn(&h.base_url, &inbox, &state, &["--bounds-mm", "20"], &[]).unwrap();
    let http = reqwest::Client::new();
    for (n, (scene, seed)) in
        [(Scene::thesis_like(), 21), (Scene::thesis_like(), 22), (shifted(3.0), 23)].into_iter().enumerate()
    {
        let files: serde_json::Map<String, serde_json::Value> =
            toolcal::sim::demo::virtual_cell_files(&scene, seed)
                .into_iter()
                .map(|(f, b)| (f, serde_json::Value::String(String::from_utf8(b).unwrap())))
                .collect();
        let r = http
            .post(format!("{}/api/measurements", s.url))
            .header("content-type", "application/json")
            .body(serde_json::json!({"name": format!("up-{n}"), "files": files}).to_string())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 201);
        raise(&robot, n as i64 + 1).await;
        wait_reply(&h, n as i64 + 1, 30, &s).await;
        assert_eq!(num(&h, "tcStatus"), 1, "{}", s.stderr());
        ended(&s, n as i64 + 1).await;
    }
    let hist = get_json(&format!("{}/api/history", s.url)).await;
    let jumps: Vec<bool> = hist.as_array().unwrap().iter().map(|p| p["jump"].as_bool().unwrap()).collect();
    // The first corrects the CAD nominal (no step: nothing calibrated
    // before it); the second repeats it; the third is the 3 mm shift.
    assert_eq!(jumps, [false, false, true], "{hist}");
    drop(s);
    // `toolcal history` reads the same index, and rebuilds it from the logs.
    let out = toolcal().args(["history", "--json", "--state"]).arg(&state).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let hj: Vec<bool> =
        v["tools"][0]["history"].as_array().unwrap().iter().map(|p| p["jump"].as_bool().unwrap()).collect();
    assert_eq!(hj, jumps);
    let out = toolcal().args(["history", "--rebuild", "--json", "--state"]).arg(&state).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["rebuilt"]["sessions"], 3);
    let hj: Vec<bool> =
        v["tools"][0]["history"].as_array().unwrap().iter().map(|p| p["jump"].as_bool().unwrap()).collect();
    assert_eq!(hj, jumps);
    let text = toolcal().args(["history", "--state"]).arg(&state).output().unwrap();
    assert!(String::from_utf8_lossy(&text.stdout).contains("JUMP"));
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn write_faults_end_answered_with_the_controller_holding_one_known_value() {
    let h = vc().await;
    let (inbox, state) = (temp("wfault-inbox"), temp("wfault-state"));
    let robot = client(&h.base_url);
    let s =
        spawn(&h.base_url, &inbox, &state, &["--locked-signal", "Local/IO_TC/diToolLocked"], &[]).unwrap();
    let before = sym(&h, TOOL);
    // The tool changer says the tool is not locked: refused, nothing measured or written.
    h.with_controller(|c| c.set_input("Local/IO_TC/diToolLocked", 0)).unwrap();
    wait_for("the signal", 10, &s, async || {
        get_json(&format!("{}/api/status", s.url)).await["tool_locked"] == "0"
    })
    .await;
    drop_set(&inbox, "set-1", &Scene::thesis_like(), 41);
    raise(&robot, 1).await;
    wait_reply(&h, 1, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 2);
    assert!(sym(&h, "tcMessage").contains("not locked"), "{}", sym(&h, "tcMessage"));
    h.with_controller(|c| c.set_input("Local/IO_TC/diToolLocked", 1)).unwrap();
    wait_for("the signal", 10, &s, async || {
        get_json(&format!("{}/api/status", s.url)).await["tool_locked"] == "1"
    })
    .await;
    // The FlexPendant takes mastership as the tool is written: refused, old value kept.
    h.with_controller(|c| {
        c.faults.push(FaultRule {
            path_contains: format!("TcToolData/{TOOL}?action=set"),
            method: Some(Method::Post),
            fault: Fault::MastershipTaken,
            probability: 1.0,
            remaining: Some(1),
        })
    });
    drop_set(&inbox, "set-2", &Scene::thesis_like(), 42);
    raise(&robot, 2).await;
    // While the pendant holds mastership nobody can write the answer
    // either: the service retries until the operator releases it.
    wait_for("the answer pending", 30, &s, async || {
        get_json(&format!("{}/api/status", s.url)).await["current"]["stage"] == "answering"
    })
    .await;
    assert_eq!(num(&h, "tcReply"), 1);
    h.with_controller(|c| c.mastership.clear());
    wait_reply(&h, 2, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 2, "{}", s.stderr());
    let msg = sym(&h, "tcMessage");
    assert!(msg.contains("mastership") || msg.contains("not written"), "{msg}");
    assert_eq!(sym(&h, TOOL), before);
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 0);
    // The connection drops after the write was applied: settled by reading, not resending.
    h.with_controller(|c| {
        c.faults.push(FaultRule {
            path_contains: format!("TcToolData/{TOOL}?action=set"),
            method: Some(Method::Post),
            fault: Fault::DropAfter,
            probability: 1.0,
            remaining: Some(1),
        })
    });
    drop_set(&inbox, "set-3", &Scene::thesis_like(), 43);
    raise(&robot, 3).await;
    wait_reply(&h, 3, 30, &s).await;
    let status = num(&h, "tcStatus");
    let holds = tool_of(&h);
    let writes = h.with_controller(|c| c.writes_of(TOOL));
    match status {
        // Verified after the lost answer: written exactly once.
        1 => {
            assert_eq!(writes, 1);
            assert!(same_at_controller_precision(&ToolData::parse(&sym(&h, "tcNewTool")).unwrap(), &holds));
        }
        // Rolled back: the old value again, verified.
        2 => assert_eq!(holds, ToolData::parse(&before).unwrap()),
        other => panic!("tcStatus {other}: {}", s.stderr()),
    }
    assert!(nobody_holds_mastership(&h).await);
    let v = ended(&s, 3).await;
    assert!(["verified", "rolled_back"].contains(&v["outcome"].as_str().unwrap()), "{v}");
    drop(s);
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sigterm_answers_the_waiting_robot_and_logs_out() {
    let h = vc().await;
    let (inbox, state) = (temp("term-inbox"), temp("term-state"));
    let robot = client(&h.base_url);
    raise(&robot, 0).await; // the robot's session exists before the service's
    let baseline = h.sessions();
    let mut s = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    raise(&robot, 1).await;
    wait_for("session 1 waiting", 20, &s, async || session_of(&s, 1).await.is_some()).await;
    let pid = s.child.id().to_string();
    assert!(std::process::Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let code = s.child.wait().unwrap();
    assert!(code.success(), "{code:?}: {}", s.stderr());
    assert_eq!(num(&h, "tcReply"), 1, "answered before stopping");
    assert_eq!(num(&h, "tcStatus"), 2);
    assert!(sym(&h, "tcMessage").contains("stopped"), "{}", sym(&h, "tcMessage"));
    assert_eq!(h.sessions(), baseline, "every RWS session of the service logged out");
    assert!(nobody_holds_mastership(&h).await);
    h.stop().await;
}

#[test]
fn config_check_names_defaults_and_problems() {
    let out = toolcal()
        .args(["config", "check", "--offline"])
        .arg(crate::cli::fixture("cell/cell.toml"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    // The example's inbox and state do not exist here: named as problems, exit 4.
    assert_eq!(out.status.code(), Some(4), "{text}");
    assert!(text.contains("valid") && text.contains("controller.trust_cert"), "{text}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("inbox.dir"));
    let dir = temp("config-check");
    let bad = dir.join("cell.toml");
    std::fs::write(&bad, "[policy]\nout_of_bounds = \"sometimes\"\n").unwrap();
    let out = toolcal().args(["config", "check", "--offline"]).arg(&bad).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("policy.out_of_bounds = \"sometimes\""));
    let ok = dir.join("ok.toml");
    std::fs::write(
        &ok,
        format!(
            "[inbox]\ndir = {:?}\n[state]\ndir = {:?}\n",
            dir.display().to_string(),
            dir.display().to_string()
        ),
    )
    .unwrap();
    let out = toolcal().args(["config", "check", "--offline"]).arg(&ok).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("tool.name"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn config_check_tests_the_connection() {
    let h = vc().await;
    let dir = temp("config-conn");
    let f = dir.join("cell.toml");
    std::fs::write(&f, format!("[controller]\nurl = {:?}\n[tool]\nname = \"tRivetGun\"\n", h.base_url))
        .unwrap();
    let out =
        tokio::task::spawn_blocking(move || toolcal().args(["config", "check"]).arg(&f).output().unwrap())
            .await
            .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        text.contains("handshake T_ROB1/TcExchange: tcRequest 0") && text.contains("tool tRivetGun = [TRUE"),
        "{text}"
    );
    h.stop().await;
}

/// An operator approves a held result and the service is killed while its
/// write is in flight (the session is still journaled as held: the
/// write-back of an approval runs in it). The restarted service resumes the
/// write-back from the journaled stage instead of waiting for a second
/// approval: the new value is verified, written once, and the robot
/// answered 1; nothing expires over a value the controller holds.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_approved_write_killed_in_flight_is_resumed_not_held_again() {
    let h = vc().await;
    let (inbox, state) = (temp("approved-kill-inbox"), temp("approved-kill-state"));
    let robot = client(&h.base_url);
    let before = tool_of(&h);
    let s = spawn(&h.base_url, &inbox, &state, &["--approval-timeout", "20"], &[]).unwrap();
    drop_set(&inbox, "far-1", &shifted(8.0), 61);
    raise(&robot, 1).await;
    let held = held_session(&s, 1).await;
    // The write is applied at once and its answer held until let go.
    hold_the_answer_to_the_next_tool_write(&h);
    let writes_before = h.with_controller(|c| c.writes_of(TOOL));
    let r = reqwest::Client::new()
        .post(format!("{}/api/sessions/{held}/approve", s.url))
        .header("content-type", "application/json")
        .body(serde_json::json!({"operator": "A. Lindqvist"}).to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let mut s = s;
    answer_held(&h, 1, &s).await;
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), writes_before + 1, "the approved write applied");
    let v = session_of(&s, 1).await.unwrap();
    assert_eq!((v["state"].as_str(), v["stage"].as_str()), (Some("held"), Some("writing")), "{v}");
    s.child.kill().unwrap(); // SIGKILL
    s.child.wait().unwrap();
    // Let the held answer go (to a closed connection, or already dropped
    // with it), so that nothing waits on the test.
    h.release_held();
    assert_eq!(num(&h, "tcReply"), 0, "the killed service did not answer");
    let written = tool_of(&h);
    assert!(!same_at_controller_precision(&written, &before), "the approved value was applied");
    wait_for("the killed service's mastership freed", 10, &s, async || nobody_holds_mastership(&h).await)
        .await;
    let s2 = spawn(&h.base_url, &inbox, &state, &["--approval-timeout", "20"], &[]).unwrap();
    wait_reply(&h, 1, 30, &s2).await;
    assert_eq!(num(&h, "tcStatus"), 1, "verified by the resumed write-back: {}", sym(&h, "tcMessage"));
    assert!(same_at_controller_precision(&tool_of(&h), &written), "nothing written over it");
    assert!(same_at_controller_precision(&ToolData::parse(&sym(&h, "tcNewTool")).unwrap(), &written));
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)) - writes_before, 1, "written once, never twice");
    assert!(nobody_holds_mastership(&h).await);
    let v = ended(&s2, 1).await;
    assert_eq!((v["state"].as_str(), v["outcome"].as_str()), (Some("done"), Some("verified")), "{v}");
    let st = get_json(&format!("{}/api/status", s2.url)).await;
    assert_eq!(st["held"], serde_json::json!([]), "not held again: {st}");
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_held_result_expires_is_superseded_or_survives_a_kill() {
    let h = vc().await;
    let (inbox, state) = (temp("held-inbox"), temp("held-state"));
    let robot = client(&h.base_url);
    let before = sym(&h, TOOL);
    let held_of = async |s: &Serve, n: i64| session_of(s, n).await.is_some_and(|v| v["state"] == "held");
    // Nobody answers within the approval timeout: refused, tcStatus 3.
    let s = spawn(&h.base_url, &inbox, &state, &["--approval-timeout", "1.5"], &[]).unwrap();
    drop_set(&inbox, "far-1", &shifted(8.0), 51);
    raise(&robot, 1).await;
    wait_reply(&h, 1, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 3);
    assert!(sym(&h, "tcMessage").contains("nobody answered"), "{}", sym(&h, "tcMessage"));
    assert_eq!(ended(&s, 1).await["outcome"], "expired");
    drop(s);
    // A newer request while one is held: the held one is superseded, never written or answered.
    let s = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    drop_set(&inbox, "far-2", &shifted(8.0), 52);
    raise(&robot, 2).await;
    wait_for("held 2", 30, &s, async || held_of(&s, 2).await).await;
    drop_set(&inbox, "near-3", &Scene::thesis_like(), 53);
    raise(&robot, 3).await;
    wait_reply(&h, 3, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1);
    let two = ended(&s, 2).await;
    assert_eq!((two["outcome"].as_str(), two["status"].as_i64()), (Some("superseded"), None), "{two}");
    let verified = sym(&h, TOOL);
    assert_ne!(verified, before);
    // Killed while held: still held after the restart, and an approval then writes it.
    drop_set(&inbox, "far-4", &shifted(8.0), 54);
    raise(&robot, 4).await;
    wait_for("held 4", 30, &s, async || held_of(&s, 4).await).await;
    let mut s = s;
    s.child.kill().unwrap();
    s.child.wait().unwrap();
    wait_for("the killed service's mastership freed", 10, &s, async || nobody_holds_mastership(&h).await)
        .await;
    let s2 = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    assert!(held_of(&s2, 4).await, "held across the restart");
    assert_eq!(sym(&h, TOOL), verified, "not written while held");
    let id = session_of(&s2, 4).await.unwrap()["id"].as_i64().unwrap();
    let page = reqwest::get(format!("{}/", s2.url)).await.unwrap().text().await.unwrap();
    let held_csrf =
        page.split("name=\"csrf\" value=\"").nth(1).unwrap().split('"').next().unwrap().to_string();
    let r =
        reqwest::Client::new().post(format!("{}/api/sessions/{id}/approve", s2.url)).send().await.unwrap();
    assert_eq!(r.status(), 202);
    wait_reply(&h, 4, 30, &s2).await;
    assert_eq!(num(&h, "tcStatus"), 1, "{}", s2.stderr());
    let now = tool_of(&h);
    assert!(same_at_controller_precision(&ToolData::parse(&sym(&h, "tcNewTool")).unwrap(), &now));
    assert!(
        (now.tframe.trans.0[0] - ToolData::parse(&verified).unwrap().tframe.trans.0[0] - 8.0).abs() < 0.5
    );
    assert!(nobody_holds_mastership(&h).await);
    // A late approval from the page's form, opened while it was held (the
    // session has ended since): a page that says so, not JSON; nothing written.
    let writes = h.with_controller(|c| c.writes_of(TOOL));
    let r = reqwest::Client::new()
        .post(format!("{}/api/sessions/{id}/approve", s2.url))
        .form(&[("csrf", held_csrf.as_str()), ("operator", "late")])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 409);
    assert!(r.headers()[reqwest::header::CONTENT_TYPE].to_str().unwrap().starts_with("text/html"));
    let body = r.text().await.unwrap();
    assert!(body.contains("is not held") && body.contains("Nothing was done"), "{body}");
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), writes);
    drop(s2);
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_exchange_on_rws_2_0_over_https() {
    let mut c = Controller::new("OmniCore-toolcal", &DEFAULT_MODULES).unwrap();
    c.running = true;
    let config = ServerConfig { rws2: true, tls: true, ..ServerConfig::default() };
    let h = Handle::start(c, config).await.unwrap();
    let (inbox, state) = (temp("rws2-inbox"), temp("rws2-state"));
    let pem = state.with_extension("pem");
    std::fs::write(&pem, h.certificate_pem.clone().unwrap()).unwrap();
    let pem_s = pem.display().to_string();
    let s = spawn(&h.base_url, &inbox, &state, &["--rws2", "--trust-cert", &pem_s], &[]).unwrap();
    let robot = RwsClient::with_options(
        &h.base_url,
        Credentials::default(),
        ClientOptions {
            format: Format::Xhtml,
            timeout: Duration::from_secs(3),
            dialect: toolcal::rws::wire::Dialect::Rws2,
            trusted_certificate_pem: h.certificate_pem.clone().map(String::into_bytes),
        },
    )
    .unwrap();
    let before = tool_of(&h);
    drop_set(&inbox, "set-1", &Scene::thesis_like(), 61);
    raise(&robot, 1).await;
    wait_reply(&h, 1, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1, "{}", s.stderr());
    assert!(!same_at_controller_precision(&tool_of(&h), &before));
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 1);
    drop(s);
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_unwritable_session_log_refuses_before_anything_is_written() {
    let h = vc().await;
    let (inbox, state) = (temp("nolog-inbox"), temp("nolog-state"));
    let robot = client(&h.base_url);
    let before = sym(&h, TOOL);
    let s = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    // The session-log directory becomes unusable (a full or broken disk looks
    // the same to the service: the log cannot be created).
    std::fs::remove_dir_all(state.join("sessions")).unwrap();
    std::fs::write(state.join("sessions"), b"not a directory").unwrap();
    drop_set(&inbox, "set-1", &Scene::thesis_like(), 71);
    raise(&robot, 1).await;
    wait_reply(&h, 1, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 2);
    assert!(sym(&h, "tcMessage").contains("nothing was written"), "{}", sym(&h, "tcMessage"));
    assert_eq!(sym(&h, TOOL), before);
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 0);
    assert!(ended(&s, 1).await["message"].as_str().unwrap().contains("sessions"));
    drop(s);
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn credentials_come_from_a_file_or_the_environment_and_are_never_shown() {
    let mut c = Controller::new("IRB4400-toolcal", &DEFAULT_MODULES).unwrap();
    c.running = true;
    let secret = "Xq7-cell-password-4411";
    let h =
        Handle::start(c, ServerConfig { password: secret.into(), ..ServerConfig::default() }).await.unwrap();
    let (inbox, state) = (temp("cred-inbox"), temp("cred-state"));
    // A wrong password: the service does not start, says why (the user, the
    // 401), and the password is in no output.
    let wrong = "Zz9-wrong-password-0007";
    let err = spawn(&h.base_url, &inbox, &state, &[], &[("TOOLCAL_RWS_PASSWORD", wrong)])
        .err()
        .expect("refused at start");
    assert!(err.contains("refused the credentials") && err.contains("401"), "{err}");
    assert!(!err.contains("ready"), "{err}");
    assert!(!err.contains(wrong) && !err.contains(secret));
    assert_eq!(h.sessions(), 0, "the refused probe left no session");
    // The right one from a credentials file named in cell.toml.
    let dir = temp("cred-cfg");
    std::fs::write(
        dir.join("rws.credentials"),
        format!("user = \"Default User\"\npassword = \"{secret}\"\n"),
    )
    .unwrap();
    std::fs::write(dir.join("cell.toml"), "[controller]\ncredentials_file = \"rws.credentials\"\n").unwrap();
    let cfg = dir.join("cell.toml").display().to_string();
    let state2 = temp("cred-state2");
    let s = spawn(&h.base_url, &inbox, &state2, &["--config", &cfg], &[]).unwrap();
    wait_for("the subscription", 20, &s, async || {
        get_json(&format!("{}/api/status", s.url)).await["controller"]["link"]["mode"] == "subscription"
    })
    .await;
    // A whole exchange with it: calibrated, written, answered.
    let robot = RwsClient::with_options(
        &h.base_url,
        Credentials { user: "Default User".into(), password: secret.into() },
        ClientOptions::rws1(Format::Xhtml, Duration::from_secs(3)),
    )
    .unwrap();
    drop_set(&inbox, "cred-set", &Scene::thesis_like(), 21);
    raise(&robot, 1).await;
    wait_reply(&h, 1, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1, "{}", sym(&h, "tcMessage"));
    let page = reqwest::get(format!("{}/", s.url)).await.unwrap().text().await.unwrap();
    let status = reqwest::get(format!("{}/api/status", s.url)).await.unwrap().text().await.unwrap();
    let sessions_json = reqwest::get(format!("{}/api/sessions", s.url)).await.unwrap().text().await.unwrap();
    drop(s);
    // The password, and the Basic header that would carry it, are in no
    // file the service wrote (SQLite journal, MCAP logs, HTML reports,
    // backup modules), no page and no output.
    use base64::Engine as _;
    let basic = base64::engine::general_purpose::STANDARD.encode(format!("Default User:{secret}"));
    let mut files = Vec::new();
    let mut dirs = vec![state2.clone()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                dirs.push(p);
            } else {
                files.push(p);
            }
        }
    }
    let kinds: std::collections::BTreeSet<String> =
        files.iter().filter_map(|p| p.extension().map(|x| x.to_string_lossy().into_owned())).collect();
    for want in ["mcap", "html", "mod"] {
        assert!(kinds.contains(want), "a {want} file was written: {kinds:?}");
    }
    assert!(
        files.iter().any(|p| p.to_string_lossy().contains("sqlite") || p.to_string_lossy().ends_with(".db")),
        "{files:?}"
    );
    for f in &files {
        let bytes = std::fs::read(f).unwrap();
        for needle in [secret.as_bytes(), basic.as_bytes()] {
            assert!(!bytes.windows(needle.len()).any(|w| w == needle), "{} holds the password", f.display());
        }
    }
    for (what, text) in [("page", &page), ("status", &status), ("sessions", &sessions_json)] {
        assert!(!text.contains(secret) && !text.contains(&basic), "{what}");
        assert!(!text.contains("Default User"), "{what} shows the RWS user");
    }
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_fresh_state_dir_never_re_serves_an_answered_request_nor_takes_a_consumed_set() {
    let h = vc().await;
    let inbox = temp("fresh-inbox");
    let robot = client(&h.base_url);
    let s = spawn(&h.base_url, &inbox, &temp("fresh-state-1"), &[], &[]).unwrap();
    drop_set(&inbox, "set-1", &Scene::thesis_like(), 81);
    raise(&robot, 1).await;
    wait_reply(&h, 1, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1, "{}", s.stderr());
    ended(&s, 1).await;
    drop(s);
    let (tool, prev, writes) =
        (sym(&h, TOOL), sym(&h, "tRivetGunPrev"), h.with_controller(|c| c.writes_of(TOOL)));
    assert_eq!(writes, 1);
    assert!(inbox.join("set-1").join(".toolcal-consumed").is_file(), "the set is marked in the inbox");
    // A new service on an empty state directory: the controller shows
    // request 1 answered (tcReply = 1), so it is not served again.
    let s = spawn(&h.base_url, &inbox, &temp("fresh-state-2"), &[], &[]).unwrap();
    wait_for("the new service to see request 1 answered", 20, &s, async || {
        s.stderr().contains("answered already")
    })
    .await;
    assert_eq!(
        (sym(&h, TOOL), sym(&h, "tRivetGunPrev")),
        (tool.clone(), prev.clone()),
        "neither the tool nor its backup rewritten"
    );
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 1);
    assert_eq!((num(&h, "tcReply"), num(&h, "tcStatus")), (1, 1));
    // The next request takes the new set, never the consumed one (still in
    // the request's window).
    drop_set(&inbox, "set-2", &Scene::thesis_like(), 82);
    raise(&robot, 2).await;
    wait_reply(&h, 2, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1, "{}", s.stderr());
    assert_eq!(ended(&s, 2).await["set_name"], "set-2");
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 2);
    drop(s);
    h.stop().await;
}

/// One service per controller: a second `serve` process on the
/// same controller, with its own state directory, refuses to start while
/// the first one's claim (`tcOwner`) beats; the robot's request is served
/// once, by the first. A service stopped with SIGTERM releases the claim,
/// and a killed one's goes stale and is taken over.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_second_service_on_one_controller_refuses_to_start_and_a_stale_claim_is_taken_over() {
    let h = vc().await;
    let inbox = temp("claim-inbox");
    let robot = client(&h.base_url);
    let first = spawn(&h.base_url, &inbox, &temp("claim-state-1"), &[], &[]).unwrap();
    let owner = sym(&h, "tcOwner");
    assert!(
        owner.starts_with("\"toolcal-"),
        "the first service claims the controller: {owner}\n{}",
        first.stderr()
    );
    // The second is refused by name, and changes nothing.
    let second = spawn(&h.base_url, &inbox, &temp("claim-state-2"), &[], &[]);
    let log = second.err().expect("the second service must not start");
    assert!(log.contains("served by another toolcal service"), "{log}");
    assert_eq!(
        sym(&h, "tcOwner").split(':').next(),
        owner.split(':').next(),
        "the claim is still the first's"
    );
    // The first serves the robot, once.
    drop_set(&inbox, "set-1", &Scene::thesis_like(), 91);
    raise(&robot, 1).await;
    wait_reply(&h, 1, 30, &first).await;
    assert_eq!((num(&h, "tcReply"), num(&h, "tcStatus")), (1, 1), "{}", first.stderr());
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 1);
    // SIGTERM: the claim is released.
    let mut first = first;
    let pid = first.child.id().to_string();
    assert!(std::process::Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    assert!(first.child.wait().unwrap().success(), "{}", first.stderr());
    assert_eq!(sym(&h, "tcOwner"), "\"\"", "released at stop");
    // A new service starts at once; killed, its claim stands still and the
    // next service takes it over after three still heartbeats.
    let third = spawn(&h.base_url, &inbox, &temp("claim-state-3"), &[], &[]).unwrap();
    let third_id = sym(&h, "tcOwner").split(':').next().unwrap().to_string();
    drop(third); // SIGKILL
    let fourth = spawn(&h.base_url, &inbox, &temp("claim-state-4"), &[], &[]).unwrap();
    assert!(fourth.stderr().contains("taking over a stale claim"), "{}", fourth.stderr());
    let now = sym(&h, "tcOwner");
    assert!(!now.starts_with(&third_id), "the fourth holds it now: {now}");
    assert!(nobody_holds_mastership(&h).await);
    drop(fourth);
    h.stop().await;
}

/// One raw HTTP/1.1 exchange on its own connection: `head` (and `body`)
/// sent, then everything the service answers until it closes or `secs`
/// pass. The status line's code, or `None` when it closed with no answer.
async fn raw(addr: &str, head: &str, body: &[u8], secs: u64) -> (Option<u16>, String) {
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
    let mut c = tokio::net::TcpStream::connect(addr).await.unwrap();
    c.write_all(head.as_bytes()).await.unwrap();
    c.write_all(body).await.unwrap();
    let mut got = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(secs), c.read_to_end(&mut got)).await;
    assert!(read.is_ok(), "the service neither answered nor closed within {secs} s: {head:?}");
    let text = String::from_utf8_lossy(&got).into_owned();
    let code = text.strip_prefix("HTTP/1.1 ").and_then(|t| t.get(..3)).and_then(|c| c.parse().ok());
    (code, text)
}

fn post_head(addr: &str, length: usize) -> String {
    format!(
        "POST /api/measurements HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\n\
         Content-Length: {length}\r\nConnection: close\r\n\r\n"
    )
}

/// Resources a careless or hostile client could exhaust: the headers and
/// the body each have a deadline, a body over the limit is refused before
/// it is read, at most two bodies are held at once, a full inbox is
/// "insufficient storage" with nothing written, and a descriptor limit
/// makes the API wait, said once, and answer again.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn uploads_and_slow_clients_are_bounded_and_the_api_keeps_answering() {
    let h = vc().await;
    let (inbox, state, etc) = (temp("res-inbox"), temp("res-state"), temp("res-etc"));
    let cell = etc.join("cell.toml");
    std::fs::write(
        &cell,
        "[http]\nheader_timeout_s = 0.5\nbody_timeout_s = 1.0\nmax_upload_mib = 4\nmax_uploads = 2\n\
         [inbox]\nmax_pending_mib = 8\n",
    )
    .unwrap();
    let s = spawn(&h.base_url, &inbox, &state, &["--config", cell.to_str().unwrap()], &[]).unwrap();
    let addr = s.url.trim_start_matches("http://").to_string();
    let inbox_sets = || {
        std::fs::read_dir(&inbox)
            .unwrap()
            .filter_map(Result::ok)
            .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
            .count()
    };

    // Headers a byte at a time: cut off at the deadline, with no answer or a 408.
    let (code, _) = raw(&addr, "GET /api/health HTTP/1.1\r\nHo", b"", 5).await;
    assert!(matches!(code, None | Some(408)), "{code:?}");
    // A declared body over the limit: 413 before a byte of it is read.
    let (code, text) = raw(&addr, &post_head(&addr, 5 << 20), b"", 5).await;
    assert_eq!(code, Some(413), "{text}");
    assert!(text.contains("at most 4194304 bytes (http.max_upload_mib)"), "{text}");
    // A body that stops arriving: 408 at the body deadline.
    let (code, text) = raw(&addr, &post_head(&addr, 1000), b"{\"name\":", 5).await;
    assert_eq!(code, Some(408), "{text}");
    // So is a form's (a decision's, the sign-in's), and one over 64 KiB is 413.
    for path in ["/api/sessions/1/reject", "/login"] {
        let head = format!(
            "POST {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/x-www-form-urlencoded\r\n\
             Content-Length: 1000\r\nConnection: close\r\n\r\n"
        );
        let (code, text) = raw(&addr, &head, b"csrf=", 5).await;
        assert_eq!(code, Some(408), "{path}: {text}");
        // Declared over the limit: refused before the body is sent.
        let big = head.replace("Content-Length: 1000", "Content-Length: 70000");
        let (code, text) = raw(&addr, &big, b"", 5).await;
        assert_eq!(code, Some(413), "{path}: {text}");
    }

    // Two bodies that stop arriving hold both upload slots; a third upload
    // is 503 with Retry-After, until their deadline frees them.
    let stalled: Vec<_> = (0..2)
        .map(|_| {
            let (addr, head) = (addr.clone(), post_head(&addr, 1000));
            tokio::spawn(async move { raw(&addr, &head, b"{\"files\":", 5).await })
        })
        .collect();
    let status = format!("{}/api/status", s.url);
    wait_for("both upload slots taken", 5, &s, async || get_json(&status).await["uploads_receiving"] == 2)
        .await;
    let probe = "{\"files\": {}}";
    let (code, text) = raw(&addr, &post_head(&addr, probe.len()), probe.as_bytes(), 5).await;
    assert_eq!(code, Some(503), "{text}");
    assert!(text.to_ascii_lowercase().contains("retry-after: 1"), "{text}");
    for t in stalled {
        assert_eq!(t.await.unwrap().0, Some(408));
    }
    assert_eq!(get_json(&status).await["uploads_receiving"], 0);
    let (code, text) = raw(&addr, &post_head(&addr, probe.len()), probe.as_bytes(), 5).await;
    assert_eq!(code, Some(400), "slots freed, the empty set refused for itself: {text}");
    assert_eq!(inbox_sets(), 0);

    // A full inbox: 507 naming it, nothing written; room again: 201.
    std::fs::create_dir_all(inbox.join("pending")).unwrap();
    let f = std::fs::File::create(inbox.join("pending/scan.ply")).unwrap();
    f.set_len(8 << 20).unwrap(); // sparse: inbox.max_pending_mib
    let set = serde_json::json!({"name": "s1", "files": {"flange_circle.csv": "1,2,3\n"}}).to_string();
    let (code, text) = raw(&addr, &post_head(&addr, set.len()), set.as_bytes(), 5).await;
    assert_eq!(code, Some(507), "{text}");
    assert!(text.contains("sets not yet taken") && text.contains("inbox.max_pending_mib"), "{text}");
    assert!(!inbox.join("s1").exists());
    std::fs::remove_dir_all(inbox.join("pending")).unwrap();
    let (code, text) = raw(&addr, &post_head(&addr, set.len()), set.as_bytes(), 5).await;
    assert_eq!(code, Some(201), "{text}");

    // A descriptor limit below the connection limit: accepting fails with
    // EMFILE; the service says so once, and answers when clients leave.
    let pid = s.child.id().to_string();
    // prlimit(1) is util-linux's, on every Debian.
    let limited = std::process::Command::new("prlimit").args(["--pid", &pid, "--nofile=40:40"]).status();
    assert!(limited.is_ok_and(|st| st.success()), "prlimit --pid {pid} --nofile=40:40 failed");
    {
        let mut idle = Vec::new();
        for _ in 0..60 {
            idle.push(tokio::net::TcpStream::connect(&addr).await.unwrap());
        }
        wait_for("an accept error", 10, &s, async || s.stderr().contains("accepting a connection")).await;
        drop(idle);
        let (code, text) = raw(
            &addr,
            &format!("GET /api/health HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"),
            b"",
            10,
        )
        .await;
        assert_eq!(code, Some(200), "{text}");
        let said = s.stderr().matches("accepting a connection").count();
        assert!(said <= 3, "the accept error said {said} times:\n{}", s.stderr());
    }
    drop(s);
    h.stop().await;
}

/// A set of the virtual cell whose `measurement.toml` names `tool`.
fn drop_set_for(inbox: &Path, name: &str, tool: &str, seed: u64) {
    drop_set(inbox, name, &Scene::thesis_like(), seed);
    let m = inbox.join(name).join("measurement.toml");
    let text =
        std::fs::read_to_string(&m).unwrap().replace("name = \"tRivetGun\"", &format!("name = \"{tool}\""));
    std::fs::write(m, text).unwrap();
}

/// The robot names the tool it mounted (`tcTool`, set by
/// `TcAfterToolChange` from `ArgName(tool)`), then raises the request.
async fn raise_for(c: &RwsClient, tool: &str, n: i64) {
    robot_sets(c, &[("tcTool", &format!("\"{tool}\"")), ("tcStatus", "0"), ("tcRequest", &n.to_string())])
        .await;
}

/// One service serves the tools of its cell (`[[tools]]`): it writes the
/// tool the robot names in `tcTool`, declared in that tool's own module,
/// with that tool's own bounds (held for an operator, and the approval
/// writes that tool), takes only a set for that tool, and refuses
/// (tcStatus 2, the cause named, nothing written) a tool it does not
/// serve, an empty `tcTool` while it serves several, a set for another
/// tool, and a tool changer whose id disagrees with the name.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn one_service_serves_the_tool_the_robot_names_and_refuses_any_other() {
    const GRIPPER: &str = "tGripper";
    let grippers = "MODULE Grippers\n  PERS tooldata tGripper:=[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]];\n  \
                    PERS tooldata tGripperPrev:=[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]];\nENDMODULE\n";
    let mut modules: Vec<&str> = DEFAULT_MODULES.to_vec();
    modules.push(grippers);
    let mut c = Controller::new("IRB4400-toolcal", &modules).unwrap();
    c.running = true;
    let h = Handle::start(c, ServerConfig::default()).await.unwrap();
    let dir = temp("tools");
    let inbox = dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    // The cell's tools are declared in TcToolData, tGripper in its own
    // module: looked for in TcToolData it is not found. tGripper's own
    // bounds are far below any real change: its results are held for an
    // operator, while tRivetGun's take the cell's and are written at once.
    let cell = dir.join("cell.toml");
    std::fs::write(
        &cell,
        "[policy]\nout_of_bounds = \"hold\"\n[tool]\nmodule = \"TcToolData\"\nid_signal = \"Local/IO_TC/giToolId\"\n\
         [[tools]]\nname = \"tRivetGun\"\nchanger_id = 1\n\
         [[tools]]\nname = \"tGripper\"\nmodule = \"Grippers\"\nposition_mm = 0.0001\nangle_deg = 0.0001\nchanger_id = 2\n",
    )
    .unwrap();
    let cfg = cell.display().to_string();
    let s = spawn_serving(&h.base_url, &inbox, &dir.join("state"), &[], &["--config", &cfg], &[]).unwrap();
    let robot = client(&h.base_url);
    let writes =
        |h: &Handle| (h.with_controller(|c| c.writes_of(TOOL)), h.with_controller(|c| c.writes_of(GRIPPER)));
    let before = (sym(&h, TOOL), sym(&h, GRIPPER));
    let status = get_json(&format!("{}/api/status", s.url)).await;
    assert_eq!(status["tools"], serde_json::json!([TOOL, GRIPPER]), "{status}");

    // 1. The changer reports tool 1 (tRivetGun) and the robot names
    // tGripper: they disagree about what is mounted; nothing is written.
    h.with_controller(|c| c.set_input("Local/IO_TC/giToolId", 1)).unwrap();
    drop_set_for(&inbox, "set-g1", GRIPPER, 91);
    raise_for(&robot, GRIPPER, 1).await;
    wait_reply(&h, 1, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 2, "{}", s.stderr());
    assert!(
        sym(&h, "tcMessage").contains("reports id 1 (tRivetGun), but the robot names tGripper"),
        "{}",
        sym(&h, "tcMessage")
    );
    assert_eq!(writes(&h), (0, 0));
    assert_eq!((sym(&h, TOOL), sym(&h, GRIPPER)), before);
    assert_eq!(sym(&h, "tcTool"), "\"\"", "the answer clears the name");

    // 2. The changer agrees: tGripper's result is outside tGripper's own
    // bounds and held; the operator approves, and tGripper is written, with
    // its backup in tGripperPrev; tRivetGun is untouched.
    h.with_controller(|c| c.set_input("Local/IO_TC/giToolId", 2)).unwrap();
    raise_for(&robot, GRIPPER, 2).await;
    wait_for("held 2", 30, &s, async || session_of(&s, 2).await.is_some_and(|v| v["state"] == "held")).await;
    let held = session_of(&s, 2).await.unwrap();
    assert_eq!((held["tool"].as_str(), held["set_name"].as_str()), (Some(GRIPPER), Some("set-g1")), "{held}");
    assert_eq!(writes(&h), (0, 0), "not written while held");
    let id = held["id"].as_i64().unwrap();
    let r = reqwest::Client::new()
        .post(format!("{}/api/sessions/{id}/approve", s.url))
        .header("content-type", "application/json")
        .body(r#"{"operator": "Ana"}"#)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    wait_reply(&h, 2, 60, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1, "{}", s.stderr());
    assert_eq!(ended(&s, 2).await["tool"], GRIPPER);
    assert_eq!(writes(&h), (0, 1));
    assert_ne!(sym(&h, GRIPPER), before.1, "the gripper holds its calibrated value");
    assert_eq!(sym(&h, "tGripperPrev"), before.1, "its backup is its old value");
    assert_eq!(sym(&h, TOOL), before.0);
    assert_eq!(sym(&h, "tcNewTool"), sym(&h, GRIPPER), "the robot is handed what the controller holds");
    // The report the engineer files says who approved it.
    let page = reqwest::get(format!("{}/sessions/{id}/report", s.url)).await.unwrap().text().await.unwrap();
    assert!(page.contains("approved by Ana</b>"), "{page}");
    assert!(
        page.contains("controller <b>IRB4400-toolcal</b>")
            && page.contains("(identity read when it calibrated)"),
        "the controller's identity kept, and said when it was read: {page}"
    );
    assert!(page.contains(&format!("session {id})")), "{page}");

    // 3. A tool this service does not serve; 4. no name while it serves two.
    for (n, named, want) in [(3, "tWelder", "tcTool names tWelder"), (4, "", "tcTool is empty")] {
        raise_for(&robot, named, n).await;
        wait_reply(&h, n, 30, &s).await;
        assert_eq!(num(&h, "tcStatus"), 2, "{}", s.stderr());
        assert!(sym(&h, "tcMessage").contains(want), "{n}: {}", sym(&h, "tcMessage"));
        assert_eq!(ended(&s, n).await["outcome"], "refused");
    }
    assert_eq!(writes(&h), (0, 1));

    // 5. tRivetGun is named (and mounted), but the only set is the gripper's.
    h.with_controller(|c| c.set_input("Local/IO_TC/giToolId", 1)).unwrap();
    drop_set_for(&inbox, "set-g2", GRIPPER, 92);
    raise_for(&robot, TOOL, 5).await;
    wait_reply(&h, 5, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 2, "{}", s.stderr());
    assert!(sym(&h, "tcMessage").contains("is for tool tGripper, not tRivetGun"), "{}", sym(&h, "tcMessage"));
    assert_eq!(writes(&h), (0, 1));

    // 6. tRivetGun's own set, within the cell's bounds: written at once
    // into TcToolData's tRivetGun; the gripper untouched.
    drop_set_for(&inbox, "set-r1", TOOL, 93);
    raise_for(&robot, TOOL, 6).await;
    wait_reply(&h, 6, 60, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1, "{}", s.stderr());
    assert_eq!(ended(&s, 6).await["tool"], TOOL);
    assert_eq!(writes(&h), (1, 1));
    assert_ne!(sym(&h, TOOL), before.0);
    assert_eq!(sym(&h, "tRivetGunPrev"), before.0);
    assert_eq!(sym(&h, "tcNewTool"), sym(&h, TOOL));
    assert!(nobody_holds_mastership(&h).await);
    // The history is per tool: /api/history must be told which.
    let r = reqwest::get(format!("{}/api/history", s.url)).await.unwrap();
    assert_eq!(r.status(), 400);
    for t in [GRIPPER, "TGRIPPER", TOOL] {
        let hist = get_json(&format!("{}/api/history?tool={t}", s.url)).await;
        assert_eq!(hist.as_array().map(Vec::len), Some(1), "{t}: {hist}");
    }
    drop(s);
    h.stop().await;
}

/// A handshake reset while an answer is owed (the controller came back
/// with `TcExchange` reloaded, `tcRequest` 0): the old answer is dropped,
/// never written into the new numbering, and the new numbering's request
/// 1 is served on its own set.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_answer_owed_to_a_reset_handshake_is_dropped_never_written_into_the_new_numbering() {
    let h = vc().await;
    let (inbox, state) = (temp("reset-inbox"), temp("reset-state"));
    let robot = client(&h.base_url);
    // Every write of tcReply fails: the answer to request 1 stays owed.
    h.with_controller(|c| {
        c.faults.push(FaultRule {
            path_contains: "tcReply?action=set".into(),
            method: Some(Method::Post),
            fault: Fault::Status(500),
            probability: 1.0,
            remaining: None,
        })
    });
    let s = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    drop_set(&inbox, "set-1", &Scene::thesis_like(), 61);
    raise(&robot, 1).await;
    wait_for("the answer owed", 30, &s, async || s.stderr().contains("answer not confirmed")).await;
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 1, "the tool was written and verified");
    // The module is reloaded: tcRequest and tcReply are 0 again.
    h.with_controller(|c| c.edit_at_pendant("tcRequest", "0")).unwrap();
    let one = ended(&s, 1).await;
    assert_eq!((one["outcome"].as_str(), one["status"].as_i64()), (Some("verified"), None), "{one}");
    assert!(one["message"].as_str().unwrap().contains("not answered"), "{one}");
    // Nothing reached tcReply (every try failed), and from now on nothing
    // is tried: the next tcReply written is the new request's own.
    assert_eq!(num(&h, "tcReply"), 0, "nothing written into the new numbering");
    assert_eq!(h.with_controller(|c| c.writes_of("tcReply")), 0);
    h.with_controller(|c| c.faults.clear());
    // Request 1 of the new numbering: served on its own set.
    drop_set(&inbox, "set-2", &Scene::thesis_like(), 62);
    raise(&robot, 1).await;
    wait_reply(&h, 1, 30, &s).await;
    assert_eq!(num(&h, "tcStatus"), 1, "{}", s.stderr());
    let newest = sessions(&s).await.into_iter().next().unwrap();
    assert_eq!(
        (newest["request"].as_i64(), newest["set_name"].as_str()),
        (Some(1), Some("set-2")),
        "{newest}"
    );
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 2);
    assert_eq!(h.with_controller(|c| c.writes_of("tcReply")), 1, "one answer, the new request's");
    assert!(nobody_holds_mastership(&h).await);
    drop(s);
    h.stop().await;
}

/// The answer itself goes only to its own request and tool: with
/// `tcRequest` not its number (a reset, a newer request) or `tcTool`
/// naming another tool (a reset numbering that reached the same number
/// with another tool mounted), nothing is written; an answer that is
/// written clears `tcTool`, so a stale name is never read as the next
/// request's.
#[tokio::test]
async fn an_answer_is_written_only_to_its_own_request_and_tool_and_clears_tctool() {
    use toolcal::serve::handshake::{answer, Place};
    use toolcal::serve::rules::{status, Answer};
    let h = vc().await;
    let c = client(&h.base_url);
    let place = Place { task: "T_ROB1".into(), module: "TcExchange".into() };
    let writes = |h: &Handle| {
        h.with_controller(|c| {
            ["tcStatus", "tcMessage", "tcNewTool", "tcTool", "tcReply"].map(|s| c.writes_of(s))
        })
    };
    let a = Answer::refused(1, status::REFUSED, "test");
    // tcRequest is 0: request 1 is not the robot's.
    let e = answer(&c, &place, &a, Some(TOOL)).await.unwrap_err().to_string();
    assert!(e.contains("tcRequest is 0, not 1"), "{e}");
    assert_eq!(writes(&h), [0; 5]);
    // Request 1, for tGripper: an answer for tRivetGun is not its answer.
    h.with_controller(|c| {
        c.edit_at_pendant("tcTool", "\"tGripper\"").unwrap();
        c.edit_at_pendant("tcRequest", "1").unwrap();
    });
    let before = writes(&h);
    let e = answer(&c, &place, &a, Some(TOOL)).await.unwrap_err().to_string();
    assert!(e.contains("tcTool names \"tGripper\" now, not tRivetGun"), "{e}");
    assert_eq!(writes(&h), before);
    assert_eq!(sym(&h, "tcReply"), "0");
    // Its own tool: written, tcReply last, and tcTool cleared.
    answer(&c, &place, &a, Some("TGRIPPER")).await.unwrap();
    assert_eq!(
        (sym(&h, "tcReply"), sym(&h, "tcStatus"), sym(&h, "tcTool")),
        ("1".into(), "2".into(), "\"\"".into())
    );
    let _ = c.logout().await;
    h.stop().await;
}
