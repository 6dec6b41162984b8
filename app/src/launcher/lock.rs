//! Two lock files per setup keep runs apart:
//! - `run.lock`: held exclusively by the one launcher of the setup;
//! - `nodes.lock`: held shared by every node process for its whole life.
//!
//! A new launcher takes `nodes.lock` exclusively (waiting a little) before it
//! removes stale shared memory, so it never deletes what a live node uses.
//! The kernel drops a lock when its process dies, even by SIGKILL. The locks
//! are std's (`File::try_lock`, `flock(2)` on Linux).

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use foresight_runtime::bus::run_dir;

fn open(setup: &str, file: &str) -> anyhow::Result<(File, PathBuf)> {
    let dir = run_dir(setup);
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let path = dir.join(file);
    let f = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    Ok((f, path))
}

#[derive(Clone, Copy)]
enum Lock {
    Exclusive,
    Shared,
}

/// Whether the lock was taken now; an error other than "held elsewhere" counts as not taken.
fn try_lock(f: &File, lock: Lock) -> bool {
    match lock {
        Lock::Exclusive => f.try_lock().is_ok(),
        Lock::Shared => f.try_lock_shared().is_ok(),
    }
}

fn lock_within(f: &File, lock: Lock, timeout: Duration) -> bool {
    let start = Instant::now();
    loop {
        if try_lock(f, lock) {
            return true;
        }
        if start.elapsed() > timeout {
            return false;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The launcher's claim on a setup.
pub struct RunLock {
    _run: File,
}

impl RunLock {
    pub fn acquire(setup: &str) -> anyhow::Result<RunLock> {
        let (mut run, path) = open(setup, "run.lock")?;
        if !try_lock(&run, Lock::Exclusive) {
            let mut pid = String::new();
            let _ = run.read_to_string(&mut pid);
            bail!(
                "another `foresight run` of setup `{setup}` is active (pid {}); stop it first, or give this setup another `name`",
                pid.trim()
            );
        }
        run.set_len(0)?;
        run.rewind()?;
        write!(run, "{}", std::process::id()).with_context(|| format!("cannot write {}", path.display()))?;
        let (nodes, nodes_path) = open(setup, "nodes.lock")?;
        if !lock_within(&nodes, Lock::Exclusive, Duration::from_secs(5)) {
            bail!(
                "processes of an earlier run of setup `{setup}` are still alive and hold {}; stop them (`fuser -k {}`)",
                nodes_path.display(),
                nodes_path.display()
            );
        }
        // Released here: the nodes about to start take it shared.
        drop(nodes);
        Ok(RunLock { _run: run })
    }
}

/// A node process's share of its setup's `nodes.lock`.
pub struct NodeLock {
    _nodes: File,
}

impl NodeLock {
    pub fn acquire(setup: &str) -> anyhow::Result<NodeLock> {
        let (nodes, path) = open(setup, "nodes.lock")?;
        if !lock_within(&nodes, Lock::Shared, Duration::from_secs(5)) {
            bail!("cannot share {}: a launcher is cleaning up setup `{setup}`", path.display());
        }
        Ok(NodeLock { _nodes: nodes })
    }
}
