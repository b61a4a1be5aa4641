//! `toolcal serve`, `toolcal history`, `toolcal config check`: arguments →
//! [`toolcal::serve`] → print.

use super::{runtime, Failure, Outcome};
use anyhow::anyhow;
use clap::{Args, Subcommand, ValueEnum};
use serde_json::json;
use std::path::{Path, PathBuf};
use toolcal::serve::config::{CellConfig, OutOfBounds};
use toolcal::serve::page::history;
use toolcal::serve::state::{SessionRow, Store};

#[derive(Debug, Clone, Copy, ValueEnum)]
enum OobPolicy {
    Hold,
    Refuse,
}

/// Options of `serve` (each has a `cell.toml` key; the command line wins).
#[derive(Debug, Args)]
pub(crate) struct ServeArgs {
    /// The cell's settings (`docs/OPERATIONS.md`); options below override it.
    #[arg(long, value_name = "cell.toml")]
    config: Option<PathBuf>,
    /// Controller base URL [controller.url]. Credentials: TOOLCAL_RWS_USER /
    /// TOOLCAL_RWS_PASSWORD or [controller] credentials_file, never here.
    #[arg(long)]
    controller: Option<String>,
    /// The tooldata to calibrate [tool.name]; repeated, the tools the
    /// robot may name in tcTool [[tools]] (each keeps its [[tools]] bounds).
    #[arg(long)]
    tool: Vec<String>,
    /// RAPID task [tool.task].
    #[arg(long)]
    task: Option<String>,
    /// The module that declares the tool [tool.module].
    #[arg(long)]
    module: Option<String>,
    /// The digitizer's inbox [inbox.dir].
    #[arg(long)]
    inbox: Option<PathBuf>,
    /// The state directory (SQLite journal, session logs) [state.dir].
    #[arg(long)]
    state: Option<PathBuf>,
    /// API address [http.listen]; off loopback a token is required.
    #[arg(long)]
    listen: Option<String>,
    /// The controller speaks RWS 2.0 [controller.rws = "2.0"].
    #[arg(long)]
    rws2: bool,
    /// Trust this certificate (PEM) [controller.trust_cert].
    #[arg(long, value_name = "PEM")]
    trust_cert: Option<PathBuf>,
    /// A result outside the bounds is held for an operator or refused [policy.out_of_bounds].
    #[arg(long, value_enum)]
    out_of_bounds: Option<OobPolicy>,
    /// Seconds a held result waits for an operator [policy.approval_timeout_s].
    #[arg(long)]
    approval_timeout: Option<f64>,
    /// Seconds a request waits for its measurement set [policy.set_timeout_s].
    #[arg(long)]
    set_timeout: Option<f64>,
    /// Largest TCP change applied without an operator, mm [bounds.position_mm].
    #[arg(long)]
    bounds_mm: Option<f64>,
    /// Largest orientation change applied without an operator, degrees [bounds.angle_deg].
    #[arg(long)]
    bounds_deg: Option<f64>,
    /// Polling interval when the subscription is refused or lost, ms [controller.poll_ms].
    #[arg(long)]
    poll_ms: Option<u64>,
    /// Seconds between the heartbeats of this service's claim on the
    /// controller (tcOwner) [controller.claim_heartbeat_s].
    #[arg(long, value_name = "S")]
    claim_heartbeat: Option<f64>,
    /// The tool changer's "tool locked" input, network/device/signal [tool.locked_signal].
    #[arg(long)]
    locked_signal: Option<String>,
}

pub(crate) fn load_config(path: Option<&Path>) -> Result<CellConfig, Failure> {
    let Some(p) = path else { return Ok(CellConfig::default()) };
    let text = super::read_text(p)?;
    let base = p.parent().map(Path::to_path_buf).unwrap_or_default();
    CellConfig::from_toml(&text, &p.display().to_string(), &base)
        .map(|(c, _)| c)
        .map_err(|e| Failure::Usage(anyhow!(e)))
}

