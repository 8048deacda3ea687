//! Compiling a COLMAP reconstruction (plus its descriptors) into a [`MapInput`].
//!
//! Per point: the position (the model's world frame is the map's ENU frame), the track's medoid
//! descriptor, the viewing cone and distance range from the observing camera centres, the track
//! length and COLMAP's reprojection error.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mapdelta_colmap::{ColmapError, Database, Reconstruction};
use mapdelta_geom::geodesy::Geodetic;
use mapdelta_geom::pose::{Camera as CameraFrame, Pose, World};
use nalgebra::Vector3;

use crate::error::MapError;
use crate::format::{CameraRecord, PointVisibility, MAX_ABS_COORD_M};
use crate::free_space::Observations;
use crate::writer::MapInput;

/// A 128-byte SIFT descriptor.
pub type Descriptor = [u8; 128];

/// Largest number of track descriptors the medoid is computed over; longer tracks use an
/// evenly strided subset of this size (keeps the O(m^2) medoid bounded on huge tracks).
pub const MEDOID_MAX_CANDIDATES: usize = 64;

/// Errors of [`build_map_input`].
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// A point's track is empty.
    #[error("point3D {point3d_id}: empty track")]
    EmptyTrack {
        /// COLMAP `POINT3D_ID`.
        point3d_id: u64,
    },
    /// A track names an image the model does not have.
    #[error("point3D {point3d_id}: track element {element} names image {image_id}, which is not in the model")]
    MissingImage {
        /// COLMAP `POINT3D_ID`.
        point3d_id: u64,
        /// Index in the track.
        element: usize,
        /// The image id.
        image_id: u32,
    },
    /// A track names a keypoint beyond the image's descriptor rows.
    #[error("point3D {point3d_id}: track element {element} names keypoint {point2d_idx} of image {image_id}, but the database holds {rows} descriptors for it")]
    MissingKeypoint {
        /// COLMAP `POINT3D_ID`.
        point3d_id: u64,
        /// Index in the track.
        element: usize,
        /// The image id.
        image_id: u32,
        /// The keypoint index.
        point2d_idx: u32,
        /// Descriptor rows of that image.
        rows: usize,
    },
    /// An image's pose is invalid.
    #[error("image {image_id}: invalid pose: {message}")]
    BadPose {
        /// COLMAP `IMAGE_ID`.
        image_id: u32,
        /// What is wrong.
        message: String,
    },
    /// A camera cannot be stored.
    #[error("camera {camera_id}: {message}")]
    BadCamera {
        /// COLMAP `CAMERA_ID`.
        camera_id: u32,
        /// What is wrong.
        message: String,
    },
    /// A point's position cannot be stored.
    #[error("point3D {point3d_id}: position {xyz_m:?} m is not finite or beyond {MAX_ABS_COORD_M} m of the origin")]
    BadPosition {
        /// COLMAP `POINT3D_ID`.
        point3d_id: u64,
        /// The position.
        xyz_m: [f64; 3],
    },
    /// Reading an image's descriptors failed.
    #[error("descriptors of image {image_id}: {source}")]
    Descriptors {
        /// COLMAP `IMAGE_ID`.
        image_id: u32,
        /// The reader's error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// The COLMAP model or database could not be read.
    #[error(transparent)]
    Colmap(#[from] ColmapError),
    /// No database was given and none was found beside the model.
    #[error("no database.db in {} or its parent; pass --database", .model_dir.display())]
    NoDatabase {
        /// The model directory.
        model_dir: PathBuf,
    },
    /// The map could not be written or validated.
    #[error(transparent)]
    Map(#[from] MapError),
}

/// The database used when none is given: `DIR/database.db`, else `DIR/../database.db`.
pub fn default_database_path(model_dir: &Path) -> Result<PathBuf, BuildError> {
    let here = model_dir.join("database.db");
    if here.is_file() {
        return Ok(here);
    }
    if let Some(parent) = model_dir.parent() {
        let up = parent.join("database.db");
        if up.is_file() {
            return Ok(up);
        }
    }
    Err(BuildError::NoDatabase {
        model_dir: model_dir.to_path_buf(),
    })
}

/// The database does not belong to the model.
#[derive(Debug, thiserror::Error)]
pub enum DatabaseMismatch {
    /// The model's image is not in the database.
    #[error("image {image_id} ({name}) of the model is not in the database's images table")]
    MissingImage {
        /// COLMAP `IMAGE_ID`.
        image_id: u32,
        /// The model's image name.
        name: String,
    },
    /// Same id, different image.
    #[error("image {image_id} is {model_name:?} in the model but {db_name:?} in the database")]
    NameMismatch {
        /// COLMAP `IMAGE_ID`.
        image_id: u32,
        /// Name in the model.
        model_name: String,
        /// Name in the database.
        db_name: String,
    },
    /// The descriptor rows do not match the model's keypoints.
    #[error("image {image_id} has {model_keypoints} keypoints in the model but {db_rows} descriptor rows in the database")]
    RowMismatch {
        /// COLMAP `IMAGE_ID`.
        image_id: u32,
        /// Keypoints in the model.
        model_keypoints: usize,
        /// Rows in the database.
        db_rows: usize,
    },
    /// Reading failed.
    #[error(transparent)]
    Colmap(#[from] ColmapError),
}

/// Reads the COLMAP model in `model_dir` (BIN or TXT) and its descriptors from `database`,
/// and compiles them into a [`MapInput`] (see [`build_map_input`]). Checks that the database
/// belongs to the model: each observed image has the same name in both and as many descriptor
/// rows as the model has keypoints.
pub fn build_from_colmap(
    model_dir: &Path,
    database: &Path,
    origin: Geodetic,
    progress: &mut dyn FnMut(BuildStage, u64, u64),
) -> Result<MapInput, BuildError> {
    let recon = mapdelta_colmap::read_model(model_dir)?;
    build_from_model(&recon, database, origin, progress)
}

/// [`build_from_colmap`], plus the [`Observations`] of the model's points (index-aligned with
/// the returned input), for a map with a free-space map
/// ([`crate::write_map_file_with_free_space`]).
pub fn build_from_colmap_with_observations(
    model_dir: &Path,
    database: &Path,
    origin: Geodetic,
    progress: &mut dyn FnMut(BuildStage, u64, u64),
) -> Result<(MapInput, Observations), BuildError> {
    let recon = mapdelta_colmap::read_model(model_dir)?;
    let input = build_from_model(&recon, database, origin, progress)?;
    let obs = observations_of(&recon)?;
    Ok((input, obs))
}

fn build_from_model(
    recon: &Reconstruction,
    database: &Path,
    origin: Geodetic,
    progress: &mut dyn FnMut(BuildStage, u64, u64),
) -> Result<MapInput, BuildError> {
    let db = Database::open(database)?;
    let db_names: BTreeMap<u32, String> = db
        .images()?
        .into_iter()
        .map(|i| (i.image_id, i.name))
        .collect();
    let descriptors_of = |image_id: u32| -> Result<Vec<Descriptor>, DatabaseMismatch> {
        let img = recon.images.get(&image_id);
        let model_name = img.map(|i| i.name.clone()).unwrap_or_default();
        let db_name = db_names
            .get(&image_id)
            .ok_or_else(|| DatabaseMismatch::MissingImage {
                image_id,
                name: model_name.clone(),
            })?;
        if *db_name != model_name {
            return Err(DatabaseMismatch::NameMismatch {
                image_id,
                model_name,
                db_name: db_name.clone(),
            });
        }
        let rows = db.descriptors(image_id)?.data;
        let model_keypoints = img.map(|i| i.points2d.len()).unwrap_or(0);
        if rows.len() != model_keypoints {
            return Err(DatabaseMismatch::RowMismatch {
                image_id,
                model_keypoints,
                db_rows: rows.len(),
            });
        }
        Ok(rows)
    };
    build_map_input(recon, origin, descriptors_of, progress)
}

/// Camera centre of every image of the model, ENU metres, by `IMAGE_ID`.
fn camera_centers(recon: &Reconstruction) -> Result<BTreeMap<u32, Vector3<f64>>, BuildError> {
    let mut centers = BTreeMap::new();
    for img in recon.images.values() {
        let pose = Pose::<CameraFrame, World>::from_wxyz_translation(
            img.q_cam_from_world_wxyz,
            img.t_cam_from_world_m,
        )
        .map_err(|e| BuildError::BadPose {
            image_id: img.image_id,
            message: e.to_string(),
        })?;
        let c = pose.center_in_a();
        if !c.iter().all(|v| v.is_finite()) {
            return Err(BuildError::BadPose {
                image_id: img.image_id,
                message: "camera centre is not finite".to_string(),
            });
        }
        centers.insert(img.image_id, c);
    }
    Ok(centers)
}

/// The observation rays of a model: for each point, in the order [`build_map_input`] stores
/// them (ascending `POINT3D_ID`), the images of its track, as indices into the camera centres
/// of the model's images (ascending `IMAGE_ID`). An image that sees a point twice counts once.
pub fn observations_of(recon: &Reconstruction) -> Result<Observations, BuildError> {
    let centers = camera_centers(recon)?;
    let index_of: BTreeMap<u32, u32> = centers
        .keys()
        .enumerate()
        .map(|(i, &id)| (id, i as u32))
        .collect();
    let mut tracks = Vec::with_capacity(recon.points3d.len());
    for p in recon.points3d.values() {
        let mut cams = Vec::with_capacity(p.track.len());
        for (element, t) in p.track.iter().enumerate() {
            let i = index_of.get(&t.image_id).ok_or(BuildError::MissingImage {
                point3d_id: p.point3d_id,
                element,
                image_id: t.image_id,
            })?;
            cams.push(*i);
        }
        cams.sort_unstable();
        cams.dedup();
        tracks.push(cams);
    }
    let centers_enu_m = centers.values().map(|c| [c.x, c.y, c.z]).collect();
    Ok(Observations::from_tracks(centers_enu_m, tracks))
}

/// Progress of a build, reported to a callback.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BuildStage {
    /// Reading descriptors image by image: `done` of `total` images.
    Descriptors,
    /// Computing medoids and view cones: `done` of `total` points.
    Points,
}

/// Squared L2 distance between two descriptors.
pub fn distance_sq(a: &Descriptor, b: &Descriptor) -> u32 {
    a.iter()
        .zip(b.iter())
        .map(|(&x, &y)| {
            let d = i32::from(x) - i32::from(y);
            (d * d) as u32
        })
        .sum()
}

/// Index of the medoid of `descs`: the descriptor whose summed L2 distance to the others is
/// smallest (ties: the lowest index). For more than [`MEDOID_MAX_CANDIDATES`] descriptors,
/// candidates and references are an evenly strided subset. `None` if `descs` is empty.
pub fn medoid_index(descs: &[Descriptor]) -> Option<usize> {
    if descs.is_empty() {
        return None;
    }
    let m = descs.len();
    let subset: Vec<usize> = if m <= MEDOID_MAX_CANDIDATES {
        (0..m).collect()
    } else {
        (0..MEDOID_MAX_CANDIDATES)
            .map(|k| k * m / MEDOID_MAX_CANDIDATES)
            .collect()
    };
    let mut best: Option<(f64, usize)> = None;
    for &i in &subset {
        let sum: f64 = subset
            .iter()
            .filter(|&&j| j != i)
            .map(|&j| f64::from(distance_sq(&descs[i], &descs[j])).sqrt())
            .sum();
        if best.is_none_or(|(b, _)| sum < b) {
            best = Some((sum, i));
        }
    }
    best.map(|(_, i)| i)
}

/// Viewing cone and distance range of a point seen from `camera_centers_enu_m`.
pub fn visibility_from_centers(
    point_enu_m: &Vector3<f64>,
    camera_centers_enu_m: &[Vector3<f64>],
    reproj_error_px: f64,
    track_len: usize,
) -> PointVisibility {
    let mut sum = Vector3::zeros();
    let mut dirs = Vec::with_capacity(camera_centers_enu_m.len());
    let mut dmin = f64::INFINITY;
    let mut dmax: f64 = 0.0;
    for c in camera_centers_enu_m {
        let v = c - point_enu_m;
        let d = v.norm();
        if !(d.is_finite() && d > 0.0) {
            continue;
        }
        dmin = dmin.min(d);
        dmax = dmax.max(d);
        let u = v / d;
        sum += u;
        dirs.push(u);
    }
    let mean = if sum.norm() > 1e-9 {
        sum.normalize()
    } else {
        dirs.first().copied().unwrap_or_else(Vector3::z)
    };
    let cos_max = dirs
        .iter()
        .map(|u| mean.dot(u))
        .fold(1.0_f64, f64::min)
        .clamp(-1.0, 1.0);
    if dirs.is_empty() {
        dmin = 0.0;
    }
    PointVisibility {
        mean_view_dir_enu: [mean.x as f32, mean.y as f32, mean.z as f32],
        cos_max_view_angle: cos_max as f32,
        min_distance_m: dmin as f32,
        max_distance_m: dmax as f32,
        reproj_error_px: if reproj_error_px.is_finite() {
            reproj_error_px as f32
        } else {
            f32::MAX
        },
        track_len: track_len.min(usize::from(u16::MAX)) as u16,
        reserved: 0,
    }
}

/// Compiles a reconstruction into a [`MapInput`]. `descriptors_of_image(image_id)` returns the
/// image's descriptor rows (row `i` = keypoint `POINT2D_IDX` i); it is called once per image
/// that observes a point, in image id order. `progress(stage, done, total)` is called as work
/// advances.
pub fn build_map_input<E>(
    recon: &Reconstruction,
    origin: Geodetic,
    mut descriptors_of_image: impl FnMut(u32) -> Result<Vec<Descriptor>, E>,
    progress: &mut dyn FnMut(BuildStage, u64, u64),
) -> Result<MapInput, BuildError>
where
    E: std::error::Error + Send + Sync + 'static,
{
    let mut cameras = Vec::with_capacity(recon.cameras.len());
    for cam in recon.cameras.values() {
        let dim = |v: u64| {
            u32::try_from(v).map_err(|_| BuildError::BadCamera {
                camera_id: cam.camera_id,
                message: format!("image size {v} px does not fit 32 bits"),
            })
        };
        cameras.push(CameraRecord {
            camera_id: cam.camera_id,
            model_id: cam.model_id,
            width_px: dim(cam.width_px)?,
            height_px: dim(cam.height_px)?,
            params: cam.params.clone(),
        });
    }
    let centers = camera_centers(recon)?;

    let n = recon.points3d.len();
    let mut positions = Vec::with_capacity(n);
    let mut visibility = Vec::with_capacity(n);
    let mut point_ids = Vec::with_capacity(n);
    // Track descriptors of point k live at obs[track_start[k] .. track_start[k + 1]].
    let mut track_start = Vec::with_capacity(n + 1);
    // Per image: (slot in `obs`, keypoint index, point id, element index).
    let mut wanted: BTreeMap<u32, Vec<(usize, u32, u64, usize)>> = BTreeMap::new();
    let mut total_obs = 0usize;
    let mut centers_buf = Vec::new();
    for p in recon.points3d.values() {
        if p.track.is_empty() {
            return Err(BuildError::EmptyTrack {
                point3d_id: p.point3d_id,
            });
        }
        let xyz = p.xyz_world_m;
        if !xyz
            .iter()
            .all(|v| v.is_finite() && v.abs() <= f64::from(MAX_ABS_COORD_M))
        {
            return Err(BuildError::BadPosition {
                point3d_id: p.point3d_id,
                xyz_m: xyz,
            });
        }
        centers_buf.clear();
        track_start.push(total_obs);
        for (element, t) in p.track.iter().enumerate() {
            let c = centers.get(&t.image_id).ok_or(BuildError::MissingImage {
                point3d_id: p.point3d_id,
                element,
                image_id: t.image_id,
            })?;
            centers_buf.push(*c);
            wanted.entry(t.image_id).or_default().push((
                total_obs,
                t.point2d_idx,
                p.point3d_id,
                element,
            ));
            total_obs += 1;
        }
        let x = Vector3::new(xyz[0], xyz[1], xyz[2]);
        visibility.push(visibility_from_centers(
            &x,
            &centers_buf,
            p.error_px,
            p.track.len(),
        ));
        positions.push([xyz[0] as f32, xyz[1] as f32, xyz[2] as f32]);
        point_ids.push(p.point3d_id);
    }
    track_start.push(total_obs);

    let mut obs: Vec<Descriptor> = vec![[0u8; 128]; total_obs];
    let n_images = wanted.len() as u64;
    for (done, (image_id, list)) in wanted.iter().enumerate() {
        let rows = descriptors_of_image(*image_id).map_err(|e| BuildError::Descriptors {
            image_id: *image_id,
            source: Box::new(e),
        })?;
        for &(slot, kp, point3d_id, element) in list {
            let d = rows.get(kp as usize).ok_or(BuildError::MissingKeypoint {
                point3d_id,
                element,
                image_id: *image_id,
                point2d_idx: kp,
                rows: rows.len(),
            })?;
            if let Some(dst) = obs.get_mut(slot) {
                *dst = *d;
            }
        }
        progress(BuildStage::Descriptors, done as u64 + 1, n_images);
    }

    let mut descriptors = Vec::with_capacity(n);
    let step = (n / 100).max(1);
    for k in 0..n {
        let (a, b) = (track_start[k], track_start[k + 1]);
        let track = obs.get(a..b).unwrap_or(&[]);
        let m = medoid_index(track).unwrap_or(0);
        descriptors.push(track.get(m).copied().unwrap_or([0u8; 128]));
        if (k + 1).is_multiple_of(step) || k + 1 == n {
            progress(BuildStage::Points, k as u64 + 1, n as u64);
        }
    }
    Ok(MapInput {
        origin,
        cameras,
        positions_enu_m: positions,
        descriptors,
        visibility,
        point_ids,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn desc(v: &[(usize, u8)]) -> Descriptor {
        let mut d = [0u8; 128];
        for &(i, x) in v {
            d[i] = x;
        }
        d
    }

    #[test]
    fn medoid_is_robust_to_an_outlier_view() {
        // Four similar descriptors and one outlier: the medoid is one of the four, and the
        // one closest to their centre.
        let descs = [
            desc(&[(0, 100), (1, 10)]),
            desc(&[(0, 102), (1, 12)]),
            desc(&[(0, 101), (1, 11)]),
            desc(&[(0, 99), (1, 13)]),
            desc(&[(0, 0), (1, 0), (5, 250), (6, 250)]),
        ];
        assert_eq!(medoid_index(&descs), Some(2));
        assert_eq!(medoid_index(&[]), None);
        assert_eq!(medoid_index(&descs[..1]), Some(0));
        // Brute force reference with the full sum of L2 distances.
        let mut best = (f64::INFINITY, 0);
        for i in 0..descs.len() {
            let s: f64 = (0..descs.len())
                .map(|j| f64::from(distance_sq(&descs[i], &descs[j])).sqrt())
                .sum();
            if s < best.0 {
                best = (s, i);
            }
        }
        assert_eq!(best.1, 2);
    }

    #[test]
    fn medoid_of_long_track_is_a_member() {
        let descs: Vec<Descriptor> = (0..300)
            .map(|i| desc(&[(i % 128, (i % 200) as u8)]))
            .collect();
        let m = medoid_index(&descs).unwrap();
        assert!(m < descs.len());
    }

    #[test]
    fn view_cone_of_two_cameras() {
        let p = Vector3::new(0.0, 0.0, 0.0);
        // Cameras 10 m east and 10 m north, both at 45 degrees from the mean direction.
        let c = [Vector3::new(10.0, 0.0, 0.0), Vector3::new(0.0, 20.0, 0.0)];
        let v = visibility_from_centers(&p, &c, 0.5, 2);
        let s = std::f32::consts::FRAC_1_SQRT_2;
        assert!((v.mean_view_dir_enu[0] - s).abs() < 1e-6);
        assert!((v.mean_view_dir_enu[1] - s).abs() < 1e-6);
        assert!(v.mean_view_dir_enu[2].abs() < 1e-6);
        assert!((v.cos_max_view_angle - s).abs() < 1e-6);
        assert_eq!(v.min_distance_m, 10.0);
        assert_eq!(v.max_distance_m, 20.0);
        assert_eq!(v.track_len, 2);
        assert_eq!(v.reproj_error_px, 0.5);
    }
}
