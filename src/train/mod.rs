//! Training: experiment configs ([`config`]), the offline loop ([`runner`]), the online loop
//! ([`online`]: TD3, HIRO), run checkpoints ([`checkpoint`]) and run comparisons
//! ([`compare`]). `subgoal train` and
//! `subgoal eval` are thin wrappers over [`runner::train`] and [`runner::eval_run`], which
//! hand configs with an `[online]` section to [`online`].

pub mod checkpoint;
pub mod compare;
pub mod config;
pub mod export;
pub mod goal_reacher;
pub mod lock;
pub mod lockstep;
pub mod members;
pub mod online;
pub mod overrides;
pub mod run_folder;
pub mod run_record;
pub mod runner;

pub use config::ExperimentConfig;
pub use runner::{TrainOptions, TrainSummary, eval_run, train};
