//! One error type for the whole crate. Every variant that comes from user input names the
//! thing that was wrong (file, key, env, index) and, where there is one, the fix.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("unknown environment `{name}`; known environments: {}", known.join(", "))]
    UnknownEnv {
        name: String,
        known: Vec<&'static str>,
    },

    #[error("{env}: action has {got} values, expected {expected} (the env's action_dim)")]
    ActionDim {
        env: &'static str,
        expected: usize,
        got: usize,
    },

    #[error("{env}: action[{index}] = {value} is not finite; check the policy output for NaN/Inf")]
    NonFiniteAction {
        env: &'static str,
        index: usize,
        value: f32,
    },

    #[error("{env}: {what} has {got} values, expected {expected}")]
    StateDim {
        env: &'static str,
        what: &'static str,
        expected: usize,
        got: usize,
    },

    #[error("{env}: this environment has no goal space (only the mazes are goal-conditioned)")]
    NotGoalConditioned { env: &'static str },

    #[error("model file {} is missing: {fix}", path.display())]
    AssetMissing { path: PathBuf, fix: &'static str },

    #[error("MuJoCo could not load the model for {env} ({source_desc}): {message}")]
    ModelLoad {
        env: &'static str,
        source_desc: String,
        message: String,
    },

    #[error("{env}: {message}")]
    Model { env: &'static str, message: String },

    #[error("vectorised runner: {0}")]
    VecEnv(String),

    #[error("planner: {message}")]
    Planner { message: String },

    /// A sweep that cannot run (its backend, its folder); spec errors are `Config`.
    #[error("sweep: {message}; fix: {fix}")]
    Sweep { message: String, fix: String },

    #[error("I/O error on {}: {source}{}", path.display(), io_fix(source))]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// A dataset file (D4RL or Minari HDF5, or Minari's metadata.json) that cannot be used:
    /// names the file, the HDF5 key (or JSON key), the row where one is at fault, and the fix.
    #[error("{}{}{}: {message}; fix: {fix}", path.display(), at_key(key), at_row(row))]
    Dataset {
        path: PathBuf,
        key: String,
        row: Option<usize>,
        message: String,
        fix: String,
    },

    /// A command would replace a file the user already has (a dataset, a report).
    #[error("{} already exists; fix: pass {flag} to replace it, or write to another path", path.display())]
    OutputExists { path: PathBuf, flag: &'static str },

    /// A data-layer config value (sampler, filter) that is out of range.
    #[error("data config `{key}`: {message}; fix: {fix}")]
    DataConfig {
        key: String,
        message: String,
        fix: String,
    },

    /// A device name (`--device`, a config's `device`) that is not cpu, wgpu or auto.
    #[error("unknown device `{got}`; expected one of: cpu, wgpu, auto")]
    DeviceChoice { got: String },

    /// `wgpu` was asked for explicitly and no adapter could be opened.
    #[error(
        "no usable wgpu adapter: {reason}; fix: install a Vulkan driver (Debian's mesa-vulkan-drivers gives the lavapipe software adapter) or pass --device cpu (for `subgoal plan`: --planner-device cpu)"
    )]
    NoWgpuAdapter { reason: String },

    /// The GPU planner's device work failed after an adapter was opened (device request,
    /// shader compilation, a buffer beyond the adapter's limits, a lost device).
    #[error("rendering: {message}; fix: {fix}")]
    Render { message: String, fix: String },
    #[error("wgpu: {message}; fix: {fix}")]
    Gpu { message: String, fix: String },

    /// A batch, observation or goal array whose length does not match the agent's dims.
    #[error("{agent}: `{field}` has {got} values, expected {expected} ({what})")]
    AgentInput {
        agent: &'static str,
        field: &'static str,
        expected: usize,
        got: usize,
        what: String,
    },

    /// An agent config value that is out of range.
    #[error("{agent} config `{key}` = {value}: {message}")]
    AgentConfig {
        agent: &'static str,
        key: &'static str,
        value: String,
        message: String,
    },

    /// A checkpoint folder that cannot be written or read, or that belongs to another agent.
    #[error(
        "checkpoint {}: `{key}`: {message}; fix: when loading, the folder is damaged, incomplete or another agent's: restore it from a copy or retrain the run; when saving, check free space and permissions",
        path.display()
    )]
    Checkpoint {
        path: PathBuf,
        key: String,
        message: String,
    },

    /// Reading tensors back from the device (metrics, actions) failed.
    #[error("device readback of {what} failed: {message}")]
    Readback { what: &'static str, message: String },

    /// Normaliser statistics that cannot be computed (no rows, ragged rows, non-finite values).
    #[error("normaliser: {message}")]
    Normalizer { message: String },

    /// An experiment config (TOML) that cannot be used: names the file, the line where one
    /// is known, and the fix.
    #[error("{}{}: {message}; fix: {fix}", path.display(), at_line(line))]
    Config {
        path: PathBuf,
        line: Option<usize>,
        message: String,
        fix: String,
    },

    /// Training produced a NaN or infinite value; the last good checkpoint (if any) is kept.
    #[error(
        "training stopped at step {step}: `{metric}` = {value} is not finite; {}; fix: lower the learning rates, check the dataset's rewards for huge values, or enable observation normalisation",
        checkpoint.as_ref().map_or("no checkpoint was written yet".to_string(), |p| format!("the last good checkpoint is {}", p.display()))
    )]
    NonFinite {
        metric: String,
        step: u64,
        value: f32,
        checkpoint: Option<PathBuf>,
    },

    /// Training stopped on Ctrl-C / SIGTERM (`train::interrupt`) after saving what it had.
    #[error("interrupted: {what}; to continue: {resume}")]
    Interrupted { what: String, resume: String },

    /// A run folder that cannot be resumed or evaluated.
    #[error("run {}: {message}; fix: {fix}", path.display())]
    Run {
        path: PathBuf,
        message: String,
        fix: String,
    },

    /// `train --resume` refused before anything in the run was rewritten: names the file and
    /// the key at fault (a checkpoint file, `train_state.json`'s `step`) and the fix.
    #[error("cannot resume from {}: `{key}`: {message}; fix: {fix}", path.display())]
    Resume {
        path: PathBuf,
        key: String,
        message: String,
        fix: String,
    },
}

/// " row N" for errors that point at a row, "" otherwise.
/// `: \`key\`` for a dataset error at a key; nothing for one about the whole file (key `/`,
/// the HDF5 root group), which would only read as noise.
fn at_key(key: &str) -> String {
    if key == "/" {
        String::new()
    } else {
        format!(": `{key}`")
    }
}

fn at_row(row: &Option<usize>) -> String {
    row.map(|r| format!(" row {r}")).unwrap_or_default()
}

/// The usual fix for an I/O error of this kind ("" where there is no general one).
fn io_fix(e: &std::io::Error) -> &'static str {
    use std::io::ErrorKind::*;
    match e.kind() {
        NotFound => "; fix: check the path (relative paths start at the current folder)",
        PermissionDenied | ReadOnlyFilesystem => {
            "; fix: check the permissions of the path and its folder"
        }
        AlreadyExists | NotADirectory => {
            "; fix: a file is in the way: move it or choose another path"
        }
        IsADirectory => "; fix: pass a file, not a folder",
        StorageFull | QuotaExceeded => "; fix: free disk space",
        _ => "",
    }
}

/// ":N" for errors that point at a line, "" otherwise.
fn at_line(line: &Option<usize>) -> String {
    line.map(|l| format!(":{l}")).unwrap_or_default()
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
