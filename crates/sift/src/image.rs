//! Input images: 8-bit grey buffers, COLMAP's RGB -> grey conversion, decoding and resizing.

use std::path::Path;

use crate::SiftError;

/// An 8-bit single-channel image, row-major, `width * height` bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GreyImage {
    width: usize,
    height: usize,
    pixels: Vec<u8>,
}

impl GreyImage {
    /// Wraps a row-major grey buffer. Fails if `pixels.len() != width * height`.
    pub fn new(width: usize, height: usize, pixels: Vec<u8>) -> Result<Self, SiftError> {
        let expected = width.saturating_mul(height);
        if pixels.len() != expected {
            return Err(SiftError::BufferSize {
                width,
                height,
                channels: 1,
                expected,
                got: pixels.len(),
            });
        }
        Ok(Self {
            width,
            height,
            pixels,
        })
    }

    /// Converts an interleaved RGB buffer (`width * height * 3` bytes) to grey as COLMAP 3.8
    /// does (FreeImage's `FreeImage_ConvertToGreyscale`: Rec.709 luma, rounded).
    pub fn from_rgb(width: usize, height: usize, rgb: &[u8]) -> Result<Self, SiftError> {
        let expected = width
            .checked_mul(height)
            .and_then(|n| n.checked_mul(3))
            .unwrap_or(usize::MAX);
        if rgb.len() != expected {
            return Err(SiftError::BufferSize {
                width,
                height,
                channels: 3,
                expected,
                got: rgb.len(),
            });
        }
        let pixels = rgb
            .chunks_exact(3)
            .map(|p| grey_from_rgb_pixel(p[0], p[1], p[2]))
            .collect();
        Ok(Self {
            width,
            height,
            pixels,
        })
    }

    /// Decodes an image file (JPEG or PNG) and converts it to grey as COLMAP does. The file
    /// must be a regular file and a whole image within [`mapdelta_imageio::ImageLimits::DEFAULT`].
    ///
    /// Note: COLMAP 3.8 decodes JPEG through FreeImage/libjpeg with the fast integer IDCT and
    /// without "fancy" chroma upsampling; the `image` crate decodes with the accurate IDCT, so
    /// pixel values can differ by a few levels (see `docs/sift.md`).
    pub fn open(path: &Path) -> Result<Self, SiftError> {
        let img = mapdelta_imageio::read_image(path, &mapdelta_imageio::ImageLimits::DEFAULT)?;
        Ok(Self::from_dynamic(img))
    }

    /// Decodes an encoded image (JPEG or PNG) held in memory, within the default limits.
    pub fn decode(bytes: &[u8]) -> Result<Self, mapdelta_imageio::DecodeError> {
        let img = mapdelta_imageio::decode(bytes, &mapdelta_imageio::ImageLimits::DEFAULT)?;
        Ok(Self::from_dynamic(img))
    }

    /// Converts a decoded image to grey as COLMAP does (grey images are taken as they are).
    pub fn from_dynamic(img: image::DynamicImage) -> Self {
        match img {
            image::DynamicImage::ImageLuma8(g) => {
                let (w, h) = (g.width() as usize, g.height() as usize);
                Self {
                    width: w,
                    height: h,
                    pixels: g.into_raw(),
                }
            }
            other => {
                let rgb = other.to_rgb8();
                let (w, h) = (rgb.width() as usize, rgb.height() as usize);
                let pixels = rgb
                    .as_raw()
                    .chunks_exact(3)
                    .map(|p| grey_from_rgb_pixel(p[0], p[1], p[2]))
                    .collect();
                Self {
                    width: w,
                    height: h,
                    pixels,
                }
            }
        }
    }

    /// Width, pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height, pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Row-major pixels.
    pub fn pixels(&self) -> &[u8] {
        &self.pixels
    }

    /// Copies out a rectangle (must lie inside the image).
    pub fn crop(&self, x: usize, y: usize, width: usize, height: usize) -> Result<Self, SiftError> {
        let inside = x.checked_add(width).is_some_and(|r| r <= self.width)
            && y.checked_add(height).is_some_and(|b| b <= self.height);
        if !inside {
            return Err(SiftError::RoiOutside {
                x,
                y,
                width,
                height,
                image_width: self.width,
                image_height: self.height,
            });
        }
        let mut pixels = Vec::with_capacity(width * height);
        for row in self
            .pixels
            .chunks_exact(self.width.max(1))
            .skip(y)
            .take(height)
        {
            pixels.extend_from_slice(&row[x..x + width]);
        }
        Ok(Self {
            width,
            height,
            pixels,
        })
    }

