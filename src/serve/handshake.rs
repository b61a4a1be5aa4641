//! The service's side of `rapid/TcExchange.mod` over RWS (async shell):
//! read the request, write the answer — `tcStatus`, `tcMessage`,
//! `tcNewTool`, then `tcReply` **last** (docs/HANDSHAKE.md) — and check by
//! reading `tcReply` back. An answer whose reply cannot be confirmed is
//! written again in full (the same answer: the robot sees one reply).

use super::rules::{Answer, Named};
use crate::rws::client::{RwsClient, RwsError};

/// Where the handshake's data live.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Place {
    /// RAPID task.
    pub task: String,
    /// Module (`TcExchange`).
    pub module: String,
}

impl Place {
    /// The subscription resource of `tcRequest`.
    #[must_use]
    pub fn request_resource(&self) -> String {
        format!("/rw/rapid/symbol/data/RAPID/{}/{}/tcRequest;value", self.task, self.module)
    }
}

/// Why the handshake could not be read or an answer not confirmed.
#[derive(Debug, thiserror::Error)]
pub enum HandshakeError {
    /// A handshake `num` could not be read.
    #[error("reading {symbol}: {source}")]
    Read {
        /// `tcRequest`, `tcReply` or `tcTool`.
        symbol: &'static str,
        /// The controller's answer.
        #[source]
        source: RwsError,
    },
    /// A request number that is not a whole number RAPID's `num` holds exactly.
    #[error("{symbol} {text:?} is not a whole request number")]
    NotARequestNumber {
        /// `tcRequest` or `tcReply`.
        symbol: &'static str,
        /// The value as read.
        text: String,
    },
    /// The robot's request is no longer the one being answered (a reset, or
    /// a newer request): nothing written.
    #[error("tcRequest is {now}, not {answering}: not answered")]
    RequestMoved {
        /// `tcRequest` now.
        now: i64,
        /// The request the answer is for.
        answering: i64,
    },
    /// `tcTool` names another tool now: nothing written.
    #[error("tcTool names {now:?} now, not {tool}: the request is another tool's; not answered")]
    OtherTool {
        /// What `tcTool` names.
        now: String,
        /// The answer's tool.
        tool: String,
    },
    /// `tcReply` does not hold the request after the answer was written.
    #[error("tcReply is {reply} after writing {request}{}", write.as_ref().map(|e| format!("; {e}")).unwrap_or_default())]
    Unconfirmed {
        /// `tcReply` as read back.
        reply: i64,
        /// The request answered.
        request: i64,
        /// The write's own failure, if it failed.
        write: Option<RwsError>,
    },
    /// `tcReply` could not be read back after the answer was written.
    #[error("tcReply cannot be read back: {0}")]
    ReadBack(#[source] Box<HandshakeError>),
}

/// A `num`'s value as RWS returns it (`"7"`, `"7.0"`), as an integer
/// request number. RAPID `num` is f32: request numbers stay exact up to 2²⁴.
///
/// # Errors
/// Not a whole number.
pub fn request_number(text: &str) -> Result<i64, HandshakeError> {
    number_of("tcRequest", text)
}

fn number_of(symbol: &'static str, text: &str) -> Result<i64, HandshakeError> {
    let bad = || HandshakeError::NotARequestNumber { symbol, text: text.to_string() };
    let v: f64 = text.trim().parse().map_err(|_| bad())?;
    if !v.is_finite() || v.fract() != 0.0 || v.abs() > 16_777_216.0 {
        return Err(bad());
    }
    Ok(v as i64)
}

/// The RAPID literal of a `string`.
fn string_literal(s: &str) -> String {
    // rules::rapid_message leaves no quote or backslash; escape anyway.
    format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\"\""))
}

/// Read `tcRequest` and `tcReply`.
///
/// # Errors
/// The controller cannot be read, or a value is not a request number.
pub async fn read(client: &RwsClient, place: &Place) -> Result<(i64, i64), HandshakeError> {
    let get = |symbol: &'static str| async move {
        let v = client
            .symbol_value(&place.task, Some(&place.module), symbol)
            .await
            .map_err(|source| HandshakeError::Read { symbol, source })?;
        number_of(symbol, &v)
    };
    Ok((get("tcRequest").await?, get("tcReply").await?))
}

