//! RAPID data literals: `num`, `bool`, `string` and nested aggregates,
//! parsed with positions so that every error names line and column.
//!
//! Pure: works on `&str`. Grammar (rapid-tooldata.md §8, intellij-rapid
//! lexer): numbers `123`, `12.5`, `.5`, `5.`, `1E3`, `-1.85403E-06`, `9E+09`,
//! hexadecimal `0x1F`, with a unary `-` or `+`; `TRUE`/`FALSE` in any case;
//! strings in double quotes with `""` for a quote; aggregates `[a, b, …]`.

use serde::Serialize;

/// A parsed literal with the position of its first character.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Value {
    /// What it is.
    pub kind: ValueKind,
    /// 1-based line.
    pub line: usize,
    /// 1-based column (in characters).
    pub column: usize,
}

/// The kinds of literal.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "type", content = "value", rename_all = "lowercase")]
pub enum ValueKind {
    /// A `num` (or `dnum`) value.
    Num(f64),
    /// A `bool`.
    Bool(bool),
    /// A `string`, unescaped.
    Str(String),
    /// An aggregate `[ … ]`.
    Agg(Vec<Value>),
}

/// A syntax error with its position.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("line {line}, column {column}: {message}")]
pub struct SyntaxError {
    /// 1-based line.
    pub line: usize,
    /// 1-based column.
    pub column: usize,
    /// What is wrong, with the offending text.
    pub message: String,
}

/// Maximum nesting depth: RAPID records nest four deep at most
/// (`robtarget`); the limit only stops hostile input from exhausting the stack.
const MAX_DEPTH: usize = 32;

/// A character cursor that tracks line and column.
#[derive(Debug, Clone)]
pub(crate) struct Cursor<'a> {
    text: &'a str,
    pos: usize,
    line: usize,
    column: usize,
}

impl<'a> Cursor<'a> {
    pub(crate) fn new(text: &'a str) -> Self {
        Self { text, pos: 0, line: 1, column: 1 }
    }

    pub(crate) fn with_position(text: &'a str, pos: usize, line: usize, column: usize) -> Self {
        Self { text, pos, line, column }
    }

    pub(crate) fn offset(&self) -> usize {
        self.pos
    }

    pub(crate) fn position(&self) -> (usize, usize) {
        (self.line, self.column)
    }

    pub(crate) fn peek(&self) -> Option<char> {
        self.text[self.pos..].chars().next()
    }

    pub(crate) fn bump(&mut self) -> Option<char> {
        let c = self.peek()?;
        self.pos += c.len_utf8();
        if c == '\n' {
            self.line += 1;
            self.column = 1;
        } else {
            self.column += 1;
        }
        Some(c)
    }

    pub(crate) fn error(&self, message: impl Into<String>) -> SyntaxError {
        SyntaxError { line: self.line, column: self.column, message: message.into() }
    }

    /// Skip white space and `!` comments.
    pub(crate) fn skip_trivia(&mut self) {
        while let Some(c) = self.peek() {
            if c.is_whitespace() {
                self.bump();
            } else if c == '!' {
                while let Some(c) = self.peek() {
                    if c == '\n' {
                        break;
                    }
                    self.bump();
                }
            } else {
                break;
            }
        }
    }

    pub(crate) fn rest(&self) -> &'a str {
        &self.text[self.pos..]
    }
}

fn snippet(s: &str) -> String {
    let t: String = s.chars().take_while(|c| !c.is_whitespace() && !",;[]".contains(*c)).take(24).collect();
    if t.is_empty() {
        s.chars().next().map(|c| c.to_string()).unwrap_or_else(|| "end of input".into())
    } else {
        t
    }
}

fn parse_number(cur: &mut Cursor<'_>) -> Result<f64, SyntaxError> {
    let start = cur.clone();
    let mut sign = 1.0;
    if let Some(c @ ('-' | '+')) = cur.peek() {
        if c == '-' {
            sign = -1.0;
        }
        cur.bump();
        cur.skip_trivia();
    }
    let rest = cur.rest();
    if rest.len() > 1 && (rest.starts_with("0x") || rest.starts_with("0X")) {
        cur.bump();
        cur.bump();
        let mut digits = String::new();
        while let Some(c) = cur.peek().filter(char::is_ascii_hexdigit) {
            digits.push(c);
            cur.bump();
        }
        return u64::from_str_radix(&digits, 16)
            .map(|v| sign * v as f64)
            .map_err(|_| start.error(format!("invalid hexadecimal number {:?}", snippet(start.rest()))));
    }
    let mut text = String::new();
    let mut seen_digit = false;
    while let Some(c) = cur.peek() {
        if c.is_ascii_digit() {
            seen_digit = true;
        } else if !(c == '.'
            || c == 'e'
            || c == 'E'
            || ((c == '-' || c == '+') && text.ends_with(['e', 'E'])))
        {
            break;
        }
        text.push(c);
        cur.bump();
    }
    if !seen_digit {
        return Err(start.error(format!("expected a number, found {:?}", snippet(start.rest()))));
    }
    // Rust's parser accepts "5." and ".5" and exponents, as RAPID does.
    let v: f64 = text.parse().map_err(|_| start.error(format!("invalid number {text:?}")))?;
    // RAPID `num` is a 32-bit float: beyond its range the controller
    // cannot hold the value, and printing it would not be what it keeps.
    if !v.is_finite() || v > f64::from(f32::MAX) {
        return Err(start.error(format!("number {text:?} is out of range (RAPID num is a 32-bit float)")));
    }
    Ok(sign * v)
}

