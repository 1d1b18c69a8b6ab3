//! One error type for the whole crate. Every variant that comes from user input names the
//! thing that was wrong (file, key, env, index) and, where there is one, the fix.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("unknown environment `{name}`; known environments: {}", known.join(", "))]
    UnknownEnv { name: String, known: Vec<&'static str> },

    #[error("{env}: action has {got} values, expected {expected} (the env's action_dim)")]
    ActionDim { env: &'static str, expected: usize, got: usize },

    #[error("{env}: action[{index}] = {value} is not finite; check the policy output for NaN/Inf")]
    NonFiniteAction { env: &'static str, index: usize, value: f32 },

    #[error("{env}: {what} has {got} values, expected {expected}")]
    StateDim { env: &'static str, what: &'static str, expected: usize, got: usize },

    #[error("{env}: this environment has no goal space (only the mazes are goal-conditioned)")]
    NotGoalConditioned { env: &'static str },

    #[error("model file {} is missing: {fix}", path.display())]
    AssetMissing { path: PathBuf, fix: &'static str },

    #[error("MuJoCo could not load the model for {env} ({source_desc}): {message}")]
    ModelLoad { env: &'static str, source_desc: String, message: String },

    #[error("{env}: {message}")]
    Model { env: &'static str, message: String },

    #[error("vectorised runner: {0}")]
    VecEnv(String),

    #[error("I/O error on {}: {source}", path.display())]
    Io { path: PathBuf, #[source] source: std::io::Error },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
