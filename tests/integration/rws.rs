//! Fixture tests of the RWS wire parsers (`fixtures/rws/`): each
//! documented sample body against the values its parser must extract.

use toolcal::rws::wire::{self, Body, JointTarget, RobTarget};

fn read(name: &str) -> String {
    std::fs::read_to_string(format!("{}/fixtures/rws/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

fn expected(name: &str) -> serde_json::Value {
    serde_json::from_str(&read(&format!("{name}.expected.json"))).unwrap()
}

fn state(b: Body) -> Vec<wire::Item> {
    match b {
        Body::State(items) => items,
        Body::Status(s) => panic!("unexpected status {s:?}"),
    }
}

#[test]
fn robtarget_xhtml_and_json() {
    let want = expected("robtarget");
    for items in [
        state(wire::parse_xhtml(&read("robtarget.xhtml")).unwrap()),
        state(wire::parse_json(&read("robtarget.json")).unwrap()),
    ] {
        let r = RobTarget::from_items(&items).unwrap();
        for k in 0..3 {
            assert_eq!(r.position_mm[k], want["position_mm"][k].as_f64().unwrap());
        }
        for k in 0..4 {
            assert_eq!(r.quaternion[k], want["quaternion"][k].as_f64().unwrap());
        }
        let e = r.euler();
        for k in 0..3 {
            assert!((e.ezyx_deg[k] - want["ezyx_deg"][k].as_f64().unwrap()).abs() < 1e-4, "{e:?}");
        }
        assert!(r.external.iter().all(|x| *x > 8.9e9), "9E9 = unused in both spellings");
    }
}

#[test]
fn jointtarget_symbol_panel() {
    let j = JointTarget::from_items(&state(wire::parse_xhtml(&read("jointtarget.xhtml")).unwrap())).unwrap();
    let want = expected("jointtarget");
    for k in 0..6 {
        assert_eq!(j.robax_deg[k], want["robax_deg"][k].as_f64().unwrap());
    }
    let items = state(wire::parse_xhtml(&read("symbol_tooldata.xhtml")).unwrap());
    let v = wire::symbol_value(&items).unwrap();
    assert_eq!(v, expected("symbol_tooldata")["value"]);
    use toolcal::rapid::Record as _;
    assert!(toolcal::rapid::ToolData::parse(&v).is_ok(), "symbol values are RAPID literals");
    let items = state(wire::parse_xhtml(&read("panel.xhtml")).unwrap());
    let want = expected("panel");
    assert_eq!(wire::ctrl_state(&items).unwrap(), want["ctrlstate"]);
    assert_eq!(wire::op_mode(&items).unwrap(), want["opmode"]);
    assert_eq!(wire::exec_state(&items).unwrap(), want["ctrlexecstate"]);
    let m = wire::mastership(&items).unwrap();
    assert_eq!(m.mastership, want["mastership"]);
    assert_eq!(m.held_by_me, want["held_by_me"].as_bool().unwrap());
}

#[test]
fn error_bodies() {
    for (file, parse) in [
        ("error_mastership_held.xhtml", wire::parse_xhtml as fn(&str) -> _),
        ("error_no_symbol.json", wire::parse_json),
    ] {
        let stem = file.split('.').next().unwrap();
        let want = expected(stem);
        match parse(&read(file)).unwrap() {
            Body::Status(s) => {
                assert_eq!(s.code, want["code"].as_i64().unwrap());
                assert_eq!(s.name(), want["name"].as_str());
                assert!(s.message.contains("code:"));
            }
            Body::State(_) => panic!("{file}: expected a status"),
        }
    }
    // Truncated and malformed bodies are errors, never panics.
    let full = read("robtarget.xhtml");
    for cut in (0..full.len()).step_by(37) {
        let _ = wire::parse_xhtml(&full[..cut]);
    }
    assert!(wire::parse_json("{\"_embedded\":").is_err());
    assert!(wire::parse_xhtml("<html><body></body></html>").is_err());
    let bad_q = read("robtarget.xhtml")
        .replace("<span class=\"q1\">0.7071068</span>", "<span class=\"q1\">0.9</span>");
    assert!(RobTarget::from_items(&state(wire::parse_xhtml(&bad_q).unwrap())).is_err());
    let nan =
        read("robtarget.xhtml").replace("<span class=\"x\">1150.8</span>", "<span class=\"x\">nan</span>");
    assert!(RobTarget::from_items(&state(wire::parse_xhtml(&nan).unwrap()))
        .unwrap_err()
        .to_string()
        .contains("ms-robtargets.x"));
}

#[test]
fn rws2_hal_bodies() {
    let items = state(wire::parse_json(&read("rws2_jointtarget.hal.json")).unwrap());
    let j = JointTarget::from_items(&items).unwrap();
    let want = expected("rws2_jointtarget");
    for k in 0..6 {
        assert_eq!(j.robax_deg[k], want["robax_deg"][k].as_f64().unwrap());
    }
    let items = state(wire::parse_json(&read("rws2_execution.hal.json")).unwrap());
    assert_eq!(wire::exec_state(&items).unwrap(), expected("rws2_execution")["ctrlexecstate"]);
    match wire::parse_json(&read("rws2_error.hal.json")).unwrap() {
        Body::Status(s) => {
            let want = expected("rws2_error");
            assert_eq!(s.code, want["code"].as_i64().unwrap());
            assert_eq!(s.name(), want["name"].as_str());
        }
        Body::State(_) => panic!("an error body is a status"),
    }
}
