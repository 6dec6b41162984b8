//! LeRobotDataset v3.0: write → read round trips, the files' schema, and
//! what a crash leaves and `verify` repairs.

use std::path::PathBuf;

use foresight_data::v3::{self, CameraSpec, DatasetSpec, DatasetWriter};
use foresight_data::video::VideoSettings;
use foresight_data::EpisodeSource;

const W: u32 = 64;
const H: u32 = 48;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("foresight-data-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn spec() -> DatasetSpec {
    DatasetSpec {
        fps: 50,
        robot_type: "test".into(),
        state_names: (0..3).map(|i| format!("s{i}")).collect(),
        action_names: (0..3).map(|i| format!("a{i}")).collect(),
        cameras: vec![
            CameraSpec { name: "top".into(), width: W, height: H },
            CameraSpec { name: "wrist".into(), width: W, height: H },
        ],
    }
}

/// A smooth image that moves with `k` (codecs like smooth images).
fn image(k: usize, cam: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity((W * H * 3) as usize);
    for y in 0..H as usize {
        for x in 0..W as usize {
            v.extend([((x * 4 + k * 3) % 256) as u8, ((y * 5 + cam * 80) % 256) as u8, 128]);
        }
    }
    v
}

/// Measured times: 20 ms with a little jitter, and one late frame.
fn times(n: usize) -> Vec<u64> {
    let mut t = 1_000_000_000u64;
    (0..n)
        .map(|k| {
            t += 20_000_000 + (k as u64 % 3) * 300_000 + if k == 10 { 15_000_000 } else { 0 };
            t
        })
        .collect()
}

fn record(w: &mut DatasetWriter, task: &str, n: usize, offset: f32) -> v3::EpisodeSummary {
    let mut ep = w.begin(task).unwrap();
    for (k, t) in times(n).into_iter().enumerate() {
        let s = [k as f32 * 0.1 + offset, -1.5, 2.25];
        let a = [k as f32 * 0.1 + offset + 0.01, -1.5, 2.0];
        let (i0, i1) = (image(k, 0), image(k, 1));
        ep.add_frame(t, &s, &a, &[&i0, &i1]).unwrap();
    }
    w.commit(ep.finish().unwrap()).unwrap()
}

