//! SIGINT/SIGTERM turn into a flag every loop checks, so each process stops
//! at a point where it can leave its arm safe and its files whole.

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

use nix::sys::signal::{self, SaFlags, SigAction, SigHandler, SigSet, Signal};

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

fn handle(sig: Signal, handler: extern "C" fn(libc::c_int)) {
    let action = SigAction::new(SigHandler::Handler(handler), SaFlags::empty(), SigSet::empty());
    // SAFETY: the handlers only store to atomics, which is async-signal-safe.
    unsafe { signal::sigaction(sig, &action) }.expect("a valid signal and handler");
}

fn set_disposition(sig: Signal, handler: SigHandler) {
    // SAFETY: SIG_IGN and SIG_DFL run no code of ours.
    unsafe { signal::signal(sig, handler) }.expect("a valid signal");
}

pub fn install() {
    handle(Signal::SIGINT, on_signal);
    handle(Signal::SIGTERM, on_signal);
}

/// SIGUSR1 asks the launcher for an e-stop.
pub fn install_estop() {
    handle(Signal::SIGUSR1, on_estop);
}

/// Nodes leave e-stop requests to the launcher: `pkill -USR1 foresight`
/// must not kill them (SIGUSR1's default action).
pub fn ignore_estop() {
    set_disposition(Signal::SIGUSR1, SigHandler::SigIgn);
}

/// Commands that print a report and exit die quietly when their reader goes
/// away (`foresight dataset info | head -1`), as Unix tools do, instead of
/// panicking in `println!`. Rust starts with SIGPIPE ignored; the workstation's
/// processes keep it so, since a dead peer must not kill a node.
pub fn default_sigpipe() {
    set_disposition(Signal::SIGPIPE, SigHandler::SigDfl);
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
