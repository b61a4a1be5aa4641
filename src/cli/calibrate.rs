//! `toolcal calibrate`, `identify`, `pivot`, `register` and `analyze
//! self-calibration`. `calibrate` and `register` are thin callers of the
//! library session (`toolcal::service::session`).

use super::{read_text, xyz, Failure, InputContext, Outcome};
use anyhow::anyhow;
use clap::Args;
use serde_json::{json, Value};
use std::io::IsTerminal as _;
use std::path::PathBuf;
use toolcal::calibration::identify::{self, IdentifyProblem};
use toolcal::calibration::{pivot, selfcal, Method, ToolError};
use toolcal::math::{AbbQuaternion, Iso3, PoseXyzEulerDeg, Vector3};
use toolcal::rapid::{Record as _, ToolData};
use toolcal::rws::client::Format;
use toolcal::service::method::MethodChoice;
use toolcal::service::session::{self, MeasurementSource, NominalSource, SessionRequest};
use toolcal::service::writeback::WriteBackPolicy;
use toolcal::service::{Context, Report};

/// Options shared by the identification commands.
#[derive(Debug, Args)]
pub(crate) struct MethodArgs {
    /// Identification method: lm (exact least squares, default), linear
    /// (thesis §4.1), ga (thesis §4.2-4.3).
    #[arg(long, default_value = "lm")]
    pub(crate) method: String,
    /// GA fitness weights W1,W2 (Eq. 4.30): 1,0 position only, 0,1
    /// orientation only, 1,1 full pose.
    #[arg(long, default_value = "1,1")]
    pub(crate) weights: String,
    /// GA seed.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// GA population.
    #[arg(long, default_value_t = 500)]
    pub(crate) population: usize,
    /// GA generations.
    #[arg(long, default_value_t = 500)]
    pub(crate) generations: usize,
    /// GA runs averaged (Eq. 5.8).
    #[arg(long, default_value_t = 1)]
    pub(crate) runs: usize,
    /// Linear: do not normalise the Jacobian (Eq. 4.24).
    #[arg(long)]
    pub(crate) no_normalize: bool,
}

impl MethodArgs {
    fn choice(&self) -> MethodChoice {
        MethodChoice {
            method: self.method.clone(),
            weights: self.weights.clone(),
            seed: self.seed,
            population: self.population,
            generations: self.generations,
            runs: self.runs,
            no_normalize: self.no_normalize,
        }
    }

    fn method(&self) -> Result<Method, Failure> {
        Ok(self.choice().to_method()?)
    }
}

/// The write-back policy options (shared by `calibrate --write-back` and `push`).
#[derive(Debug, Clone, Args)]
pub(crate) struct PolicyArgs {
    /// Write a change beyond the bounds from the controller's current value
    /// (recorded in the session log).
    #[arg(long)]
    pub(crate) allow_out_of_bounds: bool,
    /// Write while RAPID runs (the value is current but not synced into the module).
    #[arg(long)]
    pub(crate) allow_running: bool,
    /// Refuse to write in MANUAL mode (default: write after RMMP is granted).
    #[arg(long)]
    pub(crate) auto_only: bool,
    /// Refuse to write while the motors are on.
    #[arg(long)]
    pub(crate) require_motors_off: bool,
    /// Seconds to wait for the operator to answer RMMP at the FlexPendant.
    #[arg(long, default_value_t = 10.0)]
    pub(crate) rmmp_timeout: f64,
    /// The cell's settings (or $TOOLCAL_CELL): the write gate's bounds
    /// ([bounds]) and hard envelope ([envelope]) come from here (default: the documented
    /// defaults, 5 mm, 2°, |tframe.trans| ≤ 2000 mm, mass in (0, 1000] kg).
    #[arg(long, value_name = "cell.toml", env = "TOOLCAL_CELL")]
    pub(crate) cell: Option<PathBuf>,
    /// The largest TCP change from the controller's current value written
    /// without --allow-out-of-bounds, mm (over the cell's [bounds]).
    #[arg(long, value_name = "MM")]
    pub(crate) max_change_mm: Option<f64>,
    /// The largest orientation change, degrees (over the cell's [bounds]).
    #[arg(long, value_name = "DEG")]
    pub(crate) max_change_deg: Option<f64>,
}

