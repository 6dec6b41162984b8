//! `foresight bench policy`: latency of the observation encoding, of `predict` (encoded once),
//! `imagine`, predict with the encoder re-run at every denoising step (the
//! public implementation's way), an imported checkpoint's predict
//! (`decoder_output_layer = 0`), and training steps per second.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::Context;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use foresight_core::policy::model::ImaginationModel;
use foresight_core::policy::train::{EpisodeTokens, Trainer, TrainingEpisode};
use foresight_core::policy::{Noise, NormStats, Observation, Policy, PolicyConfig, Precision};
use serde_json::json;

fn stats(c: &PolicyConfig) -> NormStats {
    NormStats {
        qpos_mean: vec![0.0; c.state_dim],
        qpos_std: vec![1.0; c.state_dim],
        action_min: vec![-1.0; c.action_dim],
        action_max: vec![1.0; c.action_dim],
        token_min: None,
        token_max: None,
    }
}

/// Random weights for `c` (initialised through a VarMap), as plain tensors:
/// inference must not build a gradient graph.
fn random_weights(c: &PolicyConfig, dev: &Device) -> anyhow::Result<HashMap<String, Tensor>> {
    let varmap = VarMap::new();
    ImaginationModel::new(c, VarBuilder::from_varmap(&varmap, DType::F32, dev))?;
    let tensors = varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().detach())).collect();
    Ok(tensors)
}

/// The policy of `c` on `weights`, its decoder's products in `precision`.
fn policy(
    c: &PolicyConfig,
    weights: &HashMap<String, Tensor>,
    precision: Precision,
    dev: &Device,
) -> anyhow::Result<Policy> {
    let c = PolicyConfig { precision, ..c.clone() };
    let model = ImaginationModel::new(&c, VarBuilder::from_tensors(weights.clone(), DType::F32, dev))?;
    Ok(Policy::new(model, stats(&c))?)
}

fn observation(c: &PolicyConfig, dev: &Device) -> anyhow::Result<Observation> {
    Ok(Observation {
        images: Tensor::rand(0f32, 1f32, (1, c.cameras.len(), 3, c.image_height, c.image_width), dev)?,
        qpos: Tensor::randn(0f32, 1f32, (1, c.state_dim), dev)?,
    })
}

