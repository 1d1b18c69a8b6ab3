//! subgoal: hierarchical, goal-conditioned offline RL with batched GPU hot loops.
//!
//! Layout: `env` (MuJoCo environments, mazes, vectorised runner), `data` (datasets,
//! samplers, collectors), `nn` (burn modules), `agents` (one file per algorithm), `train`
//! (configs, training loop, checkpoints), `planner` (CEM over CVAE latents, backends),
//! `higoc` (CVAE, replanning control, the demo), `report` (tables and pictures), `rng` (random streams checkpoints save), `tour` (the
//! environment tour behind `subgoal tour`).

pub mod agents;
pub mod data;
pub mod env;
pub mod error;
pub mod eval;
pub mod files;
pub mod gpu;
pub mod higoc;
pub mod interrupt;
pub mod nn;
pub mod planner;
pub mod progress;
pub mod report;
pub mod rng;
pub mod sweep;
pub mod tour;
pub mod train;

pub use error::{Error, Result};
