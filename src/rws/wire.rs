//! RWS 1.0 wire formats: resource paths, XHTML and `?json=1` bodies, the
//! controller's error bodies and return codes, typed resources.
//!
//! Pure: strings in, values out; no HTTP. Facts: `rws.md` (docs/SOURCES.md)
//! (§1 shapes, §3 motion, §4 symbols, §5 mastership, §7 panel/execution,
//! §10 errors). Parsers are tolerant where real controllers vary (missing
//! `xmlns`, `<base href= "...">`, entity-escaped text, the JSON key quirks of
//! §1.2) and strict about what the service depends on (every pose field
//! present and finite).

use crate::math::{AbbQuaternion, Iso3, PoseXyzEulerDeg, Vector3};
use quick_xml::events::Event;
use quick_xml::Reader;
use serde::Serialize;
use std::collections::BTreeMap;

/// One `<li class=… title=…>` (XHTML) or `_embedded._state[]` object (JSON).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Default)]
pub struct Item {
    /// Resource type: the `li` class / JSON `_type` (e.g. `ms-robtargets`).
    pub class: String,
    /// Instance name: the `li` title / JSON `_title`.
    pub title: Option<String>,
    /// Fields: `span` class → text / JSON key → string value.
    pub fields: BTreeMap<String, String>,
}

impl Item {
    /// A field's text.
    #[must_use]
    pub fn field(&self, name: &str) -> Option<&str> {
        self.fields.get(name).map(String::as_str)
    }
}

/// The controller's error body: `div.status` (XHTML) or `_embedded.status` (JSON).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ControllerStatus {
    /// Return code (negative for errors), e.g. -1073445862.
    pub code: i64,
    /// The controller's message (source file and line, then the codes).
    pub message: String,
}

impl ControllerStatus {
    /// The symbolic name of the code, from ABB's return-code table (§10.3).
    #[must_use]
    pub fn name(&self) -> Option<&'static str> {
        code_name(self.code)
    }
}

/// A parsed answer.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub enum Body {
    /// The resource's items, in order.
    State(Vec<Item>),
    /// An error status.
    Status(ControllerStatus),
}

/// A body that cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum WireError {
    /// Malformed XHTML.
    #[error("malformed XHTML at byte {position}: {message}")]
    Xml {
        /// Byte offset.
        position: u64,
        /// What is wrong.
        message: String,
    },
    /// Malformed JSON.
    #[error("malformed JSON: {0}")]
    Json(String),
    /// The body has neither a state nor a status.
    #[error("the body has no resource state and no status")]
    Empty,
    /// An expected item is missing.
    #[error("no {class} item in the answer")]
    MissingItem {
        /// The class looked for.
        class: &'static str,
    },
    /// An expected field is missing.
    #[error("{class} has no field {field}")]
    MissingField {
        /// Item class.
        class: String,
        /// Field.
        field: &'static str,
    },
    /// A field is not a finite number.
    #[error("{class}.{field} = {value:?} is not a finite number")]
    BadNumber {
        /// Item class.
        class: String,
        /// Field.
        field: &'static str,
        /// The text.
        value: String,
    },
    /// A field has an unexpected value.
    #[error("{class}.{field} = {value:?} is not one of {expected}")]
    BadValue {
        /// Item class.
        class: String,
        /// Field.
        field: &'static str,
        /// The text.
        value: String,
        /// What is allowed.
        expected: &'static str,
    },
}

/// ABB return codes (rws.md §10.3) and their names.
pub const RETURN_CODES: &[(i64, &str)] = &[
    (294912, "SYS_CTRL_S_OK"),
    (-1073445881, "SYS_CTRL_E_REJECT"),
    (-1073445880, "SYS_CTRL_E_RESOURCE_NOT_HELD"),
    (-1073445879, "SYS_CTRL_E_INVALIDARG"),
    (-1073445873, "SYS_CTRL_E_NOT_LOGGED_ON"),
    (-1073445872, "SYS_CTRL_E_RESOURCE_ALREADY_HELD"),
    (-1073445871, "SYS_CTRL_E_MAX_LIMIT_REACHED"),
    (-1073445870, "SYS_CTRL_E_NO_SUCH_REQUEST"),
    (-1073445866, "SYS_CTRL_E_UNRESOLVED_URL"),
    (-1073445865, "SYS_CTRL_E_BUFFER_OVERFLOW"),
    (-1073445862, "SYS_CTRL_E_RESOURCE_HELD"),
    (-1073445860, "SYS_CTRL_E_MODE_REJECT"),
    (-1073445859, "SYS_CTRL_E_MASTER_REJECT"),
    (-1073442816, "SYS_CTRL_E_NO_SUCH_SYMBOL"),
    (-1073442813, "SYS_CTRL_E_MOD_AMBNAME"),
    (-1073442809, "SYS_CTRL_E_EXEC_STATE"),
    (-1073442786, "SYS_CTRL_E_SYMBOL_NOT_PERSISTENT"),
    (-1073438716, "SYS_CTRL_E_INVALID_PATH"),
    (-1073438713, "SYS_CTRL_E_DIR_NOT_EXIST"),
    (-1073438708, "SYS_CTRL_E_FILE_NOT_FOUND"),
    (-1073436672, "SYS_CTRL_E_TOOL_ERROR"),
    (-1073436671, "SYS_CTRL_E_WOBJ_ERROR"),
    (-1073436668, "SYS_CTRL_E_NO_SUCH_MECHUNIT"),
    (-1073414146, "SYS_CTRL_E_FAIL"),
    (-1073414145, "SYS_CTRL_E_UNEXPECTED"),
];

