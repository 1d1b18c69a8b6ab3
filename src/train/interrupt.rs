//! Ctrl-C (SIGINT) and SIGTERM while training: the first one asks the training loops to stop
//! after the step in progress and write a checkpoint there (the offline, `--seeds` and online
//! loops poll [`requested`] once per step), so nothing trained since the last scheduled
//! checkpoint is lost and `subgoal train --out RUN --resume` continues from that step; the
//! command then exits with status 130. A second signal ends the process at once. SIGTERM is
//! what a batch scheduler (Slurm, Kubernetes) sends before it kills a job, so a preempted run
//! keeps its last step too.
//!
//! The CLI installs the handler for the commands that train; a library user who wants the
//! same calls [`install`]. Without it nothing changes: signals keep their default action.

use std::sync::atomic::{AtomicBool, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);

/// Said on the first signal: a phase that does not poll (loading data, an evaluation in
/// progress) may take a while to reach the next step.
const NOTICE: &[u8] =
    b"\n[subgoal] stopping after the step in progress, with a checkpoint (again: quit at once)\n";

extern "C" fn on_signal(_signal: libc::c_int) {
    // Only async-signal-safe work here: an atomic swap, write(2), and _exit on the second
    // signal.
    if REQUESTED.swap(true, Ordering::SeqCst) {
        // SAFETY: _exit is async-signal-safe and takes no pointers.
        unsafe { libc::_exit(130) };
    }
    // SAFETY: write(2) is async-signal-safe; the buffer is a static of the given length.
    unsafe { libc::write(libc::STDERR_FILENO, NOTICE.as_ptr().cast(), NOTICE.len()) };
}

/// Routes SIGINT and SIGTERM to the stop request (idempotent).
pub fn install() {
    let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: the handler only touches an atomic and calls _exit; `signal` with a valid
        // signal number and handler has no other preconditions.
        unsafe { libc::signal(signal, handler) };
    }
}

/// Whether a stop was asked for (by a signal, or [`request`]).
pub fn requested() -> bool {
    REQUESTED.load(Ordering::Relaxed)
}

/// Asks the training loops to stop as a signal would (for embedding code with its own
/// signal handling, and for tests).
pub fn request() {
    REQUESTED.store(true, Ordering::SeqCst);
}

/// The error a loop returns once it has stopped on request: `what` stopped where, and how
/// to continue.
pub fn stopped(what: String, resume: String) -> crate::Error {
    crate::Error::Interrupted { what, resume }
}
