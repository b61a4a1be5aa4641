//! Typed RAPID records — `pos`, `orient`, `pose`, `loaddata`, `tooldata`,
//! `confdata`, `extjoint`, `robtarget`, `jointtarget`, `wobjdata` — with conversion
//! from parsed literals (errors name the field path, line and column) and
//! precision-aware text output ([`super::number`]).
//!
//! Pure. Units are RAPID's: mm, kg, kg·m², quaternions `[q1..q4] = [w,x,y,z]`.

use super::literal::{parse_value, Value, ValueKind};
use super::number::{format_num, format_orient};
use crate::math::{AbbQuaternion, Iso3, Point3, UnitQuat, Vector3};
use serde::Serialize;
use std::fmt;

/// A literal of the wrong shape for a record.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum RecordError {
    /// Not valid literal syntax.
    #[error(transparent)]
    Syntax(#[from] super::literal::SyntaxError),
    /// A field has the wrong kind or arity.
    #[error("line {line}, column {column}: {path}: expected {expected}, found {found}")]
    Shape {
        /// Field path, e.g. `tooldata.tframe.rot`.
        path: String,
        /// What was expected.
        expected: String,
        /// What was found.
        found: String,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
    },
}

fn shape(v: &Value, path: &str, expected: impl Into<String>, found: impl Into<String>) -> RecordError {
    RecordError::Shape {
        path: path.into(),
        expected: expected.into(),
        found: found.into(),
        line: v.line,
        column: v.column,
    }
}

fn agg<'a>(v: &'a Value, path: &str, n: usize) -> Result<&'a [Value], RecordError> {
    match &v.kind {
        ValueKind::Agg(items) if items.len() == n => Ok(items),
        ValueKind::Agg(items) => Err(shape(v, path, format!("{n} components"), format!("{}", items.len()))),
        _ => Err(shape(v, path, format!("an aggregate of {n}"), v.kind_name())),
    }
}

fn num(v: &Value, path: &str) -> Result<f64, RecordError> {
    match v.kind {
        ValueKind::Num(x) => Ok(x),
        _ => Err(shape(v, path, "num", v.kind_name())),
    }
}

fn boolean(v: &Value, path: &str) -> Result<bool, RecordError> {
    match v.kind {
        ValueKind::Bool(b) => Ok(b),
        _ => Err(shape(v, path, "bool", v.kind_name())),
    }
}

fn nums<const N: usize>(v: &Value, path: &str) -> Result<[f64; N], RecordError> {
    let items = agg(v, path, N)?;
    let mut out = [0.0; N];
    for (k, it) in items.iter().enumerate() {
        out[k] = num(it, &format!("{path}[{}]", k + 1))?;
    }
    Ok(out)
}

/// A record that can be read from a literal.
pub trait Record: Sized {
    /// The RAPID type name.
    const TYPE: &'static str;
    /// Convert a parsed literal; `path` prefixes error paths.
    ///
    /// # Errors
    /// [`RecordError::Shape`] naming the field.
    fn from_value(v: &Value, path: &str) -> Result<Self, RecordError>;

    /// Parse a literal of this record.
    ///
    /// # Errors
    /// Syntax or shape errors with positions.
    fn parse(text: &str) -> Result<Self, RecordError> {
        Self::from_value(&parse_value(text)?, Self::TYPE)
    }
}

/// `pos`: `[x, y, z]`, mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Pos(pub [f64; 3]);

/// `orient`: `[q1, q2, q3, q4]`, as written (not normalised).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Orient(pub [f64; 4]);

/// `pose`: `[trans, rot]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Pose {
    /// Translation, mm.
    pub trans: Pos,
    /// Rotation.
    pub rot: Orient,
}

/// `loaddata`: `[mass, cog, aom, ix, iy, iz]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LoadData {
    /// Mass, kg.
    pub mass: f64,
    /// Centre of gravity, mm (wrist frame for a robot-held tool).
    pub cog: Pos,
    /// Axes of moment.
    pub aom: Orient,
    /// Moments of inertia `[ix, iy, iz]`, kg·m².
    pub inertia: [f64; 3],
}

