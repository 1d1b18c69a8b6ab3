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

pub use super::overrides::{apply_sets, path_with_sets, set_dotted};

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

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamplerSection {
    pub kind: SamplerKind,
    /// Used when `kind = "goal"`.
    pub goal: GoalSamplerConfig,
    /// Uniform batches: each reward r becomes `reward_scale · r + reward_bias`, as CORL sets
    /// them per dataset (antmaze IQL: bias −1, so reaching the goal is worth 0 and every other
    /// step −1). Goal batches relabel their rewards and leave these at their defaults.
    pub reward_scale: f32,
    pub reward_bias: f32,
    /// Uniform batches: first scale every reward by 1000 / (max − min episode return of the
    /// dataset), as CORL's IQL and CQL do on the locomotion datasets (`modify_reward`), so a
    /// return range of the data spans 1000 whatever the env's reward scale; `reward_scale`
    /// and `reward_bias` then apply to the normalised reward (CORL's CQL order).
    pub normalize_returns: bool,
}

impl Default for SamplerSection {
    fn default() -> Self {
        Self {
            kind: SamplerKind::Uniform,
            goal: GoalSamplerConfig::default(),
            reward_scale: 1.0,
            reward_bias: 0.0,
            normalize_returns: false,
        }
    }
}

/// The affine reward map of uniform batches, `r ↦ scale·r + bias` ([`SamplerSection`]):
/// `normalize_returns` folded into the scale with `returns`, the dataset's episode returns.
/// Errors when the returns span nothing to normalise by.
pub fn reward_map(s: &SamplerSection, returns: &[f64]) -> std::result::Result<(f32, f32), String> {
    if !s.normalize_returns {
        return Ok((s.reward_scale, s.reward_bias));
    }
    let (lo, hi) = returns
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &r| {
            (lo.min(r), hi.max(r))
        });
    if !(hi > lo) {
        return Err(format!(
            "normalize_returns: the dataset's {} episode returns span [{lo}, {hi}], nothing to \
             normalise by",
            returns.len()
        ));
    }
    Ok(((1000.0 / (hi - lo)) as f32 * s.reward_scale, s.reward_bias))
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
    /// Start from the networks of an earlier offline run of the same agent kind and shapes
    /// (its run folder, whose `checkpoint/` is taken, or a checkpoint folder such as
    /// `RUN/best`), with this file's agent settings and fresh optimizers: fine-tuning at a
    /// lower learning rate, as seed 003's "new BCQ" does. Unset: fresh networks.
    pub init_from: Option<PathBuf>,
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
            init_from: None,
        }
    }
}

/// The top-level sections an experiment file may have: every field of [`ExperimentConfig`]
/// (`tests/train_config.rs` checks that serde accepts exactly these). The hint of a misspelt
/// section is made from this list.
pub const SECTIONS: &[&str] = &[
    "env", "dataset", "agent", "online", "sampler", "train", "cvae", "planner",
];

/// Keys whose integers must be at least 1 (checked below); a value of the wrong type there
/// asks for "a positive integer" rather than "a non-negative integer".
const POSITIVE_KEYS: &[&str] = &[
    "train.steps",
    "train.log_every",
    "train.checkpoint_every",
    "train.batch_size",
    "train.eval_episodes",
    "online.envs",
    "online.updates_per_step",
    "online.buffer_size",
];

/// 1-based line of byte `offset` in `text`.
pub fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())]
        .bytes()
        .filter(|&b| b == b'\n')
        .count()
        + 1
}

