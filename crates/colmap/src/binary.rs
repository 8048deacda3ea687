//! COLMAP's binary model format (`cameras.bin`, `images.bin`, `points3D.bin`).
//!
//! Layout, all little-endian, as COLMAP 3.8 `Reconstruction::Write*Binary` writes it:
//!
//! * `cameras.bin`: `u64` count, then per camera `u32` camera_id, `i32` model_id, `u64` width,
//!   `u64` height, `f64` × num_params(model_id).
//! * `images.bin`: `u64` count, then per image `u32` image_id, `f64` × 4 qvec (w, x, y, z),
//!   `f64` × 3 tvec, `u32` camera_id, name bytes + NUL, `u64` num_points2D, then per keypoint
//!   `f64` x, `f64` y, `i64` point3D_id (-1 = none).
//! * `points3D.bin`: `u64` count, then per point `u64` point3D_id, `f64` × 3 xyz, `u8` × 3 rgb,
//!   `f64` error, `u64` track_length, then per element `u32` image_id, `u32` point2D_idx.
//!
//! The reader never trusts a count: it is checked against the bytes left in the file before
//! anything is allocated for it, so a hostile count fails fast instead of allocating.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::camera_models::camera_model_by_id;
use crate::error::{ColmapError, Location, Result};
use crate::model::{Camera, Image, Point2D, Point3D, Reconstruction, TrackElement};
use crate::validate::{
    check_image_camera, check_observation_totals, check_track, validate_reconstruction,
};

/// File names of a binary model.
pub const CAMERAS_BIN: &str = "cameras.bin";
/// File names of a binary model.
pub const IMAGES_BIN: &str = "images.bin";
/// File names of a binary model.
pub const POINTS3D_BIN: &str = "points3D.bin";

/// Smallest possible encoded camera (SIMPLE_PINHOLE has 3 params, but the fixed part is 24).
const MIN_CAMERA_BYTES: u64 = 4 + 4 + 8 + 8;
/// Smallest image record: ids, pose, empty name (NUL), zero keypoints.
const MIN_IMAGE_BYTES: u64 = 4 + 7 * 8 + 4 + 1 + 8;
/// One keypoint record.
const POINT2D_BYTES: u64 = 8 + 8 + 8;
/// Smallest point record: id, xyz, rgb, error, zero-length track.
const MIN_POINT3D_BYTES: u64 = 8 + 3 * 8 + 3 + 8 + 8;
/// One track element.
const TRACK_ELEMENT_BYTES: u64 = 4 + 4;

/// The three files of a binary model, in memory.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct BinaryModel {
    /// Contents of `cameras.bin`.
    pub cameras: Vec<u8>,
    /// Contents of `images.bin`.
    pub images: Vec<u8>,
    /// Contents of `points3D.bin`.
    pub points3d: Vec<u8>,
}

/// Reads `cameras.bin`, `images.bin` and `points3D.bin` from `dir` and checks that they fit
/// together (see [`crate::validate_reconstruction`]).
pub fn read_binary_model(dir: &Path) -> Result<Reconstruction> {
    let read = |name: &str| -> Result<(PathBuf, Vec<u8>)> {
        let path = dir.join(name);
        let bytes = std::fs::read(&path).map_err(|source| ColmapError::Io {
            path: path.clone(),
            source,
        })?;
        Ok((path, bytes))
    };
    let (cameras_path, cameras) = read(CAMERAS_BIN)?;
    let (images_path, images) = read(IMAGES_BIN)?;
    let (points_path, points) = read(POINTS3D_BIN)?;
    parse_binary_model_at(
        &cameras_path,
        &cameras,
        &images_path,
        &images,
        &points_path,
        &points,
    )
}

/// Parses a binary model from memory. Errors name the files as `cameras.bin`, `images.bin`
/// and `points3D.bin`.
pub fn parse_binary_model(
    cameras_bin: &[u8],
    images_bin: &[u8],
    points3d_bin: &[u8],
) -> Result<Reconstruction> {
    parse_binary_model_at(
        Path::new(CAMERAS_BIN),
        cameras_bin,
        Path::new(IMAGES_BIN),
        images_bin,
        Path::new(POINTS3D_BIN),
        points3d_bin,
    )
}

