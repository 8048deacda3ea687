//! The prior map and camera of a simulation: a map file, or the chimney fixture's COLMAP model
//! compiled in-process with `mapdelta-map`'s builder.

use std::path::{Path, PathBuf};

use mapdelta_geom::camera::Camera;
use mapdelta_geom::geodesy::Geodetic;
use mapdelta_map::{AlignedBytes, Map};

use crate::SimError;

/// The fixture folder relative to the workspace root (`../shared/fixtures/chimney`).
pub fn default_fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/chimney")
}

/// A loaded prior map with the camera that took the frames.
#[derive(Debug)]
pub struct Scene {
    /// The map.
    pub map: Map<AlignedBytes>,
    /// The camera (the map's first camera).
    pub camera: Camera,
    /// Where the map came from (for the ground truth file).
    pub source: String,
}

impl Scene {
    /// Opens a map file (`.mdm`).
    pub fn from_map_file(path: &Path) -> Result<Self, SimError> {
        let bytes = AlignedBytes::read_file(path).map_err(|e| SimError::Map {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let map = Map::from_bytes(bytes).map_err(|e| SimError::Map {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::from_map(map, path.display().to_string(), path)
    }

    /// Compiles the chimney fixture's COLMAP model (`map/sparse`, `map/database.db`,
    /// `geo_origin.json` under `fixture_dir`) into an in-memory map.
    pub fn from_fixture(fixture_dir: &Path) -> Result<Self, SimError> {
        let sparse = fixture_dir.join("map/sparse");
        let err = |path: &Path, message: String| SimError::Map {
            path: path.to_path_buf(),
            message,
        };
        let recon =
            mapdelta_colmap::read_model(&sparse).map_err(|e| err(&sparse, e.to_string()))?;
        let db_path = fixture_dir.join("map/database.db");
        let db =
            mapdelta_colmap::Database::open(&db_path).map_err(|e| err(&db_path, e.to_string()))?;
        let origin_path = fixture_dir.join("geo_origin.json");
        let origin = read_origin(&origin_path)?;
        let input = mapdelta_map::build::build_map_input(
            &recon,
            origin,
            |image_id| db.descriptors(image_id).map(|d| d.data),
            &mut |_, _, _| {},
        )
        .map_err(|e| err(&db_path, e.to_string()))?;
        let (bytes, _) =
            mapdelta_map::encode_map_to_bytes(&input, &mapdelta_map::WriteOptions::default())
                .map_err(|e| err(&sparse, e.to_string()))?;
        let map = Map::from_bytes(bytes).map_err(|e| err(&sparse, e.to_string()))?;
        Self::from_map(map, format!("fixture:{}", fixture_dir.display()), &sparse)
    }

    fn from_map(map: Map<AlignedBytes>, source: String, path: &Path) -> Result<Self, SimError> {
        let camera = map
            .cameras()
            .into_iter()
            .next()
            .ok_or_else(|| SimError::Map {
                path: path.to_path_buf(),
                message: "the map holds no camera".to_string(),
            })?;
        if map.is_empty() {
            return Err(SimError::Map {
                path: path.to_path_buf(),
                message: "the map holds no points".to_string(),
            });
        }
        Ok(Scene {
            map,
            camera,
            source,
        })
    }
}

fn read_origin(path: &Path) -> Result<Geodetic, SimError> {
    let text = std::fs::read_to_string(path).map_err(|e| SimError::Map {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| SimError::Map {
        path: path.to_path_buf(),
        message: format!("line {}: {e}", e.line()),
    })?;
    let field = |name: &str| {
        v.get(name)
            .and_then(serde_json::Value::as_f64)
            .ok_or_else(|| SimError::Map {
                path: path.to_path_buf(),
                message: format!("missing number `{name}`"),
            })
    };
    Ok(Geodetic::new(
        field("lat_deg")?,
        field("lon_deg")?,
        field("h_ellipsoid_m")?,
    ))
}
