//! The text formats: delimited and whitespace-separated tables (`csv`,
//! `text`), named points (`named`) and Leica PTS (`pts`).

use super::{
    state_units, truncate, units_statement, ColumnMap, Format, PointSetError, Raw, Units, UnknownUnit,
};
use crate::math::Point3;

/// What separates the values of a row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Delim {
    Comma,
    Semicolon,
    Tab,
    Whitespace,
}

impl Delim {
    fn split(self, line: &str) -> Vec<&str> {
        match self {
            Delim::Comma => line.split(',').map(str::trim).collect(),
            Delim::Semicolon => line.split(';').map(str::trim).collect(),
            Delim::Tab => line.split('\t').map(str::trim).collect(),
            Delim::Whitespace => line.split_whitespace().collect(),
        }
    }

    /// Decimal commas can be read only where the comma is not the delimiter.
    fn decimal_comma(self) -> bool {
        self != Delim::Comma
    }
}

/// A number in a decimal-comma locale: digits, one comma, digits.
fn decimal_comma_number(s: &str) -> bool {
    let s = s.strip_prefix(['-', '+']).unwrap_or(s);
    match s.split_once(',') {
        Some((a, b)) => {
            !a.is_empty()
                && !b.is_empty()
                && a.bytes().all(|c| c.is_ascii_digit())
                && b.bytes().all(|c| c.is_ascii_digit())
        }
        None => false,
    }
}

fn delimiter(line: &str) -> Delim {
    if line.contains(';') {
        Delim::Semicolon
    } else if line.contains('\t') {
        Delim::Tab
    } else if line.contains(',') {
        // `1,5 2,5 3,5`: whitespace between values, commas inside them.
        let ws: Vec<&str> = line.split_whitespace().collect();
        let numeric_after = |from: usize| {
            ws.len() >= from + 3
                && ws[from..].iter().all(|t| decimal_comma_number(t) || t.parse::<f64>().is_ok())
                && ws[from..].iter().any(|t| t.contains(','))
        };
        if numeric_after(0) || numeric_after(1) {
            Delim::Whitespace
        } else {
            Delim::Comma
        }
    } else {
        Delim::Whitespace
    }
}

/// A value: a plain number, or (where the delimiter allows) a decimal comma.
fn number(field: &str, decimal_comma: bool) -> Option<f64> {
    match field.parse::<f64>() {
        Ok(v) => Some(v),
        Err(_) if decimal_comma && decimal_comma_number(field) => field.replacen(',', ".", 1).parse().ok(),
        Err(_) => None,
    }
}

/// Value `col` (0-based) of a row: a finite number, or a refusal naming
/// the line, the 1-based column and the text.
fn field_value(fields: &[&str], col: usize, line: usize, decimal_comma: bool) -> Result<f64, PointSetError> {
    let f = fields[col];
    let v = number(f, decimal_comma).ok_or_else(|| PointSetError::NotANumber {
        line,
        column: col + 1,
        value: truncate(f),
    })?;
    if !v.is_finite() {
        return Err(PointSetError::NonFinite { line, column: col + 1, value: truncate(f) });
    }
    Ok(v)
}

fn is_number(field: &str, decimal_comma: bool) -> bool {
    number(field, decimal_comma).is_some()
}

/// A comment line: `#` or `//` first. Returns its text.
fn comment(line: &str) -> Option<&str> {
    let t = line.trim_start();
    t.strip_prefix("//").or_else(|| t.strip_prefix('#'))
}

/// The role of a header column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    X,
    Y,
    Z,
    Sigma,
    Sx,
    Sy,
    Sz,
    Name,
    Other,
}

