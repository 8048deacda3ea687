//! Orientation assignment and the SIFT descriptor, following VLFeat 0.9.21's
//! `vl_sift_calc_keypoint_orientations` and `vl_sift_calc_keypoint_descriptor`, plus COLMAP's
//! post-processing (normalisation, byte conversion, bin order).

use std::f64::consts::PI;

use crate::fastmath::{expn, expn_lookup, expn_split, fast_atan2_f, fast_sqrt_f};
use crate::simd::{dispatch, Isa};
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

/// `floor` of `x` as an integer-valued float, exact for `|x| < 2^22` (the rounding of
/// `x + 1.5 * 2^23` to an integer, corrected by one when it rounded up). Branch-free and free of
/// float-to-int conversions, so loops using it vectorise. Larger magnitudes give a value of the
/// same sign and at least 2^21 in magnitude (callers only compare those against small bins);
/// NaN stays NaN.
#[inline]
pub(crate) fn floor_f32(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23
    let r = (x + MAGIC) - MAGIC;
    if r > x {
        r - 1.0
    } else {
        r
    }
}

/// An integer-valued float in `[0, 2^23)` as an integer, through its mantissa bits (exact;
/// vectorises, unlike the saturating `as` cast).
#[inline]
fn small_index(v: f32) -> u32 {
    const TWO_23: f32 = 8_388_608.0;
    (v + TWO_23).to_bits() - TWO_23.to_bits()
}

/// `floor` for the loops: the CPU's rounding instruction when `NATIVE` (the AVX2 copy, whose
/// SSE4.1 `roundps` makes `f32::floor` one instruction), else [`floor_f32`] (the baseline has
/// no rounding instruction, `f32::floor` would be a library call). The loops only floor values
/// of magnitude well below 2^22, where both are exact.
#[inline(always)]
fn floor32<const NATIVE: bool>(x: f32) -> f32 {
    if NATIVE {
        x.floor()
    } else {
        floor_f32(x)
    }
}

/// [`floor32`] for doubles ([`floor_f64`]; exact for the loops' `|x| < 2^51`).
#[inline(always)]
fn floor64<const NATIVE: bool>(x: f64) -> f64 {
    if NATIVE {
        x.floor()
    } else {
        floor_f64(x)
    }
}

/// `floor` of `x` as an integer-valued double, exact for `|x| < 2^51` (as [`floor_f32`], with
/// `1.5 * 2^52`); NaN stays NaN.
#[inline]
fn floor_f64(x: f64) -> f64 {
    const MAGIC: f64 = 6_755_399_441_055_744.0; // 1.5 * 2^52
    let r = (x + MAGIC) - MAGIC;
    if r > x {
        r - 1.0
    } else {
        r
    }
}

/// Computes the gradient of octave rows `y0..y1` of a Gaussian level held for band rows
/// `first_row..first_row + rows` into `out` (`2 * w` values per row). One-sided differences
/// on the octave border, central differences inside (VLFeat's `update_gradient`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gradient_rows(
    isa: Isa,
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
    let chunk = ((y1 - y0) / (threads * 4).max(1)).max(1);
    out[..2 * w * (y1 - y0)]
        .par_chunks_mut(2 * w * chunk)
        .enumerate()
        .for_each(|(ci, rows)| gradient_chunk(isa, level, w, h, first_row, y0 + ci * chunk, rows));
}

dispatch! {
    /// Gradient rows `y..` (as many as `rows` holds) for [`gradient_rows`].
    fn gradient_chunk(
        level: &[f32],
        w: usize,
        h: usize,
        first_row: usize,
        y_first: usize,
        rows: &mut [f32],
    ) => gradient_chunk_body;
}

