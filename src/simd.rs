//! Run-time selection of the AVX2 build of the hot loops.
//!
//! The kernels are written as plain loops over slices and fixed-size arrays that the
//! compiler vectorises; [`multiversion!`] compiles such a function twice, once for the
//! baseline target and once with AVX2 enabled, and picks one per call from the CPU's
//! features. Both builds perform the same IEEE operations in the same order (no FMA
//! contraction), so results do not depend on which one ran.

/// Whether the running CPU has AVX2 (detected once, then cached by the standard library).
#[inline]
pub fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Defines a function whose body is compiled both for the baseline target and for AVX2;
/// each call runs the AVX2 build where the CPU supports it. Helpers the body calls must be
/// `#[inline(always)]` to be part of the AVX2 build.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn portable($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                #[allow(clippy::too_many_arguments)]
                fn avx2($($arg: $ty),*) $(-> $ret)? {
                    portable($($arg),*)
                }
                if $crate::simd::has_avx2() {
                    // SAFETY: the CPU supports AVX2, checked just above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            portable($($arg),*)
        }
    };
}

pub(crate) use multiversion;

/// e^(-x) for x >= 0 (x is clamped to [0, 700]; NaN counts as 0), branch-free so that
/// loops over it vectorise: 2^k 2^r with k = round(-x log2 e), |r| <= 1/2, and a degree-11 Taylor
/// polynomial of e^(r ln 2) (relative error below 1e-13).
#[inline(always)]
pub fn exp_neg(x: f64) -> f64 {
    // f64::max returns the non-NaN operand, so NaN becomes 0 (clamp would keep the NaN).
    #[allow(clippy::manual_clamp)]
    let y = -x.max(0.0).min(700.0) * std::f64::consts::LOG2_E;
    // Round to nearest by the 1.5 * 2^52 trick; the low mantissa bits of `t` hold k.
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    let t = y + MAGIC;
    let k = t - MAGIC;
    let r = (y - k) * std::f64::consts::LN_2;
    let mut p = 1.0 / 39_916_800.0;
    for c in [1.0 / 3_628_800.0, 1.0 / 362_880.0, 1.0 / 40_320.0, 1.0 / 5_040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = p * r + c;
    }
    // 2^k from the bits of t: (k + 1023) lands in the exponent field.
    p * f64::from_bits(t.to_bits().wrapping_add(1023) << 52)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_neg_matches_std() {
        for i in 0..100_000 {
            let x = i as f64 * 7e-3;
            let (ours, std) = (exp_neg(x), (-x).exp());
            assert!((ours - std).abs() <= 1e-13 * std, "x = {x}: {ours} vs {std}");
        }
        assert_eq!(exp_neg(0.0), 1.0);
        assert_eq!(exp_neg(f64::NAN), 1.0);
        assert!(exp_neg(1e9) < 1e-300);
    }
}
