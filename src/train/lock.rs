//! One command at a time per run or sweep folder: `subgoal train --out RUN --resume` twice at
//! once would interleave `metrics.jsonl` appends with checkpoint swaps and lose steps (one
//! process truncates or replaces what the other appends to), and two `sweep run`s into one
//! folder would train the same trials twice.
//!
//! The lock is `flock(2)` on the folder itself: held for as long as the command runs,
//! released by the kernel when the process ends in any way (a SIGKILL leaves no stale lock,
//! and nothing is written into the folder). `train::train` and `train::members::train_seeds`
//! take it for their `out` folder (so library callers are covered too); `demo` and `sweep run`
//! take it for theirs in the CLI.

use crate::error::{Error, Result};
use std::path::Path;

/// A held folder lock; dropping it releases the folder.
#[derive(Debug)]
pub struct FolderLock {
    _dir: std::fs::File,
}

/// Locks `dir` for `what` (e.g. "train"), or errors when another process holds it. `None`
/// where `dir` does not exist yet (nothing there to protect; the command creates it).
pub fn lock_folder(dir: &Path, what: &str) -> Result<Option<FolderLock>> {
    use std::os::fd::AsRawFd;
    let file = match std::fs::File::open(dir) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => {
            return Err(Error::Io {
                path: dir.to_path_buf(),
                source,
            });
        }
    };
    // SAFETY: flock on a descriptor this function owns; no memory is passed.
    let held = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0;
    if held {
        return Ok(Some(FolderLock { _dir: file }));
    }
    let busy = std::io::Error::last_os_error().raw_os_error() == Some(libc::EWOULDBLOCK);
    if !busy {
        // A filesystem without flock (some network mounts): run unprotected, as before.
        return Ok(None);
    }
    Err(Error::Run {
        path: dir.to_path_buf(),
        message: format!(
            "{what}: another subgoal command is using this folder (a train, a resume or a \
             sweep), and two writing one folder would interleave its metrics and checkpoints"
        ),
        fix: "wait for that command to finish (or stop it with Ctrl-C), then run this one".into(),
    })
}
