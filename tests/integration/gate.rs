//! The one gate to the robot: each route that once wrote a wrong
//! or unintended tooldata, or told an untrue outcome, against the virtual
//! controller. Every test asserts what the controller holds (its value, how
//! many writes it applied, how many requests reached it), who holds
//! mastership, the open sessions and what the session log says.

use super::cli::toolcal;
use std::path::{Path, PathBuf};
use std::time::Duration;
use toolcal::audit::read_log;
use toolcal::rapid::{Record as _, ToolData};
use toolcal::rws::client::{ClientOptions, Credentials, Format};
use toolcal::rws::wire::Dialect;
use toolcal::service::apply::same_at_controller_precision;
use toolcal::service::gate::{change_digest, Cause};
use toolcal::service::session::{
    self, AuditOptions, ControllerTarget, MeasurementSource, PushRequest, SessionRequest,
};
use toolcal::service::writeback::{self, Settlement, WriteBackOutcome, WriteBackPolicy, WriteTarget};
use toolcal::service::{Context, Report};
use toolcal::virtual_controller::controller::Holder;
use toolcal::virtual_controller::{Controller, Handle, ServerConfig, DEFAULT_MODULES};

const NOMINAL: &str = "[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
const TOOL: &str = "tRivetGun";

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("toolcal-gate-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn fixture_dir() -> String {
    format!("{}/fixtures/virtual-cell", env!("CARGO_MANIFEST_DIR"))
}

async fn fixture_report() -> Report {
    session::run(SessionRequest::offline(MeasurementSource::Dir(fixture_dir().into())), &Context::default())
        .await
        .unwrap()
}

async fn vc(setup: impl FnOnce(&mut Controller)) -> Handle {
    let mut c = Controller::new("IRB4400-toolcal", &DEFAULT_MODULES).unwrap();
    setup(&mut c);
    Handle::start(c, ServerConfig::default()).await.unwrap()
}

fn sym(h: &Handle, name: &str) -> String {
    h.with_controller(|c| c.symbol(name).unwrap().to_string())
}

/// What the controller holds and what was done to it.
#[derive(Debug, PartialEq)]
struct State {
    value: String,
    writes: u32,
    mastership_by_a_session: bool,
    sessions: usize,
}

fn state(h: &Handle, tool: &str) -> State {
    State {
        value: sym(h, tool),
        writes: h.with_controller(|c| c.writes_of(tool)),
        mastership_by_a_session: h
            .with_controller(|c| matches!(c.mastership.get("rapid"), Some(Holder::Session(_)))),
        sessions: h.sessions(),
    }
}

fn untouched(value: &str) -> State {
    State { value: value.into(), writes: 0, mastership_by_a_session: false, sessions: 0 }
}

/// Run the binary off the async threads (the virtual controller runs on them).
async fn run(dir: &Path, args: Vec<String>) -> std::process::Output {
    let dir = dir.to_path_buf();
    tokio::task::spawn_blocking(move || {
        toolcal().env("TOOLCAL_AUDIT_DIR", &dir).args(&args).output().unwrap()
    })
    .await
    .unwrap()
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn args(a: &[&str]) -> Vec<String> {
    a.iter().map(|s| (*s).to_string()).collect()
}

/// The session logs in `dir` and the `/events` states of each.
fn logs(dir: &Path) -> Vec<(PathBuf, Vec<String>)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.extension().is_some_and(|x| x == "mcap") {
            let log = read_log(&std::fs::read(&p).unwrap(), true);
            let steps = log
                .json_on("/events")
                .iter()
                .map(|e| {
                    format!("{} {}", e["state"].as_str().unwrap_or(""), e["detail"].as_str().unwrap_or(""))
                })
                .collect();
            out.push((p, steps));
        }
    }
    out
}

