//! `toolcal export` and `toolcal rapid check`.

use super::{read_text, Failure, InputContext, Outcome};
use anyhow::{anyhow, Context as _};
use clap::{Args, Subcommand};
use serde_json::{json, Value};
use std::io::{Read as _, Write as _};
use std::path::{Path, PathBuf};
use toolcal::rapid::export::{header_lines, utc_from_unix, DofLine, Provenance};
use toolcal::rapid::module::{check_tools, parse_module, replace_tooldata, write_tool_module, ToolModule};
use toolcal::rapid::{Record, ToolData};

#[derive(Debug, Args)]
pub(crate) struct ExportArgs {
    /// `toolcal calibrate --json` output (`-` reads standard input).
    result: PathBuf,
    /// Name of the tooldata to write.
    #[arg(long)]
    tool: String,
    /// Module name (default: TC_<tool>).
    #[arg(long)]
    module_name: Option<String>,
    /// Output file (default: <module name>.mod; with --in-place, the existing file).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Replace the value of --tool inside this existing module, leaving every
    /// other byte unchanged (a backup FILE.bak is written first).
    #[arg(long)]
    in_place: Option<PathBuf>,
    /// Declare TASK PERS instead of PERS.
    #[arg(long)]
    task_pers: bool,
    /// Overwrite an existing output (or backup) file.
    #[arg(long)]
    force: bool,
    /// Export even though the calibration is outside the validation bounds.
    #[arg(long)]
    allow_out_of_bounds: bool,
    /// Timestamp for the header (ISO 8601 UTC); default: now. For reproducible output.
    #[arg(long)]
    timestamp: Option<String>,
    #[command(flatten)]
    audit: super::session::AuditArgs,
}

fn field<'a>(v: &'a Value, path: &str, src: &str) -> Result<&'a Value, Failure> {
    let mut cur = v;
    for k in path.split('.') {
        cur = cur.get(k).ok_or_else(|| {
            Failure::Input(anyhow!("{src}: no field {path:?}; is this `toolcal calibrate --json` output?"))
        })?;
    }
    Ok(cur)
}

fn num(v: &Value, path: &str, src: &str) -> Result<f64, Failure> {
    field(v, path, src)?.as_f64().ok_or_else(|| Failure::Input(anyhow!("{src}: {path} is not a number")))
}

fn provenance(v: &Value, src: &str, tool: &str, when: String) -> Result<(ToolData, Provenance), Failure> {
    let text = field(v, "tooldata", src)?
        .as_str()
        .ok_or_else(|| Failure::Input(anyhow!("{src}: tooldata is not a string")))?;
    let tool_data = ToolData::parse(text).input(|| format!("{src}: tooldata"))?;
    let nominal_text = field(v, "nominal_tooldata", src)?.as_str().unwrap_or_default();
    let nominal = ToolData::parse(nominal_text).input(|| format!("{src}: nominal_tooldata"))?;
    let names = ["dx", "dy", "dz", "rx", "ry", "rz"];
    let keys = ["dx_mm", "dy_mm", "dz_mm", "rx_deg", "ry_deg", "rz_deg"];
    let mut dofs = [DofLine { name: "dx", value: 0.0, sd: None }; 6];
    for k in 0..6 {
        let value = num(v, &format!("tool_error.{}", keys[k]), src)?;
        let observable = field(v, &format!("observable.{}", names[k]), src)?.as_bool().unwrap_or(false);
        let sd = field(v, &format!("stddev.{}", keys[k]), src)?.as_f64();
        dofs[k] = DofLine { name: names[k], value, sd: if observable { sd } else { None } };
    }
    let mut fits = Vec::new();
    for set in ["flange_circle", "barrel_cylinder"] {
        let rms = num(v, &format!("fits.{set}.rms_mm"), src)?;
        let n = num(v, &format!("fits.{set}.n_points"), src)? as usize;
        fits.push((set.to_string(), rms, n));
    }
    let method = field(v, "method", src)?.as_str().unwrap_or("?").to_string();
    let report = v.get("method_report").cloned().unwrap_or(Value::Null);
    let method = match method.as_str() {
        "ga" => format!(
            "ga (seed {}, population {}, {} generations, weights {})",
            report["seed"], report["population"], report["generations"], report["weights"]
        ),
        other => other.to_string(),
    };
    let p = Provenance {
        tool_name: tool.to_string(),
        written_utc: when,
        toolcal_version: env!("CARGO_PKG_VERSION").to_string(),
        measurement_digest: field(v, "measurement_digest", src)?.as_str().unwrap_or("?").to_string(),
        measurement_dir: field(v, "measurement_dir", src)?.as_str().unwrap_or("?").to_string(),
        method,
        fits,
        dofs,
        change: (num(v, "change.position_mm", src)?, num(v, "change.angle_deg", src)?),
        within_bounds: field(v, "within_bounds", src)?.as_bool().unwrap_or(false),
        nominal,
    };
    Ok((tool_data, p))
}

