//! `mapdelta demo`: the main job on bundled data, no drone and no shared fixture needed.
//!
//! It runs the same code paths as the user-facing subcommands, in order:
//! 1. `map build` on the bundled COLMAP fixture (`tests/fixtures/colmap/chimney-small`, a real
//!    COLMAP 3.8 model of the chimney scene, 6 images) with the origin from its `geo_origin.json`;
//! 2. `map verify` and `map inspect` on the written map;
//! 3. `sim --trial 2` on that map: simulated views with a new object under the thesis's
//!    "Trial 2" noise, scored against their ground truth.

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
    /// Simulator seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Number of simulated frames.
    #[arg(long, default_value_t = 6)]
    frames: usize,
}

fn default_fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/colmap/chimney-small")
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
    outln!("== sim --trial 2");
    crate::cmd_sim::run(sub(&[
        os("sim"),
        os("--trial"),
        os("2"),
        os("--map"),
        map_file.into_os_string(),
        os("--seed"),
        os(&args.seed.to_string()),
        os("--frames"),
        os(&args.frames.to_string()),
        os("--out"),
        args.out.join("sim").into_os_string(),
        os("--annotate"),
    ])?)?;
    outln!("demo output in {}", args.out.display());
    Ok(())
}
