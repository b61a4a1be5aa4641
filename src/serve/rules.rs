//! The service's rules, pure: which measurement set a request takes, what
//! the robot is told, which requests are still owed an answer, and which
//! changes in a tool's history are jumps. `docs/OPERATIONS.md` states them
//! for people; the tests here hold them.

use serde::{Deserialize, Serialize};

/// A measurement-set directory of the inbox that has its `ready` file, as
/// its listing shows it (nothing of it has been read).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Candidate {
    /// The directory's name.
    pub name: String,
    /// When its `ready` file was written, ms since the Unix epoch.
    pub ready_ms: i64,
}

/// Why a complete set is not taken.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Skip {
    /// Ready more than `early_s` before the request: measured for an
    /// earlier exchange (or a late answer to a request already refused).
    Stale,
    /// The same files as a set already used (a digitizer that sent one
    /// measurement twice): never calibrates a second exchange.
    Duplicate {
        /// The set it repeats.
        of: String,
    },
}

/// The choice for one request.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Pick {
    /// The set to take.
    pub chosen: Option<String>,
    /// Sets passed over, and why (said once, then remembered as used).
    pub skipped: Vec<(String, Skip)>,
}

/// The set a request seen at `seen_ms` takes: the oldest complete set,
/// not used before, that became ready no earlier than `early_ms` before
/// the request. `used` holds `(name, digest)` of every set taken or
/// skipped before. Only the chosen set is read; whether its content
/// repeats a used set's is [`duplicate_of`], once it is.
#[must_use]
pub fn pick_set(candidates: &[Candidate], used: &[(String, String)], seen_ms: i64, early_ms: i64) -> Pick {
    let mut sorted: Vec<&Candidate> = candidates.iter().collect();
    sorted.sort_by(|a, b| a.ready_ms.cmp(&b.ready_ms).then_with(|| a.name.cmp(&b.name)));
    let mut pick = Pick::default();
    for c in sorted {
        if used.iter().any(|(n, _)| *n == c.name) {
            continue;
        }
        if c.ready_ms < seen_ms - early_ms {
            pick.skipped.push((c.name.clone(), Skip::Stale));
            continue;
        }
        if pick.chosen.is_none() {
            pick.chosen = Some(c.name.clone());
        }
    }
    pick
}

/// The used set whose content a set with `digest` repeats (a digitizer
/// that sent one measurement twice): it never calibrates a second
/// exchange. An unreadable set has no digest and is nobody's duplicate: it
/// is refused with its own reason.
#[must_use]
pub fn duplicate_of<'a>(digest: &str, used: &'a [(String, String)]) -> Option<&'a str> {
    if digest.is_empty() {
        return None;
    }
    used.iter().find(|(_, d)| d == digest).map(|(n, _)| n.as_str())
}

/// How a session of `serve` ended, as the journal, `history`, the page and
/// recovery name it (docs/OPERATIONS.md, "Outcomes, and what to do"): one
/// enum, spelled once, with the `tcStatus` the robot is told for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// The new tooldata is written and read back.
    Verified,
    /// Refused before or by the write-back (a cause named).
    Refused,
    /// Refused by a quality gate of the fits.
    Quality,
    /// Outside the bounds, refused by policy.
    OutOfBounds,
    /// Held, and an operator rejected it.
    Rejected,
    /// Held, and nobody answered in time (or the robot stopped waiting).
    Expired,
    /// Held when the service stopped.
    Stopped,
    /// A newer request came first: never answered.
    Superseded,
    /// Written, then rolled back to the backup.
    RolledBack,
    /// What the controller holds could not be read.
    Unknown,
    /// A previous run stopped before the write.
    Interrupted,
    /// A previous run stopped in the write; the old value is kept.
    NotWritten,
    /// Someone else changed the tool since; kept, nothing written.
    Changed,
    /// An answer re-sent after a restart, its outcome not kept.
    Answered,
}

impl Outcome {
    /// Every outcome.
    pub const ALL: [Self; 14] = [
        Self::Verified,
        Self::Refused,
        Self::Quality,
        Self::OutOfBounds,
        Self::Rejected,
        Self::Expired,
        Self::Stopped,
        Self::Superseded,
        Self::RolledBack,
        Self::Unknown,
        Self::Interrupted,
        Self::NotWritten,
        Self::Changed,
        Self::Answered,
    ];

