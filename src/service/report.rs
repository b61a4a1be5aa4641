//! The session report: what a calibration found and what was done with it.
//! It is `toolcal calibrate --json`, the `result.json` that `export` and
//! `push` read, the `report.json` attached to every session log, and the
//! input of the HTML report. Pure.
//!
//! Units: mm and degrees in the report (it is read by people and by ABB
//! tools); radians only inside the library.

use super::writeback::WriteBackReport;
use super::SessionError;
use crate::calibration::pipeline::{base_from_vision, Bounds, Calibration, FitSummary, PointGroup};
use crate::calibration::ToolError;
use crate::math::{AbbQuaternion, Iso3, PoseXyzEulerDeg};
use crate::rapid::export::{DofLine, Provenance};
use crate::rapid::{Pose, Record as _, ToolData};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The `format` of a report this version writes and reads.
pub const REPORT_FORMAT: &str = "toolcal.report/1";

/// The six errors `Δg` in mm and degrees (Eq. 4.4).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ErrorMmDeg {
    /// Δx, mm.
    pub dx_mm: f64,
    /// Δy, mm.
    pub dy_mm: f64,
    /// Δz, mm.
    pub dz_mm: f64,
    /// δx, degrees.
    pub rx_deg: f64,
    /// δy, degrees.
    pub ry_deg: f64,
    /// δz, degrees.
    pub rz_deg: f64,
}

impl ErrorMmDeg {
    /// From `Δg` (mm, radians).
    #[must_use]
    pub fn from_error(e: &ToolError) -> Self {
        let [dx_mm, dy_mm, dz_mm] = e.position_mm;
        let [rx_deg, ry_deg, rz_deg] = e.angles_rad.map(f64::to_degrees);
        Self { dx_mm, dy_mm, dz_mm, rx_deg, ry_deg, rz_deg }
    }

    /// `[Δx Δy Δz δx δy δz]` (mm, degrees).
    #[must_use]
    pub fn to_array(&self) -> [f64; 6] {
        [self.dx_mm, self.dy_mm, self.dz_mm, self.rx_deg, self.ry_deg, self.rz_deg]
    }
}

/// Which DOF the measurement determines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Observable {
    /// Δx.
    pub dx: bool,
    /// Δy.
    pub dy: bool,
    /// Δz (needs the tip digitized).
    pub dz: bool,
    /// δx.
    pub rx: bool,
    /// δy.
    pub ry: bool,
    /// δz (needs a roll feature).
    pub rz: bool,
}

impl Observable {
    /// As `[dx dy dz rx ry rz]`.
    #[must_use]
    pub fn to_array(&self) -> [bool; 6] {
        [self.dx, self.dy, self.dz, self.rx, self.ry, self.rz]
    }
}

/// 1σ per DOF (mm, degrees); `None` where not observable.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StdDev {
    /// Δx, mm.
    pub dx_mm: Option<f64>,
    /// Δy, mm.
    pub dy_mm: Option<f64>,
    /// Δz, mm.
    pub dz_mm: Option<f64>,
    /// δx, degrees.
    pub rx_deg: Option<f64>,
    /// δy, degrees.
    pub ry_deg: Option<f64>,
    /// δz, degrees.
    pub rz_deg: Option<f64>,
}

impl StdDev {
    /// As an array (mm, degrees).
    #[must_use]
    pub fn to_array(&self) -> [Option<f64>; 6] {
        [self.dx_mm, self.dy_mm, self.dz_mm, self.rx_deg, self.ry_deg, self.rz_deg]
    }
}

/// A rigid transform for people: translation (mm), rotation matrix rows,
/// ABB quaternion and Euler ZYX (degrees).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IsoReport {
    /// mm.
    pub translation: [f64; 3],
    /// Rows of the rotation matrix.
    pub rotation: [[f64; 3]; 3],
    /// `[q1 q2 q3 q4]`, `q1 ≥ 0`.
    pub quaternion: [f64; 4],
    /// `[EZ EY EX]`, degrees.
    pub euler_zyx_deg: [f64; 3],
}

impl IsoReport {
    /// The transform (from the translation and the quaternion).
    #[must_use]
    pub fn to_iso(&self) -> Iso3 {
        let q = AbbQuaternion(self.quaternion).to_unit_quat().unwrap_or_else(crate::math::UnitQuat::identity);
        Iso3::from_parts(crate::math::Vector3::from(self.translation).into(), q)
    }

