//! Read-only access to COLMAP's SQLite feature database (`database.db`).
//!
//! Tables used (COLMAP 3.8 schema): `cameras(camera_id, model, width, height, params BLOB
//! f64[], prior_focal_length)`, `images(image_id, name, camera_id, ...)`,
//! `keypoints(image_id, rows, cols, data BLOB f32[rows*cols])` and
//! `descriptors(image_id, rows, cols = 128, data BLOB u8[rows*128])`, all row-major
//! little-endian. Keypoint row `i` and descriptor row `i` of an image are keypoint
//! `POINT2D_IDX = i` of that image in the sparse model.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rusqlite::{Connection, OpenFlags, OptionalExtension};

use crate::camera_models::camera_model_by_id;
use crate::error::{ColmapError, Result};
use crate::model::Reconstruction;

/// Length of a SIFT descriptor.
pub const DESCRIPTOR_LEN: usize = 128;

/// A row of the `cameras` table.
#[derive(Debug, Clone, PartialEq)]
pub struct DbCamera {
    /// `camera_id`.
    pub camera_id: u32,
    /// COLMAP camera model id.
    pub model_id: i32,
    /// Image width in pixels.
    pub width_px: u64,
    /// Image height in pixels.
    pub height_px: u64,
    /// Model parameters in COLMAP's order (length checked against the model).
    pub params: Vec<f64>,
    /// Whether the focal length is a trusted prior.
    pub prior_focal_length: bool,
}

/// A row of the `images` table.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DbImage {
    /// `image_id` (equal to the sparse model's `IMAGE_ID`).
    pub image_id: u32,
    /// Image file name.
    pub name: String,
    /// The camera that took it.
    pub camera_id: u32,
}

/// The keypoints of one image: `len()` rows of `cols` f32 values, row-major.
///
/// Column layouts (COLMAP `FeatureKeypoint`): 2 = `x, y`; 4 = `x, y, scale, orientation`;
/// 6 = `x, y, a11, a12, a21, a22` (affine shape). Pixels with the first pixel centre at
/// (0.5, 0.5).
#[derive(Debug, Clone, PartialEq)]
pub struct Keypoints {
    /// Values per keypoint: 2, 4 or 6 (validated).
    pub cols: usize,
    /// `len() * cols` values.
    pub data: Vec<f32>,
}

impl Keypoints {
    /// Number of keypoints.
    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.cols).unwrap_or(0)
    }

    /// Whether there are no keypoints.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn row(&self, i: usize) -> Option<&[f32]> {
        self.data.get(i.checked_mul(self.cols)?..)?.get(..self.cols)
    }

    /// Position of keypoint `i` in pixels, `None` if `i` is out of range.
    pub fn xy(&self, i: usize) -> Option<[f32; 2]> {
        let r = self.row(i)?;
        Some([*r.first()?, *r.get(1)?])
    }

    /// Scale of keypoint `i` in pixels: column 2 of the 4-column form, `sqrt(|det A|)` of the
    /// affine 6-column form. `None` for 2-column keypoints or `i` out of range.
    ///
    /// COLMAP's own `FeatureKeypoint::ComputeScale` averages the two column norms of `A`;
    /// for SIFT's similarity shapes (no shear) both are equal.
    pub fn scale(&self, i: usize) -> Option<f32> {
        let r = self.row(i)?;
        match self.cols {
            4 => r.get(2).copied(),
            6 => {
                let (a11, a12, a21, a22) = (r[2], r[3], r[4], r[5]);
                Some((a11 * a22 - a12 * a21).abs().sqrt())
            }
            _ => None,
        }
    }

    /// Orientation of keypoint `i` in radians: column 3 of the 4-column form,
    /// `atan2(a21, a11)` of the affine 6-column form. `None` for 2-column keypoints or `i`
    /// out of range.
    pub fn orientation_rad(&self, i: usize) -> Option<f32> {
        let r = self.row(i)?;
        match self.cols {
            4 => r.get(3).copied(),
            6 => Some(r[4].atan2(r[2])),
            _ => None,
        }
    }
}

/// The SIFT descriptors of one image; row `i` belongs to keypoint `i`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Descriptors {
    /// One 128-byte descriptor per keypoint.
    pub data: Vec<[u8; DESCRIPTOR_LEN]>,
}

