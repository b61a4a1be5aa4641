//! MCAP session audit: channel contents and schema
//! validity, crash safety with `kill -9`-style aborts at every step followed
//! by recover and verify, replay, hostile files, recording failures.

use crate::cli::{fixture, temp_dir, toolcal};
use base64::Engine as _;
use std::path::{Path, PathBuf};
use toolcal::audit::check::verify;
use toolcal::audit::read_log;

fn calibrate_into(dir: &Path, extra: &[&str]) -> (serde_json::Value, PathBuf) {
    let mut args = vec![
        "calibrate".to_string(),
        fixture("virtual-cell"),
        "--json".into(),
        "--audit-dir".into(),
        dir.display().to_string(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let out = toolcal().args(&args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let file = PathBuf::from(v["audit_file"].as_str().unwrap());
    (v, file)
}

#[test]
fn every_channel_is_recorded_and_valid() {
    let dir = temp_dir("audit-channels");
    let (result, file) = calibrate_into(&dir, &[]);
    assert!(file.starts_with(&dir) && file.extension().unwrap() == "mcap");
    let log = read_log(&std::fs::read(&file).unwrap(), true);
    assert!(log.complete, "{:?}", log.stopped);
    let v = verify(&log);
    assert!(v.problems.is_empty(), "{:?}", v.problems);
    assert!(v.steps_complete);
    // The five input files and the session's report.json.
    assert_eq!(v.attachments_ok, 6);
    let topics: std::collections::BTreeSet<&str> = log.channels.values().map(|c| c.topic.as_str()).collect();
    for t in [
        "/tf",
        "/robot/flange_pose",
        "/robot/flange_pose_abb",
        "/vision/flange_circle",
        "/vision/flange_x_point",
        "/vision/barrel_cylinder",
        "/vision/tool_tip",
        "/scene",
        "/fit/flange_circle",
        "/fit/barrel_cylinder",
        "/calibration/result",
        "/rapid/tooldata",
        "/events",
        "/log",
    ] {
        assert!(topics.contains(t), "missing {t}");
    }
    let schema_of = |topic: &str| {
        let c = log.channels.values().find(|c| c.topic == topic).unwrap();
        log.schemas[&c.schema_id].name.clone()
    };
    assert_eq!(schema_of("/tf"), "foxglove.FrameTransforms");
    assert_eq!(schema_of("/vision/barrel_cylinder"), "foxglove.PointCloud");
    assert_eq!(schema_of("/scene"), "foxglove.SceneUpdate");
    assert_eq!(schema_of("/log"), "foxglove.Log");
    // The barrel cloud holds the 549 input points: float32 metres about
    // the cloud's pose, each within float32's resolution of the file's.
    let cloud = &log.json_on("/vision/barrel_cylinder")[0];
    let bytes = base64::engine::general_purpose::STANDARD.decode(cloud["data"].as_str().unwrap()).unwrap();
    assert_eq!((bytes.len(), cloud["point_stride"].as_u64()), (549 * 12, Some(12)));
    let origin = &cloud["pose"]["position"];
    let o = [origin["x"].as_f64().unwrap(), origin["y"].as_f64().unwrap(), origin["z"].as_f64().unwrap()];
    let file = toolcal::pointset::parse_points(
        &std::fs::read_to_string(fixture("virtual-cell/barrel_cylinder.csv")).unwrap(),
    )
    .unwrap();
    for (k, p) in file.points.iter().enumerate() {
        for c in 0..3 {
            let at = 12 * k + 4 * c;
            let v = f32::from_le_bytes(bytes[at..at + 4].try_into().unwrap());
            let mm = (o[c] + f64::from(v)) * 1e3;
            assert!((mm - p[c]).abs() < 1e-4, "point {k} coordinate {c}: {mm} vs {}", p[c]);
        }
    }
    // The recorded result is the printed one.
    let rec = &log.json_on("/calibration/result")[0];
    assert_eq!(rec["tooldata"], result["tooldata"]);
    assert_eq!(rec["tool_error"], result["tool_error"]);
    let stages: Vec<String> =
        log.json_on("/rapid/tooldata").iter().map(|t| t["stage"].as_str().unwrap().to_string()).collect();
    assert_eq!(stages, vec!["nominal", "calibrated"]);
    // The frame tree links the base, the flange, the vision frame and both tools.
    let tf = &log.json_on("/tf")[0]["transforms"];
    let children: Vec<&str> =
        tf.as_array().unwrap().iter().map(|t| t["child_frame_id"].as_str().unwrap()).collect();
    for f in ["flange", "vision", "flange_measured", "tool_nominal", "tool_calibrated"] {
        assert!(children.contains(&f), "{children:?}");
    }
    // Inputs are attached byte for byte.
    let toml = log.attachments.iter().find(|a| a.name == "measurement.toml").unwrap();
    assert_eq!(toml.data, std::fs::read(fixture("virtual-cell/measurement.toml")).unwrap());
    assert!(log.metadata("configuration").unwrap().contains_key("nominal_tool"));
    assert!(log.metadata("toolcal").unwrap().contains_key("version"));
    std::fs::remove_dir_all(&dir).ok();
}

/// A process killed right after each step leaves a file from which every
/// completed step can be read; `recover` makes it a valid file again.
#[test]
fn abort_at_every_step_then_recover_and_verify() {
    let steps = ["session_started", "inputs_recorded", "fits_done", "calibrated"];
    for (k, step) in steps.iter().enumerate() {
        let dir = temp_dir(&format!("audit-abort-{k}"));
        let out = toolcal()
            .args(["calibrate", &fixture("virtual-cell"), "--audit-dir", dir.to_str().unwrap()])
            .env("TOOLCAL_TEST_ABORT_AFTER", step)
            .output()
            .unwrap();
        assert!(!out.status.success(), "the process was expected to abort after {step}");
        let file = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .find(|p| p.extension().is_some_and(|x| x == "mcap"))
            .unwrap();
        let log = read_log(&std::fs::read(&file).unwrap(), true);
        assert!(!log.complete);
        let v = verify(&log);
        assert_eq!(v.steps, steps[..=k].to_vec(), "after aborting at {step}");
        let verify_out = toolcal().args(["audit", "verify", file.to_str().unwrap()]).output().unwrap();
        assert_eq!(verify_out.status.code(), Some(4));
        assert!(String::from_utf8_lossy(&verify_out.stdout).contains(&format!("stopped after \"{step}\"")));
        let recovered = dir.join("recovered.mcap");
        let rec = toolcal()
            .args(["audit", "recover", file.to_str().unwrap(), recovered.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(rec.status.success(), "{}", String::from_utf8_lossy(&rec.stderr));
        let log2 = read_log(&std::fs::read(&recovered).unwrap(), true);
        assert!(log2.complete, "{:?}", log2.stopped);
        assert_eq!(log2.messages.len(), log.messages.len());
        assert_eq!(verify(&log2).steps, steps[..=k].to_vec());
        if k >= 1 {
            assert_eq!(log2.attachments.len(), 5, "inputs survive once recorded");
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}

#[test]
fn replay_reproduces_the_result() {
    let dir = temp_dir("audit-replay");
    for extra in [
        &[][..],
        &["--method", "ga", "--population", "60", "--generations", "60", "--seed", "7"][..],
        &["--method", "linear", "--no-tip"][..],
    ] {
        let (_, file) = calibrate_into(&dir, extra);
        let out = toolcal().args(["audit", "replay", file.to_str().unwrap(), "--json"]).output().unwrap();
        assert!(
            out.status.success(),
            "{extra:?}: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["identical"], true);
    }
    // Tampering with a recorded input is caught by verify (digest) and by replay.
    let (_, file) = calibrate_into(&dir, &[]);
    let mut bytes = std::fs::read(&file).unwrap();
    let needle = b"-1910.011583";
    let at = bytes
        .windows(needle.len())
        .position(|w| w == needle)
        .expect("attachment bytes are stored uncompressed");
    bytes[at + 1] = b'2';
    let tampered = dir.join("tampered.mcap");
    std::fs::write(&tampered, &bytes).unwrap();
    let v = toolcal().args(["audit", "verify", tampered.to_str().unwrap()]).output().unwrap();
    assert_eq!(v.status.code(), Some(4));
    let s = String::from_utf8_lossy(&v.stdout);
    assert!(s.contains("CRC") || s.contains("crc") || s.contains("digest"), "{s}");
    // A careful forger rewrites the file with valid CRCs: verify still
    // sees the attachment digest, and replay re-runs on the altered input
    // and reports the different result.
    let log = toolcal::audit::read_log(&std::fs::read(&file).unwrap(), true);
    let forged = dir.join("forged.mcap");
    {
        let mut w = mcap::WriteOptions::new()
            .create(std::io::BufWriter::new(std::fs::File::create(&forged).unwrap()))
            .unwrap();
        let mut schema_ids = std::collections::BTreeMap::new();
        for (id, sc) in &log.schemas {
            schema_ids.insert(*id, w.add_schema(&sc.name, &sc.encoding, &sc.data).unwrap());
        }
        let mut channel_ids = std::collections::BTreeMap::new();
        for (id, c) in &log.channels {
            let ch = w
                .add_channel(schema_ids[&c.schema_id], &c.topic, &c.message_encoding, &Default::default())
                .unwrap();
            channel_ids.insert(*id, ch);
        }
        for m in &log.messages {
            let h = mcap::records::MessageHeader {
                channel_id: channel_ids[&m.channel_id],
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.log_time,
            };
            w.write_to_known_channel(&h, &m.data).unwrap();
        }
        for (name, md) in &log.metadata {
            w.write_metadata(&mcap::records::Metadata { name: name.clone(), metadata: md.clone() }).unwrap();
        }
        for a in &log.attachments {
            let mut data = a.data.clone();
            if a.name == "barrel_cylinder.csv" {
                let at = data.windows(needle.len()).position(|x| x == needle).unwrap();
                data[at + 1] = b'2';
            }
            w.attach(&mcap::Attachment {
                log_time: a.log_time,
                create_time: a.log_time,
                name: a.name.clone(),
                media_type: a.media_type.clone(),
                data: data.into(),
            })
            .unwrap();
        }
        w.finish().unwrap();
    }
    let v = toolcal().args(["audit", "verify", forged.to_str().unwrap()]).output().unwrap();
    assert_eq!(v.status.code(), Some(4));
    assert!(
        String::from_utf8_lossy(&v.stdout).contains("barrel_cylinder.csv: digest"),
        "{}",
        String::from_utf8_lossy(&v.stdout)
    );
    let r = toolcal().args(["audit", "replay", forged.to_str().unwrap(), "--json"]).output().unwrap();
    assert_eq!(r.status.code(), Some(1), "{}", String::from_utf8_lossy(&r.stderr));
    let j: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(j["identical"], false);
    assert!(
        j["differences"].as_array().unwrap().iter().any(|d| d.as_str().unwrap().starts_with("tool_error")),
        "{j}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn hostile_files_get_a_clear_report() {
    let dir = temp_dir("audit-hostile");
    let (_, file) = calibrate_into(&dir, &[]);
    let good = std::fs::read(&file).unwrap();
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("empty", vec![]),
        ("foreign", b"PK\x03\x04 this is a zip, not a session".to_vec()),
        ("truncated", good[..good.len() / 3].to_vec()),
        ("header only", good[..8].to_vec()),
    ];
    for (name, bytes) in cases {
        let p = dir.join(format!("{}.mcap", name.replace(' ', "_")));
        std::fs::write(&p, &bytes).unwrap();
        for cmd in ["verify", "summary"] {
            let out = toolcal().args(["audit", cmd, p.to_str().unwrap()]).output().unwrap();
            let all =
                format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
            assert!(!all.contains("panicked"), "{name} {cmd}: {all}");
            if name != "truncated" {
                assert_eq!(out.status.code(), Some(4), "{name} {cmd}: {all}");
            }
        }
    }
    // Random corruption anywhere never panics the reader.
    for k in 0..200 {
        let mut b = good.clone();
        let i = (k * 7919) % b.len();
        b[i] ^= 0x5a;
        let log = read_log(&b, true);
        let _ = verify(&log);
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_unwritable_audit_dir_stops_the_session() {
    let dir = temp_dir("audit-unwritable");
    let blocker = dir.join("not-a-dir");
    std::fs::write(&blocker, b"x").unwrap();
    let out = toolcal()
        .args(["calibrate", &fixture("virtual-cell"), "--json", "--audit-dir", blocker.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(out.stdout.is_empty(), "no result without a session log");
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot record the session"));
    std::fs::remove_dir_all(&dir).ok();
}

/// A calibration that reads the cell from a controller records the
/// controller's identity, the value read before, every RWS exchange — and
/// never the password, the session cookies or Digest material; it replays
/// offline.
#[test]
fn controller_session_is_recorded_without_secrets() {
    let password = "Zq8-unique-secret-7741";
    let (vc, url) = crate::cli::spawn_vc(&[], &[("TOOLCAL_VC_PASSWORD", password)]);
    let dir = temp_dir("audit-controller");
    let out = toolcal()
        .args([
            "calibrate",
            &fixture("virtual-cell"),
            "--controller",
            &url,
            "--tool",
            "tRivetGun",
            "--json",
            "--audit-dir",
            dir.to_str().unwrap(),
        ])
        .env("TOOLCAL_RWS_PASSWORD", password)
        .output()
        .unwrap();
    drop(vc);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(
        (v["flange_pose"]["xyz_mm"][0].as_f64().unwrap() - 1150.8).abs() < 1e-3,
        "the pose came from the controller"
    );
    let file = PathBuf::from(v["audit_file"].as_str().unwrap());
    let bytes = std::fs::read(&file).unwrap();
    let log = read_log(&bytes, true);
    assert!(verify(&log).problems.is_empty(), "{:?}", verify(&log).problems);
    let exchanges = log.json_on("/rws/exchange");
    assert!(exchanges.len() >= 4, "{exchanges:?}");
    assert!(exchanges
        .iter()
        .any(|e| e["path"].as_str().unwrap().contains("robtarget") && e["status"] == 200));
    assert!(exchanges.iter().any(|e| e["path"] == "/logout"));
    assert_eq!(log.metadata("controller").unwrap()["name"], "IRB4400-toolcal");
    let stages: Vec<String> =
        log.json_on("/rapid/tooldata").iter().map(|t| t["stage"].as_str().unwrap().to_string()).collect();
    assert_eq!(stages, vec!["read_before", "nominal", "calibrated"]);
    // Search the raw file and, since chunks are compressed, everything decoded.
    let mut text = String::from_utf8_lossy(&bytes).into_owned();
    for m in &log.messages {
        text.push_str(&String::from_utf8_lossy(&m.data));
    }
    for a in &log.attachments {
        text.push_str(&String::from_utf8_lossy(&a.data));
    }
    for (name, md) in &log.metadata {
        text.push_str(&format!("{name} {md:?}"));
    }
    assert!(text.contains("/rw/motionsystem/mechunits/ROB_1/robtarget"), "the decoded text is searched");
    for secret in [password, "http.session", "ABBCX", "Digest ", "cnonce", "response="] {
        assert!(!text.contains(secret), "the session file contains {secret:?}");
    }
    assert!(!String::from_utf8_lossy(&out.stderr).contains(password));
    // Replay needs no controller: the nominal and pose it read are recorded.
    let replay = toolcal().args(["audit", "replay", file.to_str().unwrap(), "--json"]).output().unwrap();
    assert!(replay.status.success(), "{}", String::from_utf8_lossy(&replay.stdout));
    std::fs::remove_dir_all(&dir).ok();
}

/// One damaged attachment (its CRC fails) is skipped and named; the records
/// after it — the calibration, the write-back — are still read by `audit
/// summary`, and `audit recover` rewrites everything else into a file that
/// verifies.
#[test]
fn a_damaged_attachment_loses_only_itself() {
    let dir = temp_dir("audit-damaged-attachment");
    let out = toolcal().args(["demo", "--json", "--out", dir.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut bytes = std::fs::read(v["audit_file"].as_str().unwrap()).unwrap();
    // Inside the first measurement file's bytes (attached first).
    let at = bytes.windows(14).position(|w| w == b"# toolcal demo").expect("the first input's text") + 50;
    bytes[at..at + 8].copy_from_slice(b"XXXXXXXX");
    let damaged = dir.join("damaged.mcap");
    std::fs::write(&damaged, &bytes).unwrap();
    let log = read_log(&bytes, true);
    assert!(log.complete, "read to the footer: {:?}", log.stopped);
    assert_eq!(log.damaged.len(), 1, "{:?}", log.damaged);
    assert!(log.damaged[0].contains("an attachment") && log.damaged[0].contains("CRC"), "{:?}", log.damaged);
    assert!(verify(&log).problems.iter().any(|p| p.starts_with("damaged: an attachment")));
    let summary = toolcal().args(["audit", "summary", damaged.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&summary.stdout);
    assert!(text.contains("damaged: an attachment"), "{text}");
    assert!(
        text.contains("write-back: tRivetGun written and verified"),
        "the write-back is still read: {text}"
    );
    assert!(text.contains("result (lm)"), "{text}");
    let recovered = dir.join("recovered.mcap");
    let r = toolcal()
        .args(["audit", "recover", damaged.to_str().unwrap(), recovered.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(String::from_utf8_lossy(&r.stdout).contains("not recovered: an attachment"));
    let again = read_log(&std::fs::read(&recovered).unwrap(), true);
    // What it lacks is said: the damaged attachment, and only that.
    let checked = verify(&again);
    assert_eq!(checked.problems.len(), 1, "{:?}", checked.problems);
    assert!(checked.problems[0].contains("is recorded but missing"), "{:?}", checked.problems);
    assert!(again.json_on("/events").iter().any(|e| e["state"] == "verified" || e["state"] == "read_back"));
    assert_eq!(again.attachments.len(), log.attachments.len(), "every other attachment kept");
    assert!(again.damaged.is_empty() && again.complete);
    std::fs::remove_dir_all(&dir).ok();
}
