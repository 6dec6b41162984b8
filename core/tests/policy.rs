//! The policy's behaviour: shapes per preset, mask semantics, overfitting a
//! batch, checkpoints that round-trip and errors that name the tensor.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use foresight_core::policy::checkpoint::{self, CheckpointError};
use foresight_core::policy::masks;
use foresight_core::policy::model::ImaginationModel;
use foresight_core::policy::replicas::Replicas;
use foresight_core::policy::train::{Trainer, TrainingEpisode};
use foresight_core::policy::{AttentionMask, BackboneNorm, Noise, NormStats, Observation, Policy, PolicyConfig};
use foresight_core::seeded;

fn stats(c: &PolicyConfig) -> NormStats {
    NormStats {
        qpos_mean: vec![0.1; c.state_dim],
        qpos_std: vec![0.5; c.state_dim],
        action_min: vec![-1.5; c.action_dim],
        action_max: vec![2.0; c.action_dim],
        token_min: None,
        token_max: None,
    }
}

/// Weights and noise come from seeds, so that each test sees the same
/// numbers on every run (candle's own CPU random tensors are unseeded).
fn random_policy(c: &PolicyConfig) -> Policy {
    let varmap = VarMap::new();
    let model = ImaginationModel::new(c, seeded::var_builder(&varmap, 0, DType::F32, &Device::Cpu)).unwrap();
    Policy::new(model, stats(c)).unwrap()
}

/// N(0, 1) values of `shape`, drawn from `seed`.
fn normal(shape: &[usize], seed: u64) -> Tensor {
    let init = candle_nn::Init::Randn { mean: 0.0, stdev: 1.0 };
    let vb = seeded::var_builder(&VarMap::new(), seed, DType::F32, &Device::Cpu);
    vb.get_with_hints(shape, "noise", init).unwrap().detach()
}

fn observation(c: &PolicyConfig, batch: usize, seed: f64) -> Observation {
    let dev = Device::Cpu;
    let n = batch * c.cameras.len() * 3 * c.image_height * c.image_width;
    let images: Vec<f32> = (0..n).map(|i| ((i as f64 * 0.37 + seed).sin() * 0.5 + 0.5) as f32).collect();
    let qpos: Vec<f32> = (0..batch * c.state_dim).map(|i| (i as f64 * 0.1 + seed).cos() as f32).collect();
    Observation {
        images: Tensor::from_vec(images, (batch, c.cameras.len(), 3, c.image_height, c.image_width), &dev).unwrap(),
        qpos: Tensor::from_vec(qpos, (batch, c.state_dim), &dev).unwrap(),
    }
}

