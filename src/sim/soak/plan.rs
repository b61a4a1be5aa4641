//! The soak's scenarios and its tally (pure).
//!
//! A scenario is drawn from `(seed, index)` alone, so one session of a run
//! can be replayed by its number (`toolcal soak --only N`). It combines up
//! to three fault rules of the virtual controller (every [`Fault`] kind, on
//! the requests a calibrate-and-write-back session makes), a controller
//! condition (manual mode with RMMP denied or never answered; a full
//! session pool), and a cancellation of the session's task: at a
//! write-back stage (the guard sees it after the log has it) or after a
//! random delay (while reading or calibrating).

use crate::virtual_controller::controller::{Fault, FaultRule, Method, RmmpPolicy};
use rand::{Rng as _, SeedableRng as _};
use serde::Serialize;
use std::collections::BTreeMap;

/// The client timeout every soak session uses, ms. Latency faults go past it.
pub const TIMEOUT_MS: u64 = 400;

/// Where a scenario cancels its session's task.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Abort {
    /// Right after the write-back recorded this stage.
    AtStage(&'static str),
    /// This many ms after the session started.
    AfterMs(u64),
}

/// A controller condition for the whole session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Condition {
    /// Manual reduced speed, the FlexPendant denies the RMMP request.
    RmmpDenied,
    /// Manual reduced speed, nobody answers the RMMP request.
    RmmpUnanswered,
    /// The controller's session pool is full.
    SessionCap,
}

/// One session's faults.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// Its number in the run.
    pub index: u64,
    /// Fault rules for the virtual controller, with the kind's name.
    pub faults: Vec<(&'static str, FaultRule)>,
    /// A controller condition.
    pub condition: Option<Condition>,
    /// A cancellation.
    pub abort: Option<Abort>,
}

/// The requests a session makes, as the virtual controller's rules match
/// them (path with `?action=`, method).
const TARGETS: &[(&str, Option<Method>)] = &[
    ("", None),
    ("/rw/system", Some(Method::Get)),
    ("/rw/panel", Some(Method::Get)),
    ("robtarget", Some(Method::Get)),
    ("tRivetGun", Some(Method::Get)),
    ("tRivetGun?action=set", Some(Method::Post)),
    ("tRivetGunPrev?action=set", Some(Method::Post)),
    ("set-syncpers", Some(Method::Post)),
    ("mastership", None),
    ("mastership/rapid?action=request", Some(Method::Post)),
    ("mastership/rapid?action=release", Some(Method::Post)),
    ("execution", Some(Method::Get)),
    ("rmmp", None),
    ("/logout", None),
];

/// The write-back's stages a cancellation can follow.
pub const STAGES: &[&str] = &["read_before", "writing", "written", "persisted", "read_back", "rolled_back"];

/// How many fault kinds [`fault_of`] knows.
const FAULT_KINDS: u64 = 11;

/// What can take an answer from the client: a fault that drops it after
/// the request was handled or sends it past the client's timeout, and a
/// cancellation of the session's task (its in-flight request's answer is
/// dropped with it). Only a lost answer can hide a session's cookie from
/// the client, so a session's orphaned controller sessions are bounded by
/// how often these fired in it. Not counted: a machine so stalled that an
/// ordinary answer misses the 400 ms timeout (none in 10 000 sessions).
pub const LOSE_THE_ANSWER: &[&str] = &["drop_after", "latency_beyond_timeout", "slow_drip", CANCELLED];

/// The tally's name for a session whose task was cancelled.
pub const CANCELLED: &str = "cancelled";

/// The kind name of [`Fault::StoreAltered`].
const STORE_ALTERED: &str = "store_altered";

/// The first sessions of every run, one scenario each: every fault kind
/// (on every request, sure to fire at the first), every condition, and a
/// cancellation after every write-back stage (a rollback made to happen
/// for `rolled_back`) and after a delay. So every kind fires in any run of
/// at least this many sessions by construction, not by the seed's luck.
pub const COVERING: u64 = FAULT_KINDS + 3 + STAGES.len() as u64 + 1;

fn fault_kind(rng: &mut impl rand::Rng) -> (&'static str, Fault) {
    let k = rng.gen_range(0..FAULT_KINDS);
    fault_of(k, rng)
}