/// The symbolic name of a return code.
#[must_use]
pub fn code_name(code: i64) -> Option<&'static str> {
    RETURN_CODES.iter().find(|(c, _)| *c == code).map(|(_, n)| *n)
}

/// An attribute's unescaped value (a malformed escape reads as absent).
fn attr(e: &quick_xml::events::BytesStart<'_>, name: &[u8]) -> Option<String> {
    e.attributes()
        .flatten()
        .find(|a| a.key.as_ref() == name)
        .and_then(|a| a.unescape_value().ok().map(|v| v.into_owned()))
}

/// The next XML event, with the byte position of a syntax error.
fn next_event<'a>(reader: &mut Reader<&'a [u8]>) -> Result<Event<'a>, WireError> {
    reader
        .read_event()
        .map_err(|e| WireError::Xml { position: reader.buffer_position(), message: e.to_string() })
}

/// Parse an XHTML answer (`div.state > ul > li.<class>[title] > span.<field>`,
/// or `div.status` with `span.code`, `span.msg`). Nested lists become
/// further items in document order.
///
/// # Errors
/// Malformed XML, or a body with neither state nor status.
pub fn parse_xhtml(body: &str) -> Result<Body, WireError> {
    let mut reader = Reader::from_str(body);
    reader.config_mut().trim_text(false);
    let mut items: Vec<Item> = Vec::new();
    // Stack of open li items (indices into `items`) and the span being read.
    let mut open: Vec<usize> = Vec::new();
    let mut span: Option<String> = None;
    let mut text = String::new();
    let mut in_status = false;
    let mut status: BTreeMap<String, String> = BTreeMap::new();
    let mut depth_status = 0usize;
    let mut saw_state = false;
    loop {
        let ev = next_event(&mut reader)?;
        match ev {
            Event::Start(e) => {
                let tag = e.local_name().as_ref().to_ascii_lowercase();
                match tag.as_slice() {
                    b"div" if attr(&e, b"class").as_deref() == Some("state") => saw_state = true,
                    b"div" if attr(&e, b"class").as_deref() == Some("status") => {
                        in_status = true;
                        depth_status = 1;
                    }
                    b"div" if in_status => depth_status += 1,
                    b"li" => {
                        items.push(Item {
                            class: attr(&e, b"class").unwrap_or_default(),
                            title: attr(&e, b"title"),
                            fields: BTreeMap::new(),
                        });
                        open.push(items.len() - 1);
                    }
                    b"span" => {
                        span = attr(&e, b"class");
                        text.clear();
                    }
                    _ => {}
                }
            }
            Event::Empty(e) if e.local_name().as_ref().eq_ignore_ascii_case(b"span") => {
                if let (Some(c), Some(&i)) = (attr(&e, b"class"), open.last()) {
                    items[i].fields.entry(c).or_default();
                }
            }
            Event::Text(t) if span.is_some() => {
                let s = t.unescape().map_err(|e| WireError::Xml {
                    position: reader.buffer_position(),
                    message: e.to_string(),
                })?;
                text.push_str(&s);
            }
            Event::CData(t) if span.is_some() => {
                text.push_str(&String::from_utf8_lossy(&t));
            }
            Event::End(e) => {
                let tag = e.local_name().as_ref().to_ascii_lowercase();
                match tag.as_slice() {
                    b"span" => {
                        if let Some(c) = span.take() {
                            // Kept exactly: module text and string values are significant to the byte.
                            let value = text.clone();
                            if in_status {
                                status.insert(c, value);
                            } else if let Some(&i) = open.last() {
                                // The first value wins (rap-data: clients take the first span.value).
                                items[i].fields.entry(c).or_insert(value);
                            }
                        }
                    }
                    b"li" => {
                        open.pop();
                    }
                    b"div" if in_status => {
                        depth_status -= 1;
                        if depth_status == 0 {
                            in_status = false;
                        }
                    }
                    _ => {}
                }
            }
            Event::Eof => break,
            _ => {}
        }
    }
    if let Some(code) = status.get("code") {
        let code = code.parse::<i64>().map_err(|_| WireError::BadNumber {
            class: "status".into(),
            field: "code",
            value: code.clone(),
        })?;
        return Ok(Body::Status(ControllerStatus {
            code,
            message: status.get("msg").cloned().unwrap_or_default(),
        }));
    }
    // An empty `div.state` is a valid empty state (an empty directory).
    if items.is_empty() && !saw_state {
        return Err(WireError::Empty);
    }
    Ok(Body::State(items))
}