impl PolicyArgs {
    /// The write policy: bounds and envelope from the cell configuration and
    /// the command line only (a result file's or a measurement set's own
    /// bounds are data, not policy).
    pub(crate) fn policy(&self) -> Result<WriteBackPolicy, Failure> {
        let d = WriteBackPolicy::default();
        let polls = ((self.rmmp_timeout.max(0.0) * 1e3) / d.rmmp_interval.as_millis() as f64).ceil() as usize;
        let (bounds, envelope) = gate_limits(self.cell.as_deref(), self.max_change_mm, self.max_change_deg)?;
        Ok(WriteBackPolicy {
            bounds,
            envelope,
            allow_out_of_bounds: self.allow_out_of_bounds,
            allow_running: self.allow_running,
            allow_manual: !self.auto_only,
            allow_motors_on: !self.require_motors_off,
            rmmp_polls: polls.max(1),
            ..d
        })
    }
}

#[derive(Debug, Args)]
pub(crate) struct CalibrateArgs {
    /// Measurement-set directory (flange_circle.csv, flange_x_point.csv,
    /// barrel_cylinder.csv, optional tool_tip.csv, tool_roll_point.csv,
    /// measurement.toml).
    pub(crate) dir: PathBuf,
    /// Nominal tooldata literal, e.g. "[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]".
    #[arg(long)]
    pub(crate) nominal_tool: Option<String>,
    /// Read the nominal tooldata from this RAPID module (with --tool).
    #[arg(long, requires = "tool", conflicts_with = "nominal_tool")]
    pub(crate) nominal_module: Option<PathBuf>,
    /// Name of the tooldata (in --nominal-module, on --controller, in the result).
    #[arg(long)]
    pub(crate) tool: Option<String>,
    /// Read the flange pose and the current tooldata of --tool (the nominal)
    /// from this controller (credentials: TOOLCAL_RWS_USER / TOOLCAL_RWS_PASSWORD).
    #[arg(long, requires = "tool", conflicts_with_all = ["nominal_tool", "nominal_module", "flange_pose"])]
    pub(crate) controller: Option<String>,
    /// RWS 2.0 and certificate trust for --controller.
    #[command(flatten)]
    pub(crate) connect: super::controller::ConnectArgs,
    /// RAPID task of --tool on the controller.
    #[arg(long, default_value = "T_ROB1")]
    pub(crate) task: String,
    /// RAPID module of --tool on the controller (default: search the task).
    #[arg(long)]
    pub(crate) module: Option<String>,
    /// Flange pose X,Y,Z,EZ,EY,EX (mm, degrees) reported by the controller.
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) flange_pose: Option<String>,
    /// Ignore the tip digitizations even if tool_tip.csv exists.
    #[arg(long)]
    pub(crate) no_tip: bool,
    /// Stray-point rejection before the fits: none, huber[:K], tukey[:C]
    /// (default: measurement.toml's `robust`, else tukey:4.685).
    #[arg(long)]
    pub(crate) robust: Option<String>,
    /// Write the result into --tool on --controller: validated, backed up,
    /// read back and verified, rolled back on failure (see `toolcal push`).
    #[arg(long, requires = "controller")]
    pub(crate) write_back: bool,
    #[command(flatten)]
    pub(crate) policy: PolicyArgs,
    #[command(flatten)]
    pub(crate) method: MethodArgs,
    /// Print one JSON object.
    #[arg(long)]
    pub(crate) json: bool,
    #[command(flatten)]
    pub(crate) audit: super::session::AuditArgs,
}

impl CalibrateArgs {
    fn request(&self, audited: bool) -> Result<SessionRequest, Failure> {
        let mut req = SessionRequest::offline(MeasurementSource::Dir(self.dir.clone()));
        req.nominal = match (&self.nominal_tool, &self.nominal_module) {
            (Some(t), _) => NominalSource::Literal(t.clone()),
            (None, Some(m)) => {
                NominalSource::Module { path: m.display().to_string(), text: super::read_module_text(m)? }
            }
            (None, None) => NominalSource::Auto,
        };
        req.flange_pose = match &self.flange_pose {
            Some(s) => Some(toolcal::service::measurement::parse_pose_text(s)?),
            None => None,
        };
        req.controller = match &self.controller {
            Some(url) => Some(super::controller::target(url, Format::Xhtml, &self.connect)?),
            None => None,
        };
        req.tool = self.tool.clone();
        req.task = self.task.clone();
        req.module = self.module.clone();
        req.method = self.method.choice();
        req.no_tip = self.no_tip;
        req.robust = self.robust.clone();
        // One set of bounds for the exit code and the write: the cell's and
        // the command line's, never the measurement set's own.
        req.bounds = Some(
            gate_limits(self.policy.cell.as_deref(), self.policy.max_change_mm, self.policy.max_change_deg)?
                .0,
        );
        req.write_back = if self.write_back { Some(self.policy.policy()?) } else { None };
        req.audit = audited.then(|| self.audit.options("calibrate"));
        Ok(req)
    }
}

