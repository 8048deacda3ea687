//! Scale space of one octave, processed in bands of rows: Gaussian levels, DoG extrema in
//! 3x3x3 neighbourhoods, VLFeat's quadratic refinement, and per-keypoint orientation and
//! descriptor. Mirrors VLFeat 0.9.21's `vl_sift_process_*_octave` and `vl_sift_detect`.

use rayon::prelude::*;

use crate::descriptor::{self, GradView, OctaveKeypoint, MAGNIF, ORIENT_WINDOW};
use crate::gauss::{self, Kernel};
use crate::simd::{dispatch, Isa};
use crate::Normalization;

/// Most moves of a keypoint during refinement (VLFeat iterates 5 times, moving up to 4 times).
const REFINE_ITERS: usize = 5;

/// Scale-space geometry shared by all octaves.
#[derive(Debug, Clone)]
pub(crate) struct ScaleSpace {
    /// Levels per octave `S`.
    pub s: i32,
    /// First level index (-1).
    pub s_min: i32,
    /// Last level index (`S + 1`).
    pub s_max: i32,
    /// `sigma0 = 1.6 * 2^(1/S)`.
    pub sigma0: f64,
    /// Kernel that brings the first octave's base to level `s_min` (None: no smoothing).
    pub first_base: Option<Kernel>,
    /// Kernel applied to later octaves' base (None in the standard configuration).
    pub next_base: Option<Kernel>,
    /// `level_kernels[i]` smooths level `s_min + i` into level `s_min + i + 1`.
    pub level_kernels: Vec<Kernel>,
}

impl ScaleSpace {
    pub fn new(octave_resolution: usize, first_octave: i32) -> Self {
        let s = octave_resolution as i32;
        let s_min = -1;
        let s_max = s + 1;
        let sigmak = 2f64.powf(1.0 / s as f64);
        let sigma0 = 1.6 * sigmak;
        let sigman = 0.5;
        let dsigma0 = sigma0 * (1.0 - 1.0 / (sigmak * sigmak)).sqrt();
        let sa = sigma0 * sigmak.powi(s_min);
        let sb = sigman * 2f64.powi(-first_octave);
        let first_base = (sa > sb).then(|| Kernel::new((sa * sa - sb * sb).sqrt()));
        // later octaves (single-precision powf as in VLFeat)
        let s_best = (s_min + s).min(s_max);
        let sa2 = sigma0 * (sigmak as f32).powf(s_min as f32) as f64;
        let sb2 = sigma0 * (sigmak as f32).powf((s_best - s) as f32) as f64;
        let next_base = (sa2 > sb2).then(|| Kernel::new((sa2 * sa2 - sb2 * sb2).sqrt()));
        let level_kernels = (s_min + 1..=s_max)
            .map(|lvl| Kernel::new(dsigma0 * sigmak.powi(lvl)))
            .collect();
        Self {
            s,
            s_min,
            s_max,
            sigma0,
            first_base,
            next_base,
            level_kernels,
        }
    }

    /// Level whose downsampled copy seeds the next octave.
    pub fn s_best(&self) -> i32 {
        (self.s_min + self.s).min(self.s_max)
    }

    /// Rows of overlap a band needs so that its core rows give exactly the features of a
    /// whole-octave computation.
    pub fn halo_rows(&self, first: bool) -> usize {
        let base = if first {
            self.first_base.as_ref()
        } else {
            self.next_base.as_ref()
        }
        .map_or(0, |k| k.radius);
        // cumulative contamination per level index (0 = s_min)
        let mut cum = vec![base];
        for k in &self.level_kernels {
            let last = cum.last().copied().unwrap_or(0);
            cum.push(last + k.radius);
        }
        let top_detect = (self.s_max - 2 - self.s_min) as usize;
        let sigma_max = self.sigma0 * 2f64.powf((self.s_max as f64 - 2.0 + 1.5) / self.s as f64);
        let w_orient = (3.0 * ORIENT_WINDOW * sigma_max).floor() as usize + 1;
        let w_desc =
            (std::f64::consts::SQRT_2 * MAGNIF * sigma_max * 5.0 / 2.0 + 0.5).floor() as usize + 1;
        let moves = REFINE_ITERS + 2;
        let need_desc = moves + w_orient.max(w_desc) + cum.get(top_detect).copied().unwrap_or(0);
        let need_dog = moves + 1 + cum.last().copied().unwrap_or(0);
        need_desc.max(need_dog) + 2
    }
}

/// Detection thresholds.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Thresholds {
    pub peak: f64,
    pub edge: f64,
}