/// A header name without decorations (`X [mm]`, `x_mm`, `"x"`), and the
/// unit the decoration states.
fn column(field: &str) -> (Role, Option<Result<Units, UnknownUnit>>) {
    let f = field.trim().trim_matches('"').trim();
    let lower = f.to_lowercase();
    let (base, unit) = match lower.find(['[', '(']) {
        Some(i) => (
            lower[..i].trim().to_string(),
            Some(Units::parse(&lower[i..]).ok_or_else(|| UnknownUnit(lower[i..].to_string()))),
        ),
        None => (lower.clone(), None),
    };
    let (base, unit) = match base.rsplit_once('_') {
        Some((b, u)) if unit.is_none() && Units::parse(u).is_some() => {
            (b.to_string(), Units::parse(u).map(Ok))
        }
        _ => (base, unit),
    };
    let role = match base.as_str() {
        "x" => Role::X,
        "y" => Role::Y,
        "z" => Role::Z,
        // Not a bare `u`: `x y z u v w` is as often a normal as an uncertainty.
        "sigma" | "σ" | "sd" | "std" | "stddev" | "uncertainty" => Role::Sigma,
        "sx" | "sigma_x" | "sd_x" | "ux" | "σx" => Role::Sx,
        "sy" | "sigma_y" | "sd_y" | "uy" | "σy" => Role::Sy,
        "sz" | "sigma_z" | "sd_z" | "uz" | "σz" => Role::Sz,
        "name" | "id" | "point" | "label" | "point_name" | "pointname" => Role::Name,
        _ => Role::Other,
    };
    (role, unit)
}

/// Where each value of a row is (0-based).
#[derive(Debug, Clone, PartialEq)]
struct Layout {
    xyz: [usize; 3],
    sigma: Option<usize>,
    sxyz: Option<[usize; 3]>,
    name: Option<usize>,
    /// Values a row of this layout has (a header's width; 0 when not known).
    width: usize,
}

impl Layout {
    fn need(&self) -> usize {
        let mut m = self.xyz.iter().copied().max().unwrap_or(0);
        for c in self.sigma.iter().chain(self.name.iter()).chain(self.sxyz.iter().flatten()) {
            m = m.max(*c);
        }
        m + 1
    }

    fn from_map(c: ColumnMap) -> Result<Self, PointSetError> {
        let all = [Some(c.x), Some(c.y), Some(c.z), c.sigma, c.name];
        if all.iter().flatten().any(|n| *n == 0) {
            return Err(PointSetError::Usage("columns are numbered from 1".into()));
        }
        Ok(Layout {
            xyz: [c.x - 1, c.y - 1, c.z - 1],
            sigma: c.sigma.map(|s| s - 1),
            sxyz: None,
            name: c.name.map(|n| n - 1),
            width: 0,
        })
    }
}

/// A header row: the columns by role, and a unit its names state.
fn header_layout(
    fields: &[&str],
    line: usize,
    text: &str,
) -> Result<(Layout, Option<Units>, Vec<String>), PointSetError> {
    let cols: Vec<(Role, Option<Result<Units, UnknownUnit>>)> = fields.iter().map(|f| column(f)).collect();
    let find = |want: Role, name: &'static str| {
        cols.iter().position(|(r, _)| *r == want).ok_or_else(|| PointSetError::MissingColumn {
            line,
            header: truncate(text),
            missing: name,
        })
    };
    let xyz = [find(Role::X, "x")?, find(Role::Y, "y")?, find(Role::Z, "z")?];
    let pos = |want: Role| cols.iter().position(|(r, _)| *r == want);
    let sxyz = match (pos(Role::Sx), pos(Role::Sy), pos(Role::Sz)) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    // The coordinates' and σ's units: each known, all the same.
    let mut unit: Option<(Units, String)> = None;
    for (i, (role, u)) in cols.iter().enumerate() {
        let counts =
            matches!(role, Role::X | Role::Y | Role::Z | Role::Sigma | Role::Sx | Role::Sy | Role::Sz);
        match u {
            Some(Ok(u)) if counts => {
                state_units(&mut unit, *u, format!("line {line}: header column {:?}", truncate(fields[i])))?
            }
            Some(Err(UnknownUnit(t))) if counts => {
                return Err(PointSetError::UnknownUnits {
                    where_: format!("line {line}: header column {:?}", truncate(fields[i])),
                    text: t.clone(),
                })
            }
            _ => {}
        }
    }
    let unit = unit.map(|(u, _)| u);
    let ignored: Vec<String> = fields
        .iter()
        .zip(&cols)
        .filter(|(_, (r, _))| {
            matches!(r, Role::Other) || (sxyz.is_none() && matches!(r, Role::Sx | Role::Sy | Role::Sz))
        })
        .map(|(f, _)| (*f).to_string())
        .collect();
    Ok((
        Layout { xyz, sigma: pos(Role::Sigma), sxyz, name: pos(Role::Name), width: fields.len() },
        unit,
        ignored,
    ))
}