fn resolve(args: &ServeArgs) -> Result<CellConfig, Failure> {
    let mut c = load_config(args.config.as_deref())?;
    // The command line wins over the file, key by key.
    macro_rules! set {
        ($($field:ident).+, $val:expr) => {
            if let Some(v) = $val {
                c.$($field).+ = v;
            }
        };
    }
    set!(controller_url, args.controller.clone().map(Some));
    if !args.tool.is_empty() {
        // Named on the command line: these tools, each with what
        // [[tools]] says of it (its bounds, module, changer id), if anything.
        let entries = args
            .tool
            .iter()
            .map(|n| {
                c.tools
                    .iter()
                    .find(|e| e.name.eq_ignore_ascii_case(n))
                    .cloned()
                    .unwrap_or_else(|| toolcal::serve::config::ToolEntry::named(n))
            })
            .collect();
        c.tools = entries;
        c.tool = None;
    }
    set!(module, args.module.clone().map(Some));
    set!(inbox, args.inbox.clone().map(Some));
    set!(state, args.state.clone().map(Some));
    set!(trust_cert, args.trust_cert.clone().map(Some));
    set!(tool_locked_signal, args.locked_signal.clone().map(Some));
    set!(task, args.task.clone());
    set!(listen, args.listen.clone());
    set!(poll_ms, args.poll_ms);
    set!(claim_heartbeat_s, args.claim_heartbeat);
    set!(approval_timeout_s, args.approval_timeout);
    set!(set_timeout_s, args.set_timeout);
    set!(bounds.position_mm, args.bounds_mm);
    set!(bounds.angle_deg, args.bounds_deg);
    // The option wins for every tool, over what [[tools]] says of each.
    for e in &mut c.tools {
        if args.bounds_mm.is_some() {
            e.position_mm = None;
        }
        if args.bounds_deg.is_some() {
            e.angle_deg = None;
        }
        if args.module.is_some() {
            e.module = None;
        }
    }
    if args.rws2 {
        c.rws2 = true;
    }
    if let Some(p) = args.out_of_bounds {
        c.out_of_bounds = match p {
            OobPolicy::Hold => OutOfBounds::Hold,
            OobPolicy::Refuse => OutOfBounds::Refuse,
        };
    }
    for (k, v) in [
        ("--approval-timeout", c.approval_timeout_s),
        ("--set-timeout", c.set_timeout_s),
        ("--bounds-mm", c.bounds.position_mm),
        ("--bounds-deg", c.bounds.angle_deg),
        ("--claim-heartbeat", c.claim_heartbeat_s),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(Failure::Usage(anyhow!("{k} {v}: must be a positive number")));
        }
    }
    if c.poll_ms == 0 {
        return Err(Failure::Usage(anyhow!("--poll-ms 0: must be at least 1")));
    }
    c.check_timeouts().map_err(|e| Failure::Usage(anyhow!(e)))?;
    Ok(c)
}

pub(crate) fn run_serve(args: &ServeArgs, ctx: &toolcal::service::Context) -> Result<Outcome, Failure> {
    use std::io::Write as _;
    let config = resolve(args)?;
    let (credentials, token) = toolcal::serve::secrets(&config).map_err(|e| Failure::Usage(anyhow!(e)))?;
    let controller = toolcal::serve::target(&config, credentials).map_err(|e| Failure::Usage(anyhow!(e)))?;
    let rt = runtime()?;
    rt.block_on(async {
        let opts = toolcal::serve::ServeOptions { config, controller, token, context: ctx.clone() };
        let running = toolcal::serve::start(opts).await.map_err(|e| match e {
            toolcal::serve::ServeError::Usage(_) => Failure::Usage(anyhow!(e)),
            toolcal::serve::ServeError::Credentials(_) => Failure::Input(anyhow!(e)),
            _ => Failure::Other(anyhow!(e)),
        })?;
        // The first line on stdout, once ready: the API's base URL.
        println!("{}", running.base_url);
        let _ = std::io::stdout().flush();
        eprintln!("toolcal serve: operator page at {}/ ; Ctrl-C or SIGTERM stops it", running.base_url);
        let yielded = tokio::select! {
            () = wait_for_signal() => false,
            () = running.stopped() => true,
        };
        eprintln!("toolcal serve: stopping (finishing the current session)");
        running.stop().await;
        if yielded {
            return Err(Failure::Other(anyhow!(
                "another toolcal service claimed the controller; this one stopped (see the log above)"
            )));
        }
        Ok::<_, Failure>(())
    })?;
    Ok(Outcome::Success)
}