    /// The journal's name (`out_of_bounds`).
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Verified => "verified",
            Self::Refused => "refused",
            Self::Quality => "quality",
            Self::OutOfBounds => "out_of_bounds",
            Self::Rejected => "rejected",
            Self::Expired => "expired",
            Self::Stopped => "stopped",
            Self::Superseded => "superseded",
            Self::RolledBack => "rolled_back",
            Self::Unknown => "unknown",
            Self::Interrupted => "interrupted",
            Self::NotWritten => "not_written",
            Self::Changed => "changed",
            Self::Answered => "answered",
        }
    }

    /// The outcome the journal names so.
    #[must_use]
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|o| o.as_str() == s)
    }

    /// The `tcStatus` the robot is told: 1 verified, 3 outside the bounds
    /// (an operator's matter), 2 refused otherwise.
    #[must_use]
    pub fn status(self) -> u8 {
        match self {
            Self::Verified => status::VERIFIED,
            Self::OutOfBounds | Self::Rejected | Self::Expired | Self::Stopped => status::OUT_OF_BOUNDS,
            _ => status::REFUSED,
        }
    }
}

impl std::fmt::Display for Outcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The journal's outcome of a write-back that was not held: one mapping
/// for the worker and for `history --rebuild` (which rebuilds the index
/// from the session logs).
#[must_use]
pub fn journal_outcome(wb: &crate::service::writeback::WriteBackOutcome) -> Outcome {
    use crate::service::gate::Cause;
    use crate::service::writeback::WriteBackOutcome as W;
    match wb {
        W::Verified => Outcome::Verified,
        W::Refused { cause: Cause::OutOfBounds, .. } => Outcome::OutOfBounds,
        W::RolledBack { .. } => Outcome::RolledBack,
        W::Unknown { .. } => Outcome::Unknown,
        _ => Outcome::Refused,
    }
}

/// The journal's outcome of a serve log that records a decision, by its
/// command's second word (`serve reject …`, `serve expire …`): a held
/// session's end that no write-back report holds.
#[must_use]
pub fn decision_outcome(verb: &str) -> Option<Outcome> {
    HELD_ENDS.iter().find(|(v, _)| *v == verb).map(|(_, o)| *o)
}

/// The command word of the log a held session's end gets (`serve reject …`).
#[must_use]
pub fn held_end_verb(outcome: Outcome) -> Option<&'static str> {
    HELD_ENDS.iter().find(|(_, o)| *o == outcome).map(|(v, _)| *v)
}

/// The ends of a held session that wrote nothing, and their logs' command word.
const HELD_ENDS: [(&str, Outcome); 2] = [("reject", Outcome::Rejected), ("expire", Outcome::Expired)];

/// The `tcStatus` the robot is told for a journal outcome by its name
/// (an unknown name: refused).
#[must_use]
pub fn status_of(outcome: &str) -> u8 {
    Outcome::parse(outcome).map_or(status::REFUSED, Outcome::status)
}

/// A session log's file stem (`20261218T025021Z_tRivetGun`) as the
/// journal's time (`2026-12-18T02:50:21Z`); `None` when it is not one.
#[must_use]
pub fn time_of_stem(stem: &str) -> Option<String> {
    let t = stem.get(..16)?;
    let b = t.as_bytes();
    let digits = |r: std::ops::Range<usize>| b[r].iter().all(u8::is_ascii_digit);
    (digits(0..8) && b[8] == b'T' && digits(9..15) && b[15] == b'Z').then(|| {
        format!("{}-{}-{}T{}:{}:{}Z", &t[0..4], &t[4..6], &t[6..8], &t[9..11], &t[11..13], &t[13..15])
    })
}

/// `tcStatus` values (docs/HANDSHAKE.md).
pub mod status {
    /// New tooldata verified.
    pub const VERIFIED: u8 = 1;
    /// Refused.
    pub const REFUSED: u8 = 2;
    /// Outside the bounds.
    pub const OUT_OF_BOUNDS: u8 = 3;
}

