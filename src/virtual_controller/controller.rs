//! The virtual IRC5's state machine: requests in, responses out.
//!
//! Pure: no sockets, no clocks. Authentication and sessions are decided by
//! the server shell (`server.rs`), which hands over the session id; this
//! module owns the simulated cell (flange pose, joints, tools), the RAPID
//! task with its modules and symbols, mastership per domain, the panel and
//! execution state, and renders answers in RWS 1.0 XHTML or `?json=1` JSON.
//!
//! Rendering is hand-written strings in the documented shapes (rws.md §1.1,
//! §1.2, §14 item 12) and never uses the client's parser or serializer, so a
//! bug cannot pass both.

use super::io::{Change, Signal};
use crate::kinematics::{Arm, Joints, KinematicsError};
use crate::math::{AbbQuaternion, Iso3, PoseXyzEulerDeg};
use crate::rapid::module::{parse_module, DeclKind, Module};
use crate::rapid::number::format_sig;
use crate::rapid::{Record, ToolData, WobjData};
use std::collections::BTreeMap;

/// One rendered `<li>`: class, title, `(span class, text)` fields.
type LiItem<'a> = (&'a str, &'a str, Vec<(&'a str, String)>);

/// A session id assigned by the server.
pub type SessionId = u64;

/// HTTP method.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// GET.
    Get,
    /// POST.
    Post,
    /// PUT.
    Put,
    /// DELETE.
    Delete,
}

/// A request after authentication.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Request {
    /// Method.
    pub method: Method,
    /// Percent-decoded path (no query).
    pub path: String,
    /// Decoded query parameters in order.
    pub query: Vec<(String, String)>,
    /// Decoded form fields of the body.
    pub form: Vec<(String, String)>,
    /// The raw body (file uploads).
    pub body: Vec<u8>,
    /// The server's clock, `YYYY-MM-DD T HH:MM:SS` (event-log time stamps;
    /// the state machine has no clock of its own).
    pub now: String,
    /// The authenticated session.
    pub session: SessionId,
    /// Answer as RWS 2.0 (HAL JSON, versioned media types); the request
    /// itself has already been mapped to its RWS 1.0 form ([`super::rws2`]).
    pub rws2: bool,
}

impl Request {
    fn query(&self, k: &str) -> Option<&str> {
        self.query.iter().find(|(a, _)| a == k).map(|(_, v)| v.as_str())
    }
    fn form(&self, k: &str) -> Option<&str> {
        self.form.iter().find(|(a, _)| a == k).map(|(_, v)| v.as_str())
    }
    fn json(&self) -> bool {
        self.query("json") == Some("1")
    }
}

/// A response.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Response {
    /// HTTP status.
    pub status: u16,
    /// Content type (`application/json` exactly for JSON).
    pub content_type: &'static str,
    /// Body (empty for 204).
    pub body: String,
}

/// Operating mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpMode {
    /// Automatic.
    Auto,
    /// Manual reduced speed.
    Manr,
}

impl OpMode {
    /// The RWS spelling (`AUTO`, `MANR`).
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            OpMode::Auto => "AUTO",
            OpMode::Manr => "MANR",
        }
    }
}

/// Who holds a mastership domain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Holder {
    /// A remote (RWS) session.
    Session(SessionId),
    /// The FlexPendant (local).
    Pendant,
}

/// One event-log message (rws.md §8): the texts appear only when the
/// client asks with `?lang=`, as on a real controller.
#[derive(Debug, Clone, PartialEq, Eq)]
struct ElogEntry {
    seq: u32,
    /// 1 info, 2 warning, 3 error.
    msgtype: u8,
    code: i64,
    tstamp: String,
    title: String,
    desc: String,
    conseqs: String,
    causes: String,
    actions: String,
    /// `arg1..argN`.
    args: Vec<String>,
}

/// One data symbol of a task.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Symbol {
    module: String,
    name: String,
    type_name: String,
    kind: DeclKind,
    /// Current value as a RAPID literal.
    value: String,
}

/// A fault the simulator injects (rws.md §14; issue #5 fault injection).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fault {
    /// Delay the answer by this many milliseconds.
    Latency(u64),
    /// Answer with this HTTP status (and a `div.status` body).
    Status(u16),
    /// Answer 200 with a body that is not XHTML/JSON.
    Malformed,
    /// Answer with the real body cut in half.
    Truncated,
    /// Close the connection before handling (nothing applied).
    DropBefore,
    /// Handle the request (a write is applied), then close the connection
    /// without answering.
    DropAfter,
    /// The controller restarts: every session is invalidated.
    Restart,
    /// The FlexPendant takes RAPID mastership before the request is handled.
    MastershipTaken,
    /// Send the answer in small pieces with a pause between them (ms).
    SlowDrip(u64),
    /// The next data write stores a value other than the one sent (a
    /// tooldata's `tframe.trans.x` 0.5 mm off): what a read-back check is for.
    StoreAltered,
}

/// When a fault applies.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultRule {
    /// Applies to requests whose path, with `?action=…` when the query has
    /// one, contains this text (empty = every request).
    pub path_contains: String,
    /// Applies to this method only (None = any).
    pub method: Option<Method>,
    /// The fault.
    pub fault: Fault,
    /// Probability per matching request, drawn from the controller's seeded
    /// generator (1.0 = always).
    pub probability: f64,
    /// How many more times it may fire (None = unlimited).
    pub remaining: Option<u32>,
}

/// How the simulated FlexPendant answers an RMMP request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RmmpPolicy {
    /// Granted at once. Default.
    #[default]
    Grant,
    /// Denied.
    Deny,
    /// Left pending (the operator never answers).
    Pending,
}

/// The simulated controller.
#[derive(Debug, Clone)]
pub struct Controller {
    /// Injected faults, checked in order; the first that fires wins.
    pub faults: Vec<FaultRule>,
    rng: rand_xoshiro::Xoshiro256PlusPlus,
    /// The robot's kinematics (IRB 4400/60).
    arm: Arm,
    /// Joint angles, radians; the flange pose follows from them.
    joints: Joints,
    /// The robot base in the world frame (`MOC/ROBOT base_frame`); the
    /// identity, as in most single-robot cells, unless configured.
    pub world_from_base: Iso3,
    /// Operating mode.
    pub opmode: OpMode,
    /// Motors on.
    pub motors_on: bool,
    /// RAPID running.
    pub running: bool,
    /// Speed override, percent (0..=100).
    pub speed_ratio: u8,
    /// Mastership per domain (`rapid`, `motion`, `cfg`).
    pub mastership: BTreeMap<String, Holder>,
    /// Sessions holding RMMP (manual mode write privilege).
    pub rmmp: Vec<SessionId>,
    system_name: String,
    /// Upper-case module name → (parsed module, current source text, change count).
    modules: BTreeMap<String, (Module, String, u32)>,
    /// The file service: upper-case controller path (`$HOME/X.MOD`) → (path as given, bytes).
    files: BTreeMap<String, (String, Vec<u8>)>,
    /// Directories below the roots (`$HOME`, `$TEMP`, `$RAMDISK`, always
    /// present): upper-cased key → the name as created.
    dirs: BTreeMap<String, String>,
    /// How the simulated FlexPendant answers RMMP requests.
    pub rmmp_policy: RmmpPolicy,
    rmmp_requests: BTreeMap<SessionId, &'static str>,
    /// Changes since the last `take_events` (PERS data values, signals).
    events: Vec<Change>,
    /// The I/O system ([`super::io`]).
    signals: Vec<Signal>,
    /// Event log domain 0 (rws.md §8).
    elog: Vec<ElogEntry>,
    symbols: Vec<Symbol>,
    /// Applied writes per symbol (upper-case name): lets a test prove a
    /// write was applied exactly once or not at all.
    writes: BTreeMap<String, u32>,
    /// [`Fault::StoreAltered`] armed for the next data write.
    alter_next_write: bool,
}

/// Controller return codes used here (rws.md §10.3).
pub mod code {
    /// Generic failure / not found.
    pub const FAIL: i64 = -1073414146;
    /// Invalid argument.
    pub const INVALIDARG: i64 = -1073445879;
    /// Mastership held by another client.
    pub const RESOURCE_HELD: i64 = -1073445862;
    /// Rejected (no RMMP).
    pub const REJECT: i64 = -1073445881;
    /// Unknown symbol.
    pub const NO_SUCH_SYMBOL: i64 = -1073442816;
    /// Resource not held.
    pub const RESOURCE_NOT_HELD: i64 = -1073445880;
    /// Unknown mechanical unit.
    pub const NO_SUCH_MECHUNIT: i64 = -1073436668;
    /// Tool error.
    pub const TOOL_ERROR: i64 = -1073436672;
}

const SYSTEM_MODULE: &str = "MODULE BASE(SYSMODULE)\n  PERS tooldata tool0:=[TRUE,[[0,0,0],[1,0,0,0]],[0.001,[0,0,0.001],[1,0,0,0],0,0,0]];\n  PERS wobjdata wobj0:=[FALSE,TRUE,\"\",[[0,0,0],[1,0,0,0]],[[0,0,0],[1,0,0,0]]];\n  PERS loaddata load0:=[0.001,[0,0,0.001],[1,0,0,0],0,0,0];\nENDMODULE\n";

pub(super) fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn json_escape(s: &str) -> String {
    serde_json::to_string(s).expect("strings serialise")
}

/// Numbers as the controller prints them (~7 significant digits, rws.md §1.3).
fn num(x: f64) -> String {
    format_sig(x, 7)
}

