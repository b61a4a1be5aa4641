//! Controller errors named right: each mistake a user makes
//! gets its own message class, and only a real refusal of the credentials
//! says "credentials". Against the virtual controller in both dialects.

use std::time::Duration;
use toolcal::rws::client::{ClientOptions, Credentials, Format, RwsClient, RwsError};
use toolcal::rws::wire::{Coordinate, Dialect};
use toolcal::virtual_controller::{Controller, Handle, ServerConfig, DEFAULT_MODULES};

fn options(dialect: Dialect, pem: Option<&String>) -> ClientOptions {
    ClientOptions {
        format: Format::Xhtml,
        timeout: Duration::from_secs(2),
        dialect,
        trusted_certificate_pem: pem.map(|p| p.clone().into_bytes()),
    }
}

async fn pose(url: &str, creds: Credentials, o: ClientOptions) -> Result<(), RwsError> {
    let c = RwsClient::with_options(url, creds, o)?;
    c.robtarget("ROB_1", "tool0", "wobj0", Coordinate::Base).await.map(|_| ())
}

#[tokio::test]
async fn every_mistake_has_its_own_message() {
    let vc1 = Handle::start(Controller::new("a", &DEFAULT_MODULES).unwrap(), ServerConfig::default())
        .await
        .unwrap();
    let vc2 = Handle::start(
        Controller::new("b", &DEFAULT_MODULES).unwrap(),
        ServerConfig { rws2: true, tls: true, ..ServerConfig::default() },
    )
    .await
    .unwrap();
    let pem = vc2.certificate_pem.clone();
    let host1 = vc1.base_url.trim_start_matches("http://").to_string();
    let host2 = vc2.base_url.trim_start_matches("https://").to_string();
    let ok = Credentials::default();
    let wrong = Credentials { password: "wrong".into(), ..Credentials::default() };
    let cases: Vec<(&str, String, Credentials, ClientOptions, &str)> = vec![
        ("no scheme", host1.clone(), ok.clone(), options(Dialect::Rws1, None), "not a URL with a scheme"),
        (
            "a path",
            format!("{}/foo", vc1.base_url),
            ok.clone(),
            options(Dialect::Rws1, None),
            "has a path \"/foo\"",
        ),
        (
            "--rws2 on http",
            vc1.base_url.clone(),
            ok.clone(),
            options(Dialect::Rws2, None),
            "runs over https://",
        ),
        (
            "https without --rws2",
            vc2.base_url.clone(),
            ok.clone(),
            options(Dialect::Rws1, None),
            "pass --rws2",
        ),
        (
            "untrusted certificate",
            vc2.base_url.clone(),
            ok.clone(),
            options(Dialect::Rws2, None),
            "--trust-cert",
        ),
        (
            "http to a TLS server",
            format!("http://{host2}"),
            ok.clone(),
            options(Dialect::Rws1, None),
            "speaks RWS 2.0",
        ),
        (
            "https to an http server",
            format!("https://{host1}"),
            ok.clone(),
            options(Dialect::Rws2, pem.as_ref()),
            "did not answer TLS",
        ),
        (
            "refused connection",
            "http://127.0.0.1:1".into(),
            ok.clone(),
            options(Dialect::Rws1, None),
            "nothing listens there",
        ),
        (
            "wrong password, 1.0",
            vc1.base_url.clone(),
            wrong.clone(),
            options(Dialect::Rws1, None),
            "refused the credentials",
        ),
        (
            "wrong password, 2.0",
            vc2.base_url.clone(),
            wrong.clone(),
            options(Dialect::Rws2, pem.as_ref()),
            "refused the credentials",
        ),
    ];
    for (name, url, creds, o, want) in cases {
        let e = pose(&url, creds, o).await.unwrap_err();
        let text = e.to_string();
        assert!(text.contains(want), "{name}: {text}");
        let is_auth = matches!(e, RwsError::Auth { .. });
        assert_eq!(
            is_auth,
            name.starts_with("wrong password"),
            "{name}: only a real 401 is about credentials: {text}"
        );
        assert_eq!(text.contains("credentials"), is_auth, "{name}: {text}");
    }
    // The dialect is seen from the challenge, not blamed on the password:
    // an RWS 1.0 client at an OmniCore's address (trusted, https) is told.
    let mut o = options(Dialect::Rws1, pem.as_ref());
    o.dialect = Dialect::Rws1;
    let e = RwsClient::with_options(&vc2.base_url, ok.clone(), o).unwrap_err();
    assert!(matches!(e, RwsError::Url { .. }), "{e}");
    // A 404 says it is a wrong path.
    let c = RwsClient::with_options(&vc1.base_url, ok, options(Dialect::Rws1, None)).unwrap();
    let e = c.mechunit("ROB_1/nope", false).await.unwrap_err();
    assert!(e.to_string().contains("404"), "{e}");
    vc1.stop().await;
    vc2.stop().await;
}

#[test]
fn the_cli_prints_one_plain_error_line() {
    let out = crate::cli::toolcal().args(["pose", "--controller", "http://127.0.0.1:1"]).output().unwrap();
    assert_eq!(out.status.code(), Some(4));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains('\u{1b}'), "no colour codes into a pipe: {err:?}");
    assert!(!err.contains("retrying"), "retries are not warnings: {err}");
    assert_eq!(err.lines().filter(|l| l.starts_with("error:")).count(), 1, "{err}");
    assert_eq!(err.matches("nothing listens there").count(), 1, "said once: {err}");
}
