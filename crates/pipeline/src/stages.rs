//! The per-frame compute stages as plain functions (no channels, no async), so each can be
//! tested on small inputs: decode -> extract features -> detect (project + match, refine, a
//! second pass: `mapdelta_detect::FrameDetector`; then the single-frame change regions:
//! `mapdelta_change::change_regions`) -> annotate (draw boxes).
//! None of them does I/O: the source reads the image's bytes, the sinks write.

use image::RgbImage;
use mapdelta_change::{change_regions, ChangeRegion, ParallaxConfig, RegionConfig};
use mapdelta_detect::{
    CamFromWorld, FrameConfig, FrameDetection, FrameDetector, FrameFeatures, PoseUncertainty,
};
use mapdelta_geom::camera::Camera;
use mapdelta_map::Map;
use mapdelta_sift::{Extractor, GreyImage};

use crate::config::PipelineConfig;
use crate::counters::{DropReason, Stage, StageTimes};
use crate::sink::FrameResult;

/// Why a frame could not be processed, with the reason it is counted under.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{reason:?}: {message}")]
pub struct FrameDrop {
    /// Counter.
    pub reason: DropReason,
    /// Details for the log.
    pub message: String,
}

impl FrameDrop {
    /// A drop with a message.
    pub fn new(reason: DropReason, message: impl Into<String>) -> Self {
        Self {
            reason,
            message: message.into(),
        }
    }
}

/// A decoded frame: colour (for annotation and classification crops) and grey (for SIFT,
/// converted as COLMAP does).
#[derive(Debug, Clone)]
pub struct DecodedFrame {
    /// RGB pixels.
    pub rgb: RgbImage,
    /// Grey pixels.
    pub grey: GreyImage,
}

/// Decodes a whole JPEG or PNG within the default pixel budget
/// ([`mapdelta_imageio::ImageLimits::DEFAULT`]); a truncated or corrupt file is a `decode`
/// drop, never data. With `expected_size_px` = (width, height) a different size is a drop
/// (`image_size`), found from the header before any pixel is decoded: intrinsics are only
/// valid for their own image size.
pub fn decode_frame(
    bytes: &[u8],
    expected_size_px: Option<(u32, u32)>,
) -> Result<DecodedFrame, FrameDrop> {
    let decode_drop =
        |e: mapdelta_imageio::DecodeError| FrameDrop::new(DropReason::Decode, e.to_string());
    let (_, w, h) = mapdelta_imageio::probe(bytes).map_err(decode_drop)?;
    if let Some((ew, eh)) = expected_size_px {
        if (w, h) != (ew, eh) {
            return Err(FrameDrop::new(
                DropReason::ImageSize,
                format!("image is {w}x{h} px, the camera {ew}x{eh} px"),
            ));
        }
    }
    let img = mapdelta_imageio::decode(bytes, &mapdelta_imageio::ImageLimits::DEFAULT)
        .map_err(decode_drop)?;
    let rgb = img.to_rgb8();
    let (w, h) = rgb.dimensions();
    let grey = GreyImage::from_rgb(w as usize, h as usize, rgb.as_raw())
        .map_err(|e| FrameDrop::new(DropReason::Decode, e.to_string()))?;
    Ok(DecodedFrame { rgb, grey })
}

/// SIFT features of a grey image, converted to the detect crate's index-aligned form.
pub fn extract_features(
    extractor: &mut Extractor,
    grey: &GreyImage,
) -> Result<FrameFeatures, FrameDrop> {
    let f = extractor
        .extract(grey)
        .map_err(|e| FrameDrop::new(DropReason::Features, e.to_string()))?;
    Ok(features_from_sift(f))
}

/// Converts SIFT output (the shared `Keypoint` and `Descriptor` types; the responses are
/// dropped).
pub fn features_from_sift(f: mapdelta_sift::Features) -> FrameFeatures {
    FrameFeatures {
        keypoints: f.keypoints,
        descriptors: f.descriptors,
    }
}

