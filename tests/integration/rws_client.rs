//! The RWS client against the virtual controller on port 0:
//! XHTML and JSON, authentication, sessions, mastership, refusals; plus raw
//! HTTP checks of the virtual controller's wire format.

use std::time::Duration;
use toolcal::rws::client::{Credentials, Format, RwsClient, RwsError};
use toolcal::rws::error::READ_TRIES;
use toolcal::rws::wire::Coordinate;
use toolcal::virtual_controller::controller::{Holder, OpMode};
use toolcal::virtual_controller::{Controller, Handle, ServerConfig, DEFAULT_MODULES};

async fn start(config: ServerConfig) -> Handle {
    Handle::start(Controller::new("IRB4400-toolcal", &DEFAULT_MODULES).unwrap(), config).await.unwrap()
}

fn client(h: &Handle, format: Format, password: &str) -> RwsClient {
    let creds = Credentials { user: "Default User".into(), password: password.into() };
    RwsClient::new(&h.base_url, creds, format, Duration::from_secs(5)).unwrap()
}

#[tokio::test]
async fn flange_pose_in_xhtml_and_json() {
    let h = start(ServerConfig::default()).await;
    for f in [Format::Xhtml, Format::Json] {
        let c = client(&h, f, "robotics");
        let r = c.robtarget("ROB_1", "tool0", "wobj0", Coordinate::Base).await.unwrap();
        let e = r.euler();
        assert!((e.xyz_mm[0] - 1150.8).abs() < 1e-3 && (e.xyz_mm[2] - 1324.9).abs() < 1e-3, "{e:?}");
        assert!((e.ezyx_deg[1] - 90.0).abs() < 1e-4, "{e:?}");
        // The calibrated tool's TCP, through the same resource.
        let t = c.robtarget("ROB_1", "tRivetGun", "wobj0", Coordinate::World).await.unwrap();
        assert!((t.position_mm[0] - (1150.8 + 370.5)).abs() < 1e-3, "{t:?}");
        // The joints are the arm's: through the IRB 4400/60 kinematics they
        // give the flange pose just read, to the 7 digits RWS prints.
        let j = c.jointtarget("ROB_1").await.unwrap();
        let fk = toolcal::kinematics::Arm::irb4400_60().base_from_flange(&j.robax_deg.map(f64::to_radians));
        let flange = r.to_iso();
        assert!((fk.translation.vector - flange.translation.vector).norm() < 0.01, "{j:?}");
        assert!(fk.rotation.angle_to(&flange.rotation) < 1e-5, "{j:?}");
        assert_eq!(c.opmode().await.unwrap(), "AUTO");
        assert_eq!(c.ctrlstate().await.unwrap(), "motoron");
        assert_eq!(c.execution().await.unwrap(), "stopped");
        assert_eq!(c.system().await.unwrap().field("name"), Some("IRB4400-toolcal"));
        c.logout().await.unwrap();
    }
    assert_eq!(h.sessions(), 0, "logout frees the sessions");
    h.stop().await;
}

/// Identity, mechanical unit, tasks and the speed override, in XHTML and
/// JSON.
#[tokio::test]
async fn controller_resources_in_xhtml_and_json() {
    let h = start(ServerConfig::default()).await;
    for (k, f) in [(0u8, Format::Xhtml), (1, Format::Json)] {
        let c = client(&h, f, "robotics");
        let id = c.controller_identity().await.unwrap();
        assert_eq!(
            (id.field("ctrl-name"), id.field("ctrl-type")),
            (Some("IRB4400-toolcal"), Some("Virtual Controller"))
        );
        let st = c.mechunit("ROB_1", false).await.unwrap();
        assert_eq!((st.field("task-name"), st.field("axes")), (Some("T_ROB1"), Some("6")));
        let dy = c.mechunit("ROB_1", true).await.unwrap();
        assert_eq!(dy.field("tool-name"), Some("tool0"));
        let e = c.mechunit("ROB_2", true).await.unwrap_err();
        assert!(matches!(e, RwsError::Controller { http_status: 400, .. }), "{e}");
        let tasks = c.tasks().await.unwrap();
        assert_eq!(tasks.len(), 1);
        assert_eq!((tasks[0].field("name"), tasks[0].field("motiontask")), (Some("T_ROB1"), Some("TRUE")));
        c.set_speedratio(40 + k).await.unwrap();
        assert_eq!(c.speedratio().await.unwrap(), 40 + k);
        let e = c.set_speedratio(101).await.unwrap_err();
        assert!(matches!(e, RwsError::Controller { http_status: 400, .. }), "{e}");
        assert_eq!(c.speedratio().await.unwrap(), 40 + k, "a refused write changes nothing");
        c.logout().await.unwrap();
    }
    h.stop().await;
}

/// The tool changer's signals: read, set (outputs only, in range), refused
/// with the controller's codes, and watched — pushed on a subscription and
/// polled when the group is refused.
#[tokio::test]
async fn signals_read_set_and_watched() {
    let h = start(ServerConfig::default()).await;
    let locked = "Local/IO_TC/diToolLocked";
    let locked_res = "/rw/iosystem/signals/Local/IO_TC/diToolLocked;state";
    for (k, f) in [(0u64, Format::Xhtml), (1, Format::Json)] {
        let c = client(&h, f, "robotics");
        assert_eq!(c.signal(locked).await.unwrap(), "1");
        assert_eq!(c.signal("Local/IO_TC/giToolId").await.unwrap(), "1");
        c.set_signal("Local/IO_TC/doToolUnlock", 1 - k).await.unwrap();
        assert_eq!(c.signal("Local/IO_TC/doToolUnlock").await.unwrap(), (1 - k).to_string());
        for (sig, v) in
            [(locked, 0), ("Local/IO_TC/doToolUnlock", 2), ("Local/IO_TC/nothere", 1), ("doToolUnlock", 1)]
        {
            let e = c.set_signal(sig, v).await.unwrap_err();
            assert!(matches!(e, RwsError::Controller { http_status: 400, .. }), "{sig}={v}: {e}");
        }
        let e = c.signal("Local/IO_TC/nothere").await.unwrap_err();
        assert!(matches!(e, RwsError::Controller { http_status: 400, .. }), "{e}");
        // Pushed: the changer unlocks the tool; the watch on the socket sees it.
        let mut w = c.watch(&[locked_res], Duration::from_millis(5)).await.unwrap();
        assert_eq!(w.polling_because(), None);
        h.with_controller(|vc| vc.set_input(locked, 0).unwrap());
        let ev = within(w.next()).await.expect("a signal event").unwrap();
        assert_eq!(
            (ev[0].class.as_str(), ev[0].value.as_deref()),
            ("ios-signalstate-ev", Some("0")),
            "{ev:?}"
        );
        w.close().await.unwrap();
        // Polled: with both groups taken the watch polls and still sees it.
        let g1 = c.subscribe(&[locked_res]).await.unwrap();
        let g2 = c.subscribe(&[locked_res]).await.unwrap();
        let mut p = c.watch(&[locked_res], Duration::from_millis(5)).await.unwrap();
        assert!(p.polling_because().is_some());
        h.with_controller(|vc| vc.set_input(locked, 1).unwrap());
        let ev = within(p.next()).await.expect("a polled signal").unwrap();
        assert_eq!(ev[0].value.as_deref(), Some("1"));
        for s in [g1, g2] {
            c.unsubscribe(s).await.unwrap();
        }
        p.close().await.unwrap();
        c.logout().await.unwrap();
    }
    assert!(h.with_controller(|vc| vc.set_input("Local/IO_TC/giToolId", 16)).is_err(), "4-bit group");
    h.stop().await;
}

