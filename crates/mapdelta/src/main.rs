//! `mapdelta`: the command-line tool. Each subcommand lives in its own module and is thin glue
//! over the library crates: parse arguments, call the library, print or write the result.

use clap::{Parser, Subcommand};

mod cmd_classify;
mod cmd_demo;
mod cmd_features;
mod cmd_map;
mod cmd_replay;
mod cmd_sim;

/// mapdelta: tells a drone what has changed in a place it already mapped.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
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
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(args) => cmd_demo::run(args),
        Command::Map(args) => cmd_map::run(args),
        Command::Features(args) => cmd_features::run(args),
        Command::Classify(args) => cmd_classify::run(args),
        Command::Sim(args) => cmd_sim::run(args),
        Command::Replay(args) => cmd_replay::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
