//! Orientation assignment and the SIFT descriptor, following VLFeat 0.9.21's
//! `vl_sift_calc_keypoint_orientations` and `vl_sift_calc_keypoint_descriptor`, plus COLMAP's
//! post-processing (normalisation, byte conversion, bin order).

use std::f64::consts::PI;

use crate::fastmath::{expn, fast_atan2_f, fast_expn, fast_sqrt_f};
use crate::Normalization;

/// Orientation bins of the descriptor.
const NBO: usize = 8;
/// Spatial bins per side of the descriptor.
const NBP: usize = 4;
/// Descriptor bin size in units of the keypoint scale (VLFeat's `magnif`).
pub(crate) const MAGNIF: f64 = 3.0;
/// Gaussian window of the orientation histogram, in units of the keypoint scale.
pub(crate) const ORIENT_WINDOW: f64 = 1.5;
/// Bins of the orientation histogram.
const NBINS: usize = 36;

/// Gradient of one Gaussian level for a range of octave rows: per pixel (magnitude, angle in
/// [0, 2 pi]), as VLFeat's `update_gradient` stores them.
#[derive(Clone, Copy)]
pub(crate) struct GradView<'a> {
    /// `2 * width` values per row, rows `first_row..`.
    pub data: &'a [f32],
    /// Octave width, pixels.
    pub width: usize,
    /// Octave height, pixels.
    pub height: usize,
    /// First octave row held in `data`.
    pub first_row: usize,
}

impl GradView<'_> {
    /// One row of (magnitude, angle) pairs.
    #[inline]
    fn row(&self, y: usize) -> &[f32] {
        let w2 = 2 * self.width;
        y.checked_sub(self.first_row)
            .and_then(|r| self.data.get(r * w2..r * w2 + w2))
            .unwrap_or(&[])
    }
}

/// `floor` of a finite float as an integer, without a libm call (VLFeat's `vl_floor_f`).
#[inline]
pub(crate) fn floor_i32(x: f32) -> i32 {
    let t = x as i32;
    if (t as f32) > x {
        t - 1
    } else {
        t
    }
}

/// `floor` of a finite double as an integer (VLFeat's `vl_floor_d`).
#[inline]
fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) > x {
        t - 1
    } else {
        t
    }
}

/// Computes the gradient of octave rows `y0..y1` of a Gaussian level held for band rows
/// `first_row..first_row + rows` into `out` (`2 * w` values per row). One-sided differences
/// on the octave border, central differences inside (VLFeat's `update_gradient`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gradient_rows(
    level: &[f32],
    w: usize,
    h: usize,
    first_row: usize,
    y0: usize,
    y1: usize,
    out: &mut [f32],
    threads: usize,
) {
    use rayon::prelude::*;
    if w < 2 || h < 2 || y1 <= y0 {
        return;
    }
    let two_pi = (2.0 * PI) as f32;
    let row_of = |y: usize| {
        let r = y.saturating_sub(first_row);
        level.get(r * w..r * w + w).unwrap_or(&[])
    };
    let chunk = ((y1 - y0) / (threads * 4).max(1)).max(1);
    out[..2 * w * (y1 - y0)]
        .par_chunks_mut(2 * w * chunk)
        .enumerate()
        .for_each(|(ci, rows)| {
            let mut gxs = vec![0f32; w];
            let mut gys = vec![0f32; w];
            for (ri, o) in rows.chunks_exact_mut(2 * w).enumerate() {
                let y = y0 + ci * chunk + ri;
                let cur = row_of(y);
                let up = row_of(y.saturating_sub(1));
                let down = row_of((y + 1).min(h - 1));
                if cur.len() != w || up.len() != w || down.len() != w {
                    o.fill(0.0);
                    continue;
                }
                let (yscale, up, down) = if y == 0 {
                    (1.0f32, cur, down)
                } else if y == h - 1 {
                    (1.0f32, up, cur)
                } else {
                    (0.5f32, up, down)
                };
                // gx, gy into the output slots, then magnitude and angle in place: both loops
                // are branch-free so that they vectorise
                gxs[0] = cur[1] - cur[0];
                gxs[w - 1] = cur[w - 1] - cur[w - 2];
                for (g, pair) in gxs[1..w - 1].iter_mut().zip(cur.windows(3)) {
                    *g = 0.5 * (pair[2] - pair[0]);
                }
                for ((g, &d), &u) in gys.iter_mut().zip(down).zip(up) {
                    *g = yscale * (d - u);
                }
                for ((pair, &gx), &gy) in o.chunks_exact_mut(2).zip(&gxs).zip(&gys) {
                    pair[0] = fast_sqrt_f(gx * gx + gy * gy);
                    let a = (fast_atan2_f(gy, gx) as f64 + 2.0 * PI) as f32;
                    pair[1] = if a > two_pi { a - two_pi } else { a };
                }
            }
        });
}

