//! Real measurement files in. The virtual cell's set
//! (`fixtures/virtual-cell`) written in every format calibrates to the same
//! tframe as its CSV set; σ columns are read and used, or the set is
//! refused; bad files get exit 4 with their cause named and nothing fitted.
//!
//! The writers here are hand-written (named points, PTS, decimal commas,
//! ASCII and binary PLY) or the `e57` crate's own writer; `.ci/formats.py`
//! writes PLY and E57 again with Python's `plyfile` and `pye57`, which share
//! no code with the readers, and checks `toolcal calibrate` on them.

use crate::cli::{temp_dir, toolcal};
use crate::util::rng;
use std::collections::BTreeMap;
use toolcal::calibration::{calibrate, Calibration, CalibrationSettings};
use toolcal::math::Point3;
use toolcal::pointset::parse_points;
use toolcal::rapid::{Record as _, ToolData};
use toolcal::service::measurement::MeasurementSet;

const ROLES: [&str; 4] = ["flange_circle", "flange_x_point", "barrel_cylinder", "tool_tip"];

fn fixture_points() -> Vec<(&'static str, Vec<Point3>)> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/virtual-cell");
    ROLES
        .iter()
        .map(|r| {
            let text = std::fs::read_to_string(dir.join(format!("{r}.csv"))).unwrap();
            (*r, parse_points(&text).unwrap().points)
        })
        .collect()
}

