//! One session, end to end (async shell): record → load → read the cell →
//! calibrate (on a blocking thread) → report → write back → export → log
//! out → finish the log and the HTML report.
//!
//! The order is the safety argument: the log is created before anything
//! else, so a session that cannot be recorded touches no controller; the
//! backup is recorded before the write; the client logs out on every path.

use super::logcapture::Captures;
use super::measurement::MeasurementSet;
use super::method::MethodChoice;
use super::record::{LogSink, SessionLog};
use super::report::{ControllerReport, Report};
use super::result::ToolResult;
use super::writeback::{self, WriteBackPolicy, WriteTarget};
use super::SessionError;
use crate::audit::Durability;
use crate::calibration::pipeline::Bounds;
use crate::calibration::{calibrate, CalibrationSettings};
use crate::math::{Iso3, PoseXyzEulerDeg};
use crate::rapid::{Record as _, ToolData};
use crate::rws::client::{ClientOptions, Credentials, RwsClient};
use crate::rws::wire::Coordinate;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;
use tracing::Instrument as _;

/// What every session shares: the log-capture registry.
#[derive(Debug, Clone, Default)]
pub struct Context {
    /// Captures of `tracing` events per session.
    pub captures: Captures,
    /// The settlements of sessions cancelled mid-way ([`super::guard`]).
    pub aborts: super::guard::Aborts,
}

/// Where the measurement comes from.
#[derive(Debug, Clone)]
pub enum MeasurementSource {
    /// A measurement-set directory on disk.
    Dir(PathBuf),
    /// Named bytes (a session log's attachments, an upload, the virtual cell).
    Files {
        /// A label for messages (`virtual cell`, the log's path).
        source: String,
        /// `(name, bytes)`.
        files: Vec<(String, Vec<u8>)>,
    },
}

/// Where the nominal tooldata comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum NominalSource {
    /// The controller's current value when a controller is given, else
    /// `[tool] nominal` of `measurement.toml`.
    Auto,
    /// A RAPID literal.
    Literal(String),
    /// A tooldata declared in a module's text.
    Module {
        /// The module's path, for messages.
        path: String,
        /// Its text.
        text: String,
    },
}

/// A controller to talk to.
#[derive(Debug, Clone)]
pub struct ControllerTarget {
    /// Base URL (`http://192.168.125.1`, `https://…` for RWS 2.0).
    pub url: String,
    /// Dialect, timeout, trusted certificate.
    pub options: ClientOptions,
    /// From the environment or a config file; never logged.
    pub credentials: Credentials,
}

impl ControllerTarget {
    /// Connect (no request is sent yet).
    ///
    /// # Errors
    /// The URL or the certificate is unusable.
    pub fn client(&self) -> Result<RwsClient, SessionError> {
        RwsClient::with_options(&self.url, self.credentials.clone(), self.options.clone()).map_err(|e| {
            SessionError::Controller { context: format!("connecting to {}", self.url), error: Box::new(e) }
        })
    }

    fn rws(&self) -> &'static str {
        self.options.dialect.version()
    }
}

/// Where and how the session is recorded.
#[derive(Debug, Clone)]
pub struct AuditOptions {
    /// Directory of the session logs.
    pub dir: PathBuf,
    /// Per-step durability (sessions that write to a robot use `Disk`).
    pub durability: Durability,
    /// The command, for the log's metadata.
    pub command: String,
    /// Write the HTML report beside the log.
    pub html: bool,
}

/// A RAPID module to write with the session's result.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// The module file.
    pub path: PathBuf,
    /// Overwrite it.
    pub force: bool,
}

/// One calibration session.
#[derive(Debug, Clone)]
pub struct SessionRequest {
    /// The measurement set.
    pub measurement: MeasurementSource,
    /// The nominal tooldata.
    pub nominal: NominalSource,
    /// The flange pose while digitizing; `None`: the controller's, else `[robot] flange_pose`.
    pub flange_pose: Option<Iso3>,
    /// The controller (flange pose, current tooldata, write-back).
    pub controller: Option<ControllerTarget>,
    /// The tooldata's name (default `[tool] name`).
    pub tool: Option<String>,
    /// RAPID task.
    pub task: String,
    /// The module that declares the tool (default: search the task).
    pub module: Option<String>,
    /// Identification method.
    pub method: MethodChoice,
    /// Ignore the tip digitizations.
    pub no_tip: bool,
    /// Stray-point rejection (`none`, `huber[:K]`, `tukey[:C]`), over `measurement.toml`'s.
    pub robust: Option<String>,
    /// The bounds that flag the result (`within_bounds`): the caller's
    /// policy (the cell's, the command line's). When given, a measurement
    /// set's own `[bounds]` are data and are not applied (a note says so
    /// when they differ).
    pub bounds: Option<Bounds>,
    /// Write the result back to the controller (needs `controller` and `tool`).
    pub write_back: Option<WriteBackPolicy>,
    /// Record the session (`None`: no log, e.g. `register`'s inner sessions).
    pub audit: Option<AuditOptions>,
    /// Write the result as a RAPID module too.
    pub export: Option<ExportOptions>,
    /// Told of each write-back stage (the service's state database).
    pub stage_hook: Option<writeback::StageHook>,
}