/// A row that names x, y and z (a header), as opposed to a named point.
fn is_header(fields: &[&str], decimal_comma: bool) -> bool {
    let roles: Vec<Role> = fields.iter().map(|f| column(f).0).collect();
    let named = |r: Role| roles.contains(&r);
    (named(Role::X) && named(Role::Y) && named(Role::Z))
        || fields.iter().all(|f| !is_number(f, decimal_comma))
            && fields.iter().any(|f| f.chars().any(char::is_alphabetic))
}

/// The text's shape, for detection: `Pts` for a count line followed by
/// coordinates, `Named` for a name before the numbers, `Csv` for a
/// delimiter, `None` for whitespace-separated text.
pub(super) fn shape(text: &str) -> Option<Format> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut content = text.lines().map(str::trim).filter(|l| !l.is_empty() && comment(l).is_none());
    let first = content.next()?;
    let second = content.next();
    if first.parse::<u64>().is_ok() && second.is_some_and(|s| s.split_whitespace().count() >= 3) {
        return Some(Format::Pts);
    }
    let d = delimiter(first);
    let fields = d.split(first);
    if !is_header(&fields, d.decimal_comma())
        && fields.len() >= 4
        && !is_number(fields[0], d.decimal_comma())
        && fields[1..4].iter().all(|f| is_number(f, d.decimal_comma()))
    {
        return Some(Format::Named);
    }
    if is_header(&fields, d.decimal_comma()) {
        if let Some(row) = second {
            let rd = delimiter(row);
            let rf = rd.split(row);
            if rf.len() >= 4
                && !is_number(rf[0], rd.decimal_comma())
                && rf[1..4].iter().all(|f| is_number(f, rd.decimal_comma()))
                && fields.iter().any(|f| column(f).0 == Role::Name)
            {
                return Some(Format::Named);
            }
        }
    }
    match d {
        Delim::Whitespace => None,
        _ => Some(Format::Csv),
    }
}

/// What a data row gives.
struct Row {
    point: Point3,
    sigma: Option<f64>,
    name: Option<String>,
    /// More values than the layout reads (warned about once).
    extra: bool,
}

/// How the data rows of a table are read, once its first row has told.
#[derive(Clone)]
struct Table {
    delim: Delim,
    layout: Layout,
    mapped: bool,
    format: Format,
}

impl Table {
    /// One data row (not a comment, not blank, trailing comment cut).
    fn row(&self, content: &str, line_no: usize, d: Delim) -> Result<Row, PointSetError> {
        let layout = &self.layout;
        let dc = d.decimal_comma();
        let fields = d.split(content);
        // With `,` between values, a row wider than its layout whose values
        // have no decimal point is a decimal-comma row, not extra columns.
        let expected = if layout.width > 0 { layout.width } else { layout.need() };
        // A named row with `,` between values: a name and more than three
        // numbers none of which has a decimal point reads as well as a
        // name and decimal-comma coordinates (`P1,1,5,2,5`).
        if d == Delim::Comma
            && !self.mapped
            && layout.name == Some(0)
            && layout.width == 0
            && fields.len() > 4
        {
            let numbers = &fields[1..];
            if numbers.iter().all(|f| !f.contains('.')) {
                return Err(PointSetError::AmbiguousDecimalComma {
                    line: line_no,
                    text: truncate(content),
                    fields: fields.len(),
                    expected: 4,
                });
            }
        }
        if d == Delim::Comma && !self.mapped && fields.len() > expected {
            let numeric: Vec<&&str> = fields.iter().filter(|f| f.parse::<f64>().is_ok()).collect();
            if layout.width > 0 || numeric.iter().all(|f| !f.contains('.')) {
                return Err(PointSetError::AmbiguousDecimalComma {
                    line: line_no,
                    text: truncate(content),
                    fields: fields.len(),
                    expected,
                });
            }
        }
        if fields.len() < layout.need() {
            return Err(PointSetError::TooFewColumns {
                line: line_no,
                found: fields.len(),
                need: layout.need(),
            });
        }
        let value = |col: usize| field_value(&fields, col, line_no, dc);
        let point = Point3::new(value(layout.xyz[0])?, value(layout.xyz[1])?, value(layout.xyz[2])?);
        let sigma = match (layout.sigma, layout.sxyz) {
            (Some(c), _) => Some(value(c)?),
            (None, Some([a, b, c])) => {
                let (a, b, c) = (value(a)?, value(b)?, value(c)?);
                if a <= 0.0 || b <= 0.0 || c <= 0.0 {
                    return Err(PointSetError::BadSigma { line: line_no, value: a.min(b).min(c) });
                }
                Some(((a * a + b * b + c * c) / 3.0).sqrt())
            }
            _ => None,
        };
        if let Some(s) = sigma {
            if s <= 0.0 {
                return Err(PointSetError::BadSigma { line: line_no, value: s });
            }
        }
        let name = layout.name.map(|c| fields[c].trim_matches('"').to_string());
        let extra = !self.mapped && layout.width == 0 && fields.len() > layout.need();
        Ok(Row { point, sigma, name, extra })
    }

