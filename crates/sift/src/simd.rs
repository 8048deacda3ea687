//! Run-time choice of the instruction set for the hot loops.
//!
//! Each hot loop is written once, as plain Rust in an `#[inline(always)]` function, and the
//! [`dispatch!`] macro compiles it twice on x86_64: for the build's baseline (SSE2) and inside
//! a `#[target_feature(enable = "avx2,fma")]` copy, chosen per call by an [`Isa`] value that the
//! [`Extractor`](crate::Extractor) detects once. LLVM vectorises both copies from the same
//! source, 4 f64 / 8 f32 lanes wide in the AVX2 one.
//!
//! Both copies compute the same IEEE operations in the same order, so their results are equal
//! bit for bit: Rust never contracts `a * b + c` into a fused multiply-add (only `mul_add` does,
//! and the loops call none), vectorisation keeps every lane's operations, and reductions are not
//! reordered (no fast-math). Enabling `fma` only lets LLVM use FMA encodings where the source
//! asks for them (nowhere). Tests compare the two copies of every dispatched kernel on random
//! input, and whole extractions.
//!
//! Other targets get the plain copy only: aarch64 has NEON as baseline, which the
//! auto-vectoriser uses; armv7 uses whatever the build enables (`-C target-feature=+neon` in
//! the project's cross config), and is correct without it.

/// Which compiled copy of the hot loops runs. Only this module creates values, and only for
/// instruction sets the running CPU has (the field is private): the `unsafe` calls of the AVX2
/// copies in [`dispatch!`] rely on that.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Isa {
    avx2_fma: bool,
}

impl Isa {
    /// The baseline copy (always available).
    pub const PLAIN: Isa = Isa { avx2_fma: false };

    /// The fastest copy this CPU can run.
    pub fn best() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            static AVX2_FMA: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
            let has = *AVX2_FMA.get_or_init(|| {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            });
            if has {
                return Isa { avx2_fma: true };
            }
        }
        Isa::PLAIN
    }

    /// Every copy this CPU can run, the plain one first.
    #[cfg(test)]
    pub fn available() -> Vec<Isa> {
        let mut v = vec![Isa::PLAIN];
        let best = Isa::best();
        if best != Isa::PLAIN {
            v.push(best);
        }
        v
    }

    /// Whether this selects the AVX2 + FMA copy (true only if the CPU has both).
    #[inline]
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub fn avx2_fma(self) -> bool {
        self.avx2_fma
    }

    /// Name of the selected copy, for reports.
    pub fn name(self) -> &'static str {
        if self.avx2_fma {
            "avx2+fma"
        } else {
            "baseline"
        }
    }
}

/// Defines `fn $name(isa: Isa, args..) -> ret` that runs `$body(args..)` compiled either for
/// the baseline or (x86_64, when `isa.avx2_fma()`) with AVX2 and FMA enabled. `$body` should be
/// `#[inline(always)]` so that all of it is compiled into each copy. A second path after
/// `avx2:` gives the AVX2 copy a different instantiation (e.g. a wider block of a generic
/// body); it must compute the same results.
macro_rules! dispatch {
    (
        $(#[$meta:meta])*
        $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? => $body:path;
    ) => {
        $crate::simd::dispatch! {
            $(#[$meta])*
            $vis fn $name($($arg: $ty),*) $(-> $ret)? => $body, avx2: $body;
        }
    };
    (
        $(#[$meta:meta])*
        $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? =>
            $body:path, avx2: $avx_body:path;
    ) => {
        $(#[$meta])*
        #[allow(unsafe_code)]
        #[inline]
        $vis fn $name(isa: $crate::simd::Isa, $($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            fn avx2_fma($($arg: $ty),*) $(-> $ret)? {
                $avx_body($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            if isa.avx2_fma() {
                // SAFETY: an `Isa` with `avx2_fma()` true is only created by `Isa::best` after
                // `is_x86_feature_detected!` found both AVX2 and FMA on this CPU, so the
                // target-feature function runs on hardware that supports it.
                return unsafe { avx2_fma($($arg),*) };
            }
            let _ = isa;
            $body($($arg),*)
        }
    };
}

pub(crate) use dispatch;

#[cfg(test)]
pub(crate) mod test_rng {
    /// A small deterministic generator for the kernel tests (xorshift64*).
    pub struct Rng(pub u64);

    impl Rng {
        pub fn next_u64(&mut self) -> u64 {
            let mut x = self.0;
            x ^= x >> 12;
            x ^= x << 25;
            x ^= x >> 27;
            self.0 = x;
            x.wrapping_mul(0x2545_f491_4f6c_dd1d)
        }

        /// Uniform in `[0, 1)`.
        pub fn unit(&mut self) -> f32 {
            (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
        }

        /// Uniform in `[lo, hi)`.
        pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn best_is_available_and_plain_is_first() {
        let v = Isa::available();
        assert_eq!(v[0], Isa::PLAIN);
        assert!(v.contains(&Isa::best()));
        assert!(!Isa::PLAIN.avx2_fma());
        #[cfg(target_arch = "x86_64")]
        assert_eq!(
            Isa::best().avx2_fma(),
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        );
    }
}
