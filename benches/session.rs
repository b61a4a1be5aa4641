//! The cell service's session (issue #10): `toolcal demo` wall time with
//! its per-step breakdown (target ≤ 1 s), and a `push` on loopback — the
//! whole safe write-back: properties, state, backup, mastership, Prev, set,
//! set-syncpers, release, read-back, module check, logout, with its session
//! log synced to disk (target ≤ 50 ms). A bench binary (not criterion)
//! because percentiles and the step breakdown are the targets. Results:
//! docs/BENCHMARKS.md.

use std::time::{Duration, Instant};
use toolcal::rws::client::{ClientOptions, Credentials, Format};
use toolcal::service::session::{
    self, AuditOptions, ControllerTarget, MeasurementSource, PushRequest, SessionRequest,
};
use toolcal::service::writeback::{WriteBackPolicy, WriteTarget};
use toolcal::service::Context;
use toolcal::virtual_controller::{Controller, Handle, ServerConfig, DEFAULT_MODULES};

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 - 1.0) * q) as usize]
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let dir = std::env::temp_dir().join(format!("toolcal-bench-session-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ctx = Context::default();
    rt.block_on(async {
        // toolcal demo, in process (the binary adds its start, ~10 ms).
        let mut totals = Vec::new();
        let mut steps: Vec<(String, Vec<f64>)> = Vec::new();
        for k in 0..20 {
            let d = toolcal::sim::demo::run(
                &toolcal::sim::demo::DemoOptions { seed: k, out_dir: dir.clone() },
                &ctx,
            )
            .await
            .unwrap();
            assert!(d.report.write_back.as_ref().unwrap().verified);
            for (name, ms) in d.timings_ms {
                if name == "total" {
                    totals.push(ms);
                    continue;
                }
                match steps.iter_mut().find(|(n, _)| *n == name) {
                    Some((_, v)) => v.push(ms),
                    None => steps.push((name, vec![ms])),
                }
            }
        }
        println!(
            "demo: 20 runs, wall time p50 {:.1} ms, max {:.1} ms",
            pct(&mut totals, 0.5),
            pct(&mut totals, 1.0)
        );
        for (name, mut v) in steps {
            println!("  {name:<16} p50 {:>7.2} ms", pct(&mut v, 0.5));
        }

        // push on loopback, RWS 1.0.
        let fixture = format!("{}/fixtures/virtual-cell", env!("CARGO_MANIFEST_DIR"));
        let report = session::run(SessionRequest::offline(MeasurementSource::Dir(fixture.into())), &ctx)
            .await
            .unwrap();
        let h = Handle::start(Controller::new("bench", &DEFAULT_MODULES).unwrap(), ServerConfig::default())
            .await
            .unwrap();
        let mut lat = Vec::new();
        for k in 0..120 {
            let req = PushRequest {
                result: toolcal::service::ToolResult::Calibration(Box::new(report.clone())),
                report_bytes: serde_json::to_vec(&report).unwrap(),
                source: "bench".into(),
                controller: ControllerTarget {
                    url: h.base_url.clone(),
                    options: ClientOptions::rws1(Format::Xhtml, Duration::from_secs(5)),
                    credentials: Credentials::default(),
                },
                target: WriteTarget { task: "T_ROB1".into(), module: None, tool: "tRivetGun".into() },
                policy: WriteBackPolicy::default(),
                audit: AuditOptions {
                    dir: dir.clone(),
                    durability: toolcal::audit::Durability::Disk,
                    command: "push".into(),
                    html: true,
                },
                stage_hook: None,
            };
            let t = Instant::now();
            let r = session::push(req, &ctx).await.unwrap();
            let ms = t.elapsed().as_secs_f64() * 1e3;
            assert!(r.write_back().unwrap().verified);
            if k >= 20 {
                lat.push(ms);
            }
        }
        println!(
            "push (RWS 1.0, loopback, log synced, HTML report): {} runs, p50 {:.2} ms, p99 {:.2} ms",
            lat.len(),
            pct(&mut lat, 0.5),
            pct(&mut lat, 0.99)
        );
        h.stop().await;
    });
    let _ = std::fs::remove_dir_all(&dir);
}
