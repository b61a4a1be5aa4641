//! The integration-test binary (one binary, several modules; house style §3.5).
//!
//! * `crlb` — seeded Monte-Carlo accuracy of the fits against the closed-form
//!   Cramér-Rao bounds of `fitting.md`.
//! * `thesis` — reproductions of the thesis' tables and its documented
//!   failure modes.
//! * `cli` — the `toolcal` binary: exit codes, stdout/stderr, JSON shape.

// Index loops over fixed-size numeric arrays read more clearly than zipped
// iterators in these numeric checks.
#![allow(clippy::needless_range_loop)]

mod audit;
mod browser;
mod calibration_cell;
mod calibration_thesis;
mod cli;
mod crlb;
mod errors;
mod fits;
mod fixtures;
mod formats;
mod fuzz_corpus;
mod gate;
mod quality;
mod rapid;
mod rws;
mod rws2;
mod rws_client;
mod serve;
mod soak;
mod thesis;
mod util;
mod writeback;