/// RAPID start/stop/resetpp and motors on/off with their refusals, and the
/// execution and controller-state changes pushed to a watch.
#[tokio::test]
async fn execution_and_motors_with_pushed_changes() {
    let h = start(ServerConfig::default()).await;
    let exec_state =
        |e: &RwsError| matches!(e, RwsError::Controller { http_status: 400, code: -1073442809, .. });
    for f in [Format::Xhtml, Format::Json] {
        let c = client(&h, f, "robotics");
        let mut w = c
            .watch(&["/rw/rapid/execution;ctrlexecstate", "/rw/panel/ctrlstate"], Duration::from_millis(5))
            .await
            .unwrap();
        assert_eq!(w.polling_because(), None);
        c.start_rapid(true).await.unwrap();
        assert_eq!(c.execution().await.unwrap(), "running");
        let ev = within(w.next()).await.expect("execution event").unwrap();
        assert_eq!(
            (ev[0].class.as_str(), ev[0].value.as_deref()),
            ("rap-ctrlexecstate-ev", Some("running")),
            "{ev:?}"
        );
        let e = c.start_rapid(true).await.unwrap_err();
        assert!(exec_state(&e), "already running: {e}");
        assert!(exec_state(&c.reset_pp().await.unwrap_err()), "resetpp while running");
        // Motors off stops the program; both changes are pushed.
        c.set_motors(false).await.unwrap();
        assert_eq!(
            (c.ctrlstate().await.unwrap().as_str(), c.execution().await.unwrap().as_str()),
            ("motoroff", "stopped")
        );
        let mut seen = Vec::new();
        while seen.len() < 2 {
            seen.extend(within(w.next()).await.expect("motors and execution events").unwrap());
        }
        let values: Vec<_> = seen.iter().map(|e| e.value.clone().unwrap_or_default()).collect();
        assert!(
            values.contains(&"motoroff".to_string()) && values.contains(&"stopped".to_string()),
            "{seen:?}"
        );
        assert!(exec_state(&c.start_rapid(false).await.unwrap_err()), "motors off");
        c.set_motors(true).await.unwrap();
        c.reset_pp().await.unwrap();
        c.stop_rapid().await.unwrap();
        w.close().await.unwrap();
        c.logout().await.unwrap();
    }
    // The key switch to manual: pushed, and it switches the motors off.
    let c = client(&h, Format::Xhtml, "robotics");
    let mut w =
        c.watch(&["/rw/panel/opmode", "/rw/panel/ctrlstate"], Duration::from_millis(5)).await.unwrap();
    h.with_controller(|vc| vc.set_opmode(OpMode::Manr));
    let mut seen = Vec::new();
    while seen.len() < 2 {
        seen.extend(within(w.next()).await.expect("opmode and motors events").unwrap());
    }
    assert!(
        seen.iter().any(|e| e.class == "pnl-opmode-ev" && e.value.as_deref() == Some("MANR")),
        "{seen:?}"
    );
    assert!(seen.iter().any(|e| e.value.as_deref() == Some("motoroff")), "{seen:?}");
    w.close().await.unwrap();
    // Manual mode: no remote motors-on, no remote start.
    let e = c.set_motors(true).await.unwrap_err();
    assert!(
        matches!(e, RwsError::Controller { http_status: 400, name: Some("SYS_CTRL_E_REJECT"), .. }),
        "{e}"
    );
    let e = c.start_rapid(true).await.unwrap_err();
    assert!(
        matches!(e, RwsError::Controller { http_status: 403, name: Some("SYS_CTRL_E_REJECT"), .. }),
        "manual mode without RMMP: {e}"
    );
    assert!(!h.with_controller(|vc| vc.running), "RAPID not started remotely in manual mode");
    c.logout().await.unwrap();
    h.stop().await;
}

#[tokio::test]
async fn symbols_read_write_and_refusals() {
    let h = start(ServerConfig::default()).await;
    let c = client(&h, Format::Json, "robotics");
    let v = c.symbol_value("T_ROB1", Some("TcToolData"), "tRivetGun").await.unwrap();
    assert_eq!(v, "[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]");
    let new = "[TRUE,[[-0.600342,-0.677263,370.94],[0.999953,-0.00974629,-5.75518E-05,-5.60944E-07]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
    c.with_mastership("rapid", || c.set_symbol("T_ROB1", Some("TcToolData"), "tRivetGun", new))
        .await
        .unwrap();
    assert_eq!(c.symbol_value("T_ROB1", None, "tRivetGun").await.unwrap(), new, "read-back, module omitted");
    assert!(!c.mastership("rapid").await.unwrap().held_by_me, "released");
    // A value of the wrong type, a CONST, an unknown symbol.
    let e = c.set_symbol("T_ROB1", None, "tRivetGun", "[TRUE,[[0,0]]]").await.unwrap_err();
    assert!(
        matches!(e, RwsError::Controller { http_status: 400, name: Some("SYS_CTRL_E_INVALIDARG"), .. }),
        "{e}"
    );
    let e = c.set_symbol("T_ROB1", Some("TcExchange"), "tcTimeout", "1").await.unwrap_err();
    assert!(matches!(e, RwsError::Controller { http_status: 400, .. }), "{e}");
    let e = c.symbol_value("T_ROB1", None, "tNope").await.unwrap_err();
    assert!(
        matches!(e, RwsError::Controller { http_status: 404, name: Some("SYS_CTRL_E_NO_SUCH_SYMBOL"), .. }),
        "{e}"
    );
    h.stop().await;
}

#[tokio::test]
async fn mastership_held_and_manual_mode() {
    let h = start(ServerConfig::default()).await;
    let c = client(&h, Format::Xhtml, "robotics");
    h.with_controller(|vc| vc.mastership.insert("rapid".into(), Holder::Pendant));
    let e = c.set_symbol("T_ROB1", None, "tcRequest", "5").await.unwrap_err();
    assert!(
        matches!(e, RwsError::Controller { http_status: 403, name: Some("SYS_CTRL_E_RESOURCE_HELD"), .. }),
        "{e}"
    );
    let e = c.with_mastership("rapid", || async { Ok(()) }).await.unwrap_err();
    assert!(matches!(e, RwsError::Controller { http_status: 403, .. }));
    assert_eq!(c.mastership("rapid").await.unwrap().mastership, "local");
    h.with_controller(|vc| {
        vc.mastership.clear();
        vc.opmode = OpMode::Manr;
    });
    let e = c.set_symbol("T_ROB1", None, "tcRequest", "5").await.unwrap_err();
    assert!(
        matches!(e, RwsError::Controller { http_status: 403, name: Some("SYS_CTRL_E_REJECT"), .. }),
        "{e}"
    );
    // Mastership is released on the error path of the guarded closure.
    h.with_controller(|vc| vc.opmode = OpMode::Auto);
    let r: Result<(), RwsError> =
        c.with_mastership("rapid", || async { Err(RwsError::Http { path: "/x".into(), status: 500 }) }).await;
    assert!(matches!(r, Err(RwsError::Http { status: 500, .. })), "the closure's own error: {r:?}");
    assert_eq!(h.with_controller(|vc| vc.mastership.get("rapid").copied()), None);
    h.stop().await;
}

