//! `foresight tokenizer train|eval|encode|decode`: the video tokenizer's
//! command line.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};
use clap::{Args, Subcommand};
use foresight_core::policy::preprocess::resize_rgb;
use foresight_core::policy::PolicyConfig;
use foresight_core::tokenizer::checkpoint::{self as tok_checkpoint, EvalReport};
use foresight_core::tokenizer::imagine::{check_compatible, future_tokens};
use foresight_core::tokenizer::patching::{frames_to_tensor, tensor_to_frames};
use foresight_core::tokenizer::train::{clip_indices, evaluate, EpisodeFrames, TokenizerTrainer, TrainOptions};
use foresight_core::tokenizer::{TokenizerConfig, VideoTokenizer};
use foresight_data::EpisodeSource;
use serde::{Deserialize, Serialize};

use crate::nodes::policy::device;
use crate::policy_tools::open_dataset;

#[derive(Args)]
pub struct TokenizerTrainArgs {
    /// A LeRobotDataset v3.0 directory or a directory of ACT/ALOHA HDF5 episodes.
    #[arg(long)]
    pub dataset: PathBuf,
    /// A preset (small, tiny, dv4x8x8) or a config.json.
    #[arg(long, default_value = "small")]
    pub config: String,
    /// Checkpoint directory (written every --checkpoint-every steps and at the end).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long)]
    pub steps: Option<usize>,
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Peak learning rate (default 1e-3).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Training crop, ROWSxCOLUMNS (multiples of 8).
    #[arg(long)]
    pub crop: Option<String>,
    /// Frames per training clip, 1 + 4k (default 9; 1 trains on still images).
    #[arg(long)]
    pub clip_frames: Option<usize>,
    /// The camera whose frames are learned (default: `top`, else the first).
    #[arg(long)]
    pub camera: Option<String>,
    /// Extra loss weight on moving pixels (those unlike the training frames'
    /// mean frame): each weighs 1 + W. Default 0 (off).
    #[arg(long)]
    pub moving_weight: Option<f64>,
    /// Resize every frame to ROWSxCOLUMNS first, as the policy does: a
    /// tokenizer for a policy's video tokens learns the scale it will see.
    #[arg(long)]
    pub frame_size: Option<String>,
    /// Episodes kept out of training for the PSNR report (the last ones).
    #[arg(long, default_value_t = 1)]
    pub held_out: usize,
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: usize,
    /// Continue from the checkpoint in --out (its moments and step; --steps,
    /// --batch-size, --crop, --clip-frames and --lr, when given, replace its options).
    #[arg(long, conflicts_with = "init")]
    pub resume: bool,
    /// Start from the weights of the tokenizer checkpoint DIR (its config
    /// replaces --config) with a fresh optimiser and schedule: fine-tuning,
    /// a converted public DV4×8×8 or a shipped one on your own frames.
    #[arg(long, value_name = "DIR")]
    pub init: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Subcommand)]
pub enum TokenizerCommand {
    /// Train a tokenizer on a dataset's frames (L1 + MSE reconstruction).
    Train(TokenizerTrainArgs),
    /// Reconstruction PSNR on held-out episodes and the mean-frame baseline.
    Eval {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        dataset: PathBuf,
        /// Episode indices, comma-separated (default: those held out in training, else all).
        #[arg(long)]
        episodes: Option<String>,
        #[arg(long)]
        camera: Option<String>,
        /// Resize frames to ROWSxCOLUMNS (default: the size the tokenizer was trained at).
        #[arg(long)]
        frame_size: Option<String>,
        /// Clips of 9 frames evaluated at most.
        #[arg(long, default_value_t = 16)]
        max_clips: usize,
        #[arg(long)]
        json: bool,
    },
    /// Frames → codes: a dataset into the policy's token cache, or one clip.
    Encode {
        #[arg(long)]
        checkpoint: PathBuf,
        /// A dataset: writes `episode_NNNNNN.safetensors` per episode into --out.
        #[arg(long, conflicts_with = "clip")]
        dataset: Option<PathBuf>,
        /// A video file: writes `codes` and `indices` into the --out file (its frames resized to the size the tokenizer was trained at).
        #[arg(long)]
        clip: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// The policy the cache is for: a preset or a config.json (size, stride, horizon, camera).
        #[arg(long, default_value = "tiny")]
        policy: String,
        /// With --clip: frames to encode (1 + 4k; default: as many as fit).
        #[arg(long)]
        frames: Option<usize>,
    },
    /// Codes (from `encode --clip`) → an MP4 of the decoded frames.
    Decode {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        codes: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 10)]
        fps: u32,
    },
}

