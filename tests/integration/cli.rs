//! The `toolcal` binary: exit codes, stdout/stderr and JSON shape.

use std::process::Command;

pub(crate) fn toolcal() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_toolcal"));
    // Session logs of these tests go to a scratch directory, not ./sessions.
    c.env(
        "TOOLCAL_AUDIT_DIR",
        std::env::temp_dir().join(format!("toolcal-test-sessions-{}", std::process::id())),
    );
    c
}

/// A child process that is killed when the test ends, pass or panic, so a
/// failing test never leaves a virtual controller running.
pub(crate) struct Child(pub(crate) std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Start `toolcal virtual-controller` with extra args and env; return it and its URL.
pub(crate) fn spawn_vc(args: &[&str], env: &[(&str, &str)]) -> (Child, String) {
    use std::io::BufRead as _;
    let mut cmd = toolcal();
    cmd.arg("virtual-controller")
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = Child(cmd.spawn().unwrap());
    let mut line = String::new();
    std::io::BufReader::new(child.0.stdout.take().unwrap()).read_line(&mut line).unwrap();
    (child, line.trim().to_string())
}

pub(crate) fn fixture(path: &str) -> String {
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
    // The human text prints the GA's fitness, not a placeholder.
    let text = toolcal()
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
        ])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&text.stdout);
    let line = text.lines().find(|l| l.contains("GA: fitness")).unwrap_or_else(|| panic!("{text}"));
    assert!(!line.contains("fitness ?") && line.contains("e-"), "{line}");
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

pub(crate) fn temp_dir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("toolcal-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn calibrate_json(dir: &std::path::Path, extra: &[&str]) -> std::path::PathBuf {
    let mut args = vec!["calibrate".to_string(), fixture("virtual-cell"), "--json".to_string()];
    args.extend(extra.iter().map(|s| s.to_string()));
    let out = toolcal().args(&args).output().unwrap();
    let path = dir.join("result.json");
    std::fs::write(&path, &out.stdout).unwrap();
    path
}

