//! `mapdelta map`: build a binary map from a COLMAP model, verify its checksums, inspect it.

use std::io::IsTerminal as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use mapdelta_geom::geodesy::Geodetic;
use mapdelta_map::build::{build_from_colmap_with_observations, default_database_path, BuildStage};
use mapdelta_map::free_space::DEFAULT_FREE_SPACE_VOXEL_M;
use mapdelta_map::summary::MapSummary;
use mapdelta_map::{
    write_map_file, write_map_file_with_free_space, FreeSpaceOptions, FreeSpaceStats, Map,
    WriteOptions,
};

/// Arguments of `mapdelta map`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: MapCommand,
}

#[derive(Debug, clap::Subcommand)]
enum MapCommand {
    /// Compile a COLMAP model (TXT or BIN) and its database into one binary map file.
    Build(BuildArgs),
    /// Check every checksum, the spatial index and the free-space map of a map file.
    Verify {
        /// The map file.
        file: PathBuf,
    },
    /// Print point count, bounds, cameras, descriptor statistics, free space, size and format
    /// version.
    #[command(visible_alias = "info")]
    Inspect {
        /// The map file.
        file: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Write a synthetic city-block map of N points (for benchmarks; no COLMAP needed).
    #[command(hide = true)]
    Synth {
        /// Number of points.
        #[arg(long)]
        points: usize,
        /// Random seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Debug, clap::Args)]
struct BuildArgs {
    /// Directory of the COLMAP sparse model (cameras/images/points3D as .bin or .txt).
    #[arg(long)]
    colmap: PathBuf,
    /// COLMAP database (default: DIR/database.db, else DIR/../database.db).
    #[arg(long)]
    database: Option<PathBuf>,
    /// WGS84 point at which the model's coordinates are local ENU metres:
    /// LAT,LON,H (degrees, degrees, ellipsoidal metres).
    #[arg(long, allow_hyphen_values = true, value_parser = parse_origin)]
    origin: Geodetic,
    /// Output map file (written to a temporary file, then renamed into place).
    #[arg(long)]
    out: PathBuf,
    /// Voxel size of the spatial index, metres (default: about 32 points per voxel).
    #[arg(long)]
    voxel_size_m: Option<f64>,
    /// Voxel size of the free-space map, metres.
    #[arg(long, default_value_t = DEFAULT_FREE_SPACE_VOXEL_M)]
    free_space_voxel_m: f64,
    /// Observation rays stop clearing space this far before their map point, metres
    /// (default: two free-space voxels).
    #[arg(long)]
    surface_margin_m: Option<f64>,
    /// Write no free-space map (a smaller file; `free_space()` is then `None`).
    #[arg(long)]
    no_free_space: bool,
}

fn parse_origin(s: &str) -> Result<Geodetic, String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [lat, lon, h] = parts[..] else {
        return Err(format!("expected LAT,LON,H, got {s:?}"));
    };
    let num = |name: &str, v: &str| {
        v.parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| format!("{name} {v:?} is not a number"))
    };
    let g = Geodetic {
        lat_deg: num("latitude", lat)?,
        lon_deg: num("longitude", lon)?,
        h_ellipsoid_m: num("height", h)?,
    };
    if !(-90.0..=90.0).contains(&g.lat_deg) || !(-180.0..=180.0).contains(&g.lon_deg) {
        return Err(format!("{s:?} is not a latitude/longitude in degrees"));
    }
    use mapdelta_map::{MAX_ORIGIN_HEIGHT_M, MIN_ORIGIN_HEIGHT_M};
    if !(MIN_ORIGIN_HEIGHT_M..=MAX_ORIGIN_HEIGHT_M).contains(&g.h_ellipsoid_m) {
        return Err(format!(
            "height {} m is outside {MIN_ORIGIN_HEIGHT_M}..{MAX_ORIGIN_HEIGHT_M} m (WGS84 ellipsoidal)",
            g.h_ellipsoid_m
        ));
    }
    Ok(g)
}

/// Runs `mapdelta map`.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        MapCommand::Build(b) => build(b),
        MapCommand::Verify { file } => verify(&file),
        MapCommand::Inspect { file, json } => inspect(&file, json),
        MapCommand::Synth { points, seed, out } => synth(points, seed, &out),
    }
}

fn build(args: BuildArgs) -> anyhow::Result<()> {
    let start = Instant::now();
    let database = match &args.database {
        Some(d) => d.clone(),
        None => default_database_path(&args.colmap)?,
    };
    let bar = std::io::stderr().is_terminal().then(|| {
        let bar = indicatif::ProgressBar::new(0);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{msg:12} [{bar:40}] {pos}/{len} {elapsed}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar
    });
    let mut progress = |stage: BuildStage, done: u64, total: u64| {
        if let Some(bar) = &bar {
            bar.set_message(match stage {
                BuildStage::Descriptors => "descriptors",
                BuildStage::Points => "points",
            });
            bar.set_length(total);
            bar.set_position(done);
        }
    };
    let (input, observations) =
        build_from_colmap_with_observations(&args.colmap, &database, args.origin, &mut progress)
            .with_context(|| {
                format!(
                    "building a map from {} and {}",
                    args.colmap.display(),
                    database.display()
                )
            })?;
    if let Some(bar) = &bar {
        bar.finish_and_clear();
    }
    let opts = WriteOptions {
        voxel_size_m: args.voxel_size_m,
        free_space: FreeSpaceOptions {
            voxel_size_m: args.free_space_voxel_m,
            surface_margin_m: args.surface_margin_m,
        },
        ..WriteOptions::default()
    };
    let summary = if args.no_free_space {
        write_map_file(&input, &opts, &args.out)
    } else {
        write_map_file_with_free_space(&input, &observations, &opts, &args.out)
    }
    .with_context(|| format!("writing {}", args.out.display()))?;
    eprintln!(
        "wrote {}: {} points, {} voxels of {:.3} m, {} bytes in {:.2} s",
        args.out.display(),
        summary.point_count,
        summary.voxel_count,
        summary.grid.voxel_size_m,
        summary.file_len,
        start.elapsed().as_secs_f64()
    );
    if let Some(fs) = &summary.free_space {
        eprintln!(
            "free space: {} in {:.2} s",
            free_space_line(fs),
            summary.free_space_seconds
        );
    }
    Ok(())
}