#[tokio::test]
async fn authentication_and_session_cap() {
    let h = start(ServerConfig { max_sessions: 2, ..ServerConfig::default() }).await;
    let bad = client(&h, Format::Xhtml, "wrong-password-123");
    let e = bad.opmode().await.unwrap_err();
    assert!(matches!(e, RwsError::Auth { status: 401, .. }), "{e}");
    assert!(!format!("{e} {e:?} {bad:?}").contains("wrong-password-123"), "credentials never appear");
    let a = client(&h, Format::Xhtml, "robotics");
    let b = client(&h, Format::Xhtml, "robotics");
    a.opmode().await.unwrap();
    b.opmode().await.unwrap();
    let third = client(&h, Format::Xhtml, "robotics");
    let e = third.opmode().await.unwrap_err();
    assert!(matches!(e, RwsError::Http { status: 503, .. }), "{e}");
    a.logout().await.unwrap();
    third.opmode().await.unwrap();
    h.stop().await;
}

/// The virtual controller's wire format, checked without the client.
#[tokio::test]
async fn raw_http_wire_format() {
    let h = start(ServerConfig::default()).await;
    let http = reqwest::Client::builder().cookie_store(true).build().unwrap();
    let url = format!("{}/rw/panel/opmode?json=1", h.base_url);
    let r = http.get(&url).send().await.unwrap();
    assert_eq!(r.status(), 401);
    let www = r.headers()["www-authenticate"].to_str().unwrap().to_string();
    for want in [
        "Digest realm=\"validusers@robapi.abb\"",
        "qop=\"auth\"",
        "algorithm=\"MD5\"",
        "opaque=\"799d5\"",
        "nonce=\"",
    ] {
        assert!(www.contains(want), "{www}");
    }
    let ch = toolcal::rws::digest::parse_challenge(&www).unwrap();
    let auth = toolcal::rws::digest::authorization(
        &ch,
        "Default User",
        "robotics",
        "GET",
        "/rw/panel/opmode?json=1",
        1,
        "0a4f113b",
    );
    let r = http.get(&url).header("authorization", auth).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/json");
    let cookies: Vec<String> =
        r.headers().get_all("set-cookie").iter().map(|v| v.to_str().unwrap().to_string()).collect();
    assert!(
        cookies.iter().any(|c| c.starts_with("-http-session-=") && c.contains("::http.session::")),
        "{cookies:?}"
    );
    assert!(cookies.iter().any(|c| c.starts_with("ABBCX=")), "{cookies:?}");
    let v: serde_json::Value = serde_json::from_str(&r.text().await.unwrap()).unwrap();
    assert_eq!(v["_embedded"]["_state"][0]["_type"], "pnl-opmode");
    assert_eq!(v["_embedded"]["_state"][0]["opmode"], "AUTO");
    // Later requests ride on the cookies; a write answers 204 with no body.
    let r = http
        .post(format!("{}/rw/rapid/symbol/data/RAPID/T_ROB1/tcRequest?action=set", h.base_url))
        .header("content-type", "application/x-www-form-urlencoded")
        .body("value=7")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    assert!(r.text().await.unwrap().is_empty());
    // XHTML by default, with the documented classes.
    let r =
        http.get(format!("{}/rw/rapid/symbol/data/RAPID/T_ROB1/tcRequest", h.base_url)).send().await.unwrap();
    let body = r.text().await.unwrap();
    assert!(body.contains("<li class=\"rap-data\" title=\"RAPID/T_ROB1/TcExchange/tcRequest\"><span class=\"value\">7</span>"), "{body}");
    // An unknown resource: 404 with a div.status.
    let r = http.get(format!("{}/rw/nothing", h.base_url)).send().await.unwrap();
    assert_eq!(r.status(), 404);
    assert!(r
        .text()
        .await
        .unwrap()
        .contains("<div class=\"status\"><span class=\"code\">-1073414146</span>"));
    // Hostile paths never panic the server.
    for p in [
        "/rw/rapid/symbol/data/RAPID/../../etc/passwd",
        "/rw/%ff%fe",
        "/rw/motionsystem/mechunits/ROB_1/robtarget?coordinate=%00",
        "/rw/rapid/symbol/data/RAPID/T_ROB1/a/b/c/d",
    ] {
        let r = http.get(format!("{}{p}", h.base_url)).send().await.unwrap();
        assert!(r.status().is_client_error(), "{p}: {}", r.status());
    }
    h.stop().await;
}

use toolcal::virtual_controller::controller::{Fault, FaultRule, Method};

fn rule(path: &str, method: Option<Method>, fault: Fault, remaining: Option<u32>) -> FaultRule {
    FaultRule { path_contains: path.into(), method, fault, probability: 1.0, remaining }
}

