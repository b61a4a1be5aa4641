//! `toolcal serve` (issue #11): from `tcRequest` raised, with the
//! measurement set already in the inbox, to `tcReply` written — the whole
//! tool exchange on loopback: the change seen on the subscription, the set
//! taken and journaled, the session (fits, gates, write-back under
//! mastership with read-back, MCAP synced), the answer written and
//! confirmed. Target ≤ 200 ms. Then the CPU an idle `serve` process uses
//! over 10 s with its subscription up (target: none worth measuring).
//! Then that process's peak memory while 40 clients send maximum-size
//! uploads at once and the robot asks for an exchange (target < 400 MiB).
//! A bench binary (not criterion): percentiles and a CPU reading are the
//! targets. Results: docs/BENCHMARKS.md.

use std::time::{Duration, Instant};
use toolcal::cell::Scene;
use toolcal::rws::client::{ClientOptions, Credentials, Format, RwsClient};
use toolcal::serve::config::CellConfig;
use toolcal::service::session::ControllerTarget;
use toolcal::virtual_controller::{Controller, Handle, ServerConfig, DEFAULT_MODULES};

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 - 1.0) * q) as usize]
}

fn drop_set(inbox: &std::path::Path, name: &str, seed: u64) {
    let d = inbox.join(name);
    std::fs::create_dir_all(&d).unwrap();
    for (f, b) in toolcal::sim::demo::virtual_cell_files(&Scene::thesis_like(), seed) {
        std::fs::write(d.join(f), b).unwrap();
    }
    std::fs::write(d.join("ready"), b"").unwrap();
}

fn reply(h: &Handle) -> i64 {
    h.with_controller(|c| c.symbol("tcReply").and_then(|v| v.parse::<f64>().ok()).map_or(-1, |v| v as i64))
}

