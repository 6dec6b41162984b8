//! `foresight bench tokenizer`: encode and decode latency of 9 frames at
//! 480×640 and 240×320, and training steps per second. Weights are random
//! (latency does not depend on them) unless --checkpoint is given.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use foresight_core::tokenizer::train::{EpisodeFrames, TokenizerTrainer, TrainOptions};
use foresight_core::tokenizer::{TokenizerConfig, VideoTokenizer};
use serde_json::json;

use super::policy::time_ms;

fn random_tokenizer(c: &TokenizerConfig, dev: &Device) -> anyhow::Result<VideoTokenizer> {
    let varmap = VarMap::new();
    VideoTokenizer::new(c, VarBuilder::from_varmap(&varmap, DType::F32, dev))?;
    // Plain tensors: inference must not build a gradient graph.
    let tensors = varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().detach())).collect();
    Ok(VideoTokenizer::new(c, VarBuilder::from_tensors(tensors, DType::F32, dev))?)
}

pub struct TokenizerBenchOptions {
    pub config: String,
    pub checkpoint: Option<std::path::PathBuf>,
    pub json: bool,
    pub runs: usize,
    pub train_steps: usize,
}

pub fn run(o: &TokenizerBenchOptions) -> anyhow::Result<()> {
    let dev = crate::nodes::policy::device();
    let tok = match &o.checkpoint {
        Some(dir) => foresight_core::tokenizer::load(dir, &dev)?,
        None => {
            let c = TokenizerConfig::preset(&o.config).ok_or_else(|| {
                anyhow::anyhow!(
                    "unknown tokenizer config `{}` (known: {})",
                    o.config,
                    TokenizerConfig::PRESETS.join(", ")
                )
            })?;
            random_tokenizer(&c, &dev)?
        }
    };
    let mut sizes = serde_json::Map::new();
    for (h, w) in [(480usize, 640usize), (240, 320)] {
        if !o.json {
            eprintln!("encode and decode 9 frames at {h}×{w} …");
        }
        let frames = Tensor::rand(-1f32, 1f32, (1, 9, 3, h, w), &dev)?;
        let codes = tok.encode(&frames)?;
        let encode = time_ms(o.runs, || tok.encode(&frames).map(drop).map_err(Into::into))?;
        let decode = time_ms(o.runs, || tok.decode(&codes).map(drop).map_err(Into::into))?;
        sizes.insert(format!("{h}x{w}"), json!({ "encode_ms": encode, "decode_ms": decode, "latent": codes.dims() }));
    }
    if !o.json {
        eprintln!("training …");
    }
    let options = TrainOptions::default();
    let frames = EpisodeFrames {
        height: 240,
        width: 320,
        frames: (0..60).map(|t| (0..240 * 320 * 3).map(|i| ((i + t * 7) % 251) as u8).collect()).collect(),
    };
    let mut trainer = TokenizerTrainer::new(tok.config.clone(), options.clone(), &dev, 0)?;
    let episodes = [frames];
    let b = trainer.sample_batch(&episodes, &dev)?;
    trainer.train_step(&b)?;
    let t = std::time::Instant::now();
    for _ in 0..o.train_steps.max(1) {
        let b = trainer.sample_batch(&episodes, &dev)?;
        trainer.train_step(&b)?;
    }
    let rate = o.train_steps.max(1) as f64 / t.elapsed().as_secs_f64();
    let out = json!({
        "config": tok.config.preset,
        "parameters": trainer.parameter_count(),
        "device": format!("{dev:?}"),
        "threads": candle_core::utils::get_num_threads(),
        "frames": 9,
        "sizes": sizes,
        "train_steps_per_s": rate,
        "train_batch": options.batch_size,
        "train_clip": [options.clip_frames, options.crop.0, options.crop.1],
    });
    if o.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}
