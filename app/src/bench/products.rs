//! `foresight bench products`: GFLOPS of the decoder's products
//! `x · wᵀ + bias` at a policy's shapes, on every kernel this CPU can run
//! them on: the BLAS library's `sgemm` and the packed AVX2, AVX-512 and
//! bfloat16 tiles (`foresight_core::kernels::blas::PackedWeight`, each as
//! the decoder calls it). This is what chose which kernel `predict` uses
//! on which CPU. Then the general products (both operands new in every
//! call) at the backbone's convolution bands, on one thread, through the
//! library and the AVX-512 tile of `blas/general.rs`.

use candle_core::{Device, Tensor};
use foresight_core::kernels::blas::{self, Isa, PackedWeight, Precision, RowBias};
use foresight_core::kernels::conv;
use serde_json::json;

use super::policy::{cpu_model, ConfigChoice};

pub struct ProductsBenchOptions {
    pub model: ConfigChoice,
    pub json: bool,
    /// Timed runs per kernel and shape (each about 2 GFLOP of products, at
    /// most 10,000 calls), the kernels taking turns; the median is reported.
    pub runs: usize,
}

pub fn run(o: &ProductsBenchOptions) -> anyhow::Result<()> {
    let c = o.model.load()?;
    let dev = Device::Cpu;
    let (d, ff) = (c.hidden_dim, c.feedforward_dim);
    // predict's action queries, and imagine's with the video queries.
    let row_counts = [c.chunk, c.chunk + c.video_tokens()];
    let layers = [("attention projection", d, d), ("feed-forward in", d, ff), ("feed-forward out", ff, d)];
    let mut shapes = Vec::new();
    let mut table = Vec::new();
    for &rows in &row_counts {
        for &(layer, inner, out) in &layers {
            let x = Tensor::randn(0f32, 1f32, (rows, inner), &dev)?;
            let w = (Tensor::randn(0f32, 1f32, (out, inner), &dev)? / (inner as f64).sqrt())?;
            let b = Tensor::randn(0f32, 1f32, out, &dev)?;
            // Each kernel this CPU has, once (asked for a tile it lacks,
            // `with_kernel` gives a narrower one).
            let mut kernels: Vec<(String, PackedWeight)> = Vec::new();
            let asked = [Isa::Off, Isa::Avx2, Isa::Avx512].map(|isa| (isa, Precision::F32));
            for (isa, precision) in asked.into_iter().chain([(Isa::Avx512, Precision::Bf16)]) {
                if let Some(p) = PackedWeight::with_kernel(&w, precision, isa)? {
                    if !kernels.iter().any(|(name, _)| *name == p.kernel()) {
                        kernels.push((p.kernel(), p));
                    }
                }
            }
            let flops = 2.0 * (rows * inner * out) as f64;
            // About 2 GFLOP a run, and at most 10,000 calls where the products are tiny.
            let reps = ((2e9 / flops) as usize).clamp(1, 10_000);
            let product = |kernel: &PackedWeight| -> anyhow::Result<()> {
                for _ in 0..reps {
                    drop(kernel.forward(&x, RowBias::Vector(&b), false)?);
                }
                Ok(())
            };
            if !o.json {
                eprintln!("{rows} × {inner} → {out} ({layer}) …");
            }
            let seconds = medians_in_turns(&kernels, o.runs, |(_, kernel)| product(kernel))?;
            let mut gflops = serde_json::Map::new();
            for ((name, _), median) in kernels.iter().zip(seconds) {
                let rate = reps as f64 * flops / median / 1e9;
                gflops.insert(name.clone(), json!((rate * 10.0).round() / 10.0));
                table.push((format!("{rows} × {inner} → {out}"), layer, name.clone(), rate));
            }
            shapes.push(json!({ "rows": rows, "inner": inner, "out": out, "layer": layer, "gflops": gflops }));
        }
    }
    let general = general_products(&c, o)?;
    let out = json!({
        "preset": c.preset,
        "cpu": cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "blas": blas::backend(),
        "f32_kernel": blas::f32_kernel_name(),
        "shapes": shapes,
        "general_kernel": blas::general_kernel_name(),
        "general": general.iter().map(|g| g.json()).collect::<Vec<_>>(),
    });
    if o.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("{} threads on {}; f32 products run on {}", out["threads"], out["cpu"], out["f32_kernel"]);
        for (shape, layer, name, rate) in table {
            println!("{shape:>18}  {layer:<22} {name:<44} {rate:7.1} GFLOPS");
        }
        println!("general products (training, convolutions) run on {}", out["general_kernel"]);
        for g in &general {
            for (name, rate) in &g.gflops {
                println!("{:>18}  {:<22} {name:<44} {rate:7.1} GFLOPS", g.shape(), g.what);
            }
        }
    }
    Ok(())
}