fn json_scalar(v: &serde_json::Value) -> Option<String> {
    match v {
        serde_json::Value::String(s) => Some(s.clone()),
        serde_json::Value::Number(n) => Some(n.to_string()),
        serde_json::Value::Bool(b) => Some(b.to_string()),
        _ => None,
    }
}

fn json_items(states: &[serde_json::Value], out: &mut Vec<Item>) {
    for s in states {
        let Some(obj) = s.as_object() else { continue };
        let mut item = Item {
            class: obj.get("_type").and_then(json_scalar).unwrap_or_default(),
            title: obj.get("_title").and_then(json_scalar),
            fields: BTreeMap::new(),
        };
        let mut nested = Vec::new();
        for (k, v) in obj {
            if k == "_type" || k == "_title" || k == "_links" {
                continue;
            }
            match v {
                serde_json::Value::Array(a) => nested.extend(a.iter().cloned()),
                other => {
                    if let Some(s) = json_scalar(other) {
                        // JSON quirks (rws.md §1.2): `eaxa` for `eax_a`, `_value` for `value`.
                        let key = match k.as_str() {
                            "_value" => "value".to_string(),
                            x if x.len() == 4 && x.starts_with("eax") => format!("eax_{}", &x[3..]),
                            x => x.to_string(),
                        };
                        item.fields.entry(key).or_insert(s);
                    }
                }
            }
        }
        out.push(item);
        json_items(&nested, out);
    }
}

/// Parse a `?json=1` answer (`_embedded._state[]`, or a status in
/// `_embedded.status` (RWS 1.0) or `status` (RWS 2.0); RWS 2.0's top-level
/// `state[]` is accepted too).
///
/// # Errors
/// Malformed JSON, or a body with neither state nor status.
pub fn parse_json(body: &str) -> Result<Body, WireError> {
    let v: serde_json::Value = serde_json::from_str(body).map_err(|e| WireError::Json(e.to_string()))?;
    let status = v.pointer("/_embedded/status").or_else(|| v.get("status"));
    if let Some(st) = status {
        let code =
            st.get("code").and_then(|c| c.as_i64().or_else(|| c.as_str().and_then(|s| s.parse().ok())));
        if let Some(code) = code {
            if code < 0 {
                let message = st.get("msg").and_then(json_scalar).unwrap_or_default();
                return Ok(Body::Status(ControllerStatus { code, message }));
            }
        }
    }
    // RWS 1.0: `_embedded._state`; RWS 2.0 (HAL): `state` for a resource,
    // `_embedded.resources` for a collection (rws.md §15).
    let states = v.pointer("/_embedded/_state").or_else(|| v.get("state")).and_then(|s| s.as_array());
    let resources = v.pointer("/_embedded/resources").and_then(|s| s.as_array());
    if states.is_none() && resources.is_none() {
        return Err(WireError::Empty);
    }
    // An empty array is a valid empty state (an empty directory).
    let mut items = Vec::new();
    for list in [states, resources].into_iter().flatten() {
        json_items(list, &mut items);
    }
    Ok(Body::State(items))
}

fn find<'a>(items: &'a [Item], class: &'static str) -> Result<&'a Item, WireError> {
    items.iter().find(|i| i.class == class).ok_or(WireError::MissingItem { class })
}

fn number(item: &Item, field: &'static str) -> Result<f64, WireError> {
    let raw =
        item.field(field).ok_or_else(|| WireError::MissingField { class: item.class.clone(), field })?;
    raw.trim().parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| WireError::BadNumber {
        class: item.class.clone(),
        field,
        value: raw.to_string(),
    })
}

/// Coordinate frame of a robtarget request. The world frame is spelled
/// `Word` (rws.md §3.1); `World` is answered 400 by RW 6.16.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Coordinate {
    /// Robot base.
    Base,
    /// World (`Word` on the wire).
    World,
    /// The tool frame.
    Tool,
    /// The work object.
    Wobj,
}

impl Coordinate {
    /// Wire spelling.
    #[must_use]
    pub fn as_str(&self) -> &'static str {
        match self {
            Coordinate::Base => "Base",
            Coordinate::World => "Word",
            Coordinate::Tool => "Tool",
            Coordinate::Wobj => "Wobj",
        }
    }
}