fn fault_of(k: u64, rng: &mut impl rand::Rng) -> (&'static str, Fault) {
    match k {
        0 => ("latency_beyond_timeout", Fault::Latency(TIMEOUT_MS + rng.gen_range(100..400))),
        1 => ("status_500", Fault::Status(500)),
        2 => ("status_503", Fault::Status(503)),
        3 => ("malformed", Fault::Malformed),
        4 => ("truncated", Fault::Truncated),
        5 => ("drop_before", Fault::DropBefore),
        6 => ("drop_after", Fault::DropAfter),
        7 => ("restart", Fault::Restart),
        8 => ("mastership_taken", Fault::MastershipTaken),
        9 => ("slow_drip", Fault::SlowDrip(rng.gen_range(20..120))),
        _ => (STORE_ALTERED, Fault::StoreAltered),
    }
}

impl Condition {
    /// Its name in the tally.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Condition::RmmpDenied => "rmmp_denied",
            Condition::RmmpUnanswered => "rmmp_unanswered",
            Condition::SessionCap => "session_cap",
        }
    }
}

impl Scenario {
    /// The scenario of session `index` of the run seeded `seed`.
    #[must_use]
    pub fn draw(seed: u64, index: u64) -> Self {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(
            seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index.wrapping_add(1),
        );
        if index < COVERING {
            return Self::covering(index, &mut rng);
        }
        let n = match rng.gen_range(0..10) {
            0..=1 => 0,
            2..=5 => 1,
            6..=8 => 2,
            _ => 3,
        };
        let faults = (0..n)
            .map(|_| {
                let (path, method) = TARGETS[rng.gen_range(0..TARGETS.len())];
                let (kind, fault) = fault_kind(&mut rng);
                let probability = if rng.gen_bool(0.7) { 1.0 } else { 0.5 };
                let rule = FaultRule {
                    path_contains: path.into(),
                    method,
                    fault,
                    probability,
                    remaining: Some(rng.gen_range(1..=2)),
                };
                (kind, rule)
            })
            .collect();
        let condition = match rng.gen_range(0..20) {
            0 => Some(Condition::RmmpDenied),
            1 => Some(Condition::RmmpUnanswered),
            2 => Some(Condition::SessionCap),
            _ => None,
        };
        let abort = match rng.gen_range(0..10) {
            0..=1 => Some(Abort::AtStage(STAGES[rng.gen_range(0..STAGES.len())])),
            2 => Some(Abort::AfterMs(rng.gen_range(0..400))),
            _ => None,
        };
        Self { index, faults, condition, abort }
    }

    /// Scenario `index` of the [`COVERING`] ones.
    fn covering(index: u64, rng: &mut impl rand::Rng) -> Self {
        let sure = |fault| FaultRule {
            path_contains: String::new(),
            method: None,
            fault,
            probability: 1.0,
            remaining: Some(1),
        };
        let mut s = Self { index, faults: Vec::new(), condition: None, abort: None };
        let conditions = [Condition::RmmpDenied, Condition::RmmpUnanswered, Condition::SessionCap];
        let stage = FAULT_KINDS + conditions.len() as u64;
        if index < FAULT_KINDS {
            let (kind, fault) = fault_of(index, rng);
            s.faults.push((kind, sure(fault)));
        } else if index < stage {
            s.condition = Some(conditions[(index - FAULT_KINDS) as usize]);
        } else if let Some(st) = STAGES.get((index - stage) as usize) {
            if *st == "rolled_back" {
                // A write stored otherwise: the read-back rolls it back.
                let rule = FaultRule {
                    path_contains: "tRivetGun?action=set".into(),
                    method: Some(Method::Post),
                    ..sure(Fault::StoreAltered)
                };
                s.faults.push((STORE_ALTERED, rule));
            }
            s.abort = Some(Abort::AtStage(st));
        } else {
            s.abort = Some(Abort::AfterMs(rng.gen_range(0..400)));
        }
        s
    }

    /// The RMMP policy and the opmode's manual flag this scenario sets.
    #[must_use]
    pub fn rmmp(&self) -> Option<RmmpPolicy> {
        match self.condition {
            Some(Condition::RmmpDenied) => Some(RmmpPolicy::Deny),
            Some(Condition::RmmpUnanswered) => Some(RmmpPolicy::Pending),
            _ => None,
        }
    }

    /// One line: the faults, the condition, the cancellation.
    #[must_use]
    pub fn describe(&self) -> String {
        let mut parts: Vec<String> = self
            .faults
            .iter()
            .map(|(k, r)| {
                let m = r.method.map_or(String::new(), |m| format!("{m:?} "));
                format!("{k} on {m}{:?} p={} ×{:?}", r.path_contains, r.probability, r.remaining)
            })
            .collect();
        if let Some(c) = self.condition {
            parts.push(c.name().into());
        }
        if let Some(a) = &self.abort {
            parts.push(format!("abort {a:?}"));
        }
        if parts.is_empty() {
            "no fault".into()
        } else {
            parts.join("; ")
        }
    }
}