async fn raise(c: &RwsClient, n: i64) {
    // The robot program writes tcRequest from RAPID; over RWS it needs
    // mastership, which the service holds for a moment while it answers.
    let v = n.to_string();
    for _ in 0..200 {
        match c.with_mastership("rapid", || c.set_symbol("T_ROB1", Some("TcExchange"), "tcRequest", &v)).await
        {
            Ok(()) => return,
            Err(toolcal::rws::client::RwsError::Controller { code: -1073445862, .. }) => {
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
            // The controller closes a kept-alive connection every 400
            // requests and the mastership taken on it goes with it: the
            // release answers "not held"; the value read back settles it.
            Err(toolcal::rws::client::RwsError::Controller { code: -1073445880, .. })
                if c.symbol_value("T_ROB1", Some("TcExchange"), "tcRequest").await.ok().as_deref()
                    == Some(&v) =>
            {
                return
            }
            Err(e) => panic!("raising {n}: {e}"),
        }
    }
    panic!("raising {n}: mastership never free");
}

/// utime + stime of `pid`, in clock ticks (/proc/PID/stat fields 14, 15).
fn cpu_ticks(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

/// A `/proc/PID/status` field in KiB (`VmHWM`: the peak resident set).
fn vm_kib(pid: u32, field: &str) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = s.lines().find(|l| l.starts_with(field))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let base = std::env::temp_dir().join(format!("toolcal-bench-serve-{}", std::process::id()));
    let (inbox, state) = (base.join("inbox"), base.join("state"));
    std::fs::create_dir_all(&inbox).unwrap();
    rt.block_on(async {
        let mut c = Controller::new("IRB4400-toolcal", &DEFAULT_MODULES).unwrap();
        c.running = true;
        let h = Handle::start(c, ServerConfig::default()).await.unwrap();
        let config = CellConfig {
            controller_url: Some(h.base_url.clone()),
            tool: Some("tRivetGun".into()),
            inbox: Some(inbox.clone()),
            state: Some(state.clone()),
            ..CellConfig::default()
        };
        let controller = ControllerTarget {
            url: h.base_url.clone(),
            options: ClientOptions::rws1(Format::Xhtml, Duration::from_secs(5)),
            credentials: Credentials::default(),
        };
        let running = toolcal::serve::start(toolcal::serve::ServeOptions {
            config,
            controller,
            token: None,
            context: toolcal::service::Context::default(),
        })
        .await
        .unwrap();
        let robot = RwsClient::new(&h.base_url, Credentials::default(), Format::Xhtml, Duration::from_secs(5)).unwrap();
        // Let the watcher subscribe.
        tokio::time::sleep(Duration::from_millis(500)).await;
        let n_runs = 30;
        let mut ms = Vec::new();
        for n in 1..=n_runs {
            drop_set(&inbox, &format!("set-{n:03}"), n as u64);
            let t = Instant::now();
            raise(&robot, n).await;
            while reply(&h) != n {
                tokio::time::sleep(Duration::from_micros(500)).await;
            }
            ms.push(t.elapsed().as_secs_f64() * 1e3);
            let st = h.with_controller(|c| c.symbol("tcStatus").map(String::from)).unwrap_or_default();
            assert_eq!(st, "1", "exchange {n} verified");
        }
        println!(
            "serve: tcRequest raised (set in the inbox) -> tcReply written, {n_runs} exchanges: p50 {:.1} ms, p95 {:.1} ms, max {:.1} ms (target <= 200 ms)",
            pct(&mut ms, 0.5),
            pct(&mut ms, 0.95),
            pct(&mut ms, 1.0)
        );
        let _ = robot.logout().await;
        running.stop().await;

        // An idle `serve` process: CPU over 10 s with the subscription up.
        let exe = env!("CARGO_BIN_EXE_toolcal");
        let state2 = base.join("state-idle");
        let mut child = std::process::Command::new(exe)
            .args(["serve", "--controller", &h.base_url, "--tool", "tRivetGun", "--inbox"])
            .arg(&inbox)
            .arg("--state")
            .arg(&state2)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let mut line = String::new();
        std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().unwrap()), &mut line).unwrap();
        tokio::time::sleep(Duration::from_secs(2)).await;
        let tick = 100.0; // USER_HZ on Linux
        let (c0, t0) = (cpu_ticks(child.id()).unwrap_or(0), Instant::now());
        tokio::time::sleep(Duration::from_secs(10)).await;
        let (c1, dt) = (cpu_ticks(child.id()).unwrap_or(0), t0.elapsed().as_secs_f64());
        let cpu_s = (c1 - c0) as f64 / tick;
        println!(
            "serve idle: {cpu_s:.2} s of CPU in {dt:.1} s ({:.2}% of one core; /proc ticks of 10 ms)",
            100.0 * cpu_s / dt
        );
        // The same process under load: 40 clients each send a
        // maximum-size upload at once (retrying on 503 as told), while the
        // robot asks for an exchange; peak RSS from /proc/PID/status (VmHWM).
        let url = line.trim().to_string();
        let rss0 = vm_kib(child.id(), "VmHWM").unwrap_or(0);
        drop_set(&inbox, "set-load", 99);
        let max = toolcal::serve::http::MAX_UPLOAD_BYTES;
        let http = reqwest::Client::new();
        let t = Instant::now();
        let uploads: Vec<_> = (0..40)
            .map(|i| {
                let (http, url) = (http.clone(), url.clone());
                tokio::spawn(async move {
                    let head = format!("{{\"name\": \"big-{i:02}\", \"files\": {{\"barrel_cylinder.csv\": \"");
                    let tail = "\"}}";
                    let mut body = head.into_bytes();
                    body.resize(max - tail.len(), b'7');
                    body.extend_from_slice(tail.as_bytes());
                    let body = axum::body::Bytes::from(body);
                    let mut codes = Vec::new();
                    for _ in 0..60 {
                        let r = http
                            .post(format!("{url}/api/measurements"))
                            .header("content-type", "application/json")
                            .body(body.clone())
                            .send()
                            .await;
                        let code = r.map(|r| r.status().as_u16()).unwrap_or(0);
                        codes.push(code);
                        // 503 before the body is read: hyper then closes the
                        // connection, and a client still sending its body
                        // may see the reset (0) instead of the answer.
                        if code != 503 && code != 0 {
                            break;
                        }
                        tokio::time::sleep(Duration::from_secs(1)).await;
                    }
                    codes
                })
            })
            .collect();
        let robot = RwsClient::new(&h.base_url, Credentials::default(), Format::Xhtml, Duration::from_secs(5)).unwrap();
        let n = n_runs + 1;
        let te = Instant::now();
        raise(&robot, n).await;
        while reply(&h) != n {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        let exchange_ms = te.elapsed().as_secs_f64() * 1e3;
        let st = h.with_controller(|c| c.symbol("tcStatus").map(String::from)).unwrap_or_default();
        let mut finals = std::collections::BTreeMap::<u16, usize>::new();
        let (mut busy, mut reset) = (0, 0);
        for u in uploads {
            let codes = u.await.unwrap();
            busy += codes.iter().filter(|c| **c == 503).count();
            reset += codes.iter().filter(|c| **c == 0).count();
            *finals.entry(*codes.last().unwrap_or(&0)).or_default() += 1;
        }
        let rss1 = vm_kib(child.id(), "VmHWM").unwrap_or(0);
        println!(
            "serve under load: 40 concurrent {} MiB uploads (each retried on 503 or a reset: {busy} 503s, {reset} resets; final answers {finals:?}) \
             in {:.1} s, with an exchange meanwhile (tcStatus {st}, {exchange_ms:.0} ms): peak RSS {:.0} MiB \
             (idle peak before: {:.0} MiB; target < 400 MiB)",
            max >> 20,
            t.elapsed().as_secs_f64(),
            rss1 as f64 / 1024.0,
            rss0 as f64 / 1024.0
        );
        let _ = robot.logout().await;
        let _ = child.kill();
        let _ = child.wait();
        h.stop().await;
    });
    let _ = std::fs::remove_dir_all(&base);
}