fn parse_binary_model_at(
    cameras_path: &Path,
    cameras_bin: &[u8],
    images_path: &Path,
    images_bin: &[u8],
    points_path: &Path,
    points3d_bin: &[u8],
) -> Result<Reconstruction> {
    let cameras = parse_cameras(cameras_path, cameras_bin)?;
    let images = parse_images(images_path, images_bin, &cameras)?;
    let points3d = parse_points3d(points_path, points3d_bin, &images)?;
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

/// A bounds-checked little-endian cursor over one file.
struct Reader<'a> {
    path: &'a Path,
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn new(path: &'a Path, data: &'a [u8]) -> Self {
        Reader { path, data, pos: 0 }
    }

    fn offset(&self) -> u64 {
        self.pos as u64
    }

    fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    fn take<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N]> {
        let bytes = self
            .data
            .get(self.pos..)
            .and_then(|rest| rest.get(..N))
            .and_then(|b| <[u8; N]>::try_from(b).ok());
        match bytes {
            Some(b) => {
                self.pos += N;
                Ok(b)
            }
            None => Err(ColmapError::Truncated {
                path: self.path.to_path_buf(),
                offset: self.offset(),
                what,
                needed: N as u64,
                available: self.remaining() as u64,
            }),
        }
    }

    fn u8(&mut self, what: &'static str) -> Result<u8> {
        Ok(self.take::<1>(what)?[0])
    }

    fn u32(&mut self, what: &'static str) -> Result<u32> {
        self.take(what).map(u32::from_le_bytes)
    }

    fn i32(&mut self, what: &'static str) -> Result<i32> {
        self.take(what).map(i32::from_le_bytes)
    }

    fn u64(&mut self, what: &'static str) -> Result<u64> {
        self.take(what).map(u64::from_le_bytes)
    }

    fn i64(&mut self, what: &'static str) -> Result<i64> {
        self.take(what).map(i64::from_le_bytes)
    }

    fn f64(&mut self, what: &'static str) -> Result<f64> {
        let offset = self.offset();
        let v = f64::from_le_bytes(self.take(what)?);
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.value_error(offset, what, format!("not finite ({v})")))
        }
    }

    fn f64s<const N: usize>(&mut self, what: &'static str) -> Result<[f64; N]> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64(what)?;
        }
        Ok(out)
    }

    /// Reads a `u64` count of records that take at least `min_record_bytes` each and checks
    /// that they can fit in the rest of the file.
    fn count(&mut self, what: &'static str, min_record_bytes: u64) -> Result<usize> {
        let offset = self.offset();
        let count = self.u64(what)?;
        let available = self.remaining() as u64;
        let needed = count.saturating_mul(min_record_bytes);
        if needed > available {
            return Err(ColmapError::CountTooLarge {
                path: self.path.to_path_buf(),
                offset,
                what,
                count,
                needed,
                available,
            });
        }
        // needed <= available <= usize::MAX and min_record_bytes >= 1, so this fits.
        usize::try_from(count)
            .map_err(|_| self.value_error(offset, what, "count exceeds the address space".into()))
    }

    /// A NUL-terminated UTF-8 string.
    fn c_string(&mut self, what: &'static str) -> Result<String> {
        let offset = self.offset();
        let rest = self.data.get(self.pos..).unwrap_or_default();
        let Some(len) = rest.iter().position(|&b| b == 0) else {
            return Err(ColmapError::Truncated {
                path: self.path.to_path_buf(),
                offset,
                what,
                needed: rest.len() as u64 + 1,
                available: rest.len() as u64,
            });
        };
        let name = std::str::from_utf8(&rest[..len])
            .map_err(|e| self.value_error(offset, what, format!("not valid UTF-8: {e}")))?
            .to_owned();
        self.pos += len + 1;
        Ok(name)
    }

    fn value_error(&self, offset: u64, what: &'static str, reason: String) -> ColmapError {
        ColmapError::BinaryValue {
            path: self.path.to_path_buf(),
            offset,
            what,
            reason,
        }
    }

    fn finish(self) -> Result<()> {
        if self.remaining() == 0 {
            Ok(())
        } else {
            Err(ColmapError::TrailingBytes {
                path: self.path.to_path_buf(),
                offset: self.offset(),
                trailing: self.remaining() as u64,
            })
        }
    }
}

