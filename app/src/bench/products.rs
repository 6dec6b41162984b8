//! `foresight bench products`: GFLOPS of the decoder's products
//! `x · wᵀ + bias` at a policy's shapes, on every kernel this CPU can run
//! them on: the BLAS library's `sgemm` and the packed AVX2, AVX-512 and
//! bfloat16 tiles (`foresight_core::kernels::blas::PackedWeight`, each as
//! the decoder calls it). This is what chose which kernel `predict` uses
//! on which CPU.

use candle_core::{Device, Tensor};
use foresight_core::kernels::blas::{self, Isa, PackedWeight, Precision, RowBias};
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
            // The kernels take turns, run by run, so that a slower spell of a
            // shared machine slows all of them alike.
            let mut seconds = vec![Vec::with_capacity(o.runs); kernels.len()];
            kernels.iter().try_for_each(|(_, k)| product(k))?; // warm-up
            for _ in 0..o.runs.max(1) {
                for ((_, kernel), times) in kernels.iter().zip(&mut seconds) {
                    let t = std::time::Instant::now();
                    product(kernel)?;
                    times.push(t.elapsed().as_secs_f64());
                }
            }
            let mut gflops = serde_json::Map::new();
            for ((name, _), mut times) in kernels.iter().zip(seconds) {
                times.sort_by(f64::total_cmp);
                let rate = reps as f64 * flops / times[times.len() / 2] / 1e9;
                gflops.insert(name.clone(), json!((rate * 10.0).round() / 10.0));
                table.push((format!("{rows} × {inner} → {out}"), layer, name.clone(), rate));
            }
            shapes.push(json!({ "rows": rows, "inner": inner, "out": out, "layer": layer, "gflops": gflops }));
        }
    }
    let out = json!({
        "preset": c.preset,
        "cpu": cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "blas": blas::backend(),
        "f32_kernel": blas::f32_kernel_name(),
        "shapes": shapes,
    });
    if o.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("{} threads on {}; f32 products run on {}", out["threads"], out["cpu"], out["f32_kernel"]);
        for (shape, layer, name, rate) in table {
            println!("{shape:>18}  {layer:<22} {name:<44} {rate:7.1} GFLOPS");
        }
    }
    Ok(())
}