pub(crate) fn time_ms(runs: usize, mut f: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<serde_json::Value> {
    f()?; // warm-up: allocations, thread pools
    let mut ms = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = Instant::now();
        f()?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    let pick = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    Ok(json!({ "p50": pick(0.5), "p90": pick(0.9), "runs": runs }))
}

/// Optimiser steps per second; with the video-token loss when the config
/// has one (its targets random, as the images are flat).
fn train_rate(c: &PolicyConfig, steps: usize, dev: &Device) -> anyhow::Result<f64> {
    let frames = 40;
    let image = vec![128u8; c.image_height * c.image_width * 3];
    let video = c.train.token_loss_weight > 0.0;
    let tokens = video.then(|| EpisodeTokens {
        codes: (0..frames)
            .map(|t| (0..c.video_tokens() * c.token_dim()).map(|i| ((i + t) % 7) as f32 / 7.0).collect())
            .collect(),
        valid: vec![vec![true; c.latent_frames()]; frames],
    });
    let episode = TrainingEpisode {
        states: (0..frames).map(|t| vec![t as f32 * 0.01; c.state_dim]).collect(),
        actions: (0..frames).map(|t| vec![t as f32 * 0.01; c.action_dim]).collect(),
        images: c.cameras.iter().map(|_| vec![image.clone(); frames]).collect(),
        tokens,
    };
    let mut s = stats(c);
    if video {
        s.token_min = Some(vec![0.0; c.token_dim()]);
        s.token_max = Some(vec![1.0; c.token_dim()]);
    }
    let mut trainer = Trainer::new(c.clone(), s, dev, 0)?;
    let episodes = [episode];
    let b = trainer.sample_batch(&episodes)?;
    trainer.train_step(&b)?;
    let t = Instant::now();
    for _ in 0..steps {
        let b = trainer.sample_batch(&episodes)?;
        trainer.train_step(&b)?;
    }
    Ok(steps as f64 / t.elapsed().as_secs_f64())
}

/// Which policy configuration a benchmark measures.
#[derive(clap::Args, Debug, Clone)]
pub struct ConfigChoice {
    #[arg(long, default_value = "aloha")]
    pub preset: String,
    /// A policy configuration (a recipe, a checkpoint's config.json) instead of --preset.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

impl ConfigChoice {
    /// The configuration file when one is named, else the preset.
    pub fn load(&self) -> anyhow::Result<PolicyConfig> {
        match &self.config {
            Some(path) => {
                let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
                let c: PolicyConfig = serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?;
                c.validate().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
                Ok(c)
            }
            None => PolicyConfig::preset(&self.preset).ok_or_else(|| {
                anyhow::anyhow!("unknown preset `{}` (known: {})", self.preset, PolicyConfig::PRESETS.join(", "))
            }),
        }
    }
}

pub struct PolicyBenchOptions {
    pub model: ConfigChoice,
    /// A Python with torch and torchvision: time `core/scripts/bench_pytorch.py` too.
    pub compare_pytorch: Option<PathBuf>,
    /// Also time predict, imported predict and imagine with the decoder's
    /// products in this precision, on the same weights, beside f32.
    pub precision: Option<Precision>,
    pub json: bool,
    pub runs: usize,
    pub train_steps: usize,
    /// Batch of the training measurement; default: the configuration's up
    /// to 8, and 2 at 480×640 (the aloha preset's 32 takes minutes per step on a CPU).
    pub train_batch: Option<usize>,
}

pub fn run(o: &PolicyBenchOptions) -> anyhow::Result<()> {
    let dev = crate::nodes::policy::device();
    let c = o.model.load()?;
    let weights = random_weights(&c, &dev)?;
    let p = policy(&c, &weights, Precision::F32, &dev)?;
    let obs = observation(&c, &dev)?;
    let noise = Noise::default();
    let say = |what: &str| {
        if !o.json {
            eprintln!("{what} …")
        }
    };
    say("encode (backbone + encoder + cached cross-attention keys/values)");
    let encode = time_ms(o.runs, || p.encode(&obs).map(drop).map_err(Into::into))?;
    say("predict");
    let predict = time_ms(o.runs, || p.predict(&obs, &noise).map(drop).map_err(Into::into))?;
    say("imagine");
    let imagine = time_ms(o.runs.div_ceil(2), || p.imagine(&obs, &noise).map(drop).map_err(Into::into))?;
    say("predict, encoder re-run every step");
    let recompute =
        time_ms(o.runs.div_ceil(3), || p.predict_recomputing_encoder(&obs, &noise).map(drop).map_err(Into::into))?;
    let mut imported = c.clone();
    imported.decoder_output_layer = Some(0);
    say("predict, imported checkpoint (decoder_output_layer = 0)");
    let pi = policy(&imported, &weights, Precision::F32, &dev)?;
    let predict_imported = time_ms(o.runs, || pi.predict(&obs, &noise).map(drop).map_err(Into::into))?;
    drop(pi);
    let reduced = match o.precision.filter(|&r| r != Precision::F32) {
        Some(r) => Some(reduced_precision(o, &c, &weights, r, &p, &obs, &say)?),
        None => None,
    };
    drop(p);
    say("training");
    let tiny = PolicyConfig::preset("tiny").expect("preset");
    let tiny_rate = train_rate(&tiny, o.train_steps.max(10), &dev)?;
    let mut full = c.clone();
    // A full-size step takes seconds: a few of them, at batch 2, are enough.
    let large = c.image_height * c.image_width >= 480 * 640;
    full.train.batch_size = o.train_batch.unwrap_or(if large { 2 } else { c.train.batch_size.min(8) });
    let full_steps = if large { o.train_steps.clamp(1, 3) } else { o.train_steps.max(1) };
    let full_rate = train_rate(&full, full_steps, &dev)?;
    let p50 = |v: &serde_json::Value| v["p50"].as_f64().unwrap_or(f64::NAN);
    let mut out = json!({
        "preset": c.preset,
        "cpu": cpu_model(),
        "device": format!("{dev:?}"),
        "threads": candle_core::utils::get_num_threads(),
        "matmul": foresight_core::kernels::blas::backend(),
        "decoder_products": foresight_core::kernels::blas::f32_kernel_name(),
        "encode_ms": encode,
        "predict_ms": predict,
        "imagine_ms": imagine,
        "predict_recompute_encoder_ms": recompute,
        "predict_imported_ms": predict_imported,
        "speedup_vs_recompute": p50(&recompute) / p50(&predict),
        "speedup_vs_imagine": p50(&imagine) / p50(&predict),
        "train_steps_per_s": { "tiny": tiny_rate, c.preset.clone(): full_rate },
        "train_batch": { "tiny": tiny.train.batch_size, c.preset.clone(): full.train.batch_size },
    });
    if let Some((name, figures)) = &reduced {
        out[name.as_str()] = figures.clone();
    }
    if let Some(python) = &o.compare_pytorch {
        say("PyTorch, the same network and algorithm (core/scripts/bench_pytorch.py)");
        let threads = candle_core::utils::get_num_threads();
        let torch = pytorch(python, &full, o.runs, threads, full_steps)?;
        let ratio = |key: &str| p50(&torch[key]) / p50(&out[key]);
        let torch_train = torch["train"]["steps_per_s"].as_f64().unwrap_or(f64::NAN);
        let train_ratio = full_rate / torch_train;
        let ratios = json!({
            "encode": ratio("encode_ms"),
            "predict": ratio("predict_ms"),
            "predict_imported": ratio("predict_imported_ms"),
            "imagine": ratio("imagine_ms"),
            "train_steps_per_s": train_ratio,
        });
        if !o.json {
            eprintln!(
                "\n{} ({} threads); Foresight: {}, decoder products on {}; PyTorch {}: {}",
                out["cpu"].as_str().unwrap_or("?"),
                threads,
                foresight_core::kernels::blas::backend(),
                foresight_core::kernels::blas::f32_kernel_name(),
                torch["torch"].as_str().unwrap_or("?"),
                torch["build"]
            );
            eprintln!("| p50 | Foresight | PyTorch | PyTorch ÷ Foresight |\n|---|---|---|---|");
            for (name, key) in [
                ("encode", "encode_ms"),
                ("predict", "predict_ms"),
                ("imported predict", "predict_imported_ms"),
                ("imagine", "imagine_ms"),
            ] {
                eprintln!("| {name} | {:.0} ms | {:.0} ms | {:.2}× |", p50(&out[key]), p50(&torch[key]), ratio(key));
            }
            if let Some((precision, figures)) = &reduced {
                for (name, key) in
                    [("predict", "predict_ms"), ("imported predict", "predict_imported_ms"), ("imagine", "imagine_ms")]
                {
                    let (ours, theirs) = (p50(&figures[key]), p50(&torch[key]));
                    eprintln!(
                        "| {name}, {precision} decoder | {ours:.0} ms | {theirs:.0} ms (f32) | {:.2}× |",
                        theirs / ours
                    );
                }
            }
            eprintln!(
                "| training, batch {} | {full_rate:.2} steps/s | {torch_train:.2} steps/s | {train_ratio:.2}× |",
                full.train.batch_size
            );
        }
        if let Some((precision, figures)) = &reduced {
            let mut r = ratios;
            for key in ["predict_ms", "predict_imported_ms", "imagine_ms"] {
                r[format!("{precision}_{}", key.trim_end_matches("_ms"))] =
                    json!(p50(&torch[key]) / p50(&figures[key]));
            }
            out["pytorch_over_foresight"] = r;
        } else {
            out["pytorch_over_foresight"] = ratios;
        }
        out["pytorch"] = torch;
    }
    if o.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}

/// predict, imported predict and imagine with the decoder in `precision`,
/// on the f32 policy's weights, and how far its normalised actions are from
/// the f32 policy's (`f32`) on the same observation and noise.
fn reduced_precision(
    o: &PolicyBenchOptions,
    c: &PolicyConfig,
    weights: &HashMap<String, Tensor>,
    precision: Precision,
    f32: &Policy,
    obs: &Observation,
    say: &dyn Fn(&str),
) -> anyhow::Result<(String, serde_json::Value)> {
    let dev = f32.device().clone();
    let name = precision.name();
    let p = policy(c, weights, precision, &dev)?;
    let ran = p.model.precision;
    if ran != precision {
        anyhow::bail!("--precision {name}: this CPU cannot compute in it (no AVX512-BF16); {} would run", ran.name());
    }
    let noise = Noise { actions: Some(Tensor::randn(0f32, 1f32, (1, c.chunk, c.action_dim), &dev)?), tokens: None };
    let (a, b) = (f32.predict(obs, &noise)?, p.predict(obs, &noise)?);
    let max_diff = (a.actions_normalized - b.actions_normalized)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    say(&format!("predict, {name} decoder"));
    let predict = time_ms(o.runs, || p.predict(obs, &Noise::default()).map(drop).map_err(Into::into))?;
    say(&format!("imagine, {name} decoder"));
    let imagine = time_ms(o.runs.div_ceil(2), || p.imagine(obs, &Noise::default()).map(drop).map_err(Into::into))?;
    drop(p);
    let imported = PolicyConfig { decoder_output_layer: Some(0), ..c.clone() };
    say(&format!("predict, imported checkpoint, {name} decoder"));
    let pi = policy(&imported, weights, precision, &dev)?;
    let predict_imported = time_ms(o.runs, || pi.predict(obs, &Noise::default()).map(drop).map_err(Into::into))?;
    Ok((
        name.to_string(),
        json!({
            "predict_ms": predict,
            "predict_imported_ms": predict_imported,
            "imagine_ms": imagine,
            "max_abs_action_diff_vs_f32": max_diff,
        }),
    ))
}

/// The CPU's model name, for saying which CPU a figure came from.
pub(crate) fn cpu_model() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info.lines().find_map(|l| l.strip_prefix("model name").and_then(|r| r.split_once(':')));
    model.map_or_else(|| std::env::consts::ARCH.to_string(), |(_, m)| m.trim().to_string())
}

/// The PyTorch reference (`core/scripts/bench_pytorch.py`, built into the
/// binary so it runs from anywhere) on `config`, with `python`.
fn pytorch(
    python: &Path,
    config: &PolicyConfig,
    runs: usize,
    threads: usize,
    train_steps: usize,
) -> anyhow::Result<serde_json::Value> {
    const SCRIPT: &str = include_str!("../../../core/scripts/bench_pytorch.py");
    let dir = std::env::temp_dir().join(format!("foresight-bench-pytorch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
    let (script, config_file) = (dir.join("bench_pytorch.py"), dir.join("config.json"));
    std::fs::write(&script, SCRIPT).with_context(|| format!("{}", script.display()))?;
    std::fs::write(&config_file, serde_json::to_string(config)?)
        .with_context(|| format!("{}", config_file.display()))?;
    let output = Command::new(python)
        .arg(&script)
        .args(["--config".as_ref(), config_file.as_os_str()])
        .args(["--runs", &runs.to_string(), "--threads", &threads.to_string(), "--json"])
        .args(["--train-steps", &train_steps.to_string(), "--train-batch", &config.train.batch_size.to_string()])
        .output()
        .with_context(|| {
            format!("{}: cannot run it (scripts/bench-pytorch.sh makes a Python with torch)", python.display())
        });
    let _ = std::fs::remove_dir_all(&dir);
    let output = output?;
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        anyhow::bail!(
            "{}: the PyTorch bench failed ({}): {}",
            python.display(),
            output.status,
            stderr.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("no message")
        );
    }
    let stdout = String::from_utf8_lossy(&output.stdout);
    serde_json::from_str(stdout.trim())
        .with_context(|| format!("{}: the PyTorch bench printed no JSON: {stdout}", python.display()))
}
