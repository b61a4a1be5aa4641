//! The `toolcal` command line: argument parsing, logging set-up and exit
//! codes. The work is done by the library; `cli/` is glue (file I/O,
//! printing). Exit codes are documented in `docs/cli.md`.

mod cli;

use tracing_subscriber::Layer as _;

use std::process::ExitCode;

/// A reader that closes the pipe (`toolcal audit summary F | head`) ends
/// the command quietly, as other Unix tools do, instead of a panic from
/// `println!`: the hook recognises std's "failed printing to stdout" with
/// a broken pipe and exits 0; any other panic is reported as before.
fn quiet_on_broken_pipe() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let text = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if text.contains("failed printing to stdout") && text.contains("Broken pipe") {
            std::process::exit(0);
        }
        default(info);
    }));
}

fn main() -> ExitCode {
    use std::io::IsTerminal as _;
    quiet_on_broken_pipe();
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
