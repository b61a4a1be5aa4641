//! Per-session log capture: `tracing` events emitted inside a session's
//! span go to that session's `/log` channel, and to no other session's —
//! so two sessions of `toolcal serve` running side by side keep their logs
//! apart.
//!
//! The binary installs [`CaptureLayer`] once and hands the [`Captures`]
//! registry to every session; a session opens a [`Capture`], runs inside
//! its [`Capture::span`] and drains it at each recorded step. With no layer
//! installed, a capture simply stays empty.

use crate::audit::schema::LogLevel;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use tracing::field::{Field, Visit};
use tracing_subscriber::layer::Context;
use tracing_subscriber::registry::LookupSpan;

/// The span name that marks a session.
pub const SESSION_SPAN: &str = "toolcal_session";

/// One captured event.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    /// Level.
    pub level: LogLevel,
    /// Message and fields.
    pub message: String,
    /// Source file.
    pub file: String,
    /// Source line.
    pub line: u32,
}

type Sinks = Arc<Mutex<HashMap<u64, Vec<Entry>>>>;

/// The registry of open captures (cheap to clone).
#[derive(Debug, Clone, Default)]
pub struct Captures {
    sinks: Sinks,
    next: Arc<AtomicU64>,
}

/// The `tracing` layer feeding [`Captures`].
#[derive(Debug, Clone)]
pub struct CaptureLayer {
    sinks: Sinks,
}

/// A layer and its registry.
#[must_use]
pub fn layer() -> (CaptureLayer, Captures) {
    let c = Captures::default();
    (CaptureLayer { sinks: c.sinks.clone() }, c)
}

impl Captures {
    /// Open a capture for a new session.
    #[must_use]
    pub fn open(&self) -> Capture {
        let id = self.next.fetch_add(1, Ordering::Relaxed) + 1;
        if let Ok(mut s) = self.sinks.lock() {
            s.insert(id, Vec::new());
        }
        Capture { id, sinks: self.sinks.clone() }
    }
}

/// One session's capture; closed when dropped.
#[derive(Debug)]
pub struct Capture {
    id: u64,
    sinks: Sinks,
}

impl Capture {
    /// The span to run the session in.
    #[must_use]
    pub fn span(&self) -> tracing::Span {
        tracing::info_span!(SESSION_SPAN, capture = self.id)
    }

    /// The events captured since the last drain.
    #[must_use]
    pub fn drain(&self) -> Vec<Entry> {
        self.sinks.lock().ok().and_then(|mut s| s.get_mut(&self.id).map(std::mem::take)).unwrap_or_default()
    }
}

impl Drop for Capture {
    fn drop(&mut self) {
        if let Ok(mut s) = self.sinks.lock() {
            s.remove(&self.id);
        }
    }
}

/// The capture id stored on a session span.
struct CaptureId(u64);

struct IdVisitor(Option<u64>);

impl Visit for IdVisitor {
    fn record_u64(&mut self, field: &Field, value: u64) {
        if field.name() == "capture" {
            self.0 = Some(value);
        }
    }
    fn record_debug(&mut self, _: &Field, _: &dyn std::fmt::Debug) {}
}

struct MessageVisitor(String);

impl Visit for MessageVisitor {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if !self.0.is_empty() {
            self.0.push(' ');
        }
        if field.name() == "message" {
            self.0.push_str(&format!("{value:?}"));
        } else {
            self.0.push_str(&format!("{}={value:?}", field.name()));
        }
    }
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            if !self.0.is_empty() {
                self.0.push(' ');
            }
            self.0.push_str(value);
        } else {
            self.record_debug(field, &value);
        }
    }
}

impl<S> tracing_subscriber::Layer<S> for CaptureLayer
where
    S: tracing::Subscriber + for<'a> LookupSpan<'a>,
{
    fn on_new_span(
        &self,
        attrs: &tracing::span::Attributes<'_>,
        id: &tracing::span::Id,
        ctx: Context<'_, S>,
    ) {
        if attrs.metadata().name() != SESSION_SPAN {
            return;
        }
        let mut v = IdVisitor(None);
        attrs.record(&mut v);
        if let (Some(c), Some(span)) = (v.0, ctx.span(id)) {
            span.extensions_mut().insert(CaptureId(c));
        }
    }

    fn on_event(&self, event: &tracing::Event<'_>, ctx: Context<'_, S>) {
        let meta = event.metadata();
        // Only toolcal's own events, INFO and above, reach a session log.
        if !meta.target().starts_with("toolcal") {
            return;
        }
        let level = match *meta.level() {
            tracing::Level::ERROR => LogLevel::Error,
            tracing::Level::WARN => LogLevel::Warning,
            tracing::Level::INFO => LogLevel::Info,
            _ => return,
        };
        let Some(scope) = ctx.event_scope(event) else { return };
        let Some(id) = scope.into_iter().find_map(|s| s.extensions().get::<CaptureId>().map(|c| c.0)) else {
            return;
        };
        let mut v = MessageVisitor(String::new());
        event.record(&mut v);
        if let Ok(mut sinks) = self.sinks.lock() {
            if let Some(q) = sinks.get_mut(&id) {
                q.push(Entry {
                    level,
                    message: v.0,
                    file: meta.file().unwrap_or("").to_string(),
                    line: meta.line().unwrap_or(0),
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tracing_subscriber::layer::SubscriberExt as _;

    #[test]
    fn two_sessions_keep_their_logs_apart() {
        let (layer, captures) = layer();
        let subscriber = tracing_subscriber::registry().with(layer);
        tracing::subscriber::with_default(subscriber, || {
            let (a, b) = (captures.open(), captures.open());
            a.span().in_scope(|| tracing::info!("in a"));
            b.span().in_scope(|| {
                tracing::warn!(tool = "tRivetGun", "in b");
                tracing::debug!("too quiet");
            });
            tracing::info!("in no session");
            let (la, lb) = (a.drain(), b.drain());
            assert_eq!(la.iter().map(|e| e.message.as_str()).collect::<Vec<_>>(), ["in a"]);
            assert_eq!(lb.len(), 1);
            assert_eq!(lb[0].level, LogLevel::Warning);
            assert!(lb[0].message.contains("in b") && lb[0].message.contains("tRivetGun"));
            assert!(a.drain().is_empty(), "drained");
        });
    }
}
