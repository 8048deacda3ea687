//! Squared L2 distance between 128-byte SIFT descriptors.
//!
//! A scalar reference ([`distance_sq_scalar`]) and vectorised paths behind one safe API
//! ([`distance_sq`], [`best_two`]):
//!
//! * x86_64: AVX2, chosen at run time (`is_x86_feature_detected!("avx2")`, checked once);
//!   otherwise the scalar code, which LLVM auto-vectorises with the SSE2 baseline.
//! * aarch64: NEON (always present on that target, so chosen at compile time).
//! * armv7 and anything else: the scalar code. `core::arch::arm` NEON intrinsics are not stable
//!   Rust; with `-C target-feature=+neon` (the project's armv7 config) LLVM vectorises the scalar
//!   loop itself.
//!
//! The largest possible squared distance is `128 * 255^2 = 8_323_200`, well inside `u32`.
//! Every path returns exactly the same integer as the scalar reference (tests check this on
//! random and extreme inputs, on every path the machine can run).

pub use mapdelta_types::{Descriptor, DESCRIPTOR_LEN};

/// The largest squared distance two descriptors can have (`128 * 255^2`).
pub const MAX_DISTANCE_SQ: u32 = (DESCRIPTOR_LEN as u32) * 255 * 255;

/// Which implementation computes distances.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// Plain Rust loop (the reference).
    Scalar,
    /// AVX2 via `core::arch::x86_64` (x86_64 with AVX2 only).
    Avx2,
    /// NEON via `core::arch::aarch64` (aarch64 only).
    Neon,
}

impl Kernel {
    /// The fastest kernel this machine can run.
    pub fn best_available() -> Kernel {
        #[cfg(target_arch = "x86_64")]
        {
            static AVX2: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
            if *AVX2.get_or_init(|| std::arch::is_x86_feature_detected!("avx2")) {
                return Kernel::Avx2;
            }
        }
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        {
            return Kernel::Neon;
        }
        #[allow(unreachable_code)]
        Kernel::Scalar
    }

    /// Every kernel this machine can run (the scalar one first).
    pub fn available() -> Vec<Kernel> {
        let mut kernels = vec![Kernel::Scalar];
        let best = Kernel::best_available();
        if best != Kernel::Scalar {
            kernels.push(best);
        }
        kernels
    }

    /// Whether this kernel can run on this machine.
    pub fn is_available(self) -> bool {
        Kernel::available().contains(&self)
    }
}

/// Squared L2 distance, scalar reference implementation.
#[inline]
pub fn distance_sq_scalar(a: &Descriptor, b: &Descriptor) -> u32 {
    let mut sum = 0u32;
    for (&x, &y) in a.iter().zip(b.iter()) {
        let d = i32::from(x) - i32::from(y);
        sum += d.unsigned_abs() * d.unsigned_abs();
    }
    sum
}

/// Squared L2 distance with the fastest kernel available.
#[inline]
pub fn distance_sq(a: &Descriptor, b: &Descriptor) -> u32 {
    distance_sq_with(Kernel::best_available(), a, b)
}

/// Hints the CPU to start loading `d` into the cache (a no-op where no stable prefetch
/// instruction is available). Performance only: it has no observable effect.
#[inline(always)]
#[allow(unsafe_code)]
pub fn prefetch_descriptor(d: &Descriptor) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let p = d.as_ptr().cast::<i8>();
        // A 64-byte aligned descriptor spans two cache lines, any other three. Rows of a
        // descriptor table share their alignment, so this branch is always predicted.
        let third = !(p as usize).is_multiple_of(64);
        // SAFETY: `prefetch` (SSE, part of the x86_64 baseline) never faults and has no
        // architectural effect; the addresses lie inside the 128-byte array (bytes 0, 64 and,
        // when the array is not 64-byte aligned, 127: each cache line it spans is requested).
        unsafe {
            _mm_prefetch::<_MM_HINT_T0>(p);
            _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(64));
            if third {
                _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(DESCRIPTOR_LEN - 1));
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = d;
    }
}