/// A frame's result with its image: the decoded pixels while a later stage (classify crops,
/// annotation) still needs them, then the annotated image for the image sink.
#[derive(Debug)]
pub struct FrameWithImage {
    /// The frame's result so far.
    pub result: FrameResult,
    /// The image, when classifying or annotating (`None` otherwise).
    pub rgb: Option<RgbImage>,
}

/// The map and the detection parameters, shared read-only by all compute workers.
#[derive(Debug)]
pub struct Detector<D: AsRef<[u8]>> {
    /// The prior map.
    pub map: Map<D>,
    /// Intrinsics of the frames (the rig camera).
    pub camera: Camera,
    /// The per-frame chain's parameters.
    pub frame: FrameConfig,
    /// The single-frame change regions' parameters.
    pub regions: RegionConfig,
    /// The multi-view test's parameters (`None`: disabled, single-frame regions are the
    /// detections).
    pub parallax: Option<ParallaxConfig>,
    /// Frames further apart in exposure time are not multi-view neighbours, µs.
    pub max_neighbour_gap_us: u64,
}

impl<D: AsRef<[u8]>> Detector<D> {
    /// A detector from a checked config.
    pub fn new(map: Map<D>, camera: Camera, cfg: &PipelineConfig) -> Self {
        Self {
            map,
            camera,
            frame: cfg.detect.clone(),
            regions: cfg.change.regions.clone(),
            parallax: cfg.change.multi_view.then(|| cfg.change.parallax.clone()),
            max_neighbour_gap_us: cfg.change.max_neighbour_gap_us,
        }
    }
}

/// Which pose the final matching pass used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseSource {
    /// The pose from MAVLink (refinement off or not accepted).
    Mavlink,
    /// The pose refined from the first pass's matches.
    Refined,
}

/// Projects the map with the reported pose and its uncertainty, matches, refines the pose
/// and matches again when the refinement is accepted, and clusters what stayed unmatched, on
/// `frame_detector` (the compute worker's own: its scratch space, the matcher's grid, lanes
/// and result buffers sized for the largest frame so far, is kept from frame to frame).
/// Stage times go into `times`.
pub fn detect(
    frame_detector: &mut FrameDetector,
    det: &Detector<impl AsRef<[u8]>>,
    cam_from_world: &CamFromWorld,
    uncertainty: &PoseUncertainty,
    features: &FrameFeatures,
    times: &mut StageTimes,
) -> Result<(FrameDetection, Vec<ChangeRegion>), FrameDrop> {
    let d = frame_detector
        .detect(
            &det.map,
            &det.camera,
            cam_from_world,
            uncertainty,
            features,
            &det.frame,
        )
        .map_err(|e| FrameDrop::new(DropReason::Detect, e.to_string()))?;
    times.add_all(&d.timings);
    let regions = times
        .time(Stage::Regions, || {
            change_regions(
                features,
                &d.projection.points,
                &d.matches,
                (det.camera.width_px(), det.camera.height_px()),
                &det.regions,
            )
        })
        .map_err(|e| FrameDrop::new(DropReason::Detect, e.to_string()))?;
    Ok((d, regions))
}