/// Percent-encode a path segment or query value (RFC 3986 unreserved kept).
#[must_use]
pub fn encode(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || b"-_.~".contains(&b) {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

/// `/rw/motionsystem/mechunits/{mechunit}/robtarget?tool=…&wobj=…&coordinate=…`
#[must_use]
pub fn robtarget_path(mechunit: &str, tool: &str, wobj: &str, coordinate: Coordinate) -> String {
    format!(
        "/rw/motionsystem/mechunits/{}/robtarget?tool={}&wobj={}&coordinate={}",
        encode(mechunit),
        encode(tool),
        encode(wobj),
        coordinate.as_str()
    )
}

/// `/rw/motionsystem/mechunits/{mechunit}/jointtarget`
#[must_use]
pub fn jointtarget_path(mechunit: &str) -> String {
    format!("/rw/motionsystem/mechunits/{}/jointtarget", encode(mechunit))
}

/// `/rw/rapid/symbol/data/RAPID/{task}[/{module}]/{symbol}`
#[must_use]
pub fn symbol_path(task: &str, module: Option<&str>, symbol: &str) -> String {
    match module {
        Some(m) => format!("/rw/rapid/symbol/data/RAPID/{}/{}/{}", encode(task), encode(m), encode(symbol)),
        None => format!("/rw/rapid/symbol/data/RAPID/{}/{}", encode(task), encode(symbol)),
    }
}

/// Which generation of Robot Web Services a controller speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub enum Dialect {
    /// RWS 1.0: IRC5, RobotWare 6; HTTP, Digest, `?action=` selectors.
    #[default]
    Rws1,
    /// RWS 2.0: OmniCore, RobotWare 7/8; HTTPS, Basic, versioned media
    /// types, actions as path segments (rws.md §15).
    Rws2,
}

impl Dialect {
    /// `/rw/rapid/symbol/data/RAPID/T/M/S` (1.0) or `/rw/rapid/symbol/RAPID/T/M/S/data` (2.0).
    #[must_use]
    pub fn symbol_data(self, task: &str, module: Option<&str>, symbol: &str) -> String {
        match self {
            Dialect::Rws1 => symbol_path(task, module, symbol),
            Dialect::Rws2 => format!("{}/data", symbol_base(task, module, symbol)),
        }
    }

    /// A symbol write: `…?action=set` (1.0) or a POST to `…/data` (2.0).
    #[must_use]
    pub fn symbol_set(self, task: &str, module: Option<&str>, symbol: &str) -> String {
        match self {
            Dialect::Rws1 => format!("{}?action=set", symbol_path(task, module, symbol)),
            Dialect::Rws2 => self.symbol_data(task, module, symbol),
        }
    }

    /// `/rw/rapid/symbol/properties/RAPID/…` (1.0) or `…/RAPID/T/M/S/properties` (2.0).
    #[must_use]
    pub fn symbol_properties(self, task: &str, module: Option<&str>, symbol: &str) -> String {
        match self {
            Dialect::Rws1 => {
                symbol_path(task, module, symbol).replacen("/symbol/data/", "/symbol/properties/", 1)
            }
            Dialect::Rws2 => format!("{}/properties", symbol_base(task, module, symbol)),
        }
    }

    /// The controller state: `/rw/panel/ctrlstate` or `/rw/panel/ctrl-state`.
    #[must_use]
    pub fn ctrlstate(self) -> &'static str {
        match self {
            Dialect::Rws1 => "/rw/panel/ctrlstate",
            Dialect::Rws2 => "/rw/panel/ctrl-state",
        }
    }

    /// The mastership domain on the wire: RWS 2.0 has `edit` where 1.0 has
    /// `rapid` and `cfg` (those are 404 on RW 7).
    #[must_use]
    pub fn mastership_domain(self, domain: &str) -> String {
        match (self, domain) {
            (Dialect::Rws2, "rapid" | "cfg") => "edit".into(),
            _ => encode(domain),
        }
    }

    /// `GET` the mastership state of `domain`.
    #[must_use]
    pub fn mastership(self, domain: &str) -> String {
        format!("/rw/mastership/{}", self.mastership_domain(domain))
    }

    /// Request or release (`action`) mastership of `domain`.
    #[must_use]
    pub fn mastership_action(self, domain: &str, action: &str) -> String {
        match self {
            Dialect::Rws1 => format!("/rw/mastership/{}?action={action}", self.mastership_domain(domain)),
            Dialect::Rws2 => format!("/rw/mastership/{}/{action}", self.mastership_domain(domain)),
        }
    }

    /// A task action (`loadmod`, `unloadmod`): `?action=` (1.0) or a path segment (2.0).
    #[must_use]
    pub fn task_action(self, task: &str, action: &str) -> String {
        match self {
            Dialect::Rws1 => format!("/rw/rapid/tasks/{}?action={action}", encode(task)),
            Dialect::Rws2 => format!("/rw/rapid/tasks/{}/{action}", encode(task)),
        }
    }

    /// The module list of a task.
    #[must_use]
    pub fn modules(self, task: &str) -> String {
        match self {
            Dialect::Rws1 => format!("/rw/rapid/modules?task={}", encode(task)),
            Dialect::Rws2 => format!("/rw/rapid/tasks/{}/modules", encode(task)),
        }
    }

    /// Save a module to the file service (rws.md §18): `?action=save` (1.0)
    /// or a `save` path segment (2.0); the form names `name` and `path`.
    #[must_use]
    pub fn module_save(self, task: &str, module: &str) -> String {
        match self {
            Dialect::Rws1 => {
                format!("/rw/rapid/modules/{}?task={}&action=save", encode(module), encode(task))
            }
            Dialect::Rws2 => format!("/rw/rapid/tasks/{}/modules/{}/save", encode(task), encode(module)),
        }
    }

    /// `1.0` or `2.0`, as reports and session logs name it.
    #[must_use]
    pub fn version(self) -> &'static str {
        match self {
            Dialect::Rws1 => "1.0",
            Dialect::Rws2 => "2.0",
        }
    }

    /// The file-service root of the user's home directory: `$HOME` (1.0),
    /// `HOME` (2.0, rws.md §18).
    #[must_use]
    pub fn home(self) -> &'static str {
        match self {
            Dialect::Rws1 => "$HOME",
            Dialect::Rws2 => "HOME",
        }
    }

    /// The text of a module.
    #[must_use]
    pub fn module_text(self, task: &str, module: &str) -> String {
        match self {
            Dialect::Rws1 => {
                format!("/rw/rapid/modules/{}?task={}&resource=module-text", encode(module), encode(task))
            }
            Dialect::Rws2 => format!("/rw/rapid/tasks/{}/modules/{}/text", encode(task), encode(module)),
        }
    }

    /// Set the speed ratio: `?action=setspeedratio` (1.0) or a plain POST (2.0).
    #[must_use]
    pub fn set_speedratio(self) -> &'static str {
        match self {
            Dialect::Rws1 => "/rw/panel/speedratio?action=setspeedratio",
            Dialect::Rws2 => "/rw/panel/speedratio",
        }
    }

    /// Set a signal (`network/device/name`): `?action=set` (1.0) or a
    /// `set-value` segment (2.0).
    #[must_use]
    pub fn set_signal(self, signal: &str) -> String {
        let path = signal_path(signal);
        match self {
            Dialect::Rws1 => format!("{path}?action=set"),
            Dialect::Rws2 => format!("{path}/set-value"),
        }
    }

    /// An execution action (`start`, `stop`, `resetpp`).
    #[must_use]
    pub fn execution_action(self, action: &str) -> String {
        match self {
            Dialect::Rws1 => format!("/rw/rapid/execution?action={action}"),
            Dialect::Rws2 => format!("/rw/rapid/execution/{action}"),
        }
    }

    /// Switch the motors (`ctrl-state=motoron|motoroff`).
    #[must_use]
    pub fn set_ctrlstate(self) -> &'static str {
        match self {
            Dialect::Rws1 => "/rw/panel/ctrlstate?action=setctrlstate",
            Dialect::Rws2 => "/rw/panel/ctrl-state",
        }
    }

    /// The subscription socket's subprotocol: `robapi2_subscription` (RW 6)
    /// or `rws_subscription` (RW 7, which answers the former with 400).
    #[must_use]
    pub fn subscription_protocol(self) -> &'static str {
        match self {
            Dialect::Rws1 => "robapi2_subscription",
            Dialect::Rws2 => "rws_subscription",
        }
    }
}

