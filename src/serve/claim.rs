//! One service per controller: a claim held on the controller itself.
//!
//! Two `serve` processes on one controller (different state directories,
//! different machines) would both act on one request: one writes and
//! answers 1, the other then answers 2, and the robot is told "refused"
//! although its tool changed. The state directory's lock cannot see the
//! other process; the controller can. So the service that serves a
//! controller says so there: `PERS string tcOwner` in `TcExchange.mod`
//! holds `"<id>:<heartbeat>"`, the heartbeat advanced every
//! `controller.claim_heartbeat_s` (10 s). The heartbeat is written without
//! requesting mastership, so it never competes with the service's own
//! write-back; in MANUAL (no RMMP granted) it cannot be written, and a
//! second service started then sees the claim go stale.
//!
//! The rule, clock-free (the two services' clocks and the controller's need
//! not agree): a claim that is not ours is **live** if its heartbeat moves
//! between two readings, and **stale** if it stands still for
//! [`STALE_BEATS`] heartbeats (a service that was killed). A starting
//! service refuses to start against a live claim and takes over a stale
//! one. Two services that start at the same moment can both write; each
//! reads the claim at every heartbeat, and the one whose id sorts after
//! the other's yields and stops — so exactly one keeps serving. A service
//! that stops releases the claim (writes `""`).
//!
//! A `TcExchange.mod` without `tcOwner` (before this rule) cannot hold a
//! claim: the service says so and runs unclaimed.

use super::handshake::Place;
use crate::rws::client::{RwsClient, RwsError};
use std::time::Duration;

/// Heartbeats a foreign claim may stand still before it counts as stale.
pub const STALE_BEATS: u32 = 3;

/// The PERS string that holds the claim.
pub const SYMBOL: &str = "tcOwner";

/// A claim as read: who, and its heartbeat counter.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Claim {
    /// The service's id (random per process).
    pub id: String,
    /// Advanced at every heartbeat.
    pub beat: u64,
}

impl Claim {
    /// `"id:beat"`, at most 80 characters (a RAPID string).
    #[must_use]
    pub fn literal(&self) -> String {
        format!("\"{}:{}\"", self.id, self.beat)
    }
}

/// A `tcOwner` value (the RAPID string literal's content) as a claim;
/// `None` when empty or not one of ours (a hand-written value counts as no
/// claim, and is overwritten).
#[must_use]
pub fn parse(text: &str) -> Option<Claim> {
    let t = text.trim().trim_matches('"');
    let (id, beat) = t.rsplit_once(':')?;
    let ok_id = !id.is_empty() && id.len() <= 40 && id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-');
    match (ok_id, beat.parse::<u64>()) {
        (true, Ok(beat)) => Some(Claim { id: id.to_string(), beat }),
        _ => None,
    }
}

/// What a reading of the claim means to the service `me`, given what it
/// saw of a foreign claim before (`seen`: the claim and for how many
/// heartbeats it has stood still).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Reading {
    /// Nobody holds it (empty, or a value that is no claim): take it.
    Free,
    /// Ours.
    Ours,
    /// Another service's, and its heartbeat moved: it is alive.
    Live(Claim),
    /// Another service's, standing still this many heartbeats.
    Still(Claim, u32),
}

/// Judge `now` against what was seen before.
#[must_use]
pub fn judge(me: &str, now: Option<Claim>, seen: Option<&(Claim, u32)>) -> Reading {
    match now {
        None => Reading::Free,
        Some(c) if c.id == me => Reading::Ours,
        Some(c) => match seen {
            Some((s, n)) if *s == c => Reading::Still(c, n + 1),
            Some((s, _)) if s.id == c.id => Reading::Live(c),
            // First sight of it (or another id): no evidence either way yet.
            _ => Reading::Still(c, 0),
        },
    }
}

/// Whether `me` yields to a live `other` when both claim at once: the id
/// that sorts first keeps the controller.
#[must_use]
pub fn yields(me: &str, other: &str) -> bool {
    me > other
}

