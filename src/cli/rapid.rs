//! `toolcal export` and `toolcal rapid check`.

use super::{read_text, Failure, InputContext, Outcome};
use anyhow::anyhow;
use clap::{Args, Subcommand};
use serde_json::{json, Value};
use std::io::Read as _;
use std::path::{Path, PathBuf};
use toolcal::rapid::export::header_lines;
use toolcal::rapid::module::{check_tools, parse_module, replace_tooldata, write_tool_module, ToolModule};
use toolcal::rapid::{Record, ToolData};
use toolcal::service::apply::Retarget;
use toolcal::service::gate::{self, Identity};
use toolcal::service::record::SessionLog;
use toolcal::service::result::change_between;
use toolcal::service::{Context, ToolResult};

#[derive(Debug, Args)]
pub(crate) struct ExportArgs {
    /// `toolcal calibrate --json` or `toolcal pivot --tool NAME --json`
    /// output (`-` reads standard input).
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
    /// Export a change beyond the bounds (from the module's value with
    /// --in-place, else from the result's nominal). The envelope still holds.
    #[arg(long)]
    allow_out_of_bounds: bool,
    /// The cell's settings (or $TOOLCAL_CELL): the bounds ([bounds]) and the
    /// hard envelope ([envelope]); a result file's own bounds are data.
    #[arg(long, value_name = "cell.toml", env = "TOOLCAL_CELL")]
    cell: Option<PathBuf>,
    /// The largest TCP change exported without --allow-out-of-bounds, mm.
    #[arg(long, value_name = "MM")]
    max_change_mm: Option<f64>,
    /// The largest orientation change, degrees.
    #[arg(long, value_name = "DEG")]
    max_change_deg: Option<f64>,
    /// Apply a result calibrated for one tool to another: FROM:TO, naming
    /// both (e.g. tRivetGun:tRivetGun2). --force does not do this.
    #[arg(long, value_name = "FROM:TO")]
    retarget: Option<String>,
    /// Timestamp for the header (ISO 8601 UTC); default: now. For reproducible output.
    #[arg(long)]
    timestamp: Option<String>,
    /// Print one JSON object (the file written, the tool, the diff, the session log).
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    audit: super::session::AuditArgs,
}

/// Write `content` to `path` atomically (`toolcal::service::files`).
pub(crate) fn write_atomic(path: &Path, content: &[u8], force: bool) -> Result<(), Failure> {
    toolcal::service::files::write_atomic(path, content, force).map_err(|e| match e {
        toolcal::service::files::FileError::Exists(_) => Failure::Input(anyhow!(e)),
        other => Failure::Other(anyhow!(other)),
    })
}

/// Read a `result.json` (`-` is standard input): its text and the report.
pub(crate) fn read_result(path: &Path) -> Result<(String, ToolResult), Failure> {
    let src = path.display().to_string();
    let text = if src == "-" {
        let mut s = String::new();
        std::io::stdin().read_to_string(&mut s).input(|| "reading standard input")?;
        s
    } else {
        read_text(path)?
    };
    let result = ToolResult::parse(&text, &src)?;
    Ok((text, result))
}

pub(crate) fn run_export(args: &ExportArgs, ctx: &Context) -> Result<Outcome, Failure> {
    let capture = ctx.captures.open();
    let _entered = capture.span().entered();
    let mut log = SessionLog::start(
        &args.audit.dir(),
        &toolcal::service::session::log_label("export", &args.tool),
        args.audit.durability(),
        "export",
        Some(capture),
    )
    .map_err(|e| Failure::Other(anyhow!(e)))?;
    let outcome = export_recorded(args, &mut log);
    if let Err(
        Failure::Input(e)
        | Failure::Usage(e)
        | Failure::Quality(e)
        | Failure::Refused(_, e)
        | Failure::Other(e),
    ) = &outcome
    {
        let _ = log.refused(&format!("{e:#}"));
    }
    let path = log.finish().map_err(|e| Failure::Other(anyhow!(e)))?;
    eprintln!("audit log: {}", path.display());
    let (outcome, written) = outcome?;
    if args.json {
        let v = json!({"file": written.file, "tool": args.tool, "in_place": args.in_place.is_some(),
                       "value": written.value, "diff": written.diff, "audit_file": path.display().to_string()});
        println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
    } else {
        println!("{}", written.file);
    }
    Ok(outcome)
}

/// What an export wrote.
struct Written {
    file: String,
    value: String,
    diff: Vec<toolcal::service::apply::FieldChange>,
}