/// The descriptors of many 3D points' tracks, in one flat array (see
/// [`Database::track_descriptors`]).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TrackDescriptors {
    /// Point ids, ascending.
    point_ids: Vec<u64>,
    /// `offsets[i]..offsets[i + 1]` are point `i`'s descriptors; `len = point_ids.len() + 1`.
    offsets: Vec<usize>,
    descriptors: Vec<[u8; DESCRIPTOR_LEN]>,
}

impl TrackDescriptors {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.point_ids.len()
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.point_ids.is_empty()
    }

    /// The descriptors of point `point3d_id`'s track, in track order, or `None` if the point
    /// was not loaded.
    pub fn get(&self, point3d_id: u64) -> Option<&[[u8; DESCRIPTOR_LEN]]> {
        let i = self.point_ids.binary_search(&point3d_id).ok()?;
        self.slice(i)
    }

    fn slice(&self, i: usize) -> Option<&[[u8; DESCRIPTOR_LEN]]> {
        let (start, end) = (*self.offsets.get(i)?, *self.offsets.get(i + 1)?);
        self.descriptors.get(start..end)
    }

    /// `(point3d_id, descriptors of its track)` in ascending id order.
    pub fn iter(&self) -> impl Iterator<Item = (u64, &[[u8; DESCRIPTOR_LEN]])> + '_ {
        self.point_ids
            .iter()
            .enumerate()
            .filter_map(|(i, &id)| Some((id, self.slice(i)?)))
    }

    /// All descriptors, point after point.
    pub fn all(&self) -> &[[u8; DESCRIPTOR_LEN]] {
        &self.descriptors
    }
}

/// A COLMAP database opened read-only.
///
/// Opening never writes next to the file: when no `-wal` file exists the database is opened
/// with SQLite's `immutable=1` (no locks, no `-shm`), which also works on read-only
/// directories and media; the file must then not change while it is open. A database with a
/// pending `-wal` file is opened `mode=ro` so the WAL content is seen (SQLite then needs to
/// create or open the `-shm` file).
#[derive(Debug)]
pub struct Database {
    conn: Connection,
    path: PathBuf,
}

