//! The machine driven on literal answers: a simulated controller (a few
//! fields, no I/O) answers each action, and faults are injected at every
//! kind of action, at every occurrence, in every way a request can fail.
//! Each run is checked against what the simulated controller holds.

use super::*;
use crate::rws::wire::Item;
use std::collections::{BTreeMap, HashMap};

const BEFORE: &str = "[TRUE,[[0,0,370.5],[1,0,0,0]],[2.5,[0,0,150],[1,0,0,0],0,0,0]]";
const TOOL: &str = "tRivetGun";
const MODULE: &str = "TcToolData";

/// A record the disk did not take.
fn disk_full() -> KeepError {
    KeepError::Hook { store: "the test's store", source: "No space left on device (os error 28)".into() }
}

/// The kinds of action, for counting and for aiming faults.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
enum Kind {
    Probe,
    Properties,
    State,
    Read,
    Record,
    Backup,
    Rmmp,
    Master,
    MasterRead,
    Write,
    Persist,
    ReadPersisted,
    Release,
    Tcp,
}

const KINDS: [Kind; 14] = [
    Kind::Probe,
    Kind::Properties,
    Kind::State,
    Kind::Read,
    Kind::Record,
    Kind::Backup,
    Kind::Rmmp,
    Kind::Master,
    Kind::MasterRead,
    Kind::Write,
    Kind::Persist,
    Kind::ReadPersisted,
    Kind::Release,
    Kind::Tcp,
];

/// How a request fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fault {
    /// The controller answers 403 and does nothing.
    Refused,
    /// The controller does it, and the answer is lost.
    Lost,
    /// The request never arrives (a dropped connection).
    Dropped,
    /// 500, nothing done.
    Server,
}

const FAULTS: [Fault; 4] = [Fault::Refused, Fault::Lost, Fault::Dropped, Fault::Server];

fn kind(a: &Action) -> Kind {
    match a {
        Action::Probe => Kind::Probe,
        Action::ReadProperties { .. } => Kind::Properties,
        Action::ReadState => Kind::State,
        Action::ReadValue { .. } => Kind::Read,
        Action::Record(_) => Kind::Record,
        Action::KeepBackup { .. } => Kind::Backup,
        Action::RequestRmmp { .. } => Kind::Rmmp,
        Action::RequestMastership => Kind::Master,
        Action::ReadMastership => Kind::MasterRead,
        Action::Write { .. } => Kind::Write,
        Action::Persist { .. } => Kind::Persist,
        Action::ReadPersisted { .. } => Kind::ReadPersisted,
        Action::Release => Kind::Release,
        Action::ReadTcp { .. } => Kind::Tcp,
        Action::Pause(_) | Action::Finish => Kind::Probe,
    }
}

/// A controller reduced to what the write-back touches.
struct Sim {
    value: String,
    persisted: String,
    prev: Option<String>,
    held: bool,
    opmode: &'static str,
    execution: &'static str,
    rmmp: &'static str,
    /// The controller stores a different value than sent (a firmware that
    /// rounds or a hand at the pendant at that moment).
    alter_writes: bool,
    /// The controller reads the tframe's quaternion conjugated.
    conjugates: bool,
    /// Mastership is dropped between the grant and the first check.
    drops_mastership: usize,
    /// The RWS session is renewed (a re-authentication) just before the
    /// write or persist of these occurrences (0-based, counted over both):
    /// the new session holds no mastership, and the shell sends nothing.
    renew_before: Vec<usize>,
    writes_seen: usize,
    /// Someone at the FlexPendant sets this value at the first release.
    pendant_at_release: Option<&'static str>,
    fault: Option<(Kind, usize, Fault)>,
    /// The fault recurs at every later occurrence too (a controller that
    /// stays broken), not only at the `nth`.
    persistent: bool,
    counts: HashMap<Kind, usize>,
    fired: bool,
    actions: Vec<Action>,
}

impl Sim {
    fn new() -> Self {
        Self {
            value: BEFORE.into(),
            persisted: BEFORE.into(),
            prev: Some(BEFORE.into()),
            held: false,
            opmode: "AUTO",
            execution: "stopped",
            rmmp: "GRANTED",
            alter_writes: false,
            conjugates: false,
            drops_mastership: 0,
            renew_before: Vec::new(),
            writes_seen: 0,
            pendant_at_release: None,
            fault: None,
            persistent: false,
            counts: HashMap::new(),
            fired: false,
            actions: Vec::new(),
        }
    }

    /// The same controller, its history of actions forgotten.
    fn clone_state(&self) -> Self {
        Self {
            value: self.value.clone(),
            persisted: self.persisted.clone(),
            prev: self.prev.clone(),
            renew_before: self.renew_before.clone(),
            counts: HashMap::new(),
            actions: Vec::new(),
            fired: false,
            ..*self
        }
    }

    fn with_fault(kind: Kind, nth: usize, fault: Fault) -> Self {
        Self { fault: Some((kind, nth, fault)), ..Self::new() }
    }

    fn module_text(&self) -> String {
        let prev =
            self.prev.as_ref().map(|p| format!("  PERS tooldata {TOOL}Prev := {p};\n")).unwrap_or_default();
        format!("MODULE {MODULE}\n  PERS tooldata {TOOL} := {};\n{prev}ENDMODULE\n", self.persisted)
    }

    fn err(&self, f: Fault, path: &str) -> RwsError {
        match f {
            Fault::Refused => RwsError::Controller {
                path: path.into(),
                http_status: 403,
                code: -1073445859,
                name: None,
                message: "refused".into(),
            },
            Fault::Lost | Fault::Dropped => {
                RwsError::Transport { method: "POST", path: path.into(), message: "connection reset".into() }
            }
            Fault::Server => RwsError::Http { path: path.into(), status: 500 },
        }
    }