async fn wait_for_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// `toolcal history`.
#[derive(Debug, Args)]
pub(crate) struct HistoryArgs {
    /// The service's state directory (or [state] dir of --config).
    #[arg(long)]
    state: Option<PathBuf>,
    /// The cell's settings (state directory, jump thresholds).
    #[arg(long, value_name = "cell.toml")]
    config: Option<PathBuf>,
    /// Only this tool.
    #[arg(long)]
    tool: Option<String>,
    /// Flag a change from the previous session above this, mm [history.jump_position_mm].
    #[arg(long)]
    jump_mm: Option<f64>,
    /// … or above this, degrees [history.jump_angle_deg].
    #[arg(long)]
    jump_deg: Option<f64>,
    /// Rebuild the index from the session logs (MCAP) first; the service must be stopped.
    #[arg(long)]
    rebuild: bool,
    /// One JSON object.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run_history(args: &HistoryArgs) -> Result<Outcome, Failure> {
    let cfg = load_config(args.config.as_deref())?;
    let state =
        args.state.clone().or(cfg.state.clone()).ok_or_else(|| {
            Failure::Usage(anyhow!("history needs --state DIR (or --config with [state] dir)"))
        })?;
    let (jmm, jdeg) =
        (args.jump_mm.unwrap_or(cfg.jump_position_mm), args.jump_deg.unwrap_or(cfg.jump_angle_deg));
    let mut rebuilt = None;
    if args.rebuild {
        let mut store = Store::open(&state).map_err(|e| Failure::Other(anyhow!(e)))?;
        let (rows, skipped) = rows_from_logs(&state.join("sessions"));
        for (f, why) in &skipped {
            eprintln!("warning: {f}: {why}");
        }
        store.rebuild(&rows).map_err(|e| Failure::Other(anyhow!(e)))?;
        rebuilt = Some((rows.len(), skipped.len()));
    }
    let conn = Store::open_read_only(&state).map_err(|e| Failure::Input(anyhow!(e)))?;
    let rows = toolcal::serve::state::list(&conn, args.tool.as_deref(), 100_000)
        .map_err(|e| Failure::Input(anyhow!("{}: {e}", state.display())))?;
    // RAPID names ignore case: one history per tool however it was spelled.
    let mut tools: Vec<String> = rows.iter().map(|r| r.tool.clone()).collect();
    tools.sort_by_key(|t| t.to_ascii_lowercase());
    tools.dedup_by(|a, b| a.eq_ignore_ascii_case(b));
    if args.json {
        let per: Vec<_> = tools
            .iter()
            .map(|t| {
                let mine: Vec<SessionRow> =
                    rows.iter().filter(|r| r.tool.eq_ignore_ascii_case(t)).cloned().collect();
                json!({"tool": t, "history": history(&mine, jmm, jdeg), "sessions": mine})
            })
            .collect();
        let v = json!({"state": state.display().to_string(), "jump_position_mm": jmm, "jump_angle_deg": jdeg,
                       "rebuilt": rebuilt.map(|(n, s)| json!({"sessions": n, "skipped_logs": s})), "tools": per});
        println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
        return Ok(Outcome::Success);
    }
    if let Some((n, s)) = rebuilt {
        println!("rebuilt the index from the session logs: {n} session(s), {s} log(s) skipped");
    }
    if rows.is_empty() {
        println!("no sessions in {}", state.display());
    }
    for t in &tools {
        let mine: Vec<SessionRow> = rows.iter().filter(|r| r.tool.eq_ignore_ascii_case(t)).cloned().collect();
        let h = history(&mine, jmm, jdeg);
        println!(
            "{t}: {} session(s), {} verified change(s); jumps flagged above {jmm} mm or {jdeg}°",
            mine.len(),
            h.len()
        );
        println!(
            "  {:>4} {:>7}  {:<20} {:<13} {:>6}  {:>22}  TCP x y z (mm)",
            "#", "request", "time", "outcome", "status", "change from before"
        );
        for r in mine.iter().rev() {
            let p = h.iter().find(|p| p.id == r.id);
            let change = match (r.change_mm, r.change_deg) {
                (Some(a), Some(b)) => format!("{a:.3} mm {b:.3}°"),
                _ => "-".into(),
            };
            let tcp = p
                .map(|p| format!("{:.3} {:.3} {:.3}", p.tcp_mm[0], p.tcp_mm[1], p.tcp_mm[2]))
                .unwrap_or_default();
            let flag = if p.is_some_and(|p| p.jump) { "  JUMP" } else { "" };
            println!(
                "  {:>4} {:>7}  {:<20} {:<13} {:>6}  {:>22}  {tcp}{flag}",
                r.id,
                r.request,
                r.updated,
                r.outcome.as_deref().unwrap_or(&r.stage),
                r.status.map(|s| s.to_string()).unwrap_or_else(|| "-".into()),
                change
            );
        }
    }
    Ok(Outcome::Success)
}

