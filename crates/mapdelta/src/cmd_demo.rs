//! `mapdelta demo`: the main job on bundled data, no drone and no shared fixture needed.
//!
//! It runs the same code paths as the user-facing subcommands, in order:
//! 1. `map build` on the bundled COLMAP fixture (`tests/fixtures/colmap/chimney-small`, a real
//!    COLMAP 3.8 model of the chimney scene, 6 images) with the origin from its `geo_origin.json`;
//! 2. `map verify` and `map inspect` on the written map;
//! 3. `replay --eval` of the bundled recorded flight (`tests/fixtures/flights/chimney-change-5`:
//!    five frames and the PX4 `.tlog` of a real flight over the site, with a new object) through
//!    the real pipeline (SIFT, directed matching, the multi-view test, change tracks,
//!    classification): what changed, the score against the bundled ground truth, and the
//!    annotated images. (The thesis simulator is `mapdelta sim`.)

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use clap::Parser;

/// Arguments of `mapdelta demo`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The bundled COLMAP fixture (a sparse model folder with `sparse/`, `database.db`,
    /// `geo_origin.json`).
    #[arg(long, default_value_os_t = default_fixture())]
    fixture: PathBuf,
    /// Output folder (created): the map file and the simulator's output.
    #[arg(long, default_value_os_t = std::env::temp_dir().join("mapdelta-demo"))]
    out: PathBuf,
    /// The bundled recorded flight (frames.csv, frames/, flight.tlog, ground_truth.json).
    #[arg(long, default_value_os_t = repo_path("tests/fixtures/flights/chimney-change-5"))]
    flight: PathBuf,
    /// The camera-and-mount file of the flight.
    #[arg(long, default_value_os_t = repo_path("config/rig.toml"))]
    rig: PathBuf,
}

fn repo_path(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(rel)
}

fn default_fixture() -> PathBuf {
    repo_path("tests/fixtures/colmap/chimney-small")
}

/// Parses a subcommand's own arguments, so the demo runs exactly what a user would.
#[derive(Debug, Parser)]
struct Sub<T: clap::Args> {
    #[command(flatten)]
    args: T,
}

fn sub<T: clap::Args>(argv: &[OsString]) -> anyhow::Result<T> {
    Ok(Sub::<T>::try_parse_from(argv)
        .with_context(|| format!("demo arguments {argv:?}"))?
        .args)
}

#[derive(serde::Deserialize)]
struct GeoOrigin {
    lat_deg: f64,
    lon_deg: f64,
    h_ellipsoid_m: f64,
}

/// Runs `mapdelta demo`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let origin_path = args.fixture.join("geo_origin.json");
    let text = std::fs::read_to_string(&origin_path)
        .with_context(|| format!("reading {}", origin_path.display()))?;
    let origin: GeoOrigin = serde_json::from_str(&text)
        .with_context(|| format!("parsing {}", origin_path.display()))?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let map_file = args.out.join("chimney-small.mdm");
    let os = |s: &str| OsString::from(s);

    outln!("== map build");
    crate::cmd_map::run(sub(&[
        os("map"),
        os("build"),
        os("--colmap"),
        args.fixture.join("sparse").into_os_string(),
        os("--database"),
        args.fixture.join("database.db").into_os_string(),
        os("--origin"),
        os(&format!(
            "{},{},{}",
            origin.lat_deg, origin.lon_deg, origin.h_ellipsoid_m
        )),
        os("--out"),
        map_file.clone().into_os_string(),
    ])?)?;
    outln!("== map verify");
    crate::cmd_map::run(sub(&[
        os("map"),
        os("verify"),
        map_file.clone().into_os_string(),
    ])?)?;
    outln!("== map inspect");
    crate::cmd_map::run(sub(&[
        os("map"),
        os("inspect"),
        map_file.clone().into_os_string(),
    ])?)?;
    outln!("== replay --eval {}", args.flight.display());
    let annotated = args.out.join("annotated");
    crate::cmd_replay::run(sub(&[
        os("replay"),
        os("--map"),
        map_file.into_os_string(),
        os("--flight"),
        args.flight.clone().into_os_string(),
        os("--rig"),
        args.rig.clone().into_os_string(),
        os("--out"),
        args.out.join("detections.jsonl").into_os_string(),
        os("--speed"),
        os("max"),
        os("--eval"),
        os("--annotate"),
        annotated.clone().into_os_string(),
        os("--summary-json"),
        args.out.join("summary.json").into_os_string(),
    ])?)?;
    outln!("annotated images in {}", annotated.display());
    outln!("demo output in {}", args.out.display());
    Ok(())
}
