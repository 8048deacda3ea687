//! COLMAP's text model format (`cameras.txt`, `images.txt`, `points3D.txt`), COLMAP 3.8.
//!
//! Lines starting with `#` and empty lines are comments, except that in `images.txt` every
//! image takes two lines and the second (its POINTS2D, possibly empty) is always read.
//! COLMAP writes floats with 17 significant digits, which round-trips `f64` exactly, so a TXT
//! model loads to the same numbers as its BIN twin; the writer here prints the shortest
//! representation that round-trips.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use crate::camera_models::{camera_model_by_id, camera_model_by_name};
use crate::error::{ColmapError, Location, Result};
use crate::model::{Camera, Image, Point2D, Point3D, Reconstruction, TrackElement};
use crate::validate::{
    check_image_camera, check_observation_totals, check_track, validate_reconstruction,
};

/// File name of the cameras of a text model.
pub const CAMERAS_TXT: &str = "cameras.txt";
/// File name of the images of a text model.
pub const IMAGES_TXT: &str = "images.txt";
/// File name of the 3D points of a text model.
pub const POINTS3D_TXT: &str = "points3D.txt";

/// The three files of a text model, in memory.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TextModel {
    /// Contents of `cameras.txt`.
    pub cameras: String,
    /// Contents of `images.txt`.
    pub images: String,
    /// Contents of `points3D.txt`.
    pub points3d: String,
}

/// Reads `cameras.txt`, `images.txt` and `points3D.txt` from `dir` and checks that they fit
/// together (see [`crate::validate_reconstruction`]).
pub fn read_text_model(dir: &Path) -> Result<Reconstruction> {
    let read = |name: &str| -> Result<(PathBuf, String)> {
        let path = dir.join(name);
        let bytes = std::fs::read(&path).map_err(|source| ColmapError::Io {
            path: path.clone(),
            source,
        })?;
        let text = utf8(&path, bytes)?;
        Ok((path, text))
    };
    let (cameras_path, cameras) = read(CAMERAS_TXT)?;
    let (images_path, images) = read(IMAGES_TXT)?;
    let (points_path, points) = read(POINTS3D_TXT)?;
    parse_text_model_at(
        &cameras_path,
        &cameras,
        &images_path,
        &images,
        &points_path,
        &points,
    )
}

fn utf8(path: &Path, bytes: Vec<u8>) -> Result<String> {
    String::from_utf8(bytes).map_err(|e| {
        let valid = e.utf8_error().valid_up_to();
        let line = 1 + e
            .as_bytes()
            .iter()
            .take(valid)
            .filter(|&&b| b == b'\n')
            .count();
        ColmapError::NotUtf8 {
            path: path.to_path_buf(),
            line,
        }
    })
}

/// Parses a text model from memory. Errors name the files as `cameras.txt`, `images.txt` and
/// `points3D.txt`.
pub fn parse_text_model(
    cameras_txt: &str,
    images_txt: &str,
    points3d_txt: &str,
) -> Result<Reconstruction> {
    parse_text_model_at(
        Path::new(CAMERAS_TXT),
        cameras_txt,
        Path::new(IMAGES_TXT),
        images_txt,
        Path::new(POINTS3D_TXT),
        points3d_txt,
    )
}

fn parse_text_model_at(
    cameras_path: &Path,
    cameras_txt: &str,
    images_path: &Path,
    images_txt: &str,
    points_path: &Path,
    points3d_txt: &str,
) -> Result<Reconstruction> {
    let cameras = parse_cameras(cameras_path, cameras_txt)?;
    let images = parse_images(images_path, images_txt, &cameras)?;
    let points3d = parse_points3d(points_path, points3d_txt, &images)?;
    let recon = Reconstruction {
        cameras,
        images,
        points3d,
    };
    check_observation_totals(&recon).map_err(|source| ColmapError::Inconsistent {
        path: images_path.to_path_buf(),
        at: Location::File,
        source,
    })?;
    Ok(recon)
}

/// Parses one field; `field` is only turned into a name on error.
struct Fields<'a> {
    path: &'a Path,
    line: usize,
}