impl Database {
    /// Opens `path` read-only and checks that it is an SQLite database.
    pub fn open(path: &Path) -> Result<Self> {
        let meta = std::fs::metadata(path).map_err(|source| ColmapError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        if !meta.is_file() {
            return Err(ColmapError::Io {
                path: path.to_path_buf(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a regular file"),
            });
        }
        let sqlite_error = |source| ColmapError::Sqlite {
            path: path.to_path_buf(),
            table: "sqlite_master",
            source,
        };
        let path_str = path.to_str().ok_or_else(|| ColmapError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "path is not valid UTF-8",
            ),
        })?;
        let mut wal = path.as_os_str().to_owned();
        wal.push("-wal");
        let has_wal = std::fs::metadata(&wal)
            .map(|m| m.len() > 0)
            .unwrap_or(false);
        let uri = format!(
            "file:{}?{}",
            uri_encode_path(path_str),
            if has_wal { "mode=ro" } else { "immutable=1" }
        );
        let flags = OpenFlags::SQLITE_OPEN_READ_ONLY
            | OpenFlags::SQLITE_OPEN_URI
            | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let conn = Connection::open_with_flags(uri, flags).map_err(sqlite_error)?;
        // Opening is lazy: read the schema now so that "not a database" fails here.
        conn.query_row("SELECT count(*) FROM sqlite_master", [], |r| {
            r.get::<_, i64>(0)
        })
        .map_err(sqlite_error)?;
        Ok(Database {
            conn,
            path: path.to_path_buf(),
        })
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn sqlite(&self, table: &'static str) -> impl Fn(rusqlite::Error) -> ColmapError + '_ {
        move |source| ColmapError::Sqlite {
            path: self.path.clone(),
            table,
            source,
        }
    }

    fn value_error(
        &self,
        table: &'static str,
        row_id: i64,
        column: &'static str,
        reason: String,
    ) -> ColmapError {
        ColmapError::DbValue {
            path: self.path.clone(),
            table,
            row_id,
            column,
            reason,
        }
    }

    fn id_u32(
        &self,
        table: &'static str,
        row_id: i64,
        column: &'static str,
        v: i64,
    ) -> Result<u32> {
        u32::try_from(v)
            .map_err(|_| self.value_error(table, row_id, column, format!("{v} is not a valid id")))
    }

    /// All rows of `cameras`, by `camera_id`.
    pub fn cameras(&self) -> Result<Vec<DbCamera>> {
        const T: &str = "cameras";
        let mut stmt = self
            .conn
            .prepare("SELECT camera_id, model, width, height, params, prior_focal_length FROM cameras ORDER BY camera_id")
            .map_err(self.sqlite(T))?;
        let rows = stmt
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, i64>(1)?,
                    r.get::<_, i64>(2)?,
                    r.get::<_, i64>(3)?,
                    r.get::<_, Option<Vec<u8>>>(4)?,
                    r.get::<_, i64>(5)?,
                ))
            })
            .map_err(self.sqlite(T))?;
        let mut out = Vec::new();
        for row in rows {
            let (id, model, width, height, params, prior) = row.map_err(self.sqlite(T))?;
            let camera_id = self.id_u32(T, id, "camera_id", id)?;
            let model_id = i32::try_from(model)
                .ok()
                .and_then(camera_model_by_id)
                .ok_or_else(|| {
                    self.value_error(T, id, "model", format!("unknown camera model id {model}"))
                })?;
            let dim = |v: i64, column| {
                u64::try_from(v)
                    .map_err(|_| self.value_error(T, id, column, format!("{v} is negative")))
            };
            let (width_px, height_px) = (dim(width, "width")?, dim(height, "height")?);
            let blob = params.unwrap_or_default();
            let expected = model_id.num_params * 8;
            if blob.len() != expected {
                return Err(ColmapError::DbBlobSize {
                    path: self.path.clone(),
                    table: T,
                    row_id: id,
                    column: "params",
                    rows: model_id.num_params as i64,
                    cols: 1,
                    elem_size: 8,
                    expected: expected as u64,
                    got: blob.len(),
                });
            }
            let params: Vec<f64> = blob
                .chunks_exact(8)
                .map(|c| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(c);
                    f64::from_le_bytes(b)
                })
                .collect();
            out.push(DbCamera {
                camera_id,
                model_id: model_id.model_id,
                width_px,
                height_px,
                params,
                prior_focal_length: prior != 0,
            });
        }
        Ok(out)
    }

    /// All rows of `images` (id, name, camera), by `image_id`.
    pub fn images(&self) -> Result<Vec<DbImage>> {
        const T: &str = "images";
        let mut stmt = self
            .conn
            .prepare("SELECT image_id, name, camera_id FROM images ORDER BY image_id")
            .map_err(self.sqlite(T))?;
        let rows = stmt
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, i64>(2)?,
                ))
            })
            .map_err(self.sqlite(T))?;
        let mut out = Vec::new();
        for row in rows {
            let (id, name, camera) = row.map_err(self.sqlite(T))?;
            out.push(DbImage {
                image_id: self.id_u32(T, id, "image_id", id)?,
                name,
                camera_id: self.id_u32(T, id, "camera_id", camera)?,
            });
        }
        Ok(out)
    }

    /// Reads `rows`, `cols` and `data` of one image from `table`, checking the blob length.
    fn matrix(
        &self,
        table: &'static str,
        image_id: u32,
        elem_size: usize,
    ) -> Result<(usize, usize, Vec<u8>)> {
        let sql = match table {
            "keypoints" => "SELECT rows, cols, data FROM keypoints WHERE image_id = ?1",
            _ => "SELECT rows, cols, data FROM descriptors WHERE image_id = ?1",
        };
        let row = self
            .conn
            .prepare_cached(sql)
            .and_then(|mut stmt| {
                stmt.query_row([i64::from(image_id)], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, i64>(1)?,
                        r.get::<_, Option<Vec<u8>>>(2)?,
                    ))
                })
                .optional()
            })
            .map_err(self.sqlite(table))?;
        let Some((rows, cols, data)) = row else {
            return Err(ColmapError::DbMissingRow {
                path: self.path.clone(),
                table,
                image_id,
            });
        };
        let row_id = i64::from(image_id);
        let n_rows = usize::try_from(rows)
            .map_err(|_| self.value_error(table, row_id, "rows", format!("{rows} is negative")))?;
        let n_cols = usize::try_from(cols)
            .map_err(|_| self.value_error(table, row_id, "cols", format!("{cols} is negative")))?;
        let data = data.unwrap_or_default();
        let expected = n_rows
            .checked_mul(n_cols)
            .and_then(|n| n.checked_mul(elem_size));
        if expected != Some(data.len()) {
            return Err(ColmapError::DbBlobSize {
                path: self.path.clone(),
                table,
                row_id,
                column: "data",
                rows,
                cols,
                elem_size,
                expected: expected.map_or(u64::MAX, |e| e as u64),
                got: data.len(),
            });
        }
        Ok((n_rows, n_cols, data))
    }

    /// The keypoints of `image_id` (`rows` × `cols` f32, cols 2, 4 or 6).
    pub fn keypoints(&self, image_id: u32) -> Result<Keypoints> {
        const T: &str = "keypoints";
        // Check cols before the blob length so a wrong layout is named as such.
        let (_, cols, blob) = self.matrix(T, image_id, 4)?;
        if !matches!(cols, 2 | 4 | 6) {
            return Err(self.value_error(
                T,
                image_id.into(),
                "cols",
                format!("{cols} (expected 2, 4 or 6)"),
            ));
        }
        let data = blob
            .chunks_exact(4)
            .map(|c| {
                let mut b = [0u8; 4];
                b.copy_from_slice(c);
                f32::from_le_bytes(b)
            })
            .collect();
        Ok(Keypoints { cols, data })
    }

    /// The descriptors of `image_id` (`rows` × 128 u8).
    pub fn descriptors(&self, image_id: u32) -> Result<Descriptors> {
        const T: &str = "descriptors";
        let (_, cols, blob) = self.matrix(T, image_id, 1)?;
        if cols != DESCRIPTOR_LEN {
            return Err(self.value_error(
                T,
                image_id.into(),
                "cols",
                format!("{cols} (expected {DESCRIPTOR_LEN})"),
            ));
        }
        let data = blob
            .chunks_exact(DESCRIPTOR_LEN)
            .map(|c| {
                let mut d = [0u8; DESCRIPTOR_LEN];
                d.copy_from_slice(c);
                d
            })
            .collect();
        Ok(Descriptors { data })
    }

    /// The descriptors of every 3D point's track in `recon` (see
    /// [`Database::track_descriptors_of`]).
    pub fn track_descriptors(&self, recon: &Reconstruction) -> Result<TrackDescriptors> {
        let ids: Vec<u64> = recon.points3d.keys().copied().collect();
        self.track_descriptors_of(recon, &ids)
    }

    /// The descriptors of the tracks of the points `point3d_ids` (any order, duplicates
    /// ignored; ids not in `recon` are skipped) in one flat array.
    ///
    /// Each image's descriptor blob is read once and dropped after its rows are copied, so
    /// memory is one image blob plus 128 bytes per track element. Checks that the database
    /// belongs to the model: every image of a track exists in `images` with the same name and
    /// has as many descriptor rows as the model has keypoints for it.
    pub fn track_descriptors_of(
        &self,
        recon: &Reconstruction,
        point3d_ids: &[u64],
    ) -> Result<TrackDescriptors> {
        let mut point_ids: Vec<u64> = point3d_ids
            .iter()
            .copied()
            .filter(|id| recon.points3d.contains_key(id))
            .collect();
        point_ids.sort_unstable();
        point_ids.dedup();

        // Slots of every track element, grouped by image: (slot, point2d_idx, point3d_id).
        let mut offsets = Vec::with_capacity(point_ids.len() + 1);
        let mut by_image: BTreeMap<u32, Vec<(usize, u32, u64)>> = BTreeMap::new();
        let mut total = 0usize;
        offsets.push(0);
        for &id in &point_ids {
            let Some(point) = recon.points3d.get(&id) else {
                continue;
            };
            for te in &point.track {
                by_image
                    .entry(te.image_id)
                    .or_default()
                    .push((total, te.point2d_idx, id));
                total += 1;
            }
            offsets.push(total);
        }

        let db_names: BTreeMap<u32, String> = self
            .images()?
            .into_iter()
            .map(|im| (im.image_id, im.name))
            .collect();
        let mut descriptors = vec![[0u8; DESCRIPTOR_LEN]; total];
        for (image_id, elements) in by_image {
            let mismatch = |reason: String| ColmapError::DbModelMismatch {
                path: self.path.clone(),
                table: "images",
                image_id,
                reason,
            };
            let Some(db_name) = db_names.get(&image_id) else {
                return Err(mismatch(
                    "image of a model track is not in the database".into(),
                ));
            };
            if let Some(image) = recon.images.get(&image_id) {
                if &image.name != db_name {
                    return Err(mismatch(format!(
                        "name {db_name:?} differs from the model's {:?}",
                        image.name
                    )));
                }
            }
            let image_descriptors = self.descriptors(image_id)?;
            let rows = image_descriptors.data.len();
            if let Some(image) = recon.images.get(&image_id) {
                if image.points2d.len() != rows {
                    return Err(ColmapError::DbModelMismatch {
                        path: self.path.clone(),
                        table: "descriptors",
                        image_id,
                        reason: format!(
                            "{rows} rows, but the model has {} keypoints",
                            image.points2d.len()
                        ),
                    });
                }
            }
            for (slot, point2d_idx, point3d_id) in elements {
                let Some(d) = image_descriptors.data.get(point2d_idx as usize) else {
                    return Err(ColmapError::DbModelMismatch {
                        path: self.path.clone(),
                        table: "descriptors",
                        image_id,
                        reason: format!("point {point3d_id} track names row {point2d_idx}, but there are {rows} rows"),
                    });
                };
                if let Some(out) = descriptors.get_mut(slot) {
                    *out = *d;
                }
            }
        }
        Ok(TrackDescriptors {
            point_ids,
            offsets,
            descriptors,
        })
    }
}

