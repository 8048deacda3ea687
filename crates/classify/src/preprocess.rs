//! Image preparation: PIL-exact bilinear resampling (antialiased when shrinking), the whole-image
//! resize + centre crop torchvision trains with, and context windows around change regions.

use image::RgbImage;

use crate::error::ClassifyError;

/// Fixed-point precision of the resampling weights, as Pillow's `Resample.c` (32 - 8 - 2).
const PRECISION_BITS: u32 = 22;

pub use mapdelta_types::PixelBox;

/// `Ok(())` when `region` is non-empty and inside a `width_px` x `height_px` image.
pub(crate) fn check_inside(
    region: &PixelBox,
    width_px: u32,
    height_px: u32,
) -> Result<(), ClassifyError> {
    if region.is_inside_image(width_px, height_px) {
        Ok(())
    } else {
        Err(region_invalid(region.to_array(), width_px, height_px))
    }
}

/// [`ClassifyError::RegionInvalid`] for `[x_min, y_min, x_max, y_max]` in an image of that size.
fn region_invalid(b: [f64; 4], width_px: u32, height_px: u32) -> ClassifyError {
    ClassifyError::RegionInvalid {
        x_min_px: b[0],
        y_min_px: b[1],
        x_max_px: b[2],
        y_max_px: b[3],
        width_px,
        height_px,
    }
}

/// Per-output-sample source window and fixed-point weights along one axis.
struct AxisCoeffs {
    /// Weights per output sample (stride `ksize`).
    ksize: usize,
    /// `(first source index, number of source samples)` per output sample.
    bounds: Vec<(usize, usize)>,
    weights: Vec<i32>,
}

fn triangle(x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 {
        1.0 - x
    } else {
        0.0
    }
}

/// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc` for the bilinear filter: the source
/// span `[in0, in1)` of an axis of `in_size` samples maps onto `out_size` samples; when shrinking
/// the triangle is widened by the scale (antialiasing).
fn axis_coeffs(in_size: usize, in0: f64, in1: f64, out_size: usize) -> AxisCoeffs {
    let scale = (in1 - in0) / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = filterscale; // bilinear support 1.0, times the filter scale
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut weights = vec![0i32; out_size * ksize];
    let mut k = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = in0 + (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's (int) cast truncates toward zero, as `as i64` does.
        let xmin = ((center - support + 0.5) as i64).max(0);
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64);
        let count = (xmax - xmin).clamp(0, ksize as i64) as usize;
        let xmin = xmin as usize;
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(count) {
            let w = triangle(((x + xmin) as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        let row = &mut weights[xx * ksize..(xx + 1) * ksize];
        for (x, out) in row.iter_mut().enumerate().take(count) {
            let w = if ww != 0.0 { k[x] / ww } else { k[x] };
            let fixed = w * f64::from(1u32 << PRECISION_BITS);
            *out = if fixed < 0.0 {
                (fixed - 0.5) as i32
            } else {
                (fixed + 0.5) as i32
            };
        }
        bounds.push((xmin, count));
    }
    AxisCoeffs {
        ksize,
        bounds,
        weights,
    }
}

#[inline]
fn clip8(acc: i64) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resamples the part `src_box` of `src` to `out_width_px` x `out_height_px` with Pillow's
/// `Image.resize(size, Image.BILINEAR, box=...)` algorithm, bit for bit (two separable 8-bit
/// fixed-point passes, horizontal first; the filter widens when shrinking, so it antialiases).
/// Pixels just outside `src_box` but inside `src` contribute, as in Pillow.
pub fn resample_bilinear(
    src: &RgbImage,
    src_box: PixelBox,
    out_width_px: u32,
    out_height_px: u32,
) -> Result<RgbImage, ClassifyError> {
    let (in_w, in_h) = src.dimensions();
    if in_w == 0 || in_h == 0 || out_width_px == 0 || out_height_px == 0 {
        return Err(ClassifyError::EmptyImage {
            width_px: in_w.min(out_width_px),
            height_px: in_h.min(out_height_px),
        });
    }
    check_inside(&src_box, in_w, in_h)?;
    let (in_w, in_h) = (in_w as usize, in_h as usize);
    let (out_w, out_h) = (out_width_px as usize, out_height_px as usize);
    let need_h = out_w != in_w || src_box.x_min_px() != 0.0 || src_box.x_max_px() != out_w as f64;
    let need_v = out_h != in_h || src_box.y_min_px() != 0.0 || src_box.y_max_px() != out_h as f64;
    let horiz = axis_coeffs(in_w, src_box.x_min_px(), src_box.x_max_px(), out_w);
    let vert = axis_coeffs(in_h, src_box.y_min_px(), src_box.y_max_px(), out_h);
    let src_px: &[u8] = src.as_raw();

    // Horizontal pass over the source rows the vertical pass will read.
    let (first_row, last_row) = match (vert.bounds.first(), vert.bounds.last()) {
        (Some(first), Some(last)) => (first.0, last.0 + last.1),
        _ => (0, 0),
    };
    let rows = last_row.saturating_sub(first_row);
    let (temp, temp_w, row_offset) = if need_h {
        let mut temp = vec![0u8; rows * out_w * 3];
        for (r, out_row) in temp.chunks_exact_mut(out_w * 3).enumerate() {
            let y = first_row + r;
            let in_row = &src_px[y * in_w * 3..(y + 1) * in_w * 3];
            for (xx, out_px) in out_row.chunks_exact_mut(3).enumerate() {
                let (xmin, count) = horiz.bounds[xx];
                let k = &horiz.weights[xx * horiz.ksize..xx * horiz.ksize + count];
                let mut acc = [1i64 << (PRECISION_BITS - 1); 3];
                for (i, w) in k.iter().enumerate() {
                    let p = &in_row[(xmin + i) * 3..(xmin + i) * 3 + 3];
                    let w = i64::from(*w);
                    acc[0] += i64::from(p[0]) * w;
                    acc[1] += i64::from(p[1]) * w;
                    acc[2] += i64::from(p[2]) * w;
                }
                out_px[0] = clip8(acc[0]);
                out_px[1] = clip8(acc[1]);
                out_px[2] = clip8(acc[2]);
            }
        }
        (temp, out_w, first_row)
    } else {
        (src_px.to_vec(), in_w, 0)
    };

    if !need_v {
        // The vertical axis is the identity: the horizontal pass (or the source) covers every row.
        return RgbImage::from_raw(out_w as u32, out_h as u32, temp).ok_or(
            ClassifyError::EmptyImage {
                width_px: out_width_px,
                height_px: out_height_px,
            },
        );
    }
    let mut out = vec![0u8; out_h * out_w * 3];
    for (yy, out_row) in out.chunks_exact_mut(out_w * 3).enumerate() {
        let (ymin, count) = vert.bounds[yy];
        let k = &vert.weights[yy * vert.ksize..yy * vert.ksize + count];
        for (xx, out_px) in out_row.chunks_exact_mut(3).enumerate() {
            let mut acc = [1i64 << (PRECISION_BITS - 1); 3];
            for (i, w) in k.iter().enumerate() {
                let y = ymin + i - row_offset;
                let p = &temp[(y * temp_w + xx) * 3..(y * temp_w + xx) * 3 + 3];
                let w = i64::from(*w);
                acc[0] += i64::from(p[0]) * w;
                acc[1] += i64::from(p[1]) * w;
                acc[2] += i64::from(p[2]) * w;
            }
            out_px[0] = clip8(acc[0]);
            out_px[1] = clip8(acc[1]);
            out_px[2] = clip8(acc[2]);
        }
    }
    RgbImage::from_raw(out_w as u32, out_h as u32, out).ok_or(ClassifyError::EmptyImage {
        width_px: out_width_px,
        height_px: out_height_px,
    })
}

/// Largest image the whole-image resize may produce, pixels (4 Mpx: 256 px on the shorter side
/// leaves an aspect ratio up to 64:1, far beyond the 10:1 that image decoding accepts).
pub const MAX_RESIZED_PIXELS: u64 = 1 << 22;

/// Python's `round()` (ties to even), as torchvision's centre crop uses it.
fn round_half_even(v: f64) -> f64 {
    v.round_ties_even()
}

/// torchvision's eval transform for a whole image: resize so the shorter side is
/// `shorter_side_px` (the longer side becomes `floor(shorter_side_px * long / short)`), then
/// centre-crop `crop_width_px` x `crop_height_px` (offsets `round((size - crop) / 2)`).
pub fn resize_shorter_then_centre_crop(
    src: &RgbImage,
    shorter_side_px: u32,
    crop_width_px: u32,
    crop_height_px: u32,
) -> Result<RgbImage, ClassifyError> {
    let (w, h) = src.dimensions();
    if w == 0 || h == 0 {
        return Err(ClassifyError::EmptyImage {
            width_px: w,
            height_px: h,
        });
    }
    let (short, long) = (w.min(h), w.max(h));
    let new_long = (u64::from(shorter_side_px) * u64::from(long)) / u64::from(short);
    // Checked before allocating: a 1 x 20000 px image would otherwise resize to 256 x 5.1M px.
    if new_long.saturating_mul(u64::from(shorter_side_px)) > MAX_RESIZED_PIXELS {
        let (resized_width_px, resized_height_px) = if w <= h {
            (u64::from(shorter_side_px), new_long)
        } else {
            (new_long, u64::from(shorter_side_px))
        };
        return Err(ClassifyError::TooElongated {
            width_px: w,
            height_px: h,
            resized_width_px,
            resized_height_px,
            max_pixels: MAX_RESIZED_PIXELS,
        });
    }
    let new_long = new_long as u32;
    let (new_w, new_h) = if w <= h {
        (shorter_side_px, new_long)
    } else {
        (new_long, shorter_side_px)
    };
    if new_w < crop_width_px || new_h < crop_height_px {
        return Err(ClassifyError::EmptyImage {
            width_px: new_w,
            height_px: new_h,
        });
    }
    let resized = resample_bilinear(src, PixelBox::whole(w, h), new_w, new_h)?;
    let top = round_half_even(f64::from(new_h - crop_height_px) / 2.0) as u32;
    let left = round_half_even(f64::from(new_w - crop_width_px) / 2.0) as u32;
    Ok(image::imageops::crop_imm(&resized, left, top, crop_width_px, crop_height_px).to_image())
}

/// The square source window classified for a change region: the region's longer side plus
/// `context_fraction` of it on every side, at least `min_side_px`, at most the image's shorter
/// side; centred on the region and shifted (not shrunk) to lie inside the image. A square window
/// resized to a square input keeps the aspect ratio, like torchvision's resize + centre crop.
pub fn context_window(
    region: PixelBox,
    width_px: u32,
    height_px: u32,
    context_fraction: f64,
    min_side_px: f64,
) -> Result<PixelBox, ClassifyError> {
    check_inside(&region, width_px, height_px)?;
    let (w, h) = (f64::from(width_px), f64::from(height_px));
    let longer = region.width_px().max(region.height_px());
    let side = (longer * (1.0 + 2.0 * context_fraction))
        .max(min_side_px)
        .min(w.min(h));
    let cx = 0.5 * (region.x_min_px() + region.x_max_px());
    let cy = 0.5 * (region.y_min_px() + region.y_max_px());
    let x_min = (cx - 0.5 * side).clamp(0.0, w - side);
    let y_min = (cy - 0.5 * side).clamp(0.0, h - side);
    let window = PixelBox::new(x_min, y_min, x_min + side, y_min + side).map_err(|e| {
        region_invalid(
            [e.x_min_px, e.y_min_px, e.x_max_px, e.y_max_px],
            width_px,
            height_px,
        )
    })?;
    check_inside(&window, width_px, height_px)?;
    Ok(window)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([
                (x * 7 % 256) as u8,
                (y * 5 % 256) as u8,
                ((x + y) % 256) as u8,
            ])
        })
    }

    #[test]
    fn an_elongated_image_is_refused_before_the_resize_allocates() {
        // 1 x 20000 px would resize to 256 x 5_120_000 px (3.9 GB) without the budget.
        let img = RgbImage::from_pixel(1, 20_000, image::Rgb([9, 9, 9]));
        let e = resize_shorter_then_centre_crop(&img, 256, 224, 224).expect_err("too thin");
        assert!(matches!(e, ClassifyError::TooElongated { .. }), "{e}");
        assert!(e.to_string().contains("256x5120000"), "{e}");
        let ok = RgbImage::from_pixel(10, 600, image::Rgb([9, 9, 9]));
        resize_shorter_then_centre_crop(&ok, 256, 224, 224).expect("60:1 fits the budget");
    }

    #[test]
    fn same_size_resample_is_identity() {
        let img = gradient(31, 17);
        let out = resample_bilinear(&img, PixelBox::whole(31, 17), 31, 17).expect("resample");
        assert_eq!(out, img);
    }

    #[test]
    fn constant_image_stays_constant_when_shrinking_and_growing() {
        let img = RgbImage::from_pixel(40, 30, image::Rgb([200, 10, 77]));
        for (w, h) in [(7, 5), (40, 90), (13, 30)] {
            let out = resample_bilinear(&img, PixelBox::whole(40, 30), w, h).expect("resample");
            assert!(out.pixels().all(|p| p.0 == [200, 10, 77]), "{w}x{h}");
        }
    }

    #[test]
    fn halving_averages_neighbours() {
        // Shrinking by exactly 2: the triangle spans 4 source samples with weights 1/8, 3/8, 3/8, 1/8.
        let img = RgbImage::from_fn(8, 1, |x, _| image::Rgb([(x * 10) as u8, 0, 0]));
        let out = resample_bilinear(&img, PixelBox::whole(8, 1), 4, 1).expect("resample");
        // Output 1 is centred on source 2.5: (10 + 3*20 + 3*30 + 40) / 8 = 25.
        assert_eq!(out.get_pixel(1, 0).0[0], 25);
        // Output 0 at the border renormalises over sources 0..=2: (3*0 + 3*10 + 20) / 7 = 7.14.
        assert_eq!(out.get_pixel(0, 0).0[0], 7);
    }

    #[test]
    fn bad_boxes_are_errors_not_panics() {
        let img = gradient(10, 10);
        // A box with a non-finite edge cannot be made at all.
        assert!(PixelBox::new(f64::NAN, 0.0, 3.0, 5.0).is_err());
        for b in [
            PixelBox::new(-1.0, 0.0, 5.0, 5.0).expect("box"),
            PixelBox::new(0.0, 0.0, 11.0, 5.0).expect("box"),
            PixelBox::new(3.0, 0.0, 3.0, 5.0).expect("box"),
        ] {
            assert!(matches!(
                resample_bilinear(&img, b, 4, 4),
                Err(ClassifyError::RegionInvalid { .. })
            ));
        }
        assert!(matches!(
            resample_bilinear(&RgbImage::new(0, 0), PixelBox::whole(0, 0), 4, 4),
            Err(ClassifyError::EmptyImage { .. })
        ));
    }

    #[test]
    fn centre_crop_offsets_follow_torchvision() {
        // 451 x 300 (chelsea): shorter side 300 -> 256, longer floor(256*451/300) = 384, left 80.
        let img = gradient(451, 300);
        let out = resize_shorter_then_centre_crop(&img, 256, 224, 224).expect("crop");
        assert_eq!(out.dimensions(), (224, 224));
        let full = resample_bilinear(&img, PixelBox::whole(451, 300), 384, 256).expect("resize");
        assert_eq!(out.get_pixel(0, 0), full.get_pixel(80, 16));
        assert_eq!(out.get_pixel(223, 223), full.get_pixel(303, 239));
    }

    #[test]
    fn context_window_is_square_padded_and_inside() {
        let region = PixelBox::new(100.0, 50.0, 140.0, 70.0).expect("box");
        let win = context_window(region, 640, 480, 0.25, 16.0).expect("window");
        assert!((win.width_px() - 60.0).abs() < 1e-9 && (win.height_px() - 60.0).abs() < 1e-9);
        assert!((win.x_min_px() - 90.0).abs() < 1e-9 && (win.y_min_px() - 30.0).abs() < 1e-9);
        // Near a corner: shifted inside, same size.
        let corner = PixelBox::new(0.0, 0.0, 10.0, 10.0).expect("box");
        let win = context_window(corner, 640, 480, 0.25, 64.0).expect("window");
        assert_eq!(
            (
                win.x_min_px(),
                win.y_min_px(),
                win.x_max_px(),
                win.y_max_px()
            ),
            (0.0, 0.0, 64.0, 64.0)
        );
        // Larger than the image: clamped to the shorter side.
        let big = PixelBox::new(0.0, 0.0, 640.0, 100.0).expect("box");
        let win = context_window(big, 640, 480, 0.25, 64.0).expect("window");
        assert_eq!(win.width_px(), 480.0);
        assert!(context_window(
            PixelBox::new(5.0, 5.0, 5.0, 9.0).expect("box"),
            64,
            64,
            0.25,
            8.0
        )
        .is_err());
    }
}
