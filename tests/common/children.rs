//! Child processes and HDF5 files in one test binary.
//!
//! A child process spawned by one test inherits every open file descriptor of the test
//! process, among them the one HDF5 (1.10's sec2 driver opens without `O_CLOEXEC`) holds on a
//! file another test is writing, and with it that file's `flock`. Until the child exits, the
//! other test cannot reopen its own just-written file (`unable to lock file, errno = 11`), which
//! once failed a sweep test while another test's sweep child ran. Tests that spawn a child
//! hold [`spawning`] while it lives; tests that write HDF5 files hold [`writing_hdf5`], so the
//! two never overlap (HDF5 writers still run side by side).

use std::sync::{RwLock, RwLockReadGuard, RwLockWriteGuard};

static CHILDREN: RwLock<()> = RwLock::new(());

/// Held while a child process lives.
pub fn spawning() -> RwLockWriteGuard<'static, ()> {
    CHILDREN.write().unwrap_or_else(|e| e.into_inner())
}

/// Held while this test writes (and rereads) HDF5 files.
pub fn writing_hdf5() -> RwLockReadGuard<'static, ()> {
    CHILDREN.read().unwrap_or_else(|e| e.into_inner())
}

/// Runs `subgoal` with `args` (stderr to `stderr_file`), waits until `ready()` holds, sends
/// it SIGINT (Ctrl-C) and waits for it to exit; returns its exit status and stderr. Panics
/// if the child ends before it is interrupted or does not stop within `limit`.
#[allow(dead_code)] // not every test binary interrupts a child
pub fn interrupt_when(
    args: &[&str],
    stderr_file: &std::path::Path,
    ready: impl Fn() -> bool,
    limit: std::time::Duration,
) -> (std::process::ExitStatus, String) {
    use std::time::{Duration, Instant};
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_subgoal"))
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(stderr_file).unwrap())
        .spawn()
        .unwrap();
    let stderr = || std::fs::read_to_string(stderr_file).unwrap_or_default();
    let deadline = Instant::now() + limit;
    while !ready() {
        if let Some(status) = child.try_wait().unwrap() {
            panic!(
                "the child ended ({status}) before it was interrupted: {}",
                stderr()
            );
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "after {limit:?} the child was not ready to interrupt: {}",
                stderr()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // SAFETY: kill(2) with the pid of a child we have not reaped yet and a valid signal.
    let sent = unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    assert_eq!(sent, 0, "kill(SIGINT) failed");
    let deadline = Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return (status, stderr());
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "the child did not stop within {limit:?} of Ctrl-C: {}",
                stderr()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Whether the run folder `run` has logged a `train` line of step `step` or later (a child
/// that has been training for a while).
#[allow(dead_code)]
pub fn trained_to(run: &std::path::Path, step: u64) -> bool {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .any(|l| l["kind"] == "train" && l["step"].as_u64() >= Some(step))
}