/// `tooldata`: `[robhold, tframe, tload]`.
///
/// Parsed from a RAPID literal and printed back as the controller saves it
/// (6 significant digits of the f32; a quaternion kept normalised):
///
/// ```
/// use toolcal::rapid::{Record as _, ToolData};
/// let t = ToolData::parse("[TRUE,[[1.5,-2,370.5],[1,0,0,0]],[5.2,[0,0,120],[1,0,0,0],0,0,0]]").unwrap();
/// assert_eq!(t.tframe.trans.0, [1.5, -2.0, 370.5]);
/// assert_eq!(t.tload.mass, 5.2);
/// assert_eq!(t.to_string(), "[TRUE,[[1.5,-2,370.5],[1,0,0,0]],[5.2,[0,0,120],[1,0,0,0],0,0,0]]");
/// // A literal that is not a tooldata names what is wrong.
/// assert!(ToolData::parse("[TRUE,[[0,0],[1,0,0,0]]]").is_err());
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ToolData {
    /// TRUE when the robot holds the tool.
    pub robhold: bool,
    /// The tool frame in the wrist (tool0) frame.
    pub tframe: Pose,
    /// The tool's load.
    pub tload: LoadData,
}

/// `confdata`: `[cf1, cf4, cf6, cfx]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ConfData(pub [f64; 4]);

/// `extjoint`: `[eax_a, …, eax_f]`; 9E9 marks an unused axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ExtJoint(pub [f64; 6]);

/// `robtarget`: `[trans, rot, robconf, extax]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RobTarget {
    /// Position, mm.
    pub trans: Pos,
    /// Orientation.
    pub rot: Orient,
    /// Axis configuration.
    pub robconf: ConfData,
    /// External axes.
    pub extax: ExtJoint,
}

/// `jointtarget`: `[robax, extax]`, degrees (or mm for linear axes).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct JointTarget {
    /// Robot axes 1..6.
    pub robax: [f64; 6],
    /// External axes.
    pub extax: ExtJoint,
}

/// `wobjdata`: `[robhold, ufprog, ufmec, uframe, oframe]` (RAPID reference,
/// *wobjdata*). The work object's frame in the world is `uframe · oframe`
/// for a fixed user frame (`ufprog = TRUE`, `ufmec = ""`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WobjData {
    /// TRUE when the robot holds the work object (stationary tool).
    pub robhold: bool,
    /// TRUE for a fixed user frame; FALSE when a mechanical unit moves it.
    pub ufprog: bool,
    /// The mechanical unit that moves the user frame, or `""`.
    pub ufmec: String,
    /// The user frame in the world frame.
    pub uframe: Pose,
    /// The object frame in the user frame.
    pub oframe: Pose,
}

/// The value ABB uses for an unused external axis.
pub const UNUSED_AXIS: f64 = 9e9;

impl ExtJoint {
    /// Whether axis `i` (0-based) is marked unused (9E9).
    #[must_use]
    pub fn is_unused(&self, i: usize) -> bool {
        self.0.get(i).is_some_and(|v| *v >= 8.99e9)
    }
}

impl Record for Pos {
    const TYPE: &'static str = "pos";
    fn from_value(v: &Value, path: &str) -> Result<Self, RecordError> {
        Ok(Pos(nums::<3>(v, path)?))
    }
}

impl Record for Orient {
    const TYPE: &'static str = "orient";
    fn from_value(v: &Value, path: &str) -> Result<Self, RecordError> {
        Ok(Orient(nums::<4>(v, path)?))
    }
}

impl Record for Pose {
    const TYPE: &'static str = "pose";
    fn from_value(v: &Value, path: &str) -> Result<Self, RecordError> {
        let it = agg(v, path, 2)?;
        Ok(Pose {
            trans: Pos::from_value(&it[0], &format!("{path}.trans"))?,
            rot: Orient::from_value(&it[1], &format!("{path}.rot"))?,
        })
    }
}