    fn robtarget(iso: &crate::math::Iso3) -> RobTarget {
        let q = crate::math::AbbQuaternion::from_unit_quat(&iso.rotation).0;
        let t = iso.translation.vector;
        RobTarget { position_mm: [t.x, t.y, t.z], quaternion: q, conf: [0.0; 4], external: [9e9; 6] }
    }

    /// Answer one action; `None` for a fault-free "do it".
    fn answer(&mut self, action: &Action) -> Event {
        if matches!(action, Action::Write { .. } | Action::Persist { .. }) {
            let i = self.writes_seen;
            self.writes_seen += 1;
            if self.renew_before.contains(&i) {
                // What the shell does: the new session holds nothing.
                self.held = false;
                return Event::SessionRenewed;
            }
        }
        self.actions.push(action.clone());
        let k = kind(action);
        let n = *self.counts.entry(k).and_modify(|c| *c += 1).or_insert(0);
        let fault = match self.fault {
            Some((fk, fnth, f)) if fk == k && (fnth == n || (self.persistent && n > fnth)) => {
                self.fired = true;
                Some(f)
            }
            _ => None,
        };
        // A fault that does nothing answers at once; `Lost` does the work
        // and then loses the answer.
        let apply = !matches!(fault, Some(Fault::Refused | Fault::Dropped | Fault::Server));
        let outcome = |s: &Self| fault.map_or(Ok(()), |f| Err(s.err(f, "/rw")));
        match action {
            Action::Probe => Event::Probed(outcome(self)),
            Action::ReadProperties { symbol, .. } => {
                if let Some(f) = fault {
                    return Event::Properties(Err(self.err(f, "/props")));
                }
                let exists = symbol == TOOL || (symbol == &format!("{TOOL}Prev") && self.prev.is_some());
                if !exists {
                    return Event::Properties(Err(RwsError::Http { path: "/props".into(), status: 404 }));
                }
                let mut fields = BTreeMap::new();
                fields.insert("symtyp".into(), "per".into());
                fields.insert("dattyp".into(), "tooldata".into());
                fields.insert("symburl".into(), format!("RAPID/T_ROB1/{MODULE}/{symbol}"));
                Event::Properties(Ok(Item { class: "rap-sympropvar".into(), title: None, fields }))
            }
            Action::ReadState => Event::State(match fault {
                Some(f) => Err(self.err(f, "/state")),
                None => Ok(ControllerState {
                    opmode: self.opmode.into(),
                    execution: self.execution.into(),
                    ctrlstate: "motoron".into(),
                }),
            }),
            Action::ReadValue { symbol, .. } => {
                assert_eq!(symbol, TOOL);
                Event::Value(match fault {
                    Some(f) => Err(self.err(f, "/data")),
                    None => Ok(self.value.clone()),
                })
            }
            Action::Record(r) => {
                Event::Recorded(r.clone(), if fault.is_some() { Err(disk_full()) } else { Ok(()) })
            }
            Action::KeepBackup { .. } => {
                Event::BackedUp(if fault.is_some() { Err(disk_full()) } else { Ok(Some("b.mod".into())) })
            }
            Action::RequestRmmp { .. } => Event::Rmmp(match fault {
                Some(f) => Err(self.err(f, "/users/rmmp")),
                None => Ok(self.rmmp.into()),
            }),
            Action::RequestMastership => {
                if apply {
                    self.held = true;
                }
                Event::Answered(outcome(self))
            }
            Action::ReadMastership => {
                if self.drops_mastership > 0 && self.held {
                    self.drops_mastership -= 1;
                    self.held = false;
                }
                Event::Mastership(match fault {
                    Some(f) => Err(self.err(f, "/rw/mastership")),
                    None => Ok(Mastership {
                        mastership: if self.held { "remote" } else { "nomaster" }.into(),
                        held_by_me: self.held,
                    }),
                })
            }
            Action::Write { symbol, literal, .. } => {
                if fault.is_none() && !self.held {
                    return Event::Answered(Err(self.err(Fault::Refused, "/data")));
                }
                if apply {
                    let stored = if self.alter_writes && literal != BEFORE {
                        literal.replace(",371.2]", ",372.2]")
                    } else {
                        literal.clone()
                    };
                    if symbol == TOOL {
                        self.value = stored;
                    } else {
                        self.prev = Some(stored);
                    }
                }
                Event::Answered(outcome(self))
            }
            Action::Persist { .. } => {
                if apply {
                    self.persisted = self.value.clone();
                }
                Event::Answered(outcome(self))
            }
            Action::ReadPersisted { .. } => Event::PersistedCopy(match fault {
                Some(f) => Err(self.err(f, "/module")),
                None => Ok(self.module_text()),
            }),
            Action::Release => {
                if apply {
                    self.held = false;
                }
                if let Some(v) = self.pendant_at_release.take() {
                    self.value = v.into();
                }
                Event::Answered(outcome(self))
            }
            Action::ReadTcp { .. } => {
                if let Some(f) = fault {
                    return Event::Tcp(Err(self.err(f, "/robtarget")));
                }
                let flange = crate::math::Iso3::from_parts(
                    nalgebra::Translation3::new(1200.0, 50.0, 900.0),
                    crate::math::UnitQuat::from_rotation_matrix(&crate::math::rotation_from_euler_zyx_deg(
                        10.0, 80.0, -5.0,
                    )),
                );
                let held = ToolData::parse(&self.value).unwrap();
                let mut ft = held.tframe.to_iso().unwrap();
                if self.conjugates {
                    ft.rotation = ft.rotation.inverse();
                }
                Event::Tcp(Ok(TcpReading {
                    flange: Self::robtarget(&flange),
                    with_tool: Self::robtarget(&(flange * ft)),
                    active_tool: Some("tool0".into()),
                }))
            }
            Action::Pause(_) => Event::Paused,
            Action::Finish => unreachable!("the driver stops at Finish"),
        }
    }
}

