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
mod elog;
mod files;
mod mastership;
mod motion;
mod panel;
mod rapid;
mod render;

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

/// A fault the simulator injects (rws.md §14).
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
    /// Handle the request (a write is applied), then hold the answer until
    /// the test lets it go (`Handle::release_held`) or the server stops: a
    /// fault point a test reaches by an event (`Handle::held`) and leaves
    /// when it chooses, never by a timer that a loaded machine can outrun.
    Hold,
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
    /// Requests that reached the controller (past authentication): lets a
    /// test prove that a refusal sent nothing.
    requests: u64,
    /// Compute robtargets with each tool's `tframe` quaternion conjugated:
    /// a controller that reads tooldata with another convention than
    /// toolcal (what the write-back's TCP check must catch).
    pub misread_tframe: bool,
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

/// What the virtual controller's own API (the test's and the operator's
/// hands, not its RWS face) refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VcError {
    /// A module that does not parse.
    #[error("module does not parse: {0}")]
    Module(#[from] crate::rapid::module::ModuleError),
    /// A value that is not a RAPID literal.
    #[error("{value:?}: {source}")]
    Literal {
        /// The text given.
        value: String,
        /// Why it is not a literal.
        source: crate::rapid::literal::SyntaxError,
    },
    /// No data symbol of that name.
    #[error("no symbol {0}")]
    NoSymbol(String),
    /// No signal at that path.
    #[error("no signal {0}")]
    NoSignal(String),
    /// The arm cannot reach its start pose (the thesis' measurement pose).
    #[error("the thesis pose: {0}")]
    Pose(KinematicsError),
    /// A value outside the signal's range.
    #[error("lvalue {text:?} is not 0..{max} for {kind} {signal}")]
    SignalValue {
        /// The signal's name.
        signal: String,
        /// Its kind (`DI`, `GI`…).
        kind: &'static str,
        /// The largest value it holds.
        max: u64,
        /// The value given.
        text: String,
    },
}

impl Controller {
    /// An IRB4400 cell at the thesis' measurement pose (Appendix D), AUTO,
    /// motors on, RAPID stopped, with `modules` loaded into `T_ROB1`.
    ///
    /// # Errors
    /// A module that does not parse (the message names it).
    pub fn new(system_name: &str, modules: &[&str]) -> Result<Self, VcError> {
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
            requests: 0,
            misread_tframe: false,
        };
        c.load_module(SYSTEM_MODULE)?;
        for m in modules {
            c.load_module(m)?;
        }
        let thesis = PoseXyzEulerDeg { xyz_mm: [1150.8, 28.7, 1324.9], ezyx_deg: [0.0, 90.0, 0.0] };
        c.move_flange_to(&thesis.to_iso()).map_err(VcError::Pose)?;
        Ok(c)
    }

    /// Requests handled so far (every method and path, past authentication).
    #[must_use]
    pub fn requests(&self) -> u64 {
        self.requests
    }

    /// Changes since the last call, for subscriptions.
    pub fn take_events(&mut self) -> Vec<Change> {
        std::mem::take(&mut self.events)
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

    /// Handle one authenticated request.
    pub fn handle(&mut self, req: &Request) -> Response {
        self.requests += 1;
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
