//! RAPID modules: parsing (header, attributes, data declarations, routines
//! skipped), identifier rules, the tool-module writer and in-place update
//! of one tooldata value.
//!
//! Pure: works on `&str`; the caller reads and writes files.
//! Facts: rapid-tooldata.md §5-§7, §11.
//!
//! Parsing is a token scan: comments (`!` to end of line) and strings are
//! recognised so that neither can fake a keyword, the optional `%%% … %%%`
//! header is skipped, routines and records (`PROC … ENDPROC`, `FUNC`, `TRAP`,
//! `RECORD`) are skipped whole, and every module-level declaration
//! `[LOCAL] [TASK] PERS|VAR|CONST type name [{dims}] [:= value];` is
//! recorded with the byte span of its value, so that an update can replace
//! exactly those bytes and nothing else.

use super::literal::{parse_value_at, Cursor, SyntaxError, Value};
use super::records::{Record, ToolData};
use serde::Serialize;

/// Reserved words (rapid-tooldata.md §7, intellij-rapid lexer).
pub const RESERVED: &[&str] = &[
    "ALIAS",
    "AND",
    "BACKWARD",
    "CASE",
    "CONNECT",
    "CONST",
    "DEFAULT",
    "DIV",
    "DO",
    "ELSE",
    "ELSEIF",
    "END",
    "ENDFOR",
    "ENDFUNC",
    "ENDIF",
    "ENDMODULE",
    "ENDPROC",
    "ENDRECORD",
    "ENDTEST",
    "ENDTRAP",
    "ENDWHILE",
    "ERROR",
    "EXIT",
    "FALSE",
    "FOR",
    "FROM",
    "FUNC",
    "GOTO",
    "IF",
    "INOUT",
    "LOCAL",
    "MOD",
    "MODULE",
    "NOSTEPIN",
    "NOT",
    "NOVIEW",
    "OR",
    "PERS",
    "PROC",
    "RAISE",
    "READONLY",
    "RECORD",
    "RETRY",
    "RETURN",
    "STEP",
    "SYSMODULE",
    "TASK",
    "TEST",
    "THEN",
    "TO",
    "TRAP",
    "TRUE",
    "TRYNEXT",
    "UNDO",
    "VAR",
    "VIEWONLY",
    "WHILE",
    "WITH",
    "XOR",
];

/// Predefined data a tool must not be named after.
pub const PREDEFINED: &[&str] = &["tool0", "wobj0", "load0"];

/// Why an identifier is not acceptable.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum IdentifierError {
    /// Wrong characters or length.
    #[error(
        "{name:?} is not a RAPID identifier: a letter, then up to 31 letters, digits or '_' (32 at most)"
    )]
    Invalid {
        /// The name.
        name: String,
    },
    /// A reserved word.
    #[error("{name:?} is a RAPID reserved word")]
    Reserved {
        /// The name.
        name: String,
    },
    /// The name of predefined data.
    #[error("{name:?} is predefined data (tool0, wobj0, load0 are read-only system data)")]
    Predefined {
        /// The name.
        name: String,
    },
}

/// Check `^[A-Za-z][A-Za-z0-9_]{0,31}$`, not reserved, not predefined
/// (all case-insensitive, as RAPID is).
///
/// # Errors
/// [`IdentifierError`].
pub fn check_identifier(name: &str) -> Result<(), IdentifierError> {
    let mut chars = name.chars();
    let ok = name.len() <= 32
        && chars.next().is_some_and(|c| c.is_ascii_alphabetic())
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_');
    if !ok {
        return Err(IdentifierError::Invalid { name: name.into() });
    }
    if RESERVED.iter().any(|r| r.eq_ignore_ascii_case(name)) {
        return Err(IdentifierError::Reserved { name: name.into() });
    }
    if PREDEFINED.iter().any(|r| r.eq_ignore_ascii_case(name)) {
        return Err(IdentifierError::Predefined { name: name.into() });
    }
    Ok(())
}

/// Declaration kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DeclKind {
    /// `PERS` (global persistent).
    Pers,
    /// `TASK PERS`.
    TaskPers,
    /// `LOCAL PERS`.
    LocalPers,
    /// `CONST` (or `LOCAL CONST`).
    Const,
    /// `VAR` (or `LOCAL VAR`, `TASK VAR`).
    Var,
}