impl Controller {
    /// An IRB4400 cell at the thesis' measurement pose (Appendix D), AUTO,
    /// motors on, RAPID stopped, with `modules` loaded into `T_ROB1`.
    ///
    /// # Errors
    /// A module that does not parse (the message names it).
    pub fn new(system_name: &str, modules: &[&str]) -> Result<Self, String> {
        let mut c = Self {
            faults: Vec::new(),
            rng: <rand_xoshiro::Xoshiro256PlusPlus as rand::SeedableRng>::seed_from_u64(0),
            arm: Arm::irb4400_60(),
            joints: [0.0; 6],
            world_from_base: Iso3::identity(),
            opmode: OpMode::Auto,
            motors_on: true,
            running: false,
            speed_ratio: 100,
            mastership: BTreeMap::new(),
            rmmp: Vec::new(),
            system_name: system_name.into(),
            modules: BTreeMap::new(),
            files: BTreeMap::new(),
            dirs: BTreeMap::new(),
            rmmp_policy: RmmpPolicy::Grant,
            rmmp_requests: BTreeMap::new(),
            events: Vec::new(),
            signals: super::io::default_signals(),
            elog: Vec::new(),
            symbols: Vec::new(),
            writes: BTreeMap::new(),
            alter_next_write: false,
        };
        c.load_module(SYSTEM_MODULE)?;
        for m in modules {
            c.load_module(m)?;
        }
        let thesis = PoseXyzEulerDeg { xyz_mm: [1150.8, 28.7, 1324.9], ezyx_deg: [0.0, 90.0, 0.0] };
        c.move_flange_to(&thesis.to_iso()).map_err(|e| format!("the thesis pose: {e}"))?;
        Ok(c)
    }

    /// tool0 in the base frame, from the joints through the IRB 4400/60
    /// kinematics ([`crate::kinematics`]).
    #[must_use]
    pub fn base_from_flange(&self) -> Iso3 {
        self.arm.base_from_flange(&self.joints)
    }

    /// The joint angles, radians.
    #[must_use]
    pub fn joints(&self) -> Joints {
        self.joints
    }

    /// Put the robot at joint angles `q` (radians), as a finished move would.
    ///
    /// # Errors
    /// An angle outside the working range, or not finite.
    pub fn set_joints(&mut self, q: Joints) -> Result<(), KinematicsError> {
        self.arm.check_limits(&q)?;
        self.joints = q;
        Ok(())
    }

    /// Move tool0 to `base_from_flange`, choosing the joint solution nearest
    /// to the current joints (what a linear move ends in); returns it.
    ///
    /// # Errors
    /// Out of reach or outside the working range.
    pub fn move_flange_to(&mut self, base_from_flange: &Iso3) -> Result<Joints, KinematicsError> {
        let q = self.arm.nearest(base_from_flange, &self.joints)?;
        self.joints = q;
        Ok(q)
    }

    /// Parse and load a module (replacing one of the same name).
    ///
    /// # Errors
    /// RAPID syntax errors, with line and column.
    pub fn load_module(&mut self, text: &str) -> Result<String, String> {
        let m = parse_module(text).map_err(|e| format!("module does not parse: {e}"))?;
        let name = m.name.clone();
        self.symbols.retain(|s| !s.module.eq_ignore_ascii_case(&name));
        for d in &m.declarations {
            let value = d.value_span.map(|(s, e)| text[s..e].to_string()).unwrap_or_default();
            self.symbols.push(Symbol {
                module: name.clone(),
                name: d.name.clone(),
                type_name: d.type_name.to_ascii_lowercase(),
                kind: d.kind,
                value,
            });
        }
        let count = self.modules.get(&name.to_ascii_uppercase()).map(|m| m.2 + 1).unwrap_or(0);
        self.modules.insert(name.to_ascii_uppercase(), (m, text.to_string(), count));
        Ok(name)
    }

    /// The current value of a symbol (for tests and the cell service).
    #[must_use]
    pub fn symbol(&self, name: &str) -> Option<&str> {
        self.symbols.iter().find(|s| s.name.eq_ignore_ascii_case(name)).map(|s| s.value.as_str())
    }

    /// The tooldata it holds: `(module, name, declaration keywords, value)`,
    /// for `virtual-controller --list-tools`.
    #[must_use]
    pub fn tools(&self) -> Vec<(String, String, &'static str, String)> {
        self.symbols
            .iter()
            .filter(|s| s.type_name == "tooldata")
            .map(|s| (s.module.clone(), s.name.clone(), s.kind.keywords(), s.value.clone()))
            .collect()
    }

    /// How many writes to the data symbol `name` were applied (any case).
    #[must_use]
    pub fn writes_of(&self, name: &str) -> u32 {
        self.writes.get(&name.to_ascii_uppercase()).copied().unwrap_or(0)
    }

    /// Arm [`Fault::StoreAltered`]: the next data write stores an altered value.
    pub fn alter_next_write(&mut self) {
        self.alter_next_write = true;
    }

    /// The saved text of a module as a save or `set-syncpers` would write it
    /// now: the module's source with every PERS value replaced by its current
    /// value.
    #[must_use]
    pub fn synced_module_text(&self, name: &str) -> Option<String> {
        let (m, text, _) = self.modules.get(&name.to_ascii_uppercase())?;
        let mut edits: Vec<(usize, usize, String)> = m
            .declarations
            .iter()
            .filter(|d| d.kind.usable_as_motion_tool() && !d.array)
            .filter_map(|d| {
                let (s, e) = d.value_span?;
                let v = self.symbols.iter().find(|x| {
                    x.module.eq_ignore_ascii_case(&m.name) && x.name.eq_ignore_ascii_case(&d.name)
                })?;
                Some((s, e, v.value.clone()))
            })
            .collect();
        edits.sort_by_key(|e| std::cmp::Reverse(e.0));
        let mut new = text.clone();
        for (s, e, v) in edits {
            new.replace_range(s..e, &v);
        }
        Some(new)
    }

    /// Log an event; `args` fill `arg1..argN` and the `{n}` of the texts.
    fn log_event(&mut self, req: &Request, msgtype: u8, code: i64, title: &str, desc: &str) {
        let (conseqs, causes, actions) = match code {
            10011 => ("The robot can be moved.", "", ""),
            10052 => ("The program runs from the program pointer.", "", ""),
            10053 => (
                "The program stops; the robot stands still.",
                "A stop request or the end of the program.",
                "Start the program again when ready.",
            ),
            _ => (
                "The new value is used from the next instruction that reads it.",
                "A remote client (RWS) wrote the value.",
                "Check the value if the write was not expected.",
            ),
        };
        let seq = self.elog.last().map(|e| e.seq + 1).unwrap_or(1);
        self.elog.push(ElogEntry {
            seq,
            msgtype,
            code,
            tstamp: req.now.clone(),
            title: title.into(),
            desc: desc.into(),
            conseqs: conseqs.into(),
            causes: causes.into(),
            actions: actions.into(),
            args: vec![desc.to_string()],
        });
        if self.elog.len() > 1000 {
            self.elog.remove(0);
        }
    }

    fn elog_fields(e: &ElogEntry, lang: bool) -> Vec<(&'static str, String)> {
        const ARGS: [&str; 9] = ["arg1", "arg2", "arg3", "arg4", "arg5", "arg6", "arg7", "arg8", "arg9"];
        let mut f = vec![
            ("msgtype", e.msgtype.to_string()),
            ("code", e.code.to_string()),
            ("src-name", "RAPID".to_string()),
            ("tstamp", e.tstamp.clone()),
            ("argc", e.args.len().min(ARGS.len()).to_string()),
        ];
        for (k, a) in e.args.iter().take(ARGS.len()).enumerate() {
            f.push((ARGS[k], a.clone()));
        }
        if lang {
            f.extend([
                ("title", e.title.clone()),
                ("desc", e.desc.clone()),
                ("conseqs", e.conseqs.clone()),
                ("causes", e.causes.clone()),
                ("actions", e.actions.clone()),
            ]);
        }
        f
    }

    fn elog_list(&self, req: &Request) -> Response {
        let limit = req.query("limit").and_then(|l| l.parse::<usize>().ok()).unwrap_or(50);
        let fifo = req.query("order") == Some("fifo");
        let lang = req.query("lang").is_some();
        let mut entries: Vec<&ElogEntry> = self.elog.iter().collect();
        if !fifo {
            entries.reverse();
        }
        let rows: Vec<(String, Vec<(&str, String)>)> = entries
            .iter()
            .take(limit)
            .map(|e| (format!("/rw/elog/0/{}", e.seq), Self::elog_fields(e, lang)))
            .collect();
        let li: Vec<LiItem<'_>> =
            rows.iter().map(|(t, f)| ("elog-message-li", t.as_str(), f.clone())).collect();
        self.state(req, "elog", &li)
    }

    /// `GET /rw/elog/0/{seq}`: one message (`elog-message`).
    fn elog_message(&self, req: &Request, seq: &str) -> Response {
        match seq.parse::<u32>().ok().and_then(|n| self.elog.iter().find(|e| e.seq == n)) {
            Some(e) => {
                let title = format!("/rw/elog/0/{}", e.seq);
                self.state(
                    req,
                    "elog",
                    &[("elog-message", &title, Self::elog_fields(e, req.query("lang").is_some()))],
                )
            }
            None => self.error(req, 404, code::FAIL, &format!("rws_elog.cpp[88] no message {seq}")),
        }
    }

    /// Changes since the last call, for subscriptions.
    pub fn take_events(&mut self) -> Vec<Change> {
        std::mem::take(&mut self.events)
    }

    /// Turn the key switch: a new operating mode stops RAPID and switches
    /// the motors off, as on an IRC5; subscribers are told of each change.
    pub fn set_opmode(&mut self, mode: OpMode) {
        if self.opmode == mode {
            return;
        }
        self.opmode = mode;
        self.events.push(Change::OpMode { mode: mode.as_str().into() });
        if self.running {
            self.running = false;
            self.events.push(Change::Execution { state: "stopped".into() });
        }
        if self.motors_on {
            self.motors_on = false;
            self.events.push(Change::CtrlState { state: "motoroff".into() });
        }
    }

    /// Set an input signal as the process would (the tool changer's
    /// sensors); subscribers are told.
    ///
    /// # Errors
    /// No such signal, or a value out of its range.
    pub fn set_input(&mut self, path: &str, value: u64) -> Result<(), String> {
        let i = self
            .signals
            .iter()
            .position(|s| s.path().eq_ignore_ascii_case(path))
            .ok_or_else(|| format!("no signal {path}"))?;
        if value > self.signals[i].kind.max() {
            return Err(format!("{value} is out of range for {}", self.signals[i].name));
        }
        self.write_signal(i, value);
        Ok(())
    }

    /// Reseed the fault generator (faults are deterministic under a seed).
    pub fn seed_faults(&mut self, seed: u64) {
        self.rng = <rand_xoshiro::Xoshiro256PlusPlus as rand::SeedableRng>::seed_from_u64(seed);
    }