/// What the checks found in one session.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Checked {
    /// How it ended (`verified`, `refused:rmmp_denied`, `aborted:restored`, …).
    pub outcome: String,
    /// Faults that fired, by kind (the conditions and the cancellation included).
    pub fired: Vec<String>,
    /// The tooldata is neither the backup nor a verified new value, or the
    /// session said it holds one and it holds the other.
    pub corrupted: Option<String>,
    /// Sessions of ours still open on the controller that the client knew
    /// (it had presented their cookie).
    pub open_sessions: usize,
    /// Sessions the controller opened for a request whose answer never
    /// reached the client (dropped after handling, or after the client's
    /// timeout): the client never learned their cookie, so no client can
    /// log them out; the controller's own session timeout ends them.
    pub orphaned: usize,
    /// A remote session holds mastership (or RMMP) after the session.
    pub mastership_held: Option<String>,
    /// Session logs that fail `audit verify` after `audit recover`, with why.
    pub unrecoverable: Vec<String>,
    /// Session logs checked.
    pub logs: usize,
}

impl Checked {
    /// Orphaned controller sessions beyond the answers this session lost.
    #[must_use]
    pub fn orphans_unexplained(&self) -> Option<(usize, usize)> {
        let lost = self.fired.iter().filter(|f| LOSE_THE_ANSWER.contains(&f.as_str())).count();
        (self.orphaned > lost).then_some((self.orphaned, lost))
    }

    /// Any of the five losses.
    #[must_use]
    pub fn lost_something(&self) -> bool {
        self.corrupted.is_some()
            || self.open_sessions > 0
            || self.orphans_unexplained().is_some()
            || self.mastership_held.is_some()
            || !self.unrecoverable.is_empty()
    }
}

/// The run's totals, as `toolcal soak` prints them.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct Tally {
    /// The run's seed.
    pub seed: u64,
    /// Sessions run.
    pub sessions: u64,
    /// Faults that fired, conditions and cancellations included.
    pub faults_injected: u64,
    /// The same by kind.
    pub faults_by_kind: BTreeMap<String, u64>,
    /// Loss: a tooldata equal to neither the backup nor a verified new value.
    pub corrupted_tooldata: u64,
    /// Loss: sessions left open on a controller.
    pub not_logged_out: u64,
    /// Not a loss of the client's: sessions opened by a request whose answer
    /// was lost before the client learned their cookie ([`Checked::orphaned`]).
    pub sessions_orphaned_by_lost_answers: u64,
    /// Loss: a session orphaned more controller sessions than it had
    /// answers lost ([`LOSE_THE_ANSWER`] faults that fired): the client
    /// opened sessions it then forgot, which no lost answer explains.
    pub orphans_beyond_lost_answers: u64,
    /// Loss: mastership (or RMMP) left held by a remote session.
    pub mastership_left_held: u64,
    /// Loss: a session log that fails `audit verify` after `audit recover`.
    pub mcap_unrecoverable: u64,
    /// Session logs checked.
    pub logs_checked: u64,
    /// Sessions by how they ended.
    pub outcomes: BTreeMap<String, u64>,
    /// The first losses, each with its session number and scenario.
    pub losses: Vec<String>,
}

impl Tally {
    /// Add one session.
    pub fn add(&mut self, scenario: &Scenario, c: &Checked) {
        self.sessions += 1;
        for f in &c.fired {
            self.faults_injected += 1;
            *self.faults_by_kind.entry(f.clone()).or_default() += 1;
        }
        *self.outcomes.entry(c.outcome.clone()).or_default() += 1;
        self.logs_checked += c.logs as u64;
        let mut loss = |what: String| {
            if self.losses.len() < 50 {
                self.losses.push(format!("session {}: {what} [{}]", scenario.index, scenario.describe()));
            }
        };
        if let Some(why) = &c.corrupted {
            loss(format!("corrupted tooldata: {why}"));
        }
        if c.open_sessions > 0 {
            loss(format!("{} session(s) left open", c.open_sessions));
        }
        if let Some(m) = &c.mastership_held {
            loss(format!("mastership left held: {m}"));
        }
        for u in &c.unrecoverable {
            loss(format!("log unrecoverable: {u}"));
        }
        let unexplained = c.orphans_unexplained();
        if let Some((orphaned, lost)) = unexplained {
            loss(format!("{orphaned} orphaned session(s), {lost} answer(s) lost"));
        }
        self.orphans_beyond_lost_answers += u64::from(unexplained.is_some());
        self.corrupted_tooldata += u64::from(c.corrupted.is_some());
        self.not_logged_out += u64::from(c.open_sessions > 0);
        self.sessions_orphaned_by_lost_answers += c.orphaned as u64;
        self.mastership_left_held += u64::from(c.mastership_held.is_some());
        self.mcap_unrecoverable += c.unrecoverable.len() as u64;
    }

