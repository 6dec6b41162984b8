//! `x · wᵀ + bias` in bfloat16, for inference on CPUs with AVX512-BF16
//! (AMD Zen 4 and later, Intel Cooper Lake and Sapphire Rapids).
//!
//! The weight is rounded to bfloat16 once and laid out as 32-column panels
//! of inner-dimension pairs (`[out/32][in/2][32][2]`), the rows of `x` are
//! rounded per call into 12-row blocks of pairs, and `vdpbf16ps` adds two
//! products per f32 lane into a 12 × 32 tile of f32 accumulators: the sums
//! stay f32, only the operands lose their low 16 bits. Half the bytes of
//! the f32 panels per weight, and twice the products per instruction.
//!
//! Rounding is to nearest, ties to even (the `half` crate), the same for
//! weights and inputs, so the result equals an f32 product of the rounded
//! operands up to summation order.

use candle_core::Result;
use serde::{Deserialize, Serialize};

use super::aligned::Aligned;
use super::dispatch::Isa;
use super::packed::{for_each_block, multiply, Operands, Tiling};

/// The number format of the packed products at inference.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// IEEE single precision throughout.
    #[default]
    F32,
    /// Weights and inputs of the packed products rounded to bfloat16, their
    /// sums kept in f32. Runs where the CPU has AVX512-BF16; elsewhere the
    /// f32 kernel runs instead ([`Precision::runs_here`]).
    Bf16,
}

impl Precision {
    /// Whether this CPU computes in this precision (f32: always).
    pub fn runs_here(self) -> bool {
        match self {
            Self::F32 => true,
            Self::Bf16 => cpu_has() && Isa::allowed() == Isa::Avx512,
        }
    }

    /// What runs here when `self` is asked for.
    pub fn effective(self) -> Self {
        if self.runs_here() {
            self
        } else {
            Self::F32
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "f32" | "fp32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            other => Err(format!("unknown precision `{other}`: f32 or bf16")),
        }
    }
}

/// Output columns per panel (two 16-lane registers).
const PANEL: usize = 32;
/// Rows of `x` per register tile: 24 accumulators of the 32 registers.
const ROWS: usize = 12;
/// Inner-dimension pairs per run: a panel's run (32 KiB) stays in L1 while
/// all row blocks pass over it.
const PAIR_RUN: usize = 256;

fn to_bf16(x: f32) -> u16 {
    half::bf16::from_f32(x).to_bits()
}

/// Whether this CPU has AVX-512 with its BF16 dot product.
pub(super) fn cpu_has() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A `[out, inner]` weight (row-major f32) as bfloat16 panels.
pub(super) fn pack_weight(w: &[f32], out: usize, inner: usize) -> Aligned<u16> {
    let pairs = inner.div_ceil(2);
    let mut panels = Aligned::zeros(out.div_ceil(PANEL) * pairs * PANEL * 2);
    for (p, panel) in panels.as_mut_slice().chunks_exact_mut(pairs * PANEL * 2).enumerate() {
        for j in 0..PANEL.min(out - p * PANEL) {
            let row = &w[(p * PANEL + j) * inner..][..inner];
            for (k, &x) in row.iter().enumerate() {
                panel[(k / 2) * PANEL * 2 + j * 2 + k % 2] = to_bf16(x);
            }
        }
    }
    panels
}

/// Rows of `x` `[m, k]` as 12-row blocks of bfloat16 pairs `[m/12][k/2][12]`
/// (the first of a pair in the low half), the last block padded with zeros.
fn pack_rows(x: &[f32], m: usize, k: usize) -> Vec<u32> {
    let pairs = k.div_ceil(2);
    let mut blocks = vec![0u32; m.div_ceil(ROWS) * pairs * ROWS];
    for_each_block(&mut blocks, pairs * ROWS, m * k, |(b, block)| {
        for i in 0..ROWS.min(m - b * ROWS) {
            let row = &x[(b * ROWS + i) * k..][..k];
            for (p, pair) in row.chunks(2).enumerate() {
                let hi = pair.get(1).map_or(0, |&v| to_bf16(v));
                block[p * ROWS + i] = u32::from(to_bf16(pair[0])) | u32::from(hi) << 16;
            }
        }
    });
    blocks
}