/// `/rw/iosystem/signals/{network}/{device}/{name}` for `network/device/name`
/// (each segment encoded).
#[must_use]
pub fn signal_path(signal: &str) -> String {
    let segs: Vec<String> = signal.split('/').map(encode).collect();
    format!("/rw/iosystem/signals/{}", segs.join("/"))
}

fn symbol_base(task: &str, module: Option<&str>, symbol: &str) -> String {
    match module {
        Some(m) => format!("/rw/rapid/symbol/RAPID/{}/{}/{}", encode(task), encode(m), encode(symbol)),
        None => format!("/rw/rapid/symbol/RAPID/{}/{}", encode(task), encode(symbol)),
    }
}

/// The form body of a symbol write: `value=<literal>`, form-encoded (so a
/// `+` in `9E+09` is not read as a space).
#[must_use]
pub fn set_value_form(literal: &str) -> String {
    format!("value={}", encode(literal))
}

/// A robtarget as the controller reports it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RobTarget {
    /// Mechanical unit (the item title).
    pub position_mm: [f64; 3],
    /// `[q1, q2, q3, q4]` = `[w, x, y, z]`.
    pub quaternion: [f64; 4],
    /// `[cf1, cf4, cf6, cfx]`.
    pub conf: [f64; 4],
    /// External axes (9E9 = unused).
    pub external: [f64; 6],
}