#[test]
fn export_writes_atomically_and_refuses_to_overwrite() {
    let dir = temp_dir("export");
    let result = calibrate_json(&dir, &[]);
    let out = dir.join("TC_tRivetGun.mod");
    let run = |extra: &[&str]| {
        let mut a =
            vec!["export", result.to_str().unwrap(), "--tool", "tRivetGun", "--out", out.to_str().unwrap()];
        a.extend_from_slice(extra);
        toolcal().args(&a).output().unwrap()
    };
    let first = run(&[]);
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    let text = std::fs::read_to_string(&out).unwrap();
    assert!(text.starts_with("MODULE TC_tRivetGun\n") && text.contains("  PERS tooldata tRivetGun:=[TRUE,"));
    assert!(text.contains("measurement set sha256:"));
    let again = run(&[]);
    assert_eq!(again.status.code(), Some(4));
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
    assert!(run(&["--force", "--task-pers"]).status.success());
    assert!(std::fs::read_to_string(&out).unwrap().contains("TASK PERS tooldata tRivetGun"));
    // No temporary files left behind.
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty());
    // Our checker accepts what we wrote.
    let check = toolcal().args(["rapid", "check", out.to_str().unwrap()]).output().unwrap();
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stdout));
    // Bad names are refused before anything is written.
    let bad = toolcal()
        .args([
            "export",
            result.to_str().unwrap(),
            "--tool",
            "tool0",
            "--out",
            dir.join("x.mod").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    // Refused by the write gate (a predefined name): exit 5, nothing written.
    assert_eq!(bad.status.code(), Some(5));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("predefined"));
    assert!(!dir.join("x.mod").exists());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn export_in_place_preserves_every_other_byte() {
    let dir = temp_dir("inplace");
    let result = calibrate_json(&dir, &[]);
    let module = dir.join("CalibData.mod");
    let original = std::fs::read_to_string(fixture("rapid/CalibData.mod")).unwrap();
    std::fs::write(&module, &original).unwrap();
    let out = toolcal()
        .args([
            "export",
            result.to_str().unwrap(),
            "--tool",
            "TRIVETGUN",
            "--in-place",
            module.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let updated = std::fs::read_to_string(&module).unwrap();
    let old_value = "[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&result).unwrap()).unwrap();
    let new_value = v["tooldata"].as_str().unwrap();
    assert_eq!(updated, original.replacen(old_value, new_value, 1));
    assert_eq!(std::fs::read_to_string(dir.join("CalibData.mod.bak")).unwrap(), original);
    // A Latin-1 module (as an IRC5 saves it: ° is one byte 0xB0), which
    // `rapid check` reads, is updated too, and keeps every other byte.
    let latin1 = dir.join("Latin1.mod");
    let mut bytes = b"MODULE Latin1\n  ! Winkel 90\xb0, Gr\xfc\xdfe\n".to_vec();
    bytes.extend_from_slice(format!("  PERS tooldata tRivetGun:={old_value};\nENDMODULE\n").as_bytes());
    std::fs::write(&latin1, &bytes).unwrap();
    let check = toolcal().args(["rapid", "check", latin1.to_str().unwrap()]).output().unwrap();
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));
    let out = toolcal()
        .args([
            "export",
            result.to_str().unwrap(),
            "--tool",
            "tRivetGun",
            "--in-place",
            latin1.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let want = String::from_utf8_lossy(&bytes).replacen(old_value, new_value, 1);
    let got = std::fs::read(&latin1).unwrap();
    assert_eq!(got.len(), bytes.len() - old_value.len() + new_value.len());
    assert!(got.starts_with(b"MODULE Latin1\n  ! Winkel 90\xb0, Gr\xfc\xdfe\n"), "Latin-1 bytes kept");
    assert!(String::from_utf8_lossy(&got) == want, "only the value changed");
    assert_eq!(std::fs::read(dir.join("Latin1.mod.bak")).unwrap(), bytes, "the backup is the file as it was");
    // A second in-place run refuses to overwrite the backup without --force.
    let again = toolcal()
        .args([
            "export",
            result.to_str().unwrap(),
            "--tool",
            "tRivetGun",
            "--in-place",
            module.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(again.status.code(), Some(4));
    // Data that is not a tooldata is refused.
    let wrong = toolcal()
        .args([
            "export",
            result.to_str().unwrap(),
            "--tool",
            "nMaxErr",
            "--in-place",
            module.to_str().unwrap(),
            "--force",
        ])
        .output()
        .unwrap();
    assert_eq!(wrong.status.code(), Some(5), "another tool's result: refused by the gate");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn export_refuses_out_of_bounds_without_override() {
    let dir = temp_dir("bounds");
    let result = calibrate_json(
        &dir,
        &["--nominal-tool", "[TRUE,[[8,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]"],
    );
    let out = dir.join("t.mod");
    let refused = toolcal()
        .args(["export", result.to_str().unwrap(), "--tool", "tRivetGun", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    // The bounds are the cell's (here the documented 5 mm, 2°), measured
    // from the result's nominal: refused as beyond them, exit 3.
    assert_eq!(refused.status.code(), Some(3), "{}", String::from_utf8_lossy(&refused.stderr));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("bounds 5 mm"));
    assert!(!out.exists());
    let forced = toolcal()
        .args([
            "export",
            result.to_str().unwrap(),
            "--tool",
            "tRivetGun",
            "--out",
            out.to_str().unwrap(),
            "--allow-out-of-bounds",
        ])
        .output()
        .unwrap();
    assert!(forced.status.success());
    assert!(std::fs::read_to_string(&out).unwrap().contains("OUTSIDE the validation bounds"));
    std::fs::remove_dir_all(&dir).ok();
}

/// A result goes only to the tool it was calibrated for: export and push
/// onto another name are refused (and --force is not the way round it);
/// --retarget FROM:TO names both. An in-place export keeps the module's own
/// load (LoadIdentify's 7.3 kg), changing tframe only.
#[test]
fn results_go_to_their_own_tool_and_in_place_keeps_the_load() {
    let dir = temp_dir("own-tool");
    let result = calibrate_json(&dir, &[]);
    let module = dir.join("Tools.mod");
    let original = "MODULE Tools\n  PERS tooldata tRivetGun:=[TRUE,[[0,0,370.5],[1,0,0,0]],[7.3,[1,2,130],[1,0,0,0],0.1,0.2,0.3]];\n  PERS tooldata tWeldGun1:=[TRUE,[[0,0,300],[1,0,0,0]],[3,[0,0,80],[1,0,0,0],0,0,0]];\nENDMODULE\n";
    std::fs::write(&module, original).unwrap();
    let export = |tool: &str, extra: &[&str]| {
        let mut a = vec![
            "export",
            result.to_str().unwrap(),
            "--tool",
            tool,
            "--in-place",
            module.to_str().unwrap(),
            "--force",
        ];
        a.extend_from_slice(extra);
        toolcal().env("TOOLCAL_AUDIT_DIR", &dir).args(&a).output().unwrap()
    };
    let wrong = export("tWeldGun1", &[]);
    assert_eq!(wrong.status.code(), Some(5));
    let err = String::from_utf8_lossy(&wrong.stderr);
    assert!(
        err.contains("calibrated for \"tRivetGun\"") && err.contains("--retarget tRivetGun:tWeldGun1"),
        "{err}"
    );
    assert_eq!(std::fs::read_to_string(&module).unwrap(), original, "nothing written");
    let ok = export("tRivetGun", &[]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let m = toolcal::rapid::module::parse_module(&std::fs::read_to_string(&module).unwrap()).unwrap();
    let t = <toolcal::rapid::ToolData as toolcal::rapid::Record>::from_value(
        m.find("tRivetGun").unwrap().value.as_ref().unwrap(),
        "t",
    )
    .unwrap();
    assert_eq!(t.tload.mass, 7.3, "the module's load is kept");
    assert_eq!(t.tload.inertia, [0.1, 0.2, 0.3]);
    assert_ne!(t.tframe.trans.0, [0.0, 0.0, 370.5], "tframe changed");
    let weld_before = m.find("tWeldGun1").unwrap().value_span;
    assert!(weld_before.is_some());
    // Named both ways, the retarget passes the identity check; the change
    // from tWeldGun1's own 300 mm is then measured against the bounds.
    let retargeted = export("tWeldGun1", &["--retarget", "tRivetGun:tWeldGun1"]);
    assert_eq!(retargeted.status.code(), Some(3), "{}", String::from_utf8_lossy(&retargeted.stderr));
    let retargeted = export("tWeldGun1", &["--retarget", "tRivetGun:tWeldGun1", "--allow-out-of-bounds"]);
    assert!(retargeted.status.success(), "{}", String::from_utf8_lossy(&retargeted.stderr));
    // push onto another tool's name: refused before anything is sent.
    let (vc, url) = spawn_vc(&[], &[]);
    let push = toolcal()
        .env("TOOLCAL_AUDIT_DIR", &dir)
        .args(["push", result.to_str().unwrap(), "--controller", &url, "--tool", "tWeldGun1"])
        .output()
        .unwrap();
    assert_eq!(push.status.code(), Some(5), "{}", String::from_utf8_lossy(&push.stdout));
    assert!(String::from_utf8_lossy(&push.stdout).contains("refused (other_tool)"));
    // A truncated or foreign result is refused by name.
    let trunc = dir.join("trunc.json");
    let text = std::fs::read_to_string(&result).unwrap();
    std::fs::write(&trunc, &text[..text.len() / 2]).unwrap();
    let foreign = dir.join("foreign.json");
    std::fs::write(&foreign, "{\"tooldata\": \"[TRUE]\"}").unwrap();
    for (f, want) in [(&trunc, "not complete JSON"), (&foreign, "not a toolcal result")] {
        let out = toolcal()
            .env("TOOLCAL_AUDIT_DIR", &dir)
            .args(["push", f.to_str().unwrap(), "--controller", &url, "--tool", "tRivetGun"])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(4));
        assert!(
            String::from_utf8_lossy(&out.stderr).contains(want),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    // The right tool: written and verified, exit 0.
    let push = toolcal()
        .env("TOOLCAL_AUDIT_DIR", &dir)
        .args(["push", result.to_str().unwrap(), "--controller", &url, "--tool", "tRivetGun", "--json"])
        .output()
        .unwrap();
    assert!(push.status.success(), "{}", String::from_utf8_lossy(&push.stderr));
    let v: serde_json::Value = serde_json::from_slice(&push.stdout).unwrap();
    assert_eq!(v["write_back"]["verified"], true);
    drop(vc);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn demo_runs_a_whole_session_and_reports_json() {
    let dir = temp_dir("demo");
    let out = toolcal()
        .env("TOOLCAL_OPERATOR", "B. Okafor")
        .args(["demo", "--json", "--out", dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for k in ["audit_file", "module_file", "report_file"] {
        assert!(std::path::Path::new(v[k].as_str().unwrap()).exists(), "{k}");
    }
    assert_eq!(v["write_back"]["written"], true);
    assert_eq!(v["write_back"]["verified"], true);
    assert_eq!(v["write_back"]["rolled_back"], false);
    assert!(v["truth_error"]["tcp_mm"].as_f64().unwrap() < 0.5);
    assert!(v["truth_error"]["axis_deg"].as_f64().unwrap() < 0.2);
    assert!(v["timings_ms"].as_array().unwrap().len() >= 5);
    let report = toolcal()
        .args([
            "audit",
            "report",
            v["audit_file"].as_str().unwrap(),
            "--out",
            dir.join("again.html").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(report.status.success(), "{}", String::from_utf8_lossy(&report.stderr));
    let again = std::fs::read_to_string(dir.join("again.html")).unwrap();
    assert!(again.matches("<svg").count() >= 7);
    // The report an engineer files: when, which controller, where the
    // flange was and where the TCP is in the base frame; no developer's timings.
    let page = std::fs::read_to_string(v["report_file"].as_str().unwrap()).unwrap();
    let created = v["created_utc"].as_str().unwrap();
    assert!(created.ends_with('Z') && created.starts_with("20") && created.len() == 20, "{created}");
    let tcp = v["tcp_in_base"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect::<Vec<_>>();
    let pose = &v["flange_pose"];
    for p in [&page, &again] {
        assert!(p.contains(created), "the date");
        assert!(p.contains("operator B. Okafor"), "who ran it");
        assert!(p.contains("controller <b>IRB4400-toolcal</b>"), "the controller's name");
        assert!(
            p.contains(&format!("X {:.3} Y {:.3} Z {:.3} mm", tcp[0], tcp[1], tcp[2])),
            "the TCP in base"
        );
        let x = pose["xyz_mm"][0].as_f64().unwrap();
        assert!(p.contains(&format!("flange pose (tool0 in base)</td><td>X {x:.3}")), "the flange pose");
        assert!(!p.contains("Timings"), "no timings table");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn rapid_check_and_nominal_from_module() {
    let ok = toolcal().args(["rapid", "check", &fixture("rapid/CalibData.mod"), "--json"]).output().unwrap();
    assert!(ok.status.success());
    let v: serde_json::Value = serde_json::from_slice(&ok.stdout).unwrap();
    assert_eq!(v["tools"][0]["kind"], "task_pers");
    let bad = toolcal().args(["rapid", "check", &fixture("rapid/Broken.mod")]).output().unwrap();
    assert_eq!(bad.status.code(), Some(4));
    let s = String::from_utf8_lossy(&bad.stdout);
    assert!(s.contains("Broken.mod:2: error") && s.contains("not normalised") && s.contains("mass"), "{s}");
    let cal = toolcal()
        .args([
            "calibrate",
            &fixture("virtual-cell"),
            "--nominal-module",
            &fixture("rapid/CalibData.mod"),
            "--tool",
            "tRivetGun",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(cal.status.success(), "{}", String::from_utf8_lossy(&cal.stderr));
    let missing = toolcal()
        .args([
            "calibrate",
            &fixture("virtual-cell"),
            "--nominal-module",
            &fixture("rapid/CalibData.mod"),
            "--tool",
            "tNope",
        ])
        .output()
        .unwrap();
    assert_eq!(missing.status.code(), Some(4));
    assert!(String::from_utf8_lossy(&missing.stderr).contains("tNope"));
}

#[test]
fn virtual_controller_and_pose_commands() {
    let (vc, url) = spawn_vc(&[], &[]);
    assert!(url.starts_with("http://127.0.0.1:"), "{url}");
    let out = toolcal().args(["pose", "--controller", &url, "--json"]).output().unwrap();
    let ok = out.status.success();
    let bad = toolcal()
        .args(["pose", "--controller", &url, "--rws-json"])
        .env("TOOLCAL_RWS_PASSWORD", "not-the-password")
        .output()
        .unwrap();
    drop(vc);
    assert!(ok, "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(
        (v["x"].as_f64().unwrap() - 1150.8).abs() < 1e-3 && (v["ey"].as_f64().unwrap() - 90.0).abs() < 1e-4,
        "{v}"
    );
    assert_eq!(bad.status.code(), Some(4));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("refused the credentials") && !err.contains("not-the-password"), "{err}");
    let remote = toolcal().args(["virtual-controller", "--listen", "0.0.0.0:0"]).output().unwrap();
    assert_eq!(remote.status.code(), Some(2));
}

#[test]
fn register_two_robot_poses() {
    let out = toolcal()
        .args(["register", &fixture("virtual-cell"), &fixture("virtual-cell-pose2"), "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let poses = v["poses"].as_array().unwrap();
    assert_eq!(poses.len(), 2);
    // Both estimates of base_from_vision agree within what the flange frame's
    // orientation noise allows at a 2 m lever arm.
    for p in poses {
        assert!(p["translation_deviation_mm"].as_f64().unwrap() < 5.0, "{p}");
        assert!(p["rotation_deviation_deg"].as_f64().unwrap() < 0.2, "{p}");
    }
    let tcp0 = &poses[0]["tcp_in_base"];
    assert!((tcp0[0].as_f64().unwrap() - (1150.8 + 370.9)).abs() < 1.0, "{tcp0}");
    let dir = temp_dir("register");
    for f in ["flange_circle.csv", "flange_x_point.csv", "barrel_cylinder.csv"] {
        std::fs::copy(fixture(&format!("virtual-cell/{f}")), dir.join(f)).unwrap();
    }
    std::fs::write(
        dir.join("measurement.toml"),
        "[tool]\nnominal = \"[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]\"\n",
    )
    .unwrap();
    let out = toolcal().args(["register", dir.to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(4));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no flange pose"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn rws2_virtual_controller_and_pose_over_https() {
    let dir = temp_dir("rws2-cli");
    let cert = dir.join("vc.pem");
    let (vc, url) = spawn_vc(&["--rws2", "--cert-out", cert.to_str().unwrap()], &[]);
    assert!(url.starts_with("https://127.0.0.1:"), "{url}");
    let pose = |extra: &[&str]| {
        toolcal().args(["pose", "--controller", &url, "--json"]).args(extra).output().unwrap()
    };
    let out = pose(&["--rws2", "--trust-cert", cert.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!((v["x"].as_f64().unwrap() - 1150.8).abs() < 1e-3, "{v}");
    // Without the certificate: refused, and the refusal says why.
    let out = pose(&["--rws2"]);
    assert_eq!(out.status.code(), Some(4));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("certificate"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    drop(vc);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn virtual_controller_config_file() {
    let (vc, url) = spawn_vc(&["--config", &fixture("vc/faulty.toml")], &[]);
    let first = toolcal().args(["pose", "--controller", &url]).output().unwrap();
    let second = toolcal().args(["pose", "--controller", &url, "--json"]).output().unwrap();
    drop(vc);
    assert_eq!(first.status.code(), Some(4), "the configured 503 fires once");
    assert!(String::from_utf8_lossy(&first.stderr).contains("HTTP 503"));
    let v: serde_json::Value = serde_json::from_slice(&second.stdout).unwrap();
    assert!(
        (v["x"].as_f64().unwrap() - 1100.0).abs() < 1e-3 && (v["ez"].as_f64().unwrap() - 10.0).abs() < 1e-4,
        "{v}"
    );
    let dir = temp_dir("vc-config");
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "opmode = \"SIDEWAYS\"\n").unwrap();
    let out = toolcal().args(["virtual-controller", "--config", bad.to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(4));
    assert!(String::from_utf8_lossy(&out.stderr).contains("SIDEWAYS"));
    std::fs::write(&bad, "[[faults]]\nfault = \"gremlins\"\n").unwrap();
    let out = toolcal().args(["virtual-controller", "--config", bad.to_str().unwrap()]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("gremlins"));
    // The arm refuses what it cannot reach, naming the setting and the axis.
    for (text, expect) in [
        ("flange_pose = [5000, 0, 1000, 0, 90, 0]\n", "flange_pose: pose out of reach"),
        ("joints_deg = [0, 0, 0, 0, 130, 0]\n", "joints_deg: axis 5 at 130.00°"),
    ] {
        std::fs::write(&bad, text).unwrap();
        let out = toolcal().args(["virtual-controller", "--config", bad.to_str().unwrap()]).output().unwrap();
        assert_eq!(out.status.code(), Some(4), "{text}");
        assert!(
            String::from_utf8_lossy(&out.stderr).contains(expect),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A calibration a quality gate refuses (exit 8) still gets its page: the
/// reason, and the points with their residuals against a plain fit, so the
/// operator can see why; its path is said on stderr.
#[test]
fn a_refused_calibration_writes_a_page_that_shows_why() {
    let dir = temp_dir("refused-page");
    let set = dir.join("set");
    std::fs::create_dir_all(&set).unwrap();
    for e in std::fs::read_dir(fixture("virtual-cell")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), set.join(e.file_name())).unwrap();
    }
    // The digitizer's σ stated 4× too small: the χ² gate refuses.
    let toml = std::fs::read_to_string(set.join("measurement.toml"))
        .unwrap()
        .replace("sigma_mm = 0.1", "sigma_mm = 0.025");
    std::fs::write(set.join("measurement.toml"), toml).unwrap();
    let out =
        toolcal().env("TOOLCAL_AUDIT_DIR", &dir).args(["calibrate", set.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(8), "{err}");
    let path = err
        .lines()
        .find_map(|l| l.strip_prefix("report (why it was refused: the points and their residuals): "))
        .unwrap_or_else(|| panic!("no report path in: {err}"));
    let page = std::fs::read_to_string(path).unwrap();
    assert!(
        page.contains("toolcal session refused: tRivetGun") || page.contains("toolcal session refused: tool")
    );
    assert!(page.contains("Refused: ") && page.contains("declared σ 0.025"), "the reason");
    assert!(page.contains("Nothing was written"));
    assert!(
        page.contains("flange: radial residuals") && page.contains("barrel: radial residuals"),
        "both sets' residuals"
    );
    assert!(page.matches("<svg").count() >= 6);
    // The session log says it was refused.
    let audit = err.lines().find_map(|l| l.strip_prefix("audit log: ")).unwrap();
    let log = toolcal::audit::read_log(&std::fs::read(audit).unwrap(), true);
    assert!(log.json_on("/events").iter().any(|e| e["state"] == "refused"));
    std::fs::remove_dir_all(&dir).ok();
}

/// A failed GA and a σ the residuals
/// contradict are refused with exit 8; human text for identify; `--json`
/// on export, audit export, audit recover and virtual-controller, which
/// also lists its tools; every export is recorded with its module, and the
/// `result.json` that `audit export` writes is accepted by `export`.
#[test]
fn gates_output_and_audit_completeness() {
    let dir = temp_dir("gates-output");
    let barrel = fixture("virtual-cell/barrel_cylinder.csv");
    let ga =
        toolcal().args(["fit", "cylinder", &barrel, "--method", "ga", "--sigma", "0.1"]).output().unwrap();
    assert_eq!(ga.status.code(), Some(8));
    assert!(String::from_utf8_lossy(&ga.stderr).contains("at its search limit"));
    let tight = toolcal().args(["fit", "cylinder", &barrel, "--sigma", "0.05"]).output().unwrap();
    assert_eq!(tight.status.code(), Some(8));
    assert!(String::from_utf8_lossy(&tight.stderr).contains("1.90× the declared σ 0.05"));
    assert!(toolcal()
        .args(["fit", "cylinder", &barrel, "--sigma", "0.1"])
        .output()
        .unwrap()
        .status
        .success());
    let id = toolcal()
        .args(["identify", &fixture("thesis/table_6_4.json"), "--method", "linear"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&id.stdout);
    assert!(text.contains("linear:") && !text.contains('{'), "human text, not JSON: {text}");
    // export --json, recorded with its module.
    let result = calibrate_json(&dir, &[]);
    let out = dir.join("T.mod");
    let e = toolcal()
        .env("TOOLCAL_AUDIT_DIR", &dir)
        .args([
            "export",
            result.to_str().unwrap(),
            "--tool",
            "tRivetGun",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ])
        .output()
        .unwrap();
    assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
    let v: serde_json::Value = serde_json::from_slice(&e.stdout).unwrap();
    assert_eq!(v["file"], out.to_str().unwrap());
    let log = toolcal::audit::read_log(&std::fs::read(v["audit_file"].as_str().unwrap()).unwrap(), true);
    let steps: Vec<String> =
        log.json_on("/events").iter().map(|e| e["state"].as_str().unwrap().to_string()).collect();
    assert!(steps.iter().any(|s| s == "exported"), "{steps:?}");
    assert!(log.attachments.iter().any(|a| a.name == "T.mod"), "the module it wrote is attached");
    // audit export --json writes a result.json that export accepts.
    let calibrated = calibrate_into_log(&dir);
    let exp_dir = dir.join("exported");
    let x = toolcal()
        .args(["audit", "export", &calibrated, "--dir", exp_dir.to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert!(x.status.success(), "{}", String::from_utf8_lossy(&x.stderr));
    let v: serde_json::Value = serde_json::from_slice(&x.stdout).unwrap();
    assert!(v["written"].as_array().unwrap().iter().any(|f| f.as_str().unwrap().ends_with("result.json")));
    let again = toolcal()
        .env("TOOLCAL_AUDIT_DIR", &dir)
        .args([
            "export",
            exp_dir.join("result.json").to_str().unwrap(),
            "--tool",
            "tRivetGun",
            "--out",
            dir.join("U.mod").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(again.status.success(), "{}", String::from_utf8_lossy(&again.stderr));
    // audit recover --json.
    let rec = toolcal()
        .args(["audit", "recover", &calibrated, dir.join("rec.mcap").to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&rec.stdout).unwrap();
    assert!(v["messages"].as_u64().unwrap() > 10, "{v}");
    // The virtual controller lists its tools.
    let tools = toolcal().args(["virtual-controller", "--list-tools", "--json"]).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&tools.stdout).unwrap();
    assert!(
        v.as_array().unwrap().iter().any(|t| t["name"] == "tRivetGun" && t["module"] == "TcToolData"),
        "{v}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

fn calibrate_into_log(dir: &std::path::Path) -> String {
    let out = toolcal()
        .args(["calibrate", &fixture("virtual-cell"), "--json", "--audit-dir", dir.to_str().unwrap()])
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v["audit_file"].as_str().unwrap().to_string()
}

/// A controller session's summary names the controller and what was read.
#[test]
fn a_controller_session_summary_names_the_controller() {
    let dir = temp_dir("ctrl-summary");
    let (vc, url) = spawn_vc(&[], &[]);
    let out = toolcal()
        .args(["calibrate", &fixture("virtual-cell"), "--controller", &url, "--tool", "tRivetGun", "--json"])
        .args(["--audit-dir", dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let s = toolcal().args(["audit", "summary", v["audit_file"].as_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&s.stdout);
    assert!(text.contains(&format!("controller: {url} (RWS 1.0, system IRB4400-toolcal")), "{text}");
    assert!(text.contains("read flange pose"), "{text}");
    drop(vc);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_closed_pipe_ends_the_command_quietly() {
    use std::io::Read as _;
    // `toolcal rapid check` of a module with many tools, read one byte.
    let dir = temp_dir("pipe");
    let mut m = String::from("MODULE Many\n");
    for i in 0..20_000 {
        m.push_str(&format!(
            "  PERS tooldata t{i}:=[TRUE,[[0,0,{i}],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]];\n"
        ));
    }
    m.push_str("ENDMODULE\n");
    let f = dir.join("Many.mod");
    std::fs::write(&f, m).unwrap();
    let mut child = toolcal()
        .args(["rapid", "check", f.to_str().unwrap()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = child.stdout.take().unwrap();
    let mut one = [0u8; 1];
    out.read_exact(&mut one).unwrap();
    drop(out);
    let mut err = String::new();
    child.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    let status = child.wait().unwrap();
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(status.code(), Some(0), "{err}");
}