/// Which dataset and episodes a training run held out (`held_out.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct HeldOut {
    dataset: String,
    camera: String,
    episodes: Vec<usize>,
    /// `--frame-size` of the training, when frames were resized.
    #[serde(default)]
    frame_size: Option<(usize, usize)>,
}

const HELD_OUT: &str = "held_out.json";

/// What a checkpoint's training held out, if it says (`held_out.json`).
fn read_held_out(checkpoint: &Path) -> Option<HeldOut> {
    std::fs::read_to_string(checkpoint.join(HELD_OUT)).ok().and_then(|t| serde_json::from_str(&t).ok())
}

pub fn run(cmd: TokenizerCommand) -> anyhow::Result<()> {
    match cmd {
        TokenizerCommand::Train(args) => train(&args),
        TokenizerCommand::Eval { checkpoint, dataset, episodes, camera, frame_size, max_clips, json } => {
            let size = frame_size.as_deref().map(parse_size).transpose().context("--frame-size")?;
            let report = eval(&checkpoint, &dataset, episodes.as_deref(), camera.as_deref(), size, max_clips)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "PSNR {:.2} dB on {} held-out frames (mean-frame baseline {:.2} dB)",
                    report.psnr_db, report.frames, report.baseline_psnr_db
                );
                println!("{}", where_it_matters(&report));
            }
            Ok(())
        }
        TokenizerCommand::Encode { checkpoint, dataset, clip, out, policy, frames } => {
            let tok = tok_checkpoint::load(&checkpoint, &device())?;
            match (dataset, clip) {
                (Some(d), None) => encode_dataset(&tok, &d, &out, &read_policy_config(&policy)?),
                (None, Some(c)) => {
                    let size = read_held_out(&checkpoint).and_then(|h| h.frame_size);
                    encode_clip(&tok, &c, &out, frames, size)
                }
                _ => bail!("give --dataset DIR or --clip VIDEO"),
            }
        }
        TokenizerCommand::Decode { checkpoint, codes, out, fps } => {
            decode_clip(&tok_checkpoint::load(&checkpoint, &device())?, &codes, &out, fps)
        }
    }
}

fn read_config(name: &str) -> anyhow::Result<TokenizerConfig> {
    let config = match TokenizerConfig::preset(name) {
        Some(c) => c,
        None if Path::new(name).is_file() => {
            let text = std::fs::read_to_string(name).with_context(|| name.to_string())?;
            serde_json::from_str(&text).with_context(|| name.to_string())?
        }
        None => bail!("--config {name}: neither a preset ({}) nor a file", TokenizerConfig::PRESETS.join(", ")),
    };
    config.validate().map_err(|e| anyhow::anyhow!("--config {name}: {e}"))?;
    Ok(config)
}

fn read_policy_config(name: &str) -> anyhow::Result<PolicyConfig> {
    if let Some(c) = PolicyConfig::preset(name) {
        return Ok(c);
    }
    let text = std::fs::read_to_string(name).with_context(|| {
        format!("--policy {name}: neither a preset ({}) nor a file", PolicyConfig::PRESETS.join(", "))
    })?;
    let c: PolicyConfig = serde_json::from_str(&text).with_context(|| name.to_string())?;
    c.validate().map_err(|e| anyhow::anyhow!("--policy {name}: {e}"))?;
    Ok(c)
}

