//! ABB Robot Web Services (RWS 1.0, IRC5 / RobotWare 6).
//!
//! * [`wire`] (pure) — resource paths, XHTML and JSON bodies, error bodies
//!   and return codes, typed resources (robtarget, jointtarget, symbol
//!   values, panel and execution state, mastership).
//! * [`digest`] (pure) — HTTP Digest (MD5, `qop=auth`) as the IRC5 uses it.
//!
//! The async client and the virtual controller build on these (issue #5).

pub mod digest;
pub mod wire;
