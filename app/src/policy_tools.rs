//! `foresight train` and `foresight policy predict`: the policy's command line
//! (`policy fit` is in `policy_fit.rs`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{DType, Tensor};
use clap::{Args, Subcommand};
use foresight_core::policy::checkpoint::{self, TrainingData};
use foresight_core::policy::preprocess::{resize_rgb, shifted_chw};
use foresight_core::policy::train::{EpisodeTokens, Trainer, TrainingEpisode};
use foresight_core::policy::{Noise, NormStats, Observation, Policy, PolicyConfig};
use foresight_data::EpisodeSource;

use crate::nodes::policy::device;

#[derive(Args)]
pub struct TrainArgs {
    /// A LeRobotDataset v3.0 directory or a directory of ACT/ALOHA HDF5 episodes.
    #[arg(long)]
    pub dataset: PathBuf,
    /// One of aloha, robotwin, real, tiny.
    #[arg(long, conflicts_with = "config")]
    pub preset: Option<String>,
    /// A policy configuration (JSON, as in a checkpoint's config.json).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Checkpoint directory (written every `train.checkpoint_every` steps and at the end).
    #[arg(long)]
    pub out: PathBuf,
    /// Total optimiser steps, which the learning-rate schedule spans
    /// (default: the configuration's).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Stop (with a checkpoint) at this step, before --steps: training in
    /// rounds (evaluate, then `--resume`) keeps one schedule over all of them.
    #[arg(long)]
    pub until: Option<usize>,
    /// Continue from the checkpoint in --out.
    #[arg(long)]
    pub resume: bool,
    /// Continue from this checkpoint's weights and step with fresh optimiser
    /// moments, into --out: for a run whose checkpoint was lost but whose
    /// result was kept (a shipped policy holds weights only).
    #[arg(long, value_name = "CHECKPOINT", conflicts_with_all = ["resume", "config", "preset"])]
    pub init: Option<PathBuf>,
    /// Video-token cache (from `foresight tokenizer encode`): one
    /// `episode_NNNNNN.safetensors` per episode. Without it the token loss is off.
    #[arg(long)]
    pub tokens: Option<PathBuf>,
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Cameras the policy sees (default: the configuration's).
    #[arg(long = "camera")]
    pub cameras: Vec<String>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Subcommand)]
pub enum PolicyCommand {
    /// Run a checkpoint on observations from a safetensors file.
    Predict {
        #[arg(long)]
        checkpoint: PathBuf,
        /// `image` (B×cameras×3×H×W in [0,1]), `qpos` (B×dim), optional `noise`, `token_noise`.
        #[arg(long)]
        input: PathBuf,
        /// Receives `actions`, `actions_normalized` and, with --imagine, `tokens`.
        #[arg(long)]
        output: PathBuf,
        /// Denoise the future video tokens jointly with the actions.
        #[arg(long)]
        imagine: bool,
    },
    /// How closely its chunks follow a dataset's recorded actions, beside a
    /// policy that ignores the observation (the mean chunk).
    Fit(crate::policy_fit::FitArgs),
}

pub fn predict(checkpoint: &Path, input: &Path, output: &Path, imagine: bool) -> anyhow::Result<()> {
    let dev = device();
    let policy = Policy::load(checkpoint, &dev)?;
    let c = &policy.config;
    let inputs = candle_core::safetensors::load(input, &dev).with_context(|| format!("{}", input.display()))?;
    let get = |name: &str| -> anyhow::Result<Tensor> {
        let t = inputs.get(name).with_context(|| format!("{}: no tensor `{name}`", input.display()))?;
        Ok(t.to_dtype(DType::F32)?)
    };
    let image = get("image")?;
    let qpos = get("qpos")?;
    let shape_err = |name: &str, got: &[usize], want: String| {
        anyhow::anyhow!("{}: tensor `{name}` is {got:?}, the checkpoint needs {want}", input.display())
    };
    let b = qpos.dim(0).unwrap_or(0);
    let want_image = [b, c.cameras.len(), 3, c.image_height, c.image_width];
    if image.dims() != want_image {
        return Err(shape_err("image", image.dims(), format!("{want_image:?} (B×cameras×3×H×W)")));
    }
    if qpos.dims() != [b, c.state_dim] {
        return Err(shape_err("qpos", qpos.dims(), format!("[{b}, {}]", c.state_dim)));
    }
    let mut noise = Noise::default();
    if let Some(n) = inputs.get("noise") {
        let want = [b, c.chunk, c.action_dim];
        if n.dims() != want {
            return Err(shape_err("noise", n.dims(), format!("{want:?}")));
        }
        noise.actions = Some(n.to_dtype(DType::F32)?);
    }
    if let Some(n) = inputs.get("token_noise") {
        let want = [b, c.video_tokens(), c.token_dim()];
        if n.dims() != want {
            return Err(shape_err("token_noise", n.dims(), format!("{want:?}")));
        }
        noise.tokens = Some(n.to_dtype(DType::F32)?);
    }
    let obs = Observation { images: image, qpos };
    let started = Instant::now();
    let p = if imagine { policy.imagine(&obs, &noise)? } else { policy.predict(&obs, &noise)? };
    let mut out = HashMap::new();
    out.insert("actions".to_string(), p.actions);
    out.insert("actions_normalized".to_string(), p.actions_normalized);
    if let Some(t) = p.tokens {
        out.insert("tokens".to_string(), t);
    }
    candle_core::safetensors::save(&out, output).with_context(|| format!("{}", output.display()))?;
    eprintln!("wrote {} ({:.0} ms)", output.display(), started.elapsed().as_secs_f64() * 1e3);
    Ok(())
}