fn calibrated() -> ToolData {
    ToolData::parse("[TRUE,[[0.8,-0.4,371.2],[0.99998,0.004,-0.003,0.0]],[2.5,[0,0,150],[1,0,0,0],0,0,0]]")
        .unwrap()
}

fn proposal(calibrated_for: Option<&str>) -> Proposal<'_> {
    Proposal { calibrated_for, tooldata: calibrated(), position_only: false }
}

fn target() -> WriteTarget {
    WriteTarget { task: "T_ROB1".into(), module: None, tool: TOOL.into() }
}

fn policy() -> WriteBackPolicy {
    WriteBackPolicy { rmmp_polls: 1, ..WriteBackPolicy::default() }
}

fn run_with(sim: &mut Sim, policy: &WriteBackPolicy) -> WriteBackReport {
    let mut m = Machine::new("http://vc", Dialect::Rws1, &target(), &proposal(Some(TOOL)), policy);
    let mut a = m.start();
    for _ in 0..200 {
        if a == Action::Finish {
            assert!(m.is_done());
            return m.into_report();
        }
        let e = sim.answer(&a);
        a = m.step(e);
    }
    panic!("the machine did not finish in 200 steps: {:?}", sim.actions);
}

fn run(sim: &mut Sim) -> WriteBackReport {
    run_with(sim, &policy())
}

fn same(a: &str, b: &str) -> bool {
    same_at_controller_precision(&ToolData::parse(a).unwrap(), &ToolData::parse(b).unwrap())
}

/// What must hold after any run, whatever failed.
fn check_invariants(sim: &Sim, r: &WriteBackReport, what: &str) {
    let new = r.new.clone().unwrap_or_default();
    let writes_of_new = sim
        .actions
        .iter()
        .filter(|a| matches!(a, Action::Write { symbol, literal, .. } if symbol == TOOL && *literal == new))
        .count();
    assert!(writes_of_new <= 1, "{what}: the new value was sent {writes_of_new} times");
    // The `writing` record comes before any write of the tool.
    let first_write =
        sim.actions.iter().position(|a| matches!(a, Action::Write { symbol, .. } if symbol == TOOL));
    let writing =
        sim.actions.iter().position(|a| matches!(a, Action::Record(s) if s.stage == Stage::Writing));
    if let Some(w) = first_write {
        assert!(writing.is_some_and(|p| p < w), "{what}: a write before the `writing` record");
    }
    match &r.outcome {
        WriteBackOutcome::Verified => {
            assert!(same(&sim.value, &new), "{what}: verified but the controller holds {}", sim.value);
            assert!(same(&sim.persisted, &new), "{what}: verified but the module holds {}", sim.persisted);
            assert_eq!(r.holds, Holds::New, "{what}");
        }
        WriteBackOutcome::Refused { .. } | WriteBackOutcome::DryRun => {
            assert!(first_write.is_none(), "{what}: refused after a write");
            assert_eq!(sim.value, BEFORE, "{what}");
            assert_eq!(r.holds, Holds::Old, "{what}");
        }
        WriteBackOutcome::NotWritten { .. } => {
            assert!(same(&sim.value, BEFORE), "{what}: 'not written' but the controller holds {}", sim.value);
            assert_eq!(r.holds, Holds::Old, "{what}");
        }
        WriteBackOutcome::RolledBack { .. } => {
            assert!(same(&sim.value, BEFORE), "{what}: rolled back but the controller holds {}", sim.value);
            assert!(
                same(&sim.persisted, BEFORE),
                "{what}: rolled back but the module holds {}",
                sim.persisted
            );
            assert_eq!(r.holds, Holds::Old, "{what}");
        }
        WriteBackOutcome::Unknown { check, .. } => {
            assert!(check.contains(BEFORE), "{what}: the advice names the backup");
        }
    }
    // `holds` never claims what the controller does not hold.
    match r.holds.as_str() {
        "new" => assert!(same(&sim.value, &new), "{what}: holds new, the controller has {}", sim.value),
        "old" => assert!(same(&sim.value, BEFORE), "{what}: holds old, the controller has {}", sim.value),
        _ => {}
    }
    // Mastership is released on every path a release answered.
    let release_faulted = matches!(sim.fault, Some((Kind::Release | Kind::MasterRead, _, _))) && sim.fired;
    if !release_faulted {
        assert!(!sim.held, "{what}: mastership still held at the end ({:?})", r.outcome);
    }
    // Every stage the report lists was offered to the sink, in order.
    let offered: Vec<Stage> = sim
        .actions
        .iter()
        .filter_map(|a| if let Action::Record(s) = a { Some(s.stage) } else { None })
        .collect();
    let listed: Vec<Stage> = r.stages.iter().map(|s| s.stage).collect();
    assert_eq!(offered, listed, "{what}");
}