fn noise(c: &PolicyConfig, batch: usize) -> Noise {
    Noise {
        actions: Some(normal(&[batch, c.chunk, c.action_dim], 1)),
        tokens: Some(normal(&[batch, c.video_tokens(), c.token_dim()], 2)),
    }
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

/// `max |a − b| / max |a|`.
fn relative_diff(a: &Tensor, b: &Tensor) -> f32 {
    let scale = a.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    max_diff(a, b) / scale.max(1e-12)
}

/// A deterministic tensor of `shape` with values in [-amplitude, amplitude].
fn pattern(shape: &[usize], phase: f32, amplitude: f32) -> Tensor {
    let n: usize = shape.iter().product();
    let values: Vec<f32> = (0..n).map(|i| amplitude * (i as f32 * 0.731 + phase).sin()).collect();
    Tensor::from_vec(values, shape, &Device::Cpu).unwrap()
}

/// `Policy` freezes its model: packed weights, the positions' share of the
/// projections precomputed, the step token passed beside the memory. That
/// path must compute what the plain one does (encoder, memory keys and
/// values, decoder), with and without video queries, for per-sample steps:
/// the same up to float rounding, as a share of each output's largest value
/// (at most 4e-5 over 40 seeds; `FROZEN_SEEDS=40` runs them).
#[test]
fn the_frozen_inference_path_matches_the_plain_one() {
    let dev = Device::Cpu;
    let worst = std::env::var("FROZEN_SEEDS").ok().and_then(|s| s.parse().ok()).unwrap_or(1u64);
    for seed in 0..worst {
        for (mask, norm) in [
            (AttentionMask::Unidirectional, BackboneNorm::FrozenBatchNorm),
            (AttentionMask::Full, BackboneNorm::FrozenBatchNorm),
            (AttentionMask::Unidirectional, BackboneNorm::GroupNorm),
        ] {
            let mut c = PolicyConfig::preset("tiny").unwrap();
            c.attention = mask;
            c.backbone_norm = norm;
            let varmap = VarMap::new();
            let plain = ImaginationModel::new(&c, seeded::var_builder(&varmap, seed, DType::F32, &dev)).unwrap();
            // Layer norms start alike (1, 0); make each its own.
            let mut norms: Vec<_> = varmap
                .data()
                .lock()
                .unwrap()
                .iter()
                .filter(|(n, _)| n.contains("norm") || n.contains(".bn") || n.contains("downsample.1"))
                .map(|(n, v)| (n.clone(), v.clone()))
                .collect();
            norms.sort_by(|a, b| a.0.cmp(&b.0));
            for (i, (_, var)) in norms.iter().enumerate() {
                let t = var.as_tensor();
                var.set(&(t + pattern(t.dims(), i as f32, 0.2)).unwrap()).unwrap();
            }
            let frozen = plain.clone().freeze().unwrap();
            let obs = observation(&c, 2, 0.3);
            let encoded = plain.encode(&obs.images, &obs.qpos, false).unwrap();
            let frozen_encoded = frozen.encode(&obs.images, &obs.qpos).unwrap();
            let mut diffs = vec![("memory", relative_diff(&encoded.memory, &frozen_encoded.memory))];
            for (a, b) in encoded.cross.iter().zip(&frozen_encoded.cross) {
                diffs.push(("memory keys", relative_diff(&a.k, &b.k)));
                diffs.push(("memory values", relative_diff(&a.v, &b.v)));
            }
            let step = plain.step_token(&[37, 5]).unwrap();
            let actions = pattern(&[2, c.chunk, c.action_dim], 0.1, 1.0);
            let video = pattern(&[2, c.video_tokens(), c.token_dim()], 0.2, 1.0);
            for tokens in [None, Some(&video)] {
                let m = masks::additive(&c, tokens.is_some(), None, &dev).unwrap();
                let a = plain.denoise(&encoded, &step, &actions, tokens, m.as_ref(), false).unwrap();
                let b = frozen.denoise(&frozen_encoded, &step, &actions, tokens, m.as_ref()).unwrap();
                diffs.push(("actions", relative_diff(&a.actions, &b.actions)));
                if let (Some(x), Some(y)) = (&a.tokens, &b.tokens) {
                    diffs.push(("tokens", relative_diff(x, y)));
                }
            }
            for (what, d) in diffs {
                if worst > 1 {
                    eprintln!("seed {seed} {mask:?} {norm:?} {what}: {d:.2e}");
                }
                assert!(d < 1e-4, "seed {seed}, {mask:?}, {norm:?}: {what} differ by {d:.2e} of their largest value");
            }
        }
    }
}

#[test]
fn every_preset_has_the_papers_shapes() {
    for name in PolicyConfig::PRESETS {
        let mut c = PolicyConfig::preset(name).unwrap();
        // Fewer layers keep the full-size presets quick; the shapes do not change.
        c.encoder_layers = 1;
        c.decoder_layers = 1;
        let p = random_policy(&c);
        let obs = observation(&c, 1, 0.0);
        let encoded = p.encode(&obs).unwrap();
        assert_eq!(encoded.memory.dims(), &[1, c.memory_tokens(), c.hidden_dim], "{name}");
        let out = p.imagine(&obs, &noise(&c, 1)).unwrap();
        assert_eq!(out.actions.dims(), &[1, c.chunk, c.action_dim], "{name}");
        assert_eq!(out.tokens.unwrap().dims(), &[1, c.video_tokens(), c.token_dim()], "{name}");
        let range = out.actions_normalized.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        assert!(range.to_scalar::<f32>().unwrap() <= 1.0 + 1e-5, "{name}: x0 is clipped");
    }
    let a = PolicyConfig::preset("aloha").unwrap();
    assert_eq!((a.memory_tokens(), a.video_tokens(), a.token_dim()), (302, 384, 150));
}

#[test]
fn predict_equals_imagine_unless_attention_is_full() {
    for mask in [AttentionMask::Unidirectional, AttentionMask::Decoupled, AttentionMask::Causal, AttentionMask::Full] {
        let mut c = PolicyConfig::preset("tiny").unwrap();
        c.attention = mask;
        let p = random_policy(&c);
        let obs = observation(&c, 2, 1.0);
        let n = noise(&c, 2);
        let predicted = p.predict(&obs, &n).unwrap();
        let imagined = p.imagine(&obs, &n).unwrap();
        let again = p.predict(&obs, &n).unwrap();
        assert_eq!(max_diff(&predicted.actions, &again.actions), 0.0, "{mask:?}: given noise is deterministic");
        assert!(predicted.tokens.is_none() && imagined.tokens.is_some());
        let d = max_diff(&predicted.actions_normalized, &imagined.actions_normalized);
        if mask == AttentionMask::Full {
            assert!(d > 1e-4, "full attention mixes the video into the actions");
            assert!(p.chunk_needs_video());
        } else {
            assert!(d < 1e-5, "{mask:?}: predict and imagine differ by {d}");
            assert!(!p.chunk_needs_video());
        }
    }
}

#[test]
fn masks_hide_video_from_actions_in_the_model() {
    // Changing the video noise changes no action under the unidirectional mask.
    let c = PolicyConfig::preset("tiny").unwrap();
    let p = random_policy(&c);
    let obs = observation(&c, 1, 2.0);
    let a = noise(&c, 1);
    let mut b = a.clone();
    b.tokens = Some(normal(&[1, c.video_tokens(), c.token_dim()], 3));
    let ia = p.imagine(&obs, &a).unwrap();
    let ib = p.imagine(&obs, &b).unwrap();
    assert!(max_diff(&ia.actions, &ib.actions) < 1e-5);
    assert!(max_diff(ia.tokens.as_ref().unwrap(), ib.tokens.as_ref().unwrap()) > 1e-3);
}

fn synthetic_episodes(c: &PolicyConfig, episodes: usize, frames: usize) -> Vec<TrainingEpisode> {
    (0..episodes)
        .map(|e| {
            let states: Vec<Vec<f32>> =
                (0..frames).map(|t| (0..c.state_dim).map(|j| ((t + j + e) as f32 * 0.05).sin()).collect()).collect();
            let actions = states.iter().map(|s| s.iter().map(|x| x * 0.9 + 0.1).collect()).collect();
            let image = |t: usize| -> Vec<u8> {
                (0..c.image_height * c.image_width * 3).map(|i| ((i * 7 + t * 13 + e * 31) % 251) as u8).collect()
            };
            TrainingEpisode { states, actions, images: vec![(0..frames).map(image).collect()], tokens: None }
        })
        .collect()
}

fn tiny_without_tokens() -> PolicyConfig {
    let mut c = PolicyConfig::preset("tiny").unwrap();
    c.train.token_loss_weight = 0.0;
    c
}

/// A trainer of `c` with statistics of two synthetic 30-frame episodes, and those episodes.
fn trainer_on_synthetic_episodes(c: PolicyConfig, seed: u64) -> (Trainer, Vec<TrainingEpisode>) {
    let episodes = synthetic_episodes(&c, 2, 30);
    let s = NormStats::from_rows(
        episodes.iter().flat_map(|e| e.states.iter().map(|r| r.as_slice())),
        episodes.iter().flat_map(|e| e.actions.iter().map(|r| r.as_slice())),
    )
    .unwrap();
    (Trainer::new(c, s, &Device::Cpu, seed).unwrap(), episodes)
}

#[test]
fn tiny_overfits_one_fixed_batch() {
    let mut c = tiny_without_tokens();
    c.train.batch_size = 2;
    let (mut trainer, episodes) = trainer_on_synthetic_episodes(c, 7);
    // One batch, its noise and steps fixed: the loss is a deterministic function of the weights.
    let batch = trainer.sample_batch(&episodes).unwrap();
    let initial = trainer.loss(&batch, false).unwrap().1;
    for _ in 0..200 {
        trainer.train_step(&batch).unwrap();
    }
    let last = trainer.loss(&batch, false).unwrap().1;
    assert!(last <= 0.1 * initial, "loss {initial} → {last}: less than a 90% reduction");
}

#[test]
fn the_same_seed_trains_the_same_weights() {
    // Dropout's masks, the diffusion noise and the batches all follow from the seed.
    let mut c = tiny_without_tokens();
    c.train.batch_size = 4;
    c.dropout = 0.1;
    let losses = |seed| {
        let (mut trainer, episodes) = trainer_on_synthetic_episodes(c.clone(), seed);
        let mut step = || {
            let batch = trainer.sample_batch(&episodes).unwrap();
            trainer.train_step(&batch).unwrap().loss
        };
        (0..3).map(|_| step()).collect::<Vec<f32>>()
    };
    let first = losses(3);
    assert_eq!(first, losses(3), "two runs from one seed");
    assert_ne!(first, losses(4), "another seed, another run");
}

/// From scratch, frozen BatchNorm is the identity; GroupNorm's affine trains
/// under the same names, and no running statistics are saved.
#[test]
fn a_group_norm_backbone_trains_its_norms_and_round_trips() {
    let mut c = tiny_without_tokens();
    c.backbone_norm = BackboneNorm::GroupNorm;
    let episodes = synthetic_episodes(&c, 1, 25);
    let mut trainer = Trainer::new(c.clone(), stats(&c), &Device::Cpu, 3).unwrap();
    let gamma = "model.backbones.0.0.body.layer1.0.bn2.weight";
    let before = trainer.weights()[gamma].copy().unwrap();
    for _ in 0..3 {
        let b = trainer.sample_batch(&episodes).unwrap();
        trainer.train_step(&b).unwrap();
    }
    let w = trainer.weights();
    assert!(max_diff(&before, &w[gamma]) > 0.0, "{gamma} did not train");
    assert!(!w.keys().any(|k| k.contains("running_")), "GroupNorm saved running statistics");
    let dir = tempdir("group-norm");
    trainer.save(&dir, Some(1.0)).unwrap();
    let loaded = Policy::load(&dir, &Device::Cpu).unwrap();
    assert_eq!(loaded.config.backbone_norm, BackboneNorm::GroupNorm);
    let (obs, n) = (observation(&c, 1, 3.0), noise(&c, 1));
    let a = trainer.policy().unwrap().predict(&obs, &n).unwrap();
    let b = loaded.predict(&obs, &n).unwrap();
    assert_eq!(max_diff(&a.actions, &b.actions), 0.0);
}

#[test]
fn checkpoints_round_trip_and_resume() {
    let c = tiny_without_tokens();
    let episodes = synthetic_episodes(&c, 1, 25);
    let mut trainer = Trainer::new(c.clone(), stats(&c), &Device::Cpu, 3).unwrap();
    for _ in 0..2 {
        let b = trainer.sample_batch(&episodes).unwrap();
        trainer.train_step(&b).unwrap();
    }
    let dir = tempdir("roundtrip");
    trainer.save(&dir, Some(1.0)).unwrap();
    let before = trainer.policy().unwrap();
    let loaded = Policy::load(&dir, &Device::Cpu).unwrap();
    let obs = observation(&c, 1, 3.0);
    let n = noise(&c, 1);
    let (a, b) = (before.imagine(&obs, &n).unwrap(), loaded.imagine(&obs, &n).unwrap());
    assert_eq!(max_diff(&a.actions, &b.actions), 0.0);
    assert_eq!(max_diff(a.tokens.as_ref().unwrap(), b.tokens.as_ref().unwrap()), 0.0);
    // Resuming continues from the same weights, step and optimiser state.
    let mut resumed = Trainer::resume(&dir, &Device::Cpu).unwrap();
    assert_eq!(resumed.step, 2);
    let batch = trainer.sample_batch(&episodes).unwrap();
    let r1 = trainer.train_step(&batch).unwrap();
    let r2 = resumed.train_step(&batch).unwrap();
    assert_eq!(r1.loss, r2.loss);
    let (w1, w2) = (trainer.weights(), resumed.weights());
    let name = "model.transformer.decoder.layers.0.linear1.weight";
    assert!(max_diff(&w1[name], &w2[name]) < 1e-6, "one more step lands on the same weights");
    // The state dict uses the public implementation's names.
    for name in [
        "model.backbones.0.0.body.conv1.weight",
        "model.backbones.0.0.body.layer2.0.downsample.1.running_var",
        "model.input_proj.weight",
        "model.input_proj_robot_state.weight",
        "model.latent_out_proj.bias",
        "model.transformer.encoder.layers.0.self_attn.in_proj_weight",
        "model.transformer.decoder.layers.1.multihead_attn.out_proj.weight",
        "model.transformer.decoder.norm.weight",
        "model.query_embed.weight",
        "model.additional_pos_embed.weight",
        "model.denoise_step_pos_embed.weight",
        "model.transformer.time_embed.2.weight",
        "model.transformer.action_embed.0.weight",
        "model.transformer.token_embed.0.weight",
        "model.action_head.weight",
        "model.token_head.2.bias",
    ] {
        assert!(w1.contains_key(name), "state dict lacks {name}");
    }
    assert_eq!(w1["model.transformer.encoder.layers.0.self_attn.in_proj_weight"].dims(), &[96, 32]);
}

fn tempdir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("foresight-policy-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn saved_tiny(name: &str) -> (std::path::PathBuf, HashMap<String, Tensor>) {
    let c = tiny_without_tokens();
    let trainer = Trainer::new(c.clone(), stats(&c), &Device::Cpu, 1).unwrap();
    let dir = tempdir(name);
    trainer.save(&dir, None).unwrap();
    (dir, trainer.weights())
}

fn load_err(dir: &std::path::Path) -> String {
    match Policy::load(dir, &Device::Cpu) {
        Ok(_) => panic!("loaded a broken checkpoint"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn broken_checkpoints_name_the_tensor() {
    let (dir, mut weights) = saved_tiny("broken");
    let path = dir.join(checkpoint::WEIGHTS);
    // Wrong shape and missing tensor, reported together, with the unexpected one.
    let wrong = "model.action_head.weight";
    weights.insert(wrong.into(), Tensor::zeros((3, 32), DType::F32, &Device::Cpu).unwrap());
    weights.remove("model.query_embed.weight");
    weights.insert("model.encoder.layers.0.linear1.weight".into(), Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap());
    checkpoint::write_tensors(&weights, &path).unwrap();
    let e = load_err(&dir);
    assert!(e.contains("`model.action_head.weight` has shape [3, 32], the model expects [14, 32]"), "{e}");
    assert!(e.contains("`model.query_embed.weight` is missing"), "{e}");
    assert!(e.contains("`model.encoder.layers.0.linear1.weight` is not part of the model"), "{e}");
    assert!(e.contains("model.safetensors"), "{e}");

    // A config that does not match the weights.
    let (dir, _) = saved_tiny("mismatch");
    let mut c: PolicyConfig = checkpoint::read_json(&dir.join(checkpoint::CONFIG)).unwrap();
    c.hidden_dim = 64;
    checkpoint::write_json(&c, &dir.join(checkpoint::CONFIG)).unwrap();
    let e = load_err(&dir);
    assert!(e.contains("the weights do not fit the config") && e.contains("the model expects [64"), "{e}");

    // A broken config and stats name the file and field.
    let (dir, _) = saved_tiny("config");
    std::fs::write(dir.join(checkpoint::CONFIG), "{\"preset\": \"tiny\"}").unwrap();
    let e = load_err(&dir);
    assert!(e.contains("config.json") && e.contains("missing field `cameras`"), "{e}");
    let (dir, _) = saved_tiny("stats");
    let mut s = stats(&tiny_without_tokens());
    s.action_max.pop();
    checkpoint::write_json(&s, &dir.join(checkpoint::STATS)).unwrap();
    let e = load_err(&dir);
    assert!(e.contains("stats.json") && e.contains("action_max"), "{e}");
    assert!(matches!(Policy::load(&tempdir("empty"), &Device::Cpu), Err(CheckpointError::File { .. })));
}

#[test]
fn the_official_output_layer_ignores_later_layers() {
    // A checkpoint with 3 decoder layers read at layer 0 equals a 1-layer model.
    let mut c = tiny_without_tokens();
    c.decoder_layers = 3;
    let trainer = Trainer::new(c.clone(), stats(&c), &Device::Cpu, 5).unwrap();
    let dir = tempdir("official");
    trainer.save(&dir, None).unwrap();
    let mut official = c.clone();
    official.decoder_output_layer = Some(0);
    checkpoint::write_json(&official, &dir.join(checkpoint::CONFIG)).unwrap();
    let p0 = Policy::load(&dir, &Device::Cpu).unwrap();
    // Plain tensors, as loaded from a file (not the trainer's variables).
    let mut one: HashMap<String, Tensor> = trainer.weights().into_iter().map(|(k, v)| (k, v.detach())).collect();
    one.retain(|k, _| {
        !k.starts_with("model.transformer.decoder.layers.1") && !k.starts_with("model.transformer.decoder.layers.2")
    });
    let mut single = c.clone();
    single.decoder_layers = 1;
    let p1 = Policy::new(checkpoint::model_from_tensors(&single, one, &dir, &Device::Cpu).unwrap(), stats(&c)).unwrap();
    let obs = observation(&c, 1, 4.0);
    let n = noise(&c, 1);
    assert_eq!(max_diff(&p0.predict(&obs, &n).unwrap().actions, &p1.predict(&obs, &n).unwrap().actions), 0.0);
    // The native read of the last layer differs.
    let p_last = trainer.policy().unwrap();
    assert!(max_diff(&p0.predict(&obs, &n).unwrap().actions, &p_last.predict(&obs, &n).unwrap().actions) > 1e-5);
}

/// The converter (core/scripts/convert_official.py) on a synthetic state
/// dict with the public names and shapes: its output loads, reads decoder
/// layer 0 only and uses the official timestep embedding.
#[test]
fn converted_official_checkpoints_load() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let venv = root.join(".venv/bin/python");
    let python = if venv.exists() { venv } else { "python3".into() };
    let dir = tempdir("converted");
    let out = std::process::Command::new(&python)
        .arg(root.join("core/scripts/test_convert_official.py"))
        .arg("--out")
        .arg(&dir)
        .output()
        .expect("python runs");
    assert!(out.status.success(), "converter failed: {}", String::from_utf8_lossy(&out.stderr));
    let p = Policy::load(&dir, &Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(p.config.decoder_output_layer, Some(0));
    assert_eq!(p.config.timestep_embedding, foresight_core::policy::config::TimestepEmbedding::Official);
    let obs = observation(&p.config, 1, 5.0);
    let out = p.imagine(&obs, &noise(&p.config, 1)).unwrap();
    assert_eq!(out.actions.dims(), &[1, p.config.chunk, p.config.action_dim]);
    let v = out.actions.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(v.iter().all(|x| x.is_finite()));
}

#[test]
fn a_batch_split_over_threads_has_the_whole_batchs_loss_and_gradients() {
    let mut c = tiny_without_tokens();
    c.train.batch_size = 5;
    let (mut trainer, episodes) = trainer_on_synthetic_episodes(c, 3);
    let batch = trainer.sample_batch(&episodes).unwrap();
    // No dropout, so both ways compute the same function of the weights.
    let (whole, l1, _) = trainer.loss(&batch, false).unwrap();
    let grads = whole.backward().unwrap();
    let split = Replicas::new(2).unwrap().step(&batch, 0, |part| trainer.loss(part, false)).unwrap();
    let scalar = |t: &Tensor| t.to_scalar::<f32>().unwrap();
    assert!((scalar(&split.loss) - scalar(&whole)).abs() < 1e-5, "{} vs {}", scalar(&split.loss), scalar(&whole));
    assert!((split.action_l1 - l1).abs() < 1e-5);
    let mut compared = 0;
    for (name, w) in trainer.weights() {
        let (Some(a), Some(b)) = (grads.get(&w), split.grads.get(&w)) else { continue };
        let scale = a.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap().max(1e-6);
        assert!(max_diff(a, b) <= 1e-4 * scale, "{name}: {} of {scale}", max_diff(a, b));
        compared += 1;
    }
    assert!(compared > 50, "only {compared} gradients compared");
}

/// Rows of a batch's normalised joint states that are all zeros (the mean state).
fn mean_state_rows(batch: &foresight_core::policy::train::Batch) -> usize {
    batch.qpos.to_vec2::<f32>().unwrap().iter().filter(|r| r.iter().all(|&x| x == 0.0)).count()
}

#[test]
fn state_dropout_replaces_a_share_of_the_states_by_the_mean() {
    for (p, expect) in [(0.0, 0..=0), (0.5, 16..=48), (1.0, 64..=64)] {
        let mut c = tiny_without_tokens();
        c.train.batch_size = 64;
        c.train.state_dropout = p;
        let (mut trainer, episodes) = trainer_on_synthetic_episodes(c, 3);
        let dropped = mean_state_rows(&trainer.sample_batch(&episodes).unwrap());
        assert!(expect.contains(&dropped), "state_dropout {p}: {dropped} of 64 states dropped");
    }
}