/// Parses `cameras.bin` (`path` only names the file in errors).
pub fn parse_cameras(path: &Path, data: &[u8]) -> Result<BTreeMap<u32, Camera>> {
    let mut r = Reader::new(path, data);
    let count = r.count("number of cameras", MIN_CAMERA_BYTES)?;
    let mut cameras = BTreeMap::new();
    for _ in 0..count {
        let record_offset = r.offset();
        let camera_id = r.u32("camera_id")?;
        let model_offset = r.offset();
        let model_id = r.i32("camera model_id")?;
        let Some(model) = camera_model_by_id(model_id) else {
            return Err(ColmapError::UnknownCameraModel {
                path: path.to_path_buf(),
                at: Location::ByteOffset {
                    offset: model_offset,
                },
                model: format!("id {model_id}"),
            });
        };
        let width_px = r.u64("camera width")?;
        let height_px = r.u64("camera height")?;
        let mut params = Vec::with_capacity(model.num_params);
        for _ in 0..model.num_params {
            params.push(r.f64("camera params")?);
        }
        let camera = Camera {
            camera_id,
            model_id,
            width_px,
            height_px,
            params,
        };
        if cameras.insert(camera_id, camera).is_some() {
            return Err(ColmapError::DuplicateId {
                path: path.to_path_buf(),
                at: Location::ByteOffset {
                    offset: record_offset,
                },
                kind: "camera",
                id: camera_id.into(),
            });
        }
    }
    r.finish()?;
    Ok(cameras)
}