impl DeclKind {
    /// The keywords as written.
    #[must_use]
    pub fn keywords(&self) -> &'static str {
        match self {
            DeclKind::Pers => "PERS",
            DeclKind::TaskPers => "TASK PERS",
            DeclKind::LocalPers => "LOCAL PERS",
            DeclKind::Const => "CONST",
            DeclKind::Var => "VAR",
        }
    }

    /// Whether motion instructions accept data of this kind as their tool
    /// (rapid-tooldata.md §4: PERS or TASK PERS).
    #[must_use]
    pub fn usable_as_motion_tool(&self) -> bool {
        matches!(self, DeclKind::Pers | DeclKind::TaskPers | DeclKind::LocalPers)
    }
}

/// One module-level data declaration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Declaration {
    /// Kind.
    pub kind: DeclKind,
    /// Data type as written (e.g. `tooldata`).
    pub type_name: String,
    /// Name as written.
    pub name: String,
    /// 1-based line of the declaration.
    pub line: usize,
    /// The initial value, when it is a literal.
    pub value: Option<Value>,
    /// Byte range of the value text (after `:=`, trimmed), if any.
    pub value_span: Option<(usize, usize)>,
    /// Why the value could not be read as a literal (e.g. an expression).
    pub value_error: Option<String>,
    /// Array dimensions as written (`{3}`), if any.
    pub array: bool,
}

/// A parsed module.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Module {
    /// Module name.
    pub name: String,
    /// Attributes (`SYSMODULE`, `NOSTEPIN`, …), upper-case.
    pub attributes: Vec<String>,
    /// Whether a `%%%` header was present.
    pub has_header: bool,
    /// Module-level data declarations in order.
    pub declarations: Vec<Declaration>,
    /// Names of the routines found (skipped).
    pub routines: Vec<String>,
}

/// A module that cannot be parsed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("line {line}, column {column}: {message}")]
pub struct ModuleError {
    /// 1-based line.
    pub line: usize,
    /// 1-based column.
    pub column: usize,
    /// What is wrong.
    pub message: String,
}

impl From<SyntaxError> for ModuleError {
    fn from(e: SyntaxError) -> Self {
        Self { line: e.line, column: e.column, message: e.message }
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Tok {
    Word(String),
    Punct(char),
    Assign,
    Other,
}

#[derive(Debug, Clone)]
struct Token {
    tok: Tok,
    start: usize,
    end: usize,
    line: usize,
    column: usize,
}

/// Token scanner over the module text (comments and strings skipped).
struct Lexer<'a> {
    cur: Cursor<'a>,
}

impl<'a> Lexer<'a> {
    fn next(&mut self) -> Result<Option<Token>, ModuleError> {
        self.cur.skip_trivia();
        let start = self.cur.offset();
        let (line, column) = self.cur.position();
        let Some(c) = self.cur.peek() else { return Ok(None) };
        let tok = if c.is_ascii_alphabetic() || c == '_' {
            let mut w = String::new();
            while let Some(c) = self.cur.peek().filter(|c| c.is_ascii_alphanumeric() || *c == '_') {
                w.push(c);
                self.cur.bump();
            }
            Tok::Word(w)
        } else if c == '"' {
            self.cur.bump();
            loop {
                match self.cur.bump() {
                    None | Some('\n') => {
                        return Err(ModuleError { line, column, message: "unterminated string".into() })
                    }
                    Some('"') if self.cur.peek() == Some('"') => {
                        self.cur.bump();
                    }
                    Some('"') => break,
                    Some(_) => {}
                }
            }
            Tok::Other
        } else if c == ':' {
            self.cur.bump();
            if self.cur.peek() == Some('=') {
                self.cur.bump();
                Tok::Assign
            } else {
                Tok::Punct(':')
            }
        } else if "[](){},;".contains(c) {
            self.cur.bump();
            Tok::Punct(c)
        } else {
            self.cur.bump();
            Tok::Other
        };
        Ok(Some(Token { tok, start, end: self.cur.offset(), line, column }))
    }
}

fn word_is(t: &Token, w: &str) -> bool {
    matches!(&t.tok, Tok::Word(x) if x.eq_ignore_ascii_case(w))
}

/// Skip the optional `%%% … %%%` header; returns the byte offset after it.
fn skip_header(text: &str) -> (usize, bool, usize) {
    let trimmed = text.trim_start();
    if !trimmed.starts_with("%%%") {
        return (0, false, 0);
    }
    let lead = text.len() - trimmed.len();
    let after_open = lead + 3;
    match text[after_open..].find("%%%") {
        Some(i) => {
            let end = after_open + i + 3;
            let lines = text[..end].matches('\n').count();
            (end, true, lines)
        }
        None => (0, false, 0),
    }
}

/// How a module file's bytes became text, so that text written back has
/// the same bytes everywhere it was not changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModuleEncoding {
    /// UTF-8 (RobotWare 7 and later, and any ASCII file).
    Utf8,
    /// Latin-1, one byte per character (IRC5 controller files: `°`, `é` in
    /// comments and strings are single bytes there).
    Latin1,
}