/// Squared L2 distance with a chosen kernel. A kernel this machine cannot run falls back to the
/// scalar reference (the result is the same either way).
#[inline]
#[allow(unsafe_code)]
pub fn distance_sq_with(kernel: Kernel, a: &Descriptor, b: &Descriptor) -> u32 {
    match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 if Kernel::best_available() == Kernel::Avx2 => {
            // SAFETY: AVX2 support was verified at run time by `best_available`.
            unsafe { x86::distance_sq_avx2(a, b) }
        }
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        Kernel::Neon => neon::distance_sq_neon(a, b),
        _ => distance_sq_scalar(a, b),
    }
}

/// The best and second-best candidates of a query descriptor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BestTwo {
    /// Position (in the candidate list) of the nearest candidate, `None` if there was none.
    pub best: Option<u32>,
    /// Squared distance of the nearest candidate (`u32::MAX` if none).
    pub best_distance_sq: u32,
    /// Squared distance of the second-nearest candidate (`u32::MAX` if fewer than two).
    pub second_distance_sq: u32,
    /// Number of candidates looked at.
    pub candidates: u32,
}

impl BestTwo {
    /// No candidate seen yet.
    pub const EMPTY: BestTwo = BestTwo {
        best: None,
        best_distance_sq: u32::MAX,
        second_distance_sq: u32::MAX,
        candidates: 0,
    };

    /// Fold one more candidate (position `pos`, squared distance `d`) into the result. Ties keep
    /// the earlier candidate as the best (deterministic), and the tie becomes the second best.
    #[inline]
    pub fn push(&mut self, pos: u32, d: u32) {
        self.candidates += 1;
        if d < self.best_distance_sq {
            self.second_distance_sq = self.best_distance_sq;
            self.best_distance_sq = d;
            self.best = Some(pos);
        } else if d < self.second_distance_sq {
            self.second_distance_sq = d;
        }
    }
}

/// Best two of the candidates `descriptors[indices[k]]` for `query` (fastest kernel).
///
/// `BestTwo::best` is a position `k` in `indices`. An index outside `descriptors` is skipped
/// (not counted as a candidate), never a panic.
pub fn best_two(query: &Descriptor, descriptors: &[Descriptor], indices: &[u32]) -> BestTwo {
    best_two_with(Kernel::best_available(), query, descriptors, indices)
}

/// [`best_two`] with a chosen kernel (falls back to scalar if the kernel cannot run here).
#[allow(unsafe_code)]
pub fn best_two_with(
    kernel: Kernel,
    query: &Descriptor,
    descriptors: &[Descriptor],
    indices: &[u32],
) -> BestTwo {
    match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 if Kernel::best_available() == Kernel::Avx2 => {
            // SAFETY: AVX2 support was verified at run time by `best_available`.
            unsafe { x86::best_two_avx2(query, descriptors, indices) }
        }
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        Kernel::Neon => best_two_generic(query, descriptors, indices, neon::distance_sq_neon),
        _ => best_two_generic(query, descriptors, indices, distance_sq_scalar),
    }
}

/// Squared distances from `query` to `descriptors[indices[k]]`, appended to `out` in the order
/// of `indices` (fastest kernel). An index outside `descriptors` is skipped (nothing appended
/// for it), never a panic.
pub fn distances_sq_into(
    query: &Descriptor,
    descriptors: &[Descriptor],
    indices: &[u32],
    out: &mut Vec<u32>,
) {
    distances_sq_into_prefetching(query, descriptors, indices, out, &[]);
}

/// [`distances_sq_into`] that also asks the CPU to load `descriptors[prefetch[k]]` (rows that
/// will be needed soon), spreading those requests evenly over the distance loop (issued as one
/// burst, they stalled the loop in profiles: the core can only track so many misses at once).
/// Performance only: the distances are the same.
pub fn distances_sq_into_prefetching(
    query: &Descriptor,
    descriptors: &[Descriptor],
    indices: &[u32],
    out: &mut Vec<u32>,
    prefetch: &[u32],
) {
    distances_sq_into_with(
        Kernel::best_available(),
        query,
        descriptors,
        indices,
        out,
        prefetch,
    );
}

