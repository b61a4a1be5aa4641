//! ABB Robot Web Services: RWS 1.0 (IRC5, RobotWare 6) and RWS 2.0
//! (OmniCore, RobotWare 7/8) behind one client.
//!
//! * [`wire`] (pure) — resource paths, XHTML and JSON bodies, error bodies
//!   and return codes, typed resources (robtarget, jointtarget, symbol
//!   values, panel and execution state, mastership).
//! * [`digest`] (pure) — HTTP Digest (MD5, `qop=auth`) as the IRC5 uses it.
//!
//! * [`client`] (I/O shell) — the async client over reqwest.
//! * [`tls`] — the client's TLS: public roots plus pinned controller
//!   certificates, never "accept anything".
//! * [`watch`] (I/O shell) — a change feed: a subscription, falling back
//!   to polling when the controller refuses or drops it.

pub mod client;
pub mod digest;
pub mod error;
pub mod tls;
pub mod watch;
pub mod wire;
