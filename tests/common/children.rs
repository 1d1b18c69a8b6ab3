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
