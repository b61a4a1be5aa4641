//! The results `push` and `export` accept, through the same write gate: a
//! calibration ([`Report`], `calibrate --json`) or a pivot TCP
//! ([`PivotReport`], `pivot POSES --tool NAME --json`: the FlexPendant's
//! multi-pose TCP method, [`crate::calibration::pivot`]). Pure: parsing,
//! the [`Proposal`] each makes, and the provenance of an exported module.
//!
//! A result is data, never policy: neither kind carries bounds that any
//! route obeys. What a result says is checked by the gate
//! ([`super::gate`]) like any other input.

use super::apply::{apply, Proposal};
use super::report::{ControllerReport, Report};
use super::writeback::WriteBackReport;
use super::SessionError;
use crate::rapid::export::{DofLine, Provenance};
use crate::rapid::{Record as _, ToolData};
use serde::{Deserialize, Serialize};

/// [`PivotReport::format`].
pub const PIVOT_FORMAT: &str = "toolcal.pivot/1";

/// A pivot TCP (`toolcal pivot POSES --tool NAME --json`): `tframe.trans`
/// from four or more flange poses about one fixed point, and `tframe.rot`
/// when `z`/`x` poses were taught.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PivotReport {
    /// [`PIVOT_FORMAT`].
    pub format: String,
    /// The toolcal that wrote it.
    pub toolcal_version: String,
    /// The tooldata the TCP was taught for; a result is applied only to it.
    pub tool_name: Option<String>,
    /// The pose file.
    pub file: String,
    /// `sha256:` of the pose file.
    pub poses_digest: String,
    /// TCP in the flange frame, mm (`tframe.trans`).
    pub tcp_in_flange: [f64; 3],
    /// 1σ of the TCP components, mm.
    pub tcp_stddev_mm: [f64; 3],
    /// The fixed point in the base frame, mm.
    pub point_in_base: [f64; 3],
    /// Largest tip distance from the fixed point, mm (as the FlexPendant reports).
    pub max_error_mm: f64,
    /// Smallest, mm.
    pub min_error_mm: f64,
    /// Mean, mm.
    pub mean_error_mm: f64,
    /// Each TCP pose's tip distance from the fixed point, mm.
    pub errors_mm: Vec<f64>,
    /// Largest angle between two TCP poses, degrees.
    pub orientation_spread_deg: f64,
    /// `tframe.rot` `[q1..q4]`, when orientation poses determined it; else
    /// the target keeps its own orientation.
    pub tool_rotation: Option<[f64; 4]>,
    /// The tool's nominal tooldata (`--nominal`), if given: the load and
    /// `robhold` of an exported module, and what the change is measured
    /// from offline.
    pub nominal_tooldata: Option<String>,
    /// The nominal with the taught `tframe`, if a nominal was given.
    pub tooldata: Option<String>,
    /// Warnings.
    pub warnings: Vec<String>,
    /// The controller a push wrote to.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub controller: Option<ControllerReport>,
    /// The write-back of a push.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub write_back: Option<WriteBackReport>,
    /// Wall time of each step, ms.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub timings_ms: Vec<(String, f64)>,
    /// The session log of a push.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub audit_file: Option<String>,
    /// The HTML report of a push.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub report_file: Option<String>,
    /// The log or report that could not be finished after a write.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_error: Option<String>,
}

impl PivotReport {
    /// The `tframe` the pivot taught, on `base` (the nominal, or a neutral
    /// tooldata carrying only the frame).
    fn on(&self, base: ToolData) -> ToolData {
        let mut t = base;
        t.tframe.trans = crate::rapid::Pos(self.tcp_in_flange);
        if let Some(q) = self.tool_rotation {
            t.tframe.rot = crate::rapid::Orient(q);
        }
        t
    }

    /// The nominal, if one was given.
    ///
    /// # Errors
    /// The literal does not parse (a hand-edited result).
    pub fn nominal(&self) -> Result<Option<ToolData>, crate::rapid::RecordError> {
        self.nominal_tooldata.as_deref().map(ToolData::parse).transpose()
    }
}

/// A result file of either kind.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ToolResult {
    /// `calibrate --json`.
    Calibration(Box<Report>),
    /// `pivot --tool NAME --json`.
    Pivot(Box<PivotReport>),
}