/// A module file's text: UTF-8 when the bytes are, else Latin-1 (every
/// byte a character, so nothing is lost and a Latin-1 module that `rapid
/// check` reads is also one that `export --in-place` can update).
#[must_use]
pub fn decode_module(bytes: &[u8]) -> (String, ModuleEncoding) {
    match std::str::from_utf8(bytes) {
        Ok(s) => (s.to_string(), ModuleEncoding::Utf8),
        Err(_) => (bytes.iter().map(|b| char::from(*b)).collect(), ModuleEncoding::Latin1),
    }
}

/// A character a Latin-1 module cannot hold.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("line {line}: {ch:?} cannot be written in a Latin-1 module")]
pub struct EncodeError {
    /// 1-based line of the character.
    pub line: usize,
    /// The character (above U+00FF).
    pub ch: char,
}

/// Text back into bytes in `encoding`.
///
/// # Errors
/// A character Latin-1 cannot hold (above U+00FF) in a Latin-1 module:
/// its 1-based line and the character.
pub fn encode_module(text: &str, encoding: ModuleEncoding) -> Result<Vec<u8>, EncodeError> {
    match encoding {
        ModuleEncoding::Utf8 => Ok(text.as_bytes().to_vec()),
        ModuleEncoding::Latin1 => text
            .chars()
            .map(|c| u8::try_from(u32::from(c)).map_err(|_| c))
            .collect::<Result<Vec<u8>, char>>()
            .map_err(|ch| {
                let line = text.split(ch).next().map_or(1, |before| before.matches('\n').count() + 1);
                EncodeError { line, ch }
            }),
    }
}

/// Parse a module.
///
/// # Errors
/// [`ModuleError`] with line and column: no `MODULE`, no `ENDMODULE`, an
/// unterminated routine or string, a malformed declaration.
pub fn parse_module(text: &str) -> Result<Module, ModuleError> {
    let (skip, has_header, header_lines) = skip_header(text);
    let col_after = text[..skip].rsplit('\n').next().map(|l| l.chars().count() + 1).unwrap_or(1);
    let mut lx = Lexer {
        cur: Cursor::with_position(text, skip, header_lines + 1, if skip == 0 { 1 } else { col_after }),
    };
    let first = lx.next()?.ok_or(ModuleError {
        line: 1,
        column: 1,
        message: "empty module: expected MODULE".into(),
    })?;
    if !word_is(&first, "MODULE") {
        return Err(ModuleError {
            line: first.line,
            column: first.column,
            message: "expected MODULE".into(),
        });
    }
    let name_tok = lx.next()?.ok_or(ModuleError {
        line: first.line,
        column: first.column,
        message: "expected a module name".into(),
    })?;
    let Tok::Word(name) = name_tok.tok.clone() else {
        return Err(ModuleError {
            line: name_tok.line,
            column: name_tok.column,
            message: "expected a module name".into(),
        });
    };
    let mut attributes = Vec::new();
    let mut pending = lx.next()?;
    if matches!(pending.as_ref().map(|t| &t.tok), Some(Tok::Punct('('))) {
        loop {
            let t = lx.next()?.ok_or(ModuleError {
                line: name_tok.line,
                column: name_tok.column,
                message: "unterminated attribute list".into(),
            })?;
            match t.tok {
                Tok::Word(w) => attributes.push(w.to_ascii_uppercase()),
                Tok::Punct(',') => {}
                Tok::Punct(')') => break,
                _ => {
                    return Err(ModuleError {
                        line: t.line,
                        column: t.column,
                        message: "unexpected token in the attribute list".into(),
                    })
                }
            }
        }
        pending = lx.next()?;
    }
    let mut declarations = Vec::new();
    let mut routines = Vec::new();
    loop {
        let Some(t) = pending.take().map(Ok).or_else(|| lx.next().transpose()).transpose()? else {
            return Err(ModuleError {
                line: first.line,
                column: first.column,
                message: format!("module {name} has no ENDMODULE"),
            });
        };
        if word_is(&t, "ENDMODULE") {
            break;
        }
        let upper = match &t.tok {
            Tok::Word(w) => w.to_ascii_uppercase(),
            _ => String::new(),
        };
        match upper.as_str() {
            "PROC" | "FUNC" | "TRAP" | "RECORD" => {
                let end = format!("END{upper}");
                // The routine's name: PROC name, FUNC type name, RECORD name.
                let mut words = Vec::new();
                loop {
                    let Some(u) = lx.next()? else {
                        return Err(ModuleError {
                            line: t.line,
                            column: t.column,
                            message: format!("{upper} without {end}"),
                        });
                    };
                    if word_is(&u, &end) {
                        break;
                    }
                    if word_is(&u, "ENDMODULE") {
                        return Err(ModuleError {
                            line: t.line,
                            column: t.column,
                            message: format!("{upper} without {end}"),
                        });
                    }
                    if let Tok::Word(w) = &u.tok {
                        if words.len() < 2 {
                            words.push(w.clone());
                        }
                    }
                }
                let rname = if upper == "FUNC" { words.get(1) } else { words.first() };
                routines.push(rname.cloned().unwrap_or_default());
            }
            "LOCAL" | "TASK" | "PERS" | "VAR" | "CONST" => {
                declarations.push(parse_declaration(text, &mut lx, t)?);
            }
            _ => {
                // Anything else at module level: skip to the next ';'.
                loop {
                    match lx.next()? {
                        Some(u) if u.tok == Tok::Punct(';') => break,
                        Some(u) if word_is(&u, "ENDMODULE") => {
                            pending = Some(u);
                            break;
                        }
                        Some(_) => {}
                        None => break,
                    }
                }
            }
        }
    }
    Ok(Module { name, attributes, has_header, declarations, routines })
}

