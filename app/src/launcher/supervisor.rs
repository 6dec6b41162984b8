//! Starts node processes, forwards their logs, notices a death within one
//! poll (10 ms), restarts per the setup and stops everything on the way out.

use std::collections::{BTreeMap, VecDeque};
use std::io::{BufRead, BufReader};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use foresight_core::bus;
use foresight_core::clock::now_ns;
use foresight_core::setup::{NodeKind, NodeSpec, Restart, Setup};

use foresight_ui::NodeStatus;

use super::{Shared, SupervisorEvent};
use crate::report::NodeReport;
use crate::signals;

const POLL: Duration = Duration::from_millis(10);
/// A node that dies sooner than this after starting is broken, not unlucky:
/// restarting it would only repeat the failure.
const MIN_UPTIME: Duration = Duration::from_secs(1);
const LOG_TAIL: usize = 20;

/// Why a run ended.
#[derive(Debug)]
pub enum Outcome {
    Duration,
    /// The console finished what the run was for (all episodes).
    Finished,
    Signal(i32),
    /// The operator closed the window.
    WindowClosed,
    NodeLost(String),
    StartFailed(String),
}

impl Outcome {
    pub fn describe(&self) -> String {
        match self {
            Outcome::Duration => "duration reached".into(),
            Outcome::Finished => "all episodes played".into(),
            Outcome::Signal(s) => format!("signal {}", signal_name(*s)),
            Outcome::WindowClosed => "window closed".into(),
            Outcome::NodeLost(m) | Outcome::StartFailed(m) => m.clone(),
        }
    }

    /// A failure the report must carry, if this outcome is one.
    pub fn failure(&self) -> Option<String> {
        match self {
            Outcome::Duration | Outcome::Finished | Outcome::Signal(_) | Outcome::WindowClosed => None,
            Outcome::NodeLost(m) | Outcome::StartFailed(m) => Some(m.clone()),
        }
    }
}

fn signal_name(sig: i32) -> String {
    match sig {
        libc::SIGINT => "SIGINT".into(),
        libc::SIGTERM => "SIGTERM".into(),
        libc::SIGKILL => "SIGKILL".into(),
        libc::SIGSEGV => "SIGSEGV".into(),
        libc::SIGABRT => "SIGABRT".into(),
        libc::SIGBUS => "SIGBUS".into(),
        s => format!("signal {s}"),
    }
}

fn describe_exit(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(0), _) => "stopped".into(),
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(s)) => format!("killed by {}", signal_name(s)),
        _ => "ended".into(),
    }
}

struct Node {
    spec: NodeSpec,
    child: Option<Child>,
    started: Instant,
    restarts: u32,
    exit: String,
    history: Vec<String>,
    log_tail: Arc<Mutex<VecDeque<String>>>,
    forwarders: Vec<std::thread::JoinHandle<()>>,
}

impl Node {
    /// What the window shows of this node; `exit` is how it last ended.
    fn status(&self, running: bool, last_lines: Vec<String>) -> NodeStatus {
        NodeStatus {
            name: self.spec.name.clone(),
            kind: self.spec.kind.as_str().to_string(),
            running,
            restarts: self.restarts,
            exit: self.history.last().cloned(),
            last_lines,
        }
    }
}

pub struct Supervisor {
    exe: PathBuf,
    setup_path: PathBuf,
    setup_name: String,
    shared: Arc<Shared>,
    nodes: Vec<Node>,
    record: Option<foresight_core::setup::RecordOptions>,
    policy_checkpoint: Option<PathBuf>,
    policy_tokenizer: Option<PathBuf>,
}

impl Supervisor {
    pub fn new(setup: &Setup, shared: Arc<Shared>) -> anyhow::Result<Self> {
        let exe = std::env::current_exe().context("cannot find the foresight executable")?;
        let nodes = setup
            .nodes()
            .into_iter()
            .map(|spec| Node {
                spec,
                child: None,
                started: Instant::now(),
                restarts: 0,
                exit: "not started".into(),
                history: Vec::new(),
                log_tail: Arc::new(Mutex::new(VecDeque::new())),
                forwarders: Vec::new(),
            })
            .collect();
        Ok(Self {
            exe,
            setup_path: setup.path.clone(),
            setup_name: setup.name().to_string(),
            shared,
            nodes,
            record: setup.record.clone(),
            policy_checkpoint: setup.policy_checkpoint(),
            policy_tokenizer: setup.policy_tokenizer(),
        })
    }