/// One line of free-space statistics.
fn free_space_line(fs: &FreeSpaceStats) -> String {
    format!(
        "{} voxels of {:.3} m (grid {} x {} x {}): {} free, {} occupied, {} uncertain; {} rays, margin {:.3} m, {} bytes",
        fs.voxel_count,
        fs.voxel_size_m,
        fs.dims[0],
        fs.dims[1],
        fs.dims[2],
        fs.free_count,
        fs.occupied_count,
        fs.voxel_count.saturating_sub(fs.free_count + fs.occupied_count),
        fs.ray_count,
        fs.surface_margin_m,
        fs.bytes
    )
}

fn open(file: &Path) -> anyhow::Result<Map> {
    Map::open(file).with_context(|| format!("opening map {}", file.display()))
}

fn verify(file: &Path) -> anyhow::Result<()> {
    let map = open(file)?;
    map.verify()
        .with_context(|| format!("verifying {}", file.display()))?;
    let free_space = match map.free_space() {
        Some(fs) => format!("free space of {} voxels", fs.stats().voxel_count),
        None => "no free space".to_string(),
    };
    outln!(
        "{}: OK ({} sections, {} points, {free_space}, {} bytes)",
        file.display(),
        map.sections().len(),
        map.len(),
        map.as_bytes().len()
    );
    Ok(())
}

fn inspect(file: &Path, json: bool) -> anyhow::Result<()> {
    let map = open(file)?;
    let s = MapSummary::of(&map);
    if json {
        outln!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    outln!("file            {}", file.display());
    outln!("format version  {}", s.format_version);
    outln!("created by      {}", s.created_by);
    outln!("file size       {} bytes", s.file_size_bytes);
    outln!("points          {}", s.point_count);
    outln!(
        "voxels          {} of {:.3} m (grid {} x {} x {})",
        s.voxel_count,
        s.voxel_size_m,
        s.grid_dims[0],
        s.grid_dims[1],
        s.grid_dims[2]
    );
    outln!(
        "origin          lat {:.9} deg, lon {:.9} deg, h {:.3} m (WGS84 ellipsoidal)",
        s.origin[0],
        s.origin[1],
        s.origin[2]
    );
    let (lo, hi) = (s.bounds_min_enu_m, s.bounds_max_enu_m);
    outln!(
        "bounds ENU      E {:.3}..{:.3} m, N {:.3}..{:.3} m, U {:.3}..{:.3} m",
        lo[0],
        hi[0],
        lo[1],
        hi[1],
        lo[2],
        hi[2]
    );
    let g = &s.bounds_geodetic;
    outln!(
        "bounds WGS84    lat {:.9}..{:.9} deg, lon {:.9}..{:.9} deg, h {:.3}..{:.3} m",
        g.lat_min_deg,
        g.lat_max_deg,
        g.lon_min_deg,
        g.lon_max_deg,
        g.h_min_m,
        g.h_max_m
    );
    for c in &s.cameras {
        outln!(
            "camera {:<8} {} {}x{} params {:?}",
            c.camera_id,
            c.model,
            c.width_px,
            c.height_px,
            c.params
        );
    }
    let stat = |name: &str, v: &Option<mapdelta_map::summary::Stats>, unit: &str| {
        if let Some(v) = v {
            outln!(
                "{name:<15} min {:.3}, mean {:.3}, max {:.3}{unit}",
                v.min,
                v.mean,
                v.max
            );
        }
    };
    stat("descriptor L2", &s.descriptor_l2_norm, "");
    outln!("zero descr.     {}", s.zero_descriptors);
    stat("track length", &s.track_len, "");
    stat("reproj. error", &s.reproj_error_px, " px");
    stat(
        "view cone",
        &s.view_cone_half_angle_deg,
        " deg (half-angle)",
    );
    stat("min distance", &s.min_distance_m, " m");
    stat("max distance", &s.max_distance_m, " m");
    match &s.free_space {
        Some(fs) => outln!("free space      {}", free_space_line(fs)),
        None => outln!("free space      none"),
    }
    for sec in &s.sections {
        outln!(
            "section {:<17} offset {:>12} length {:>12} crc32 {:#010x}",
            sec.name,
            sec.offset,
            sec.length,
            sec.crc32
        );
    }
    Ok(())
}

fn synth(points: usize, seed: u64, out: &Path) -> anyhow::Result<()> {
    let start = Instant::now();
    let input = mapdelta_map::synth::synthetic_map_input(points, seed);
    let summary = write_map_file(&input, &WriteOptions::default(), out)
        .with_context(|| format!("writing {}", out.display()))?;
    eprintln!(
        "wrote {}: {} points, {} voxels of {:.3} m, {} bytes in {:.2} s",
        out.display(),
        summary.point_count,
        summary.voxel_count,
        summary.grid.voxel_size_m,
        summary.file_len,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
