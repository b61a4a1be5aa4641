//! What a session records in its MCAP log, and when (`docs/AUDIT.md`).
//! A thin shell over [`Recorder`]: builds the messages, drains the
//! session's own log capture at every step.

use super::logcapture::Capture;
use super::measurement::MeasurementSet;
use super::report::{ControllerReport, Report};
use super::writeback::{KeepError, StageRecord, StageSink};
use crate::audit::schema::{self, LogLevel};
use crate::audit::{AuditError, Recorder};
use crate::calibration::Calibration;
use crate::math::{AbbQuaternion, Iso3, PoseXyzEulerDeg, Vector3};
use crate::rapid::ToolData;
use crate::rws::client::Exchange;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// A session's recorder and its log capture.
#[derive(Debug)]
pub struct SessionLog {
    /// The MCAP recorder.
    pub rec: Recorder,
    capture: Option<Capture>,
    /// Where backup modules go (beside the log).
    pub dir: PathBuf,
}

fn host() -> String {
    std::fs::read_to_string("/etc/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown".into())
}

fn media_type(name: &str) -> &'static str {
    if name.ends_with(".toml") {
        "application/toml"
    } else if name.ends_with(".csv") {
        "text/csv"
    } else if name.ends_with(".json") {
        "application/json"
    } else if name.ends_with(".mod") || name.ends_with(".sys") || name.ends_with(".modx") {
        "text/x-rapid"
    } else {
        "text/plain"
    }
}

