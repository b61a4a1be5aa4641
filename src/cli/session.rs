//! Recording a command's session in the MCAP audit log (`docs/AUDIT.md`):
//! what is recorded when, and the `tracing` layer that feeds `/log`.

use super::calibrate::LoadedSet;
use clap::Args;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Mutex;
use toolcal::audit::schema::{self, LogLevel};
use toolcal::audit::AuditError;
pub(crate) use toolcal::audit::Recorder;
use toolcal::calibration::Calibration;
use toolcal::math::{AbbQuaternion, Iso3, PoseXyzEulerDeg, Vector3};
use toolcal::rapid::ToolData;

/// Where session logs go.
#[derive(Debug, Default, Args)]
pub(crate) struct AuditArgs {
    /// Directory of the session logs (default: $TOOLCAL_AUDIT_DIR, else ./sessions).
    #[arg(long = "audit-dir")]
    audit_dir: Option<PathBuf>,
    /// Sync every session step to disk (survives power loss), not only at the end.
    #[arg(long)]
    audit_sync: bool,
}

impl AuditArgs {
    pub(crate) fn durability(&self) -> toolcal::audit::Durability {
        if self.audit_sync {
            toolcal::audit::Durability::Disk
        } else {
            toolcal::audit::Durability::Process
        }
    }

    pub(crate) fn dir(&self) -> PathBuf {
        self.audit_dir
            .clone()
            .or_else(|| std::env::var_os("TOOLCAL_AUDIT_DIR").map(PathBuf::from))
            .unwrap_or_else(|| PathBuf::from("sessions"))
    }
}

/// `tracing` events waiting to be written to `/log` at the next step.
static PENDING: Mutex<Vec<(LogLevel, String, String, u32)>> = Mutex::new(Vec::new());

/// A `tracing` layer that queues events for the session log.
pub(crate) struct CaptureLayer;

struct Visitor(String);

impl tracing::field::Visit for Visitor {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if !self.0.is_empty() {
            self.0.push(' ');
        }
        if field.name() == "message" {
            self.0.push_str(&format!("{value:?}"));
        } else {
            self.0.push_str(&format!("{}={value:?}", field.name()));
        }
    }
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for CaptureLayer {
    fn on_event(&self, event: &tracing::Event<'_>, _ctx: tracing_subscriber::layer::Context<'_, S>) {
        let meta = event.metadata();
        if !meta.target().starts_with("toolcal") {
            return;
        }
        let level = match *meta.level() {
            tracing::Level::ERROR => LogLevel::Error,
            tracing::Level::WARN => LogLevel::Warning,
            tracing::Level::INFO => LogLevel::Info,
            _ => return,
        };
        let mut v = Visitor(String::new());
        event.record(&mut v);
        if let Ok(mut q) = PENDING.lock() {
            q.push((level, v.0, meta.file().unwrap_or("").to_string(), meta.line().unwrap_or(0)));
        }
    }
}

fn drain_logs(rec: &mut Recorder) -> Result<(), AuditError> {
    let pending: Vec<_> = PENDING.lock().map(|mut q| std::mem::take(&mut *q)).unwrap_or_default();
    for (level, message, file, line) in pending {
        let ns = toolcal::audit::writer::now_ns();
        rec.publish(schema::LOG, &schema::log(ns, level, "toolcal", &message, &file, line))?;
    }
    Ok(())
}

fn step(rec: &mut Recorder, state: &str, detail: &str) -> Result<(), AuditError> {
    drain_logs(rec)?;
    rec.step(state, detail)
}

fn host() -> String {
    std::fs::read_to_string("/etc/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown".into())
}

/// Metadata and the first step.
pub(crate) fn start(rec: &mut Recorder, command: &str) -> Result<(), AuditError> {
    let mut m = BTreeMap::new();
    m.insert("version".into(), env!("CARGO_PKG_VERSION").into());
    m.insert("build".into(), format!("{} {}", std::env::consts::ARCH, std::env::consts::OS));
    m.insert("command".into(), command.into());
    m.insert("host".into(), host());
    m.insert(
        "user".into(),
        std::env::var("USER").or_else(|_| std::env::var("LOGNAME")).unwrap_or_else(|_| "unknown".into()),
    );
    rec.metadata("toolcal", m)?;
    step(rec, "session_started", command)
}

fn media_type(name: &str) -> &'static str {
    if name.ends_with(".toml") {
        "application/toml"
    } else if name.ends_with(".csv") {
        "text/csv"
    } else if name.ends_with(".json") {
        "application/json"
    } else if name.ends_with(".mod") || name.ends_with(".sys") {
        "text/x-rapid"
    } else {
        "text/plain"
    }
}