/// Draws each box (`[x_min, y_min, x_max, y_max]`, max exclusive) as a `thickness_px` wide
/// outline, clipped to the image.
pub fn draw_boxes(img: &mut RgbImage, boxes: &[[f32; 4]], colour: [u8; 3], thickness_px: u32) {
    let (w, h) = img.dimensions();
    if w == 0 || h == 0 {
        return;
    }
    let clamp = |v: f32, hi: u32| -> u32 {
        if v.is_finite() {
            (v.max(0.0) as u32).min(hi)
        } else {
            0
        }
    };
    for b in boxes {
        let (x0, y0) = (clamp(b[0], w - 1), clamp(b[1], h - 1));
        let (x1, y1) = (
            clamp(b[2] - 1.0, w - 1).max(x0),
            clamp(b[3] - 1.0, h - 1).max(y0),
        );
        for t in 0..thickness_px {
            for x in x0..=x1 {
                for y in [y0.saturating_add(t).min(y1), y1.saturating_sub(t).max(y0)] {
                    img.put_pixel(x, y, image::Rgb(colour));
                }
            }
            for y in y0..=y1 {
                for x in [x0.saturating_add(t).min(x1), x1.saturating_sub(t).max(x0)] {
                    img.put_pixel(x, y, image::Rgb(colour));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_bytes(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 10) as u8, (y * 10) as u8, 7]));
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png)
            .expect("png");
        out.into_inner()
    }

    #[test]
    fn decode_checks_size_and_converts_to_grey_like_colmap() {
        let bytes = png_bytes(8, 6);
        let d = decode_frame(&bytes, Some((8, 6))).expect("decodes");
        assert_eq!(d.rgb.dimensions(), (8, 6));
        assert_eq!((d.grey.width(), d.grey.height()), (8, 6));
        let p = d.rgb.get_pixel(3, 2).0;
        assert_eq!(
            d.grey.pixels()[2 * 8 + 3],
            mapdelta_sift::grey_from_rgb_pixel(p[0], p[1], p[2])
        );
        let e = decode_frame(&bytes, Some((1280, 720))).expect_err("wrong size");
        assert_eq!(e.reason, DropReason::ImageSize);
        let e = decode_frame(b"\xff\xd8\xff garbage", None).expect_err("garbage");
        assert_eq!(e.reason, DropReason::Decode);
        let e = decode_frame(&bytes[..bytes.len() / 2], None).expect_err("truncated");
        assert_eq!(e.reason, DropReason::Decode);
        // A JPEG cut short: the image crate alone decodes it with a grey bottom.
        let rgb = RgbImage::from_fn(64, 48, |x, y| {
            image::Rgb([(x * 4) as u8, (y * 5) as u8, 40])
        });
        let mut jpeg = std::io::Cursor::new(Vec::new());
        rgb.write_to(&mut jpeg, image::ImageFormat::Jpeg)
            .expect("encode");
        let jpeg = jpeg.into_inner();
        assert!(image::load_from_memory(&jpeg[..jpeg.len() * 2 / 3]).is_ok());
        let e = decode_frame(&jpeg[..jpeg.len() * 2 / 3], None).expect_err("truncated JPEG");
        assert_eq!(e.reason, DropReason::Decode);
        assert!(e.message.contains("truncated JPEG"), "{}", e.message);
    }

    #[test]
    fn sift_features_convert_index_aligned() {
        let f = mapdelta_sift::Features {
            keypoints: vec![mapdelta_sift::Keypoint {
                x_px: 1.5,
                y_px: 2.5,
                scale_px: 3.0,
                orientation_rad: 0.25,
            }],
            descriptors: vec![[9u8; 128]],
            responses: vec![0.1],
        };
        let ff = features_from_sift(f);
        assert_eq!(ff.len(), 1);
        assert_eq!(ff.keypoints[0].x_px, 1.5);
        assert_eq!(ff.keypoints[0].orientation_rad, 0.25);
        assert_eq!(ff.descriptors[0][127], 9);
        assert!(ff.validate().is_ok());
    }

    #[test]
    fn boxes_are_drawn_inside_the_image() {
        let mut img = RgbImage::new(20, 10);
        draw_boxes(
            &mut img,
            &[[2.0, 3.0, 6.0, 8.0], [15.0, -5.0, 40.0, 40.0]],
            [255, 0, 0],
            1,
        );
        assert_eq!(img.get_pixel(2, 3).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(5, 7).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(4, 5).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(6, 8).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(19, 9).0, [255, 0, 0]);
        draw_boxes(&mut img, &[[f32::NAN, 0.0, 1.0, 1.0]], [0, 255, 0], 3);
    }
}