impl Record for LoadData {
    const TYPE: &'static str = "loaddata";
    fn from_value(v: &Value, path: &str) -> Result<Self, RecordError> {
        let it = agg(v, path, 6)?;
        Ok(LoadData {
            mass: num(&it[0], &format!("{path}.mass"))?,
            cog: Pos::from_value(&it[1], &format!("{path}.cog"))?,
            aom: Orient::from_value(&it[2], &format!("{path}.aom"))?,
            inertia: [
                num(&it[3], &format!("{path}.ix"))?,
                num(&it[4], &format!("{path}.iy"))?,
                num(&it[5], &format!("{path}.iz"))?,
            ],
        })
    }
}

impl Record for ToolData {
    const TYPE: &'static str = "tooldata";
    fn from_value(v: &Value, path: &str) -> Result<Self, RecordError> {
        let it = agg(v, path, 3)?;
        Ok(ToolData {
            robhold: boolean(&it[0], &format!("{path}.robhold"))?,
            tframe: Pose::from_value(&it[1], &format!("{path}.tframe"))?,
            tload: LoadData::from_value(&it[2], &format!("{path}.tload"))?,
        })
    }
}

impl Record for ConfData {
    const TYPE: &'static str = "confdata";
    fn from_value(v: &Value, path: &str) -> Result<Self, RecordError> {
        Ok(ConfData(nums::<4>(v, path)?))
    }
}

impl Record for ExtJoint {
    const TYPE: &'static str = "extjoint";
    fn from_value(v: &Value, path: &str) -> Result<Self, RecordError> {
        Ok(ExtJoint(nums::<6>(v, path)?))
    }
}

impl Record for RobTarget {
    const TYPE: &'static str = "robtarget";
    fn from_value(v: &Value, path: &str) -> Result<Self, RecordError> {
        let it = agg(v, path, 4)?;
        Ok(RobTarget {
            trans: Pos::from_value(&it[0], &format!("{path}.trans"))?,
            rot: Orient::from_value(&it[1], &format!("{path}.rot"))?,
            robconf: ConfData::from_value(&it[2], &format!("{path}.robconf"))?,
            extax: ExtJoint::from_value(&it[3], &format!("{path}.extax"))?,
        })
    }
}

impl Record for JointTarget {
    const TYPE: &'static str = "jointtarget";
    fn from_value(v: &Value, path: &str) -> Result<Self, RecordError> {
        let it = agg(v, path, 2)?;
        Ok(JointTarget {
            robax: nums::<6>(&it[0], &format!("{path}.robax"))?,
            extax: ExtJoint::from_value(&it[1], &format!("{path}.extax"))?,
        })
    }
}

impl Record for WobjData {
    const TYPE: &'static str = "wobjdata";
    fn from_value(v: &Value, path: &str) -> Result<Self, RecordError> {
        let it = agg(v, path, 5)?;
        let ufmec = match &it[2].kind {
            ValueKind::Str(s) => s.clone(),
            _ => return Err(shape(&it[2], &format!("{path}.ufmec"), "string", it[2].kind_name())),
        };
        Ok(WobjData {
            robhold: boolean(&it[0], &format!("{path}.robhold"))?,
            ufprog: boolean(&it[1], &format!("{path}.ufprog"))?,
            ufmec,
            uframe: Pose::from_value(&it[3], &format!("{path}.uframe"))?,
            oframe: Pose::from_value(&it[4], &format!("{path}.oframe"))?,
        })
    }
}

fn write_nums(f: &mut fmt::Formatter<'_>, xs: &[f64]) -> fmt::Result {
    f.write_str("[")?;
    for (k, x) in xs.iter().enumerate() {
        if k > 0 {
            f.write_str(",")?;
        }
        f.write_str(&format_num(*x))?;
    }
    f.write_str("]")
}

impl fmt::Display for Pos {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write_nums(f, &self.0)
    }
}

