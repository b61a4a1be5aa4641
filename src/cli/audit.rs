//! `toolcal audit summary|verify|replay|export|recover FILE`.

use super::rapid::write_atomic;
use super::{Failure, InputContext, Outcome};
use anyhow::anyhow;
use clap::{Args, Subcommand};
use serde_json::{json, Value};
use std::path::PathBuf;
use toolcal::audit::check::verify;
use toolcal::audit::{read_log, SessionLog};
use toolcal::service::measurement::MeasurementSet;
use toolcal::service::method::MethodChoice;
use toolcal::service::session::{self, MeasurementSource, NominalSource, SessionRequest};
use toolcal::service::{Context, Report};

#[derive(Debug, Subcommand)]
pub(crate) enum AuditCommand {
    /// What happened in a session, in words.
    Summary(FileArgs),
    /// Structure, CRCs, schemas, attachment digests, step sequence.
    Verify(FileArgs),
    /// Re-run the calibration from the recorded inputs and settings and
    /// compare the result with the recorded one.
    Replay(FileArgs),
    /// Write the recorded inputs, module and result to a directory.
    Export(ExportArgs),
    /// Rewrite a crashed or damaged file into a valid one with everything readable.
    Recover(RecoverArgs),
    /// Write the session's HTML report again from the log alone.
    Report(ReportArgs),
}

#[derive(Debug, Args)]
pub(crate) struct ReportArgs {
    /// Session file (.mcap).
    file: PathBuf,
    /// Output file (default: the session file with .html).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Overwrite an existing output file.
    #[arg(long)]
    force: bool,
}