    /// The content of a line, `None` for a blank or comment line (whose
    /// units statement, if any, goes to `units`).
    fn content<'t>(
        &self,
        line: &'t str,
        line_no: usize,
        units: &mut Option<(Units, String)>,
    ) -> Result<Option<&'t str>, PointSetError> {
        if let Some(c) = comment(line) {
            let where_ = || format!("line {line_no}: {}", truncate(line.trim()));
            match units_statement(c) {
                None => {}
                Some(Ok(u)) => state_units(units, u, where_())?,
                Some(Err(UnknownUnit(text))) => {
                    return Err(PointSetError::UnknownUnits { where_: where_(), text })
                }
            }
            return Ok(None);
        }
        // A trailing `#` comment; a named point's name may hold anything, so
        // not there.
        let content = if self.format == Format::Named {
            line.trim()
        } else {
            line.split('#').next().unwrap_or("").trim()
        };
        Ok((!content.is_empty()).then_some(content))
    }

    /// Named exports are "comma or whitespace separated" line by line;
    /// tables keep their first line's delimiter.
    fn delim_of(&self, content: &str) -> Delim {
        if self.format == Format::Named {
            delimiter(content)
        } else {
            self.delim
        }
    }

    /// Rows of `text`, whose first line is `first_line`, appended to `raw`.
    /// The first failing row ends it (with its line number).
    fn rows(
        &self,
        text: &str,
        first_line: usize,
        raw: &mut Raw,
        extra_at: &mut Option<usize>,
    ) -> Result<(), PointSetError> {
        let mut sigma = Vec::new();
        let mut names = Vec::new();
        for (k, line) in text.lines().enumerate() {
            let line_no = first_line + k;
            let Some(content) = self.content(line, line_no, &mut raw.units)? else { continue };
            let row = self.row(content, line_no, self.delim_of(content))?;
            if row.extra && extra_at.is_none() {
                *extra_at = Some(line_no);
            }
            raw.points.push(row.point);
            raw.lines.push(line_no);
            sigma.extend(row.sigma);
            names.extend(row.name);
        }
        if !sigma.is_empty() {
            raw.sigma.get_or_insert_with(Vec::new).extend(sigma);
        }
        if !names.is_empty() {
            raw.names.get_or_insert_with(Vec::new).extend(names);
        }
        Ok(())
    }
}

/// Text past which the data rows are read on every core (a 2-million-point
/// scan is ~68 MB; parsing it was a third of `calibrate`).
const PARALLEL_BYTES: usize = 4 << 20;