impl SessionRequest {
    /// An offline calibration of `measurement` with the defaults.
    #[must_use]
    pub fn offline(measurement: MeasurementSource) -> Self {
        Self {
            measurement,
            nominal: NominalSource::Auto,
            flange_pose: None,
            controller: None,
            tool: None,
            task: "T_ROB1".into(),
            module: None,
            method: MethodChoice::default(),
            no_tip: false,
            robust: None,
            bounds: None,
            write_back: None,
            audit: None,
            export: None,
            stage_hook: None,
        }
    }
}

/// A session that stopped, with what it left behind.
#[derive(Debug)]
pub struct SessionFailure {
    /// Why.
    pub error: SessionError,
    /// The session log, when one was written.
    pub audit_file: Option<PathBuf>,
    /// The HTML page of a refused calibration (the reason, the points and
    /// their residuals), when the session asked for HTML.
    pub report_file: Option<PathBuf>,
}

impl std::fmt::Display for SessionFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.error)
    }
}

impl From<SessionError> for SessionFailure {
    fn from(error: SessionError) -> Self {
        Self { error, audit_file: None, report_file: None }
    }
}

/// Now, ISO 8601 UTC.
#[must_use]
pub fn now_utc() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    crate::rapid::export::utc_from_unix(secs)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// What a session read from the controller.
struct CellReading {
    report: ControllerReport,
    base_from_flange: Iso3,
    tooldata: String,
}

async fn read_cell(
    client: &RwsClient,
    t: &ControllerTarget,
    task: &str,
    module: Option<&str>,
    tool: &str,
) -> Result<CellReading, SessionError> {
    let ctx = |what: &str| {
        let what = what.to_string();
        let url = t.url.clone();
        move |source| SessionError::Controller {
            context: format!("reading {what} from {url}"),
            error: Box::new(source),
        }
    };
    let system = client.system().await.map_err(|e| {
        if crate::rws::error::not_rws(&e) {
            SessionError::Controller {
                context: format!("{} does not answer as an ABB Robot Web Services controller", t.url),
                error: Box::new(e),
            }
        } else {
            ctx("the system identity")(e)
        }
    })?;
    let opmode = client.opmode().await.map_err(ctx("the operating mode"))?;
    let pose = client
        .robtarget("ROB_1", "tool0", "wobj0", Coordinate::Base)
        .await
        .map_err(ctx("the flange pose"))?;
    let tooldata = client.symbol_value(task, module, tool).await.map_err(ctx(&format!("{task}/{tool}")))?;
    let mut identity = BTreeMap::new();
    for k in ["name", "rwversion", "rwversionname", "sysid"] {
        if let Some(v) = system.field(k) {
            identity.insert(k.to_string(), v.to_string());
        }
    }
    identity.insert("opmode".into(), opmode);
    identity.insert("task".into(), task.into());
    identity.insert("tool".into(), tool.into());
    tracing::info!(url = %t.url, tool, "read the flange pose and the current tooldata from the controller");
    Ok(CellReading {
        report: ControllerReport {
            url: t.url.clone(),
            rws: t.rws().into(),
            identity,
            read: vec![
                "flange pose (robtarget tool0, wobj0, Base)".into(),
                format!("{task}/{tool} (current value, the nominal)"),
            ],
        },
        base_from_flange: pose.to_iso(),
        tooldata,
    })
}

fn nominal_from_module(path: &str, text: &str, tool: &str) -> Result<ToolData, SessionError> {
    let m = crate::rapid::module::parse_module(text)
        .map_err(|e| SessionError::Input(format!("parsing {path}: {e}")))?;
    let d = m
        .find(tool)
        .ok_or_else(|| SessionError::Input(format!("{path}: no data named {tool} in module {}", m.name)))?;
    if !d.type_name.eq_ignore_ascii_case("tooldata") {
        return Err(SessionError::Input(format!(
            "{path}:{}: {tool} is a {}, not a tooldata",
            d.line, d.type_name
        )));
    }
    let v = d.value.as_ref().ok_or_else(|| {
        SessionError::Input(format!(
            "{path}:{}: {tool}: {}",
            d.line,
            d.value_error.clone().unwrap_or_else(|| "no value".into())
        ))
    })?;
    ToolData::from_value(v, tool).map_err(|e| SessionError::Input(format!("{path}:{}: {e}", d.line)))
}