/// Why a service may not serve this controller.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ClaimError {
    /// Another service's heartbeat advances.
    #[error(
        "the controller is served by another toolcal service (tcOwner {other:?}, heartbeat advancing): stop that \
         service first, or give this cell its own controller"
    )]
    Taken {
        /// Its claim.
        other: String,
    },
}

/// Read the claim: `Ok(None)` for an empty or foreign-format value,
/// `Err(None)` when the module has no `tcOwner`, `Err(Some(e))` when the
/// controller cannot be read.
async fn read(client: &RwsClient, place: &Place) -> Result<Option<Claim>, Option<RwsError>> {
    match client.symbol_value(&place.task, Some(&place.module), SYMBOL).await {
        Ok(v) => Ok(parse(&v)),
        Err(e) if crate::rws::error::unknown_symbol(&e) => {
            tracing::debug!("no {SYMBOL}: {e}");
            Err(None)
        }
        Err(e) => Err(Some(e)),
    }
}

/// Write `literal` (a RAPID string) into `tcOwner`. Without requesting
/// mastership: in AUTO the controller takes it for the one write when
/// nobody holds it (rws.md §19.1), and when the service's own write-back
/// holds it this beat fails and is skipped — the heartbeat never takes
/// mastership away from a write-back, nor makes one wait.
async fn write(client: &RwsClient, place: &Place, literal: &str) -> Result<(), RwsError> {
    client.set_symbol(&place.task, Some(&place.module), SYMBOL, literal).await
}

/// The claim of one running service.
#[derive(Debug)]
pub struct Holder {
    me: String,
    beat: u64,
    interval: Duration,
    /// The claim is not available on this controller (no `tcOwner`).
    pub unavailable: bool,
}

impl Holder {
    /// A fresh id for this process.
    #[must_use]
    pub fn new(interval: Duration) -> Self {
        let b: [u8; 6] = rand::random();
        let me = format!("toolcal-{}", b.iter().map(|x| format!("{x:02x}")).collect::<String>());
        Self { me, beat: 0, interval, unavailable: false }
    }

    /// This service's id.
    #[must_use]
    pub fn id(&self) -> &str {
        &self.me
    }

    /// Take the claim before serving: free or stale, it is written; a live
    /// foreign claim refuses. An unreachable controller does not stop the
    /// start (it may be restarting); the heartbeat claims it later.
    ///
    /// # Errors
    /// Another service's heartbeat advances.
    pub async fn take(&mut self, client: &RwsClient, place: &Place) -> Result<(), ClaimError> {
        let mut seen: Option<(Claim, u32)> = None;
        loop {
            let now = match read(client, place).await {
                Ok(c) => c,
                Err(None) => {
                    tracing::warn!(
                        "{}/{} has no PERS string {SYMBOL}: the one-service-per-controller claim is not available \
                         (load the current rapid/TcExchange.mod); serving unclaimed",
                        place.task,
                        place.module
                    );
                    self.unavailable = true;
                    return Ok(());
                }
                Err(Some(e)) => {
                    tracing::warn!("the claim cannot be read yet ({e}); the heartbeat takes it when it can");
                    return Ok(());
                }
            };
            match judge(&self.me, now, seen.as_ref()) {
                Reading::Free | Reading::Ours => {
                    self.advance(client, place).await;
                    return Ok(());
                }
                Reading::Live(c) => return Err(ClaimError::Taken { other: format!("{}:{}", c.id, c.beat) }),
                Reading::Still(c, n) if n >= STALE_BEATS => {
                    tracing::warn!(
                        "taking over a stale claim: {}:{} stood still for {n} heartbeats (a service that stopped \
                         without releasing it)",
                        c.id,
                        c.beat
                    );
                    self.advance(client, place).await;
                    return Ok(());
                }
                Reading::Still(c, n) => {
                    if n == 0 {
                        tracing::info!(
                            "the controller is claimed by {}:{}; watching its heartbeat for {} s",
                            c.id,
                            c.beat,
                            self.interval.as_secs_f64() * f64::from(STALE_BEATS)
                        );
                    }
                    seen = Some((c, n));
                    tokio::time::sleep(self.interval).await;
                }
            }
        }
    }