/// A refined keypoint (VLFeat's `VlSiftKeypoint`, fields in single precision as there).
#[derive(Debug, Clone, Copy)]
pub(crate) struct RawKeypoint {
    /// Column in input-image pixels (VLFeat convention, pixel centre at 0).
    pub x: f32,
    /// Row in input-image pixels.
    pub y: f32,
    /// Scale in input-image pixels.
    pub sigma: f32,
    /// |DoG| at the refined extremum.
    pub response: f32,
}

/// One feature of a level: keypoint, orientation and VLFeat-order float descriptor already
/// finalised to bytes.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LevelFeature {
    pub kp: RawKeypoint,
    pub angle: f32,
    pub descriptor: [u8; 128],
}

/// What one DoG level of one octave produced.
#[derive(Debug, Default)]
pub(crate) struct LevelOutput {
    /// Keypoints detected (counted before orientation assignment, as COLMAP does).
    pub num_keypoints: usize,
    /// Features (one per kept orientation).
    pub features: Vec<LevelFeature>,
}

/// Per-octave parameters.
pub(crate) struct OctaveGeom {
    pub o: i32,
    pub w: usize,
    pub h: usize,
}

impl OctaveGeom {
    fn xper(&self) -> f64 {
        2f64.powi(self.o)
    }
}

/// Where an octave's base level comes from.
pub(crate) enum BaseSource<'a> {
    /// The input image (already scaled to [0, 1]) and the first octave index.
    Input {
        pixels: &'a [u8],
        w: usize,
        h: usize,
        first_octave: i32,
    },
    /// The downsampled level of the previous octave (full plane, octave size).
    Plane(&'a [f32]),
}

/// Reusable buffers of one band.
#[derive(Default)]
pub(crate) struct BandBuffers {
    pub ring: [Vec<f32>; 4],
    pub temp: Vec<f32>,
    pub grad: Vec<f32>,
}

/// Settings for orientation and descriptors.
#[derive(Debug, Clone, Copy)]
pub(crate) struct DescribeSettings {
    pub max_orientations: usize,
    pub upright: bool,
    pub normalization: Normalization,
}

/// Fills rows `a..b` of the octave's base level into `out`, in parallel over blocks of rows.
fn fill_base(
    src: &BaseSource<'_>,
    geom: &OctaveGeom,
    a: usize,
    b: usize,
    out: &mut [f32],
    threads: usize,
) {
    let w = geom.w;
    if w == 0 || b <= a {
        return;
    }
    let chunk = ((b - a) / (threads * 4)).max(8);
    out[..(b - a) * w]
        .par_chunks_mut(w * chunk)
        .enumerate()
        .for_each(|(ci, rows)| {
            let ra = a + ci * chunk;
            fill_base_rows(src, geom, ra, ra + rows.len() / w, rows);
        });
}

/// Fills rows `a..b` of the octave's base level into `out`.
fn fill_base_rows(src: &BaseSource<'_>, geom: &OctaveGeom, a: usize, b: usize, out: &mut [f32]) {
    let w = geom.w;
    match src {
        BaseSource::Plane(p) => {
            out[..(b - a) * w].copy_from_slice(&p[a * w..b * w]);
        }
        BaseSource::Input {
            pixels,
            w: iw,
            h: ih,
            first_octave,
        } => {
            let (iw, ih) = (*iw, *ih);
            let to_f = |v: u8| v as f32 / 255.0f32;
            if *first_octave < 0 {
                // VLFeat's copy_and_upsample_rows, horizontally then vertically
                let up_row = |y: usize, dst: &mut [f32]| {
                    let row = &pixels[y * iw..(y + 1) * iw];
                    for x in 0..iw - 1 {
                        let (p, q) = (to_f(row[x]), to_f(row[x + 1]));
                        dst[2 * x] = p;
                        dst[2 * x + 1] = 0.5 * (p + q);
                    }
                    let last = to_f(row[iw - 1]);
                    dst[2 * iw - 2] = last;
                    dst[2 * iw - 1] = last;
                };
                let mut r0 = vec![0f32; w];
                let mut r1 = vec![0f32; w];
                for (i, dst) in out.chunks_exact_mut(w).take(b - a).enumerate() {
                    let yy = a + i;
                    let y = yy / 2;
                    up_row(y, &mut r0);
                    if yy.is_multiple_of(2) || y + 1 >= ih {
                        dst.copy_from_slice(&r0);
                    } else {
                        up_row(y + 1, &mut r1);
                        for ((d, &p), &q) in dst.iter_mut().zip(&r0).zip(&r1) {
                            *d = 0.5 * (p + q);
                        }
                    }
                }
            } else {
                let step = 1usize << *first_octave;
                for (i, dst) in out.chunks_exact_mut(w).take(b - a).enumerate() {
                    let y = (a + i) * step;
                    let row = &pixels[y * iw..(y + 1) * iw];
                    for (x, d) in dst.iter_mut().enumerate() {
                        *d = to_f(row[x * step]);
                    }
                }
            }
        }
    }
}

