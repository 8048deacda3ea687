//! Consistency checks between cameras, images and 3D points of a [`Reconstruction`].

use std::collections::BTreeMap;

use crate::camera_models::camera_model_by_id;
use crate::error::ModelError;
use crate::model::{Camera, Image, Point3D, Reconstruction};

/// Checks everything the readers check, on a model built in memory: ids equal their map keys,
/// known camera models with the right parameter count, finite numbers, images name existing
/// cameras, and every track element and every observing keypoint agree with each other.
///
/// The writers call this before writing, so that what they write reads back.
pub fn validate_reconstruction(recon: &Reconstruction) -> Result<(), ModelError> {
    for (&key, camera) in &recon.cameras {
        if key != camera.camera_id {
            return Err(ModelError::KeyMismatch {
                kind: "camera",
                key: key.into(),
                id: camera.camera_id.into(),
            });
        }
        check_camera(camera)?;
    }
    for (&key, image) in &recon.images {
        if key != image.image_id {
            return Err(ModelError::KeyMismatch {
                kind: "image",
                key: key.into(),
                id: image.image_id.into(),
            });
        }
        check_image_finite(image)?;
        check_image_camera(&recon.cameras, image)?;
    }
    for (&key, point) in &recon.points3d {
        if key != point.point3d_id {
            return Err(ModelError::KeyMismatch {
                kind: "point3D",
                key,
                id: point.point3d_id,
            });
        }
        check_point_finite(point)?;
        check_track(&recon.images, point)?;
    }
    check_observation_totals(recon)
}

/// Known model id and matching parameter count; finite parameters.
pub(crate) fn check_camera(camera: &Camera) -> Result<(), ModelError> {
    let Some(model) = camera_model_by_id(camera.model_id) else {
        return Err(ModelError::UnknownCameraModel {
            camera_id: camera.camera_id,
            model_id: camera.model_id,
        });
    };
    if camera.params.len() != model.num_params {
        return Err(ModelError::ParamCount {
            camera_id: camera.camera_id,
            model: model.name,
            expected: model.num_params,
            found: camera.params.len(),
        });
    }
    for &p in &camera.params {
        finite(p, || format!("camera {} params", camera.camera_id))?;
    }
    Ok(())
}

fn finite(value: f64, what: impl FnOnce() -> String) -> Result<(), ModelError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(ModelError::NonFinite {
            what: what(),
            value,
        })
    }
}

fn check_image_finite(image: &Image) -> Result<(), ModelError> {
    for &v in image
        .q_cam_from_world_wxyz
        .iter()
        .chain(&image.t_cam_from_world_m)
    {
        finite(v, || format!("image {} pose", image.image_id))?;
    }
    for (idx, p) in image.points2d.iter().enumerate() {
        for &v in &p.xy_px {
            finite(v, || format!("image {} keypoint {idx} xy", image.image_id))?;
        }
    }
    Ok(())
}

fn check_point_finite(point: &Point3D) -> Result<(), ModelError> {
    for &v in point
        .xyz_world_m
        .iter()
        .chain(std::iter::once(&point.error_px))
    {
        finite(v, || format!("point {} xyz/error", point.point3d_id))?;
    }
    Ok(())
}

/// The image's camera is in the model.
pub(crate) fn check_image_camera(
    cameras: &BTreeMap<u32, Camera>,
    image: &Image,
) -> Result<(), ModelError> {
    if cameras.contains_key(&image.camera_id) {
        Ok(())
    } else {
        Err(ModelError::ImageMissingCamera {
            image_id: image.image_id,
            camera_id: image.camera_id,
        })
    }
}

/// Every track element names an existing image and keypoint, that keypoint observes this point,
/// and no element is listed twice.
pub(crate) fn check_track(
    images: &BTreeMap<u32, Image>,
    point: &Point3D,
) -> Result<(), ModelError> {
    let point3d_id = point.point3d_id;
    for (element, te) in point.track.iter().enumerate() {
        let Some(image) = images.get(&te.image_id) else {
            return Err(ModelError::TrackMissingImage {
                point3d_id,
                element,
                image_id: te.image_id,
            });
        };
        let Some(p2d) = image.points2d.get(te.point2d_idx as usize) else {
            return Err(ModelError::TrackPoint2DOutOfRange {
                point3d_id,
                element,
                image_id: te.image_id,
                point2d_idx: te.point2d_idx,
                num_points2d: image.points2d.len(),
            });
        };
        if p2d.point3d_id != Some(point3d_id) {
            return Err(ModelError::TrackObservationMismatch {
                point3d_id,
                element,
                image_id: te.image_id,
                point2d_idx: te.point2d_idx,
                observed: p2d.point3d_id,
            });
        }
    }
    if point.track.len() > 1 {
        let mut sorted = point.track.clone();
        sorted.sort_unstable();
        if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
            return Err(ModelError::DuplicateTrackElement {
                point3d_id,
                image_id: w[0].image_id,
                point2d_idx: w[0].point2d_idx,
            });
        }
    }
    Ok(())
}

/// After every track passed [`check_track`]: the keypoints that observe a point are exactly
/// the track elements. Tracks map injectively onto observing keypoints, so equal totals prove
/// a bijection; only on a mismatch are the keypoints searched for the culprit.
pub(crate) fn check_observation_totals(recon: &Reconstruction) -> Result<(), ModelError> {
    let track_total: usize = recon.points3d.values().map(|p| p.track.len()).sum();
    let observing = recon
        .images
        .values()
        .map(|im| {
            im.points2d
                .iter()
                .filter(|p| p.point3d_id.is_some())
                .count()
        })
        .sum::<usize>();
    if track_total == observing {
        return Ok(());
    }
    for image in recon.images.values() {
        for (idx, p2d) in image.points2d.iter().enumerate() {
            let Some(point3d_id) = p2d.point3d_id else {
                continue;
            };
            // Keypoint counts come from a parsed file and are below u32::MAX in any
            // consistent model; a larger index cannot be in a track.
            let point2d_idx = u32::try_from(idx).unwrap_or(u32::MAX);
            let Some(point) = recon.points3d.get(&point3d_id) else {
                return Err(ModelError::Point2DMissingPoint3D {
                    image_id: image.image_id,
                    point2d_idx,
                    point3d_id,
                });
            };
            let listed = point
                .track
                .iter()
                .any(|te| te.image_id == image.image_id && te.point2d_idx as usize == idx);
            if !listed {
                return Err(ModelError::Point2DNotInTrack {
                    image_id: image.image_id,
                    point2d_idx,
                    point3d_id,
                });
            }
        }
    }
    // Not reached when every track passed check_track, but never claim what was not proved.
    Err(ModelError::ObservationCount {
        track_elements: track_total,
        observing_keypoints: observing,
    })
}
