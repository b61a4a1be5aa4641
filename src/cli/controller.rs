//! `toolcal virtual-controller` and `toolcal pose --controller URL`.

use super::{Failure, Outcome};
use anyhow::anyhow;
use clap::Args;
use serde_json::json;
use std::time::Duration;
use toolcal::rws::client::{ClientOptions, Credentials, Format, RwsClient};
use toolcal::rws::wire::Coordinate;
use toolcal::rws::wire::Dialect;
use toolcal::service::session::ControllerTarget;
use toolcal::virtual_controller::{Controller, ServerConfig, DEFAULT_MODULES};

#[derive(Debug, Args)]
pub(crate) struct VcArgs {
    /// Address to listen on (loopback unless --allow-remote).
    #[arg(long, default_value = "127.0.0.1:0")]
    listen: String,
    /// Accept a non-loopback --listen address.
    #[arg(long)]
    allow_remote: bool,
    /// Cell, RAPID and fault settings (TOML; see docs/RWS.md).
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Speak RWS 2.0 as an OmniCore does: HTTPS with a self-signed
    /// certificate, Basic authentication, versioned media types.
    #[arg(long)]
    rws2: bool,
    /// Where to write the self-signed certificate (PEM) for clients to
    /// trust (with --rws2; default: printed to stderr as a path in the
    /// temporary directory).
    #[arg(long, value_name = "PEM")]
    cert_out: Option<std::path::PathBuf>,
    /// Print the tooldata the controller holds (module, name, value) and exit.
    #[arg(long)]
    list_tools: bool,
    /// Print JSON: the first line `{"base_url", "rws", "certificate_file"}`, or the tool list.
    #[arg(long)]
    json: bool,
}

/// Build the simulated controller and server settings from `vc.toml`
/// (`toolcal::virtual_controller::config`; the module files it names are
/// read here, relative to it).
fn from_config(path: &std::path::Path) -> Result<(Controller, ServerConfig), Failure> {
    use toolcal::virtual_controller::config;
    let text = super::read_text(path)?;
    let bad = |e: config::ConfigError| Failure::Input(anyhow!("{}: {e}", path.display()));
    let mut modules = Vec::new();
    for m in config::module_files(&text).map_err(bad)? {
        let p = path.parent().unwrap_or(std::path::Path::new(".")).join(m);
        modules.push(super::read_module_text(&p)?);
    }
    config::from_toml(&text, &modules).map_err(bad)
}

use super::runtime;

/// How to reach a controller, besides its URL and credentials.
#[derive(Debug, Clone, Default, Args)]
pub(crate) struct ConnectArgs {
    /// The controller speaks RWS 2.0 (OmniCore: HTTPS, Basic, versioned media types).
    #[arg(long)]
    pub(crate) rws2: bool,
    /// Trust exactly this certificate (PEM), e.g. the OmniCore's self-signed one.
    #[arg(long, value_name = "PEM")]
    pub(crate) trust_cert: Option<std::path::PathBuf>,
}

/// The controller at `url` with `connect`'s dialect and trusted certificate.
pub(crate) fn target(url: &str, format: Format, connect: &ConnectArgs) -> Result<ControllerTarget, Failure> {
    let trusted = match &connect.trust_cert {
        Some(p) => {
            Some(std::fs::read(p).map_err(|e| Failure::Input(anyhow!("reading {}: {e}", p.display())))?)
        }
        None => None,
    };
    let options = ClientOptions {
        format,
        timeout: Duration::from_secs(5),
        dialect: if connect.rws2 { Dialect::Rws2 } else { Dialect::Rws1 },
        trusted_certificate_pem: trusted,
    };
    Ok(ControllerTarget { url: url.to_string(), options, credentials: credentials() })
}

/// A client for `url` with `connect`'s dialect and trusted certificate.
pub(crate) fn client(url: &str, format: Format, connect: &ConnectArgs) -> Result<RwsClient, Failure> {
    Ok(target(url, format, connect)?.client()?)
}

/// Credentials from the environment (`TOOLCAL_RWS_USER`, `TOOLCAL_RWS_PASSWORD`),
/// else ABB's documented default user. Never from the command line.
pub(crate) fn credentials() -> Credentials {
    Credentials::from_env()
}

