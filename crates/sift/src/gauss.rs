//! Separable Gaussian smoothing with VLFeat's kernel (`_vl_sift_smooth`): width
//! `max(ceil(4 sigma), 1)`, normalised in single precision, edges padded by continuity,
//! vertical pass then horizontal pass, taps accumulated in the same order as VLFeat.
//!
//! Works on a *band* of image rows: rows outside the band are replaced by the band's edge rows,
//! so the first and last few rows of a band that does not touch the image border are not exact;
//! callers keep enough overlap (see `octave::halo_rows`).

use rayon::prelude::*;

use crate::simd::{dispatch, Isa};

/// A normalised, symmetric Gaussian kernel.
#[derive(Debug, Clone)]
pub(crate) struct Kernel {
    /// Half-width (taps `-radius..=radius`).
    pub radius: usize,
    /// `2 * radius + 1` taps.
    pub taps: Vec<f32>,
}

impl Kernel {
    /// VLFeat's kernel for `sigma` (> 0).
    pub fn new(sigma: f64) -> Self {
        let radius = ((4.0 * sigma).ceil() as usize).max(1);
        let mut taps: Vec<f32> = (0..2 * radius + 1)
            .map(|j| {
                let d = (j as f32 - radius as f32) / sigma as f32;
                (-0.5 * (d * d) as f64).exp() as f32
            })
            .collect();
        let mut acc = 0f32;
        for t in &taps {
            acc += *t;
        }
        for t in &mut taps {
            *t /= acc;
        }
        Self { radius, taps }
    }
}

/// Rows per parallel task.
fn rows_per_task(rows: usize, threads: usize) -> usize {
    (rows / (threads * 4).max(1)).max(1)
}

/// Output values accumulated in registers at a time by [`accumulate`]: 8 vectors of partial
/// sums, enough independent add chains to hide the add latency (SSE2: 4 lanes; AVX2: 8 lanes,
/// a wider block; aarch64 NEON: 4 lanes but 32 registers, 16 vectors). The block size does not
/// change any result.
const BLOCK: usize = if cfg!(target_arch = "aarch64") {
    64
} else {
    32
};
/// [`BLOCK`] for the AVX2 copy.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const BLOCK_AVX2: usize = 64;

/// `out[x] = sum_j taps[j] * src_j[x]`, the taps summed in order from 0.0 (VLFeat's order),
/// where `src(j, x0, len)` is `src_j[x0..x0 + len]`. Works on blocks of `B` outputs so
/// that the partial sums stay in registers across taps instead of going through memory.
#[inline(always)]
fn accumulate<'a, const B: usize>(
    out: &mut [f32],
    taps: &[f32],
    src: impl Fn(usize, usize, usize) -> &'a [f32],
) {
    let n = out.len();
    let mut blocks = out.chunks_exact_mut(B);
    for (bi, o) in blocks.by_ref().enumerate() {
        let x0 = bi * B;
        let mut acc = [0f32; B];
        for (j, &c) in taps.iter().enumerate() {
            let s = src(j, x0, B);
            for (a, &v) in acc.iter_mut().zip(s) {
                *a += v * c;
            }
        }
        o.copy_from_slice(&acc);
    }
    let rest = blocks.into_remainder();
    if !rest.is_empty() {
        let x0 = n - rest.len();
        let len = rest.len();
        rest.fill(0.0);
        for (j, &c) in taps.iter().enumerate() {
            for (o, &v) in rest.iter_mut().zip(src(j, x0, len)) {
                *o += v * c;
            }
        }
    }
}

/// Both passes: `dst = horizontal(vertical(src))` (rows and columns clamped to the band), row
/// by row: each row's vertical result goes into a padded row buffer and is smoothed
/// horizontally from there, so no intermediate plane is written and read back, and there is
/// one parallel section instead of two. Same operations, same order as the two passes.
pub(crate) fn smooth(
    isa: Isa,
    src: &[f32],
    dst: &mut [f32],
    w: usize,
    rows: usize,
    k: &Kernel,
    threads: usize,
) {
    if w == 0 || rows == 0 {
        return;
    }
    let n = w * rows;
    let (src, dst) = (&src[..n], &mut dst[..n]);
    let chunk = rows_per_task(rows, threads);
    dst.par_chunks_mut(w * chunk)
        .enumerate()
        .for_each(|(ci, out_rows)| smooth_rows(isa, src, out_rows, w, ci * chunk, k));
}

dispatch! {
    /// Rows `r0..` of [`smooth`] (as many as `out_rows` holds) over the band `src`.
    fn smooth_rows(src: &[f32], out_rows: &mut [f32], w: usize, r0: usize, k: &Kernel) =>
        smooth_rows_body::<BLOCK>, avx2: smooth_rows_body::<BLOCK_AVX2>;
}

