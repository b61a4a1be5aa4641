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
//! * [`pointset`] — point files (CSV, text, named, PTS, PLY, E57; bytes in, points in mm out).
//! * [`rapid`] — RAPID literals and records (`tooldata`, `robtarget`, …) with
//!   precision-aware output, modules.
//! * [`calibration`] — the tool-calibration engine: frames from features,
//!   `Δg` identification (LM, the thesis' linear and GA formulations),
//!   observability, uncertainty; multi-pose TCP, registration, self-calibration rank.
//! * [`cell`] — the virtual cell: synthetic digitizer data from known truth,
//!   depending only on [`math`] so it cannot share a bug with the fits.
//! * [`study`] — the thesis' chapter 5 simulations rerun against the
//!   Cramér-Rao bounds (`toolcal study`; CPU only, seeded, parallel).
//! * Pure parts of the layers below: `rws::{wire, digest}`,
//!   `virtual_controller::controller` (the simulator's state machine),
//!   `audit::{schema, validate, reader, check}`, `service::{gate,
//!   writeback::machine, measurement, report, result, apply, html}`, `serve::{config, rules, origin,
//!   page, status}`.
//!
//! I/O shells over them (async or file I/O):
//! * [`rws`] — the async Robot Web Services client (reqwest), subscriptions.
//! * [`virtual_controller`] — the RWS 1.0 / 2.0 IRC5 simulator's axum server.
//! * [`audit`] — the crash-safe MCAP recorder.
//! * [`service`] — the cell service: one session (calibrate, the write gate
//!   and the write-back — a pure state machine and its shell — with
//!   verification, export, record) that every command uses; the guard of a
//!   cancelled session. It does not depend on the virtual controller.
//! * [`sim`] — `toolcal demo` and the fault soak of whole sessions
//!   (`toolcal soak`) against the embedded virtual controller.
//! * [`serve`] — `toolcal serve`: the tool-exchange loop of one cell (the
//!   handshake watcher and worker, the SQLite journal, the HTTP API behind
//!   its browser boundary, crash recovery).
//!
//! The `toolcal` binary (`src/main.rs`, `src/cli/`) — arguments, printing and
//! exit codes; the only place that uses `anyhow`.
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
pub mod sim;
pub mod study;
pub mod virtual_controller;