    /// The fault, if any, for a request with this method and path.
    pub fn take_fault(&mut self, method: Method, path: &str) -> Option<Fault> {
        for i in 0..self.faults.len() {
            let r = &self.faults[i];
            if r.remaining == Some(0)
                || !path.contains(&r.path_contains)
                || r.method.is_some_and(|m| m != method)
            {
                continue;
            }
            let p = r.probability;
            if p < 1.0 && rand::Rng::gen::<f64>(&mut self.rng) >= p {
                continue;
            }
            let r = &mut self.faults[i];
            if let Some(n) = r.remaining.as_mut() {
                *n -= 1;
            }
            return Some(r.fault);
        }
        None
    }

    /// A session ended (logout or expiry): it loses mastership and RMMP.
    pub fn end_session(&mut self, session: SessionId) {
        self.mastership.retain(|_, h| *h != Holder::Session(session));
        self.rmmp.retain(|s| *s != session);
    }

    /// Handle one authenticated request.
    pub fn handle(&mut self, req: &Request) -> Response {
        let parts: Vec<&str> = req.path.trim_end_matches('/').split('/').filter(|p| !p.is_empty()).collect();
        let action = req.query("action");
        match (req.method, parts.as_slice(), action) {
            (Method::Get, ["rw", "system"], None) => self.system(req),
            (Method::Get, ["ctrl"], None) => self.state(
                req,
                "ctrl",
                &[(
                    "ctrl-identity-info-li",
                    "ctrl",
                    vec![
                        ("ctrl-name", self.system_name.clone()),
                        ("ctrl-type", "Virtual Controller".into()),
                        ("ctrl-id", "toolcal-vc".into()),
                    ],
                )],
            ),
            (Method::Get, ["rw", "panel", "speedratio"], None) => self.state(
                req,
                "panel",
                &[("pnl-speedratio", "speedratio", vec![("speedratio", self.speed_ratio.to_string())])],
            ),
            (Method::Post, ["rw", "panel", "speedratio"], Some("setspeedratio")) => self.set_speed_ratio(req),
            (Method::Post, ["rw", "panel", "ctrlstate"], Some("setctrlstate")) => self.set_ctrl_state(req),
            (Method::Post, ["rw", "rapid", "execution"], Some(a @ ("start" | "stop" | "resetpp"))) => {
                self.execution_action(req, a)
            }
            (Method::Get, ["rw", "rapid", "tasks"], None) => {
                let exc = if self.running { "star" } else { "stop" };
                self.state(
                    req,
                    "rapid",
                    &[(
                        "rap-task-li",
                        "T_ROB1",
                        vec![
                            ("name", "T_ROB1".into()),
                            ("type", "norm".into()),
                            ("taskstate", "link".into()),
                            ("excstate", exc.into()),
                            ("active", "On".into()),
                            ("motiontask", "TRUE".into()),
                        ],
                    )],
                )
            }
            (Method::Get, ["rw", "motionsystem", "mechunits", unit], None) => self.mechunit(req, unit),
            (Method::Get, ["rw", "iosystem", "signals", rest @ ..], None) => self.signal(req, rest),
            (Method::Post, ["rw", "iosystem", "signals", rest @ ..], Some("set")) => {
                self.set_signal(req, rest)
            }
            (Method::Get, ["rw", "panel", "ctrlstate"], None) => {
                let s = if self.motors_on { "motoron" } else { "motoroff" };
                self.state(req, "panel", &[("pnl-ctrlstate", "ctrlstate", vec![("ctrlstate", s.into())])])
            }
            (Method::Get, ["rw", "panel", "opmode"], None) => {
                let m = self.opmode.as_str();
                self.state(req, "panel", &[("pnl-opmode", "opmode", vec![("opmode", m.into())])])
            }
            (Method::Get, ["rw", "rapid", "execution"], None) => {
                let s = if self.running { "running" } else { "stopped" };
                self.state(
                    req,
                    "rapid",
                    &[(
                        "rap-execution",
                        "execution",
                        vec![("ctrlexecstate", s.into()), ("cycle", "forever".into())],
                    )],
                )
            }
            (Method::Get, ["rw", "motionsystem", "mechunits", unit, "robtarget"], None) => {
                self.robtarget(req, unit)
            }
            (Method::Get, ["rw", "motionsystem", "mechunits", unit, "jointtarget"], None) => {
                self.jointtarget(req, unit)
            }
            (Method::Get, ["rw", "mastership", domain], None) => self.mastership_state(req, domain),
            (Method::Post, ["rw", "mastership", domain], Some(a @ ("request" | "release"))) => {
                self.mastership_action(req, domain, a)
            }
            (Method::Get, ["rw", "rapid", "symbol", "properties", "RAPID", rest @ ..], None) => {
                self.properties(req, rest)
            }
            (Method::Get, ["rw", "rapid", "modules"], None) => self.module_list(req),
            (Method::Get, ["rw", "rapid", "modules", m], None) => self.module_text(req, m),
            (Method::Post, ["rw", "rapid", "modules", m], Some("set-syncpers")) => self.set_syncpers(req, m),
            (Method::Post, ["rw", "rapid", "modules", m], Some("save")) => self.save_module(req, m),
            (Method::Post, ["rw", "rapid", "tasks", "T_ROB1"], Some("loadmod")) => self.loadmod(req),
            (Method::Post, ["rw", "rapid", "tasks", "T_ROB1"], Some("unloadmod")) => self.unloadmod(req),
            (Method::Put, ["fileservice", rest @ ..], None) => self.upload(req, rest),
            (Method::Get, ["fileservice", rest @ ..], None) => self.download(req, rest),
            (Method::Post, ["fileservice", rest @ ..], None) => self.file_action(req, rest),
            (Method::Delete, ["fileservice", rest @ ..], None) => self.delete_file(req, rest),
            (Method::Post, ["users", "rmmp"], None) => self.rmmp_request(req),
            (Method::Get, ["rw", "elog", "0"], None) => self.elog_list(req),
            (Method::Get, ["rw", "elog", "0", seq], None) => self.elog_message(req, seq),
            (Method::Post, ["rw", "rapid", "tasks", "T_ROB1", "motion", "calib"], _) => self.calib_tcp(req),
            (Method::Get, ["users", "rmmp", "poll"], None) => self.rmmp_poll(req),
            (m, ["rw", "rapid", "symbol", "data", "RAPID", rest @ ..], a) => {
                self.symbol_data(req, m, rest, a)
            }
            _ => self.error(
                req,
                404,
                code::FAIL,
                &format!("rws_resource.cpp[101] resource {} not found", req.path),
            ),
        }
    }