impl ToolResult {
    /// Read a result file; `src` names it in errors.
    ///
    /// # Errors
    /// Not JSON, truncated, of an unknown format or version, or a tooldata
    /// or nominal that does not parse.
    pub fn parse(text: &str, src: &str) -> Result<Self, SessionError> {
        let v: serde_json::Value = serde_json::from_str(text).map_err(|e| {
            SessionError::Input(format!("{src}: not a toolcal result (not complete JSON: {e})"))
        })?;
        match v.get("format").and_then(|f| f.as_str()) {
            Some(PIVOT_FORMAT) => {
                let p: PivotReport = serde_json::from_value(v).map_err(|e| {
                    SessionError::Input(format!("{src}: not a complete toolcal pivot result: {e}"))
                })?;
                p.nominal().map_err(|e| SessionError::Input(format!("{src}: nominal_tooldata: {e}")))?;
                let finite =
                    p.tcp_in_flange.iter().chain(p.tool_rotation.iter().flatten()).all(|x| x.is_finite());
                if !finite {
                    return Err(SessionError::Input(format!(
                        "{src}: a TCP or rotation that is not a number"
                    )));
                }
                Ok(Self::Pivot(Box::new(p)))
            }
            _ => Report::parse(text, src).map(|r| Self::Calibration(Box::new(r))),
        }
    }

    /// The tool the result was made for.
    #[must_use]
    pub fn tool_name(&self) -> Option<&str> {
        match self {
            Self::Calibration(r) => r.tool_name.as_deref(),
            Self::Pivot(p) => p.tool_name.as_deref(),
        }
    }

