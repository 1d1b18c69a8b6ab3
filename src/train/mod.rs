//! Training: experiment configs ([`config`]), the loop ([`runner`]) and run checkpoints
//! ([`checkpoint`]). `subgoal train` and `subgoal eval` are thin wrappers over
//! [`runner::train`] and [`runner::eval_run`].

pub mod checkpoint;
pub mod config;
pub mod runner;

pub use config::ExperimentConfig;
pub use runner::{TrainOptions, TrainSummary, eval_run, train};
