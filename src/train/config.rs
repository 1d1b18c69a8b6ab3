//! Experiment configs (TOML): plain serde structs with `deny_unknown_fields`, so a misspelt
//! key is an error naming the file and line.
//!
//! ```toml
//! [env]
//! name = "maze2d-umaze"
//!
//! [dataset]                      # one of:
//! path = "runs/data/maze2d-umaze-100k.hdf5"    # a D4RL HDF5 file or a Minari folder
//! collect = { steps = 100000, noise = 0.5 }    # maze2d: make one into the run folder
//!
//! [agent]
//! kind = "iql"                   # bc | iql | td3_bc | … (see agents::registry::KINDS)
//! [agent.config]                 # that agent's own config struct; omitted keys take defaults
//! expectile = 0.9
//!
//! [sampler]
//! kind = "goal"                  # uniform (default) | goal
//! [sampler.goal]                 # data::sampler::GoalSamplerConfig
//! reward = { kind = "sparse", epsilon = 0.5 }
//!
//! [train]
//! steps = 100000
//! ```
//!
//! Online runs (TD3, HIRO; `train::online`) have an `[online]` section instead of
//! `[dataset]` and `[agent]`:
//!
//! ```toml
//! [env]
//! name = "hiro-antmaze"
//!
//! [online]
//! algorithm = "hiro"             # td3 | hiro
//! [online.hiro]                  # agents::hiro::HiroConfig ([online.td3]: Td3Config)
//! goal_dims = [0, 1]
//! goal_bounds = [10.0]
//!
//! [train]
//! steps = 2000000                # env steps
//! ```
//!
//! One seed (`train.seed`) drives everything: the agent's `seed` (unless `[agent.config]`
//! sets one), the batch stream (batch k is drawn with a sampler seeded from (seed, k)), the
//! dataset collection (unless `collect.seed` is set) and the evaluation episodes.

use crate::agents::registry;
use crate::data::sampler::GoalSamplerConfig;
use crate::error::{Error, Result};
use crate::higoc::control::ControlConfig;
use crate::higoc::cvae::CvaeConfig;
use crate::nn::device::DeviceChoice;
use crate::train::online::OnlineSection;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    pub env: EnvSection,
    /// Offline runs only (an `[online]` run collects its own data).
    #[serde(default, skip_serializing_if = "DatasetSection::is_empty")]
    pub dataset: DatasetSection,
    /// Offline runs only (an `[online]` run's agent is `[online.td3]` / `[online.hiro]`).
    #[serde(default, skip_serializing_if = "AgentSection::is_empty")]
    pub agent: AgentSection,
    /// Online training (TD3, HIRO): see `train::online`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub online: Option<OnlineSection>,
    #[serde(default)]
    pub sampler: SamplerSection,
    #[serde(default)]
    pub train: TrainSection,
    /// HiGOC: a subgoal CVAE, trained into `RUN/cvae` before the low level; it supplies the
    /// noisy goals (eq. 3) and the planner's decoder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cvae: Option<CvaeConfig>,
    /// HiGOC evaluation (`subgoal plan`): planner and replanning settings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planner: Option<ControlConfig>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSection {
    /// An env name `subgoal envs` lists (D4RL suffixes accepted).
    pub name: String,
}

#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSection {
    /// A D4RL HDF5 file or a Minari dataset folder (relative paths: from the working folder).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub path: Option<PathBuf>,
    /// Collect a maze2d dataset by D4RL's procedure into `RUN/dataset.hdf5`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub collect: Option<CollectSection>,
}