/// Index rows from the session logs of `dir` (`serve request N session ID`
/// and `serve approve …` logs; the later log of a session wins).
fn rows_from_logs(dir: &Path) -> (Vec<SessionRow>, Vec<(String, String)>) {
    use toolcal::serve::rules;
    use toolcal::service::writeback::WriteBackOutcome;
    let mut by_id: std::collections::BTreeMap<i64, SessionRow> = std::collections::BTreeMap::new();
    let mut skipped = Vec::new();
    let files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(Result::ok)
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
                .collect()
        })
        .unwrap_or_default();
    // In the order they were written: a log's first record's time (names
    // of one second do not sort that way: `…Z_reject_t…` before `…Z_t…_1`).
    let mut logs = Vec::new();
    for f in files {
        let name = f.display().to_string();
        let Ok(bytes) = std::fs::read(&f) else {
            skipped.push((name, "cannot be read".into()));
            continue;
        };
        let log = toolcal::audit::reader::read_log(&bytes, true);
        let first = log.messages.iter().map(|m| m.log_time).min().unwrap_or(u64::MAX);
        logs.push((first, f, log));
    }
    logs.sort_by(|a, b| a.0.cmp(&b.0).then_with(|| a.1.cmp(&b.1)));
    for (_, f, log) in logs {
        let name = f.display().to_string();
        let Some(cmd) = log.metadata("toolcal").and_then(|m| m.get("command")).cloned() else {
            skipped.push((name, "no toolcal metadata".into()));
            continue;
        };
        let words: Vec<&str> = cmd.split_whitespace().collect();
        // `… request N session ID set S tool T[:]`: the word after a key.
        let word_after = |key: &str| {
            words
                .iter()
                .position(|w| *w == key)
                .and_then(|i| words.get(i + 1))
                .map(|s| s.trim_end_matches(':').to_string())
        };
        let num = |key: &str| word_after(key).and_then(|v| v.parse::<i64>().ok());
        let (Some("serve"), Some(request), Some(id)) =
            (words.first().copied(), num("request"), num("session"))
        else {
            continue; // not a serve session (a calibrate, a demo)
        };
        let report = log
            .attachments
            .iter()
            .rev()
            .find(|a| a.name == "report.json")
            .and_then(|a| toolcal::service::Report::parse(&String::from_utf8_lossy(&a.data), &name).ok());
        let set_name = word_after("set");
        let e = by_id.entry(id).or_insert_with(|| SessionRow {
            id,
            tool: String::new(),
            request,
            started: String::new(),
            updated: String::new(),
            state: toolcal::serve::state::SessionState::Done,
            stage: "rebuilt".into(),
            set_name: None,
            before: None,
            new: None,
            result: None,
            change_mm: None,
            change_deg: None,
            outcome: Some(rules::Outcome::Refused.as_str().into()),
            status: Some(rules::Outcome::Refused.status()),
            message: Some("refused (rebuilt from the log: no report)".into()),
            audit_file: None,
            report_file: None,
            held_until_ms: None,
        });
        if set_name.is_some() {
            e.set_name = set_name;
        }
        // The tool the service served (logs before it was in the command:
        // the report's, below).
        if let Some(t) = word_after("tool") {
            e.tool = t;
        }
        e.audit_file = Some(name.clone());
        let html = f.with_extension("html");
        if html.is_file() {
            e.report_file = Some(html.display().to_string());
        }
        // The journal's times are ISO 8601 UTC; a log's name starts with its.
        let stem = f.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let stamp = rules::time_of_stem(&stem).unwrap_or(stem);
        if e.started.is_empty() {
            e.started.clone_from(&stamp);
        }
        e.updated = stamp;
        // Recovery after a crash says how it settled the session.
        if words.get(1) == Some(&"recover") {
            let settled = log.json_on("/events").into_iter().rev().find(|ev| ev["state"] == "settled");
            if let Some(detail) = settled.as_ref().and_then(|ev| ev["detail"].as_str()) {
                let (o, why) = detail.split_once(": ").unwrap_or((detail, ""));
                e.outcome = Some(o.to_string());
                e.status = Some(rules::status_of(o));
                e.message = Some(why.to_string());
            }
            continue;
        }
        // A held session's end that wrote nothing has a log of its own.
        if let Some(o) = words.get(1).and_then(|v| rules::decision_outcome(v)) {
            e.outcome = Some(o.as_str().into());
            e.status = Some(o.status());
            let said = log.json_on("/events").into_iter().rev().find(|ev| ev["state"] == o.as_str());
            e.message = said.and_then(|ev| ev["detail"].as_str().map(str::to_string)).or(e.message.take());
            e.result = None;
            continue;
        }
        if let Some(r) = report {
            if e.tool.is_empty() {
                e.tool = r.tool_name.clone().unwrap_or_default();
            }
            if let Some(wb) = &r.write_back {
                e.before.clone_from(&wb.before);
                e.new.clone_from(&wb.new);
                if let Some(c) = &wb.change_from_current {
                    e.change_mm = Some(c.position_mm);
                    e.change_deg = Some(c.angle_deg);
                }
                let o = rules::journal_outcome(&wb.outcome);
                e.outcome = Some(o.as_str().into());
                e.status = Some(o.status());
                e.message = Some(wb.summary());
                e.result =
                    if matches!(wb.outcome, WriteBackOutcome::Verified) { wb.new.clone() } else { None };
            }
        }
    }
    (by_id.into_values().collect(), skipped)
}