/// The camera to learn: the one asked for, else `top`, else the first.
fn pick_camera(source: &dyn EpisodeSource, asked: Option<&str>, dataset: &Path) -> anyhow::Result<String> {
    let ep = source.episode(0, true)?;
    let names: Vec<&str> = ep.images.iter().map(|c| c.camera.as_str()).collect();
    match asked {
        Some(a) if names.contains(&a) => Ok(a.to_string()),
        Some(a) => bail!("{}: no camera `{a}` (it has: {})", dataset.display(), names.join(", ")),
        None if names.contains(&"top") => Ok("top".into()),
        None => {
            names.first().map(|s| s.to_string()).with_context(|| format!("{}: no camera frames", dataset.display()))
        }
    }
}

/// One episode's frames of `camera`, resized to `size` (rows, columns) when given.
fn load_frames(
    source: &dyn EpisodeSource,
    index: usize,
    camera: &str,
    size: Option<(usize, usize)>,
) -> anyhow::Result<EpisodeFrames> {
    let ep = source.episode(index, true)?;
    let cam = ep
        .images
        .into_iter()
        .find(|c| c.camera == camera)
        .with_context(|| format!("episode {index} has no camera `{camera}`"))?;
    let (h, w) = (cam.height as usize, cam.width as usize);
    Ok(match size {
        Some((th, tw)) if (th, tw) != (h, w) => EpisodeFrames {
            height: th,
            width: tw,
            frames: cam.frames.iter().map(|f| resize_rgb(f, h, w, th, tw)).collect(),
        },
        _ => EpisodeFrames { height: h, width: w, frames: cam.frames },
    })
}

fn parse_size(text: &str) -> anyhow::Result<(usize, usize)> {
    let (h, w) = text.split_once(['x', 'X']).with_context(|| format!("`{text}` is not ROWSxCOLUMNS"))?;
    Ok((h.trim().parse()?, w.trim().parse()?))
}

