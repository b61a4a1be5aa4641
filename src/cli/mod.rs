//! Command-line definition and dispatch. Results go to stdout, diagnostics
//! to stderr. Exit codes: 0 success, 1 failure, 2 usage, 3 completed but
//! outside the validation bounds, 4 input refused (file, value, line).

mod audit;
mod calibrate;
mod controller;
mod evidence;
mod fit;
mod points;
mod push;
mod rapid;
mod serve;
pub(crate) mod session;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Calibrate robot-mounted tools for ABB robot cells.
#[derive(Debug, Parser)]
#[command(name = "toolcal", version, about, long_about = None)]
pub(crate) struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Fit a plane, circle or cylinder to a digitized point set.
    Fit(fit::FitArgs),
    /// What a point file gives: format, count, units, names, σ, bounding
    /// box, duplicates (check an export before a session).
    Points(points::PointsArgs),
    /// Calibrate a tool from a measurement-set directory.
    Calibrate(calibrate::CalibrateArgs),
    /// Identify the tool error from measured and nominal frames (Table 6-4 style).
    Identify(calibrate::IdentifyArgs),
    /// Vision-to-base registration from measurement sets at several robot poses.
    Register(calibrate::RegisterArgs),
    /// Multi-pose TCP from flange poses with the tip on a fixed point.
    Pivot(calibrate::PivotArgs),
    /// Write the calibrated tooldata as a RAPID module, or update one in place.
    Export(rapid::ExportArgs),
    /// Write a calibration result into a controller's tooldata: validated,
    /// backed up, read back and verified, rolled back on any failure.
    Push(push::PushArgs),
    /// A whole session against the embedded virtual controller: calibrate,
    /// write back, verify, compare with the virtual cell's truth.
    Demo(push::DemoArgs),
    /// RAPID module tools.
    #[command(subcommand)]
    Rapid(rapid::RapidCommand),
    /// Run the virtual IRC5 (RWS 1.0) until interrupted; prints its base URL.
    VirtualController(controller::VcArgs),
    /// Read the flange pose (tool0, Base) from a controller.
    Pose(controller::PoseArgs),
    /// Session audit logs (MCAP).
    #[command(subcommand)]
    Audit(audit::AuditCommand),
    /// The tool-exchange service of one cell: watches the robot's request,
    /// measures, calibrates, writes back with verification, answers; the
    /// operator's page and API. Prints its base URL first.
    Serve(serve::ServeArgs),
    /// The TCP history of the service's sessions, with jumps flagged.
    History(serve::HistoryArgs),
    /// The cell's settings (cell.toml).
    #[command(subcommand)]
    Config(serve::ConfigCommand),
    /// Whole calibrate-and-write-back sessions against virtual controllers
    /// with random faults and cancellations; checks every controller and log.
    Soak(evidence::SoakArgs),
    /// The thesis' chapter 5 simulation studies against the Cramér-Rao
    /// bounds: SVG plots, CSV and RESULTS.md.
    Study(evidence::StudyArgs),
    /// Analyses of the thesis' formulations.
    #[command(subcommand)]
    Analyze(Analyze),
}

#[derive(Debug, Subcommand)]
enum Analyze {
    /// Rank of the self-calibration formulation (thesis §4.4, Eq. 4.50).
    SelfCalibration(calibrate::SelfCalArgs),
}

/// How a command ended when it did not succeed.
#[derive(Debug)]
pub(crate) enum Failure {
    /// The input was refused (bad file, value, geometry): exit 4.
    Input(anyhow::Error),
    /// A setting or argument is invalid: exit 2.
    Usage(anyhow::Error),
    /// A quality gate refused the data (χ², stray points, counts, units): exit 8.
    Quality(anyhow::Error),
    /// The write gate refused before anything was sent or written: exit 5
    /// (3 when the cause is the bounds).
    Refused(toolcal::service::gate::Cause, anyhow::Error),
    /// Anything else: exit 1.
    Other(anyhow::Error),
}

impl From<anyhow::Error> for Failure {
    fn from(e: anyhow::Error) -> Self {
        Failure::Other(e)
    }
}

/// Mark an error as an input problem.
pub(crate) trait InputContext<T> {
    /// Convert to [`Failure::Input`] with a context line.
    fn input<C: std::fmt::Display + Send + Sync + 'static>(
        self,
        context: impl FnOnce() -> C,
    ) -> Result<T, Failure>;
}