fn parse_declaration(text: &str, lx: &mut Lexer<'_>, first: Token) -> Result<Declaration, ModuleError> {
    let err = |t: &Token, m: &str| ModuleError { line: t.line, column: t.column, message: m.to_string() };
    let mut words = vec![first.clone()];
    // Collect storage keywords.
    let mut t = first.clone();
    while word_is(&t, "LOCAL") || word_is(&t, "TASK") {
        t = lx.next()?.ok_or_else(|| err(&first, "unexpected end of module in a declaration"))?;
        words.push(t.clone());
    }
    let has = |w: &str| words.iter().any(|x| word_is(x, w));
    let kind = if word_is(&t, "PERS") {
        if has("TASK") {
            DeclKind::TaskPers
        } else if has("LOCAL") {
            DeclKind::LocalPers
        } else {
            DeclKind::Pers
        }
    } else if word_is(&t, "CONST") {
        DeclKind::Const
    } else if word_is(&t, "VAR") {
        DeclKind::Var
    } else {
        return Err(err(&t, "expected PERS, VAR or CONST"));
    };
    let ty = lx.next()?.ok_or_else(|| err(&t, "expected a data type"))?;
    let Tok::Word(type_name) = ty.tok.clone() else { return Err(err(&ty, "expected a data type")) };
    let nm = lx.next()?.ok_or_else(|| err(&ty, "expected a name"))?;
    let Tok::Word(name) = nm.tok.clone() else { return Err(err(&nm, "expected a name")) };
    let mut next = lx.next()?.ok_or_else(|| err(&nm, "expected ':=' or ';'"))?;
    let mut array = false;
    if next.tok == Tok::Punct('{') {
        array = true;
        loop {
            next = lx.next()?.ok_or_else(|| err(&nm, "unterminated array dimensions"))?;
            if next.tok == Tok::Punct('}') {
                break;
            }
        }
        next = lx.next()?.ok_or_else(|| err(&nm, "expected ':=' or ';'"))?;
    }
    let mut decl = Declaration {
        kind,
        type_name,
        name,
        line: first.line,
        value: None,
        value_span: None,
        value_error: None,
        array,
    };
    match next.tok {
        Tok::Punct(';') => return Ok(decl),
        Tok::Assign => {}
        _ => return Err(err(&next, "expected ':=' or ';' after the name")),
    }
    // The value runs to the ';' at bracket depth 0.
    let value_start = next.end;
    let mut depth = 0i32;
    let value_end;
    loop {
        let u = lx.next()?.ok_or_else(|| err(&nm, &format!("declaration of {} has no ';'", decl.name)))?;
        match u.tok {
            Tok::Punct('[') | Tok::Punct('(') => depth += 1,
            Tok::Punct(']') | Tok::Punct(')') => depth -= 1,
            Tok::Punct(';') if depth <= 0 => {
                value_end = u.start;
                break;
            }
            _ if word_is(&u, "ENDMODULE") => {
                return Err(err(&nm, &format!("declaration of {} has no ';'", decl.name)))
            }
            _ => {}
        }
    }
    let raw = &text[value_start..value_end];
    let lead = raw.len() - raw.trim_start().len();
    let (s, e) = (value_start + lead, value_start + raw.trim_end().len());
    decl.value_span = Some((s, e));
    // Parse the value as a literal at its position, for exact error locations.
    let (line, column) = position_of(text, s);
    let mut cur = Cursor::with_position(text, s, line, column);
    match parse_value_at(&mut cur, 0) {
        Ok(v) if cur.offset() == e => decl.value = Some(v),
        Ok(_) => decl.value_error = Some("the value is an expression, not a literal".into()),
        Err(se) => decl.value_error = Some(se.to_string()),
    }
    Ok(decl)
}