/// A result file edited by hand: `edit` changes its JSON.
fn edited_result(dir: &Path, r: &Report, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let mut v = serde_json::to_value(r).unwrap();
    edit(&mut v);
    let p = dir.join("edited.json");
    std::fs::write(&p, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
    p
}

fn moved(tooldata: &str, dz: f64) -> String {
    let mut t = ToolData::parse(tooldata).unwrap();
    t.tframe.trans.0[2] += dz;
    t.to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_result_files_own_bounds_are_data_not_policy() {
    let r = fixture_report().await;
    let h = vc(|_| {}).await;
    let dir = temp_dir("file-bounds");
    // Hand-edited: the TCP moved 20 mm, and bounds of 1e9 to let it through.
    let result = edited_result(&dir, &r, |v| {
        v["tooldata"] = moved(&r.tooldata, 20.0).into();
        v["bounds"] = serde_json::json!({"position_mm": 1e9, "angle_deg": 1e9});
        v["within_bounds"] = true.into();
    });
    let push = |extra: &[&str]| {
        let mut a = args(&["push", result.to_str().unwrap(), "--controller", &h.base_url, "--tool", TOOL]);
        a.extend(args(extra));
        run(&dir, a)
    };
    let out = push(&[]).await;
    assert_eq!(out.status.code(), Some(3), "{}{}", text(&out.stdout), text(&out.stderr));
    assert!(text(&out.stdout).contains("refused (out_of_bounds)"), "{}", text(&out.stdout));
    assert!(
        text(&out.stdout).contains("bounds 5 mm, 2°"),
        "the cell's default bounds: {}",
        text(&out.stdout)
    );
    assert_eq!(state(&h, TOOL), untouched(NOMINAL));
    // The bounds a command line gives are policy.
    let out = push(&["--max-change-mm", "25"]).await;
    assert_eq!(out.status.code(), Some(0), "{}{}", text(&out.stdout), text(&out.stderr));
    let now = ToolData::parse(&sym(&h, TOOL)).unwrap();
    assert!(
        (now.tframe.trans.0[2] - ToolData::parse(&moved(&r.tooldata, 20.0)).unwrap().tframe.trans.0[2]).abs()
            < 1e-3
    );
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 1);
    let refused =
        logs(&dir).into_iter().filter(|(_, s)| s.iter().any(|x| x.contains("out_of_bounds"))).count();
    assert_eq!(refused, 1, "the refused push's log says why");
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_edited_quaternion_and_a_tcp_outside_the_envelope_send_nothing() {
    let r = fixture_report().await;
    let h = vc(|_| {}).await;
    let dir = temp_dir("values");
    let mut t = ToolData::parse(&r.tooldata).unwrap();
    t.tframe.rot.0[0] = 0.95;
    let q_text = format!(
        "[TRUE,[[{},{},{}],[0.95,{},{},{}]],[5,[0,0,120],[1,0,0,0],0,0,0]]",
        t.tframe.trans.0[0],
        t.tframe.trans.0[1],
        t.tframe.trans.0[2],
        t.tframe.rot.0[1],
        t.tframe.rot.0[2],
        t.tframe.rot.0[3]
    );
    let cases = [
        ("q1 edited to 0.95", q_text, vec![], 5, "refused (invalid_value)", "tframe.rot"),
        (
            "z = 3.7E+08 with --allow-out-of-bounds",
            "[TRUE,[[0,0,3.7E+08],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]".to_string(),
            vec!["--allow-out-of-bounds"],
            5,
            "refused (envelope)",
            "≤ 2000 mm",
        ),
    ];
    for (name, tooldata, extra, code, said, names) in cases {
        let result = edited_result(&dir, &r, |v| v["tooldata"] = tooldata.clone().into());
        let mut a = args(&["push", result.to_str().unwrap(), "--controller", &h.base_url, "--tool", TOOL]);
        a.extend(args(&extra));
        let out = run(&dir, a).await;
        let stdout = text(&out.stdout);
        assert_eq!(out.status.code(), Some(code), "{name}: {stdout}{}", text(&out.stderr));
        assert!(stdout.contains(said) && stdout.contains(names), "{name}: {stdout}");
        assert_eq!(state(&h, TOOL), untouched(NOMINAL), "{name}");
        assert_eq!(h.with_controller(|c| c.requests()), 0, "{name}: no request reached the controller");
    }
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_name_that_is_not_a_rapid_identifier_reaches_no_path_and_no_file() {
    let r = fixture_report().await;
    let h = vc(|_| {}).await;
    let dir = temp_dir("names");
    let result = dir.join("result.json");
    std::fs::write(&result, serde_json::to_vec(&r).unwrap()).unwrap();
    for bad in ["tRivetGun;value", "tRivetGun/../tool0", "tool0", "x".repeat(33).as_str()] {
        let out = run(
            &dir,
            args(&[
                "push",
                result.to_str().unwrap(),
                "--controller",
                &h.base_url,
                "--tool",
                bad,
                "--retarget",
                &format!("tRivetGun:{bad}"),
            ]),
        )
        .await;
        let all = format!("{}{}", text(&out.stdout), text(&out.stderr));
        assert_eq!(out.status.code(), Some(5), "{bad}: {all}");
        assert!(
            all.contains("tool_name") && all.contains("not a RAPID identifier") || all.contains("predefined"),
            "{bad}: {all}"
        );
    }
    // calibrate --write-back checks before it reads the cell, too.
    let out = run(
        &dir,
        args(&[
            "calibrate",
            &fixture_dir(),
            "--controller",
            &h.base_url,
            "--tool",
            "tRivetGun;value",
            "--write-back",
        ]),
    )
    .await;
    assert_eq!(out.status.code(), Some(5), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("refused (tool_name)"), "{}", text(&out.stderr));
    assert_eq!(state(&h, TOOL), untouched(NOMINAL));
    assert_eq!(h.with_controller(|c| c.requests()), 0, "no request reached the controller");
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        assert!(!n.contains(';') && !n.contains("backup"), "no file is named after a refused name: {n}");
    }
    h.stop().await;
}

/// A copy of the fixture set whose measurement.toml says `[bounds]`.
fn set_with_bounds(tag: &str, bounds: &str) -> PathBuf {
    let d = temp_dir(tag).join("set");
    std::fs::create_dir_all(&d).unwrap();
    for e in std::fs::read_dir(fixture_dir()).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), d.join(e.file_name())).unwrap();
    }
    let toml = std::fs::read_to_string(d.join("measurement.toml")).unwrap();
    std::fs::write(d.join("measurement.toml"), format!("{toml}\n[bounds]\n{bounds}\n")).unwrap();
    d
}

