//! Optimisers: a small dense Levenberg-Marquardt ([`lm`]) used by every
//! geometric fit and the default calibration solver, and the thesis'
//! genetic algorithm ([`ga`]), kept as a selectable reproduction.
//!
//! Pure: no I/O.

pub mod ga;
pub mod lanes;
pub mod lm;
