//! Run checkpoints: `RUN/checkpoint/` holds the agent's checkpoint files (its `save`) plus
//! `train_state.json` (step, seed, best score).
//!
//! Writing is atomic as a whole: the agent saves into a staging folder, `train_state.json` is
//! added there, and the staging folder is renamed over `checkpoint/` (the old one moved aside
//! first and deleted after). A crash between those two renames leaves `.checkpoint.old`,
//! which [`checkpoint_dir`] falls back to.
//!
//! `RUN/best/` (`train.keep_best`, on by default) holds the agent of the best evaluation so
//! far, with `best.json` (its step and headline score), written the same way at each new
//! best: what `subgoal eval --run RUN --best` evaluates. It holds only the policy's files
//! (an online run's buffers stay in `checkpoint/`).

use crate::agents::Agent;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const TRAIN_STATE_FILE: &str = "train_state.json";
pub const TRAIN_STATE_FORMAT: u32 = 1;

/// What the trainer needs, beyond the agent, to continue a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainState {
    pub format: u32,
    /// Gradient steps done (the next batch is batch `step + 1`).
    pub step: u64,
    /// The run seed; batch k is drawn with `batch_seed(seed, k)`, so this and `step` are
    /// the whole position of the batch stream.
    pub seed: u64,
    /// Best evaluation score so far (normalised score, or return where the env has none).
    pub best_score: Option<f64>,
    pub best_step: Option<u64>,
    /// Whether Adam's moments were saved with the agent (every checkpoint now; false in one
    /// written on a GPU before they were saved there: a resumed run restarts them).
    pub optimizer_state: bool,
    /// An online run that ended because an evaluation reached `stop_at_return`: that
    /// evaluation's mean return (a resume then has nothing to train).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reached_return: Option<f64>,
    /// Whether the checkpoint holds an online run's in-flight files (`learner.json`,
    /// `rollout.json`): true in every online checkpoint now, false (absent) in an offline one
    /// and in an online one written before it was recorded, where a missing file still
    /// means "from before these files existed".
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub online_files: bool,
}

use crate::files::{io_error as io, read_text};

/// The checkpoint folder of a run, falling back to the moved-aside one after a crash. A
/// folder without `train_state.json` (where neither has one) is returned too: it is a
/// damaged checkpoint, which [`load_state`] reports and a fresh run must not replace.
pub fn checkpoint_dir(run: &Path) -> Option<PathBuf> {
    let folders = [run.join("checkpoint"), run.join(".checkpoint.old")];
    let intact = folders
        .iter()
        .find(|dir| dir.join(TRAIN_STATE_FILE).exists());
    intact
        .or_else(|| folders.iter().find(|dir| dir.is_dir()))
        .cloned()
}

/// The folder holding an agent's files for `path`: `path` itself when it has an
/// `agent.json` (a checkpoint or `best/` folder), else the run folder's [`checkpoint_dir`]
/// when that has one; `None` otherwise.
pub fn agent_dir(path: &Path) -> Option<PathBuf> {
    let meta = crate::agents::META_FILE;
    if path.join(meta).exists() {
        return Some(path.to_path_buf());
    }
    checkpoint_dir(path).filter(|dir| dir.join(meta).exists())
}

/// [`checkpoint_dir`] for a resume or an evaluation: `None` where the run has no checkpoint,
/// an error naming the file where it is damaged (`train_state.json` or the agent's
/// `agent.json` missing or not readable).
pub fn usable_dir(run: &Path) -> Result<Option<PathBuf>> {
    let Some(dir) = checkpoint_dir(run) else {
        return Ok(None);
    };
    load_state(&dir)?;
    // A HIRO checkpoint's `hiro.json` names its levels' folders, each with its agent.json.
    if !dir.join("hiro.json").exists() {
        read_text(&dir.join(crate::agents::META_FILE), "agent.json")?;
    }
    Ok(Some(dir))
}

/// The refusal of a fresh run into `run`, whose checkpoint is `dir` (intact or damaged).
pub fn refuse_existing(run: &Path, dir: &Path) -> Error {
    let state = dir.join(TRAIN_STATE_FILE);
    if state.exists() {
        return Error::Run {
            path: run.to_path_buf(),
            message: "this run folder already has a checkpoint".into(),
            fix: "pass --resume to continue it, or choose another --out".into(),
        };
    }
    Error::Run {
        path: run.to_path_buf(),
        message: format!(
            "this run folder has a damaged checkpoint: {} is missing",
            state.display()
        ),
        fix: format!(
            "restore {} from a copy of the run and pass --resume; to discard the run, \
             remove {} or choose another --out",
            state.display(),
            dir.display()
        ),
    }
}

/// Saves the agent and the train state as `run/checkpoint/`.
pub fn save(run: &Path, agent: &dyn Agent, state: &TrainState) -> Result<PathBuf> {
    save_with(run, |dir| agent.save(dir), state)
}