#[test]
fn a_sets_own_bounds_are_data_not_policy_offline_too() {
    // A nominal 8 mm off the calibrated tool, a set that declares 1e9 mm.
    let set = set_with_bounds("set-bounds", "position_mm = 1e9\nangle_deg = 180");
    let off = "[TRUE,[[8,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
    let out = toolcal()
        .args(["calibrate", set.to_str().unwrap(), "--nominal-tool", off, "--json"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(3), "{}", text(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["within_bounds"], false);
    assert_eq!(
        (v["bounds"]["position_mm"].as_f64(), v["bounds"]["angle_deg"].as_f64()),
        (Some(5.0), Some(2.0))
    );
    let said = v["warnings"].as_array().unwrap().iter().filter_map(|w| w.as_str()).collect::<Vec<_>>();
    assert!(
        said.iter().any(|w| w.contains("[bounds] (1000000000 mm, 180°) are the set's data, not policy")),
        "{said:?}"
    );
    // The command line's bounds are policy.
    let out = toolcal()
        .args([
            "calibrate",
            set.to_str().unwrap(),
            "--nominal-tool",
            off,
            "--max-change-mm",
            "20",
            "--max-change-deg",
            "5",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    // A set stricter than the policy does not tighten it either: one source of bounds.
    let strict = set_with_bounds("set-bounds-strict", "position_mm = 0.001");
    let out = toolcal().args(["calibrate", strict.to_str().unwrap(), "--json"]).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_set_measured_for_one_tool_is_not_written_into_another() {
    let h = vc(|_| {}).await;
    let dir = temp_dir("set-tool");
    let before = sym(&h, "tcNewTool");
    let out = run(
        &dir,
        args(&[
            "calibrate",
            &fixture_dir(),
            "--controller",
            &h.base_url,
            "--tool",
            "tcNewTool",
            "--write-back",
        ]),
    )
    .await;
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(5), "{}{err}", text(&out.stdout));
    assert!(err.contains("measured for \"tRivetGun\"") && err.contains("--tool tRivetGun"), "{err}");
    assert_eq!(state(&h, "tcNewTool"), untouched(&before));
    assert_eq!(h.with_controller(|c| c.requests()), 0);
    let l = logs(&dir);
    assert_eq!(l.len(), 1, "one session log");
    assert!(l[0].1.iter().any(|s| s.starts_with("refused") && s.contains("tRivetGun")), "{:?}", l[0].1);
    // The set's own tool is written.
    let out = run(
        &dir,
        args(&["calibrate", &fixture_dir(), "--controller", &h.base_url, "--tool", TOOL, "--write-back"]),
    )
    .await;
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert_eq!(h.with_controller(|c| (c.writes_of(TOOL), c.writes_of("tcNewTool"))), (1, 0));
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_that_is_not_rws_is_named_before_any_tool_is_looked_up() {
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
    // Any HTTP server that is not a controller: every path is a 404.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let paths = std::sync::Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
    let seen = paths.clone();
    let server = tokio::spawn(async move {
        loop {
            let Ok((mut s, _)) = listener.accept().await else { return };
            let mut buf = vec![0u8; 8192];
            let n = s.read(&mut buf).await.unwrap_or(0);
            let head = String::from_utf8_lossy(&buf[..n]).into_owned();
            seen.lock().unwrap().push(head.split_whitespace().nth(1).unwrap_or("").to_string());
            let body = "not found";
            let _ = s
                .write_all(
                    format!(
                        "HTTP/1.1 404 Not Found\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
                        body.len()
                    )
                    .as_bytes(),
                )
                .await;
        }
    });
    let r = fixture_report().await;
    let dir = temp_dir("not-rws");
    let result = dir.join("result.json");
    std::fs::write(&result, serde_json::to_vec(&r).unwrap()).unwrap();
    let out =
        run(&dir, args(&["push", result.to_str().unwrap(), "--controller", &url, "--tool", TOOL])).await;
    let stdout = text(&out.stdout);
    // 4, as `calibrate --controller` exits when it cannot read its inputs there.
    assert_eq!(out.status.code(), Some(4), "{stdout}{}", text(&out.stderr));
    assert!(
        stdout.contains("refused (not_rws)")
            && stdout.contains("does not answer as an ABB Robot Web Services"),
        "{stdout}"
    );
    assert!(!stdout.contains("unknown_tool"), "{stdout}");
    let p = paths.lock().unwrap().clone();
    assert!(p.iter().all(|p| !p.contains(TOOL)), "no tool was looked up: {p:?}");
    server.abort();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_of_a_result_that_names_no_tool_takes_the_tool_asked_for_and_logs_it() {
    let r = fixture_report().await;
    let dir = temp_dir("export-unnamed");
    let result = edited_result(&dir, &r, |v| v["tool_name"] = serde_json::Value::Null);
    let module = dir.join("TC_tRivetGun.mod");
    let out = run(
        &dir,
        args(&[
            "export",
            result.to_str().unwrap(),
            "--tool",
            TOOL,
            "--out",
            module.to_str().unwrap(),
            "--json",
        ]),
    )
    .await;
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let m = toolcal::rapid::module::parse_module(&std::fs::read_to_string(&module).unwrap()).unwrap();
    let t = ToolData::from_value(m.find(TOOL).unwrap().value.as_ref().unwrap(), TOOL).unwrap();
    assert!(same_at_controller_precision(&t, &ToolData::parse(&r.tooldata).unwrap()));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let log = read_log(&std::fs::read(v["audit_file"].as_str().unwrap()).unwrap(), true);
    let steps: Vec<String> =
        log.json_on("/events").iter().map(|e| e["state"].as_str().unwrap().to_string()).collect();
    assert!(steps.iter().any(|s| s == "exported"), "{steps:?}");
    assert!(log.attachments.iter().any(|a| a.name == "TC_tRivetGun.mod"), "the module is in the log");
    let said: Vec<String> =
        log.json_on("/log").iter().map(|e| e["message"].as_str().unwrap_or("").to_string()).collect();
    assert!(said.iter().any(|m| m.contains("names no tool") && m.contains(TOOL)), "{said:?}");
    // An unnamed result goes into any tool asked for (it is nobody else's).
    let other_mod = dir.join("TC_tOther.mod");
    let other = run(
        &dir,
        args(&["export", result.to_str().unwrap(), "--tool", "tOther", "--out", other_mod.to_str().unwrap()]),
    )
    .await;
    assert_eq!(other.status.code(), Some(0), "{}", text(&other.stderr));
    assert!(other_mod.exists());
}

fn target(h: &Handle) -> ControllerTarget {
    ControllerTarget {
        url: h.base_url.clone(),
        options: ClientOptions {
            format: Format::Xhtml,
            timeout: Duration::from_secs(2),
            dialect: Dialect::Rws1,
            trusted_certificate_pem: None,
        },
        credentials: Credentials::default(),
    }
}

async fn push_lib(h: &Handle, r: &Report, policy: WriteBackPolicy, dir: &Path) -> Report {
    let req = PushRequest {
        result: toolcal::service::ToolResult::Calibration(Box::new(r.clone())),
        report_bytes: serde_json::to_vec(r).unwrap(),
        source: "result.json".into(),
        controller: target(h),
        target: WriteTarget { task: "T_ROB1".into(), module: None, tool: TOOL.into() },
        policy,
        audit: AuditOptions {
            dir: dir.to_path_buf(),
            durability: toolcal::audit::Durability::Disk,
            command: "push".into(),
            html: false,
        },
        stage_hook: None,
    };
    session::push(req, &Context::default()).await.unwrap().into_calibration().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_approval_binds_to_the_change_it_was_shown() {
    let r = fixture_report().await;
    let far = "[TRUE,[[0,0,350],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
    let h = vc(|c| {
        c.load_module(&format!("MODULE TcToolData\n  PERS tooldata tRivetGun:={far};\nENDMODULE\n")).unwrap();
    })
    .await;
    let dir = temp_dir("approval");
    // What the operator is shown: the refused (held) change and its digest.
    let shown = push_lib(&h, &r, WriteBackPolicy::default(), &dir).await;
    let wb = shown.write_back.as_ref().unwrap();
    assert!(matches!(wb.outcome, WriteBackOutcome::Refused { cause: Cause::OutOfBounds, .. }));
    let digest = wb.change_digest.clone().unwrap();
    assert_eq!(digest, change_digest(wb.before.as_deref().unwrap(), wb.new.as_deref().unwrap()));
    // Someone edits the tool at the pendant before the approval arrives.
    let edited = "[TRUE,[[0,0,340],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
    h.with_controller(|c| c.edit_at_pendant(TOOL, edited).unwrap());
    let late = push_lib(
        &h,
        &r,
        WriteBackPolicy { approved: Some(digest.clone()), ..WriteBackPolicy::default() },
        &dir,
    )
    .await;
    let wb = late.write_back.as_ref().unwrap();
    assert!(
        matches!(wb.outcome, WriteBackOutcome::Refused { cause: Cause::ApprovalVoid, .. }),
        "{}",
        wb.summary()
    );
    assert_eq!(state(&h, TOOL).value, ToolData::parse(edited).unwrap().to_string());
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), 1, "only the pendant's edit");
    // Approved again, for the change as it now is: written.
    let now = push_lib(&h, &r, WriteBackPolicy::default(), &dir).await;
    let d = now.write_back.as_ref().unwrap().change_digest.clone().unwrap();
    let ok =
        push_lib(&h, &r, WriteBackPolicy { approved: Some(d), ..WriteBackPolicy::default() }, &dir).await;
    let wb = ok.write_back.as_ref().unwrap();
    assert_eq!(wb.outcome, WriteBackOutcome::Verified, "{}", wb.summary());
    assert_eq!(state(&h, TOOL).sessions, 0);
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recovery_keeps_a_value_that_is_neither_the_backup_nor_ours() {
    let r = fixture_report().await;
    let h = vc(|_| {}).await;
    let backup = ToolData::parse(NOMINAL).unwrap();
    let ours = ToolData::parse(&r.tooldata).unwrap();
    // Between the crash and the recovery, a technician set another value.
    let by_hand = "[TRUE,[[0.5,0,371],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
    h.with_controller(|c| c.edit_at_pendant(TOOL, by_hand).unwrap());
    let client = target(&h).client().unwrap();
    let wt = writeback::WriteTarget { task: "T_ROB1".into(), module: None, tool: TOOL.into() };
    let interrupted = writeback::Interrupted {
        stage: writeback::Stage::Writing,
        before: backup.to_string(),
        new: Some(ours.to_string()),
    };
    let report = writeback::resume_write_back(
        &client,
        &h.base_url,
        &wt,
        &interrupted,
        &WriteBackPolicy::default(),
        &mut writeback::NoSink,
        (3, Duration::from_millis(10)),
        &|| false,
    )
    .await;
    let s = report.settlement();
    let _ = writeback::logout(&client).await;
    match &s {
        Settlement::Changed(held) => {
            assert!(same_at_controller_precision(
                &ToolData::parse(held).unwrap(),
                &ToolData::parse(by_hand).unwrap()
            ))
        }
        other => panic!("{other:?}"),
    }
    let st = state(&h, TOOL);
    assert_eq!(st.value, ToolData::parse(by_hand).unwrap().to_string(), "the hand-set value is kept");
    assert_eq!(st.writes, 1, "only the technician's write");
    assert!(!st.mastership_by_a_session);
    assert_eq!(st.sessions, 0);
    h.stop().await;
}

/// A verified write whose session log cannot be finished (the disk filled up
/// during the session): `push` says verified, exits 0, and names the log
/// failure; it never says "nothing was written". The file-size limit is set
/// between the log's size at the end of the write-back and its full size.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_verified_write_whose_log_cannot_be_finished_is_reported_verified() {
    if std::process::Command::new("prlimit").arg("--version").output().is_err() {
        panic!("prlimit (util-linux) is needed for this test");
    }
    let r = fixture_report().await;
    let result_dir = temp_dir("full-result");
    let result = result_dir.join("result.json");
    let bytes = serde_json::to_vec(&r).unwrap();
    std::fs::write(&result, &bytes).unwrap();
    let push = |h: &Handle, dir: &Path, limit: Option<u64>| {
        let mut a: Vec<String> = Vec::new();
        let bin = env!("CARGO_BIN_EXE_toolcal").to_string();
        let mut cmd = match limit {
            // SIGXFSZ ignored (inherited across exec): a write past the limit
            // fails with EFBIG, as one past a full disk fails with ENOSPC.
            Some(l) => {
                a.extend(args(&[
                    "-c",
                    "trap '' XFSZ; exec prlimit --fsize=\"$0\" \"$@\"",
                    &l.to_string(),
                    &bin,
                ]));
                std::process::Command::new("sh")
            }
            None => std::process::Command::new(&bin),
        };
        a.extend(args(&[
            "push",
            result.to_str().unwrap(),
            "--controller",
            &h.base_url,
            "--tool",
            TOOL,
            "--json",
        ]));
        cmd.args(a).env("TOOLCAL_AUDIT_DIR", dir);
        tokio::task::spawn_blocking(move || cmd.output().unwrap())
    };
    // The full log's size, from an identical push.
    let h = vc(|_| {}).await;
    let dir = temp_dir("full-probe");
    let out = push(&h, &dir, None).await.unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let full = logs(&dir).iter().map(|(p, _)| std::fs::metadata(p).unwrap().len()).max().unwrap();
    h.stop().await;
    // The report attached at the end is about the result's size: the limit
    // falls inside it, after the write-back's stages were synced.
    let limit = full - bytes.len() as u64 / 2;
    let h = vc(|_| {}).await;
    let dir = temp_dir("full");
    let out = push(&h, &dir, Some(limit)).await.unwrap();
    let (stdout, stderr) = (text(&out.stdout), text(&out.stderr));
    assert_eq!(out.status.code(), Some(0), "{stdout}{stderr}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["write_back"]["verified"], true, "{stdout}");
    assert_eq!(v["write_back"]["holds"], "new");
    assert!(v["log_error"].as_str().unwrap_or("").contains("could not be finished"), "{stdout}");
    assert!(!stdout.contains("nothing was written") && !stderr.contains("nothing was written"), "{stderr}");
    let st = state(&h, TOOL);
    assert!(same_at_controller_precision(
        &ToolData::parse(&st.value).unwrap(),
        &ToolData::parse(v["write_back"]["new"].as_str().unwrap()).unwrap()
    ));
    assert_eq!((st.writes, st.mastership_by_a_session, st.sessions), (1, false, 0));
    // What the log kept up to the failure says the write verified.
    let (p, _) = &logs(&dir)[0];
    let log = read_log(&std::fs::read(p).unwrap(), false);
    let stages: Vec<String> = log
        .json_on("/rapid/tooldata")
        .iter()
        .map(|e| e["stage"].as_str().unwrap_or("").to_string())
        .collect();
    assert!(stages.iter().any(|s| s == "read_back"), "{stages:?}");
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_controllers_own_tcp_must_agree_or_the_write_is_rolled_back() {
    let r = fixture_report().await;
    let dir = temp_dir("tcp-check");
    // A controller that reads the tooldata as toolcal does: verified, and
    // the report carries the check.
    let h = vc(|_| {}).await;
    let e = push_lib(&h, &r, WriteBackPolicy::default(), &dir).await;
    let wb = e.write_back.as_ref().unwrap();
    assert_eq!(wb.outcome, WriteBackOutcome::Verified, "{}", wb.summary());
    let c = wb.tcp_check.as_ref().unwrap();
    assert!(c.position_mm < 0.01 && c.angle_deg < 0.001, "{c:?}");
    assert_eq!(c.active_tool.as_deref(), Some("tool0"));
    h.stop().await;
    // One that conjugates the quaternion: the TCP it would move to is not
    // toolcal's, so the write is undone.
    let h = vc(|c| c.misread_tframe = true).await;
    let e = push_lib(&h, &r, WriteBackPolicy::default(), &dir).await;
    let wb = e.write_back.as_ref().unwrap();
    match &wb.outcome {
        WriteBackOutcome::RolledBack { message } => {
            assert!(message.contains("otherwise than toolcal"), "{message}")
        }
        o => panic!("{o:?}"),
    }
    // The TCP position is the same (tframe.trans); its orientation is not.
    assert!(wb.tcp_check.as_ref().unwrap().angle_deg > 0.01, "{:?}", wb.tcp_check);
    let st = state(&h, TOOL);
    assert_eq!(st.value, NOMINAL, "the old tool is back");
    assert_eq!((st.writes, st.mastership_by_a_session, st.sessions), (2, false, 0));
    let log = read_log(&std::fs::read(e.audit_file.as_ref().unwrap()).unwrap(), true);
    let steps: Vec<String> =
        log.json_on("/events").iter().map(|e| e["state"].as_str().unwrap_or("").to_string()).collect();
    assert!(
        steps.iter().any(|s| s == "tcp_check_failed") && steps.iter().any(|s| s == "rolled_back"),
        "{steps:?}"
    );
    h.stop().await;
}

/// A pivot TCP (the FlexPendant's multi-pose method) is a result like a
/// calibration: `pivot --tool` names its tool, `push` writes only its
/// `tframe.trans` (no orientation was taught, so the tool keeps its own;
/// its load is the controller's) through the same gate, and `export`
/// writes a module only with the load of a `--nominal`.
#[tokio::test]
async fn a_pivot_result_is_pushed_and_exported_through_the_same_gate() {
    let dir = temp_dir("pivot");
    let poses = format!("{}/fixtures/pivot/poses.txt", env!("CARGO_MANIFEST_DIR"));
    let result = dir.join("pivot.json");
    let out = run(&dir, args(&["pivot", &poses, "--tool", TOOL, "--json"])).await;
    assert!(out.status.success(), "{}", text(&out.stderr));
    std::fs::write(&result, &out.stdout).unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((v["format"].as_str(), v["tool_name"].as_str()), (Some("toolcal.pivot/1"), Some(TOOL)));
    let tcp: Vec<f64> = v["tcp_in_flange"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();

    // Another tool: refused before any request, nothing touched.
    let h = vc(|_| {}).await;
    let before = sym(&h, TOOL);
    let out = run(
        &dir,
        args(&["push", result.to_str().unwrap(), "--controller", &h.base_url, "--tool", "tWeldGun1"]),
    )
    .await;
    assert_eq!(out.status.code(), Some(5), "{}{}", text(&out.stdout), text(&out.stderr));
    assert!(text(&out.stdout).contains("other_tool"), "{}", text(&out.stdout));
    assert_eq!(state(&h, TOOL), untouched(&before));
    assert_eq!(h.with_controller(|c| c.writes_of("tWeldGun1")), 0);

    // Its own tool: written and verified; only the TCP changed.
    let out = run(
        &dir,
        args(&["push", result.to_str().unwrap(), "--controller", &h.base_url, "--tool", TOOL, "--json"]),
    )
    .await;
    assert!(out.status.success(), "{}{}", text(&out.stdout), text(&out.stderr));
    let pushed: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(pushed["write_back"]["outcome"]["kind"], "verified", "{pushed}");
    let now = ToolData::parse(&sym(&h, TOOL)).unwrap();
    let was = ToolData::parse(&before).unwrap();
    for k in 0..3 {
        assert!((now.tframe.trans.0[k] - tcp[k]).abs() < 1e-3, "{now} vs {tcp:?}");
    }
    assert_eq!(now.tframe.rot, was.tframe.rot, "no orientation taught: kept");
    assert_eq!(now.tload, was.tload, "the load is the controller's");
    let s = state(&h, TOOL);
    assert_eq!((s.writes, s.mastership_by_a_session, s.sessions), (1, false, 0));
    // The log holds the pivot result with its write-back, and the page rebuilds from it.
    let audit = pushed["audit_file"].as_str().unwrap();
    let log = read_log(&std::fs::read(audit).unwrap(), true);
    let att = log.attachments.iter().find(|a| a.name == "pivot.json").expect("pivot.json recorded");
    let rec: serde_json::Value = serde_json::from_slice(&att.data).unwrap();
    assert_eq!(rec["write_back"]["outcome"]["kind"], "verified");
    let page = dir.join("rebuilt.html");
    let out = run(&dir, args(&["audit", "report", audit, "--out", page.to_str().unwrap()])).await;
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(std::fs::read_to_string(&page).unwrap().contains("pivot TCP"));
    h.stop().await;

    // Export: no load without --nominal, so only --in-place.
    let module = dir.join("TC.mod");
    let out = run(
        &dir,
        args(&["export", result.to_str().unwrap(), "--tool", TOOL, "--out", module.to_str().unwrap()]),
    )
    .await;
    assert_eq!(out.status.code(), Some(4), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("--nominal"), "{}", text(&out.stderr));
    assert!(!module.exists());
    let out = run(&dir, args(&["pivot", &poses, "--tool", TOOL, "--nominal", NOMINAL, "--json"])).await;
    assert!(out.status.success(), "{}", text(&out.stderr));
    std::fs::write(&result, &out.stdout).unwrap();
    let out = run(
        &dir,
        args(&["export", result.to_str().unwrap(), "--tool", TOOL, "--out", module.to_str().unwrap()]),
    )
    .await;
    assert!(out.status.success(), "{}", text(&out.stderr));
    let m = toolcal::rapid::module::parse_module(&std::fs::read_to_string(&module).unwrap()).unwrap();
    let t = ToolData::from_value(m.find(TOOL).unwrap().value.as_ref().unwrap(), TOOL).unwrap();
    assert!((t.tframe.trans.0[2] - tcp[2]).abs() < 1e-3 && (t.tload.mass - 5.0).abs() < 1e-9, "{t}");
    // Beyond the cell's bounds, refused naming them: the TCP moved about 1.4 mm.
    let out = run(
        &dir,
        args(&[
            "export",
            result.to_str().unwrap(),
            "--tool",
            TOOL,
            "--out",
            dir.join("tight.mod").to_str().unwrap(),
            "--max-change-mm",
            "0.5",
        ]),
    )
    .await;
    assert_eq!(out.status.code(), Some(3), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("bounds 0.5 mm"), "{}", text(&out.stderr));
    assert!(!dir.join("tight.mod").exists());
}

/// The operator's table of refusals names every cause the gate has, with
/// its exit code — the one the CLI returns for it.
#[test]
fn the_operations_table_names_every_refusal_and_its_exit_code() {
    let doc = std::fs::read_to_string(format!("{}/docs/OPERATIONS.md", env!("CARGO_MANIFEST_DIR"))).unwrap();
    for cause in Cause::ALL {
        let row = doc
            .lines()
            .find(|l| {
                l.starts_with('|')
                    && l.split('|').nth(1).is_some_and(|c| c.contains(&format!("`{}`", cause.as_str())))
            })
            .unwrap_or_else(|| panic!("docs/OPERATIONS.md has no row for `{}`", cause.as_str()));
        let exit = row.trim_end().trim_end_matches('|').rsplit('|').next().unwrap().trim();
        let want = cause.exit_code().to_string();
        assert!(exit.starts_with(&want), "`{}`: exit {exit:?}, the CLI exits {want}", cause.as_str());
    }
}