pub(crate) fn error_json(e: &ToolError) -> Value {
    let [x, y, z] = e.position_mm;
    let [a, b, c] = e.angles_rad.map(f64::to_degrees);
    json!({"dx_mm": x, "dy_mm": y, "dz_mm": z, "rx_deg": a, "ry_deg": b, "rz_deg": c})
}

fn iso_json(iso: &Iso3) -> Value {
    let r = iso.rotation.to_rotation_matrix();
    json!({
        "translation": xyz(&iso.translation.vector),
        "rotation": toolcal::math::matrix3_rows(r.matrix()),
        "quaternion": AbbQuaternion::from_unit_quat(&iso.rotation).0,
        "euler_zyx_deg": toolcal::math::euler_zyx_deg_from_rotation(&r),
    })
}

/// The human report of a session.
pub(crate) fn print_report(r: &Report) {
    let f = (&r.fits.flange_circle, &r.fits.barrel_cylinder);
    println!("calibration of {} ({})", r.measurement_dir, r.method);
    println!(
        "  flange circle  r {:.3} ± {:.3} mm (1σ), rms {:.4} mm, {} points",
        f.0.radius_mm, f.0.radius_sd_mm, f.0.rms_mm, f.0.n_points
    );
    println!(
        "  barrel         r {:.3} ± {:.3} mm (1σ), rms {:.4} mm, {} points",
        f.1.radius_mm, f.1.radius_sd_mm, f.1.rms_mm, f.1.n_points
    );
    for (name, fit) in [("flange circle", f.0), ("barrel", f.1)] {
        if let Some([lo, hi]) = fit.point_sigma_mm {
            println!("  {name}: each point weighed by its own σ ({lo}–{hi} mm)");
        }
    }
    println!("  tool error (Δg, nominal tool frame; ± is 1σ):");
    let labels = ["Δx", "Δy", "Δz", "δx", "δy", "δz"];
    let (v, sd) = (r.tool_error.to_array(), r.stddev.to_array());
    let obs = r.observable.to_array();
    for k in 0..6 {
        let unit = if k < 3 { "mm " } else { "deg" };
        match (obs[k], sd[k]) {
            (true, Some(s)) => println!("    {} {:>+10.4} {unit} ± {:.4}", labels[k], v[k], s),
            _ => println!("    {} {:>+10.4} {unit}   not observable: nominal kept", labels[k], v[k]),
        }
    }
    println!(
        "  change from nominal: {:.4} mm, {:.4}°  ({} {} mm, {}°)",
        r.change.position_mm,
        r.change.angle_deg,
        if r.within_bounds { "within the bounds" } else { "OUTSIDE BOUNDS" },
        r.bounds.position_mm,
        r.bounds.angle_deg
    );
    println!("  nominal    {}", r.nominal_tooldata);
    println!("  calibrated {}", r.tooldata);
    if let Some(tcp) = r.tcp_in_base {
        println!("  TCP in base: {:.3} {:.3} {:.3} mm", tcp[0], tcp[1], tcp[2]);
    }
    if let Some(c) = &r.controller {
        println!(
            "  controller {} (RWS {}, system {})",
            c.url,
            c.rws,
            c.identity.get("name").map_or("?", String::as_str)
        );
    }
    if let Some(wb) = &r.write_back {
        println!("  write-back: {}", wb.summary());
        if let Some(b) = &wb.backup_file {
            println!("  backup module: {b}");
        }
    }
    for w in &r.warnings {
        println!("  warning: {w}");
    }
}