#[derive(Debug, Args)]
pub(crate) struct FileArgs {
    /// Session file (.mcap).
    file: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub(crate) struct ExportArgs {
    /// Session file (.mcap).
    file: PathBuf,
    /// Output directory (created; existing files are not overwritten without --force).
    #[arg(long)]
    dir: PathBuf,
    /// Overwrite existing files.
    #[arg(long)]
    force: bool,
    /// Print one JSON object (the files written).
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub(crate) struct RecoverArgs {
    /// Damaged session file.
    input: PathBuf,
    /// Output file (must not exist).
    output: PathBuf,
    /// Print one JSON object (what was recovered).
    #[arg(long)]
    json: bool,
}

fn load(path: &PathBuf, validate_crcs: bool) -> Result<SessionLog, Failure> {
    let bytes = std::fs::read(path).input(|| format!("reading {}", path.display()))?;
    Ok(read_log(&bytes, validate_crcs))
}

fn last_result(log: &SessionLog) -> Option<Value> {
    log.json_on("/calibration/result").pop()
}

pub(crate) fn run(cmd: &AuditCommand, ctx: &Context) -> Result<Outcome, Failure> {
    match cmd {
        AuditCommand::Summary(a) => summary(a),
        AuditCommand::Verify(a) => run_verify(a),
        AuditCommand::Replay(a) => replay(a, ctx),
        AuditCommand::Export(a) => export(a),
        AuditCommand::Recover(a) => recover(a),
        AuditCommand::Report(a) => report(a),
    }
}

/// The report attached to a session log, if any.
fn attached_report(log: &SessionLog, path: &str) -> Result<Option<Report>, Failure> {
    match log.attachments.iter().find(|a| a.name == "report.json") {
        Some(a) => {
            Ok(Some(Report::parse(&String::from_utf8_lossy(&a.data), &format!("{path}: report.json"))?))
        }
        None => Ok(None),
    }
}

/// The measurement set attached to a session log.
fn attached_set(log: &SessionLog, path: &str) -> Result<MeasurementSet, Failure> {
    let files: std::collections::BTreeMap<&str, &Vec<u8>> =
        log.attachments.iter().map(|a| (a.name.as_str(), &a.data)).collect();
    Ok(MeasurementSet::from_files(path, |n| files.get(n).map(|b| Ok((*b).clone())), false)?)
}

fn report(a: &ReportArgs) -> Result<Outcome, Failure> {
    let path = a.file.display().to_string();
    let log = load(&a.file, false)?;
    let out = a.out.clone().unwrap_or_else(|| a.file.with_extension("html"));
    // A push of a pivot TCP records pivot.json instead.
    if let Some(p) = log.attachments.iter().find(|x| x.name == "pivot.json") {
        let text = String::from_utf8_lossy(&p.data);
        let r = toolcal::service::ToolResult::parse(&text, &format!("{path}: pivot.json"))?;
        write_atomic(&out, toolcal::service::html::render_result(&r).as_bytes(), a.force)?;
        println!("{}", out.display());
        return Ok(Outcome::Success);
    }
    let r = attached_report(&log, &path)?
        .ok_or_else(|| Failure::Input(anyhow!("{path}: no report.json recorded (a session of toolcal 0.1 before the service layer, or one that stopped early)")))?;
    let set = attached_set(&log, &path).ok();
    write_atomic(&out, toolcal::service::html::render(&r, set.as_ref()).as_bytes(), a.force)?;
    println!("{}", out.display());
    Ok(Outcome::Success)
}

fn summary(a: &FileArgs) -> Result<Outcome, Failure> {
    let path = a.file.display().to_string();
    let log = load(&a.file, false)?;
    if !log.has_header {
        return Err(Failure::Input(anyhow!(
            "{path}: {}",
            log.stopped.clone().unwrap_or_else(|| "not a session log".into())
        )));
    }
    let steps: Vec<String> =
        log.json_on("/events").iter().filter_map(|e| e["state"].as_str().map(String::from)).collect();
    let tool = log.json_on("/rapid/tooldata");
    let result = last_result(&log);
    let warnings: Vec<String> = log
        .json_on("/log")
        .iter()
        .filter(|l| l["level"].as_i64().unwrap_or(0) >= 3)
        .filter_map(|l| l["message"].as_str().map(String::from))
        .collect();
    let meta = log.metadata("toolcal").cloned().unwrap_or_default();
    if a.json {
        let v = json!({
            "file": path, "complete": log.complete, "stopped": log.stopped, "damaged": log.damaged, "toolcal": meta,
            "configuration": log.metadata("configuration"), "steps": steps,
            "inputs": log.attachments.iter().map(|x| json!({"name": x.name, "bytes": x.data.len()})).collect::<Vec<_>>(),
            "tooldata": tool, "result": result, "warnings": warnings, "messages": log.messages.len(),
        });
        println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
        return Ok(Outcome::Success);
    }
    println!("session {path}");
    println!(
        "  recorded by toolcal {} ({}) on {} for {}; command {}",
        meta.get("version").map(String::as_str).unwrap_or("?"),
        meta.get("build").map(String::as_str).unwrap_or("?"),
        meta.get("host").map(String::as_str).unwrap_or("?"),
        meta.get("user").map(String::as_str).unwrap_or("?"),
        meta.get("command").map(String::as_str).unwrap_or("?"),
    );
    if !log.complete {
        println!("  the file is incomplete: {}", log.stopped.as_deref().unwrap_or("truncated"));
    }
    for d in &log.damaged {
        println!("  damaged: {d}");
    }
    println!("  steps: {}", steps.join(" → "));
    let inputs: Vec<String> =
        log.attachments.iter().map(|x| format!("{} ({} bytes)", x.name, x.data.len())).collect();
    println!("  inputs: {}", if inputs.is_empty() { "none recorded".into() } else { inputs.join(", ") });
    for t in &tool {
        println!(
            "  tooldata {} {}: {}",
            t["stage"].as_str().unwrap_or("?"),
            t["name"].as_str().unwrap_or("?"),
            t["value"].as_str().unwrap_or("?")
        );
    }
    match &result {
        Some(r) => {
            let e = &r["tool_error"];
            println!(
                "  result ({}): Δx {} Δy {} Δz {} mm, δx {} δy {} δz {} deg; {}",
                r["method"].as_str().unwrap_or("?"),
                e["dx_mm"],
                e["dy_mm"],
                e["dz_mm"],
                e["rx_deg"],
                e["ry_deg"],
                e["rz_deg"],
                if r["within_bounds"].as_bool() == Some(true) { "within bounds" } else { "OUTSIDE bounds" }
            );
        }
        None => println!("  no calibration result was recorded"),
    }
    let rep = attached_report(&log, &path).ok().flatten();
    match rep.as_ref().and_then(|r| r.controller.as_ref()) {
        Some(c) => println!(
            "  controller: {} (RWS {}, system {}, RobotWare {}); read {}",
            c.url,
            c.rws,
            c.identity.get("name").map_or("?", String::as_str),
            c.identity.get("rwversion").map_or("?", String::as_str),
            c.read.join(", ")
        ),
        None => println!("  controller: none (offline calibration)"),
    }
    match rep.as_ref().and_then(|r| r.write_back.as_ref()) {
        Some(wb) => println!("  write-back: {}", wb.summary()),
        None => println!("  write-back: none"),
    }
    for w in &warnings {
        println!("  warning: {w}");
    }
    Ok(Outcome::Success)
}

fn run_verify(a: &FileArgs) -> Result<Outcome, Failure> {
    let path = a.file.display().to_string();
    let log = load(&a.file, true)?;
    let v = verify(&log);
    if a.json {
        let mut j = serde_json::to_value(&v).map_err(anyhow::Error::from)?;
        j["file"] = json!(path);
        j["ok"] = json!(v.problems.is_empty());
        println!("{}", serde_json::to_string_pretty(&j).map_err(anyhow::Error::from)?);
    } else {
        println!(
            "{path}: {} message(s) valid against their schemas, {} attachment digest(s) match, steps {}",
            v.messages_checked,
            v.attachments_ok,
            v.steps.join(" → ")
        );
        for p in &v.problems {
            println!("  problem: {p}");
        }
        if v.problems.is_empty() {
            println!("  verified");
        }
    }
    if v.problems.is_empty() {
        Ok(Outcome::Success)
    } else {
        Err(Failure::Input(anyhow!("{path}: {} problem(s)", v.problems.len())))
    }
}

fn replay(a: &FileArgs, ctx: &Context) -> Result<Outcome, Failure> {
    let path = a.file.display().to_string();
    let log = load(&a.file, true)?;
    let cfg = log
        .metadata("configuration")
        .cloned()
        .ok_or_else(|| Failure::Input(anyhow!("{path}: no recorded configuration")))?;
    let recorded = last_result(&log)
        .ok_or_else(|| Failure::Input(anyhow!("{path}: no recorded calibration result to compare")))?;
    // The recorded inputs, from the log alone: no controller is contacted
    // (the nominal and flange pose it reported are in the configuration).
    let files: Vec<(String, Vec<u8>)> = log
        .attachments
        .iter()
        .filter(|x| x.name.ends_with(".csv") || x.name == "measurement.toml")
        .map(|x| (x.name.clone(), x.data.clone()))
        .collect();
    let mut req =
        SessionRequest::offline(MeasurementSource::Files { source: format!("session log {path}"), files });
    req.nominal = NominalSource::Literal(cfg.get("nominal_tool").cloned().unwrap_or_default());
    req.flange_pose = match cfg.get("flange_pose") {
        Some(s) => Some(toolcal::service::measurement::parse_pose_text(s)?),
        None => None,
    };
    req.no_tip = cfg.get("no_tip").is_some_and(|v| v == "true");
    req.robust = cfg.get("robust").cloned();
    req.method = MethodChoice::read_from(&cfg);
    req.tool = cfg.get("tool").cloned();
    if let (Some(p), Some(d)) = (cfg.get("bounds_position_mm"), cfg.get("bounds_angle_deg")) {
        if let (Ok(p), Ok(d)) = (p.parse(), d.parse()) {
            req.bounds = Some(toolcal::calibration::pipeline::Bounds { position_mm: p, angle_deg: d });
        }
    }
    let r = super::runtime()?.block_on(session::run(req, ctx))?;
    let replayed = serde_json::to_value(&r).map_err(anyhow::Error::from)?;
    let keys = ["tool_error", "observable", "stddev", "tooldata", "within_bounds", "change"];
    let differences: Vec<String> = keys
        .iter()
        .filter(|k| replayed[**k] != recorded[**k])
        .map(|k| format!("{k}: recorded {} vs replayed {}", recorded[*k], replayed[*k]))
        .collect();
    let identical = differences.is_empty();
    if a.json {
        let v = json!({"file": path, "identical": identical, "differences": differences, "replayed": {"tool_error": replayed["tool_error"], "tooldata": replayed["tooldata"]}});
        println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
    } else if identical {
        println!("{path}: replayed from the recorded inputs and settings: identical result ({})", r.tooldata);
    } else {
        println!("{path}: the replayed result DIFFERS:");
        for d in &differences {
            println!("  {d}");
        }
    }
    if identical {
        Ok(Outcome::Success)
    } else {
        Err(Failure::Other(anyhow!("{path}: replay differs from the recording")))
    }
}

fn export(a: &ExportArgs) -> Result<Outcome, Failure> {
    let path = a.file.display().to_string();
    let log = load(&a.file, false)?;
    if !log.has_header {
        return Err(Failure::Input(anyhow!("{path}: {}", log.stopped.clone().unwrap_or_default())));
    }
    std::fs::create_dir_all(&a.dir).input(|| format!("creating {}", a.dir.display()))?;
    let mut written = Vec::new();
    for att in log.attachments.iter().filter(|x| x.name != "report.json") {
        let name = std::path::Path::new(&att.name)
            .file_name()
            .ok_or_else(|| Failure::Input(anyhow!("{path}: attachment without a file name")))?;
        let out = a.dir.join(name);
        write_atomic(&out, &att.data, a.force)?;
        written.push(out);
    }
    // The full report, which `export` and `push` accept; older logs have
    // only the result message.
    if let Some(r) = log.attachments.iter().find(|x| x.name == "report.json") {
        let out = a.dir.join("result.json");
        write_atomic(&out, &r.data, a.force)?;
        written.push(out);
    } else if let Some(r) = last_result(&log) {
        let out = a.dir.join("result.json");
        write_atomic(
            &out,
            serde_json::to_string_pretty(&r).map_err(anyhow::Error::from)?.as_bytes(),
            a.force,
        )?;
        written.push(out);
    }
    if a.json {
        let files: Vec<String> = written.iter().map(|w| w.display().to_string()).collect();
        println!(
            "{}",
            serde_json::to_string_pretty(
                &json!({"file": path, "dir": a.dir.display().to_string(), "written": files})
            )
            .map_err(anyhow::Error::from)?
        );
    } else {
        for w in &written {
            println!("{}", w.display());
        }
    }
    Ok(Outcome::Success)
}

fn recover(a: &RecoverArgs) -> Result<Outcome, Failure> {
    let path = a.input.display().to_string();
    let log = load(&a.input, false)?;
    if !log.has_header {
        return Err(Failure::Input(anyhow!(
            "{path}: nothing recoverable: {}",
            log.stopped.clone().unwrap_or_default()
        )));
    }
    if a.output.exists() {
        return Err(Failure::Input(anyhow!("{} exists; choose a new output file", a.output.display())));
    }
    let file = std::fs::File::create(&a.output).input(|| format!("creating {}", a.output.display()))?;
    let kept = toolcal::audit::recover::rewrite(&log, std::io::BufWriter::new(file))
        .map_err(|e| Failure::Other(anyhow!("writing {}: {e}", a.output.display())))?;
    if a.json {
        let v = json!({"input": path, "output": a.output.display().to_string(), "messages": kept,
                       "attachments": log.attachments.len(), "metadata": log.metadata.len(), "stopped": log.stopped,
                       "damaged": log.damaged});
        println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
        return Ok(Outcome::Success);
    }
    println!(
        "recovered {kept} message(s), {} attachment(s), {} metadata record(s) from {path} into {}{}",
        log.attachments.len(),
        log.metadata.len(),
        a.output.display(),
        log.stopped.as_ref().map(|s| format!(" (reading stopped: {s})")).unwrap_or_default()
    );
    for d in &log.damaged {
        println!("  not recovered: {d}");
    }
    Ok(Outcome::Success)
}
