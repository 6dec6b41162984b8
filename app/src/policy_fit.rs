//! `foresight policy fit`: how closely a checkpoint's chunks follow a
//! dataset's actions, offline, beside a policy that cannot see.
//!
//! At a given frame of every episode the checkpoint predicts its chunk from
//! that frame's image and state; the error is the mean absolute difference
//! from the recorded actions that followed (radians, per arm). The blind
//! baseline is the mean over episodes of those recorded chunks: what a policy
//! that ignores the observation would do best. At frame 0 of a scripted
//! dataset every episode starts from the same pose, so only the image tells
//! the episodes apart: a checkpoint no better than the blind baseline there
//! does not see where the object is.
//!
//! The spread is how far each episode's predicted chunk is from the mean of
//! the predicted chunks: how much the prediction changes with the scene. With
//! the same sampler noise for every episode, a policy blind to its
//! observation has spread 0 at frame 0; the recorded chunks' own spread is
//! the blind baseline's error. `--without-state` asks what the image alone
//! tells the policy: in closed loop a policy blind to the object drives the
//! arm the same way in every scene, so its state carries no more news of the
//! object than the image gave it.

use std::path::PathBuf;

use anyhow::{bail, Context};
use candle_core::Tensor;
use clap::Args;
use foresight_core::policy::{Noise, Observation, Policy};
use serde::Serialize;

use crate::nodes::policy::device;
use crate::policy_tools::push_episode_images;

