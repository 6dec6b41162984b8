//! The video tokenizer through the real binary, on the shipped sample
//! dataset of simulated frames: the shipped weights' held-out PSNR, a short
//! training run, the token cache feeding the policy, clips in and out, and
//! imagined frames decoded in a run and in a dataset replay.

use std::process::Command;
use std::time::Duration;

use foresight_e2e::*;

const DATASET: &str = "assets/datasets/sim-transfer-cube";
const TOKENIZER: &str = "assets/tokenizer/sim-small";
const POLICY: &str = "assets/policy/sim-tiny";

/// Set from measurement: the shipped weights (9000 steps on crops, 400 on
/// whole frames and a 900-step fine-tune on whole frames, see
/// scripts/make-sample-assets.sh) give 25.9 dB on these 4 held-out clips,
/// where the mean frame of this still stretch gives 25.5 dB (over all 81
/// held-out frames: 25.9 vs 23.4).
const SHIPPED_PSNR_BAR_DB: f64 = 25.7;

fn run_ok(args: &[&str]) -> std::process::Output {
    let out = Command::new(bin()).current_dir(root()).args(args).output().unwrap();
    assert!(out.status.success(), "foresight {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
    out
}

/// `tokenizer eval --json` of `checkpoint` on `dataset`.
fn eval_json(checkpoint: &str, dataset: &str, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["tokenizer", "eval", "--checkpoint", checkpoint, "--dataset", dataset, "--json"];
    args.extend_from_slice(extra);
    let out = run_ok(&args);
    serde_json::from_slice(&out.stdout).expect("eval prints one JSON object")
}

fn psnr_of(r: &serde_json::Value) -> f64 {
    r["psnr_db"].as_f64().unwrap()
}

#[test]
fn shipped_tokenizer_reconstructs_held_out_sim_frames() {
    let r = eval_json(TOKENIZER, DATASET, &["--max-clips", "4"]);
    let keys: Vec<&str> = r.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    assert_eq!(
        keys,
        [
            "baseline_moving_psnr_db",
            "baseline_psnr_db",
            "cube_kept",
            "cube_pixels_per_frame",
            "frames",
            "moving_fraction",
            "moving_psnr_db",
            "psnr_db"
        ]
    );
    // Where the task happens: the moving pixels (a few per cent of them)
    // and the cube (about 84 red pixels per 240×320 frame here).
    let moving = r["moving_fraction"].as_f64().unwrap();
    assert!(moving > 0.005 && moving < 0.3, "{r}");
    let (m, mb) = (r["moving_psnr_db"].as_f64().unwrap(), r["baseline_moving_psnr_db"].as_f64().unwrap());
    assert!(m < psnr_of(&r) && mb < r["baseline_psnr_db"].as_f64().unwrap(), "moving pixels are the hard ones: {r}");
    assert!(r["cube_pixels_per_frame"].as_f64().unwrap() > 40.0, "{r}");
    let kept = r["cube_kept"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&kept), "{r}");
    eprintln!("shipped tokenizer: moving-pixel PSNR {m:.2} dB (mean frame {mb:.2}), cube pixels kept {kept:.2}");
    let (psnr, base) = (r["psnr_db"].as_f64().unwrap(), r["baseline_psnr_db"].as_f64().unwrap());
    assert_eq!(r["frames"], 36, "4 clips of 9 frames from the held-out episode");
    eprintln!("shipped tokenizer: held-out PSNR {psnr:.2} dB, mean frame {base:.2} dB");
    assert!(psnr > SHIPPED_PSNR_BAR_DB, "{r}");
    assert!(base > 20.0 && base < 30.0, "the baseline is the mean frame's PSNR: {r}");
    assert!(psnr > base + 0.2, "above the mean frame even on this still stretch: {r}");
}

/// The test-sized run: `small` at 8 channels, trained from scratch for
/// 700 steps on whole sample frames in clips of 5 (about 9 minutes here),
/// reconstructs the held-out episode clearly better than that episode's own
/// mean frame. Set from measurement: 24.33 dB against the mean frame's 23.43
/// with `--seed 0` (training is repeatable on one machine); other seeds gave
/// results up to 0.5 dB apart after 500 steps, hence the margin.
const FROM_SCRATCH_BAR_DB: f64 = 24.0;