    fn render(&self, req: &Request, title: &str, items: &[LiItem<'_>]) -> String {
        if req.json() {
            // RWS 2.0 (HAL, rws.md §15): a resource's items in `state`, a
            // collection's (`…-li` items) in `_embedded.resources`, and a
            // success status.
            let collection = !items.is_empty() && items.iter().all(|(class, _, _)| class.ends_with("-li"));
            let mut s = match (req.rws2, collection) {
                (false, _) => format!(
                    "{{\"_links\":{{\"base\":{{\"href\":\"/rw/{}/\"}}}},\"_embedded\":{{\"_state\":[",
                    title
                ),
                (true, false) => format!(
                    "{{\"_links\":{{\"base\":{{\"href\":\"/rw/{}/\"}}}},\"status\":{{\"code\":294912}},\"state\":[",
                    title
                ),
                (true, true) => format!(
                    "{{\"_links\":{{\"base\":{{\"href\":\"/rw/{}/\"}}}},\"status\":{{\"code\":294912}},\"_embedded\":{{\"resources\":[",
                    title
                ),
            };
            for (k, (class, t, fields)) in items.iter().enumerate() {
                if k > 0 {
                    s.push(',');
                }
                s.push_str(&format!("{{\"_type\":{},\"_title\":{}", json_escape(class), json_escape(t)));
                for (f, v) in fields {
                    s.push_str(&format!(",{}:{}", json_escape(f), json_escape(v)));
                    // JSON clients read external axes without the underscore (rws.md §1.2).
                    if let Some(x) = f.strip_prefix("eax_") {
                        if *class == "ms-robtargets" {
                            s.push_str(&format!(",\"eax{x}\":{}", json_escape(v)));
                        }
                    }
                }
                s.push('}');
            }
            s.push_str(if req.rws2 && !collection { "]}" } else { "]}}" });
            s
        } else {
            let mut s = format!(
                "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<html xmlns=\"http://www.w3.org/1999/xhtml\">\n<head><title>{title}</title><base href=\"/rw/{title}/\"/></head>\n<body>\n<div class=\"state\">\n<a href=\"{}\" rel=\"self\"></a>\n<ul>\n",
                xml_escape(&req.path)
            );
            for (class, t, fields) in items {
                s.push_str(&format!("<li class=\"{}\" title=\"{}\">", xml_escape(class), xml_escape(t)));
                for (f, v) in fields {
                    s.push_str(&format!("<span class=\"{}\">{}</span>", xml_escape(f), xml_escape(v)));
                }
                s.push_str("</li>\n");
            }
            s.push_str("</ul>\n</div>\n</body>\n</html>\n");
            s
        }
    }

    fn state(&self, req: &Request, title: &str, items: &[LiItem<'_>]) -> Response {
        Response { status: 200, content_type: self.ctype(req), body: self.render(req, title, items) }
    }

    fn ctype(&self, req: &Request) -> &'static str {
        match (req.rws2, req.json()) {
            (false, true) => "application/json",
            (false, false) => "application/xhtml+xml;charset=utf-8",
            (true, true) => "application/hal+json;v=2.0",
            (true, false) => "application/xhtml+xml;v=2.0",
        }
    }

    fn no_content(&self, req: &Request) -> Response {
        Response { status: 204, content_type: self.ctype(req), body: String::new() }
    }

    /// An error body (`div.status` or `_embedded.status`, rws.md §10.1).
    #[must_use]
    pub fn error(&self, req: &Request, status: u16, code: i64, msg: &str) -> Response {
        let msg = format!("{msg} code:{code} icode:-1");
        let body = if req.json() && req.rws2 {
            format!("{{\"status\":{{\"code\":{code},\"msg\":{}}}}}", json_escape(&msg))
        } else if req.json() {
            format!("{{\"_links\":{{\"base\":{{\"href\":\"\"}}}},\"_embedded\":{{\"status\":{{\"code\":{code},\"msg\":{}}}}}}}", json_escape(&msg))
        } else {
            format!(
                "<html xmlns=\"http://www.w3.org/1999/xhtml\"><head><title>rw</title><base href=\"\"/></head><body><div class=\"status\"><span class=\"code\">{code}</span><span class=\"msg\">{}</span></div></body></html>",
                xml_escape(&msg)
            )
        };
        Response { status, content_type: self.ctype(req), body }
    }

    fn system(&self, req: &Request) -> Response {
        self.state(
            req,
            "system",
            &[(
                "sys-system-li",
                "system",
                vec![
                    ("major", "6".into()),
                    ("minor", "15".into()),
                    ("build", "0".into()),
                    ("name", self.system_name.clone()),
                    ("rwversion", "6.15.0".into()),
                    ("rwversionname", "6.15.00.00 (toolcal virtual controller)".into()),
                    ("sysid", "{toolcal-vc}".into()),
                ],
            )],
        )
    }

    /// The current value of the data `name` of record type `R` (tooldata, wobjdata).
    fn record<R: Record>(&self, name: &str) -> Option<R> {
        let s = self.symbols.iter().find(|s| s.name.eq_ignore_ascii_case(name) && s.type_name == R::TYPE)?;
        R::parse(&s.value).ok()
    }

    /// The cell has one mechanical unit, `ROB_1`.
    fn check_mechunit(&self, req: &Request, unit: &str) -> Option<Response> {
        (unit != "ROB_1").then(|| {
            self.error(
                req,
                400,
                code::NO_SUCH_MECHUNIT,
                &format!("rws_motion.cpp[88] no mechanical unit {unit}"),
            )
        })
    }

    /// The signal at `network/device/name`, or by bare name when `bare` is
    /// allowed (RW 6 accepts a bare name on GET, not on set; rws.md §7.4).
    fn find_signal(&self, parts: &[&str], bare: bool) -> Option<usize> {
        let eq = |a: &str, b: &str| a.eq_ignore_ascii_case(b);
        self.signals.iter().position(|s| match parts {
            [n, d, name] => eq(n, &s.network) && eq(d, &s.device) && eq(name, &s.name),
            [name] if bare => eq(name, &s.name),
            _ => false,
        })
    }

    fn no_signal(&self, req: &Request, parts: &[&str]) -> Response {
        self.error(req, 400, -1073445865, &format!("rws_iosystem.cpp[40] no signal {}", parts.join("/")))
    }

    /// `GET /rw/iosystem/signals/{network}/{device}/{signal}` → `ios-signal`.
    fn signal(&self, req: &Request, parts: &[&str]) -> Response {
        let Some(i) = self.find_signal(parts, true) else { return self.no_signal(req, parts) };
        let s = &self.signals[i];
        let fields = vec![
            ("name", s.name.clone()),
            ("type", s.kind.as_str().into()),
            ("category", String::new()),
            ("lvalue", s.value.to_string()),
            ("lstate", "not simulated".into()),
            ("unitnm", s.device.clone()),
            ("phstate", "valid".into()),
            ("pvalue", s.value.to_string()),
        ];
        self.state(req, "iosystem", &[("ios-signal", &s.path(), fields)])
    }

    /// `POST …/{network}/{device}/{signal}?action=set`, `lvalue=N`: outputs
    /// only, in range; subscribers are told.
    fn set_signal(&mut self, req: &Request, parts: &[&str]) -> Response {
        let Some(i) = self.find_signal(parts, false) else { return self.no_signal(req, parts) };
        if !self.signals[i].kind.is_output() {
            let msg = format!("rws_iosystem.cpp[52] {} is an input", self.signals[i].name);
            return self.error(req, 400, code::REJECT, &msg);
        }
        let value = match self.signals[i].parse_value(req.form("lvalue").unwrap_or("")) {
            Ok(v) => v,
            Err(e) => return self.error(req, 400, code::INVALIDARG, &format!("rws_iosystem.cpp[55] {e}")),
        };
        self.write_signal(i, value);
        self.no_content(req)
    }

    /// `POST /rw/panel/ctrlstate?action=setctrlstate`, `ctrl-state=motoron|motoroff`
    /// (rws.md §7.1). Remote motors-on needs AUTO (in manual the enabling
    /// device is the operator's); motors off stops RAPID.
    fn set_ctrl_state(&mut self, req: &Request) -> Response {
        let on = match req.form("ctrl-state") {
            Some("motoron") => true,
            Some("motoroff") => false,
            other => {
                let msg = format!(
                    "rws_panel.cpp[40] ctrl-state {:?} is not motoron or motoroff",
                    other.unwrap_or("")
                );
                return self.error(req, 400, code::INVALIDARG, &msg);
            }
        };
        if on && self.opmode != OpMode::Auto {
            return self.error(req, 400, code::REJECT, "rws_panel.cpp[44] motors on needs AUTO");
        }
        if self.motors_on != on {
            self.motors_on = on;
            let state = if on { "motoron" } else { "motoroff" };
            self.events.push(Change::CtrlState { state: state.into() });
            self.log_event(req, 1, 10011, "Motors state", state);
        }
        if !on && self.running {
            self.running = false;
            self.events.push(Change::Execution { state: "stopped".into() });
        }
        self.no_content(req)
    }

    /// `POST /rw/rapid/execution?action=start|stop|resetpp` (rws.md §7.2):
    /// start needs every documented field, AUTO, motors on, RAPID stopped and
    /// the RAPID mastership free or ours; a wrong state is
    /// `SYS_CTRL_E_EXEC_STATE`.
    fn execution_action(&mut self, req: &Request, action: &str) -> Response {
        const EXEC_STATE: i64 = -1073442809;
        if let Some(r) = self.write_allowed(req) {
            return r;
        }
        match action {
            "start" => {
                let fields = ["regain", "execmode", "cycle", "condition", "stopatbp", "alltaskbytsp"];
                if let Some(missing) = fields.iter().find(|f| req.form(f).is_none()) {
                    return self.error(
                        req,
                        400,
                        code::INVALIDARG,
                        &format!("rws_execution.cpp[60] no {missing}"),
                    );
                }
                if self.opmode != OpMode::Auto || !self.motors_on || self.running {
                    let why = if self.running { "already running" } else { "needs AUTO and motors on" };
                    return self.error(req, 400, EXEC_STATE, &format!("rws_execution.cpp[70] start: {why}"));
                }
                self.running = true;
                self.events.push(Change::Execution { state: "running".into() });
                self.log_event(req, 1, 10052, "Program started", "T_ROB1");
            }
            "stop" => {
                if self.running {
                    self.running = false;
                    self.events.push(Change::Execution { state: "stopped".into() });
                    self.log_event(req, 1, 10053, "Program stopped", "T_ROB1");
                }
            }
            _ => {
                if self.running {
                    return self.error(req, 400, EXEC_STATE, "rws_execution.cpp[80] resetpp while running");
                }
            }
        }
        self.no_content(req)
    }

    /// Set signal `i`; subscribers hear of a change, not of a rewrite.
    fn write_signal(&mut self, i: usize, value: u64) {
        let sig = &mut self.signals[i];
        if sig.value != value {
            sig.value = value;
            self.events.push(Change::Signal { path: sig.path(), value });
        }
    }

    /// `POST /rw/panel/speedratio?action=setspeedratio`, `speed-ratio=0..100`.
    fn set_speed_ratio(&mut self, req: &Request) -> Response {
        match req.form("speed-ratio").and_then(|v| v.parse::<u8>().ok()).filter(|v| *v <= 100) {
            Some(v) => {
                self.speed_ratio = v;
                self.no_content(req)
            }
            None => self.error(
                req,
                400,
                code::INVALIDARG,
                &format!(
                    "rws_panel.cpp[70] speed-ratio {:?} is not 0..100",
                    req.form("speed-ratio").unwrap_or("")
                ),
            ),
        }
    }

    /// `GET /rw/motionsystem/mechunits/{unit}?resource=static|dynamic` (rws.md §3.3).
    fn mechunit(&self, req: &Request, unit: &str) -> Response {
        if let Some(r) = self.check_mechunit(req, unit) {
            return r;
        }
        let fields: Vec<(&str, String)> = match req.query("resource") {
            Some("static") => vec![
                ("task-name", "T_ROB1".into()),
                ("is-integrated-unit", "".into()),
                ("has-integrated-unit", "".into()),
                ("type", "TCPRobot".into()),
                ("axes", "6".into()),
                ("axes-total", "6".into()),
            ],
            Some("dynamic") | None => vec![
                ("tool-name", "tool0".into()),
                ("wobj-name", "wobj0".into()),
                ("payload-name", "load0".into()),
                ("total-payload-name", "load0".into()),
                ("status", "Activated".into()),
                ("jog-mode", "Linear".into()),
                ("mode", "Activated".into()),
                ("coord-system", "Base".into()),
            ],
            Some(other) => {
                return self.error(
                    req,
                    400,
                    code::INVALIDARG,
                    &format!("rws_motion.cpp[60] resource {other:?}"),
                )
            }
        };
        self.state(req, "motionsystem", &[("ms-mechunit", "ROB_1", fields)])
    }

    fn robtarget(&self, req: &Request, unit: &str) -> Response {
        if let Some(r) = self.check_mechunit(req, unit) {
            return r;
        }
        let tool = req.query("tool").unwrap_or("tool0");
        let Some(t) = self.record::<ToolData>(tool) else {
            return self.error(
                req,
                400,
                code::TOOL_ERROR,
                &format!("rws_motion.cpp[95] unknown tool {tool}"),
            );
        };
        let wobj_name = req.query("wobj").unwrap_or("wobj0");
        let Some(w) = self.record::<WobjData>(wobj_name) else {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_motion.cpp[99] unknown wobj {wobj_name}"),
            );
        };
        if !t.robhold || w.robhold || !w.ufprog || !w.ufmec.is_empty() {
            // A stationary tool or a user frame moved by a mechanical unit
            // needs a second unit this cell does not have.
            return self.error(
                req,
                400,
                code::TOOL_ERROR,
                &format!("rws_motion.cpp[101] {tool} with {wobj_name}: only robot-held tools and fixed work objects are simulated"),
            );
        }
        let (Some(base_from_tcp), Some(world_from_wobj)) = (
            t.tframe.to_iso().map(|tf| self.base_from_flange() * tf),
            w.uframe.to_iso().zip(w.oframe.to_iso()).map(|(u, o)| u * o),
        ) else {
            return self.error(
                req,
                400,
                code::TOOL_ERROR,
                "rws_motion.cpp[104] tool or wobj orientation unusable",
            );
        };
        // `Word` is the documented spelling of World; `World` is a 400 as on
        // RW 6.16 (rws.md §3.1).
        let pose = match req.query("coordinate").unwrap_or("Base") {
            "Base" => base_from_tcp,
            "Word" => self.world_from_base * base_from_tcp,
            "Wobj" => world_from_wobj.inverse() * self.world_from_base * base_from_tcp,
            "Tool" => Iso3::identity(),
            other => {
                return self.error(
                    req,
                    400,
                    code::INVALIDARG,
                    &format!("rws_motion.cpp[110] invalid coordinate {other}"),
                )
            }
        };
        let q = AbbQuaternion::from_unit_quat(&pose.rotation).0;
        let p = pose.translation.vector;
        let mut fields: Vec<(&str, String)> = vec![("x", num(p.x)), ("y", num(p.y)), ("z", num(p.z))];
        for (k, n) in ["q1", "q2", "q3", "q4"].iter().enumerate() {
            fields.push((n, num(q[k])));
        }
        let cf = self.arm.confdata(&self.joints);
        for (k, n) in ["cf1", "cf4", "cf6", "cfx"].iter().enumerate() {
            fields.push((n, cf[k].to_string()));
        }
        for n in ["eax_a", "eax_b", "eax_c", "eax_d", "eax_e", "eax_f"] {
            fields.push((n, "9E+09".into()));
        }
        self.state(req, "motionsystem", &[("ms-robtargets", "ROB_1", fields)])
    }