/// The exit outcome of a report: a write-back's code, else the bounds.
/// The write gate's bounds and envelope: the cell configuration's
/// (`--cell`, `$TOOLCAL_CELL`, else the documented defaults) under the
/// command line's `--max-change-mm/-deg`. Never a result file's.
pub(crate) fn gate_limits(
    cell: Option<&std::path::Path>,
    max_change_mm: Option<f64>,
    max_change_deg: Option<f64>,
) -> Result<(toolcal::calibration::pipeline::Bounds, toolcal::service::gate::Envelope), Failure> {
    let cell = super::serve::load_config(cell)?;
    let positive = |flag: &str, v: Option<f64>, default: f64| match v {
        Some(x) if !(x.is_finite() && x > 0.0) => {
            Err(Failure::Usage(anyhow::anyhow!("{flag} {x}: must be a positive number")))
        }
        Some(x) => Ok(x),
        None => Ok(default),
    };
    let bounds = toolcal::calibration::pipeline::Bounds {
        position_mm: positive("--max-change-mm", max_change_mm, cell.bounds.position_mm)?,
        angle_deg: positive("--max-change-deg", max_change_deg, cell.bounds.angle_deg)?,
    };
    Ok((bounds, cell.envelope))
}

/// The exit of a push: the write-back's.
pub(crate) fn push_outcome(wb: &toolcal::service::writeback::WriteBackReport) -> Outcome {
    match wb.exit_code() {
        0 => Outcome::Success,
        3 => Outcome::OutOfBounds,
        c => Outcome::Code(c),
    }
}

pub(crate) fn outcome_of(r: &Report) -> Outcome {
    match &r.write_back {
        Some(wb) => push_outcome(wb),
        None if r.within_bounds => Outcome::Success,
        None => Outcome::OutOfBounds,
    }
}

pub(crate) fn run_calibrate(args: &CalibrateArgs, ctx: &Context) -> Result<Outcome, Failure> {
    let req = args.request(true)?;
    let report = super::runtime()?.block_on(session::run(req, ctx))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report).map_err(anyhow::Error::from)?);
    } else {
        print_report(&report);
        if let Some(a) = &report.audit_file {
            println!("  audit log: {a}");
        }
        if let Some(h) = &report.report_file {
            println!("  report: {h}");
        }
    }
    Ok(outcome_of(&report))
}

