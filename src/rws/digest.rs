//! HTTP Digest authentication as RWS 1.0 uses it: MD5, `qop=auth`, the
//! `opaque` echoed, `uri` = path plus query exactly as sent (rws.md §2.1).
//!
//! Pure. The client keeps the challenge and reuses the nonce with an
//! increasing `nc` (preemptive authentication) until the controller answers
//! 401 again; the virtual controller uses [`expected_response`] to check.

use md5::{Digest as _, Md5};
use std::collections::BTreeMap;

/// A parsed `WWW-Authenticate: Digest …` challenge.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Challenge {
    /// `realm`, e.g. `validusers@robapi.abb`.
    pub realm: String,
    /// `nonce`.
    pub nonce: String,
    /// `opaque`, if any.
    pub opaque: Option<String>,
    /// `qop` offered (`auth`).
    pub qop: Option<String>,
    /// `stale=TRUE`: the nonce expired, the credentials were fine.
    pub stale: bool,
}

/// A challenge that cannot be answered.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum DigestError {
    /// Not a Digest challenge, or a field is missing.
    #[error("unusable authentication challenge: {0}")]
    Challenge(String),
}

/// Split `k=v, k="v, with comma"` parameters.
fn params(s: &str) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    let mut rest = s.trim();
    while !rest.is_empty() {
        let Some(eq) = rest.find('=') else { break };
        let key = rest[..eq].trim().trim_start_matches(',').trim().to_ascii_lowercase();
        let after = rest[eq + 1..].trim_start();
        let (value, tail) = if let Some(q) = after.strip_prefix('"') {
            match q.find('"') {
                Some(end) => (q[..end].to_string(), &q[end + 1..]),
                None => (q.to_string(), ""),
            }
        } else {
            let end = after.find(',').unwrap_or(after.len());
            (after[..end].trim().to_string(), &after[end..])
        };
        out.insert(key, value);
        rest = tail.trim_start().trim_start_matches(',').trim_start();
    }
    out
}

/// Parse a `WWW-Authenticate` header value.
///
/// # Errors
/// Not `Digest`, or no realm or nonce, or an algorithm other than MD5.
pub fn parse_challenge(header: &str) -> Result<Challenge, DigestError> {
    let h = header.trim();
    let Some(rest) = h.strip_prefix("Digest").or_else(|| h.strip_prefix("digest")) else {
        return Err(DigestError::Challenge(format!(
            "not a Digest challenge: {}",
            h.split_whitespace().next().unwrap_or("")
        )));
    };
    let p = params(rest);
    if let Some(alg) = p.get("algorithm") {
        if !alg.eq_ignore_ascii_case("MD5") {
            return Err(DigestError::Challenge(format!(
                "algorithm {alg} is not supported (RWS 1.0 uses MD5)"
            )));
        }
    }
    let get = |k: &str| p.get(k).cloned().ok_or_else(|| DigestError::Challenge(format!("no {k}")));
    Ok(Challenge {
        realm: get("realm")?,
        nonce: get("nonce")?,
        opaque: p.get("opaque").cloned(),
        qop: p.get("qop").cloned(),
        stale: p.get("stale").is_some_and(|s| s.eq_ignore_ascii_case("true")),
    })
}

fn md5_hex(s: &str) -> String {
    format!("{:x}", Md5::digest(s.as_bytes()))
}

/// `response = MD5(HA1:nonce:nc:cnonce:qop:HA2)`, `HA1 = MD5(user:realm:password)`,
/// `HA2 = MD5(method:uri)` (RFC 2617 with `qop=auth`).
#[must_use]
#[allow(clippy::too_many_arguments)] // the RFC's eight inputs, named as in it
pub fn expected_response(
    user: &str,
    realm: &str,
    password: &str,
    method: &str,
    uri: &str,
    nonce: &str,
    nc: u32,
    cnonce: &str,
) -> String {
    let ha1 = md5_hex(&format!("{user}:{realm}:{password}"));
    let ha2 = md5_hex(&format!("{method}:{uri}"));
    md5_hex(&format!("{ha1}:{nonce}:{nc:08x}:{cnonce}:auth:{ha2}"))
}

/// The `Authorization` header value answering `c`. The password only enters
/// the MD5 hashes; it never appears in the header.
#[must_use]
pub fn authorization(
    c: &Challenge,
    user: &str,
    password: &str,
    method: &str,
    uri: &str,
    nc: u32,
    cnonce: &str,
) -> String {
    let response = expected_response(user, &c.realm, password, method, uri, &c.nonce, nc, cnonce);
    let mut h = format!(
        "Digest username=\"{user}\", realm=\"{}\", nonce=\"{}\", uri=\"{uri}\", algorithm=MD5, qop=auth, nc={nc:08x}, cnonce=\"{cnonce}\", response=\"{response}\"",
        c.realm, c.nonce
    );
    if let Some(o) = &c.opaque {
        h.push_str(&format!(", opaque=\"{o}\""));
    }
    h
}

/// Parse an `Authorization: Digest …` header (server side).
#[must_use]
pub fn parse_authorization(header: &str) -> Option<BTreeMap<String, String>> {
    let rest = header.trim().strip_prefix("Digest")?;
    Some(params(rest))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The captured IRC5 exchange (rws.md §2.1, mcap-foxglove.md §3.1).
    #[test]
    fn reproduces_the_captured_irc5_response() {
        let ch = parse_challenge(
            r#"Digest realm="validusers@robapi.abb", domain="/", qop="auth", nonce="MGY0Yjc2MGY2Y2QyZjAwNzp2YWxpZHVzZXJzQHJvYmFwaS5hYmI6MTkwMjg5NjRlNGE6MA==", opaque="799d5", algorithm="MD5", stale="FALSE""#,
        )
        .unwrap();
        assert_eq!(ch.realm, "validusers@robapi.abb");
        assert_eq!(ch.opaque.as_deref(), Some("799d5"));
        assert!(!ch.stale);
        let r = expected_response(
            "Default User",
            &ch.realm,
            "robotics",
            "GET",
            "/rw/rapid/execution",
            &ch.nonce,
            1,
            "diddLOPR",
        );
        assert_eq!(r, "c36e30cdd2961584cd41f6f49f6bcbba");
        let h = authorization(&ch, "Default User", "robotics", "GET", "/rw/rapid/execution", 1, "diddLOPR");
        assert!(
            h.contains("nc=00000001")
                && h.contains("response=\"c36e30cdd2961584cd41f6f49f6bcbba\"")
                && !h.contains("robotics")
        );
        let p = parse_authorization(&h).unwrap();
        assert_eq!(p["uri"], "/rw/rapid/execution");
        assert_eq!(p["qop"], "auth");
    }

    #[test]
    fn refuses_other_schemes() {
        assert!(parse_challenge("Basic realm=\"x\"").is_err());
        assert!(parse_challenge("Digest realm=\"x\"").is_err());
        assert!(parse_challenge("Digest realm=\"x\", nonce=\"n\", algorithm=SHA-256").is_err());
        assert!(parse_challenge("Digest realm=x, nonce=n, stale=TRUE").unwrap().stale);
    }
}
