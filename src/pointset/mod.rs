//! Digitizer and metrology point exports: bytes in, points in millimetres
//! out, with each point's σ and name where the file carries them.
//!
//! The formats (`docs/CALIBRATION.md`, "Point files"):
//! * [`Format::Csv`] — delimited text with `,`, `;` or tab between values,
//!   with or without a header (`x,y,z`, `X [mm]`, `sigma`, `sx sy sz`, `name`);
//! * [`Format::Text`] — whitespace-separated `.txt`, `.asc`, `.xyz`: the
//!   ASCII output of the BIG 3D Creator FP7000 the thesis used (Appendix F);
//! * [`Format::Named`] — a point name, then `x y z`, optionally `σ` or
//!   `sx sy sz`; `//` or `#` comments: Spatial Analyzer and PowerInspect
//!   point exports (`landscape.md` §14.1);
//! * [`Format::Pts`] — Leica's count line, then `x y z [intensity r g b]`;
//! * [`Format::Ply`] — ASCII or binary, through `ply-rs-bw`;
//! * [`Format::E57`] — every scan, Cartesian or spherical, each scan's pose
//!   applied, through `e57`.
//!
//! Decimal commas (`106,366161`) are read where the delimiter leaves no
//! doubt (`;`, tab or whitespace between values); with `,` between values
//! a row that could be either is refused, never read as extra columns.
//!
//! Pure: works on bytes; the caller reads the file. Every refusal names the
//! line (1-based) or record and the offending text.

mod binary;
mod table;

use crate::math::Point3;
use serde::{Deserialize, Serialize};

/// A point-file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// Delimited text (`,`, `;`, tab), header optional.
    Csv,
    /// Whitespace-separated text, header optional.
    Text,
    /// A name, then x y z [σ | sx sy sz].
    Named,
    /// A count line, then x y z [intensity r g b].
    Pts,
    /// Stanford PLY, ASCII or binary.
    Ply,
    /// ASTM E57.
    E57,
}

impl Format {
    /// Every format, in the order `toolcal points` lists them.
    pub const ALL: [Format; 6] =
        [Format::Csv, Format::Text, Format::Named, Format::Pts, Format::Ply, Format::E57];

    /// The name in `measurement.toml` and on the command line.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Format::Csv => "csv",
            Format::Text => "text",
            Format::Named => "named",
            Format::Pts => "pts",
            Format::Ply => "ply",
            Format::E57 => "e57",
        }
    }

    /// Parse a name.
    ///
    /// # Errors
    /// Not one of [`Format::ALL`]'s names.
    pub fn parse(s: &str) -> Result<Self, PointSetError> {
        Self::ALL.into_iter().find(|f| f.name().eq_ignore_ascii_case(s.trim())).ok_or_else(|| {
            PointSetError::Usage(format!("format {s:?}: expected csv, text, named, pts, ply or e57"))
        })
    }

    fn binary(self) -> bool {
        matches!(self, Format::Ply | Format::E57)
    }
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A length unit of a point file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Units {
    /// Millimetres (toolcal's own unit).
    Mm,
    /// Metres (E57 always; Leica PTS usually).
    M,
    /// Inches.
    In,
}

impl Units {
    /// Millimetres per unit.
    #[must_use]
    pub fn to_mm(self) -> f64 {
        match self {
            Units::Mm => 1.0,
            Units::M => 1000.0,
            Units::In => 25.4,
        }
    }

    /// The name in `measurement.toml`.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Units::Mm => "mm",
            Units::M => "m",
            Units::In => "in",
        }
    }

    /// Parse `mm`, `m`, `in` and the spellings exports use (`millimeters`,
    /// `Meter`, `inch`, …).
    #[must_use]
    pub fn parse(s: &str) -> Option<Self> {
        // Only brackets and spaces are stripped: `µm` must not become `m`.
        let t = s.trim().trim_matches(|c: char| c.is_whitespace() || "[]()".contains(c)).to_lowercase();
        match t.as_str() {
            "mm" | "millimeter" | "millimeters" | "millimetre" | "millimetres" => Some(Units::Mm),
            "m" | "meter" | "meters" | "metre" | "metres" => Some(Units::M),
            "in" | "inch" | "inches" => Some(Units::In),
            _ => None,
        }
    }
}

impl std::fmt::Display for Units {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// 1-based column numbers of headerless text (`columns = { x = 1, … }`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColumnMap {
    /// Column of x.
    pub x: usize,
    /// Column of y.
    pub y: usize,
    /// Column of z.
    pub z: usize,
    /// Column of each point's σ, mm (in the file's units).
    pub sigma: Option<usize>,
    /// Column of the point's name.
    pub name: Option<usize>,
}

