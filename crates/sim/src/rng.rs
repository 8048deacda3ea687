//! A small deterministic random number generator (SplitMix64) with the few distributions the
//! simulator needs. Same seed, same stream, on every platform.

/// SplitMix64 (Steele, Lea, Flood 2014): 64-bit state, passes BigCrush, trivially seedable.
#[derive(Debug, Clone)]
pub struct SimRng {
    state: u64,
}

impl SimRng {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Self {
        SimRng { state: seed }
    }

    /// A generator for sub-stream `stream` of `seed` (frames, objects... get independent
    /// streams so changing one part of the simulation does not reshuffle the others).
    pub fn substream(seed: u64, stream: u64) -> Self {
        let mut r = SimRng::new(seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03));
        r.next_u64();
        r
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform integer in [0, n) (n > 0; 0 for n = 0).
    pub fn below(&mut self, n: u64) -> u64 {
        if n == 0 {
            return 0;
        }
        // Lemire's multiply-shift; the bias is < n / 2^64, irrelevant here.
        ((u128::from(self.next_u64()) * u128::from(n)) >> 64) as u64
    }

    /// Uniform integer in [-a, a].
    pub fn symmetric_int(&mut self, a: u32) -> i32 {
        self.below(2 * u64::from(a) + 1) as i32 - a as i32
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.unit(); // (0, 1]
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// Fisher-Yates shuffle.
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i as u64 + 1) as usize;
            v.swap(i, j);
        }
    }

    /// A SIFT-like random descriptor: exponential magnitudes, L2-normalised to 512, clipped at
    /// 0.2 of the norm and renormalised (Lowe's illumination clipping), rounded to u8 - the
    /// statistics of COLMAP's uint8 SIFT descriptors, so distances to real descriptors are
    /// realistic.
    pub fn sift_like_descriptor(&mut self) -> [u8; 128] {
        let mut v = [0f64; 128];
        for x in v.iter_mut() {
            *x = -(1.0 - self.unit()).ln();
        }
        for _ in 0..2 {
            let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
            for x in v.iter_mut() {
                *x = (*x / norm * 512.0).min(0.2 * 512.0);
            }
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
        let mut out = [0u8; 128];
        for (o, x) in out.iter_mut().zip(v) {
            *o = (x / norm * 512.0).round().clamp(0.0, 255.0) as u8;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moments_and_determinism() {
        let mut a = SimRng::new(7);
        let mut b = SimRng::new(7);
        assert_eq!(a.next_u64(), b.next_u64());
        let n = 20000;
        let xs: Vec<f64> = (0..n).map(|_| a.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "{mean}");
        assert!((var - 1.0).abs() < 0.05, "{var}");
        let ints: Vec<i32> = (0..n).map(|_| a.symmetric_int(3)).collect();
        assert!(ints.iter().all(|&v| (-3..=3).contains(&v)));
        assert!(ints.contains(&-3) && ints.contains(&3));
        let d = a.sift_like_descriptor();
        let norm = d.iter().map(|&x| f64::from(x).powi(2)).sum::<f64>().sqrt();
        assert!((norm - 512.0).abs() < 8.0, "{norm}");
    }
}
