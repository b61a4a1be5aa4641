//! # toolcal
//!
//! Calibration of robot-mounted tools for ABB robot cells, following
//! Helal (2015), *Robotic tooling calibration with linear and nonlinear
//! formulations*: the tool is an extra link of the kinematic chain, and its
//! six geometric errors are identified from digitizer measurements of the
//! flange (circle fit) and the tool barrel (cylinder fit).
//!
//! # Layout
//! Pure core (no I/O), bottom to top:
//! * [`math`] — numeric types, `a_from_b` frames, ABB quaternion and Euler ZYX.
//! * [`optimize`] — Levenberg-Marquardt and the thesis' genetic algorithm.
//! * [`geometry`] — plane, circle and cylinder fits with covariance.
//! * [`kinematics`] — IRB 4400/60 forward and inverse kinematics, confdata.
//! * [`pointset`] — digitizer export parsing (`&str` in, points out).
//! * [`rapid`] — RAPID literals and records (`tooldata`, `robtarget`, …) with
//!   precision-aware output.
//! * [`rws`] — Robot Web Services: wire formats and Digest (pure), the async
//!   client (shell).
//! * [`virtual_controller`] — an RWS 1.0 IRC5 simulator: pure state machine
//!   and an axum shell.
//! * [`calibration`] — the tool-calibration engine: frames from features,
//!   `Δg` identification (LM, the thesis' linear and GA formulations),
//!   observability, uncertainty; multi-pose TCP, registration, self-calibration rank.
//! * [`cell`] — the virtual cell: synthetic digitizer data from known truth,
//!   depending only on [`math`] so it cannot share a bug with the fits.
//! * [`study`] — the thesis' chapter 5 simulations rerun against the
//!   Cramér-Rao bounds (`toolcal study`; CPU only, seeded, parallel).
//!
//! * [`service`] — the cell service: one session (calibrate, write back with
//!   verification, export, record) that every command uses; the guard of a
//!   cancelled session; the fault soak of whole sessions (`toolcal soak`).
//! * [`audit`] — MCAP session logs: schemas and builders, a validator and a
//!   reader (pure), and the crash-safe recorder (an I/O shell).
//!
//! Shell: the `toolcal` binary (`src/main.rs`, `src/cli/`) — file I/O,
//! printing and exit codes; the only place that uses `anyhow`.
//!
//! See `docs/ARCHITECTURE.md` for the data flow.

pub mod audit;
pub mod calibration;
pub mod cell;
pub mod geometry;
pub mod kinematics;
pub mod math;
pub mod optimize;
pub mod pointset;
pub mod rapid;
pub mod rws;
pub mod serve;
pub mod service;
pub mod study;
pub mod virtual_controller;
