//! `toolcal demo`: one whole session against the embedded virtual
//! controller — what the product does, on a fresh machine, in seconds.
//!
//! The cell is the thesis' (Appendix D flange pose, the IRB 4400's rivet
//! gun of Appendix E, σ = 0.1 mm as the FP7000 of §5.1): the virtual cell
//! ([`crate::cell::Scene::thesis_like`]) mounts the tool with a known error
//! and digitizes 58 flange points, 5 alignment digitizations, 549 barrel
//! points and 5 tip digitizations (§6.1-6.2); the virtual IRC5 holds the
//! CAD nominal in `TcToolData/tRivetGun`. The session reads the flange pose
//! and the nominal from the controller, calibrates, writes the result back
//! with verification, exports the RAPID module, and the demo then compares
//! the result with the truth the virtual cell knows.

use crate::cell::Scene;
use crate::math::{angle_between, Vector3};
use crate::pointset::to_csv;
use crate::rws::client::{ClientOptions, Credentials, Format};
use crate::service::measurement::pose_from_six;
use crate::service::report::Report;
use crate::service::session::{
    self, AuditOptions, ControllerTarget, ExportOptions, MeasurementSource, SessionFailure, SessionRequest,
};
use crate::service::writeback::WriteBackPolicy;
use crate::service::{Context, SessionError};
use crate::virtual_controller::{Controller, Handle, ServerConfig, DEFAULT_MODULES};
use rand::SeedableRng as _;
use serde::Serialize;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The demo's settings.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Seed of the digitizer noise.
    pub seed: u64,
    /// Where the session log, the HTML report and the RAPID module go.
    pub out_dir: PathBuf,
}

/// The result against the virtual cell's truth.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TruthError {
    /// Angle between the calibrated and the true tool z axis, degrees.
    pub axis_deg: f64,
    /// Distance between the calibrated and the true TCP, mm.
    pub tcp_mm: f64,
    /// The same, as 1σ of the reported uncertainty (largest of x, y, z).
    pub tcp_sigmas: f64,
}

/// What the demo did.
#[derive(Debug, Clone, Serialize)]
pub struct DemoOutcome {
    /// The session's report.
    pub report: Report,
    /// The true tool error the virtual cell mounted (mm, degrees).
    pub truth: crate::service::report::ErrorMmDeg,
    /// The result against the truth.
    pub truth_error: TruthError,
    /// The RAPID module.
    pub module_file: String,
    /// The virtual controller's URL (gone once the demo ends).
    pub controller: String,
    /// What the virtual controller holds at the end, read from its state.
    pub controller_holds: String,
    /// Applied writes of the tool on the controller (1 for a clean run).
    pub controller_writes: u32,
    /// Wall time of each step, ms.
    pub timings_ms: Vec<(String, f64)>,
}

/// The measurement set the virtual cell digitizes, as the files a
/// digitizer would export.
#[must_use]
pub fn virtual_cell_files(scene: &Scene, seed: u64) -> Vec<(String, Vec<u8>)> {
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
    let m = scene.measure(&mut rng);
    let header = format!(
        "# toolcal demo: virtual cell Scene::thesis_like(), seed {seed}, sigma 0.1 mm, vision frame, mm\n"
    );
    let toml = "# toolcal demo: the virtual cell's measurement set (docs/CALIBRATION.md).\n\
                sigma_mm = 0.1\n\n[tool]\nname = \"tRivetGun\"\n";
    vec![
        ("measurement.toml".into(), toml.as_bytes().to_vec()),
        ("flange_circle.csv".into(), format!("{header}{}", to_csv(&m.flange_circle)).into_bytes()),
        ("flange_x_point.csv".into(), format!("{header}{}", to_csv(&m.flange_x_points)).into_bytes()),
        ("barrel_cylinder.csv".into(), format!("{header}{}", to_csv(&m.barrel_cylinder)).into_bytes()),
        ("tool_tip.csv".into(), format!("{header}{}", to_csv(&m.tool_tip)).into_bytes()),
    ]
}