    /// One heartbeat: read, and advance our claim unless another live
    /// service holds it and we yield to it. `Ok(false)`: yield (stop
    /// serving).
    ///
    /// # Errors
    /// Another service's claim is live and this one yields.
    pub async fn beat(&mut self, client: &RwsClient, place: &Place) -> Result<bool, ClaimError> {
        if self.unavailable {
            return Ok(true);
        }
        let now = match read(client, place).await {
            Ok(c) => c,
            Err(None) => {
                self.unavailable = true;
                return Ok(true);
            }
            // Not readable now (a restart): try at the next heartbeat.
            Err(Some(_)) => return Ok(true),
        };
        if let Some(c) = &now {
            if c.id != self.me && yields(&self.me, &c.id) {
                return Err(ClaimError::Taken { other: format!("{}:{}", c.id, c.beat) });
            }
        }
        self.advance(client, place).await;
        Ok(true)
    }

    /// Write our claim with the next heartbeat.
    async fn advance(&mut self, client: &RwsClient, place: &Place) {
        self.beat += 1;
        let literal = Claim { id: self.me.clone(), beat: self.beat }.literal();
        if let Err(e) = write(client, place, &literal).await {
            tracing::debug!("heartbeat not written ({e}); next time");
        }
    }

    /// Release the claim if it is still ours.
    pub async fn release(&self, client: &RwsClient, place: &Place) {
        if self.unavailable {
            return;
        }
        if let Ok(Some(c)) = read(client, place).await {
            if c.id == self.me {
                if let Err(e) = write(client, place, "\"\"").await {
                    tracing::warn!("the claim could not be released ({e}); it goes stale");
                }
            }
        }
    }

    /// The heartbeat interval.
    #[must_use]
    pub fn interval(&self) -> Duration {
        self.interval
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(id: &str, beat: u64) -> Claim {
        Claim { id: id.into(), beat }
    }

    #[test]
    fn claims_parse_and_print_as_rapid_strings() {
        assert_eq!(parse("\"toolcal-ab12:7\""), Some(c("toolcal-ab12", 7)));
        assert_eq!(parse("toolcal-ab12:7"), Some(c("toolcal-ab12", 7)));
        for none in ["", "\"\"", "someone", "a:b", ":3", "x y:3"] {
            assert_eq!(parse(none), None, "{none:?}");
        }
        let l = c("toolcal-ab12", 42).literal();
        assert_eq!(parse(&l), Some(c("toolcal-ab12", 42)));
        assert!(l.len() <= 82, "a RAPID string holds 80 characters");
    }

    #[test]
    fn a_foreign_claim_is_live_when_its_heartbeat_moves_and_stale_when_it_stands_still() {
        assert_eq!(judge("me", None, None), Reading::Free);
        assert_eq!(judge("me", Some(c("me", 3)), None), Reading::Ours);
        assert_eq!(judge("me", Some(c("b", 3)), None), Reading::Still(c("b", 3), 0));
        assert_eq!(judge("me", Some(c("b", 3)), Some(&(c("b", 3), 0))), Reading::Still(c("b", 3), 1));
        assert_eq!(judge("me", Some(c("b", 4)), Some(&(c("b", 3), 2))), Reading::Live(c("b", 4)));
        // Another id appeared: start watching it afresh.
        assert_eq!(judge("me", Some(c("d", 0)), Some(&(c("b", 3), 2))), Reading::Still(c("d", 0), 0));
        // Of two that claim at once, the one that sorts first keeps it.
        assert!(yields("toolcal-ff", "toolcal-00") && !yields("toolcal-00", "toolcal-ff"));
    }
}
