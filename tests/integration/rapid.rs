//! RAPID: robot-side modules, controller-style fixtures, golden output,
//! the controller's f32 re-save.

use toolcal::rapid::export::{header_lines, DofLine, Provenance};
use toolcal::rapid::module::{check_tools, parse_module, write_tool_module, DeclKind, ToolModule};
use toolcal::rapid::number::{controller_resave, format_num};
use toolcal::rapid::{Record, ToolData};

fn read(path: &str) -> String {
    std::fs::read_to_string(format!("{}/{path}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

/// The `rapid/` modules the cell runs are valid for our parser and checker.
#[test]
fn robot_side_modules_parse_and_check() {
    let data = parse_module(&read("rapid/TcToolData.mod")).unwrap();
    assert_eq!(data.tools().count(), 2);
    assert!(check_tools(&data).is_empty(), "{:?}", check_tools(&data));
    let ex = parse_module(&read("rapid/TcExchange.mod")).unwrap();
    for name in ["tcRequest", "tcReply", "tcStatus", "tcMessage", "tcNewTool"] {
        assert_eq!(ex.find(name).map(|d| d.kind), Some(DeclKind::Pers), "{name}");
    }
    assert_eq!(ex.routines, vec!["TcAfterToolChange"]);
    assert!(check_tools(&ex).is_empty());
}

#[test]
fn controller_style_fixture() {
    let m = parse_module(&read("fixtures/rapid/CalibData.mod")).unwrap();
    assert!(m.has_header);
    assert_eq!(m.attributes, vec!["NOSTEPIN"]);
    let kinds: Vec<(&str, DeclKind)> = m.declarations.iter().map(|d| (d.name.as_str(), d.kind)).collect();
    assert_eq!(kinds[0], ("tWeldGun1", DeclKind::TaskPers));
    assert_eq!(kinds[2], ("jtWeldGun1", DeclKind::LocalPers));
    assert_eq!(m.find("pHome").unwrap().kind, DeclKind::Const);
    assert_eq!(m.routines, vec!["CalibTool", "ToolOk"]);
    assert!(check_tools(&m).is_empty(), "{:?}", check_tools(&m));
    let j =
        toolcal::rapid::JointTarget::from_value(m.find("jtWeldGun1").unwrap().value.as_ref().unwrap(), "jt")
            .unwrap();
    assert_eq!(j.robax[0], -1.85403e-6);
    assert!(j.extax.is_unused(0));
    let broken = parse_module(&read("fixtures/rapid/Broken.mod")).unwrap();
    let problems = check_tools(&broken);
    assert!(problems.iter().filter(|p| p.severity == "error").count() >= 3, "{problems:?}");
}

fn provenance() -> Provenance {
    let d = |name, value, sd| DofLine { name, value, sd };
    Provenance {
        tool_name: "tRivetGun".into(),
        written_utc: "2026-12-12T16:40:00Z".into(),
        toolcal_version: "0.1.0".into(),
        measurement_digest: "sha256:0123456789abcdef".into(),
        measurement_dir: "fixtures/virtual-cell".into(),
        method: "lm".into(),
        fits: vec![("flange_circle".into(), 0.12571, 58), ("barrel_cylinder".into(), 0.094312, 549)],
        dofs: [
            d("dx", -0.6003, Some(0.1159)),
            d("dy", -0.6773, Some(0.1112)),
            d("dz", 0.4398, Some(0.0465)),
            d("rx", -1.1169, Some(0.0172)),
            d("ry", -0.0066, Some(0.0181)),
            d("rz", 0.0, None),
        ],
        change: (1.0062, 1.1169),
        within_bounds: true,
        nominal: ToolData::parse("[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]").unwrap(),
    }
}

/// The exported module, byte for byte (`TOOLCAL_BLESS=1` rewrites the golden file).
#[test]
fn golden_export_module() {
    let tool = ToolData::parse("[TRUE,[[-0.600342,-0.677263,370.94],[0.999953,-0.00974629,-5.75518E-05,-5.60944E-07]],[5,[0,0,120],[1,0,0,0],0,0,0]]").unwrap();
    let header = header_lines(&provenance());
    for (task_pers, file) in [(false, "TC_tRivetGun.mod"), (true, "TC_tRivetGun_task.mod")] {
        let text = write_tool_module(&ToolModule {
            module_name: "TC_tRivetGun",
            tool_name: "tRivetGun",
            task_pers,
            tool: &tool,
            header: &header,
        })
        .unwrap();
        let path = format!("{}/tests/golden/{file}", env!("CARGO_MANIFEST_DIR"));
        if std::env::var_os("TOOLCAL_BLESS").is_some() {
            std::fs::write(&path, &text).unwrap();
        }
        let golden = std::fs::read_to_string(&path).unwrap();
        assert!(text == golden, "{file} differs:\n{text}");
        let m = parse_module(&text).unwrap();
        assert!(check_tools(&m).is_empty());
        assert_eq!(
            m.find("tRivetGun").unwrap().kind,
            if task_pers { DeclKind::TaskPers } else { DeclKind::Pers }
        );
    }
    // Refusals.
    let mut massless = tool;
    massless.tload.mass = 0.0;
    assert!(write_tool_module(&ToolModule {
        module_name: "M",
        tool_name: "t",
        task_pers: false,
        tool: &massless,
        header: &[]
    })
    .is_err());
    assert!(write_tool_module(&ToolModule {
        module_name: "M",
        tool_name: "tool0",
        task_pers: false,
        tool: &tool,
        header: &[]
    })
    .is_err());
    assert!(write_tool_module(&ToolModule {
        module_name: "MODULE",
        tool_name: "t",
        task_pers: false,
        tool: &tool,
        header: &[]
    })
    .is_err());
    assert!(write_tool_module(&ToolModule {
        module_name: "M",
        tool_name: &"t".repeat(33),
        task_pers: false,
        tool: &tool,
        header: &[]
    })
    .is_err());
    assert!(write_tool_module(&ToolModule {
        module_name: "M",
        tool_name: "t",
        task_pers: false,
        tool: &tool,
        header: &["Δ".into()]
    })
    .is_err());
}

/// The controller stores `num` as f32 and saves 6 significant digits. A
/// writer that emits more digits loses them on the next save; ours emits
/// what the controller keeps, so a re-save changes nothing.
#[test]
fn controller_resave_worst_case() {
    let (mut naive_worst, mut ours_worst_change, mut ours_vs_exact_small, mut ours_vs_exact_big) =
        (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let mut x = -1999.9873;
    while x < 2000.0 {
        let naive: f64 = format!("{x:.9}").parse().unwrap();
        naive_worst = naive_worst.max((controller_resave(naive) - naive).abs());
        let ours: f64 = format_num(x).parse().unwrap();
        ours_worst_change = ours_worst_change.max((controller_resave(ours) - ours).abs());
        if x.abs() < 1000.0 {
            ours_vs_exact_small = ours_vs_exact_small.max((ours - x).abs());
        } else {
            ours_vs_exact_big = ours_vs_exact_big.max((ours - x).abs());
        }
        x += 0.0137;
    }
    eprintln!(
        "controller re-save, |x| ≤ 2000 mm: a 9-decimal writer loses up to {:.2} µm on re-save; ours: {:.3} µm (rounding to what the controller keeps: ≤ {:.2} µm below 1 m, ≤ {:.2} µm from 1 to 2 m)",
        naive_worst * 1e3, ours_worst_change * 1e3, ours_vs_exact_small * 1e3, ours_vs_exact_big * 1e3
    );
    assert!(ours_worst_change * 1e3 < 1e-6, "our output must be a fixed point of the re-save");
    assert!(ours_vs_exact_small <= 0.5e-3 + 1e-9);
    assert!(ours_vs_exact_big <= 5e-3 + 1e-9);
    assert!(naive_worst > 1e-3, "a naive writer loses more than 1 µm above 1 m");
}

/// `TcExchange.mod`'s `pTcMeasure` is a pose the robot reaches as written:
/// its position, orientation and axis configuration are what the virtual
/// IRB 4400 reports at the thesis' measurement pose (its start pose).
#[tokio::test]
async fn the_measurement_pose_carries_the_configuration_the_controller_reports() {
    use toolcal::rapid::{Record as _, RobTarget};
    use toolcal::rws::client::{ClientOptions, Credentials, Format, RwsClient};
    use toolcal::rws::wire::Coordinate;
    use toolcal::virtual_controller::{Controller, Handle, ServerConfig, DEFAULT_MODULES};
    let ex = parse_module(&read("rapid/TcExchange.mod")).unwrap();
    let p =
        RobTarget::from_value(ex.find("pTcMeasure").unwrap().value.as_ref().unwrap(), "pTcMeasure").unwrap();
    let h =
        Handle::start(Controller::new("IRB4400-toolcal", &DEFAULT_MODULES).unwrap(), ServerConfig::default())
            .await
            .unwrap();
    let c = RwsClient::with_options(
        &h.base_url,
        Credentials::default(),
        ClientOptions::rws1(Format::Xhtml, std::time::Duration::from_secs(3)),
    )
    .unwrap();
    let r = c.robtarget("ROB_1", "tool0", "wobj0", Coordinate::Base).await.unwrap();
    let _ = c.logout().await;
    assert_eq!(p.robconf.0, r.conf, "pTcMeasure's confdata is the controller's at that pose");
    for k in 0..3 {
        assert!((p.trans.0[k] - r.position_mm[k]).abs() < 0.05, "{:?} vs {:?}", p.trans.0, r.position_mm);
    }
    for k in 0..4 {
        assert!((p.rot.0[k] - r.quaternion[k]).abs() < 1e-4, "{:?} vs {:?}", p.rot.0, r.quaternion);
    }
    h.stop().await;
}