/// How to read a file; every field is optional.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReadOptions {
    /// The format; detected from the extension and the content when `None`.
    pub format: Option<Format>,
    /// The units; the file's own statement, else millimetres, when `None`.
    pub units: Option<Units>,
    /// Keep only the named points whose name matches this glob (`*`, `?`).
    pub select: Option<String>,
    /// Column numbers of headerless text.
    pub columns: Option<ColumnMap>,
}

/// A parsed point file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PointSet {
    /// The points, mm.
    pub points: Vec<Point3>,
    /// Each point's σ per coordinate, mm, when the file carries one (a σ
    /// column or property; `sx sy sz` give their RMS).
    pub sigma_mm: Option<Vec<f64>>,
    /// Each point's name, when the file carries names.
    pub names: Option<Vec<String>>,
    /// The 1-based source line of each point (text), or its 1-based record
    /// number (PLY vertex, E57 point across all scans).
    pub lines: Vec<usize>,
    /// The format read.
    pub format: Format,
    /// The units the coordinates were given in (now converted to mm).
    pub units: Units,
    /// Whether the file stated its units (a header, a comment, E57).
    pub units_stated: bool,
    /// Non-fatal remarks (ignored columns, skipped invalid points, …).
    pub warnings: Vec<String>,
}

/// Why a point file was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PointSetError {
    /// A value is not a number.
    #[error("line {line}: {value:?} is not a number (column {column})")]
    NotANumber {
        /// 1-based line.
        line: usize,
        /// 1-based column (field).
        column: usize,
        /// The text (truncated to 40 characters).
        value: String,
    },
    /// A value is NaN or infinite.
    #[error("line {line}: {value:?} is not a finite number (column {column})")]
    NonFinite {
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// The text.
        value: String,
    },
    /// A line has fewer values than the layout needs.
    #[error("line {line}: expected {need} values, found {found}")]
    TooFewColumns {
        /// 1-based line.
        line: usize,
        /// Fields found.
        found: usize,
        /// Fields the layout needs (the largest column used).
        need: usize,
    },
    /// A header without x, y and z columns.
    #[error("line {line}: header {header:?} has no column named {missing}")]
    MissingColumn {
        /// 1-based line.
        line: usize,
        /// The header (truncated).
        header: String,
        /// `x`, `y` or `z`.
        missing: &'static str,
    },
    /// Decimal commas that cannot be told from the delimiter.
    #[error(
        "line {line}: {text:?} has {fields} comma-separated values where {expected} are expected and none has a \
         decimal point: decimal commas (as in 106,366) cannot be told from the delimiter; export with ';' between \
         values, or give the columns (columns = {{ x = 1, y = 2, z = 3 }})"
    )]
    AmbiguousDecimalComma {
        /// 1-based line.
        line: usize,
        /// The line (truncated).
        text: String,
        /// Values found.
        fields: usize,
        /// Values the layout expects.
        expected: usize,
    },
    /// A unit statement toolcal does not read (`cm`, `µm`, `ft`).
    #[error("{where_}: units {text:?} are not ones toolcal reads (mm, m or in); convert the file, or state one of those")]
    UnknownUnits {
        /// Where the file says it.
        where_: String,
        /// What it says.
        text: String,
    },
    /// Two statements of the file's units that disagree.
    #[error(
        "the file states its units twice, differently: {first} ({first_where}) and {second} ({second_where})"
    )]
    UnitsDisagree {
        /// The first statement.
        first: Units,
        /// Where.
        first_where: String,
        /// The second.
        second: Units,
        /// Where.
        second_where: String,
    },
    /// A σ that is not a positive number.
    #[error("line {line}: σ {value} is not a positive number of mm")]
    BadSigma {
        /// 1-based line or record.
        line: usize,
        /// The value read.
        value: f64,
    },
    /// The file states units other than the ones asked for.
    #[error("the file states its units as {stated} ({where_}), but units = {given} was asked for")]
    UnitsContradict {
        /// What the file says.
        stated: Units,
        /// Where it says it.
        where_: String,
        /// What the caller said.
        given: Units,
    },
    /// `select` matched no point.
    #[error("select {glob:?} matches none of the {count} point names (first: {first})")]
    SelectMatchedNothing {
        /// The glob.
        glob: String,
        /// Names in the file.
        count: usize,
        /// The first few names.
        first: String,
    },
    /// `select` on a file without names.
    #[error("select {glob:?} needs point names, and this {format} file has none")]
    NoNames {
        /// The glob.
        glob: String,
        /// The format read.
        format: Format,
    },
    /// A binary or structured format the reader refused (truncated,
    /// damaged, missing x y z).
    #[error("{format}: {reason}")]
    Malformed {
        /// The format.
        format: Format,
        /// What the reader said, with the element or page.
        reason: String,
    },
    /// A text format given bytes that are not UTF-8.
    #[error("not UTF-8 text (byte {byte}); a {format} file is text")]
    NotText {
        /// Offset of the first bad byte.
        byte: usize,
        /// The format.
        format: Format,
    },
    /// A wrong option (an unknown format name, a column 0).
    #[error("{0}")]
    Usage(String),
    /// No points at all.
    #[error("no points found (empty file or only comments)")]
    Empty,
}