/// The median seconds of `runs` timed runs of `product` on each of
/// `kernels`, after one warm-up each. The kernels take turns, run by run, so
/// that a slower spell of a shared machine slows all of them alike.
fn medians_in_turns<K>(
    kernels: &[K],
    runs: usize,
    mut product: impl FnMut(&K) -> anyhow::Result<()>,
) -> anyhow::Result<Vec<f64>> {
    kernels.iter().try_for_each(&mut product)?;
    let mut seconds = vec![Vec::with_capacity(runs); kernels.len()];
    for _ in 0..runs.max(1) {
        for (kernel, times) in kernels.iter().zip(&mut seconds) {
            let t = std::time::Instant::now();
            product(kernel)?;
            times.push(t.elapsed().as_secs_f64());
        }
    }
    Ok(seconds
        .into_iter()
        .map(|mut times| {
            times.sort_by(f64::total_cmp);
            times[times.len() / 2]
        })
        .collect())
}

/// One general product at a backbone convolution's band: what it computes,
/// its operands' layout, `m × n × k`, and each kernel's GFLOPS.
struct GeneralShape {
    what: String,
    trans: (bool, bool),
    mnk: (usize, usize, usize),
    gflops: Vec<(String, f64)>,
}

impl GeneralShape {
    fn shape(&self) -> String {
        let (m, n, k) = self.mnk;
        let t = |t: bool| if t { "ᵀ" } else { "" };
        format!("{m}{} × {k} × {n}{}", t(self.trans.0), t(self.trans.1))
    }

    fn json(&self) -> serde_json::Value {
        let (m, n, k) = self.mnk;
        let gflops: serde_json::Map<_, _> =
            self.gflops.iter().map(|(name, r)| (name.clone(), json!((r * 10.0).round() / 10.0))).collect();
        json!({ "what": self.what, "m": m, "n": n, "k": k, "trans_a": self.trans.0, "trans_b": self.trans.1, "gflops": gflops })
    }
}

/// The general products of training the backbone's convolutions, band by
/// band as `kernels::conv` cuts them for training (`conv::rows_per_band`): for
/// the stem and one 3 × 3 convolution of each stage, the forward product
/// `W · P`, the kernel's gradient `dY · Pᵀ` and the patches' `Wᵀ · dY`.
fn general_products(
    c: &foresight_core::policy::PolicyConfig,
    o: &ProductsBenchOptions,
) -> anyhow::Result<Vec<GeneralShape>> {
    let kernels = blas::general_products();
    if kernels.is_empty() {
        // No library: candle's products, which this bench does not time.
        return Ok(vec![]);
    }
    let (h, w, width) = (c.image_height, c.image_width, c.backbone_width);
    // (name, output channels, patch rows C·k·k, output rows, output columns)
    let mut convs = vec![("stem 7×7/2".to_string(), width, 3 * 49, h.div_ceil(2), w.div_ceil(2))];
    for stage in 0..4 {
        let ch = width << stage;
        convs.push((format!("stage {} 3×3", stage + 1), ch, 9 * ch, h >> (stage + 2), w >> (stage + 2)));
    }
    let mut shapes = Vec::new();
    let values = |len: usize| Tensor::randn(0f32, 1f32, len, &Device::Cpu)?.to_vec1::<f32>();
    for (conv, c_out, ckk, oh, ow) in convs {
        if oh == 0 || ow == 0 {
            continue;
        }
        let pixels = conv::rows_per_band(ckk, (oh, ow), 1) * ow;
        // With the `beta` each is called with: the forward product adds into
        // the bias, the kernel's gradient into the sum over bands.
        let products = [
            ("forward W·P", (false, false), (c_out, pixels, ckk), 1.0),
            ("kernel grad dY·Pᵀ", (false, true), (c_out, ckk, pixels), 1.0),
            ("patch grad Wᵀ·dY", (true, false), (ckk, pixels, c_out), 0.0),
        ];
        for (what, trans, (m, n, k), beta) in products {
            let (a, b) = (values(m * k)?, values(k * n)?);
            let mut out = vec![0f32; m * n];
            let flops = 2.0 * (m * n * k) as f64;
            let reps = ((5e8 / flops) as usize).clamp(1, 10_000);
            let product = |g: &blas::GeneralProduct, out: &mut [f32]| -> anyhow::Result<()> {
                (0..reps).try_for_each(|_| g.run(trans, (m, n, k), &a, &b, beta, out))?;
                Ok(())
            };
            let what = format!("{conv} {what}");
            if !o.json {
                eprintln!("{m} × {k} × {n} ({what}) …");
            }
            let seconds = medians_in_turns(&kernels, o.runs, |g| product(g, &mut out))?;
            let gflops = kernels
                .iter()
                .zip(seconds)
                .map(|(g, median)| (g.name.clone(), reps as f64 * flops / median / 1e9))
                .collect();
            shapes.push(GeneralShape { what, trans, mnk: (m, n, k), gflops });
        }
    }
    Ok(shapes)
}
