//! `x · wᵀ + bias` in f32 with AVX-512F, for inference on CPUs that have it
//! (Intel Skylake-SP and later, AMD Zen 4 and later).
//!
//! The same scheme as the AVX2 kernel of [`super::avx2`], twice as wide:
//! the weight laid out once as 32-column panels (`[out/32][in][32]`), the
//! rows of `x` per call as 12-row blocks, and a 12 × 32 tile of 24 of the
//! 32 vector registers accumulating over runs of [`K_RUN`] of the inner
//! dimension. The AVX2 tile reaches at most half of what an AVX-512 core
//! can multiply; [`super::dispatch`] says where this one runs instead of
//! OpenBLAS, from what `foresight bench products` measured.

use super::dispatch::Isa;
use super::packed::{F32Tile, Tiling};

/// Output columns per panel (two 16-lane registers).
pub(super) const PANEL: usize = 32;
/// Rows of `x` per register tile: 24 accumulators of the 32 registers.
const ROWS: usize = 12;
/// Inner-dimension run per tile: a panel's run (32 KiB) stays in L1 while
/// all row blocks pass over it.
const K_RUN: usize = 256;

/// The kernel, for [`super::packed`].
pub(super) const TILE: F32Tile =
    F32Tile { isa: Isa::Avx512, tiling: Tiling { width: PANEL, rows: ROWS, run: K_RUN }, tile: avx512::tile_product };

#[cfg(target_arch = "x86_64")]
pub(super) mod avx512 {
    use std::arch::x86_64::*;

    use super::{PANEL, ROWS};

    /// One inner-dimension step: 12 broadcasts against two 16-lane loads.
    macro_rules! step {
        ($acc:ident, $a:ident, $b:ident) => {
            let b0 = _mm512_loadu_ps($b);
            let b1 = _mm512_loadu_ps($b.add(16));
            for i in 0..ROWS {
                let x = _mm512_set1_ps(*$a.add(i));
                $acc[2 * i] = _mm512_fmadd_ps(x, b0, $acc[2 * i]);
                $acc[2 * i + 1] = _mm512_fmadd_ps(x, b1, $acc[2 * i + 1]);
            }
            $a = $a.add(ROWS);
            $b = $b.add(PANEL);
        };
    }

    /// `tile[i][j] += Σₖ rows[k][i] · panel[k][j]` for the first `rows` ×
    /// `cols` of a 12 × 32 tile whose rows are `ld` apart.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn tile_product(
        rows_k: &[f32],
        panel_k: &[f32],
        tile: *mut f32,
        ld: usize,
        rows: usize,
        cols: usize,
    ) {
        let steps = rows_k.len() / ROWS;
        debug_assert_eq!(steps * PANEL, panel_k.len());
        let mut acc = [_mm512_setzero_ps(); 2 * ROWS];
        let (mut a, mut b) = (rows_k.as_ptr(), panel_k.as_ptr());
        for _ in 0..steps / 2 {
            step!(acc, a, b);
            step!(acc, a, b);
        }
        for _ in 0..steps % 2 {
            step!(acc, a, b);
        }
        add_into(&acc, tile, ld, rows, cols);
    }

    /// `tile[i][j] += acc` for the first `rows` × `cols` of a 12 × 32 tile
    /// of sums (two registers a row) whose rows are `ld` apart; shared with
    /// the bf16 tile, whose sums are f32 too.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(in crate::kernels::blas) unsafe fn add_into(
        acc: &[__m512; 2 * ROWS],
        tile: *mut f32,
        ld: usize,
        rows: usize,
        cols: usize,
    ) {
        let lanes = |n: usize| -> __mmask16 { ((1u32 << n.min(16)) - 1) as __mmask16 };
        let (m0, m1) = (lanes(cols), lanes(cols.saturating_sub(16)));
        for (i, acc) in acc.chunks_exact(2).take(rows).enumerate() {
            let c = tile.add(i * ld);
            _mm512_mask_storeu_ps(c, m0, _mm512_add_ps(_mm512_maskz_loadu_ps(m0, c), acc[0]));
            if m1 != 0 {
                let c = c.add(16);
                _mm512_mask_storeu_ps(c, m1, _mm512_add_ps(_mm512_maskz_loadu_ps(m1, c), acc[1]));
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod avx512 {
    pub(super) unsafe fn tile_product(_: &[f32], _: &[f32], _: *mut f32, _: usize, _: usize, _: usize) {
        unreachable!("accumulate checks for AVX-512F, which only x86-64 has")
    }
}

#[cfg(test)]
mod tests {
    use super::super::packed::pack_panels;
    use super::*;

    #[test]
    fn equals_the_plain_product() {
        if Isa::detected() < Isa::Avx512 {
            // Said aloud: `PackedWeight` uses the AVX2 tile here, which
            // `packed::tests` checks instead.
            eprintln!("SKIPPED: this CPU has no AVX-512F");
            return;
        }
        let mut next = crate::testing::uniform(7);
        // Partial panels and blocks, odd inner sizes, several runs.
        for (m, k, n) in [(100, 512, 48), (7, 1031, 20), (1, 5, 16), (13, 64, 33), (50, 257, 128), (12, 1, 1)] {
            let x: Vec<f32> = (0..m * k).map(|_| next()).collect();
            let w: Vec<f32> = (0..n * k).map(|_| next()).collect();
            let bias: Vec<f32> = (0..n).map(|_| next()).collect();
            let mut out: Vec<f32> = (0..m).flat_map(|_| bias.iter().copied()).collect();
            TILE.accumulate(pack_panels(&w, n, k, PANEL).as_slice(), &x, k, n, &mut out, false).unwrap();
            for i in 0..m {
                for j in 0..n {
                    let want: f64 =
                        bias[j] as f64 + (0..k).map(|kk| x[i * k + kk] as f64 * w[j * k + kk] as f64).sum::<f64>();
                    let got = out[i * n + j] as f64;
                    assert!((got - want).abs() < 1e-6 * k as f64, "{m}x{k}x{n} at ({i},{j}): {got} vs {want}");
                }
            }
            // The same sums in the same order, then ReLU.
            let mut relu: Vec<f32> = (0..m).flat_map(|_| bias.iter().copied()).collect();
            TILE.accumulate(pack_panels(&w, n, k, PANEL).as_slice(), &x, k, n, &mut relu, true).unwrap();
            assert!(relu.iter().zip(&out).all(|(r, o)| *r == o.max(0.0)), "{m}x{k}x{n}: ReLU");
        }
    }
}