#[derive(Debug, Args)]
pub(crate) struct IdentifyArgs {
    /// FRAMES.json: {"measured": {"rotation": [[..],[..],[..]], "position": [x,y,z]}, "nominal": {…}}, mm.
    frames: PathBuf,
    #[command(flatten)]
    method: MethodArgs,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run_identify(args: &IdentifyArgs) -> Result<Outcome, Failure> {
    let path = args.frames.display().to_string();
    let text = read_text(&args.frames)?;
    let problem = IdentifyProblem::from_frames_json(&text).input(|| format!("reading {path}"))?;
    let method = args.method.method()?;
    let (error, report) = match &method {
        Method::Lm => {
            let r = identify::solve_lm(&problem).input(|| format!("identifying {path}"))?;
            (
                r.error,
                json!({"iterations": r.iterations, "residual_position_mm": r.residual_position_mm, "residual_rotation_rad": r.residual_rotation_rad, "orthonormality": r.orthonormality, "note": "rotations projected onto SO(3) (nearest rotation) before solving"}),
            )
        }
        Method::Linear(ls) => {
            let r = identify::solve_linear(&problem, ls).input(|| format!("identifying {path}"))?;
            (
                r.error,
                json!({"rmse_trace": r.rmse_trace, "iterations": r.rmse_trace.len() - 1, "condition_raw": r.condition_raw, "condition_normalized": r.condition_normalized, "jacobian": r.jacobian, "orthonormality": r.orthonormality}),
            )
        }
        Method::Ga(gs) => {
            let progress = std::io::stderr().is_terminal() && !args.json;
            let total = gs.ga.generations;
            let r = identify::solve_ga(&problem, gs, |run, g| {
                if progress && (g.generation % 10 == 0 || g.generation == total) {
                    eprint!(
                        "\rGA run {} [{:<40}] {}/{} best {:.8e}",
                        run + 1,
                        "#".repeat(g.generation * 40 / total.max(1)),
                        g.generation,
                        total,
                        g.best
                    );
                }
            })
            .input(|| format!("identifying {path}"))?;
            if progress {
                eprintln!();
            }
            let traces: Vec<Vec<[f64; 2]>> =
                r.runs.iter().map(|x| x.trace.iter().map(|t| [t.best, t.mean]).collect()).collect();
            (
                r.error,
                json!({"fitness": r.fitness, "fitness_of_mean": r.fitness_of_mean, "norm": r.norm, "searched": r.searched, "weights": [gs.weights.0, gs.weights.1], "seed": gs.ga.seed, "population": gs.ga.population, "generations": gs.ga.generations, "runs": gs.runs, "trace_best_mean": traces}),
            )
        }
    };
    let cal = identify::calibrated_frame(&problem, &error);
    if args.json {
        let v = json!({
            "file": path,
            "method": method.name(),
            "tool_error": error_json(&error),
            "calibrated": {"rotation": toolcal::math::matrix3_rows(&cal.rotation), "position": xyz(&cal.position)},
            "report": report,
        });
        println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
    } else {
        let [x, y, z] = error.position_mm;
        let [a, b, c] = error.angles_rad.map(f64::to_degrees);
        println!("identification ({}) of {path}", method.name());
        println!("  Δx {x:+.9} mm  Δy {y:+.9} mm  Δz {z:+.9} mm");
        println!("  δx {a:+.8}°  δy {b:+.8}°  δz {c:+.8}°");
        println!("  calibrated rotation {:?}", toolcal::math::matrix3_rows(&cal.rotation));
        println!("  calibrated position {:?} mm", xyz(&cal.position));
        // The solver's own figures in words; everything is in --json.
        let n = |k: &str| report[k].as_f64().map_or("?".to_string(), |v| format!("{v:.6e}"));
        match &method {
            Method::Lm => println!(
                "  LM: {} iterations, residual {} mm / {} rad (rotations projected onto SO(3) first)",
                report["iterations"],
                n("residual_position_mm"),
                n("residual_rotation_rad")
            ),
            Method::Linear(_) => println!(
                "  linear: {} iterations, final RMSE {}, Jacobian condition {} raw / {} normalised",
                report["iterations"],
                report["rmse_trace"]
                    .as_array()
                    .and_then(|t| t.last())
                    .and_then(|v| v.as_f64())
                    .map_or("?".into(), |v| format!("{v:.6e}")),
                n("condition_raw"),
                n("condition_normalized")
            ),
            Method::Ga(gs) => println!(
                "  GA: fitness {} (of the mean of {} run(s): {}), {}, seed {}, population {}, {} generations",
                // One best fitness per run (Eq. 4.30).
                report["fitness"]
                    .as_array()
                    .map(|a| a
                        .iter()
                        .filter_map(serde_json::Value::as_f64)
                        .map(|v| format!("{v:.6e}"))
                        .collect::<Vec<_>>()
                        .join(", "))
                    .filter(|t| !t.is_empty())
                    .unwrap_or_else(|| "?".into()),
                gs.runs,
                n("fitness_of_mean"),
                report["norm"].as_str().unwrap_or("?"),
                gs.ga.seed,
                gs.ga.population,
                gs.ga.generations
            ),
        }
    }
    Ok(Outcome::Success)
}

#[derive(Debug, Args)]
pub(crate) struct PivotArgs {
    /// Pose file: X,Y,Z,EZ,EY,EX or x,y,z,q1,q2,q3,q4 per line, optional tag tcp|z|x.
    poses: PathBuf,
    /// The tooldata the TCP is taught for: the result is pushed or exported
    /// only into it (`push`, `export`), like a calibration's.
    #[arg(long)]
    tool: Option<String>,
    /// The tool's nominal tooldata (a RAPID literal): its load and robhold
    /// go into an exported module, and the change is measured from it.
    #[arg(long, value_name = "LITERAL")]
    nominal: Option<String>,
    /// Print one JSON object (a result `push` and `export` accept).
    #[arg(long)]
    json: bool,
}

pub(crate) fn run_pivot(args: &PivotArgs) -> Result<Outcome, Failure> {
    use sha2::Digest as _;
    let path = args.poses.display().to_string();
    let text = read_text(&args.poses)?;
    if let Some(t) = &args.tool {
        toolcal::service::gate::check_name("tool", t)
            .map_err(|r| Failure::Refused(r.cause(), anyhow::anyhow!(r)))?;
    }
    let nominal = match &args.nominal {
        Some(n) => Some(ToolData::parse(n).input(|| format!("--nominal {n:?}"))?),
        None => None,
    };
    let poses = pivot::parse_poses(&text).input(|| format!("reading poses from {path}"))?;
    let r = pivot::solve_pivot(&poses).input(|| format!("solving the TCP from {path}"))?;
    let rot = r
        .tool_rotation
        .map(|q| AbbQuaternion::from_unit_quat(&toolcal::math::UnitQuat::from_rotation_matrix(&q)).0);
    let mut report = toolcal::service::result::PivotReport {
        format: toolcal::service::result::PIVOT_FORMAT.into(),
        toolcal_version: env!("CARGO_PKG_VERSION").into(),
        tool_name: args.tool.clone(),
        file: path.clone(),
        poses_digest: format!("sha256:{:x}", sha2::Sha256::digest(text.as_bytes())),
        tcp_in_flange: xyz(&r.tcp_in_flange),
        tcp_stddev_mm: r.tcp_stddev_mm,
        point_in_base: [r.point_in_base.x, r.point_in_base.y, r.point_in_base.z],
        max_error_mm: r.max_error_mm,
        min_error_mm: r.min_error_mm,
        mean_error_mm: r.mean_error_mm,
        errors_mm: r.errors_mm.clone(),
        orientation_spread_deg: r.orientation_spread_deg,
        tool_rotation: rot,
        nominal_tooldata: nominal.map(|n| n.to_string()),
        tooldata: None,
        warnings: r.warnings.clone(),
        controller: None,
        write_back: None,
        timings_ms: Vec::new(),
        audit_file: None,
        report_file: None,
        log_error: None,
    };
    if nominal.is_some() {
        let result = toolcal::service::ToolResult::Pivot(Box::new(report.clone()));
        report.tooldata = Some(result.module_tooldata(&path)?.0.to_string());
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report).map_err(anyhow::Error::from)?);
    } else {
        let t = r.tcp_in_flange;
        println!("TCP from {} poses in {path}", r.errors_mm.len());
        println!(
            "  tframe.trans {:.4} {:.4} {:.4} mm (1σ {:.4} {:.4} {:.4})",
            t.x, t.y, t.z, r.tcp_stddev_mm[0], r.tcp_stddev_mm[1], r.tcp_stddev_mm[2]
        );
        match rot {
            Some(q) => println!("  tframe.rot   [{:.6},{:.6},{:.6},{:.6}]", q[0], q[1], q[2], q[3]),
            None => println!("  tframe.rot   not taught (no z/x poses): a push keeps the tool's own"),
        }
        println!(
            "  max error {:.4} mm, min {:.4} mm, mean {:.4} mm; orientation spread {:.1}°",
            r.max_error_mm, r.min_error_mm, r.mean_error_mm, r.orientation_spread_deg
        );
        if let Some(t) = &report.tooldata {
            println!("  tooldata     {t}");
        }
        for w in &r.warnings {
            println!("  warning: {w}");
        }
    }
    Ok(Outcome::Success)
}

