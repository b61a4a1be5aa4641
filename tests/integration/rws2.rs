//! RWS 2.0 (OmniCore) behind the same client API: the client
//! over HTTPS with a pinned self-signed certificate against the virtual
//! controller in RWS 2.0 mode, and raw checks of that mode's wire format.

use std::time::Duration;
use toolcal::rws::client::{ClientOptions, Credentials, Format, RwsClient, RwsError};
use toolcal::rws::wire::{Coordinate, Dialect};
use toolcal::virtual_controller::{Controller, Handle, ServerConfig, DEFAULT_MODULES};

async fn start(tls: bool) -> Handle {
    let config = ServerConfig { rws2: true, tls, ..ServerConfig::default() };
    Handle::start(Controller::new("OmniCore-toolcal", &DEFAULT_MODULES).unwrap(), config).await.unwrap()
}

fn client(h: &Handle, format: Format, dialect: Dialect, trusted: Option<&str>, password: &str) -> RwsClient {
    let creds = Credentials { user: "Default User".into(), password: password.into() };
    let options = ClientOptions {
        format,
        timeout: Duration::from_secs(5),
        dialect,
        trusted_certificate_pem: trusted.map(|p| p.as_bytes().to_vec()),
    };
    RwsClient::with_options(&h.base_url, creds, options).unwrap()
}

/// Every resource the client reads or writes, over HTTPS, in XHTML and HAL
/// JSON; what RWS 2.0 has no documented resource for is refused before
/// anything is sent.
#[tokio::test]
async fn client_over_https_with_a_pinned_certificate() {
    let h = start(true).await;
    assert!(h.base_url.starts_with("https://127.0.0.1:"), "{}", h.base_url);
    let pem = h.certificate_pem.clone().expect("a certificate");
    for (k, format) in [(0, Format::Xhtml), (1, Format::Json)] {
        let c = client(&h, format, Dialect::Rws2, Some(&pem), "robotics");
        let r = c.robtarget("ROB_1", "tool0", "wobj0", Coordinate::Base).await.unwrap();
        assert!((r.euler().xyz_mm[0] - 1150.8).abs() < 1e-3, "{r:?}");
        c.jointtarget("ROB_1").await.unwrap();
        assert_eq!(c.system().await.unwrap().field("name"), Some("OmniCore-toolcal"));
        assert_eq!(c.opmode().await.unwrap(), "AUTO");
        assert_eq!(c.ctrlstate().await.unwrap(), "motoron");
        assert_eq!(c.execution().await.unwrap(), "stopped");
        assert_eq!(c.controller_identity().await.unwrap().field("ctrl-name"), Some("OmniCore-toolcal"));
        assert_eq!(c.mechunit("ROB_1", false).await.unwrap().field("axes"), Some("6"));
        assert_eq!(c.tasks().await.unwrap().len(), 1);
        c.set_signal("Local/IO_TC/doToolUnlock", 1).await.unwrap();
        assert_eq!(c.signal("Local/IO_TC/doToolUnlock").await.unwrap(), "1");
        c.set_speedratio(70).await.unwrap();
        c.start_rapid(true).await.unwrap();
        assert_eq!(c.execution().await.unwrap(), "running");
        c.stop_rapid().await.unwrap();
        c.set_motors(false).await.unwrap();
        assert_eq!(c.ctrlstate().await.unwrap(), "motoroff");
        c.set_motors(true).await.unwrap();
        assert_eq!(c.speedratio().await.unwrap(), 70);
        // Symbol read, write under the `edit` mastership, read back.
        let value = format!("[TRUE,[[0,0,{}],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]", 380 + k);
        c.with_mastership("rapid", || c.set_symbol("T_ROB1", Some("TcToolData"), "tRivetGun", &value))
            .await
            .unwrap();
        assert_eq!(c.symbol_value("T_ROB1", Some("TcToolData"), "tRivetGun").await.unwrap(), value);
        assert!(!c.mastership("rapid").await.unwrap().held_by_me, "released");
        assert_eq!(
            c.symbol_properties("T_ROB1", Some("TcToolData"), "tRivetGun").await.unwrap().field("symtyp"),
            Some("per")
        );
        let modules = c.modules("T_ROB1").await.unwrap();
        assert!(modules.iter().any(|(n, _)| n == "TcToolData"), "{modules:?}");
        assert!(c.module_text("T_ROB1", "TcExchange").await.unwrap().contains("tcRequest"));
        // Files and modules.
        c.upload("$HOME/Omni.mod", "MODULE Omni\n  PERS num n:=1;\nENDMODULE\n").await.unwrap();
        c.copy("$HOME/Omni.mod", "Omni.bak", true).await.unwrap();
        assert!(c.list_dir("$HOME").await.unwrap().iter().any(|d| d.name == "Omni.bak"));
        c.with_mastership("rapid", || async {
            c.loadmod("T_ROB1", "$HOME/Omni.mod", true).await?;
            c.unloadmod("T_ROB1", "Omni").await
        })
        .await
        .unwrap();
        c.delete_file("$HOME/Omni.mod").await.unwrap();
        c.delete_file("$HOME/Omni.bak").await.unwrap();
        // A subscription over wss with the rws_subscription protocol.
        let resource = "/rw/rapid/symbol/RAPID/T_ROB1/TcExchange/tcRequest/data;value";
        let mut sub = c.subscribe(&[resource]).await.unwrap();
        c.with_mastership("rapid", || c.set_symbol("T_ROB1", Some("TcExchange"), "tcRequest", "9"))
            .await
            .unwrap();
        let ev = tokio::time::timeout(Duration::from_secs(5), sub.next())
            .await
            .expect("an event")
            .unwrap()
            .unwrap();
        assert_eq!(ev[0].value.as_deref(), Some("9"), "{ev:?}");
        c.unsubscribe(sub).await.unwrap();
        // No documented RWS 2.0 resource: refused before anything is sent.
        for e in [
            c.set_syncpers("T_ROB1", "TcToolData").await.unwrap_err(),
            c.request_rmmp(1, Duration::ZERO).await.unwrap_err(),
        ] {
            assert!(matches!(e, RwsError::Unsupported { .. }), "{e}");
        }
        c.logout().await.unwrap();
    }
    assert_eq!(h.sessions(), 0, "logout frees the sessions");
    h.stop().await;
}