/// [`save`] for any learner: `save_into` writes the learner's files into the folder it is
/// given (the online HIRO agent is not a flat `Agent`).
pub fn save_with(
    run: &Path,
    save_into: impl FnOnce(&Path) -> Result<()>,
    state: &TrainState,
) -> Result<PathBuf> {
    replace_folder(run, "checkpoint", save_into, TRAIN_STATE_FILE, state)
}

/// Writes `RUN/<name>/` atomically: `save_into` fills a staging folder, `file` (`value` as
/// JSON) is added, and the staging folder is renamed over the old one (moved aside to
/// `.<name>.old` first, deleted after).
fn replace_folder(
    run: &Path,
    name: &str,
    save_into: impl FnOnce(&Path) -> Result<()>,
    file: &str,
    value: &impl Serialize,
) -> Result<PathBuf> {
    stage_folder(run, name, save_into, file, value)?;
    commit_folder(run, name)
}

/// Writes the next checkpoint of `run` into its staging folder `.checkpoint.new` without
/// making it the checkpoint yet ([`commit`] does). A `--seeds` run stages every member before
/// it commits any, so a crash leaves every member either at the old step or with the new one
/// staged complete ([`commit_staged_at`] finishes the job on resume).
pub fn stage(run: &Path, agent: &dyn Agent, state: &TrainState) -> Result<PathBuf> {
    stage_folder(
        run,
        "checkpoint",
        |dir| agent.save(dir),
        TRAIN_STATE_FILE,
        state,
    )
}

/// Makes the staged checkpoint of `run` ([`stage`]) its checkpoint.
pub fn commit(run: &Path) -> Result<PathBuf> {
    commit_folder(run, "checkpoint")
}

/// Commits `run`'s staged checkpoint when it is complete and at `step` (a `--seeds` member
/// whose commit a crash cut off while the others went through); whether it did.
pub fn commit_staged_at(run: &Path, step: u64) -> Result<bool> {
    let staged = run.join(".checkpoint.new");
    match load_state(&staged) {
        Ok(state) if state.step == step => commit(run).map(|_| true),
        _ => Ok(false),
    }
}

/// The staging half of [`replace_folder`]: `RUN/.<name>.new` complete, `file` written last.
fn stage_folder(
    run: &Path,
    name: &str,
    save_into: impl FnOnce(&Path) -> Result<()>,
    file: &str,
    value: &impl Serialize,
) -> Result<PathBuf> {
    let staging = run.join(format!(".{name}.new"));
    let _ = std::fs::remove_dir_all(&staging);
    save_into(&staging)?;
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::Checkpoint {
        path: staging.join(file),
        key: file.into(),
        message: e.to_string(),
    })?;
    crate::files::write_atomic(&staging.join(file), text.as_bytes())?;
    Ok(staging)
}

/// The commit half of [`replace_folder`]: the staged folder renamed over `RUN/<name>`.
fn commit_folder(run: &Path, name: &str) -> Result<PathBuf> {
    let staging = run.join(format!(".{name}.new"));
    let old = run.join(format!(".{name}.old"));
    let dir = run.join(name);
    if dir.exists() {
        let _ = std::fs::remove_dir_all(&old);
        std::fs::rename(&dir, &old).map_err(io(&dir))?;
    }
    std::fs::rename(&staging, &dir).map_err(io(&dir))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(dir)
}

pub const BEST_FILE: &str = "best.json";

/// What `RUN/best/best.json` records: the evaluation that made the agent the best so far.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BestState {
    /// The training step it was evaluated at.
    pub step: u64,
    /// Its headline: the normalised score, or the mean return where the env has none.
    pub score: f64,
}

/// Saves the run's best agent so far as `RUN/best/` (atomically), `save_into` writing the
/// agent's files.
pub fn save_best(
    run: &Path,
    save_into: impl FnOnce(&Path) -> Result<()>,
    best: &BestState,
) -> Result<PathBuf> {
    replace_folder(run, "best", save_into, BEST_FILE, best)
}

/// The run's best-agent folder, falling back to the moved-aside one after a crash.
pub fn best_dir(run: &Path) -> Option<PathBuf> {
    ["best", ".best.old"]
        .into_iter()
        .map(|name| run.join(name))
        .find(|dir| dir.join(BEST_FILE).exists())
}

/// Reads `best.json` from a best-agent folder.
pub fn load_best(dir: &Path) -> Result<BestState> {
    let path = dir.join(BEST_FILE);
    let text = read_text(&path, "best")?;
    serde_json::from_str(&text).map_err(|e| Error::Checkpoint {
        path: path.clone(),
        key: "best".into(),
        message: e.to_string(),
    })
}

/// The best agent a run starts with: on a resume (`resuming`), the one in `RUN/best/` (it
/// may be from after the checkpoint resumed from, a crash having lost the steps between: it
/// stays until something beats it; a damaged `best.json` is said on stderr and counts as
/// none); on a fresh run none, and an earlier run's `best/` in the folder is removed.
pub fn prior_best(run: &Path, resuming: bool) -> Result<Option<BestState>> {
    if resuming {
        // A damaged best.json does not stop the run: the next best evaluation replaces it.
        return Ok(best_dir(run).and_then(|dir| {
            load_best(&dir)
                .inspect_err(|e| eprintln!("[train] {e}: the next best evaluation replaces it"))
                .ok()
        }));
    }
    for name in ["best", ".best.old", ".best.new"] {
        let path = run.join(name);
        if path.exists() {
            std::fs::remove_dir_all(&path).map_err(io(&path))?;
        }
    }
    Ok(None)
}