#[test]
fn a_clean_write_back_takes_the_documented_steps_and_is_verified() {
    let mut sim = Sim::new();
    let r = run(&mut sim);
    assert_eq!(r.outcome, WriteBackOutcome::Verified, "{}", r.summary());
    check_invariants(&sim, &r, "clean");
    let kinds: Vec<Kind> = sim.actions.iter().map(kind).collect();
    use Kind::*;
    assert_eq!(
        kinds,
        [
            Probe,
            Properties,
            State,
            Read,
            Record,
            Backup,
            Properties,
            Record,
            Master,
            MasterRead,
            Write,
            Write,
            Record,
            Read,
            Persist,
            Record,
            Release,
            Read,
            ReadPersisted,
            Record,
            Tcp,
            Record
        ],
    );
    let stages: Vec<&str> = r.stages.iter().map(|s| s.stage.as_str()).collect();
    assert_eq!(stages, ["read_before", "writing", "written", "persisted", "read_back", "tcp_check"]);
    assert_eq!(r.prev_symbol.as_deref(), Some("tRivetGunPrev"));
    assert_eq!(sim.prev.as_deref(), Some(BEFORE), "the Prev PERS holds the backup");
    assert_eq!(r.backup_file.as_deref(), Some("b.mod"));
    let c = r.tcp_check.as_ref().expect("checked");
    assert!(c.position_mm < 1e-6 && c.angle_deg < 1e-6, "{c:?}");
}

#[test]
fn every_stage_against_every_fault_ends_in_what_the_controller_holds() {
    let mut fired = BTreeMap::<Kind, usize>::new();
    let mut runs = 0;
    // Each fault on a clean run, and on runs that roll back by
    // themselves (a controller that stores another value, one that reads
    // the quaternion otherwise), so that the rollback meets faults too.
    for (k, base) in KINDS.into_iter().flat_map(|k| [(k, 0), (k, 1), (k, 2)]) {
        for (nth, persistent) in (0..4).flat_map(|n| [(n, false), (n, true)]) {
            for f in FAULTS {
                let mut sim = Sim {
                    persistent,
                    alter_writes: base == 1,
                    conjugates: base == 2,
                    ..Sim::with_fault(k, nth, f)
                };
                // RMMP is asked only in MANUAL.
                if k == Kind::Rmmp {
                    sim.opmode = "MANR";
                }
                let r = run(&mut sim);
                let what = format!(
                    "{f:?} at {k:?} #{nth}{} on run {base}",
                    if persistent { " and after" } else { "" }
                );
                check_invariants(&sim, &r, &what);
                runs += 1;
                if sim.fired {
                    *fired.entry(k).or_default() += 1;
                }
            }
        }
    }
    // The matrix reached every kind of action (no fault aimed at nothing).
    for k in KINDS {
        assert!(fired.get(&k).copied().unwrap_or(0) > 0, "no fault ever fired at {k:?}");
    }
    assert_eq!(runs, KINDS.len() * 3 * 8 * FAULTS.len());
}

#[test]
fn a_write_refused_by_the_controller_is_not_written_and_the_old_value_verified() {
    let mut sim = Sim::with_fault(Kind::Write, 1, Fault::Refused);
    let r = run(&mut sim);
    assert!(matches!(r.outcome, WriteBackOutcome::NotWritten { .. }), "{:?}", r.outcome);
    assert!(!r.written);
    assert_eq!(sim.value, BEFORE);
    let last = r.stages.last().unwrap();
    assert_eq!((last.stage, last.ok), (Stage::ReadBack, true));
}

#[test]
fn a_lost_answer_is_settled_by_reading_never_by_sending_again() {
    // Applied, answer lost: the read shows the new value, unpersisted →
    // rolled back.
    let mut sim = Sim::with_fault(Kind::Write, 1, Fault::Lost);
    let r = run(&mut sim);
    assert!(
        matches!(&r.outcome, WriteBackOutcome::RolledBack { message } if message.contains("answer was lost"))
    );
    assert_eq!(sim.value, BEFORE);
    check_invariants(&sim, &r, "lost, applied");
    // Not applied, answer lost: the read shows the old value → not written.
    let mut sim = Sim::with_fault(Kind::Write, 1, Fault::Dropped);
    let r = run(&mut sim);
    assert!(
        matches!(&r.outcome, WriteBackOutcome::NotWritten { message } if message.contains("not applied"))
    );
    check_invariants(&sim, &r, "lost, not applied");
}

#[test]
fn a_controller_that_stores_another_value_is_rolled_back_under_mastership() {
    let mut sim = Sim { alter_writes: true, ..Sim::new() };
    let r = run(&mut sim);
    assert!(
        matches!(&r.outcome, WriteBackOutcome::RolledBack { message } if message.contains("read-back differs"))
    );
    // Rolled back before the module was persisted with the wrong value.
    let persists_before_rollback = sim
        .actions
        .iter()
        .take_while(|a| !matches!(a, Action::Write { literal, .. } if literal == BEFORE))
        .filter(|a| matches!(a, Action::Persist { .. }))
        .count();
    assert_eq!(persists_before_rollback, 0);
    check_invariants(&sim, &r, "altered");
}

#[test]
fn a_controller_reading_the_quaternion_otherwise_is_rolled_back_naming_the_convention() {
    let mut sim = Sim { conjugates: true, ..Sim::new() };
    let r = run(&mut sim);
    match &r.outcome {
        WriteBackOutcome::RolledBack { message } => assert!(message.contains("convention"), "{message}"),
        other => panic!("{other:?}"),
    }
    assert!(r
        .tcp_check
        .as_ref()
        .is_some_and(|c| c.position_mm > TCP_CHECK_MM || c.angle_deg > TCP_CHECK_DEG));
    check_invariants(&sim, &r, "conjugated");
}

#[test]
fn mastership_lost_before_the_write_is_asked_for_again_then_refused() {
    let mut sim = Sim { drops_mastership: 1, ..Sim::new() };
    let r = run(&mut sim);
    assert_eq!(r.outcome, WriteBackOutcome::Verified, "{}", r.summary());
    assert_eq!(sim.actions.iter().filter(|a| **a == Action::RequestMastership).count(), 2);
    check_invariants(&sim, &r, "lost once");
    let mut sim = Sim { drops_mastership: 2, ..Sim::new() };
    let r = run(&mut sim);
    assert!(
        matches!(&r.outcome, WriteBackOutcome::Refused { cause: Cause::ControllerState, message } if message.contains("lost")),
        "{:?}",
        r.outcome
    );
    check_invariants(&sim, &r, "lost twice");
}