/// Each injected fault ends in a typed error or a recovered success —
/// never a half-applied write reported as success.
#[tokio::test]
async fn injected_faults() {
    let h = start(ServerConfig::default()).await;
    let c = client(&h, Format::Xhtml, "robotics");
    c.opmode().await.unwrap();
    // A write whose answer is lost after it was applied: an error, and the
    // read-back shows what happened.
    h.with_controller(|vc| vc.faults.push(rule("tcRequest", Some(Method::Post), Fault::DropAfter, Some(1))));
    let e = c.set_symbol("T_ROB1", None, "tcRequest", "41").await.unwrap_err();
    assert!(matches!(e, RwsError::Transport { .. }), "{e}");
    assert_eq!(c.symbol_value("T_ROB1", None, "tcRequest").await.unwrap(), "41");
    let posts = c.take_exchanges().iter().filter(|x| x.method == "POST").count();
    assert_eq!(posts, 1, "a write is never retried");
    // A dropped GET is retried; a dropped write before applying is not applied.
    h.with_controller(|vc| vc.faults.push(rule("opmode", None, Fault::DropBefore, Some(1))));
    assert_eq!(c.opmode().await.unwrap(), "AUTO");
    h.with_controller(|vc| vc.faults.push(rule("tcRequest", Some(Method::Post), Fault::DropBefore, Some(1))));
    let e = c.set_symbol("T_ROB1", None, "tcRequest", "42").await.unwrap_err();
    assert!(matches!(e, RwsError::Transport { .. }), "the connection dropped: {e}");
    assert_eq!(c.symbol_value("T_ROB1", None, "tcRequest").await.unwrap(), "41");
    // One truncated, malformed or 5xx answer to a read is asked again
    // (the client's one rule); one that persists through every try is a
    // typed error.
    for fault in [Fault::Truncated, Fault::Malformed, Fault::Status(500)] {
        h.with_controller(|vc| vc.faults.push(rule("robtarget", None, fault, Some(1))));
        c.robtarget("ROB_1", "tool0", "wobj0", Coordinate::Base).await.unwrap();
        assert!(h
            .with_controller(|vc| std::mem::take(&mut vc.faults))
            .iter()
            .all(|r| r.remaining == Some(0)));
    }
    let tries = Some(READ_TRIES as _);
    h.with_controller(|vc| vc.faults.push(rule("robtarget", None, Fault::Truncated, tries)));
    assert!(matches!(
        c.robtarget("ROB_1", "tool0", "wobj0", Coordinate::Base).await.unwrap_err(),
        RwsError::Wire { .. }
    ));
    h.with_controller(|vc| vc.faults.push(rule("robtarget", None, Fault::Malformed, tries)));
    assert!(matches!(
        c.robtarget("ROB_1", "tool0", "wobj0", Coordinate::Base).await.unwrap_err(),
        RwsError::Wire { .. }
    ));
    h.with_controller(|vc| vc.faults.push(rule("robtarget", None, Fault::Status(500), tries)));
    let e = c.robtarget("ROB_1", "tool0", "wobj0", Coordinate::Base).await.unwrap_err();
    assert!(matches!(e, RwsError::Controller { http_status: 500, .. }), "{e}");
    // A controller restart invalidates the session: the client logs in again.
    h.with_controller(|vc| vc.faults.push(rule("execution", None, Fault::Restart, Some(1))));
    assert_eq!(c.execution().await.unwrap(), "stopped");
    // Mastership taken by the pendant just before a write.
    h.with_controller(|vc| {
        vc.faults.push(rule("tcReply", Some(Method::Post), Fault::MastershipTaken, Some(1)))
    });
    let e = c.set_symbol("T_ROB1", None, "tcReply", "1").await.unwrap_err();
    assert!(
        matches!(e, RwsError::Controller { http_status: 403, name: Some("SYS_CTRL_E_RESOURCE_HELD"), .. }),
        "{e}"
    );
    h.with_controller(|vc| vc.mastership.clear());
    // Slow drip still arrives; latency beyond the timeout is a transport error.
    h.with_controller(|vc| vc.faults.push(rule("jointtarget", None, Fault::SlowDrip(2), Some(1))));
    let axis5 = h.with_controller(|vc| vc.joints()[4].to_degrees());
    assert!((c.jointtarget("ROB_1").await.unwrap().robax_deg[4] - axis5).abs() < 1e-4);
    let quick =
        RwsClient::new(&h.base_url, Credentials::default(), Format::Xhtml, Duration::from_millis(150))
            .unwrap();
    quick.opmode().await.unwrap();
    h.with_controller(|vc| vc.faults.push(rule("ctrlstate", None, Fault::Latency(400), None)));
    let e = quick.ctrlstate().await.unwrap_err();
    assert!(matches!(e, RwsError::Transport { .. }), "{e}");
    h.stop().await;
}

/// Probabilistic faults are deterministic under a seed.
#[tokio::test]
async fn faults_are_deterministic_under_a_seed() {
    let mut runs = Vec::new();
    for _ in 0..2 {
        let h = start(ServerConfig::default()).await;
        h.with_controller(|vc| {
            vc.seed_faults(42);
            vc.faults.push(FaultRule {
                path_contains: "opmode".into(),
                method: None,
                fault: Fault::Status(503),
                // Each read is tried three times: a call fails about half
                // the time.
                probability: 0.8,
                remaining: None,
            });
        });
        let c = client(&h, Format::Json, "robotics");
        let mut outcomes = Vec::new();
        for _ in 0..20 {
            outcomes.push(c.opmode().await.is_ok());
        }
        runs.push(outcomes);
        h.stop().await;
    }
    assert_eq!(runs[0], runs[1]);
    assert!(runs[0].iter().any(|x| *x) && runs[0].iter().any(|x| !*x));
}

/// A written tool persists into the module text; modules upload and load
/// through the file service (the `rapid/` modules among them); RMMP in
/// manual mode follows the pendant's policy.
#[tokio::test]
async fn syncpers_files_modules_and_rmmp() {
    use toolcal::virtual_controller::controller::RmmpPolicy;
    let h = start(ServerConfig::default()).await;
    let c = client(&h, Format::Xhtml, "robotics");
    let new = "[TRUE,[[1,2,370.9],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
    c.set_symbol("T_ROB1", Some("TcToolData"), "tRivetGun", new).await.unwrap();
    assert!(!c.module_text("T_ROB1", "TcToolData").await.unwrap().contains(new), "not yet in the text");
    c.set_syncpers("T_ROB1", "TcToolData").await.unwrap();
    let text = c.module_text("T_ROB1", "TcToolData").await.unwrap();
    let original = include_str!("../../rapid/TcToolData.mod");
    assert_eq!(
        text,
        original.replacen("[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]", new, 1),
        "only the value changed"
    );
    let p = c.symbol_properties("T_ROB1", None, "tRivetGun").await.unwrap();
    assert_eq!(
        (p.field("symtyp"), p.field("dattyp"), p.field("ro")),
        (Some("per"), Some("tooldata"), Some("FALSE"))
    );
    let p = c.symbol_properties("T_ROB1", None, "tcTimeout").await.unwrap();
    assert_eq!(p.field("symtyp"), Some("con"));
    let mods = c.modules("T_ROB1").await.unwrap();
    assert!(
        mods.iter().any(|(n, t)| n == "TcExchange" && t == "ProgMod")
            && mods.iter().any(|(n, t)| n == "BASE" && t == "SysMod"),
        "{mods:?}"
    );
    // The robot-side modules of rapid/ load through the file service.
    c.upload("$HOME/TcExchange.mod", include_str!("../../rapid/TcExchange.mod")).await.unwrap();
    let e = c.loadmod("T_ROB1", "$HOME/TcExchange.mod", false).await.unwrap_err();
    assert!(matches!(e, RwsError::Controller { name: Some("SYS_CTRL_E_MOD_AMBNAME"), .. }), "{e}");
    c.loadmod("T_ROB1", "$HOME/TcExchange.mod", true).await.unwrap();
    c.upload("$HOME/Extra.mod", "MODULE Extra\n  PERS num nExtra:=3;\nENDMODULE\n").await.unwrap();
    c.loadmod("T_ROB1", "$home/Extra.mod", false).await.unwrap();
    assert_eq!(c.symbol_value("T_ROB1", Some("Extra"), "nExtra").await.unwrap(), "3");
    c.unloadmod("T_ROB1", "Extra").await.unwrap();
    let e = c.symbol_value("T_ROB1", None, "nExtra").await.unwrap_err();
    assert!(
        matches!(e, RwsError::Controller { http_status: 404, name: Some("SYS_CTRL_E_NO_SUCH_SYMBOL"), .. }),
        "unloaded, no such symbol: {e}"
    );
    let e = c.loadmod("T_ROB1", "$HOME/missing.mod", false).await.unwrap_err();
    assert!(matches!(e, RwsError::Controller { name: Some("SYS_CTRL_E_FILE_NOT_FOUND"), .. }), "{e}");
    c.upload("$HOME/Bad.mod", "MODULE Bad\n  PROC x()\nENDMODULE\n").await.unwrap();
    assert!(c
        .loadmod("T_ROB1", "$HOME/Bad.mod", false)
        .await
        .unwrap_err()
        .to_string()
        .contains("PROC without ENDPROC"));
    assert!(c.upload("$HOME/../../etc/x", "x").await.is_err(), "no path escapes");
    // Manual mode: a write needs RMMP; the pendant grants, denies or never answers.
    h.with_controller(|vc| vc.opmode = OpMode::Manr);
    let before = c.symbol_value("T_ROB1", None, "tcRequest").await.unwrap();
    let e = c.set_symbol("T_ROB1", None, "tcRequest", "9").await.unwrap_err();
    assert!(matches!(e, RwsError::Controller { .. }), "no RMMP, no write: {e}");
    assert_eq!(c.symbol_value("T_ROB1", None, "tcRequest").await.unwrap(), before);
    h.with_controller(|vc| vc.rmmp_policy = RmmpPolicy::Deny);
    assert_eq!(c.request_rmmp(3, Duration::from_millis(1)).await.unwrap(), "DENIED");
    h.with_controller(|vc| vc.rmmp_policy = RmmpPolicy::Pending);
    assert_eq!(c.request_rmmp(3, Duration::from_millis(1)).await.unwrap(), "PENDING");
    h.with_controller(|vc| vc.rmmp_policy = RmmpPolicy::Grant);
    assert_eq!(c.request_rmmp(3, Duration::from_millis(1)).await.unwrap(), "GRANTED");
    c.set_symbol("T_ROB1", None, "tcRequest", "9").await.unwrap();
    c.logout().await.unwrap();
    assert!(h.with_controller(|vc| vc.rmmp.is_empty()), "logout drops RMMP");
    h.stop().await;
}

