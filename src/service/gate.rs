//! The one gate to the robot (pure): whether a tooldata may be written into
//! a controller. Every route that writes — `push`, `calibrate --write-back`,
//! `serve` (automatic and approved), `demo`, `soak` — reaches the controller
//! only through [`super::writeback::write_back`], which asks this module
//! twice:
//!
//! 1. [`check_request`] before any request leaves: the task, module and tool
//!    names are RAPID identifiers (they go into RWS paths and file names),
//!    the result goes to its own tool ([`Identity`]), and the proposed
//!    `tframe` is finite and its quaternion unit at RAPID's precision.
//! 2. [`decide`] once the tool's current value has been read: the new value
//!    (the current one with the calibrated `tframe`, [`super::apply`]) lies
//!    inside the cell's [`Envelope`], which no flag widens; its change from
//!    the *current* value is within the [`GatePolicy`]'s bounds, or the
//!    policy allows more explicitly, or an operator approved exactly this
//!    change ([`change_digest`]).
//!
//! A result file is data, never policy: its own `bounds` and
//! `within_bounds` are not read here. The bounds and the envelope come from
//! the cell configuration (`cell.toml`) and the command line only.
//!
//! Why a quaternion off the unit sphere is refused rather than normalised:
//! the controller normalises too, but a hand-edited `q1 = 0.95` that is
//! normalised in silence turns into a rotation nobody calibrated (1.18°
//! instead of 1.12° in the case that found it). The tolerance is the one
//! `toolcal rapid check` uses ([`crate::rapid::module::QUATERNION_TOLERANCE`]).

use super::apply::{Change, Retarget};
use crate::calibration::pipeline::Bounds;
use crate::rapid::module::{check_identifier, QUATERNION_TOLERANCE};
use crate::rapid::{Orient, ToolData};
use serde::{Deserialize, Serialize};
use sha2::{Digest as _, Sha256};

/// Hard plausibility limits of a cell: a value outside them is refused
/// whatever the command line says. The defaults suit any ABB arm: the
/// largest reach is below 4 m, so a TCP 2 m from the flange is a typing
/// error, not a tool.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Envelope {
    /// Largest |tframe.trans|, mm. Default 2000.
    pub max_tcp_mm: f64,
    /// Largest tool mass, kg (the smallest is above 0). Default 1000.
    pub max_mass_kg: f64,
    /// Largest |tload.cog|, mm. Default 2000.
    pub max_cog_mm: f64,
}

impl Default for Envelope {
    fn default() -> Self {
        Self { max_tcp_mm: 2000.0, max_mass_kg: 1000.0, max_cog_mm: 2000.0 }
    }
}

/// What a write may do, from the cell configuration and the command line.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GatePolicy {
    /// The largest change from the controller's current value.
    pub bounds: Bounds,
    /// Write a change beyond `bounds` (explicit, and recorded). The
    /// envelope still holds.
    pub allow_out_of_bounds: bool,
    /// An operator's approval: the [`change_digest`] of the exact change
    /// shown (current and proposed value). A change beyond the bounds is
    /// written only if the change at write time has this digest.
    pub approved: Option<String>,
    /// The cell's hard limits.
    pub envelope: Envelope,
}

