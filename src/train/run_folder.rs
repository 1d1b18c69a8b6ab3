//! What a command checks before it starts: that the files a run reads are there (its dataset,
//! the run `init_from` names), that an evaluated or planned run is a run (not a sweep or demo
//! folder around one), and that a resumed folder exists and is resumed the way it was
//! trained. Each error names the file or folder and the fix.

use super::checkpoint::checkpoint_dir;
use super::config::{ExperimentConfig, key_line, section_line};
use crate::error::{Error, Result};
use std::path::Path;

impl ExperimentConfig {
    /// The files a run reads, checked before anything else happens (before the device is
    /// chosen or the run folder made): `dataset.path` exists, and (for a fresh run, `resume`
    /// false) `online.init_from` is a run folder with a checkpoint. Errors name `path` (the
    /// config the run was read from, reread for line numbers), the key and its line.
    pub fn check_inputs(&self, path: &Path, resume: bool) -> Result<()> {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        let here = std::env::current_dir()
            .map(|d| format!(", {}", d.display()))
            .unwrap_or_default();
        if let Some(data) = &self.dataset.path
            && !data.exists()
        {
            let env = crate::env::canonical_name(&self.env.name).unwrap_or(&self.env.name);
            let collect = if env.starts_with("maze2d-") {
                ", or replace `path` with `collect = { steps = N }` to collect one into the run"
            } else {
                ""
            };
            return Err(Error::Config {
                path: path.to_path_buf(),
                line: key_line(&text, "dataset", "path").or_else(|| section_line(&text, "dataset")),
                message: format!(
                    "`dataset.path` = {}: no such file or folder (a relative path is taken from the current folder{here}, not from the config file's)",
                    data.display()
                ),
                fix: format!(
                    "make it with `subgoal collect --env {env} --steps N --out {}` (random or `--policy RUN` rollouts), or put D4RL's HDF5 file (or a Minari dataset folder) there{collect}",
                    data.display()
                ),
            });
        }
        if let Some(from) = &self.train.init_from
            && !resume
            && super::checkpoint::agent_dir(from).is_none()
        {
            let problem = if from.exists() {
                "not a run folder (no checkpoint/ with a train_state.json) nor a checkpoint folder (no agent.json)"
            } else {
                "no such folder"
            };
            return Err(Error::Config {
                path: path.to_path_buf(),
                line: key_line(&text, "train", "init_from").or_else(|| section_line(&text, "train")),
                message: format!(
                    "`train.init_from` = {}: {problem} (a relative path is taken from the current folder{here})",
                    from.display()
                ),
                fix: "give the --out folder of an earlier `subgoal train` run of this agent on this data, or its checkpoint/ or best/ folder; or remove `init_from` to start from fresh networks".into(),
            });
        }
        if let Some(from) = self.online.as_ref().and_then(|o| o.init_from.as_ref())
            && !resume
        {
            let problem = if !from.exists() {
                Some("no such folder")
            } else if super::checkpoint::checkpoint_dir(from).is_none()
                && !from.join("agent.json").exists()
            {
                Some(
                    "not a run folder: it has no checkpoint/ with a train_state.json, nor an agent.json",
                )
            } else {
                None
            };
            if let Some(problem) = problem {
                return Err(Error::Config {
                    path: path.to_path_buf(),
                    line: key_line(&text, "online", "init_from")
                        .or_else(|| section_line(&text, "online")),
                    message: format!(
                        "`online.init_from` = {}: {problem} (a relative path is taken from the current folder{here})",
                        from.display()
                    ),
                    fix: "give the run folder (`--out`) of a finished `subgoal train` TD3 run on this env, or its checkpoint/ folder; or remove `init_from` to start from fresh networks".into(),
                });
            }
        }
        Ok(())
    }
}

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