/// The better of the best evaluation a checkpoint recorded and the saved best agent's
/// (score, step).
pub fn better_best(state: Option<&TrainState>, kept: Option<BestState>) -> Option<(f64, u64)> {
    let recorded = state.and_then(|s| s.best_score.zip(s.best_step));
    let kept = kept.map(|b| (b.score, b.step));
    match (recorded, kept) {
        (Some(r), Some(k)) => Some(if k.0 > r.0 { k } else { r }),
        (r, k) => r.or(k),
    }
}

/// Which of a run's saved agents to use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Saved {
    /// `checkpoint/`: where training stopped.
    #[default]
    Last,
    /// `best/`: the best evaluation's agent (`train.keep_best`).
    Best,
}

impl Saved {
    /// The folder of this agent in `run`, if the run has it.
    pub fn dir(self, run: &Path) -> Option<PathBuf> {
        match self {
            Saved::Last => checkpoint_dir(run),
            Saved::Best => best_dir(run),
        }
    }
}

/// Reads `train_state.json` from a checkpoint folder.
pub fn load_state(dir: &Path) -> Result<TrainState> {
    let path = dir.join(TRAIN_STATE_FILE);
    let text = read_text(&path, "train_state").map_err(|e| match e {
        Error::Checkpoint { path, key, message } if !path.exists() => Error::Checkpoint {
            message: format!(
                "{message}, so the checkpoint's step and seed are lost (to discard the run \
                 instead: remove {} or train into a new --out)",
                dir.display()
            ),
            path,
            key,
        },
        e => e,
    })?;
    let state: TrainState = serde_json::from_str(&text).map_err(|e| Error::Checkpoint {
        path: path.clone(),
        key: "train_state".into(),
        message: e.to_string(),
    })?;
    if state.format != TRAIN_STATE_FORMAT {
        return Err(Error::Checkpoint {
            path,
            key: "format".into(),
            message: format!(
                "format {} is not the supported {TRAIN_STATE_FORMAT}",
                state.format
            ),
        });
    }
    Ok(state)
}

/// On a resume that will use the saved Adam moments (`optimizer_state`): errors
/// unless every trained network's moments file is there. Agents save `X.adam` beside every
/// trained network `X.bpk` (target networks, `target_*.bpk`, have no optimizer); a missing
/// one would otherwise restart that optimizer silently and break the exact resume.
pub fn check_moments(dir: &Path, run: &Path) -> Result<()> {
    let mut missing: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io(dir))?
        .filter_map(|entry| {
            let path = entry.ok()?.path();
            let stem = path.file_stem()?.to_str()?;
            let trained = path.extension()? == "bpk" && !stem.starts_with("target_");
            let adam = path.with_extension("adam");
            (trained && !adam.exists()).then_some(adam)
        })
        .collect();
    missing.sort();
    missing_files(
        dir,
        run,
        "optimizer_state",
        "the Adam moments were saved",
        &missing,
    )
}

/// On a resume from an online checkpoint that recorded its in-flight files
/// (`online_files`): errors unless each of `files` is in `dir` (a missing one would
/// otherwise be taken for a checkpoint from before it was kept, and the resumed run would
/// depart from the unstopped one).
pub fn check_online_files(dir: &Path, run: &Path, files: &[&str]) -> Result<()> {
    let missing: Vec<PathBuf> = files
        .iter()
        .map(|f| dir.join(f))
        .filter(|p| !p.exists())
        .collect();
    missing_files(
        dir,
        run,
        "online_files",
        &format!("the checkpoint saved {}", files.join(" and ")),
        &missing,
    )
}

/// The error of a resume whose `train_state.json` says (`key`) that `saved`, where the
/// files `missing` (if any) are not in `dir`.
fn missing_files(
    dir: &Path,
    run: &Path,
    key: &str,
    saved: &str,
    missing: &[PathBuf],
) -> Result<()> {
    let Some(first) = missing.first() else {
        return Ok(());
    };
    let names: Vec<String> = missing
        .iter()
        .map(|p| {
            p.file_name()
                .unwrap_or_default()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    Err(Error::Resume {
        path: first.clone(),
        key: key.into(),
        message: format!(
            "{} says {saved}, but {} {} missing, so the resumed run would not continue \
             exactly",
            dir.join(TRAIN_STATE_FILE).display(),
            names.join(", "),
            if names.len() == 1 { "is" } else { "are" }
        ),
        fix: format!(
            "restore {} from a copy of the run and resume again; without it the run can \
             only be retrained from the start (subgoal train --config {} --out NEW_FOLDER)",
            names.join(", "),
            run.join("config.toml").display()
        ),
    })
}