/// Run one calibration session.
///
/// An offline calibration of the virtual cell's recorded set (no
/// controller, no log):
///
/// ```
/// use toolcal::service::session::{self, MeasurementSource, SessionRequest};
/// use toolcal::service::Context;
/// let dir = format!("{}/fixtures/virtual-cell", env!("CARGO_MANIFEST_DIR"));
/// let req = SessionRequest::offline(MeasurementSource::Dir(dir.into()));
/// let rt = tokio::runtime::Runtime::new().unwrap();
/// let report = rt.block_on(session::run(req, &Context::default())).unwrap();
/// assert_eq!(report.tool_name.as_deref(), Some("tRivetGun"));
/// assert!(report.within_bounds && report.write_back.is_none());
/// // Each observable error has its 1σ (Δx here, mm).
/// assert!(report.stddev.dx_mm.is_some_and(|s| s > 0.0 && s < 0.5));
/// ```
///
/// # Errors
/// [`SessionFailure`]: input refused, calibration refused, controller
/// unreachable, the log cannot be written — with the log's path when one
/// was written. A write-back that did not verify is *not* an error: the
/// report's `write_back` says what the controller holds.
pub async fn run(req: SessionRequest, ctx: &Context) -> Result<Report, SessionFailure> {
    let capture = ctx.captures.open();
    let span = capture.span();
    run_inner(req, capture, ctx.aborts.clone()).instrument(span).await
}

async fn run_inner(
    req: SessionRequest,
    capture: super::logcapture::Capture,
    aborts: super::guard::Aborts,
) -> Result<Report, SessionFailure> {
    let t0 = Instant::now();
    let mut timings: Vec<(String, f64)> = Vec::new();
    let label = match &req.measurement {
        MeasurementSource::Dir(d) => {
            d.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "session".into())
        }
        MeasurementSource::Files { .. } => req.tool.clone().unwrap_or_else(|| "session".into()),
    };
    // The log first: a session that cannot be recorded touches nothing.
    let mut log = match &req.audit {
        Some(a) => {
            let durability = if req.write_back.is_some() { Durability::Disk } else { a.durability };
            Some(
                SessionLog::start(&a.dir, &label, durability, &a.command, Some(capture))
                    .map_err(SessionError::from)?,
            )
        }
        None => None,
    };
    let mut t = Instant::now();
    // Cancelled at any await from here, the guard settles the controller.
    let mut side = match &req.controller {
        Some(c) => Some(ControllerSide::open(c, &req.task, req.module.as_deref(), aborts)?),
        None => None,
    };
    let mut refused_set = None;
    let result =
        session_body(&req, log.as_mut(), side.as_ref(), &mut timings, &mut t, &mut refused_set).await;
    // Log out on every path.
    if let Some(side) = side.as_mut() {
        side.close(log.as_mut()).await;
    }
    let Some(mut log) = log else {
        return result.map(|(r, _)| r).map_err(SessionFailure::from);
    };
    let audit_path = log.rec.path().to_path_buf();
    match result {
        Ok((mut report, set)) => {
            let html_path = audit_path.with_extension("html");
            report.audit_file = Some(audit_path.display().to_string());
            let html = req.audit.as_ref().is_some_and(|a| a.html);
            if html {
                report.report_file = Some(html_path.display().to_string());
            }
            report.time("total", ms(t0));
            // Once a controller was written, the report must say what it
            // holds whatever happens to the record: a log that cannot be
            // finished is named, never turned into "nothing was written".
            let wrote =
                report.write_back.as_ref().is_some_and(super::writeback::WriteBackReport::may_have_written);
            let fin = log.attach_report(&report).and_then(|()| log.finish());
            match fin {
                Ok(_) => {}
                Err(e) if wrote => {
                    let why = format!("the session log {} could not be finished: {e}", audit_path.display());
                    tracing::error!("{why}; the controller was written (see the write-back)");
                    report.log_error = Some(why);
                    return Ok(report);
                }
                Err(e) => {
                    return Err(SessionFailure {
                        error: e.into(),
                        audit_file: Some(audit_path.clone()),
                        report_file: None,
                    })
                }
            }
            if html {
                // Rendering the plots and writing the file: off the async threads.
                let (r2, set2, path2) = (report.clone(), set.clone(), html_path.clone());
                let written = tokio::task::spawn_blocking(move || {
                    let page = super::html::render(&r2, Some(&set2));
                    super::files::write_atomic(&path2, page.as_bytes(), true)
                })
                .await
                .unwrap_or_else(|e| {
                    Err(super::files::FileError::Io {
                        what: "rendering",
                        path: html_path.display().to_string(),
                        source: std::io::Error::other(e.to_string()),
                    })
                });
                if let Err(e) = written {
                    if !wrote {
                        return Err(SessionFailure {
                            error: e.into(),
                            audit_file: Some(audit_path.clone()),
                            report_file: None,
                        });
                    }
                    report.report_file = None;
                    report.log_error = Some(format!("the HTML report could not be written: {e}"));
                }
            }
            Ok(report)
        }
        Err(e) => {
            let _ = log.refused(&e.to_string());
            let path = log.finish().ok();
            // A refused calibration gets its page too: the operator looks
            // at the residual plots to see why (docs/OPERATIONS.md).
            let mut report_file = None;
            if let (Some(set), true) = (refused_set, req.audit.as_ref().is_some_and(|a| a.html)) {
                let html_path = audit_path.with_extension("html");
                let tool = req
                    .tool
                    .clone()
                    .or_else(|| set.config.tool.name.clone())
                    .unwrap_or_else(|| "tool".into());
                let (why, p2) = (e.to_string(), html_path.clone());
                let written = tokio::task::spawn_blocking(move || {
                    let page = super::html::render_refused(&tool, &now_utc(), &why, &set);
                    super::files::write_atomic(&p2, page.as_bytes(), true)
                })
                .await;
                match written {
                    Ok(Ok(())) => report_file = Some(html_path),
                    Ok(Err(err)) => tracing::warn!("the refused session's page could not be written: {err}"),
                    Err(err) => tracing::warn!("rendering the refused session's page: {err}"),
                }
            }
            Err(SessionFailure { error: e, audit_file: path.or(Some(audit_path)), report_file })
        }
    }
}