/// Parse a text format.
pub(super) fn parse(text: &str, format: Format, columns: Option<ColumnMap>) -> Result<Raw, PointSetError> {
    if format == Format::Pts {
        return parse_pts(text);
    }
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut raw = Raw::default();
    let mapped = columns.is_some();
    let mut layout: Option<Layout> = columns.map(Layout::from_map).transpose()?;
    let mut header_seen = false;
    let mut extra_at: Option<usize> = None;
    // The first lines, one by one, until the first data row has fixed the
    // delimiter and the layout: the header, comments, units.
    let mut offset = 0;
    let mut line_no = 0;
    let mut table: Option<Table> = None;
    for line in text.split_inclusive('\n') {
        offset += line.len();
        line_no += 1;
        let line = line.strip_suffix('\n').unwrap_or(line);
        let line = line.strip_suffix('\r').unwrap_or(line);
        let probe = Table {
            delim: Delim::Whitespace,
            layout: Layout::from_map(ColumnMap { x: 1, y: 2, z: 3, sigma: None, name: None })?,
            mapped,
            format,
        };
        let Some(content) = probe.content(line, line_no, &mut raw.units)? else { continue };
        let d = delimiter(content);
        let fields = d.split(content);
        if !header_seen && is_header(&fields, d.decimal_comma()) {
            header_seen = true;
            let (l, unit, ignored) = header_layout(&fields, line_no, content)?;
            if let Some(u) = unit {
                state_units(&mut raw.units, u, format!("line {line_no}: header {}", truncate(content)))?;
            }
            if !mapped {
                if !ignored.is_empty() {
                    raw.warnings.push(format!("line {line_no}: ignoring column(s) {}", ignored.join(", ")));
                }
                layout = Some(l);
            }
            continue;
        }
        let l = layout.clone().unwrap_or_else(|| default_layout(&fields, format, d.decimal_comma()));
        let t = Table { delim: d, layout: l, mapped, format };
        t.rows(line, line_no, &mut raw, &mut extra_at)?;
        table = Some(t);
        break;
    }
    if let Some(t) = table {
        let rest = &text[offset.min(text.len())..];
        if rest.len() >= PARALLEL_BYTES {
            parallel_rows(&t, rest, line_no + 1, &mut raw, &mut extra_at)?;
        } else {
            t.rows(rest, line_no + 1, &mut raw, &mut extra_at)?;
        }
        if let Some(at) = extra_at {
            raw.warnings.push(format!(
                "line {at}: more values than {}; reading those and ignoring the rest (give columns = {{ … }} to \
                 read a σ column)",
                describe(&t.layout)
            ));
        }
    }
    if raw.sigma.as_ref().is_some_and(|s| s.len() != raw.points.len()) {
        return Err(PointSetError::Usage("some rows have a σ and some do not".into()));
    }
    Ok(raw)
}

/// The rows of a big text on every core: split at line ends into chunks,
/// each parsed on its own, joined in order; the first failing line (in the
/// file's order) is the error, as one pass would give it.
fn parallel_rows(
    t: &Table,
    text: &str,
    first_line: usize,
    raw: &mut Raw,
    extra_at: &mut Option<usize>,
) -> Result<(), PointSetError> {
    use rayon::prelude::*;
    let want = rayon::current_num_threads().max(1) * 4;
    let size = text.len().div_ceil(want).max(1);
    let mut bounds = vec![0];
    while let Some(&last) = bounds.last() {
        if last >= text.len() {
            break;
        }
        let target = (last + size).min(text.len());
        // Search bytes: `target` may fall inside a multi-byte character,
        // a line end never does.
        let end =
            text.as_bytes()[target..].iter().position(|b| *b == b'\n').map_or(text.len(), |i| target + i + 1);
        bounds.push(end);
    }
    let chunks: Vec<&str> = bounds.windows(2).map(|w| &text[w[0]..w[1]]).collect();
    let lines: Vec<usize> = chunks.par_iter().map(|c| c.bytes().filter(|b| *b == b'\n').count()).collect();
    let mut starts = Vec::with_capacity(chunks.len());
    let mut at = first_line;
    for n in &lines {
        starts.push(at);
        at += n;
    }
    let parts: Vec<(Result<(), PointSetError>, Raw, Option<usize>)> = chunks
        .par_iter()
        .zip(starts.par_iter())
        .map(|(c, s)| {
            let (mut part, mut extra) = (Raw::default(), None);
            let r = t.rows(c, *s, &mut part, &mut extra);
            (r, part, extra)
        })
        .collect();
    for (r, part, extra) in parts {
        r?;
        raw.points.extend(part.points);
        raw.lines.extend(part.lines);
        if let Some(s) = part.sigma {
            raw.sigma.get_or_insert_with(Vec::new).extend(s);
        }
        if let Some(n) = part.names {
            raw.names.get_or_insert_with(Vec::new).extend(n);
        }
        if let Some((u, where_)) = part.units {
            state_units(&mut raw.units, u, where_)?;
        }
        if extra_at.is_none() {
            *extra_at = extra;
        }
    }
    Ok(())
}

