//! The `toolcal` command line: argument parsing, logging set-up and exit
//! codes. The work is done by the library; `cli/` is glue (file I/O,
//! printing). Exit codes are documented in `docs/cli.md`.

mod cli;

use tracing_subscriber::Layer as _;

use std::process::ExitCode;

fn main() -> ExitCode {
    use std::io::IsTerminal as _;
    use tracing_subscriber::layer::SubscriberExt as _;
    use tracing_subscriber::util::SubscriberInitExt as _;
    // Colour only on a terminal: a log file or a pipe gets plain text.
    let stderr = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
            // A service logs what it does; a command only what went wrong.
            // The soak's sessions warn by design (each has faults); their
            // logs are in their MCAP files.
            let level = match std::env::args().nth(1).as_deref() {
                Some("serve") => "info",
                Some("soak") => "off",
                _ => "warn",
            };
            tracing_subscriber::EnvFilter::new(level)
        }));
    // Session logs get INFO and above from toolcal whatever RUST_LOG says,
    // each session its own events (toolcal::service::logcapture).
    let (capture, captures) = toolcal::service::logcapture::layer();
    tracing_subscriber::registry().with(stderr).with(capture).init();
    cli::main(toolcal::service::Context { captures, ..Default::default() })
}