#[inline(always)]
fn smooth_rows_body<const B: usize>(
    src: &[f32],
    out_rows: &mut [f32],
    w: usize,
    r0: usize,
    k: &Kernel,
) {
    let rows = src.len() / w;
    let rad = k.radius;
    let mut pad = vec![0f32; w + 2 * rad];
    for (ri, out) in out_rows.chunks_exact_mut(w).enumerate() {
        let r = r0 + ri;
        // vertical: `pad[rad + x] = sum_j taps[j] * src[clamp(r + j - rad)][x]`
        accumulate::<B>(&mut pad[rad..rad + w], &k.taps, |j, x0, len| {
            let rr = (r + j).saturating_sub(rad).min(rows - 1);
            &src[rr * w + x0..rr * w + x0 + len]
        });
        let (first, last) = (pad[rad], pad[rad + w - 1]);
        pad[..rad].fill(first);
        pad[rad + w..].fill(last);
        // horizontal, columns clamped through the padding
        let pad = &pad;
        accumulate::<B>(out, &k.taps, |j, x0, len| &pad[j + x0..j + x0 + len]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Straightforward 2-D reference: vertical then horizontal, clamped indices, f32 sums in
    /// tap order (what VLFeat's `vl_imconvcol_vf` computes).
    fn reference(img: &[f32], w: usize, h: usize, k: &Kernel) -> Vec<f32> {
        let r = k.radius as isize;
        let mut tmp = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0f32;
                for j in -r..=r {
                    let yy = (y as isize + j).clamp(0, h as isize - 1) as usize;
                    acc += img[yy * w + x] * k.taps[(j + r) as usize];
                }
                tmp[y * w + x] = acc;
            }
        }
        let mut out = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0f32;
                for j in -r..=r {
                    let xx = (x as isize + j).clamp(0, w as isize - 1) as usize;
                    acc += tmp[y * w + xx] * k.taps[(j + r) as usize];
                }
                out[y * w + x] = acc;
            }
        }
        out
    }

    #[test]
    fn kernel_is_normalised_and_symmetric() {
        for sigma in [0.3, 1.249, 1.6, 3.09] {
            let k = Kernel::new(sigma);
            assert_eq!(k.radius, ((4.0 * sigma).ceil() as usize).max(1));
            let s: f32 = k.taps.iter().sum();
            assert!((s - 1.0).abs() < 1e-5);
            for i in 0..k.taps.len() {
                assert_eq!(k.taps[i], k.taps[k.taps.len() - 1 - i]);
            }
        }
    }

    #[test]
    fn separable_matches_reference_bitwise() {
        let (w, h) = (37, 23);
        let img: Vec<f32> = (0..w * h)
            .map(|i| ((i * 7919) % 251) as f32 / 255.0)
            .collect();
        for isa in Isa::available() {
            for threads in [1, 3] {
                let k = Kernel::new(1.7);
                let mut out = vec![0f32; w * h];
                smooth(isa, &img, &mut out, w, h, &k, threads);
                assert_eq!(out, reference(&img, w, h, &k), "{}", isa.name());
            }
        }
    }

    #[test]
    fn constant_image_stays_constant() {
        let (w, h) = (5, 4);
        let img = vec![0.5f32; w * h];
        let k = Kernel::new(2.5);
        let mut out = vec![0f32; w * h];
        smooth(Isa::PLAIN, &img, &mut out, w, h, &k, 1);
        assert!(out.iter().all(|v| (v - 0.5).abs() < 1e-6));
    }

    /// The AVX2 copy gives the plain copy's bits on random images, every kernel size the
    /// scale space uses and widths around the block size.
    #[test]
    fn avx2_copy_matches_plain_on_random_input() {
        let mut rng = crate::simd::test_rng::Rng(0x9e37_79b9_7f4a_7c15);
        for (w, h) in [(1, 3), (31, 9), (32, 17), (97, 40), (301, 33)] {
            let img: Vec<f32> = (0..w * h).map(|_| rng.unit()).collect();
            for sigma in [0.4, 1.249, 1.226, 1.545, 1.946, 2.452, 3.09] {
                let k = Kernel::new(sigma);
                let run = |isa: Isa| {
                    let mut out = vec![0f32; w * h];
                    smooth(isa, &img, &mut out, w, h, &k, 2);
                    out
                };
                let plain = run(Isa::PLAIN);
                assert_eq!(plain, reference(&img, w, h, &k));
                for isa in Isa::available() {
                    let o = run(isa);
                    assert!(o
                        .iter()
                        .zip(&plain)
                        .all(|(a, b)| a.to_bits() == b.to_bits()));
                }
            }
        }
    }
}