fn describe(l: &Layout) -> String {
    let mut parts = vec!["x y z"];
    if l.name.is_some() {
        parts.insert(0, "a name,");
    }
    if l.sigma.is_some() {
        parts.push("σ");
    }
    if l.sxyz.is_some() {
        parts.push("sx sy sz");
    }
    parts.join(" ")
}

/// The layout of a headerless row: a name first when the format is named
/// (or the first value is not a number), then x y z; after them, one value
/// is σ and three are sx sy sz. Plain tables read x y z only.
fn default_layout(fields: &[&str], format: Format, dc: bool) -> Layout {
    let named = format == Format::Named
        || (fields.len() >= 4 && !is_number(fields[0], dc) && fields[1..4].iter().all(|f| is_number(f, dc)));
    if !named {
        return Layout { xyz: [0, 1, 2], sigma: None, sxyz: None, name: None, width: 0 };
    }
    let numbers = fields.len().saturating_sub(1);
    let (sigma, sxyz) = match numbers {
        4 => (Some(4), None),
        6 => (None, Some([4, 5, 6])),
        _ => (None, None),
    };
    Layout { xyz: [1, 2, 3], sigma, sxyz, name: Some(0), width: 0 }
}

/// Leica PTS: one or more blocks of a count line and that many rows of
/// `x y z [intensity [r g b]]`.
fn parse_pts(text: &str) -> Result<Raw, PointSetError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut raw = Raw::default();
    // (line of the count, count, rows still owed)
    let mut block: Option<(usize, usize, usize)> = None;
    for (i, line) in text.lines().enumerate() {
        let line_no = i + 1;
        if let Some(c) = comment(line) {
            let where_ = || format!("line {line_no}: {}", truncate(line.trim()));
            match units_statement(c) {
                None => {}
                Some(Ok(u)) => state_units(&mut raw.units, u, where_())?,
                Some(Err(UnknownUnit(text))) => {
                    return Err(PointSetError::UnknownUnits { where_: where_(), text })
                }
            }
            continue;
        }
        let content = line.trim();
        if content.is_empty() {
            continue;
        }
        let owed = block.map_or(0, |b| b.2);
        if owed == 0 {
            let n: usize = content.parse().map_err(|_| PointSetError::Malformed {
                format: Format::Pts,
                reason: format!(
                    "line {line_no}: {:?} is not a point count (a PTS block starts with one)",
                    truncate(content)
                ),
            })?;
            block = Some((line_no, n, n));
            continue;
        }
        let fields: Vec<&str> = content.split_whitespace().collect();
        if fields.len() < 3 {
            return Err(PointSetError::TooFewColumns { line: line_no, found: fields.len(), need: 3 });
        }
        let mut xyz = [0.0; 3];
        for (k, c) in xyz.iter_mut().enumerate() {
            *c = field_value(&fields, k, line_no, true)?;
        }
        raw.points.push(Point3::new(xyz[0], xyz[1], xyz[2]));
        raw.lines.push(line_no);
        if let Some(b) = block.as_mut() {
            b.2 -= 1;
        }
    }
    if let Some((line, n, owed)) = block {
        if owed > 0 {
            return Err(PointSetError::Malformed {
                format: Format::Pts,
                reason: format!(
                    "the count on line {line} says {n} points, the file ends after {} (truncated?)",
                    n - owed
                ),
            });
        }
    }
    Ok(raw)
}