/// Parses `images.bin`, checking each image's camera against `cameras` (`path` only names the
/// file in errors).
pub fn parse_images(
    path: &Path,
    data: &[u8],
    cameras: &BTreeMap<u32, Camera>,
) -> Result<BTreeMap<u32, Image>> {
    let mut r = Reader::new(path, data);
    let count = r.count("number of images", MIN_IMAGE_BYTES)?;
    let mut images = BTreeMap::new();
    for _ in 0..count {
        let record_offset = r.offset();
        let at = Location::ByteOffset {
            offset: record_offset,
        };
        let image_id = r.u32("image_id")?;
        let q_cam_from_world_wxyz = r.f64s::<4>("image qvec")?;
        let t_cam_from_world_m = r.f64s::<3>("image tvec")?;
        let camera_id = r.u32("image camera_id")?;
        let name = r.c_string("image name")?;
        let num_points2d = r.count("number of points2D", POINT2D_BYTES)?;
        let mut points2d = Vec::with_capacity(num_points2d);
        for _ in 0..num_points2d {
            let xy_px = r.f64s::<2>("point2D xy")?;
            let id_offset = r.offset();
            let raw = r.i64("point2D point3D_id")?;
            let point3d_id = match raw {
                -1 => None,
                id if id >= 0 => Some(id as u64),
                id => {
                    return Err(r.value_error(
                        id_offset,
                        "point2D point3D_id",
                        format!("{id} is neither -1 nor a valid id"),
                    ));
                }
            };
            points2d.push(Point2D { xy_px, point3d_id });
        }
        let image = Image {
            image_id,
            q_cam_from_world_wxyz,
            t_cam_from_world_m,
            camera_id,
            name,
            points2d,
        };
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
    r.finish()?;
    Ok(images)
}

/// Parses `points3D.bin`, checking each track against `images` (`path` only names the file in
/// errors). The whole-model check that every observing keypoint is in a track is done by
/// [`parse_binary_model`] / [`read_binary_model`].
pub fn parse_points3d(
    path: &Path,
    data: &[u8],
    images: &BTreeMap<u32, Image>,
) -> Result<BTreeMap<u64, Point3D>> {
    let mut r = Reader::new(path, data);
    let count = r.count("number of points3D", MIN_POINT3D_BYTES)?;
    let mut points = BTreeMap::new();
    for _ in 0..count {
        let at = Location::ByteOffset { offset: r.offset() };
        let point3d_id = r.u64("point3D_id")?;
        let xyz_world_m = r.f64s::<3>("point3D xyz")?;
        let rgb = [
            r.u8("point3D rgb")?,
            r.u8("point3D rgb")?,
            r.u8("point3D rgb")?,
        ];
        let error_px = r.f64("point3D error")?;
        let track_len = r.count("track length", TRACK_ELEMENT_BYTES)?;
        let mut track = Vec::with_capacity(track_len);
        for _ in 0..track_len {
            let image_id = r.u32("track image_id")?;
            let point2d_idx = r.u32("track point2D_idx")?;
            track.push(TrackElement {
                image_id,
                point2d_idx,
            });
        }
        let point = Point3D {
            point3d_id,
            xyz_world_m,
            rgb,
            error_px,
            track,
        };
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
    r.finish()?;
    Ok(points)
}

/// Encodes a model in COLMAP's binary format, after [`crate::validate_reconstruction`].
/// Records are written in id order.
pub fn encode_binary_model(recon: &Reconstruction) -> Result<BinaryModel> {
    validate_reconstruction(recon).map_err(|source| ColmapError::Inconsistent {
        path: PathBuf::from("(model in memory)"),
        at: Location::File,
        source,
    })?;
    let mut cameras = Vec::with_capacity(8 + recon.cameras.len() * 128);
    put_len(&mut cameras, recon.cameras.len());
    for cam in recon.cameras.values() {
        cameras.extend_from_slice(&cam.camera_id.to_le_bytes());
        cameras.extend_from_slice(&cam.model_id.to_le_bytes());
        cameras.extend_from_slice(&cam.width_px.to_le_bytes());
        cameras.extend_from_slice(&cam.height_px.to_le_bytes());
        for p in &cam.params {
            cameras.extend_from_slice(&p.to_le_bytes());
        }
    }

    let mut images = Vec::new();
    put_len(&mut images, recon.images.len());
    for im in recon.images.values() {
        if im.name.as_bytes().contains(&0) {
            return Err(ColmapError::CannotWrite {
                path: PathBuf::from(IMAGES_BIN),
                reason: format!("image {} name contains a NUL byte", im.image_id),
            });
        }
        images.extend_from_slice(&im.image_id.to_le_bytes());
        for v in im
            .q_cam_from_world_wxyz
            .iter()
            .chain(&im.t_cam_from_world_m)
        {
            images.extend_from_slice(&v.to_le_bytes());
        }
        images.extend_from_slice(&im.camera_id.to_le_bytes());
        images.extend_from_slice(im.name.as_bytes());
        images.push(0);
        put_len(&mut images, im.points2d.len());
        for p in &im.points2d {
            images.extend_from_slice(&p.xy_px[0].to_le_bytes());
            images.extend_from_slice(&p.xy_px[1].to_le_bytes());
            let id = match p.point3d_id {
                None => -1i64,
                Some(id) => i64::try_from(id).map_err(|_| ColmapError::CannotWrite {
                    path: PathBuf::from(IMAGES_BIN),
                    reason: format!("point3D id {id} does not fit COLMAP's signed 64-bit field"),
                })?,
            };
            images.extend_from_slice(&id.to_le_bytes());
        }
    }

    let mut points3d = Vec::new();
    put_len(&mut points3d, recon.points3d.len());
    for p in recon.points3d.values() {
        points3d.extend_from_slice(&p.point3d_id.to_le_bytes());
        for v in &p.xyz_world_m {
            points3d.extend_from_slice(&v.to_le_bytes());
        }
        points3d.extend_from_slice(&p.rgb);
        points3d.extend_from_slice(&p.error_px.to_le_bytes());
        put_len(&mut points3d, p.track.len());
        for te in &p.track {
            points3d.extend_from_slice(&te.image_id.to_le_bytes());
            points3d.extend_from_slice(&te.point2d_idx.to_le_bytes());
        }
    }
    Ok(BinaryModel {
        cameras,
        images,
        points3d,
    })
}

fn put_len(out: &mut Vec<u8>, len: usize) {
    out.extend_from_slice(&(len as u64).to_le_bytes());
}

/// Writes `cameras.bin`, `images.bin` and `points3D.bin` into `dir` (which must exist).
pub fn write_binary_model(dir: &Path, recon: &Reconstruction) -> Result<()> {
    let model = encode_binary_model(recon)?;
    for (name, bytes) in [
        (CAMERAS_BIN, &model.cameras),
        (IMAGES_BIN, &model.images),
        (POINTS3D_BIN, &model.points3d),
    ] {
        let path = dir.join(name);
        std::fs::write(&path, bytes).map_err(|source| ColmapError::Io { path, source })?;
    }
    Ok(())
}
