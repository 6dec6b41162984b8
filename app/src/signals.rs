//! SIGINT/SIGTERM turn into a flag every loop checks, so each process stops
//! at a point where it can leave its arm safe and its files whole.

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);
static SIGNAL: AtomicI32 = AtomicI32::new(0);
static ESTOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_estop(_: libc::c_int) {
    ESTOP.store(true, Ordering::SeqCst);
}

extern "C" fn on_signal(sig: libc::c_int) {
    SIGNAL.store(sig, Ordering::SeqCst);
    STOP.store(true, Ordering::SeqCst);
}

fn handle(sig: libc::c_int, handler: extern "C" fn(libc::c_int)) {
    // SAFETY: the handlers only store to atomics, which is async-signal-safe.
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = handler as *const () as usize;
        libc::sigemptyset(&mut action.sa_mask);
        libc::sigaction(sig, &action, std::ptr::null_mut());
    }
}

pub fn install() {
    handle(libc::SIGINT, on_signal);
    handle(libc::SIGTERM, on_signal);
}

/// SIGUSR1 asks the launcher for an e-stop.
pub fn install_estop() {
    handle(libc::SIGUSR1, on_estop);
}

/// Nodes leave e-stop requests to the launcher: `pkill -USR1 foresight`
/// must not kill them (SIGUSR1's default action).
pub fn ignore_estop() {
    // SAFETY: setting a signal's disposition to SIG_IGN.
    unsafe { libc::signal(libc::SIGUSR1, libc::SIG_IGN) };
}

/// Commands that print a report and exit die quietly when their reader goes
/// away (`foresight dataset info | head -1`), as Unix tools do, instead of
/// panicking in `println!`. Rust starts with SIGPIPE ignored; the workstation's
/// processes keep it so, since a dead peer must not kill a node.
pub fn default_sigpipe() {
    // SAFETY: setting a signal's disposition to SIG_DFL.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
}

/// True once per SIGUSR1 received.
pub fn take_estop() -> bool {
    ESTOP.swap(false, Ordering::SeqCst)
}

pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// The signal that asked to stop, if any.
pub fn received() -> Option<i32> {
    match SIGNAL.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}
