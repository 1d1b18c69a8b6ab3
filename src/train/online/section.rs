//! The `[online]` section of an experiment file: which learner an online run trains (TD3,
//! the goal-reaching ant's goal_td3, HIRO), its env copies, warm-up, buffer, evaluation and
//! the learners' own settings, with the checks the config layer places in the file.

use crate::agents::hiro::HiroConfig;
use crate::agents::td3::Td3Config;
use crate::env::ant_reacher;
use crate::train::goal_reacher::HindsightConfig;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Which learner an online run trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnlineAlgorithm {
    /// Flat TD3 (`[online.td3]`).
    #[default]
    Td3,
    /// HIRO (`[online.hiro]`).
    Hiro,
    /// TD3 with hindsight goals on `ant-reacher` (`[online.td3]`, `[online.hindsight]`;
    /// `goal_reacher.rs`).
    GoalTd3,
}

impl OnlineAlgorithm {
    pub fn name(self) -> &'static str {
        match self {
            Self::Td3 => "td3",
            Self::Hiro => "hiro",
            Self::GoalTd3 => "goal_td3",
        }
    }
}

/// The `[online]` section.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnlineSection {
    pub algorithm: OnlineAlgorithm,
    /// Env copies stepped together; each iteration adds `envs` env steps.
    pub envs: usize,
    /// Host threads for the copies (0: one per core).
    pub threads: usize,
    /// Env steps of uniformly random actions (goals too, for HIRO) before the policy acts
    /// and the updates start (with `init_from`: of the loaded policy's actions).
    pub warmup: u64,
    /// Gradient updates per env step once the warm-up is over.
    pub updates_per_step: usize,
    /// TD3's replay capacity (HIRO's buffers are `low_buffer` / `high_buffer`).
    pub buffer_size: usize,
    /// Write every transition the run collects (warm-up included) to `RUN/replay.hdf5` in
    /// D4RL's layout, episodes contiguous: a medium-replay dataset.
    pub record_dataset: bool,
    /// End the run after the first evaluation whose mean return reaches this (its checkpoint
    /// is then the policy at that level, e.g. a third of expert return for a medium
    /// dataset).
    pub stop_at_return: Option<f64>,
    /// Start TD3 from the agent of this run folder (or checkpoint folder) instead of fresh
    /// networks — weights, optimizer moments and hyperparameters all come from it — to keep
    /// training a policy, e.g. the medium one on towards expert. When the folder holds the
    /// run's recorded experience (`replay.hdf5`, `record_dataset`), the replay buffer starts
    /// with it; otherwise empty. TD3 only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_from: Option<PathBuf>,
    pub td3: Td3Config,
    pub hiro: HiroConfig,
    pub hindsight: HindsightConfig,
}

impl Default for OnlineSection {
    fn default() -> Self {
        Self {
            algorithm: OnlineAlgorithm::Td3,
            envs: 1,
            threads: 1,
            warmup: 10_000,
            updates_per_step: 1,
            buffer_size: 1_000_000,
            record_dataset: false,
            stop_at_return: None,
            init_from: None,
            td3: Td3Config::default(),
            hiro: HiroConfig::default(),
            hindsight: HindsightConfig::default(),
        }
    }
}

impl OnlineSection {
    /// Errors as `(key, message, fix)` for the config layer to place in the file.
    pub fn check(&self, obs_dim: usize) -> std::result::Result<(), (String, String, String)> {
        for (key, v) in [
            ("envs", self.envs),
            ("updates_per_step", self.updates_per_step),
            ("buffer_size", self.buffer_size),
        ] {
            if v == 0 {
                return Err((
                    key.into(),
                    "must be at least 1".into(),
                    "use a positive value".into(),
                ));
            }
        }
        if let Some(x) = self.stop_at_return
            && !x.is_finite()
        {
            return Err((
                "stop_at_return".into(),
                format!("is {x}"),
                "give a finite return, or leave the key out".into(),
            ));
        }
        if self.init_from.is_some() && self.algorithm != OnlineAlgorithm::Td3 {
            return Err((
                "init_from".into(),
                format!("applies to td3, not {}", self.algorithm.name()),
                "leave init_from out for HIRO runs".into(),
            ));
        }
        if self.algorithm == OnlineAlgorithm::GoalTd3 && obs_dim != ant_reacher::OBS_DIM {
            return Err((
                "algorithm".into(),
                format!(
                    "goal_td3 trains the ant-reacher controller (observations of {} values), \
                     this env has {obs_dim}",
                    ant_reacher::OBS_DIM
                ),
                "set [env] name = \"ant-reacher\" (configs/antmaze/ant_reacher.toml)".into(),
            ));
        }
        let agent = match self.algorithm {
            OnlineAlgorithm::Td3 | OnlineAlgorithm::GoalTd3 => self.td3.check(),
            OnlineAlgorithm::Hiro => self.hiro.resolve(obs_dim).map(|_| ()),
        };
        agent.map_err(|e| {
            let section = self.algorithm.name();
            (
                section.into(),
                e.to_string(),
                format!("see the [online.{section}] keys (src/agents/{section}.rs)"),
            )
        })
    }
}