fn train(args: &TokenizerTrainArgs) -> anyhow::Result<()> {
    let dev = device();
    foresight_data::video::preload()?;
    let source = open_dataset(&args.dataset)?;
    let n = source.episodes();
    if n == 0 {
        bail!("{}: no episodes", args.dataset.display());
    }
    let fresh = || {
        let mut o = TrainOptions::default();
        if let Some(s) = args.steps {
            o.steps = s;
        }
        o
    };
    // --resume and --init exclude each other (clap checks).
    let mut trainer = match &args.init {
        None if args.resume => TokenizerTrainer::resume(&args.out, args.steps, &dev)?,
        Some(dir) => TokenizerTrainer::fine_tune(dir, fresh(), &dev, args.seed)?,
        None => TokenizerTrainer::new(read_config(&args.config)?, fresh(), &dev, args.seed)?,
    };
    // Given options apply to a resumed run too (to finish on larger crops, say).
    let o = &mut trainer.options;
    if let Some(b) = args.batch_size {
        o.batch_size = b.max(1);
    }
    if let Some(c) = &args.crop {
        o.crop = parse_size(c).context("--crop")?;
    }
    if let Some(lr) = args.lr {
        o.lr = lr;
    }
    if let Some(w) = args.moving_weight {
        if w.is_nan() || w < 0.0 || !w.is_finite() {
            bail!("--moving-weight {w}: a weight is 0 or more");
        }
        o.moving_weight = w;
    }
    if let Some(f) = args.clip_frames {
        let c = &trainer.config;
        if c.latent_frames(f).is_none() {
            let (t, two, three) = (c.temporal_compression, c.frames_for_latents(2), c.frames_for_latents(3));
            bail!("--clip-frames {f}: a clip has 1 + {t}k frames (1, {two}, {three}, …)");
        }
        o.clip_frames = f;
    }
    let camera = pick_camera(source.as_ref(), args.camera.as_deref(), &args.dataset)?;
    let frame_size = args.frame_size.as_deref().map(parse_size).transpose().context("--frame-size")?;
    if let Some((h, w)) = frame_size {
        let s = trainer.config.spatial_compression;
        if h % s != 0 || w % s != 0 || h == 0 || w == 0 {
            bail!("--frame-size {h}x{w}: rows and columns must be multiples of {s}");
        }
    }
    let held = if n > args.held_out { args.held_out } else { 0 };
    let mut train_eps = Vec::new();
    let mut held_eps = Vec::new();
    for i in 0..n {
        let frames = load_frames(source.as_ref(), i, &camera, frame_size)?;
        if i >= n - held {
            held_eps.push(frames);
        } else {
            train_eps.push(frames);
        }
    }
    if held == 0 {
        tracing::warn!("{} has one episode: the PSNR below is measured on training frames", args.dataset.display());
    }
    let o = trainer.options.clone();
    tracing::info!(
        "training tokenizer `{}` ({:.2} M parameters) on {} episodes of `{camera}`: steps {}→{}, batch {}, clips of {} frames (stride {}), crop {}×{}",
        trainer.config.preset,
        trainer.parameter_count() as f64 / 1e6,
        train_eps.len(),
        trainer.step,
        o.steps,
        o.batch_size,
        o.clip_frames,
        o.frame_stride,
        o.crop.0,
        o.crop.1
    );
    // Written first: a checkpoint saved mid-run (and then stopped) can be evaluated as well.
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let held_out =
        HeldOut { dataset: args.dataset.display().to_string(), camera, episodes: (n - held..n).collect(), frame_size };
    foresight_core::weights::write_json(&held_out, &args.out.join(HELD_OUT))?;
    let bar = crate::policy_tools::training_bar(o.steps, trainer.step);
    let started = Instant::now();
    let first = trainer.step;
    let mut last = None;
    let every = args.checkpoint_every.max(1);
    while trainer.step < o.steps {
        let batch = trainer.sample_batch(&train_eps, &dev)?;
        let (loss, psnr) = trainer.train_step(&batch)?;
        let rate = (trainer.step - first) as f64 / started.elapsed().as_secs_f64();
        let msg = format!("loss {loss:.4} PSNR {psnr:.2} dB {rate:.2} steps/s");
        bar.set_position(trainer.step as u64);
        bar.set_message(msg.clone());
        if bar.is_hidden() && (trainer.step % 10 == 0 || trainer.step == o.steps) {
            eprintln!("step {}/{}: {msg}", trainer.step, o.steps);
        }
        last = Some(loss as f64);
        if trainer.step % every == 0 || trainer.step == o.steps {
            trainer.save(&args.out, last)?;
        }
    }
    bar.finish();
    trainer.save(&args.out, last)?;
    let eval_on = if held_eps.is_empty() { &train_eps } else { &held_eps };
    let report = evaluate(trainer.tokenizer(), eval_on, o.clip_frames, o.frame_stride, 16, &dev)?;
    tok_checkpoint::write_eval(&args.out, &report)?;
    eprintln!(
        "checkpoint: {} (step {}); held-out PSNR {:.2} dB on {} frames, mean-frame baseline {:.2} dB",
        args.out.display(),
        trainer.step,
        report.psnr_db,
        report.frames,
        report.baseline_psnr_db
    );
    eprintln!("{}", where_it_matters(&report));
    Ok(())
}

/// The moving-pixel and cube figures of a report, in one line.
fn where_it_matters(r: &EvalReport) -> String {
    let db = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2} dB"));
    let pct = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.0} %", 100.0 * v));
    format!(
        "moving pixels ({} of them): PSNR {} (mean frame {}); cube pixels kept {} of {:.1} per frame",
        pct(r.moving_fraction),
        db(r.moving_psnr_db),
        db(r.baseline_moving_psnr_db),
        pct(r.cube_kept),
        r.cube_pixels_per_frame.unwrap_or(0.0)
    )
}