#[inline(always)]
fn gradient_chunk_body(
    level: &[f32],
    w: usize,
    h: usize,
    first_row: usize,
    y_first: usize,
    rows: &mut [f32],
) {
    let two_pi = (2.0 * PI) as f32;
    let row_of = |y: usize| {
        let r = y.saturating_sub(first_row);
        level.get(r * w..r * w + w).unwrap_or(&[])
    };
    let mut gxs = vec![0f32; w];
    let mut gys = vec![0f32; w];
    for (ri, o) in rows.chunks_exact_mut(2 * w).enumerate() {
        let y = y_first + ri;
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
#[inline(always)]
pub(crate) fn orientations<const NATIVE_FLOOR: bool>(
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
    let (xs_lo, xs_hi) = ((-big_w).max(-xi), big_w.min(w - 1 - xi));
    if xs_lo > xs_hi {
        return 0;
    }
    let n = NBINS as i64;
    let mut s = OrientSamples::default();
    for ys in (-big_w).max(-yi)..=big_w.min(h - 1 - yi) {
        let row = level.row((yi + ys) as usize);
        let dy = (yi + ys) as f64 - k.y;
        // only samples with dx^2 + dy^2 < lim are used: this row's columns within the
        // circle, plus one column of margin (the exact test below decides)
        let half = (lim - dy * dy).max(0.0).sqrt() + 1.0;
        let x_lo = ((k.x - half).ceil() as i64).max(xi + xs_lo);
        let x_hi = ((k.x + half).floor() as i64).min(xi + xs_hi);
        if x_lo > x_hi {
            continue;
        }
        let (px0, npx) = (x_lo as usize, (x_hi - x_lo + 1) as usize);
        let Some(seg) = row.get(2 * px0..2 * (px0 + npx)) else {
            // a row outside the gradient rows held: none of its samples is used
            continue;
        };
        for (ci, cg) in seg.chunks(2 * CHUNK).enumerate() {
            let cn = (cg.len() / 2).min(CHUNK);
            let cg = &cg[..2 * cn];
            let (r2s, ei, er, eok, bins, rbins) = (
                &mut s.r2[..cn],
                &mut s.ei[..cn],
                &mut s.er[..cn],
                &mut s.eok[..cn],
                &mut s.bin[..cn],
                &mut s.rbin[..cn],
            );
            // element-wise (vectorisable): distance, window argument, bin position
            let x_first = x_lo as i32 + (ci * CHUNK) as i32;
            for i in 0..cn {
                let dx = (x_first + i as i32) as f64 - k.x;
                let r2 = dx * dx + dy * dy;
                let fbin = NBINS as f64 * cg[2 * i + 1] as f64 / (2.0 * PI);
                let bin = floor64::<NATIVE_FLOOR>(fbin - 0.5);
                r2s[i] = r2;
                (ei[i], er[i], eok[i]) = expn_split::<NATIVE_FLOOR>(r2 / den);
                bins[i] = bin;
                rbins[i] = fbin - bin - 0.5;
            }
            // accumulation in sample order
            for i in 0..cn {
                if s.r2[i] >= lim {
                    continue;
                }
                let m = cg[2 * i] as f64;
                let wgt = expn_lookup(table, s.ei[i], s.er[i], s.eok[i]);
                // fbin is in [0, 36]: bin in [-1, 35] (a NaN would give 0, as VLFeat's `vl_floor_d`)
                let bin = s.bin[i] as i64;
                let rbin = s.rbin[i];
                hist[((bin + n) % n) as usize] += (1.0 - rbin) * m * wgt;
                hist[((bin + 1) % n) as usize] += rbin * m * wgt;
            }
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

/// Slack, rotated pixels (`c dx + off` units), of the descriptor's per-row sample range around
/// the rotated square `|c dx + off| < 2.5 sbp`: a sample's float `nx * sbp` differs from the
/// exact `c dx + off` by about 1e-5 at most (float rounding of `dx` and of `nx` < 10, times a
/// bin size < 30), so a sample outside the widened square never reaches a bin, at any angle.
const SLAB_SLACK: f64 = 1e-3;
/// Margin, pixels, of the per-row column range (covers the rounding of the range's own
/// double computation).
const SLAB_MARGIN: f64 = 0.05;

/// Samples of one row handled per pass of the descriptor loop.
const CHUNK: usize = 32;
/// Values per row of the padded (6 x 6 x 8) descriptor grid.
const PAD_Y: usize = NBO * (NBP + 2);

/// Per-sample quantities of up to [`CHUNK`] orientation samples.
struct OrientSamples {
    /// Squared distance to the keypoint.
    r2: [f64; CHUNK],
    /// [`expn_split`] of the Gaussian window argument `r2 / (2 sigmaw^2)`.
    ei: [u64; CHUNK],
    er: [f64; CHUNK],
    eok: [bool; CHUNK],
    /// `floor(fbin - 0.5)` and the fractional part `fbin - bin - 0.5`.
    bin: [f64; CHUNK],
    rbin: [f64; CHUNK],
}

impl Default for OrientSamples {
    fn default() -> Self {
        Self {
            r2: [0.0; CHUNK],
            ei: [0; CHUNK],
            er: [0.0; CHUNK],
            eok: [false; CHUNK],
            bin: [0.0; CHUNK],
            rbin: [0.0; CHUNK],
        }
    }
}

/// Per-sample quantities of up to [`CHUNK`] descriptor samples (structure of arrays, so that
/// their computation vectorises).
struct Samples {
    /// Offset of the sample's first (lowest x, y bin) cell in the padded grid, -1 when the
    /// sample reaches no bin.
    cell: [i32; CHUNK],
    /// Lower orientation bin (`0..=8`, taken modulo 8).
    t0: [u32; CHUNK],
    /// [`expn_split`] of the Gaussian window argument.
    ei: [u64; CHUNK],
    er: [f64; CHUNK],
    eok: [bool; CHUNK],
    /// Gradient magnitude.
    m: [f32; CHUNK],
    /// Trilinear weights of the lower and upper x, y and orientation bins.
    wx0: [f32; CHUNK],
    wx1: [f32; CHUNK],
    wy0: [f32; CHUNK],
    wy1: [f32; CHUNK],
    wt0: [f32; CHUNK],
    wt1: [f32; CHUNK],
}

impl Default for Samples {
    fn default() -> Self {
        Self {
            cell: [-1; CHUNK],
            t0: [0; CHUNK],
            ei: [0; CHUNK],
            er: [0.0; CHUNK],
            eok: [false; CHUNK],
            m: [0.0; CHUNK],
            wx0: [0.0; CHUNK],
            wx1: [0.0; CHUNK],
            wy0: [0.0; CHUNK],
            wy1: [0.0; CHUNK],
            wt0: [0.0; CHUNK],
            wt1: [0.0; CHUNK],
        }
    }
}

/// L2-normalises in place (VLFeat's `normalize_histogram`), returns the norm used.
#[inline(always)]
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
#[inline(always)]
pub(crate) fn raw_descriptor<const NATIVE_FLOOR: bool>(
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
    let mut scratch = Samples::default();
    let mut hist = [0f32; PAD_Y * (NBP + 2)];
    // Multiplying by the double reciprocal instead of dividing changes the double result by at
    // most one ulp, which survives the rounding to f32 only with probability ~2^-29.
    let inv_sbp = 1.0 / sbp;
    let nt_scale = NBO as f64 / (2.0 * PI);
    let inv_win_den = 1.0 / win_den;
    // samples reach a bin only for nx, ny in [-2.5, 2.5): per row, the dx interval of that
    // rotated square, widened by SLAB_SLACK (rotated pixels, against the rounding of nx, ny,
    // whatever the angle) and SLAB_MARGIN (pixels); the exact test below decides
    let lim = (half as f64 + 0.5) * sbp + SLAB_SLACK;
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
        // (a margin of 0.05 pixel covers the rounding of nx, ny, many orders of magnitude)
        let (lo, hi) = (a1.max(a2) - SLAB_MARGIN, b1.min(b2) + SLAB_MARGIN);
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
        let px0 = (xi + x_lo) as usize + j0;
        let (Some(seg_dx), Some(seg_g)) =
            (dxs.get(j0..=j1), row.get(2 * px0..2 * (px0 + j1 - j0 + 1)))
        else {
            // a row outside the gradient rows held: no sample of it reaches a bin
            continue;
        };
        for (cdx, cg) in seg_dx.chunks(CHUNK).zip(seg_g.chunks(2 * CHUNK)) {
            let s = &mut scratch;
            let n = cdx.len().min(CHUNK);
            let (cdx, cg) = (&cdx[..n], &cg[..2 * n]);
            let (cell, t0s, ei, er, eok) = (
                &mut s.cell[..n],
                &mut s.t0[..n],
                &mut s.ei[..n],
                &mut s.er[..n],
                &mut s.eok[..n],
            );
            let (wx0, wx1, wy0, wy1, wt0, wt1, m) = (
                &mut s.wx0[..n],
                &mut s.wx1[..n],
                &mut s.wy0[..n],
                &mut s.wy1[..n],
                &mut s.wt0[..n],
                &mut s.wt1[..n],
                &mut s.m[..n],
            );
            // element-wise per-sample arithmetic (vectorisable, bit-identical per lane);
            // integer bins are kept as integer-valued floats (`floor_f32`) and turned into
            // indices through their mantissa bits, which avoids the saturating scalar casts
            for i in 0..n {
                let dx = cdx[i];
                let nx = ((ct0 * dx as f64 + sdy) * inv_sbp) as f32;
                let ny = ((-st0 * dx as f64 + cdy) * inv_sbp) as f32;
                // VLFeat computes `nx - 0.5` and `nx - (binx + 0.5)` in double and rounds to
                // float; for float operands that is exactly the float operation (double has
                // more than 2 * 24 + 2 bits, so the double rounding is innocuous), and
                // `binx + 0.5` is exact in float (|binx| < 2^22)
                let binx = floor32::<NATIVE_FLOOR>(nx - 0.5);
                let biny = floor32::<NATIVE_FLOOR>(ny - 0.5);
                // angle and angle0 are both in [0, 2 pi]
                let mut theta = (cg[2 * i + 1] as f64 - angle0) as f32;
                theta = if theta > two_pi {
                    theta - two_pi
                } else {
                    theta
                };
                theta = if theta < 0.0 { theta + two_pi } else { theta };
                let nt = (theta as f64 * nt_scale) as f32;
                // nt >= 0: truncation is floor
                let bint = floor32::<NATIVE_FLOOR>(nt);
                let rbinx = nx - (binx + 0.5);
                let rbiny = ny - (biny + 0.5);
                let rbint = nt - bint;
                // bins -3..=1 reach the 4 x 4 grid (a NaN fails too); the padded grid has
                // bins -3..=2, so every such sample writes its 2 x 2 cells without a test
                let inside = (-3.0..2.0).contains(&binx) && (-3.0..2.0).contains(&biny);
                let cx = small_index((binx + 3.0).clamp(0.0, 4.0));
                let cy = small_index((biny + 3.0).clamp(0.0, 4.0));
                cell[i] = if inside {
                    (PAD_Y as u32 * cy + NBO as u32 * cx) as i32
                } else {
                    -1
                };
                t0s[i] = small_index(bint.clamp(0.0, 8.0));
                let (xi_, xr, xok) =
                    expn_split::<NATIVE_FLOOR>((nx * nx + ny * ny) as f64 * inv_win_den);
                ei[i] = xi_;
                er[i] = xr;
                eok[i] = xok;
                m[i] = cg[2 * i];
                wx0[i] = (1.0 - rbinx).abs();
                wx1[i] = (0.0 - rbinx).abs();
                wy0[i] = (1.0 - rbiny).abs();
                wy1[i] = (0.0 - rbiny).abs();
                wt0[i] = (1.0 - rbint).abs();
                wt1[i] = (0.0 - rbint).abs();
            }
            // accumulation, in sample order (the order of every bin's sum is VLFeat's)
            for i in 0..n {
                let Ok(base) = usize::try_from(s.cell[i]) else {
                    continue;
                };
                let Some(h) = hist.get_mut(base..base + PAD_Y + 2 * NBO) else {
                    continue;
                };
                let win = expn_lookup(table, s.ei[i], s.er[i], s.eok[i]) as f32;
                let t0 = s.t0[i] as usize % NBO;
                let t1 = (t0 + 1) % NBO;
                let (at0, at1) = (s.wt0[i], s.wt1[i]);
                let wm = win * s.m[i];
                let wx = wm * s.wx0[i];
                let wxy = wx * s.wy0[i];
                h[t0] += wxy * at0;
                h[t1] += wxy * at1;
                let wxy = wx * s.wy1[i];
                h[PAD_Y + t0] += wxy * at0;
                h[PAD_Y + t1] += wxy * at1;
                let wx = wm * s.wx1[i];
                let wxy = wx * s.wy0[i];
                h[NBO + t0] += wxy * at0;
                h[NBO + t1] += wxy * at1;
                let wxy = wx * s.wy1[i];
                h[PAD_Y + NBO + t0] += wxy * at0;
                h[PAD_Y + NBO + t1] += wxy * at1;
            }
        }
    }
    for (by, out_row) in descr.chunks_exact_mut(NBO * NBP).enumerate() {
        let src = PAD_Y * (by + 1) + NBO;
        out_row.copy_from_slice(&hist[src..src + NBO * NBP]);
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
#[inline(always)]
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

    /// The gradient planes of a whole `w x h` image (baseline copy).
    fn gradients(img: &[f32], w: usize, h: usize) -> Vec<f32> {
        let mut g = vec![0f32; 2 * w * h];
        gradient_rows(Isa::PLAIN, img, w, h, 0, 0, h, &mut g, 1);
        g
    }

    /// A view of all rows of [`gradients`]' output.
    fn whole_level(g: &[f32], w: usize, h: usize) -> GradView<'_> {
        GradView {
            data: g,
            width: w,
            height: h,
            first_row: 0,
        }
    }

    /// VLFeat's descriptor loop written plainly: every sample of the (2W+1)^2 window, tested
    /// one by one, accumulated in scan order; the same per-sample formulas (VLFeat's double
    /// arithmetic, `fast_expn`, the reciprocal of `sbp`).
    fn reference_descriptor(level: &GradView<'_>, k: &OctaveKeypoint, angle0: f64) -> [f32; 128] {
        let mut d = [0f32; 128];
        let (w, h) = (level.width as i64, level.height as i64);
        let (xi, yi) = ((k.x + 0.5) as i64, (k.y + 0.5) as i64);
        if xi < 0 || xi >= w || yi < 0 || yi >= h - 1 {
            return d;
        }
        let (st0, ct0) = (angle0.sin(), angle0.cos());
        let sbp = MAGNIF * k.sigma + f64::EPSILON;
        let inv_sbp = 1.0 / sbp;
        let big_w = (std::f64::consts::SQRT_2 * sbp * 2.5 + 0.5).floor() as i64;
        let table = expn();
        let two_pi = (2.0 * PI) as f32;
        for dyi in (-big_w).max(1 - yi)..=big_w.min(h - yi - 2) {
            for dxi in (-big_w).max(1 - xi)..=big_w.min(w - xi - 2) {
                let row = level.row((yi + dyi) as usize);
                let px = (xi + dxi) as usize;
                let (Some(&m), Some(&ang)) = (row.get(2 * px), row.get(2 * px + 1)) else {
                    continue;
                };
                let dx = ((xi + dxi) as f64 - k.x) as f32;
                let dy = ((yi + dyi) as f64 - k.y) as f32;
                let nx = ((ct0 * dx as f64 + st0 * dy as f64) * inv_sbp) as f32;
                let ny = ((-st0 * dx as f64 + ct0 * dy as f64) * inv_sbp) as f32;
                let nt_f = {
                    let mut t = (ang as f64 - angle0) as f32;
                    if t > two_pi {
                        t -= two_pi;
                    }
                    if t < 0.0 {
                        t += two_pi;
                    }
                    (t as f64 * (8.0 / (2.0 * PI))) as f32
                };
                let win =
                    crate::fastmath::fast_expn(table, (nx * nx + ny * ny) as f64 / 8.0) as f32;
                let binx = ((nx as f64 - 0.5) as f32).floor();
                let biny = ((ny as f64 - 0.5) as f32).floor();
                let bint = nt_f.floor();
                let rbinx = (nx as f64 - (binx as f64 + 0.5)) as f32;
                let rbiny = (ny as f64 - (biny as f64 + 0.5)) as f32;
                let rbint = nt_f - bint;
                for dbinx in 0..2 {
                    for dbiny in 0..2 {
                        for dbint in 0..2 {
                            let (bx, by, bt) = (
                                binx as i32 + dbinx,
                                biny as i32 + dbiny,
                                bint as i32 + dbint,
                            );
                            if (-2..2).contains(&bx) && (-2..2).contains(&by) {
                                let wgt = win
                                    * m
                                    * (1.0 - dbinx as f32 - rbinx).abs()
                                    * (1.0 - dbiny as f32 - rbiny).abs()
                                    * (1.0 - dbint as f32 - rbint).abs();
                                let idx = 8 * 4 * (by + 2) as usize
                                    + 8 * (bx + 2) as usize
                                    + (bt as usize % 8);
                                d[idx] += wgt;
                            }
                        }
                    }
                }
            }
        }
        normalize_l2(&mut d);
        for v in d.iter_mut() {
            if (*v as f64) > 0.2 {
                *v = 0.2f64 as f32;
            }
        }
        normalize_l2(&mut d);
        d
    }

    /// The chunked, range-restricted descriptor loops (both floor variants) give the plain
    /// loop's bits on random gradients, scales, positions and angles (including angles near
    /// multiples of pi/2, where the per-row ranges are degenerate).
    #[test]
    fn descriptor_matches_the_plain_loop() {
        let mut rng = crate::simd::test_rng::Rng(31337);
        let (w, h) = (90, 80);
        let img: Vec<f32> = (0..w * h).map(|_| rng.unit()).collect();
        let g = gradients(&img, w, h);
        let level = whole_level(&g, w, h);
        for i in 0..1000 {
            let k = OctaveKeypoint {
                x: rng.range(-1.0, w as f64 + 1.0),
                y: rng.range(-1.0, h as f64 + 1.0),
                sigma: rng.range(1.0, 6.0),
            };
            let angle = match i % 4 {
                0 => rng.range(0.0, 2.0 * PI),
                1 => (i % 8) as f64 * PI / 4.0,
                2 => (i % 8) as f64 * PI / 4.0 + rng.range(-1e-6, 1e-6),
                _ => (i % 8) as f64 * PI / 4.0 + rng.range(-1e-3, 1e-3),
            }
            .rem_euclid(2.0 * PI);
            let want = reference_descriptor(&level, &k, angle);
            let mut got = [0f32; 128];
            raw_descriptor::<false>(&level, &k, angle, &mut got);
            assert_eq!(
                got.map(f32::to_bits),
                want.map(f32::to_bits),
                "k={k:?} a={angle}"
            );
            raw_descriptor::<true>(&level, &k, angle, &mut got);
            assert_eq!(
                got.map(f32::to_bits),
                want.map(f32::to_bits),
                "k={k:?} a={angle}"
            );
        }
    }

    #[test]
    fn orientation_of_a_ramp() {
        // intensity increases along +x: gradient angle 0 -> orientation near 0 (or 2 pi)
        let (w, h) = (41, 41);
        let data: Vec<f32> = (0..w * h).map(|i| (i % w) as f32 * 0.01).collect();
        let g = gradients(&data, w, h);
        let level = whole_level(&g, w, h);
        let k = OctaveKeypoint {
            x: 20.0,
            y: 20.0,
            sigma: 2.0,
        };
        let mut a = [0f64; 4];
        let n = orientations::<false>(&level, &k, &mut a);
        assert!(n >= 1);
        let d = a[0].min(2.0 * PI - a[0]);
        assert!(d < 0.1, "angle {}", a[0]);
        // ramp along +y (image down): angle pi/2
        let data: Vec<f32> = (0..w * h).map(|i| (i / w) as f32 * 0.01).collect();
        let g2 = gradients(&data, w, h);
        let level = whole_level(&g2, w, h);
        let n = orientations::<false>(&level, &k, &mut a);
        assert!(n >= 1);
        assert!((a[0] - PI / 2.0).abs() < 0.1, "angle {}", a[0]);
    }

    #[test]
    fn floor_f32_is_floor() {
        let mut v = -5000.0f32;
        while v < 5000.0 {
            for x in [v, f32::from_bits(v.to_bits() + 1), -v] {
                assert_eq!(floor_f32(x), x.floor(), "x={x}");
            }
            v += 0.173;
        }
        for x in [
            -2.5f32,
            -0.5,
            -0.0,
            0.0,
            0.5,
            1.0 - f32::EPSILON,
            4194303.5,
            -4194303.5,
        ] {
            assert_eq!(floor_f32(x), x.floor(), "x={x}");
        }
        // large magnitudes keep their sign and are far outside any bin range
        for x in [1e7f32, 3e9, f32::MAX, f32::INFINITY] {
            assert!(floor_f32(x) >= 2_097_152.0, "x={x}");
            assert!(floor_f32(-x) <= -2_097_152.0, "x={x}");
        }
        assert!(floor_f32(f32::NAN).is_nan());
    }

    #[test]
    fn small_index_is_the_integer() {
        for k in 0..100_000u32 {
            assert_eq!(small_index(k as f32), k);
        }
        assert_eq!(small_index(8_388_607.0), 8_388_607);
    }

    #[test]
    fn floors() {
        let mut v = -40.0f64;
        while v < 40.0 {
            for x in [v, f64::from_bits(v.to_bits() + 1), -v] {
                assert_eq!(floor_f64(x), x.floor(), "x={x}");
            }
            v += 0.0173;
        }
        assert!(floor_f64(f64::NAN).is_nan());
        for v in [-2.5f32, -2.0, -0.1, -0.0, 0.0, 0.3, 1.0, 7.9, 35.5, -1.0e6] {
            assert_eq!(floor_f64(v as f64), (v as f64).floor());
        }
    }
}
