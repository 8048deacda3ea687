//! VLFeat's fast approximations (`fast_expn`, `vl_fast_atan2_f`, `vl_fast_sqrt_f`,
//! `vl_mod_2pi_f`), re-implemented so that the numbers match VLFeat's CPU SIFT closely.

use std::f64::consts::PI;
use std::sync::OnceLock;

/// Number of intervals of the `exp(-x)` table.
const EXPN_SZ: usize = 256;
/// Upper end of the `exp(-x)` table; `fast_expn(x) = 0` above it.
const EXPN_MAX: f64 = 25.0;

fn expn_table() -> &'static [f64; EXPN_SZ + 1] {
    static TABLE: OnceLock<[f64; EXPN_SZ + 1]> = OnceLock::new();
    TABLE.get_or_init(|| {
        let mut t = [0.0f64; EXPN_SZ + 1];
        for (k, v) in t.iter_mut().enumerate() {
            *v = (-(k as f64) * (EXPN_MAX / EXPN_SZ as f64)).exp();
        }
        t
    })
}

/// `exp(-x)` for `x >= 0` by linear interpolation in a 257-entry table (VLFeat's `fast_expn`);
/// the reference for [`expn_split`] + [`expn_lookup`], which the loops use.
#[cfg(test)]
pub(crate) fn fast_expn(table: &[f64; EXPN_SZ + 1], x: f64) -> f64 {
    if x.is_nan() || x > EXPN_MAX {
        return 0.0;
    }
    let x = x.max(0.0) * (EXPN_SZ as f64 / EXPN_MAX);
    // x >= 0: truncation is floor
    let i = x as usize;
    let r = x - i as f64;
    let a = table[i.min(EXPN_SZ)];
    let b = table[(i + 1).min(EXPN_SZ)];
    a + r * (b - a)
}

/// The table-free part of VLFeat's `fast_expn` (`exp(-x)` for `x >= 0` by linear
/// interpolation in a 257-entry table), branch-free so that loops over it vectorise:
/// `(i, r, in_range)` with `fast_expn(t, x) == expn_lookup(t, i, r, in_range)` bit for bit.
/// `NATIVE_FLOOR` floors with `f64::floor` (one instruction where SSE4.1 or aarch64's
/// `frintm` is available, a library call otherwise) instead of the `2^52` trick: the same
/// result.
#[inline(always)]
pub(crate) fn expn_split<const NATIVE_FLOOR: bool>(x: f64) -> (u64, f64, bool) {
    const TWO_52: f64 = 4_503_599_627_370_496.0;
    let in_range = !(x.is_nan() || x > EXPN_MAX);
    // NaN -> 0 (`f64::max` returns the other operand); then xs in [0, 256] when in range
    let xs = x.max(0.0) * (EXPN_SZ as f64 / EXPN_MAX);
    let xs = xs.min(EXPN_SZ as f64);
    // xs in [0, 256]: the floor `f` is exact, and so is `f + 2^52`, whose mantissa bits are
    // the integer
    let (i, f) = if NATIVE_FLOOR {
        let f = xs.floor();
        ((f + TWO_52).to_bits() - TWO_52.to_bits(), f)
    } else {
        // floor by adding 2^52 (exact for xs < 2^52)
        let t = xs + TWO_52;
        let t = if t - TWO_52 > xs { t - 1.0 } else { t };
        (t.to_bits() - TWO_52.to_bits(), t - TWO_52)
    };
    (i, xs - f, in_range)
}

/// The table part of VLFeat's `fast_expn` for the output of [`expn_split`].
#[inline]
pub(crate) fn expn_lookup(table: &[f64; EXPN_SZ + 1], i: u64, r: f64, in_range: bool) -> f64 {
    let i = (i as usize).min(EXPN_SZ);
    let a = table[i];
    let b = table[(i + 1).min(EXPN_SZ)];
    if in_range {
        a + r * (b - a)
    } else {
        0.0
    }
}

/// The shared `exp(-x)` table.
#[inline]
pub(crate) fn expn() -> &'static [f64; EXPN_SZ + 1] {
    expn_table()
}

/// VLFeat's `vl_fast_atan2_f`: a cubic approximation of `atan2(y, x)` (error < 0.0061 rad).
#[inline]
pub(crate) fn fast_atan2_f(y: f32, x: f32) -> f32 {
    const C3: f32 = 0.1821;
    const C1: f32 = 0.9675;
    let abs_y = y.abs() + f32::EPSILON;
    let (r, mut angle) = if x >= 0.0 {
        ((x - abs_y) / (x + abs_y), (PI / 4.0) as f32)
    } else {
        ((x + abs_y) / (abs_y - x), (3.0 * PI / 4.0) as f32)
    };
    angle += (C3 * r * r - C1) * r;
    if y < 0.0 {
        -angle
    } else {
        angle
    }
}

