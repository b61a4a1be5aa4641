//! The checks of `toolcal audit verify` on a read session log.
//!
//! Pure. Structure (header, data end, footer, readable to the end, CRCs as
//! the reader checked them), every JSON message against its channel's
//! schema, attachment digests against the `attachments` metadata record,
//! and the step sequence of `/events`.

use super::reader::SessionLog;
use super::schema::CALIBRATION_STEPS;
use super::validate::validate;
use sha2::{Digest, Sha256};

/// The outcome of the checks.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct Verification {
    /// Problems found (empty = the file verifies).
    pub problems: Vec<String>,
    /// Messages checked against their schemas.
    pub messages_checked: usize,
    /// Attachments whose digest matched.
    pub attachments_ok: usize,
    /// The session states recorded, in order.
    pub steps: Vec<String>,
    /// Whether every expected step of a calibration session is present.
    pub steps_complete: bool,
}

/// Run every check.
#[must_use]
pub fn verify(log: &SessionLog) -> Verification {
    let mut v = Verification::default();
    if !log.has_header {
        v.problems.push("no MCAP header".into());
    }
    if let Some(why) = &log.stopped {
        v.problems.push(format!("structure: {why}; `toolcal audit recover` can rewrite what was read"));
    }
    for d in &log.damaged {
        v.problems.push(format!("damaged: {d}; `toolcal audit recover` rewrites the rest"));
    }
    let mut schemas = std::collections::BTreeMap::new();
    for (id, s) in &log.schemas {
        match serde_json::from_slice::<serde_json::Value>(&s.data) {
            Ok(j) if s.encoding == "jsonschema" => {
                schemas.insert(*id, j);
            }
            Ok(_) => v
                .problems
                .push(format!("schema {} has encoding {:?}, expected jsonschema", s.name, s.encoding)),
            Err(e) => v.problems.push(format!("schema {} is not JSON: {e}", s.name)),
        }
    }
    for m in &log.messages {
        let Some(ch) = log.channels.get(&m.channel_id) else {
            v.problems.push(format!("message {} on unknown channel {}", m.sequence, m.channel_id));
            continue;
        };
        let Some(schema) = schemas.get(&ch.schema_id) else {
            v.problems.push(format!("{}: message {} has no usable schema", ch.topic, m.sequence));
            continue;
        };
        match serde_json::from_slice::<serde_json::Value>(&m.data) {
            Err(e) => v.problems.push(format!("{}: message {} is not JSON: {e}", ch.topic, m.sequence)),
            Ok(j) => match validate(schema, &j) {
                Ok(()) => v.messages_checked += 1,
                Err(e) => v.problems.push(format!("{}: message {}: {e}", ch.topic, m.sequence)),
            },
        }
    }
    match log.metadata("attachments") {
        None if !log.attachments.is_empty() => {
            v.problems.push("no `attachments` digest record (the session did not finish)".into())
        }
        None => {}
        Some(digests) => {
            for a in &log.attachments {
                let got = format!("sha256:{:x}", Sha256::digest(&a.data));
                match digests.get(&a.name) {
                    Some(want) if *want == got => v.attachments_ok += 1,
                    Some(want) => v.problems.push(format!(
                        "attachment {}: digest {got} does not match the recorded {want}",
                        a.name
                    )),
                    None => v.problems.push(format!("attachment {} has no recorded digest", a.name)),
                }
            }
            for name in digests.keys() {
                if !log.attachments.iter().any(|a| &a.name == name) {
                    v.problems.push(format!("attachment {name} is recorded but missing"));
                }
            }
        }
    }
    v.steps = log.json_on("/events").iter().filter_map(|e| e["state"].as_str().map(String::from)).collect();
    // A session whose task stopped mid-way ends with the recorder's own
    // `interrupted` event (audit::writer): complete as a record of what
    // happened, which is what this checks; what it did to a controller is
    // in its stages.
    let interrupted = v.steps.last().is_some_and(|s| s == "interrupted");
    let expected: Vec<&str> = if interrupted {
        vec!["session_started", "interrupted"]
    } else if v.steps.iter().any(|s| s == "calibrated") || v.steps.iter().any(|s| s == "inputs_recorded") {
        CALIBRATION_STEPS.to_vec()
    } else {
        vec!["session_started", "session_finished"]
    };
    v.steps_complete = expected.iter().all(|s| v.steps.iter().any(|x| x == s));
    if !v.steps_complete {
        let last = v.steps.last().map(String::as_str).unwrap_or("nothing");
        v.problems.push(format!("the session stopped after {last:?}; expected steps {expected:?}"));
    }
    v
}