fn eval(
    checkpoint: &Path,
    dataset: &Path,
    episodes: Option<&str>,
    camera: Option<&str>,
    frame_size: Option<(usize, usize)>,
    max_clips: usize,
) -> anyhow::Result<EvalReport> {
    let dev = device();
    let tok = tok_checkpoint::load(checkpoint, &dev)?;
    foresight_data::video::preload()?;
    let source = open_dataset(dataset)?;
    let trained = read_held_out(checkpoint);
    // The size it was trained at is the tokenizer's, whatever the dataset;
    // the held-out episodes and camera only name episodes of its own.
    let trained_size = trained.as_ref().and_then(|h| h.frame_size);
    let held = trained.filter(|h| Path::new(&h.dataset).canonicalize().ok() == dataset.canonicalize().ok());
    let indices: Vec<usize> = match (episodes, &held) {
        (Some(list), _) => list
            .split(',')
            .filter(|s| !s.trim().is_empty())
            .map(|s| s.trim().parse::<usize>().with_context(|| format!("--episodes: `{s}` is not an index")))
            .collect::<anyhow::Result<_>>()?,
        (None, Some(h)) if !h.episodes.is_empty() => h.episodes.clone(),
        _ => (0..source.episodes()).collect(),
    };
    let camera = match (camera, &held) {
        (Some(c), _) => c.to_string(),
        (None, Some(h)) => h.camera.clone(),
        (None, None) => pick_camera(source.as_ref(), None, dataset)?,
    };
    let mut eps = Vec::new();
    for i in indices {
        if i >= source.episodes() {
            bail!("{}: no episode {i} (it has {})", dataset.display(), source.episodes());
        }
        let size = frame_size.or(trained_size);
        eps.push(load_frames(source.as_ref(), i, &camera, size)?);
    }
    Ok(evaluate(&tok, &eps, 9, 5, max_clips, &dev)?)
}