    fn jointtarget(&self, req: &Request, unit: &str) -> Response {
        if let Some(r) = self.check_mechunit(req, unit) {
            return r;
        }
        let mut fields: Vec<(&str, String)> = Vec::new();
        for (k, n) in ["rax_1", "rax_2", "rax_3", "rax_4", "rax_5", "rax_6"].iter().enumerate() {
            fields.push((n, num(self.joints[k].to_degrees())));
        }
        for n in ["eax_a", "eax_b", "eax_c", "eax_d", "eax_e", "eax_f"] {
            fields.push((n, "9E+09".into()));
        }
        self.state(req, "motionsystem", &[("ms-jointtarget", "ROB_1", fields)])
    }

    fn domain_ok(domain: &str) -> bool {
        matches!(domain, "rapid" | "motion" | "cfg")
    }

    fn mastership_state(&self, req: &Request, domain: &str) -> Response {
        if !Self::domain_ok(domain) {
            return self.error(req, 404, code::FAIL, &format!("rws_mastership.cpp[40] no domain {domain}"));
        }
        let (m, me) = match self.mastership.get(domain) {
            None => ("nomaster", false),
            Some(Holder::Pendant) => ("local", false),
            Some(Holder::Session(s)) => ("remote", *s == req.session),
        };
        self.state(
            req,
            "mastership",
            &[(
                "msh-resource",
                domain,
                vec![
                    ("uid", "1".into()),
                    ("location", String::new()),
                    ("alias", String::new()),
                    ("application", "RobAPI2-Client".into()),
                    ("mastership", m.into()),
                    ("mastershipheldbyme", if me { "TRUE" } else { "FALSE" }.into()),
                ],
            )],
        )
    }

    fn mastership_action(&mut self, req: &Request, domain: &str, action: &str) -> Response {
        if !Self::domain_ok(domain) {
            return self.error(req, 404, code::FAIL, &format!("rws_mastership.cpp[40] no domain {domain}"));
        }
        let me = Holder::Session(req.session);
        match (action, self.mastership.get(domain).copied()) {
            ("request", Some(h)) if h != me => self.error(
                req,
                403,
                code::RESOURCE_HELD,
                "rws_mastership.cpp[77] mastership held by another client",
            ),
            ("request", _) if self.opmode == OpMode::Manr && !self.rmmp.contains(&req.session) => {
                self.error(req, 403, code::REJECT, "rws_mastership.cpp[81] manual mode: request RMMP first")
            }
            ("request", _) => {
                self.mastership.insert(domain.into(), me);
                self.no_content(req)
            }
            ("release", Some(h)) if h == me => {
                self.mastership.remove(domain);
                self.no_content(req)
            }
            _ => self.error(req, 400, code::RESOURCE_NOT_HELD, "rws_mastership.cpp[95] mastership not held"),
        }
    }

    fn find_symbol(&self, path: &[&str]) -> Option<usize> {
        // [task, symbol] or [task, module, symbol]; an optional ";value" suffix.
        let strip = |s: &str| s.split(';').next().unwrap_or("").to_string();
        let (task, module, name) = match path {
            [t, s] => (strip(t), None, strip(s)),
            [t, m, s] => (strip(t), Some(strip(m)), strip(s)),
            _ => return None,
        };
        if !task.eq_ignore_ascii_case("T_ROB1") {
            return None;
        }
        self.symbols.iter().position(|s| {
            s.name.eq_ignore_ascii_case(&name)
                && module.as_deref().is_none_or(|m| s.module.eq_ignore_ascii_case(m))
        })
    }

    fn symbol_data(
        &mut self,
        req: &Request,
        method: Method,
        path: &[&str],
        action: Option<&str>,
    ) -> Response {
        let Some(i) = self.find_symbol(path) else {
            return self.error(
                req,
                404,
                code::NO_SUCH_SYMBOL,
                &format!("rws_resource_rapid_symbol_data.cpp[210] no symbol {}", path.join("/")),
            );
        };
        match (method, action) {
            (Method::Get, None) => {
                let s = &self.symbols[i];
                let title = format!("RAPID/T_ROB1/{}/{}", s.module, s.name);
                self.state(req, "rapid", &[("rap-data", &title, vec![("value", s.value.clone())])])
            }
            (Method::Post, Some("set")) => self.set_symbol(req, i),
            _ => self.error(
                req,
                400,
                code::INVALIDARG,
                "rws_resource_rapid_symbol_data.cpp[300] unsupported action",
            ),
        }
    }

    /// Writes need RAPID mastership (implicit in AUTO when free) and, in
    /// manual mode, RMMP (rws.md §4.5).
    fn write_allowed(&self, req: &Request) -> Option<Response> {
        if let Some(h) = self.mastership.get("rapid") {
            if *h != Holder::Session(req.session) {
                return Some(self.error(
                    req,
                    403,
                    code::RESOURCE_HELD,
                    "rws_component_rapid.cpp[426] mastership held by another client",
                ));
            }
        }
        if self.opmode == OpMode::Manr && !self.rmmp.contains(&req.session) {
            return Some(self.error(
                req,
                403,
                code::REJECT,
                "rws_component_rapid.cpp[430] manual mode without RMMP",
            ));
        }
        None
    }

    fn properties(&self, req: &Request, path: &[&str]) -> Response {
        let Some(i) = self.find_symbol(path) else {
            return self.error(
                req,
                404,
                code::NO_SUCH_SYMBOL,
                &format!("rws_symbol_properties.cpp[77] no symbol {}", path.join("/")),
            );
        };
        let s = &self.symbols[i];
        let symtyp = match s.kind {
            DeclKind::Const => "con",
            DeclKind::Var => "var",
            _ => "per",
        };
        let ro = s.kind == DeclKind::Const || s.module.eq_ignore_ascii_case("BASE");
        let title = format!("RAPID/T_ROB1/{}/{}", s.module, s.name);
        self.state(
            req,
            "rapid",
            &[(
                "rap-sympropvar",
                &title,
                vec![
                    ("symburl", title.clone()),
                    ("symtyp", symtyp.into()),
                    ("named", "TRUE".into()),
                    ("dattyp", s.type_name.clone()),
                    ("ndim", "0".into()),
                    ("local", if s.kind == DeclKind::LocalPers { "TRUE" } else { "FALSE" }.into()),
                    ("ro", if ro { "TRUE" } else { "FALSE" }.into()),
                    ("taskvar", if s.kind == DeclKind::TaskPers { "TRUE" } else { "FALSE" }.into()),
                ],
            )],
        )
    }

    fn module_list(&self, req: &Request) -> Response {
        let items: Vec<(String, Vec<(&str, String)>)> = self
            .modules
            .values()
            .map(|(m, _, _)| {
                let kind = if m.attributes.iter().any(|a| a == "SYSMODULE") { "SysMod" } else { "ProgMod" };
                (format!("T_ROB1/{}", m.name), vec![("name", m.name.clone()), ("type", kind.to_string())])
            })
            .collect();
        let li: Vec<LiItem<'_>> =
            items.iter().map(|(t, f)| ("rap-module-info-li", t.as_str(), f.clone())).collect();
        self.state(req, "rapid", &li)
    }

    fn module_text(&self, req: &Request, name: &str) -> Response {
        match self.modules.get(&name.to_ascii_uppercase()) {
            Some((m, text, count)) => {
                let title = format!("T_ROB1/{}", m.name);
                self.state(
                    req,
                    "rapid",
                    &[(
                        "rap-module-text",
                        &title,
                        vec![("module-text", text.clone()), ("change-count", count.to_string())],
                    )],
                )
            }
            None => self.error(
                req,
                404,
                code::FAIL,
                &format!("rws_resource_rapid_module.cpp[120] no module {name}"),
            ),
        }
    }

    /// Copy the current PERS values into the module's text (rws.md §4.6).
    fn set_syncpers(&mut self, req: &Request, name: &str) -> Response {
        if let Some(r) = self.write_allowed(req) {
            return r;
        }
        let key = name.to_ascii_uppercase();
        let (Some(count), Some(new)) = (self.modules.get(&key).map(|m| m.2), self.synced_module_text(name))
        else {
            return self.error(
                req,
                400,
                code::NO_SUCH_SYMBOL,
                &format!("rws_resource_rapid_module.cpp[130] no module {name}"),
            );
        };
        match parse_module(&new) {
            Ok(parsed) => {
                self.modules.insert(key, (parsed, new, count + 1));
                self.no_content(req)
            }
            Err(e) => {
                self.error(req, 500, code::FAIL, &format!("set-syncpers produced an unreadable module: {e}"))
            }
        }
    }

