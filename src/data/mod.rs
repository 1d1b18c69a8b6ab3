//! The offline-data layer: datasets, their files, statistics and batch samplers.
//!
//! - `dataset`: the columnar f32 [`Dataset`], episode boundaries and the D4RL transition view.
//! - `d4rl`: read/write the D4RL HDF5 layout (atomic writes, h5py-compatible bools).
//! - `minari`: read Minari dataset folders, flattened to D4RL rows.
//! - `stats`: seed 003 Table 1 return statistics and the return-quantile "refined dataset";
//!   the reports behind `subgoal dataset info` / `subgoal dataset filter`.
//! - `relabel`: goal space, TDM (seed 000 eq. 2) and sparse rewards, the CVAE goal codec.
//! - `sampler`: uniform, goal-relabeled (with noisy goals, eq. 3) and subgoal-pair samplers.
//! - `replay`: the ring replay buffer of the online learners (TD3, HIRO).
//! - `columns`: the chunked column files a checkpoint keeps replay rows in (each checkpoint
//!   writes only the chunks that changed since the last).
//! - `h5`: shared HDF5 reading/writing helpers.

pub mod batch;
pub mod collect;
pub mod columns;
pub mod d4rl;
pub mod dataset;
mod h5;
pub mod minari;
pub mod relabel;
pub mod replay;
pub mod sampler;
pub mod stats;

pub use dataset::{Dataset, DatasetParts, Episode, Infos, Rows, Transitions};
pub use relabel::{GoalCodec, GoalSpace, RewardRule};
pub use sampler::{
    FutureOffset, GoalBatch, GoalSampler, GoalSamplerConfig, GoalSource, NoisyGoalConfig,
    SubgoalPairBatch, SubgoalPairConfig, SubgoalPairSampler, TransitionBatch, UniformSampler,
};
pub use stats::{FilterSummary, filter_by_return_quantile, filter_file, info_report, load_any};
