//! What a command checks about the folder it is given before it starts: that an evaluated or
//! planned run is a run (not a sweep or demo folder around one), and that a resumed folder
//! exists and is resumed the way it was trained. Each error names the folder and the command
//! that fits it.

use super::checkpoint::checkpoint_dir;
use crate::error::{Error, Result};
use std::path::Path;

/// `eval --run` / `plan --run` on a folder that does not exist, or on a sweep folder.
pub fn check_run_folder(run: &Path) -> Result<()> {
    let err = |message: String, fix: String| Error::Run {
        path: run.to_path_buf(),
        message,
        fix,
    };
    if !run.exists() {
        return Err(err(
            "does not exist".into(),
            "check the path: pass the --out folder of a `subgoal train` run".into(),
        ));
    }
    if run.join("spec.toml").is_file() && run.join("trials").is_dir() {
        let mut ids: Vec<String> = std::fs::read_dir(run.join("trials"))
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.path().join("run").is_dir())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        ids.sort();
        let example = ids
            .first()
            .map(|id| {
                format!(
                    " (e.g. --run {})",
                    run.join("trials").join(id).join("run").display()
                )
            })
            .unwrap_or_default();
        return Err(err(
            "this is a sweep folder (spec.toml, trials/), not a run".into(),
            format!(
                "pass one trial's run: --run {}{example}; `subgoal sweep report {}` summarises them all",
                run.join("trials").join("<id>").join("run").display(),
                run.display()
            ),
        ));
    }
    if checkpoint_dir(run).is_none() && checkpoint_dir(&run.join("run")).is_some() {
        return Err(err(
            "no checkpoint here, but its run/ folder has one (a sweep trial or a demo folder)"
                .into(),
            format!("pass --run {}", run.join("run").display()),
        ));
    }
    Ok(())
}

/// `train --resume` on a folder that does not exist, or on a `--seeds` folder without
/// `--seeds` (its members are `seed-<s>/`), said before training looks for a checkpoint.
pub fn check_resume(out: &Path, seeds_given: bool) -> Result<()> {
    if !out.exists() {
        return Err(Error::Run {
            path: out.to_path_buf(),
            message: "--resume: the folder does not exist".into(),
            fix: "check the path, or train without --resume to start a new run there".into(),
        });
    }
    if seeds_given || checkpoint_dir(out).is_some() {
        return Ok(());
    }
    let seeds: Vec<u64> = super::runner::member_runs(out)
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    if seeds.is_empty() {
        return Ok(());
    }
    let contiguous = seeds.windows(2).all(|w| w[1] == w[0] + 1);
    let text = if contiguous && seeds.len() > 1 {
        format!("{}..{}", seeds[0], seeds[seeds.len() - 1] + 1)
    } else {
        seeds
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(",")
    };
    Err(Error::Run {
        path: out.to_path_buf(),
        message: format!(
            "--resume: this is a --seeds folder with {} member runs (seed-<s>/), not one run",
            seeds.len()
        ),
        fix: format!(
            "resume them together: subgoal train --out {} --seeds {text} --resume",
            out.display()
        ),
    })
}