    /// What it proposes for a controller's tool (whose load and, for a pivot
    /// without orientation poses, orientation stay the controller's).
    ///
    /// # Errors
    /// The result's tooldata does not parse.
    pub fn proposal(&self) -> Result<Proposal<'_>, crate::rapid::RecordError> {
        Ok(match self {
            Self::Calibration(r) => Proposal {
                calibrated_for: r.tool_name.as_deref(),
                tooldata: r.calibrated()?,
                position_only: false,
            },
            Self::Pivot(p) => Proposal {
                calibrated_for: p.tool_name.as_deref(),
                tooldata: p.on(p.nominal()?.unwrap_or_else(neutral)),
                position_only: p.tool_rotation.is_none(),
            },
        })
    }

    /// The whole tooldata of a new module, and what it changes from: a
    /// calibration's calibrated and nominal values; a pivot's only when it
    /// was given `--nominal` (a TCP alone has no load to declare).
    ///
    /// # Errors
    /// A pivot without a nominal, or a literal that does not parse.
    pub fn module_tooldata(&self, src: &str) -> Result<(ToolData, ToolData), SessionError> {
        let bad = |e: crate::rapid::RecordError| SessionError::Input(format!("{src}: {e}"));
        match self {
            Self::Calibration(r) => Ok((r.calibrated().map_err(bad)?, r.nominal().map_err(bad)?)),
            Self::Pivot(p) => match p.nominal().map_err(bad)? {
                Some(n) => Ok((self.proposal().map_err(bad)?.apply_to(&n).after, n)),
                None => Err(SessionError::Input(format!(
                    "{src}: a pivot result taught without --nominal has a TCP but no load to declare; export it \
                     --in-place into the module that declares the tool (its load stays), or run `toolcal pivot \
                     … --nominal LITERAL` again"
                ))),
            },
        }
    }

    /// The provenance header of an exported module; `change` and
    /// `within_bounds` are the exporting policy's, not the result's.
    ///
    /// # Errors
    /// A literal does not parse.
    pub fn provenance(
        &self,
        tool_name: &str,
        written_utc: String,
        change: (f64, f64),
        within_bounds: bool,
    ) -> Result<Provenance, SessionError> {
        match self {
            Self::Calibration(r) => {
                let mut p = r
                    .provenance(tool_name, written_utc)
                    .map_err(|e| SessionError::Input(format!("nominal_tooldata: {e}")))?;
                p.change = change;
                p.within_bounds = within_bounds;
                Ok(p)
            }
            Self::Pivot(p) => {
                let (_, nominal) = self.module_tooldata(&p.file)?;
                let d = [
                    p.tcp_in_flange[0] - nominal.tframe.trans.0[0],
                    p.tcp_in_flange[1] - nominal.tframe.trans.0[1],
                    p.tcp_in_flange[2] - nominal.tframe.trans.0[2],
                ];
                let names = ["dx", "dy", "dz", "rx", "ry", "rz"];
                let mut dofs = [DofLine { name: "dx", value: 0.0, sd: None }; 6];
                for k in 0..3 {
                    dofs[k] = DofLine { name: names[k], value: d[k], sd: Some(p.tcp_stddev_mm[k]) };
                }
                for (k, dof) in dofs.iter_mut().enumerate().skip(3) {
                    *dof = DofLine { name: names[k], value: 0.0, sd: None };
                }
                Ok(Provenance {
                    tool_name: tool_name.into(),
                    written_utc,
                    toolcal_version: p.toolcal_version.clone(),
                    measurement_digest: p.poses_digest.clone(),
                    measurement_dir: p.file.clone(),
                    method: format!(
                        "pivot TCP from {} poses (orientation {})",
                        p.errors_mm.len(),
                        if p.tool_rotation.is_some() { "taught" } else { "kept" }
                    ),
                    fits: vec![("pivot tip".into(), p.mean_error_mm, p.errors_mm.len())],
                    dofs,
                    change,
                    within_bounds,
                    nominal,
                })
            }
        }
    }

    /// The write-back of a push, if any.
    #[must_use]
    pub fn write_back(&self) -> Option<&WriteBackReport> {
        match self {
            Self::Calibration(r) => r.write_back.as_ref(),
            Self::Pivot(p) => p.write_back.as_ref(),
        }
    }

    /// The session log of a push.
    #[must_use]
    pub fn audit_file(&self) -> Option<&str> {
        match self {
            Self::Calibration(r) => r.audit_file.as_deref(),
            Self::Pivot(p) => p.audit_file.as_deref(),
        }
    }

    /// The HTML report of a push.
    #[must_use]
    pub fn report_file(&self) -> Option<&str> {
        match self {
            Self::Calibration(r) => r.report_file.as_deref(),
            Self::Pivot(p) => p.report_file.as_deref(),
        }
    }

    /// The log or report that could not be finished after a write.
    #[must_use]
    pub fn log_error(&self) -> Option<&str> {
        match self {
            Self::Calibration(r) => r.log_error.as_deref(),
            Self::Pivot(p) => p.log_error.as_deref(),
        }
    }

    /// Record a push's facts on the result (the report a push returns).
    pub fn set_push(
        &mut self,
        controller: ControllerReport,
        write_back: WriteBackReport,
        timings_ms: Vec<(String, f64)>,
        audit_file: Option<String>,
        report_file: Option<String>,
    ) {
        macro_rules! set {
            ($r:expr) => {{
                let mut controller = controller;
                // At the URL the result was calibrated on (serve's held
                // result, approved, or a push back to the same cell), the
                // identity read then (name, RobotWare, system id), which the
                // push does not read itself, stays on the page — marked as
                // read at calibration, since the same address may be
                // another controller now (every service port is
                // 192.168.125.1). The mode is not carried: it was then's.
                if let Some(prev) = $r.controller.as_ref().filter(|p| p.url == controller.url) {
                    let mut carried = false;
                    for (k, v) in
                        prev.identity.iter().filter(|(k, _)| !matches!(k.as_str(), "opmode" | "read_at"))
                    {
                        if !controller.identity.contains_key(k) {
                            controller.identity.insert(k.clone(), v.clone());
                            carried = true;
                        }
                    }
                    if carried {
                        controller.identity.insert("read_at".into(), "calibration".into());
                    }
                }
                $r.controller = Some(controller);
                $r.write_back = Some(write_back);
                $r.timings_ms = timings_ms;
                $r.audit_file = audit_file;
                $r.report_file = report_file;
            }};
        }
        match self {
            Self::Calibration(r) => set!(r),
            Self::Pivot(p) => set!(p),
        }
    }

    /// Forget an operator's approval (a calibration's; a pivot has none).
    pub fn clear_approval(&mut self) {
        if let Self::Calibration(r) = self {
            r.approval = None;
        }
    }

    /// Name what could not be finished after a write; `report_file` is
    /// cleared when the report is what failed.
    pub fn set_log_error(&mut self, why: String, report_lost: bool) {
        match self {
            Self::Calibration(r) => {
                r.log_error = Some(why);
                if report_lost {
                    r.report_file = None;
                }
            }
            Self::Pivot(p) => {
                p.log_error = Some(why);
                if report_lost {
                    p.report_file = None;
                }
            }
        }
    }

    /// The calibration, if this is one.
    #[must_use]
    pub fn into_calibration(self) -> Option<Report> {
        match self {
            Self::Calibration(r) => Some(*r),
            Self::Pivot(_) => None,
        }
    }
}