#[test]
fn a_record_that_cannot_be_kept_stops_the_write_before_it_is_sent() {
    for nth in 0..2 {
        let mut sim = Sim::with_fault(Kind::Record, nth, Fault::Refused);
        let r = run(&mut sim);
        assert!(
            matches!(&r.outcome, WriteBackOutcome::Refused { cause: Cause::Audit, .. }),
            "record #{nth}: {:?}",
            r.outcome
        );
        assert!(!sim.actions.iter().any(|a| matches!(a, Action::Write { .. })));
    }
    // The `written` record lost: the write is undone.
    let mut sim = Sim::with_fault(Kind::Record, 2, Fault::Refused);
    let r = run(&mut sim);
    assert!(matches!(r.outcome, WriteBackOutcome::RolledBack { .. }), "{:?}", r.outcome);
    assert_eq!(sim.value, BEFORE);
}

#[test]
fn a_dry_run_reads_and_decides_and_sends_nothing() {
    let mut sim = Sim::new();
    let r = run_with(&mut sim, &WriteBackPolicy { dry_run: true, ..policy() });
    assert_eq!(r.outcome, WriteBackOutcome::DryRun);
    assert!(r.new.is_some() && r.change_digest.is_some());
    assert!(!sim.actions.iter().any(|a| matches!(a, Action::Write { .. } | Action::RequestMastership)));
}