async fn session_body(
    req: &SessionRequest,
    mut log: Option<&mut SessionLog>,
    side: Option<&ControllerSide>,
    timings: &mut Vec<(String, f64)>,
    t: &mut Instant,
    refused_set: &mut Option<MeasurementSet>,
) -> Result<(Report, MeasurementSet), SessionError> {
    let mut lap = |name: &str, t: &mut Instant| {
        timings.push((name.to_string(), ms(*t)));
        *t = Instant::now();
    };
    let set = match &req.measurement {
        MeasurementSource::Dir(dir) => {
            if !dir.is_dir() {
                return Err(SessionError::Input(format!(
                    "{} is not a measurement-set directory",
                    dir.display()
                )));
            }
            MeasurementSet::from_files(&dir.display().to_string(), super::files::dir_lookup(dir), req.no_tip)?
        }
        MeasurementSource::Files { source, files } => {
            let m: BTreeMap<&str, &Vec<u8>> = files.iter().map(|(n, b)| (n.as_str(), b)).collect();
            MeasurementSet::from_files(source, |n| m.get(n).map(|b| Ok((*b).clone())), req.no_tip)?
        }
    };
    for w in &set.warnings {
        tracing::warn!("{w}");
    }
    lap("load", t);
    let tool_name = req.tool.clone().or_else(|| set.config.tool.name.clone());
    // Names go into RWS paths and file names: checked before any request.
    if req.controller.is_some() {
        let refuse =
            |r: super::gate::Refusal| SessionError::Refused { cause: r.cause(), message: r.to_string() };
        if let Some(t) = &tool_name {
            super::gate::check_name("tool", t).map_err(refuse)?;
        }
        super::gate::check_name("task", &req.task).map_err(refuse)?;
        if let Some(m) = &req.module {
            super::gate::check_name("module", m).map_err(refuse)?;
        }
        // A set measured for one tool is written into that tool only.
        if let (Some(_), Some(asked), Some(set_tool)) = (&req.write_back, &req.tool, &set.config.tool.name) {
            if !asked.eq_ignore_ascii_case(set_tool) {
                return Err(SessionError::Refused {
                    cause: super::gate::Cause::OtherTool,
                    message: format!(
                        "{}: the set was measured for {set_tool:?} ([tool] name in measurement.toml), not {asked:?}; \
                         nothing was read or written (calibrate with --tool {set_tool}, or correct the set)",
                        set.source
                    ),
                });
            }
        }
    }
    let client = side.map(|s| &*s.client);
    let cell = match (client, &req.controller) {
        (Some(c), Some(target)) => {
            let tool = tool_name
                .as_deref()
                .ok_or_else(|| SessionError::Usage("a controller session needs --tool NAME".into()))?;
            Some(read_cell(c, target, &req.task, req.module.as_deref(), tool).await?)
        }
        _ => None,
    };
    lap("read_controller", t);
    let nominal = match (&cell, &req.nominal) {
        (_, NominalSource::Literal(s)) => {
            ToolData::parse(s).map_err(|e| SessionError::Input(format!("nominal tooldata {s:?}: {e}")))?
        }
        (_, NominalSource::Module { path, text }) => {
            let tool = tool_name
                .as_deref()
                .ok_or_else(|| SessionError::Usage("--nominal-module needs --tool NAME".into()))?;
            nominal_from_module(path, text, tool)?
        }
        (Some(c), NominalSource::Auto) => ToolData::parse(&c.tooldata)
            .map_err(|e| SessionError::Input(format!("the controller's tooldata {:?}: {e}", c.tooldata)))?,
        (None, NominalSource::Auto) => {
            let text = set.config.tool.nominal.clone().ok_or_else(|| {
                SessionError::Usage(format!(
                    "no nominal tool: pass --nominal-tool LITERAL, --nominal-module FILE --tool NAME, --controller URL \
                     --tool NAME, or set [tool] nominal in {}/measurement.toml",
                    set.source
                ))
            })?;
            ToolData::parse(&text)
                .map_err(|e| SessionError::Input(format!("nominal tooldata {text:?}: {e}")))?
        }
    };
    let flange = match (&cell, req.flange_pose) {
        (Some(c), _) => Some(c.base_from_flange),
        (None, Some(f)) => Some(f),
        (None, None) => set.flange_pose()?,
    };
    let mut settings = CalibrationSettings { method: req.method.to_method()?, ..Default::default() };
    set.apply_settings(&mut settings)?;
    if let Some(r) = &req.robust {
        settings.robust = super::measurement::parse_robust(r)?;
    }
    let mut bounds_note = None;
    if let Some(b) = req.bounds {
        let stated = &set.config.bounds;
        let differs = |v: Option<f64>, applied: f64| v.is_some_and(|v| v != applied);
        if differs(stated.position_mm, b.position_mm) || differs(stated.angle_deg, b.angle_deg) {
            bounds_note = Some(format!(
                "{}/measurement.toml [bounds] ({} mm, {}°) are the set's data, not policy: the bounds applied are \
                 {} mm, {}° (the caller's: the cell configuration's or the command line's, or a replay's recorded)",
                set.source,
                stated.position_mm.unwrap_or(settings.bounds.position_mm),
                stated.angle_deg.unwrap_or(settings.bounds.angle_deg),
                b.position_mm,
                b.angle_deg
            ));
        }
        settings.bounds = b;
    }
    let mut configuration = BTreeMap::new();
    req.method.write_to(&mut configuration);
    configuration.insert("no_tip".into(), req.no_tip.to_string());
    configuration.insert("robust".into(), super::measurement::robust_text(settings.robust));
    configuration.insert("sigma_mm".into(), format!("{:?}", settings.sigma_mm));
    configuration.insert("nominal_tool".into(), nominal.to_string());
    configuration.insert("measurement_dir".into(), set.source.clone());
    if let Some(f) = &flange {
        let p = PoseXyzEulerDeg::from_iso(f);
        let v = [p.xyz_mm[0], p.xyz_mm[1], p.xyz_mm[2], p.ezyx_deg[0], p.ezyx_deg[1], p.ezyx_deg[2]];
        configuration
            .insert("flange_pose".into(), v.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(","));
    }
    if let Some(t) = &tool_name {
        configuration.insert("tool".into(), t.clone());
    }
    configuration.insert("bounds_position_mm".into(), format!("{:?}", settings.bounds.position_mm));
    configuration.insert("bounds_angle_deg".into(), format!("{:?}", settings.bounds.angle_deg));
    if let Some(target) = &req.controller {
        // The nominal and flange pose above are what the controller
        // reported; replay uses them without contacting it.
        configuration.insert("controller".into(), target.url.clone());
    }
    if let Some(l) = log.as_deref_mut() {
        if let (Some(c), Some(cl)) = (&cell, client) {
            l.controller(
                &c.report,
                &cl.take_exchanges(),
                tool_name.as_deref().map(|n| (n, c.tooldata.as_str())),
            )?;
        }
        let source = cell
            .as_ref()
            .map_or_else(|| "measurement set / command line".to_string(), |c| c.report.url.clone());
        l.inputs(
            &set,
            &configuration,
            &nominal,
            tool_name.as_deref().unwrap_or("tool"),
            flange.as_ref(),
            &source,
        )?;
    }
    lap("record_inputs", t);
    tracing::info!(source = %set.source, method = %req.method.method, "calibration session");
    // The fits and the GA are CPU work: off the async threads. The set is
    // shared, not copied: a 2-million-point scan's points and bytes are
    // ~120 MB.
    let shared = std::sync::Arc::new(set);
    let (set2, nominal2, settings2) = (std::sync::Arc::clone(&shared), nominal, settings.clone());
    let span = tracing::Span::current();
    let calibrated = tokio::task::spawn_blocking(move || {
        let _g = span.enter();
        calibrate(&set2.calibration_input(), &nominal2, &settings2)
    })
    .await;
    // The task has ended and dropped its handle: the set is ours alone.
    let set = std::sync::Arc::try_unwrap(shared).unwrap_or_else(|s| (*s).clone());
    let calibrated =
        calibrated.map_err(|e| SessionError::Input(format!("the calibration task failed: {e}")))?;
    let c = match calibrated {
        Ok(c) => c,
        Err(e) => {
            let error = SessionError::Calibration { source_label: set.source.clone(), error: Box::new(e) };
            *refused_set = Some(set);
            return Err(error);
        }
    };
    lap("calibrate", t);
    let mut report = Report::new(
        &c,
        tool_name.clone(),
        &set.source,
        &set.digest,
        flange.as_ref(),
        settings.bounds,
        configuration,
    );
    report.controller = cell.as_ref().map(|c| c.report.clone());
    report.created_utc = Some(now_utc());
    report.operator = super::record::operator();
    if let Some(n) = bounds_note {
        tracing::warn!("{n}");
        report.warnings.push(n);
    }
    if let Some(l) = log.as_deref_mut() {
        l.calibration(&c, &report, tool_name.as_deref().unwrap_or("tool"), flange.as_ref())?;
    }
    lap("record_result", t);
    if let Some(policy) = &req.write_back {
        let (Some(side), Some(tool)) = (side, tool_name.as_deref()) else {
            return Err(SessionError::Usage("--write-back needs --controller URL and --tool NAME".into()));
        };
        // The write gate's bounds are the caller's policy (the cell's, the
        // command line's), not the measurement set's: a set is data.
        let wt = WriteTarget { task: req.task.clone(), module: req.module.clone(), tool: tool.into() };
        let proposal = super::apply::Proposal {
            calibrated_for: report.tool_name.as_deref(),
            tooldata: c.tooldata,
            position_only: false,
        };
        let (wb, unrecorded) =
            recorded_write_back(side, log.as_deref_mut(), req.stage_hook.clone(), &wt, &proposal, policy)
                .await;
        if unrecorded.is_some() {
            report.log_error = unrecorded;
        }
        report.write_back = Some(wb);
        lap("write_back", t);
    }
    if let Some(e) = &req.export {
        let tool = tool_name.clone().unwrap_or_else(|| "tool".into());
        // The module holds what the controller now holds when the write
        // verified, else the calibrated value.
        let value = match &report.write_back {
            Some(wb) if wb.verified => wb.new.clone().unwrap_or_else(|| report.tooldata.clone()),
            _ => report.tooldata.clone(),
        };
        let exported = module_text(&report, &tool, &value, now_utc()).and_then(|text| {
            super::files::write_atomic(&e.path, text.as_bytes(), e.force)?;
            if let Some(l) = log {
                l.exported(&e.path.display().to_string(), &text, &tool, &value)?;
            }
            Ok(())
        });
        match exported {
            Ok(()) => {}
            // After a write, the report says what the controller holds.
            Err(err)
                if report
                    .write_back
                    .as_ref()
                    .is_some_and(super::writeback::WriteBackReport::may_have_written) =>
            {
                tracing::error!("the module {} could not be exported: {err}", e.path.display());
                report.log_error =
                    Some(format!("the module {} could not be exported: {err}", e.path.display()));
            }
            Err(err) => return Err(err),
        }
        lap("export", t);
    }
    report.timings_ms = std::mem::take(timings);
    Ok((report, set))
}