/// A unit's text that toolcal does not read (`µm`); the caller names where
/// it stood ([`PointSetError::UnknownUnits`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct UnknownUnit(pub(crate) String);

/// A comment that states the file's units: `units: mm`, `Unit = m`,
/// `UNITS in` — the whole comment, the word `unit(s)` first and one unit
/// after it. `None` for any other comment (a word "unit" in free text is
/// not a statement); `Some(Err(_))` for a statement of a unit toolcal
/// does not read.
pub(crate) fn units_statement(comment: &str) -> Option<Result<Units, UnknownUnit>> {
    let t = comment.trim();
    let lower = t.to_lowercase();
    let rest = lower.strip_prefix("units").or_else(|| lower.strip_prefix("unit"))?;
    let rest = rest.trim_start();
    let rest = rest.strip_prefix([':', '=']).unwrap_or(rest).trim();
    if rest.is_empty() || rest.split_whitespace().count() != 1 {
        return None;
    }
    Some(Units::parse(rest).ok_or_else(|| UnknownUnit(rest.to_string())))
}

/// Record a units statement; a second one that disagrees is refused.
pub(crate) fn state_units(
    units: &mut Option<(Units, String)>,
    u: Units,
    where_: String,
) -> Result<(), PointSetError> {
    match units {
        Some((first, first_where)) if *first != u => Err(PointSetError::UnitsDisagree {
            first: *first,
            first_where: first_where.clone(),
            second: u,
            second_where: where_,
        }),
        Some(_) => Ok(()),
        None => {
            *units = Some((u, where_));
            Ok(())
        }
    }
}

pub(crate) fn truncate(s: &str) -> String {
    s.chars().take(40).collect()
}

/// The format of `name` with content `bytes`: the content's signature
/// (PLY, E57) first, then the extension, then the text's shape (a count
/// line: PTS; a name before the numbers: named; a delimiter: CSV).
#[must_use]
pub fn detect(name: &str, bytes: &[u8]) -> Format {
    if bytes.starts_with(b"ply\n") || bytes.starts_with(b"ply\r\n") {
        return Format::Ply;
    }
    if bytes.starts_with(b"ASTM-E57") {
        return Format::E57;
    }
    let ext = name.rsplit_once('.').map(|(_, e)| e.to_ascii_lowercase()).unwrap_or_default();
    let by_ext = match ext.as_str() {
        "ply" => Some(Format::Ply),
        "e57" => Some(Format::E57),
        "pts" => Some(Format::Pts),
        _ => None,
    };
    if let Some(f) = by_ext {
        return f;
    }
    let text = String::from_utf8_lossy(&bytes[..bytes.len().min(64 * 1024)]);
    match table::shape(&text) {
        Some(f) => f,
        None if ext == "csv" => Format::Csv,
        None => Format::Text,
    }
}

/// Read a point file: detect or take its format, parse it, convert to mm,
/// keep the selected names.
///
/// # Errors
/// See [`PointSetError`]; the first offending line or record is reported.
pub fn read_points(name: &str, bytes: &[u8], options: &ReadOptions) -> Result<PointSet, PointSetError> {
    let format = options.format.unwrap_or_else(|| detect(name, bytes));
    let raw = if format.binary() {
        match format {
            Format::Ply => binary::ply(bytes)?,
            _ => binary::e57(bytes)?,
        }
    } else {
        let text = std::str::from_utf8(bytes)
            .map_err(|e| PointSetError::NotText { byte: e.valid_up_to(), format })?;
        table::parse(text, format, options.columns)?
    };
    finish(raw, format, options)
}

/// Parse text as CSV or whitespace-separated text, millimetres (the
/// layout of `toolcal fit` and the thesis' FP7000 exports).
///
/// # Errors
/// See [`PointSetError`].
pub fn parse_points(text: &str) -> Result<PointSet, PointSetError> {
    read_points("points.csv", text.as_bytes(), &ReadOptions::default())
}

