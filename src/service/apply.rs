//! Applying a calibration to a tooldata: the one rule that export, push and
//! every session share. Pure.
//!
//! A calibration identifies the tool frame (`tframe`, thesis Eq. 3.12);
//! it knows nothing of the load. So only `tframe` changes: `robhold`,
//! `tload` (which LoadIdentify may have re-identified on the robot) and
//! everything else keep the *target's current* value — the module's or the
//! controller's, not the nominal the calibration started from.
//!
//! A result is applied only to the tool it was calibrated for (the rule is
//! the write gate's, `super::gate::check_identity`). Writing it into
//! another tool needs a [`Retarget`] that names both, so that a typo in
//! `--tool` can never move another tool's TCP.

use crate::rapid::number::controller_resave;
use crate::rapid::ToolData;
use serde::{Deserialize, Serialize};

/// The change of the TCP: position (mm) and orientation (degrees).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Change {
    /// mm.
    pub position_mm: f64,
    /// Degrees.
    pub angle_deg: f64,
}

/// Permission to apply a result calibrated for `from` to the tool `to`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Retarget {
    /// The tool the result was calibrated for.
    pub from: String,
    /// The tool it is applied to.
    pub to: String,
}

impl Retarget {
    /// Parse `FROM:TO`.
    ///
    /// # Errors
    /// Not two non-empty names separated by `:`.
    pub fn parse(s: &str) -> Result<Self, ApplyError> {
        match s.split_once(':') {
            Some((a, b)) if !a.trim().is_empty() && !b.trim().is_empty() && !b.contains(':') => {
                Ok(Self { from: a.trim().into(), to: b.trim().into() })
            }
            _ => Err(ApplyError::BadRetarget(s.into())),
        }
    }
}

/// Why a result cannot be applied.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ApplyError {
    /// A retarget that is not `FROM:TO`.
    #[error(
        "--retarget {0:?}: expected FROM:TO, the tool the result was calibrated for and the tool to write"
    )]
    BadRetarget(String),
}

/// One field that changes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldChange {
    /// `tframe.trans`, `tframe.rot`.
    pub field: String,
    /// RAPID text before.
    pub before: String,
    /// RAPID text after.
    pub after: String,
}

/// The outcome of applying a result to a target's current value.
#[derive(Debug, Clone, PartialEq)]
pub struct Applied {
    /// The target's current value.
    pub before: ToolData,
    /// The new value: `before` with the calibrated `tframe`.
    pub after: ToolData,
    /// What changes (only `tframe` fields can).
    pub diff: Vec<FieldChange>,
    /// TCP position change (mm) and orientation change (degrees) from
    /// `before`: what bounds are measured against.
    pub change_from_current: (f64, f64),
}

/// What a result proposes for a tool: the one input every route to a
/// controller or a module hands the write gate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Proposal<'a> {
    /// The tool the result was made for (`None`: it names none).
    pub calibrated_for: Option<&'a str>,
    /// The tooldata carrying the new `tframe` (its load is never applied:
    /// the target keeps its own).
    pub tooldata: ToolData,
    /// Only `tframe.trans` was determined (a pivot TCP without orientation
    /// poses, the FlexPendant's "TCP (default orient.)"): the target keeps
    /// its own `tframe.rot`.
    pub position_only: bool,
}

impl Proposal<'_> {
    /// The proposal applied to a target's `current` value.
    #[must_use]
    pub fn apply_to(&self, current: &ToolData) -> Applied {
        let mut t = self.tooldata;
        if self.position_only {
            t.tframe.rot = current.tframe.rot;
        }
        apply(&t, current)
    }
}

/// Apply `calibrated`'s `tframe` to `current`, keeping every other field.
#[must_use]
pub fn apply(calibrated: &ToolData, current: &ToolData) -> Applied {
    let after = ToolData { tframe: calibrated.tframe, ..*current };
    let mut diff = Vec::new();
    let (b, a) = (current.tframe, after.tframe);
    if !same_nums(&b.trans.0, &a.trans.0) {
        diff.push(FieldChange {
            field: "tframe.trans".into(),
            before: b.trans.to_string(),
            after: a.trans.to_string(),
        });
    }
    if !same_quat(&b.rot.0, &a.rot.0) {
        diff.push(FieldChange {
            field: "tframe.rot".into(),
            before: b.rot.to_string(),
            after: a.rot.to_string(),
        });
    }
    Applied { before: *current, after, diff, change_from_current: tframe_change(current, &after) }
}

