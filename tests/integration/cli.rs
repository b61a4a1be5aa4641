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