#[test]
fn a_tokenizer_trained_from_scratch_beats_the_mean_frame() {
    let _serial = serial();
    let dir = scratch("tokenizer-scratch");
    let mut config = read_json(&root().join(TOKENIZER).join("config.json"));
    config["preset"] = "small-8".into();
    config["channels"] = 8.into();
    let config_path = dir.join("small-8.json");
    std::fs::write(&config_path, config.to_string()).unwrap();
    let tok = dir.join("tok");
    let out = run_ok(&[
        "tokenizer",
        "train",
        "--dataset",
        DATASET,
        "--config",
        config_path.to_str().unwrap(),
        "--out",
        tok.to_str().unwrap(),
        "--steps",
        "700",
        "--crop",
        "240x320",
        "--batch-size",
        "1",
        "--clip-frames",
        "5",
        "--lr",
        "3e-3",
        "--checkpoint-every",
        "1000",
        "--seed",
        "0",
    ]);
    let log = String::from_utf8_lossy(&out.stderr);
    // The run's own report: 16 clips of 5 frames from the held-out episode.
    let r = read_json(&tok.join("eval.json"));
    let (psnr, base) = (r["psnr_db"].as_f64().unwrap(), r["baseline_psnr_db"].as_f64().unwrap());
    eprintln!("from scratch: held-out PSNR {psnr:.2} dB, mean frame {base:.2} dB");
    assert_eq!(r["frames"], 80, "{log}");
    assert!(psnr > FROM_SCRATCH_BAR_DB, "{r}");
    assert!(psnr > base + 0.5, "clearly above the mean frame: {r}");
}