impl<T, E: Into<anyhow::Error>> InputContext<T> for Result<T, E> {
    fn input<C: std::fmt::Display + Send + Sync + 'static>(
        self,
        context: impl FnOnce() -> C,
    ) -> Result<T, Failure> {
        self.map_err(|e| Failure::Input(e.into().context(context())))
    }
}

impl From<toolcal::service::SessionError> for Failure {
    fn from(e: toolcal::service::SessionError) -> Self {
        use toolcal::service::SessionError as E;
        match e {
            E::Calibration { ref error, .. }
                if matches!(**error, toolcal::calibration::pipeline::CalibrationError::Quality { .. }) =>
            {
                Failure::Quality(anyhow::Error::new(e))
            }
            E::Usage(_) => Failure::Usage(anyhow::Error::new(e)),
            E::Refused { cause, .. } => Failure::Refused(cause, anyhow::Error::new(e)),
            E::Input(_) | E::Calibration { .. } | E::Controller { .. } => {
                Failure::Input(anyhow::Error::new(e))
            }
            _ => Failure::Other(anyhow::Error::new(e)),
        }
    }
}

impl From<toolcal::service::SessionFailure> for Failure {
    fn from(f: toolcal::service::SessionFailure) -> Self {
        if let Some(p) = &f.audit_file {
            eprintln!("audit log: {}", p.display());
        }
        if let Some(p) = &f.report_file {
            eprintln!("report (why it was refused: the points and their residuals): {}", p.display());
        }
        f.error.into()
    }
}

/// What a successful command reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Outcome {
    /// Exit 0.
    Success,
    /// Completed, but the result is outside the validation bounds: exit 3.
    OutOfBounds,
    /// A write-back that did not end verified: its own code (5, 6, 7; `docs/cli.md`).
    Code(u8),
}

/// A runtime for the async library calls (the CLI is a thin caller).
pub(crate) fn runtime() -> Result<tokio::runtime::Runtime, Failure> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Failure::Other(anyhow::anyhow!(e)))
}

pub(crate) fn main(ctx: toolcal::service::Context) -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Fit(args) => fit::run(&args),
        Command::Points(args) => points::run(&args),
        Command::Calibrate(args) => calibrate::run_calibrate(&args, &ctx),
        Command::Identify(args) => calibrate::run_identify(&args),
        Command::Pivot(args) => calibrate::run_pivot(&args),
        Command::Register(args) => calibrate::run_register(&args, &ctx),
        Command::Analyze(Analyze::SelfCalibration(args)) => calibrate::run_selfcal(&args),
        Command::Export(args) => rapid::run_export(&args, &ctx),
        Command::Push(args) => push::run_push(&args, &ctx),
        Command::Demo(args) => push::run_demo(&args, &ctx),
        Command::Audit(cmd) => audit::run(&cmd, &ctx),
        Command::VirtualController(args) => controller::run_vc(&args),
        Command::Pose(args) => controller::run_pose(&args),
        Command::Rapid(cmd) => rapid::run_rapid(&cmd),
        Command::Serve(args) => serve::run_serve(&args, &ctx),
        Command::History(args) => serve::run_history(&args),
        Command::Config(cmd) => serve::run_config(&cmd),
        Command::Soak(args) => evidence::run_soak(&args),
        Command::Study(args) => evidence::run_study(&args),
    };
    match result {
        Ok(Outcome::Success) => ExitCode::SUCCESS,
        Ok(Outcome::OutOfBounds) => ExitCode::from(3),
        Ok(Outcome::Code(c)) => ExitCode::from(c),
        Err(f) => {
            let (code, e) = match f {
                Failure::Input(e) => (4, e),
                Failure::Usage(e) => (2, e),
                Failure::Quality(e) => (8, e),
                Failure::Refused(toolcal::service::gate::Cause::OutOfBounds, e) => (3, e),
                Failure::Refused(_, e) => (5, e),
                Failure::Other(e) => (1, e),
            };
            eprintln!("error: {e:#}");
            ExitCode::from(code)
        }
    }
}

/// Read a text file, as an input error naming the path.
pub(crate) fn read_text(path: &std::path::Path) -> Result<String, Failure> {
    std::fs::read_to_string(path).input(|| format!("reading {}", path.display()))
}

/// A RAPID module file's text, UTF-8 or Latin-1 (an IRC5's files are).
pub(crate) fn read_module_text(path: &std::path::Path) -> Result<String, Failure> {
    let bytes = std::fs::read(path).input(|| format!("reading {}", path.display()))?;
    Ok(toolcal::rapid::module::decode_module(&bytes).0)
}

/// `[x, y, z]` for JSON.
pub(crate) fn xyz(v: &nalgebra::Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}
