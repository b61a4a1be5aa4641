//! The calibration engine: the tool as an extra link of the kinematic
//! chain (thesis ch. 3-4), its six geometric errors identified from
//! digitizer features (ch. 5-6).
//!
//! Pure: no I/O.
//! * [`error_model`] — `Δg` and the convention `R = R_nom·Rz·Ry·Rx`,
//!   `P = P_nom + R_nom·Δp`.
//! * [`identify`] — LM on SE(3) (default), the linear formulation (§4.1),
//!   the GA (§4.2-4.3).
//! * [`pipeline`] — point sets → fits → frames → identification,
//!   observability, uncertainty, validation bounds.
//! * [`pivot`] — multi-pose TCP (the FlexPendant's TCP / TCP & Z / TCP & Z,X).
//! * [`registration`] — vision-to-base registration from flange poses.
//! * [`selfcal`] — the self-calibration rank analysis of §4.4 (Eq. 4.38-4.50).

pub mod error_model;
pub mod identify;
pub mod pipeline;
pub mod pivot;
pub mod quality;
pub mod registration;
pub mod selfcal;

pub use error_model::{Frame, ToolError, DOF_NAMES};
pub use pipeline::{
    calibrate, Bounds, Calibration, CalibrationError, CalibrationSettings, MeasurementSet, Method,
    PointSigmas,
};