/// What the robot is told for one request.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Answer {
    /// The request answered.
    pub request: i64,
    /// `tcStatus`.
    pub status: u8,
    /// `tcMessage` (RAPID-safe, at most 80 characters).
    pub message: String,
    /// `tcNewTool`: the verified value, only with status 1.
    pub new_tool: Option<String>,
}

impl Answer {
    /// A verified new tooldata.
    #[must_use]
    pub fn verified(request: i64, value: String) -> Self {
        Self { request, status: status::VERIFIED, message: String::new(), new_tool: Some(value) }
    }

    /// A refusal with `status` 2 or 3 and a reason.
    #[must_use]
    pub fn refused(request: i64, status: u8, why: &str) -> Self {
        Self { request, status, message: rapid_message(why), new_tool: None }
    }
}

/// A RAPID `string` of at most 80 characters that says `why`: ASCII only
/// (° → "deg", σ → "sigma", others dropped), no control characters, no
/// quotes or backslashes (the literal needs no escapes), cut at a word
/// with "..." when longer.
#[must_use]
pub fn rapid_message(why: &str) -> String {
    let mut s = String::new();
    for ch in why.chars() {
        match ch {
            '°' => s.push_str(" deg"),
            'σ' => s.push_str("sigma"),
            '"' | '\\' => s.push('\''),
            c if c.is_ascii_graphic() || c == ' ' => s.push(c),
            c if c.is_whitespace() => s.push(' '),
            _ => {}
        }
    }
    let s = s.split_whitespace().collect::<Vec<_>>().join(" ");
    if s.len() <= 80 {
        return s;
    }
    let mut cut = s[..77].to_string();
    if let Some(i) = cut.rfind(' ') {
        if i > 40 {
            cut.truncate(i);
        }
    }
    cut.push_str("...");
    cut
}

/// The request the robot is waiting for, if it is owed an answer:
/// `tcRequest` above the last answered one. The robot waits only for its
/// latest request, so only that one is answered; a request overtaken by a
/// newer one before its answer was written is superseded, never answered.
#[must_use]
pub fn owed(tc_request: i64, last_answered: i64) -> Option<i64> {
    (tc_request > last_answered).then_some(tc_request)
}

/// Whether the controller shows request `n` answered: `tcReply` at or
/// above `n` in the numbering `tcRequest` is in now. A `tcReply` above the
/// current `tcRequest` is left from before a reset (the robot waits for
/// `tcReply = n` exactly), so it answers nothing.
#[must_use]
pub fn answered_on_controller(n: i64, tc_request: i64, tc_reply: i64) -> bool {
    tc_reply >= n && tc_request >= tc_reply
}

/// Whether the robot's numbering restarted: `tcRequest` below the last
/// answered request. Request numbers only grow while the module stays
/// loaded, but reloading `TcExchange` (or a program reset that reinitialises
/// its PERS) sets `tcRequest` and `tcReply` back to 0; the service then
/// counts from the controller's value again, or the next request would
/// never be owed an answer and the robot would time out.
#[must_use]
pub fn renumbered(tc_request: i64, last_answered: i64) -> bool {
    tc_request < last_answered
}

/// What the robot said of the tool it mounted (`PERS string tcTool`, set
/// by `TcAfterToolChange` from `ArgName(tool)` before it raises the request).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Named {
    /// The module has no `tcTool` (a `TcExchange.mod` older than it).
    NoSymbol,
    /// `tcTool` is empty (an old robot program that does not set it).
    Empty,
    /// The tool's name.
    Tool(String),
}

impl Named {
    /// From `tcTool`'s value as RWS gives it (a RAPID string literal,
    /// `"tRivetGun"`).
    #[must_use]
    pub fn from_value(value: &str) -> Self {
        let t = value.trim();
        let inner = t.strip_prefix('"').and_then(|x| x.strip_suffix('"')).unwrap_or(t);
        let inner = inner.replace("\"\"", "\"").replace("\\\\", "\\");
        match inner.trim() {
            "" => Self::Empty,
            name => Self::Tool(name.to_string()),
        }
    }
}