    /// Save a module to the file service with its current PERS values
    /// (`?action=save`, fields `name` and `path`, rws.md §18; RWS 2.0's
    /// `…/modules/{m}/save` maps here). The loaded module is unchanged.
    fn save_module(&mut self, req: &Request, name: &str) -> Response {
        if let Some(r) = self.write_allowed(req) {
            return r;
        }
        let Some(text) = self.synced_module_text(name) else {
            return self.error(
                req,
                400,
                code::NO_SUCH_SYMBOL,
                &format!("rws_resource_rapid_module.cpp[140] no module {name}"),
            );
        };
        let file = req.form("name").map_or_else(|| format!("{name}.mod"), str::to_string);
        // RWS 2.0 spells the root `HOME`, RWS 1.0 `$HOME` (rws.md §18).
        let dir = req.form("path").unwrap_or("$HOME").trim_end_matches('/');
        let dir = match dir.strip_prefix("HOME") {
            Some(rest) if !dir.starts_with('$') => format!("$HOME{rest}"),
            _ => dir.to_string(),
        };
        let parts: Vec<String> =
            format!("{dir}/{file}").split('/').filter(|p| !p.is_empty()).map(String::from).collect();
        let refs: Vec<&str> = parts.iter().map(String::as_str).collect();
        let Some(key) = Self::file_key(&refs).filter(|_| Self::valid_name(&file)) else {
            return self.error(
                req,
                400,
                -1073438716,
                &format!("rws_fileservice.cpp[60] invalid path {dir}/{file}"),
            );
        };
        if !self.dir_exists(key.rsplit_once('/').map_or("", |(d, _)| d)) {
            return self.error(req, 404, -1073438713, &format!("rws_fileservice.cpp[64] no directory {dir}"));
        }
        self.files.insert(key, (refs.join("/"), text.into_bytes()));
        self.no_content(req)
    }

    fn file_key(parts: &[&str]) -> Option<String> {
        if parts.is_empty() || parts.iter().any(|p| *p == ".." || *p == ".") {
            return None;
        }
        let first = parts[0].to_ascii_uppercase();
        if !matches!(first.as_str(), "$HOME" | "$TEMP" | "$RAMDISK") {
            return None;
        }
        Some(
            std::iter::once(first)
                .chain(parts[1..].iter().map(|p| p.to_ascii_uppercase()))
                .collect::<Vec<_>>()
                .join("/"),
        )
    }

    fn upload(&mut self, req: &Request, parts: &[&str]) -> Response {
        let Some(key) = Self::file_key(parts) else {
            return self.error(
                req,
                400,
                -1073438716,
                &format!("rws_fileservice.cpp[60] invalid path {}", parts.join("/")),
            );
        };
        if !self.dir_exists(key.rsplit_once('/').map_or("", |(d, _)| d)) || self.dir_exists(&key) {
            return self.error(
                req,
                404,
                -1073438713,
                &format!("rws_fileservice.cpp[64] no directory for {}", parts.join("/")),
            );
        }
        let existed = self.files.insert(key, (parts.join("/"), req.body.clone())).is_some();
        Response {
            status: if existed { 200 } else { 201 },
            content_type: self.ctype(req),
            body: String::new(),
        }
    }

    /// A root or a created directory.
    fn dir_exists(&self, key: &str) -> bool {
        matches!(key, "$HOME" | "$TEMP" | "$RAMDISK") || self.dirs.contains_key(key)
    }

    /// `GET /fileservice/{dir}`: `fs-dir` and `fs-file` items (rws.md §7).
    fn list_dir(&self, req: &Request, key: &str) -> Response {
        let prefix = format!("{key}/");
        let child = |k: &str| k.strip_prefix(&prefix).is_some_and(|rest| !rest.contains('/'));
        let name = |shown: &str| shown.rsplit('/').next().unwrap_or(shown).to_string();
        let date = "2026-01-01 T 00:00:00".to_string();
        let mut items: Vec<LiItem<'_>> = Vec::new();
        let dir_names: Vec<String> =
            self.dirs.iter().filter(|(k, _)| child(k)).map(|(_, v)| name(v)).collect();
        let file_names: Vec<(String, usize)> =
            self.files.iter().filter(|(k, _)| child(k)).map(|(_, (v, b))| (name(v), b.len())).collect();
        for d in &dir_names {
            items.push((
                "fs-dir",
                d.as_str(),
                vec![("fs-cdate", date.clone()), ("fs-mdate", date.clone()), ("fs-readonly", "false".into())],
            ));
        }
        for (f, size) in &file_names {
            items.push((
                "fs-file",
                f.as_str(),
                vec![
                    ("fs-cdate", date.clone()),
                    ("fs-mdate", date.clone()),
                    ("fs-size", size.to_string()),
                    ("fs-readonly", "false".into()),
                ],
            ));
        }
        self.state(req, "fileservice", &items)
    }

