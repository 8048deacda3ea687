//! `mapdelta features extract IMAGE... [--out DIR]`: SIFT features in COLMAP's text format
//! (`IMAGE.txt`, readable by COLMAP's `feature_importer`).

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use mapdelta_sift::{text, Extractor, FeatureCap, GreyImage, Normalization, SiftOptions};

/// Arguments of `mapdelta features`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: FeaturesCommand,
}

#[derive(Debug, clap::Subcommand)]
enum FeaturesCommand {
    /// Extract SIFT features (COLMAP 3.8 CPU SIFT compatible) and write `IMAGE.txt` per image.
    Extract(ExtractArgs),
}

/// Descriptor normalisation choices.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum NormArg {
    /// RootSIFT (COLMAP's default).
    L1Root,
    /// Plain L2.
    L2,
}

#[derive(Debug, clap::Args)]
struct ExtractArgs {
    /// Images (JPEG or PNG, grey or RGB).
    #[arg(required = true)]
    images: Vec<PathBuf>,
    /// Output folder (default: next to each image). Files are named `<image file name>.txt`.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Feature cap (COLMAP's max_num_features).
    #[arg(long, default_value_t = SiftOptions::colmap().max_num_features)]
    max_num_features: usize,
    /// Keep the strongest features per cell of a COLS x ROWS grid instead of COLMAP's
    /// coarsest-levels-first rule, e.g. `--grid 8x6`.
    #[arg(long, value_parser = parse_grid)]
    grid: Option<(u32, u32)>,
    /// Downscale images whose larger side exceeds this (COLMAP's max_image_size).
    #[arg(long, default_value_t = SiftOptions::colmap().max_image_size)]
    max_image_size: usize,
    /// First octave (-1 doubles the image first).
    #[arg(long, default_value_t = SiftOptions::colmap().first_octave, allow_hyphen_values = true)]
    first_octave: i32,
    /// Number of octaves.
    #[arg(long, default_value_t = SiftOptions::colmap().num_octaves)]
    num_octaves: usize,
    /// Levels per octave.
    #[arg(long, default_value_t = SiftOptions::colmap().octave_resolution)]
    octave_resolution: usize,
    /// DoG peak threshold (default 0.02 / octave_resolution, COLMAP's rule).
    #[arg(long)]
    peak_threshold: Option<f64>,
    /// Edge threshold.
    #[arg(long, default_value_t = SiftOptions::colmap().edge_threshold)]
    edge_threshold: f64,
    /// Orientations kept per keypoint.
    #[arg(long, default_value_t = SiftOptions::colmap().max_num_orientations)]
    max_num_orientations: usize,
    /// Fix orientations to 0.
    #[arg(long)]
    upright: bool,
    /// Descriptor normalisation.
    #[arg(long, value_enum, default_value_t = NormArg::from(SiftOptions::colmap().normalization))]
    normalization: NormArg,
    /// Worker threads.
    #[arg(long, default_value_t = SiftOptions::colmap().num_threads)]
    threads: usize,
}

impl From<Normalization> for NormArg {
    fn from(n: Normalization) -> Self {
        match n {
            Normalization::L1Root => NormArg::L1Root,
            Normalization::L2 => NormArg::L2,
        }
    }
}

fn parse_grid(s: &str) -> Result<(u32, u32), String> {
    let (a, b) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected COLSxROWS, got `{s}`"))?;
    let p = |v: &str| v.trim().parse::<u32>().map_err(|e| format!("`{v}`: {e}"));
    Ok((p(a)?, p(b)?))
}

/// Runs `mapdelta features`.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        FeaturesCommand::Extract(a) => extract(a),
    }
}

fn output_path(image: &Path, out: Option<&Path>) -> anyhow::Result<PathBuf> {
    let name = image
        .file_name()
        .with_context(|| format!("{} has no file name", image.display()))?;
    let mut file = name.to_os_string();
    file.push(".txt");
    Ok(match out {
        Some(dir) => dir.join(file),
        None => image.with_file_name(file),
    })
}

fn extract(a: ExtractArgs) -> anyhow::Result<()> {
    let mut extractor = Extractor::new(options(&a)).context("invalid SIFT options")?;
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut failed = 0usize;
    for image in &a.images {
        let result = (|| -> anyhow::Result<(usize, PathBuf)> {
            let grey = GreyImage::open(image)?;
            let features = extractor.extract(&grey)?;
            let path = output_path(image, a.out.as_deref())?;
            text::write_colmap_text(&path, &features)?;
            Ok((features.len(), path))
        })();
        match result {
            Ok((n, path)) => outln!("{}: {n} features -> {}", image.display(), path.display()),
            Err(e) => {
                failed += 1;
                let msg = crate::error_chain(&e);
                if msg.contains(&image.display().to_string()) {
                    eprintln!("error: {msg}");
                } else {
                    eprintln!("error: {}: {msg}", image.display());
                }
            }
        }
    }
    if failed > 0 {
        anyhow::bail!("{failed} of {} images failed", a.images.len());
    }
    Ok(())
}

/// The options the arguments give: COLMAP's ([`SiftOptions::colmap`]) with the flags applied.
fn options(a: &ExtractArgs) -> SiftOptions {
    SiftOptions {
        max_image_size: a.max_image_size,
        max_num_features: a.max_num_features,
        cap: match a.grid {
            Some((cells_x, cells_y)) => FeatureCap::Grid { cells_x, cells_y },
            None => FeatureCap::ColmapLevels,
        },
        first_octave: a.first_octave,
        num_octaves: a.num_octaves,
        octave_resolution: a.octave_resolution,
        peak_threshold: a
            .peak_threshold
            .unwrap_or(0.02 / a.octave_resolution.max(1) as f64),
        edge_threshold: a.edge_threshold,
        max_num_orientations: a.max_num_orientations,
        upright: a.upright,
        normalization: match a.normalization {
            NormArg::L1Root => Normalization::L1Root,
            NormArg::L2 => Normalization::L2,
        },
        roi: None,
        num_threads: a.threads,
        ..SiftOptions::colmap()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_flags_are_colmaps_options() {
        #[derive(clap::Parser)]
        struct W {
            #[command(flatten)]
            a: ExtractArgs,
        }
        use clap::Parser as _;
        let w = W::parse_from(["x", "img.jpg"]);
        assert_eq!(options(&w.a), SiftOptions::colmap());
        let w = W::parse_from(["x", "--grid", "8x6", "--octave-resolution", "4", "img.jpg"]);
        let o = options(&w.a);
        assert_eq!(
            o.cap,
            FeatureCap::Grid {
                cells_x: 8,
                cells_y: 6
            }
        );
        assert_eq!(o.peak_threshold, 0.02 / 4.0);
    }

    #[test]
    fn grid_and_paths() {
        assert_eq!(parse_grid("8x6"), Ok((8, 6)));
        assert!(parse_grid("8").is_err());
        let p = output_path(Path::new("/a/b/img.jpg"), None).expect("has name");
        assert_eq!(p, PathBuf::from("/a/b/img.jpg.txt"));
        let p = output_path(Path::new("img.jpg"), Some(Path::new("/o"))).expect("has name");
        assert_eq!(p, PathBuf::from("/o/img.jpg.txt"));
    }
}