/// The RAPID module of a report's tool: provenance header, `PERS tooldata`.
///
/// # Errors
/// A value that does not parse, or a module our own parser would not accept.
pub fn module_text(report: &Report, tool: &str, value: &str, when: String) -> Result<String, SessionError> {
    use crate::rapid::module::{check_tools, parse_module, write_tool_module, ToolModule};
    let tooldata =
        ToolData::parse(value).map_err(|e| SessionError::Input(format!("tooldata {value:?}: {e}")))?;
    let prov =
        report.provenance(tool, when).map_err(|e| SessionError::Input(format!("nominal tooldata: {e}")))?;
    let header = crate::rapid::export::header_lines(&prov);
    let mut name = format!("TC_{tool}");
    name.truncate(32);
    let text = write_tool_module(&ToolModule {
        module_name: &name,
        tool_name: tool,
        task_pers: false,
        tool: &tooldata,
        header: &header,
    })
    .map_err(|e| SessionError::Input(e.to_string()))?;
    // Never write what our own parser would not accept.
    let check = parse_module(&text)
        .map_err(|e| SessionError::Input(format!("internal: generated module does not parse: {e}")))?;
    if let Some(p) = check_tools(&check).into_iter().find(|p| p.severity == "error") {
        return Err(SessionError::Input(format!(
            "internal: generated module fails its check: {}",
            p.message
        )));
    }
    Ok(text)
}