/// The controller's TCP service and toolcal's pivot solver agree
/// (independent formulations of the same least squares).
#[tokio::test]
async fn controller_tcp_service_cross_checks_the_pivot() {
    let h = start(ServerConfig::default()).await;
    let c = client(&h, Format::Json, "robotics");
    let text =
        std::fs::read_to_string(format!("{}/fixtures/pivot/poses.txt", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let poses = toolcal::calibration::pivot::parse_poses(&text).unwrap();
    let ours = toolcal::calibration::pivot::solve_pivot(&poses).unwrap();
    let flange: Vec<_> = poses.iter().map(|p| p.base_from_flange).collect();
    let theirs = c.calib_tcp("T_ROB1", &flange, 1.0).await.unwrap();
    for (k, f) in ["x", "y", "z"].iter().enumerate() {
        let v: f64 = theirs.field(f).unwrap().parse().unwrap();
        assert!(
            (v - ours.tcp_in_flange[k]).abs() < 0.01,
            "{f}: controller {v} vs toolcal {}",
            ours.tcp_in_flange[k]
        );
    }
    let e = c.calib_tcp("T_ROB1", &flange[..3], 1.0).await.unwrap_err();
    assert!(matches!(e, RwsError::Controller { http_status: 400, .. }), "{e}");
    h.stop().await;
}

/// rws.md §9: a subscription group's WebSocket notifies a PERS change made by
/// another client; groups are per session, capped at two, and end on DELETE.
async fn within<T>(f: impl std::future::Future<Output = T>) -> Result<T, tokio::time::error::Elapsed> {
    tokio::time::timeout(Duration::from_secs(5), f).await
}

/// `RwsClient::watch`: on a subscription while there is one, polling when
/// the controller refuses a group, and across a controller restart that
/// drops the socket — no change is lost on the way.
#[tokio::test]
async fn watch_falls_back_to_polling_and_loses_nothing() {
    let h = start(ServerConfig::default()).await;
    let tool = "/rw/rapid/symbol/data/RAPID/T_ROB1/TcToolData/tRivetGun;value";
    let request = "/rw/rapid/symbol/data/RAPID/T_ROB1/TcExchange/tcRequest;value";
    let writer = client(&h, Format::Json, "robotics");
    let write = |symbol: &'static str, module: &'static str, value: String| {
        let writer = &writer;
        async move {
            writer
                .with_mastership("rapid", || writer.set_symbol("T_ROB1", Some(module), symbol, &value))
                .await
                .unwrap()
        }
    };
    let tool_value = |z: u32| format!("[TRUE,[[0,0,{z}],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]");

    for (k, format) in [(0, Format::Xhtml), (10, Format::Json)] {
        // Two groups taken: the third watch polls, and says why.
        let watcher = client(&h, format, "robotics");
        let g1 = watcher.subscribe(&[tool]).await.unwrap();
        let g2 = watcher.subscribe(&[tool]).await.unwrap();
        let mut polled = watcher.watch(&[tool, request], Duration::from_millis(5)).await.unwrap();
        assert!(
            polled.polling_because().is_some_and(|w| w.contains("503")),
            "{:?}",
            polled.polling_because()
        );
        write("tRivetGun", "TcToolData", tool_value(401 + k)).await;
        let ev = within(polled.next()).await.expect("a polled change").unwrap();
        assert_eq!(ev.len(), 1, "only the changed resource: {ev:?}");
        assert_eq!((ev[0].class.as_str(), ev[0].resource.as_str()), ("rap-value-ev", tool));
        assert_eq!(ev[0].value.as_deref(), Some(tool_value(401 + k).as_str()));
        write("tcRequest", "TcExchange", (5 + k).to_string()).await;
        let ev = within(polled.next()).await.expect("a polled change").unwrap();
        assert_eq!(
            (ev[0].resource.as_str(), ev[0].value.as_deref()),
            (request, Some((5 + k).to_string().as_str()))
        );
        polled.close().await.unwrap();
        watcher.unsubscribe(g1).await.unwrap();
        watcher.unsubscribe(g2).await.unwrap();

        // With a free group it subscribes; a restart drops the socket, the
        // watch turns to polling and still reports the write made meanwhile.
        let mut live = watcher.watch(&[tool], Duration::from_millis(5)).await.unwrap();
        assert_eq!(live.polling_because(), None);
        write("tRivetGun", "TcToolData", tool_value(402 + k)).await;
        let ev = within(live.next()).await.expect("a pushed change").unwrap();
        assert_eq!(ev[0].value.as_deref(), Some(tool_value(402 + k).as_str()));
        h.with_controller(|vc| vc.faults.push(rule("panel/opmode", None, Fault::Restart, Some(1))));
        writer.opmode().await.unwrap(); // the restart; the writer logs in again
        write("tRivetGun", "TcToolData", tool_value(403 + k)).await;
        let ev = within(live.next()).await.expect("the change across the restart").unwrap();
        assert_eq!(ev[0].value.as_deref(), Some(tool_value(403 + k).as_str()));
        assert!(live.polling_because().is_some(), "the socket is gone");
        assert_eq!(live.values(), [tool_value(403 + k)]);
        live.close().await.unwrap();
        watcher.logout().await.unwrap();
    }
    // Refusals before anything starts: an unsupported resource, an unknown symbol.
    let e = writer.watch(&["/rw/iosystem/signals/di1;state"], Duration::from_millis(5)).await.unwrap_err();
    assert!(matches!(e, RwsError::Unsupported { .. }), "{e}");
    let e = writer
        .watch(&["/rw/rapid/symbol/data/RAPID/T_ROB1/nothere;value"], Duration::from_millis(5))
        .await
        .unwrap_err();
    assert!(matches!(e, RwsError::Controller { .. }), "{e}");
    writer.logout().await.unwrap();
    assert_eq!(h.sessions(), 0);
    h.stop().await;
}

#[tokio::test]
async fn subscription_notifies_tooldata_changes() {
    let h = start(ServerConfig::default()).await;
    let watcher = client(&h, Format::Xhtml, "robotics");
    let writer = client(&h, Format::Json, "robotics");
    let resource = "/rw/rapid/symbol/data/RAPID/T_ROB1/TcToolData/tRivetGun;value";
    let mut sub = watcher.subscribe(&[resource]).await.unwrap();
    let new = "[TRUE,[[0,0,371],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
    writer
        .with_mastership("rapid", || writer.set_symbol("T_ROB1", Some("TcToolData"), "tRivetGun", new))
        .await
        .unwrap();
    let events =
        tokio::time::timeout(Duration::from_secs(5), sub.next()).await.expect("an event").unwrap().unwrap();
    assert_eq!(events.len(), 1, "{events:?}");
    assert_eq!(events[0].class, "rap-value-ev");
    assert_eq!(events[0].resource, resource);
    assert_eq!(events[0].value.as_deref(), Some(new));

    // A write to another symbol is not notified on this group: the next
    // event is the later write to tRivetGun, not the tcRequest one.
    let newer = "[TRUE,[[0,0,372],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
    writer
        .with_mastership("rapid", || async {
            writer.set_symbol("T_ROB1", Some("TcExchange"), "tcRequest", "1").await?;
            writer.set_symbol("T_ROB1", Some("TcToolData"), "tRivetGun", newer).await
        })
        .await
        .unwrap();
    let again = tokio::time::timeout(Duration::from_secs(5), sub.next())
        .await
        .expect("second event")
        .unwrap()
        .unwrap();
    assert_eq!(again.len(), 1, "{again:?}");
    assert_eq!(again[0].value.as_deref(), Some(newer));

    // Two groups per client; the third is refused with 503.
    let second = watcher.subscribe(&[resource]).await.unwrap();
    let e = watcher.subscribe(&[resource]).await.unwrap_err();
    assert!(matches!(e, RwsError::Controller { http_status: 503, .. }), "{e}");
    // A subscription with no resource is refused with the controller's code.
    let e = writer.subscribe(&[]).await.unwrap_err();
    assert!(matches!(e, RwsError::Controller { http_status: 400, .. }), "{e}");

    watcher.unsubscribe(sub).await.unwrap();
    watcher.unsubscribe(second).await.unwrap();
    // Freed: a new group is accepted again.
    let third = watcher.subscribe(&[resource]).await.unwrap();
    watcher.unsubscribe(third).await.unwrap();
    watcher.logout().await.unwrap();
    writer.logout().await.unwrap();
    h.stop().await;
}

/// The WebSocket handshake is refused without the session cookies.
#[tokio::test]
async fn subscription_socket_requires_the_session() {
    let h = start(ServerConfig::default()).await;
    let c = client(&h, Format::Xhtml, "robotics");
    let sub = c.subscribe(&["/rw/rapid/symbol/data/RAPID/T_ROB1/TcToolData/tRivetGun;value"]).await.unwrap();
    let url = format!("{}/poll/1", h.base_url.replace("http://", "ws://"));
    let mut request =
        tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(url.as_str()).unwrap();
    request.headers_mut().insert("Sec-WebSocket-Protocol", "robapi2_subscription".parse().unwrap());
    let e = tokio_tungstenite::connect_async(request).await.unwrap_err();
    assert!(e.to_string().contains("401"), "{e}");
    c.unsubscribe(sub).await.unwrap();
    h.stop().await;
}

/// rws.md §7: directory listing and creation on the file service; uploads
/// need an existing parent; deleting a directory takes its contents.
#[tokio::test]
async fn fileservice_directories() {
    let h = start(ServerConfig::default()).await;
    for f in [Format::Xhtml, Format::Json] {
        let c = client(&h, f, "robotics");
        let e = c.upload("$HOME/toolcal/tools/tRivetGun.mod", "MODULE x\nENDMODULE\n").await.unwrap_err();
        assert!(matches!(e, RwsError::Controller { http_status: 404, code: -1073438713, .. }), "{e}");
        c.create_dir("$HOME", "toolcal/tools").await.unwrap();
        assert!(c.list_dir("$HOME/toolcal/tools").await.unwrap().is_empty(), "new and empty");
        c.upload("$HOME/toolcal/tools/tRivetGun.mod", "MODULE x\nENDMODULE\n").await.unwrap();
        let home = c.list_dir("$HOME").await.unwrap();
        assert!(home.iter().any(|d| d.is_dir && d.name == "toolcal"), "{home:?}");
        let tools = c.list_dir("$HOME/toolcal/tools/").await.unwrap();
        assert_eq!(
            tools,
            vec![toolcal::rws::client::DirEntry {
                name: "tRivetGun.mod".into(),
                is_dir: false,
                size: Some(19)
            }]
        );
        for bad in ["/abs", "../up", "a//b", "$TEMP"] {
            let e = c.create_dir("$HOME", bad).await.unwrap_err();
            assert!(matches!(e, RwsError::Controller { http_status: 400, .. }), "{bad}: {e}");
        }
        let e = c.list_dir("$HOME/nothere").await.unwrap_err();
        assert!(matches!(e, RwsError::Controller { http_status: 404, .. }), "{e}");
        c.delete_file("$HOME/toolcal").await.unwrap();
        assert!(c.list_dir("$HOME/toolcal/tools").await.is_err(), "gone with its contents");
        c.logout().await.unwrap();
    }
    h.stop().await;
}

#[tokio::test]
async fn fileservice_rename_and_copy() {
    let h = start(ServerConfig::default()).await;
    let controller = |status: u16| move |e: &RwsError| matches!(e, RwsError::Controller { http_status, .. } if *http_status == status);
    for f in [Format::Xhtml, Format::Json] {
        let c = client(&h, f, "robotics");
        c.create_dir("$HOME", "toolcal/tools").await.unwrap();
        c.upload("$HOME/toolcal/tools/tRivetGun.mod", "MODULE a\nENDMODULE\n").await.unwrap();
        // Copy keeps the original; a second copy onto it is a 409 unless overwriting.
        c.copy("$HOME/toolcal/tools/tRivetGun.mod", "tRivetGun.bak", false).await.unwrap();
        let e = c.copy("$HOME/toolcal/tools/tRivetGun.mod", "tRivetGun.bak", false).await.unwrap_err();
        assert!(controller(409)(&e), "{e}");
        c.upload("$HOME/toolcal/tools/tRivetGun.mod", "MODULE b\nENDMODULE\n").await.unwrap();
        c.copy("$HOME/toolcal/tools/tRivetGun.mod", "tRivetGun.bak", true).await.unwrap();
        let names =
            |v: Vec<toolcal::rws::client::DirEntry>| v.into_iter().map(|d| d.name).collect::<Vec<_>>();
        assert_eq!(
            names(c.list_dir("$HOME/toolcal/tools").await.unwrap()),
            ["tRivetGun.bak", "tRivetGun.mod"]
        );
        // Rename in place, then move across directories with an absolute name.
        c.rename("$HOME/toolcal/tools/tRivetGun.bak", "tRivetGun.old").await.unwrap();
        c.rename("$HOME/toolcal/tools/tRivetGun.old", "/fileservice/$TEMP/tRivetGun.old").await.unwrap();
        assert_eq!(names(c.list_dir("$TEMP").await.unwrap()), ["tRivetGun.old"]);
        // A directory renames with its contents; copying one copies them.
        c.rename("$HOME/toolcal/tools", "tooldata").await.unwrap();
        c.copy("$HOME/toolcal/tooldata", "/fileservice/$TEMP/backup", false).await.unwrap();
        assert_eq!(names(c.list_dir("$HOME/toolcal/tooldata").await.unwrap()), ["tRivetGun.mod"]);
        assert_eq!(names(c.list_dir("$TEMP/backup").await.unwrap()), ["tRivetGun.mod"]);
        // Refusals: no source, a bad name, no target directory, into itself, a root.
        for (src, to, status) in [
            ("$HOME/nothere.mod", "x.mod", 404),
            ("$HOME/toolcal/tooldata/tRivetGun.mod", "../up.mod", 400),
            ("$HOME/toolcal/tooldata/tRivetGun.mod", "/fileservice/$HOME/no/dir.mod", 404),
            ("$HOME/toolcal", "/fileservice/$HOME/toolcal/inner", 400),
            ("$HOME", "home2", 400),
            ("$HOME/toolcal/tooldata", "/fileservice/$TEMP/tRivetGun.old", 409),
        ] {
            let e = c.rename(src, to).await.unwrap_err();
            assert!(controller(status)(&e), "{src} -> {to}: {e}");
        }
        // A binary file comes back byte for byte; a missing one is a 404.
        let blob: Vec<u8> = (0..=255u8).chain([0xff, 0xfe, 0x00, 0x80]).collect();
        c.upload_bytes("$HOME/toolcal/backup.bin", &blob).await.unwrap();
        assert_eq!(c.download("$HOME/toolcal/backup.bin").await.unwrap(), blob);
        assert_eq!(
            c.download("$HOME/toolcal/tooldata/tRivetGun.mod").await.unwrap(),
            b"MODULE b\nENDMODULE\n"
        );
        let e = c.download("$HOME/toolcal/none.bin").await.unwrap_err();
        assert!(controller(404)(&e), "{e}");
        c.delete_file("$HOME/toolcal").await.unwrap();
        c.delete_file("$TEMP/backup").await.unwrap();
        c.delete_file("$TEMP/tRivetGun.old").await.unwrap();
        c.logout().await.unwrap();
    }
    h.stop().await;
}

type Call = for<'a> fn(
    &'a RwsClient,
) -> std::pin::Pin<Box<dyn std::future::Future<Output = Result<(), RwsError>> + 'a>>;

/// Every client call in the client's list, with the path text and method a
/// fault rule needs to hit it alone. Each is repeatable on the default cell.
fn every_call() -> Vec<(&'static str, Option<Method>, Call)> {
    use std::future::Future;
    use std::pin::Pin;
    macro_rules! call {
        ($c:ident => $e:expr) => {{
            fn f<'a>($c: &'a RwsClient) -> Pin<Box<dyn Future<Output = Result<(), RwsError>> + 'a>> {
                Box::pin(async move { $e.map(|_| ()) })
            }
            f as Call
        }};
    }
    vec![
        ("robtarget", None, call!(c => c.robtarget("ROB_1", "tool0", "wobj0", Coordinate::Base).await)),
        ("jointtarget", None, call!(c => c.jointtarget("ROB_1").await)),
        ("/rw/system", None, call!(c => c.system().await)),
        ("opmode", None, call!(c => c.opmode().await)),
        ("/ctrl", None, call!(c => c.controller_identity().await)),
        ("mechunits/ROB_1", Some(Method::Get), call!(c => c.mechunit("ROB_1", true).await)),
        ("/rw/rapid/tasks", Some(Method::Get), call!(c => c.tasks().await)),
        ("speedratio", Some(Method::Get), call!(c => c.speedratio().await)),
        (
            "action=start",
            Some(Method::Post),
            call!(c => async {
                c.start_rapid(true).await?;
                c.stop_rapid().await
            }.await),
        ),
        ("action=setctrlstate", Some(Method::Post), call!(c => c.set_motors(true).await)),
        ("signals", Some(Method::Get), call!(c => c.signal("Local/IO_TC/diToolLocked").await)),
        ("signals", Some(Method::Post), call!(c => c.set_signal("Local/IO_TC/doToolUnlock", 1).await)),
        ("speedratio", Some(Method::Post), call!(c => c.set_speedratio(50).await)),
        ("ctrlstate", None, call!(c => c.ctrlstate().await)),
        ("execution", None, call!(c => c.execution().await)),
        ("tRivetGun", None, call!(c => c.symbol_value("T_ROB1", Some("TcToolData"), "tRivetGun").await)),
        (
            "tcRequest",
            Some(Method::Post),
            call!(c => c.with_mastership("rapid", || c.set_symbol("T_ROB1", None, "tcRequest", "7")).await),
        ),
        ("mastership/rapid", Some(Method::Get), call!(c => c.mastership("rapid").await)),
        ("modules/TcToolData", None, call!(c => c.module_text("T_ROB1", "TcToolData").await)),
        ("/rw/rapid/modules", None, call!(c => c.modules("T_ROB1").await)),
        (
            "properties",
            None,
            call!(c => c.symbol_properties("T_ROB1", Some("TcToolData"), "tRivetGun").await),
        ),
        (
            "modules/TcToolData",
            Some(Method::Post),
            call!(c => c.with_mastership("rapid", || c.set_syncpers("T_ROB1", "TcToolData")).await),
        ),
        (
            "fileservice",
            Some(Method::Put),
            call!(c => c.upload("$HOME/F.mod", "MODULE F\nENDMODULE\n").await),
        ),
        ("fileservice", Some(Method::Get), call!(c => c.list_dir("$HOME").await)),
        ("F.mod", Some(Method::Get), call!(c => c.download("$HOME/F.mod").await)),
        ("fileservice", Some(Method::Post), call!(c => c.create_dir("$HOME", "d").await)),
        (
            "tasks/T_ROB1",
            Some(Method::Post),
            call!(c => c.with_mastership("rapid", || c.loadmod("T_ROB1", "$HOME/F.mod", true)).await),
        ),
        (
            "motion/calib",
            None,
            call!(c => {
                let text = std::fs::read_to_string(format!("{}/fixtures/pivot/poses.txt", env!("CARGO_MANIFEST_DIR")))
                    .expect("pivot fixture");
                let poses = toolcal::calibration::pivot::parse_poses(&text).expect("pivot fixture parses");
                let flange: Vec<_> = poses.iter().map(|p| p.base_from_flange).collect();
                c.calib_tcp("T_ROB1", &flange, 1.0).await
            }),
        ),
        (
            "action=unloadmod",
            Some(Method::Post),
            call!(c => c.with_mastership("rapid", || async {
                c.loadmod("T_ROB1", "$HOME/F.mod", true).await?;
                c.unloadmod("T_ROB1", "F").await
            }).await),
        ),
        ("fileservice", Some(Method::Post), call!(c => c.copy("$HOME/F.mod", "G.mod", true).await)),
        ("users/rmmp", Some(Method::Post), call!(c => c.request_rmmp(1, Duration::ZERO).await)),
        ("rmmp/poll", None, call!(c => c.request_rmmp(1, Duration::ZERO).await)),
        ("elog", None, call!(c => c.elog(0, 10).await)),
        (
            "/subscription",
            Some(Method::Post),
            call!(c => {
                let sub = c.subscribe(&["/rw/rapid/symbol/data/RAPID/T_ROB1/TcToolData/tRivetGun;value"]).await?;
                c.unsubscribe(sub).await
            }),
        ),
    ]
}