impl DatasetSection {
    pub fn is_empty(&self) -> bool {
        self.path.is_none() && self.collect.is_none()
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollectSection {
    pub steps: usize,
    /// Defaults to `train.seed`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Gaussian action noise σ (D4RL's noisy maze2d used 0.5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise: Option<f64>,
}

#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentSection {
    pub kind: String,
    /// The agent's own config table; checked by its serde struct.
    #[serde(default)]
    pub config: toml::Table,
}

impl AgentSection {
    pub fn is_empty(&self) -> bool {
        self.kind.is_empty() && self.config.is_empty()
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SamplerKind {
    /// Uniform transitions with the dataset's rewards; the agent has no goal input.
    #[default]
    Uniform,
    /// Goal-relabeled transitions (`GoalSamplerConfig`); the agent gets the env's goal space.
    Goal,
}

#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamplerSection {
    pub kind: SamplerKind,
    /// Used when `kind = "goal"`.
    pub goal: GoalSamplerConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSection {
    /// Gradient steps in all.
    pub steps: u64,
    pub batch_size: usize,
    pub seed: u64,
    /// Metrics are read back (and written to metrics.jsonl) every this many steps.
    pub log_every: u64,
    /// Evaluate every this many steps (0: only at the end).
    pub eval_every: u64,
    /// Episodes per evaluation, run as parallel env copies.
    pub eval_episodes: usize,
    /// Host threads for the evaluation envs (0: one per core).
    pub eval_threads: usize,
    pub checkpoint_every: u64,
    pub device: DeviceChoice,
    /// Normalise observations (and goals) with the dataset's mean and std.
    pub normalize_obs: bool,
    /// Keep the agent of the best evaluation so far in `RUN/best/` (`train::checkpoint`).
    pub keep_best: bool,
}

impl Default for TrainSection {
    fn default() -> Self {
        Self {
            steps: 1_000_000,
            batch_size: 256,
            seed: 0,
            log_every: 1000,
            eval_every: 10_000,
            eval_episodes: 10,
            eval_threads: 0,
            checkpoint_every: 10_000,
            device: DeviceChoice::Cpu,
            normalize_obs: true,
            keep_best: true,
        }
    }
}

/// 1-based line of byte `offset` in `text`.
pub fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())]
        .bytes()
        .filter(|&b| b == b'\n')
        .count()
        + 1
}

fn toml_err(path: &Path, text: &str, e: &toml::de::Error, fix: &str) -> Error {
    Error::Config {
        path: path.to_path_buf(),
        line: e.span().map(|s| line_of(text, s.start)),
        message: e.message().trim().to_string(),
        fix: fix.to_string(),
    }
}

/// The line of the `[section]` header in `text`, if written there.
fn section_line(text: &str, section: &str) -> Option<usize> {
    text.lines()
        .position(|l| {
            let t = l.trim();
            t.starts_with('[') && t.trim_start_matches('[').trim_end_matches(']').trim() == section
        })
        .map(|i| i + 1)
}

/// The line of `key = …` inside the `[section]` table of `text` (`""`: the top level), the key
/// written bare or quoted, if written there.
pub(crate) fn key_line(text: &str, section: &str, key: &str) -> Option<usize> {
    let mut current = "";
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if let Some(header) = t.strip_prefix('[') {
            current = header.split(']').next().unwrap_or_default().trim();
            continue;
        }
        let Some((k, _)) = t.split_once('=') else {
            continue;
        };
        let k = k.trim();
        let k = k
            .strip_prefix('"')
            .and_then(|k| k.strip_suffix('"'))
            .or_else(|| k.strip_prefix('\'').and_then(|k| k.strip_suffix('\'')))
            .unwrap_or(k);
        if current == section && k == key {
            return Some(i + 1);
        }
    }
    None
}