    /// Sessions with a loss of each kind, summed.
    #[must_use]
    pub fn losses_counted(&self) -> u64 {
        self.corrupted_tooldata
            + self.not_logged_out
            + self.orphans_beyond_lost_answers
            + self.mastership_left_held
            + self.mcap_unrecoverable
    }

    /// The five loss counts are zero.
    #[must_use]
    pub fn clean(&self) -> bool {
        self.losses_counted() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_sessions_of_every_run_meet_every_kind_where_it_must_fire() {
        for seed in [0, 11, 12] {
            let first: Vec<Scenario> = (0..COVERING).map(|i| Scenario::draw(seed, i)).collect();
            let kinds: std::collections::BTreeSet<&str> =
                first.iter().flat_map(|s| s.faults.iter().map(|(k, _)| *k)).collect();
            assert_eq!(kinds.len() as u64, FAULT_KINDS, "{kinds:?}");
            for (k, r) in first.iter().flat_map(|s| &s.faults) {
                assert_eq!((r.probability, r.remaining), (1.0, Some(1)), "{k}: sure to fire, once");
            }
            for c in [Condition::RmmpDenied, Condition::RmmpUnanswered, Condition::SessionCap] {
                assert!(first.iter().any(|s| s.condition == Some(c) && s.faults.is_empty()), "{c:?}");
            }
            for st in STAGES {
                assert!(first.iter().any(|s| s.abort == Some(Abort::AtStage(st))), "{st}");
            }
            assert!(first.iter().any(|s| matches!(s.abort, Some(Abort::AfterMs(_)))));
            assert!(LOSE_THE_ANSWER.iter().all(|k| kinds.contains(k) || *k == CANCELLED));
        }
    }

    #[test]
    fn scenarios_are_reproducible_and_cover_every_kind() {
        assert_eq!(Scenario::draw(11, 700), Scenario::draw(11, 700));
        // Past the covering sessions, which every seed shares.
        assert_ne!(Scenario::draw(11, 700), Scenario::draw(12, 700));
        let all: Vec<Scenario> = (0..2000).map(|i| Scenario::draw(11, i)).collect();
        let kinds: std::collections::BTreeSet<&str> =
            all.iter().flat_map(|s| s.faults.iter().map(|(k, _)| *k)).collect();
        assert_eq!(kinds.len(), 11, "{kinds:?}");
        for c in [Condition::RmmpDenied, Condition::RmmpUnanswered, Condition::SessionCap] {
            assert!(all.iter().any(|s| s.condition == Some(c)), "{c:?}");
        }
        for st in STAGES {
            assert!(all.iter().any(|s| s.abort == Some(Abort::AtStage(st))), "{st}");
        }
        assert!(all.iter().any(|s| matches!(s.abort, Some(Abort::AfterMs(_)))));
        assert!(all.iter().any(|s| s.faults.is_empty() && s.condition.is_none() && s.abort.is_none()));
    }

    #[test]
    fn a_loss_is_counted_and_named() {
        let s = Scenario::draw(1, 3);
        let mut t = Tally::default();
        t.add(&s, &Checked { outcome: "verified".into(), logs: 1, ..Default::default() });
        assert!(t.clean());
        t.add(&s, &Checked { outcome: "unknown".into(), open_sessions: 1, ..Default::default() });
        assert!(!t.clean());
        assert_eq!((t.sessions, t.not_logged_out, t.outcomes["unknown"]), (2, 1, 1));
        assert!(t.losses[0].starts_with("session 3: 1 session(s) left open"), "{:?}", t.losses);
        // An orphan is explained by an answer lost in the same session, and
        // only by one.
        let mut t = Tally::default();
        let dropped = Checked { fired: vec!["drop_after".into()], orphaned: 1, ..Default::default() };
        t.add(&s, &dropped);
        assert!(t.clean(), "{:?}", t.losses);
        t.add(&s, &Checked { fired: vec!["status_500".into()], orphaned: 1, ..Default::default() });
        t.add(&s, &Checked { orphaned: 2, ..dropped });
        assert_eq!(t.orphans_beyond_lost_answers, 2, "{:?}", t.losses);
        assert!(t.losses[1].contains("2 orphaned session(s), 1 answer(s) lost"), "{:?}", t.losses);
    }
}