/// Why a request is not served for any tool: said to the robot
/// (`tcMessage`) and the journal.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ToolRefusal {
    /// `tcTool` names a tool this service does not serve.
    #[error("tcTool names {}, which this service does not serve (it serves {})", shown(.named), .served.join(", "))]
    NotServed {
        /// What the robot named (untrusted).
        named: String,
        /// The tools served.
        served: Vec<String>,
    },
    /// The module has no `tcTool` and several tools are served.
    #[error("TcExchange has no tcTool (an old module), and this service serves {}: load the current TcExchange.mod", .served.join(", "))]
    NoSymbol {
        /// The tools served.
        served: Vec<String>,
    },
    /// `tcTool` is empty and several tools are served.
    #[error("tcTool is empty, and this service serves {}: TcAfterToolChange must set it", .served.join(", "))]
    Unnamed {
        /// The tools served.
        served: Vec<String>,
    },
    /// The tool changer's id is another tool's.
    #[error("the tool changer reports id {id} ({other}), but the robot names {named}")]
    ChangerDisagrees {
        /// The id read.
        id: u32,
        /// The tool with that id.
        other: String,
        /// The tool the robot named.
        named: String,
    },
    /// The tool changer's id is no tool's.
    #[error("the tool changer reports id {id}, which no tool of this cell has ({named} is {})", .named_id.map_or_else(|| "unmapped".to_string(), |i| i.to_string()))]
    ChangerUnknown {
        /// The id read.
        id: u32,
        /// The tool the robot named.
        named: String,
        /// That tool's id.
        named_id: Option<u32>,
    },
}

/// The served tool a request is for, by what the robot named
/// (`docs/HANDSHAKE.md`, "Several tools"): the named tool if this service
/// serves it (RAPID names ignore case); with no name, the single tool
/// configured. Never a guess between several.
///
/// # Errors
/// A tool not served, or no name while several are served.
pub fn tool_for_request<'a>(
    named: &Named,
    served: &'a [super::config::ServedTool],
) -> Result<&'a super::config::ServedTool, ToolRefusal> {
    let names = || served.iter().map(|t| t.name.clone()).collect::<Vec<_>>();
    match named {
        Named::Tool(n) => served
            .iter()
            .find(|t| t.name.eq_ignore_ascii_case(n))
            .ok_or_else(|| ToolRefusal::NotServed { named: n.clone(), served: names() }),
        Named::NoSymbol | Named::Empty if served.len() == 1 => Ok(&served[0]),
        Named::NoSymbol => Err(ToolRefusal::NoSymbol { served: names() }),
        Named::Empty => Err(ToolRefusal::Unnamed { served: names() }),
    }
}

/// The tool changer's id (`[tool] id_signal`) against the tool the robot
/// named: the two must agree, or the robot program and the changer
/// disagree about what is mounted, and nothing is written.
///
/// # Errors
/// The id names another tool, or no tool.
pub fn check_changer_id(
    tool: &super::config::ServedTool,
    id: u32,
    served: &[super::config::ServedTool],
) -> Result<(), ToolRefusal> {
    if tool.changer_id == Some(id) {
        return Ok(());
    }
    Err(match served.iter().find(|t| t.changer_id == Some(id)) {
        Some(other) => {
            ToolRefusal::ChangerDisagrees { id, other: other.name.clone(), named: tool.name.clone() }
        }
        None => ToolRefusal::ChangerUnknown { id, named: tool.name.clone(), named_id: tool.changer_id },
    })
}

/// An untrusted name as shown in a message: printable ASCII, at most 32
/// characters, quoted when it is not a RAPID identifier.
fn shown(n: &str) -> String {
    if crate::rapid::module::check_identifier(n).is_ok() {
        n.to_string()
    } else {
        let s: String = n.chars().filter(char::is_ascii_graphic).take(32).collect();
        format!("'{s}'")
    }
}

/// A tool's change at one session, for its history.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Step {
    /// TCP position change from the previous applied value, mm.
    pub position_mm: f64,
    /// Orientation change from the previous applied value, degrees.
    pub angle_deg: f64,
}

/// Whether each step is a jump: above either threshold. A jump within the
/// bounds from nominal still means something happened to the tool (a crash,
/// a badly seated tool) and is flagged.
#[must_use]
pub fn jumps(steps: &[Option<Step>], position_mm: f64, angle_deg: f64) -> Vec<bool> {
    steps.iter().map(|s| s.is_some_and(|s| s.position_mm > position_mm || s.angle_deg > angle_deg)).collect()
}

