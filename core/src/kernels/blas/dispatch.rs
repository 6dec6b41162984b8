//! Which kernel computes the packed products (the decoder's `x · wᵀ + b`)
//! on this CPU, chosen at run time by what `foresight bench products`
//! measured (figures in `docs/performance.md`):
//!
//! - **AVX2 only**: the 6 × 16 tile of `packed`. On an AMD EPYC Zen 3 it
//!   reached 160–175 GFLOPS at predict's 100 rows against 137–152 for
//!   OpenBLAS's `Zen` kernels, which pack the weight again in every call.
//! - **AVX-512, with OpenBLAS on its AVX-512 kernels** (`SkylakeX`,
//!   `Cooperlake`, `SapphireRapids`): OpenBLAS. The 12 × 32 tile of `wide`
//!   ties it at 100 rows and trails it by about a tenth at imagine's 484;
//!   the AVX2 tile reached 0.55–0.65× of it (AMD EPYC Zen 5).
//! - **AVX-512 otherwise** (OpenBLAS pinned to older kernels by
//!   `OPENBLAS_CORETYPE`, a build that does not know the CPU, no BLAS):
//!   the 12 × 32 tile, 1.4–1.9× OpenBLAS's `Haswell` kernels there.
//! - **bf16** (asked for per checkpoint): the bf16 tile wherever the CPU
//!   has AVX512-BF16; no BLAS on this system multiplies in bfloat16.
//! - **General products** (training's, the convolutions', attention's:
//!   both operands new in every call): the AVX-512 tile of `general`
//!   exactly where the rules above pick the 12 × 32 tile, the library
//!   otherwise ([`general_kernel`]).
//!
//! `FORESIGHT_PACKED` = `avx512`, `avx2` or `off` (BLAS) forces a kernel,
//! to compare them in one build or to run as a CPU without AVX-512 would;
//! for the general products `avx2` means the library.

use std::sync::OnceLock;

/// The packed kernels' names in reports.
pub(super) const AVX2_F32: &str = "f32 6x16 AVX2";
pub(super) const AVX512_F32: &str = "f32 12x32 AVX-512";
pub(super) const AVX512_BF16: &str = "bf16 12x32 AVX512-BF16";

/// The instruction set of a packed kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// None: the products go through BLAS.
    Off,
    /// AVX2 and FMA: the 6 × 16 tile.
    Avx2,
    /// AVX-512F: the 12 × 32 f32 tile, and with AVX512-BF16 the bf16 one.
    Avx512,
}

impl Isa {
    /// What this CPU has (always [`Isa::Off`] off x86-64).
    pub fn detected() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            use std::is_x86_feature_detected as has;
            if !(has!("avx2") && has!("fma")) {
                Isa::Off
            } else if has!("avx512f") {
                Isa::Avx512
            } else {
                Isa::Avx2
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            Isa::Off
        }
    }

    /// The widest kernel the products may use here: [`Isa::detected`], or
    /// less where `FORESIGHT_PACKED` forces less.
    pub fn allowed() -> Self {
        forced().map_or(Self::detected(), |isa| isa.min(Self::detected()))
    }
}

/// The kernel f32 products use here ([`Isa::Off`]: BLAS), by the rules above.
pub fn f32_kernel() -> Isa {
    // Read once: every general product asks (through `blas::sgemm()`), and
    // the library's kernel set is compared by name.
    static KERNEL: OnceLock<Isa> = OnceLock::new();
    *KERNEL.get_or_init(|| choose(Isa::detected(), forced(), super::library_runs_avx512()))
}

/// The kernel the other f32 products use here ([`Isa::Off`]: BLAS): those
/// of training, the convolutions and attention, whose operands change with
/// every call (`general`). The AVX-512 tile where it would run the packed
/// products, since the library runs older kernels than this CPU has; the
/// library otherwise. No AVX2 tile: on the AMD EPYC Zen 5 the AVX2 tile
/// only tied OpenBLAS's `Haswell` kernels with the weight packed once.
pub(super) fn general_kernel() -> Isa {
    match f32_kernel() {
        Isa::Avx512 => Isa::Avx512,
        Isa::Avx2 | Isa::Off => Isa::Off,
    }
}

/// The rules above: on a CPU with `detected`, a kernel `forced` or none,
/// with BLAS on its AVX-512 kernels or not.
fn choose(detected: Isa, forced: Option<Isa>, blas_avx512: bool) -> Isa {
    match (forced, detected) {
        (Some(isa), _) => isa.min(detected),
        (None, Isa::Avx512) if blas_avx512 => Isa::Off,
        (None, isa) => isa,
    }
}

/// What `FORESIGHT_PACKED` forces, read once.
fn forced() -> Option<Isa> {
    static FORCED: OnceLock<Option<Isa>> = OnceLock::new();
    *FORCED.get_or_init(|| match std::env::var("FORESIGHT_PACKED").as_deref() {
        Err(_) | Ok("" | "auto") => None,
        Ok("avx512") => Some(Isa::Avx512),
        Ok("avx2") => Some(Isa::Avx2),
        Ok("off" | "0") => Some(Isa::Off),
        Ok(other) => {
            tracing::warn!("FORESIGHT_PACKED={other} is not auto, avx512, avx2 or off; ignored");
            None
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rules() {
        use Isa::*;
        // AVX2 only: the AVX2 tile, whatever BLAS runs.
        assert_eq!(choose(Avx2, None, false), Avx2);
        // AVX-512: OpenBLAS where it runs AVX-512 kernels, else the wide tile.
        assert_eq!(choose(Avx512, None, true), Off);
        assert_eq!(choose(Avx512, None, false), Avx512);
        // Neither: BLAS (or candle's products).
        assert_eq!(choose(Off, None, false), Off);
        // FORESIGHT_PACKED forces, but never past what the CPU has.
        assert_eq!(choose(Avx512, Some(Avx2), true), Avx2);
        assert_eq!(choose(Avx512, Some(Avx512), true), Avx512);
        assert_eq!(choose(Avx2, Some(Avx512), false), Avx2);
        assert_eq!(choose(Avx512, Some(Off), false), Off);
    }
}