    pub fn start_all(&mut self) -> anyhow::Result<()> {
        for i in 0..self.nodes.len() {
            self.spawn(i)?;
        }
        Ok(())
    }

    fn spawn(&mut self, i: usize) -> anyhow::Result<()> {
        let parent = std::process::id() as libc::pid_t;
        let node = &mut self.nodes[i];
        let mut cmd = Command::new(&self.exe);
        cmd.arg("node")
            .arg(node.spec.kind.as_str())
            .arg("--setup")
            .arg(&self.setup_path)
            .arg("--name")
            .arg(&node.spec.name)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if let (NodeKind::Recorder, Some(r)) = (node.spec.kind, &self.record) {
            cmd.env(crate::nodes::recorder::ENV_DIR, &r.dir);
            match r.episodes {
                Some(n) => cmd.env(crate::nodes::recorder::ENV_EPISODES, n.to_string()),
                None => cmd.env_remove(crate::nodes::recorder::ENV_EPISODES),
            };
        }
        if let (NodeKind::Policy, Some(dir)) = (node.spec.kind, &self.policy_checkpoint) {
            cmd.env(crate::nodes::policy::ENV_CHECKPOINT, dir);
        }
        if let (NodeKind::Policy, Some(dir)) = (node.spec.kind, &self.policy_tokenizer) {
            cmd.env(crate::nodes::policy::ENV_TOKENIZER, dir);
        }
        // SAFETY: only async-signal-safe calls between fork and exec.
        unsafe {
            cmd.pre_exec(move || {
                // Own process group: a terminal's Ctrl-C reaches only the
                // launcher, which then stops the nodes in order.
                libc::setpgid(0, 0);
                // If the launcher dies (even by SIGKILL), the node is told to stop.
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                if libc::getppid() != parent {
                    libc::_exit(1);
                }
                Ok(())
            });
        }
        let mut child = cmd
            .spawn()
            .with_context(|| format!("cannot start node `{}` ({})", node.spec.name, node.spec.kind.as_str()))?;
        let prefix = format!("[{}]", node.spec.name);
        node.forwarders.clear();
        if let Some(out) = child.stdout.take() {
            node.forwarders.push(forward(out, prefix.clone(), node.log_tail.clone()));
        }
        if let Some(err) = child.stderr.take() {
            node.forwarders.push(forward(err, prefix, node.log_tail.clone()));
        }
        node.child = Some(child);
        node.started = Instant::now();
        node.exit = "running".into();
        self.shared.set_node(node.status(true, Vec::new()));
        Ok(())
    }

    /// Supervises until the duration ends, a signal arrives or a node is lost.
    pub fn watch(&mut self, duration: Option<Duration>) -> Outcome {
        let start = Instant::now();
        loop {
            std::thread::sleep(POLL);
            if signals::stop_requested() {
                return Outcome::Signal(signals::received().unwrap_or(libc::SIGTERM));
            }
            if duration.is_some_and(|d| start.elapsed() >= d) {
                return Outcome::Duration;
            }
            if self.shared.finished() {
                return Outcome::Finished;
            }
            if self.shared.window_closed() {
                return Outcome::WindowClosed;
            }
            if let Some(lost) = self.poll() {
                return lost;
            }
        }
    }