    /// From a transform.
    #[must_use]
    pub fn from_iso(iso: &Iso3) -> Self {
        let r = iso.rotation.to_rotation_matrix();
        let t = iso.translation.vector;
        Self {
            translation: [t.x, t.y, t.z],
            rotation: crate::math::matrix3_rows(r.matrix()),
            quaternion: AbbQuaternion::from_unit_quat(&iso.rotation).0,
            euler_zyx_deg: crate::math::euler_zyx_deg_from_rotation(&r),
        }
    }
}

/// The fits and point groups.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Fits {
    /// Flange rim circle (§5.2, §6.1).
    pub flange_circle: FitSummary,
    /// Barrel cylinder (§5.3, §6.2).
    pub barrel_cylinder: FitSummary,
    /// Flange x-mark digitizations.
    pub flange_x_point: PointGroup,
    /// Tip digitizations.
    pub tool_tip: Option<PointGroup>,
    /// Roll-feature digitizations.
    pub tool_roll_point: Option<PointGroup>,
}

/// The change of the TCP (kept with the apply rule, which measures it).
pub use super::apply::Change;

/// `tframe` as numbers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TframeReport {
    /// mm.
    pub trans: [f64; 3],
    /// `[q1 q2 q3 q4]`.
    pub rot: [f64; 4],
}

/// The controller a session talked to, and what it read there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct ControllerReport {
    /// Base URL.
    pub url: String,
    /// `1.0` or `2.0`.
    pub rws: String,
    /// System name, RobotWare version, … as the controller reported them.
    pub identity: BTreeMap<String, String>,
    /// What was read: `flange pose (tool0, wobj0, Base)`, `T_ROB1/…/tRivetGun`.
    pub read: Vec<String>,
}

/// One session's report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Report {
    /// [`REPORT_FORMAT`].
    pub format: String,
    /// The toolcal that wrote it.
    pub toolcal_version: String,
    /// The tooldata the result was calibrated for (its name on the
    /// controller); a result is applied only to this tool.
    pub tool_name: Option<String>,
    /// Where the measurement set came from.
    pub measurement_dir: String,
    /// `sha256:` of the measurement set.
    pub measurement_digest: String,
    /// Identification method (`lm`, `linear`, `ga`).
    pub method: String,
    /// Method details (iterations, RMSE trace, fitness, …).
    pub method_report: serde_json::Value,
    /// The effective settings, as recorded for replay.
    pub settings: BTreeMap<String, String>,
    /// `Δg`.
    pub tool_error: ErrorMmDeg,
    /// Which DOF the data determine.
    pub observable: Observable,
    /// 1σ per DOF.
    pub stddev: StdDev,
    /// Covariance of `Δg` (mm, rad).
    pub covariance: [[f64; 6]; 6],
    /// Conditioning of the observable DOF.
    pub condition: f64,
    /// The calibrated `tframe`.
    pub tframe: TframeReport,
    /// The calibrated tooldata (RAPID literal; `tload` from the nominal).
    pub tooldata: String,
    /// The nominal tooldata (RAPID literal).
    pub nominal_tooldata: String,
    /// Change from nominal.
    pub change: Change,
    /// The validation bounds applied.
    pub bounds: Bounds,
    /// Whether the change is within them.
    pub within_bounds: bool,
    /// Fits and point groups.
    pub fits: Fits,
    /// The flange frame in the vision frame (measured).
    pub vision_from_flange: IsoReport,
    /// The tool frame in the flange frame as measured.
    pub flange_from_tool_measured: IsoReport,
    /// Warnings for the operator.
    pub warnings: Vec<String>,
    /// The flange pose the robot reported (Appendix D), if known.
    pub flange_pose: Option<PoseXyzEulerDeg>,
    /// `base_from_vision` (Eq. 3.15), if the flange pose is known.
    pub base_from_vision: Option<IsoReport>,
    /// The calibrated TCP in the base frame, mm.
    pub tcp_in_base: Option<[f64; 3]>,
    /// The controller the session read from.
    pub controller: Option<ControllerReport>,
    /// The write-back, if one was asked for.
    pub write_back: Option<WriteBackReport>,
    /// Wall time of each step, ms, in order.
    pub timings_ms: Vec<(String, f64)>,
    /// The session log.
    pub audit_file: Option<String>,
    /// The HTML report.
    pub report_file: Option<String>,
    /// The session log or the HTML report could not be finished after the
    /// controller was written: the write-back above is still what the
    /// controller holds, and this says what the record lacks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_error: Option<String>,
    /// When the session calibrated, UTC (`2026-12-18T01:23:45Z`); absent
    /// in reports of earlier versions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub created_utc: Option<String>,
    /// Who ran it (`$TOOLCAL_OPERATOR`, else the account).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub operator: Option<String>,
    /// The operator's approval of a result `toolcal serve` held (its
    /// change was outside the unattended bounds); absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub approval: Option<Approval>,
}