/// A serde error of `text` as a config error: the line from its span, the dotted key at that
/// span (`train.steps`), and for a value of the wrong type what is expected in words.
/// `fix` is the fix of any other error (an unknown key); `""`: [`unknown_key_fix`] at the top
/// level, "remove or correct the key" inside a section.
pub(crate) fn toml_err(path: &Path, text: &str, e: &toml::de::Error, fix: &str) -> Error {
    let at = e.span().map(|s| s.start);
    let line = at.map(|at| line_of(text, at));
    let raw = e.message().trim();
    let err = |message: String, fix: String| Error::Config {
        path: path.to_path_buf(),
        line,
        message,
        fix,
    };
    let Some(found) = key_path_at(text, at.unwrap_or(usize::MAX)) else {
        return err(
            raw.to_string(),
            "correct the TOML syntax on that line (https://toml.io)".into(),
        );
    };
    let key = &found.path;
    let dotted = key.join(".");
    let section = |key: &[String]| key[..key.len().saturating_sub(1)].join(".");
    if let (Some((got, expected)), Some(last)) = (type_mismatch(raw), key.last()) {
        let words = expected_in_words(expected, &dotted);
        let place = match section(key) {
            s if s.is_empty() => String::new(),
            s => format!(" in [{s}]"),
        };
        let numeric = words.contains("integer") || words.contains("number");
        let unquoted = got
            .strip_prefix("string \"")
            .and_then(|g| g.strip_suffix('"'))
            .filter(|g| numeric && g.trim().parse::<f64>().is_ok());
        let what = if found.in_array {
            format!("every element of `{last}`")
        } else {
            format!("`{last}`")
        };
        let fix = match unquoted {
            Some(inner) if !found.in_array => format!(
                "write the number without quotes (`{last} = {}`){place}, or remove the key for its default",
                inner.trim()
            ),
            _ => format!("set {what}{place} to {words}, or remove the key for its default"),
        };
        let element = if found.in_array { " (an element)" } else { "" };
        return err(
            format!("`{dotted}`{element}: expected {words}, got {got}"),
            fix,
        );
    }
    if let Some(field) = raw
        .strip_prefix("missing field `")
        .and_then(|f| f.strip_suffix('`'))
    {
        // The span is the table's header: name the section from that line.
        let table = match dotted.as_str() {
            "" => line
                .and_then(|l| text.lines().nth(l - 1))
                .map(|h| {
                    h.trim()
                        .trim_matches(|c| c == '[' || c == ']')
                        .trim()
                        .to_string()
                })
                .unwrap_or_default(),
            d => d.to_string(),
        };
        return err(
            format!("[{table}]: missing key `{field}`"),
            format!("add `{field} = …` to [{table}]"),
        );
    }
    match (key.len() > 1, fix.is_empty()) {
        (true, empty) => err(
            // serde names an unknown key and the keys it may be; any other error is the
            // value's.
            if raw.starts_with("unknown field") {
                raw.to_string()
            } else {
                format!("`{dotted}`: {raw}")
            },
            if raw.starts_with("unknown variant") {
                format!("set `{dotted}` to one of the values listed")
            } else if empty {
                "remove or correct the key".into()
            } else {
                fix.into()
            },
        ),
        (false, true) => err(raw.to_string(), unknown_key_fix()),
        (false, false) => err(raw.to_string(), fix.into()),
    }
}

/// The fix of an unknown key in an experiment file, with the sections it may have.
fn unknown_key_fix() -> String {
    format!(
        "remove or correct the key; sections: {}",
        SECTIONS.join(", ")
    )
}

/// `(got, expected)` of serde's "invalid type: X, expected Y" / "invalid value: X, expected
/// Y", `None` for any other message.
fn type_mismatch(message: &str) -> Option<(&str, &str)> {
    let rest = message
        .strip_prefix("invalid type: ")
        .or_else(|| message.strip_prefix("invalid value: "))?;
    let (got, expected) = rest.rsplit_once(", expected ")?;
    Some((got, expected))
}

/// serde's name of an expected type (`u64`, `a boolean`) in words, for the key `dotted`.
fn expected_in_words(expected: &str, dotted: &str) -> String {
    match expected {
        "u8" | "u16" | "u32" | "u64" | "u128" | "usize" => {
            if POSITIVE_KEYS.contains(&dotted) {
                "a positive integer".into()
            } else {
                "a non-negative integer".into()
            }
        }
        "i8" | "i16" | "i32" | "i64" | "i128" | "isize" => "an integer".into(),
        "f32" | "f64" => "a number".into(),
        "a boolean" => "`true` or `false`".into(),
        "a string" => "a quoted string".into(),
        "a sequence" => "an array (`[…]`)".into(),
        other => other.into(),
    }
}

/// Where in an experiment file a byte is: the dotted key path (`["train", "steps"]`) whose
/// key or value holds it, and whether it is inside an array of that key's.
struct KeyAt {
    path: Vec<String>,
    in_array: bool,
}

/// [`KeyAt`] byte `at` of `text` (an empty path where no key holds it); `None` when `text`
/// is not valid TOML.
fn key_path_at(text: &str, at: usize) -> Option<KeyAt> {
    let root = toml::de::DeTable::parse(text).ok()?;
    let mut found = KeyAt {
        path: Vec::new(),
        in_array: false,
    };
    find_in_table(root.get_ref(), at, &mut found);
    found.path.reverse();
    Some(found)
}

/// Pushes (innermost first) the keys of `table` down to the one at byte `at`.
fn find_in_table(table: &toml::de::DeTable<'_>, at: usize, found: &mut KeyAt) -> bool {
    for (k, v) in table.iter() {
        let here = k.span().contains(&at) || v.span().contains(&at);
        // A `[section]` table's span need not cover its keys: look inside it anyway.
        if find_in_value(v.get_ref(), at, found) || here {
            found.path.push(k.get_ref().to_string());
            return true;
        }
    }
    false
}

fn find_in_value(value: &toml::de::DeValue<'_>, at: usize, found: &mut KeyAt) -> bool {
    match value {
        toml::de::DeValue::Table(t) => find_in_table(t, at, found),
        toml::de::DeValue::Array(a) => a.iter().any(|v| {
            let hit = find_in_value(v.get_ref(), at, found);
            if !hit && v.span().contains(&at) && !found.in_array {
                found.in_array = true;
                return true;
            }
            hit
        }),
        _ => false,
    }
}