/// Candidate extremum at octave pixel (x, y) of DoG level `s`.
#[derive(Clone, Copy)]
struct Candidate {
    x: usize,
    y: usize,
}

/// DoG levels around a detection level, as four Gaussian levels `s-1 .. s+2`.
struct DogView<'a> {
    g: [&'a [f32]; 4],
    w: usize,
    first_row: usize,
    rows: usize,
}

impl DogView<'_> {
    /// DoG at level offset `ds` in {-1, 0, 1} relative to the detection level.
    #[inline]
    fn at(&self, ds: i32, x: usize, y: usize) -> Option<f32> {
        let r = y.checked_sub(self.first_row)?;
        if r >= self.rows || x >= self.w {
            return None;
        }
        let i = r * self.w + x;
        let l = (ds + 1) as usize;
        Some(*self.g.get(l + 1)?.get(i)? - *self.g.get(l)?.get(i)?)
    }
}

fn smallest_f32_at_least(t: f64) -> f32 {
    let mut f = t as f32;
    if (f as f64) < t {
        f = f32::from_bits(f.to_bits() + 1);
    }
    f
}

/// Pixels tested together for the DoG threshold in the extremum scan.
const SCAN_BLOCK: usize = 16;

dispatch! {
    /// Scans rows `y0..y1` for 3x3x3 extrema (VLFeat's `CHECK_NEIGHBORS`).
    fn find_candidates(d: &DogView<'_>, y0: usize, y1: usize, w: usize, peak: f64) -> Vec<Candidate> =>
        find_candidates_body;
}

#[inline(always)]
fn find_candidates_body(
    d: &DogView<'_>,
    y0: usize,
    y1: usize,
    w: usize,
    peak: f64,
) -> Vec<Candidate> {
    let thr = smallest_f32_at_least(0.8 * peak);
    let neg_thr = -smallest_f32_at_least(0.8 * peak);
    let mut out = Vec::new();
    for y in y0..y1 {
        let r = y - d.first_row;
        if r == 0 {
            continue;
        }
        // rows y-1..=y+1 of the four Gaussian levels (a row without both neighbours in the
        // band has no candidate)
        let rows3 = |l: usize| -> Option<[&[f32]; 3]> {
            let g = d.g.get(l)?;
            Some([
                g.get((r - 1) * w..r * w)?,
                g.get(r * w..(r + 1) * w)?,
                g.get((r + 1) * w..(r + 2) * w)?,
            ])
        };
        let (Some(l0), Some(l1), Some(l2), Some(l3)) = (rows3(0), rows3(1), rows3(2), rows3(3))
        else {
            continue;
        };
        let levels = [l0, l1, l2, l3];
        let (g1, g2) = (levels[1][1], levels[2][1]);
        // most pixels fail the threshold: test blocks of them branch-free (vectorised) and
        // visit only the blocks that hold a pixel beyond it, in scan order
        let mut x0 = 1;
        while x0 < w - 1 {
            let x1 = (x0 + SCAN_BLOCK).min(w - 1);
            let hit = g1[x0..x1]
                .iter()
                .zip(&g2[x0..x1])
                .fold(false, |h, (&a, &b)| {
                    let v = b - a;
                    h | (v >= thr) | (v <= neg_thr)
                });
            if hit {
                let flags = extrema_in_block(&levels, x0, x1, thr, neg_thr);
                for (k, &f) in flags.iter().enumerate().take(x1 - x0) {
                    if f {
                        out.push(Candidate { x: x0 + k, y });
                    }
                }
            }
            x0 = x1;
        }
    }
    out
}

/// For columns `x0..x1` (`1 <= x0`, `x1 <= w - 1`, at most [`SCAN_BLOCK`]) of the middle row:
/// whether the DoG value is a strict maximum `>= thr` or a strict minimum `<= neg_thr` of its
/// 26 neighbours. The DoG values are the same `b - a` differences as VLFeat's; "greater than
/// each of the 26" is decided as "greater than their maximum", taken row by row (3 columns of
/// each of the 9 neighbouring rows), which is the same for finite values (DoG values of a
/// finite image are finite). Branch-free, so that it vectorises.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn extrema_in_block(
    levels: &[[&[f32]; 3]; 4],
    x0: usize,
    x1: usize,
    thr: f32,
    neg_thr: f32,
) -> [bool; SCAN_BLOCK] {
    const PAD: usize = SCAN_BLOCK + 2;
    let mut flags = [false; SCAN_BLOCK];
    let len = x1 - x0;
    // DoG rows of levels s-1, s, s+1 at rows y-1, y, y+1, columns x0-1..x1+1 (sample k has its
    // neighbours at k..=k+2); lanes past the block stay 0 and are not used
    let mut dog = [[[0f32; PAD]; 3]; 3];
    for ds in 0..3 {
        for dy in 0..3 {
            let (Some(lo), Some(hi)) = (
                levels[ds][dy].get(x0 - 1..x1 + 1),
                levels[ds + 1][dy].get(x0 - 1..x1 + 1),
            ) else {
                return flags;
            };
            for ((d, &a), &b) in dog[ds][dy].iter_mut().zip(lo).zip(hi) {
                *d = b - a;
            }
        }
    }
    // `if a > b` selects compile to single max/min instructions (no NaN handling needed)
    let gt = |a: f32, b: f32| if a > b { a } else { b };
    let lt = |a: f32, b: f32| if a < b { a } else { b };
    let mut hi = [f32::NEG_INFINITY; SCAN_BLOCK];
    let mut lo = [f32::INFINITY; SCAN_BLOCK];
    for ds in 0..3 {
        for dy in 0..3 {
            let r = &dog[ds][dy];
            if ds == 1 && dy == 1 {
                for k in 0..SCAN_BLOCK {
                    hi[k] = gt(gt(hi[k], r[k]), r[k + 2]);
                    lo[k] = lt(lt(lo[k], r[k]), r[k + 2]);
                }
            } else {
                for k in 0..SCAN_BLOCK {
                    hi[k] = gt(gt(gt(hi[k], r[k]), r[k + 1]), r[k + 2]);
                    lo[k] = lt(lt(lt(lo[k], r[k]), r[k + 1]), r[k + 2]);
                }
            }
        }
    }
    for (k, f) in flags.iter_mut().enumerate().take(len) {
        let v = dog[1][1][k + 1];
        let is_max = v >= thr;
        let is_min = v <= neg_thr;
        // a maximum candidate is judged as a maximum only (as VLFeat's branch does)
        *f = if is_max {
            v > hi[k]
        } else {
            is_min && v < lo[k]
        };
    }
    flags
}