#[test]
fn manual_mode_needs_rmmp_and_robotware_8_is_told_what_to_do() {
    let mut sim = Sim { opmode: "MANR", rmmp: "DENIED", ..Sim::new() };
    let r = run(&mut sim);
    assert!(matches!(r.outcome, WriteBackOutcome::Refused { cause: Cause::RmmpDenied, .. }));
    let mut sim = Sim { opmode: "MANR", rmmp: "PENDING", ..Sim::new() };
    let r = run(&mut sim);
    assert!(matches!(r.outcome, WriteBackOutcome::Refused { cause: Cause::RmmpUnanswered, .. }));
    let mut sim = Sim { opmode: "MANR", ..Sim::new() };
    assert_eq!(run(&mut sim).outcome, WriteBackOutcome::Verified);
    // RWS 2.0 answers RMMP as unsupported.
    let mut m = Machine::new("https://vc", Dialect::Rws2, &target(), &proposal(Some(TOOL)), &policy());
    let mut sim = Sim { opmode: "MANR", ..Sim::new() };
    let mut a = m.start();
    while a != Action::Finish {
        let e = match &a {
            Action::RequestRmmp { .. } => Event::Rmmp(Err(RwsError::Unsupported { what: "RMMP".into() })),
            other => sim.answer(other),
        };
        a = m.step(e);
    }
    match m.into_report().outcome {
        WriteBackOutcome::Refused { cause: Cause::WriteAccess, message } => {
            assert!(message.contains("FlexPendant"), "{message}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn running_rapid_writes_without_persisting_when_allowed() {
    let mut sim = Sim { execution: "running", ..Sim::new() };
    let r = run(&mut sim);
    assert!(matches!(r.outcome, WriteBackOutcome::Refused { cause: Cause::ControllerState, .. }));
    let mut sim = Sim { execution: "running", ..Sim::new() };
    let r = run_with(&mut sim, &WriteBackPolicy { allow_running: true, ..policy() });
    assert_eq!(r.outcome, WriteBackOutcome::Verified);
    assert!(!sim.actions.iter().any(|a| matches!(a, Action::Persist { .. } | Action::ReadPersisted { .. })));
    assert!(r.persisted.as_deref().is_some_and(|p| p.starts_with("not persisted")));
}

#[test]
fn an_answer_out_of_turn_stops_the_machine() {
    let mut m = Machine::new("http://vc", Dialect::Rws1, &target(), &proposal(Some(TOOL)), &policy());
    assert_eq!(m.start(), Action::Probe);
    assert_eq!(m.step(Event::Paused), Action::Finish);
    assert!(matches!(m.report().outcome, WriteBackOutcome::Refused { cause: Cause::Internal, .. }));
}

#[test]
fn names_are_refused_before_any_request() {
    let t = WriteTarget { tool: "tRivetGun;value".into(), ..target() };
    let mut m = Machine::new("http://vc", Dialect::Rws1, &t, &proposal(None), &policy());
    assert_eq!(m.start(), Action::Finish);
    assert!(matches!(m.report().outcome, WriteBackOutcome::Refused { cause: Cause::ToolName, .. }));
}

/// Run a write-back for `k` actions, then "crash": the answer to the
/// `k`-th action (already applied by the controller) never reaches the
/// machine. Returns what the journal kept: the last stage recorded, the
/// backup and the value being written.
fn crash_after(sim: &mut Sim, policy: &WriteBackPolicy, k: usize) -> Option<Interrupted> {
    let mut m = Machine::new("http://vc", Dialect::Rws1, &target(), &proposal(Some(TOOL)), policy);
    let mut a = m.start();
    let (mut stage, mut before, mut new) = (None, None, None);
    for _ in 0..k {
        if a == Action::Finish {
            return None; // finished before the crash: nothing to resume
        }
        let e = sim.answer(&a);
        if let Event::Recorded(r, Ok(())) = &e {
            stage = Some(r.stage);
            match r.stage {
                Stage::ReadBefore => before.clone_from(&r.value),
                Stage::Writing => new.clone_from(&r.value),
                _ => {}
            }
        }
        a = m.step(e);
    }
    if a == Action::Finish {
        return None;
    }
    // The process is gone, and with it its RWS session and mastership.
    sim.held = false;
    sim.fault = None;
    Some(Interrupted { stage: stage?, before: before?, new })
}

/// The index of the first action of a clean run of `sim` (its own state,
/// not consumed) that `is` picks.
fn position_in_clean_run(sim: &Sim, policy: &WriteBackPolicy, is: impl Fn(&Action) -> bool) -> usize {
    let mut s = sim.clone_state();
    run_with(&mut s, policy);
    s.actions.iter().position(is).expect("the clean run has that action")
}

fn resume(sim: &mut Sim, policy: &WriteBackPolicy, i: &Interrupted) -> (WriteBackReport, Vec<Action>) {
    let mut m = Machine::resume("http://vc", Dialect::Rws1, &target(), i, policy, (3, Duration::ZERO));
    let from = sim.actions.len();
    let mut a = m.start();
    for _ in 0..200 {
        if a == Action::Finish {
            assert!(m.is_done());
            return (m.into_report(), sim.actions[from..].to_vec());
        }
        let e = sim.answer(&a);
        a = m.step(e);
    }
    panic!("the resumed machine did not finish in 200 steps: {:?}", &sim.actions[from..]);
}

/// Crash recovery resumes the same machine: a write-back killed after
/// every action in turn (of a clean run, of one whose write is stored
/// otherwise, of one whose controller reads the quaternion otherwise;
/// RAPID stopped and running) is resumed from its journaled stage, and
/// ends in what the controller holds, the new value never sent again.
#[test]
fn a_write_back_killed_after_any_action_resumes_to_what_the_controller_holds() {
    let mut outcomes = BTreeMap::<String, usize>::new();
    // RAPID running or stopped at the write, and at the resume (a program
    // stopped, or started, while the service was down).
    for (base, (ran, running)) in (0..3).flat_map(|b| {
        [(false, false), (true, true), (true, false), (false, true)].into_iter().map(move |r| (b, r))
    }) {
        {
            let policy = WriteBackPolicy { allow_running: true, ..policy() };
            let mut clean = Sim { alter_writes: base == 1, conjugates: base == 2, ..Sim::new() };
            if ran {
                clean.execution = "running";
            }
            let n = {
                let mut s = Sim { actions: Vec::new(), ..clean.clone_state() };
                run_with(&mut s, &policy);
                s.actions.len()
            };
            for k in 0..=n {
                let mut sim = clean.clone_state();
                let what = format!("killed after action {k} of run {base} (running {ran}, then {running})");
                let Some(i) = crash_after(&mut sim, &policy, k) else {
                    // Killed before `read_before` was journaled, or after the end.
                    continue;
                };
                sim.execution = if running { "running" } else { "stopped" };
                let persisted_before = sim.persisted.clone();
                let (r, actions) = resume(&mut sim, &policy, &i);
                let new = i.new.clone().unwrap_or_default();
                assert!(
                    !actions.iter().any(|a| matches!(a, Action::Write { literal, .. } if *literal == new)),
                    "{what}: the new value was sent again: {actions:?}"
                );
                if !i.stage.write_may_have_happened() {
                    assert!(actions.is_empty(), "{what}: nothing was sent, nothing is read");
                    assert!(same(&sim.value, BEFORE), "{what}");
                }
                match &r.outcome {
                    WriteBackOutcome::Verified => {
                        assert!(same(&sim.value, &new), "{what}: verified, holds {}", sim.value);
                        if !running {
                            assert!(same(&sim.persisted, &new), "{what}: verified, module {}", sim.persisted);
                        }
                        assert!(r.tcp_check.is_some(), "{what}: verified without the TCP check");
                    }
                    WriteBackOutcome::NotWritten { .. } | WriteBackOutcome::RolledBack { .. } => {
                        assert!(same(&sim.value, BEFORE), "{what}: old, holds {}", sim.value);
                        // Running or not: "old" is said only of a module
                        // copy that holds the old value too.
                        assert!(same(&sim.persisted, BEFORE), "{what}: old, module {}", sim.persisted);
                        assert_eq!(r.holds, Holds::Old, "{what}");
                        // A clean write found applied is never undone: the
                        // module copy is made to hold it, as the machine
                        // would have, and it is verified.
                        assert!(
                            !(base == 0 && r.written),
                            "{what}: a clean applied write ended {:?}",
                            r.outcome
                        );
                    }
                    // A write the controller stored otherwise cannot be told
                    // from someone else's value after a crash: kept, named.
                    WriteBackOutcome::Unknown { .. } if base == 1 && r.changed_by_other.is_some() => {
                        assert!(same(&sim.value, r.changed_by_other.as_deref().unwrap()), "{what}");
                        assert!(!actions.iter().any(|a| matches!(a, Action::Write { .. })), "{what}");
                    }
                    // The tool holds the old value and the module copy the
                    // one written, and RAPID runs: nothing can make the copy
                    // right, so it is named.
                    WriteBackOutcome::Unknown { message, .. }
                        if running && same(&sim.value, BEFORE) && !same(&sim.persisted, BEFORE) =>
                    {
                        assert_eq!(r.holds, Holds::Old, "{what}");
                        assert!(
                            message.contains("save TcToolData from the FlexPendant"),
                            "{what}: {message}"
                        );
                        // No attempt can persist under a running task: the
                        // backup is written once at most, not again and again.
                        let backups = actions
                            .iter()
                            .filter(|a| matches!(a, Action::Write { literal, .. } if literal == BEFORE));
                        assert!(backups.count() <= 1, "{what}: the backup written again: {actions:?}");
                        assert!(
                            message.contains("persisted TcToolData holds")
                                || message.contains("persisted module TcToolData may still hold"),
                            "{what}: {message}"
                        );
                        let key = if message.contains("may still hold") {
                            "UnknownModule"
                        } else {
                            "OldToolNewModule"
                        };
                        *outcomes.entry(key.into()).or_default() += 1;
                    }
                    other => panic!("{what}: no fault after the crash, yet {other:?}"),
                }
                // A write stored otherwise, or read otherwise, is never verified.
                if base > 0 {
                    assert!(r.outcome != WriteBackOutcome::Verified, "{what}: {:?}", r.outcome);
                }
                assert!(!sim.held, "{what}: mastership held after the resume");
                // Nothing is persisted where RAPID runs.
                if running {
                    assert_eq!(sim.persisted, persisted_before, "{what}: persisted while RAPID runs");
                }
                *outcomes
                    .entry(format!("{:?}", r.settlement()).split('(').next().unwrap().to_string())
                    .or_default() += 1;
            }
        }
    }
    // The crash points reached every way a resume can end.
    for k in ["New", "Old", "RolledBack", "UnknownModule", "OldToolNewModule"] {
        assert!(outcomes.contains_key(k), "no resume ended {k}: {outcomes:?}");
    }
}

/// A fault in the resumed machine's own requests ends it in what the
/// controller holds too.
#[test]
fn a_resumed_write_back_meets_every_fault_and_still_says_what_the_controller_holds() {
    let policy = policy();
    let mut fired = BTreeMap::<Kind, usize>::new();
    // Killed just after the write was applied (its answer lost with the
    // process), and just after the persist; and on a controller that reads
    // the quaternion otherwise, so that the resume rolls back and its
    // rollback meets the faults too.
    for (crash_at, stage, conjugates) in [
        (Kind::Write, Stage::Writing, false),
        (Kind::Persist, Stage::Written, false),
        (Kind::Persist, Stage::Written, true),
    ] {
        let mut sim0 = Sim { conjugates, ..Sim::new() };
        let tool_write = |a: &Action| match a {
            Action::Write { symbol, .. } => symbol == TOOL,
            other => kind(other) == crash_at,
        };
        let at = position_in_clean_run(&sim0, &policy, |a| kind(a) == crash_at && tool_write(a)) + 1;
        let i = crash_after(&mut sim0, &policy, at).expect("interrupted");
        assert_eq!(i.stage, stage);
        for k in KINDS {
            for nth in 0..3 {
                for f in FAULTS {
                    let mut sim = Sim { fault: Some((k, nth, f)), ..sim0.clone_state() };
                    let (r, actions) = resume(&mut sim, &policy, &i);
                    let what = format!(
                        "{f:?} at {k:?} #{nth} in the resume after {crash_at:?} (conjugates {conjugates})"
                    );
                    let new = i.new.clone().unwrap();
                    assert!(
                        !actions
                            .iter()
                            .any(|a| matches!(a, Action::Write { literal, .. } if *literal == new)),
                        "{what}"
                    );
                    match r.holds {
                        Holds::New => assert!(same(&sim.value, &new), "{what}: holds new, has {}", sim.value),
                        Holds::Old => {
                            assert!(same(&sim.value, BEFORE), "{what}: holds old, has {}", sim.value)
                        }
                        Holds::Unknown => {
                            assert!(matches!(r.outcome, WriteBackOutcome::Unknown { .. }), "{what}")
                        }
                    }
                    match &r.outcome {
                        WriteBackOutcome::Verified => assert!(same(&sim.persisted, &new), "{what}"),
                        WriteBackOutcome::RolledBack { .. } => {
                            assert!(same(&sim.persisted, BEFORE), "{what}")
                        }
                        _ => {}
                    }
                    let release_faulted = matches!(k, Kind::Release | Kind::MasterRead) && sim.fired;
                    assert!(!sim.held || release_faulted, "{what}: mastership held");
                    if sim.fired {
                        *fired.entry(k).or_default() += 1;
                    }
                }
            }
        }
    }
    // The faults met the resume's every kind of request (a resume sends no
    // probe, keeps no backup and asks no RMMP).
    for k in KINDS {
        let expected = !matches!(k, Kind::Probe | Kind::Backup | Kind::Rmmp);
        assert_eq!(fired.contains_key(&k), expected, "{k:?}: {fired:?}");
    }
}

/// A stop asked while a rollback waits between attempts does not abandon
/// the rollback (only a resumed machine's wait for its controller ends).
#[test]
fn a_stop_during_a_rollback_pause_does_not_abandon_the_rollback() {
    let mut sim = Sim { alter_writes: true, fault: Some((Kind::Write, 2, Fault::Refused)), ..Sim::new() };
    let mut m = Machine::new("http://vc", Dialect::Rws1, &target(), &proposal(Some(TOOL)), &policy());
    let mut a = m.start();
    let mut cancelled = 0;
    while a != Action::Finish {
        let e = if matches!(a, Action::Pause(_)) {
            assert!(!m.waiting_for_controller());
            cancelled += 1;
            Event::Cancelled
        } else {
            sim.answer(&a)
        };
        a = m.step(e);
    }
    assert!(cancelled > 0, "the rollback paused");
    let r = m.into_report();
    assert!(matches!(r.outcome, WriteBackOutcome::RolledBack { .. }), "{:?}", r.outcome);
    assert!(same(&sim.value, BEFORE));
}

#[test]
fn a_value_someone_else_set_after_the_interruption_is_kept_and_named() {
    let policy = policy();
    let mut sim = Sim::new();
    let k = position_in_clean_run(&sim, &policy, |a| matches!(a, Action::Persist { .. }));
    let i = crash_after(&mut sim, &policy, k).expect("interrupted");
    sim.value = PENDANT.into();
    let (r, actions) = resume(&mut sim, &policy, &i);
    assert_eq!(sim.value, PENDANT, "the technician's value stays");
    assert!(
        !actions.iter().any(|a| matches!(a, Action::Write { .. } | Action::Persist { .. })),
        "{actions:?}"
    );
    assert_eq!(r.settlement(), Settlement::Changed(ToolData::parse(PENDANT).unwrap().to_string()));
    assert_eq!(r.holds, Holds::Unknown);
}

#[test]
fn a_resume_waits_for_a_restarting_controller_and_stops_when_told() {
    let policy = policy();
    let mut sim0 = Sim::new();
    let k = position_in_clean_run(&sim0, &policy, |a| matches!(a, Action::Persist { .. })) + 1;
    let i = crash_after(&mut sim0, &policy, k).expect("interrupted");
    // Unreachable for two tries, then up: verified after two pauses.
    let mut sim =
        Sim { fault: Some((Kind::Properties, 0, Fault::Dropped)), persistent: true, ..sim0.clone_state() };
    let mut m =
        Machine::resume("http://vc", Dialect::Rws1, &target(), &i, &policy, (3, Duration::from_secs(1)));
    let mut a = m.start();
    let mut pauses = 0;
    while a != Action::Finish {
        if matches!(a, Action::Pause(_)) {
            pauses += 1;
            if pauses == 2 {
                sim.fault = None;
            }
        }
        let e = sim.answer(&a);
        a = m.step(e);
    }
    assert_eq!(pauses, 2);
    assert_eq!(m.report().outcome, WriteBackOutcome::Verified, "{}", m.report().summary());
    // Told to stop while waiting: unknown, nothing sent.
    let mut m =
        Machine::resume("http://vc", Dialect::Rws1, &target(), &i, &policy, (3, Duration::from_secs(1)));
    assert!(matches!(m.start(), Action::ReadProperties { .. }));
    let e = Event::Properties(Err(RwsError::Transport {
        method: "GET",
        path: "/".into(),
        message: "refused".into(),
    }));
    assert!(matches!(m.step(e), Action::Pause(_)));
    assert_eq!(m.step(Event::Cancelled), Action::Finish);
    assert!(matches!(m.report().settlement(), Settlement::Unknown(w) if w.contains("stopped")));
}

const PENDANT: &str = "[TRUE,[[3,3,380],[1,0,0,0]],[2.5,[0,0,150],[1,0,0,0],0,0,0]]";

#[test]
fn a_value_someone_else_set_after_the_write_is_kept_never_rolled_back() {
    let mut sim = Sim { pendant_at_release: Some(PENDANT), ..Sim::new() };
    let r = run(&mut sim);
    assert_eq!(sim.value, PENDANT, "the technician's value stays");
    match &r.outcome {
        WriteBackOutcome::Unknown { message, .. } => {
            assert!(message.contains("changed by someone else") && message.contains(BEFORE), "{message}")
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(r.holds, Holds::Unknown);
    // No write of the backup after the release.
    let release = sim.actions.iter().position(|a| *a == Action::Release).unwrap();
    assert!(!sim.actions[release..].iter().any(|a| matches!(a, Action::Write { .. })));
    check_invariants(&sim, &r, "pendant");
}

#[test]
fn a_finished_machine_stays_finished() {
    let mut sim = Sim::new();
    let mut m = Machine::new("http://vc", Dialect::Rws1, &target(), &proposal(Some(TOOL)), &policy());
    let mut a = m.start();
    while a != Action::Finish {
        let e = sim.answer(&a);
        a = m.step(e);
    }
    assert_eq!(m.step(Event::Paused), Action::Finish);
    assert_eq!(m.start(), Action::Finish);
    assert_eq!(m.report().outcome, WriteBackOutcome::Verified);
}

/// A session renewed inside the mastership span, before each write-class
/// action in turn: nothing goes out under the new session without
/// mastership; it is asked for again and the write resumes (the new value
/// still sent once); a second renewal refuses, and the tool holds a known
/// value.
#[test]
fn a_session_renewed_inside_the_mastership_span_asks_again_once_then_refuses() {
    for at in 0..3 {
        let mut sim = Sim { renew_before: vec![at], ..Sim::new() };
        let r = run(&mut sim);
        check_invariants(&sim, &r, &format!("renewed before write-class action {at}"));
        assert_eq!(r.outcome, WriteBackOutcome::Verified, "renewed before {at}: {:?}", r.outcome);
        assert!(same(&sim.value, &r.new.clone().unwrap()));
        assert!(same(&sim.persisted, &sim.value), "persisted after the renewal at {at}");
        assert!(!sim.held, "released");
    }
    // Renewed before the tool's write (1), and again before that write
    // resumed (2): refused, the tool never written.
    let mut sim = Sim { renew_before: vec![1, 2], ..Sim::new() };
    let r = run(&mut sim);
    check_invariants(&sim, &r, "renewed twice");
    match &r.outcome {
        WriteBackOutcome::Refused { cause: Cause::ControllerState, message } => {
            assert!(message.contains("renewed twice"), "{message}");
        }
        other => panic!("renewed twice: {other:?}"),
    }
    assert!(same(&sim.value, BEFORE), "the tool keeps its value: {}", sim.value);
    assert!(!sim.actions.iter().any(|a| matches!(a, Action::Write { symbol, .. } if symbol == TOOL)));
    assert!(!sim.held);
}