#[tokio::test]
async fn refusals_name_the_certificate_the_credentials_and_the_dialect() {
    let h = start(true).await;
    let pem = h.certificate_pem.clone().unwrap();
    // Not configured: the self-signed certificate is refused.
    let untrusting = client(&h, Format::Json, Dialect::Rws2, None, "robotics");
    let e = untrusting.opmode().await.unwrap_err();
    assert!(matches!(e, RwsError::Transport { .. }) && e.to_string().contains("certificate"), "{e}");
    // Another controller's certificate does not let this one in.
    let other = start(true).await;
    let wrong = client(&h, Format::Json, Dialect::Rws2, other.certificate_pem.as_deref(), "robotics");
    assert!(wrong.opmode().await.unwrap_err().to_string().contains("certificate"));
    other.stop().await;
    // Wrong password: an authentication error, the password nowhere in it.
    let bad = client(&h, Format::Json, Dialect::Rws2, Some(&pem), "not-the-password");
    let e = bad.opmode().await.unwrap_err();
    assert!(matches!(e, RwsError::Auth { status: 401, .. }), "{e}");
    assert!(!format!("{e} {e:?} {bad:?}").contains("not-the-password"));
    // An RWS 1.0 (Digest) client gets no session from an OmniCore, and is
    // told it is the dialect, not the password: at the https:// address
    // before anything is sent, at an http:// one from the Basic challenge.
    let o = ClientOptions {
        format: Format::Xhtml,
        timeout: Duration::from_secs(5),
        dialect: Dialect::Rws1,
        trusted_certificate_pem: Some(pem.clone().into_bytes()),
    };
    let e = RwsClient::with_options(&h.base_url, Credentials::default(), o.clone()).unwrap_err();
    assert!(matches!(e, RwsError::Url { .. }) && e.to_string().contains("--rws2"), "{e}");
    let plain = start(false).await;
    let digest = RwsClient::with_options(&plain.base_url, Credentials::default(), o).unwrap();
    let e = digest.opmode().await.unwrap_err();
    assert!(matches!(e, RwsError::Dialect { .. }) && e.to_string().contains("Basic"), "{e}");
    plain.stop().await;
    assert_eq!(h.sessions(), 0);
    h.stop().await;
}