/// Why the gate refuses a write. Each names the field, value or tool, and
/// maps to one [`Cause`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    /// A task, module or tool name that is not a RAPID identifier.
    #[error("{what} {name:?}: {why}")]
    Name {
        /// `tool`, `task`, `module`.
        what: &'static str,
        /// As given.
        name: String,
        /// Why (the identifier rule).
        why: String,
    },
    /// The result is another tool's.
    #[error(
        "the result was calibrated for {calibrated_for:?}, not {target:?}; to apply it to {target:?} anyway pass \
         --retarget {calibrated_for}:{target}"
    )]
    OtherTool {
        /// The result's tool.
        calibrated_for: String,
        /// The tool asked for.
        target: String,
    },
    /// A retarget that does not name the result's tool and the target.
    #[error("--retarget {from}:{to}: the result is {calibrated_for:?} and the target {target:?}")]
    RetargetMismatch {
        /// As given.
        from: String,
        /// As given.
        to: String,
        /// The result's tool (`?` when it names none).
        calibrated_for: String,
        /// The tool asked for.
        target: String,
    },
    /// A number that is NaN or infinite.
    #[error("{field} = {value}: not a finite number")]
    NotFinite {
        /// `tframe.trans`, …
        field: &'static str,
        /// As given.
        value: f64,
    },
    /// A quaternion that is not unit at RAPID's precision.
    #[error(
        "{field} = {q:?} is not a unit quaternion: |‖q‖−1| = {error:.2e}, above RAPID's {tolerance:.0e}; \
         toolcal does not normalise it for you (the rotation would not be the one calibrated)"
    )]
    NotUnit {
        /// `tframe.rot`, `tload.aom`.
        field: &'static str,
        /// As given.
        q: [f64; 4],
        /// |‖q‖−1|.
        error: f64,
        /// The tolerance.
        tolerance: f64,
    },
    /// Outside the cell's hard limits.
    #[error("{field} = {value:.3} {unit} is outside the cell's envelope ({limit}); no option writes it")]
    Envelope {
        /// `|tframe.trans|`, `tload.mass`, `|tload.cog|`.
        field: &'static str,
        /// The value.
        value: f64,
        /// mm or kg.
        unit: &'static str,
        /// The limit, in words (`≤ 2000 mm`, `in (0, 1000] kg`).
        limit: String,
    },
    /// The change from the current value is beyond the bounds.
    #[error(
        "the change from the controller's current value is {:.3} mm, {:.3}° (bounds {} mm, {}°); pass \
         --allow-out-of-bounds (or approve it in serve) to write it anyway",
        change.position_mm, change.angle_deg, bounds.position_mm, bounds.angle_deg
    )]
    OutOfBounds {
        /// The change.
        change: Change,
        /// The bounds.
        bounds: Bounds,
    },
    /// An approval for another change: the controller's value (or the
    /// proposal) is not the one the operator was shown.
    #[error(
        "the approval was for another change (approved {approved}, now {now}): the controller's value changed \
         since it was shown; nothing is written, approve the new change"
    )]
    ApprovalVoid {
        /// The digest approved.
        approved: String,
        /// The digest of the change at write time.
        now: String,
    },
}

impl Refusal {
    /// The cause, for outcomes, logs and exit codes.
    #[must_use]
    pub fn cause(&self) -> Cause {
        match self {
            Refusal::Name { .. } => Cause::ToolName,
            Refusal::OtherTool { .. } | Refusal::RetargetMismatch { .. } => Cause::OtherTool,
            Refusal::NotFinite { .. } | Refusal::NotUnit { .. } => Cause::InvalidValue,
            Refusal::Envelope { .. } => Cause::Envelope,
            Refusal::OutOfBounds { .. } => Cause::OutOfBounds,
            Refusal::ApprovalVoid { .. } => Cause::ApprovalVoid,
        }
    }
}

/// Why a write-back was refused before anything was written: one name per
/// cause, shared by the outcome, the session log, the journal, the page and
/// the exit code (serialised in snake case, as in `result.json`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum Cause {
    /// The change from the current value is beyond the bounds (exit 3).
    OutOfBounds,
    /// Outside the cell's hard envelope.
    Envelope,
    /// A non-finite number or a quaternion that is not unit.
    InvalidValue,
    /// A task, module or tool name that is not a RAPID identifier.
    ToolName,
    /// The result is another tool's.
    OtherTool,
    /// The approval does not match the change at write time.
    ApprovalVoid,
    /// The server does not answer as Robot Web Services.
    NotRws,
    /// No such data on the controller.
    UnknownTool,
    /// Not PERS.
    NotPers,
    /// Not a tooldata.
    NotTooldata,
    /// Read-only.
    ReadOnly,
    /// Declared in another module than required.
    WrongModule,
    /// Operating mode, execution or motors not as the policy requires, or
    /// mastership held elsewhere.
    ControllerState,
    /// RobotWare 8: write access not granted at the FlexPendant.
    WriteAccess,
    /// RMMP denied at the FlexPendant.
    RmmpDenied,
    /// RMMP not answered.
    RmmpUnanswered,
    /// The backup or the write could not be recorded.
    Audit,
    /// The controller could not be read.
    Controller,
    /// A bug in toolcal.
    Internal,
}

