//! Two lock files per setup keep runs apart:
//! - `run.lock`: held exclusively by the one launcher of the setup;
//! - `nodes.lock`: held shared by every node process for its whole life.
//!
//! A new launcher takes `nodes.lock` exclusively (waiting a little) before it
//! removes stale shared memory, so it never deletes what a live node uses.
//! The kernel drops a lock when its process dies, even by SIGKILL.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use foresight_core::bus::run_dir;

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

fn try_flock(f: &File, op: libc::c_int) -> bool {
    // SAFETY: valid open descriptor.
    unsafe { libc::flock(f.as_raw_fd(), op | libc::LOCK_NB) == 0 }
}

fn flock_within(f: &File, op: libc::c_int, timeout: Duration) -> bool {
    let start = Instant::now();
    loop {
        if try_flock(f, op) {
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
        if !try_flock(&run, libc::LOCK_EX) {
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
        if !flock_within(&nodes, libc::LOCK_EX, Duration::from_secs(5)) {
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
        if !flock_within(&nodes, libc::LOCK_SH, Duration::from_secs(5)) {
            bail!("cannot share {}: a launcher is cleaning up setup `{setup}`", path.display());
        }
        Ok(NodeLock { _nodes: nodes })
    }
}
