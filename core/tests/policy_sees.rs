//! The policy learns where an object is from the image alone: the joint
//! state is the same in every episode, and only a red square's place in the
//! frame says which chunk to act. A policy that ignored its image could do
//! no better than the mean chunk.

use candle_core::{Device, Tensor};
use foresight_core::policy::preprocess::shifted_chw;
use foresight_core::policy::train::{Trainer, TrainingEpisode};
use foresight_core::policy::{BackboneNorm, Noise, NormStats, Observation, PolicyConfig};

const SQUARE: usize = 8;

/// A black frame with a red square whose top-left corner is at (row, column).
fn frame(c: &PolicyConfig, row: usize, col: usize) -> Vec<u8> {
    let mut rgb = vec![0u8; c.image_height * c.image_width * 3];
    for y in row..row + SQUARE {
        for x in col..col + SQUARE {
            rgb[(y * c.image_width + x) * 3] = 220;
        }
    }
    rgb
}

/// Corners of the square in each episode and the action each one asks for
/// (left arm: which column, right arm: which row).
fn scenes(c: &PolicyConfig) -> Vec<((usize, usize), [f32; 2])> {
    let (h, w) = (c.image_height, c.image_width);
    let rows = [(h / 5, -0.5), (3 * h / 5, 0.5)];
    let cols = [(w / 6, -0.5), (2 * w / 3, 0.5)];
    rows.iter().flat_map(|&(r, ar)| cols.iter().map(move |&(col, ac)| ((r, col), [ac, ar]))).collect()
}

fn episode(c: &PolicyConfig, (row, col): (usize, usize), target: [f32; 2]) -> TrainingEpisode {
    let frames = c.chunk;
    let half = c.action_dim / 2;
    let action: Vec<f32> = (0..c.action_dim).map(|j| if j < half { target[0] } else { target[1] }).collect();
    TrainingEpisode {
        states: vec![vec![0.0; c.state_dim]; frames],
        actions: vec![action; frames],
        images: vec![vec![frame(c, row, col); frames]],
        tokens: None,
    }
}

#[test]
fn a_policy_learns_an_objects_place_from_the_image_alone() {
    let mut c = PolicyConfig::preset("tiny").unwrap();
    c.backbone_norm = BackboneNorm::GroupNorm;
    c.train.token_loss_weight = 0.0;
    c.train.shift_pad = (0, 0);
    c.train.steps = 150;
    let scenes = scenes(&c);
    let episodes: Vec<TrainingEpisode> = scenes.iter().map(|&(at, target)| episode(&c, at, target)).collect();
    let mut stats = NormStats::from_rows(
        episodes.iter().flat_map(|e| e.states.iter().map(|r| r.as_slice())),
        episodes.iter().flat_map(|e| e.actions.iter().map(|r| r.as_slice())),
    )
    .unwrap();
    // Actions span [-0.5, 0.5]; a margin keeps the targets inside the sampler's clip.
    stats.action_min = vec![-1.0; c.action_dim];
    stats.action_max = vec![1.0; c.action_dim];
    let mut trainer = Trainer::new(c.clone(), stats, &Device::Cpu, 11).unwrap();
    for _ in 0..c.train.steps {
        let batch = trainer.sample_batch(&episodes).unwrap();
        trainer.train_step(&batch).unwrap();
    }

    let policy = trainer.policy().unwrap();
    let n = scenes.len();
    let mut images = Vec::new();
    for &((row, col), _) in &scenes {
        shifted_chw(&frame(&c, row, col), c.image_height, c.image_width, 0, 0, &mut images);
    }
    let dev = Device::Cpu;
    let obs = Observation {
        images: Tensor::from_vec(images, (n, 1, 3, c.image_height, c.image_width), &dev).unwrap(),
        qpos: Tensor::zeros((n, c.state_dim), candle_core::DType::F32, &dev).unwrap(),
    };
    // The same noise for every scene: what differs between the chunks comes from the image.
    let one: Vec<f32> = (0..c.chunk * c.action_dim).map(|i| (i as f32 * 0.61).sin()).collect();
    let all: Vec<f32> = (0..n).flat_map(|_| one.iter().copied()).collect();
    let noise = Noise { actions: Some(Tensor::from_vec(all, (n, c.chunk, c.action_dim), &dev).unwrap()), tokens: None };
    let predicted = policy.predict(&obs, &noise).unwrap().actions.to_vec3::<f32>().unwrap();
    let half = c.action_dim / 2;
    let mut error = 0f32;
    for (chunk, (_, target)) in predicted.iter().zip(&scenes) {
        for row in chunk {
            for (j, v) in row.iter().enumerate() {
                error += (v - target[usize::from(j >= half)]).abs();
            }
        }
    }
    let error = error / (n * c.chunk * c.action_dim) as f32;
    // The mean chunk (0 everywhere) is 0.5 off in every entry.
    assert!(error < 0.15, "mean error {error:.3} against 0.5 for a policy blind to the image");
}