/// Appends the policy's input for frame `t` of a recorded episode: each of
/// the config's cameras resized to its size, as CHW floats in [0, 1] with no
/// shift (as the policy node feeds it).
pub(crate) fn push_episode_images(
    c: &PolicyConfig,
    e: &foresight_data::Episode,
    t: usize,
    out: &mut Vec<f32>,
) -> anyhow::Result<()> {
    for name in &c.cameras {
        let Some(cam) = e.images.iter().find(|cam| &cam.camera == name) else {
            let have: Vec<&str> = e.images.iter().map(|c| c.camera.as_str()).collect();
            bail!("episode {} has no camera `{name}` (it has: {})", e.index, have.join(", "));
        };
        let frame = resize_rgb(&cam.frames[t], cam.height as usize, cam.width as usize, c.image_height, c.image_width);
        shifted_chw(&frame, c.image_height, c.image_width, 0, 0, out);
    }
    Ok(())
}

pub(crate) fn open_dataset(dir: &Path) -> anyhow::Result<Box<dyn EpisodeSource>> {
    if dir.join("meta").join("info.json").exists() {
        return Ok(Box::new(foresight_data::v3::Dataset::open(dir)?));
    }
    let has_hdf5 = std::fs::read_dir(dir)
        .with_context(|| format!("--dataset {}", dir.display()))?
        .filter_map(|e| e.ok())
        .any(|e| e.path().extension().is_some_and(|x| x == "hdf5"));
    if has_hdf5 {
        return Ok(Box::new(foresight_data::hdf5::ActEpisodes::open(dir, 50, "")?));
    }
    bail!("{}: neither a LeRobotDataset v3.0 (meta/info.json) nor a directory of .hdf5 episodes", dir.display())
}

fn read_config(args: &TrainArgs) -> anyhow::Result<PolicyConfig> {
    let mut config = match (&args.preset, &args.config) {
        (Some(name), None) => PolicyConfig::preset(name)
            .with_context(|| format!("unknown preset `{name}` (known: {})", PolicyConfig::PRESETS.join(", ")))?,
        (None, Some(path)) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
            serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?
        }
        _ => bail!("give --preset NAME or --config FILE"),
    };
    if !args.cameras.is_empty() {
        config.cameras = args.cameras.clone();
        config.video_camera = args.cameras[0].clone();
    }
    if let Some(n) = args.steps {
        config.train.steps = n;
    }
    if let Some(b) = args.batch_size {
        config.train.batch_size = b;
    }
    Ok(config)
}

