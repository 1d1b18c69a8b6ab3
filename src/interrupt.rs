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

use std::sync::atomic::{AtomicBool, AtomicPtr, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);

/// Said on the first signal by training: a phase that does not poll (loading data, an
/// evaluation in progress) may take a while to reach the next step.
pub const TRAINING_NOTICE: &[u8] =
    b"\n[subgoal] stopping after the step in progress, with a checkpoint (again: quit at once)\n";

/// The notice the handler writes ([`install_with`]): one pointer to a `&'static [u8]`, so
/// the handler reads the text and its length together in one atomic load.
static DEFAULT_NOTICE: &[u8] = TRAINING_NOTICE;
static NOTICE: AtomicPtr<&'static [u8]> =
    AtomicPtr::new(&raw const DEFAULT_NOTICE as *mut &'static [u8]);

extern "C" fn on_signal(_signal: libc::c_int) {
    // Only async-signal-safe work here: an atomic swap, write(2), and _exit on the second
    // signal.
    if REQUESTED.swap(true, Ordering::SeqCst) {
        // SAFETY: _exit is async-signal-safe and takes no pointers.
        unsafe { libc::_exit(130) };
    }
    // SAFETY: NOTICE always points at a `&'static [u8]` that is never freed (the default,
    // or one `install_with` leaked); write(2) is async-signal-safe.
    unsafe {
        let notice: &[u8] = *NOTICE.load(Ordering::SeqCst);
        libc::write(libc::STDERR_FILENO, notice.as_ptr().cast(), notice.len());
    }
}

/// Routes SIGINT and SIGTERM to the stop request (idempotent), announcing a stop as
/// training does ([`TRAINING_NOTICE`]).
pub fn install() {
    install_with(TRAINING_NOTICE);
}

/// [`install`] for a command whose stop means something else (a collection or an
/// evaluation that writes nothing): `notice` is what the first signal prints.
pub fn install_with(notice: &'static [u8]) {
    // A few bytes leaked per call (the CLI calls it once): the handler may still be reading
    // the previous one.
    NOTICE.store(Box::into_raw(Box::new(notice)), Ordering::SeqCst);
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