impl Fields<'_> {
    fn parse<T: FromStr>(&self, value: &str, field: impl FnOnce() -> String) -> Result<T>
    where
        T::Err: std::fmt::Display,
    {
        value
            .parse::<T>()
            .map_err(|e| self.error(value, field(), e.to_string()))
    }

    fn float(&self, value: &str, field: impl FnOnce() -> String) -> Result<f64> {
        match value.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(_) => Err(self.error(value, field(), "not finite".into())),
            Err(e) => Err(self.error(value, field(), e.to_string())),
        }
    }

    fn error(&self, value: &str, field: String, reason: String) -> ColmapError {
        ColmapError::Field {
            path: self.path.to_path_buf(),
            line: self.line,
            field,
            value: value.chars().take(64).collect(),
            reason,
        }
    }

    fn count_error(
        &self,
        record: &'static str,
        expected: &'static str,
        found: usize,
    ) -> ColmapError {
        ColmapError::FieldCount {
            path: self.path.to_path_buf(),
            line: self.line,
            record,
            expected,
            found,
        }
    }
}

/// Data lines (not comments, not blank) with their 1-based line numbers.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn parse_cameras(path: &Path, text: &str) -> Result<BTreeMap<u32, Camera>> {
    let mut cameras = BTreeMap::new();
    for (line, l) in data_lines(text) {
        let f = Fields { path, line };
        let tokens: Vec<&str> = l.split_ascii_whitespace().collect();
        let [id, model_name, width, height, params @ ..] = tokens.as_slice() else {
            return Err(f.count_error("camera", "4 + the model's parameter count", tokens.len()));
        };
        let camera_id: u32 = f.parse(id, || "CAMERA_ID".into())?;
        let at = Location::Line { line };
        let Some(model) = camera_model_by_name(model_name) else {
            return Err(ColmapError::UnknownCameraModel {
                path: path.to_path_buf(),
                at,
                model: model_name.chars().take(64).collect(),
            });
        };
        let width_px: u64 = f.parse(width, || "WIDTH".into())?;
        let height_px: u64 = f.parse(height, || "HEIGHT".into())?;
        if params.len() != model.num_params {
            return Err(ColmapError::ParamCount {
                path: path.to_path_buf(),
                at,
                camera_id,
                model: model.name,
                expected: model.num_params,
                found: params.len(),
            });
        }
        let params = params
            .iter()
            .enumerate()
            .map(|(k, p)| f.float(p, || format!("PARAMS[{k}]")))
            .collect::<Result<Vec<f64>>>()?;
        let camera = Camera {
            camera_id,
            model_id: model.model_id,
            width_px,
            height_px,
            params,
        };
        if cameras.insert(camera_id, camera).is_some() {
            return Err(ColmapError::DuplicateId {
                path: path.to_path_buf(),
                at,
                kind: "camera",
                id: camera_id.into(),
            });
        }
    }
    Ok(cameras)
}

/// Splits off `n` whitespace-separated fields; the rest of the line (trimmed) is returned as
/// the last element, so an image name may contain spaces.
fn split_head(line: &str, n: usize) -> (Vec<&str>, &str) {
    let mut head = Vec::with_capacity(n);
    let mut rest = line.trim_start();
    while head.len() < n && !rest.is_empty() {
        let end = rest
            .find(|c: char| c.is_ascii_whitespace())
            .unwrap_or(rest.len());
        head.push(&rest[..end]);
        rest = rest[end..].trim_start();
    }
    (head, rest.trim_end())
}