impl Cause {
    /// The snake-case name (as serialised).
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Cause::OutOfBounds => "out_of_bounds",
            Cause::Envelope => "envelope",
            Cause::InvalidValue => "invalid_value",
            Cause::ToolName => "tool_name",
            Cause::OtherTool => "other_tool",
            Cause::ApprovalVoid => "approval_void",
            Cause::NotRws => "not_rws",
            Cause::UnknownTool => "unknown_tool",
            Cause::NotPers => "not_pers",
            Cause::NotTooldata => "not_tooldata",
            Cause::ReadOnly => "read_only",
            Cause::WrongModule => "wrong_module",
            Cause::ControllerState => "controller_state",
            Cause::WriteAccess => "write_access",
            Cause::RmmpDenied => "rmmp_denied",
            Cause::RmmpUnanswered => "rmmp_unanswered",
            Cause::Audit => "audit",
            Cause::Controller => "controller",
            Cause::Internal => "internal",
        }
    }

    /// The command's exit code for a refusal with this cause
    /// (`docs/cli.md`): 3 a change beyond the bounds; 4 a controller that
    /// could not be read or is no RWS server — the same code `calibrate
    /// --controller` gives when it cannot read its inputs there; 5 every
    /// other refusal (nothing was written).
    #[must_use]
    pub fn exit_code(self) -> u8 {
        match self {
            Cause::OutOfBounds => 3,
            Cause::Controller | Cause::NotRws => 4,
            _ => 5,
        }
    }

    /// Every cause, in the order of `docs/OPERATIONS.md`'s table.
    pub const ALL: [Cause; 19] = [
        Cause::OutOfBounds,
        Cause::Envelope,
        Cause::InvalidValue,
        Cause::ToolName,
        Cause::OtherTool,
        Cause::ApprovalVoid,
        Cause::NotRws,
        Cause::UnknownTool,
        Cause::NotPers,
        Cause::NotTooldata,
        Cause::ReadOnly,
        Cause::WrongModule,
        Cause::ControllerState,
        Cause::WriteAccess,
        Cause::RmmpDenied,
        Cause::RmmpUnanswered,
        Cause::Audit,
        Cause::Controller,
        Cause::Internal,
    ];
}

impl std::fmt::Display for Cause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Whose result is written into the target.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "identity", content = "tool", rename_all = "snake_case")]
pub enum Identity {
    /// The result was calibrated for the target.
    Own,
    /// The result names no tool; it takes the target's name (the log says so).
    Adopted,
    /// The result is another tool's, written by `--retarget FROM:TO`; the
    /// result's tool.
    Retargeted(String),
}

/// Check a task, module or tool name before it goes into an RWS path or a
/// file name.
///
/// # Errors
/// [`Refusal::Name`].
pub fn check_name(what: &'static str, name: &str) -> Result<(), Refusal> {
    check_identifier(name).map_err(|e| Refusal::Name { what, name: name.into(), why: e.to_string() })
}

/// May a result calibrated for `calibrated_for` go into `target`? (RAPID
/// names are case-insensitive.)
///
/// # Errors
/// [`Refusal::OtherTool`], [`Refusal::RetargetMismatch`].
pub fn check_identity(
    calibrated_for: Option<&str>,
    target: &str,
    retarget: Option<&Retarget>,
) -> Result<Identity, Refusal> {
    let same = |a: &str, b: &str| a.eq_ignore_ascii_case(b);
    match (calibrated_for, retarget) {
        (Some(c), None) if same(c, target) => Ok(Identity::Own),
        (None, None) => Ok(Identity::Adopted),
        (Some(c), None) => Err(Refusal::OtherTool { calibrated_for: c.into(), target: target.into() }),
        (c, Some(r)) => {
            // `?:TO` is accepted for a result that names no tool (older
            // advice said to pass it).
            let from_ok = match c {
                Some(c) => same(&r.from, c),
                None => r.from == "?",
            };
            if from_ok && same(&r.to, target) {
                Ok(match c {
                    Some(c) if !same(c, target) => Identity::Retargeted(c.into()),
                    Some(_) => Identity::Own,
                    None => Identity::Adopted,
                })
            } else {
                Err(Refusal::RetargetMismatch {
                    from: r.from.clone(),
                    to: r.to.clone(),
                    calibrated_for: c.unwrap_or("?").into(),
                    target: target.into(),
                })
            }
        }
    }
}

