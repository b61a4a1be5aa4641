//! The live status of the service (pure data): what the controller link
//! is doing and where the handshake stands, for the API and the page.

/// What the controller link is doing.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case", tag = "mode")]
pub enum Link {
    /// Not yet connected.
    Connecting,
    /// A subscription delivers changes.
    Subscription,
    /// Polling, and why.
    Polling {
        /// The subscription's refusal or loss.
        because: String,
    },
    /// The controller cannot be reached.
    Down {
        /// The last error.
        error: String,
    },
}

/// The live status (`GET /api/status`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Status {
    /// The controller's URL.
    pub controller: String,
    /// The link.
    pub link: Link,
    /// The tools served.
    pub tools: Vec<String>,
    /// The tool of the session being worked on.
    pub tool: Option<String>,
    /// The latest `tcRequest` seen.
    pub tc_request: i64,
    /// The last request answered.
    pub last_answered: i64,
    /// The session being worked on.
    pub current: Option<i64>,
    /// Its stage.
    pub stage: Option<String>,
    /// The tool changer's `locked` signal, when configured.
    pub tool_locked: Option<String>,
}
