//! `mapdelta classify`: classify whole images with the ONNX classifier and print the top-k classes
//! of each as one JSON line.

use std::path::PathBuf;

use anyhow::Context as _;
use mapdelta_classify::{Classifier, ClassifierConfig};

/// Arguments of `mapdelta classify`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// ONNX classifier. Default: the repository's models/mobilenet_v2_imagenet1k_v1.onnx (its
    /// sha256 is checked). Another file is only checksummed when --sha256 is given.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Class names, one per line (line i = output i). Default: the config's labels file.
    #[arg(long)]
    labels: Option<PathBuf>,
    /// Classifier configuration (TOML, see models/mobilenet_v2_imagenet1k_v1.toml) for models
    /// with another input name, size, layout, scaling or channel order.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Expected sha256 of --model (64 hex digits).
    #[arg(long)]
    sha256: Option<String>,
    /// Number of classes to print per image.
    #[arg(long, default_value_t = 5)]
    top: usize,
    /// Images (PNG or JPEG), each classified whole (shorter side resize + centre crop).
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

#[derive(serde::Serialize)]
struct Line<'a> {
    image: &'a std::path::Path,
    top: Vec<mapdelta_classify::LabelScore>,
}

/// Runs `mapdelta classify`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let mut config = match &args.config {
        Some(path) => ClassifierConfig::from_toml_file(path)?,
        None => ClassifierConfig::mobilenet_v2(&ClassifierConfig::workspace_models_dir()),
    };
    if let Some(model) = &args.model {
        let same = std::fs::canonicalize(model)
            .ok()
            .is_some_and(|m| std::fs::canonicalize(&config.model_path).ok() == Some(m));
        if !same {
            config.model_sha256 = None;
        }
        config.model_path = model.clone();
    }
    if args.sha256.is_some() {
        config.model_sha256 = args.sha256.clone();
    }
    if let Some(labels) = &args.labels {
        config.labels_path = labels.clone();
    }
    let mut classifier = Classifier::load(config).context("loading the classifier")?;
    tracing::debug!(
        load_ms = classifier.load_report().load_duration.as_secs_f64() * 1e3,
        "classifier loaded"
    );

    // A bad image is reported and skipped; the good ones are still classified.
    let mut prepared = Vec::with_capacity(args.images.len());
    let mut good = Vec::with_capacity(args.images.len());
    let mut failed = 0usize;
    for path in &args.images {
        let ready = mapdelta_classify::load_rgb_image(path)
            .map_err(anyhow::Error::from)
            .and_then(|image| {
                classifier
                    .prepare_image(&image)
                    .with_context(|| format!("preparing {}", path.display()))
            });
        match ready {
            Ok(p) => {
                prepared.push(p);
                good.push(path);
            }
            Err(e) => {
                failed += 1;
                eprintln!("error: {}", crate::error_chain(&e));
            }
        }
    }
    let results = if prepared.is_empty() {
        Vec::new()
    } else {
        classifier.classify(&prepared)?
    };
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    for (path, result) in good.into_iter().zip(&results) {
        let line = Line {
            image: path,
            top: classifier.top_k(result, args.top),
        };
        serde_json::to_writer(&mut out, &line)?;
        std::io::Write::write_all(&mut out, b"\n")?;
    }
    std::io::Write::flush(&mut out)?;
    if failed > 0 {
        anyhow::bail!(
            "{failed} of {} images could not be classified",
            args.images.len()
        );
    }
    Ok(())
}