    /// `POST /fileservice/{path}` with `fs-action` = `create`, `rename` or
    /// `copy` and `fs-newname` (rws.md §6.1).
    fn file_action(&mut self, req: &Request, parts: &[&str]) -> Response {
        match req.form("fs-action") {
            Some("create") => self.create_dir(req, parts),
            Some("rename") => self.move_or_copy(req, parts, false),
            Some("copy") => self.move_or_copy(req, parts, true),
            other => self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_fileservice.cpp[121] fs-action {other:?} is not create, rename or copy"),
            ),
        }
    }

    /// A file or directory name a controller accepts.
    fn valid_name(n: &str) -> bool {
        !n.is_empty()
            && n != "."
            && n != ".."
            && !n.starts_with('$')
            && !n.contains(['\\', ':', '*', '?', '"', '<', '>', '|'])
    }

    /// `fs-action=create&fs-newname=a/b`: creates the directory and any
    /// missing parents (201).
    fn create_dir(&mut self, req: &Request, parts: &[&str]) -> Response {
        let Some(parent) = Self::file_key(parts).filter(|k| self.dir_exists(k)) else {
            return self.error(
                req,
                404,
                -1073438713,
                &format!("rws_fileservice.cpp[120] no directory {}", parts.join("/")),
            );
        };
        let newname = req.form("fs-newname").unwrap_or("");
        let names: Vec<&str> = newname.split('/').collect();
        if newname.starts_with('/') || !names.iter().all(|n| Self::valid_name(n)) {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_fileservice.cpp[122] invalid directory name {newname:?}"),
            );
        }
        let mut key = parent;
        let mut shown = parts.join("/");
        for n in names {
            key = format!("{key}/{}", n.to_ascii_uppercase());
            shown = format!("{shown}/{n}");
            if self.files.contains_key(&key) {
                return self.error(
                    req,
                    409,
                    code::INVALIDARG,
                    &format!("rws_fileservice.cpp[123] {shown} is a file"),
                );
            }
            self.dirs.entry(key.clone()).or_insert_with(|| shown.clone());
        }
        Response { status: 201, content_type: self.ctype(req), body: String::new() }
    }

    /// `fs-action=rename|copy&fs-newname=N[&fs-overwrite=true]` on a file or
    /// a directory. `N` is a name in the same directory, or an absolute
    /// `/fileservice/...` path (a move). Rename answers 204 for a file and
    /// 200 for a directory, copy 204; an existing target is 409 unless a
    /// copy says `fs-overwrite=true` (file onto file only).
    fn move_or_copy(&mut self, req: &Request, parts: &[&str], copy: bool) -> Response {
        let what = if copy { "copy" } else { "rename" };
        let src = Self::file_key(parts);
        let is_dir = src.as_ref().is_some_and(|k| self.dirs.contains_key(k));
        let Some(src) = src.filter(|k| is_dir || self.files.contains_key(k)) else {
            let root = Self::file_key(parts).is_some_and(|k| self.dir_exists(&k));
            return if root {
                self.error(
                    req,
                    400,
                    code::INVALIDARG,
                    &format!("rws_fileservice.cpp[130] cannot {what} {}", parts.join("/")),
                )
            } else {
                self.error(
                    req,
                    404,
                    -1073438708,
                    &format!("rws_fileservice.cpp[131] no file {}", parts.join("/")),
                )
            };
        };
        let newname = req.form("fs-newname").unwrap_or("");
        let target_parts: Vec<String> = match newname.strip_prefix("/fileservice/") {
            Some(abs) => abs.split('/').map(str::to_string).collect(),
            None if Self::valid_name(newname) && !newname.contains('/') => {
                parts[..parts.len() - 1].iter().map(|p| p.to_string()).chain([newname.to_string()]).collect()
            }
            None => Vec::new(),
        };
        let target_refs: Vec<&str> = target_parts.iter().map(String::as_str).collect();
        let dst = Self::file_key(&target_refs)
            .filter(|_| target_refs.len() > 1 && Self::valid_name(target_refs[target_refs.len() - 1]));
        let Some(dst) = dst else {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_fileservice.cpp[132] invalid fs-newname {newname:?}"),
            );
        };
        if !self.dir_exists(dst.rsplit_once('/').map_or("", |(d, _)| d)) {
            return self.error(
                req,
                404,
                -1073438713,
                &format!("rws_fileservice.cpp[133] no directory for {newname}"),
            );
        }
        if dst == src || dst.starts_with(&format!("{src}/")) {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_fileservice.cpp[134] cannot {what} {} into itself", parts.join("/")),
            );
        }
        let overwrite = copy && !is_dir && req.form("fs-overwrite") == Some("true");
        let taken = self.dirs.contains_key(&dst) || (self.files.contains_key(&dst) && !overwrite);
        if taken {
            return self.error(
                req,
                409,
                code::INVALIDARG,
                &format!("rws_fileservice.cpp[135] {newname} exists"),
            );
        }
        let shown = target_parts.join("/");
        // Everything at or below `src`, re-keyed under `dst`.
        let below = format!("{src}/");
        let rekey = |k: &str| format!("{dst}{}", &k[src.len()..]);
        let reshow = |v: &str, old_len: usize| format!("{shown}{}", v.get(old_len..).unwrap_or(""));
        let old_shown_len = parts.join("/").len();
        let files: Vec<(String, (String, Vec<u8>))> = self
            .files
            .iter()
            .filter(|(k, _)| **k == src || k.starts_with(&below))
            .map(|(k, (v, b))| (rekey(k), (reshow(v, old_shown_len), b.clone())))
            .collect();
        let dirs: Vec<(String, String)> = self
            .dirs
            .iter()
            .filter(|(k, _)| **k == src || k.starts_with(&below))
            .map(|(k, v)| (rekey(k), reshow(v, old_shown_len)))
            .collect();
        if !copy {
            self.files.retain(|k, _| *k != src && !k.starts_with(&below));
            self.dirs.retain(|k, _| *k != src && !k.starts_with(&below));
        }
        self.files.extend(files);
        self.dirs.extend(dirs);
        let status = if is_dir && !copy { 200 } else { 204 };
        Response { status, content_type: self.ctype(req), body: String::new() }
    }

    /// The exact bytes of the file at a decoded `/fileservice/…` path
    /// (the response body is text; the HTTP shell serves these instead, so a
    /// binary file comes back unchanged).
    #[must_use]
    pub fn file_content(&self, path: &str) -> Option<&[u8]> {
        let parts: Vec<&str> = path.split('/').filter(|p| !p.is_empty()).collect();
        let rest = parts.strip_prefix(&["fileservice"])?;
        Self::file_key(rest).and_then(|k| self.files.get(&k)).map(|(_, b)| b.as_slice())
    }

    fn download(&self, req: &Request, parts: &[&str]) -> Response {
        if let Some(k) = Self::file_key(parts).filter(|k| self.dir_exists(k)) {
            return self.list_dir(req, &k);
        }
        match Self::file_key(parts).and_then(|k| self.files.get(&k)) {
            Some((_, bytes)) => Response {
                status: 200,
                content_type: "application/octet-stream",
                body: String::from_utf8_lossy(bytes).into_owned(),
            },
            None => self.error(
                req,
                404,
                -1073438708,
                &format!("rws_fileservice.cpp[80] no file {}", parts.join("/")),
            ),
        }
    }

    fn delete_file(&mut self, req: &Request, parts: &[&str]) -> Response {
        if let Some(k) = Self::file_key(parts).filter(|k| self.dirs.contains_key(k)) {
            // A directory goes with everything below it (rws.md §7).
            let below = format!("{k}/");
            self.dirs.retain(|d, _| *d != k && !d.starts_with(&below));
            self.files.retain(|f, _| !f.starts_with(&below));
            return self.no_content(req);
        }
        match Self::file_key(parts).and_then(|k| self.files.remove(&k)) {
            Some(_) => self.no_content(req),
            None => self.error(
                req,
                404,
                -1073438708,
                &format!("rws_fileservice.cpp[90] no file {}", parts.join("/")),
            ),
        }
    }

    fn loadmod(&mut self, req: &Request) -> Response {
        if let Some(r) = self.write_allowed(req) {
            return r;
        }
        if self.running {
            return self.error(req, 400, -1073442809, "rws_task.cpp[200] RAPID is running");
        }
        let path = req.form("modulepath").unwrap_or("");
        let parts: Vec<&str> = path.split('/').filter(|p| !p.is_empty()).collect();
        let Some((_, bytes)) = Self::file_key(&parts).and_then(|k| self.files.get(&k)).cloned() else {
            return self.error(req, 400, -1073438708, &format!("rws_task.cpp[210] no file {path}"));
        };
        // Controller files are Latin-1.
        let text: String = match String::from_utf8(bytes) {
            Ok(t) => t,
            Err(e) => e.into_bytes().iter().map(|b| *b as char).collect(),
        };
        let replace = req.form("replace").is_some_and(|r| r.eq_ignore_ascii_case("true"));
        match parse_module(&text) {
            Ok(m) if self.modules.contains_key(&m.name.to_ascii_uppercase()) && !replace => self.error(
                req,
                400,
                -1073442813,
                &format!("rws_task.cpp[220] module {} already loaded", m.name),
            ),
            Ok(_) => match self.load_module(&text) {
                Ok(_) => self.no_content(req),
                Err(e) => self.error(req, 400, code::FAIL, &e),
            },
            Err(e) => {
                self.error(req, 400, code::FAIL, &format!("rws_task.cpp[230] RAPID error in {path}: {e}"))
            }
        }
    }

    fn unloadmod(&mut self, req: &Request) -> Response {
        if let Some(r) = self.write_allowed(req) {
            return r;
        }
        let name = req.form("module").unwrap_or("");
        if name.eq_ignore_ascii_case("BASE") || self.modules.remove(&name.to_ascii_uppercase()).is_none() {
            return self.error(
                req,
                400,
                code::NO_SUCH_SYMBOL,
                &format!("rws_task.cpp[240] no module {name}"),
            );
        }
        self.symbols.retain(|s| !s.module.eq_ignore_ascii_case(name));
        self.no_content(req)
    }

    /// The controller's TCP calibration service (rws.md §3.3,
    /// rapid-tooldata.md §10.1): `method=TCP`, `type=POSE`, `tolerance`,
    /// `point1..point10` as flange poses `[x,y,z,q1,q2,q3,q4]`. Solved its own
    /// way — pairwise differences `(R_i − R_j) t = P_j − P_i`, which eliminate
    /// the fixed point — so that it cross-checks toolcal's pivot solver
    /// rather than repeating it.
    fn calib_tcp(&self, req: &Request) -> Response {
        use nalgebra::{DMatrix, DVector};
        if req.form("method") != Some("TCP") || req.form("type") != Some("POSE") {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                "rws_calib.cpp[40] method=TCP and type=POSE are required",
            );
        }
        let Some(tol) = req.form("tolerance").and_then(|t| t.parse::<f64>().ok()) else {
            return self.error(req, 400, code::INVALIDARG, "rws_calib.cpp[44] tolerance is required");
        };
        let mut poses = Vec::new();
        for k in 1..=10 {
            let Some(p) = req.form(&format!("point{k}")) else { continue };
            let pose = crate::rapid::parse_value(p).ok().and_then(|v| match v.kind {
                crate::rapid::ValueKind::Agg(items) if items.len() == 7 => {
                    let n: Vec<f64> = items
                        .iter()
                        .filter_map(
                            |i| if let crate::rapid::ValueKind::Num(x) = i.kind { Some(x) } else { None },
                        )
                        .collect();
                    let q = AbbQuaternion([n.get(3)?.to_owned(), *n.get(4)?, *n.get(5)?, *n.get(6)?])
                        .to_unit_quat()?;
                    (n.len() == 7)
                        .then(|| Iso3::from_parts(crate::math::Vector3::new(n[0], n[1], n[2]).into(), q))
                }
                _ => None,
            });
            match pose {
                Some(p) => poses.push(p),
                None => {
                    return self.error(
                        req,
                        400,
                        code::INVALIDARG,
                        &format!("rws_calib.cpp[60] point{k} is not [x,y,z,q1,q2,q3,q4]"),
                    )
                }
            }
        }
        if poses.len() < 4 {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_calib.cpp[70] {} points; at least 4 are needed", poses.len()),
            );
        }
        let pairs: Vec<(usize, usize)> =
            (0..poses.len()).flat_map(|i| (i + 1..poses.len()).map(move |j| (i, j))).collect();
        let mut a = DMatrix::<f64>::zeros(3 * pairs.len(), 3);
        let mut b = DVector::<f64>::zeros(3 * pairs.len());
        for (row, (i, j)) in pairs.iter().enumerate() {
            let d = poses[*i].rotation.to_rotation_matrix().matrix()
                - poses[*j].rotation.to_rotation_matrix().matrix();
            let rhs = poses[*j].translation.vector - poses[*i].translation.vector;
            for r in 0..3 {
                for c in 0..3 {
                    a[(3 * row + r, c)] = d[(r, c)];
                }
                b[3 * row + r] = rhs[r];
            }
        }
        let Ok(t) = a.svd(true, true).solve(&b, 1e-9) else {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                "rws_calib.cpp[80] the poses do not determine the TCP",
            );
        };
        let tcp = crate::math::Point3::new(t[0], t[1], t[2]);
        let tips: Vec<crate::math::Point3> = poses.iter().map(|p| p * tcp).collect();
        let mean = tips.iter().fold(crate::math::Vector3::zeros(), |s, p| s + p.coords) / tips.len() as f64;
        let errs: Vec<f64> = tips.iter().map(|p| (p.coords - mean).norm()).collect();
        let max = errs.iter().copied().fold(0.0, f64::max);
        if max > tol {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_calib.cpp[90] max error {max:.3} mm above the tolerance {tol}"),
            );
        }
        let min = errs.iter().copied().fold(f64::INFINITY, f64::min);
        let avg = errs.iter().sum::<f64>() / errs.len() as f64;
        self.state(
            req,
            "rapid",
            &[(
                "rap-calib-tcp",
                "tcp",
                vec![
                    ("x", num(t[0])),
                    ("y", num(t[1])),
                    ("z", num(t[2])),
                    ("max-err", num(max)),
                    ("min-err", num(min)),
                    ("mean-err", num(avg)),
                ],
            )],
        )
    }

    fn rmmp_request(&mut self, req: &Request) -> Response {
        let status = match self.rmmp_policy {
            RmmpPolicy::Grant => {
                if !self.rmmp.contains(&req.session) {
                    self.rmmp.push(req.session);
                }
                "GRANTED"
            }
            RmmpPolicy::Deny => "DENIED",
            RmmpPolicy::Pending => "PENDING",
        };
        self.rmmp_requests.insert(req.session, status);
        Response { status: 202, content_type: self.ctype(req), body: String::new() }
    }

    fn rmmp_poll(&self, req: &Request) -> Response {
        match self.rmmp_requests.get(&req.session) {
            Some(status) => self.state(
                req,
                "users",
                &[("user-rmmp-poll", "poll", vec![("code", "0".into()), ("status", status.to_string())])],
            ),
            None => self.state(
                req,
                "users",
                &[(
                    "user-rmmp-poll",
                    "poll",
                    vec![("code", "-1073445870".into()), ("status", "NO SUCH REQUEST".into())],
                )],
            ),
        }
    }

    fn set_symbol(&mut self, req: &Request, i: usize) -> Response {
        let Some(value) = req.form("value") else {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                "rws_resource_rapid_symbol_data.cpp[534] no value",
            );
        };
        let s = &self.symbols[i];
        if s.kind == DeclKind::Const || s.module.eq_ignore_ascii_case("BASE") {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_resource_rapid_symbol_data.cpp[540] {} is read-only", s.name),
            );
        }
        if let Some(r) = self.write_allowed(req) {
            return r;
        }
        let ok = match s.type_name.as_str() {
            "tooldata" => ToolData::parse(value).is_ok(),
            "num" | "dnum" => crate::rapid::parse_value(value)
                .is_ok_and(|v| matches!(v.kind, crate::rapid::ValueKind::Num(_))),
            "bool" => crate::rapid::parse_value(value)
                .is_ok_and(|v| matches!(v.kind, crate::rapid::ValueKind::Bool(_))),
            "string" => crate::rapid::parse_value(value)
                .is_ok_and(|v| matches!(v.kind, crate::rapid::ValueKind::Str(_))),
            _ => crate::rapid::parse_value(value).is_ok(),
        };
        if !ok {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_resource_rapid_symbol_data.cpp[560] {value:?} is not a valid {}", s.type_name),
            );
        }
        let mut value = value.to_string();
        if std::mem::take(&mut self.alter_next_write) {
            if let Ok(mut t) = ToolData::parse(&value) {
                t.tframe.trans.0[0] += 0.5;
                value = t.to_string();
            }
        }
        *self.writes.entry(self.symbols[i].name.to_ascii_uppercase()).or_insert(0) += 1;
        self.symbols[i].value = value.clone();
        self.events.push(Change::Data { task: "T_ROB1".into(), symbol: self.symbols[i].name.clone(), value });
        let what = format!("{}/{} set by a remote client", self.symbols[i].module, self.symbols[i].name);
        self.log_event(req, 1, 10052, "Data changed", &what);
        self.no_content(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn get(c: &mut Controller, path: &str, query: &[(&str, &str)], session: SessionId) -> Response {
        c.handle(&Request {
            method: Method::Get,
            path: path.into(),
            query: query.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect(),
            form: vec![],
            body: vec![],
            now: "2026-12-12 T 12:00:00".into(),
            session,
            rws2: false,
        })
    }

    #[test]
    fn event_log_texts_appear_with_lang_and_one_message_is_served() {
        let mut c = Controller::new("IRB4400", &DEFAULT_TEST_MODULE).unwrap();
        let set = Request {
            method: Method::Post,
            path: "/rw/rapid/symbol/data/RAPID/T_ROB1/M/n".into(),
            query: vec![("action".into(), "set".into())],
            form: vec![("value".into(), "3".into())],
            body: vec![],
            now: "2026-12-12 T 12:00:00".into(),
            session: 1,
            rws2: false,
        };
        assert_eq!(c.handle(&set).status, 204);
        let plain = get(&mut c, "/rw/elog/0", &[], 1).body;
        assert!(
            plain.contains("class=\"argc\">1<")
                && plain.contains("class=\"arg1\">M/n set by a remote client<")
        );
        assert!(!plain.contains("class=\"title\""), "no texts without ?lang: {plain}");
        let en = get(&mut c, "/rw/elog/0", &[("lang", "en")], 1).body;
        for f in ["title", "desc", "conseqs", "causes", "actions"] {
            assert!(en.contains(&format!("class=\"{f}\"")), "{f} in {en}");
        }
        let one = get(&mut c, "/rw/elog/0/1", &[("lang", "en")], 1);
        assert!(one.status == 200 && one.body.contains("elog-message") && one.body.contains("Data changed"));
        assert_eq!(get(&mut c, "/rw/elog/0/99", &[], 1).status, 404);
    }

    const DEFAULT_TEST_MODULE: [&str; 1] = ["MODULE M\n  PERS num n:=1;\nENDMODULE\n"];

    #[test]
    fn robtarget_of_tool0_is_appendix_d() {
        let mut c = Controller::new("IRB4400", &[]).unwrap();
        let r = get(
            &mut c,
            "/rw/motionsystem/mechunits/ROB_1/robtarget",
            &[("tool", "tool0"), ("wobj", "wobj0"), ("coordinate", "Base")],
            1,
        );
        assert_eq!(r.status, 200);
        assert!(
            r.body.contains("<span class=\"x\">1150.8</span>")
                && r.body.contains("<span class=\"q1\">0.7071068</span>"),
            "{}",
            r.body
        );
        let r = get(&mut c, "/rw/motionsystem/mechunits/ROB_1/robtarget", &[("coordinate", "World")], 1);
        assert_eq!(r.status, 400, "RW 6.16 answers World with 400");
        let r = get(&mut c, "/rw/motionsystem/mechunits/ROB_1/robtarget", &[("json", "1")], 1);
        assert_eq!(r.content_type, "application/json");
        assert!(r.body.contains("\"eax_a\":\"9E+09\"") && r.body.contains("\"eaxa\":\"9E+09\""));
        // The thesis pose sits on the axis-5-negative branch: cfx 1, cf6 -1.
        assert!(r.body.contains("\"cf6\":\"-1\"") && r.body.contains("\"cfx\":\"1\""), "{}", r.body);
    }

    fn field(body: &str, name: &str) -> f64 {
        let key = format!("<span class=\"{name}\">");
        let at = body.find(&key).unwrap_or_else(|| panic!("{name} in {body}")) + key.len();
        body[at..body[at..].find('<').unwrap() + at].parse().unwrap()
    }

    #[test]
    fn robtarget_in_every_frame() {
        let module = "MODULE CELL\n  PERS wobjdata wTable:=[FALSE,TRUE,\"\",[[1000,-200,500],[1,0,0,0]],[[0,0,0],[0.7071068,0,0,0.7071068]]];\n  PERS wobjdata wTrack:=[FALSE,FALSE,\"TRACK\",[[0,0,0],[1,0,0,0]],[[0,0,0],[1,0,0,0]]];\nENDMODULE\n";
        let mut c = Controller::new("IRB4400", &[module]).unwrap();
        c.world_from_base = PoseXyzEulerDeg { xyz_mm: [0.0, 0.0, 250.0], ezyx_deg: [0.0; 3] }.to_iso();
        c.set_joints([0.0; 6]).unwrap();
        let at = |c: &mut Controller, q: &[(&str, &str)]| {
            let r = get(c, "/rw/motionsystem/mechunits/ROB_1/robtarget", q, 1);
            assert_eq!(r.status, 200, "{q:?}: {}", r.body);
            [field(&r.body, "x"), field(&r.body, "y"), field(&r.body, "z")]
        };
        // Calibration position: tool0 at (1220, 0, 1720) in the base, the base 250 mm up.
        assert_eq!(at(&mut c, &[("coordinate", "Base")]), [1220.0, 0.0, 1720.0]);
        assert_eq!(at(&mut c, &[("coordinate", "Word")]), [1220.0, 0.0, 1970.0]);
        // wTable: user frame at (1000, -200, 500), object frame turned 90° about z:
        // world (220, 200, 1470) from the user origin is (200, -220, 1470) in the object frame.
        let w = at(&mut c, &[("coordinate", "Wobj"), ("wobj", "wTable")]);
        assert!(
            (w[0] - 200.0).abs() < 1e-3 && (w[1] + 220.0).abs() < 1e-3 && (w[2] - 1470.0).abs() < 1e-3,
            "{w:?}"
        );
        assert_eq!(at(&mut c, &[("coordinate", "Base"), ("wobj", "wTable")]), [1220.0, 0.0, 1720.0]);
        for (q, code_) in [
            (vec![("wobj", "wNone")], code::INVALIDARG),
            (vec![("wobj", "wTrack")], code::TOOL_ERROR),
            (vec![("tool", "tNone")], code::TOOL_ERROR),
        ] {
            let r = get(&mut c, "/rw/motionsystem/mechunits/ROB_1/robtarget", &q, 1);
            assert_eq!(r.status, 400, "{q:?}");
            assert!(r.body.contains(&code_.to_string()), "{q:?}: {}", r.body);
        }
        // Moving the arm moves the pose and the joints together.
        c.set_joints([0.0, 0.0, 0.0, 0.0, 90f64.to_radians(), 0.0]).unwrap();
        assert_eq!(at(&mut c, &[("coordinate", "Base")]), [1080.0, 0.0, 1580.0]);
        let r = get(&mut c, "/rw/motionsystem/mechunits/ROB_1/jointtarget", &[], 1);
        assert_eq!(field(&r.body, "rax_5"), 90.0);
        assert!(c.set_joints([0.0, 0.0, 0.0, 0.0, 3.0, 0.0]).is_err(), "axis 5 beyond 120°");
    }
}