fn export_recorded(args: &ExportArgs, log: &mut SessionLog) -> Result<(Outcome, Written), Failure> {
    use toolcal::audit::schema::LogLevel;
    let audit = |r: Result<(), toolcal::audit::AuditError>| r.map_err(|e| Failure::Other(anyhow!(e)));
    let src = args.result.display().to_string();
    let (text, result) = read_result(&args.result)?;
    audit(log.rec.attach("result.json", "application/json", text.as_bytes()))?;
    let retarget = match &args.retarget {
        Some(r) => Some(Retarget::parse(r).map_err(|e| Failure::Usage(anyhow!(e)))?),
        None => None,
    };
    // The limits are the cell's and the command line's, as for a push.
    let (bounds, envelope) =
        super::calibrate::gate_limits(args.cell.as_deref(), args.max_change_mm, args.max_change_deg)?;
    // The gate's checks that need no controller: the name, whose result it
    // is (a result that names no tool takes --tool's name, and the log
    // says so; another tool's needs --retarget, whatever --force says),
    // the proposed tframe (finite, unit quaternion: never normalised in
    // silence) and the envelope.
    let refused = |r: gate::Refusal| Failure::Refused(r.cause(), anyhow!("{src}: {r}"));
    let proposal = result.proposal().input(|| format!("{src}: tooldata"))?;
    // A module file names no task: the task's own check has nothing to see.
    let identity = gate::check_request(
        ("T_ROB1", None, &args.tool),
        proposal.calibrated_for,
        retarget.as_ref(),
        &proposal.tooldata,
        &envelope,
    )
    .map_err(refused)?;
    match &identity {
        Identity::Own => {}
        Identity::Adopted => {
            let m = format!("the result names no tool; exported as {}", args.tool);
            eprintln!("note: {m}");
            audit(log.rec.log(LogLevel::Info, &m))?;
        }
        Identity::Retargeted(from) => {
            let m = format!("a result calibrated for {from} exported as {} (--retarget)", args.tool);
            audit(log.rec.log(LogLevel::Warning, &m))?;
        }
    }
    let when = match &args.timestamp {
        Some(t) => t.clone(),
        None => toolcal::service::session::now_utc(),
    };
    // The change, from the module's value (--in-place) or the result's
    // nominal, against the policy's bounds.
    let within = |change: (f64, f64)| -> Result<bool, Failure> {
        let ok = change.0 <= bounds.position_mm && change.1 <= bounds.angle_deg;
        if !ok && !args.allow_out_of_bounds {
            return Err(Failure::Refused(
                gate::Cause::OutOfBounds,
                anyhow!(
                    "{src}: the change is beyond the bounds (TCP {:.3} mm, {:.3}°; bounds {} mm, {}°); pass \
                     --allow-out-of-bounds to export it anyway",
                    change.0,
                    change.1,
                    bounds.position_mm,
                    bounds.angle_deg
                ),
            ));
        }
        Ok(ok)
    };
    if let Some(existing) = &args.in_place {
        let old_bytes = std::fs::read(existing).input(|| format!("reading {}", existing.display()))?;
        // Written back in the encoding it came in (an IRC5 module is Latin-1).
        let (old, encoding) = toolcal::rapid::module::decode_module(&old_bytes);
        let m = parse_module(&old).input(|| format!("parsing {}", existing.display()))?;
        // Only tframe changes; the module's own load and robhold stay.
        let current = m
            .find(&args.tool)
            .and_then(|d| d.value.as_ref())
            .map(|v| ToolData::from_value(v, &args.tool))
            .transpose()
            .input(|| format!("{}: {}", existing.display(), args.tool))?
            .ok_or_else(|| {
                Failure::Input(anyhow!(
                    "{}: no tooldata {} in module {}",
                    existing.display(),
                    args.tool,
                    m.name
                ))
            })?;
        let applied = proposal.apply_to(&current);
        gate::check_envelope(&applied.after, &envelope).map_err(refused)?;
        if !within(applied.change_from_current)? {
            audit(log.rec.log(LogLevel::Warning, "exported beyond the bounds (--allow-out-of-bounds)"))?;
        }
        let new = replace_tooldata(&old, &args.tool, &applied.after)
            .input(|| format!("updating {} in {}", args.tool, existing.display()))?;
        let out = args.out.clone().unwrap_or_else(|| existing.clone());
        let backup = PathBuf::from(format!("{}.bak", existing.display()));
        let new_bytes = toolcal::rapid::module::encode_module(&new, encoding)
            .map_err(|e| Failure::Input(anyhow!("{}: {e}", existing.display())))?;
        write_atomic(&backup, &old_bytes, args.force)?;
        // Overwriting the module itself is what --in-place asks for.
        write_atomic(&out, &new_bytes, args.force || out == *existing)?;
        audit(log.exported(&out.display().to_string(), &new, &args.tool, &applied.after.to_string()))?;
        for d in &applied.diff {
            eprintln!("  {}: {} → {}", d.field, d.before, d.after);
        }
        eprintln!("updated {} in {} (backup {})", args.tool, out.display(), backup.display());
        let written =
            Written { file: out.display().to_string(), value: applied.after.to_string(), diff: applied.diff };
        return Ok((Outcome::Success, written));
    }
    let (calibrated, nominal) = result.module_tooldata(&src)?;
    gate::check_envelope(&calibrated, &envelope).map_err(refused)?;
    let change = change_between(&nominal, &calibrated);
    let within_bounds = within(change)?;
    if !within_bounds {
        audit(log.rec.log(LogLevel::Warning, "exported beyond the bounds (--allow-out-of-bounds)"))?;
    }
    let module_name = args.module_name.clone().unwrap_or_else(|| {
        let mut n = format!("TC_{}", args.tool);
        n.truncate(32);
        n
    });
    gate::check_name("module", &module_name).map_err(refused)?;
    let prov = result.provenance(&args.tool, when, change, within_bounds)?;
    let header = header_lines(&prov);
    let text = write_tool_module(&ToolModule {
        module_name: &module_name,
        tool_name: &args.tool,
        task_pers: args.task_pers,
        tool: &calibrated,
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
    audit(log.exported(&out.display().to_string(), &text, &args.tool, &calibrated.to_string()))?;
    eprintln!(
        "wrote {} ({} tooldata {})",
        out.display(),
        if args.task_pers { "TASK PERS" } else { "PERS" },
        args.tool
    );
    eprintln!(
        "  note: if {} is already declared PERS in a module loaded on the controller, loading this one keeps the \
         old value (a PERS keeps its current value); update that module with --in-place, or unload it first",
        args.tool
    );
    Ok((
        Outcome::Success,
        Written { file: out.display().to_string(), value: calibrated.to_string(), diff: Vec::new() },
    ))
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
    let (text, _) = toolcal::rapid::module::decode_module(&bytes);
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
