//! `x · wᵀ + bias` in f32 with AVX2 and FMA, for inference on x86-64 CPUs
//! without AVX-512 (where [`super::dispatch`] picks it).
//!
//! OpenBLAS packs the weight again in every call before it multiplies. At
//! the policy's 100 query rows that packing is a tenth of a denoising step,
//! and it is the same work each time, since the weights do not change. Here
//! the weight is laid out once as 16-column panels (`[out/16][in][16]`),
//! the rows of `x` as 6-row blocks per call, and a 6 × 16 register tile
//! accumulates over runs of [`K_RUN`] of the inner dimension. On an AMD
//! EPYC Zen 3 (AVX2) this reached 160–175 GFLOPS at 100 rows, against
//! OpenBLAS's 137–152 on the same products.

use super::dispatch::Isa;
use super::packed::{F32Tile, Tiling};

/// Output columns per panel (two 8-lane registers).
pub(super) const PANEL: usize = 16;
/// Rows of `x` per register tile.
const ROWS: usize = 6;
/// Inner-dimension run per tile: a panel's run (32 KiB) stays in L1 while
/// all row blocks pass over it.
const K_RUN: usize = 512;

/// The kernel, for [`super::packed`].
pub(super) const TILE: F32Tile =
    F32Tile { isa: Isa::Avx2, tiling: Tiling { width: PANEL, rows: ROWS, run: K_RUN }, tile: fma::tile_product };

#[cfg(target_arch = "x86_64")]
mod fma {
    use std::arch::x86_64::*;

    use super::{PANEL, ROWS};

    /// One inner-dimension step: 6 broadcasts against two 8-lane loads.
    macro_rules! step {
        ($acc:ident, $a:ident, $b:ident) => {
            let b0 = _mm256_loadu_ps($b);
            let b1 = _mm256_loadu_ps($b.add(8));
            for i in 0..ROWS {
                let x = _mm256_broadcast_ss(&*$a.add(i));
                $acc[2 * i] = _mm256_fmadd_ps(x, b0, $acc[2 * i]);
                $acc[2 * i + 1] = _mm256_fmadd_ps(x, b1, $acc[2 * i + 1]);
            }
            $a = $a.add(ROWS);
            $b = $b.add(PANEL);
        };
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn tile_product(
        rows_k: &[f32],
        panel_k: &[f32],
        tile: *mut f32,
        ld: usize,
        rows: usize,
        cols: usize,
    ) {
        let steps = rows_k.len() / ROWS;
        let mut acc = [_mm256_setzero_ps(); 2 * ROWS];
        let (mut a, mut b) = (rows_k.as_ptr(), panel_k.as_ptr());
        for _ in 0..steps / 4 {
            step!(acc, a, b);
            step!(acc, a, b);
            step!(acc, a, b);
            step!(acc, a, b);
        }
        for _ in 0..steps % 4 {
            step!(acc, a, b);
        }
        if cols == PANEL {
            for i in 0..rows {
                let c = tile.add(i * ld);
                _mm256_storeu_ps(c, _mm256_add_ps(_mm256_loadu_ps(c), acc[2 * i]));
                _mm256_storeu_ps(c.add(8), _mm256_add_ps(_mm256_loadu_ps(c.add(8)), acc[2 * i + 1]));
            }
        } else {
            let mut sums = [0f32; PANEL];
            for i in 0..rows {
                _mm256_storeu_ps(sums.as_mut_ptr(), acc[2 * i]);
                _mm256_storeu_ps(sums.as_mut_ptr().add(8), acc[2 * i + 1]);
                for (j, s) in sums.iter().take(cols).enumerate() {
                    *tile.add(i * ld + j) += s;
                }
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod fma {
    pub(super) unsafe fn tile_product(_: &[f32], _: &[f32], _: *mut f32, _: usize, _: usize, _: usize) {
        unreachable!("accumulate checks for AVX2, which only x86-64 has")
    }
}
