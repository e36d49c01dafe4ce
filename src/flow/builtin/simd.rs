//! Run-time selection of the AVX2 build of the hot loops.
//!
//! The kernels are written as plain loops over `f32` slices and fixed-size arrays that
//! the compiler vectorises; [`multiversion!`] compiles such a function twice, once for
//! the baseline target and once with AVX2 enabled, and picks one per call from the CPU's
//! features. Both builds perform the same IEEE operations in the same order (no FMA
//! contraction), so the flow does not depend on which one ran.

/// Whether the running CPU has AVX2 (detected once, then cached by the standard library).
#[inline]
pub(super) fn has_avx2() -> bool {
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
                if $crate::flow::builtin::simd::has_avx2() {
                    // SAFETY: the CPU supports AVX2, checked just above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            portable($($arg),*)
        }
    };
}

pub(super) use multiversion;