    /// Reaps dead children; restarts them or says the run is lost.
    fn poll(&mut self) -> Option<Outcome> {
        for i in 0..self.nodes.len() {
            let node = &mut self.nodes[i];
            let Some(child) = node.child.as_mut() else {
                continue;
            };
            let status = match child.try_wait() {
                Ok(Some(status)) => status,
                Ok(None) => continue,
                Err(e) => return Some(Outcome::NodeLost(format!("cannot wait for node `{}`: {e}", node.spec.name))),
            };
            let at_ns = now_ns();
            let uptime = node.started.elapsed();
            node.child = None;
            for t in node.forwarders.drain(..) {
                let _ = t.join();
            }
            let exit = describe_exit(status);
            node.history.push(format!("{exit} after {:.1} s", uptime.as_secs_f64()));
            node.exit = exit.clone();
            tracing::warn!("node `{}` ({}) {exit}", node.spec.name, node.spec.kind.as_str());
            self.shared.push(SupervisorEvent::Down { node: node.spec.name.clone(), at_ns, exit: exit.clone() });

            let name = node.spec.name.clone();
            let tail: Vec<String> = node.log_tail.lock().expect("log tail").iter().cloned().collect();
            let last_line = tail.last().cloned().unwrap_or_default();
            self.shared.set_node(node.status(false, tail[tail.len().saturating_sub(8)..].to_vec()));
            if uptime < MIN_UPTIME && !status.success() {
                return Some(Outcome::StartFailed(format!(
                    "node `{name}` ({}) {exit} during start-up: {last_line}",
                    node.spec.kind.as_str()
                )));
            }
            let may_restart = node.spec.restart == Restart::OnFailure && node.restarts < node.spec.max_restarts;
            if !may_restart || status.success() {
                let why = if status.success() {
                    "ended on its own".to_string()
                } else if node.spec.restart == Restart::Never {
                    format!("{exit} (restart = \"never\")")
                } else {
                    format!("{exit} after {} restarts (max_restarts = {})", node.restarts, node.spec.max_restarts)
                };
                return Some(Outcome::NodeLost(format!("node `{name}` {why}")));
            }
            // Free the dead process's ports before its successor claims them.
            if let Err(e) = bus::cleanup_dead_nodes(&self.setup_name) {
                tracing::warn!("{e}");
            }
            self.nodes[i].restarts += 1;
            if let Err(e) = self.spawn(i) {
                return Some(Outcome::NodeLost(format!("{e:#}")));
            }
            tracing::info!(
                "node `{name}` restarted ({} of {})",
                self.nodes[i].restarts,
                self.nodes[i].spec.max_restarts
            );
            self.shared.push(SupervisorEvent::Restarted { node: name, at_ns: now_ns() });
        }
        None
    }

    /// SIGTERM to every node, SIGKILL to any still alive after `grace`.
    pub fn stop_all(&mut self, grace: Duration) {
        for node in &self.nodes {
            if let Some(child) = &node.child {
                // SAFETY: plain kill(2) on our own child.
                unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
            }
        }
        let deadline = Instant::now() + grace;
        loop {
            let mut alive = false;
            for node in &mut self.nodes {
                if let Some(child) = node.child.as_mut() {
                    match child.try_wait() {
                        Ok(Some(status)) => {
                            node.exit = describe_exit(status);
                            node.child = None;
                        }
                        _ => alive = true,
                    }
                }
            }
            if !alive {
                break;
            }
            if Instant::now() > deadline {
                for node in &mut self.nodes {
                    if let Some(mut child) = node.child.take() {
                        tracing::warn!("node `{}` ignored SIGTERM; killing it", node.spec.name);
                        let _ = child.kill();
                        node.exit = child.wait().map(describe_exit).unwrap_or_else(|e| e.to_string());
                    }
                }
                break;
            }
            std::thread::sleep(POLL);
        }
        for node in &mut self.nodes {
            for t in node.forwarders.drain(..) {
                let _ = t.join();
            }
        }
    }

    pub fn reports(&self) -> BTreeMap<String, NodeReport> {
        self.nodes
            .iter()
            .map(|n| {
                (
                    n.spec.name.clone(),
                    NodeReport {
                        kind: n.spec.kind.as_str().to_string(),
                        restarts: n.restarts,
                        exit: n.exit.clone(),
                        history: n.history.clone(),
                    },
                )
            })
            .collect()
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        // Never leave a node behind, whatever path led here.
        if self.nodes.iter().any(|n| n.child.is_some()) {
            self.stop_all(Duration::from_secs(2));
        }
    }
}

/// Copies a child's output to ours, line by line with its name in front,
/// and keeps the last lines for error messages.
fn forward(
    stream: impl std::io::Read + Send + 'static,
    prefix: String,
    tail: Arc<Mutex<VecDeque<String>>>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines() {
            let Ok(line) = line else { break };
            eprintln!("{prefix} {line}");
            let mut t = tail.lock().expect("log tail");
            if t.len() == LOG_TAIL {
                t.pop_front();
            }
            t.push_back(line);
        }
    })
}