#[derive(Args)]
pub struct FitArgs {
    /// The policy checkpoint directory.
    #[arg(long)]
    checkpoint: PathBuf,
    /// A LeRobotDataset v3.0 directory or a directory of ACT/ALOHA HDF5 episodes.
    #[arg(long)]
    dataset: PathBuf,
    /// Frames (within each episode) at which to predict.
    #[arg(long, value_delimiter = ',', default_value = "0,50,100,200")]
    frames: Vec<usize>,
    /// The first N episodes only (default: all).
    #[arg(long)]
    episodes: Option<usize>,
    /// Seed of the sampler's initial noise (the same for every episode).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Predict from the image alone: every frame's joint state replaced by
    /// the checkpoint's mean state (as `train.state_dropout` trains it).
    #[arg(long)]
    without_state: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// One episode's chunk at a frame: (predicted, recorded), rows × action dims.
type ChunkPair = (Vec<Vec<f32>>, Vec<Vec<f32>>);

/// One frame's figures, mean absolute errors in action units (radians for
/// joints), left arm then right arm (the first and second half of the action).
#[derive(Debug, Serialize)]
pub struct FitRow {
    pub frame: usize,
    pub episodes: usize,
    pub policy: [f64; 2],
    pub blind: [f64; 2],
    /// Mean |predicted − mean predicted chunk|: how much the prediction varies between episodes.
    pub spread: [f64; 2],
    /// The same per action dimension.
    pub policy_per_dim: Vec<f64>,
    pub blind_per_dim: Vec<f64>,
}

pub fn run(args: &FitArgs) -> anyhow::Result<()> {
    let dev = device();
    let policy = Policy::load(&args.checkpoint, &dev)?;
    let c = policy.config.clone();
    let source = crate::policy_tools::open_dataset(&args.dataset)?;
    foresight_data::video::preload()?;
    let n = args.episodes.unwrap_or(usize::MAX).min(source.episodes());
    let progress = std::io::IsTerminal::is_terminal(&std::io::stderr());
    // Per frame: every episode's (predicted, recorded) chunk, padded rows dropped.
    let mut chunks: Vec<Vec<ChunkPair>> = vec![Vec::new(); args.frames.len()];
    for index in 0..n {
        let ep = source.episode(index, true)?;
        let mut images = Vec::new();
        let mut qpos = Vec::new();
        let mut used = Vec::new();
        for (slot, &t) in args.frames.iter().enumerate() {
            if t >= ep.len() {
                continue;
            }
            push_episode_images(&c, &ep, t, &mut images).with_context(|| format!("{}", args.dataset.display()))?;
            qpos.extend_from_slice(if args.without_state { &policy.stats.qpos_mean } else { &ep.states[t] });
            used.push((slot, t));
        }
        if used.is_empty() {
            continue;
        }
        let b = used.len();
        let obs = Observation {
            images: Tensor::from_vec(images, (b, c.cameras.len(), 3, c.image_height, c.image_width), &dev)?,
            qpos: Tensor::from_vec(qpos, (b, c.state_dim), &dev)?,
        };
        let noise = seeded_noise(args.seed, b, c.chunk, c.action_dim, &dev)?;
        let predicted = policy.predict(&obs, &noise)?.actions.to_vec3::<f32>()?;
        for ((slot, t), predicted) in used.into_iter().zip(predicted) {
            let recorded: Vec<Vec<f32>> = ep.actions.iter().skip(t).take(c.chunk).cloned().collect();
            let predicted: Vec<Vec<f32>> = predicted.into_iter().take(recorded.len()).collect();
            chunks[slot].push((predicted, recorded));
        }
        if progress {
            eprint!("\repisode {}/{n}", index + 1);
        }
    }
    if progress {
        eprintln!();
    }
    let rows: Vec<FitRow> =
        args.frames.iter().zip(&chunks).filter(|(_, c)| !c.is_empty()).map(|(&f, c)| fit_row(f, c)).collect();
    if rows.is_empty() {
        bail!("{}: no episode reaches any of the frames {:?}", args.dataset.display(), args.frames);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!("mean |predicted − recorded| over each chunk, action units (rad), left / right arm");
    println!("{:>6} {:>9} {:>17} {:>17} {:>17}", "frame", "episodes", "policy", "blind (mean chunk)", "policy spread");
    for r in &rows {
        println!(
            "{:>6} {:>9} {:>8.4} / {:<7.4} {:>8.4} / {:<7.4} {:>8.4} / {:<7.4}",
            r.frame, r.episodes, r.policy[0], r.policy[1], r.blind[0], r.blind[1], r.spread[0], r.spread[1]
        );
    }
    println!("(the recorded chunks spread as far as the blind baseline is off; a policy that sees the scene spreads as they do)");
    Ok(())
}

/// The errors at one frame: the policy's, and the mean recorded chunk's.
fn fit_row(frame: usize, chunks: &[ChunkPair]) -> FitRow {
    let dim = chunks[0].1[0].len();
    // The mean recorded and predicted actions at each step of the chunk.
    let mean_recorded = mean_chunk(chunks.iter().map(|(_, r)| r.as_slice()), dim);
    let mean_predicted = mean_chunk(chunks.iter().map(|(p, r)| &p[..r.len()]), dim);
    let half = dim / 2;
    let (mut policy_per_dim, mut blind_per_dim, mut spread, mut cells) =
        (vec![0f64; dim], vec![0f64; dim], vec![0f64; dim], 0usize);
    for (predicted, recorded) in chunks {
        for (k, (p, r)) in predicted.iter().zip(recorded).enumerate() {
            for j in 0..dim {
                policy_per_dim[j] += (p[j] - r[j]).abs() as f64;
                blind_per_dim[j] += (mean_recorded[k][j] - r[j] as f64).abs();
                spread[j] += (mean_predicted[k][j] - p[j] as f64).abs();
            }
            cells += 1;
        }
    }
    for v in [&mut policy_per_dim, &mut blind_per_dim, &mut spread] {
        v.iter_mut().for_each(|v| *v /= cells.max(1) as f64);
    }
    let arms =
        |v: &[f64]| [v[..half].iter().sum::<f64>() / half as f64, v[half..].iter().sum::<f64>() / (dim - half) as f64];
    FitRow {
        frame,
        episodes: chunks.len(),
        policy: arms(&policy_per_dim),
        blind: arms(&blind_per_dim),
        spread: arms(&spread),
        policy_per_dim,
        blind_per_dim,
    }
}

/// The mean action at each step of the chunk, over the chunks that reach it.
fn mean_chunk<'a>(chunks: impl Iterator<Item = &'a [Vec<f32>]>, dim: usize) -> Vec<Vec<f64>> {
    let (mut sum, mut count) = (Vec::<Vec<f64>>::new(), Vec::<usize>::new());
    for chunk in chunks {
        for (k, a) in chunk.iter().enumerate() {
            if k == sum.len() {
                sum.push(vec![0.0; dim]);
                count.push(0);
            }
            count[k] += 1;
            sum[k].iter_mut().zip(a).for_each(|(s, v)| *s += *v as f64);
        }
    }
    for (s, n) in sum.iter_mut().zip(&count) {
        s.iter_mut().for_each(|v| *v /= *n as f64);
    }
    sum
}

/// N(0, 1) noise from `seed`, the same first rows whatever the batch.
fn seeded_noise(seed: u64, b: usize, chunk: usize, dim: usize, dev: &candle_core::Device) -> anyhow::Result<Noise> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    // Box–Muller.
    let mut normal = || {
        let (u, v): (f64, f64) = (rng.random_range(f64::EPSILON..1.0), rng.random());
        ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
    };
    let one: Vec<f32> = (0..chunk * dim).map(|_| normal()).collect();
    let all: Vec<f32> = (0..b).flat_map(|_| one.iter().copied()).collect();
    let actions = Tensor::from_vec(all, (b, chunk, dim), dev).context("noise")?;
    Ok(Noise { actions: Some(actions), tokens: None })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_blind_baseline_is_the_error_of_the_mean_chunk() {
        // Two episodes, one step, two joints (one per arm): recorded 0 and 2.
        let chunks = vec![(vec![vec![0.0, 1.0]], vec![vec![0.0, 0.0]]), (vec![vec![2.0, 1.0]], vec![vec![2.0, 2.0]])];
        let r = fit_row(0, &chunks);
        assert_eq!(r.episodes, 2);
        // Left arm: exact; right arm: always 1 off. The mean (1, 1) is 1 off on both.
        assert_eq!(r.policy, [0.0, 1.0]);
        assert_eq!(r.blind, [1.0, 1.0]);
        // Predicted 0 and 2 on the left (1 from their mean), 1 and 1 on the right.
        assert_eq!(r.spread, [1.0, 0.0]);
    }
}
