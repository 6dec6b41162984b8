//! What the supervisor (main thread), the console thread and the window
//! share during a run: whether it is stopping or done, the supervisor's
//! events for the console, and each node's status for the window.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

use foresight_ui::NodeStatus;

/// What the supervisor tells the console.
#[derive(Debug, Clone)]
pub enum SupervisorEvent {
    Down { node: String, at_ns: u64, exit: String },
    Restarted { node: String, at_ns: u64 },
}

/// State shared by the supervisor (main thread), the console thread and the window.
#[derive(Default)]
pub struct Shared {
    stopping: AtomicBool,
    finished: AtomicBool,
    window_closed: AtomicBool,
    events: Mutex<VecDeque<SupervisorEvent>>,
    nodes: Mutex<BTreeMap<String, NodeStatus>>,
}

impl foresight_ui::RunView for Shared {
    fn nodes(&self) -> Vec<NodeStatus> {
        self.nodes.lock().expect("nodes lock").values().cloned().collect()
    }

    fn stopping(&self) -> bool {
        Shared::stopping(self)
    }
}

impl Shared {
    /// The run is ending: the console holds the followers and reports.
    pub fn stop(&self) {
        self.stopping.store(true, Ordering::SeqCst);
    }

    pub fn stopping(&self) -> bool {
        self.stopping.load(Ordering::SeqCst)
    }

    /// The console has done what the run was for (all episodes played).
    pub fn finish(&self) {
        self.finished.store(true, Ordering::SeqCst);
    }

    pub fn finished(&self) -> bool {
        self.finished.load(Ordering::SeqCst)
    }

    pub fn push(&self, ev: SupervisorEvent) {
        self.events.lock().expect("events lock").push_back(ev);
    }

    pub fn take_events(&self) -> Vec<SupervisorEvent> {
        self.events.lock().expect("events lock").drain(..).collect()
    }

    /// What the window shows of a node.
    pub fn set_node(&self, status: NodeStatus) {
        self.nodes.lock().expect("nodes lock").insert(status.name.clone(), status);
    }

    /// The operator closed the window: the run ends.
    pub fn close_window(&self) {
        self.window_closed.store(true, Ordering::SeqCst);
    }

    pub fn window_closed(&self) -> bool {
        self.window_closed.load(Ordering::SeqCst)
    }
}