/// Read `tcTool`, the tool the robot says it mounted.
///
/// # Errors
/// The controller cannot be read (a module without `tcTool` is
/// [`Named::NoSymbol`], not an error).
pub async fn read_tool(client: &RwsClient, place: &Place) -> Result<Named, RwsError> {
    match client.symbol_value(&place.task, Some(&place.module), "tcTool").await {
        Ok(v) => Ok(Named::from_value(&v)),
        // The controller's "no such symbol" (an old TcExchange.mod); any
        // other failure is a failed read, never taken for "no name".
        Err(e) if crate::rws::error::unknown_symbol(&e) => Ok(Named::NoSymbol),
        Err(e) => Err(e),
    }
}

/// Write `answer` under mastership once and confirm `tcReply` by reading
/// it: whatever the write said, the controller's `tcReply` settles it. The
/// one retry of an answer is the worker's (`worker::end_with`: until it is
/// confirmed, a newer request arrives or the service stops); writing the
/// same answer again is harmless, since `tcReply` goes last.
///
/// # Errors
/// The answer could not be written or `tcReply` does not confirm it.
pub async fn answer(
    client: &RwsClient,
    place: &Place,
    answer: &Answer,
    tool: Option<&str>,
) -> Result<(), HandshakeError> {
    // Still the robot's request? An answer is never written into another
    // numbering (a reset) or over a newer request: the robot would read it
    // as the answer to a request it has not made yet. Nor to a request for
    // another tool (a reset numbering that reached n again with another
    // tool mounted): `tool := tcNewTool` would give it this tool's data.
    let (req, _) = read(client, place).await?;
    if req != answer.request {
        return Err(HandshakeError::RequestMoved { now: req, answering: answer.request });
    }
    let named =
        read_tool(client, place).await.map_err(|source| HandshakeError::Read { symbol: "tcTool", source })?;
    if let (Named::Tool(now), Some(tool)) = (&named, tool) {
        if !now.eq_ignore_ascii_case(tool) {
            return Err(HandshakeError::OtherTool { now: now.clone(), tool: tool.to_string() });
        }
    }
    // The name is cleared with the answer, so that a routine that raises
    // the next request without naming its tool is seen as naming none,
    // never taken for this one (a PERS keeps its last value).
    let clear_tool = named != Named::NoSymbol;
    let wrote = write_once(client, place, answer, clear_tool).await;
    if let Err(e) = &wrote {
        tracing::warn!(request = answer.request, "writing the answer failed: {e}");
    }
    match read(client, place).await {
        Ok((_, reply)) if reply == answer.request => Ok(()),
        Ok((_, reply)) => {
            Err(HandshakeError::Unconfirmed { reply, request: answer.request, write: wrote.err() })
        }
        Err(e) => Err(HandshakeError::ReadBack(Box::new(e))),
    }
}

async fn write_once(
    client: &RwsClient,
    place: &Place,
    answer: &Answer,
    clear_tool: bool,
) -> Result<(), RwsError> {
    let (task, module) = (place.task.as_str(), Some(place.module.as_str()));
    client
        .with_mastership("rapid", || async move {
            client.set_symbol(task, module, "tcStatus", &answer.status.to_string()).await?;
            client.set_symbol(task, module, "tcMessage", &string_literal(&answer.message)).await?;
            if let Some(t) = &answer.new_tool {
                client.set_symbol(task, module, "tcNewTool", t).await?;
            }
            if clear_tool {
                client.set_symbol(task, module, "tcTool", "\"\"").await?;
            }
            // Last: the robot reads the others only once this matches.
            client.set_symbol(task, module, "tcReply", &answer.request.to_string()).await
        })
        .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_numbers_are_whole() {
        assert_eq!(request_number("7").unwrap(), 7);
        assert_eq!(request_number(" 12.0 ").unwrap(), 12);
        assert_eq!(request_number("0").unwrap(), 0);
        assert_eq!(
            number_of("tcReply", "1.5").unwrap_err().to_string(),
            "tcReply \"1.5\" is not a whole request number"
        );
        for bad in ["", "x", "1.5", "NaN", "1e9", "inf"] {
            assert!(request_number(bad).is_err(), "{bad}");
        }
        assert_eq!(string_literal("a\"b\\"), "\"a\"\"b\\\\\"");
    }
}
