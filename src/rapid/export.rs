//! The provenance header of an exported tool module: who wrote
//! it, when, from which measurement set, with which method, what changed by
//! how much and how certain, and the nominal it replaces.
//!
//! Pure: the caller supplies the time and the values; the text is ASCII
//! (controller files are Latin-1), so `+-`, `deg`, `sigma` instead of
//! symbols.

use super::number::format_sig;
use super::records::ToolData;

/// One degree of freedom's line in the header.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DofLine {
    /// `dx`, …, `rz`.
    pub name: &'static str,
    /// Change from nominal (mm or degrees).
    pub value: f64,
    /// 1σ (same unit), `None` when not observable.
    pub sd: Option<f64>,
}

/// What the header records.
#[derive(Debug, Clone, PartialEq)]
pub struct Provenance {
    /// Tool data name.
    pub tool_name: String,
    /// When, ISO 8601 UTC (`2026-12-12T16:40:00Z`).
    pub written_utc: String,
    /// toolcal version.
    pub toolcal_version: String,
    /// `sha256:…` of the measurement set.
    pub measurement_digest: String,
    /// Where the measurement set was.
    pub measurement_dir: String,
    /// Identification method and its settings in words.
    pub method: String,
    /// `(set, rms mm, points)` of each fit.
    pub fits: Vec<(String, f64, usize)>,
    /// The six DOF.
    pub dofs: [DofLine; 6],
    /// TCP position change, mm, and orientation change, degrees.
    pub change: (f64, f64),
    /// Whether within the validation bounds.
    pub within_bounds: bool,
    /// The nominal tooldata.
    pub nominal: ToolData,
}

/// The header lines (without `!`).
#[must_use]
pub fn header_lines(p: &Provenance) -> Vec<String> {
    let mut v = vec![
        format!("toolcal {}: calibrated tooldata {}", p.toolcal_version, p.tool_name),
        format!("written {} (UTC)", p.written_utc),
        format!("measurement set {} ({})", p.measurement_digest, p.measurement_dir),
        format!("method {}", p.method),
    ];
    for (set, rms, n) in &p.fits {
        v.push(format!("fit {set}: rms {} mm, {n} points", format_sig(*rms, 4)));
    }
    v.push("change from nominal in the nominal tool frame, 1 sigma;".into());
    v.push("  * calibrated, - kept nominal (not observable from the inputs):".into());
    for d in &p.dofs {
        let unit = if d.name.starts_with('d') { "mm " } else { "deg" };
        match d.sd {
            Some(sd) => v.push(format!("  * {} {:>+10.4} {unit} +- {:.4}", d.name, d.value, sd)),
            None => v.push(format!("  - {} {:>+10.4} {unit}", d.name, d.value)),
        }
    }
    v.push(format!(
        "TCP moved {} mm, orientation changed {} deg: {}",
        format_sig(p.change.0, 4),
        format_sig(p.change.1, 4),
        if p.within_bounds {
            "within the validation bounds"
        } else {
            "OUTSIDE the validation bounds (exported on override)"
        }
    ));
    v.push(format!("nominal {}", p.nominal));
    // RAPID PERS semantics: a persistent already declared in a loaded
    // module keeps its current value when another module declares it
    // again, so this file loaded beside the old one changes nothing.
    v.push(format!("LOAD: where {} is already PERS in a loaded module,", p.tool_name));
    v.push("  loading this one keeps the OLD value: update that module".to_string());
    v.push("  (toolcal export --in-place) or unload it first".to_string());
    v
}

/// ISO 8601 UTC text of a Unix time (seconds), proleptic Gregorian
/// (Hinnant's `civil_from_days`).
#[must_use]
pub fn utc_from_unix(secs: i64) -> String {
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = if m <= 2 { y + 1 } else { y };
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem % 3600 / 60, rem % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc() {
        assert_eq!(utc_from_unix(0), "1970-01-01T00:00:00Z");
        assert_eq!(utc_from_unix(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(utc_from_unix(1_796_912_000), "2026-12-10T14:13:20Z");
        assert_eq!(utc_from_unix(-1), "1969-12-31T23:59:59Z");
    }
}
