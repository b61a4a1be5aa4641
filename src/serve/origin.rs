//! The API's trust boundary against browsers (pure): which `Host` a request
//! may name, and which requests may change state.
//!
//! A page on any other origin can make the operator's browser send requests
//! to `serve` on loopback: a `no-cors` `fetch` with a `text/plain` body, or
//! a `<form>` POST, needs no preflight. The browser always says where such a
//! request comes from (`Origin`, and `Referer` unless suppressed), and it
//! cannot forge either; a page cannot read the answer, so it cannot learn
//! the page's CSRF token either. DNS rebinding (a name of the attacker's
//! that resolves to 127.0.0.1) shows in the `Host` header. So:
//!
//! * every request must name a `Host` this service answers to: its listen
//!   address (`127.0.0.1:PORT`, `localhost:PORT` on loopback) or a name from
//!   `cell.toml`'s `[http] hosts` — else 421 (Misdirected Request);
//! * a state-changing request (anything but GET, HEAD, OPTIONS) that carries
//!   an `Origin` of another origin — or, without one, a `Referer` of another
//!   origin — is refused with 403; an opaque `Origin: null` too;
//! * a request with neither (curl, scripts, the digitizer's software) is not
//!   a browser's cross-site request, and works as before.
//!
//! OWASP's CSRF prevention cheat sheet ("Verifying Origin With Standard
//! Headers") and RFC 6454 §7 describe the headers; Fetch's "simple request"
//! rules are why the content type of an upload is checked too (`http.rs`).

use core::net::SocketAddr;

/// The hosts (with port) this service answers to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Hosts {
    allowed: Vec<String>,
}

/// Why a request is refused at the boundary.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    /// No `Host`, or one this service does not answer to (DNS rebinding).
    #[error("Host {0:?} is not this service (its listen address or a name in [http] hosts)")]
    Host(String),
    /// A state-changing request from a page of another origin.
    #[error(
        "a {method} from another origin ({origin}) is refused: only this service's own page may change state"
    )]
    CrossOrigin {
        /// The method.
        method: String,
        /// The origin the browser named.
        origin: String,
    },
}

impl Refusal {
    /// The HTTP status: 421 for a foreign host, 403 for another origin.
    #[must_use]
    pub fn status(&self) -> u16 {
        match self {
            Refusal::Host(_) => 421,
            Refusal::CrossOrigin { .. } => 403,
        }
    }
}

fn lower(s: &str) -> String {
    s.trim().trim_end_matches('.').to_ascii_lowercase()
}

impl Hosts {
    /// The hosts of a service listening on `local` (the bound address,
    /// with its real port) plus `names` (`cellpc`, `cellpc.example.com`,
    /// with or without a port; without one, the listen port is implied).
    #[must_use]
    pub fn new(local: SocketAddr, names: &[String]) -> Self {
        let port = local.port();
        let mut allowed = Vec::new();
        let ip = local.ip();
        if !ip.is_unspecified() {
            allowed.push(match ip {
                core::net::IpAddr::V4(v4) => format!("{v4}:{port}"),
                core::net::IpAddr::V6(v6) => format!("[{v6}]:{port}"),
            });
        }
        if ip.is_loopback() || ip.is_unspecified() {
            // Bound to every interface, the service is reached on loopback
            // too; other names must be configured (a rebinding attacker's
            // name never is).
            if ip.is_unspecified() {
                allowed.push(format!("127.0.0.1:{port}"));
                allowed.push(format!("[::1]:{port}"));
            }
            allowed.push(format!("localhost:{port}"));
        }
        for n in names {
            let n = lower(n);
            if n.is_empty() {
                continue;
            }
            // `name:port` or `[v6]:port`; a bare IPv6 literal has no port.
            let has_port = n
                .rsplit_once(':')
                .is_some_and(|(h, p)| p.parse::<u16>().is_ok() && (!h.contains(':') || h.ends_with(']')));
            allowed.push(if has_port { n } else { format!("{n}:{port}") });
        }
        if port == 80 {
            // A browser leaves the default port out of Host and Origin.
            let bare: Vec<String> =
                allowed.iter().filter_map(|h| h.strip_suffix(":80").map(str::to_string)).collect();
            allowed.extend(bare);
        }
        allowed.dedup();
        Self { allowed }
    }

    /// The hosts, for messages and `config check`.
    #[must_use]
    pub fn allowed(&self) -> &[String] {
        &self.allowed
    }

    fn is_ours(&self, host: &str) -> bool {
        let h = lower(host);
        self.allowed.contains(&h)
    }

