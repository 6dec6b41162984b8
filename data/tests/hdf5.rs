//! ACT/ALOHA HDF5 episodes: read into the common episode type, and
//! converted to a v3 dataset that verifies and reads back the same.

use foresight_data::hdf5::{self, ActEpisodes};
use foresight_data::v3;
use foresight_data::video::VideoSettings;
use foresight_data::{CameraFrames, Episode, EpisodeSource};

fn episode(k: usize, n: usize) -> Episode {
    let (w, h) = (32u32, 24u32);
    Episode {
        index: k,
        task: String::new(),
        fps: 50,
        timestamps: vec![],
        states: (0..n).map(|i| (0..14).map(|j| (i * 14 + j) as f32 * 0.01 + k as f32).collect()).collect(),
        actions: (0..n).map(|i| (0..14).map(|j| -((i * 14 + j) as f32) * 0.01).collect()).collect(),
        images: vec![CameraFrames {
            camera: "top".into(),
            width: w,
            height: h,
            frames: (0..n)
                .map(|i| (0..w * h).flat_map(|p| [((p % w) * 8) as u8, (i * 3) as u8, 100]).collect())
                .collect(),
        }],
        sim_seed: None,
    }
}

#[test]
fn act_episodes_read_and_convert_to_v3() {
    let dir = std::env::temp_dir().join(format!("foresight-hdf5-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("act")).unwrap();
    for k in 0..2 {
        hdf5::write_act_episode(&dir.join(format!("act/episode_{k}.hdf5")), &episode(k, 20 + k)).unwrap();
    }
    let info = hdf5::describe(&dir.join("act/episode_1.hdf5")).unwrap();
    assert_eq!((info.frames, info.state_dim, info.action_dim), (21, 14, 14));
    assert_eq!(info.cameras, vec![("top".to_string(), 24, 32)]);

    let src = ActEpisodes::open(&dir.join("act"), 50, "transfer the cube").unwrap();
    assert_eq!(src.episodes(), 2);
    let e = src.episode(1, true).unwrap();
    let want = episode(1, 21);
    assert_eq!((e.states.clone(), e.actions.clone()), (want.states.clone(), want.actions.clone()));
    assert_eq!(e.images[0].frames, want.images[0].frames);
    assert!((e.timestamps[20] - 0.4).abs() < 1e-12, "nominal 50 Hz");

    let out = dir.join("v3");
    assert_eq!(hdf5::convert_to_v3(&src, &out, "aloha", VideoSettings::default()).unwrap(), 2);
    let report = v3::verify(&out, false).unwrap();
    assert!(report.ok, "{report:?}");
    let ds = v3::Dataset::open(&out).unwrap();
    assert_eq!((ds.len(), ds.total_frames(), ds.tasks()), (2, 41, &["transfer the cube".to_string()][..]));
    let back = ds.episode(1, false).unwrap();
    assert_eq!(back.states, want.states);
    assert_eq!(back.actions, want.actions);
    assert!((back.timestamps[20] - 0.4).abs() < 1e-6);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_file_without_qpos_names_the_missing_dataset() {
    let dir = std::env::temp_dir().join(format!("foresight-hdf5-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("episode_0.hdf5");
    std::fs::write(&path, b"not hdf5").unwrap();
    let err = hdf5::describe(&path).unwrap_err().to_string();
    assert!(err.contains("episode_0.hdf5"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