#[cfg(test)]
mod fuzz {
    use super::*;
    use proptest::prelude::*;

    fn method() -> impl Strategy<Value = Method> {
        prop_oneof![Just(Method::Get), Just(Method::Post), Just(Method::Put), Just(Method::Delete)]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        /// Any request — hostile paths with `..`, odd query strings, form
        /// bodies with broken literals — gets an answer, never a panic, and
        /// error answers carry a status body.
        #[test]
        fn handle_never_panics(
            m in method(),
            segs in proptest::collection::vec(prop_oneof![
                Just("rw".to_string()), Just("rapid".to_string()), Just("symbol".to_string()), Just("data".to_string()),
                Just("RAPID".to_string()), Just("T_ROB1".to_string()), Just("..".to_string()), Just("fileservice".to_string()),
                Just("$HOME".to_string()), Just("modules".to_string()), Just("tasks".to_string()), Just("mastership".to_string()),
                "[a-zA-Z0-9_;$.%]{0,12}",
            ], 0..8),
            q in proptest::collection::vec(("[a-z]{1,8}", "[ -~]{0,16}"), 0..4),
            f in proptest::collection::vec(("[a-z]{1,8}", "[\\[\\],0-9.eE+\\-\"TRUEFALS ]{0,40}"), 0..3),
            body in proptest::collection::vec(any::<u8>(), 0..64),
        ) {
            let mut c = Controller::new("fuzz", &[]).unwrap();
            let req = Request { method: m, path: format!("/{}", segs.join("/")), query: q, form: f, body, now: String::new(), session: 1, rws2: false };
            let r = c.handle(&req);
            prop_assert!((200..600).contains(&r.status));
            if r.status >= 400 {
                prop_assert!(r.body.contains("status"));
            }
        }
    }
}