impl fmt::Display for Orient {
    /// Written normalised with a canonical sign, 6 significant digits, and
    /// `|‖q‖ − 1| < 1e-6` after rounding.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (t, _) = format_orient(self.0);
        write!(f, "[{},{},{},{}]", t[0], t[1], t[2], t[3])
    }
}

impl fmt::Display for Pose {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[{},{}]", self.trans, self.rot)
    }
}

impl fmt::Display for LoadData {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[{},{},{},", format_num(self.mass), self.cog, self.aom)?;
        write!(
            f,
            "{},{},{}]",
            format_num(self.inertia[0]),
            format_num(self.inertia[1]),
            format_num(self.inertia[2])
        )
    }
}

impl fmt::Display for ToolData {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[{},{},{}]", if self.robhold { "TRUE" } else { "FALSE" }, self.tframe, self.tload)
    }
}

impl fmt::Display for ConfData {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write_nums(f, &self.0)
    }
}

impl fmt::Display for ExtJoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write_nums(f, &self.0)
    }
}

impl fmt::Display for RobTarget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[{},{},{},{}]", self.trans, self.rot, self.robconf, self.extax)
    }
}

impl fmt::Display for JointTarget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[")?;
        write_nums(f, &self.robax)?;
        write!(f, ",{}]", self.extax)
    }
}

impl Orient {
    /// `|‖q‖ − 1|` as written.
    #[must_use]
    pub fn norm_error(&self) -> f64 {
        (AbbQuaternion(self.0).norm() - 1.0).abs()
    }

    /// The rotation (normalised), if the quaternion is not zero or non-finite.
    #[must_use]
    pub fn to_unit_quat(&self) -> Option<UnitQuat> {
        AbbQuaternion(self.0).to_unit_quat()
    }

    /// The ABB quaternion of a rotation (canonical sign).
    #[must_use]
    pub fn from_unit_quat(q: &UnitQuat) -> Self {
        Orient(AbbQuaternion::from_unit_quat(q).0)
    }
}

impl Pose {
    /// The rigid transform, if the orientation is usable.
    #[must_use]
    pub fn to_iso(&self) -> Option<Iso3> {
        let q = self.rot.to_unit_quat()?;
        let t = Vector3::from(self.trans.0);
        Some(Iso3::from_parts(t.into(), q))
    }

    /// The pose of a rigid transform.
    #[must_use]
    pub fn from_iso(iso: &Iso3) -> Self {
        let t = iso.translation.vector;
        Pose { trans: Pos([t.x, t.y, t.z]), rot: Orient::from_unit_quat(&iso.rotation) }
    }
}

impl Pos {
    /// As a point.
    #[must_use]
    pub fn to_point(&self) -> Point3 {
        Point3::from(self.0)
    }
}

