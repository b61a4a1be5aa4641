//! `cell.toml`: everything `toolcal serve` needs to know about one cell
//! (pure: text in, settings out, with what each missing key defaults to).
//!
//! Every command-line option of `serve` has a key here; the command line
//! wins. Credentials are never a key's value: `controller.credentials_file`
//! names a file that holds them (or `TOOLCAL_RWS_USER` /
//! `TOOLCAL_RWS_PASSWORD` are used), and the API token likewise
//! (`http.token_file` or `TOOLCAL_SERVE_TOKEN`).

use crate::calibration::pipeline::Bounds;
use serde::Deserialize;
use std::path::PathBuf;

/// What to do with a result that is outside the bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutOfBounds {
    /// Refuse it at once (`tcStatus` 3).
    Refuse,
    /// Hold it for an operator, who approves or rejects it.
    Hold,
}

/// The settings of one cell.
#[derive(Debug, Clone, PartialEq)]
pub struct CellConfig {
    /// Controller base URL.
    pub controller_url: Option<String>,
    /// RWS 2.0 (OmniCore) rather than 1.0 (IRC5).
    pub rws2: bool,
    /// A PEM certificate to trust (an OmniCore's self-signed one).
    pub trust_cert: Option<PathBuf>,
    /// A TOML file with `user` and `password`.
    pub credentials_file: Option<PathBuf>,
    /// Per-request timeout, s.
    pub timeout_s: f64,
    /// The tooldata to calibrate (`[tool] name`, one tool; see
    /// [`CellConfig::served_tools`]).
    pub tool: Option<String>,
    /// The tools of the cell, each with its own bounds (`[[tools]]`); the
    /// robot names the one it mounted in `tcTool`.
    pub tools: Vec<ToolEntry>,
    /// The tool changer's tool-id group input (`[tool] id_signal`,
    /// `network/device/signal`): checked against the tool the robot names,
    /// through each tool's `changer_id`.
    pub tool_id_signal: Option<String>,
    /// The RAPID task of the tools and the handshake.
    pub task: String,
    /// The module that declares it (default: wherever the task has it).
    pub module: Option<String>,
    /// The handshake's module (`rapid/TcExchange.mod`).
    pub handshake_module: String,
    /// The largest change from the controller's current value applied without an operator.
    pub bounds: Bounds,
    /// A result outside the bounds: refused or held.
    pub out_of_bounds: OutOfBounds,
    /// The hard limits no option or approval crosses (`[envelope]`).
    pub envelope: crate::service::gate::Envelope,
    /// How long a held result waits for an operator before it is refused, s.
    pub approval_timeout_s: f64,
    /// How long the robot waits for the answer (`TcExchange.mod`'s
    /// `tcTimeout`, 300 s): every wait of the service must end before it.
    pub robot_timeout_s: f64,
    /// How long a request waits for its measurement set, s.
    pub set_timeout_s: f64,
    /// A set that became ready at most this long before the request is taken for it, s.
    pub early_s: f64,
    /// The digitizer's inbox.
    pub inbox: Option<PathBuf>,
    /// The service's state directory.
    pub state: Option<PathBuf>,
    /// The file a digitizer creates last in a set's directory.
    pub ready_file: String,
    /// A change from the previous session above this is flagged as a jump, mm.
    pub jump_position_mm: f64,
    /// … or above this, degrees.
    pub jump_angle_deg: f64,
    /// The API's address.
    pub listen: String,
    /// Names the API also answers to (`Host`), besides its listen address
    /// (`[http] hosts`): the cell PC's name when the page is opened by name.
    pub http_hosts: Vec<String>,
    /// A file that holds the API token (required off loopback).
    pub token_file: Option<PathBuf>,
    /// The longest a client may take to send a request's headers, s
    /// (`[http] header_timeout_s`): a client that sends them a byte at a
    /// time is cut off.
    pub header_timeout_s: f64,
    /// The longest an upload's body may take to arrive, s (`[http]
    /// body_timeout_s`; 408 after).
    pub body_timeout_s: f64,
    /// The largest upload body, bytes (`[http] max_upload_mib`; 413 above).
    pub max_upload_bytes: usize,
    /// Uploads received at once (`[http] max_uploads`; one more is 503):
    /// each holds its body in memory until it is in the inbox.
    pub max_uploads: usize,
    /// The sets not yet taken that the inbox may hold before an upload is
    /// refused, bytes (`[inbox] max_pending_mib`; 507 above).
    pub max_pending_bytes: u64,
    /// Polling interval when the subscription is refused or lost, ms.
    pub poll_ms: u64,
    /// Seconds between the heartbeats of this service's claim on the
    /// controller (`tcOwner`, [`super::claim`]); a claim whose heartbeat
    /// stands still for three of them is stale.
    pub claim_heartbeat_s: f64,
    /// The tool changer's "tool locked" input
    /// (`network/device/signal`, e.g. `Local/IO_TC/diToolLocked`): watched,
    /// shown, and a request while it reads 0 is refused.
    pub tool_locked_signal: Option<String>,
}