/// Who approved a held result, when, and why.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Approval {
    /// The name the operator gave.
    pub operator: String,
    /// When, UTC (`2026-12-24T10:40:00Z`).
    pub approved_utc: String,
    /// The reason given, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// The held session's number in `serve`'s journal.
    pub session: i64,
}

impl Report {
    /// The report of a finished calibration.
    #[must_use]
    pub fn new(
        c: &Calibration,
        tool_name: Option<String>,
        measurement_dir: &str,
        digest: &str,
        flange: Option<&Iso3>,
        bounds: Bounds,
        settings: BTreeMap<String, String>,
    ) -> Self {
        let o = c.observable;
        let sd = |k: usize| c.stddev[k].map(|s| if k < 3 { s } else { s.to_degrees() });
        let tframe = Pose::from_iso(&c.flange_from_tool);
        let (bv, tcp) = match flange {
            Some(bf) => {
                let tcp = bf * c.flange_from_tool;
                let t = tcp.translation.vector;
                (
                    Some(IsoReport::from_iso(&base_from_vision(bf, &c.vision_from_flange))),
                    Some([t.x, t.y, t.z]),
                )
            }
            None => (None, None),
        };
        Self {
            format: REPORT_FORMAT.into(),
            toolcal_version: env!("CARGO_PKG_VERSION").into(),
            tool_name,
            measurement_dir: measurement_dir.into(),
            measurement_digest: digest.into(),
            method: c.method.clone(),
            method_report: c.method_report.clone(),
            settings,
            tool_error: ErrorMmDeg::from_error(&c.tool_error),
            observable: Observable { dx: o[0], dy: o[1], dz: o[2], rx: o[3], ry: o[4], rz: o[5] },
            stddev: StdDev {
                dx_mm: sd(0),
                dy_mm: sd(1),
                dz_mm: sd(2),
                rx_deg: sd(3),
                ry_deg: sd(4),
                rz_deg: sd(5),
            },
            covariance: c.covariance,
            condition: c.condition,
            tframe: TframeReport { trans: tframe.trans.0, rot: tframe.rot.0 },
            tooldata: c.tooldata.to_string(),
            nominal_tooldata: c.nominal.to_string(),
            change: Change { position_mm: c.change.0, angle_deg: c.change.1 },
            bounds,
            within_bounds: c.within_bounds,
            fits: Fits {
                flange_circle: c.flange_fit.clone(),
                barrel_cylinder: c.barrel_fit.clone(),
                flange_x_point: c.alignment,
                tool_tip: c.tip,
                tool_roll_point: c.roll,
            },
            vision_from_flange: IsoReport::from_iso(&c.vision_from_flange),
            flange_from_tool_measured: IsoReport::from_iso(&c.flange_from_tool_measured),
            warnings: c.warnings.clone(),
            flange_pose: flange.map(PoseXyzEulerDeg::from_iso),
            base_from_vision: bv,
            tcp_in_base: tcp,
            controller: None,
            write_back: None,
            timings_ms: Vec::new(),
            audit_file: None,
            report_file: None,
            log_error: None,
            created_utc: None,
            operator: None,
            approval: None,
        }
    }

    /// Read a report (`result.json`); `src` names it in errors.
    ///
    /// # Errors
    /// Not JSON, truncated, not a toolcal report, or of another format version.
    pub fn parse(text: &str, src: &str) -> Result<Self, SessionError> {
        let v: serde_json::Value = serde_json::from_str(text).map_err(|e| {
            SessionError::Input(format!("{src}: not a toolcal result (not complete JSON: {e})"))
        })?;
        match v.get("format").and_then(|f| f.as_str()) {
            Some(REPORT_FORMAT) => {}
            Some(other) => {
                return Err(SessionError::Input(format!(
                    "{src}: a {other:?} report; this toolcal reads {REPORT_FORMAT:?}"
                )))
            }
            None => {
                return Err(SessionError::Input(format!(
                    "{src}: not a toolcal result (no \"format\": {REPORT_FORMAT:?}); write one with `toolcal calibrate --json`"
                )))
            }
        }
        let r: Self = serde_json::from_value(v)
            .map_err(|e| SessionError::Input(format!("{src}: not a complete toolcal result: {e}")))?;
        r.calibrated().map_err(|e| SessionError::Input(format!("{src}: tooldata {:?}: {e}", r.tooldata)))?;
        Ok(r)
    }