/// 1-based line and column (characters) of a byte offset.
fn position_of(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map(|l| l.chars().count() + 1).unwrap_or(1);
    (line, column)
}

impl Module {
    /// Find a declaration by name (case-insensitive, as RAPID).
    #[must_use]
    pub fn find(&self, name: &str) -> Option<&Declaration> {
        self.declarations.iter().find(|d| d.name.eq_ignore_ascii_case(name))
    }

    /// All `tooldata` declarations.
    pub fn tools(&self) -> impl Iterator<Item = &Declaration> {
        self.declarations.iter().filter(|d| d.type_name.eq_ignore_ascii_case("tooldata"))
    }
}

/// A problem `rapid check` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Problem {
    /// 1-based line.
    pub line: usize,
    /// The data's name.
    pub name: String,
    /// `error` (the controller would reject or misuse it) or `warning`.
    pub severity: &'static str,
    /// What is wrong, with the value.
    pub message: String,
}

/// How far |‖q‖−1| of a stored quaternion may be from 0: `num` is an f32
/// printed with 6 significant digits (docs/RAPID.md), so a unit quaternion
/// as the controller saves it is off by up to a few 1e-6. `rapid check` and
/// the write gate (`service::gate`) both use this one number.
pub const QUATERNION_TOLERANCE: f64 = 1e-5;

/// Check every tooldata declaration: identifiers, duplicates, literal
/// values, quaternion normalisation, mass, declaration kind.
#[must_use]
pub fn check_tools(m: &Module) -> Vec<Problem> {
    let mut out = Vec::new();
    let mut push = |d: &Declaration, severity, message: String| {
        out.push(Problem { line: d.line, name: d.name.clone(), severity, message })
    };
    for (i, d) in m.declarations.iter().enumerate() {
        if m.declarations[..i].iter().any(|e| e.name.eq_ignore_ascii_case(&d.name)) {
            push(d, "error", format!("{} is declared twice (names are case-insensitive)", d.name));
        }
    }
    for d in m.tools() {
        if let Err(e) = check_identifier(&d.name) {
            push(d, "error", e.to_string());
        }
        if !d.kind.usable_as_motion_tool() {
            push(
                d,
                "warning",
                format!(
                    "{} is {}: motion instructions need PERS or TASK PERS tooldata",
                    d.name,
                    d.kind.keywords()
                ),
            );
        }
        if d.array {
            continue;
        }
        let Some(v) = &d.value else {
            let why = d.value_error.clone().unwrap_or_else(|| "no initial value".into());
            push(d, "warning", format!("value not checked: {why}"));
            continue;
        };
        match ToolData::from_value(v, "tooldata") {
            Err(e) => push(d, "error", e.to_string()),
            Ok(t) => {
                let q = t.tframe.rot.norm_error();
                if q > QUATERNION_TOLERANCE {
                    push(d, "error", format!("tframe.rot is not normalised: |‖q‖−1| = {q:.2e} (above {QUATERNION_TOLERANCE:.0e})"));
                }
                let a = t.tload.aom.norm_error();
                if a > QUATERNION_TOLERANCE {
                    push(d, "error", format!("tload.aom is not normalised: |‖q‖−1| = {a:.2e}"));
                }
                if t.tload.mass <= 0.0 {
                    push(d, "error", format!("tload.mass = {} kg: a robot-held tool needs mass > 0 (event 41438 'Undefined load')", t.tload.mass));
                }
                if t.tload.inertia.iter().any(|x| *x < 0.0) {
                    push(d, "error", "tload inertia must be ≥ 0".to_string());
                }
                if !t.robhold {
                    push(
                        d,
                        "warning",
                        "robhold is FALSE: a stationary tool (tframe in world coordinates)".to_string(),
                    );
                }
            }
        }
    }
    out
}

