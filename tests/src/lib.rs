//! Helpers for end-to-end tests: find the built `foresight`, give each test
//! its own copy of a setup (its own bus), run it, and inspect what it left.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// The workspace root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The `foresight` binary: `$FORESIGHT_BIN`, else next to this test binary.
pub fn bin() -> PathBuf {
    if let Some(p) = std::env::var_os("FORESIGHT_BIN") {
        return PathBuf::from(p);
    }
    // target/<profile>/deps/<test> → target/<profile>/foresight
    let exe = std::env::current_exe().unwrap();
    let path = exe.parent().and_then(Path::parent).unwrap().join("foresight");
    assert!(
        path.exists(),
        "{} does not exist: build it first (`cargo build -p foresight`) or set FORESIGHT_BIN",
        path.display()
    );
    path
}

/// End-to-end runs share two cores; one at a time keeps their timing honest.
pub fn serial() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// A localhost port to listen on that no other test's connection can take.
pub fn free_port() -> u16 {
    foresight_runtime::local_port::free_local_port().expect("a free localhost port")
}

/// A scratch directory for one test, emptied first.
pub fn scratch(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("foresight-e2e-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A copy of a shipped setup under a name of its own, with `edit` applied.
pub struct TestSetup {
    pub name: String,
    pub path: PathBuf,
    pub dir: PathBuf,
}

impl TestSetup {
    pub fn from_asset(asset: &str, test: &str, edit: impl FnOnce(String) -> String) -> TestSetup {
        let text = std::fs::read_to_string(root().join("assets/setups").join(asset)).unwrap();
        let dir = scratch(test);
        let name = format!("t{}-{}", std::process::id() % 100_000, test);
        let original = text.lines().find(|l| l.starts_with("name = ")).expect("setup has a name").to_string();
        let text = edit(text.replacen(&original, &format!("name = \"{name}\""), 1));
        // Paths in a setup are relative to its file, which moves to `dir`.
        let text = text.replace("\"../", &format!("\"{}/", root().join("assets").display()));
        let path = dir.join("setup.toml");
        std::fs::write(&path, text).unwrap();
        TestSetup { name, path, dir }
    }

    pub fn file(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// `foresight run --setup <this> --headless <args…>`, not waited for.
    pub fn spawn(&self, args: &[&str]) -> Child {
        self.spawn_env(args, &[])
    }

    /// Like [`TestSetup::spawn`], with extra environment variables.
    pub fn spawn_env(&self, args: &[&str], env: &[(&str, &str)]) -> Child {
        Command::new(bin())
            .envs(env.iter().copied())
            .args(["run", "--setup"])
            .arg(&self.path)
            .arg("--headless")
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    }

    /// Every live process started with this setup's file (launcher and nodes).
    pub fn processes(&self) -> Vec<(i32, String)> {
        let needle = self.path.to_string_lossy().into_owned();
        processes_matching(|cmd| cmd.contains(&needle))
    }

    /// The pid of one node's process.
    pub fn node_pid(&self, name: &str) -> Option<i32> {
        let named = |c: &str| {
            let words: Vec<&str> = c.split(' ').collect();
            words.windows(2).any(|w| w == ["--name", name])
        };
        self.processes().into_iter().find(|(_, c)| c.contains(" node ") && named(c)).map(|(p, _)| p)
    }

    pub fn shm_files(&self) -> Vec<String> {
        foresight_runtime::bus::shm_files(&self.name)
    }
}

impl Drop for TestSetup {
    fn drop(&mut self) {
        for (pid, _) in self.processes() {
            // SAFETY: plain kill(2); a test must not leave processes behind.
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
    }
}

/// Live processes whose command line (args joined by spaces) matches.
pub fn processes_matching(f: impl Fn(&str) -> bool) -> Vec<(i32, String)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(raw) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        // Zombies have an empty command line; they are not running.
        if raw.is_empty() {
            continue;
        }
        let cmd = raw
            .split(|&b| b == 0)
            .filter(|s| !s.is_empty())
            .map(|s| String::from_utf8_lossy(s).into_owned())
            .collect::<Vec<_>>()
            .join(" ");
        if f(&cmd) {
            out.push((pid, cmd));
        }
    }
    out
}

/// Waits for `child` at most `timeout`, then kills it and panics.
pub fn wait_output(child: Child, timeout: Duration) -> Output {
    try_wait_output(child, timeout).unwrap_or_else(|why| panic!("{why}"))
}

/// Waits for `child` at most `timeout`; past it, kills it and says how
/// long it ran and what it wrote to stderr before it hung.
pub fn try_wait_output(child: Child, timeout: Duration) -> Result<Output, String> {
    let pid = child.id() as i32;
    let start = Instant::now();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(timeout) {
        Ok(out) => Ok(out.unwrap()),
        Err(_) => {
            // SAFETY: plain kill(2).
            unsafe { libc::kill(pid, libc::SIGKILL) };
            let said = match rx.recv_timeout(Duration::from_secs(5)) {
                Ok(Ok(out)) => String::from_utf8_lossy(&out.stderr).into_owned(),
                _ => "(its output could not be read)".into(),
            };
            Err(format!(
                "foresight did not finish within {:?} (started {:?} ago); its stderr:\n{said}",
                timeout,
                start.elapsed()
            ))
        }
    }
}

/// The `mode …` events of a run's report, in order.
pub fn mode_events(report: &serde_json::Value) -> Vec<String> {
    report["events"]
        .as_array()
        .map(|events| {
            events
                .iter()
                .filter_map(|e| e["what"].as_str())
                .filter(|w| w.starts_with("mode "))
                .map(str::to_string)
                .collect()
        })
        .unwrap_or_default()
}

pub fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

/// Waits until `f` holds, up to `timeout`.
pub fn eventually(timeout: Duration, f: impl Fn() -> bool) -> bool {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    f()
}

/// What an `.rrd` file holds: entity path → rows logged.
pub fn rrd_entities(path: &Path) -> std::collections::BTreeMap<String, usize> {
    use re_log_encoding::DecoderApp;
    use rerun::log::{Chunk, LogMsg};
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut entities = std::collections::BTreeMap::new();
    for msg in DecoderApp::decode_eager(file).expect("an rrd file") {
        if let LogMsg::ArrowMsg(_, arrow) = msg.expect("a decodable message") {
            let chunk = Chunk::from_arrow_msg(&arrow).expect("a chunk");
            *entities.entry(chunk.entity_path().to_string()).or_insert(0) += chunk.num_rows();
        }
    }
    entities
}

/// `foresight calibrate` of `arm`, with Enter pressed after each of `waits`
/// (seconds; one per step), its calibration files in `dir`.
pub fn calibrate(setup: &TestSetup, arm: &str, dir: &Path, waits: &[f64]) -> Output {
    use std::io::Write;
    let mut child = Command::new(bin())
        .args(["calibrate", "--setup", setup.path.to_str().unwrap(), "--arm", arm])
        .env("FORESIGHT_CALIBRATION_DIR", dir)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    for wait in waits {
        std::thread::sleep(Duration::from_secs_f64(*wait));
        stdin.write_all(b"\n").unwrap();
    }
    wait_output(child, Duration::from_secs(30))
}
