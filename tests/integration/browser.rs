//! The operator's page in a real browser: Debian's Chromium,
//! driven through chromedriver by a WebDriver client (fantoccini). An
//! operator approves a held session by clicking its button, and the test
//! checks that the robot got the new tool.
//!
//! `.ci/run` installs `chromium` and `chromium-driver` and sets
//! `TOOLCAL_REQUIRE_BROWSER=1`, so there this test cannot be skipped; on a
//! machine without them it says so and passes vacuously.
//! `TOOLCAL_SCREENSHOT_DIR=docs/img` writes the screenshots of
//! `docs/OPERATIONS.md`.

use crate::serve::{client, drop_set, raise, shifted, spawn, sym, temp, vc, wait_for, wait_reply, TOOL};
use fantoccini::{ClientBuilder, Locator};
use std::time::Duration;
use toolcal::cell::Scene;
use toolcal::rapid::{Record as _, ToolData};
use toolcal::service::apply::same_at_controller_precision;

struct Driver(std::process::Child);

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Serve the attack page from 127.0.0.5 (another origin than the service's
/// 127.0.0.1) and return its URL. Its script sends, without reading any
/// answer: a `text/plain` upload and an approval as `no-cors` fetches
/// (simple requests, no preflight), a JSON approval in `cors` mode, a
/// `text/plain` reject, and a form POST of the approval into an iframe; then
/// it sets its title.
async fn attack_page(target: &str, held: i64) -> String {
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
    let html = format!(
        r#"<!doctype html><html><head><title>attack</title></head><body>
<iframe name="sink" id="sink"></iframe>
<form id="f" method="post" action="{target}/api/sessions/{held}/approve" target="sink"><input name="csrf" value="guess"></form>
<script>
const t = "{target}";
const set = JSON.stringify({{name: "evil-set", files: {{"measurement.toml": "sigma_mm = 0.1"}}}});
async function go() {{
  const tries = [
    fetch(t + "/api/measurements", {{method: "POST", mode: "no-cors", headers: {{"Content-Type": "text/plain"}}, body: set}}),
    fetch(t + "/api/sessions/{held}/approve", {{method: "POST", mode: "no-cors"}}),
    fetch(t + "/api/sessions/{held}/approve", {{method: "POST", headers: {{"Content-Type": "application/json"}}, body: "{{}}"}}),
    fetch(t + "/api/sessions/{held}/reject", {{method: "POST", mode: "no-cors", headers: {{"Content-Type": "text/plain"}}, body: "x"}}),
  ];
  for (const p of tries) {{ try {{ await p; }} catch (e) {{}} }}
  await new Promise(r => {{ document.getElementById("sink").onload = r; document.getElementById("f").submit(); setTimeout(r, 5000); }});
  document.title = "attack done";
}}
go();
</script></body></html>"#
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.5:0").await.unwrap();
    let url = format!("http://{}/", listener.local_addr().unwrap());
    tokio::spawn(async move {
        loop {
            let Ok((mut sock, _)) = listener.accept().await else { return };
            let html = html.clone();
            tokio::spawn(async move {
                let mut buf = [0u8; 4096];
                let _ = sock.read(&mut buf).await;
                let head = format!(
                    "HTTP/1.1 200 OK\r\ncontent-type: text/html\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
                    html.len()
                );
                let _ = sock.write_all(head.as_bytes()).await;
                let _ = sock.write_all(html.as_bytes()).await;
            });
        }
    });
    url
}

fn shot(name: &str, png: &[u8]) {
    if let Ok(dir) = std::env::var("TOOLCAL_SCREENSHOT_DIR") {
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(std::path::Path::new(&dir).join(name), png).unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_operator_approves_a_held_session_in_chromium_and_the_robot_gets_the_tool() {
    let (chromium, driver) = ("/usr/bin/chromium", "/usr/bin/chromedriver");
    if !std::path::Path::new(chromium).exists() || !std::path::Path::new(driver).exists() {
        assert!(
            std::env::var("TOOLCAL_REQUIRE_BROWSER").is_err(),
            "TOOLCAL_REQUIRE_BROWSER is set but {chromium} or {driver} is missing"
        );
        eprintln!("skipped: no {chromium} / {driver} (apt-get install chromium chromium-driver)");
        return;
    }
    let h = vc().await;
    let (inbox, state) = (temp("browser-inbox"), temp("browser-state"));
    let robot = client(&h.base_url);
    let s = spawn(&h.base_url, &inbox, &state, &[], &[]).unwrap();
    // One verified exchange for the history, then one outside the bounds.
    drop_set(&inbox, "set-1", &Scene::thesis_like(), 31);
    raise(&robot, 1).await;
    wait_reply(&h, 1, 30, &s).await;
    drop_set(&inbox, "set-2", &shifted(1.0), 32);
    raise(&robot, 2).await;
    wait_reply(&h, 2, 30, &s).await;
    drop_set(&inbox, "set-3", &shifted(9.0), 33);
    raise(&robot, 3).await;
    let sessions_url = format!("{}/api/sessions", s.url);
    let mut held = 0;
    wait_for("a held session", 30, &s, async || {
        let v = crate::serve::get_json(&sessions_url).await;
        match v.as_array().and_then(|a| a.iter().find(|x| x["state"] == "held")) {
            Some(x) => {
                held = x["id"].as_i64().unwrap();
                true
            }
            None => false,
        }
    })
    .await;
    let before = ToolData::parse(&sym(&h, TOOL)).unwrap();

    let port = free_port();
    let _driver = Driver(
        std::process::Command::new(driver)
            .arg(format!("--port={port}"))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let profile = temp("browser-profile");
    let caps: serde_json::Map<String, serde_json::Value> = serde_json::from_value(serde_json::json!({
        "goog:chromeOptions": {
            "binary": chromium,
            "args": ["--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-quic",
                     "--no-first-run", "--disable-background-networking", "--disable-component-update",
                     "--disable-sync", "--window-size=1200,1500", format!("--user-data-dir={}", profile.display())]
        }
    }))
    .unwrap();
    let connector = hyper_util::client::legacy::connect::HttpConnector::new();
    let mut browser = None;
    for _ in 0..50 {
        match ClientBuilder::new(connector.clone())
            .capabilities(caps.clone())
            .connect(&format!("http://127.0.0.1:{port}"))
            .await
        {
            Ok(c) => {
                browser = Some(c);
                break;
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
    let b = browser.expect("chromedriver did not start");

    // A page of another origin (127.0.0.5 is another loopback host, so
    // another origin to the browser) tries every state-changing route.
    let writes_before = h.with_controller(|c| c.writes_of(TOOL));
    let attack = attack_page(&s.url, held).await;
    b.goto(&attack).await.unwrap();
    let t = std::time::Instant::now();
    while b.title().await.unwrap() != "attack done" {
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "the attack page did not finish: {}",
            b.title().await.unwrap()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let v = crate::serve::get_json(&sessions_url).await;
    let row = v.as_array().unwrap().iter().find(|x| x["id"] == held).cloned().unwrap();
    assert_eq!(row["state"], "held", "the attack approved nothing: {row}");
    assert_eq!(h.with_controller(|c| c.writes_of(TOOL)), writes_before, "the attack wrote nothing");
    assert!(same_at_controller_precision(&ToolData::parse(&sym(&h, TOOL)).unwrap(), &before));
    let planted: Vec<String> = std::fs::read_dir(&inbox)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("evil"))
        .collect();
    assert!(planted.is_empty(), "no set planted: {planted:?}");
    // The requests did arrive and were refused at the boundary (not merely
    // failed in the browser): the fetches, the form and the JSON post.
    let refused = s.stderr().matches("refused at the boundary").count();
    assert!(refused >= 4, "{refused} refusals; service log:\n{}", s.stderr());

    b.goto(&format!("{}/", s.url)).await.unwrap();
    let button = b.find(Locator::Id(&format!("approve-{held}"))).await.unwrap();
    let text = b.find(Locator::Css(&format!("#held-{held}"))).await.unwrap().text().await.unwrap();
    assert!(text.contains("Held for an operator") && text.contains("mm"), "{text}");
    b.find(Locator::Css("#history-chart svg")).await.unwrap();
    // The operator says who they are and why; the form requires the name.
    b.find(Locator::Id(&format!("operator-{held}"))).await.unwrap().send_keys("A. Lindqvist").await.unwrap();
    b.find(Locator::Id(&format!("reason-{held}")))
        .await
        .unwrap()
        .send_keys("new nozzle, 9 mm longer")
        .await
        .unwrap();
    shot("operator-held.png", &b.screenshot().await.unwrap());
    button.click().await.unwrap();
    wait_reply(&h, 3, 30, &s).await;
    assert_eq!(sym(&h, "tcStatus"), "1", "{}", s.stderr());
    let now = ToolData::parse(&sym(&h, TOOL)).unwrap();
    assert!(!same_at_controller_precision(&now, &before), "the approved value was written");
    assert!(same_at_controller_precision(&ToolData::parse(&sym(&h, "tcNewTool")).unwrap(), &now));
    // The journal closes the session just after the reply; then the page
    // (the form redirects to it) shows the history with the jump.
    wait_for("the session closed", 10, &s, async || {
        let v = crate::serve::get_json(&sessions_url).await;
        v.as_array().is_some_and(|a| a.iter().any(|x| x["id"] == held && x["state"] == "done"))
    })
    .await;
    // The journal holds who approved it and why.
    let v = crate::serve::get_json(&sessions_url).await;
    let row = v.as_array().unwrap().iter().find(|x| x["id"] == held).cloned().unwrap();
    assert_eq!(row["message"], "approved by A. Lindqvist: new nozzle, 9 mm longer", "{row}");
    b.goto(&format!("{}/", s.url)).await.unwrap();
    let page = b.source().await.unwrap();
    assert!(!page.contains(&format!("approve-{held}")), "no longer held");
    assert!(page.contains("Jumps") && page.contains("#3"), "the 9 mm change is flagged");
    shot("operator-history.png", &b.screenshot().await.unwrap());
    b.close().await.unwrap();
    drop(s);
    h.stop().await;
}
