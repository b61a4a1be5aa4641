//! RAPID text: data literals, typed records, precision-aware output, and
//! modules (parse, check, write, update in place).
//!
//! Pure: works on `&str` and values; the caller reads and writes files.
//! Facts: `rapid-tooldata.md` (docs/SOURCES.md).

pub mod export;
pub mod literal;
pub mod module;
pub mod number;
pub mod records;

pub use literal::{parse_value, SyntaxError, Value, ValueKind};
pub use records::{
    ConfData, ExtJoint, JointTarget, LoadData, Orient, Pos, Pose, Record, RecordError, RobTarget, ToolData,
    WobjData,
};