/// Spreads prefetch requests over a loop: `per` requests (`ceil(m / n)` for `m` requests over
/// `n` iterations) are issued before each iteration, from a cursor, without divisions in the
/// loop.
struct PrefetchSpread<'a> {
    rows: &'a [u32],
    per: usize,
    next: usize,
}

impl<'a> PrefetchSpread<'a> {
    #[inline(always)]
    fn new(rows: &'a [u32], iterations: usize) -> PrefetchSpread<'a> {
        PrefetchSpread {
            rows,
            per: rows.len().div_ceil(iterations.max(1)),
            next: 0,
        }
    }

    /// Issues the next share of requests.
    #[inline(always)]
    fn step(&mut self, descriptors: &[Descriptor]) {
        let end = (self.next + self.per).min(self.rows.len());
        for &row in self.rows.get(self.next..end).unwrap_or(&[]) {
            if let Some(d) = descriptors.get(row as usize) {
                prefetch_descriptor(d);
            }
        }
        self.next = end;
    }
}

/// [`distances_sq_into_prefetching`] with a chosen kernel (falls back to scalar if the kernel
/// cannot run here); `prefetch` may be empty.
#[allow(unsafe_code)]
pub fn distances_sq_into_with(
    kernel: Kernel,
    query: &Descriptor,
    descriptors: &[Descriptor],
    indices: &[u32],
    out: &mut Vec<u32>,
    prefetch: &[u32],
) {
    out.reserve(indices.len());
    let mut spread = PrefetchSpread::new(prefetch, indices.len());
    if indices.is_empty() {
        spread.step(descriptors);
        return;
    }
    match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 if Kernel::best_available() == Kernel::Avx2 => {
            // SAFETY: AVX2 support was verified at run time by `best_available`.
            unsafe { x86::distances_avx2(query, descriptors, indices, out, spread) }
        }
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        Kernel::Neon => {
            for &i in indices {
                spread.step(descriptors);
                if let Some(d) = descriptors.get(i as usize) {
                    out.push(neon::distance_sq_neon(query, d));
                }
            }
        }
        _ => {
            for &i in indices {
                spread.step(descriptors);
                if let Some(d) = descriptors.get(i as usize) {
                    out.push(distance_sq_scalar(query, d));
                }
            }
        }
    }
}

