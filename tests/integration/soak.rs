//! Cancelled sessions and the fault soak: a session task
//! aborted at each write-back stage leaves the controller holding the
//! backup or the new value it verified, no session of ours open, nobody
//! remote holding mastership, and a session log that verifies (ending in
//! `interrupted`); `toolcal soak --sessions 200 --seed 11 --json` finds no
//! loss with faults injected. Also the other evidence commands' shells:
//! `toolcal study` and `toolcal fit --repeat`.

use crate::cli::{temp_dir, toolcal};
use std::sync::{Arc, OnceLock};
use std::time::Duration;
use toolcal::audit::{check::verify, read_log};
use toolcal::rapid::{Record as _, ToolData};
use toolcal::rws::client::{ClientOptions, Credentials, Format};
use toolcal::service::apply::same_at_controller_precision;
use toolcal::service::session::{self, AuditOptions, ControllerTarget, MeasurementSource, SessionRequest};
use toolcal::service::writeback::{Settlement, StageHook, WriteBackPolicy};
use toolcal::service::Context;
use toolcal::sim::demo::virtual_cell_files;
use toolcal::virtual_controller::controller::Holder;
use toolcal::virtual_controller::{Controller, Handle, ServerConfig, DEFAULT_MODULES};

const NOMINAL: &str = "[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_cancelled_at_any_write_stage_leaves_the_controller_settled() {
    let files = virtual_cell_files(&toolcal::cell::Scene::thesis_like(), 5);
    for stage in ["read_before", "writing", "written", "persisted", "read_back"] {
        let h = Handle::start(
            Controller::new("IRB4400-toolcal", &DEFAULT_MODULES).unwrap(),
            ServerConfig::default(),
        )
        .await
        .unwrap();
        let dir = temp_dir(&format!("cancel-{stage}"));
        let mut req = SessionRequest::offline(MeasurementSource::Files {
            source: "virtual cell".into(),
            files: files.clone(),
        });
        req.tool = Some("tRivetGun".into());
        req.controller = Some(ControllerTarget {
            url: h.base_url.clone(),
            options: ClientOptions::rws1(Format::Xhtml, Duration::from_secs(2)),
            credentials: Credentials::default(),
        });
        req.write_back = Some(WriteBackPolicy::default());
        req.audit = Some(AuditOptions {
            dir: dir.clone(),
            durability: toolcal::audit::Durability::Disk,
            command: "test".into(),
            html: false,
        });
        let slot: Arc<OnceLock<tokio::task::AbortHandle>> = Arc::default();
        let s2 = slot.clone();
        req.stage_hook = Some(StageHook(Arc::new(move |r| {
            if r.stage.as_str() == stage {
                s2.get().unwrap().abort();
            }
            Ok(())
        })));
        let ctx = Context::default();
        let (go, ready) = tokio::sync::oneshot::channel::<()>();
        let c2 = ctx.clone();
        let task = tokio::spawn(async move {
            ready.await.unwrap();
            session::run(req, &c2).await
        });
        slot.set(task.abort_handle()).unwrap();
        go.send(()).unwrap();
        let joined = task.await;
        let finished = if stage == "read_back" { joined.as_ref().ok() } else { None };
        if let Some(result) = finished {
            // The read-back is the write-back's last stage: the session may
            // finish without yielding again, so the abort never lands (seen
            // once in CI). Then it must have ended verified, and the
            // controller be settled as after any other session.
            let report = result.as_ref().expect("the session ended");
            let wb = report.write_back.as_ref().expect("a write-back report");
            assert!(wb.verified, "{stage}: {}", wb.summary());
            assert_eq!(h.sessions(), 0, "{stage}: no session left open");
            let held = h.with_controller(|c| c.mastership.get("rapid").copied());
            assert!(!matches!(held, Some(Holder::Session(_))), "{stage}: mastership {held:?}");
            continue;
        }
        assert!(joined.as_ref().is_err_and(|e| e.is_cancelled()), "{stage}: the task was cancelled");
        let settled = ctx.aborts.settle().await;
        assert_eq!(settled.len(), 1, "{stage}: one guard ran");
        let s = &settled[0];
        assert!(s.logged_out, "{stage}: the guard logged out");
        // The protected state, read from the controller itself.
        assert_eq!(h.sessions(), 0, "{stage}: no session left open");
        let held = h.with_controller(|c| c.mastership.get("rapid").copied());
        assert!(!matches!(held, Some(Holder::Session(_))), "{stage}: mastership {held:?}");
        let now =
            ToolData::parse(&h.with_controller(|c| c.symbol("tRivetGun").unwrap().to_string())).unwrap();
        let backup = ToolData::parse(NOMINAL).unwrap();
        match (&s.settlement, stage) {
            // Nothing had been sent yet.
            (None, "read_before" | "writing") => {
                assert!(same_at_controller_precision(&now, &backup), "{stage}: {now}")
            }
            (Some(Settlement::New(v)), _) => {
                assert!(same_at_controller_precision(&now, &ToolData::parse(v).unwrap()), "{stage}");
                assert!(!same_at_controller_precision(&now, &backup), "{stage}: a new value");
            }
            (Some(Settlement::Old), _) => assert!(same_at_controller_precision(&now, &backup), "{stage}"),
            // Written and not yet persisted: the resumed write-back finds the
            // module copy still old and rolls back, as the uninterrupted one
            // would have; the tool and its module both hold the backup.
            (Some(Settlement::RolledBack(why)), _) => {
                assert!(same_at_controller_precision(&now, &backup), "{stage}: {now}");
                assert!(why.contains("persisted"), "{stage}: {why}");
                let module =
                    h.with_controller(|c| c.persisted_module_text("TcToolData").unwrap().to_string());
                let m = toolcal::rapid::module::parse_module(&module).unwrap();
                let v = m.find("tRivetGun").and_then(|d| d.value.as_ref()).unwrap();
                let persisted = ToolData::from_value(v, "tRivetGun").unwrap();
                assert!(same_at_controller_precision(&persisted, &backup), "{stage}: {module}");
            }
            // The read-back was the write-back's last step: it returned
            // verified before the cancellation took effect, and its report
            // stands; the guard only logged out.
            (None, "read_back") => {
                assert_eq!(s.write_back_holds, Some(toolcal::service::writeback::Holds::New), "{stage}");
                assert!(!same_at_controller_precision(&now, &backup), "{stage}: a new value");
            }
            other => panic!("{stage}: {other:?}"),
        }

        // The log is whole and says it was interrupted after the stage.
        let logs: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect();
        assert_eq!(logs.len(), 1, "{stage}");
        let log = read_log(&std::fs::read(&logs[0]).unwrap(), true);
        let v = verify(&log);
        assert!(v.problems.is_empty(), "{stage}: {:?}", v.problems);
        assert_eq!(v.steps.last().map(String::as_str), Some("interrupted"), "{stage}: {:?}", v.steps);
        // A cancellation lands at the task's next yield: a request whose
        // answer is already there when it is read does not yield, so the
        // session may record a later stage first (seen in CI under load).
        // The last stage recorded is the cancelled one or a later one, and
        // the guard's settlement agrees with it.
        let order = ["read_before", "writing", "written", "persisted", "read_back"];
        let last_stage = v.steps.iter().rev().find(|s| order.contains(&s.as_str())).map(String::as_str);
        let rank = |s: &str| order.iter().position(|o| *o == s);
        assert!(
            last_stage.and_then(rank) >= rank(stage),
            "{stage}: the stage it was cancelled after is recorded: {:?}",
            v.steps
        );
        match last_stage {
            // Persisted: the resumed write-back verified the new value.
            Some("persisted" | "read_back") => {
                assert!(
                    matches!(s.settlement, Some(Settlement::New(_)) | None),
                    "{stage}: {:?}",
                    s.settlement
                )
            }
            // Applied, and persisted or not by the time the task stopped:
            // verified, or rolled back because the module copy was old.
            Some("written") => assert!(
                matches!(s.settlement, Some(Settlement::New(_) | Settlement::RolledBack(_))),
                "{stage}: {:?}",
                s.settlement
            ),
            _ => {}
        }
        h.stop().await;
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn the_soak_of_200_sessions_finds_no_loss() {
    use toolcal::sim::soak::plan::{Scenario, CANCELLED, COVERING, LOSE_THE_ANSWER};
    let (sessions, seed) = (200u64, 11);
    let out = toolcal()
        .args(["soak", "--sessions", &sessions.to_string(), "--seed", &seed.to_string(), "--json"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["sessions"], sessions);
    for loss in [
        "corrupted_tooldata",
        "not_logged_out",
        "orphans_beyond_lost_answers",
        "mastership_left_held",
        "mcap_unrecoverable",
    ] {
        assert_eq!(v[loss], 0, "{loss}: {}", v["losses"]);
    }
    assert_eq!(v["logs_checked"], sessions);
    // What fired, against the plan: the first COVERING sessions carry each
    // fault kind sure to fire once (counted when the controller used up
    // the rule), and cancellations after read_before, writing, written and
    // persisted, which always land (read_back and rolled_back may end the
    // session without another yield, and the delayed one may come late).
    let plan: Vec<Scenario> = (0..COVERING).map(|i| Scenario::draw(seed, i)).collect();
    let fired = |k: &str| v["faults_by_kind"][k].as_u64().unwrap_or(0);
    for (k, _) in plan.iter().flat_map(|s| &s.faults) {
        assert!(fired(k) >= 1, "{k} planned sure to fire; fired {:?}", v["faults_by_kind"]);
    }
    assert!(fired(CANCELLED) >= 4, "{:?}", v["faults_by_kind"]);
    // Orphans: only a lost answer can hide a session's cookie from the
    // client, so the run's orphans are bounded by the answers lost (and
    // session by session, by orphans_beyond_lost_answers above).
    let lost: u64 = LOSE_THE_ANSWER.iter().map(|k| fired(k)).sum();
    let orphaned = v["sessions_orphaned_by_lost_answers"].as_u64().unwrap();
    assert!(orphaned <= lost, "{orphaned} orphaned sessions, {lost} answers lost");
    // The endings the covering sessions make: a clean write, a rollback
    // (store_altered on the write), RMMP denied and unanswered, a
    // cancellation before the write and one after the persisted write.
    let outcomes = v["outcomes"].as_object().unwrap();
    for kind in [
        "verified",
        "rolled_back",
        "refused:rmmp_denied",
        "refused:rmmp_unanswered",
        "aborted:settled_new",
        "aborted:before_write",
    ] {
        assert!(outcomes.contains_key(kind), "{kind} missing from {outcomes:?}");
    }
}

#[test]
fn the_study_command_writes_its_figures_tables_and_data() {
    let dir = temp_dir("study-cli");
    let out = toolcal()
        .args([
            "study",
            "--scale",
            "0.01",
            "--only",
            "circle_points,planning",
            "--out",
            dir.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in ["circle_points.csv", "circle_points.svg", "planning.csv", "planning.svg", "RESULTS.md"] {
        let text = std::fs::read_to_string(dir.join(f)).unwrap_or_default();
        assert!(text.len() > 100, "{f}: {} bytes", text.len());
    }
    let md = std::fs::read_to_string(dir.join("RESULTS.md")).unwrap();
    assert!(
        md.contains("## circle_points") && md.contains("## planning") && !md.contains("## cylinder_points")
    );
    // The CSV's header and one row per estimator, point count and metric.
    let csv = std::fs::read_to_string(dir.join("circle_points.csv")).unwrap();
    assert!(csv.starts_with("estimator,n,arc_deg,metric,value,crlb,trials,failed\n"));
    assert_eq!(csv.lines().count(), 1 + 16 * 2 * 3, "16 counts × 2 estimators × 3 statistics");
    let bad = toolcal().args(["study", "--only", "nope"]).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown study"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn fit_repeat_times_the_fit_in_process() {
    let file = crate::cli::fixture("virtual-cell/barrel_cylinder.csv");
    let out = toolcal().args(["fit", "cylinder", &file, "--json", "--repeat", "20"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let t = &v["timing"];
    assert_eq!(t["repeat"], 20);
    let (min, med, mean) =
        (t["min_us"].as_f64().unwrap(), t["median_us"].as_f64().unwrap(), t["mean_us"].as_f64().unwrap());
    assert!(min > 0.0 && min <= med && min <= mean, "{t}");
    // The fit itself is unchanged by timing it.
    let plain = toolcal().args(["fit", "cylinder", &file, "--json"]).output().unwrap();
    let p: serde_json::Value = serde_json::from_slice(&plain.stdout).unwrap();
    assert_eq!(p["radius"], v["radius"]);
    let bad = toolcal().args(["fit", "cylinder", &file, "--repeat", "3", "--method", "ga"]).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
}