/// The controller side of a session, opened and closed the same way by
/// every session that talks to one (`run`, `push`; so `demo`, `soak` and
/// `serve`, which call them): the client, the guard that settles the
/// controller if the session is cancelled at an `.await`, and the
/// write-back's flight the guard reads.
struct ControllerSide {
    client: std::sync::Arc<RwsClient>,
    url: String,
    flight: super::guard::SharedFlight,
    guard: super::guard::AbortGuard,
}

impl ControllerSide {
    fn open(
        target: &ControllerTarget,
        task: &str,
        module: Option<&str>,
        aborts: super::guard::Aborts,
    ) -> Result<Self, SessionError> {
        let client = std::sync::Arc::new(target.client()?);
        let flight = super::guard::SharedFlight::default();
        let guard = super::guard::AbortGuard::new(
            client.clone(),
            target.url.clone(),
            task.to_string(),
            module.map(str::to_string),
            flight.clone(),
            aborts,
        );
        Ok(Self { client, url: target.url.clone(), flight, guard })
    }

    /// Log out on every path (the controller's session pool is small), then
    /// disarm the guard: nothing is left in flight.
    async fn close(&mut self, log: Option<&mut SessionLog>) {
        if let Err(e) = writeback::logout(&self.client).await {
            tracing::warn!(url = %self.url, "logout failed: {e}");
        }
        if let Some(l) = log {
            let _ = l.exchanges(&self.client.take_exchanges());
        }
        self.guard.disarm();
    }
}

