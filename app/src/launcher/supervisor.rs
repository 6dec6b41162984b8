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
use foresight_runtime::bus;
use foresight_runtime::clock::now_ns;
use foresight_runtime::restarts::RestartBudget;
use foresight_runtime::setup::{NodeKind, NodeSpec, Restart, Setup};
use nix::errno::Errno;
use nix::sys::signal::{self as nix_signal, Signal};
use nix::unistd::{getppid, Pid};

use foresight_ui::NodeStatus;

use super::cpu::CpuMeter;
use crate::report::NodeReport;
use crate::shared::{Shared, SupervisorEvent};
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
    match Signal::try_from(sig) {
        Ok(s) => s.as_str().to_string(),
        Err(_) => format!("signal {sig}"),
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
    restarts: RestartBudget,
    exit: String,
    history: Vec<String>,
    log_tail: Arc<Mutex<VecDeque<String>>>,
    forwarders: Vec<std::thread::JoinHandle<()>>,
    cpu: CpuMeter,
    /// Running when the run stopped (so how it then ended is the stop's doing).
    asked_to_stop: bool,
}

impl Node {
    /// What the window shows of this node; `exit` is how it last ended.
    fn status(&self, running: bool, last_lines: Vec<String>) -> NodeStatus {
        NodeStatus {
            name: self.spec.name.clone(),
            kind: self.spec.kind.as_str().to_string(),
            running,
            restarts: self.restarts.total(),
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
    record: Option<foresight_runtime::setup::RecordOptions>,
    /// The episodes the dataset held before the run (`--record`).
    record_base: u64,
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
                restarts: RestartBudget::new(spec.max_restarts, spec.restart_window_s),
                spec,
                child: None,
                started: Instant::now(),
                exit: "not started".into(),
                history: Vec::new(),
                log_tail: Arc::new(Mutex::new(VecDeque::new())),
                forwarders: Vec::new(),
                cpu: CpuMeter::default(),
                asked_to_stop: false,
            })
            .collect();
        Ok(Self {
            exe,
            setup_path: setup.path.clone(),
            setup_name: setup.name().to_string(),
            shared,
            nodes,
            record: setup.record.clone(),
            record_base: setup.record.as_ref().map_or(0, |r| foresight_data::v3::committed_episodes(&r.dir)),
            policy_checkpoint: setup.policy_checkpoint(),
            policy_tokenizer: setup.policy_tokenizer(),
        })
    }

    /// The episodes the dataset held before the run (0 without `--record`).
    pub fn record_base(&self) -> u64 {
        self.record_base
    }

    pub fn start_all(&mut self) -> anyhow::Result<()> {
        for i in 0..self.nodes.len() {
            self.spawn(i)?;
        }
        Ok(())
    }

    fn spawn(&mut self, i: usize) -> anyhow::Result<()> {
        let parent = Pid::this();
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
            cmd.arg("--record-dir").arg(&r.dir).arg("--record-base").arg(self.record_base.to_string());
            if let Some(n) = r.episodes {
                cmd.arg("--record-episodes").arg(n.to_string());
            }
        }
        if let (NodeKind::Policy, Some(dir)) = (node.spec.kind, &self.policy_checkpoint) {
            cmd.arg("--checkpoint").arg(dir);
        }
        if let (NodeKind::Policy, Some(dir)) = (node.spec.kind, &self.policy_tokenizer) {
            cmd.arg("--tokenizer").arg(dir);
        }
        // Own process group: a terminal's Ctrl-C reaches only the launcher,
        // which then stops the nodes in order.
        cmd.process_group(0);
        // SAFETY: only async-signal-safe calls between fork and exec (no allocation).
        unsafe {
            cmd.pre_exec(move || {
                // If the launcher dies (even by SIGKILL), the node is told to stop.
                nix::sys::prctl::set_pdeathsig(Signal::SIGTERM)?;
                // It died before that took effect: do not start an orphan.
                if getppid() != parent {
                    return Err(Errno::ESRCH.into());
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
                return Outcome::Signal(signals::received().unwrap_or(Signal::SIGTERM as i32));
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
                Ok(None) => {
                    node.cpu.sample(child.id(), false);
                    continue;
                }
                Err(e) => return Some(Outcome::NodeLost(format!("cannot wait for node `{}`: {e}", node.spec.name))),
            };
            let at_ns = now_ns();
            let uptime = node.started.elapsed();
            node.child = None;
            node.cpu.process_ended();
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
            let may_restart =
                !status.success() && node.spec.restart == Restart::OnFailure && node.restarts.try_take(at_ns);
            if !may_restart {
                let why = if status.success() {
                    "ended on its own".to_string()
                } else if node.spec.restart == Restart::Never {
                    format!("{exit} (restart = \"never\")")
                } else {
                    format!(
                        "{exit} after {} restarts within {} s (max_restarts = {} per restart_window_s; {} in the run)",
                        node.restarts.in_window(),
                        node.spec.restart_window_s,
                        node.spec.max_restarts,
                        node.restarts.total()
                    )
                };
                return Some(Outcome::NodeLost(format!("node `{name}` {why}")));
            }
            // Free the dead process's ports before its successor claims them.
            if let Err(e) = bus::cleanup_dead_nodes(&self.setup_name) {
                tracing::warn!("{e}");
            }
            if let Err(e) = self.spawn(i) {
                return Some(Outcome::NodeLost(format!("{e:#}")));
            }
            let n = &self.nodes[i];
            tracing::info!(
                "node `{name}` restarted ({} of {} within {} s, {} in the run)",
                n.restarts.in_window(),
                n.spec.max_restarts,
                n.spec.restart_window_s,
                n.restarts.total()
            );
            self.shared.push(SupervisorEvent::Restarted { node: name, at_ns: now_ns() });
        }
        None
    }

    /// SIGTERM to every node, SIGKILL to any still alive after `grace`.
    pub fn stop_all(&mut self, grace: Duration) {
        for node in &mut self.nodes {
            if let Some(child) = &node.child {
                node.asked_to_stop = true;
                node.cpu.sample(child.id(), true);
                let _ = nix_signal::kill(Pid::from_raw(child.id() as i32), Signal::SIGTERM);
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

    /// Nodes that failed as they stopped (a recorder that could not save its
    /// last episode): each with its last log line. Run after `stop_all`.
    pub fn stop_failures(&self) -> Vec<String> {
        self.nodes
            .iter()
            .filter(|n| n.asked_to_stop && n.exit != "stopped")
            .map(|n| {
                let tail = n.log_tail.lock().expect("log tail");
                let last = tail.back().map(String::as_str).unwrap_or("no output");
                format!("node `{}` ({}) {} as the run stopped: {last}", n.spec.name, n.spec.kind.as_str(), n.exit)
            })
            .collect()
    }

    pub fn reports(&self) -> BTreeMap<String, NodeReport> {
        self.nodes
            .iter()
            .map(|n| {
                (
                    n.spec.name.clone(),
                    NodeReport {
                        kind: n.spec.kind.as_str().to_string(),
                        restarts: n.restarts.total(),
                        exit: n.exit.clone(),
                        history: n.history.clone(),
                        cpu_s: n.cpu.seconds(),
                        cpu_cores: n.cpu.cores(),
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