fn fit_message(set: &str, shape: &str, f: &crate::calibration::pipeline::FitSummary) -> Value {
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

/// Who ran the session: `$TOOLCAL_OPERATOR` (the name an engineer signs
/// a report with), else the account (`$USER`, `$LOGNAME`).
#[must_use]
pub fn operator() -> Option<String> {
    ["TOOLCAL_OPERATOR", "USER", "LOGNAME"]
        .iter()
        .find_map(|k| std::env::var(k).ok().map(|v| v.trim().to_string()).filter(|v| !v.is_empty()))
}

impl SessionLog {
    /// Create the log in `dir` and write the metadata and the first step.
    ///
    /// # Errors
    /// The directory or file cannot be written.
    pub fn start(
        dir: &std::path::Path,
        label: &str,
        durability: crate::audit::Durability,
        command: &str,
        capture: Option<Capture>,
    ) -> Result<Self, AuditError> {
        let rec = Recorder::create(dir, label, durability)?;
        let mut s = Self { rec, capture, dir: dir.to_path_buf() };
        let mut m = BTreeMap::new();
        m.insert("version".into(), env!("CARGO_PKG_VERSION").into());
        m.insert("build".into(), format!("{} {}", std::env::consts::ARCH, std::env::consts::OS));
        m.insert("command".into(), command.into());
        m.insert("host".into(), host());
        m.insert("user".into(), operator().unwrap_or_else(|| "unknown".into()));
        s.rec.metadata("toolcal", m)?;
        s.step("session_started", command)?;
        Ok(s)
    }

    fn drain_logs(&mut self) -> Result<(), AuditError> {
        let Some(c) = &self.capture else { return Ok(()) };
        for e in c.drain() {
            let ns = crate::audit::writer::now_ns();
            self.rec
                .publish(schema::LOG, &schema::log(ns, e.level, "toolcal", &e.message, &e.file, e.line))?;
        }
        Ok(())
    }

    /// A step: the captured log first, then the state transition (closes
    /// and flushes the chunk, `audit::writer`).
    ///
    /// # Errors
    /// The log cannot be written.
    pub fn step(&mut self, state: &str, detail: &str) -> Result<(), AuditError> {
        self.drain_logs()?;
        self.rec.step(state, detail)
    }

    /// A refusal: the reason, then the step.
    ///
    /// # Errors
    /// The log cannot be written.
    pub fn refused(&mut self, reason: &str) -> Result<(), AuditError> {
        self.rec.log(LogLevel::Error, reason)?;
        self.step("refused", reason)
    }

    /// The controller's identity, every RWS exchange so far, and the value read.
    ///
    /// # Errors
    /// The log cannot be written.
    pub fn controller(
        &mut self,
        c: &ControllerReport,
        exchanges: &[Exchange],
        tool: Option<(&str, &str)>,
    ) -> Result<(), AuditError> {
        let mut id = c.identity.clone();
        id.insert("url".into(), c.url.clone());
        id.insert("rws".into(), c.rws.clone());
        self.rec.metadata("controller", id)?;
        self.exchanges(exchanges)?;
        if let Some((name, value)) = tool {
            self.rec.publish(
                schema::TOOLDATA,
                &json!({"stage": "read_before", "name": name, "value": value, "source": c.url}),
            )?;
        }
        Ok(())
    }

    /// RWS exchanges (method, path, status, controller code, time; never credentials).
    ///
    /// # Errors
    /// The log cannot be written.
    pub fn exchanges(&mut self, exchanges: &[Exchange]) -> Result<(), AuditError> {
        for x in exchanges {
            self.rec.publish(schema::RWS, &serde_json::to_value(x).unwrap_or_default())?;
        }
        Ok(())
    }

    /// Inputs: configuration, every input file, the point sets, the flange
    /// pose and the nominal tooldata.
    ///
    /// # Errors
    /// The log cannot be written.
    pub fn inputs(
        &mut self,
        set: &MeasurementSet,
        configuration: &BTreeMap<String, String>,
        nominal: &ToolData,
        tool_name: &str,
        flange: Option<&Iso3>,
        flange_source: &str,
    ) -> Result<(), AuditError> {
        self.rec.metadata("configuration", configuration.clone())?;
        for (name, bytes) in &set.files {
            self.rec.attach(name, media_type(name), bytes)?;
        }
        let ns = crate::audit::writer::now_ns();
        let clouds: [(&'static str, Option<&Vec<crate::math::Point3>>); 5] = [
            ("/vision/flange_circle", Some(&set.flange_circle)),
            ("/vision/flange_x_point", Some(&set.flange_x)),
            ("/vision/barrel_cylinder", Some(&set.barrel)),
            ("/vision/tool_tip", set.tip.as_ref()),
            ("/vision/tool_roll_point", set.roll.as_ref()),
        ];
        for (topic, pts) in clouds {
            if let Some(p) = pts {
                self.rec
                    .publish(schema::point_cloud_channel(topic), &schema::point_cloud(ns, "vision", p))?;
            }
        }
        if let Some(f) = flange {
            self.rec.publish(schema::FLANGE_POSE, &schema::pose_in_frame(ns, "base", f))?;
            let p = PoseXyzEulerDeg::from_iso(f);
            let q = AbbQuaternion::from_unit_quat(&f.rotation).0;
            self.rec.publish(
                schema::FLANGE_POSE_ABB,
                &json!({"x": p.xyz_mm[0], "y": p.xyz_mm[1], "z": p.xyz_mm[2], "ez": p.ezyx_deg[0], "ey": p.ezyx_deg[1], "ex": p.ezyx_deg[2],
                        "q1": q[0], "q2": q[1], "q3": q[2], "q4": q[3], "source": flange_source}),
            )?;
        }
        self.rec.publish(
            schema::TOOLDATA,
            &json!({"stage": "nominal", "name": tool_name, "value": nominal.to_string(), "source": "nominal"}),
        )?;
        for w in &set.warnings {
            self.rec.log(LogLevel::Warning, w)?;
        }
        self.step("inputs_recorded", &format!("{} files", set.files.len()))
    }

    /// Fits, scene, frames, the result and the calibrated tooldata.
    ///
    /// # Errors
    /// The log cannot be written.
    pub fn calibration(
        &mut self,
        c: &Calibration,
        report: &Report,
        tool_name: &str,
        flange: Option<&Iso3>,
    ) -> Result<(), AuditError> {
        let ns = crate::audit::writer::now_ns();
        self.rec.publish(
            schema::fit_channel("/fit/flange_circle"),
            &fit_message("flange_circle", "circle", &c.flange_fit),
        )?;
        self.rec.publish(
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
        self.rec.publish(schema::SCENE, &scene)?;
        self.step("fits_done", "")?;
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
                crate::calibration::pipeline::base_from_vision(f, &c.vision_from_flange),
            ));
            "flange"
        } else {
            "flange_measured"
        };
        frames.push((tool_parent, "tool_nominal", nominal));
        frames.push((tool_parent, "tool_calibrated", c.flange_from_tool));
        self.rec.publish(schema::TF, &schema::frame_transforms(ns, &frames))?;
        let full = serde_json::to_value(report).unwrap_or_default();
        let mut result = json!({});
        for k in [
            "tool_error",
            "observable",
            "stddev",
            "method",
            "method_report",
            "settings",
            "tooldata",
            "nominal_tooldata",
            "within_bounds",
            "change",
            "warnings",
            "bounds",
            "tool_name",
        ] {
            result[k] = full[k].clone();
        }
        self.rec.publish(schema::RESULT, &result)?;
        self.rec.publish(
            schema::TOOLDATA,
            &json!({"stage": "calibrated", "name": tool_name, "value": c.tooldata.to_string(), "source": c.method}),
        )?;
        for w in &c.warnings {
            self.rec.log(LogLevel::Warning, w)?;
        }
        let detail = if c.within_bounds { "within bounds" } else { "outside bounds" };
        self.step("calibrated", detail)
    }

    /// A module written for a technician (export, or the demo's RAPID module).
    ///
    /// # Errors
    /// The log cannot be written.
    pub fn exported(
        &mut self,
        file: &str,
        module_text: &str,
        tool: &str,
        value: &str,
    ) -> Result<(), AuditError> {
        let name = std::path::Path::new(file)
            .file_name()
            .map(|f| f.to_string_lossy().into_owned())
            .unwrap_or_else(|| "module.mod".into());
        self.rec.attach(&name, "text/x-rapid", module_text.as_bytes())?;
        self.rec.publish(
            schema::TOOLDATA,
            &json!({"stage": "exported", "name": tool, "value": value, "source": file}),
        )?;
        self.step("exported", file)
    }

    /// The report itself, attached so that `audit report` and `audit export`
    /// can rebuild everything from the log alone.
    ///
    /// # Errors
    /// The log cannot be written.
    pub fn attach_report(&mut self, report: &Report) -> Result<(), AuditError> {
        let text = serde_json::to_string_pretty(report).unwrap_or_default();
        self.rec.attach("report.json", "application/json", text.as_bytes())
    }

    /// Attach a push's result with its write-back: `report.json` for a
    /// calibration (as a session's), `pivot.json` for a pivot TCP.
    ///
    /// # Errors
    /// The attachment cannot be written.
    pub fn attach_result(&mut self, result: &super::ToolResult) -> Result<(), AuditError> {
        match result {
            super::ToolResult::Calibration(r) => self.attach_report(r),
            super::ToolResult::Pivot(p) => {
                let text = serde_json::to_string_pretty(p).unwrap_or_default();
                self.rec.attach("pivot.json", "application/json", text.as_bytes())
            }
        }
    }

    /// Finish the file.
    ///
    /// # Errors
    /// The summary or footer cannot be written.
    pub fn finish(mut self) -> Result<PathBuf, AuditError> {
        self.drain_logs()?;
        self.rec.finish()
    }
}

