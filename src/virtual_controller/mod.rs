//! The virtual controller: an RWS 1.0 IRC5 simulator ("virtual controller"
//! is ABB's term) for tests, demos and integrators, with an RWS 2.0
//! (OmniCore) mode.
//!
//! * [`controller`] (pure) — the simulated cell and RAPID task, request →
//!   response, rendered in the documented XHTML and JSON shapes.
//! * [`config`] (pure) — `vc.toml`: cell, RAPID and fault settings.
//! * [`io`] (pure) — the simulated I/O signals and subscription changes.
//! * [`rws2`] (pure) — RWS 2.0 requests mapped onto the RWS 1.0 ones.
//! * [`server`] (I/O shell) — axum, Digest authentication, session cookies,
//!   the session cap, logout.

pub mod config;
pub mod controller;
pub mod io;
pub mod rws2;
pub mod server;

pub use controller::{Controller, VcError};
pub use server::{Handle, ServerConfig};

/// The robot-side RAPID modules of `rapid/`, loaded into `T_ROB1` by default.
pub const DEFAULT_MODULES: [&str; 2] =
    [include_str!("../../rapid/TcToolData.mod"), include_str!("../../rapid/TcExchange.mod")];