/// VLFeat's refinement: up to 5 Newton steps that may move the keypoint by one pixel, then the
/// peak, edge and range checks. Returns the keypoint in input-image coordinates.
fn refine(
    d: &DogView<'_>,
    c: Candidate,
    s: i32,
    geom: &OctaveGeom,
    space: &ScaleSpace,
    th: Thresholds,
) -> Option<RawKeypoint> {
    let (w, h) = (geom.w as i64, geom.h as i64);
    let (mut x, mut y) = (c.x as i64, c.y as i64);
    let (mut dx, mut dy) = (0i64, 0i64);
    let mut b = [0f64; 3];
    let (mut gx, mut gy, mut gs) = (0f64, 0f64, 0f64);
    let (mut hxx, mut hyy, mut hxy) = (0f64, 0f64, 0f64);
    let mut center = 0f64;
    for _ in 0..REFINE_ITERS {
        x += dx;
        y += dy;
        let at = |ox: i64, oy: i64, os: i32| -> Option<f64> {
            d.at(os, (x + ox) as usize, (y + oy) as usize)
                .map(f64::from)
        };
        center = at(0, 0, 0)?;
        gx = 0.5 * (at(1, 0, 0)? - at(-1, 0, 0)?);
        gy = 0.5 * (at(0, 1, 0)? - at(0, -1, 0)?);
        gs = 0.5 * (at(0, 0, 1)? - at(0, 0, -1)?);
        hxx = at(1, 0, 0)? + at(-1, 0, 0)? - 2.0 * center;
        hyy = at(0, 1, 0)? + at(0, -1, 0)? - 2.0 * center;
        let hss = at(0, 0, 1)? + at(0, 0, -1)? - 2.0 * center;
        hxy = 0.25 * (at(1, 1, 0)? + at(-1, -1, 0)? - at(-1, 1, 0)? - at(1, -1, 0)?);
        let hxs = 0.25 * (at(1, 0, 1)? + at(-1, 0, -1)? - at(-1, 0, 1)? - at(1, 0, -1)?);
        let hys = 0.25 * (at(0, 1, 1)? + at(0, -1, -1)? - at(0, -1, 1)? - at(0, 1, -1)?);
        // A is column-major in VLFeat (Aat(i,j) = A[i + 3j]); symmetric here.
        let mut a = [[hxx, hxy, hxs], [hxy, hyy, hys], [hxs, hys, hss]];
        b = [-gx, -gy, -gs];
        solve3(&mut a, &mut b);
        dx =
            if b[0] > 0.6 && x < w - 2 { 1 } else { 0 } + if b[0] < -0.6 && x > 1 { -1 } else { 0 };
        dy =
            if b[1] > 0.6 && y < h - 2 { 1 } else { 0 } + if b[1] < -0.6 && y > 1 { -1 } else { 0 };
        if dx == 0 && dy == 0 {
            break;
        }
    }
    let val = center + 0.5 * (gx * b[0] + gy * b[1] + gs * b[2]);
    let score = (hxx + hyy) * (hxx + hyy) / (hxx * hyy - hxy * hxy);
    let xn = x as f64 + b[0];
    let yn = y as f64 + b[1];
    let sn = s as f64 + b[2];
    let te = th.edge;
    let good = val.abs() > th.peak
        && score < (te + 1.0) * (te + 1.0) / te
        && score >= 0.0
        && b[0].abs() < 1.5
        && b[1].abs() < 1.5
        && b[2].abs() < 1.5
        && xn >= 0.0
        && xn <= (w - 1) as f64
        && yn >= 0.0
        && yn <= (h - 1) as f64
        && sn >= space.s_min as f64
        && sn <= space.s_max as f64;
    if !good {
        return None;
    }
    let xper = geom.xper();
    Some(RawKeypoint {
        x: (xn * xper) as f32,
        y: (yn * xper) as f32,
        sigma: (space.sigma0 * 2f64.powf(sn / space.s as f64) * xper) as f32,
        response: val.abs() as f32,
    })
}