/// The predefined `tool0` (rapid-tooldata.md §1).
#[must_use]
pub fn tool0() -> ToolData {
    ToolData {
        robhold: true,
        tframe: Pose { trans: Pos([0.0; 3]), rot: Orient([1.0, 0.0, 0.0, 0.0]) },
        tload: LoadData {
            mass: 0.001,
            cog: Pos([0.0, 0.0, 0.001]),
            aom: Orient([1.0, 0.0, 0.0, 0.0]),
            inertia: [0.0; 3],
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn wobjdata_reads_and_names_bad_fields() {
        let w = WobjData::parse(
            "[FALSE,TRUE,\"\",[[1000,-200,500],[1,0,0,0]],[[10,0,0],[0.7071068,0,0,0.7071068]]]",
        )
        .unwrap();
        assert!(!w.robhold && w.ufprog && w.ufmec.is_empty());
        assert_eq!(w.uframe.trans.0, [1000.0, -200.0, 500.0]);
        assert!((w.oframe.rot.0[3] - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-7);
        let e = WobjData::parse("[FALSE,TRUE,0,[[0,0,0],[1,0,0,0]],[[0,0,0],[1,0,0,0]]]").unwrap_err();
        assert!(e.to_string().contains("wobjdata.ufmec: expected string"), "{e}");
    }

    #[test]
    fn tooldata_round_trip_and_errors() {
        let t = ToolData::parse("[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]").unwrap();
        assert_eq!(t.tframe.trans.0, [0.0, 0.0, 370.5]);
        assert_eq!(t.tload.mass, 5.0);
        assert_eq!(t.to_string(), "[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]");
        let e = ToolData::parse("[TRUE,[[0,0,370.5],[1,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]").unwrap_err();
        assert!(
            e.to_string().contains("tooldata.tframe.rot") && e.to_string().contains("4 components"),
            "{e}"
        );
        let e = ToolData::parse("[TRUE,[[0,0,\"a\"],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]").unwrap_err();
        assert!(
            e.to_string().contains("tooldata.tframe.trans[3]") && e.to_string().contains("column 13"),
            "{e}"
        );
        assert!(ToolData::parse("[1,[[0,0,0],[1,0,0,0]],[5,[0,0,0],[1,0,0,0],0,0,0]]").is_err());
    }

    #[test]
    fn robtarget_and_jointtarget() {
        let r = RobTarget::parse(
            "[[1150.8,28.7,1324.9],[0.707107,0,0.707107,0],[0,0,0,0],[9E+09,9E+09,9E+09,9E+09,9E+09,9E+09]]",
        )
        .unwrap();
        assert!(r.extax.is_unused(0));
        assert_eq!(RobTarget::parse(&r.to_string()).unwrap().trans, r.trans);
        let j = JointTarget::parse("[[0,0,0,0,30,0],[9E9,9E9,9E9,9E9,9E9,9E9]]").unwrap();
        assert_eq!(j.to_string(), "[[0,0,0,0,30,0],[9E+09,9E+09,9E+09,9E+09,9E+09,9E+09]]");
    }

    proptest! {
        /// value → text → value for every record type, within the 6-digit
        /// precision RAPID keeps.
        #[test]
        fn records_round_trip(
            x in -3000.0f64..3000.0, y in -3000.0f64..3000.0, z in -3000.0f64..3000.0,
            a in -1.0f64..1.0, b in -1.0f64..1.0, c in -1.0f64..1.0, d in 0.01f64..1.0,
            m in 0.001f64..500.0, flag: bool,
        ) {
            let close = |p: f64, q: f64| (p - q).abs() <= 1e-5 * p.abs().max(1.0);
            let t = ToolData {
                robhold: flag,
                tframe: Pose { trans: Pos([x, y, z]), rot: Orient([d, a, b, c]) },
                tload: LoadData { mass: m, cog: Pos([z, x, y]), aom: Orient([1.0, 0.0, 0.0, 0.0]), inertia: [m, 0.0, 1e-3] },
            };
            let back = ToolData::parse(&t.to_string()).unwrap();
            prop_assert_eq!(back.robhold, flag);
            for k in 0..3 { prop_assert!(close(back.tframe.trans.0[k], t.tframe.trans.0[k])); }
            prop_assert!(back.tframe.rot.norm_error() < 1e-6);
            let qa = back.tframe.rot.to_unit_quat().unwrap();
            let qb = t.tframe.rot.to_unit_quat().unwrap();
            prop_assert!(qa.angle_to(&qb) < 1e-5);
            prop_assert!(close(back.tload.mass, m));
            let r = RobTarget { trans: Pos([x, y, z]), rot: Orient([d, a, b, c]), robconf: ConfData([0.0, -1.0, 2.0, 1.0]), extax: ExtJoint([UNUSED_AXIS; 6]) };
            let rb = RobTarget::parse(&r.to_string()).unwrap();
            prop_assert_eq!(rb.robconf, r.robconf);
            prop_assert!(rb.extax.is_unused(5));
            let j = JointTarget { robax: [x / 20.0, y / 20.0, z / 20.0, 0.0, 90.0, -180.0], extax: ExtJoint([UNUSED_AXIS; 6]) };
            let jb = JointTarget::parse(&j.to_string()).unwrap();
            for k in 0..6 { prop_assert!(close(jb.robax[k], j.robax[k])); }
        }
    }
}