/// Keypoint geometry in octave coordinates, as VLFeat stores it (single precision).
#[derive(Debug, Clone, Copy)]
pub(crate) struct OctaveKeypoint {
    /// Column, octave pixels.
    pub x: f64,
    /// Row, octave pixels.
    pub y: f64,
    /// Scale, octave pixels.
    pub sigma: f64,
}

/// Up to four orientations (radians), the local maxima of the smoothed 36-bin histogram that
/// reach 80 % of the highest one, in bin order. Returns how many were written.
pub(crate) fn orientations(
    level: &GradView<'_>,
    k: &OctaveKeypoint,
    angles: &mut [f64; 4],
) -> usize {
    let (w, h) = (level.width as i64, level.height as i64);
    let xi = (k.x + 0.5) as i64;
    let yi = (k.y + 0.5) as i64;
    if xi < 0 || xi > w - 1 || yi < 0 || yi > h - 1 {
        return 0;
    }
    let sigmaw = ORIENT_WINDOW * k.sigma;
    let big_w = ((3.0 * sigmaw).floor() as i64).max(1);
    let table = expn();
    let mut hist = [0f64; NBINS];
    let lim = (big_w * big_w) as f64 + 0.6;
    let den = 2.0 * sigmaw * sigmaw;
    for ys in (-big_w).max(-yi)..=big_w.min(h - 1 - yi) {
        let row = level.row((yi + ys) as usize);
        let dy = (yi + ys) as f64 - k.y;
        for xs in (-big_w).max(-xi)..=big_w.min(w - 1 - xi) {
            let dx = (xi + xs) as f64 - k.x;
            let r2 = dx * dx + dy * dy;
            if r2 >= lim {
                continue;
            }
            let px = 2 * (xi + xs) as usize;
            let (Some(&m), Some(&ang)) = (row.get(px), row.get(px + 1)) else {
                continue;
            };
            let wgt = fast_expn(table, r2 / den);
            let fbin = NBINS as f64 * ang as f64 / (2.0 * PI);
            let bin = floor_i64(fbin - 0.5);
            let rbin = fbin - bin as f64 - 0.5;
            let n = NBINS as i64;
            hist[((bin + n) % n) as usize] += (1.0 - rbin) * m as f64 * wgt;
            hist[((bin + 1) % n) as usize] += rbin * m as f64 * wgt;
        }
    }
    for _ in 0..6 {
        let mut prev = hist[NBINS - 1];
        let first = hist[0];
        for i in 0..NBINS - 1 {
            let newh = (prev + hist[i] + hist[i + 1]) / 3.0;
            prev = hist[i];
            hist[i] = newh;
        }
        hist[NBINS - 1] = (prev + hist[NBINS - 1] + first) / 3.0;
    }
    let maxh = hist.iter().fold(0f64, |m, &v| m.max(v));
    let mut n = 0;
    for i in 0..NBINS {
        let h0 = hist[i];
        let hm = hist[(i + NBINS - 1) % NBINS];
        let hp = hist[(i + 1) % NBINS];
        if h0 > 0.8 * maxh && h0 > hm && h0 > hp {
            let di = -0.5 * (hp - hm) / (hp + hm - 2.0 * h0);
            angles[n] = 2.0 * PI * (i as f64 + di + 0.5) / NBINS as f64;
            n += 1;
            if n == 4 {
                break;
            }
        }
    }
    n
}

/// L2-normalises in place (VLFeat's `normalize_histogram`), returns the norm used.
fn normalize_l2(d: &mut [f32; 128]) -> f32 {
    let mut norm = 0f32;
    for v in d.iter() {
        norm += v * v;
    }
    let norm = fast_sqrt_f(norm) + f32::EPSILON;
    for v in d.iter_mut() {
        *v /= norm;
    }
    norm
}