/// TCP distance (mm) and rotation angle (degrees) between two tooldata's frames.
#[must_use]
pub fn tframe_change(a: &ToolData, b: &ToolData) -> (f64, f64) {
    let d = (0..3).map(|k| (a.tframe.trans.0[k] - b.tframe.trans.0[k]).powi(2)).sum::<f64>().sqrt();
    let angle = match (a.tframe.rot.to_unit_quat(), b.tframe.rot.to_unit_quat()) {
        (Some(qa), Some(qb)) => qa.angle_to(&qb).to_degrees(),
        _ => f64::INFINITY,
    };
    (d, angle)
}

/// Whether two numbers are the same `num` on the controller: RAPID `num`
/// is IEEE single precision, saved with 6 significant digits
/// (rapid-tooldata.md §8), so equal after that round trip — or within one
/// unit of the 7th significant digit, for a controller that prints more.
#[must_use]
pub fn same_num(a: f64, b: f64) -> bool {
    if !(a.is_finite() && b.is_finite()) {
        return false;
    }
    controller_resave(a) == controller_resave(b) || (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1e-3)
}

fn same_nums(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| same_num(*x, *y))
}

/// Quaternion components are written with 6 significant digits and the
/// last digit re-picked so that the text stays normalised
/// (`rapid::number::format_orient`): two texts of one rotation differ by up
/// to a unit of 1e-6 in a component — 1e-6 rad, 0.0004 mm at a 370 mm TCP.
fn same_quat(a: &[f64; 4], b: &[f64; 4]) -> bool {
    a.iter().zip(b).all(|(x, y)| x.is_finite() && y.is_finite() && (x - y).abs() <= 1.5e-6)
}

/// Whether two tooldata are the same value at the precision the controller
/// stores: the read-back check of a write.
#[must_use]
pub fn same_at_controller_precision(a: &ToolData, b: &ToolData) -> bool {
    a.robhold == b.robhold
        && same_nums(&a.tframe.trans.0, &b.tframe.trans.0)
        && same_quat(&a.tframe.rot.0, &b.tframe.rot.0)
        && same_num(a.tload.mass, b.tload.mass)
        && same_nums(&a.tload.cog.0, &b.tload.cog.0)
        && same_quat(&a.tload.aom.0, &b.tload.aom.0)
        && same_nums(&a.tload.inertia, &b.tload.inertia)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rapid::Record as _;

    fn t(s: &str) -> ToolData {
        ToolData::parse(s).unwrap()
    }

    #[test]
    fn only_tframe_changes_and_the_targets_load_is_kept() {
        let calibrated =
            t("[TRUE,[[-0.7,-0.5,370.8],[0.99995,-0.01,0,0.002]],[5,[0,0,120],[1,0,0,0],0,0,0]]");
        let current = t("[TRUE,[[0,0,370.5],[1,0,0,0]],[7.3,[1,2,130],[1,0,0,0],0.1,0.2,0.3]]");
        let a = apply(&calibrated, &current);
        assert_eq!(a.after.tload, current.tload, "LoadIdentify's 7.3 kg survives");
        assert_eq!(a.after.tframe, calibrated.tframe);
        assert_eq!(a.diff.len(), 2);
        assert!((a.change_from_current.0 - (0.49f64 + 0.25 + 0.09).sqrt()).abs() < 1e-9);
        assert!(apply(&current, &current).diff.is_empty());
    }

    #[test]
    fn a_retarget_names_both_tools() {
        // Which result goes into which tool is the write gate's
        // (`gate::check_identity`, tested there).
        assert_eq!(Retarget::parse("tRivetGun:tWeldGun1").unwrap().to, "tWeldGun1");
        assert!(Retarget::parse("tRivetGun").is_err() && Retarget::parse(":x").is_err());
    }

    #[test]
    fn read_back_compares_at_single_precision() {
        let a = t("[TRUE,[[-0.7000001,-0.5,370.8],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]");
        let b = t("[TRUE,[[-0.7,-0.5,370.8],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]");
        assert!(same_at_controller_precision(&a, &b));
        let c = t("[TRUE,[[-0.2,-0.5,370.8],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]");
        assert!(!same_at_controller_precision(&a, &c));
        let d = t("[TRUE,[[-0.7,-0.5,370.8],[1,0,0,0]],[5.1,[0,0,120],[1,0,0,0],0,0,0]]");
        assert!(!same_at_controller_precision(&b, &d), "the load counts too");
        assert!(!same_num(f64::NAN, f64::NAN));
    }
}