#[test]
fn tokenizer_trains_and_feeds_the_policy_which_imagines_frames() {
    let _serial = serial();
    let dir = scratch("tokenizer-cli");
    let tok = dir.join("tok");
    let tok_s = tok.to_str().unwrap();
    // A test-sized run: tiny widths, small crops.
    let out = run_ok(&[
        "tokenizer",
        "train",
        "--dataset",
        DATASET,
        "--config",
        "tiny",
        "--out",
        tok_s,
        "--steps",
        "30",
        "--crop",
        "32x48",
        "--batch-size",
        "2",
        "--checkpoint-every",
        "20",
    ]);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("step 30/30") && log.contains("held-out PSNR"), "{log}");
    for f in ["model.safetensors", "config.json", "training.json", "optimizer.safetensors", "eval.json"] {
        assert!(tok.join(f).exists(), "{f} missing");
    }
    let r = eval_json(tok_s, DATASET, &["--max-clips", "1"]);
    assert_eq!(r["frames"], 9);
    run_ok(&[
        "tokenizer",
        "train",
        "--dataset",
        DATASET,
        "--out",
        tok_s,
        "--resume",
        "--steps",
        "32",
        "--crop",
        "40x64",
        "--batch-size",
        "1",
        "--clip-frames",
        "5",
    ]);
    assert_eq!(read_json(&tok.join("training.json"))["step"], 32);
    // Options given to a resumed run replace the checkpoint's.
    let options = read_json(&tok.join("train_options.json"));
    assert_eq!((options["crop"].clone(), options["batch_size"].clone()), (serde_json::json!([40, 64]), 1.into()));
    assert_eq!(options["clip_frames"], 5);
    // A clip length the causal tokenizer cannot take is refused up front.
    let out = Command::new(bin())
        .current_dir(root())
        .args(["tokenizer", "train", "--dataset", DATASET, "--out", tok_s, "--resume", "--clip-frames", "4"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--clip-frames 4: a clip has 1 + 4k frames"), "{err}");
    assert_eq!(read_json(&tok.join("training.json"))["step"], 32, "a refused run writes nothing");

    // The token cache has the shapes the tiny policy trains on.
    let tokens = dir.join("tokens");
    run_ok(
        &["tokenizer", "encode", "--checkpoint", tok_s, "--dataset", DATASET, "--policy", "tiny"]
            .into_iter()
            .chain(["--out", tokens.to_str().unwrap()])
            .collect::<Vec<_>>(),
    );
    let cache =
        candle_core::safetensors::load(tokens.join("episode_000000.safetensors"), &candle_core::Device::Cpu).unwrap();
    assert_eq!(cache["codes"].dims(), &[401, 6, 150], "tiny: 80×120 → 10×15 latents → 2×3 patches, one future latent");
    assert_eq!(cache["valid"].dims(), &[401, 1]);
    let valid =
        cache["valid"].flatten_all().unwrap().to_dtype(candle_core::DType::F32).unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(valid.iter().filter(|v| **v > 0.5).count(), 401 - 20, "frames whose t+20 is past the end are padded");
    let policy = dir.join("policy");
    let out = run_ok(
        &["train", "--dataset", DATASET, "--preset", "tiny", "--steps", "10"]
            .into_iter()
            .chain(["--tokens", tokens.to_str().unwrap(), "--out", policy.to_str().unwrap()])
            .collect::<Vec<_>>(),
    );
    assert!(!String::from_utf8_lossy(&out.stderr).contains("without video prediction"));

    // Observations at twice the video tokens' size: the same cache feeds the
    // policy, and a replay imagines frames at the tokens' size beside real ones.
    let mut config = read_json(&policy.join("config.json"));
    config["image_height"] = 160.into();
    config["image_width"] = 240.into();
    config["video"]["frame_size"] = serde_json::json!([80, 120]);
    let config_path = dir.join("larger-observation.json");
    std::fs::write(&config_path, config.to_string()).unwrap();
    let larger = dir.join("policy-larger");
    run_ok(
        &["train", "--dataset", DATASET, "--config", config_path.to_str().unwrap(), "--steps", "3"]
            .into_iter()
            .chain(["--tokens", tokens.to_str().unwrap(), "--out", larger.to_str().unwrap()])
            .collect::<Vec<_>>(),
    );
    assert_eq!(read_json(&larger.join("config.json"))["video"]["frame_size"], serde_json::json!([80, 120]));
    std::os::unix::fs::symlink(&tok, larger.join("tokenizer")).unwrap();
    let rrd = dir.join("larger.rrd");
    let out = run_ok(
        &["dataset", "rrd", DATASET, "--episode", "3", "--out", rrd.to_str().unwrap()]
            .into_iter()
            .chain(["--policy", larger.to_str().unwrap(), "--imagine-every", "200"])
            .collect::<Vec<_>>(),
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("mean PSNR"), "{text}");
}

#[test]
fn a_clip_encodes_to_codes_and_decodes_to_video() {
    let dir = scratch("tokenizer-clip");
    let video = root().join(DATASET).join("videos/observation.images.top/chunk-000/file-000.mp4");
    let codes = dir.join("clip.safetensors");
    run_ok(
        &["tokenizer", "encode", "--checkpoint", TOKENIZER, "--clip", video.to_str().unwrap()]
            .into_iter()
            .chain(["--frames", "9", "--out", codes.to_str().unwrap()])
            .collect::<Vec<_>>(),
    );
    let t = candle_core::safetensors::load(&codes, &candle_core::Device::Cpu).unwrap();
    assert_eq!(t["codes"].dims(), &[3, 6, 30, 40]);
    assert_eq!(t["indices"].dims(), &[3, 30, 40]);
    let decoded = dir.join("clip.mp4");
    run_ok(
        &["tokenizer", "decode", "--checkpoint", TOKENIZER, "--codes", codes.to_str().unwrap()]
            .into_iter()
            .chain(["--out", decoded.to_str().unwrap()])
            .collect::<Vec<_>>(),
    );
    let (frames, _) = foresight_data::video::decode(&decoded, 0.0, f64::INFINITY).unwrap();
    assert_eq!(frames.len(), 9);
    assert_eq!(frames[0].len(), 240 * 320 * 3);
    // 8 frames is not 1 + 4k.
    let out = Command::new(bin())
        .current_dir(root())
        .args(["tokenizer", "encode", "--checkpoint", TOKENIZER, "--clip", video.to_str().unwrap(), "--frames", "8"])
        .args(["--out", codes.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("1 + 4·k"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn a_run_publishes_and_records_imagined_frames() {
    let _serial = serial();
    let setup = TestSetup::from_asset("sim-transfer-cube-small.toml", "imagination", |t| t);
    let (report, rrd) = (setup.file("r.json"), setup.file("r.rrd"));
    let policy = root().join(POLICY);
    let out = wait_output(
        setup.spawn(&[
            "--duration",
            "25",
            "--policy",
            policy.to_str().unwrap(),
            "--report",
            report.to_str().unwrap(),
            "--rrd",
            rrd.to_str().unwrap(),
        ]),
        Duration::from_secs(120),
    );
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(text.contains("imagined frames decoded by tokenizer"), "{text}");
    let r = read_json(&report);
    assert!(r["policy"]["imagined"].as_u64().unwrap() >= 1, "{}", r["policy"]);
    let entities = rrd_entities(&rrd);
    assert!(entities.keys().any(|k| k.contains("policy/imagined")), "{entities:?}");
    // The chunk's end-effector paths, as the window's 3-D view draws them.
    for arm in ["left", "right"] {
        assert!(entities.keys().any(|k| k.ends_with(&format!("policy/ee_path/{arm}"))), "{arm}: {entities:?}");
    }
}

#[test]
fn a_dataset_replay_shows_imagined_beside_real_frames() {
    let dir = scratch("tokenizer-replay");
    let rrd = dir.join("replay.rrd");
    let out = run_ok(
        &["dataset", "rrd", DATASET, "--episode", "3", "--out", rrd.to_str().unwrap()]
            .into_iter()
            .chain(["--policy", POLICY, "--imagine-every", "100"])
            .collect::<Vec<_>>(),
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("mean PSNR"), "{text}");
    let entities = rrd_entities(&rrd);
    for e in ["policy/imagined", "policy/real_future", "policy/imagined_psnr_db"] {
        assert!(entities.keys().any(|k| k.contains(e)), "{e} missing: {entities:?}");
    }
}

/// The default run's tokenizer (`assets/tokenizer/sim-cube`, the one its
/// policy imagines through) on an episode it never saw: one scripted
/// transfer-cube demonstration recorded here on seed 300000 (its training
/// demonstrations are seeds 0–49) at the recipe's quality (CRF 18), scored
/// at its own 120×160. The bar is the issue's: moving-pixel PSNR ≥ 22 dB,
/// most of the cube's red pixels red again. Measured: 24.5–24.6 dB (the mean
/// frame 12.4), 96 % of the cube kept; the tokenizer before it, 19.6 dB and 0 %.
const SIM_CUBE_MOVING_BAR_DB: f64 = 22.0;
const SIM_CUBE_KEPT_BAR: f64 = 0.5;

#[test]
fn the_default_runs_tokenizer_keeps_the_cube_on_a_fresh_episode() {
    let _serial = serial();
    let setup = TestSetup::from_asset("sim-transfer-cube-small.toml", "tokenizer-fresh", |t| {
        t.replace("seed = 0", "seed = 300000").replace("crf = 28", "crf = 18")
    });
    let (data, report) = (setup.file("data"), setup.file("r.json"));
    let out = wait_output(
        setup.spawn(&["--record", data.to_str().unwrap(), "--episodes", "1", "--report", report.to_str().unwrap()]),
        Duration::from_secs(240),
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r = eval_json("assets/tokenizer/sim-cube", data.to_str().unwrap(), &["--episodes", "0"]);
    eprintln!("sim-cube tokenizer on seed 300000: {r}");
    assert_eq!(r["frames"], 81, "9 clips of 9 frames at stride 5 from the 401-frame episode: {r}");
    // About 21 red pixels per frame at 120×160, 84 at the recording's 240×320:
    // `eval` scores at the size the tokenizer was trained at, on any dataset.
    let cube = r["cube_pixels_per_frame"].as_f64().unwrap();
    assert!(cube > 10.0 && cube < 40.0, "the cube at 120×160: {r}");
    let moving = r["moving_psnr_db"].as_f64().unwrap();
    assert!(moving >= SIM_CUBE_MOVING_BAR_DB, "moving pixels {moving:.2} dB: {r}");
    assert!(moving > r["baseline_moving_psnr_db"].as_f64().unwrap() + 5.0, "{r}");
    assert!(r["cube_kept"].as_f64().unwrap() > SIM_CUBE_KEPT_BAR, "{r}");
    assert!(r["psnr_db"].as_f64().unwrap() > r["baseline_psnr_db"].as_f64().unwrap(), "{r}");
}