impl Default for CellConfig {
    fn default() -> Self {
        Self {
            controller_url: None,
            rws2: false,
            trust_cert: None,
            credentials_file: None,
            timeout_s: 5.0,
            tool: None,
            tools: Vec::new(),
            tool_id_signal: None,
            task: "T_ROB1".into(),
            module: None,
            handshake_module: "TcExchange".into(),
            bounds: Bounds::default(),
            out_of_bounds: OutOfBounds::Hold,
            envelope: crate::service::gate::Envelope::default(),
            // The robot waits tcTimeout = 300 s (rapid/TcExchange.mod): a
            // set, the session and an operator's answer must fit in it.
            approval_timeout_s: 180.0,
            robot_timeout_s: 300.0,
            set_timeout_s: 60.0,
            early_s: 60.0,
            inbox: None,
            state: None,
            ready_file: "ready".into(),
            jump_position_mm: 1.0,
            jump_angle_deg: 0.5,
            listen: "127.0.0.1:0".into(),
            http_hosts: Vec::new(),
            token_file: None,
            header_timeout_s: 10.0,
            body_timeout_s: 30.0,
            max_upload_bytes: super::http::MAX_UPLOAD_BYTES,
            max_uploads: super::http::MAX_UPLOADS,
            max_pending_bytes: super::inbox::MAX_INBOX_BYTES,
            poll_ms: 200,
            claim_heartbeat_s: 10.0,
            tool_locked_signal: None,
        }
    }
}

/// One `[[tools]]` entry as written: a key left out takes the cell's
/// value (`[tool] module`, `[bounds]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ToolEntry {
    /// The tooldata's name.
    pub name: String,
    /// The module that declares it.
    pub module: Option<String>,
    /// Its own `bounds.position_mm`.
    pub position_mm: Option<f64>,
    /// Its own `bounds.angle_deg`.
    pub angle_deg: Option<f64>,
    /// The id the tool changer reports for it on `[tool] id_signal`.
    pub changer_id: Option<u32>,
}

impl ToolEntry {
    /// An entry of a name alone (`[tool] name`, `--tool`).
    #[must_use]
    pub fn named(name: &str) -> Self {
        Self { name: name.into(), module: None, position_mm: None, angle_deg: None, changer_id: None }
    }
}

/// A tool the service serves, resolved against the cell's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ServedTool {
    /// The tooldata's name (a RAPID identifier).
    pub name: String,
    /// The module that declares it (`None`: wherever the task has it).
    pub module: Option<String>,
    /// The largest change applied without an operator.
    pub bounds: Bounds,
    /// The tool changer's id for it.
    pub changer_id: Option<u32>,
}

/// A key that was not given, and what it defaults to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Defaulted {
    /// `section.key`.
    pub key: &'static str,
    /// The default, as text.
    pub value: String,
}

/// Why the served tools (`[[tools]]`, `[tool] name`, `--tool`) cannot be
/// served.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ToolsError {
    /// No tool named at all.
    #[error("serve needs --tool NAME (or [tool] name, or [[tools]])")]
    NoTool,
    /// A name that is not a RAPID identifier.
    #[error("tools: {0}")]
    Name(crate::rapid::module::IdentifierError),
    /// A name given twice (RAPID names ignore case).
    #[error("tools: {tool} is given twice")]
    Twice {
        /// The name.
        tool: String,
    },
    /// A bound that is not a positive number.
    #[error("tools: {tool}'s {key} = {value}: must be a positive number")]
    Bound {
        /// The tool.
        tool: String,
        /// `position_mm` or `angle_deg`.
        key: &'static str,
        /// The value given.
        value: f64,
    },
    /// A module name that is not a RAPID identifier.
    #[error("tools: {tool}'s module: {cause}")]
    Module {
        /// The tool.
        tool: String,
        /// Why.
        cause: crate::rapid::module::IdentifierError,
    },
    /// With `[tool] id_signal`, a tool without its changer id.
    #[error("tools: {tool} has no changer_id, and tool.id_signal = {signal:?} reports one for every tool")]
    NoChangerId {
        /// The tool.
        tool: String,
        /// The signal.
        signal: String,
    },
    /// One changer id given to two tools.
    #[error("tools: changer_id {id} is given to {first} and {then}")]
    ChangerIdTwice {
        /// The id.
        id: u32,
        /// The tool that has it first.
        first: String,
        /// The tool given it again.
        then: String,
    },
}