/// What a reader found before units and selection.
#[derive(Debug, Default)]
pub(crate) struct Raw {
    pub(crate) points: Vec<Point3>,
    pub(crate) sigma: Option<Vec<f64>>,
    pub(crate) names: Option<Vec<String>>,
    pub(crate) lines: Vec<usize>,
    /// Units the file states, and where.
    pub(crate) units: Option<(Units, String)>,
    pub(crate) warnings: Vec<String>,
}

fn finish(raw: Raw, format: Format, options: &ReadOptions) -> Result<PointSet, PointSetError> {
    let Raw { mut points, mut sigma, mut names, mut lines, units: stated, warnings } = raw;
    let units = match (stated.as_ref(), options.units) {
        (Some((s, where_)), Some(given)) if *s != given => {
            return Err(PointSetError::UnitsContradict { stated: *s, where_: where_.clone(), given })
        }
        (Some((s, _)), _) => *s,
        (None, Some(given)) => given,
        (None, None) => Units::Mm,
    };
    if let Some(glob) = &options.select {
        let Some(all) = names.as_ref() else {
            return Err(PointSetError::NoNames { glob: glob.clone(), format });
        };
        let keep: Vec<bool> = all.iter().map(|n| glob_match(glob, n)).collect();
        if !keep.iter().any(|k| *k) {
            let first: Vec<&str> = all.iter().take(5).map(String::as_str).collect();
            return Err(PointSetError::SelectMatchedNothing {
                glob: glob.clone(),
                count: all.len(),
                first: if first.is_empty() { "none".into() } else { first.join(", ") },
            });
        }
        fn pick<T>(v: &mut Vec<T>, keep: &[bool]) {
            let mut k = keep.iter();
            v.retain(|_| *k.next().unwrap_or(&false));
        }
        pick(&mut points, &keep);
        pick(&mut lines, &keep);
        if let Some(s) = sigma.as_mut() {
            pick(s, &keep);
        }
        if let Some(n) = names.as_mut() {
            pick(n, &keep);
        }
    }
    if points.is_empty() {
        return Err(PointSetError::Empty);
    }
    let k = units.to_mm();
    if k != 1.0 {
        for p in &mut points {
            p.coords *= k;
        }
        if let Some(s) = sigma.as_mut() {
            s.iter_mut().for_each(|x| *x *= k);
        }
    }
    Ok(PointSet {
        points,
        sigma_mm: sigma,
        names,
        lines,
        format,
        units,
        units_stated: stated.is_some(),
        warnings,
    })
}

/// `*` any run of characters, `?` one character; everything else literal.
#[must_use]
pub fn glob_match(glob: &str, name: &str) -> bool {
    let (g, n): (Vec<char>, Vec<char>) = (glob.chars().collect(), name.chars().collect());
    // Iterative wildcard matching with one backtrack point (linear in
    // practice, no recursion on hostile globs).
    let (mut gi, mut ni, mut star, mut mark) = (0, 0, None, 0);
    while ni < n.len() {
        if gi < g.len() && (g[gi] == '?' || g[gi] == n[ni]) {
            gi += 1;
            ni += 1;
        } else if gi < g.len() && g[gi] == '*' {
            star = Some(gi);
            mark = ni;
            gi += 1;
        } else if let Some(s) = star {
            gi = s + 1;
            mark += 1;
            ni = mark;
        } else {
            return false;
        }
    }
    g[gi..].iter().all(|c| *c == '*')
}

/// Exact repeats (within 1 nm) among `points`: how many points repeat an
/// earlier one.
#[must_use]
pub fn duplicate_count(points: &[Point3]) -> usize {
    let mut idx: Vec<usize> = (0..points.len()).collect();
    idx.sort_by(|&a, &b| {
        let (p, q) = (points[a], points[b]);
        p.x.total_cmp(&q.x).then(p.y.total_cmp(&q.y)).then(p.z.total_cmp(&q.z))
    });
    idx.windows(2).filter(|w| (points[w[0]] - points[w[1]]).norm() <= 1e-6).count()
}

/// Format points as the CSV this module reads (`x,y,z` header, mm, 6
/// decimals — 1 nm, far below any digitizer's resolution).
#[must_use]
pub fn to_csv(points: &[Point3]) -> String {
    let mut s = String::from("x,y,z\n");
    for p in points {
        s.push_str(&format!("{:.6},{:.6},{:.6}\n", p.x, p.y, p.z));
    }
    s
}

#[cfg(test)]
mod tests;
