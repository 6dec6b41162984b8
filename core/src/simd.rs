//! Runtime choice of vector width for the crate's own hot loops.
//!
//! The crate is built for baseline x86-64 (SSE2), so that one binary runs
//! on any x86-64 machine. The few loops that matter (softmax, layer norm)
//! are written once as `#[inline(always)]` bodies and compiled a second
//! time inside a function with AVX2 and FMA enabled; [`wide`] says whether
//! this CPU may call that one. Rust never contracts `a * b + c` into an FMA
//! on its own, so both versions compute the same values.

/// Whether this CPU has AVX2 and FMA (always false off x86-64).
pub fn wide() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `fn $name($args) -> $ret` that runs `$body` compiled for AVX2 + FMA when
/// the CPU has them, and for the baseline otherwise.
macro_rules! dispatch {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) -> $ret {
            #[inline(always)]
            fn body($($arg: $ty),*) -> $ret $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn wide($($arg: $ty),*) -> $ret {
                    body($($arg),*)
                }
                if $crate::simd::wide() {
                    // SAFETY: the CPU has the features `wide` was compiled for.
                    return unsafe { wide($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}
pub(crate) use dispatch;
