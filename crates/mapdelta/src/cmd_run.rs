//! `mapdelta run`: the onboard service (live MAVLink, the watched camera folder, the journal;
//! see `mapdelta_service`), until SIGTERM or SIGINT.

use std::path::PathBuf;

use anyhow::Context as _;
use mapdelta_pipeline::PipelineConfig;
use mapdelta_service::{run_service, ServicePaths};

/// Arguments of `mapdelta run`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The service config (config/mapdelta.toml shape, with [service], [mavlink], [camera],
    /// [output], [journal]); MAPDELTA_<SECTION>__<KEY> variables override its keys.
    #[arg(long, default_value = "/etc/mapdelta/mapdelta.toml")]
    config: PathBuf,
}

/// Runs `mapdelta run`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = PipelineConfig::from_file(&args.config).context("reading the service config")?;
    let config_dir = args
        .config
        .parent()
        .map(std::path::Path::to_path_buf)
        .unwrap_or_default();
    let paths = ServicePaths::resolve(&cfg, &config_dir)
        .with_context(|| format!("in {}", args.config.display()))?;
    tracing::info!(config = %args.config.display(), vehicle = %cfg.service.vehicle_id, "starting");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("mapdelta-rt")
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let summary = rt.block_on(async {
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            use tokio::signal::unix::{signal, SignalKind};
            let (Ok(mut term), Ok(mut int)) = (
                signal(SignalKind::terminate()),
                signal(SignalKind::interrupt()),
            ) else {
                tracing::error!("cannot listen for SIGTERM/SIGINT");
                return;
            };
            let name = tokio::select! {
                _ = term.recv() => "SIGTERM",
                _ = int.recv() => "SIGINT",
            };
            tracing::info!(signal = name, "stop requested");
            let _ = stop_tx.send(true);
        });
        run_service(cfg, paths, stop_rx).await
    })?;
    let c = &summary.counters;
    tracing::info!(
        frames_in = c.frames_in,
        processed = c.processed,
        dropped = c.dropped_total(),
        detections = c.detections,
        ready_ms = summary.ready_after.map(|d| d.as_secs_f64() * 1e3),
        journal_records = summary.journal_records,
        "exited cleanly"
    );
    Ok(())
}