impl RobTarget {
    /// From an `ms-robtargets` answer. The quaternion must be normalised to
    /// 1e-4 (the controller prints about 7 digits).
    ///
    /// # Errors
    /// Missing item or field, a non-number, an unnormalised quaternion.
    pub fn from_items(items: &[Item]) -> Result<Self, WireError> {
        let it = find(items, "ms-robtargets")?;
        let p = [number(it, "x")?, number(it, "y")?, number(it, "z")?];
        let q = [number(it, "q1")?, number(it, "q2")?, number(it, "q3")?, number(it, "q4")?];
        let n = AbbQuaternion(q).norm();
        if (n - 1.0).abs() > 1e-4 {
            return Err(WireError::BadValue {
                class: it.class.clone(),
                field: "q1..q4",
                value: format!("{q:?} (norm {n:.6})"),
                expected: "a unit quaternion",
            });
        }
        let conf = [number(it, "cf1")?, number(it, "cf4")?, number(it, "cf6")?, number(it, "cfx")?];
        let ext = ["eax_a", "eax_b", "eax_c", "eax_d", "eax_e", "eax_f"];
        let mut external = [crate::rapid::records::UNUSED_AXIS; 6];
        for (k, name) in ext.iter().enumerate() {
            if it.field(name).is_some() {
                external[k] = number(it, name)?;
            }
        }
        Ok(Self { position_mm: p, quaternion: q, conf, external })
    }

    /// The pose as a rigid transform (`base_from_flange` for tool0 in Base).
    #[must_use]
    pub fn to_iso(&self) -> Iso3 {
        let q = AbbQuaternion(self.quaternion).to_unit_quat().expect("checked normalised");
        Iso3::from_parts(Vector3::from(self.position_mm).into(), q)
    }

    /// `X, Y, Z, EZ, EY, EX` as the FlexPendant shows them.
    #[must_use]
    pub fn euler(&self) -> PoseXyzEulerDeg {
        PoseXyzEulerDeg::from_iso(&self.to_iso())
    }
}

/// Joint angles as the controller reports them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct JointTarget {
    /// Axes 1..6, degrees.
    pub robax_deg: [f64; 6],
    /// External axes.
    pub external: [f64; 6],
}

impl JointTarget {
    /// From an `ms-jointtarget` answer.
    ///
    /// # Errors
    /// Missing item or field, a non-number.
    pub fn from_items(items: &[Item]) -> Result<Self, WireError> {
        let it = find(items, "ms-jointtarget")?;
        let names = ["rax_1", "rax_2", "rax_3", "rax_4", "rax_5", "rax_6"];
        let mut robax_deg = [0.0; 6];
        for (k, n) in names.iter().enumerate() {
            robax_deg[k] = number(it, n)?;
        }
        let mut external = [crate::rapid::records::UNUSED_AXIS; 6];
        for (k, n) in ["eax_a", "eax_b", "eax_c", "eax_d", "eax_e", "eax_f"].iter().enumerate() {
            if it.field(n).is_some() {
                external[k] = number(it, n)?;
            }
        }
        Ok(Self { robax_deg, external })
    }
}

/// The first `rap-data` value: a RAPID literal as text (rws.md §4.2).
///
/// # Errors
/// No `rap-data` item or no `value`.
pub fn symbol_value(items: &[Item]) -> Result<String, WireError> {
    let it = find(items, "rap-data")?;
    it.field("value")
        .map(str::to_string)
        .ok_or_else(|| WireError::MissingField { class: it.class.clone(), field: "value" })
}

/// A span field that must take one of a set of values.
fn one_of(
    items: &[Item],
    class: &'static str,
    field: &'static str,
    allowed: &'static [&'static str],
    expected: &'static str,
) -> Result<String, WireError> {
    let it = find(items, class)?;
    let v = it.field(field).ok_or_else(|| WireError::MissingField { class: it.class.clone(), field })?;
    if allowed.iter().any(|a| a.eq_ignore_ascii_case(v)) {
        Ok(v.to_string())
    } else {
        Err(WireError::BadValue { class: it.class.clone(), field, value: v.to_string(), expected })
    }
}

/// `pnl-ctrlstate` → `ctrlstate` (`motoron`, `motoroff`, …).
///
/// # Errors
/// Missing or unknown value.
pub fn ctrl_state(items: &[Item]) -> Result<String, WireError> {
    one_of(
        items,
        "pnl-ctrlstate",
        "ctrlstate",
        &["init", "motoron", "motoroff", "guardstop", "emergencystop", "emergencystopreset", "sysfail"],
        "a controller state",
    )
}

/// `pnl-opmode` → `opmode` (`AUTO`, `MANR`, …).
///
/// # Errors
/// Missing or unknown value.
pub fn op_mode(items: &[Item]) -> Result<String, WireError> {
    one_of(
        items,
        "pnl-opmode",
        "opmode",
        &["INIT", "AUTO_CH", "MANF_CH", "MANR", "MANF", "AUTO", "UNDEF"],
        "an operating mode",
    )
}

/// `rap-execution` → `ctrlexecstate` (`running` or `stopped`).
///
/// # Errors
/// Missing or unknown value.
pub fn exec_state(items: &[Item]) -> Result<String, WireError> {
    one_of(items, "rap-execution", "ctrlexecstate", &["running", "stopped"], "running or stopped")
}