    /// Whether an `Origin` (or a `Referer`'s origin) is this service's own.
    fn same_origin(&self, origin_or_url: &str) -> bool {
        let Some(rest) = origin_or_url.trim().strip_prefix("http://") else {
            // `null`, https (this service speaks plain HTTP), anything else.
            return false;
        };
        let host = rest.split(['/', '?', '#']).next().unwrap_or("");
        // userinfo@ never appears in an Origin; in a Referer it is stripped
        // by browsers. Refuse it rather than guess.
        !host.contains('@') && self.is_ours(host)
    }

    /// Check one request's headers.
    ///
    /// # Errors
    /// [`Refusal::Host`] for any method, [`Refusal::CrossOrigin`] for a
    /// state-changing one.
    pub fn check(
        &self,
        method: &str,
        host: Option<&str>,
        origin: Option<&str>,
        referer: Option<&str>,
    ) -> Result<(), Refusal> {
        match host {
            Some(h) if self.is_ours(h) => {}
            other => return Err(Refusal::Host(other.unwrap_or("").to_string())),
        }
        if matches!(method, "GET" | "HEAD" | "OPTIONS") {
            return Ok(());
        }
        let named = origin.or(referer);
        match named {
            None => Ok(()),
            Some(o) if self.same_origin(o) => Ok(()),
            Some(o) => {
                Err(Refusal::CrossOrigin { method: method.into(), origin: o.chars().take(100).collect() })
            }
        }
    }
}

/// Whether a request body's `Content-Type` is the one a route declares
/// (`application/json`; parameters such as `charset` allowed).
#[must_use]
pub fn is_content_type(header: Option<&str>, want: &str) -> bool {
    header.and_then(|h| h.split(';').next()).is_some_and(|t| t.trim().eq_ignore_ascii_case(want))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hosts() -> Hosts {
        Hosts::new("127.0.0.1:8642".parse().unwrap(), &["cellpc".into(), "Cellpc.Example.com:9000".into()])
    }

    #[test]
    fn only_the_listen_address_and_configured_names_are_hosts() {
        let h = hosts();
        for ok in
            ["127.0.0.1:8642", "localhost:8642", "LOCALHOST:8642", "cellpc:8642", "cellpc.example.com:9000"]
        {
            assert_eq!(h.check("GET", Some(ok), None, None), Ok(()), "{ok}");
        }
        for bad in ["evil.example:8642", "127.0.0.1:1", "127.0.0.2:8642", "cellpc:1", "", "127.0.0.1"] {
            let e = h.check("GET", Some(bad), None, None).unwrap_err();
            assert_eq!(e.status(), 421, "{bad}");
        }
        assert_eq!(h.check("GET", None, None, None).unwrap_err().status(), 421);
        // Bound to every interface: loopback and the configured names.
        let any = Hosts::new("0.0.0.0:80".parse().unwrap(), &["cellpc".into()]);
        for ok in ["cellpc", "cellpc:80", "127.0.0.1", "localhost:80"] {
            assert!(any.check("GET", Some(ok), None, None).is_ok(), "{ok}");
        }
        assert!(any.check("GET", Some("10.0.0.9"), None, None).is_err());
        assert!(any.check("GET", Some("rebind.evil.example"), None, None).is_err());
    }

    #[test]
    fn a_state_change_from_another_origin_is_refused() {
        let h = hosts();
        let host = Some("127.0.0.1:8642");
        for bad in [
            "http://127.0.0.5:8642",
            "http://evil.example",
            "null",
            "https://127.0.0.1:8642",
            "http://127.0.0.1:8642@evil",
        ] {
            let e = h.check("POST", host, Some(bad), None).unwrap_err();
            assert_eq!(e.status(), 403, "{bad}");
            // The same from a Referer when no Origin is sent.
            assert_eq!(
                h.check("DELETE", host, None, Some(&format!("{bad}/page"))).unwrap_err().status(),
                403
            );
        }
        assert!(h.check("POST", host, Some("http://127.0.0.1:8642"), None).is_ok());
        assert!(h.check("POST", host, Some("http://localhost:8642"), Some("http://evil.example/")).is_ok());
        assert!(h.check("PUT", host, None, Some("http://127.0.0.1:8642/?x")).is_ok());
        // curl and scripts send neither.
        assert!(h.check("POST", host, None, None).is_ok());
        // Reading is not changing state.
        assert!(h.check("GET", host, Some("http://evil.example"), None).is_ok());
    }

    #[test]
    fn content_types_are_matched_without_parameters() {
        assert!(is_content_type(Some("application/json"), "application/json"));
        assert!(is_content_type(Some("Application/JSON; charset=utf-8"), "application/json"));
        assert!(!is_content_type(Some("text/plain"), "application/json"));
        assert!(!is_content_type(None, "application/json"));
    }
}