#[inline(always)]
fn best_two_generic(
    query: &Descriptor,
    descriptors: &[Descriptor],
    indices: &[u32],
    dist: impl Fn(&Descriptor, &Descriptor) -> u32,
) -> BestTwo {
    let mut out = BestTwo::EMPTY;
    for (pos, &i) in indices.iter().enumerate() {
        if let Some(d) = descriptors.get(i as usize) {
            out.push(pos as u32, dist(query, d));
        }
    }
    out
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{BestTwo, Descriptor};
    use core::arch::x86_64::*;

    /// AVX2 squared distance: |a-b| per byte (max - min, no overflow), widened to 16 bit,
    /// squared and pair-summed into 32-bit lanes with `vpmaddwd` (each pair <= 2 * 255^2).
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[allow(unsafe_code)]
    #[target_feature(enable = "avx2")]
    #[inline]
    pub(super) unsafe fn distance_sq_avx2(a: &Descriptor, b: &Descriptor) -> u32 {
        let zero = _mm256_setzero_si256();
        let mut acc = _mm256_setzero_si256();
        let mut k = 0;
        while k < 128 {
            // SAFETY: `k + 32 <= 128`, so both 32-byte unaligned loads stay inside the arrays.
            let (va, vb) = unsafe {
                (
                    _mm256_loadu_si256(a.as_ptr().add(k).cast::<__m256i>()),
                    _mm256_loadu_si256(b.as_ptr().add(k).cast::<__m256i>()),
                )
            };
            let diff = _mm256_sub_epi8(_mm256_max_epu8(va, vb), _mm256_min_epu8(va, vb));
            let lo = _mm256_unpacklo_epi8(diff, zero);
            let hi = _mm256_unpackhi_epi8(diff, zero);
            acc = _mm256_add_epi32(acc, _mm256_madd_epi16(lo, lo));
            acc = _mm256_add_epi32(acc, _mm256_madd_epi16(hi, hi));
            k += 32;
        }
        hsum_epi32(acc)
    }

    #[allow(unsafe_code)]
    #[target_feature(enable = "avx2")]
    #[inline]
    fn hsum_epi32(v: __m256i) -> u32 {
        let s = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b01_00_11_10>(s));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b10_11_00_01>(s));
        // The total is at most 8_323_200 < 2^31, so the sign bit is never set.
        _mm_cvtsi128_si32(s) as u32
    }

    /// Distances with the query held in registers across candidates, appended to `out`.
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[allow(unsafe_code)]
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn distances_avx2(
        query: &Descriptor,
        descriptors: &[Descriptor],
        indices: &[u32],
        out: &mut Vec<u32>,
        mut spread: super::PrefetchSpread<'_>,
    ) {
        // SAFETY: each load reads 32 bytes at offsets 0, 32, 64, 96 of a 128-byte array.
        let q = unsafe {
            [
                _mm256_loadu_si256(query.as_ptr().cast::<__m256i>()),
                _mm256_loadu_si256(query.as_ptr().add(32).cast::<__m256i>()),
                _mm256_loadu_si256(query.as_ptr().add(64).cast::<__m256i>()),
                _mm256_loadu_si256(query.as_ptr().add(96).cast::<__m256i>()),
            ]
        };
        let zero = _mm256_setzero_si256();
        for &i in indices {
            spread.step(descriptors);
            let Some(d) = descriptors.get(i as usize) else {
                continue;
            };
            let mut acc = _mm256_setzero_si256();
            for (k, &qk) in q.iter().enumerate() {
                // SAFETY: `k < 4`, so the 32-byte load at `32 k` stays inside the 128-byte array.
                let vd = unsafe { _mm256_loadu_si256(d.as_ptr().add(32 * k).cast::<__m256i>()) };
                let diff = _mm256_sub_epi8(_mm256_max_epu8(qk, vd), _mm256_min_epu8(qk, vd));
                let lo = _mm256_unpacklo_epi8(diff, zero);
                let hi = _mm256_unpackhi_epi8(diff, zero);
                acc = _mm256_add_epi32(acc, _mm256_madd_epi16(lo, lo));
                acc = _mm256_add_epi32(acc, _mm256_madd_epi16(hi, hi));
            }
            out.push(hsum_epi32(acc));
        }
    }

    /// Best two with the query held in registers across candidates.
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[allow(unsafe_code)]
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn best_two_avx2(
        query: &Descriptor,
        descriptors: &[Descriptor],
        indices: &[u32],
    ) -> BestTwo {
        // SAFETY: each load reads 32 bytes at offsets 0, 32, 64, 96 of a 128-byte array.
        let q = unsafe {
            [
                _mm256_loadu_si256(query.as_ptr().cast::<__m256i>()),
                _mm256_loadu_si256(query.as_ptr().add(32).cast::<__m256i>()),
                _mm256_loadu_si256(query.as_ptr().add(64).cast::<__m256i>()),
                _mm256_loadu_si256(query.as_ptr().add(96).cast::<__m256i>()),
            ]
        };
        let zero = _mm256_setzero_si256();
        let mut out = BestTwo::EMPTY;
        for (pos, &i) in indices.iter().enumerate() {
            let Some(d) = descriptors.get(i as usize) else {
                continue;
            };
            let mut acc = _mm256_setzero_si256();
            for (k, &qk) in q.iter().enumerate() {
                // SAFETY: `k < 4`, so the 32-byte load at `32 k` stays inside the 128-byte array.
                let vd = unsafe { _mm256_loadu_si256(d.as_ptr().add(32 * k).cast::<__m256i>()) };
                let diff = _mm256_sub_epi8(_mm256_max_epu8(qk, vd), _mm256_min_epu8(qk, vd));
                let lo = _mm256_unpacklo_epi8(diff, zero);
                let hi = _mm256_unpackhi_epi8(diff, zero);
                acc = _mm256_add_epi32(acc, _mm256_madd_epi16(lo, lo));
                acc = _mm256_add_epi32(acc, _mm256_madd_epi16(hi, hi));
            }
            out.push(pos as u32, hsum_epi32(acc));
        }
        out
    }
}