fn fixture_toml_head() -> String {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/virtual-cell");
    let t = std::fs::read_to_string(dir.join("measurement.toml")).unwrap();
    // Everything but [files]: the tool, the robot, sigma_mm.
    let mut out = String::new();
    let mut skip = false;
    for line in t.lines() {
        if line.starts_with('[') {
            skip = line.trim() == "[files]";
        }
        if !skip {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

type Files = BTreeMap<String, Vec<u8>>;

fn run(files: &Files) -> Result<Calibration, String> {
    let set = MeasurementSet::from_files("mem", |n| files.get(n).cloned().map(Ok), false)
        .map_err(|e| e.to_string())?;
    let mut settings = CalibrationSettings::default();
    set.apply_settings(&mut settings).map_err(|e| e.to_string())?;
    let nominal = ToolData::parse(set.config.tool.nominal.as_deref().unwrap()).unwrap();
    calibrate(&set.calibration_input(), &nominal, &settings).map_err(|e| e.to_string())
}

/// A set whose every role's points go through `write` into a file named
/// `{role}.{ext}`, with `extra` keys in each role's table.
fn set_with(ext: &str, extra: &str, write: impl Fn(&str, &[Point3]) -> Vec<u8>) -> Files {
    let mut files = Files::new();
    let mut toml = fixture_toml_head();
    toml.push_str("\n[files]\n");
    for (role, pts) in fixture_points() {
        let name = format!("{role}.{ext}");
        toml.push_str(&format!("{role} = {{ path = \"{name}\"{extra} }}\n"));
        files.insert(name, write(role, &pts));
    }
    files.insert("measurement.toml".into(), toml.into_bytes());
    files
}

fn lines(pts: &[Point3], f: impl Fn(usize, &Point3) -> String) -> String {
    pts.iter().enumerate().map(|(i, p)| f(i, p) + "\n").collect()
}

fn ply_binary(pts: &[Point3], double: bool) -> Vec<u8> {
    let ty = if double { "double" } else { "float" };
    let mut b = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by toolcal's format test\nelement vertex {}\n\
         property {ty} x\nproperty {ty} y\nproperty {ty} z\nend_header\n",
        pts.len()
    )
    .into_bytes();
    for p in pts {
        for c in [p.x, p.y, p.z] {
            if double {
                b.extend_from_slice(&c.to_le_bytes());
            } else {
                b.extend_from_slice(&(c as f32).to_le_bytes());
            }
        }
    }
    b
}

/// E57 through the `e57` crate's writer, in metres, split over two scans
/// with different poses (each point stored in its scan's frame).
fn e57_of(pts: &[Point3]) -> Vec<u8> {
    use e57::{E57Writer, Quaternion, Record, RecordValue, Transform, Translation};
    let mut cur = std::io::Cursor::new(Vec::new());
    {
        let mut w = E57Writer::new(&mut cur, "toolcal-format-test").unwrap();
        let half = pts.len() / 2;
        // Scan 2: rotated 90° about z and moved 2 m in x.
        let (c, s) = (std::f64::consts::FRAC_1_SQRT_2, std::f64::consts::FRAC_1_SQRT_2);
        let poses = [
            None,
            Some(Transform {
                rotation: Quaternion { w: c, x: 0.0, y: 0.0, z: s },
                translation: Translation { x: 2.0, y: 0.0, z: 0.0 },
            }),
        ];
        for (k, chunk) in [&pts[..half], &pts[half..]].into_iter().enumerate() {
            let proto = vec![Record::CARTESIAN_X_F64, Record::CARTESIAN_Y_F64, Record::CARTESIAN_Z_F64];
            let mut pc = w.add_pointcloud(&format!("scan-{k}"), proto).unwrap();
            pc.set_transform(poses[k].clone());
            for p in chunk {
                let m = p.coords / 1000.0;
                // local = R⁻¹ (p − t); R = 90° about z: R⁻¹(x, y) = (y, −x).
                let l = if k == 0 { m } else { nalgebra::Vector3::new(m.y, -(m.x - 2.0), m.z) };
                pc.add_point(vec![
                    RecordValue::Double(l.x),
                    RecordValue::Double(l.y),
                    RecordValue::Double(l.z),
                ])
                .unwrap();
            }
            pc.finalize().unwrap();
        }
        w.finalize().unwrap();
    }
    cur.into_inner()
}

/// The largest position and angle difference of two tframes, mm and degrees.
fn difference(a: &ToolData, b: &ToolData) -> (f64, f64) {
    let (ia, ib) = (a.tframe.to_iso().unwrap(), b.tframe.to_iso().unwrap());
    let dp = (ia.translation.vector - ib.translation.vector).norm();
    let da = (ia.rotation.inverse() * ib.rotation).angle().to_degrees();
    (dp, da)
}

#[test]
fn every_format_calibrates_to_the_csv_answer() {
    let csv = set_with("csv", "", |_, p| toolcal::pointset::to_csv(p).into_bytes());
    let base = run(&csv).expect("the CSV set calibrates");
    let comma = |v: f64| format!("{v:.6}").replace('.', ",");
    let mut named = fixture_toml_head();
    named.push_str("\n[files]\n");
    let mut export = String::from("// Spatial Analyzer point export\n// Units: Millimeters\n");
    for (role, pts) in fixture_points() {
        export.push_str(&lines(&pts, |i, p| {
            format!("CELL::{role}::P{}, {:.6}, {:.6}, {:.6}", i + 1, p.x, p.y, p.z)
        }));
        named.push_str(&format!("{role} = {{ path = \"export.txt\", select = \"CELL::{role}::*\" }}\n"));
    }
    let named = Files::from([
        ("measurement.toml".into(), named.into_bytes()),
        ("export.txt".into(), export.into_bytes()),
    ]);
    let cases: Vec<(&str, Files, f64, f64)> = vec![
        (
            "csv ; with decimal commas",
            set_with("csv", "", |_, p| {
                ("X;Y;Z\n".to_string()
                    + &lines(p, |_, q| format!("{};{};{}", comma(q.x), comma(q.y), comma(q.z))))
                    .into_bytes()
            }),
            0.002,
            0.0002,
        ),
        (
            "text, tabs, no header",
            set_with("asc", "", |_, p| {
                lines(p, |_, q| format!("{:.6}\t{:.6}\t{:.6}", q.x, q.y, q.z)).into_bytes()
            }),
            0.002,
            0.0002,
        ),
        ("named, one export for every role (select)", named, 0.002, 0.0002),
        (
            "pts in metres",
            set_with("pts", ", units = \"m\"", |_, p| {
                (format!("{}\n", p.len())
                    + &lines(p, |_, q| {
                        format!("{:.9} {:.9} {:.9} -1200 10 20 30", q.x / 1e3, q.y / 1e3, q.z / 1e3)
                    }))
                    .into_bytes()
            }),
            0.002,
            0.0002,
        ),
        (
            "ply ascii",
            set_with("ply", "", |_, p| {
                (format!(
                    "ply\nformat ascii 1.0\nelement vertex {}\nproperty double x\nproperty double y\nproperty double z\nend_header\n",
                    p.len()
                ) + &lines(p, |_, q| format!("{} {} {}", q.x, q.y, q.z)))
                    .into_bytes()
            }),
            0.002,
            0.0002,
        ),
        ("ply binary double", set_with("ply", "", |_, p| ply_binary(p, true)), 0.002, 0.0002),
        // float32 holds about 7 digits: at 2 m, 0.12 µm per coordinate.
        ("ply binary float32", set_with("ply", "", |_, p| ply_binary(p, false)), 0.005, 0.0005),
        ("e57, two scans with poses", set_with("e57", "", |_, p| e57_of(p)), 0.002, 0.0002),
        (
            "named with σ = sigma_mm in a column",
            set_with("txt", "", |role, p| {
                ("name x y z sigma\n".to_string()
                    + &lines(p, |i, q| format!("{role}{i} {:.6} {:.6} {:.6} 0.1", q.x, q.y, q.z)))
                    .into_bytes()
            }),
            0.002,
            0.0002,
        ),
    ];
    for (name, files, tol_mm, tol_deg) in cases {
        let c = run(&files).unwrap_or_else(|e| panic!("{name}: {e}"));
        let (dp, da) = difference(&base.tooldata, &c.tooldata);
        eprintln!("{name:<44} Δ {dp:.2e} mm {da:.2e}°");
        assert!(dp <= tol_mm && da <= tol_deg, "{name}: {dp} mm, {da}° from the CSV answer");
    }
}

/// Barrel points with mixed σ (half 0.03 mm, half 0.3 mm): with the σ
/// column read, the χ² gate passes and the report says the fit weighed
/// them; with one `sigma_mm` (the smaller), the same points are refused.
#[test]
fn sigma_is_read_or_the_set_is_refused() {
    use rand::Rng as _;
    use rand_distr::{Distribution, Normal};
    let scene = toolcal::cell::Scene::thesis_like();
    let mut g = rng(20);
    let m = scene.measure(&mut g);
    // Fresh noise on the barrel: the scene's σ = 0.1 replaced by mixed σ
    // around the noise-free surface (the fitted cylinder of a large set).
    let truth = toolcal::geometry::cylinder::fit_cylinder(&m.barrel_cylinder, &Default::default()).unwrap();
    let cyl = truth.cylinder();
    let mut rows = String::from("x,y,z,sigma\n");
    let mut plain = String::from("x,y,z\n");
    for p in &m.barrel_cylinder {
        let foot = cyl.closest_axis_point(p);
        let on = foot + (p - foot).normalize() * cyl.radius;
        let s: f64 = if g.gen_bool(0.5) { 0.03 } else { 0.3 };
        let n = Normal::new(0.0, s).unwrap();
        let q = on + nalgebra::Vector3::new(n.sample(&mut g), n.sample(&mut g), n.sample(&mut g));
        rows.push_str(&format!("{:.6},{:.6},{:.6},{s}\n", q.x, q.y, q.z));
        plain.push_str(&format!("{:.6},{:.6},{:.6}\n", q.x, q.y, q.z));
    }
    // The flange and tip carry the scene's σ = 0.1 in a column, so that
    // sigma_mm speaks for the barrel alone.
    let with_sigma = |pts: &[Point3]| {
        ("x,y,z,sigma\n".to_string() + &lines(pts, |_, q| format!("{:.6},{:.6},{:.6},0.1", q.x, q.y, q.z)))
            .into_bytes()
    };
    let base = |barrel: &str, sigma: f64| {
        let mut f = Files::new();
        f.insert("flange_circle.csv".into(), with_sigma(&m.flange_circle));
        f.insert("flange_x_point.csv".into(), with_sigma(&m.flange_x_points));
        f.insert("tool_tip.csv".into(), with_sigma(&m.tool_tip));
        f.insert("barrel_cylinder.csv".into(), barrel.as_bytes().to_vec());
        let toml = format!(
            "sigma_mm = {sigma}\n[tool]\nnominal = \"[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]\"\n"
        );
        f.insert("measurement.toml".into(), toml.into_bytes());
        f
    };
    let c = run(&base(&rows, 0.1)).expect("the σ column read: the gate passes");
    let fit = &c.barrel_fit;
    assert_eq!(fit.point_sigma_mm, Some([0.03, 0.3]), "the report says the fit weighed the points");
    assert!(fit.method.contains("σᵢ"), "{}", fit.method);
    let t = fit.residual_test.as_ref().unwrap();
    assert!(t.passed && t.ratio < 1.2, "χ²/ν ratio {}", t.ratio);
    // The same points with one σ, the smaller: refused (the σ = 0.3 half is
    // either stray at 4.7 × 0.03 mm, or fails the χ² gate).
    let e = run(&base(&plain, 0.03)).unwrap_err();
    assert!(e.starts_with("barrel_cylinder: "), "{e}");
    assert!(e.contains("are stray") || e.contains("declared σ 0.03"), "{e}");
    // With the σ column dropped but one σ large enough, the fit passes and
    // its uncertainty is larger than the weighted one's.
    let loose = run(&base(&plain, 0.3)).expect("σ = 0.3 for every point passes");
    assert!(loose.barrel_fit.point_sigma_mm.is_none());
    assert!(
        loose.barrel_fit.radius_sd_mm > 1.5 * fit.radius_sd_mm,
        "{} vs {}",
        loose.barrel_fit.radius_sd_mm,
        fit.radius_sd_mm
    );
}

/// Each bad file: exit 4, its cause named, nothing fitted (no result on
/// stdout; the session log records the refusal).
#[test]
fn bad_files_get_exit_4_with_the_cause_named() {
    let good = set_with("csv", "", |_, p| toolcal::pointset::to_csv(p).into_bytes());
    let barrel_ply = ply_binary(&fixture_points()[2].1, true);
    let barrel_e57 = e57_of(&fixture_points()[2].1);
    let mut damaged = barrel_e57.clone();
    damaged[1024 + 64] ^= 0x20;
    let cases: Vec<(&str, &str, Vec<u8>, &str)> = vec![
        ("truncated binary PLY", "{ path = \"b.ply\" }", barrel_ply[..barrel_ply.len() - 7].to_vec(), "ply:"),
        ("E57 with a damaged page", "{ path = \"b.e57\" }", damaged, "e57:"),
        (
            "wrong column map",
            "{ path = \"b.txt\", columns = { x = 1, y = 2, z = 5 } }",
            lines(&fixture_points()[2].1, |_, q| format!("{} {} {}", q.x, q.y, q.z)).into_bytes(),
            "expected 5 values, found 3",
        ),
        (
            "contradictory units",
            "{ path = \"b.csv\", units = \"mm\" }",
            ("x [m],y [m],z [m]\n".to_string()
                + &lines(&fixture_points()[2].1, |_, q| {
                    format!("{},{},{}", q.x / 1e3, q.y / 1e3, q.z / 1e3)
                }))
                .into_bytes(),
            "states its units as m",
        ),
        (
            "σ ≤ 0",
            "{ path = \"b.csv\" }",
            ("x,y,z,sigma\n".to_string()
                + &lines(&fixture_points()[2].1, |i, q| {
                    format!("{},{},{},{}", q.x, q.y, q.z, if i == 7 { 0.0 } else { 0.1 })
                }))
                .into_bytes(),
            "line 9: σ 0 is not a positive number",
        ),
        (
            "a glob that matches nothing",
            "{ path = \"b.txt\", select = \"BARREL*\" }",
            lines(&fixture_points()[2].1, |i, q| format!("FLANGE{i} {} {} {}", q.x, q.y, q.z)).into_bytes(),
            "select \"BARREL*\" matches none",
        ),
        (
            "decimal commas between commas",
            "{ path = \"b.csv\" }",
            lines(&fixture_points()[2].1, |_, q| {
                format!("{:.3},{:.3},{:.3}", q.x, q.y, q.z).replace('.', ",")
            })
            .into_bytes(),
            "decimal commas",
        ),
    ];
    for (k, (name, entry, bytes, want)) in cases.into_iter().enumerate() {
        let dir = temp_dir(&format!("badfile-{k}"));
        let logs = dir.join("logs");
        for (f, b) in &good {
            if f != "barrel_cylinder.csv" && f != "measurement.toml" {
                std::fs::write(dir.join(f), b).unwrap();
            }
        }
        let toml = String::from_utf8(good["measurement.toml"].clone()).unwrap();
        let toml: String = toml
            .lines()
            .map(|l| {
                if l.starts_with("barrel_cylinder") {
                    format!("barrel_cylinder = {entry}")
                } else {
                    l.into()
                }
            })
            .collect::<Vec<_>>()
            .join("\n");
        std::fs::write(dir.join("measurement.toml"), toml).unwrap();
        let file = entry.split('"').nth(1).unwrap();
        std::fs::write(dir.join(file), &bytes).unwrap();
        let out = toolcal()
            .args(["calibrate", dir.to_str().unwrap(), "--json", "--audit-dir", logs.to_str().unwrap()])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(4), "{name}: {stderr}");
        assert!(stderr.contains(file) && stderr.contains(want), "{name}: {stderr}");
        assert!(out.stdout.is_empty(), "{name}: nothing fitted, nothing printed");
        // `toolcal points` names the same cause.
        let p = toolcal().args(["points", dir.join(file).to_str().unwrap()]).output().unwrap();
        if !entry.contains(',') {
            assert_eq!(p.status.code(), Some(4), "points {name}");
        }
    }
}

#[test]
fn points_says_what_a_file_gives() {
    let dir = temp_dir("points-cmd");
    let f = dir.join("export.txt");
    std::fs::write(
        &f,
        "// Units: Millimeters\nA::tip::1 1.0 2.0 3.0 0.05\nA::tip::2 1.0 2.0 3.0 0.07\nA::rim::1 4 5 6 0.1\n",
    )
    .unwrap();
    let out = toolcal().args(["points", f.to_str().unwrap(), "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["format"], "named");
    assert_eq!(v["points"], 3);
    assert_eq!(v["units"], "mm");
    assert_eq!(v["units_stated"], true);
    assert_eq!(v["sigma"], true);
    assert_eq!(v["duplicates"], 1);
    assert_eq!(v["names"][2], "A::rim::1");
    assert_eq!(v["bounding_box_mm"]["max"][2], 6.0);
    let sel =
        toolcal().args(["points", f.to_str().unwrap(), "--select", "*rim*", "--json"]).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&sel.stdout).unwrap();
    assert_eq!(v["points"], 1);
    let text = toolcal().args(["points", f.to_str().unwrap(), "--units", "m"]).output().unwrap();
    assert_eq!(text.status.code(), Some(4), "the file says mm");
    assert!(String::from_utf8_lossy(&text.stderr).contains("states its units as mm"));
    let plain = toolcal().args(["points", f.to_str().unwrap()]).output().unwrap();
    let s = String::from_utf8_lossy(&plain.stdout);
    assert!(s.contains("3 points, format named") && s.contains("duplicates: 1"), "{s}");
}

/// A set's file that is a link, or a FIFO given to `points`, is refused by
/// name (a FIFO hung the read; a link to /dev/zero never ended it).
#[test]
fn links_fifos_and_devices_are_refused() {
    let dir = temp_dir("links");
    let good = set_with("csv", "", |_, p| toolcal::pointset::to_csv(p).into_bytes());
    for (f, b) in &good {
        if f != "barrel_cylinder.csv" {
            std::fs::write(dir.join(f), b).unwrap();
        }
    }
    std::os::unix::fs::symlink("/dev/zero", dir.join("barrel_cylinder.csv")).unwrap();
    let out = toolcal().args(["calibrate", dir.to_str().unwrap(), "--json"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(4), "{stderr}");
    assert!(stderr.contains("barrel_cylinder.csv") && stderr.contains("a link"), "{stderr}");
    let fifo = dir.join("pipe.csv");
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let out = toolcal().args(["points", fifo.to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(4));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a regular file"));
}
