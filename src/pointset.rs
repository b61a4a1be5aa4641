//! Digitizer point-set parsing: CSV with an `x,y,z` header, or plain lines
//! of `x y z` (whitespace or comma separated) with `#` comments — the ASCII
//! output of the BIG 3D Creator FP7000 the thesis used (Appendix F).
//!
//! Pure: works on `&str`; the caller reads the file. Every refusal names the
//! line (1-based) and the offending text. Units are millimetres.

use crate::math::Point3;
use serde::Serialize;

/// A parsed point set.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PointSet {
    /// The points, mm.
    pub points: Vec<Point3>,
    /// The 1-based source line of each point.
    pub lines: Vec<usize>,
    /// Non-fatal remarks (ignored columns, …).
    pub warnings: Vec<String>,
}

/// Why a point set was refused.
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
    /// A line has fewer than three values.
    #[error("line {line}: expected 3 coordinates x y z, found {found}")]
    TooFewColumns {
        /// 1-based line.
        line: usize,
        /// Fields found.
        found: usize,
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
    /// No points at all.
    #[error("no points found (empty file or only comments)")]
    Empty,
}

fn truncate(s: &str) -> String {
    s.chars().take(40).collect()
}

fn split_fields(line: &str) -> Vec<&str> {
    if line.contains(',') || line.contains(';') {
        line.split([',', ';']).map(str::trim).collect()
    } else {
        line.split_whitespace().collect()
    }
}

/// Normalise a header name: lowercase, without unit decorations such as
/// `x_mm`, `X [mm]`, `x (mm)`.
fn column_name(field: &str) -> String {
    let f = field.trim().trim_matches('"').to_ascii_lowercase();
    let f = f.split(['[', '(', ' ']).next().unwrap_or("").to_string();
    f.strip_suffix("_mm").map(str::to_string).unwrap_or(f)
}

/// Parse a point set.
///
/// # Errors
/// See [`PointSetError`]; the first offending line is reported.
pub fn parse_points(text: &str) -> Result<PointSet, PointSetError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut points = Vec::new();
    let mut lines = Vec::new();
    let mut warnings = Vec::new();
    // Column indices of x, y, z; plain files use the first three.
    let mut columns: Option<[usize; 3]> = None;
    let mut extra_warned = false;
    for (i, raw) in text.lines().enumerate() {
        let line_no = i + 1;
        let content = raw.split('#').next().unwrap_or("").trim();
        if content.is_empty() {
            continue;
        }
        let fields = split_fields(content);
        let looks_like_header = points.is_empty()
            && columns.is_none()
            && fields.iter().any(|f| f.chars().any(|c| c.is_ascii_alphabetic()) && f.parse::<f64>().is_err());
        if looks_like_header {
            let names: Vec<String> = fields.iter().map(|f| column_name(f)).collect();
            let find = |want: &'static str| {
                names.iter().position(|n| n == want).ok_or_else(|| PointSetError::MissingColumn {
                    line: line_no,
                    header: truncate(content),
                    missing: want,
                })
            };
            let idx = [find("x")?, find("y")?, find("z")?];
            let ignored: Vec<&str> =
                fields.iter().enumerate().filter(|(k, _)| !idx.contains(k)).map(|(_, f)| *f).collect();
            if !ignored.is_empty() {
                warnings.push(format!("line {line_no}: ignoring column(s) {}", ignored.join(", ")));
            }
            columns = Some(idx);
            continue;
        }
        let idx = columns.unwrap_or([0, 1, 2]);
        let need = idx.iter().copied().max().unwrap_or(2) + 1;
        if fields.len() < need {
            return Err(PointSetError::TooFewColumns { line: line_no, found: fields.len() });
        }
        if columns.is_none() && fields.len() > 3 && !extra_warned {
            warnings.push(format!(
                "line {line_no}: {} columns; using the first three as x y z and ignoring the rest",
                fields.len()
            ));
            extra_warned = true;
        }
        let mut xyz = [0.0; 3];
        for (k, &col) in idx.iter().enumerate() {
            let f = fields[col];
            let v: f64 = f.parse().map_err(|_| PointSetError::NotANumber {
                line: line_no,
                column: col + 1,
                value: truncate(f),
            })?;
            if !v.is_finite() {
                return Err(PointSetError::NonFinite { line: line_no, column: col + 1, value: truncate(f) });
            }
            xyz[k] = v;
        }
        points.push(Point3::new(xyz[0], xyz[1], xyz[2]));
        lines.push(line_no);
    }
    if points.is_empty() {
        return Err(PointSetError::Empty);
    }
    Ok(PointSet { points, lines, warnings })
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
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn csv_with_header_and_extra_columns() {
        let s = "id,X [mm],y_mm,z,quality\n1,1.5,2,3,9\n2,4,5,6e1,9\n";
        let p = parse_points(s).unwrap();
        assert_eq!(p.points, vec![Point3::new(1.5, 2.0, 3.0), Point3::new(4.0, 5.0, 60.0)]);
        assert_eq!(p.lines, vec![2, 3]);
        assert_eq!(p.warnings.len(), 1);
    }

    #[test]
    fn plain_with_comments_crlf_bom() {
        let s = "\u{feff}# FP7000 export\r\n1 2 3 # first\r\n\r\n  -4.5\t5 6\r\n";
        let p = parse_points(s).unwrap();
        assert_eq!(p.points.len(), 2);
        assert_eq!(p.lines, vec![2, 4]);
    }

    #[test]
    fn errors_name_the_line() {
        assert_eq!(
            parse_points("1 2 3\n1 two 3\n"),
            Err(PointSetError::NotANumber { line: 2, column: 2, value: "two".into() })
        );
        assert!(matches!(parse_points("1 2 3\n1 NaN 3\n"), Err(PointSetError::NonFinite { line: 2, .. })));
        assert!(matches!(parse_points("1 2 3\n1 inf 3\n"), Err(PointSetError::NonFinite { line: 2, .. })));
        assert_eq!(parse_points("1 2\n"), Err(PointSetError::TooFewColumns { line: 1, found: 2 }));
        assert_eq!(parse_points("# nothing\n\n"), Err(PointSetError::Empty));
        assert!(matches!(
            parse_points("a,b,c\n1,2,3\n"),
            Err(PointSetError::MissingColumn { missing: "x", .. })
        ));
        // A header in the middle of the data is just a bad line.
        assert!(matches!(parse_points("1 2 3\nx y z\n"), Err(PointSetError::NotANumber { line: 2, .. })));
    }

    #[test]
    fn round_trip() {
        let pts = vec![Point3::new(1.25, -2.5, 1800.123456), Point3::new(0.0, 0.0, 0.0)];
        assert_eq!(parse_points(&to_csv(&pts)).unwrap().points, pts);
    }

    proptest! {
        /// Hostile input never panics.
        #[test]
        fn never_panics(s in "\\PC{0,400}") {
            let _ = parse_points(&s);
        }

        #[test]
        fn never_panics_numeric_like(s in "[0-9eE+\\-., \t\n#xyzXYZ;]{0,300}") {
            let _ = parse_points(&s);
        }
    }
}
