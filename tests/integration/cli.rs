//! The `toolcal` binary: exit codes, stdout/stderr and JSON shape.

use std::process::Command;

fn toolcal() -> Command {
    Command::new(env!("CARGO_BIN_EXE_toolcal"))
}

fn fixture(path: &str) -> String {
    format!("{}/fixtures/{path}", env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn fit_cylinder_json_has_the_documented_fields() {
    let out = toolcal()
        .args(["fit", "cylinder", &fixture("virtual-cell/barrel_cylinder.csv"), "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "axis_point",
        "axis_direction",
        "radius",
        "rms",
        "max_residual",
        "n_points",
        "rejected",
        "covariance",
        "method",
    ] {
        assert!(v.get(key).is_some(), "missing {key}: {v}");
    }
    assert_eq!(v["n_points"], 549);
    assert_eq!(v["method"], "lm");
    assert!((v["radius"].as_f64().unwrap() - 17.44).abs() < 0.05);
}

#[test]
fn fit_circle_and_plane_json() {
    let f = fixture("virtual-cell/flange_circle.csv");
    for (shape, keys) in [
        (
            "circle",
            &[
                "center",
                "normal",
                "radius",
                "rms",
                "max_residual",
                "n_points",
                "rejected",
                "covariance",
                "method",
            ][..],
        ),
        ("plane", &["point", "normal", "rms", "max_residual", "n_points", "covariance"][..]),
    ] {
        let out = toolcal().args(["fit", shape, &f, "--json"]).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        for key in keys {
            assert!(v.get(*key).is_some(), "{shape}: missing {key}");
        }
    }
}

#[test]
fn human_output_by_default() {
    let out = toolcal().args(["fit", "circle", &fixture("virtual-cell/flange_circle.csv")]).output().unwrap();
    assert!(out.status.success());
    let s = String::from_utf8(out.stdout).unwrap();
    assert!(s.contains("radius") && s.contains("centre"), "{s}");
}

#[test]
fn bad_input_exit_code_and_message_name_the_line() {
    let dir = std::env::temp_dir().join(format!("toolcal-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.csv");
    std::fs::write(&bad, "x,y,z\n1,2,3\n1,oops,3\n").unwrap();
    let out = toolcal().args(["fit", "circle", bad.to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(4));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 3") && err.contains("oops") && err.contains("bad.csv"), "{err}");
    assert!(out.stdout.is_empty());
    let missing = toolcal().args(["fit", "circle", dir.join("nope.csv").to_str().unwrap()]).output().unwrap();
    assert_eq!(missing.status.code(), Some(4));
    let usage = toolcal().args(["fit", "sphere", "x"]).output().unwrap();
    assert_eq!(usage.status.code(), Some(2));
    let method = toolcal()
        .args(["fit", "circle", &fixture("virtual-cell/flange_circle.csv"), "--method", "magic"])
        .output()
        .unwrap();
    assert_eq!(method.status.code(), Some(2), "{}", String::from_utf8_lossy(&method.stderr));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn calibrate_fixture_json_fields_and_exit_codes() {
    let dir = fixture("virtual-cell");
    let out = toolcal().args(["calibrate", &dir, "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "tool_error",
        "observable",
        "stddev",
        "tframe",
        "tooldata",
        "fits",
        "vision_from_flange",
        "base_from_vision",
        "tcp_in_base",
        "measurement_digest",
        "within_bounds",
    ] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    for k in ["dx_mm", "dy_mm", "dz_mm", "rx_deg", "ry_deg", "rz_deg"] {
        assert!(v["tool_error"][k].is_f64(), "{k}");
    }
    assert_eq!(v["observable"]["rz"], false);
    assert_eq!(v["observable"]["dz"], true);
    assert!(v["stddev"]["rz_deg"].is_null());
    assert!(v["tooldata"].as_str().unwrap().starts_with("[TRUE,[["));
    assert!(v["measurement_digest"].as_str().unwrap().starts_with("sha256:"));

    // Without the tip, dz is not observable.
    let out = toolcal().args(["calibrate", &dir, "--json", "--no-tip"]).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["observable"]["dz"], false);
    assert_eq!(v["tool_error"]["dz_mm"], 0.0);

    // A nominal 8 mm off: calibrated but outside the bounds → exit 3.
    let out = toolcal()
        .args([
            "calibrate",
            &dir,
            "--nominal-tool",
            "[TRUE,[[8,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(3));
    assert!(String::from_utf8_lossy(&out.stdout).contains("OUTSIDE BOUNDS"));

    // A malformed nominal → exit 4, with the position of the problem.
    let out = toolcal()
        .args([
            "calibrate",
            &dir,
            "--nominal-tool",
            "[TRUE,[[0,0,370.5],[1,0,0]],[5,[0,0,1],[1,0,0,0],0,0,0]]",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(4));
    assert!(String::from_utf8_lossy(&out.stderr).contains("tooldata.tframe.rot"));

    // A missing directory → exit 4.
    let out = toolcal().args(["calibrate", &fixture("nope")]).output().unwrap();
    assert_eq!(out.status.code(), Some(4));
}

#[test]
fn identify_pivot_and_selfcal_commands() {
    let out = toolcal()
        .args(["identify", &fixture("thesis/table_6_4.json"), "--method", "linear", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!((v["tool_error"]["dx_mm"].as_f64().unwrap() + 0.7058).abs() < 1e-3);
    assert!(v["report"]["condition_raw"].as_f64().unwrap() > 1e5);
    let out = toolcal()
        .args([
            "identify",
            &fixture("thesis/table_6_4.json"),
            "--method",
            "ga",
            "--weights",
            "0,1",
            "--population",
            "60",
            "--generations",
            "100",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["report"]["norm"].as_str().unwrap().contains("spectral"));
    assert_eq!(v["tool_error"]["dx_mm"], 0.0, "orientation-only GA leaves the position nominal");
    let bad = toolcal()
        .args(["identify", &fixture("thesis/table_6_4.json"), "--method", "ga", "--weights", "0,0"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));

    let out = toolcal().args(["pivot", &fixture("pivot/poses.txt"), "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!((v["tcp_in_flange"][2].as_f64().unwrap() - 370.5).abs() < 0.5, "{v}");

    let out = toolcal().args(["analyze", "self-calibration", "--json"]).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["rank"], 3);
    assert_eq!(v["unknowns"], 12);
}