/// The token cache `foresight train --tokens` reads: per frame t the codes of
/// the future latents of frames t, t+stride, … t+predict_frames (at the
/// policy's image size), patchified, and which latents are inside the episode.
fn encode_dataset(tok: &VideoTokenizer, dataset: &Path, out: &Path, policy: &PolicyConfig) -> anyhow::Result<()> {
    let dev = device();
    foresight_data::video::preload()?;
    let source = open_dataset(dataset)?;
    let v = &policy.video;
    let tc = &tok.config;
    check_compatible(tok, policy).map_err(|e| anyhow::anyhow!("{e}"))?;
    let (h, w) = policy.video_size();
    let clip_frames = 1 + v.predict_frames / v.frame_stride;
    let latents = policy.latent_frames();
    let grid = policy.patch_grid();
    std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
    let camera = pick_camera(source.as_ref(), Some(&policy.video_camera), dataset)
        .or_else(|_| pick_camera(source.as_ref(), None, dataset))?;
    let started = Instant::now();
    let mut total = 0;
    for index in 0..source.episodes() {
        let frames = load_frames(source.as_ref(), index, &camera, Some((h, w)))?.frames;
        let len = frames.len();
        let mut codes = Vec::with_capacity(len);
        let mut valid = Vec::with_capacity(len * latents);
        for batch_start in (0..len).step_by(16) {
            let mut clips = Vec::new();
            for t in batch_start..(batch_start + 16).min(len) {
                let (idx, ok) = clip_indices(t, len, tc, clip_frames, v.frame_stride);
                let refs: Vec<&[u8]> = idx.iter().map(|&i| frames[i].as_slice()).collect();
                clips.push(frames_to_tensor(&refs, h, w, &dev)?);
                valid.extend(ok[1..].iter().map(|&b| if b { 1f32 } else { 0.0 }));
            }
            let encoded = tok.encode(&Tensor::cat(&clips, 0)?)?;
            for b in 0..encoded.dim(0)? {
                codes.push(future_tokens(&encoded.narrow(0, b, 1)?, v.patch)?);
            }
        }
        let codes = Tensor::stack(&codes, 0)?;
        debug_assert_eq!(codes.dims(), &[len, latents * grid.0 * grid.1, policy.token_dim()]);
        let valid = Tensor::from_vec(valid, (len, latents), &Device::Cpu)?.to_dtype(DType::U8)?;
        let tensors =
            HashMap::from([("codes".to_string(), codes.to_device(&Device::Cpu)?), ("valid".to_string(), valid)]);
        foresight_core::weights::write_tensors(&tensors, &out.join(format!("episode_{index:06}.safetensors")))?;
        total += len;
        eprintln!("episode {index}: {len} frames encoded");
    }
    eprintln!(
        "token cache: {} ({} episodes, {total} frames at {h}×{w}, {:.1} s)",
        out.display(),
        source.episodes(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// One clip's codes, its frames resized first to `size` (the size the
/// tokenizer was trained at) when given.
fn encode_clip(
    tok: &VideoTokenizer,
    clip: &Path,
    out: &Path,
    frames: Option<usize>,
    size: Option<(usize, usize)>,
) -> anyhow::Result<()> {
    let dev = device();
    foresight_data::video::preload()?;
    let (decoded, _) = foresight_data::video::decode(clip, 0.0, f64::INFINITY)?;
    let probe = foresight_data::video::probe(clip)?;
    let c = &tok.config;
    let t = c.temporal_compression;
    let fit = decoded.len().saturating_sub(1) / t * t + 1;
    let n = frames.unwrap_or(fit);
    if decoded.is_empty() || n > decoded.len() || c.latent_frames(n).is_none() {
        bail!("{}: has {} frames; the tokenizer takes 1 + {t}·k of them", clip.display(), decoded.len());
    }
    let (vh, vw) = (probe.height as usize, probe.width as usize);
    let (h, w) = size.unwrap_or((vh, vw));
    let s = c.spatial_compression;
    let (ch, cw) = (h / s * s, w / s * s);
    let cropped: Vec<Vec<u8>> =
        decoded[..n].iter().map(|f| crop_rgb(&resize_rgb(f, vh, vw, h, w), w, ch, cw)).collect();
    let refs: Vec<&[u8]> = cropped.iter().map(|f| f.as_slice()).collect();
    let codes = tok.encode(&frames_to_tensor(&refs, ch, cw, &dev)?)?.squeeze(0)?;
    let flat = codes.permute((0, 2, 3, 1))?.flatten_all()?.to_vec1::<f32>()?;
    let (lt, _, lh, lw) = codes.dims4()?;
    let indices = Tensor::from_vec(tok.fsq.codes_to_indices(&flat), (lt, lh, lw), &Device::Cpu)?;
    let tensors =
        HashMap::from([("codes".to_string(), codes.to_device(&Device::Cpu)?), ("indices".to_string(), indices)]);
    foresight_core::weights::write_tensors(&tensors, out)?;
    eprintln!("{}: {n} frames of {ch}×{cw} → {lt} latent frames of {lh}×{lw} → {}", clip.display(), out.display());
    Ok(())
}

fn crop_rgb(frame: &[u8], width: usize, h: usize, w: usize) -> Vec<u8> {
    (0..h).flat_map(|y| frame[y * width * 3..(y * width + w) * 3].iter().copied()).collect()
}

fn decode_clip(tok: &VideoTokenizer, codes_path: &Path, out: &Path, fps: u32) -> anyhow::Result<()> {
    let dev = device();
    let t = candle_core::safetensors::load(codes_path, &dev).with_context(|| format!("{}", codes_path.display()))?;
    let codes = match (t.get("codes"), t.get("indices")) {
        (Some(c), _) => c.to_dtype(DType::F32)?,
        (None, Some(i)) => {
            let (lt, lh, lw) = i.dims3()?;
            let v = tok.fsq.indices_to_codes(&i.flatten_all()?.to_vec1::<u32>()?);
            Tensor::from_vec(v, (lt, lh, lw, tok.fsq.dim()), &dev)?.permute((0, 3, 1, 2))?
        }
        _ => bail!("{}: neither `codes` nor `indices`", codes_path.display()),
    };
    if codes.rank() != 4 || codes.dim(1)? != tok.fsq.dim() {
        bail!(
            "{}: tensor `codes` is {:?}; the tokenizer decodes [latent frames, {}, h, w]",
            codes_path.display(),
            codes.dims(),
            tok.fsq.dim()
        );
    }
    let frames = tok.decode(&tok.fsq.snap(&codes, 1)?.unsqueeze(0)?)?.squeeze(0)?;
    let (n, _, h, w) = frames.dims4()?;
    foresight_data::video::preload()?;
    let mut enc = foresight_data::video::VideoEncoder::create(
        out,
        w as u32,
        h as u32,
        fps,
        &foresight_data::video::VideoSettings { crf: 18, ..Default::default() },
    )?;
    for (i, f) in tensor_to_frames(&frames)?.iter().enumerate() {
        enc.add(f, i as f64 / fps as f64)?;
    }
    enc.finish()?;
    eprintln!("{}: {n} frames of {h}×{w} → {}", codes_path.display(), out.display());
    Ok(())
}