/// VLFeat's float descriptor (its own bin order: orientation fastest, then x, then y).
/// Returns `false` (descriptor left zero) when the keypoint is outside the level.
pub(crate) fn raw_descriptor(
    level: &GradView<'_>,
    k: &OctaveKeypoint,
    angle0: f64,
    descr: &mut [f32; 128],
) -> bool {
    descr.fill(0.0);
    let (w, h) = (level.width as i64, level.height as i64);
    let xi = (k.x + 0.5) as i64;
    let yi = (k.y + 0.5) as i64;
    if xi < 0 || xi >= w || yi < 0 || yi >= h - 1 {
        return false;
    }
    let st0 = angle0.sin();
    let ct0 = angle0.cos();
    let sbp = MAGNIF * k.sigma + f64::EPSILON;
    let big_w = (std::f64::consts::SQRT_2 * sbp * (NBP as f64 + 1.0) / 2.0 + 0.5).floor() as i64;
    let table = expn();
    let wsigma = (NBP / 2) as f32;
    let win_den = 2.0 * wsigma as f64 * wsigma as f64;
    let half = (NBP / 2) as i32;
    let (x_lo, x_hi) = ((-big_w).max(1 - xi), big_w.min(w - xi - 2));
    let (y_lo, y_hi) = ((-big_w).max(1 - yi), big_w.min(h - yi - 2));
    if x_lo > x_hi || y_lo > y_hi {
        return false;
    }
    let dxs: Vec<f32> = (x_lo..=x_hi)
        .map(|dxi| ((xi + dxi) as f64 - k.x) as f32)
        .collect();
    let two_pi = (2.0 * PI) as f32;
    // Multiplying by the double reciprocal instead of dividing changes the double result by at
    // most one ulp, which survives the rounding to f32 only with probability ~2^-29.
    let inv_sbp = 1.0 / sbp;
    let nt_scale = NBO as f64 / (2.0 * PI);
    let inv_win_den = 1.0 / win_den;
    // samples reach a bin only for nx, ny in [-2.5, 2.5): per row, the dx interval of that
    // rotated square (plus one pixel of margin; the exact test below decides)
    let lim = (half as f64 + 0.5) * sbp;
    let slab = |c: f64, off: f64| -> (f64, f64) {
        // { dx : -lim <= c dx + off < lim }
        if c.abs() < 1e-12 {
            if off.abs() <= lim {
                (f64::NEG_INFINITY, f64::INFINITY)
            } else {
                (f64::INFINITY, f64::NEG_INFINITY)
            }
        } else {
            let (a, b) = ((-lim - off) / c, (lim - off) / c);
            (a.min(b), a.max(b))
        }
    };
    for dyi in y_lo..=y_hi {
        let dy = ((yi + dyi) as f64 - k.y) as f32;
        let sdy = st0 * dy as f64;
        let cdy = ct0 * dy as f64;
        let row = level.row((yi + dyi) as usize);
        let (a1, b1) = slab(ct0, sdy);
        let (a2, b2) = slab(-st0, cdy);
        let (lo, hi) = (a1.max(a2) - 1.0, b1.min(b2) + 1.0);
        if lo > hi {
            continue;
        }
        // dx = xi + dxi - k.x and dxs[j] is dx for dxi = x_lo + j
        let base_dx = (xi + x_lo) as f64 - k.x;
        let j0 = (lo - base_dx).ceil().max(0.0);
        let j1 = (hi - base_dx).floor().min((dxs.len() - 1) as f64);
        if j0 > j1 {
            continue;
        }
        let (j0, j1) = (j0 as usize, j1 as usize);
        for (j, &dx) in dxs.iter().enumerate().take(j1 + 1).skip(j0) {
            let nx = ((ct0 * dx as f64 + sdy) * inv_sbp) as f32;
            let ny = ((-st0 * dx as f64 + cdy) * inv_sbp) as f32;
            let binx = floor_i32((nx as f64 - 0.5) as f32);
            let biny = floor_i32((ny as f64 - 0.5) as f32);
            if binx < -half - 1 || binx >= half || biny < -half - 1 || biny >= half {
                continue;
            }
            let px = (xi + x_lo) as usize + j;
            let (Some(&m), Some(&angle)) = (row.get(2 * px), row.get(2 * px + 1)) else {
                continue;
            };
            // angle and angle0 are both in [0, 2 pi]
            let mut theta = (angle as f64 - angle0) as f32;
            if theta > two_pi {
                theta -= two_pi;
            }
            if theta < 0.0 {
                theta += two_pi;
            }
            let nt = (theta as f64 * nt_scale) as f32;
            let win = fast_expn(table, (nx * nx + ny * ny) as f64 * inv_win_den) as f32;
            let bint = nt as i32;
            let rbinx = (nx as f64 - (binx as f64 + 0.5)) as f32;
            let rbiny = (ny as f64 - (biny as f64 + 0.5)) as f32;
            let rbint = nt - bint as f32;
            let ax = [(1.0 - rbinx).abs(), (0.0 - rbinx).abs()];
            let ay = [(1.0 - rbiny).abs(), (0.0 - rbiny).abs()];
            let at = [(1.0 - rbint).abs(), (0.0 - rbint).abs()];
            let t0 = (bint as usize) % NBO;
            let t1 = (bint as usize + 1) % NBO;
            let wm = win * m;
            for (dbx, &axv) in ax.iter().enumerate() {
                let bx = binx + dbx as i32;
                if bx < -half || bx >= half {
                    continue;
                }
                let wx = wm * axv;
                for (dby, &ayv) in ay.iter().enumerate() {
                    let by = biny + dby as i32;
                    if by < -half || by >= half {
                        continue;
                    }
                    let wxy = wx * ayv;
                    let base = NBO * (bx + half) as usize + NBO * NBP * (by + half) as usize;
                    if let Some(cell) = descr.get_mut(base..base + NBO) {
                        cell[t0] += wxy * at[0];
                        cell[t1] += wxy * at[1];
                    }
                }
            }
        }
    }
    normalize_l2(descr);
    for v in descr.iter_mut() {
        if (*v as f64) > 0.2 {
            *v = 0.2f64 as f32;
        }
    }
    normalize_l2(descr);
    true
}

