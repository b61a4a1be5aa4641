//! RAPID text: data literals, typed records and precision-aware output.
//!
//! Pure: works on `&str` and values; the caller reads and writes files.
//! Facts: `../shared/reference/rapid-tooldata.md`.

pub mod literal;
pub mod number;
pub mod records;

pub use literal::{parse_value, SyntaxError, Value, ValueKind};
pub use records::{
    ConfData, ExtJoint, JointTarget, LoadData, Orient, Pos, Pose, Record, RecordError, RobTarget, ToolData,
};