/// The one write-back step of every session that writes a controller (a
/// calibration's `--write-back`, a push, `serve`'s approvals): the stages
/// go to the session log, when there is one, and to the guard's flight;
/// the exchanges and the outcome are recorded after it. Returns the
/// outcome, and what could not be recorded once the controller may have
/// been written (named beside the outcome, never instead of it).
async fn recorded_write_back(
    side: &ControllerSide,
    log: Option<&mut SessionLog>,
    hook: Option<writeback::StageHook>,
    target: &WriteTarget,
    proposal: &super::apply::Proposal<'_>,
    policy: &WriteBackPolicy,
) -> (writeback::WriteBackReport, Option<String>) {
    let client = &side.client;
    super::guard::starting(&side.flight, policy);
    let mut no_log = writeback::NoSink;
    let wb = match log {
        Some(l) => {
            let wb = {
                let mut sink = LogSink { log: &mut *l, when: now_utc(), client: Some(client), hook };
                let mut observed = super::guard::Observed { inner: &mut sink, flight: &side.flight };
                writeback::write_back(client, &side.url, target, proposal, policy, &mut observed).await
            };
            super::guard::ended(&side.flight, &wb);
            let recorded =
                l.exchanges(&client.take_exchanges()).and_then(|()| l.step("write_back", &wb.summary()));
            if let Err(e) = recorded {
                tracing::error!("the write-back could not be recorded: {e}");
                let why = format!("the write-back could not be recorded in the session log: {e}");
                return (wb, Some(why));
            }
            wb
        }
        None => {
            let mut observed = super::guard::Observed { inner: &mut no_log, flight: &side.flight };
            let wb = writeback::write_back(client, &side.url, target, proposal, policy, &mut observed).await;
            super::guard::ended(&side.flight, &wb);
            wb
        }
    };
    (wb, None)
}

