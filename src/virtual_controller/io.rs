//! The simulated I/O system and the changes subscribers are told about.
//! Pure.
//!
//! A tool-exchange cell has a few signals on the tool changer; the virtual
//! controller carries them so that a client can read, set and subscribe to
//! them (rws.md §7.4, §9): `Local/IO_TC/diToolPresent`,
//! `Local/IO_TC/diToolLocked` (inputs, set by the simulated changer through
//! [`super::Controller::set_input`]), `Local/IO_TC/doToolUnlock` (an output
//! a client may set) and `Local/IO_TC/giToolId` (a 4-bit group input with
//! the mounted tool's number).

use super::controller::xml_escape;

/// What a signal is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SignalKind {
    /// Digital input.
    Di,
    /// Digital output.
    Do,
    /// Group input of `n` bits.
    Gi(u8),
    /// Group output of `n` bits.
    Go(u8),
}

impl SignalKind {
    /// The RWS `type` field.
    #[must_use]
    pub fn as_str(&self) -> &'static str {
        match self {
            SignalKind::Di => "DI",
            SignalKind::Do => "DO",
            SignalKind::Gi(_) => "GI",
            SignalKind::Go(_) => "GO",
        }
    }

    /// Whether a remote client may set it (outputs only; inputs come from
    /// the process).
    #[must_use]
    pub fn is_output(&self) -> bool {
        matches!(self, SignalKind::Do | SignalKind::Go(_))
    }

    /// The largest logical value.
    #[must_use]
    pub fn max(&self) -> u64 {
        match self {
            SignalKind::Di | SignalKind::Do => 1,
            SignalKind::Gi(n) | SignalKind::Go(n) => (1u64 << (*n).min(32)) - 1,
        }
    }
}

/// One signal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Signal {
    /// Network, e.g. `Local`.
    pub network: String,
    /// Device, e.g. `IO_TC`.
    pub device: String,
    /// Name, e.g. `diToolLocked`.
    pub name: String,
    /// Kind.
    pub kind: SignalKind,
    /// Logical value.
    pub value: u64,
}

impl Signal {
    /// `network/device/name`.
    #[must_use]
    pub fn path(&self) -> String {
        format!("{}/{}/{}", self.network, self.device, self.name)
    }

    /// Parse a logical value for this signal: a decimal integer in range.
    ///
    /// # Errors
    /// The text and the allowed range.
    pub fn parse_value(&self, text: &str) -> Result<u64, super::VcError> {
        text.trim()
            .parse::<u64>()
            .ok()
            .filter(|v| *v <= self.kind.max())
            .ok_or_else(|| self.out_of_range(text))
    }

    /// `text` is not a value this signal holds.
    pub(crate) fn out_of_range(&self, text: &str) -> super::VcError {
        super::VcError::SignalValue {
            signal: self.name.clone(),
            kind: self.kind.as_str(),
            max: self.kind.max(),
            text: text.to_string(),
        }
    }
}

/// The tool changer's signals (module docs).
#[must_use]
pub fn default_signals() -> Vec<Signal> {
    let s = |name: &str, kind, value| Signal {
        network: "Local".into(),
        device: "IO_TC".into(),
        name: name.into(),
        kind,
        value,
    };
    vec![
        s("diToolPresent", SignalKind::Di, 1),
        s("diToolLocked", SignalKind::Di, 1),
        s("doToolUnlock", SignalKind::Do, 0),
        s("giToolId", SignalKind::Gi(4), 1),
    ]
}

/// A change that subscribers may have asked for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Change {
    /// A RAPID data value.
    Data {
        /// Task.
        task: String,
        /// Symbol name.
        symbol: String,
        /// The new value literal.
        value: String,
    },
    /// An I/O signal's logical value.
    Signal {
        /// `network/device/name`.
        path: String,
        /// The new logical value.
        value: u64,
    },
    /// RAPID execution started or stopped (`running` / `stopped`).
    Execution {
        /// The new `ctrlexecstate`.
        state: String,
    },
    /// Motors switched on or off (`motoron` / `motoroff`).
    CtrlState {
        /// The new `ctrlstate`.
        state: String,
    },
    /// The operating mode changed (`AUTO`, `MANR`).
    OpMode {
        /// The new `opmode`.
        mode: String,
    },
    /// The controller restarted: every socket checks whether its group
    /// still exists (none does). Matches no resource.
    Restart,
}