/// VLFeat's Gauss elimination with partial pivoting on the 3x3 system (row-major `a` here,
/// the matrix is symmetric). A singular pivot gives `b = 0`.
#[allow(clippy::needless_range_loop)]
fn solve3(a: &mut [[f64; 3]; 3], b: &mut [f64; 3]) {
    for j in 0..3 {
        let mut maxa = 0f64;
        let mut maxabsa = 0f64;
        let mut maxi = j;
        for (i, row) in a.iter().enumerate().skip(j) {
            let v = row[j];
            if v.abs() > maxabsa {
                maxa = v;
                maxabsa = v.abs();
                maxi = i;
            }
        }
        if maxabsa < 1e-10f32 as f64 {
            *b = [0.0; 3];
            break;
        }
        let i = maxi;
        for jj in j..3 {
            let tmp = a[i][jj];
            a[i][jj] = a[j][jj];
            a[j][jj] = tmp;
            a[j][jj] /= maxa;
        }
        b.swap(i, j);
        b[j] /= maxa;
        for ii in j + 1..3 {
            let x = a[ii][j];
            for jj in j..3 {
                a[ii][jj] -= x * a[j][jj];
            }
            b[ii] -= x * b[j];
        }
    }
    for i in (1..3).rev() {
        let x = b[i];
        for ii in (0..i).rev() {
            b[ii] -= x * a[ii][i];
        }
    }
}

