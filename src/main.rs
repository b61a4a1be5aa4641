//! The `toolcal` command line: argument parsing, logging set-up and exit
//! codes. The work is done by the library; `cli/` is glue (file I/O,
//! printing). Exit codes are documented in `docs/cli.md`.

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    cli::main()
}
