//! Safe write-back end to end against the virtual controller:
//! every fault ends in a recorded outcome, and each test asserts the state
//! the write-back protects — the controller's value (backup or verified new
//! value), how many writes were applied, who holds mastership, the
//! controller's open sessions, and what the session log holds.

use std::time::Duration;
use toolcal::audit::read_log;
use toolcal::rapid::{Record as _, ToolData};
use toolcal::rws::client::{ClientOptions, Credentials, Format, RwsClient};
use toolcal::rws::wire::Dialect;
use toolcal::service::apply::{same_at_controller_precision, Retarget};
use toolcal::service::gate::Cause;
use toolcal::service::session::{
    self, AuditOptions, ControllerTarget, MeasurementSource, PushRequest, SessionRequest,
};
use toolcal::service::writeback::{WriteBackOutcome, WriteBackPolicy, WriteTarget};
use toolcal::service::{Context, Report};
use toolcal::virtual_controller::controller::{Fault, FaultRule, Holder, Method, OpMode, RmmpPolicy};
use toolcal::virtual_controller::{Controller, Handle, ServerConfig, DEFAULT_MODULES};

const NOMINAL: &str = "[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
const SET_PATH: &str = "TcToolData/tRivetGun?action=set";

fn temp_dir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("toolcal-wb-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The fixture's calibration (tRivetGun), as `calibrate --json` would write it.
async fn fixture_report() -> Report {
    let dir = format!("{}/fixtures/virtual-cell", env!("CARGO_MANIFEST_DIR"));
    session::run(SessionRequest::offline(MeasurementSource::Dir(dir.into())), &Context::default())
        .await
        .unwrap()
}

async fn vc(config: ServerConfig, setup: impl FnOnce(&mut Controller)) -> Handle {
    let mut c = Controller::new("IRB4400-toolcal", &DEFAULT_MODULES).unwrap();
    setup(&mut c);
    Handle::start(c, config).await.unwrap()
}

fn target_of(h: &Handle, dialect: Dialect) -> ControllerTarget {
    let trusted = h.certificate_pem.clone().map(String::into_bytes);
    ControllerTarget {
        url: h.base_url.clone(),
        options: ClientOptions {
            format: Format::Xhtml,
            timeout: Duration::from_secs(2),
            dialect,
            trusted_certificate_pem: trusted,
        },
        credentials: Credentials::default(),
    }
}

fn fast_policy() -> WriteBackPolicy {
    WriteBackPolicy { rmmp_polls: 4, rmmp_interval: Duration::from_millis(20), ..WriteBackPolicy::default() }
}

struct Ended {
    report: Report,
    log_steps: Vec<String>,
    log_stages: Vec<String>,
}

async fn push(h: &Handle, report: &Report, tool: &str, policy: WriteBackPolicy, tag: &str) -> Ended {
    push_with(
        h,
        report,
        WriteTarget { task: "T_ROB1".into(), module: None, tool: tool.into() },
        policy,
        tag,
        Dialect::Rws1,
    )
    .await
}

async fn push_with(
    h: &Handle,
    report: &Report,
    target: WriteTarget,
    policy: WriteBackPolicy,
    tag: &str,
    dialect: Dialect,
) -> Ended {
    let dir = temp_dir(tag);
    let req = PushRequest {
        result: toolcal::service::ToolResult::Calibration(Box::new(report.clone())),
        report_bytes: serde_json::to_vec(report).unwrap(),
        source: "result.json".into(),
        controller: target_of(h, dialect),
        target,
        policy,
        audit: AuditOptions {
            dir: dir.clone(),
            durability: toolcal::audit::Durability::Disk,
            command: "push".into(),
            html: true,
        },
        stage_hook: None,
    };
    let r = session::push(req, &Context::default()).await.unwrap().into_calibration().unwrap();
    let bytes = std::fs::read(r.audit_file.as_ref().unwrap()).unwrap();
    let log = read_log(&bytes, true);
    assert!(log.complete, "{tag}: the session log is complete");
    let log_steps = log.json_on("/events").iter().map(|e| e["state"].as_str().unwrap().to_string()).collect();
    let log_stages =
        log.json_on("/rapid/tooldata").iter().map(|e| e["stage"].as_str().unwrap().to_string()).collect();
    assert!(std::path::Path::new(r.report_file.as_ref().unwrap()).exists());
    Ended { report: r, log_steps, log_stages }
}

fn value(h: &Handle) -> ToolData {
    ToolData::parse(&h.with_controller(|c| c.symbol("tRivetGun").unwrap().to_string())).unwrap()
}

/// The invariants every ending must keep: the controller holds the backup
/// or the verified new value, nobody remote holds mastership, every
/// session of ours is logged out.
fn assert_settled(h: &Handle, e: &Ended, sessions_before: usize) {
    let wb = e.report.write_back.as_ref().unwrap();
    let now = value(h);
    let before = ToolData::parse(wb.before.as_deref().unwrap_or(NOMINAL)).unwrap();
    match wb.holds.as_str() {
        "new" => {
            assert!(same_at_controller_precision(&now, &ToolData::parse(wb.new.as_ref().unwrap()).unwrap()))
        }
        "old" => assert!(same_at_controller_precision(&now, &before), "holds the backup: {now}"),
        other => panic!("unexpected holds {other}: {wb:?}"),
    }
    let held = h.with_controller(|c| c.mastership.get("rapid").copied());
    assert!(!matches!(held, Some(Holder::Session(_))), "no session holds mastership: {held:?}");
    assert_eq!(h.sessions(), sessions_before, "the session count is back where it started");
}

fn rule(path: &str, method: Option<Method>, fault: Fault) -> FaultRule {
    FaultRule { path_contains: path.into(), method, fault, probability: 1.0, remaining: Some(1) }
}

#[tokio::test]
async fn a_clean_push_writes_once_persists_and_verifies() {
    let mut r = fixture_report().await;
    // A result file that claims an operator's approval: data, not this
    // push's approval; neither its report nor its page may say so.
    r.approval = Some(toolcal::service::report::Approval {
        operator: "Mallory".into(),
        approved_utc: "2026-12-24T00:00:00Z".into(),
        reason: None,
        session: 1,
    });
    let h = vc(ServerConfig::default(), |_| {}).await;
    let e = push(&h, &r, "tRivetGun", fast_policy(), "clean").await;
    assert_eq!(e.report.approval, None);
    let page = std::fs::read_to_string(e.report.report_file.as_ref().unwrap()).unwrap();
    assert!(!page.contains("Mallory"), "{page}");
    let wb = e.report.write_back.as_ref().unwrap();
    assert_eq!(wb.outcome, WriteBackOutcome::Verified, "{}", wb.summary());
    assert!(wb.written && wb.verified && !wb.rolled_back && wb.exit_code() == 0);
    assert_settled(&h, &e, 0);
    assert_eq!(h.with_controller(|c| c.writes_of("tRivetGun")), 1, "applied exactly once");
    // Only tframe changed; the load is the controller's.
    let now = value(&h);
    assert_eq!(now.tframe, ToolData::parse(&r.tooldata).unwrap().tframe);
    // The backup went to tRivetGunPrev, and set-syncpers put the value in the module.
    assert_eq!(h.with_controller(|c| c.symbol("tRivetGunPrev").unwrap().to_string()), NOMINAL);
    let text = h.with_controller(|c| c.synced_module_text("TcToolData").unwrap());
    assert!(text.contains(&now.to_string()), "{text}");
    for s in ["read_before", "written", "persisted", "read_back"] {
        assert!(e.log_steps.iter().any(|x| x == s), "{s} in {:?}", e.log_steps);
    }
    assert!(e.log_stages.iter().any(|s| s == "read_before") && e.log_stages.iter().any(|s| s == "read_back"));
    let backup = std::fs::read_to_string(wb.backup_file.as_ref().unwrap()).unwrap();
    assert!(backup.contains(NOMINAL), "{backup}");
    h.stop().await;
}

#[tokio::test]
async fn manual_mode_needs_rmmp_granted() {
    let r = fixture_report().await;
    for (policy, want) in [
        (RmmpPolicy::Grant, "verified"),
        (RmmpPolicy::Deny, "rmmp_denied"),
        (RmmpPolicy::Pending, "rmmp_unanswered"),
    ] {
        let h = vc(ServerConfig::default(), |c| {
            c.opmode = OpMode::Manr;
            c.rmmp_policy = policy;
        })
        .await;
        let e = push(&h, &r, "tRivetGun", fast_policy(), "rmmp").await;
        let wb = e.report.write_back.as_ref().unwrap();
        match &wb.outcome {
            WriteBackOutcome::Verified => assert_eq!(want, "verified"),
            WriteBackOutcome::Refused { cause, .. } => assert_eq!(cause.as_str(), want, "{}", wb.summary()),
            o => panic!("{o:?}"),
        }
        assert_eq!(h.with_controller(|c| c.writes_of("tRivetGun")), u32::from(want == "verified"));
        assert_settled(&h, &e, 0);
        h.stop().await;
    }
}

#[tokio::test]
async fn faults_at_the_write_end_with_the_old_or_the_verified_value() {
    let r = fixture_report().await;
    // (fault, expected outcome, applied writes of tRivetGun)
    let cases: Vec<(&str, FaultRule, &str, u32)> = vec![
        (
            "pendant takes mastership",
            rule(SET_PATH, Some(Method::Post), Fault::MastershipTaken),
            "not_written",
            0,
        ),
        ("dropped before the write", rule(SET_PATH, Some(Method::Post), Fault::DropBefore), "not_written", 0),
        // Applied, answer lost: settled by reading, then undone (2 = the write and the rollback).
        ("dropped after the write", rule(SET_PATH, Some(Method::Post), Fault::DropAfter), "rolled_back", 2),
        // Applied, answered after the client's 2 s timeout.
        (
            "write answered after the timeout",
            rule(SET_PATH, Some(Method::Post), Fault::Latency(2500)),
            "rolled_back",
            2,
        ),
        (
            "controller stores another value",
            rule(SET_PATH, Some(Method::Post), Fault::StoreAltered),
            "rolled_back",
            2,
        ),
        (
            "500 on set-syncpers",
            rule("set-syncpers", Some(Method::Post), Fault::Status(500)),
            "rolled_back",
            2,
        ),
        (
            "restart between write and read-back",
            rule("set-syncpers", Some(Method::Post), Fault::Restart),
            "verified",
            1,
        ),
        (
            "release answer lost",
            rule("mastership/rapid?action=release", Some(Method::Post), Fault::DropAfter),
            "verified",
            1,
        ),
        (
            "release request lost",
            rule("mastership/rapid?action=release", Some(Method::Post), Fault::DropBefore),
            "verified",
            1,
        ),
    ];
    for (name, fault, want, writes) in cases {
        let h = vc(ServerConfig::default(), |c| c.faults.push(fault.clone())).await;
        let e = push(&h, &r, "tRivetGun", fast_policy(), "fault").await;
        let wb = e.report.write_back.as_ref().unwrap();
        let got = match &wb.outcome {
            WriteBackOutcome::Verified => "verified",
            WriteBackOutcome::NotWritten { .. } => "not_written",
            WriteBackOutcome::RolledBack { .. } => "rolled_back",
            o => panic!("{name}: {o:?}"),
        };
        assert_eq!(got, want, "{name}: {}", wb.summary());
        assert_eq!(h.with_controller(|c| c.writes_of("tRivetGun")), writes, "{name}: writes applied");
        assert_settled(&h, &e, 0);
        if want == "rolled_back" {
            assert!(e.log_steps.iter().any(|s| s == "rolled_back"), "{name}: {:?}", e.log_steps);
            // The persisted module holds the backup again too.
            let text = h.with_controller(|c| c.synced_module_text("TcToolData").unwrap());
            assert!(text.contains(&format!("tRivetGun:={NOMINAL}")), "{name}: {text}");
        }
        if name == "pendant takes mastership" {
            assert_eq!(h.with_controller(|c| c.mastership.get("rapid").copied()), Some(Holder::Pendant));
        }
        h.stop().await;
    }
}

#[tokio::test]
async fn refusals_before_the_write_touch_nothing() {
    let r = fixture_report().await;
    let weld = "MODULE Tools\n  PERS tooldata tWeldGun1:=[TRUE,[[0,0,300],[1,0,0,0]],[3,[0,0,80],[1,0,0,0],0,0,0]];\n  CONST tooldata tFixed:=[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]];\nENDMODULE\n";
    let h = vc(ServerConfig::default(), |c| {
        c.load_module(weld).unwrap();
    })
    .await;
    let t = |tool: &str, module: Option<&str>| WriteTarget {
        task: "T_ROB1".into(),
        module: module.map(String::from),
        tool: tool.into(),
    };
    let retarget = |to: &str| WriteBackPolicy {
        retarget: Some(Retarget::parse(&format!("tRivetGun:{to}")).unwrap()),
        ..fast_policy()
    };
    let cases = [
        ("another tool's result", t("tWeldGun1", None), fast_policy(), "other_tool"),
        ("unknown tool", t("tNope", None), retarget("tNope"), "unknown_tool"),
        ("CONST tool", t("tFixed", None), retarget("tFixed"), "not_pers"),
        ("wrong module", t("tRivetGun", Some("TcExchange")), fast_policy(), "unknown_tool"),
        (
            "wrong task",
            WriteTarget { task: "T_ROB2".into(), module: None, tool: "tRivetGun".into() },
            fast_policy(),
            "unknown_tool",
        ),
    ];
    for (name, target, policy, cause) in cases {
        let e = push_with(&h, &r, target, policy, "refuse", Dialect::Rws1).await;
        let wb = e.report.write_back.as_ref().unwrap();
        match &wb.outcome {
            WriteBackOutcome::Refused { cause: c, message } => {
                assert_eq!(c.as_str(), cause, "{name}: {message}");
                assert!(!message.is_empty());
            }
            o => panic!("{name}: {o:?}"),
        }
        assert_eq!(wb.exit_code(), 5);
        assert!(!e.log_steps.iter().any(|s| s == "written"), "{name}");
        assert_eq!(h.sessions(), 0, "{name}");
    }
    assert_eq!(
        h.with_controller(|c| c.writes_of("tRivetGun") + c.writes_of("tWeldGun1") + c.writes_of("tFixed")),
        0
    );
    assert_eq!(value(&h).to_string(), NOMINAL);
    h.stop().await;
}

#[tokio::test]
async fn bounds_are_measured_from_the_controllers_current_value() {
    let r = fixture_report().await;
    // The controller's tool is 8 mm off the nominal the calibration used:
    // the change from what the robot has now is far beyond the bounds.
    let off = "[TRUE,[[8,0,370.5],[1,0,0,0]],[7.3,[0,0,130],[1,0,0,0],0,0,0]]";
    let h = vc(ServerConfig::default(), |c| {
        let m = format!("MODULE TcToolData\n  PERS tooldata tRivetGun:={off};\nENDMODULE\n");
        c.load_module(&m).unwrap();
    })
    .await;
    let e = push(&h, &r, "tRivetGun", fast_policy(), "bounds").await;
    let wb = e.report.write_back.as_ref().unwrap();
    assert!(
        matches!(&wb.outcome, WriteBackOutcome::Refused { cause: Cause::OutOfBounds, .. }),
        "{}",
        wb.summary()
    );
    assert_eq!(wb.exit_code(), 3);
    assert_eq!(h.with_controller(|c| c.writes_of("tRivetGun")), 0);
    assert_settled(&h, &e, 0);
    // Allowed explicitly: written, and the controller's own load (7.3 kg) kept.
    let e =
        push(&h, &r, "tRivetGun", WriteBackPolicy { allow_out_of_bounds: true, ..fast_policy() }, "bounds2")
            .await;
    let wb = e.report.write_back.as_ref().unwrap();
    assert!(wb.verified && wb.allow_out_of_bounds, "{}", wb.summary());
    assert!((value(&h).tload.mass - 7.3).abs() < 1e-9);
    h.stop().await;
}

#[tokio::test]
async fn a_full_session_pool_and_an_unwritable_log_write_nothing() {
    let r = fixture_report().await;
    let h = vc(ServerConfig { max_sessions: 1, ..ServerConfig::default() }, |_| {}).await;
    // Another client holds the only session.
    let other =
        RwsClient::new(&h.base_url, Credentials::default(), Format::Xhtml, Duration::from_secs(2)).unwrap();
    other.opmode().await.unwrap();
    let e = push(&h, &r, "tRivetGun", fast_policy(), "cap").await;
    let wb = e.report.write_back.as_ref().unwrap();
    assert!(
        matches!(&wb.outcome, WriteBackOutcome::Refused { cause: Cause::Controller, message } if message.contains("503")),
        "{}",
        wb.summary()
    );
    assert_settled(&h, &e, 1);
    other.logout().await.unwrap();
    // The audit directory is a file: the session stops before any request.
    let file = temp_dir("unwritable").join("not-a-dir");
    std::fs::write(&file, "x").unwrap();
    let req = PushRequest {
        result: toolcal::service::ToolResult::Calibration(Box::new(r.clone())),
        report_bytes: vec![],
        source: "result.json".into(),
        controller: target_of(&h, Dialect::Rws1),
        target: WriteTarget { task: "T_ROB1".into(), module: None, tool: "tRivetGun".into() },
        policy: fast_policy(),
        audit: AuditOptions {
            dir: file,
            durability: toolcal::audit::Durability::Disk,
            command: "push".into(),
            html: false,
        },
        stage_hook: None,
    };
    let err = session::push(req, &Context::default()).await.unwrap_err();
    assert!(err.to_string().contains("nothing was written"), "{err}");
    assert_eq!(h.with_controller(|c| c.writes_of("tRivetGun")), 0);
    assert_eq!(h.sessions(), 0);
    h.stop().await;
}

#[tokio::test]
async fn rws2_writes_under_edit_mastership_and_saves_the_module() {
    let r = fixture_report().await;
    let h = vc(ServerConfig { rws2: true, tls: true, ..ServerConfig::default() }, |_| {}).await;
    let e = push_with(
        &h,
        &r,
        WriteTarget { task: "T_ROB1".into(), module: None, tool: "tRivetGun".into() },
        fast_policy(),
        "rws2",
        Dialect::Rws2,
    )
    .await;
    let wb = e.report.write_back.as_ref().unwrap();
    assert_eq!(wb.outcome, WriteBackOutcome::Verified, "{}", wb.summary());
    assert!(wb.persisted.as_deref().unwrap_or("").contains("HOME/TcToolData.modx"), "{:?}", wb.persisted);
    let saved = h.with_controller(|c| {
        c.file_content("/fileservice/$HOME/TcToolData.modx").map(|b| String::from_utf8_lossy(b).into_owned())
    });
    assert!(saved.unwrap().contains(wb.new.as_ref().unwrap()), "the saved module holds the new value");
    assert_settled(&h, &e, 0);
    h.stop().await;
}

#[tokio::test]
async fn a_session_writes_back_and_the_demo_matches_the_truth() {
    let dir = temp_dir("demo");
    let d = toolcal::sim::demo::run(
        &toolcal::sim::demo::DemoOptions { seed: 7, out_dir: dir.clone() },
        &Context::default(),
    )
    .await
    .unwrap();
    let wb = d.report.write_back.as_ref().unwrap();
    assert!(wb.verified, "{}", wb.summary());
    assert_eq!(d.controller_writes, 1);
    assert!(same_at_controller_precision(
        &ToolData::parse(&d.controller_holds).unwrap(),
        &ToolData::parse(wb.new.as_ref().unwrap()).unwrap()
    ));
    // Against the virtual cell's truth, within the reported uncertainty.
    assert!(d.truth_error.tcp_sigmas < 4.0, "{:?}", d.truth_error);
    assert!(d.truth_error.axis_deg < 0.2, "{:?}", d.truth_error);
    let log = read_log(&std::fs::read(d.report.audit_file.as_ref().unwrap()).unwrap(), true);
    let v = toolcal::audit::check::verify(&log);
    assert!(v.problems.is_empty(), "{:?}", v.problems);
    let html = std::fs::read_to_string(d.report.report_file.as_ref().unwrap()).unwrap();
    assert!(
        html.matches("<svg").count() >= 7 && html.contains("written and verified"),
        "plots and the outcome"
    );
    let module =
        toolcal::rapid::module::parse_module(&std::fs::read_to_string(&d.module_file).unwrap()).unwrap();
    let exported =
        ToolData::from_value(module.find("tRivetGun").unwrap().value.as_ref().unwrap(), "t").unwrap();
    assert!(same_at_controller_precision(&exported, &ToolData::parse(wb.new.as_ref().unwrap()).unwrap()));
}

/// The controller closes a kept-alive connection after N requests, and on
/// RW6 the mastership requested on it goes with it (rws.md §2.3, §19.1).
/// Wherever that boundary falls in the session — before the mastership
/// request, between it and the write, between the write and the persist,
/// during the read-back — the write is verified, the new value is applied
/// once, and nobody is left holding mastership or a session. Only a
/// controller that closes every connection after one or two requests
/// keeps mastership from ever surviving to the write: that is refused by
/// name, with nothing written.
#[tokio::test]
async fn a_write_back_spanning_the_keep_alive_limit_stays_correct() {
    let r = fixture_report().await;
    let span = {
        let h = vc(ServerConfig::default(), |_| {}).await;
        push(&h, &r, "tRivetGun", fast_policy(), "keepalive-span").await;
        let n = h.with_controller(|c| c.requests());
        h.stop().await;
        n as usize
    };
    let mut lost_and_regained = 0;
    for n in 1..=span + 1 {
        let config = ServerConfig {
            keep_alive_requests: n,
            mastership_follows_connection: true,
            ..ServerConfig::default()
        };
        let h = vc(config, |_| {}).await;
        let e = push(&h, &r, "tRivetGun", fast_policy(), &format!("keepalive{n}")).await;
        let wb = e.report.write_back.as_ref().unwrap();
        assert_settled(&h, &e, 0);
        if n <= 2 {
            assert!(
                matches!(&wb.outcome, WriteBackOutcome::Refused { cause: Cause::ControllerState, message } if message.contains("lost")),
                "N = {n}: {}",
                wb.summary()
            );
            assert_eq!(h.with_controller(|c| c.writes_of("tRivetGun")), 0, "N = {n}");
        } else {
            assert_eq!(wb.outcome, WriteBackOutcome::Verified, "N = {n}: {}", wb.summary());
            assert_eq!(h.with_controller(|c| c.writes_of("tRivetGun")), 1, "N = {n}: applied once");
        }
        let bytes = std::fs::read(e.report.audit_file.as_ref().unwrap()).unwrap();
        let requests = read_log(&bytes, true)
            .json_on("/rws/exchange")
            .iter()
            .filter(|x| x["path"].as_str().is_some_and(|p| p.contains("mastership/rapid?action=request")))
            .count();
        if n > 2 && requests > 1 {
            lost_and_regained += 1;
        }
        h.stop().await;
    }
    // The boundary did fall between a grant and the write, and the loss
    // was seen and mended there.
    assert!(lost_and_regained > 0, "no N put the connection's end inside the mastership span");
}