/// A tooldata that carries only a frame: the load of a pivot result with
/// no nominal, never written (the target keeps its own load).
fn neutral() -> ToolData {
    ToolData::parse("[TRUE,[[0,0,0],[1,0,0,0]],[1,[0,0,0],[1,0,0,0],0,0,0]]").expect("a valid literal")
}

/// The change a tooldata `after` makes from `before`, mm and degrees.
#[must_use]
pub fn change_between(before: &ToolData, after: &ToolData) -> (f64, f64) {
    apply(after, before).change_from_current
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pivot(nominal: Option<&str>, rot: Option<[f64; 4]>) -> String {
        serde_json::json!({
            "format": PIVOT_FORMAT, "toolcal_version": "0", "tool_name": "tRivetGun", "file": "poses.txt",
            "poses_digest": "sha256:00", "tcp_in_flange": [0.5, -0.2, 370.9], "tcp_stddev_mm": [0.01, 0.01, 0.02],
            "point_in_base": [1000.0, 0.0, 500.0], "max_error_mm": 0.1, "min_error_mm": 0.01, "mean_error_mm": 0.05,
            "errors_mm": [0.05, 0.05, 0.05, 0.05], "orientation_spread_deg": 60.0, "tool_rotation": rot,
            "nominal_tooldata": nominal, "tooldata": null, "warnings": []
        })
        .to_string()
    }

    #[test]
    fn a_pivot_result_proposes_its_tcp_and_keeps_the_targets_orientation_and_load() {
        let r = ToolResult::parse(&pivot(None, None), "p.json").unwrap();
        assert_eq!(r.tool_name(), Some("tRivetGun"));
        let p = r.proposal().unwrap();
        assert!(p.position_only);
        let current =
            ToolData::parse("[TRUE,[[0,0,370.5],[0.9998477,0,0.0174524,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]")
                .unwrap();
        let a = p.apply_to(&current);
        assert_eq!(a.after.tframe.trans.0, [0.5, -0.2, 370.9]);
        assert_eq!(a.after.tframe.rot, current.tframe.rot, "orientation not taught: kept");
        assert_eq!(a.after.tload, current.tload, "the load is the target's");
        // Taught orientation is applied.
        let q = [0.9998477, 0.0, 0.0, 0.0174524];
        let p = ToolResult::parse(&pivot(None, Some(q)), "p.json").unwrap();
        assert_eq!(p.proposal().unwrap().apply_to(&current).after.tframe.rot.0, q);
    }

    #[test]
    fn a_pivot_result_exports_a_module_only_with_a_nominal() {
        let r = ToolResult::parse(&pivot(None, None), "p.json").unwrap();
        let e = r.module_tooldata("p.json").unwrap_err().to_string();
        assert!(e.contains("--in-place") && e.contains("--nominal"), "{e}");
        let n = "[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
        let r = ToolResult::parse(&pivot(Some(n), None), "p.json").unwrap();
        let (t, nominal) = r.module_tooldata("p.json").unwrap();
        assert_eq!(t.tframe.trans.0, [0.5, -0.2, 370.9]);
        assert_eq!(t.tload.mass, 5.0);
        let prov = r.provenance("tRivetGun", "2026-12-17T00:00:00Z".into(), (0.6, 0.0), true).unwrap();
        assert_eq!(prov.nominal, nominal);
        assert!((prov.dofs[2].value - 0.4).abs() < 1e-9 && prov.dofs[3].sd.is_none());
    }

    #[test]
    fn a_hand_edited_pivot_result_is_refused_by_name() {
        let bad = pivot(None, None).replace("370.9", "1e999");
        assert!(ToolResult::parse(&bad, "p.json").is_err());
        let bad = pivot(Some("[TRUE,[[0,0"), None);
        let e = ToolResult::parse(&bad, "p.json").unwrap_err().to_string();
        assert!(e.contains("p.json") && e.contains("nominal_tooldata"), "{e}");
        let e = ToolResult::parse("{\"format\": \"toolcal.pivot/1\"}", "p.json").unwrap_err().to_string();
        assert!(e.contains("not a complete toolcal pivot result"), "{e}");
    }
}