/// Processes one octave band by band, appending to `levels` (index = detection level
/// `0..S`) and writing the next octave's base (downsampled level `s_best`) into `next_base`
/// when given.
#[allow(clippy::too_many_arguments)]
pub(crate) fn process_octave(
    isa: Isa,
    space: &ScaleSpace,
    geom: &OctaveGeom,
    src: &BaseSource<'_>,
    first: bool,
    bufs: &mut BandBuffers,
    budget_bytes: usize,
    th: Thresholds,
    settings: DescribeSettings,
    threads: usize,
    levels: &mut [LevelOutput],
    mut next_base: Option<&mut Vec<f32>>,
) {
    let (w, h) = (geom.w, geom.h);
    let halo = space.halo_rows(first);
    let rows_fit = budget_bytes / (7 * 4 * w.max(1));
    let core = if rows_fit >= h {
        h
    } else {
        rows_fit.saturating_sub(2 * halo).max(16)
    };
    let (nw, nh) = (w / 2, h / 2);
    if let Some(nb) = next_base.as_deref_mut() {
        nb.clear();
        nb.resize(nw * nh, 0.0);
    }
    let base_kernel = if first {
        space.first_base.as_ref()
    } else {
        space.next_base.as_ref()
    };
    let mut r0 = 0;
    while r0 < h {
        let r1 = (r0 + core).min(h);
        let a = r0.saturating_sub(halo);
        let b = (r1 + halo).min(h);
        let rows = b - a;
        let n = rows * w;
        for p in bufs.ring.iter_mut() {
            p.resize(n, 0.0);
        }
        bufs.temp.resize(n, 0.0);
        let slot = |lvl: i32| ((lvl - space.s_min) as usize) % 4;
        // level s_min
        {
            let (ring, temp) = (&mut bufs.ring, &mut bufs.temp);
            let p0 = &mut ring[slot(space.s_min)];
            fill_base(src, geom, a, b, p0, threads);
            if let Some(k) = base_kernel {
                gauss::smooth(isa, p0, temp, w, rows, k, threads);
                std::mem::swap(p0, temp);
            }
        }
        let smooth_level = |bufs: &mut BandBuffers, lvl: i32| {
            let k = &space.level_kernels[(lvl - space.s_min - 1) as usize];
            let (src_i, dst_i) = (slot(lvl - 1), slot(lvl));
            let (s_lo, s_hi) = (src_i.min(dst_i), src_i.max(dst_i));
            let (lo, hi) = bufs.ring.split_at_mut(s_hi);
            let (src, dst) = if src_i < dst_i {
                (&lo[s_lo], &mut hi[0])
            } else {
                (&hi[0], &mut lo[s_lo])
            };
            gauss::smooth(isa, src, dst, w, rows, k, threads);
        };
        for lvl in space.s_min + 1..=(space.s_min + 3).min(space.s_max) {
            smooth_level(bufs, lvl);
        }
        for s in space.s_min + 1..=space.s_max - 2 {
            if s > space.s_min + 1 {
                smooth_level(bufs, s + 2);
            }
            let g = [
                &bufs.ring[slot(s - 1)][..n],
                &bufs.ring[slot(s)][..n],
                &bufs.ring[slot(s + 1)][..n],
                &bufs.ring[slot(s + 2)][..n],
            ];
            let dog = DogView {
                g,
                w,
                first_row: a,
                rows,
            };
            let y0 = r0.max(1);
            let y1 = r1.min(h.saturating_sub(1));
            let cands: Vec<Candidate> = if y0 < y1 && w >= 3 {
                let step = ((y1 - y0) / (threads * 4)).max(8);
                let chunks: Vec<(usize, usize)> = (y0..y1)
                    .step_by(step)
                    .map(|c| (c, (c + step).min(y1)))
                    .collect();
                chunks
                    .par_iter()
                    .map(|&(c0, c1)| find_candidates(isa, &dog, c0, c1, w, th.peak))
                    .collect::<Vec<_>>()
                    .concat()
            } else {
                Vec::new()
            };
            let xper = geom.xper();
            let kps: Vec<RawKeypoint> = cands
                .par_iter()
                .filter_map(|&c| refine(&dog, c, s, geom, space, th))
                .collect();
            let mut results: Vec<Vec<LevelFeature>> = Vec::new();
            if !kps.is_empty() {
                // gradient rows reached by the windows of these keypoints
                let reach = halo.min(h);
                let ys = kps.iter().map(|k| (k.y as f64 / xper + 0.5) as usize);
                let gy0 = ys.clone().min().unwrap_or(0).saturating_sub(reach).max(a);
                let gy1 = (ys.max().unwrap_or(0) + reach + 1).min(b);
                bufs.grad.resize(2 * w * (gy1 - gy0), 0.0);
                descriptor::gradient_rows(isa, g[1], w, h, a, gy0, gy1, &mut bufs.grad, threads);
                let gv = GradView {
                    data: &bufs.grad,
                    width: w,
                    height: h,
                    first_row: gy0,
                };
                results = kps
                    .par_iter()
                    .map(|kp| describe(isa, &gv, kp, xper, settings))
                    .collect();
            }
            let out = &mut levels[(s - space.s_min - 1) as usize];
            out.num_keypoints += kps.len();
            for feats in results {
                out.features.extend(feats);
            }
        }
        if let Some(nb) = next_base.as_deref_mut() {
            let lvl = &bufs.ring[slot(space.s_best())];
            let (ya, yb) = (r0.div_ceil(2), r1.div_ceil(2).min(nh));
            if ya < yb && nw > 0 {
                nb[ya * nw..yb * nw]
                    .par_chunks_mut(nw * 16)
                    .enumerate()
                    .for_each(|(ci, dst_rows)| {
                        for (ri, dst) in dst_rows.chunks_exact_mut(nw).enumerate() {
                            let y2 = ya + ci * 16 + ri;
                            let src_row = &lvl[(2 * y2 - a) * w..(2 * y2 - a) * w + w];
                            for (x2, d) in dst.iter_mut().enumerate() {
                                *d = src_row[2 * x2];
                            }
                        }
                    });
            }
        }
        r0 = r1;
    }
}

