//! `toolcal push` (safe write-back of a result) and `toolcal demo` (a whole
//! session against the embedded virtual controller). Thin callers of
//! `toolcal::service`.

use super::calibrate::{outcome_of, push_outcome, PolicyArgs};
use super::{Failure, Outcome};
use anyhow::anyhow;
use clap::Args;
use serde_json::json;
use std::path::PathBuf;
use toolcal::rws::client::Format;
use toolcal::service::apply::Retarget;
use toolcal::service::session::{self, PushRequest};
use toolcal::service::writeback::WriteTarget;
use toolcal::service::Context;

#[derive(Debug, Args)]
pub(crate) struct PushArgs {
    /// `toolcal calibrate --json` or `toolcal pivot --tool NAME --json`
    /// output (`-` reads standard input).
    result: PathBuf,
    /// Controller base URL (credentials from TOOLCAL_RWS_USER /
    /// TOOLCAL_RWS_PASSWORD, never the command line).
    #[arg(long)]
    controller: String,
    /// The tooldata to write (must be the one the result was calibrated for).
    #[arg(long)]
    tool: String,
    /// RAPID task.
    #[arg(long, default_value = "T_ROB1")]
    task: String,
    /// The module that must declare --tool (default: wherever the task has it).
    #[arg(long)]
    module: Option<String>,
    /// Check everything and show the diff; write nothing.
    #[arg(long)]
    dry_run: bool,
    /// Apply a result calibrated for one tool to another: FROM:TO.
    #[arg(long, value_name = "FROM:TO")]
    retarget: Option<String>,
    #[command(flatten)]
    policy: PolicyArgs,
    /// RWS 2.0 and certificate trust.
    #[command(flatten)]
    connect: super::controller::ConnectArgs,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    audit: super::session::AuditArgs,
}

pub(crate) fn run_push(args: &PushArgs, ctx: &Context) -> Result<Outcome, Failure> {
    let (text, result) = super::rapid::read_result(&args.result)?;
    // The bounds are the cell's and the command line's: the result's own
    // `bounds` and `within_bounds` are data, never policy.
    let mut policy = args.policy.policy()?;
    policy.dry_run = args.dry_run;
    policy.retarget = match &args.retarget {
        Some(r) => Some(Retarget::parse(r).map_err(|e| Failure::Usage(anyhow!(e)))?),
        None => None,
    };
    let policy_bounds = policy.bounds;
    let req = PushRequest {
        result,
        report_bytes: text.into_bytes(),
        source: args.result.display().to_string(),
        controller: super::controller::target(&args.controller, Format::Xhtml, &args.connect)?,
        target: WriteTarget { task: args.task.clone(), module: args.module.clone(), tool: args.tool.clone() },
        policy,
        audit: args.audit.options("push"),
        stage_hook: None,
    };
    let r = super::runtime()?.block_on(session::push(req, ctx))?;
    let wb = r.write_back().ok_or_else(|| Failure::Other(anyhow!("internal: push without a write-back")))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r).map_err(anyhow::Error::from)?);
    } else {
        println!("push {} to {} ({})", args.tool, args.controller, args.result.display());
        if let Some(b) = &wb.before {
            println!("  before  {b}");
        }
        if let Some(n) = &wb.new {
            println!("  new     {n}");
        }
        for d in &wb.diff {
            println!("  {}: {} → {}", d.field, d.before, d.after);
        }
        if let Some(c) = &wb.change_from_current {
            println!(
                "  change from the current value: {:.4} mm, {:.4}° (bounds {} mm, {}°)",
                c.position_mm, c.angle_deg, policy_bounds.position_mm, policy_bounds.angle_deg
            );
        }
        for s in &wb.stages {
            println!(
                "  {:>8.1} ms  {:<12} {}  {}",
                s.at_ms,
                s.stage,
                if s.ok { "ok" } else { "FAILED" },
                s.detail
            );
        }
        println!("  {}", wb.summary());
        if let Some(b) = &wb.backup_file {
            println!("  backup module: {b}");
        }
        if let Some(a) = r.audit_file() {
            println!("  audit log: {a}");
        }
    }
    // The failure on stderr too, for a script that keeps only stdout — but
    // not twice on one terminal, where the summary above already says it.
    use std::io::IsTerminal as _;
    let said = !args.json && std::io::stdout().is_terminal() && std::io::stderr().is_terminal();
    if !wb.verified && !matches!(wb.outcome, toolcal::service::writeback::WriteBackOutcome::DryRun) && !said {
        eprintln!("error: {}", wb.summary());
    }
    Ok(push_outcome(wb))
}