/// Run the demo.
///
/// # Errors
/// The virtual controller cannot start, or the session fails.
pub async fn run(opts: &DemoOptions, ctx: &Context) -> Result<DemoOutcome, SessionFailure> {
    let t0 = Instant::now();
    let mut timings = Vec::new();
    let scene = Scene::thesis_like();
    let controller = Controller::new("IRB4400-toolcal", &DEFAULT_MODULES)
        .map_err(|e| SessionError::Input(e.to_string()))?;
    // The thesis' flange pose (Appendix D) is the controller's default;
    // check, so that the demo's scene and its controller agree.
    let thesis = pose_from_six(&[1150.8, 28.7, 1324.9, 0.0, 90.0, 0.0]).expect("six numbers");
    debug_assert!(
        (controller.base_from_flange().translation.vector - thesis.translation.vector).norm() < 1e-6
    );
    let config = ServerConfig::default();
    let credentials = Credentials { user: config.user.clone(), password: config.password.clone() };
    let handle = Handle::start(controller, config)
        .await
        .map_err(|e| SessionError::Input(format!("starting the virtual controller: {e}")))?;
    timings.push(("start_controller".to_string(), t0.elapsed().as_secs_f64() * 1e3));
    let files = virtual_cell_files(&scene, opts.seed);
    let mut req = SessionRequest::offline(MeasurementSource::Files { source: "virtual cell".into(), files });
    req.tool = Some("tRivetGun".into());
    req.controller = Some(ControllerTarget {
        url: handle.base_url.clone(),
        options: ClientOptions::rws1(Format::Xhtml, Duration::from_secs(5)),
        credentials,
    });
    req.write_back = Some(WriteBackPolicy::default());
    req.audit = Some(AuditOptions {
        dir: opts.out_dir.clone(),
        durability: crate::audit::Durability::Disk,
        command: "demo".into(),
        html: true,
    });
    let stamp = crate::audit::writer::now_ns() / 1_000_000;
    let module_file = opts.out_dir.join(format!("TC_tRivetGun-{stamp}.mod"));
    req.export = Some(ExportOptions { path: module_file.clone(), force: false });
    let result = session::run(req, ctx).await;
    let holds = handle.with_controller(|c| c.symbol("tRivetGun").map(String::from)).unwrap_or_default();
    let writes = handle.with_controller(|c| c.writes_of("tRivetGun"));
    let url = handle.base_url.clone();
    handle.stop().await;
    let report = result?;
    timings.extend(report.timings_ms.iter().cloned());
    // Truth: the virtual cell's flange_from_tool against the calibrated one.
    let truth_iso = scene.flange_from_tool;
    let cal = report.calibrated().map_err(|e| SessionError::Input(e.to_string()))?;
    let cal_iso =
        cal.tframe.to_iso().ok_or_else(|| SessionError::Input("calibrated tframe has no rotation".into()))?;
    let z = |iso: &crate::math::Iso3| iso.rotation * Vector3::z();
    let axis_deg = angle_between(&z(&cal_iso), &z(&truth_iso)).to_degrees();
    let d = cal_iso.translation.vector - truth_iso.translation.vector;
    let sd = report.stddev.to_array();
    let sigma = sd[..3].iter().flatten().fold(0.0f64, |m, s| m.max(*s)).max(1e-9);
    let nominal = report.nominal().map_err(|e| SessionError::Input(e.to_string()))?;
    let nominal_iso = nominal.tframe.to_iso().unwrap_or_else(crate::math::Iso3::identity);
    let truth = crate::calibration::ToolError::between(&nominal_iso, &truth_iso);
    timings.push(("total".to_string(), t0.elapsed().as_secs_f64() * 1e3));
    Ok(DemoOutcome {
        truth: crate::service::report::ErrorMmDeg::from_error(&truth),
        truth_error: TruthError { axis_deg, tcp_mm: d.norm(), tcp_sigmas: d.norm() / sigma },
        module_file: module_file.display().to_string(),
        controller: url,
        controller_holds: holds,
        controller_writes: writes,
        timings_ms: timings,
        report,
    })
}
