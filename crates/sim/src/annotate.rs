//! Pictures like the thesis figures: the camera view of a simulated frame with the projected
//! map points (grey), matched features (blue), unmatched features (red), cluster members
//! (yellow), rejected candidate boxes (orange), accepted change regions (green) and the true
//! object box (white).

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::view::SimFrame;
use crate::SimError;

const BACKGROUND: Rgb<u8> = Rgb([24, 24, 28]);
const PROJECTED: Rgb<u8> = Rgb([110, 110, 110]);
const MATCHED: Rgb<u8> = Rgb([60, 120, 255]);
const UNMATCHED: Rgb<u8> = Rgb([230, 40, 40]);
const CLUSTER: Rgb<u8> = Rgb([250, 220, 40]);
const REJECTED: Rgb<u8> = Rgb([255, 150, 0]);
const ACCEPTED: Rgb<u8> = Rgb([40, 230, 80]);
const TRUTH: Rgb<u8> = Rgb([255, 255, 255]);

/// Renders `frame` at `width` x `height` pixels.
pub fn render(frame: &SimFrame, width: u32, height: u32) -> RgbImage {
    let mut img = RgbImage::from_pixel(width, height, BACKGROUND);
    for p in &frame.projected {
        put(&mut img, p.pixel_px[0], p.pixel_px[1], PROJECTED);
    }
    let mut matched = vec![false; frame.features.len()];
    for m in &frame.matches.matches {
        if let Some(v) = matched.get_mut(m.feature_index as usize) {
            *v = true;
        }
    }
    let mut in_cluster = vec![false; frame.features.len()];
    for c in &frame.candidates {
        for &f in &c.feature_indices {
            if let Some(v) = in_cluster.get_mut(f as usize) {
                *v = true;
            }
        }
    }
    for ((kp, &m), &c) in frame
        .features
        .keypoints
        .iter()
        .zip(&matched)
        .zip(&in_cluster)
    {
        let colour = if m {
            MATCHED
        } else if c {
            CLUSTER
        } else {
            UNMATCHED
        };
        dot(&mut img, kp.x_px, kp.y_px, colour);
    }
    if let Some(b) = frame.gt_bbox_px {
        rect(
            &mut img,
            [b[0] as f32, b[1] as f32, b[2] as f32, b[3] as f32],
            TRUTH,
            1,
        );
    }
    for c in frame.candidates.iter().filter(|c| !c.accepted) {
        rect(&mut img, c.bbox_px, REJECTED, 1);
    }
    for d in &frame.detections {
        rect(&mut img, d.bbox_px, ACCEPTED, 3);
    }
    img
}

/// Renders `frame` and writes it as PNG.
pub fn write_png(frame: &SimFrame, width: u32, height: u32, path: &Path) -> Result<(), SimError> {
    render(frame, width, height)
        .save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| SimError::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
}

fn put(img: &mut RgbImage, x: f32, y: f32, c: Rgb<u8>) {
    if x.is_finite() && y.is_finite() && x >= 0.0 && y >= 0.0 {
        let (x, y) = (x as u32, y as u32);
        if x < img.width() && y < img.height() {
            img.put_pixel(x, y, c);
        }
    }
}

fn dot(img: &mut RgbImage, x: f32, y: f32, c: Rgb<u8>) {
    for dy in -1..=1 {
        for dx in -1..=1 {
            put(img, x + dx as f32, y + dy as f32, c);
        }
    }
}

fn rect(img: &mut RgbImage, b: [f32; 4], c: Rgb<u8>, thickness: i32) {
    for t in 0..thickness {
        let t = t as f32;
        let (x0, y0, x1, y1) = (b[0] - t, b[1] - t, b[2] + t, b[3] + t);
        let mut x = x0;
        while x <= x1 {
            put(img, x, y0, c);
            put(img, x, y1, c);
            x += 1.0;
        }
        let mut y = y0;
        while y <= y1 {
            put(img, x0, y, c);
            put(img, x1, y, c);
            y += 1.0;
        }
    }
}