impl Change {
    /// Whether a subscribed resource names this change: RWS 1.0
    /// `…/symbol/data/RAPID/T[/M]/S;value`, RWS 2.0
    /// `…/symbol/RAPID/T[/M]/S/data;value`, signals
    /// `/rw/iosystem/signals/N/D/S;state` (case-insensitive names).
    #[must_use]
    pub fn matches(&self, resource: &str) -> bool {
        let (path, attr) = resource.split_once(';').unwrap_or((resource, ""));
        let parts: Vec<&str> = path.split('/').filter(|p| !p.is_empty()).collect();
        let eq = |a: &str, b: &str| a.eq_ignore_ascii_case(b);
        match self {
            Change::Data { task, symbol, .. } => {
                attr == "value"
                    && (matches!(parts.as_slice(), ["rw", "rapid", "symbol", "data", "RAPID", t, .., s] if eq(t, task) && eq(s, symbol))
                        || matches!(parts.as_slice(), ["rw", "rapid", "symbol", "RAPID", t, .., s, "data"] if eq(t, task) && eq(s, symbol)))
            }
            Change::Signal { path: sig, .. } => {
                attr == "state"
                    && matches!(parts.as_slice(), ["rw", "iosystem", "signals", n, d, s] if eq(&format!("{n}/{d}/{s}"), sig))
            }
            Change::Execution { .. } => attr == "ctrlexecstate" && parts == ["rw", "rapid", "execution"],
            Change::CtrlState { .. } => {
                matches!(attr, "" | "state")
                    && matches!(parts.as_slice(), ["rw", "panel", "ctrlstate" | "ctrl-state"])
            }
            Change::OpMode { .. } => matches!(attr, "" | "state") && parts == ["rw", "panel", "opmode"],
            Change::Restart => false,
        }
    }

    /// The single-line XHTML event a subscriber of `resource` receives
    /// (rws.md §9, §11.3): `rap-value-ev` with a `value` span, or
    /// `ios-signalstate-ev` with an `lvalue` span.
    #[must_use]
    pub fn event(&self, group: u64, resource: &str) -> String {
        let (class, span, value) = match self {
            Change::Data { value, .. } => ("rap-value-ev", "value", value.clone()),
            Change::Signal { value, .. } => ("ios-signalstate-ev", "lvalue", value.to_string()),
            Change::Execution { state } => ("rap-ctrlexecstate-ev", "ctrlexecstate", state.clone()),
            Change::CtrlState { state } => ("pnl-ctrlstate-ev", "ctrlstate", state.clone()),
            Change::OpMode { mode } => ("pnl-opmode-ev", "opmode", mode.clone()),
            Change::Restart => ("rap-value-ev", "value", String::new()),
        };
        format!(
            "<?xml version=\"1.0\" encoding=\"utf-8\"?><html xmlns=\"http://www.w3.org/1999/xhtml\"><head><title>event</title></head><body><div class=\"state\"><a href=\"subscription/{group}\" rel=\"group\"></a><ul><li class=\"{class}\"><a href=\"{}\" rel=\"self\"/><span class=\"{span}\">{}</span></li></ul></div></body></html>",
            xml_escape(resource),
            xml_escape(&value)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn changes_match_their_resources_only() {
        let d = Change::Data { task: "T_ROB1".into(), symbol: "tcReply".into(), value: "1".into() };
        assert!(d.matches("/rw/rapid/symbol/data/RAPID/T_ROB1/TcExchange/tcReply;value"));
        assert!(d.matches("/rw/rapid/symbol/RAPID/t_rob1/tcreply/data;value"));
        assert!(!d.matches("/rw/rapid/symbol/data/RAPID/T_ROB1/TcExchange/tcRequest;value"));
        assert!(!d.matches("/rw/rapid/symbol/data/RAPID/T_ROB1/tcReply;state"));
        let s = Change::Signal { path: "Local/IO_TC/diToolLocked".into(), value: 0 };
        assert!(s.matches("/rw/iosystem/signals/Local/IO_TC/diToolLocked;state"));
        assert!(!s.matches("/rw/iosystem/signals/Local/IO_TC/diToolPresent;state"));
        assert!(!Change::Restart.matches("/rw/iosystem/signals/Local/IO_TC/diToolLocked;state"));
        let x = Change::Execution { state: "running".into() };
        assert!(x.matches("/rw/rapid/execution;ctrlexecstate") && !x.matches("/rw/rapid/execution;cycle"));
        assert!(Change::CtrlState { state: "motoroff".into() }.matches("/rw/panel/ctrl-state"));
        let e = s.event(3, "/rw/iosystem/signals/Local/IO_TC/diToolLocked;state");
        assert!(
            e.contains("<li class=\"ios-signalstate-ev\">") && e.contains("<span class=\"lvalue\">0</span>"),
            "{e}"
        );
        assert!(!e.contains('\n'), "one line");
    }

    #[test]
    fn values_are_checked_against_the_kind() {
        let sig = &default_signals()[3];
        assert_eq!(sig.parse_value("15"), Ok(15));
        assert!(sig.parse_value("16").unwrap_err().to_string().contains("0..15"));
        assert!(default_signals()[2].parse_value("2").is_err());
        assert!(default_signals()[2].parse_value("-1").is_err());
    }
}