/// The write-back's stages go into the session log as they happen, synced
/// (the session uses [`crate::audit::Durability::Disk`] when it writes to a
/// robot), and the backup module beside it.
#[derive(Debug)]
pub struct LogSink<'a> {
    /// The session log.
    pub log: &'a mut SessionLog,
    /// When the backup was taken (ISO 8601 UTC), for its header.
    pub when: String,
    /// Exchanges are drained from this client into the log at each stage.
    pub client: Option<&'a crate::rws::client::RwsClient>,
    /// Told of each stage once the log has it.
    pub hook: Option<crate::service::writeback::StageHook>,
}

impl StageSink for LogSink<'_> {
    fn stage(&mut self, tool: &str, r: &StageRecord) -> Result<(), KeepError> {
        if let Some(c) = self.client {
            self.log.exchanges(&c.take_exchanges())?;
        }
        if let Some(v) = &r.value {
            self.log.rec.publish(
                schema::TOOLDATA,
                &json!({"stage": r.stage, "name": tool, "value": v, "source": "controller"}),
            )?;
        }
        let state = r.stage.journal_name(r.ok);
        self.log.step(&state, &r.detail)?;
        match &self.hook {
            Some(h) => (h.0)(r),
            None => Ok(()),
        }
    }

    fn backup(&mut self, tool: &str, module: &str, value: &ToolData) -> Result<Option<String>, KeepError> {
        let text = backup_module(tool, module, value, &self.when);
        let stem = self
            .log
            .rec
            .path()
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "session".into());
        let path = self.log.dir.join(format!("{stem}.backup_{tool}.mod"));
        crate::service::files::write_atomic(&path, text.as_bytes(), false)?;
        self.log.rec.attach(&format!("backup_{tool}.mod"), "text/x-rapid", text.as_bytes())?;
        Ok(Some(path.display().to_string()))
    }
}

/// A RAPID module that restores `tool` to `value` when loaded (or whose
/// value a technician copies into the original module).
#[must_use]
pub fn backup_module(tool: &str, module: &str, value: &ToolData, when: &str) -> String {
    // RAPID names have at most 32 characters (rapid-tooldata.md §7).
    let name = if tool.len() <= 28 { format!("{tool}_bak") } else { "tcBackupTool".to_string() };
    format!(
        "MODULE TC_BACKUP(NOSTEPIN)\n  ! toolcal {}: backup of {tool} from module {module}, read from the controller {when}\n  ! before toolcal wrote a new value. To restore: copy this value into {module}\n  ! (or write it with the FlexPendant), then check the TCP.\n  PERS tooldata {name}:={value};\nENDMODULE\n",
        env!("CARGO_PKG_VERSION")
    )
}
