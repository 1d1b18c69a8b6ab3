//! Runs the `subgoal` binary the way a user does.

use std::path::Path;

/// `subgoal ARGS`, in `cwd` where given: (success, stdout, stderr).
pub fn subgoal_in(cwd: Option<&Path>, args: &[&str]) -> (bool, String, String) {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_subgoal"));
    cmd.args(args);
    if let Some(cwd) = cwd {
        cmd.current_dir(cwd);
    }
    let out = cmd.output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
