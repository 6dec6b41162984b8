//! The video tokenizer: shapes, causality, checkpoints and a short training run.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use foresight_core::tokenizer::checkpoint;
use foresight_core::tokenizer::patching::{patchify, unpatchify};
use foresight_core::tokenizer::train::{evaluate, EpisodeFrames, TokenizerTrainer, TrainOptions};
use foresight_core::tokenizer::{TokenizerConfig, VideoTokenizer};

fn random_tokenizer(preset: &str, seed: u64) -> (VideoTokenizer, VarMap) {
    let dev = Device::Cpu;
    let _ = seed; // candle's CPU device has no seed: the weights differ per run
    let varmap = VarMap::new();
    let config = TokenizerConfig::preset(preset).unwrap();
    let tok = VideoTokenizer::new(&config, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).unwrap();
    (tok, varmap)
}

/// A directory removed when dropped.
struct TempDir(std::path::PathBuf);

impl TempDir {
    fn new() -> Self {
        static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("foresight-tokenizer-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
}

#[test]
fn nine_frames_at_480x640_become_three_latents_and_384_tokens() {
    let (tok, _) = random_tokenizer("tiny", 1);
    let frames = Tensor::rand(-1f32, 1f32, (1, 9, 3, 480, 640), &Device::Cpu).unwrap();
    let codes = tok.encode(&frames).unwrap();
    assert_eq!(codes.dims(), &[1, 3, 6, 60, 80]);
    let future = codes.squeeze(0).unwrap().narrow(0, 1, 2).unwrap();
    let tokens = patchify(&future, 5).unwrap();
    assert_eq!(tokens.dims(), &[384, 150]);
    assert_eq!(max_diff(&unpatchify(&tokens, 6, 5, (12, 16)).unwrap(), &future), 0.0);
    let decoded = tok.decode(&codes).unwrap();
    assert_eq!(decoded.dims(), frames.dims());
}

#[test]
fn latents_only_see_their_own_and_earlier_frames() {
    let (tok, _) = random_tokenizer("tiny", 2);
    let dev = Device::Cpu;
    let frames = Tensor::rand(-1f32, 1f32, (1, 9, 3, 32, 48), &dev).unwrap();
    let base = tok.encode_latents(&frames).unwrap();
    // Frame j feeds latent 0 when j = 0, latent 1 for j in 1..=4, latent 2 for j in 5..=8.
    for j in [0usize, 1, 4, 5, 8] {
        let mut parts = Vec::new();
        for i in 0..9 {
            let f = frames.narrow(1, i, 1).unwrap();
            parts.push(if i == j { (f + 0.5).unwrap() } else { f });
        }
        let changed = tok.encode_latents(&Tensor::cat(&parts, 1).unwrap()).unwrap();
        let first_seeing = if j == 0 { 0 } else { 1 + (j - 1) / 4 };
        for k in 0..3 {
            let d = max_diff(&base.narrow(1, k, 1).unwrap(), &changed.narrow(1, k, 1).unwrap());
            if k < first_seeing {
                assert_eq!(d, 0.0, "frame {j} changed latent {k}");
            } else {
                assert!(d > 0.0, "frame {j} left latent {k} unchanged");
            }
        }
    }
    // The decoder is causal too: changing latent 2 leaves frames 0..=4 alone.
    let codes = tok.encode(&frames).unwrap();
    let shifted =
        Tensor::cat(&[codes.narrow(1, 0, 2).unwrap(), (codes.narrow(1, 2, 1).unwrap() * -1.0).unwrap()], 1).unwrap();
    let a = tok.decode(&codes).unwrap();
    let b = tok.decode(&shifted).unwrap();
    assert_eq!(max_diff(&a.narrow(1, 0, 5).unwrap(), &b.narrow(1, 0, 5).unwrap()), 0.0);
    assert!(max_diff(&a.narrow(1, 5, 4).unwrap(), &b.narrow(1, 5, 4).unwrap()) > 0.0);
}

#[test]
fn wrong_frame_counts_and_sizes_are_refused() {
    let (tok, _) = random_tokenizer("tiny", 3);
    let dev = Device::Cpu;
    let err = tok.encode(&Tensor::zeros((1, 8, 3, 32, 32), DType::F32, &dev).unwrap()).unwrap_err();
    assert!(err.to_string().contains("1 + 4·k"), "{err}");
    let err = tok.encode(&Tensor::zeros((1, 5, 3, 36, 32), DType::F32, &dev).unwrap()).unwrap_err();
    assert!(err.to_string().contains("multiples of 8"), "{err}");
}

#[test]
fn checkpoint_errors_name_the_tensor_and_both_shapes() {
    let (tok, varmap) = random_tokenizer("tiny", 4);
    let dir = TempDir::new();
    let mut weights: HashMap<String, Tensor> =
        varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
    checkpoint::save(&dir.0, &tok.config, &weights).unwrap();
    let loaded = checkpoint::load(&dir.0, &Device::Cpu).unwrap();
    let frames = Tensor::rand(-1f32, 1f32, (1, 5, 3, 16, 16), &Device::Cpu).unwrap();
    assert_eq!(max_diff(&loaded.encode(&frames).unwrap(), &tok.encode(&frames).unwrap()), 0.0);

    let name = "decoder.up.0.block.0.conv1.0.conv3d.weight";
    let shape = weights[name].dims().to_vec();
    weights.insert(name.into(), Tensor::zeros((2, 2, 1, 3, 3), DType::F32, &Device::Cpu).unwrap());
    weights.remove("encoder.conv_in.1.conv3d.bias");
    weights.insert("encoder.extra".into(), Tensor::zeros(1, DType::F32, &Device::Cpu).unwrap());
    checkpoint::save(&dir.0, &tok.config, &weights).unwrap();
    let err = checkpoint::load(&dir.0, &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("model.safetensors"), "{err}");
    assert!(err.contains(&format!("`{name}` has shape [2, 2, 1, 3, 3], the model expects {shape:?}")), "{err}");
    assert!(err.contains("`encoder.conv_in.1.conv3d.bias` is missing"), "{err}");
    assert!(err.contains("`encoder.extra` is not part of the model"), "{err}");
}

/// A moving square on a background whose colour cycles over time: each
/// frame is simple, but the episode's mean frame is a poor guess of it.
fn synthetic_episode(seed: usize, frames: usize) -> EpisodeFrames {
    let (h, w) = (32, 48);
    let mut out = Vec::new();
    for t in 0..frames {
        let mut f = vec![0u8; h * w * 3];
        let (cy, cx) = ((8 + (t + seed * 3) % 16) as i64, (10 + (t + seed * 5) % 28) as i64);
        let (tf, sf) = (t as f32, seed as f32);
        let red = 128.0 + 100.0 * (0.2 * tf + sf).sin();
        let green = 128.0 + 100.0 * (0.15 * tf + 2.0 * sf).cos();
        for y in 0..h {
            for x in 0..w {
                let p = (y * w + x) * 3;
                let inside = (y as i64 - cy).abs() < 5 && (x as i64 - cx).abs() < 6;
                f[p] = if inside { 20 } else { red as u8 };
                f[p + 1] = if inside { 230 } else { green as u8 };
                f[p + 2] = (x * 5) as u8;
            }
        }
        out.push(f);
    }
    EpisodeFrames { height: h, width: w, frames: out }
}

#[test]
fn a_short_training_run_learns_and_resumes() {
    let dev = Device::Cpu;
    let train: Vec<EpisodeFrames> = (0..3).map(|s| synthetic_episode(s, 30)).collect();
    let held_out = vec![synthetic_episode(7, 30)];
    let mut config = TokenizerConfig::preset("tiny").unwrap();
    config.channels = 8;
    let options = TrainOptions {
        steps: 300,
        batch_size: 2,
        lr: 5e-3,
        warmup_steps: 10,
        clip_frames: 5,
        frame_stride: 2,
        crop: (32, 48),
        ..TrainOptions::default()
    };
    let mut trainer = TokenizerTrainer::new(config, options, &dev, 5).unwrap();
    let before = evaluate(trainer.tokenizer(), &held_out, 5, 2, 4, &dev).unwrap();
    let mut first = None;
    for _ in 0..trainer.options.steps {
        let batch = trainer.sample_batch(&train, &dev).unwrap();
        let (loss, _) = trainer.train_step(&batch).unwrap();
        first.get_or_insert(loss);
    }
    let after = evaluate(trainer.tokenizer(), &held_out, 5, 2, 4, &dev).unwrap();
    eprintln!(
        "held-out PSNR {:.2} dB → {:.2} dB, mean frame {:.2} dB",
        before.psnr_db, after.psnr_db, after.baseline_psnr_db
    );
    assert_eq!(after.frames, 15);
    // Measured here (random initialisation): 6.3 dB untrained, 12.7 dB after
    // 300 steps, 13.4 dB for the mean frame. A run this short on crops does
    // not beat the mean frame; the bar is the learning. (Beating it takes
    // whole frames: tests/tests/tokenizer.rs trains from scratch on them.)
    assert!(after.psnr_db > before.psnr_db + 5.0, "{before:?} → {after:?}");

    let dir = TempDir::new();
    trainer.save(&dir.0, None).unwrap();
    let mut resumed = TokenizerTrainer::resume(&dir.0, None, &dev).unwrap();
    assert_eq!(resumed.step, 300);
    let again = evaluate(resumed.tokenizer(), &held_out, 5, 2, 4, &dev).unwrap();
    assert!((again.psnr_db - after.psnr_db).abs() < 1e-6);
    let batch = resumed.sample_batch(&train, &dev).unwrap();
    resumed.train_step(&batch).unwrap();
    assert_eq!(resumed.step, 301);

    // Fine-tuning starts from the weights with a fresh schedule.
    let tuned =
        TokenizerTrainer::fine_tune(&dir.0, TrainOptions { steps: 10, ..resumed.options.clone() }, &dev, 1).unwrap();
    assert_eq!((tuned.step, tuned.options.steps), (0, 10));
    let same = evaluate(tuned.tokenizer(), &held_out, 5, 2, 4, &dev).unwrap();
    assert!((same.psnr_db - after.psnr_db).abs() < 1e-6);
}

fn python() -> (std::path::PathBuf, std::path::PathBuf) {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf();
    let venv = root.join(".venv/bin/python");
    (if venv.exists() { venv } else { "python3".into() }, root)
}

/// Records the names and shapes a model asks for, without allocating them.
#[derive(Default)]
struct Recorder(std::sync::Mutex<std::collections::BTreeMap<String, Vec<usize>>>);

impl candle_nn::var_builder::SimpleBackend for Recorder {
    fn get(
        &self,
        s: candle_core::Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.0.lock().unwrap().insert(name.to_string(), s.dims().to_vec());
        Tensor::zeros(1, dtype, dev)?.broadcast_as(s)
    }
    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("unexpected unchecked read of {name}")
    }
    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

#[test]
fn full_size_tree_is_the_public_dv4x8x8() {
    let (py, root) = python();
    let out = std::process::Command::new(&py)
        .arg(root.join("core/scripts/test_convert_cosmos.py"))
        .arg("--shapes")
        .output()
        .expect("python runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let public: std::collections::BTreeMap<String, Vec<usize>> = serde_json::from_slice(&out.stdout).unwrap();
    let recorder = std::sync::Arc::new(Recorder::default());
    struct Shared(std::sync::Arc<Recorder>);
    impl candle_nn::var_builder::SimpleBackend for Shared {
        fn get(
            &self,
            s: candle_core::Shape,
            n: &str,
            i: candle_nn::Init,
            d: DType,
            dev: &Device,
        ) -> candle_core::Result<Tensor> {
            self.0.get(s, n, i, d, dev)
        }
        fn get_unchecked(&self, n: &str, d: DType, dev: &Device) -> candle_core::Result<Tensor> {
            self.0.get_unchecked(n, d, dev)
        }
        fn contains_tensor(&self, n: &str) -> bool {
            self.0.contains_tensor(n)
        }
    }
    let vb = VarBuilder::from_backend(Box::new(Shared(recorder.clone())), DType::F32, Device::Cpu);
    VideoTokenizer::new(&TokenizerConfig::preset("dv4x8x8").unwrap(), vb).unwrap();
    let ours = recorder.0.lock().unwrap().clone();
    let only_ours: Vec<_> = ours.keys().filter(|k| !public.contains_key(*k)).collect();
    let only_public: Vec<_> = public.keys().filter(|k| !ours.contains_key(*k)).collect();
    assert!(only_ours.is_empty() && only_public.is_empty(), "ours only: {only_ours:?}\npublic only: {only_public:?}");
    for (name, shape) in &public {
        assert_eq!(&ours[name], shape, "{name}");
    }
    let params: usize = ours.values().map(|s| s.iter().product::<usize>()).sum();
    eprintln!("DV4x8x8: {} tensors, {:.1} M parameters", ours.len(), params as f64 / 1e6);
}

#[test]
fn converter_tests_pass_and_its_output_loads() {
    let (py, root) = python();
    for script in ["core/scripts/test_convert_cosmos.py", "core/scripts/test_convert_official.py"] {
        let out = std::process::Command::new(&py).arg(root.join(script)).output().expect("python runs");
        assert!(out.status.success(), "{script}: {}", String::from_utf8_lossy(&out.stderr));
    }
    let dir = TempDir::new();
    let out = std::process::Command::new(&py)
        .arg(root.join("core/scripts/test_convert_cosmos.py"))
        .arg("--out")
        .arg(&dir.0)
        .output()
        .expect("python runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let tok = checkpoint::load(&dir.0, &Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(tok.config.channels, 8);
    assert!(tok.config.level_has_attention(0));
    let frames = Tensor::rand(-1f32, 1f32, (1, 5, 3, 32, 32), &Device::Cpu).unwrap();
    let decoded = tok.decode(&tok.encode(&frames).unwrap()).unwrap();
    let v = decoded.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(v.iter().all(|x| x.is_finite()));
}

#[test]
fn moving_pixels_weigh_more_in_the_loss_when_asked() {
    let dev = Device::Cpu;
    // A still grey scene with a bright square sliding across it.
    let still_with_square = |seed: usize| {
        let (h, w) = (32, 48);
        let frames = (0..30)
            .map(|t| {
                let mut f = vec![90u8; h * w * 3];
                let (y0, x0) = (4 + seed * 8, (t + seed * 7) % 40);
                for y in y0..y0 + 6 {
                    for x in x0..x0 + 6 {
                        f[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&[230, 40, 40]);
                    }
                }
                f
            })
            .collect();
        EpisodeFrames { height: h, width: w, frames }
    };
    let train: Vec<EpisodeFrames> = (0..2).map(still_with_square).collect();
    let config = TokenizerConfig::preset("tiny").unwrap();
    let options =
        TrainOptions { batch_size: 2, clip_frames: 5, frame_stride: 2, crop: (32, 48), ..TrainOptions::default() };
    let mut plain = TokenizerTrainer::new(config.clone(), options.clone(), &dev, 1).unwrap();
    assert!(plain.sample_batch(&train, &dev).unwrap().weights.is_none(), "off by default");

    let weighted = TrainOptions { moving_weight: 9.0, ..options };
    let mut trainer = TokenizerTrainer::new(config, weighted, &dev, 1).unwrap();
    let batch = trainer.sample_batch(&train, &dev).unwrap();
    let w = batch.weights.as_ref().expect("weights");
    assert_eq!(w.dims(), &[2, 5, 1, 32, 48]);
    let v = w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    // The square's pixels differ from the mean frame; the still grey does not.
    let heavy = v.iter().filter(|x| **x == 10.0).count();
    assert!(v.iter().all(|x| *x == 1.0 || *x == 10.0));
    assert!(heavy > 0 && heavy < v.len(), "{heavy} of {}", v.len());
    let (loss, _) = trainer.train_step(&batch).unwrap();
    assert!(loss.is_finite() && loss > 0.0);
}