/// Replace the value of the named tooldata in `text`, leaving every other
/// byte unchanged.
///
/// # Errors
/// The module does not parse, has no such data, the data is not a tooldata,
/// or its kind cannot be a motion tool (CONST, VAR).
pub fn replace_tooldata(text: &str, name: &str, new: &ToolData) -> Result<String, ModuleError> {
    let m = parse_module(text)?;
    let d = m.find(name).ok_or_else(|| ModuleError {
        line: 1,
        column: 1,
        message: format!("module {} declares no data named {name}", m.name),
    })?;
    let fail = |msg: String| ModuleError { line: d.line, column: 1, message: msg };
    if !d.type_name.eq_ignore_ascii_case("tooldata") || d.array {
        return Err(fail(format!("{} is a {}, not a tooldata", d.name, d.type_name)));
    }
    if !d.kind.usable_as_motion_tool() {
        return Err(fail(format!(
            "{} is {}; only PERS and TASK PERS tooldata are updated",
            d.name,
            d.kind.keywords()
        )));
    }
    let (s, e) = d.value_span.ok_or_else(|| fail(format!("{} has no initial value to replace", d.name)))?;
    let mut out = String::with_capacity(text.len() + 16);
    out.push_str(&text[..s]);
    out.push_str(&new.to_string());
    out.push_str(&text[e..]);
    Ok(out)
}

/// Options of a generated tool module.
#[derive(Debug, Clone, PartialEq)]
pub struct ToolModule<'a> {
    /// Module name.
    pub module_name: &'a str,
    /// Tool (data) name.
    pub tool_name: &'a str,
    /// `PERS` or `TASK PERS`.
    pub task_pers: bool,
    /// The tooldata.
    pub tool: &'a ToolData,
    /// Header comment lines (provenance), without the leading `!`.
    pub header: &'a [String],
}

/// Errors of the module writer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum WriteError {
    /// Bad module or tool name.
    #[error("{what} name: {error}")]
    Identifier {
        /// `module` or `tool`.
        what: &'static str,
        /// Why (in the message, not a chained source: said once).
        error: IdentifierError,
    },
    /// The tool is not writable as is.
    #[error("refusing to write {name}: {reason}")]
    Tool {
        /// Tool name.
        name: String,
        /// Why.
        reason: String,
    },
    /// A header line would break the module.
    #[error("header line {index} contains a line break or non-ASCII text: {line:?}")]
    Header {
        /// 0-based index.
        index: usize,
        /// The line.
        line: String,
    },
}