dispatch! {
    /// Orientations and descriptors of one keypoint.
    fn describe(
        level: &GradView<'_>,
        kp: &RawKeypoint,
        xper: f64,
        settings: DescribeSettings,
    ) -> Vec<LevelFeature> => describe_body::<PLAIN_NATIVE_FLOOR>, avx2: describe_body::<true>;
}

/// Whether the plain copy floors with `f32::floor` / `f64::floor`: on aarch64 that is one
/// instruction (`frintm`, baseline there); elsewhere the baseline has none (a library call).
const PLAIN_NATIVE_FLOOR: bool = cfg!(target_arch = "aarch64");

/// `NATIVE_FLOOR`: floors by the CPU's rounding instruction (AVX2 copy), see
/// `descriptor::floor32`; the same results.
#[inline(always)]
fn describe_body<const NATIVE_FLOOR: bool>(
    level: &GradView<'_>,
    kp: &RawKeypoint,
    xper: f64,
    settings: DescribeSettings,
) -> Vec<LevelFeature> {
    let ok = OctaveKeypoint {
        x: kp.x as f64 / xper,
        y: kp.y as f64 / xper,
        sigma: kp.sigma as f64 / xper,
    };
    let mut angles = [0f64; 4];
    let n = if settings.upright {
        1
    } else {
        descriptor::orientations::<NATIVE_FLOOR>(level, &ok, &mut angles)
    };
    let n = n.min(settings.max_orientations);
    let mut out = Vec::with_capacity(n);
    let mut raw = [0f32; 128];
    for &angle in &angles[..n] {
        descriptor::raw_descriptor::<NATIVE_FLOOR>(level, &ok, angle, &mut raw);
        out.push(LevelFeature {
            kp: *kp,
            angle: angle as f32,
            descriptor: descriptor::finalize(&raw, settings.normalization),
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simd::test_rng::Rng;

    /// A DoG view of four Gaussian levels holding rows `first_row..first_row + rows`.
    fn dog_of(levels: &[Vec<f32>], w: usize, first_row: usize, rows: usize) -> DogView<'_> {
        DogView {
            g: [&levels[0], &levels[1], &levels[2], &levels[3]],
            w,
            first_row,
            rows,
        }
    }

    /// The extremum scan's AVX2 copy finds exactly the baseline copy's candidates on random
    /// DoG stacks (noise gives extrema everywhere), for widths around the block size.
    #[test]
    fn candidate_scan_is_the_same_on_every_simd_path() {
        let mut rng = Rng(77);
        for (w, rows) in [(3, 5), (17, 9), (40, 31), (203, 26)] {
            let levels: Vec<Vec<f32>> = (0..4)
                .map(|l| {
                    (0..w * rows)
                        .map(|_| l as f32 * 0.01 + 0.05 * rng.unit())
                        .collect()
                })
                .collect();
            let dog = dog_of(&levels, w, 3, rows);
            for peak in [0.0005, 0.004, 0.02] {
                let plain = find_candidates(Isa::PLAIN, &dog, 3, 3 + rows, w, peak);
                for isa in Isa::available() {
                    let got = find_candidates(isa, &dog, 3, 3 + rows, w, peak);
                    let xy = |c: &Vec<Candidate>| c.iter().map(|c| (c.x, c.y)).collect::<Vec<_>>();
                    assert_eq!(xy(&got), xy(&plain), "{}", isa.name());
                }
                if peak < 0.001 && w > 3 {
                    assert!(!plain.is_empty());
                }
            }
        }
    }

    /// The scan against a direct transcription of VLFeat's `CHECK_NEIGHBORS` (26 strict
    /// comparisons), on random DoG stacks with many ties (values on a coarse grid).
    #[test]
    fn candidate_scan_matches_vlfeat_neighbour_test() {
        let mut rng = Rng(99);
        for (w, rows, steps) in [(41, 12, 0.0f32), (70, 9, 64.0), (35, 20, 8.0)] {
            let levels: Vec<Vec<f32>> = (0..4)
                .map(|_| {
                    (0..w * rows)
                        .map(|_| {
                            let v = 0.03 * rng.unit();
                            if steps > 0.0 {
                                (v * steps / 0.03).round() * (0.03 / steps)
                            } else {
                                v
                            }
                        })
                        .collect()
                })
                .collect();
            let dog = dog_of(&levels, w, 0, rows);
            for peak in [0.0001, 0.003] {
                let thr = smallest_f32_at_least(0.8 * peak);
                let mut want = Vec::new();
                for y in 1..rows - 1 {
                    for x in 1..w - 1 {
                        let d = |ds: i32, dx: i32, dy: i32| {
                            let at = |l: usize| {
                                levels[l][(y as i32 + dy) as usize * w + (x as i32 + dx) as usize]
                            };
                            at((ds + 2) as usize) - at((ds + 1) as usize)
                        };
                        let v = d(0, 0, 0);
                        let mut gt = v >= thr;
                        let mut lt = v <= -thr;
                        for ds in -1..=1 {
                            for dy in -1..=1 {
                                for dx in -1..=1 {
                                    if (ds, dy, dx) != (0, 0, 0) {
                                        gt &= v > d(ds, dx, dy);
                                        lt &= v < d(ds, dx, dy);
                                    }
                                }
                            }
                        }
                        // (`gt` and `lt` exclude each other: thr > 0)
                        if gt || lt {
                            want.push((x, y));
                        }
                    }
                }
                for isa in Isa::available() {
                    let got: Vec<(usize, usize)> = find_candidates(isa, &dog, 0, rows, w, peak)
                        .iter()
                        .map(|c| (c.x, c.y))
                        .collect();
                    assert_eq!(got, want, "{} w={w} steps={steps} peak={peak}", isa.name());
                }
            }
        }
    }

    /// Orientations and descriptors from the AVX2 copy equal the baseline copy's bit for bit
    /// on random gradients and keypoints (fractional positions, all scales, near borders).
    #[test]
    fn describe_is_the_same_on_every_simd_path() {
        let mut rng = Rng(4242);
        let (w, h) = (120, 90);
        let level: Vec<f32> = (0..w * h).map(|_| rng.unit()).collect();
        let mut grad = vec![0f32; 2 * w * h];
        for isa in Isa::available() {
            let mut g2 = vec![0f32; 2 * w * h];
            descriptor::gradient_rows(isa, &level, w, h, 0, 0, h, &mut g2, 2);
            if isa == Isa::PLAIN {
                grad = g2;
            } else {
                assert!(g2
                    .iter()
                    .zip(&grad)
                    .all(|(a, b)| a.to_bits() == b.to_bits()));
            }
        }
        let gv = GradView {
            data: &grad,
            width: w,
            height: h,
            first_row: 0,
        };
        let settings = DescribeSettings {
            max_orientations: 4,
            upright: false,
            normalization: Normalization::L1Root,
        };
        let mut n = 0;
        for i in 0..400 {
            let xper = [0.5, 1.0, 2.0][i % 3];
            let kp = RawKeypoint {
                x: (rng.range(-2.0, w as f64 + 2.0) * xper) as f32,
                y: (rng.range(-2.0, h as f64 + 2.0) * xper) as f32,
                sigma: (rng.range(1.0, 6.5) * xper) as f32,
                response: 0.1,
            };
            let plain = describe(Isa::PLAIN, &gv, &kp, xper, settings);
            n += plain.len();
            for isa in Isa::available() {
                let got = describe(isa, &gv, &kp, xper, settings);
                assert_eq!(got.len(), plain.len());
                for (a, b) in got.iter().zip(&plain) {
                    assert_eq!(a.angle.to_bits(), b.angle.to_bits(), "{}", isa.name());
                    assert_eq!(a.descriptor, b.descriptor, "{}", isa.name());
                }
            }
        }
        assert!(n > 300, "{n} features");
    }

    #[test]
    fn solve3_solves() {
        let mut a = [[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]];
        let orig = a;
        let mut b = [1.0, 2.0, 3.0];
        let rhs = b;
        solve3(&mut a, &mut b);
        for i in 0..3 {
            let r: f64 = (0..3).map(|j| orig[i][j] * b[j]).sum();
            assert!((r - rhs[i]).abs() < 1e-12);
        }
        let mut z = [[0.0; 3]; 3];
        let mut b = [1.0, 1.0, 1.0];
        solve3(&mut z, &mut b);
        assert_eq!(b, [0.0; 3]);
    }

    #[test]
    fn standard_scale_space() {
        let sp = ScaleSpace::new(3, -1);
        assert_eq!((sp.s_min, sp.s_max, sp.s_best()), (-1, 4, 2));
        assert!(sp.next_base.is_none());
        let k = sp.first_base.as_ref().map(|k| k.radius);
        assert_eq!(k, Some(5)); // sqrt(1.6^2 - 1) = 1.249 -> ceil(4.996)
        assert_eq!(sp.level_kernels.len(), 5);
        assert!(sp.halo_rows(true) > 60);
    }
}
