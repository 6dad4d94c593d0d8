//! CPU-feature dispatch for the forward pass's kernels.
//!
//! [`multiversion!`] defines a kernel whose body is compiled three times and
//! runs the copy compiled for AVX-512F or AVX2 when the CPU
//! has them (checked at run time, cached by `std`), and the portable copy
//! otherwise. The copies execute the same operations in the same order, only
//! more lanes at a time, and none uses FMA (Rust never contracts `a * b + c`),
//! so results are bit-identical on every x86-64 CPU: runs reproduce across
//! machines.

/// Defines `$vis fn $name(args) { body }` so that the body runs compiled for
/// the widest of AVX-512F, AVX2 and plain x86-64 that the CPU supports.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        #[inline]
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn portable($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn avx512($($arg: $ty),*) {
                    portable($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                fn avx2($($arg: $ty),*) {
                    portable($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports AVX-512F (checked just above),
                    // the only requirement for calling a function compiled
                    // with that feature.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU supports AVX2 (checked just above), the
                    // only requirement for calling a function compiled with
                    // that feature.
                    return unsafe { avx2($($arg),*) };
                }
            }
            portable($($arg),*)
        }
    };
}
pub(crate) use multiversion;