/// `toolcal config …`.
#[derive(Debug, Subcommand)]
pub(crate) enum ConfigCommand {
    /// Validate a cell.toml, say what each missing key defaults to, and test the connection.
    Check(CheckArgs),
}

#[derive(Debug, Args)]
pub(crate) struct CheckArgs {
    /// The file.
    file: PathBuf,
    /// Do not contact the controller.
    #[arg(long)]
    offline: bool,
}

pub(crate) fn run_config(cmd: &ConfigCommand) -> Result<Outcome, Failure> {
    let ConfigCommand::Check(a) = cmd;
    let text = super::read_text(&a.file)?;
    let base = a.file.parent().map(Path::to_path_buf).unwrap_or_default();
    let (cfg, defaulted) = CellConfig::from_toml(&text, &a.file.display().to_string(), &base)
        .map_err(|e| Failure::Usage(anyhow!(e)))?;
    println!("{}: valid", a.file.display());
    for d in &defaulted {
        println!("  {:<28} not set: {}", d.key, d.value);
    }
    let mut problems = Vec::new();
    if let Ok(tools) = cfg.served_tools() {
        for t in tools {
            println!(
                "  tool {:<23} bounds {} mm, {}°{}{}",
                t.name,
                t.bounds.position_mm,
                t.bounds.angle_deg,
                t.module.map(|m| format!(", module {m}")).unwrap_or_default(),
                t.changer_id.map(|i| format!(", changer id {i}")).unwrap_or_default()
            );
        }
    }
    for (what, p) in [("inbox.dir", &cfg.inbox), ("state.dir", &cfg.state)] {
        match p {
            Some(p) if !p.is_dir() => {
                problems.push(format!("{what} {} is not a directory (yet)", p.display()))
            }
            _ => {}
        }
    }
    let (credentials, token) = match toolcal::serve::secrets(&cfg) {
        Ok(s) => s,
        Err(e) => {
            problems.push(e.to_string());
            (toolcal::rws::client::Credentials::default(), None)
        }
    };
    println!(
        "  credentials                  {}",
        if cfg.credentials_file.is_some() {
            "from the credentials file"
        } else {
            "from TOOLCAL_RWS_USER / TOOLCAL_RWS_PASSWORD or the default user"
        }
    );
    if let Ok(addr) = cfg.listen_addr() {
        if !addr.ip().is_loopback() && token.is_none() {
            problems.push(format!(
                "http.listen = {addr} is not loopback and no token is set (serve would refuse to start)"
            ));
        }
    }
    if !a.offline {
        if cfg.controller_url.is_none() {
            problems.push("controller.url is not set: the connection cannot be tested".into());
        } else {
            let target = toolcal::serve::target(&cfg, credentials).map_err(|e| Failure::Usage(anyhow!(e)))?;
            let rt = runtime()?;
            let lines = rt.block_on(check_connection(&cfg, &target));
            for (ok, line) in lines {
                println!("  {} {line}", if ok { "ok  " } else { "FAIL" });
                if !ok {
                    problems.push(line);
                }
            }
        }
    }
    if problems.is_empty() {
        println!("no problems found");
        Ok(Outcome::Success)
    } else {
        for p in &problems {
            eprintln!("problem: {p}");
        }
        Err(Failure::Input(anyhow!("{} problem(s) in {}", problems.len(), a.file.display())))
    }
}