/// Mastership of one domain (`msh-resource`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Mastership {
    /// `nomaster`, `local` or `remote`.
    pub mastership: String,
    /// Whether this client holds it.
    pub held_by_me: bool,
}

/// From a `msh-resource` answer.
///
/// # Errors
/// Missing item or field.
pub fn mastership(items: &[Item]) -> Result<Mastership, WireError> {
    let it = find(items, "msh-resource")?;
    let m = it
        .field("mastership")
        .ok_or_else(|| WireError::MissingField { class: it.class.clone(), field: "mastership" })?;
    let me = it.field("mastershipheldbyme").unwrap_or("FALSE");
    Ok(Mastership { mastership: m.to_string(), held_by_me: me.eq_ignore_ascii_case("true") })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rws2_paths_follow_the_moved_resource_table() {
        // rws.md §15's table, one row per resource the client uses.
        let (one, two) = (Dialect::Rws1, Dialect::Rws2);
        assert_eq!(two.symbol_data("T_ROB1", Some("M"), "t"), "/rw/rapid/symbol/RAPID/T_ROB1/M/t/data");
        assert_eq!(one.symbol_set("T_ROB1", None, "t"), "/rw/rapid/symbol/data/RAPID/T_ROB1/t?action=set");
        assert_eq!(two.symbol_set("T_ROB1", None, "t"), "/rw/rapid/symbol/RAPID/T_ROB1/t/data");
        assert_eq!(two.symbol_properties("T", Some("M"), "t"), "/rw/rapid/symbol/RAPID/T/M/t/properties");
        assert_eq!(one.symbol_properties("T", Some("M"), "t"), "/rw/rapid/symbol/properties/RAPID/T/M/t");
        assert_eq!(two.ctrlstate(), "/rw/panel/ctrl-state");
        assert_eq!(two.mastership_action("rapid", "request"), "/rw/mastership/edit/request");
        assert_eq!(two.mastership_action("motion", "release"), "/rw/mastership/motion/release");
        assert_eq!(one.mastership_action("rapid", "request"), "/rw/mastership/rapid?action=request");
        assert_eq!(two.task_action("T_ROB1", "loadmod"), "/rw/rapid/tasks/T_ROB1/loadmod");
        assert_eq!(two.modules("T_ROB1"), "/rw/rapid/tasks/T_ROB1/modules");
        assert_eq!(two.module_text("T_ROB1", "M"), "/rw/rapid/tasks/T_ROB1/modules/M/text");
        assert_eq!(two.subscription_protocol(), "rws_subscription");
    }

    #[test]
    fn hal_collections_are_read() {
        let body = r#"{"_links":{},"status":{"code":294912},"_embedded":{"resources":[{"_type":"rap-module-info-li","_title":"M","name":"M","type":"ProgMod"}]}}"#;
        let Body::State(items) = parse_json(body).unwrap() else { panic!("a state") };
        assert_eq!(
            (items[0].class.as_str(), items[0].field("type")),
            ("rap-module-info-li", Some("ProgMod"))
        );
    }
    use proptest::prelude::*;

    #[test]
    fn xhtml_quirks() {
        let body = r#"<?xml version="1.0" encoding="UTF-8"?><html><head><base href= "http://x/rw/"/></head><body><div class="state"><ul><li class="rap-data" title="RAPID/T_ROB1/user/s"><span class="value">"a &amp; b"</span></li><li class="rap-data-decl-pos" title="decl-pos"><span class="begin-row">3</span></li></ul></div></body></html>"#;
        let Body::State(items) = parse_xhtml(body).unwrap() else { panic!() };
        assert_eq!(symbol_value(&items).unwrap(), "\"a & b\"");
        assert_eq!(items.len(), 2);
    }

    #[test]
    fn status_bodies() {
        let x = r#"<html xmlns="http://www.w3.org/1999/xhtml"><head><title>rw</title><base href=""/></head><body><div class="status"><span class="code">-1073445862</span><span class="msg">rws.cpp[12] held code:-1073445862 icode:-1</span></div></body></html>"#;
        let Body::Status(s) = parse_xhtml(x).unwrap() else { panic!() };
        assert_eq!((s.code, s.name()), (-1073445862, Some("SYS_CTRL_E_RESOURCE_HELD")));
        let j = r#"{"_embedded":{"status":{"code":-1073442816,"msg":"no such symbol"}}}"#;
        let Body::Status(s) = parse_json(j).unwrap() else { panic!() };
        assert_eq!(s.name(), Some("SYS_CTRL_E_NO_SUCH_SYMBOL"));
    }

    #[test]
    fn paths_and_forms() {
        assert_eq!(
            robtarget_path("ROB_1", "tool0", "wobj0", Coordinate::World),
            "/rw/motionsystem/mechunits/ROB_1/robtarget?tool=tool0&wobj=wobj0&coordinate=Word"
        );
        assert_eq!(
            symbol_path("T_ROB1", Some("TcToolData"), "tRivetGun"),
            "/rw/rapid/symbol/data/RAPID/T_ROB1/TcToolData/tRivetGun"
        );
        assert_eq!(set_value_form("[9E+09,\"a b\"]"), "value=%5B9E%2B09%2C%22a%20b%22%5D");
    }

    proptest! {
        #[test]
        fn parsers_never_panic(s in "\\PC{0,300}") {
            let _ = parse_xhtml(&s);
            let _ = parse_json(&s);
        }

        #[test]
        fn xml_like_input_never_panics(s in "[<>/a-z =\"&;#0-9]{0,200}") {
            if let Ok(Body::State(items)) = parse_xhtml(&s) {
                let _ = RobTarget::from_items(&items);
                let _ = symbol_value(&items);
            }
        }
    }
}