/// `out[i][j] += Σₖ x[i][k] · w[j][k]` over `m` rows of `n` columns, with
/// `panels` from [`pack_weight`]; then ReLU when `relu`.
pub(super) fn accumulate(
    panels: &[u16],
    x: &[f32],
    m: usize,
    k: usize,
    n: usize,
    out: &mut [f32],
    relu: bool,
) -> Result<()> {
    if !cpu_has() {
        candle_core::bail!("bf16 product: this CPU has no AVX512-BF16");
    }
    let pairs = k.div_ceil(2);
    let blocks = pack_rows(x, m, k);
    let operands = Operands { blocks: &blocks, panels, per_step: PANEL * 2, steps: pairs };
    let tiling = Tiling { width: PANEL, rows: ROWS, run: PAIR_RUN };
    // SAFETY: the CPU has AVX512-BF16 (checked above).
    unsafe { multiply(operands, tiling, m, n, out, relu, avx512::tile_product) };
    Ok(())
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{PANEL, ROWS};

    /// `tile[i][j] += Σ_p rows[p][i] · panel[p][j]` (each a bf16 pair) for
    /// the first `rows` × `cols` of a 12 × 32 tile whose rows are `ld` apart.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn tile_product(
        rows_p: &[u32],
        panel_p: &[u16],
        tile: *mut f32,
        ld: usize,
        rows: usize,
        cols: usize,
    ) {
        let steps = rows_p.len() / ROWS;
        debug_assert_eq!(steps * PANEL * 2, panel_p.len());
        let mut acc = [_mm512_setzero_ps(); 2 * ROWS];
        let (mut a, mut b) = (rows_p.as_ptr(), panel_p.as_ptr());
        for _ in 0..steps {
            let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.cast()));
            let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(PANEL).cast()));
            for i in 0..ROWS {
                let x: __m512bh = std::mem::transmute(_mm512_set1_epi32(*a.add(i) as i32));
                acc[2 * i] = _mm512_dpbf16_ps(acc[2 * i], x, b0);
                acc[2 * i + 1] = _mm512_dpbf16_ps(acc[2 * i + 1], x, b1);
            }
            a = a.add(ROWS);
            b = b.add(PANEL * 2);
        }
        super::super::wide::avx512::add_into(&acc, tile, ld, rows, cols);
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod avx512 {
    pub(super) unsafe fn tile_product(_: &[u32], _: &[u16], _: *mut f32, _: usize, _: usize, _: usize) {
        unreachable!("accumulate checks for AVX512-BF16, which only x86-64 has")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rounded(x: f32) -> f64 {
        half::bf16::from_f32(x).to_f64()
    }

    #[test]
    fn equals_the_product_of_the_rounded_operands() {
        if !cpu_has() {
            // Said aloud: `PackedWeight` falls back to f32 here, which
            // `packed::tests` checks instead.
            eprintln!("SKIPPED: this CPU has no AVX512-BF16");
            return;
        }
        let mut next = crate::testing::uniform(1);
        // Partial panels and blocks, odd inner sizes, several pair runs.
        for (m, k, n) in [(100, 512, 48), (7, 1031, 20), (1, 5, 16), (13, 64, 33), (50, 128, 128), (12, 1, 1)] {
            let x: Vec<f32> = (0..m * k).map(|_| next()).collect();
            let w: Vec<f32> = (0..n * k).map(|_| next()).collect();
            let bias: Vec<f32> = (0..n).map(|_| next()).collect();
            let mut out: Vec<f32> = (0..m).flat_map(|_| bias.iter().copied()).collect();
            accumulate(pack_weight(&w, n, k).as_slice(), &x, m, k, n, &mut out, false).unwrap();
            for i in 0..m {
                for j in 0..n {
                    let want: f64 =
                        bias[j] as f64 + (0..k).map(|kk| rounded(x[i * k + kk]) * rounded(w[j * k + kk])).sum::<f64>();
                    let got = out[i * n + j] as f64;
                    assert!((got - want).abs() < 1e-5 * k as f64, "{m}x{k}x{n} at ({i},{j}): {got} vs {want}");
                }
            }
            let mut relu = vec![0f32; m * n];
            accumulate(pack_weight(&w, n, k).as_slice(), &x, m, k, n, &mut relu, true).unwrap();
            assert!(relu.iter().all(|&v| v >= 0.0), "{m}x{k}x{n}: ReLU");
        }
    }

    #[test]
    fn precision_names_parse() {
        assert_eq!("bf16".parse::<Precision>(), Ok(Precision::Bf16));
        assert_eq!("f32".parse::<Precision>(), Ok(Precision::F32));
        assert!("int4".parse::<Precision>().unwrap_err().contains("f32 or bf16"));
        assert_eq!(Precision::F32.effective(), Precision::F32);
        let here = cpu_has() && Isa::allowed() == Isa::Avx512;
        assert_eq!(Precision::Bf16.effective() == Precision::Bf16, here);
    }
}