/// Percent-encodes a path for an SQLite `file:` URI (everything but unreserved characters
/// and `/`).
fn uri_encode_path(path: &str) -> String {
    let mut out = String::with_capacity(path.len());
    for b in path.bytes() {
        if b.is_ascii_alphanumeric() || matches!(b, b'-' | b'.' | b'_' | b'~' | b'/') {
            out.push(char::from(b));
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uri_encoding_escapes_query_and_fragment_characters() {
        assert_eq!(
            uri_encode_path("/a b/c?d#e%f.db"),
            "/a%20b/c%3Fd%23e%25f.db"
        );
        assert_eq!(uri_encode_path("rel/x-y_z~.db"), "rel/x-y_z~.db");
    }

    #[test]
    fn keypoint_accessors_follow_the_column_layout() {
        let (s, o) = (2.5f32, 0.7f32);
        let affine = Keypoints {
            cols: 6,
            data: vec![
                10.0,
                20.0,
                s * o.cos(),
                -s * o.sin(),
                s * o.sin(),
                s * o.cos(),
            ],
        };
        assert_eq!(affine.len(), 1);
        assert_eq!(affine.xy(0), Some([10.0, 20.0]));
        assert!((affine.scale(0).expect("6-col scale") - s).abs() < 1e-6);
        assert!((affine.orientation_rad(0).expect("6-col orientation") - o).abs() < 1e-6);
        assert_eq!(affine.xy(1), None);
        let sim = Keypoints {
            cols: 4,
            data: vec![1.0, 2.0, 3.0, -0.5, 5.0, 6.0, 7.0, 0.25],
        };
        assert_eq!(sim.len(), 2);
        assert_eq!(sim.xy(1), Some([5.0, 6.0]));
        assert_eq!(sim.scale(1), Some(7.0));
        assert_eq!(sim.orientation_rad(0), Some(-0.5));
        let bare = Keypoints {
            cols: 2,
            data: vec![1.0, 2.0],
        };
        assert_eq!(bare.xy(0), Some([1.0, 2.0]));
        assert_eq!(bare.scale(0), None);
        assert_eq!(bare.orientation_rad(0), None);
    }
}
