//! Orientation assignment and the SIFT descriptor, following VLFeat 0.9.21's
//! `vl_sift_calc_keypoint_orientations` and `vl_sift_calc_keypoint_descriptor`, plus COLMAP's
//! post-processing (normalisation, byte conversion, bin order).

use std::f64::consts::PI;

use crate::fastmath::{expn, fast_atan2_f, fast_expn, fast_sqrt_f, gradient_angle, mod_2pi_f};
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

/// One Gaussian scale level of an octave, held for a band of rows.
#[derive(Clone, Copy)]
pub(crate) struct LevelView<'a> {
    /// Pixels of rows `first_row..first_row + rows`, row-major, `width` per row.
    pub data: &'a [f32],
    /// Octave width, pixels.
    pub width: usize,
    /// Octave height, pixels.
    pub height: usize,
    /// First octave row held in `data`.
    pub first_row: usize,
}

impl LevelView<'_> {
    #[inline]
    fn at(&self, x: usize, y: usize) -> f32 {
        y.checked_sub(self.first_row)
            .and_then(|r| self.data.get(r * self.width + x))
            .copied()
            .unwrap_or(0.0)
    }

    /// Gradient (magnitude, angle in [0, 2 pi]) at an octave pixel as VLFeat's
    /// `update_gradient` computes it (one-sided differences on the octave border).
    #[inline]
    pub fn gradient(&self, x: usize, y: usize) -> (f32, f32) {
        let (w, h) = (self.width, self.height);
        let gx = if w < 2 {
            0.0
        } else if x == 0 {
            self.at(1, y) - self.at(0, y)
        } else if x >= w - 1 {
            self.at(w - 1, y) - self.at(w - 2, y)
        } else {
            0.5 * (self.at(x + 1, y) - self.at(x - 1, y))
        };
        let gy = if h < 2 {
            0.0
        } else if y == 0 {
            self.at(x, 1) - self.at(x, 0)
        } else if y >= h - 1 {
            self.at(x, h - 1) - self.at(x, h - 2)
        } else {
            0.5 * (self.at(x, y + 1) - self.at(x, y - 1))
        };
        (fast_sqrt_f(gx * gx + gy * gy), gradient_angle(gx, gy))
    }

    /// Interior gradient (caller guarantees `1 <= x <= w - 2`, `1 <= y <= h - 2`).
    #[inline]
    fn gradient_interior(&self, x: usize, y: usize) -> (f32, f32) {
        let gx = 0.5 * (self.at(x + 1, y) - self.at(x - 1, y));
        let gy = 0.5 * (self.at(x, y + 1) - self.at(x, y - 1));
        (
            fast_sqrt_f(gx * gx + gy * gy),
            mod_2pi_f((fast_atan2_f(gy, gx) as f64 + 2.0 * PI) as f32),
        )
    }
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
    level: &LevelView<'_>,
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
    for ys in (-big_w).max(-yi)..=big_w.min(h - 1 - yi) {
        for xs in (-big_w).max(-xi)..=big_w.min(w - 1 - xi) {
            let dx = (xi + xs) as f64 - k.x;
            let dy = (yi + ys) as f64 - k.y;
            let r2 = dx * dx + dy * dy;
            if r2 >= lim {
                continue;
            }
            let wgt = fast_expn(table, r2 / (2.0 * sigmaw * sigmaw));
            let (m, ang) = level.gradient((xi + xs) as usize, (yi + ys) as usize);
            let fbin = NBINS as f64 * ang as f64 / (2.0 * PI);
            let bin = (fbin - 0.5).floor() as i64;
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
    level: &LevelView<'_>,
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
    let half = (NBP / 2) as i64;
    for dyi in (-big_w).max(1 - yi)..=big_w.min(h - yi - 2) {
        let dy = ((yi + dyi) as f64 - k.y) as f32;
        for dxi in (-big_w).max(1 - xi)..=big_w.min(w - xi - 2) {
            let dx = ((xi + dxi) as f64 - k.x) as f32;
            let nx = ((ct0 * dx as f64 + st0 * dy as f64) / sbp) as f32;
            let ny = ((-st0 * dx as f64 + ct0 * dy as f64) / sbp) as f32;
            let binx = (nx as f64 - 0.5) as f32;
            let biny = (ny as f64 - 0.5) as f32;
            let binx = binx.floor() as i64;
            let biny = biny.floor() as i64;
            // the sample reaches a bin only if binx or binx + 1 lies in [-2, 2): skip early
            if binx < -half - 1 || binx >= half || biny < -half - 1 || biny >= half {
                continue;
            }
            let (m, angle) = level.gradient_interior((xi + dxi) as usize, (yi + dyi) as usize);
            let theta = mod_2pi_f((angle as f64 - angle0) as f32);
            let nt = (NBO as f64 * theta as f64 / (2.0 * PI)) as f32;
            let win = fast_expn(table, (nx * nx + ny * ny) as f64 / win_den) as f32;
            let bint = nt.floor() as i64;
            let rbinx = (nx as f64 - (binx as f64 + 0.5)) as f32;
            let rbiny = (ny as f64 - (biny as f64 + 0.5)) as f32;
            let rbint = nt - bint as f32;
            for dbinx in 0..2i64 {
                let bx = binx + dbinx;
                if bx < -half || bx >= half {
                    continue;
                }
                for dbiny in 0..2i64 {
                    let by = biny + dbiny;
                    if by < -half || by >= half {
                        continue;
                    }
                    for dbint in 0..2i64 {
                        let weight = win
                            * m
                            * (1.0 - dbinx as f32 - rbinx).abs()
                            * (1.0 - dbiny as f32 - rbiny).abs()
                            * (1.0 - dbint as f32 - rbint).abs();
                        let t = ((bint + dbint).rem_euclid(NBO as i64)) as usize;
                        let idx = t + NBO * (bx + half) as usize + NBO * NBP * (by + half) as usize;
                        if let Some(slot) = descr.get_mut(idx) {
                            *slot += weight;
                        }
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
        let level = LevelView {
            data: &data,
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
        let level = LevelView {
            data: &data,
            ..level
        };
        let n = orientations(&level, &k, &mut a);
        assert!(n >= 1);
        assert!((a[0] - PI / 2.0).abs() < 0.1, "angle {}", a[0]);
    }
}
