//! Errors of the RWS client, and how a failure is named: transport, HTTP,
//! controller codes apart; a URL checked before anything is sent; the
//! dialect seen from the authentication a controller asks for; hints for
//! TLS and connection failures (only a real 401 says
//! "credentials").

use super::wire::{Dialect, WireError};

/// Errors of the client: transport, HTTP and controller apart.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RwsError {
    /// The connection failed or timed out.
    #[error("{method} {path}: transport error: {message}")]
    Transport {
        /// Method.
        method: &'static str,
        /// Path (no credentials ever appear in paths).
        path: String,
        /// What failed.
        message: String,
    },
    /// Authentication was refused.
    #[error("{path}: the controller refused the credentials of user {user:?} (HTTP {status})")]
    Auth {
        /// Path.
        path: String,
        /// User name.
        user: String,
        /// HTTP status.
        status: u16,
    },
    /// The controller refused with a return code.
    #[error("{path}: HTTP {http_status}, controller code {code} {}: {message}", name.unwrap_or("(unknown code)"))]
    Controller {
        /// Path.
        path: String,
        /// HTTP status.
        http_status: u16,
        /// Return code.
        code: i64,
        /// Symbolic name.
        name: Option<&'static str>,
        /// The controller's message.
        message: String,
    },
    /// An HTTP error without a readable status body (e.g. 503 session cap).
    #[error("{path}: HTTP {status}{}", match *status {
        503 => " (the controller has no free session: log out other clients)",
        404 => " (no such resource: a wrong path, or one this RobotWare does not have)",
        _ => "",
    })]
    Http {
        /// Path.
        path: String,
        /// Status.
        status: u16,
    },
    /// The answer could not be read.
    #[error("{path}: {source}")]
    Wire {
        /// Path.
        path: String,
        /// Why.
        source: WireError,
    },
    /// Something this client does not do (it says what).
    #[error("not supported: {what}")]
    Unsupported {
        /// What was asked.
        what: String,
    },
    /// The controller URL cannot be right (no scheme, a path, the wrong
    /// scheme for the dialect); nothing was sent.
    #[error("controller URL {url:?}: {reason}")]
    Url {
        /// As given.
        url: String,
        /// What is wrong and how to write it.
        reason: String,
    },
    /// The controller speaks the other RWS dialect (seen from the
    /// authentication it asks for).
    #[error("{path}: {message}")]
    Dialect {
        /// Path.
        path: String,
        /// What the controller asked for and what to pass.
        message: String,
    },
}

/// Whether an answer to `GET /rw/system` shows that the server is not Robot
/// Web Services at all: every IRC5 and OmniCore has that resource, so a
/// status without an RWS error body (other than 503, the session cap) or a
/// body that is neither RWS XHTML nor JSON means another kind of server
/// (another service's port, a web page, a proxy's error).
#[must_use]
pub fn not_rws(e: &RwsError) -> bool {
    match e {
        RwsError::Http { status, .. } => *status != 503,
        RwsError::Wire { .. } => true,
        _ => false,
    }
}

/// The controller's "no such symbol" (`SYS_CTRL_E_UNKNOWN_SYMBOL`-style,
/// rws.md §8): a 404, or its code on any status. One predicate for every
/// caller that tells a missing declaration from a failed read.
pub const UNKNOWN_SYMBOL: i64 = -1073442816;

/// Whether `e` says the symbol is not declared (rather than that it could
/// not be read).
#[must_use]
pub fn unknown_symbol(e: &RwsError) -> bool {
    matches!(e, RwsError::Controller { http_status: 404, .. } | RwsError::Http { status: 404, .. })
        || matches!(e, RwsError::Controller { code: UNKNOWN_SYMBOL, .. })
}

/// Whether a failed read may be asked again: the answer was lost, garbled
/// or a 5xx. A refusal (4xx, credentials, a URL) is final.
#[must_use]
pub fn transient(e: &RwsError) -> bool {
    match e {
        RwsError::Transport { .. } | RwsError::Wire { .. } => true,
        RwsError::Controller { http_status: s, .. } | RwsError::Http { status: s, .. } => *s >= 500,
        _ => false,
    }
}

