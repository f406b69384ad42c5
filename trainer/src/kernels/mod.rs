//! The trainer's numeric kernels, the bottom layer of the library: the [`Real`] scalar
//! trait, the matrix product ([`gemm`]), the layers' element loops ([`loops`]) and graph
//! row operations ([`graph`], [`rows`]) written once as generic Rust, and their AVX-512F
//! compilations with the optimiser's per-parameter loops ([`simd`]).
//!
//! Every fast path gives the same bits as the portable one it replaces (each module says
//! why), so a trained result does not depend on the CPU's vector width. Setting the
//! environment variable `STRIDER_PORTABLE=1` forces the portable paths (no AVX-512F code
//! runs), which is how the test suite checks that claim on a CPU that has AVX-512F.

/// Runs `body` compiled for AVX-512F when the CPU has it (and [`avx512f`] allows it),
/// as written otherwise.
macro_rules! with_avx512 {
    ($(#[$doc:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$doc])*
        #[allow(clippy::too_many_arguments)]
        pub fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn wide($($arg: $ty),*) $(-> $ret)? {
                    body($($arg),*)
                }
                if $crate::kernels::avx512f() {
                    // SAFETY: the CPU has AVX-512F (checked on the line above).
                    return unsafe { wide($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}

pub mod float;
pub mod gemm;
pub mod graph;
pub mod loops;
pub mod real;
pub mod rows;
pub mod simd;

pub use real::Real;

/// What a test that needs AVX-512F prints when it cannot run.
pub const NO_AVX512_SKIP: &str = "needs AVX-512F (absent, or STRIDER_PORTABLE=1)";

/// Whether the AVX-512F paths run: the CPU has AVX-512F and `STRIDER_PORTABLE` is not set
/// to `1`. Read once per process.
#[inline]
pub fn avx512f() -> bool {
    use std::sync::OnceLock;
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| {
        let portable = std::env::var_os("STRIDER_PORTABLE").is_some_and(|v| v == "1");
        #[cfg(target_arch = "x86_64")]
        let cpu = std::arch::is_x86_feature_detected!("avx512f");
        #[cfg(not(target_arch = "x86_64"))]
        let cpu = false;
        cpu && !portable
    })
}