/// Write `content` to `path` atomically: a temporary file in the same
/// directory, flushed to disk, then renamed over the target.
pub(crate) fn write_atomic(path: &Path, content: &[u8], force: bool) -> Result<(), Failure> {
    if path.exists() && !force {
        return Err(Failure::Input(anyhow!("{} exists; pass --force to overwrite it", path.display())));
    }
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name =
        path.file_name().ok_or_else(|| Failure::Usage(anyhow!("{} is not a file name", path.display())))?;
    let tmp = dir.join(format!(".{}.toolcal-{}.tmp", name.to_string_lossy(), std::process::id()));
    let result = (|| -> anyhow::Result<()> {
        let mut f = std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(content).with_context(|| format!("writing {}", tmp.display()))?;
        f.sync_all().with_context(|| format!("flushing {}", tmp.display()))?;
        std::fs::rename(&tmp, path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(Failure::Other)
}

pub(crate) fn run_export(args: &ExportArgs) -> Result<Outcome, Failure> {
    let audit = |r: Result<(), toolcal::audit::AuditError>| r.map_err(|e| Failure::Other(anyhow!(e)));
    let mut rec = toolcal::audit::Recorder::create(
        &args.audit.dir(),
        &format!("export_{}", args.tool),
        args.audit.durability(),
    )
    .map_err(|e| Failure::Other(anyhow!(e)))?;
    audit(super::session::start(&mut rec, "export"))?;
    let outcome = export_recorded(args, &mut rec);
    if let Err(Failure::Input(e) | Failure::Usage(e) | Failure::Other(e)) = &outcome {
        audit(rec.log(toolcal::audit::schema::LogLevel::Error, &format!("{e:#}")))?;
        audit(rec.step("refused", &format!("{e:#}")))?;
    }
    let path = rec.finish().map_err(|e| Failure::Other(anyhow!(e)))?;
    eprintln!("audit log: {}", path.display());
    outcome
}

fn export_recorded(args: &ExportArgs, rec: &mut toolcal::audit::Recorder) -> Result<Outcome, Failure> {
    let audit = |r: Result<(), toolcal::audit::AuditError>| r.map_err(|e| Failure::Other(anyhow!(e)));
    let src = args.result.display().to_string();
    let text = if src == "-" {
        let mut s = String::new();
        std::io::stdin().read_to_string(&mut s).input(|| "reading standard input")?;
        s
    } else {
        read_text(&args.result)?
    };
    audit(rec.attach("result.json", "application/json", text.as_bytes()))?;
    let v: Value = serde_json::from_str(&text).input(|| format!("reading {src}"))?;
    let when = match &args.timestamp {
        Some(t) => t.clone(),
        None => {
            let secs = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs() as i64)
                .unwrap_or(0);
            utc_from_unix(secs)
        }
    };
    let (tool, prov) = provenance(&v, &src, &args.tool, when)?;
    if !prov.within_bounds && !args.allow_out_of_bounds {
        return Err(Failure::Input(anyhow!(
            "{src}: the calibration is outside the validation bounds (TCP {:.3} mm, {:.3}°); pass --allow-out-of-bounds to export it anyway",
            prov.change.0,
            prov.change.1
        )));
    }
    if let Some(existing) = &args.in_place {
        let old = read_text(existing)?;
        let new = replace_tooldata(&old, &args.tool, &tool)
            .input(|| format!("updating {} in {}", args.tool, existing.display()))?;
        let out = args.out.clone().unwrap_or_else(|| existing.clone());
        let backup = PathBuf::from(format!("{}.bak", existing.display()));
        write_atomic(&backup, old.as_bytes(), args.force)?;
        // Overwriting the module itself is what --in-place asks for.
        write_atomic(&out, new.as_bytes(), args.force || out == *existing)?;
        record_export(rec, &out, &new, &args.tool, &tool)?;
        eprintln!("updated {} in {} (backup {})", args.tool, out.display(), backup.display());
        println!("{}", out.display());
        return Ok(Outcome::Success);
    }
    let module_name = args.module_name.clone().unwrap_or_else(|| {
        let mut n = format!("TC_{}", args.tool);
        n.truncate(32);
        n
    });
    let header = header_lines(&prov);
    let text = write_tool_module(&ToolModule {
        module_name: &module_name,
        tool_name: &args.tool,
        task_pers: args.task_pers,
        tool: &tool,
        header: &header,
    })
    .map_err(|e| Failure::Input(anyhow!(e)))?;
    // Never write what our own parser would not accept.
    let check = parse_module(&text)
        .map_err(|e| Failure::Other(anyhow!("internal: generated module does not parse: {e}")))?;
    if let Some(p) = check_tools(&check).into_iter().find(|p| p.severity == "error") {
        return Err(Failure::Other(anyhow!("internal: generated module fails its check: {}", p.message)));
    }
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from(format!("{module_name}.mod")));
    write_atomic(&out, text.as_bytes(), args.force)?;
    eprintln!(
        "wrote {} ({} tooldata {})",
        out.display(),
        if args.task_pers { "TASK PERS" } else { "PERS" },
        args.tool
    );
    println!("{}", out.display());
    Ok(Outcome::Success)
}

fn record_export(
    rec: &mut toolcal::audit::Recorder,
    out: &Path,
    module: &str,
    name: &str,
    tool: &ToolData,
) -> Result<(), Failure> {
    let e = |r: Result<(), toolcal::audit::AuditError>| r.map_err(|e| Failure::Other(anyhow!(e)));
    let file =
        out.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_else(|| "module.mod".into());
    e(rec.attach(&file, "text/x-rapid", module.as_bytes()))?;
    e(rec.publish(
        toolcal::audit::schema::TOOLDATA,
        &json!({"stage": "exported", "name": name, "value": tool.to_string(), "source": out.display().to_string()}),
    ))?;
    e(rec.step("exported", &out.display().to_string()))
}

#[derive(Debug, Subcommand)]
pub(crate) enum RapidCommand {
    /// Report the tooldata declarations of a module and any problem.
    Check(CheckArgs),
}

#[derive(Debug, Args)]
pub(crate) struct CheckArgs {
    /// A RAPID module (.mod or .sys).
    file: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run_rapid(cmd: &RapidCommand) -> Result<Outcome, Failure> {
    let RapidCommand::Check(args) = cmd;
    let path = args.file.display().to_string();
    let bytes = std::fs::read(&args.file).input(|| format!("reading {path}"))?;
    // Controller files are Latin-1; map bytes to chars one to one.
    let text: String = match String::from_utf8(bytes) {
        Ok(s) => s,
        Err(e) => e.into_bytes().iter().map(|b| *b as char).collect(),
    };
    let m = parse_module(&text).input(|| format!("parsing {path}"))?;
    let problems = check_tools(&m);
    let errors = problems.iter().filter(|p| p.severity == "error").count();
    if args.json {
        let tools: Vec<Value> = m
            .tools()
            .map(|d| json!({"name": d.name, "kind": d.kind, "line": d.line, "value": d.value_span.map(|(s, e)| &text[s..e])}))
            .collect();
        let v = json!({"file": path, "module": m.name, "attributes": m.attributes, "tools": tools, "problems": problems, "routines": m.routines});
        println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
    } else {
        println!(
            "module {} in {path}: {} declaration(s), {} routine(s)",
            m.name,
            m.declarations.len(),
            m.routines.len()
        );
        for d in m.tools() {
            println!("  line {:>4}: {} tooldata {}", d.line, d.kind.keywords(), d.name);
        }
        for p in &problems {
            println!("  {path}:{}: {}: {}: {}", p.line, p.severity, p.name, p.message);
        }
        if problems.is_empty() {
            println!("  no problems");
        }
    }
    if errors > 0 {
        return Err(Failure::Input(anyhow!("{path}: {errors} error(s) in the tooldata declarations")));
    }
    Ok(Outcome::Success)
}