#[derive(Debug, Args)]
pub(crate) struct SelfCalArgs {
    /// Number of simulated target pairs.
    #[arg(long, default_value_t = 100)]
    pairs: usize,
    /// Seed of the simulated robot orientations and targets.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run_selfcal(args: &SelfCalArgs) -> Result<Outcome, Failure> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(args.seed);
    // The thesis' tool (Appendix E) and a camera offset link (Fig. 4-4).
    let j = selfcal::extension_jacobian(&Vector3::new(0.0, 0.0, 370.5), &Vector3::new(80.0, 0.0, -150.0));
    let pairs: Vec<selfcal::TargetPair> = (0..args.pairs.max(1))
        .map(|_| {
            let mut r = || {
                toolcal::math::rotation_from_euler_zyx_deg(
                    rng.gen_range(-180.0..180.0),
                    rng.gen_range(-89.0..89.0),
                    rng.gen_range(-180.0..180.0),
                )
            };
            let (r_i, r_j) = (r(), r());
            let x_i = Vector3::new(
                rng.gen_range(800.0..1400.0),
                rng.gen_range(-400.0..400.0),
                rng.gen_range(300.0..900.0),
            );
            let x_j = Vector3::new(
                rng.gen_range(800.0..1400.0),
                rng.gen_range(-400.0..400.0),
                rng.gen_range(300.0..900.0),
            );
            selfcal::TargetPair { x_i, x_j, r_i, r_j }
        })
        .collect();
    let r = selfcal::analyze(&pairs, &j);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r).map_err(anyhow::Error::from)?);
    } else {
        println!(
            "self-calibration (thesis §4.4, Eq. 4.38-4.50): {} measurements, {} unknowns",
            r.rows, r.unknowns
        );
        println!(
            "  rank(GᵀG) = {} (bound {}): {} of {} parameters cannot be identified",
            r.rank,
            r.rank_bound,
            r.unknowns - r.rank,
            r.unknowns
        );
        let sv: Vec<String> = r.singular_values.iter().map(|s| format!("{s:.3e}")).collect();
        println!("  singular values: {}", sv.join(" "));
    }
    Ok(Outcome::Success)
}