/// Within each 4x4 cell, VLFeat's orientation bin `k` becomes Lowe's (UBC) bin `Q[k]`
/// (COLMAP's `TransformVLFeatToUBCFeatureDescriptors`).
const Q: [usize; 8] = [0, 7, 6, 5, 4, 3, 2, 1];

/// COLMAP's post-processing of a VLFeat descriptor: normalisation, `round(512 d)` clamped to
/// `0..=255`, then the bin transposition into Lowe's layout.
pub(crate) fn finalize(vl: &[f32; 128], norm: Normalization) -> [u8; 128] {
    let mut d = *vl;
    match norm {
        Normalization::L1Root => {
            let mut l1 = 0f32;
            for v in &d {
                l1 += v.abs();
            }
            for v in &mut d {
                *v = (*v / l1).sqrt();
            }
        }
        Normalization::L2 => {
            let mut l2 = 0f32;
            for v in &d {
                l2 += v * v;
            }
            let l2 = l2.sqrt();
            for v in &mut d {
                *v /= l2;
            }
        }
    }
    let mut out = [0u8; 128];
    for cell in 0..16 {
        for k in 0..8 {
            let v = (512.0f32 * d[8 * cell + k]).round();
            // NaN (all-zero descriptor) -> 0, like a saturating cast
            out[8 * cell + Q[k]] = if v.is_nan() {
                0
            } else {
                v.clamp(0.0, 255.0) as u8
            };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transposition_matches_colmap() {
        let mut vl = [0f32; 128];
        // one non-zero bin: cell 5, VLFeat orientation bin 1 -> UBC bin 7
        vl[8 * 5 + 1] = 1.0;
        let out = finalize(&vl, Normalization::L1Root);
        assert_eq!(out[8 * 5 + 7], 255);
        assert_eq!(out.iter().filter(|&&v| v != 0).count(), 1);
        // bin 0 stays in place
        let mut vl = [0f32; 128];
        vl[8 * 2] = 1.0;
        assert_eq!(finalize(&vl, Normalization::L2)[8 * 2], 255);
    }

    #[test]
    fn l1_root_rounding() {
        let mut vl = [0f32; 128];
        vl[0] = 0.25;
        vl[8] = 0.75;
        let out = finalize(&vl, Normalization::L1Root);
        assert_eq!(out[0], (512.0f32 * 0.25f32.sqrt()).round().min(255.0) as u8);
        assert_eq!(out[8], 255); // 512 * sqrt(0.75) = 443 -> clamped
        let zero = finalize(&[0f32; 128], Normalization::L1Root);
        assert!(zero.iter().all(|&v| v == 0));
    }

    #[test]
    fn orientation_of_a_ramp() {
        // intensity increases along +x: gradient angle 0 -> orientation near 0 (or 2 pi)
        let (w, h) = (41, 41);
        let data: Vec<f32> = (0..w * h).map(|i| (i % w) as f32 * 0.01).collect();
        let mut g = vec![0f32; 2 * w * h];
        gradient_rows(&data, w, h, 0, 0, h, &mut g, 1);
        let level = GradView {
            data: &g,
            width: w,
            height: h,
            first_row: 0,
        };
        let k = OctaveKeypoint {
            x: 20.0,
            y: 20.0,
            sigma: 2.0,
        };
        let mut a = [0f64; 4];
        let n = orientations(&level, &k, &mut a);
        assert!(n >= 1);
        let d = a[0].min(2.0 * PI - a[0]);
        assert!(d < 0.1, "angle {}", a[0]);
        // ramp along +y (image down): angle pi/2
        let data: Vec<f32> = (0..w * h).map(|i| (i / w) as f32 * 0.01).collect();
        let mut g2 = vec![0f32; 2 * w * h];
        gradient_rows(&data, w, h, 0, 0, h, &mut g2, 1);
        let level = GradView { data: &g2, ..level };
        let n = orientations(&level, &k, &mut a);
        assert!(n >= 1);
        assert!((a[0] - PI / 2.0).abs() < 0.1, "angle {}", a[0]);
    }

    #[test]
    fn floors() {
        for v in [-2.5f32, -2.0, -0.1, 0.0, 0.3, 1.0, 7.9] {
            assert_eq!(floor_i32(v), v.floor() as i32);
            assert_eq!(floor_i64(v as f64), (v as f64).floor() as i64);
        }
    }
}