async fn check_connection(
    cfg: &CellConfig,
    target: &toolcal::service::session::ControllerTarget,
) -> Vec<(bool, String)> {
    let mut out = Vec::new();
    let client = match target.client() {
        Ok(c) => c,
        Err(e) => return vec![(false, e.to_string())],
    };
    match client.system().await {
        Ok(s) => out.push((
            true,
            format!("controller {} answers (system {})", target.url, s.field("name").unwrap_or("?")),
        )),
        Err(e) => {
            out.push((false, format!("controller {}: {e}", target.url)));
            return out;
        }
    }
    let place =
        toolcal::serve::handshake::Place { task: cfg.task.clone(), module: cfg.handshake_module.clone() };
    match toolcal::serve::handshake::read(&client, &place).await {
        Ok((r, a)) => {
            out.push((true, format!("handshake {}/{}: tcRequest {r}, tcReply {a}", place.task, place.module)))
        }
        Err(e) => out.push((
            false,
            format!("handshake {}/{} (load rapid/TcExchange.mod): {e}", place.task, place.module),
        )),
    }
    for t in cfg.served_tools().unwrap_or_default() {
        let tool = &t.name;
        match client.symbol_value(&cfg.task, t.module.as_deref(), tool).await {
            Ok(v) => out.push((true, format!("tool {tool} = {v}"))),
            Err(e) => out.push((false, format!("tool {tool}: {e}"))),
        }
    }
    match toolcal::serve::handshake::read_tool(&client, &place).await {
        Ok(toolcal::serve::rules::Named::NoSymbol) => out.push((
            cfg.served_tools().map_or(true, |t| t.len() == 1),
            format!(
                "{}/{} has no tcTool: the robot cannot name its tool (load the current rapid/TcExchange.mod)",
                place.task, place.module
            ),
        )),
        Ok(n) => out.push((true, format!("tcTool: {n:?}"))),
        Err(e) => out.push((false, format!("tcTool cannot be read: {e}"))),
    }
    if let Some(sig) = &cfg.tool_id_signal {
        match client.signal(sig).await {
            Ok(v) => out.push((true, format!("tool changer id {sig} = {v}"))),
            Err(e) => out.push((false, format!("tool changer id {sig}: {e}"))),
        }
    }
    if let Some(sig) = &cfg.tool_locked_signal {
        match client.signal(sig).await {
            Ok(v) => out.push((true, format!("signal {sig} = {v}"))),
            Err(e) => out.push((false, format!("signal {sig}: {e}"))),
        }
    }
    let _ = client.logout().await;
    out
}