#[derive(Debug, Args)]
pub(crate) struct DemoArgs {
    /// Seed of the virtual digitizer's noise.
    #[arg(long, default_value_t = 2015)]
    seed: u64,
    /// Where the session log, the HTML report and the RAPID module go
    /// (default: $TOOLCAL_AUDIT_DIR, else ./sessions).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run_demo(args: &DemoArgs, ctx: &Context) -> Result<Outcome, Failure> {
    let out_dir = args
        .out
        .clone()
        .or_else(|| std::env::var_os("TOOLCAL_AUDIT_DIR").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("sessions"));
    let opts = toolcal::sim::demo::DemoOptions { seed: args.seed, out_dir };
    let d = super::runtime()?.block_on(toolcal::sim::demo::run(&opts, ctx))?;
    let r = &d.report;
    let wb = r.write_back.as_ref();
    let (written, verified, rolled_back) =
        wb.map_or((false, false, false), |w| (w.written, w.verified, w.rolled_back));
    if args.json {
        let v = json!({
            "controller": d.controller,
            "created_utc": r.created_utc,
            "tool": r.tool_name,
            "tool_error": r.tool_error,
            "stddev": r.stddev,
            "observable": r.observable,
            "truth": d.truth,
            "truth_error": d.truth_error,
            "flange_pose": r.flange_pose,
            "tcp_in_base": r.tcp_in_base,
            "write_back": {"written": written, "verified": verified, "rolled_back": rolled_back,
                           "outcome": wb.map(|w| &w.outcome), "before": wb.and_then(|w| w.before.clone()),
                           "new": wb.and_then(|w| w.new.clone())},
            "controller_holds": d.controller_holds,
            "controller_writes": d.controller_writes,
            "audit_file": r.audit_file,
            "report_file": r.report_file,
            "module_file": d.module_file,
            "timings_ms": d.timings_ms.iter().map(|(k, v)| json!({"step": k, "ms": v})).collect::<Vec<_>>(),
        });
        println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
    } else {
        println!(
            "toolcal demo: a tool-exchange session against the embedded virtual IRC5 at {}",
            d.controller
        );
        println!(
            "  virtual cell: the thesis' IRB 4400 flange pose (Appendix D), rivet gun tRivetGun, σ = 0.1 mm"
        );
        let t = &d.truth;
        println!(
            "  true tool error   Δx {:+.4} Δy {:+.4} Δz {:+.4} mm, δx {:+.4} δy {:+.4} δz {:+.4}°",
            t.dx_mm, t.dy_mm, t.dz_mm, t.rx_deg, t.ry_deg, t.rz_deg
        );
        let e = &r.tool_error;
        println!(
            "  found             Δx {:+.4} Δy {:+.4} Δz {:+.4} mm, δx {:+.4} δy {:+.4} δz {:+.4}°{}",
            e.dx_mm,
            e.dy_mm,
            e.dz_mm,
            e.rx_deg,
            e.ry_deg,
            e.rz_deg,
            if r.observable.rz {
                ""
            } else {
                " (δz not observable: no roll feature digitized, nominal kept)"
            }
        );
        println!(
            "  result vs truth   TCP {:.4} mm ({:.1}σ), tool axis {:.4}°",
            d.truth_error.tcp_mm, d.truth_error.tcp_sigmas, d.truth_error.axis_deg
        );
        if let Some(w) = wb {
            println!("  write-back        {}", w.summary());
        }
        println!("  controller holds  {} ({} write)", d.controller_holds, d.controller_writes);
        println!("  RAPID module      {}", d.module_file);
        if let Some(a) = &r.audit_file {
            println!("  session log       {a}");
        }
        if let Some(h) = &r.report_file {
            println!("  HTML report       {h}");
        }
        let total = d.timings_ms.iter().find(|(k, _)| k == "total").map_or(0.0, |(_, v)| *v);
        println!("  wall time         {total:.0} ms");
    }
    Ok(outcome_of(r))
}
