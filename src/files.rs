//! Files: the I/O error of a path, text read with a clear error, atomic writes (a temporary
//! file and a rename) and the clean-up of what killed writers left behind. Every layer writes
//! through these, so none of them reaches into another for a file helper.

use crate::error::{Error, Result};
use std::io::Write;
use std::path::Path;

/// The [`Error::Io`] of an operation on `path`, for `map_err`.
pub fn io_error(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |source| Error::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Reads a checkpoint's JSON file as text. A missing file, or one that is not text (binary
/// garbage), is a damaged checkpoint (`Error::Checkpoint` naming the file and `key`), not a
/// disk problem; other I/O errors (permissions) stay `Error::Io`.
pub fn read_text(path: &Path, key: &str) -> Result<String> {
    std::fs::read_to_string(path).map_err(|source| {
        let message = match source.kind() {
            std::io::ErrorKind::NotFound => "the file is missing".to_string(),
            std::io::ErrorKind::InvalidData => {
                format!("the file is not text ({source}): it is damaged")
            }
            _ => {
                return Error::Io {
                    path: path.to_path_buf(),
                    source,
                };
            }
        };
        Error::Checkpoint {
            path: path.to_path_buf(),
            key: key.into(),
            message,
        }
    })
}

/// Makes `to` the file `from` is: a hard link (no second copy on disk), or a copy on a
/// filesystem without links; atomically either way.
pub fn publish(from: &Path, to: &Path) -> Result<()> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| Error::Io { path, source }
    };
    let mut tmp = to.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let _ = std::fs::remove_file(&tmp);
    if std::fs::hard_link(from, &tmp).is_err() {
        std::fs::copy(from, &tmp).map_err(io(&tmp))?;
    }
    std::fs::rename(&tmp, to).map_err(io(to))
}

/// Whether process `pid` is alive. Only a definite "no such process" (`kill(pid, 0)` failing
/// with `ESRCH`) counts as dead, so a live process's files are never taken for stale ones.
pub fn pid_alive(pid: u32) -> bool {
    #[cfg(unix)]
    {
        match libc::pid_t::try_from(pid) {
            Ok(p) if p > 0 => {
                // SAFETY: signal 0 sends nothing; it only checks that `p` exists.
                let r = unsafe { libc::kill(p, 0) };
                r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
            }
            // Not a single process's id (0 and negative ones name groups).
            _ => true,
        }
    }
    #[cfg(not(unix))]
    {
        let _ = pid;
        true
    }
}

/// Removes what killed processes left of their writes in `folder`: the entries named
/// `{prefix}{pid}` or `{prefix}{pid}-{n}` (a temporary file or folder of a write that never
/// got to its rename) whose process is dead. Our own pid's and live processes' entries are
/// writes in flight and stay. Best effort: an entry that cannot be removed stays.
pub fn remove_stale_temps(folder: &Path, prefix: &str) {
    let folder = if folder.as_os_str().is_empty() {
        Path::new(".")
    } else {
        folder
    };
    let Ok(entries) = std::fs::read_dir(folder) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(pid) = name
            .to_str()
            .and_then(|n| n.strip_prefix(prefix))
            .and_then(temp_pid)
        else {
            continue;
        };
        if pid == std::process::id() || pid_alive(pid) {
            continue;
        }
        let path = entry.path();
        let _ = match std::fs::symlink_metadata(&path) {
            Ok(m) if m.is_dir() => std::fs::remove_dir_all(&path),
            Ok(_) => std::fs::remove_file(&path),
            Err(e) => Err(e),
        };
    }
}

/// The pid of a temporary name's tail `{pid}` or `{pid}-{n}`.
fn temp_pid(tail: &str) -> Option<u32> {
    let (pid, n) = tail.split_once('-').unwrap_or((tail, "0"));
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    (digits(pid) && digits(n))
        .then(|| pid.parse().ok())
        .flatten()
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename, so a
/// crash never leaves a half-written file under the final name.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let tmp = path.with_extension(format!(
        "{}.tmp{}",
        path.extension().and_then(|e| e.to_str()).unwrap_or(""),
        std::process::id()
    ));
    // A killed writer's temporary file would stay forever: remove those of dead processes.
    if let Some(prefix) = tmp
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n.strip_suffix(&std::process::id().to_string()))
    {
        remove_stale_temps(tmp.parent().unwrap_or(Path::new("")), prefix);
    }
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}