/// The label a session log's file is named with: a name the gate would
/// refuse names no file.
#[must_use]
pub fn log_label(kind: &str, tool: &str) -> String {
    match super::gate::check_name("tool", tool) {
        Ok(()) => format!("{kind}_{tool}"),
        Err(_) => kind.to_string(),
    }
}

/// A write-back of a finished result (`toolcal push`).
#[derive(Debug, Clone)]
pub struct PushRequest {
    /// The result: a calibration or a pivot TCP.
    pub result: ToolResult,
    /// Its bytes as read (attached to the log).
    pub report_bytes: Vec<u8>,
    /// Where it came from, for messages.
    pub source: String,
    /// The controller.
    pub controller: ControllerTarget,
    /// The tool to write.
    pub target: WriteTarget,
    /// What may be done.
    pub policy: WriteBackPolicy,
    /// The log.
    pub audit: AuditOptions,
    /// Told of each write-back stage.
    pub stage_hook: Option<writeback::StageHook>,
}

/// Push a result onto a controller, recorded in its own session log.
///
/// # Errors
/// The log cannot be written or the client built; a write-back that did
/// not verify is reported in the returned report, not as an error.
pub async fn push(req: PushRequest, ctx: &Context) -> Result<ToolResult, SessionFailure> {
    let capture = ctx.captures.open();
    let span = capture.span();
    async move {
        let t0 = Instant::now();
        let mut log = SessionLog::start(
            &req.audit.dir,
            &log_label("push", &req.target.tool),
            Durability::Disk,
            &req.audit.command,
            Some(capture),
        )
        .map_err(SessionError::from)?;
        let audit_path = log.rec.path().to_path_buf();
        let fail = |e: SessionError| SessionFailure {
            error: e,
            audit_file: Some(audit_path.clone()),
            report_file: None,
        };
        log.rec.attach("result.json", "application/json", &req.report_bytes).map_err(|e| fail(e.into()))?;
        let mut side = ControllerSide::open(
            &req.controller,
            &req.target.task,
            req.target.module.as_deref(),
            ctx.aborts.clone(),
        )
        .map_err(&fail)?;
        let mut report = req.result.clone();
        // A result file is data: an approval it carries is not this push's.
        // Only a push the operator approved (serve's, with the change's
        // digest in its policy) keeps the one its caller set.
        if req.policy.approved.is_none() {
            report.clear_approval();
        }
        let proposal = req
            .result
            .proposal()
            .map_err(|e| fail(SessionError::Input(format!("{}: tooldata: {e}", req.source))))?;
        let (wb, unrecorded) = recorded_write_back(
            &side,
            Some(&mut log),
            req.stage_hook.clone(),
            &req.target,
            &proposal,
            &req.policy,
        )
        .await;
        side.close(Some(&mut log)).await;
        let mut id = BTreeMap::new();
        id.insert("task".into(), req.target.task.clone());
        id.insert("tool".into(), req.target.tool.clone());
        let cr = ControllerReport {
            url: req.controller.url.clone(),
            rws: req.controller.rws().into(),
            identity: id,
            read: vec![format!("{}/{} (current value, the backup)", req.target.task, req.target.tool)],
        };
        // Past the write-back, what the controller holds is the report's
        // first fact: a record that fails is named beside it, never in
        // its place.
        let wrote = wb.may_have_written();
        let html_path = audit_path.with_extension("html");
        report.set_push(
            cr.clone(),
            wb,
            vec![("push".into(), ms(t0))],
            Some(audit_path.display().to_string()),
            req.audit.html.then(|| html_path.display().to_string()),
        );
        if let Some(why) = unrecorded {
            report.set_log_error(why, false);
        }
        let recorded = log
            .rec
            .metadata("controller", {
                let mut m = cr.identity.clone();
                m.insert("url".into(), cr.url.clone());
                m.insert("rws".into(), cr.rws.clone());
                m
            })
            .and_then(|()| log.attach_result(&report))
            .and_then(|()| log.finish().map(|_| ()));
        match recorded {
            Ok(()) => {}
            Err(e) if wrote => {
                let why = format!("the session log {} could not be finished: {e}", audit_path.display());
                tracing::error!("{why}; the controller was written (see the write-back)");
                report.set_log_error(why, false);
                return Ok(report);
            }
            Err(e) => return Err(fail(e.into())),
        }
        if req.audit.html {
            let page = super::html::render_result(&report);
            if let Err(e) = super::files::write_atomic(&html_path, page.as_bytes(), true) {
                if !wrote {
                    return Err(fail(e.into()));
                }
                report.set_log_error(format!("the HTML report could not be written: {e}"), true);
            }
        }
        Ok(report)
    }
    .instrument(span)
    .await
}