/// Inputs: configuration, every input file, the point sets, the flange pose
/// and the nominal tooldata.
pub(crate) fn record_inputs(
    rec: &mut Recorder,
    set: &LoadedSet,
    configuration: &BTreeMap<String, String>,
    nominal: &ToolData,
    tool_name: &str,
    flange: Option<&Iso3>,
    controller: Option<&super::controller::CellReading>,
) -> Result<(), AuditError> {
    rec.metadata("configuration", configuration.clone())?;
    if let Some(c) = controller {
        rec.metadata("controller", c.identity.clone())?;
        for x in &c.exchanges {
            rec.publish(schema::RWS, &serde_json::to_value(x).unwrap_or_default())?;
        }
        rec.publish(
            schema::TOOLDATA,
            &json!({"stage": "read_before", "name": tool_name, "value": c.tooldata, "source": c.url}),
        )?;
    }
    for (name, bytes) in &set.files {
        rec.attach(name, media_type(name), bytes)?;
    }
    let ns = toolcal::audit::writer::now_ns();
    let clouds: [(&'static str, Option<&Vec<toolcal::math::Point3>>); 5] = [
        ("/vision/flange_circle", Some(&set.flange_circle)),
        ("/vision/flange_x_point", Some(&set.flange_x)),
        ("/vision/barrel_cylinder", Some(&set.barrel)),
        ("/vision/tool_tip", set.tip.as_ref()),
        ("/vision/tool_roll_point", set.roll.as_ref()),
    ];
    for (topic, pts) in clouds {
        if let Some(p) = pts {
            rec.publish(schema::point_cloud_channel(topic), &schema::point_cloud(ns, "vision", p))?;
        }
    }
    if let Some(f) = flange {
        rec.publish(schema::FLANGE_POSE, &schema::pose_in_frame(ns, "base", f))?;
        let p = PoseXyzEulerDeg::from_iso(f);
        let q = AbbQuaternion::from_unit_quat(&f.rotation).0;
        rec.publish(
            schema::FLANGE_POSE_ABB,
            &json!({"x": p.xyz_mm[0], "y": p.xyz_mm[1], "z": p.xyz_mm[2], "ez": p.ezyx_deg[0], "ey": p.ezyx_deg[1], "ex": p.ezyx_deg[2],
                    "q1": q[0], "q2": q[1], "q3": q[2], "q4": q[3],
                    "source": controller.map(|c| c.url.clone()).unwrap_or_else(|| "measurement set / command line".into())}),
        )?;
    }
    rec.publish(
        schema::TOOLDATA,
        &json!({"stage": "nominal", "name": tool_name, "value": nominal.to_string(), "source": "nominal"}),
    )?;
    step(rec, "inputs_recorded", &format!("{} files", set.files.len()))
}

/// A refused calibration: the reason, then the session ends.
pub(crate) fn record_refusal(rec: &mut Recorder, reason: &str) -> Result<(), AuditError> {
    rec.log(LogLevel::Error, reason)?;
    step(rec, "refused", reason)
}

fn fit_message(set: &str, shape: &str, f: &toolcal::calibration::pipeline::FitSummary) -> Value {
    let params = if shape == "circle" {
        json!({"center_mm": f.point, "normal": f.direction})
    } else {
        json!({"axis_point_mm": f.point, "axis_direction": f.direction, "axial_extent_mm": f.axial_extent})
    };
    json!({
        "set": set, "shape": shape, "method": f.method, "n_points": f.n_points, "rms_mm": f.rms_mm,
        "max_residual_mm": f.max_residual_mm, "radius_mm": f.radius_mm, "radius_sd_mm": f.radius_sd_mm,
        "arc_deg": f.arc_deg, "parameters": params, "covariance": f.covariance, "rejected": f.rejected,
        "warnings": serde_json::to_value(&f.warnings).unwrap_or(json!([])),
    })
}

/// Fits, scene, frames, the result and the calibrated tooldata.
pub(crate) fn record_calibration(
    rec: &mut Recorder,
    c: &Calibration,
    report: &Value,
    tool_name: &str,
    flange: Option<&Iso3>,
) -> Result<(), AuditError> {
    let ns = toolcal::audit::writer::now_ns();
    rec.publish(
        schema::fit_channel("/fit/flange_circle"),
        &fit_message("flange_circle", "circle", &c.flange_fit),
    )?;
    rec.publish(
        schema::fit_channel("/fit/barrel_cylinder"),
        &fit_message("barrel_cylinder", "cylinder", &c.barrel_fit),
    )?;
    let v = |a: [f64; 3]| Vector3::new(a[0], a[1], a[2]);
    let scene = schema::calibration_scene(
        ns,
        &v(c.flange_fit.point).into(),
        &v(c.flange_fit.direction),
        c.flange_fit.radius_mm,
        &v(c.barrel_fit.point).into(),
        &v(c.barrel_fit.direction),
        c.barrel_fit.radius_mm,
        c.barrel_fit.axial_extent,
    );
    rec.publish(schema::SCENE, &scene)?;
    step(rec, "fits_done", "")?;
    let nominal = c.nominal.tframe.to_iso().unwrap_or_else(Iso3::identity);
    // The frame tree: base → flange (controller) and base → vision when a
    // flange pose is known; otherwise the vision frame is the root.
    let mut frames: Vec<(&str, &str, Iso3)> = vec![
        ("vision", "flange_measured", c.vision_from_flange),
        ("flange_measured", "tool_measured", c.flange_from_tool_measured),
    ];
    let tool_parent = if let Some(f) = flange {
        frames.push(("base", "flange", *f));
        frames.push((
            "base",
            "vision",
            toolcal::calibration::pipeline::base_from_vision(f, &c.vision_from_flange),
        ));
        "flange"
    } else {
        "flange_measured"
    };
    frames.push((tool_parent, "tool_nominal", nominal));
    frames.push((tool_parent, "tool_calibrated", c.flange_from_tool));
    rec.publish(schema::TF, &schema::frame_transforms(ns, &frames))?;
    let result = json!({
        "tool_error": report["tool_error"], "observable": report["observable"], "stddev": report["stddev"],
        "method": report["method"], "method_report": report["method_report"], "settings": report["settings"],
        "tooldata": report["tooldata"], "nominal_tooldata": report["nominal_tooldata"],
        "within_bounds": report["within_bounds"], "change": report["change"], "warnings": report["warnings"],
    });
    rec.publish(schema::RESULT, &result)?;
    rec.publish(schema::TOOLDATA, &json!({"stage": "calibrated", "name": tool_name, "value": c.tooldata.to_string(), "source": c.method}))?;
    for w in &c.warnings {
        rec.log(LogLevel::Warning, w)?;
    }
    step(rec, "calibrated", if c.within_bounds { "within bounds" } else { "outside bounds" })
}