/// A constant-time comparison of two tokens (the API's bearer token), so
/// the time an answer takes says nothing about how much of a guess was right.
#[must_use]
pub fn same_token(given: &[u8], expected: &[u8]) -> bool {
    if given.len() != expected.len() {
        return false;
    }
    given.iter().zip(expected).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::config::ServedTool;

    fn served(names: &[(&str, Option<u32>)]) -> Vec<ServedTool> {
        names
            .iter()
            .map(|(n, id)| ServedTool {
                name: (*n).into(),
                module: None,
                bounds: crate::calibration::pipeline::Bounds::default(),
                changer_id: *id,
            })
            .collect()
    }

    #[test]
    fn a_request_is_for_the_tool_the_robot_named_and_never_a_guess() {
        assert_eq!(Named::from_value("\"tGripper\""), Named::Tool("tGripper".into()));
        assert_eq!(Named::from_value("\"\""), Named::Empty);
        assert_eq!(Named::from_value(" \"  \" "), Named::Empty);
        let one = served(&[("tRivetGun", None)]);
        let two = served(&[("tRivetGun", Some(1)), ("tGripper", Some(2))]);
        for n in [Named::NoSymbol, Named::Empty, Named::Tool("TRIVETGUN".into())] {
            assert_eq!(tool_for_request(&n, &one).unwrap().name, "tRivetGun", "{n:?}");
        }
        assert_eq!(tool_for_request(&Named::Tool("tgripper".into()), &two).unwrap().name, "tGripper");
        let e = tool_for_request(&Named::Tool("tWelder".into()), &two).unwrap_err().to_string();
        assert!(e.contains("tcTool names tWelder") && e.contains("serves tRivetGun, tGripper"), "{e}");
        let e = tool_for_request(&Named::Tool("t;x\u{7}/..".into()), &one).unwrap_err().to_string();
        assert!(e.contains("'t;x/..'"), "{e}");
        assert!(tool_for_request(&Named::Empty, &two).unwrap_err().to_string().contains("tcTool is empty"));
        assert!(tool_for_request(&Named::NoSymbol, &two).unwrap_err().to_string().contains("has no tcTool"));
        // The changer's id must agree with the name.
        assert!(check_changer_id(&two[1], 2, &two).is_ok());
        let e = check_changer_id(&two[1], 1, &two).unwrap_err().to_string();
        assert!(e.contains("id 1 (tRivetGun), but the robot names tGripper"), "{e}");
        assert!(check_changer_id(&two[1], 9, &two)
            .unwrap_err()
            .to_string()
            .contains("no tool of this cell has"));
    }

    #[test]
    fn a_request_is_answered_only_in_its_own_numbering() {
        assert!(answered_on_controller(5, 5, 5));
        assert!(answered_on_controller(5, 7, 6), "a newer request came: 5 is behind");
        assert!(!answered_on_controller(5, 5, 4));
        // tcRequest reset on the pendant, tcReply left at 57: request 3 is owed.
        assert!(!answered_on_controller(3, 3, 57));
    }

    fn c(name: &str, ready_ms: i64) -> Candidate {
        Candidate { name: name.into(), ready_ms }
    }

    #[test]
    fn the_oldest_fresh_unused_set_is_taken() {
        let cands = [c("b", 9_000), c("a", 8_000), c("old", 1_000)];
        let p = pick_set(&cands, &[], 10_000, 5_000);
        assert_eq!(p.chosen.as_deref(), Some("a"));
        assert_eq!(p.skipped, vec![("old".to_string(), Skip::Stale)]);
        // Once `a` is used, `b` is next.
        let used = vec![("a".to_string(), "d1".to_string()), ("old".to_string(), "d0".to_string())];
        let p = pick_set(&cands, &used, 10_000, 5_000);
        assert_eq!(p.chosen.as_deref(), Some("b"));
        assert!(p.skipped.is_empty());
        // A set that arrives after the request is taken too (the usual case).
        let p = pick_set(&[c("late", 12_000)], &used, 10_000, 0);
        assert_eq!(p.chosen.as_deref(), Some("late"));
        // Nothing fresh: nothing chosen.
        assert_eq!(pick_set(&[c("x", 1)], &[], 10_000, 0).chosen, None);
    }

    #[test]
    fn a_copy_of_a_used_set_is_its_duplicate_and_an_unreadable_set_is_nobodys() {
        let used = vec![("a".to_string(), "d1".to_string()), ("set12".to_string(), String::new())];
        assert_eq!(duplicate_of("d1", &used), Some("a"));
        assert_eq!(duplicate_of("d2", &used), None);
        // A set refused for a link was journaled with no digest; the next
        // unreadable set (a sub-directory, a 68 MB file) is refused with
        // its own reason, not passed over as its duplicate.
        assert_eq!(duplicate_of("", &used), None);
    }

    #[test]
    fn a_log_stem_is_the_journals_time() {
        assert_eq!(time_of_stem("20261218T025021Z_tRivetGun").as_deref(), Some("2026-12-18T02:50:21Z"));
        assert_eq!(time_of_stem("20261218T025021Z").as_deref(), Some("2026-12-18T02:50:21Z"));
        for bad in ["", "2026121", "20261218X025021Z_x", "2026121aT025021Z", "é0261218T025021Z"] {
            assert_eq!(time_of_stem(bad), None, "{bad}");
        }
        assert_eq!(decision_outcome("reject").map(|o| (o.as_str(), o.status())), Some(("rejected", 3)));
        assert_eq!(decision_outcome("expire").map(|o| (o.as_str(), o.status())), Some(("expired", 3)));
        for o in Outcome::ALL {
            assert_eq!(Outcome::parse(o.as_str()), Some(o));
            assert_eq!(serde_json::to_value(o).unwrap(), o.as_str(), "serde spells it as the journal does");
        }
        assert_eq!(decision_outcome("request"), None);
    }

    #[test]
    fn messages_fit_a_rapid_string() {
        let long = "calibrating inbox/set-0042: flange circle: chi-square 812.4 for 110 degrees of \
                    freedom is above the 1e-6 quantile 185.2 (sigma 0.1 mm declared, 0.27 mm seen)";
        let m = rapid_message(long);
        assert!(m.len() <= 80 && m.ends_with("..."), "{m} ({})", m.len());
        assert_eq!(
            rapid_message("change 6.1 mm, 0.4°\n\"bounds\" 5 mm\\"),
            "change 6.1 mm, 0.4 deg 'bounds' 5 mm'"
        );
        assert_eq!(rapid_message("σ̂ = 0.3"), "sigma = 0.3");
        for s in [long, "ä\u{0}\u{7}x", "", &"x".repeat(200)] {
            let m = rapid_message(s);
            assert!(m.len() <= 80 && m.chars().all(|c| c.is_ascii() && !c.is_control() && c != '"'), "{m:?}");
        }
    }

    #[test]
    fn only_the_latest_request_is_owed() {
        assert_eq!(owed(5, 4), Some(5));
        assert_eq!(owed(4, 4), None);
        assert_eq!(owed(3, 4), None);
        assert_eq!(owed(7, 4), Some(7));
    }

    #[test]
    fn a_reloaded_module_restarts_the_numbering() {
        assert!(renumbered(0, 57));
        assert!(!renumbered(57, 57));
        assert!(!renumbered(58, 57));
        // After the restart, the robot's next request is owed again.
        assert_eq!(owed(1, 0), Some(1));
    }

    #[test]
    fn jumps_are_flagged_on_either_threshold() {
        let s = |p, a| Some(Step { position_mm: p, angle_deg: a });
        assert_eq!(
            jumps(&[None, s(0.2, 0.1), s(1.5, 0.1), s(0.2, 0.9), s(1.0, 0.5)], 1.0, 0.5),
            [false, false, true, true, false]
        );
    }

    #[test]
    fn tokens_compare_whole() {
        assert!(same_token(b"abc", b"abc"));
        assert!(!same_token(b"abd", b"abc"));
        assert!(!same_token(b"ab", b"abc"));
        assert!(!same_token(b"", b"abc"));
    }
}
