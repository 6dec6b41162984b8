//! The policy in charge of the simulated ALOHA world, through the real
//! binary: `foresight eval` plays fresh episodes on its own seeds in
//! lockstep, the followers are told exactly the executed chunks' actions,
//! and the same seed gives the same actions however busy the machine is.

use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use foresight_e2e::*;
use foresight_runtime::bus::{topic, Bus};
use foresight_runtime::msg::{ActionChunk, ArmCommand};

fn small_camera(t: String) -> String {
    t.replace("width = 640, height = 480", "width = 160, height = 120")
}

fn tiny_policy() -> PathBuf {
    root().join("assets/policy/sim-tiny")
}

/// `foresight eval` of the shipped tiny policy on `setup`, not waited for.
fn spawn_eval(setup: &TestSetup, args: &[&str], report: &std::path::Path) -> std::process::Child {
    Command::new(bin())
        .args(["eval", "--setup", setup.path.to_str().unwrap(), "--policy", tiny_policy().to_str().unwrap()])
        .args(args)
        .arg("--report")
        .arg(report)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

/// Chunks and the two followers' commands as published, with their publish times.
#[derive(Default)]
struct Heard {
    chunks: Vec<ActionChunk>,
    left: Vec<ArmCommand>,
    right: Vec<ArmCommand>,
}

/// Listens on a run's bus (once its nodes are up) until `stop` is set.
fn listen(setup: String, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<Heard> {
    std::thread::spawn(move || {
        let started = Instant::now();
        // The launcher clears the world's stale files first: open it once the policy runs.
        while !stop.load(Ordering::SeqCst)
            && processes_matching(|c| c.contains(" node policy ") && c.contains(&format!("/{setup}/"))).is_empty()
        {
            assert!(started.elapsed() < Duration::from_secs(60), "the policy node never started");
            std::thread::sleep(Duration::from_millis(5));
        }
        let bus = Bus::open(&setup, "test-listener").unwrap();
        let mut chunks = bus.subscriber::<ActionChunk>(topic::POLICY_CHUNK).unwrap();
        let mut left = bus.subscriber::<ArmCommand>(&topic::arm_command("left")).unwrap();
        let mut right = bus.subscriber::<ArmCommand>(&topic::arm_command("right")).unwrap();
        let mut heard = Heard::default();
        while !stop.load(Ordering::SeqCst) {
            while let Some(c) = chunks.try_recv().unwrap() {
                heard.chunks.push(c);
            }
            while let Some(c) = left.try_recv().unwrap() {
                heard.left.push(c);
            }
            while let Some(c) = right.try_recv().unwrap() {
                heard.right.push(c);
            }
            std::thread::sleep(Duration::from_micros(500));
        }
        heard
    })
}

/// Every command after an executed chunk is that chunk's next row (this
/// arm's columns), in order: open loop, one action per sim step. Commands or
/// chunks the listener missed (a full queue on a loaded machine) show as
/// gaps in their sequence numbers: a missed command skips as many rows, and
/// a window whose next chunk was missed is not checked. Returns how many
/// commands were checked.
fn commands_follow_chunks(chunks: &[ActionChunk], commands: &[ArmCommand], columns: std::ops::Range<usize>) -> usize {
    let executed: Vec<&ActionChunk> = chunks.iter().filter(|c| c.executing != 0).collect();
    let mut checked = 0;
    let mut last_seq = None::<u64>;
    for (i, chunk) in executed.iter().enumerate() {
        let Some(next) = executed.get(i + 1) else { continue };
        if next.header.sequence != chunk.header.sequence + 1 {
            continue;
        }
        let rows = chunk.rows();
        let sent: Vec<&ArmCommand> = commands
            .iter()
            .filter(|c| c.header.publish_ns > chunk.header.publish_ns && c.header.publish_ns < next.header.publish_ns)
            .filter(|c| !c.has(foresight_runtime::msg::arm_flags::HOLD))
            .collect();
        let Some(first) = sent.first() else { continue };
        // The first command heard is row 0 unless earlier ones were missed:
        // it is the row it equals, and the rest follow by sequence.
        let start = rows
            .iter()
            .position(|r| r[columns.clone()] == *first.positions())
            .unwrap_or_else(|| panic!("chunk {i}: the first command {:?} is no row of the chunk", first.positions()));
        for c in &sent {
            let k = start + (c.header.sequence - first.header.sequence) as usize;
            assert!(k < rows.len(), "chunk {i}: command {} past its {} actions", c.header.sequence, rows.len());
            assert_eq!(c.positions(), &rows[k][columns.clone()], "chunk {i}, action {k}");
            checked += 1;
        }
        if last_seq.is_some_and(|l| first.header.sequence == l + 1) {
            assert_eq!(start, 0, "chunk {i}: nothing was missed, so its first command is its first row");
        }
        last_seq = sent.last().map(|c| c.header.sequence);
    }
    checked
}

#[test]
fn eval_plays_fresh_episodes_on_its_own_seeds_and_the_followers_get_the_chunks() {
    let _serial = serial();
    let setup = TestSetup::from_asset("sim-transfer-cube.toml", "eval", small_camera);
    let report = setup.file("eval.json");
    let stop = Arc::new(AtomicBool::new(false));
    let listener = listen(format!("{}-eval", setup.name), stop.clone());
    let out =
        wait_output(spawn_eval(&setup, &["--episodes", "2", "--imagine-hz", "0"], &report), Duration::from_secs(300));
    stop.store(true, Ordering::SeqCst);
    let heard = listener.join().unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    let r = read_json(&report);
    assert_eq!(r["ok"], true, "{:#}", r["failures"]);

    let e = &r["eval"];
    assert_eq!((e["first_seed"].as_u64(), e["last_seed"].as_u64()), (Some(100_000), Some(100_001)), "{e:#}");
    assert_eq!(e["lockstep"], true);
    assert_eq!(e["execution"], "open loop, whole chunks");
    assert_eq!(e["precision"], "f32", "the checkpoint names none: {e:#}");
    let t = &r["task"];
    assert_eq!(t["episodes"], 2, "{t:#}");
    for (i, ep) in t["results"].as_array().unwrap().iter().enumerate() {
        assert_eq!(ep["seed"], 100_000 + i as u64, "{ep:#}");
        // Every step commanded by the policy: 401 steps, 8.02 s of simulated time.
        assert_eq!(ep["steps"], 401, "{ep:#}");
        assert!((ep["sim_s"].as_f64().unwrap() - 8.02).abs() < 1e-6, "{ep:#}");
    }
    // The chunk has 20 actions: 21 chunks per 401-step episode, executed open loop.
    let p = &r["policy"];
    assert!(p["executed_chunks"].as_u64().unwrap() >= 42, "{p:#}");
    assert_eq!(
        mode_events(&r),
        ["mode policy", "mode hold"],
        "the policy drives from the first step: {:#}",
        r["events"]
    );

    // What the followers were told is the chunks' rows, in order, joint for joint.
    let left = commands_follow_chunks(&heard.chunks, &heard.left, 0..7);
    let right = commands_follow_chunks(&heard.chunks, &heard.right, 7..14);
    assert!(left > 300 && right > 300, "checked {left} and {right} commands of {} chunks", heard.chunks.len());
}

/// One evaluated episode: its report.
fn eval_once(setup: &TestSetup, report: &str) -> serde_json::Value {
    let report = setup.file(report);
    let out = wait_output(spawn_eval(setup, &["--episodes", "1", "--seed", "7"], &report), Duration::from_secs(300));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    read_json(&report)
}

// It once failed about one run in four on 2 cores: the run's first sim step
// could fall between the policy's left and right commands (the right arm
// held, `follower holds: right` in the report). The sim now waits for every
// arm the mode's commander drives.
#[test]
fn the_same_seed_gives_the_same_actions_however_busy_the_machine() {
    let _serial = serial();
    let setup = TestSetup::from_asset("sim-transfer-cube.toml", "eval-det", small_camera);
    let quiet = eval_once(&setup, "quiet.json");
    // The second time, two threads spin beside it: inference and rendering
    // take longer, and in lockstep that changes nothing the policy does.
    let stop = Arc::new(AtomicBool::new(false));
    let hogs: Vec<_> = (0..2)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut x = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                }
                x
            })
        })
        .collect();
    let busy = eval_once(&setup, "busy.json");
    stop.store(true, Ordering::SeqCst);
    for h in hogs {
        h.join().unwrap();
    }
    let (q, b) = (&quiet["policy"], &busy["policy"]);
    assert!(q["executed_chunks"].as_u64().unwrap() >= 21, "{q:#}");
    assert_eq!(q["executed_chunks"], b["executed_chunks"]);
    assert_eq!(q["executed_digest"], b["executed_digest"], "same seed, same actions");
    assert_eq!(quiet["task"]["results"][0]["max_reward"], busy["task"]["results"][0]["max_reward"]);
    // With imagination on (the setup's 0.5 Hz of simulated time), the future frames came along.
    assert!(q["imagined"].as_u64().unwrap() >= 4, "{q:#}");
}
