//! `toolcal points FILE`: what a point file gives, before a session — and
//! the `--format/--units/--select` options `fit` shares.

use super::{Failure, InputContext, Outcome};
use anyhow::anyhow;
use clap::Args;
use serde_json::json;
use std::path::{Path, PathBuf};
use toolcal::pointset::{duplicate_count, read_points, Format, PointSet, ReadOptions, Units};

/// How to read a point file (every option detected or defaulted when absent).
#[derive(Debug, Args, Clone, Default)]
pub(crate) struct PointFileArgs {
    /// Format: csv, text, named, pts, ply or e57 (default: from the
    /// extension and the content).
    #[arg(long)]
    format: Option<String>,
    /// Units of the file: mm, m or in (default: what the file states, else mm).
    #[arg(long)]
    units: Option<String>,
    /// Keep only the named points whose name matches this glob (`*`, `?`).
    #[arg(long, value_name = "GLOB")]
    select: Option<String>,
}

impl PointFileArgs {
    fn options(&self) -> Result<ReadOptions, Failure> {
        let format =
            self.format.as_deref().map(Format::parse).transpose().map_err(|e| Failure::Usage(e.into()))?;
        let units = match self.units.as_deref() {
            None => None,
            Some(u) => Some(
                Units::parse(u)
                    .ok_or_else(|| Failure::Usage(anyhow!("--units {u:?}: expected mm, m or in")))?,
            ),
        };
        Ok(ReadOptions { format, units, select: self.select.clone(), columns: None })
    }
}

/// Read a point file; a refusal names the file (exit 4).
pub(crate) fn read_point_file(path: &Path, args: &PointFileArgs) -> Result<PointSet, Failure> {
    let options = args.options()?;
    // A FIFO would hang the read and a device never end it.
    let meta = std::fs::metadata(path).input(|| format!("reading {}", path.display()))?;
    if !meta.is_file() {
        return Err(Failure::Input(anyhow!("reading {}: not a regular file", path.display())));
    }
    let cap = toolcal::service::files::MAX_SET_FILE_BYTES;
    if meta.len() > cap {
        return Err(Failure::Input(anyhow!(
            "reading {}: {} bytes; a point file is at most {cap}",
            path.display(),
            meta.len()
        )));
    }
    let bytes = std::fs::read(path).input(|| format!("reading {}", path.display()))?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    read_points(&name, &bytes, &options).input(|| format!("reading points from {}", path.display()))
}

#[derive(Debug, Args)]
pub(crate) struct PointsArgs {
    /// The point file.
    file: PathBuf,
    #[command(flatten)]
    read: PointFileArgs,
    /// Print one JSON object instead of the summary.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: &PointsArgs) -> Result<Outcome, Failure> {
    let set = read_point_file(&args.file, &args.read)?;
    let path = args.file.display().to_string();
    let n = set.points.len();
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in &set.points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let sigma_range = set
        .sigma_mm
        .as_ref()
        .map(|s| [s.iter().copied().fold(f64::INFINITY, f64::min), s.iter().copied().fold(0.0, f64::max)]);
    let duplicates = duplicate_count(&set.points);
    if args.json {
        let v = json!({
            "file": path,
            "format": set.format,
            "points": n,
            "units": set.units,
            "units_stated": set.units_stated,
            "names": set.names,
            "sigma": set.sigma_mm.is_some(),
            "sigma_mm_range": sigma_range,
            "bounding_box_mm": {"min": lo, "max": hi},
            "duplicates": duplicates,
            "warnings": set.warnings,
        });
        println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
        return Ok(Outcome::Success);
    }
    println!("{path}: {} points, format {}", n, set.format);
    println!(
        "  units: {} ({}); coordinates shown in mm",
        set.units,
        if set.units_stated { "stated by the file" } else { "not stated: given or the mm default" }
    );
    match &set.names {
        Some(names) => {
            const SHOWN: usize = 8;
            let more = names.len().saturating_sub(SHOWN);
            let shown: Vec<&str> = names.iter().take(SHOWN).map(String::as_str).collect();
            let tail = if more > 0 { format!(" and {more} more") } else { String::new() };
            println!("  names: {}{tail}", shown.join(", "));
        }
        None => println!("  names: none"),
    }
    match sigma_range {
        Some([a, b]) => println!("  σ per point: {a:.4}–{b:.4} mm (the fits weigh each point by 1/σ)"),
        None => println!("  σ per point: none (sigma_mm of measurement.toml applies)"),
    }
    println!(
        "  bounding box: x {:.3}…{:.3}, y {:.3}…{:.3}, z {:.3}…{:.3} mm",
        lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]
    );
    println!("  duplicates: {duplicates}");
    for w in &set.warnings {
        println!("  warning: {w}");
    }
    Ok(Outcome::Success)
}