/// Every episode in memory, images resized to the policy's resolution.
fn load_episodes(
    source: &dyn EpisodeSource,
    config: &mut PolicyConfig,
    tokens: Option<&Path>,
    dataset: &Path,
) -> anyhow::Result<(Vec<TrainingEpisode>, TrainingData)> {
    let (mut out, mut seeds) = (Vec::new(), Vec::new());
    for index in 0..source.episodes() {
        let ep = source.episode(index, true)?;
        if ep.is_empty() {
            continue;
        }
        let (state_dim, action_dim) = (ep.states[0].len(), ep.actions[0].len());
        if out.is_empty() && (state_dim != config.state_dim || action_dim != config.action_dim) {
            tracing::info!(
                "the dataset has {state_dim}-D states and {action_dim}-D actions; the {} preset's {}/{} follow it",
                config.preset,
                config.state_dim,
                config.action_dim
            );
            config.state_dim = state_dim;
            config.action_dim = action_dim;
        }
        if state_dim != config.state_dim || action_dim != config.action_dim {
            bail!(
                "{}: episode {index} has {state_dim}-D states and {action_dim}-D actions, unlike episode 0",
                dataset.display()
            );
        }
        let mut images = Vec::new();
        for name in &config.cameras {
            let Some(cam) = ep.images.iter().find(|c| &c.camera == name) else {
                let have: Vec<&str> = ep.images.iter().map(|c| c.camera.as_str()).collect();
                bail!(
                    "{}: episode {index} has no camera `{name}` (it has: {}); pick with --camera",
                    dataset.display(),
                    have.join(", ")
                );
            };
            let (h, w) = (cam.height as usize, cam.width as usize);
            images.push(
                cam.frames.iter().map(|f| resize_rgb(f, h, w, config.image_height, config.image_width)).collect(),
            );
        }
        let tokens = match tokens {
            Some(dir) => Some(read_token_cache(dir, ep.index, ep.len(), config)?),
            None => None,
        };
        seeds.extend(ep.sim_seed);
        out.push(TrainingEpisode { states: ep.states, actions: ep.actions, images, tokens });
    }
    if out.is_empty() {
        bail!("{}: no episodes with frames", dataset.display());
    }
    let data = TrainingData { dataset: dataset.display().to_string(), episodes: out.len(), sim_seeds: seeds };
    Ok((out, data))
}

/// `episode_NNNNNN.safetensors`: `codes` (frames × video tokens × token dim)
/// and `valid` (frames × latent frames, 0/1).
fn read_token_cache(dir: &Path, index: usize, frames: usize, c: &PolicyConfig) -> anyhow::Result<EpisodeTokens> {
    let path = dir.join(format!("episode_{index:06}.safetensors"));
    let t = candle_core::safetensors::load(&path, &candle_core::Device::Cpu)
        .with_context(|| format!("{}", path.display()))?;
    let codes = t.get("codes").with_context(|| format!("{}: no tensor `codes`", path.display()))?;
    let valid = t.get("valid").with_context(|| format!("{}: no tensor `valid`", path.display()))?;
    let want = [frames, c.video_tokens(), c.token_dim()];
    if codes.dims() != want {
        bail!("{}: tensor `codes` is {:?}, the policy needs {want:?}", path.display(), codes.dims());
    }
    if valid.dims() != [frames, c.latent_frames()] {
        bail!(
            "{}: tensor `valid` is {:?}, the policy needs [{frames}, {}]",
            path.display(),
            valid.dims(),
            c.latent_frames()
        );
    }
    let codes = codes.to_dtype(DType::F32)?.reshape((frames, ()))?.to_vec2::<f32>()?;
    let valid = valid.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    Ok(EpisodeTokens { codes, valid: valid.into_iter().map(|r| r.into_iter().map(|v| v > 0.5).collect()).collect() })
}

fn token_stats(episodes: &[TrainingEpisode], dim: usize) -> Option<(Vec<f32>, Vec<f32>)> {
    let mut lo = vec![f32::INFINITY; dim];
    let mut hi = vec![f32::NEG_INFINITY; dim];
    for e in episodes {
        for row in &e.tokens.as_ref()?.codes {
            for (i, v) in row.iter().enumerate() {
                lo[i % dim] = lo[i % dim].min(*v);
                hi[i % dim] = hi[i % dim].max(*v);
            }
        }
    }
    Some((lo, hi))
}