fn parse_images(
    path: &Path,
    text: &str,
    cameras: &BTreeMap<u32, Camera>,
) -> Result<BTreeMap<u32, Image>> {
    let mut images = BTreeMap::new();
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l));
    while let Some((line, raw)) = lines.next() {
        let l = raw.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let f = Fields { path, line };
        let (head, name) = split_head(l, 9);
        if head.len() < 9 || name.is_empty() {
            return Err(f.count_error(
                "image",
                "10 (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME)",
                head.len(),
            ));
        }
        let image_id: u32 = f.parse(head[0], || "IMAGE_ID".into())?;
        const POSE_FIELDS: [&str; 7] = ["QW", "QX", "QY", "QZ", "TX", "TY", "TZ"];
        let mut pose = [0.0; 7];
        for (k, v) in pose.iter_mut().enumerate() {
            *v = f.float(head[1 + k], || POSE_FIELDS[k].into())?;
        }
        let camera_id: u32 = f.parse(head[8], || "CAMERA_ID".into())?;

        let Some((points_line, points_raw)) = lines.next() else {
            return Err(ColmapError::MissingPoints2DLine {
                path: path.to_path_buf(),
                line,
                image_id,
            });
        };
        let fp = Fields {
            path,
            line: points_line,
        };
        let tokens: Vec<&str> = points_raw.split_ascii_whitespace().collect();
        if !tokens.len().is_multiple_of(3) {
            return Err(fp.count_error(
                "POINTS2D",
                "3 per keypoint (X Y POINT3D_ID)",
                tokens.len(),
            ));
        }
        let mut points2d = Vec::with_capacity(tokens.len() / 3);
        for (k, chunk) in tokens.chunks_exact(3).enumerate() {
            let x = fp.float(chunk[0], || format!("POINTS2D[{k}].X"))?;
            let y = fp.float(chunk[1], || format!("POINTS2D[{k}].Y"))?;
            let raw_id: i64 = fp.parse(chunk[2], || format!("POINTS2D[{k}].POINT3D_ID"))?;
            let point3d_id = match raw_id {
                -1 => None,
                id if id >= 0 => Some(id as u64),
                _ => {
                    return Err(fp.error(
                        chunk[2],
                        format!("POINTS2D[{k}].POINT3D_ID"),
                        "neither -1 nor a valid id".into(),
                    ))
                }
            };
            points2d.push(Point2D {
                xy_px: [x, y],
                point3d_id,
            });
        }
        let image = Image {
            image_id,
            q_cam_from_world_wxyz: [pose[0], pose[1], pose[2], pose[3]],
            t_cam_from_world_m: [pose[4], pose[5], pose[6]],
            camera_id,
            name: name.to_owned(),
            points2d,
        };
        let at = Location::Line { line };
        check_image_camera(cameras, &image).map_err(|source| ColmapError::Inconsistent {
            path: path.to_path_buf(),
            at,
            source,
        })?;
        if images.insert(image_id, image).is_some() {
            return Err(ColmapError::DuplicateId {
                path: path.to_path_buf(),
                at,
                kind: "image",
                id: image_id.into(),
            });
        }
    }
    Ok(images)
}