/// The RWS 2.0 wire format without the client: Basic challenge, 406 for
/// unversioned media types, HAL JSON, moved paths, 1.0 spellings refused.
#[tokio::test]
async fn raw_rws2_wire_format() {
    let h = start(false).await;
    let http = reqwest::Client::builder().cookie_store(true).build().unwrap();
    let url = |p: &str| format!("{}{p}", h.base_url);
    let hal = "application/hal+json;v=2.0";
    let r = http.get(url("/rw/panel/opmode")).header("accept", hal).send().await.unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(r.headers()["www-authenticate"], "Basic realm=\"validusers@robapi.abb\"");
    let r = http
        .get(url("/rw/motionsystem/mechunits/ROB_1/jointtarget"))
        .header("accept", hal)
        .basic_auth("Default User", Some("robotics"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], hal);
    let v: serde_json::Value = serde_json::from_str(&r.text().await.unwrap()).unwrap();
    assert_eq!(v["status"]["code"], 294912, "{v}");
    assert_eq!(v["state"][0]["_type"], "ms-jointtarget", "{v}");
    assert!(v["state"][0]["rax_1"].is_string(), "{v}");
    // Collections come in _embedded.resources.
    let r = http.get(url("/rw/rapid/tasks/T_ROB1/modules")).header("accept", hal).send().await.unwrap();
    let v: serde_json::Value = serde_json::from_str(&r.text().await.unwrap()).unwrap();
    assert!(v["_embedded"]["resources"].as_array().is_some_and(|a| !a.is_empty()), "{v}");
    // Unversioned Accept, unversioned or missing Content-Type on a POST: 406.
    let r = http.get(url("/rw/panel/opmode")).header("accept", "application/json").send().await.unwrap();
    assert_eq!(r.status(), 406);
    for ctype in [None, Some("application/x-www-form-urlencoded")] {
        let mut rb = http.post(url("/rw/mastership/edit/request")).header("accept", hal);
        if let Some(c) = ctype {
            rb = rb.header("content-type", c);
        }
        assert_eq!(rb.send().await.unwrap().status(), 406, "{ctype:?}");
    }
    // The moved spellings work; the RWS 1.0 ones are gone; ?action= is refused.
    let form = "application/x-www-form-urlencoded;v=2.0";
    let post = |p: &str, body: &'static str| {
        http.post(url(p)).header("accept", hal).header("content-type", form).body(body).send()
    };
    assert_eq!(post("/rw/mastership/edit/request", "").await.unwrap().status(), 204);
    assert_eq!(post("/rw/rapid/symbol/RAPID/T_ROB1/tcRequest/data", "value=4").await.unwrap().status(), 204);
    assert_eq!(post("/rw/mastership/edit/release", "").await.unwrap().status(), 204);
    let r = http
        .get(url("/rw/rapid/symbol/RAPID/T_ROB1/tcRequest/data"))
        .header("accept", hal)
        .send()
        .await
        .unwrap();
    let v: serde_json::Value = serde_json::from_str(&r.text().await.unwrap()).unwrap();
    assert_eq!(v["state"][0]["value"], "4", "{v}");
    let r = http
        .get(url("/rw/rapid/symbol/data/RAPID/T_ROB1/tcRequest"))
        .header("accept", hal)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    let v: serde_json::Value = serde_json::from_str(&r.text().await.unwrap()).unwrap();
    assert!(v["status"]["code"].as_i64().is_some_and(|c| c < 0), "an error status: {v}");
    let r = post("/rw/rapid/symbol/RAPID/T_ROB1/tcRequest/data?action=set", "value=5").await.unwrap();
    assert_eq!(r.status(), 400);
    let r = http
        .get(url("/rw/panel/ctrl-state"))
        .header("accept", "application/xhtml+xml;v=2.0")
        .send()
        .await
        .unwrap();
    assert_eq!(r.headers()["content-type"], "application/xhtml+xml;v=2.0");
    assert!(r.text().await.unwrap().contains("<li class=\"pnl-ctrlstate\""));
    let r = http.get(url("/logout")).header("accept", hal).send().await.unwrap();
    assert_eq!(r.status(), 204);
    assert_eq!(h.sessions(), 0);
    h.stop().await;
}
