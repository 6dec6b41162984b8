//! The policy through the real binary: train a tiny policy on a recorded
//! dataset, inspect it with `policy predict`, and let it drive the stand-in
//! followers in a headless run.

use std::collections::HashMap;
use std::process::Command;
use std::time::Duration;

use candle_core::{Device, Tensor};
use foresight_e2e::*;

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn record_and_train(test: &str) -> (TestSetup, std::path::PathBuf) {
    let setup =
        TestSetup::from_asset("standin.toml", test, |t| format!("{t}\n[recorder]\nepisode_s = 2.0\nreset_s = 0.2\n"));
    let dataset = setup.file("dataset");
    let out = wait_output(
        setup.spawn(&["--duration", "30", "--record", dataset.to_str().unwrap(), "--episodes", "1"]),
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let ckpt = setup.file("ckpt");
    let out = Command::new(bin())
        .args(["train", "--dataset", dataset.to_str().unwrap(), "--preset", "tiny", "--steps", "12"])
        .args(["--out", ckpt.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let log = stderr(&out);
    assert!(log.contains("training without video prediction"), "{log}");
    assert!(log.contains("step 12/12") && log.contains("loss"), "{log}");
    for f in ["model.safetensors", "config.json", "stats.json", "training.json", "optimizer.safetensors"] {
        assert!(ckpt.join(f).exists(), "{f} missing");
    }
    (setup, ckpt)
}

#[test]
fn a_trained_policy_predicts_resumes_and_drives_the_followers() {
    let _serial = serial();
    let (setup, ckpt) = record_and_train("policy");
    let config = read_json(&ckpt.join("config.json"));
    let (chunk, dim) = (config["chunk"].as_u64().unwrap() as usize, config["action_dim"].as_u64().unwrap() as usize);
    assert_eq!(dim, 14, "the dataset's action size");

    // Resume continues the step count; --until stops a round early, with
    // the schedule still spanning --steps.
    let resume = |extra: &[&str]| {
        let out = Command::new(bin())
            .args(["train", "--dataset", setup.file("dataset").to_str().unwrap(), "--resume"])
            .args(["--out", ckpt.to_str().unwrap()])
            .args(extra)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", stderr(&out));
        stderr(&out)
    };
    let log = resume(&["--steps", "30", "--until", "14"]);
    assert!(log.contains("steps 12→14 of 30"), "{log}");
    assert_eq!(read_json(&ckpt.join("training.json"))["step"], 14);
    assert_eq!(read_json(&ckpt.join("config.json"))["train"]["steps"], 30);
    // A warm start (--init) goes on from the weights and the step, into a
    // new directory, with optimiser moments of its own.
    let warm = setup.file("warm");
    let out = Command::new(bin())
        .args(["train", "--dataset", setup.file("dataset").to_str().unwrap(), "--until", "16"])
        .args(["--init", ckpt.to_str().unwrap(), "--out", warm.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stderr(&out).contains("steps 14→16 of 30"), "{}", stderr(&out));
    let state = read_json(&warm.join("training.json"));
    assert_eq!((state["step"].as_u64(), state["main_steps"].as_u64()), (Some(16), Some(2)), "{state}");
    assert_eq!(read_json(&ckpt.join("training.json"))["step"], 14, "the source is left as it was");
    // The checkpoint says what it learned from (a stand-in recording: no sim seeds).
    let data = read_json(&ckpt.join("training_data.json"));
    assert_eq!(
        (data["episodes"].as_u64(), data["sim_seeds"].as_array().map(|s| s.len())),
        (Some(1), Some(0)),
        "{data}"
    );

    // predict with given noise is deterministic; imagine adds the tokens.
    let dev = Device::Cpu;
    let mut input = HashMap::new();
    input.insert("image".to_string(), Tensor::rand(0f32, 1f32, (2, 1, 3, 80, 120), &dev).unwrap());
    input.insert("qpos".to_string(), Tensor::randn(0f32, 1f32, (2, 14), &dev).unwrap());
    input.insert("noise".to_string(), Tensor::randn(0f32, 1f32, (2, chunk, dim), &dev).unwrap());
    let in_path = setup.file("in.safetensors");
    candle_core::safetensors::save(&input, &in_path).unwrap();
    let predict = |out: &str, imagine: bool| {
        let mut cmd = Command::new(bin());
        cmd.args(["policy", "predict", "--checkpoint", ckpt.to_str().unwrap(), "--input", in_path.to_str().unwrap()]);
        cmd.args(["--output", setup.file(out).to_str().unwrap()]);
        if imagine {
            cmd.arg("--imagine");
        }
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        candle_core::safetensors::load(setup.file(out), &dev).unwrap()
    };
    let a = predict("a.safetensors", false);
    let b = predict("b.safetensors", false);
    assert_eq!(a["actions"].dims(), &[2, chunk, dim]);
    assert_eq!(a["actions"].to_vec3::<f32>().unwrap(), b["actions"].to_vec3::<f32>().unwrap());
    let n = a["actions_normalized"].flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(n.iter().all(|x| x.abs() <= 1.0 + 1e-5));
    assert!(!a.contains_key("tokens"));
    let i = predict("i.safetensors", true);
    assert_eq!(i["tokens"].dims()[0], 2);
    let (pa, ia) = (a["actions"].to_vec3::<f32>().unwrap(), i["actions"].to_vec3::<f32>().unwrap());
    let d = pa
        .iter()
        .flatten()
        .flatten()
        .zip(ia.iter().flatten().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(d < 1e-4, "unidirectional attention: imagine's actions equal predict's ({d})");

    // `policy fit` against the one recorded episode: its mean chunk is that
    // episode's own, so the blind column is exactly 0 and the policy's is not.
    let dataset = setup.file("dataset");
    let fit = |frames: &str| {
        Command::new(bin())
            .args(["policy", "fit", "--checkpoint", ckpt.to_str().unwrap(), "--dataset", dataset.to_str().unwrap()])
            .args(["--frames", frames, "--json"])
            .output()
            .unwrap()
    };
    let o = fit("0,5");
    assert!(o.status.success(), "{}", stderr(&o));
    let rows: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 2, "{rows:?}");
    for r in rows {
        assert_eq!(r["episodes"], 1, "{r}");
        let values = |k: &str| r[k].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect::<Vec<_>>();
        assert!(values("blind").iter().all(|&v| v == 0.0), "{r}");
        assert_eq!(values("policy_per_dim").len(), dim, "{r}");
        assert!(values("policy").iter().all(|&v| v.is_finite() && v > 0.0), "{r}");
    }
    let o = fit("100000");
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no episode reaches any of the frames [100000]"), "{}", stderr(&o));

    // A run in policy mode, e-stopped and resumed by the operator: chunks
    // arrive, the e-stop reaches both followers, the report has the latency.
    let (report, control) = (setup.file("run.json"), setup.file("control.txt"));
    std::fs::write(&control, "2 estop\n3.5 policy\n").unwrap();
    let args = ["--policy", ckpt.to_str().unwrap(), "--duration", "6", "--report", report.to_str().unwrap()];
    let out = wait_output(
        setup.spawn(&[&args[..], &["--control", control.to_str().unwrap()]].concat()),
        Duration::from_secs(60),
    );
    let r = read_json(&report);
    assert!(out.status.success(), "{}\n{:#}", stderr(&out), r["failures"]);
    let chunks = r["policy"]["chunks"].as_u64().unwrap();
    assert!(chunks >= 3, "{:#}", r["policy"]);
    let p50 = r["policy"]["inference_ms"]["p50"].as_f64().unwrap();
    assert!(p50 > 0.0 && p50 < 2000.0, "{:#}", r["policy"]);
    assert_eq!(mode_events(&r), ["mode policy", "mode estop", "mode policy", "mode hold"], "{:#}", r["events"]);
    let acks = r["events"].as_array().unwrap().iter().filter(|e| e["what"] == "follower e-stopped").count();
    assert_eq!(acks, 2, "both followers acknowledge the e-stop: {:#}", r["events"]);
}

#[test]
fn a_broken_policy_checkpoint_stops_the_run_at_once() {
    let _serial = serial();
    let setup = TestSetup::from_asset("standin.toml", "policy-broken", |t| t);
    let ckpt = setup.file("ckpt");
    std::fs::create_dir_all(&ckpt).unwrap();
    std::fs::write(ckpt.join("config.json"), "{\"preset\": \"tiny\"}").unwrap();
    let out =
        wait_output(setup.spawn(&["--policy", ckpt.to_str().unwrap(), "--duration", "5"]), Duration::from_secs(30));
    assert!(!out.status.success());
    let e = stderr(&out);
    assert!(e.contains("config.json") && e.contains("missing field"), "{e}");
}

#[test]
fn act_hdf5_episodes_train_and_bad_cameras_are_named() {
    use foresight_data::{CameraFrames, Episode};
    let dir = scratch("policy-hdf5");
    std::fs::create_dir_all(dir.join("act")).unwrap();
    for k in 0..2 {
        let n = 12;
        let e = Episode {
            index: k,
            task: String::new(),
            fps: 50,
            timestamps: vec![],
            states: (0..n).map(|i| vec![i as f32 * 0.1; 6]).collect(),
            actions: (0..n).map(|i| vec![i as f32 * 0.1 + 0.05; 6]).collect(),
            images: vec![CameraFrames {
                camera: "top".into(),
                width: 64,
                height: 48,
                frames: (0..n).map(|i| vec![(i * 20) as u8; 64 * 48 * 3]).collect(),
            }],
            sim_seed: None,
        };
        foresight_data::hdf5::write_act_episode(&dir.join(format!("act/episode_{k}.hdf5")), &e).unwrap();
    }
    let train = |extra: &[&str]| {
        Command::new(bin())
            .args(["train", "--dataset", dir.join("act").to_str().unwrap(), "--preset", "tiny", "--steps", "3"])
            .args(["--out", dir.join("ckpt").to_str().unwrap()])
            .args(extra)
            .output()
            .unwrap()
    };
    let out = train(&[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let config = read_json(&dir.join("ckpt/config.json"));
    assert_eq!(
        (config["state_dim"].as_u64(), config["action_dim"].as_u64()),
        (Some(6), Some(6)),
        "sizes follow the data"
    );
    let stats = read_json(&dir.join("ckpt/stats.json"));
    assert!((stats["action_max"][0].as_f64().unwrap() - 1.15).abs() < 1e-5, "{stats}");

    let out = train(&["--camera", "wrist"]);
    assert!(!out.status.success());
    let e = stderr(&out);
    assert!(e.contains("no camera `wrist`") && e.contains("top"), "{e}");
}

#[test]
fn bench_products_measures_every_kernel_it_names() {
    let out =
        Command::new(bin()).args(["bench", "products", "--preset", "tiny", "--runs", "1", "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let kernel = report["f32_kernel"].as_str().unwrap();
    let shapes = report["shapes"].as_array().unwrap();
    // predict's and imagine's rows, three layer shapes each.
    assert_eq!(shapes.len(), 6, "{report}");
    for shape in shapes {
        let gflops = shape["gflops"].as_object().unwrap();
        assert!(gflops.values().all(|g| g.as_f64().unwrap() > 0.0), "{shape}");
        // The kernel the decoder uses here is among those measured.
        assert!(gflops.contains_key(kernel), "{kernel} not in {shape}");
    }
    // The convolution products: the stem's and each stage's three, on the
    // library and (on an AVX-512 CPU) the tile; none without a library.
    let general = report["general"].as_array().unwrap();
    let runs_here = report["general_kernel"].as_str().unwrap();
    assert_eq!(general.len(), if report["blas"] == "candle gemm" { 0 } else { 15 }, "{report}");
    for product in general {
        let gflops = product["gflops"].as_object().unwrap();
        assert!(gflops.values().all(|g| g.as_f64().unwrap() > 0.0), "{product}");
        assert!(gflops.keys().any(|name| runs_here.starts_with(name.as_str())), "{runs_here} not in {product}");
    }
}