fn finite(field: &'static str, xs: &[f64]) -> Result<(), Refusal> {
    match xs.iter().find(|x| !x.is_finite()) {
        Some(&value) => Err(Refusal::NotFinite { field, value }),
        None => Ok(()),
    }
}

fn unit(field: &'static str, q: &Orient) -> Result<(), Refusal> {
    let error = q.norm_error();
    if error.is_finite() && error <= QUATERNION_TOLERANCE {
        Ok(())
    } else {
        Err(Refusal::NotUnit { field, q: q.0, error, tolerance: QUATERNION_TOLERANCE })
    }
}

/// The calibrated `tframe` a result proposes: finite, its quaternion unit.
///
/// # Errors
/// [`Refusal::NotFinite`], [`Refusal::NotUnit`].
pub fn check_tframe(proposed: &ToolData) -> Result<(), Refusal> {
    finite("tframe.trans", &proposed.tframe.trans.0)?;
    finite("tframe.rot", &proposed.tframe.rot.0)?;
    unit("tframe.rot", &proposed.tframe.rot)
}

/// Everything that can be checked before a request leaves: names, whose
/// result it is, the proposed `tframe` (finite, unit, its TCP inside the
/// envelope; the load is the controller's and is checked by [`decide`]).
///
/// # Errors
/// The first [`Refusal`].
pub fn check_request(
    (task, module, tool): (&str, Option<&str>, &str),
    calibrated_for: Option<&str>,
    retarget: Option<&Retarget>,
    proposed: &ToolData,
    envelope: &Envelope,
) -> Result<Identity, Refusal> {
    check_name("tool", tool)?;
    check_name("task", task)?;
    if let Some(m) = module {
        check_name("module", m)?;
    }
    let identity = check_identity(calibrated_for, tool, retarget)?;
    check_tframe(proposed)?;
    check_tcp(proposed, envelope)?;
    Ok(identity)
}

fn norm(v: &[f64; 3]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// A vector's length against an envelope limit, mm.
fn within_mm(field: &'static str, v: &[f64; 3], max_mm: f64) -> Result<(), Refusal> {
    let value = norm(v);
    if value > max_mm {
        return Err(Refusal::Envelope { field, value, unit: "mm", limit: format!("≤ {max_mm} mm") });
    }
    Ok(())
}

fn check_tcp(value: &ToolData, envelope: &Envelope) -> Result<(), Refusal> {
    within_mm("|tframe.trans|", &value.tframe.trans.0, envelope.max_tcp_mm)
}

/// A whole tooldata against the envelope (the value to be written, with the
/// controller's load).
///
/// # Errors
/// [`Refusal::NotFinite`], [`Refusal::NotUnit`], [`Refusal::Envelope`].
pub fn check_envelope(value: &ToolData, envelope: &Envelope) -> Result<(), Refusal> {
    check_tframe(value)?;
    let l = &value.tload;
    finite("tload.mass", &[l.mass])?;
    finite("tload.cog", &l.cog.0)?;
    finite("tload.aom", &l.aom.0)?;
    finite("tload.inertia", &l.inertia)?;
    unit("tload.aom", &l.aom)?;
    check_tcp(value, envelope)?;
    if !(l.mass > 0.0 && l.mass <= envelope.max_mass_kg) {
        return Err(Refusal::Envelope {
            field: "tload.mass",
            value: l.mass,
            unit: "kg",
            limit: format!("in (0, {}] kg", envelope.max_mass_kg),
        });
    }
    within_mm("|tload.cog|", &l.cog.0, envelope.max_cog_mm)
}

/// `sha256:` of a change: the controller's current literal and the proposed
/// one, as the operator was shown them. An approval carries it; a write
/// proceeds on the approval only if the change at write time has the same.
#[must_use]
pub fn change_digest(current: &str, proposed: &str) -> String {
    let mut h = Sha256::new();
    h.update(b"toolcal-change/1\0");
    h.update(current.trim().as_bytes());
    h.update(b"\0");
    h.update(proposed.trim().as_bytes());
    let hex: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    format!("sha256:{hex}")
}

/// What the gate let through.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// The change from the current value.
    pub change: Change,
    /// The change is beyond the bounds and was let through by the policy
    /// (`allow_out_of_bounds`) or an approval of exactly this change.
    pub beyond_bounds: bool,
    /// [`change_digest`] of this change.
    pub digest: String,
}