/// One change notified on a subscription WebSocket (`li.*-ev`): the resource
/// it concerns and, for RAPID data, the new value.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SubscriptionEvent {
    /// Event class, e.g. `rap-value-ev`.
    pub class: String,
    /// The resource (`a rel="self" href`), e.g. `/rw/rapid/symbol/data/RAPID/T_ROB1/user/tcp;value`.
    pub resource: String,
    /// `span.value` when the event carries one.
    pub value: Option<String>,
}

/// Parse a subscription event message (rws.md §9): an XHTML document whose
/// `li` items have classes ending in `-ev`, each with an `a rel="self"` link.
///
/// # Errors
/// Malformed XML, or a message with no event item.
pub fn parse_events(body: &str) -> Result<Vec<SubscriptionEvent>, WireError> {
    let mut reader = Reader::from_str(body);
    let mut events: Vec<SubscriptionEvent> = Vec::new();
    let mut in_li = false;
    let mut in_value = false;
    loop {
        let ev = next_event(&mut reader)?;
        match ev {
            quick_xml::events::Event::Start(e) | quick_xml::events::Event::Empty(e) => {
                let tag = e.local_name().as_ref().to_ascii_lowercase();
                match tag.as_slice() {
                    b"li" => {
                        let class = attr(&e, b"class").unwrap_or_default();
                        in_li = class.ends_with("-ev");
                        if in_li {
                            events.push(SubscriptionEvent { class, resource: String::new(), value: None });
                        }
                    }
                    b"a" if in_li && attr(&e, b"rel").as_deref() == Some("self") => {
                        if let Some(last) = events.last_mut() {
                            last.resource = attr(&e, b"href").unwrap_or_default();
                        }
                    }
                    // `value` for RAPID data, `lvalue` for signals.
                    // The value span: `value` (RAPID data), `lvalue` (signals),
                    // `ctrlexecstate` (execution), `ctrlstate` (motors), `opmode`.
                    b"span"
                        if in_li
                            && matches!(
                                attr(&e, b"class").as_deref(),
                                Some("value" | "lvalue" | "ctrlexecstate" | "ctrlstate" | "opmode")
                            ) =>
                    {
                        in_value = true;
                        if let Some(last) = events.last_mut() {
                            last.value = Some(String::new());
                        }
                    }
                    _ => {}
                }
            }
            quick_xml::events::Event::Text(t) if in_value => {
                let s = t.unescape().map_err(|e| WireError::Xml {
                    position: reader.buffer_position(),
                    message: e.to_string(),
                })?;
                if let Some(v) = events.last_mut().and_then(|e| e.value.as_mut()) {
                    v.push_str(&s);
                }
            }
            quick_xml::events::Event::End(e) => match e.local_name().as_ref() {
                b"span" => in_value = false,
                b"li" => in_li = false,
                _ => {}
            },
            quick_xml::events::Event::Eof => break,
            _ => {}
        }
    }
    if events.is_empty() {
        return Err(WireError::MissingItem { class: "*-ev" });
    }
    Ok(events)
}

#[cfg(test)]
mod event_tests {
    use super::*;

    #[test]
    fn value_event_round_trips_and_garbage_is_refused() {
        let body = "<html><body><div class=\"state\"><a href=\"subscription/3\" rel=\"group\"></a><ul>\
            <li class=\"rap-value-ev\"><a href=\"/rw/rapid/symbol/data/RAPID/T_ROB1/user/reg1;value\" rel=\"self\"/>\
            <span class=\"value\">&lt;1&gt;</span></li></ul></div></body></html>";
        let e = parse_events(body).unwrap();
        assert_eq!(e.len(), 1);
        assert_eq!(e[0].resource, "/rw/rapid/symbol/data/RAPID/T_ROB1/user/reg1;value");
        assert_eq!(e[0].value.as_deref(), Some("<1>"));
        assert!(matches!(parse_events("<html><body></body></html>"), Err(WireError::MissingItem { .. })));
        assert!(matches!(parse_events("<html><li class=\"x-ev\"><span"), Err(WireError::Xml { .. })));
        for cut in 0..body.len() {
            let _ = parse_events(&body[..cut]); // truncated input: an error, never a panic
        }
    }
}