/// Every client call against the refusals that do not depend on the
/// resource (bad input and faults): a wrong password is an
/// authentication error, a full controller a 503 that says so, an answer
/// slower than the client's timeout a transport error naming the path (GETs
/// retried first), and a controller restart between requests is survived by
/// logging in again.
#[tokio::test]
async fn every_call_under_every_refusal() {
    let calls = every_call();
    let h = start(ServerConfig::default()).await;
    for format in [Format::Xhtml, Format::Json] {
        let bad = client(&h, format, "wrong");
        for (path, _, f) in &calls {
            let e = f(&bad).await.unwrap_err();
            assert!(matches!(e, RwsError::Auth { status: 401, .. }), "{path}: {e}");
            assert!(!format!("{e:?}").contains("wrong"), "{path}: the password leaked");
        }
    }
    assert_eq!(h.sessions(), 0, "refused logins hold no session");
    h.stop().await;

    let h = start(ServerConfig { max_sessions: 1, ..ServerConfig::default() }).await;
    let holder = client(&h, Format::Xhtml, "robotics");
    holder.opmode().await.unwrap();
    let late = client(&h, Format::Json, "robotics");
    for (path, _, f) in &calls {
        let e = f(&late).await.unwrap_err();
        assert!(
            matches!(e, RwsError::Http { status: 503, .. }) && e.to_string().contains("no free session"),
            "{path}: {e}"
        );
    }
    holder.logout().await.unwrap();
    h.stop().await;

    let h = start(ServerConfig::default()).await;
    // 250 ms against 800 ms of latency: wide margins both ways, so a busy
    // test machine neither hides the timeout nor times out a normal request.
    let quick =
        RwsClient::new(&h.base_url, Credentials::default(), Format::Xhtml, Duration::from_millis(250))
            .unwrap();
    let steady = client(&h, Format::Json, "robotics");
    for (path, method, f) in &calls {
        // Three times: a GET is tried three times before it gives up.
        h.with_controller(|vc| vc.faults.push(rule(path, *method, Fault::Latency(800), Some(3))));
        let r = f(&quick).await;
        h.with_controller(|vc| vc.faults.clear());
        let e = r.expect_err(path);
        assert!(matches!(e, RwsError::Transport { .. }), "{path}: {e}");
        let text = e.to_string();
        assert!(
            text.contains(path) || text.contains(&path.replace('/', "")) || text.contains("mastership"),
            "{path}: {text}"
        );
        // The client whose call timed out must not be left holding
        // mastership (a request whose answer was lost is released).
        assert!(!quick.mastership("rapid").await.unwrap().held_by_me, "{path}: mastership left held");
        // A timed-out write may have been applied: nothing here reported it as done.
        h.with_controller(|vc| {
            vc.mastership.clear();
            vc.running = false;
        });
    }
    for (path, method, f) in &calls {
        h.with_controller(|vc| vc.faults.push(rule(path, *method, Fault::Restart, Some(1))));
        let r = f(&steady).await;
        let fired =
            h.with_controller(|vc| std::mem::take(&mut vc.faults).iter().all(|r| r.remaining == Some(0)));
        assert!(fired, "{path}: the restart happened");
        if let Err(e) = &r {
            // The restart dropped the mastership the call held; its release says so.
            assert!(
                e.to_string().contains("mastership") || e.to_string().contains("not held"),
                "{path}: {e}"
            );
        }
        steady
            .opmode()
            .await
            .unwrap_or_else(|e| panic!("{path}: the client logs in again after a restart: {e}"));
    }
    h.stop().await;
}