#[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
mod neon {
    use super::Descriptor;
    use core::arch::aarch64::*;

    /// NEON squared distance: `vabdq_u8` (|a-b| per byte), `vmull_u8` squares into 16 bit
    /// (255^2 fits), `vpadalq_u16` pair-adds into 32-bit lanes, `vaddvq_u32` sums the lanes.
    #[allow(unsafe_code)]
    #[inline]
    pub(super) fn distance_sq_neon(a: &Descriptor, b: &Descriptor) -> u32 {
        // SAFETY: this module is compiled only with `target_feature = "neon"` enabled for the
        // whole crate, so every NEON intrinsic is supported by the CPU; `k + 16 <= 128`, so
        // both 16-byte loads stay inside the 128-byte arrays.
        unsafe {
            let mut acc = vdupq_n_u32(0);
            let mut k = 0;
            while k < 128 {
                let va = vld1q_u8(a.as_ptr().add(k));
                let vb = vld1q_u8(b.as_ptr().add(k));
                let diff = vabdq_u8(va, vb);
                let lo = vmull_u8(vget_low_u8(diff), vget_low_u8(diff));
                let hi = vmull_high_u8(diff, diff);
                acc = vpadalq_u16(acc, lo);
                acc = vpadalq_u16(acc, hi);
                k += 16;
            }
            vaddvq_u32(acc)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic SplitMix64 so tests need no RNG crate.
    struct SplitMix(u64);
    impl SplitMix {
        fn next(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
        fn descriptor(&mut self) -> Descriptor {
            let mut d = [0u8; 128];
            for chunk in d.chunks_mut(8) {
                chunk.copy_from_slice(&self.next().to_le_bytes());
            }
            d
        }
    }

    /// Independent reference: floating-point sum of squares.
    fn reference_f64(a: &Descriptor, b: &Descriptor) -> u32 {
        let s: f64 = a
            .iter()
            .zip(b)
            .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
            .sum();
        s as u32
    }

    #[test]
    fn extremes_match_closed_form() {
        let zeros = [0u8; 128];
        let full = [255u8; 128];
        for k in Kernel::available() {
            assert_eq!(distance_sq_with(k, &zeros, &full), MAX_DISTANCE_SQ, "{k:?}");
            assert_eq!(distance_sq_with(k, &full, &zeros), MAX_DISTANCE_SQ, "{k:?}");
            assert_eq!(distance_sq_with(k, &full, &full), 0, "{k:?}");
            assert_eq!(distance_sq_with(k, &zeros, &zeros), 0, "{k:?}");
        }
        assert_eq!(MAX_DISTANCE_SQ, 8_323_200);
    }

    #[test]
    fn every_kernel_equals_scalar_on_random_and_structured_inputs() {
        let mut rng = SplitMix(7);
        let mut pairs: Vec<(Descriptor, Descriptor)> = Vec::new();
        for _ in 0..2000 {
            pairs.push((rng.descriptor(), rng.descriptor()));
        }
        // One byte differs at every position, by the maximum, in both directions (catches lane
        // or offset mistakes and sign/saturation bugs).
        for pos in 0..128 {
            let mut a = [0u8; 128];
            let b = [0u8; 128];
            a[pos] = 255;
            pairs.push((a, b));
            pairs.push((b, a));
            let mut c = [128u8; 128];
            c[pos] = 0;
            pairs.push((c, [128u8; 128]));
        }
        // Alternating extremes (high bit set in one of two inputs everywhere).
        let alt: Descriptor = std::array::from_fn(|i| if i % 2 == 0 { 0 } else { 255 });
        let alt2: Descriptor = std::array::from_fn(|i| if i % 2 == 0 { 255 } else { 0 });
        pairs.push((alt, alt2));
        for (a, b) in &pairs {
            let r = reference_f64(a, b);
            assert_eq!(distance_sq_scalar(a, b), r);
            for k in Kernel::available() {
                assert_eq!(distance_sq_with(k, a, b), r, "{k:?}");
            }
        }
    }

    #[test]
    fn best_available_is_vectorised_on_known_targets() {
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        assert_eq!(Kernel::best_available(), Kernel::Neon);
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            assert_eq!(Kernel::best_available(), Kernel::Avx2);
        }
    }

    #[test]
    fn best_two_agrees_with_sort_on_every_kernel() {
        let mut rng = SplitMix(11);
        let descriptors: Vec<Descriptor> = (0..300).map(|_| rng.descriptor()).collect();
        for trial in 0..50 {
            let query = rng.descriptor();
            let n = (trial * 7) % 40;
            let indices: Vec<u32> = (0..n).map(|_| (rng.next() % 300) as u32).collect();
            let mut sorted: Vec<(u32, u32)> = indices
                .iter()
                .enumerate()
                .map(|(p, &i)| (reference_f64(&query, &descriptors[i as usize]), p as u32))
                .collect();
            sorted.sort();
            for k in Kernel::available() {
                let got = best_two_with(k, &query, &descriptors, &indices);
                assert_eq!(got.candidates as usize, indices.len());
                match sorted.first() {
                    None => assert_eq!(got, BestTwo::EMPTY),
                    Some(&(d, p)) => {
                        assert_eq!(got.best_distance_sq, d, "{k:?}");
                        assert_eq!(got.best, Some(p), "{k:?} (ties keep the earlier one)");
                        let second = sorted.get(1).map_or(u32::MAX, |s| s.0);
                        assert_eq!(got.second_distance_sq, second, "{k:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn distances_into_equal_scalar_on_every_kernel() {
        let mut rng = SplitMix(23);
        let descriptors: Vec<Descriptor> = (0..200).map(|_| rng.descriptor()).collect();
        for trial in 0..40 {
            let query = rng.descriptor();
            let n = (trial * 5) % 37;
            // Some indices out of range: skipped.
            let indices: Vec<u32> = (0..n).map(|_| (rng.next() % 230) as u32).collect();
            let want: Vec<u32> = indices
                .iter()
                .filter_map(|&i| descriptors.get(i as usize))
                .map(|d| reference_f64(&query, d))
                .collect();
            for k in Kernel::available() {
                let mut got = vec![7u32];
                distances_sq_into_with(k, &query, &descriptors, &indices, &mut got, &indices);
                assert_eq!(got[0], 7, "appends");
                assert_eq!(&got[1..], &want[..], "{k:?}");
            }
        }
    }

    #[test]
    fn best_two_skips_out_of_range_indices_and_handles_ties() {
        let d = [[1u8; 128], [1u8; 128], [9u8; 128]];
        let q = [0u8; 128];
        for k in Kernel::available() {
            let got = best_two_with(k, &q, &d, &[7, 1, 0, 99, 2]);
            assert_eq!(got.candidates, 3);
            assert_eq!(got.best, Some(1), "position of index 1 in the list");
            assert_eq!(got.best_distance_sq, 128);
            assert_eq!(
                got.second_distance_sq, 128,
                "an exact tie is the second best"
            );
        }
    }
}