#[derive(Debug, Args)]
pub(crate) struct RegisterArgs {
    /// Measurement sets of the same tool at different robot poses, each with
    /// `[robot] flange_pose` in its measurement.toml.
    #[arg(required = true, num_args = 1..)]
    dirs: Vec<PathBuf>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Vision-to-base registration from several robot poses (thesis Eq. 3.15):
/// one `base_from_vision` per pose, their least-squares mean, how far each
/// disagrees (a test of the assumption that the robot itself is
/// calibrated), and the TCP in base at each pose.
pub(crate) fn run_register(args: &RegisterArgs, ctx: &Context) -> Result<Outcome, Failure> {
    use toolcal::calibration::registration::{register, PosePair};
    let mut pairs = Vec::new();
    let mut rows = Vec::new();
    let rt = super::runtime()?;
    for dir in &args.dirs {
        // One library session per pose, not recorded (register records nothing).
        let r =
            rt.block_on(session::run(SessionRequest::offline(MeasurementSource::Dir(dir.clone())), ctx))?;
        let flange = r.flange_pose.map(|p| p.to_iso()).ok_or_else(|| {
            Failure::Input(anyhow!(
                "{}: no flange pose ([robot] flange_pose in measurement.toml)",
                dir.display()
            ))
        })?;
        let vision_from_flange = r.vision_from_flange.to_iso();
        let flange_from_tool =
            r.calibrated().ok().and_then(|t| t.tframe.to_iso()).ok_or_else(|| {
                Failure::Other(anyhow!("{}: the calibrated tframe is unusable", dir.display()))
            })?;
        pairs.push(PosePair { base_from_flange: flange, vision_from_flange });
        rows.push((dir.display().to_string(), flange, flange_from_tool, r.tool_error));
    }
    let reg = register(&pairs);
    let per_pose: Vec<Value> = rows
        .iter()
        .enumerate()
        .map(|(k, (dir, flange, flange_from_tool, tool_error))| {
            let tcp = flange * flange_from_tool;
            json!({
                "dir": dir,
                "flange_pose": PoseXyzEulerDeg::from_iso(flange),
                "tcp_in_base": xyz(&tcp.translation.vector),
                "translation_deviation_mm": reg.translation_deviation_mm[k],
                "rotation_deviation_deg": reg.rotation_deviation_deg[k],
                "tool_error": tool_error,
            })
        })
        .collect();
    if args.json {
        let v = json!({"base_from_vision": iso_json(&reg.base_from_vision), "poses": per_pose});
        println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
    } else {
        let t = reg.base_from_vision.translation.vector;
        println!("vision-to-base registration from {} pose(s)", rows.len());
        println!("  base_from_vision: translation {:.3} {:.3} {:.3} mm", t.x, t.y, t.z);
        for (k, (dir, _, _, _)) in rows.iter().enumerate() {
            let p = &per_pose[k]["tcp_in_base"];
            println!(
                "  {dir}: deviation {:.3} mm, {:.4}°; TCP in base {:.3} {:.3} {:.3} mm",
                reg.translation_deviation_mm[k],
                reg.rotation_deviation_deg[k],
                p[0].as_f64().unwrap_or(0.0),
                p[1].as_f64().unwrap_or(0.0),
                p[2].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(Outcome::Success)
}