/// The line of the `[section]` header in `text`, if written there.
pub(super) fn section_line(text: &str, section: &str) -> Option<usize> {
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

/// A run folder's own `config.toml`, read and checked; a folder without one is said to be no
/// run folder, with `fix` (what the caller wanted a run for).
pub fn load_run_config(run: &Path, fix: &str) -> Result<ExperimentConfig> {
    let path = run.join("config.toml");
    if !path.exists() {
        return Err(Error::Run {
            path: run.to_path_buf(),
            message: "not a run folder (no config.toml)".into(),
            fix: fix.into(),
        });
    }
    ExperimentConfig::load(&path)
}

impl ExperimentConfig {
    /// Reads and checks a config file; errors name the file and line.
    pub fn load(path: &Path) -> Result<Self> {
        Self::load_with_sets(path, &[])
    }

    /// [`ExperimentConfig::load`] with `--set` overrides applied ([`apply_sets`]).
    pub fn load_with_sets(path: &Path, sets: &[String]) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        if sets.is_empty() {
            return Self::parse(&text, path);
        }
        let text = apply_sets(&text, sets, path)?;
        Self::parse(&text, &path_with_sets(path, sets))
    }

    /// Parses `text` (read from `path`, used in messages) and checks every section.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let cfg: Self = toml::from_str(text).map_err(|e| toml_err(path, text, &e, ""))?;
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
        for (key, v) in [
            ("reward_scale", self.sampler.reward_scale),
            ("reward_bias", self.sampler.reward_bias),
        ] {
            if !v.is_finite() {
                return Err(err(
                    "sampler",
                    key,
                    format!("is {v}"),
                    "give a finite number",
                ));
            }
        }
        if self.online.is_some() && self.train.init_from.is_some() {
            return Err(err(
                "train",
                "init_from",
                "starts an offline run from another's networks".into(),
                "for an online run, set `init_from` in [online] instead",
            ));
        }
        if self.sampler.kind == SamplerKind::Goal && self.sampler.normalize_returns {
            return Err(err(
                "sampler",
                "normalize_returns",
                "applies to uniform batches; goal batches relabel their rewards".into(),
                "leave normalize_returns out of a goal-sampler config".into(),
            ));
        }
        if self.sampler.kind == SamplerKind::Goal
            && (self.sampler.reward_scale, self.sampler.reward_bias) != (1.0, 0.0)
        {
            return Err(err(
                "sampler",
                "reward_bias",
                "applies to uniform batches; goal batches relabel their rewards".into(),
                "leave reward_scale and reward_bias out of a goal-sampled config",
            ));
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
        self.check_warmup(text, path, None)?;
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

    /// An online run makes no gradient update before its `online.warmup` env steps are done,
    /// so one of at most that many steps would train nothing: an error, naming `train.steps`
    /// (or `--steps N`, `flag`) and `online.warmup`. A run that starts from another's agent
    /// (`init_from`) is exempt: its warm-up is that agent acting, and its checkpoint that
    /// agent, which is a run of its own (collecting or evaluating it).
    fn check_warmup(&self, text: &str, path: &Path, flag: Option<u64>) -> Result<()> {
        let Some(online) = &self.online else {
            return Ok(());
        };
        let (steps, warmup) = (self.train.steps, online.warmup);
        if online.init_from.is_some() || steps > warmup {
            return Ok(());
        }
        let written = key_line(text, "online", "warmup");
        let warmup_is = if written.is_some() {
            format!("`online.warmup` = {warmup}")
        } else {
            format!("`online.warmup` = {warmup} (its default)")
        };
        let why = "an online run makes no gradient update until its warm-up env steps are done, so this one would train nothing";
        let (message, line, fix) = match flag {
            None => (
                format!("`train.steps` = {steps} is not above {warmup_is}: {why}"),
                key_line(text, "train", "steps")
                    .or(written)
                    .or_else(|| section_line(text, "online")),
                format!(
                    "raise `train.steps` above {warmup}, or lower `warmup` in [online] below {steps}"
                ),
            ),
            Some(n) => (
                format!("--steps {n} (for `train.steps`) is not above {warmup_is}: {why}"),
                written.or_else(|| section_line(text, "online")),
                format!(
                    "pass --steps above {warmup}, or lower `warmup` in [online] of this file below {n}"
                ),
            ),
        };
        Err(Error::Config {
            path: path.to_path_buf(),
            line,
            message,
            fix,
        })
    }

    /// The checks that depend on `train.steps`, again after `--steps N` replaced it (`path`:
    /// the file the config was read from, reread for line numbers).
    pub fn check_steps_flag(&self, path: &Path) -> Result<()> {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        self.check_warmup(&text, path, Some(self.train.steps))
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