fn parse_string(cur: &mut Cursor<'_>) -> Result<String, SyntaxError> {
    let start = cur.clone();
    cur.bump(); // opening quote
    let mut s = String::new();
    loop {
        match cur.bump() {
            None | Some('\n') => return Err(start.error("unterminated string")),
            Some('"') => {
                if cur.peek() == Some('"') {
                    cur.bump();
                    s.push('"');
                } else {
                    return Ok(s);
                }
            }
            Some(c) => s.push(c),
        }
    }
}

pub(crate) fn parse_value_at(cur: &mut Cursor<'_>, depth: usize) -> Result<Value, SyntaxError> {
    cur.skip_trivia();
    let (line, column) = cur.position();
    let kind = match cur.peek() {
        None => return Err(cur.error("unexpected end of input, expected a value")),
        Some('[') => {
            if depth >= MAX_DEPTH {
                return Err(cur.error(format!("aggregates nested deeper than {MAX_DEPTH}")));
            }
            cur.bump();
            let mut items = Vec::new();
            cur.skip_trivia();
            if cur.peek() == Some(']') {
                cur.bump();
                return Ok(Value { kind: ValueKind::Agg(items), line, column });
            }
            loop {
                items.push(parse_value_at(cur, depth + 1)?);
                cur.skip_trivia();
                match cur.peek() {
                    Some(',') => {
                        cur.bump();
                    }
                    Some(']') => {
                        cur.bump();
                        break;
                    }
                    None => {
                        return Err(SyntaxError {
                            line,
                            column,
                            message: "unbalanced '[': no matching ']'".into(),
                        })
                    }
                    Some(_) => {
                        return Err(cur.error(format!("expected ',' or ']', found {:?}", snippet(cur.rest()))))
                    }
                }
            }
            ValueKind::Agg(items)
        }
        Some('"') => ValueKind::Str(parse_string(cur)?),
        Some(c) if c.is_ascii_alphabetic() => {
            let word: String =
                cur.rest().chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
            let kind = match word.to_ascii_uppercase().as_str() {
                "TRUE" => ValueKind::Bool(true),
                "FALSE" => ValueKind::Bool(false),
                _ => return Err(cur.error(format!("expected a value, found {word:?}"))),
            };
            for _ in 0..word.chars().count() {
                cur.bump();
            }
            kind
        }
        Some(_) => ValueKind::Num(parse_number(cur)?),
    };
    Ok(Value { kind, line, column })
}

/// Parse one literal; anything but trivia after it is an error.
///
/// # Errors
/// [`SyntaxError`] with line and column.
pub fn parse_value(text: &str) -> Result<Value, SyntaxError> {
    let mut cur = Cursor::new(text);
    let v = parse_value_at(&mut cur, 0)?;
    cur.skip_trivia();
    if let Some(c) = cur.peek() {
        if c == ']' {
            return Err(cur.error("unbalanced ']'"));
        }
        return Err(cur.error(format!("unexpected {:?} after the value", snippet(cur.rest()))));
    }
    Ok(v)
}

impl Value {
    /// A short name of the kind, for error messages.
    #[must_use]
    pub fn kind_name(&self) -> &'static str {
        match self.kind {
            ValueKind::Num(_) => "num",
            ValueKind::Bool(_) => "bool",
            ValueKind::Str(_) => "string",
            ValueKind::Agg(_) => "aggregate",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn num(s: &str) -> f64 {
        match parse_value(s).unwrap().kind {
            ValueKind::Num(v) => v,
            k => panic!("{k:?}"),
        }
    }

    #[test]
    fn numbers() {
        assert_eq!(num("123"), 123.0);
        assert_eq!(num(".5"), 0.5);
        assert_eq!(num("5."), 5.0);
        assert_eq!(num("1E3"), 1000.0);
        assert_eq!(num("-1.85403E-06"), -1.85403e-6);
        assert_eq!(num("9E+09"), 9e9);
        assert_eq!(num("- 2"), -2.0);
        assert_eq!(num("0x1F"), 31.0);
        assert!(parse_value("1e999").is_err());
        assert!(parse_value("1.2.3").is_err());
        assert!(parse_value("-").is_err());
    }

    #[test]
    fn strings_bools_aggregates() {
        assert_eq!(parse_value("\"say \"\"hi\"\"\"").unwrap().kind, ValueKind::Str("say \"hi\"".into()));
        assert_eq!(parse_value("true").unwrap().kind, ValueKind::Bool(true));
        let v = parse_value("[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]").unwrap();
        let ValueKind::Agg(items) = &v.kind else { panic!() };
        assert_eq!(items.len(), 3);
        assert_eq!((items[1].line, items[1].column), (1, 7));
    }

    #[test]
    fn errors_have_positions() {
        let e = parse_value("[1,2\n,[3,x]]").unwrap_err();
        assert_eq!((e.line, e.column), (2, 5));
        assert!(e.message.contains('x'));
        let e = parse_value("[1,2").unwrap_err();
        assert!(e.message.contains("unbalanced"), "{e}");
        assert!(parse_value("[1,2]]").unwrap_err().message.contains("unbalanced"));
        assert!(parse_value("\"abc").unwrap_err().message.contains("unterminated"));
        let deep = "[".repeat(100) + &"]".repeat(100);
        assert!(parse_value(&deep).is_err());
    }

    proptest! {
        #[test]
        fn never_panics(s in "\\PC{0,200}") {
            let _ = parse_value(&s);
        }

        #[test]
        fn never_panics_on_literal_like_input(s in "[\\[\\]0-9.,eE+\\-\" TRUEFALS!\n]{0,200}") {
            let _ = parse_value(&s);
        }
    }
}