    /// Resizes with a triangle (bilinear) filter whose support widens with the reduction
    /// factor, like FreeImage's `FILTER_BILINEAR` rescale (not bit-identical to it).
    pub fn resize(&self, new_width: usize, new_height: usize) -> Self {
        if new_width == self.width && new_height == self.height {
            return self.clone();
        }
        if self.width == 0 || self.height == 0 || new_width == 0 || new_height == 0 {
            return Self {
                width: new_width,
                height: new_height,
                pixels: vec![0; new_width * new_height],
            };
        }
        let hw = resample_weights(self.width, new_width);
        let vw = resample_weights(self.height, new_height);
        // horizontal pass into f32 rows
        let mut tmp = vec![0f32; new_width * self.height];
        for (src_row, dst_row) in self
            .pixels
            .chunks_exact(self.width)
            .zip(tmp.chunks_exact_mut(new_width))
        {
            for (d, (start, ws)) in dst_row.iter_mut().zip(hw.iter()) {
                *d = ws
                    .iter()
                    .enumerate()
                    .map(|(k, w)| w * src_row[start + k] as f32)
                    .sum();
            }
        }
        let mut pixels = vec![0u8; new_width * new_height];
        for (y, (start, ws)) in vw.iter().enumerate() {
            for x in 0..new_width {
                let v: f32 = ws
                    .iter()
                    .enumerate()
                    .map(|(k, w)| w * tmp[(start + k) * new_width + x])
                    .sum();
                pixels[y * new_width + x] = (v + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
        Self {
            width: new_width,
            height: new_height,
            pixels,
        }
    }
}

/// COLMAP/FreeImage grey value of one RGB pixel: `(u8)(0.2126 r + 0.7152 g + 0.0722 b + 0.5)`
/// evaluated in single precision.
#[inline]
pub fn grey_from_rgb_pixel(r: u8, g: u8, b: u8) -> u8 {
    let v = 0.2126f32 * r as f32 + 0.7152f32 * g as f32 + 0.0722f32 * b as f32 + 0.5f32;
    v.clamp(0.0, 255.0) as u8
}

/// Per output sample: first input index and normalised weights of a triangle filter.
fn resample_weights(src: usize, dst: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = dst as f64 / src as f64;
    let support = if scale < 1.0 { 1.0 / scale } else { 1.0 };
    (0..dst)
        .map(|i| {
            let center = (i as f64 + 0.5) / scale;
            let lo = ((center - support).floor().max(0.0)) as usize;
            let hi = ((center + support).ceil() as usize).min(src);
            let mut ws: Vec<f32> = (lo..hi)
                .map(|j| {
                    let d = ((j as f64 + 0.5 - center) / support).abs();
                    (1.0 - d).max(0.0) as f32
                })
                .collect();
            let sum: f32 = ws.iter().sum();
            if sum > 0.0 {
                ws.iter_mut().for_each(|w| *w /= sum);
            } else {
                ws = vec![0.0; hi - lo];
                let near = (center.floor() as usize).clamp(lo, hi.saturating_sub(1));
                if let Some(w) = ws.get_mut(near - lo) {
                    *w = 1.0;
                }
            }
            (lo, ws)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grey_weights() {
        assert_eq!(grey_from_rgb_pixel(255, 255, 255), 255);
        assert_eq!(grey_from_rgb_pixel(0, 0, 0), 0);
        assert_eq!(grey_from_rgb_pixel(100, 0, 0), 21); // 21.26 + 0.5
        assert_eq!(grey_from_rgb_pixel(0, 100, 0), 72); // 71.52 + 0.5
        assert_eq!(grey_from_rgb_pixel(0, 0, 100), 7); // 7.22 + 0.5
    }

    #[test]
    fn buffer_size_checked() {
        assert!(GreyImage::new(3, 3, vec![0; 8]).is_err());
        assert!(GreyImage::from_rgb(2, 2, &[0; 11]).is_err());
        assert!(GreyImage::new(usize::MAX, 2, vec![]).is_err());
    }

    #[test]
    fn crop_and_resize() {
        let img = GreyImage::new(4, 3, (0..12).collect()).expect("valid");
        let c = img.crop(1, 1, 2, 2).expect("inside");
        assert_eq!(c.pixels(), &[5, 6, 9, 10]);
        assert!(img.crop(3, 0, 2, 1).is_err());
        let flat = GreyImage::new(8, 8, vec![77; 64]).expect("valid");
        let r = flat.resize(3, 5);
        assert_eq!((r.width(), r.height()), (3, 5));
        assert!(r.pixels().iter().all(|&p| p == 77));
    }
}