/// Write a module with one tooldata (the technician's manual-load export).
/// ASCII only (controller files are Latin-1), CRLF-free, 2-space indent.
///
/// # Errors
/// Invalid identifiers, mass ≤ 0, an unusable quaternion, non-ASCII header.
pub fn write_tool_module(m: &ToolModule<'_>) -> Result<String, WriteError> {
    check_identifier(m.module_name).map_err(|error| WriteError::Identifier { what: "module", error })?;
    check_identifier(m.tool_name).map_err(|error| WriteError::Identifier { what: "tool", error })?;
    let t = m.tool;
    let bad = |reason: String| WriteError::Tool { name: m.tool_name.into(), reason };
    if !(t.tload.mass > 0.0 && t.tload.mass.is_finite()) {
        return Err(bad(format!("tload.mass = {} kg; a robot-held tool needs mass > 0", t.tload.mass)));
    }
    let iso = t.tframe.to_iso().ok_or_else(|| bad("tframe.rot is zero or not finite".into()))?;
    let all = t
        .tframe
        .trans
        .0
        .iter()
        .chain(&t.tframe.rot.0)
        .chain(&t.tload.cog.0)
        .chain(&t.tload.aom.0)
        .chain(&t.tload.inertia);
    if all.chain(std::iter::once(&t.tload.mass)).any(|x| !x.is_finite()) {
        return Err(bad("a value is NaN or infinite".into()));
    }
    if !t.robhold {
        return Err(bad("robhold is FALSE; toolcal calibrates robot-held tools".into()));
    }
    for (index, line) in m.header.iter().enumerate() {
        if !line.is_ascii() || line.contains(['\n', '\r']) {
            return Err(WriteError::Header { index, line: line.clone() });
        }
    }
    // Display only: angles below 1e-6° are quaternion rounding, shown as 0.
    let e = crate::math::euler_zyx_deg_from_rotation(&iso.rotation.to_rotation_matrix()).map(|a| {
        if a.abs() < 1e-6 {
            0.0
        } else {
            a
        }
    });
    let mut s = format!("MODULE {}\n", m.module_name);
    for line in m.header {
        if line.is_empty() {
            s.push_str("  !\n");
        } else {
            s.push_str(&format!("  ! {line}\n"));
        }
    }
    s.push_str(&format!(
        "  ! tframe EulerZYX [deg] EZ={} EY={} EX={}\n",
        super::number::format_num(e[0]),
        super::number::format_num(e[1]),
        super::number::format_num(e[2])
    ));
    let kw = if m.task_pers { "TASK PERS" } else { "PERS" };
    s.push_str(&format!("  {kw} tooldata {}:={};\n", m.tool_name, t));
    s.push_str("ENDMODULE\n");
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const SAMPLE: &str = "%%%\n  VERSION:1\n  LANGUAGE:ENGLISH\n%%%\n\nMODULE CalibData(SYSMODULE, NOSTEPIN)\n  ! tools of cell 3; \"quoted\" ENDMODULE in a comment\n  TASK PERS tooldata tGun:=[TRUE,[[80.8801,-0.792657,372.832],[0.950301,0.00218631,0.311128,-0.0110736]],[5.2,[34.6,-12.3,73.3],[1,0,0,0],0.048,0.077,0.012]];\n  LOCAL PERS jointtarget jt1:=[[0,0,0,0,30,0],[9E+09,9E+09,9E+09,9E+09,9E+09,9E+09]];\n  CONST num nOffs:=-1.85403E-06;\n  VAR string s:=\"a;b\"\"c\";\n  PERS num nArr{3}:=[1,2,3];\n  CONST num nExpr:=2*3;\n  PROC main()\n    ! PERS tooldata fake:=[...];\n    MoveL p10, v100, fine, tGun;\n    IF TRUE THEN\n      TPWrite \"ENDPROC\";\n    ENDIF\n  ENDPROC\n  FUNC num twice(num x)\n    RETURN 2*x;\n  ENDFUNC\n  pers tooldata tLower:=[TRUE,[[0,0,100],[1,0,0,0]],[1,[0,0,1],[1,0,0,0],0,0,0]];\nENDMODULE\n";

    #[test]
    fn parses_controller_style_module() {
        let m = parse_module(SAMPLE).unwrap();
        assert_eq!(m.name, "CalibData");
        assert_eq!(m.attributes, vec!["SYSMODULE", "NOSTEPIN"]);
        assert!(m.has_header);
        assert_eq!(m.routines, vec!["main", "twice"]);
        let names: Vec<&str> = m.declarations.iter().map(|d| d.name.as_str()).collect();
        assert_eq!(names, vec!["tGun", "jt1", "nOffs", "s", "nArr", "nExpr", "tLower"]);
        let g = m.find("TGUN").unwrap();
        assert_eq!((g.kind, g.line), (DeclKind::TaskPers, 8));
        assert_eq!(m.find("jt1").unwrap().kind, DeclKind::LocalPers);
        assert!(m.find("nExpr").unwrap().value_error.is_some());
        assert_eq!(m.tools().count(), 2);
        assert!(check_tools(&m).is_empty(), "{:?}", check_tools(&m));
    }

    #[test]
    fn in_place_update_changes_only_the_value() {
        let new =
            ToolData::parse("[TRUE,[[1,2,3],[1,0,0,0]],[5.2,[34.6,-12.3,73.3],[1,0,0,0],0.048,0.077,0.012]]")
                .unwrap();
        let out = replace_tooldata(SAMPLE, "tgun", &new).unwrap();
        let old = "[TRUE,[[80.8801,-0.792657,372.832],[0.950301,0.00218631,0.311128,-0.0110736]],[5.2,[34.6,-12.3,73.3],[1,0,0,0],0.048,0.077,0.012]]";
        assert_eq!(out, SAMPLE.replacen(old, &new.to_string(), 1));
        assert_eq!(parse_module(&out).unwrap().declarations.len(), 7);
        assert!(replace_tooldata(SAMPLE, "nOffs", &new).is_err());
        assert!(replace_tooldata(SAMPLE, "nope", &new).is_err());
    }

    #[test]
    fn check_reports_problems() {
        let text = "MODULE M\n  PERS tooldata tool0x:=[TRUE,[[0,0,1],[0.9,0,0,0]],[0,[0,0,0],[1,0,0,0],0,0,0]];\n  CONST tooldata TOOL0:=[TRUE,[[0,0,1],[1,0,0,0]],[1,[0,0,0],[1,0,0,0],0,0,0]];\n  PERS tooldata aVeryLongToolNameThatIsLongerThan32:=[TRUE,[[0,0,1],[1,0,0,0]],[1,[0,0,0],[1,0,0,0],0,0,0]];\n  PERS tooldata tool0X:=[TRUE,[[0,0,1],[1,0,0,0]],[1,[0,0,0],[1,0,0,0],0,0,0]];\nENDMODULE\n";
        let p = check_tools(&parse_module(text).unwrap());
        let msgs: Vec<String> =
            p.iter().map(|x| format!("{}:{}:{}", x.line, x.severity, x.message)).collect();
        assert!(msgs.iter().any(|m| m.contains("not normalised")), "{msgs:?}");
        assert!(msgs.iter().any(|m| m.contains("mass = 0")), "{msgs:?}");
        assert!(msgs.iter().any(|m| m.contains("predefined")), "{msgs:?}");
        assert!(msgs.iter().any(|m| m.contains("not a RAPID identifier")), "{msgs:?}");
        assert!(msgs.iter().any(|m| m.contains("declared twice")), "{msgs:?}");
        assert!(msgs.iter().any(|m| m.contains("CONST")), "{msgs:?}");
    }

    #[test]
    fn identifiers() {
        assert!(check_identifier("tRivetGun").is_ok());
        assert!(check_identifier(&"a".repeat(32)).is_ok());
        assert!(matches!(check_identifier(&"a".repeat(33)), Err(IdentifierError::Invalid { .. })));
        assert!(matches!(check_identifier("1tool"), Err(IdentifierError::Invalid { .. })));
        assert!(matches!(check_identifier("PeRs"), Err(IdentifierError::Reserved { .. })));
        assert!(matches!(check_identifier("Tool0"), Err(IdentifierError::Predefined { .. })));
        assert!(matches!(check_identifier("tool-1"), Err(IdentifierError::Invalid { .. })));
    }

    #[test]
    fn malformed_modules_have_positions() {
        assert_eq!(
            parse_module("MODULE M\n  PERS num a:=1;\n").unwrap_err().message,
            "module M has no ENDMODULE"
        );
        let e = parse_module("MODULE M\n  PROC p()\n  ENDMODULE\n").unwrap_err();
        assert!(e.message.contains("PROC without ENDPROC"), "{e}");
        let e = parse_module("MODULE M\n  PERS tooldata t:=[TRUE,[[0,0,0],[1,0,0,0]],[1,[0,0,0],[1,0,0,0],0,0,0]]\nENDMODULE\n").unwrap_err();
        assert!(e.message.contains("no ';'"), "{e}");
        assert!(parse_module("").is_err());
        assert!(parse_module("PROC x()\nENDPROC").is_err());
        let m = parse_module("MODULE M\n  PERS tooldata t:=[TRUE,[[0,0,x],[1,0,0,0]],[1,[0,0,0],[1,0,0,0],0,0,0]];\nENDMODULE\n").unwrap();
        let err = m.find("t").unwrap().value_error.clone().unwrap();
        assert!(err.contains("line 2"), "{err}");
    }

    proptest! {
        #[test]
        fn never_panics(s in "\\PC{0,300}") {
            let _ = parse_module(&s);
        }

        /// Mutations of a real module (byte deletions and insertions of
        /// RAPID punctuation) never panic.
        #[test]
        fn mutated_modules_never_panic(cut in 0usize..1000, len in 0usize..20, ins in "[\\[\\];:=!\"%A-Z ]{0,5}") {
            let s = SAMPLE;
            let a = cut.min(s.len());
            let a = (0..=a).rev().find(|i| s.is_char_boundary(*i)).unwrap_or(0);
            let b = (a + len).min(s.len());
            let b = (b..=s.len()).find(|i| s.is_char_boundary(*i)).unwrap_or(s.len());
            let mutated = format!("{}{}{}", &s[..a], ins, &s[b..]);
            if let Ok(m) = parse_module(&mutated) {
                let _ = check_tools(&m);
            }
        }
    }

    #[test]
    fn a_latin1_module_round_trips_byte_for_byte() {
        let bytes = b"MODULE M\n  ! Winkel 90\xb0, Gr\xfc\xdfe\n  PERS tooldata t:=[TRUE,[[0,0,1],[1,0,0,0]],[1,[0,0,1],[1,0,0,0],0,0,0]];\nENDMODULE\n";
        let (text, enc) = decode_module(bytes);
        assert_eq!(enc, ModuleEncoding::Latin1);
        assert!(text.contains("90°, Grüße"));
        assert_eq!(encode_module(&text, enc).unwrap(), bytes.to_vec());
        assert!(parse_module(&text).is_ok());
        let e = encode_module("MODULE M\n ! σ\nENDMODULE\n", ModuleEncoding::Latin1).unwrap_err();
        assert_eq!((e.line, e.ch), (2, 'σ'));
        assert!(e.to_string().starts_with("line 2:"), "{e}");
        let (t, enc) = decode_module("MODULE M\n ! 90°\nENDMODULE\n".as_bytes());
        assert_eq!((t.as_str(), enc), ("MODULE M\n ! 90°\nENDMODULE\n", ModuleEncoding::Utf8));
    }
}