pub(crate) fn run_vc(args: &VcArgs) -> Result<Outcome, Failure> {
    let addr: std::net::SocketAddr = args
        .listen
        .parse()
        .map_err(|_| Failure::Usage(anyhow!("--listen {:?} is not an address:port", args.listen)))?;
    if !addr.ip().is_loopback() && !args.allow_remote {
        return Err(Failure::Usage(anyhow!(
            "--listen {addr} is not a loopback address; pass --allow-remote to serve other hosts"
        )));
    }
    let (controller, base_config) = match &args.config {
        Some(p) => from_config(p)?,
        None => (
            Controller::new("IRB4400-toolcal", &DEFAULT_MODULES).map_err(|e| Failure::Other(anyhow!(e)))?,
            ServerConfig::default(),
        ),
    };
    if args.list_tools {
        let tools = controller.tools();
        if args.json {
            let v: Vec<_> = tools
                .iter()
                .map(|(m, n, k, v)| json!({"task": "T_ROB1", "module": m, "name": n, "declaration": k, "value": v}))
                .collect();
            println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
        } else {
            for (m, n, k, v) in &tools {
                println!("T_ROB1/{m}/{n}  {k} tooldata  {v}");
            }
        }
        return Ok(Outcome::Success);
    }
    let rt = runtime()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|e| Failure::Other(anyhow!("binding {addr}: {e}")))?;
        // The simulator's own credentials come from the environment too.
        let d = base_config;
        let rws2 = args.rws2 || d.rws2;
        let config = ServerConfig {
            user: std::env::var("TOOLCAL_VC_USER").unwrap_or(d.user.clone()),
            password: std::env::var("TOOLCAL_VC_PASSWORD").unwrap_or(d.password.clone()),
            rws2,
            tls: d.tls || rws2,
            ..d
        };
        let bound = toolcal::virtual_controller::server::Bound::new(listener, controller, config)
            .map_err(|e| Failure::Other(anyhow!(e)))?;
        // The certificate is on disk before the URL is printed: a script
        // that waits for the URL can trust the file at once.
        let mut cert_file = None;
        if let Some(pem) = &bound.certificate_pem {
            let path = args.cert_out.clone().unwrap_or_else(|| {
                std::env::temp_dir().join(format!("toolcal-vc-{}.pem", std::process::id()))
            });
            std::fs::write(&path, pem)
                .map_err(|e| Failure::Other(anyhow!("writing {}: {e}", path.display())))?;
            eprintln!("its self-signed certificate: {} (pass --trust-cert to clients)", path.display());
            cert_file = Some(path.display().to_string());
        }
        if args.json {
            let v = json!({"base_url": bound.base_url, "rws": if rws2 { "2.0" } else { "1.0" }, "certificate_file": cert_file});
            println!("{v}");
        } else {
            println!("{}", bound.base_url);
        }
        let what = if rws2 { "virtual OmniCore (RWS 2.0)" } else { "virtual IRC5 (RWS 1.0)" };
        eprintln!("{what} at {}; Ctrl-C stops it", bound.base_url);
        let shutdown = async {
            let _ = tokio::signal::ctrl_c().await;
        };
        bound.run(shutdown).await.map_err(|e| Failure::Other(anyhow!(e)))
    })?;
    Ok(Outcome::Success)
}

#[derive(Debug, Args)]
pub(crate) struct PoseArgs {
    /// Controller base URL, e.g. http://192.168.125.1 (credentials from
    /// TOOLCAL_RWS_USER / TOOLCAL_RWS_PASSWORD, default ABB's default user).
    #[arg(long)]
    controller: String,
    /// Mechanical unit.
    #[arg(long, default_value = "ROB_1")]
    mechunit: String,
    /// Use ?json=1 instead of XHTML.
    #[arg(long)]
    rws_json: bool,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    connect: ConnectArgs,
}

pub(crate) fn run_pose(args: &PoseArgs) -> Result<Outcome, Failure> {
    let format = if args.rws_json { Format::Json } else { Format::Xhtml };
    let client = client(&args.controller, format, &args.connect)?;
    let rt = runtime()?;
    let r = rt.block_on(async {
        let r = client.robtarget(&args.mechunit, "tool0", "wobj0", Coordinate::Base).await;
        let _ = client.logout().await;
        r
    });
    let r = r.map_err(|e| Failure::Input(anyhow!(e)))?;
    let e = r.euler();
    if args.json {
        let v = json!({
            "controller": args.controller, "mechunit": args.mechunit, "tool": "tool0", "wobj": "wobj0", "coordinate": "Base",
            "x": e.xyz_mm[0], "y": e.xyz_mm[1], "z": e.xyz_mm[2], "ez": e.ezyx_deg[0], "ey": e.ezyx_deg[1], "ex": e.ezyx_deg[2],
            "quaternion": r.quaternion, "conf": r.conf,
        });
        println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
    } else {
        println!("flange pose of {} (tool0, wobj0, Base) from {}", args.mechunit, args.controller);
        println!("  X {:.3} Y {:.3} Z {:.3} mm", e.xyz_mm[0], e.xyz_mm[1], e.xyz_mm[2]);
        println!("  EZ {:.4} EY {:.4} EX {:.4} deg", e.ezyx_deg[0], e.ezyx_deg[1], e.ezyx_deg[2]);
        println!(
            "  q [{:.7}, {:.7}, {:.7}, {:.7}]",
            r.quaternion[0], r.quaternion[1], r.quaternion[2], r.quaternion[3]
        );
    }
    Ok(Outcome::Success)
}