#[test]
fn round_trip_keeps_states_actions_and_measured_timestamps() {
    let root = scratch("round-trip");
    let mut w = DatasetWriter::open(&root, spec(), VideoSettings::default()).unwrap();
    let s0 = record(&mut w, "pick the cube", 30, 0.0);
    let s1 = {
        let mut ep = w.begin("pick the cube").unwrap();
        ep.set_sim_seed(41);
        for (k, t) in times(25).into_iter().enumerate() {
            let s = [k as f32 * 0.1 + 100.0, -1.5, 2.25];
            let a = [k as f32 * 0.1 + 100.0 + 0.01, -1.5, 2.0];
            ep.add_frame(t, &s, &a, &[&image(k, 0), &image(k, 1)]).unwrap();
        }
        w.commit(ep.finish().unwrap()).unwrap()
    };
    assert_eq!((s0.frames, s1.frames, s1.index), (30, 25, 1));
    assert_eq!(s0.off_period_frames, 1, "the one late frame: {s0:?}");
    assert!(s0.max_period_error_s > 0.014, "{s0:?}");

    let ds = v3::Dataset::open(&root).unwrap();
    assert_eq!((ds.len(), ds.total_frames(), ds.tasks()), (2, 55, &["pick the cube".to_string()][..]));
    let e = ds.episode(1, true).unwrap();
    assert_eq!(e.states[3], vec![100.3, -1.5, 2.25]);
    assert_eq!((ds.episode(0, false).unwrap().sim_seed, e.sim_seed), (None, Some(41)), "sim seeds");
    assert_eq!(e.actions[24], vec![100.0 + 24.0 * 0.1 + 0.01, -1.5, 2.0]);
    let measured: Vec<f64> = {
        let t = times(25);
        t.iter().map(|x| (x - t[0]) as f64 / 1e9).collect()
    };
    for (got, want) in e.timestamps.iter().zip(&measured) {
        assert!((got - want).abs() < 1e-5, "timestamp {got} vs measured {want}");
    }
    assert_eq!(e.images.len(), 2);
    for (k, frame) in e.images[1].frames.iter().enumerate() {
        let want = image(k, 1);
        let err: f64 =
            frame.iter().zip(&want).map(|(a, b)| (*a as f64 - *b as f64).abs()).sum::<f64>() / want.len() as f64;
        assert!(err < 10.0, "frame {k}: mean abs error {err} (yuv420p, crf 23)");
    }
    let report = v3::verify(&root, false).unwrap();
    assert!(report.ok, "{report:?}");
    assert_eq!((report.episodes, report.frames), (2, 55));

    // Appending later continues the indices.
    drop(w);
    let mut w = DatasetWriter::open(&root, spec(), VideoSettings::default()).unwrap();
    record(&mut w, "stack the cups", 10, 0.0);
    let ds = v3::Dataset::open(&root).unwrap();
    assert_eq!((ds.len(), ds.tasks().len()), (3, 2));
    assert_eq!(ds.rows(2).unwrap().index[0], 55);
    assert_eq!(ds.rows(2).unwrap().task_index[0], 1);
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn info_and_parquet_schemas_carry_the_v3_fields() {
    let root = scratch("schema");
    let mut w = DatasetWriter::open(&root, spec(), VideoSettings::default()).unwrap();
    record(&mut w, "t", 12, 0.0);
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(
        (info["fps"].as_u64(), info["total_episodes"].as_u64(), info["total_frames"].as_u64()),
        (Some(50), Some(1), Some(12))
    );
    assert_eq!(info["data_path"], "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet");
    assert_eq!(info["video_path"], "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4");
    let f = &info["features"];
    assert_eq!(f["observation.state"]["dtype"], "float32");
    assert_eq!(f["observation.state"]["shape"], serde_json::json!([3]));
    assert_eq!(f["observation.images.top"]["dtype"], "video");
    assert_eq!(f["observation.images.top"]["shape"], serde_json::json!([H, W, 3]));
    assert_eq!(f["observation.images.top"]["info"]["video.codec"], "h264");
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        assert_eq!(f[k]["dtype"], "int64", "{k}");
    }
    assert_eq!(f["timestamp"]["dtype"], "float32");

    use parquet::file::reader::{FileReader, SerializedFileReader};
    let file = std::fs::File::open(root.join("data/chunk-000/file-000.parquet")).unwrap();
    let schema = SerializedFileReader::new(file).unwrap().metadata().file_metadata().schema_descr_ptr();
    let cols: Vec<String> = schema.columns().iter().map(|c| c.path().string()).collect();
    for want in [
        "observation.state.list.item",
        "action.list.item",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ] {
        assert!(cols.iter().any(|c| c == want), "{want} in {cols:?}");
    }
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("meta/stats.json")).unwrap()).unwrap();
    assert_eq!(stats["observation.state"]["count"], serde_json::json!([12]));
    assert_eq!(stats["observation.images.top"]["mean"].as_array().unwrap().len(), 3);
    assert!(stats["action"]["q99"].is_array());
    let meta = std::fs::File::open(root.join("meta/tasks.parquet")).unwrap();
    let kv = SerializedFileReader::new(meta).unwrap().metadata().file_metadata().key_value_metadata().cloned().unwrap();
    let pandas = kv.iter().find(|k| k.key == "pandas").and_then(|k| k.value.clone()).unwrap();
    assert!(pandas.contains("\"index_columns\":[\"task\"]"), "{pandas}");
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn an_interrupted_episode_is_found_and_removed_and_earlier_ones_stay() {
    let root = scratch("crash");
    let mut w = DatasetWriter::open(&root, spec(), VideoSettings::default()).unwrap();
    record(&mut w, "t", 15, 0.0);
    // Recording the second when the process "dies": staging exists, and a
    // commit got as far as moving a video and the rows into place.
    let mut ep = w.begin("t").unwrap();
    for (k, t) in times(5).into_iter().enumerate() {
        ep.add_frame(t, &[0.0; 3], &[0.0; 3], &[&image(k, 0), &image(k, 1)]).unwrap();
    }
    std::mem::forget(ep);
    std::fs::create_dir_all(root.join("data/chunk-000")).unwrap();
    std::fs::copy(root.join("data/chunk-000/file-000.parquet"), root.join("data/chunk-000/file-001.parquet")).unwrap();

    // The committed episode still reads.
    let ds = v3::Dataset::open(&root).unwrap();
    assert_eq!((ds.len(), ds.total_frames()), (1, 15));
    let report = v3::verify(&root, false).unwrap();
    assert!(!report.ok);
    assert!(report.problems.iter().any(|p| p.contains(".staging")), "{report:?}");
    assert!(report.problems.iter().any(|p| p.contains("never committed")), "{report:?}");
    let fixed = v3::verify(&root, true).unwrap();
    assert!(fixed.ok, "{fixed:?}");
    assert_eq!(fixed.repaired.len(), 2, "{fixed:?}");
    assert!(!root.join("data/chunk-000/file-001.parquet").exists());
    assert!(v3::verify(&root, false).unwrap().ok);
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn wrong_frames_and_other_features_are_refused() {
    let root = scratch("refuse");
    let mut w = DatasetWriter::open(&root, spec(), VideoSettings::default()).unwrap();
    let mut ep = w.begin("t").unwrap();
    let err = ep.add_frame(1, &[0.0; 2], &[0.0; 3], &[&image(0, 0), &image(0, 1)]).unwrap_err().to_string();
    assert!(err.contains("2 state") && err.contains("has 3"), "{err}");
    let err = ep.add_frame(1, &[0.0; 3], &[0.0; 3], &[&image(0, 0), &[0u8; 10]]).unwrap_err().to_string();
    assert!(err.contains("camera 1 sent 10 bytes"), "{err}");
    w.discard(ep).unwrap();
    record(&mut w, "t", 5, 0.0);
    drop(w);
    let mut other = spec();
    other.state_names.push("extra".into());
    let err = DatasetWriter::open(&root, other, VideoSettings::default()).err().unwrap().to_string();
    assert!(err.contains("meta/info.json") && err.contains("other features"), "{err}");
    std::fs::remove_dir_all(&root).unwrap();
}