/// The client's one retry rule for idempotent reads (GETs): a
/// [`transient`] failure is asked again, at most [`READ_TRIES`] tries in
/// all, 100 and 200 ms apart. Writes (POSTs) are never resent: the
/// write-back learns a write's fate by reading back. Callers do not wrap
/// this in a retry of their own.
pub const READ_TRIES: u32 = 3;

/// An error and its sources, `a: b: c` (reqwest's own text stops at "error
/// sending request", hiding e.g. the certificate refusal). URLs are removed
/// by the caller, so no query reaches the text.
/// A base URL toolcal can use: a scheme, no path, and the scheme of the
/// dialect (RWS 1.0 is HTTP on an IRC5, RWS 2.0 HTTPS on an OmniCore).
pub(crate) fn check_url(url: &str, dialect: Dialect) -> Result<(), RwsError> {
    let bad = |reason: String| Err(RwsError::Url { url: url.into(), reason });
    let Ok(u) = reqwest::Url::parse(url) else {
        let host = url.trim_start_matches('/');
        return bad(format!(
            "not a URL with a scheme; write http://{host} (RWS 1.0, IRC5) or https://{host} with --rws2 (RWS 2.0, OmniCore)"
        ));
    };
    if u.host_str().is_none_or(str::is_empty) {
        return bad(format!("no host; write e.g. http://192.168.125.1 (scheme {:?})", u.scheme()));
    }
    match (u.scheme(), dialect) {
        ("http", Dialect::Rws1) | ("https", Dialect::Rws2) => {}
        ("https", Dialect::Rws1) => {
            return bad("https:// is RWS 2.0 (OmniCore): pass --rws2, or use http:// for an IRC5".into())
        }
        ("http", Dialect::Rws2) => {
            return bad(
                "RWS 2.0 (--rws2) runs over https://; an http:// controller is RWS 1.0 (drop --rws2)".into()
            )
        }
        (other, _) => return bad(format!("scheme {other:?}; RWS is http:// (1.0) or https:// (2.0)")),
    }
    if !matches!(u.path(), "" | "/") || u.query().is_some() {
        return bad(format!(
            "has a path {:?}; RWS resources live at the root: use {}://{}",
            u.path(),
            u.scheme(),
            u.host_str().unwrap_or("").to_string() + &u.port().map(|p| format!(":{p}")).unwrap_or_default()
        ));
    }
    Ok(())
}

/// A transport error with what to do about it.
pub(crate) fn with_hint(message: &str, dialect: Dialect) -> String {
    let hint = if message.contains("UnknownIssuer") || message.contains("invalid peer certificate") {
        Some("the controller's certificate is not trusted: pass --trust-cert PEM with the OmniCore's own certificate")
    } else if message.contains("InvalidContentType")
        || message.contains("corrupt message")
        || message.contains("wrong version number")
    {
        Some("the controller did not answer TLS: an http:// controller speaks RWS 1.0 (drop --rws2)")
    } else if message.contains("invalid HTTP version") {
        Some(
            "the controller answered TLS to plain HTTP: it speaks RWS 2.0; pass --rws2 with its https:// URL",
        )
    } else if message.contains("Connection refused") {
        Some("nothing listens there: check the address and port, and that the controller's RWS service is up")
    } else if message.contains("timed out") || message.contains("operation timed out") {
        Some("no answer in time: check the network path to the controller")
    } else if dialect == Dialect::Rws1 && message.contains("error sending request") && message.contains("tls")
    {
        Some("a TLS error on an http:// URL")
    } else {
        None
    };
    match hint {
        Some(h) => format!("{message} — {h}"),
        None => message.to_string(),
    }
}

pub(crate) fn chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let more = s.to_string();
        if !text.contains(&more) {
            text = format!("{text}: {more}");
        }
        source = s.source();
    }
    text
}