fn parse_points3d(
    path: &Path,
    text: &str,
    images: &BTreeMap<u32, Image>,
) -> Result<BTreeMap<u64, Point3D>> {
    let mut points = BTreeMap::new();
    for (line, l) in data_lines(text) {
        let f = Fields { path, line };
        let tokens: Vec<&str> = l.split_ascii_whitespace().collect();
        if tokens.len() < 8 || !(tokens.len() - 8).is_multiple_of(2) {
            return Err(f.count_error(
                "point3D",
                "8 + 2 per track element (POINT3D_ID X Y Z R G B ERROR TRACK[] as IMAGE_ID POINT2D_IDX)",
                tokens.len(),
            ));
        }
        let point3d_id: u64 = f.parse(tokens[0], || "POINT3D_ID".into())?;
        let xyz_world_m = [
            f.float(tokens[1], || "X".into())?,
            f.float(tokens[2], || "Y".into())?,
            f.float(tokens[3], || "Z".into())?,
        ];
        let rgb = [
            f.parse::<u8>(tokens[4], || "R".into())?,
            f.parse::<u8>(tokens[5], || "G".into())?,
            f.parse::<u8>(tokens[6], || "B".into())?,
        ];
        let error_px = f.float(tokens[7], || "ERROR".into())?;
        let track = tokens[8..]
            .chunks_exact(2)
            .enumerate()
            .map(|(k, pair)| {
                Ok(TrackElement {
                    image_id: f.parse(pair[0], || format!("TRACK[{k}].IMAGE_ID"))?,
                    point2d_idx: f.parse(pair[1], || format!("TRACK[{k}].POINT2D_IDX"))?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let point = Point3D {
            point3d_id,
            xyz_world_m,
            rgb,
            error_px,
            track,
        };
        let at = Location::Line { line };
        check_track(images, &point).map_err(|source| ColmapError::Inconsistent {
            path: path.to_path_buf(),
            at,
            source,
        })?;
        if points.insert(point3d_id, point).is_some() {
            return Err(ColmapError::DuplicateId {
                path: path.to_path_buf(),
                at,
                kind: "point3D",
                id: point3d_id,
            });
        }
    }
    Ok(points)
}

/// Encodes a model in COLMAP's text format (with COLMAP's header comments), after
/// [`crate::validate_reconstruction`]. Records are written in id order.
pub fn encode_text_model(recon: &Reconstruction) -> Result<TextModel> {
    validate_reconstruction(recon).map_err(|source| ColmapError::Inconsistent {
        path: PathBuf::from("(model in memory)"),
        at: Location::File,
        source,
    })?;
    // Writing into a String cannot fail; `let _ =` keeps clippy quiet without unwrap.
    let mut cameras = String::new();
    cameras.push_str("# Camera list with one line of data per camera:\n");
    cameras.push_str("#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
    let _ = writeln!(cameras, "# Number of cameras: {}", recon.cameras.len());
    for cam in recon.cameras.values() {
        // validate_reconstruction checked the model id.
        let name = camera_model_by_id(cam.model_id).map_or("UNKNOWN", |m| m.name);
        let _ = write!(
            cameras,
            "{} {} {} {}",
            cam.camera_id, name, cam.width_px, cam.height_px
        );
        for p in &cam.params {
            let _ = write!(cameras, " {p:?}");
        }
        cameras.push('\n');
    }

    let mut images = String::new();
    let observations: usize = recon.points3d.values().map(|p| p.track.len()).sum();
    let mean_obs = if recon.images.is_empty() {
        0.0
    } else {
        observations as f64 / recon.images.len() as f64
    };
    images.push_str("# Image list with two lines of data per image:\n");
    images.push_str("#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n");
    images.push_str("#   POINTS2D[] as (X, Y, POINT3D_ID)\n");
    let _ = writeln!(
        images,
        "# Number of images: {}, mean observations per image: {mean_obs:?}",
        recon.images.len()
    );
    for im in recon.images.values() {
        if im.name.is_empty() || im.name.contains(['\n', '\r']) || im.name.trim() != im.name {
            return Err(ColmapError::CannotWrite {
                path: PathBuf::from(IMAGES_TXT),
                reason: format!(
                    "image {} name {:?} is empty, has a line break or leading/trailing whitespace",
                    im.image_id, im.name
                ),
            });
        }
        let [qw, qx, qy, qz] = im.q_cam_from_world_wxyz;
        let [tx, ty, tz] = im.t_cam_from_world_m;
        let _ = writeln!(
            images,
            "{} {qw:?} {qx:?} {qy:?} {qz:?} {tx:?} {ty:?} {tz:?} {} {}",
            im.image_id, im.camera_id, im.name
        );
        for (k, p) in im.points2d.iter().enumerate() {
            if k > 0 {
                images.push(' ');
            }
            let id = p.point3d_id.map_or(-1i128, i128::from);
            let _ = write!(images, "{:?} {:?} {id}", p.xy_px[0], p.xy_px[1]);
        }
        images.push('\n');
    }

    let mut points3d = String::new();
    let mean_track = if recon.points3d.is_empty() {
        0.0
    } else {
        observations as f64 / recon.points3d.len() as f64
    };
    points3d.push_str("# 3D point list with one line of data per point:\n");
    points3d
        .push_str("#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
    let _ = writeln!(
        points3d,
        "# Number of points: {}, mean track length: {mean_track:?}",
        recon.points3d.len()
    );
    for p in recon.points3d.values() {
        let [x, y, z] = p.xyz_world_m;
        let [r, g, b] = p.rgb;
        let _ = write!(
            points3d,
            "{} {x:?} {y:?} {z:?} {r} {g} {b} {:?}",
            p.point3d_id, p.error_px
        );
        for te in &p.track {
            let _ = write!(points3d, " {} {}", te.image_id, te.point2d_idx);
        }
        points3d.push('\n');
    }
    Ok(TextModel {
        cameras,
        images,
        points3d,
    })
}

/// Writes `cameras.txt`, `images.txt` and `points3D.txt` into `dir` (which must exist).
pub fn write_text_model(dir: &Path, recon: &Reconstruction) -> Result<()> {
    let model = encode_text_model(recon)?;
    for (name, text) in [
        (CAMERAS_TXT, &model.cameras),
        (IMAGES_TXT, &model.images),
        (POINTS3D_TXT, &model.points3d),
    ] {
        let path = dir.join(name);
        std::fs::write(&path, text).map_err(|source| ColmapError::Io { path, source })?;
    }
    Ok(())
}