    /// The calibrated tooldata.
    ///
    /// # Errors
    /// The literal does not parse (a hand-edited report).
    pub fn calibrated(&self) -> Result<ToolData, crate::rapid::RecordError> {
        ToolData::parse(&self.tooldata)
    }

    /// The nominal tooldata.
    ///
    /// # Errors
    /// The literal does not parse.
    pub fn nominal(&self) -> Result<ToolData, crate::rapid::RecordError> {
        ToolData::parse(&self.nominal_tooldata)
    }

    /// The provenance header of an exported module (`rapid::export`).
    ///
    /// # Errors
    /// The nominal literal does not parse.
    pub fn provenance(
        &self,
        tool_name: &str,
        written_utc: String,
    ) -> Result<Provenance, crate::rapid::RecordError> {
        let names = ["dx", "dy", "dz", "rx", "ry", "rz"];
        let values = self.tool_error.to_array();
        let sds = self.stddev.to_array();
        let obs = self.observable.to_array();
        let mut dofs = [DofLine { name: "dx", value: 0.0, sd: None }; 6];
        for k in 0..6 {
            dofs[k] = DofLine { name: names[k], value: values[k], sd: if obs[k] { sds[k] } else { None } };
        }
        let method = match self.method.as_str() {
            "ga" => {
                let r = &self.method_report;
                format!(
                    "ga (seed {}, population {}, {} generations, weights {})",
                    r["seed"], r["population"], r["generations"], r["weights"]
                )
            }
            other => other.to_string(),
        };
        Ok(Provenance {
            tool_name: tool_name.to_string(),
            written_utc,
            toolcal_version: env!("CARGO_PKG_VERSION").to_string(),
            measurement_digest: self.measurement_digest.clone(),
            measurement_dir: self.measurement_dir.clone(),
            method,
            fits: vec![
                ("flange_circle".into(), self.fits.flange_circle.rms_mm, self.fits.flange_circle.n_points),
                (
                    "barrel_cylinder".into(),
                    self.fits.barrel_cylinder.rms_mm,
                    self.fits.barrel_cylinder.n_points,
                ),
            ],
            dofs,
            change: (self.change.position_mm, self.change.angle_deg),
            within_bounds: self.within_bounds,
            nominal: self.nominal()?,
        })
    }

    /// Record a step's wall time.
    pub fn time(&mut self, step: &str, ms: f64) {
        self.timings_ms.push((step.to_string(), ms));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng as _;

    fn report() -> Report {
        let scene = crate::cell::Scene::thesis_like();
        let m = scene.measure(&mut rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(3));
        let set = crate::calibration::MeasurementSet {
            flange_circle: &m.flange_circle,
            flange_x_points: &m.flange_x_points,
            barrel_cylinder: &m.barrel_cylinder,
            tool_tip: Some(&m.tool_tip),
            tool_roll: None,
            sigma: Default::default(),
        };
        let nominal =
            ToolData::parse("[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]").unwrap();
        let settings = crate::calibration::CalibrationSettings::default();
        let c = crate::calibration::calibrate(&set, &nominal, &settings).unwrap();
        Report::new(&c, Some("tRivetGun".into()), "mem", "sha256:x", None, settings.bounds, BTreeMap::new())
    }

    #[test]
    fn a_report_reads_back_and_anything_else_is_refused_by_cause() {
        let r = report();
        let text = serde_json::to_string(&r).unwrap();
        let back = Report::parse(&text, "r.json").unwrap();
        assert_eq!(back.tooldata, r.tooldata);
        assert_eq!(back.tool_name.as_deref(), Some("tRivetGun"));
        assert_eq!(back.fits.barrel_cylinder.residual_test, r.fits.barrel_cylinder.residual_test);
        let err = |t: &str| Report::parse(t, "r.json").unwrap_err().to_string();
        assert!(err(&text[..text.len() / 2]).contains("not complete JSON"));
        assert!(err("{\"tooldata\": \"[TRUE]\"}").contains("no \"format\""));
        assert!(err(&text.replace(REPORT_FORMAT, "toolcal.report/9")).contains("\"toolcal.report/9\" report"));
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let mut missing = v.clone();
        missing.as_object_mut().unwrap().remove("tool_error");
        assert!(err(&missing.to_string()).contains("tool_error"));
        let mut bad = v;
        bad["tooldata"] = serde_json::json!("[TRUE,[[0,0],[1,0,0,0]],[5,[0,0,1],[1,0,0,0],0,0,0]]");
        assert!(err(&bad.to_string()).contains("tooldata"));
    }
}