impl ExperimentConfig {
    /// Reads and checks a config file; errors name the file and line.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses `text` (read from `path`, used in messages) and checks every section.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let cfg: Self = toml::from_str(text).map_err(|e| {
            toml_err(
                path,
                text,
                &e,
                "remove or correct the key; sections: env, dataset, agent, sampler, train, online",
            )
        })?;
        if cfg.online.is_some() {
            cfg.check_online(text, path)?;
            return Ok(cfg);
        }
        if cfg.agent.is_empty() {
            return Err(Error::Config {
                path: path.to_path_buf(),
                line: None,
                message: "no [agent] section".into(),
                fix: format!(
                    "add `[agent]` with `kind = ` one of {} (offline), or an `[online]` section",
                    registry::KINDS.join(", ")
                ),
            });
        }
        match registry::check_in_file(&cfg.agent.kind, text) {
            None => {
                return Err(Error::Config {
                    path: path.to_path_buf(),
                    line: key_line(text, "agent", "kind"),
                    message: format!("unknown agent kind `{}`", cfg.agent.kind),
                    fix: format!("use one of: {}", registry::KINDS.join(", ")),
                });
            }
            Some(Err(e)) => {
                return Err(toml_err(
                    path,
                    text,
                    &e,
                    &format!(
                        "see the `{}` agent's config struct for its keys",
                        cfg.agent.kind
                    ),
                ));
            }
            Some(Ok(())) => {}
        }
        // The agent's value ranges, here rather than when the agent is built (after the data
        // has loaded), so that the error can name this file and line.
        registry::check_config(&cfg.agent.kind, cfg.agent_table()).map_err(|e| {
            let key = match &e {
                Error::AgentConfig { key, .. } => *key,
                _ => "",
            };
            Error::Config {
                path: path.to_path_buf(),
                line: key_line(text, "agent.config", key)
                    .or_else(|| section_line(text, &format!("agent.config.{key}")))
                    .or_else(|| section_line(text, "agent")),
                message: e.to_string(),
                fix: format!(
                    "change `{key}` in [agent.config] (the `{}` agent's config struct documents its range)",
                    cfg.agent.kind
                ),
            }
        })?;
        cfg.check(text, path)?;
        Ok(cfg)
    }

    fn check(&self, text: &str, path: &Path) -> Result<()> {
        let err = |section: &str, key: &str, message: String, fix: &str| Error::Config {
            path: path.to_path_buf(),
            line: key_line(text, section, key),
            message: format!("`{section}.{key}`: {message}"),
            fix: fix.to_string(),
        };
        let name = crate::env::canonical_name(&self.env.name).ok_or_else(|| {
            err(
                "env",
                "name",
                format!("unknown environment `{}`", self.env.name),
                &format!("use one of: {}", crate::env::ENV_NAMES.join(", ")),
            )
        })?;
        match (&self.dataset.path, &self.dataset.collect) {
            (Some(_), Some(_)) => {
                return Err(err(
                    "dataset",
                    "collect",
                    "both `path` and `collect` are set".into(),
                    "keep one of them",
                ));
            }
            (None, None) => {
                return Err(err(
                    "dataset",
                    "path",
                    "no dataset".into(),
                    "set `path` to a D4RL/Minari file, or `collect = { steps = N }` for maze2d",
                ));
            }
            (None, Some(c)) => {
                if !name.starts_with("maze2d-") {
                    return Err(err(
                        "dataset",
                        "collect",
                        format!("{name}: only maze2d datasets can be collected here"),
                        "set `path` to a dataset file",
                    ));
                }
                if c.steps < 2 {
                    return Err(err(
                        "dataset",
                        "collect",
                        "`steps` must be at least 2".into(),
                        "collect more rows",
                    ));
                }
            }
            _ => {}
        }
        let t = &self.train;
        for (key, v) in [
            ("steps", t.steps),
            ("log_every", t.log_every),
            ("checkpoint_every", t.checkpoint_every),
        ] {
            if v == 0 {
                return Err(err(
                    "train",
                    key,
                    "must be at least 1".into(),
                    "use a positive value",
                ));
            }
        }
        if t.batch_size == 0 {
            return Err(err(
                "train",
                "batch_size",
                "must be at least 1".into(),
                "use a positive value",
            ));
        }
        if t.eval_episodes == 0 {
            return Err(err(
                "train",
                "eval_episodes",
                "must be at least 1".into(),
                "use a positive value",
            ));
        }
        if t.seed > i64::MAX as u64 {
            return Err(err(
                "train",
                "seed",
                "does not fit TOML's integers".into(),
                "use a seed below 2^63",
            ));
        }
        if self.sampler.kind == SamplerKind::Goal {
            let g = &self.sampler.goal;
            g.validate().map_err(|e| {
                err(
                    "sampler.goal",
                    "p_future",
                    e.to_string(),
                    "see GoalSamplerConfig",
                )
            })?;
            if g.noisy.eta > 0.0 && self.cvae.is_none() {
                return Err(err(
                    "sampler.goal.noisy",
                    "eta",
                    format!(
                        "is {}: noisy goals are decoded by a subgoal CVAE, and this config has none",
                        g.noisy.eta
                    ),
                    "add a `[cvae]` section (HiGOC), or set `noisy = { eta = 0.0 }` in [sampler.goal]",
                ));
            }
        }
        if let Some(c) = &self.cvae {
            if self.sampler.kind != SamplerKind::Goal {
                return Err(err(
                    "sampler",
                    "kind",
                    "a [cvae] section needs goal-relabeled sampling".into(),
                    "set `kind = \"goal\"` in [sampler]",
                ));
            }
            c.check()
                .map_err(|e| err("cvae", "hidden", e.to_string(), "see CvaeConfig"))?;
        }
        if let Some(p) = &self.planner {
            p.check()
                .map_err(|e| err("planner", "cem", e.to_string(), "see ControlConfig"))?;
        }
        Ok(())
    }

    /// The checks of an `[online]` run: no dataset or agent sections, a known env, positive
    /// counts, the agent config valid, and every seed from `train.seed`.
    fn check_online(&self, text: &str, path: &Path) -> Result<()> {
        let err = |section: &str, key: &str, message: String, fix: &str| Error::Config {
            path: path.to_path_buf(),
            line: key_line(text, section, key).or_else(|| section_line(text, section)),
            message: format!("`{section}.{key}`: {message}"),
            fix: fix.to_string(),
        };
        let online = self.online.as_ref().expect("online run");
        if !self.dataset.is_empty() {
            return Err(err(
                "dataset",
                "path",
                "an [online] run collects its own data".into(),
                "remove the [dataset] section (or the [online] one for offline training)",
            ));
        }
        if !self.agent.is_empty() {
            return Err(err(
                "agent",
                "kind",
                "an [online] run takes its agent from [online.td3] / [online.hiro]".into(),
                "remove the [agent] section; set `algorithm` in [online]",
            ));
        }
        let name = crate::env::canonical_name(&self.env.name).ok_or_else(|| {
            err(
                "env",
                "name",
                format!("unknown environment `{}`", self.env.name),
                &format!("use one of: {}", crate::env::ENV_NAMES.join(", ")),
            )
        })?;
        let t = &self.train;
        for (key, v) in [
            ("steps", t.steps),
            ("log_every", t.log_every),
            ("checkpoint_every", t.checkpoint_every),
            ("batch_size", t.batch_size as u64),
            ("eval_episodes", t.eval_episodes as u64),
        ] {
            if v == 0 {
                return Err(err(
                    "train",
                    key,
                    "must be at least 1".into(),
                    "use a positive value",
                ));
            }
        }
        if t.seed > i64::MAX as u64 {
            return Err(err(
                "train",
                "seed",
                "does not fit TOML's integers".into(),
                "use a seed below 2^63",
            ));
        }
        for (section, seed) in [
            ("online.td3", online.td3.seed),
            ("online.hiro", online.hiro.seed),
        ] {
            if seed != 0 && seed != t.seed {
                return Err(err(
                    section,
                    "seed",
                    format!(
                        "is {seed}, but an online run's seeds all come from train.seed ({})",
                        t.seed
                    ),
                    "remove it and set `seed` in [train]",
                ));
            }
        }
        let obs_dim = crate::env::make(name)?.spec().obs_dim;
        online.check(obs_dim).map_err(|(key, message, fix)| {
            let section = match key.as_str() {
                "td3" | "hiro" => format!("online.{key}"),
                _ => "online".to_string(),
            };
            let key = if section == "online" {
                key
            } else {
                "seed".into()
            };
            Error::Config {
                path: path.to_path_buf(),
                line: key_line(text, &section, &key).or_else(|| section_line(text, &section)),
                message: if section == "online" {
                    format!("`online.{key}`: {message}")
                } else {
                    format!("[{section}]: {message}")
                },
                fix,
            }
        })
    }

    /// The agent config with the run's seed and length filled in (unless the file sets them):
    /// `seed`, and the schedule lengths of `registry::run_length_keys`.
    pub fn agent_table(&self) -> toml::Value {
        let mut table = self.agent.config.clone();
        table
            .entry("seed")
            .or_insert_with(|| toml::Value::Integer(self.train.seed as i64));
        for key in registry::run_length_keys(&self.agent.kind) {
            table
                .entry(*key)
                .or_insert_with(|| toml::Value::Integer(self.train.steps as i64));
        }
        toml::Value::Table(table)
    }

    /// This config with every default written out (agent config included), as TOML.
    pub fn resolved_toml(&self) -> Result<String> {
        let mut full = self.clone();
        if let Some(o) = &mut full.online {
            // Record the seeds the run really uses (all from train.seed).
            (o.td3.seed, o.hiro.seed) = (self.train.seed, self.train.seed);
        } else if let toml::Value::Table(t) =
            registry::resolve_config(&self.agent.kind, self.agent_table())?
        {
            full.agent.config = t;
        }
        toml::to_string_pretty(&full).map_err(|e| Error::Config {
            path: PathBuf::from("config.toml"),
            line: None,
            message: format!("cannot write the resolved config: {e}"),
            fix: "report this as a bug".into(),
        })
    }
}