/// VLFeat's `vl_fast_resqrt_f`: inverse square root by the bit trick and two Newton steps.
#[inline]
fn fast_resqrt_f(x: f32) -> f32 {
    let xhalf = 0.5f32 * x;
    let i = x.to_bits() as i32;
    let i = 0x5f37_59df_i32.wrapping_sub(i >> 1);
    let mut y = f32::from_bits(i as u32);
    y *= 1.5f32 - xhalf * y * y;
    y *= 1.5f32 - xhalf * y * y;
    y
}

/// VLFeat's `vl_fast_sqrt_f`.
#[inline]
pub(crate) fn fast_sqrt_f(x: f32) -> f32 {
    if (x as f64) < 1e-8 {
        0.0
    } else {
        x * fast_resqrt_f(x)
    }
}

/// VLFeat's `vl_mod_2pi_f` (for arguments of small magnitude).
#[cfg(test)]
#[inline]
pub(crate) fn mod_2pi_f(mut x: f32) -> f32 {
    let two_pi = (2.0 * PI) as f32;
    if !x.is_finite() {
        return 0.0;
    }
    while x > two_pi {
        x -= two_pi;
    }
    while x < 0.0 {
        x += two_pi;
    }
    x
}

/// Gradient angle as VLFeat stores it: `mod_2pi(fast_atan2(gy, gx) + 2 pi)`, in `[0, 2 pi]`.
#[cfg(test)]
#[inline]
pub(crate) fn gradient_angle(gx: f32, gy: f32) -> f32 {
    mod_2pi_f((fast_atan2_f(gy, gx) as f64 + 2.0 * PI) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expn_close_to_exp() {
        let t = expn();
        for k in 0..1000 {
            let x = k as f64 * 0.024;
            let e = (-x).exp();
            assert!((fast_expn(t, x) - e).abs() < 2e-3, "x={x}");
        }
        assert_eq!(fast_expn(t, 30.0), 0.0);
        assert_eq!(fast_expn(t, f64::NAN), 0.0);
    }

    #[test]
    fn split_expn_is_bit_identical() {
        let t = expn();
        let mut xs: Vec<f64> = (0..200_000).map(|k| k as f64 * 1.37e-4).collect();
        xs.extend((0..2000).map(|k| k as f64 * (25.0 / 256.0)));
        xs.extend([
            -1.0,
            -0.0,
            0.0,
            24.999_999,
            25.0,
            25.000_001,
            1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            f64::MIN_POSITIVE,
        ]);
        for x in xs {
            let (i, r, ok) = expn_split::<false>(x);
            let a = fast_expn(t, x);
            let b = expn_lookup(t, i, r, ok);
            assert_eq!(a.to_bits(), b.to_bits(), "x={x}");
            let (i2, r2, ok2) = expn_split::<true>(x);
            assert_eq!((i2, r2.to_bits(), ok2), (i, r.to_bits(), ok), "x={x}");
        }
    }

    #[test]
    fn atan2_close() {
        for k in 0..3600 {
            let a = (k as f64 / 10.0).to_radians() - PI;
            let (y, x) = (a.sin() as f32 * 3.0, a.cos() as f32 * 3.0);
            let d = (fast_atan2_f(y, x) as f64 - (y as f64).atan2(x as f64)).abs();
            assert!(d < 0.0062 || (d - 2.0 * PI).abs() < 0.0062, "a={a} d={d}");
        }
    }

    #[test]
    fn sqrt_close() {
        for k in 1..2000 {
            let x = k as f32 * 0.37;
            assert!((fast_sqrt_f(x) - x.sqrt()).abs() / x.sqrt() < 1e-5);
        }
        assert_eq!(fast_sqrt_f(0.0), 0.0);
    }

    #[test]
    fn gradient_angle_in_range() {
        for k in 0..720 {
            let a = (k as f64 / 2.0).to_radians();
            let g = gradient_angle(a.cos() as f32, a.sin() as f32);
            assert!((0.0..=(2.0 * PI) as f32).contains(&g));
            let d = (g as f64 - a).abs();
            assert!(d.min(2.0 * PI - d) < 0.0062, "a={a} g={g}");
        }
    }

    #[test]
    fn mod_2pi_range() {
        for k in -100..100 {
            let v = mod_2pi_f(k as f32 * 0.3);
            assert!((0.0..=(2.0 * PI) as f32).contains(&v));
        }
        assert_eq!(mod_2pi_f(f32::NAN), 0.0);
    }
}