/// A setting whose value breaks a rule, named by its key.
#[derive(Debug, Clone, thiserror::Error, PartialEq, Eq)]
#[error("{key} = {value}: {rule}")]
pub struct KeyError {
    /// The key (`http.listen`), or the keys a rule between keys joins.
    pub key: &'static str,
    /// Its value as given.
    pub value: String,
    /// The rule it breaks.
    pub rule: String,
}

/// `cell.toml` could not be used.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("{path}: {message}")]
pub struct ConfigError {
    /// The file.
    pub path: String,
    /// What is wrong, naming the key and value (and line, for syntax).
    pub message: String,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct Raw {
    controller: Option<RawController>,
    tool: Option<RawTool>,
    tools: Option<Vec<ToolEntry>>,
    bounds: Option<RawBounds>,
    envelope: Option<RawEnvelope>,
    policy: Option<RawPolicy>,
    inbox: Option<RawInbox>,
    state: Option<RawState>,
    history: Option<RawHistory>,
    http: Option<RawHttp>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawController {
    url: Option<String>,
    rws: Option<String>,
    trust_cert: Option<PathBuf>,
    credentials_file: Option<PathBuf>,
    timeout_s: Option<f64>,
    poll_ms: Option<u64>,
    handshake_module: Option<String>,
    claim_heartbeat_s: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTool {
    name: Option<String>,
    task: Option<String>,
    module: Option<String>,
    locked_signal: Option<String>,
    id_signal: Option<String>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBounds {
    position_mm: Option<f64>,
    angle_deg: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEnvelope {
    max_tcp_mm: Option<f64>,
    max_mass_kg: Option<f64>,
    max_cog_mm: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPolicy {
    out_of_bounds: Option<String>,
    approval_timeout_s: Option<f64>,
    robot_timeout_s: Option<f64>,
    set_timeout_s: Option<f64>,
    early_s: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawInbox {
    dir: Option<PathBuf>,
    ready_file: Option<String>,
    max_pending_mib: Option<u64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawState {
    dir: Option<PathBuf>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawHistory {
    jump_position_mm: Option<f64>,
    jump_angle_deg: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawHttp {
    listen: Option<String>,
    token_file: Option<PathBuf>,
    hosts: Option<Vec<String>>,
    header_timeout_s: Option<f64>,
    body_timeout_s: Option<f64>,
    max_upload_mib: Option<u64>,
    max_uploads: Option<u64>,
}

impl CellConfig {
    /// Rules between keys: the service's waits end before the robot's.
    ///
    /// # Errors
    /// `policy.approval_timeout_s` or `policy.set_timeout_s` at or above
    /// the robot's `tcTimeout` (an answer the robot would never read).
    pub fn check_timeouts(&self) -> Result<(), KeyError> {
        // The robot's wait covers the set's, the session's and the operator's.
        for (key, v) in [
            ("policy.approval_timeout_s", self.approval_timeout_s),
            ("policy.set_timeout_s", self.set_timeout_s),
            (
                "policy.set_timeout_s + policy.approval_timeout_s",
                self.set_timeout_s + self.approval_timeout_s,
            ),
        ] {
            if v >= self.robot_timeout_s {
                return Err(KeyError {
                    key,
                    value: v.to_string(),
                    rule: format!(
                        "must be below the robot's tcTimeout ({} s, policy.robot_timeout_s; \
                         TcExchange.mod's CONST tcTimeout), or the answer arrives after the robot stopped waiting",
                        self.robot_timeout_s
                    ),
                });
            }
        }
        Ok(())
    }

    /// Parse `cell.toml`. Paths in it are relative to `base_dir` (the
    /// file's directory). Returns the settings and the keys that took
    /// their default.
    ///
    /// # Errors
    /// Syntax (with the line), an unknown key, a value out of its range.
    pub fn from_toml(
        text: &str,
        path: &str,
        base_dir: &std::path::Path,
    ) -> Result<(Self, Vec<Defaulted>), ConfigError> {
        let err = |message: String| ConfigError { path: path.into(), message };
        let raw: Raw = toml::from_str(text).map_err(|e| {
            let line = e.span().map(|s| text[..s.start.min(text.len())].lines().count().max(1));
            match line {
                Some(l) => err(format!("line {l}: {}", e.message())),
                None => err(e.message().to_string()),
            }
        })?;
        let d = Self::default();
        let mut defaulted = Vec::new();
        let mut take = |key: &'static str, given: bool, default: String| {
            if !given {
                defaulted.push(Defaulted { key, value: default });
            }
        };
        let rel = |p: Option<PathBuf>| p.map(|p| if p.is_absolute() { p } else { base_dir.join(p) });
        let c = raw.controller.unwrap_or_default();
        let t = raw.tool.unwrap_or_default();
        let b = raw.bounds.unwrap_or_default();
        let e = raw.envelope.unwrap_or_default();
        let p = raw.policy.unwrap_or_default();
        let i = raw.inbox.unwrap_or_default();
        let s = raw.state.unwrap_or_default();
        let h = raw.history.unwrap_or_default();
        let w = raw.http.unwrap_or_default();
        take("controller.url", c.url.is_some(), "none: --controller URL is then required".into());
        take("controller.trust_cert", c.trust_cert.is_some(), "none: the public roots only (RWS 2.0)".into());
        take("controller.rws", c.rws.is_some(), "\"1.0\" (IRC5)".into());
        take(
            "controller.credentials_file",
            c.credentials_file.is_some(),
            "TOOLCAL_RWS_USER / TOOLCAL_RWS_PASSWORD, else ABB's default user".into(),
        );
        take("controller.timeout_s", c.timeout_s.is_some(), format!("{}", d.timeout_s));
        take("controller.poll_ms", c.poll_ms.is_some(), format!("{}", d.poll_ms));
        take(
            "controller.claim_heartbeat_s",
            c.claim_heartbeat_s.is_some(),
            format!("{}", d.claim_heartbeat_s),
        );
        take(
            "controller.handshake_module",
            c.handshake_module.is_some(),
            format!("{:?}", d.handshake_module),
        );
        take("tool.name", t.name.is_some(), "none: --tool NAME is then required".into());
        take("tool.task", t.task.is_some(), format!("{:?}", d.task));
        take("tool.module", t.module.is_some(), "wherever the task declares the tool".into());
        take("tool.locked_signal", t.locked_signal.is_some(), "none: the tool changer is not watched".into());
        take("tool.id_signal", t.id_signal.is_some(), "none: the tool changer's id is not checked".into());
        take("tools", raw.tools.is_some(), "the one tool of [tool] name".into());
        take("bounds.position_mm", b.position_mm.is_some(), format!("{}", d.bounds.position_mm));
        take("bounds.angle_deg", b.angle_deg.is_some(), format!("{}", d.bounds.angle_deg));
        take("policy.out_of_bounds", p.out_of_bounds.is_some(), "\"hold\"".into());
        take("envelope.max_tcp_mm", e.max_tcp_mm.is_some(), format!("{}", d.envelope.max_tcp_mm));
        take("envelope.max_mass_kg", e.max_mass_kg.is_some(), format!("{}", d.envelope.max_mass_kg));
        take("envelope.max_cog_mm", e.max_cog_mm.is_some(), format!("{}", d.envelope.max_cog_mm));
        take(
            "policy.approval_timeout_s",
            p.approval_timeout_s.is_some(),
            format!("{}", d.approval_timeout_s),
        );
        take("policy.set_timeout_s", p.set_timeout_s.is_some(), format!("{}", d.set_timeout_s));
        take("policy.robot_timeout_s", p.robot_timeout_s.is_some(), format!("{}", d.robot_timeout_s));
        take("policy.early_s", p.early_s.is_some(), format!("{}", d.early_s));
        take("inbox.dir", i.dir.is_some(), "none: --inbox DIR is then required".into());
        take("inbox.ready_file", i.ready_file.is_some(), format!("{:?}", d.ready_file));
        take("state.dir", s.dir.is_some(), "none: --state DIR is then required".into());
        take("history.jump_position_mm", h.jump_position_mm.is_some(), format!("{}", d.jump_position_mm));
        take("history.jump_angle_deg", h.jump_angle_deg.is_some(), format!("{}", d.jump_angle_deg));
        take("http.listen", w.listen.is_some(), format!("{:?} (loopback, a free port)", d.listen));
        take("http.header_timeout_s", w.header_timeout_s.is_some(), format!("{}", d.header_timeout_s));
        take("http.body_timeout_s", w.body_timeout_s.is_some(), format!("{}", d.body_timeout_s));
        take("http.max_upload_mib", w.max_upload_mib.is_some(), format!("{}", d.max_upload_bytes >> 20));
        take("http.max_uploads", w.max_uploads.is_some(), format!("{}", d.max_uploads));
        take("inbox.max_pending_mib", i.max_pending_mib.is_some(), format!("{}", d.max_pending_bytes >> 20));
        take(
            "http.token_file",
            w.token_file.is_some(),
            "TOOLCAL_SERVE_TOKEN; none is needed on loopback".into(),
        );

        let rws2 = match c.rws.as_deref() {
            None | Some("1.0" | "1") => false,
            Some("2.0" | "2") => true,
            Some(other) => {
                return Err(err(format!("controller.rws = {other:?}: expected \"1.0\" or \"2.0\"")))
            }
        };
        let out_of_bounds = match p.out_of_bounds.as_deref() {
            None | Some("hold") => OutOfBounds::Hold,
            Some("refuse") => OutOfBounds::Refuse,
            Some(other) => {
                return Err(err(format!("policy.out_of_bounds = {other:?}: expected \"hold\" or \"refuse\"")))
            }
        };
        let positive = |key: &str, v: Option<f64>, default: f64| -> Result<f64, ConfigError> {
            match v {
                Some(x) if !(x.is_finite() && x > 0.0) => {
                    Err(err(format!("{key} = {x}: must be a positive number")))
                }
                Some(x) => Ok(x),
                None => Ok(default),
            }
        };
        // A time limit of the API: positive and at most an hour (a larger
        // one is no limit, and overflows a deadline).
        let at_most_an_hour = |key: &str, v: Option<f64>, default: f64| -> Result<f64, ConfigError> {
            match positive(key, v, default)? {
                x if x > 3600.0 => Err(err(format!("{key} = {x}: at most 3600 s"))),
                x => Ok(x),
            }
        };
        let cfg = Self {
            controller_url: c.url,
            rws2,
            trust_cert: rel(c.trust_cert),
            credentials_file: rel(c.credentials_file),
            timeout_s: positive("controller.timeout_s", c.timeout_s, d.timeout_s)?,
            poll_ms: match c.poll_ms {
                Some(0) => return Err(err("controller.poll_ms = 0: must be at least 1".into())),
                Some(v) => v,
                None => d.poll_ms,
            },
            handshake_module: c.handshake_module.unwrap_or(d.handshake_module),
            claim_heartbeat_s: positive(
                "controller.claim_heartbeat_s",
                c.claim_heartbeat_s,
                d.claim_heartbeat_s,
            )?,
            tool: t.name,
            tools: raw.tools.unwrap_or_default(),
            tool_id_signal: match t.id_signal {
                Some(s) if !is_signal_path(&s) => {
                    return Err(err(format!("tool.id_signal = {s:?}: expected network/device/signal")))
                }
                other => other,
            },
            task: t.task.unwrap_or(d.task),
            module: t.module,
            bounds: Bounds {
                position_mm: positive("bounds.position_mm", b.position_mm, d.bounds.position_mm)?,
                angle_deg: positive("bounds.angle_deg", b.angle_deg, d.bounds.angle_deg)?,
            },
            out_of_bounds,
            envelope: crate::service::gate::Envelope {
                max_tcp_mm: positive("envelope.max_tcp_mm", e.max_tcp_mm, d.envelope.max_tcp_mm)?,
                max_mass_kg: positive("envelope.max_mass_kg", e.max_mass_kg, d.envelope.max_mass_kg)?,
                max_cog_mm: positive("envelope.max_cog_mm", e.max_cog_mm, d.envelope.max_cog_mm)?,
            },
            approval_timeout_s: positive(
                "policy.approval_timeout_s",
                p.approval_timeout_s,
                d.approval_timeout_s,
            )?,
            set_timeout_s: positive("policy.set_timeout_s", p.set_timeout_s, d.set_timeout_s)?,
            robot_timeout_s: positive("policy.robot_timeout_s", p.robot_timeout_s, d.robot_timeout_s)?,
            early_s: match p.early_s {
                Some(x) if !(x.is_finite() && x >= 0.0) => {
                    return Err(err(format!("policy.early_s = {x}: must be zero or more")))
                }
                Some(x) => x,
                None => d.early_s,
            },
            inbox: rel(i.dir),
            state: rel(s.dir),
            ready_file: match i.ready_file {
                Some(f) if f.is_empty() || f.contains(['/', '\\']) || f == "." || f == ".." => {
                    return Err(err(format!("inbox.ready_file = {f:?}: must be a plain file name")))
                }
                Some(f) => f,
                None => d.ready_file,
            },
            jump_position_mm: positive("history.jump_position_mm", h.jump_position_mm, d.jump_position_mm)?,
            jump_angle_deg: positive("history.jump_angle_deg", h.jump_angle_deg, d.jump_angle_deg)?,
            listen: w.listen.unwrap_or(d.listen),
            http_hosts: w.hosts.unwrap_or_default(),
            token_file: rel(w.token_file),
            header_timeout_s: at_most_an_hour(
                "http.header_timeout_s",
                w.header_timeout_s,
                d.header_timeout_s,
            )?,
            body_timeout_s: at_most_an_hour("http.body_timeout_s", w.body_timeout_s, d.body_timeout_s)?,
            max_upload_bytes: match w.max_upload_mib {
                Some(m) if !(1..=1024).contains(&m) => {
                    return Err(err(format!("http.max_upload_mib = {m}: from 1 to 1024")))
                }
                Some(m) => (m as usize) << 20,
                None => d.max_upload_bytes,
            },
            max_uploads: match w.max_uploads {
                Some(m) if !(1..=64).contains(&m) => {
                    return Err(err(format!("http.max_uploads = {m}: from 1 to 64")))
                }
                Some(m) => m as usize,
                None => d.max_uploads,
            },
            max_pending_bytes: match i.max_pending_mib {
                Some(0) => return Err(err("inbox.max_pending_mib = 0: at least 1".into())),
                Some(m) => m.saturating_mul(1 << 20),
                None => d.max_pending_bytes,
            },
            tool_locked_signal: match t.locked_signal {
                Some(s) if !is_signal_path(&s) => {
                    return Err(err(format!("tool.locked_signal = {s:?}: expected network/device/signal")))
                }
                other => other,
            },
        };
        cfg.listen_addr().map_err(|e| err(e.to_string()))?;
        cfg.check_timeouts().map_err(|e| err(e.to_string()))?;
        if cfg.tool.is_some() && !cfg.tools.is_empty() {
            return Err(err("[tool] name and [[tools]] both name tools: give one or the other".into()));
        }
        if cfg.tool.is_some() || !cfg.tools.is_empty() {
            cfg.served_tools().map_err(|e| err(e.to_string()))?;
        }
        Ok((cfg, defaulted))
    }

    /// The tools this service serves: `[[tools]]` (or repeated `--tool`),
    /// else `[tool] name`; each takes the cell's module and bounds where it
    /// gives none.
    ///
    /// # Errors
    /// No tool; a name that is not a RAPID identifier or is given twice
    /// (RAPID names ignore case); bounds that are not positive; with
    /// `[tool] id_signal`, a tool without a `changer_id` or an id given twice.
    pub fn served_tools(&self) -> Result<Vec<ServedTool>, ToolsError> {
        let entries: Vec<ToolEntry> = if self.tools.is_empty() {
            self.tool.iter().map(|n| ToolEntry::named(n)).collect()
        } else {
            self.tools.clone()
        };
        if entries.is_empty() {
            return Err(ToolsError::NoTool);
        }
        let mut out: Vec<ServedTool> = Vec::with_capacity(entries.len());
        for e in entries {
            crate::rapid::module::check_identifier(&e.name).map_err(ToolsError::Name)?;
            if out.iter().any(|o| o.name.eq_ignore_ascii_case(&e.name)) {
                return Err(ToolsError::Twice { tool: e.name });
            }
            for (key, v) in [("position_mm", e.position_mm), ("angle_deg", e.angle_deg)] {
                if let Some(value) = v.filter(|x| !(x.is_finite() && *x > 0.0)) {
                    return Err(ToolsError::Bound { tool: e.name, key, value });
                }
            }
            if let Some(m) = &e.module {
                crate::rapid::module::check_identifier(m)
                    .map_err(|cause| ToolsError::Module { tool: e.name.clone(), cause })?;
            }
            if let Some(sig) = &self.tool_id_signal {
                match e.changer_id {
                    None => return Err(ToolsError::NoChangerId { tool: e.name, signal: sig.clone() }),
                    Some(id) => {
                        if let Some(o) = out.iter().find(|o| o.changer_id == Some(id)) {
                            return Err(ToolsError::ChangerIdTwice {
                                id,
                                first: o.name.clone(),
                                then: e.name,
                            });
                        }
                    }
                }
            }
            out.push(ServedTool {
                module: e.module.or_else(|| self.module.clone()),
                bounds: Bounds {
                    position_mm: e.position_mm.unwrap_or(self.bounds.position_mm),
                    angle_deg: e.angle_deg.unwrap_or(self.bounds.angle_deg),
                },
                changer_id: e.changer_id,
                name: e.name,
            });
        }
        Ok(out)
    }

    /// The API's socket address.
    ///
    /// # Errors
    /// Not an `ip:port`.
    pub fn listen_addr(&self) -> Result<core::net::SocketAddr, KeyError> {
        self.listen.parse().map_err(|_| KeyError {
            key: "http.listen",
            value: format!("{:?}", self.listen),
            rule: "expected ip:port, e.g. 127.0.0.1:8088".into(),
        })
    }
}

/// `network/device/signal`, each part non-empty.
fn is_signal_path(s: &str) -> bool {
    s.split('/').count() == 3 && !s.split('/').any(str::is_empty)
}

/// Credentials from a credentials file's text: `user = "…"`, `password = "…"`.
///
/// # Errors
/// Syntax or a missing key (the message never holds the password).
pub fn credentials_from_toml(text: &str, path: &str) -> Result<(String, String), ConfigError> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct C {
        user: String,
        password: String,
    }
    // toml's messages quote the offending text; a password must not be in
    // an error, so only the line is said.
    let c: C = toml::from_str(text).map_err(|e| ConfigError {
        path: path.into(),
        message: match e.span() {
            Some(s) => format!(
                "line {}: not a credentials file (expected user = \"…\" and password = \"…\")",
                text[..s.start.min(text.len())].lines().count().max(1)
            ),
            None => "not a credentials file (expected user = \"…\" and password = \"…\")".into(),
        },
    })?;
    Ok((c.user, c.password))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn an_empty_file_is_all_defaults_and_says_so() {
        let (c, d) = CellConfig::from_toml("", "cell.toml", Path::new("/etc/toolcal")).unwrap();
        assert_eq!(c, CellConfig::default());
        assert!(d.iter().any(|k| k.key == "policy.out_of_bounds" && k.value == "\"hold\""));
        assert_eq!(d.len(), 36);
        assert!(d.iter().any(|k| k.key == "envelope.max_tcp_mm" && k.value == "2000"));
    }

    #[test]
    fn keys_are_read_and_paths_are_relative_to_the_file() {
        let text = r#"
[controller]
url = "http://192.168.125.1"
rws = "2.0"
credentials_file = "rws.credentials"
[tool]
name = "tRivetGun"
module = "TcToolData"
[bounds]
position_mm = 3
angle_deg = 1.5
[policy]
out_of_bounds = "refuse"
approval_timeout_s = 120
[inbox]
dir = "/data/inbox"
[state]
dir = "state"
[http]
listen = "0.0.0.0:8088"
token_file = "/etc/toolcal/token"
"#;
        let (c, d) = CellConfig::from_toml(text, "cell.toml", Path::new("/etc/toolcal")).unwrap();
        assert!(c.rws2);
        assert_eq!(c.credentials_file.as_deref(), Some(Path::new("/etc/toolcal/rws.credentials")));
        assert_eq!(c.state.as_deref(), Some(Path::new("/etc/toolcal/state")));
        assert_eq!(c.inbox.as_deref(), Some(Path::new("/data/inbox")));
        assert_eq!(c.bounds, Bounds { position_mm: 3.0, angle_deg: 1.5 });
        assert_eq!(c.out_of_bounds, OutOfBounds::Refuse);
        assert_eq!(c.approval_timeout_s, 120.0);
        assert!(!d.iter().any(|k| k.key == "controller.url" || k.key == "tool.name"));
    }

    #[test]
    fn bad_values_name_the_key_and_line() {
        let cases = [
            ("[tool]\nnmae = \"x\"\n", "nmae"),
            ("[bounds]\nposition_mm = -1\n", "bounds.position_mm = -1"),
            ("[policy]\napproval_timeout_s = 300\n", "must be below the robot's tcTimeout (300 s"),
            ("[policy]\nrobot_timeout_s = 100\n", "policy.approval_timeout_s = 180"),
            ("[policy]\nout_of_bounds = \"maybe\"\n", "policy.out_of_bounds = \"maybe\""),
            ("[controller]\nrws = \"3\"\n", "controller.rws = \"3\""),
            ("[http]\nlisten = \"localhost\"\n", "http.listen = \"localhost\""),
            ("[http]\nheader_timeout_s = 1e300\n", "at most 3600 s"),
            ("[http]\nbody_timeout_s = 0\n", "http.body_timeout_s = 0: must be a positive number"),
            ("[http]\nmax_upload_mib = 0\n", "http.max_upload_mib = 0: from 1 to 1024"),
            ("[http]\nmax_uploads = 100\n", "http.max_uploads = 100: from 1 to 64"),
            ("[inbox]\nmax_pending_mib = 0\n", "inbox.max_pending_mib = 0"),
            ("[inbox]\nready_file = \"../x\"\n", "inbox.ready_file"),
            ("\n\n[tool\n", "line 3"),
            ("[controller]\npassword = \"secret\"\n", "password"),
        ];
        for (text, want) in cases {
            let e = CellConfig::from_toml(text, "cell.toml", Path::new(".")).unwrap_err();
            assert!(e.to_string().contains(want), "{text:?}: {e}");
            assert!(e.to_string().starts_with("cell.toml: "), "{e}");
        }
    }

    #[test]
    fn tools_take_the_cells_bounds_and_module_where_they_give_none() {
        let text = r#"
[tool]
module = "TcToolData"
id_signal = "Local/IO_TC/giToolId"
[bounds]
position_mm = 3
[[tools]]
name = "tRivetGun"
changer_id = 1
[[tools]]
name = "tGripper"
module = "Grippers"
position_mm = 5
angle_deg = 0.5
changer_id = 2
"#;
        let (c, _) = CellConfig::from_toml(text, "cell.toml", Path::new(".")).unwrap();
        let t = c.served_tools().unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t[0].name, "tRivetGun");
        assert_eq!(t[0].module.as_deref(), Some("TcToolData"));
        assert_eq!(t[0].bounds, Bounds { position_mm: 3.0, angle_deg: Bounds::default().angle_deg });
        assert_eq!(t[1].module.as_deref(), Some("Grippers"));
        assert_eq!(t[1].bounds, Bounds { position_mm: 5.0, angle_deg: 0.5 });
        assert_eq!(t[1].changer_id, Some(2));
        // One tool of [tool] name alone.
        let (c, _) = CellConfig::from_toml("[tool]\nname = \"tA\"\n", "c", Path::new(".")).unwrap();
        assert_eq!(c.served_tools().unwrap()[0].name, "tA");
        assert_eq!(CellConfig::default().served_tools().unwrap_err(), ToolsError::NoTool);
        let bad = [
            ("[tool]\nname = \"tA\"\n[[tools]]\nname = \"tB\"\n", "give one or the other"),
            ("[[tools]]\nname = \"tA\"\n[[tools]]\nname = \"TA\"\n", "tools: TA is given twice"),
            ("[[tools]]\nname = \"t;A\"\n", "tools: "),
            ("[[tools]]\nname = \"tA\"\nposition_mm = 0\n", "tA's position_mm = 0"),
            ("[[tools]]\nname = \"tA\"\nmass = 3\n", "mass"),
            ("[tool]\nid_signal = \"giToolId\"\n", "tool.id_signal = \"giToolId\""),
            (
                "[tool]\nid_signal = \"L/D/gi\"\n[[tools]]\nname = \"tA\"\n",
                "tA has no changer_id",
            ),
            (
                "[tool]\nid_signal = \"L/D/gi\"\n[[tools]]\nname = \"tA\"\nchanger_id = 1\n[[tools]]\nname = \"tB\"\nchanger_id = 1\n",
                "changer_id 1 is given to tA and tB",
            ),
        ];
        for (text, want) in bad {
            let e = CellConfig::from_toml(text, "cell.toml", Path::new(".")).unwrap_err();
            assert!(e.to_string().contains(want), "{text:?}: {e}");
        }
    }

    #[test]
    fn a_credentials_file_error_never_holds_the_password() {
        assert_eq!(
            credentials_from_toml("user = \"Admin\"\npassword = \"robotics\"\n", "f").unwrap(),
            ("Admin".into(), "robotics".into())
        );
        for text in ["user = \"Admin\"\npassword = s3cr3t-unquoted\n", "password = \"s3cr3t-unquoted\"\n"] {
            let e = credentials_from_toml(text, "f").unwrap_err().to_string();
            assert!(!e.contains("s3cr3t"), "{e}");
        }
    }
}