pub fn train(args: &TrainArgs) -> anyhow::Result<()> {
    let dev = device();
    let source = open_dataset(&args.dataset)?;
    foresight_data::video::preload()?;
    let (trainer, episodes, data) = if args.resume || args.init.is_some() {
        let mut trainer = match &args.init {
            Some(dir) => Trainer::warm_start(dir, &dev)?,
            None => Trainer::resume(&args.out, &dev)?,
        };
        let from = args.init.as_deref().unwrap_or(&args.out);
        if let Some(n) = args.steps {
            trainer.config.train.steps = n;
        }
        let uses_tokens = trainer.config.train.token_loss_weight > 0.0;
        if uses_tokens && args.tokens.is_none() {
            bail!("{}: this run predicts video tokens; continue it with --tokens DIR", from.display());
        }
        let mut config = trainer.config.clone();
        let tokens = if uses_tokens { args.tokens.as_deref() } else { None };
        let (episodes, data) = load_episodes(source.as_ref(), &mut config, tokens, &args.dataset)?;
        if (config.state_dim, config.action_dim) != (trainer.config.state_dim, trainer.config.action_dim) {
            bail!("{}: the dataset's state/action sizes differ from the checkpoint's", args.dataset.display());
        }
        (trainer, episodes, data)
    } else {
        let mut config = read_config(args)?;
        if args.tokens.is_none() && config.train.token_loss_weight > 0.0 {
            tracing::warn!("no --tokens cache: training without video prediction (train.token_loss_weight = 0)");
            config.train.token_loss_weight = 0.0;
        }
        let tokens = if config.train.token_loss_weight > 0.0 { args.tokens.as_deref() } else { None };
        // The dataset may change the state/action sizes: load first, build after.
        let (episodes, data) = load_episodes(source.as_ref(), &mut config, tokens, &args.dataset)?;
        (new_trainer(config, &episodes, &dev, args.seed)?, episodes, data)
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    checkpoint::write_json(&data, &args.out.join(checkpoint::TRAINING_DATA))?;
    run_training(trainer, &episodes, args)
}

fn new_trainer(
    config: PolicyConfig,
    episodes: &[TrainingEpisode],
    dev: &candle_core::Device,
    seed: u64,
) -> anyhow::Result<Trainer> {
    config.validate().map_err(|e| anyhow::anyhow!("policy config: {e}"))?;
    let mut stats = NormStats::from_rows(
        episodes.iter().flat_map(|e| e.states.iter().map(|r| r.as_slice())),
        episodes.iter().flat_map(|e| e.actions.iter().map(|r| r.as_slice())),
    )
    .context("the dataset has no frames")?;
    if let Some((lo, hi)) = token_stats(episodes, config.token_dim()) {
        stats.token_min = Some(lo);
        stats.token_max = Some(hi);
    }
    Ok(Trainer::new(config, stats, dev, seed)?)
}

fn run_training(mut trainer: Trainer, episodes: &[TrainingEpisode], args: &TrainArgs) -> anyhow::Result<()> {
    let total = trainer.config.train.steps;
    let stop = args.until.map_or(total, |u| u.min(total));
    let every = trainer.config.train.checkpoint_every.max(1);
    let frames: usize = episodes.iter().map(|e| e.len()).sum();
    tracing::info!(
        "training {} ({:.1} M parameters) on {} episodes / {frames} frames: steps {}→{stop} of {total}, batch {}, into {}",
        trainer.config.preset,
        trainer.parameter_count() as f64 / 1e6,
        episodes.len(),
        trainer.step,
        trainer.config.train.batch_size,
        args.out.display()
    );
    let bar = training_bar(total, trainer.step);
    let started = Instant::now();
    let first = trainer.step;
    let mut last = None;
    while trainer.step < stop {
        let batch = trainer.sample_batch(episodes)?;
        let r = trainer.train_step(&batch)?;
        let rate = (r.step - first) as f64 / started.elapsed().as_secs_f64();
        let msg = format!(
            "loss {:.4} (L1 {:.4}, tokens {:.4}) lr {:.2e} {:.2} steps/s",
            r.loss, r.action_l1, r.token_mse, r.lr, rate
        );
        bar.set_position(r.step as u64);
        bar.set_message(msg.clone());
        if bar.is_hidden() && (r.step % 10 == 0 || r.step == total) {
            eprintln!("step {}/{total}: {msg}", r.step);
        }
        last = Some(r.loss as f64);
        if r.step % every == 0 || r.step == stop {
            trainer.save(&args.out, last)?;
        }
    }
    bar.finish();
    if trainer.step == first {
        trainer.save(&args.out, last)?;
    }
    eprintln!("checkpoint: {} (step {})", args.out.display(), trainer.step);
    Ok(())
}

/// The training commands' progress bar, at `step` of `total`.
pub(crate) fn training_bar(total: usize, step: usize) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} {msg}")
            .expect("template")
            .progress_chars("=> "),
    );
    bar.set_position(step as u64);
    bar
}