/// Every client call in the client's list against every kind of broken answer:
/// a 5xx is always an error naming the status; a lost, truncated or
/// malformed answer is either recovered (GETs retry) or an error that names
/// the resource; nothing panics, the session survives and no mastership is
/// left held.
#[tokio::test]
async fn every_call_under_every_fault() {
    let calls = every_call();
    let faults =
        [Fault::Status(500), Fault::Malformed, Fault::Truncated, Fault::DropBefore, Fault::DropAfter];
    let h = start(ServerConfig::default()).await;
    for format in [Format::Xhtml, Format::Json] {
        let c = client(&h, format, "robotics");
        c.opmode().await.unwrap();
        for (path, method, f) in &calls {
            f(&c).await.unwrap_or_else(|e| panic!("{path} without a fault: {e}"));
            for fault in &faults {
                // A 5xx stays for every try of the client's one read rule
                // (a single one is asked again and recovered).
                let times = if matches!(fault, Fault::Status(_)) { READ_TRIES } else { 1 };
                h.with_controller(|vc| vc.faults.push(rule(path, *method, *fault, Some(times as _))));
                let r = f(&c).await;
                // A write applied before its answer was lost (start included)
                // must not leak into the next call.
                h.with_controller(|vc| {
                    vc.faults.clear();
                    vc.running = false;
                });
                match (&r, fault) {
                    (Ok(()), Fault::Status(_)) => panic!("{path}: a 500 reported as success"),
                    (Err(e), Fault::Status(_)) => assert!(e.to_string().contains("500"), "{path}: {e}"),
                    (Ok(()), _) => {}
                    (Err(e), _) => {
                        let text = e.to_string();
                        let named = text.contains(path) || text.contains(&path.replace('/', ""));
                        assert!(named || text.contains("mastership"), "{path} {fault:?}: {text}");
                    }
                }
                assert_eq!(c.opmode().await.unwrap(), "AUTO", "{path} {fault:?}: the session survives");
                assert!(
                    !c.mastership("rapid").await.unwrap().held_by_me,
                    "{path} {fault:?}: mastership released"
                );
            }
        }
        c.logout().await.unwrap();
    }
    h.stop().await;
}
