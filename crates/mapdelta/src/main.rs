//! `mapdelta`: the command-line tool. Each subcommand lives in its own module and is thin glue
//! over the library crates: parse arguments, call the library, print or write the result.

use clap::{Parser, Subcommand};

/// `println!` for command output: a closed stdout (`mapdelta map inspect F | head`) ends the
/// process quietly with success, as a reader that stopped reading asked; another write error
/// ends it with a message. (`println!` would panic on both.)
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        if let Err(e) = writeln!(std::io::stdout().lock(), $($arg)*) {
            $crate::stdout_failed(&e);
        }
    }};
}

mod cmd_classify;
mod cmd_config;
mod cmd_demo;
mod cmd_features;
mod cmd_map;
mod cmd_replay;
mod cmd_run;
mod cmd_sim;

/// mapdelta: tells a drone what has changed in a place it already mapped.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// Log line format.
    #[arg(long, global = true, value_enum, default_value = "text")]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The main job on bundled data: build, verify and inspect a map, then simulate flights over it.
    Demo(cmd_demo::Args),
    /// Build, verify and inspect binary map files (.mdm).
    Map(cmd_map::Args),
    /// Extract SIFT features from images (COLMAP-compatible).
    Features(cmd_features::Args),
    /// Classify images with the ONNX classifier.
    Classify(cmd_classify::Args),
    /// Run the thesis change-detection simulator.
    Sim(cmd_sim::Args),
    /// Replay a recorded flight (frames + MAVLink log) through the detection pipeline.
    Replay(cmd_replay::Args),
    /// Run the onboard service: live MAVLink and camera folder into the pipeline and journal.
    Run(cmd_run::Args),
    /// Check a config file or print the commented default.
    Config(cmd_config::Args),
}

/// How log lines are written (to stderr).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LogFormat {
    /// Human-readable lines (colour only on a terminal, never with NO_COLOR).
    Text,
    /// One JSON object per line (journald, log shippers).
    Json,
}

/// Logging to stderr: `RUST_LOG` if set, else `info` for the service (its lifecycle lines)
/// and `warn` for the one-shot commands.
fn init_logging(format: LogFormat, service: bool) {
    use std::io::IsTerminal as _;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new(if service { "info" } else { "warn" })
    });
    let ansi = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none();
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    init_logging(cli.log_format, matches!(cli.command, Command::Run(_)));
    let result = match cli.command {
        Command::Demo(args) => cmd_demo::run(args),
        Command::Map(args) => cmd_map::run(args),
        Command::Features(args) => cmd_features::run(args),
        Command::Classify(args) => cmd_classify::run(args),
        Command::Sim(args) => cmd_sim::run(args),
        Command::Replay(args) => cmd_replay::run(args),
        Command::Run(args) => cmd_run::run(args),
        Command::Config(args) => cmd_config::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            if is_broken_pipe(&err) {
                return std::process::ExitCode::SUCCESS;
            }
            eprintln!("error: {}", error_chain(&err));
            std::process::ExitCode::FAILURE
        }
    }
}

/// Ends the process after stdout failed: quietly with success on a broken pipe (the reader
/// has all it wanted), with a message and failure otherwise.
fn stdout_failed(e: &std::io::Error) -> ! {
    if e.kind() == std::io::ErrorKind::BrokenPipe {
        std::process::exit(0);
    }
    eprintln!("error: writing to standard output: {e}");
    std::process::exit(1);
}

/// Whether the error comes from writing to a closed pipe.
fn is_broken_pipe(err: &anyhow::Error) -> bool {
    err.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
            || c.downcast_ref::<serde_json::Error>()
                .and_then(|e| e.io_error_kind())
                .is_some_and(|k| k == std::io::ErrorKind::BrokenPipe)
    })
}

/// The error and its causes, `outer: inner: root`, each said once: a cause whose text the
/// message before it already contains (an error that prints its source) is not repeated.
fn error_chain(err: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in err.chain() {
        let text = cause.to_string();
        if text.is_empty() || out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("{path}: cannot read: {source}")]
    struct Prints {
        path: &'static str,
        #[source]
        source: std::io::Error,
    }

    #[test]
    fn a_cause_is_said_once_even_when_the_error_prints_it() {
        let inner = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file");
        let err = anyhow::Error::new(Prints {
            path: "rig.toml",
            source: inner,
        })
        .context("reading the rig file");
        assert_eq!(
            error_chain(&err),
            "reading the rig file: rig.toml: cannot read: No such file"
        );
        assert!(!is_broken_pipe(&err));
        let pipe = anyhow::Error::new(std::io::Error::from(std::io::ErrorKind::BrokenPipe))
            .context("printing");
        assert!(is_broken_pipe(&pipe));
    }
}