/// May `proposed` replace `current` on the controller? `change` is
/// [`super::apply::apply`]'s change from the current value; the literals
/// are as read and as they will be sent.
///
/// ```
/// use toolcal::rapid::{Record as _, ToolData};
/// use toolcal::service::apply::Change;
/// use toolcal::service::gate::{decide, Cause, GatePolicy};
/// let current = "[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
/// let proposed = "[TRUE,[[0.4,0,371],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";
/// let p = ToolData::parse(proposed).unwrap();
/// let small = Change { position_mm: 0.64, angle_deg: 0.0 };
/// assert!(decide((current, proposed), &p, small, &GatePolicy::default()).is_ok());
/// // 20 mm: beyond the default 5 mm bounds, whatever a result file says.
/// let big = Change { position_mm: 20.0, angle_deg: 0.0 };
/// let refused = decide((current, proposed), &p, big, &GatePolicy::default()).unwrap_err();
/// assert_eq!(refused.cause(), Cause::OutOfBounds);
/// ```
///
/// # Errors
/// The first [`Refusal`]: envelope, then bounds (unless allowed or
/// approved), then a void approval.
pub fn decide(
    (current_text, proposed_text): (&str, &str),
    proposed: &ToolData,
    change: Change,
    policy: &GatePolicy,
) -> Result<Decision, Refusal> {
    check_envelope(proposed, &policy.envelope)?;
    let digest = change_digest(current_text, proposed_text);
    if let Some(approved) = &policy.approved {
        if *approved != digest {
            return Err(Refusal::ApprovalVoid { approved: approved.clone(), now: digest });
        }
    }
    let b = policy.bounds;
    if !(change.position_mm.is_finite() && change.angle_deg.is_finite()) {
        return Err(Refusal::NotFinite { field: "change from the current value", value: change.position_mm });
    }
    let beyond = change.position_mm > b.position_mm || change.angle_deg > b.angle_deg;
    if beyond && !policy.allow_out_of_bounds && policy.approved.is_none() {
        return Err(Refusal::OutOfBounds { change, bounds: b });
    }
    Ok(Decision { change, beyond_bounds: beyond, digest })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rapid::Record as _;

    const TOOL: &str = "[TRUE,[[1.5,-2,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";

    fn tool(s: &str) -> ToolData {
        ToolData::parse(s).unwrap()
    }

    fn small() -> Change {
        Change { position_mm: 0.5, angle_deg: 0.1 }
    }

    #[test]
    fn names_that_would_reach_an_rws_path_are_refused() {
        for bad in ["tRivetGun;value", "t/../x", "", "1tool", "a b", &"t".repeat(33), "tool0", "PERS"] {
            let e = check_name("tool", bad).unwrap_err();
            assert_eq!(e.cause(), Cause::ToolName, "{bad}");
            assert!(e.to_string().contains(&format!("{bad:?}")), "{e}");
        }
        check_name("tool", "tRivetGun").unwrap();
        check_name("tool", &"t".repeat(32)).unwrap();
    }

    #[test]
    fn a_result_goes_only_to_its_own_tool() {
        assert_eq!(check_identity(Some("tRivetGun"), "TRIVETGUN", None), Ok(Identity::Own));
        assert_eq!(check_identity(None, "tRivetGun", None), Ok(Identity::Adopted));
        let e = check_identity(Some("tRivetGun"), "tcNewTool", None).unwrap_err();
        assert!(e.to_string().contains("--retarget tRivetGun:tcNewTool"), "{e}");
        let r = Retarget::parse("tRivetGun:tcNewTool").unwrap();
        assert_eq!(
            check_identity(Some("tRivetGun"), "tcNewTool", Some(&r)),
            Ok(Identity::Retargeted("tRivetGun".into()))
        );
        // A retarget must name both as they are.
        assert_eq!(
            check_identity(Some("tOther"), "tcNewTool", Some(&r)).unwrap_err().cause(),
            Cause::OtherTool
        );
        assert_eq!(check_identity(Some("tRivetGun"), "tX", Some(&r)).unwrap_err().cause(), Cause::OtherTool);
        let q = Retarget::parse("?:tX").unwrap();
        assert_eq!(check_identity(None, "tX", Some(&q)), Ok(Identity::Adopted));
    }

    #[test]
    fn a_quaternion_off_the_unit_sphere_is_refused_not_normalised() {
        let edited = tool("[TRUE,[[0,0,370],[0.95,0,0.0195,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]");
        let e = check_tframe(&edited).unwrap_err();
        assert!(matches!(e, Refusal::NotUnit { field: "tframe.rot", .. }), "{e}");
        // Just inside RAPID's precision passes (what toolcal prints).
        let ok = tool("[TRUE,[[0,0,370],[0.999985,0,0.00548,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]");
        check_tframe(&ok).unwrap();
        let aom = tool("[TRUE,[[0,0,370],[1,0,0,0]],[5,[0,0,120],[0.9,0,0,0],0,0,0]]");
        assert!(matches!(
            check_envelope(&aom, &Envelope::default()),
            Err(Refusal::NotUnit { field: "tload.aom", .. })
        ));
    }

    #[test]
    fn the_envelope_holds_against_every_flag() {
        let policy = GatePolicy { allow_out_of_bounds: true, ..GatePolicy::default() };
        let far = tool("[TRUE,[[0,0,3.7E+08],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]");
        let e = decide((TOOL, "x"), &far, small(), &policy).unwrap_err();
        assert!(matches!(e, Refusal::Envelope { field: "|tframe.trans|", .. }), "{e}");
        assert!(e.to_string().contains("≤ 2000 mm"), "{e}");
        for (lit, field) in [
            ("[TRUE,[[0,0,370],[1,0,0,0]],[0,[0,0,120],[1,0,0,0],0,0,0]]", "tload.mass"),
            ("[TRUE,[[0,0,370],[1,0,0,0]],[1001,[0,0,120],[1,0,0,0],0,0,0]]", "tload.mass"),
            ("[TRUE,[[0,0,370],[1,0,0,0]],[5,[0,0,2500],[1,0,0,0],0,0,0]]", "|tload.cog|"),
        ] {
            match decide((TOOL, lit), &tool(lit), small(), &policy) {
                Err(Refusal::Envelope { field: f, .. }) => assert_eq!(f, field, "{lit}"),
                other => panic!("{lit}: {other:?}"),
            }
        }
        // A cell may set its own envelope.
        let wide = GatePolicy { envelope: Envelope { max_tcp_mm: 4e8, ..Envelope::default() }, ..policy };
        decide((TOOL, "x"), &far, small(), &wide).unwrap();
    }

    #[test]
    fn bounds_come_from_the_policy_and_an_approval_binds_to_its_change() {
        let t = tool(TOOL);
        let big = Change { position_mm: 20.0, angle_deg: 0.1 };
        let strict = GatePolicy::default();
        assert_eq!(decide((TOOL, TOOL), &t, big, &strict).unwrap_err().cause(), Cause::OutOfBounds);
        let allowed = GatePolicy { allow_out_of_bounds: true, ..GatePolicy::default() };
        assert!(decide((TOOL, TOOL), &t, big, &allowed).unwrap().beyond_bounds);
        let d = change_digest("[cur]", TOOL);
        let approved = GatePolicy { approved: Some(d.clone()), ..GatePolicy::default() };
        assert_eq!(decide(("[cur]", TOOL), &t, big, &approved).unwrap().digest, d);
        // The controller's value changed since the operator saw it.
        let e = decide(("[changed]", TOOL), &t, big, &approved).unwrap_err();
        assert_eq!(e.cause(), Cause::ApprovalVoid);
        assert!(decide((TOOL, TOOL), &t, small(), &strict).is_ok());
    }

    #[test]
    fn every_cause_has_its_serialised_name() {
        for c in Cause::ALL {
            assert_eq!(serde_json::to_string(&c).unwrap(), format!("\"{}\"", c.as_str()));
        }
    }
}
