//! Sweep specs: a base experiment config plus axes over any of its keys, expanded into
//! trials with stable ids.
//!
//! ```toml
//! kind = "plan"                            # plan: planner settings over one trained run
//! run = "runs/higoc"                       # (plan) the trained HiGOC run; its config is the base
//! # base = "configs/maze2d/higoc_iql.toml" # (train) the experiment config trials start from
//! metric = "higoc.success_rate"            # what `report` ranks settings by (higher wins)
//! seeds = [0, 1, 2]                        # the seed axis (train.seed, or the plan seed)
//! # batch_seeds = true                     # (train) each setting's seeds as one batched model
//!                                          # (online TD3, HIRO: in lockstep, `train::lockstep`)
//! # batch_settings = true                  # (train) …and settings differing only in per-member agent keys
//! # max_members = 256                      # (batched) the largest model a group trains; bigger ones split
//!
//! [axes]                                   # grid axes: every combination
//! "planner.cem.samples" = [256, 512]
//! "planner.replan_radius" = { linspace = [0.25, 1.0, 4] }
//!
//! [random]                                 # random search: `budget` draws per seed
//! budget = 8
//! seed = 0
//! [random.axes]
//! "planner.cem.prior_weight" = { log_uniform = [0.01, 1.0] }
//! "planner.distance_alpha" = { uniform = [-0.5, 0.5] }
//! "planner.cem.horizon" = { choice = [5, 10, 15] }
//!
//! [slurm]                                  # used by --backend slurm
//! cpus_per_task = 2
//! time = "01:00:00"
//! ```
//!
//! Paths are relative to the working folder. Expansion is deterministic: grid axes in key order (sorted), the random draws from a
//! seeded generator, then the seed axis innermost. A trial's id is a hash of its settings
//! (seed included) written canonically, so reruns and reordered specs find earlier results.
//! Every trial's config is built and checked before anything runs, agent value ranges
//! included: an unknown key or bad value is an error naming the spec file, the axis key, its
//! value and the reason. `subgoal sweep run` also checks that the trials record `metric`.

use crate::error::{Error, Result};
use crate::higoc::control::Method;
use crate::train::config::{ExperimentConfig, key_line, set_dotted};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// What one trial does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SweepKind {
    /// Train the config (and, with a `[cvae]` section, compare the planner methods).
    #[default]
    Train,
    /// Evaluate planner settings on one trained HiGOC run (`run`); axes must be `planner.*`.
    Plan,
}

/// One grid axis: explicit values or an evenly spaced range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum GridAxis {
    Values(Vec<toml::Value>),
    Linspace { linspace: (f64, f64, usize) },
}

/// One random-search axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum RandomAxis {
    Uniform { uniform: (f64, f64) },
    LogUniform { log_uniform: (f64, f64) },
    Choice { choice: Vec<toml::Value> },
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomSearch {
    /// Draws (settings) per seed.
    pub budget: usize,
    #[serde(default)]
    pub seed: u64,
    pub axes: BTreeMap<String, RandomAxis>,
}

/// Resources of one Slurm array task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlurmSection {
    pub partition: Option<String>,
    pub cpus_per_task: usize,
    pub mem: Option<String>,
    /// Wall-time limit per task, Slurm format.
    pub time: String,
    /// Trials per array task (run one after another).
    pub chunk: usize,
    /// At most this many tasks at once (`--array=…%N`); 0 = no limit.
    pub max_running: usize,
    /// Extra `#SBATCH` lines, verbatim (e.g. "--gres=gpu:1").
    pub extra: Vec<String>,
}

impl Default for SlurmSection {
    fn default() -> Self {
        Self {
            partition: None,
            cpus_per_task: 2,
            mem: None,
            time: "02:00:00".into(),
            chunk: 1,
            max_running: 0,
            extra: Vec::new(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepSpec {
    /// The experiment config every trial starts from (train sweeps; plan sweeps use the run's
    /// own `config.toml`).
    #[serde(default)]
    pub base: Option<PathBuf>,
    #[serde(default)]
    pub kind: SweepKind,
    /// `kind = "plan"`: the trained run (relative to the working folder).
    #[serde(default)]
    pub run: Option<PathBuf>,
    /// The metric settings are ranked by (higher is better), e.g. `higoc.success_rate`.
    pub metric: String,
    /// The seed axis.
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
    #[serde(default)]
    pub axes: BTreeMap<String, GridAxis>,
    #[serde(default)]
    pub random: Option<RandomSearch>,
    /// Attempts per trial before it counts as failed for good.
    #[serde(default = "default_retries")]
    pub max_attempts: usize,
    /// Train each setting's seeds at once as one batched model (`subgoal train --seeds`),
    /// for offline experiments (HiGOC ones included) whose agent has a batched form; other
    /// trials run alone.
    /// Faster on a GPU; on a CPU about the speed of separate runs. Results match the
    /// separate runs up to float summation order (members share one collected dataset).
    #[serde(default)]
    pub batch_seeds: bool,
    /// `batch_seeds`, and settings that differ only in their agent's per-member keys
    /// (`agents::batched::per_member_keys`: IQL's `expectile`, `beta`, learning rates, …)
    /// train together too: one batched model per group of such settings, its members every
    /// seed of every setting in the group.
    #[serde(default)]
    pub batch_settings: bool,
    /// The most members one batched model trains (`batch_seeds` / `batch_settings`; default
    /// and ceiling [`crate::train::members::MAX_MEMBERS`]): a larger group splits into parts of
    /// about equal size, each its own model (`groups/<id>-part<k>of<n>/`). Lower it where a
    /// GPU's memory holds fewer members.
    #[serde(default)]
    pub max_members: Option<usize>,
    /// `kind = "plan"`: where the trials' CEM planners run (`cpu`, the default; `wgpu`, the
    /// WGSL kernels; `auto`). A train sweep's trials plan as their configs say.
    #[serde(default)]
    pub planner_device: crate::nn::device::DeviceChoice,
    #[serde(default)]
    pub slurm: SlurmSection,
}

impl SweepSpec {
    /// The most members one batched group trains ([`SweepSpec::max_members`]).
    pub fn member_cap(&self) -> usize {
        self.max_members
            .unwrap_or(crate::train::members::MAX_MEMBERS)
    }
}

fn default_seeds() -> Vec<u64> {
    vec![0]
}

fn default_retries() -> usize {
    2
}

/// One expanded trial.
#[derive(Debug, Clone, PartialEq)]
pub struct Trial {
    /// Stable: a hash of `settings` and `seed`.
    pub id: String,
    /// Axis key → value, without the seed.
    pub settings: BTreeMap<String, toml::Value>,
    pub seed: u64,
    /// The full experiment config of this trial.
    pub config: toml::Table,
}

impl Trial {
    /// The settings as a short human label (`key=value, …`).
    pub fn label(&self) -> String {
        if self.settings.is_empty() {
            return "(base)".into();
        }
        self.settings
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// The id of the setting this trial is one seed of.
    pub fn setting_id(&self) -> String {
        stable_id(&self.settings, None)
    }

    /// The id of the settings this trial's batched group shares (`batch_settings`): its
    /// settings without the agent keys batched members may differ in.
    pub fn shared_settings_id(&self) -> String {
        let kind = self
            .config
            .get("agent")
            .and_then(|a| a.get("kind"))
            .and_then(|k| k.as_str())
            .unwrap_or_default();
        let per_member = crate::agents::batched::per_member_keys(kind).unwrap_or_default();
        let shared: BTreeMap<String, toml::Value> = self
            .settings
            .iter()
            .filter(|(key, _)| {
                !key.strip_prefix("agent.config.")
                    .is_some_and(|k| per_member.contains(&k))
            })
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        stable_id(&shared, None)
    }
}

fn spec_err(path: &Path, message: String, fix: &str) -> Error {
    Error::Config {
        path: path.to_path_buf(),
        line: None,
        message,
        fix: fix.into(),
    }
}

/// FNV-1a 64 of the canonical settings text: stable across runs, platforms and versions.
fn stable_id(settings: &BTreeMap<String, toml::Value>, seed: Option<u64>) -> String {
    let mut text = String::new();
    for (k, v) in settings {
        text.push_str(k);
        text.push('=');
        text.push_str(&v.to_string());
        text.push(';');
    }
    if let Some(s) = seed {
        text.push_str(&format!("seed={s}"));
    }
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

impl GridAxis {
    fn values(&self, key: &str, path: &Path) -> Result<Vec<toml::Value>> {
        match self {
            GridAxis::Values(v) if v.is_empty() => Err(spec_err(
                path,
                format!("axis `{key}` has no values"),
                "give at least one value",
            )),
            GridAxis::Values(v) => Ok(v.clone()),
            GridAxis::Linspace {
                linspace: (lo, hi, n),
            } => {
                if *n == 0 || !lo.is_finite() || !hi.is_finite() {
                    return Err(spec_err(
                        path,
                        format!("axis `{key}`: linspace [{lo}, {hi}, {n}]"),
                        "use finite bounds and at least one point",
                    ));
                }
                Ok((0..*n)
                    .map(|i| {
                        let t = if *n == 1 {
                            0.0
                        } else {
                            i as f64 / (*n - 1) as f64
                        };
                        // Rounded so ids do not depend on the last ulp of the arithmetic.
                        toml::Value::Float(((lo + t * (hi - lo)) * 1e9).round() / 1e9)
                    })
                    .collect())
            }
        }
    }
}

impl RandomAxis {
    fn draw(&self, rng: &mut SmallRng) -> toml::Value {
        let round = |x: f64| toml::Value::Float((x * 1e9).round() / 1e9);
        match self {
            RandomAxis::Uniform { uniform: (lo, hi) } => round(rng.random_range(*lo..=*hi)),
            RandomAxis::LogUniform {
                log_uniform: (lo, hi),
            } => round(rng.random_range(lo.ln()..=hi.ln()).exp()),
            RandomAxis::Choice { choice } => choice[rng.random_range(0..choice.len())].clone(),
        }
    }

    fn check(&self, key: &str, path: &Path) -> Result<()> {
        let ok = match self {
            RandomAxis::Uniform { uniform: (lo, hi) } => {
                lo.is_finite() && hi.is_finite() && lo <= hi
            }
            RandomAxis::LogUniform {
                log_uniform: (lo, hi),
            } => *lo > 0.0 && hi.is_finite() && lo <= hi,
            RandomAxis::Choice { choice } => !choice.is_empty(),
        };
        if ok {
            Ok(())
        } else {
            Err(spec_err(
                path,
                format!("random axis `{key}`: {self:?}"),
                "uniform needs lo ≤ hi, log_uniform 0 < lo ≤ hi, choice at least one value",
            ))
        }
    }
}

/// A spec read from disk, with its base config resolved.
#[derive(Debug, Clone)]
pub struct LoadedSpec {
    pub path: PathBuf,
    pub spec: SweepSpec,
    /// The base config as a TOML table.
    pub base: toml::Table,
    pub base_path: PathBuf,
    /// The spec file's text, for the line numbers in messages.
    text: String,
}

impl LoadedSpec {
    /// Reads a spec; its base config is `base` (train) or the run's `config.toml` (plan).
    pub fn load(path: &Path) -> Result<Self> {
        let (spec, text) = Self::read_spec(path)?;
        let base_path = match (spec.kind, &spec.base, &spec.run) {
            (SweepKind::Plan, None, Some(run)) => run.join("config.toml"),
            (_, Some(base), _) => base.clone(),
            (SweepKind::Train, None, _) => {
                return Err(spec_err(
                    path,
                    "a train sweep needs `base`, the experiment config".into(),
                    "set base = \"configs/…\"",
                ));
            }
            (SweepKind::Plan, None, None) => {
                return Err(spec_err(
                    path,
                    "a plan sweep needs `run`, the trained HiGOC run".into(),
                    "set run = \"runs/…\"",
                ));
            }
        };
        Self::with_base(path, spec, text, &base_path)
    }

    /// Reads a spec with its base config taken from `base_path` (a sweep folder's copy).
    pub fn load_with_base(path: &Path, base_path: &Path) -> Result<Self> {
        let (spec, text) = Self::read_spec(path)?;
        Self::with_base(path, spec, text, base_path)
    }

    fn read_spec(path: &Path) -> Result<(SweepSpec, String)> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let parse_err = |e: toml::de::Error| Error::Config {
            path: path.to_path_buf(),
            line: e
                .span()
                .map(|s| crate::train::config::line_of(&text, s.start)),
            message: e.message().trim().to_string(),
            fix: "see src/sweep/spec.rs for the spec's keys".into(),
        };
        let table: toml::Table = toml::from_str(&text).map_err(parse_err)?;
        check_axis_shapes(path, &text, &table)?;
        let spec: SweepSpec = toml::from_str(&text).map_err(parse_err)?;
        let err = |key: &str, message: String, fix: &str| Error::Config {
            path: path.to_path_buf(),
            line: key_line(&text, "", key),
            message,
            fix: fix.into(),
        };
        if spec.seeds.is_empty() {
            return Err(err(
                "seeds",
                "`seeds` is empty".into(),
                "give at least one seed",
            ));
        }
        if let Some(s) = spec.seeds.iter().find(|&&s| s > i64::MAX as u64) {
            return Err(err(
                "seeds",
                format!("`seeds`: {s} does not fit TOML's integers"),
                "use seeds below 2^63",
            ));
        }
        if let Some(cap) = spec.max_members {
            let most = crate::train::members::MAX_MEMBERS;
            if !(spec.batch_seeds || spec.batch_settings) {
                return Err(err(
                    "max_members",
                    "`max_members` caps batched groups, and this spec batches nothing".into(),
                    "set batch_seeds = true or batch_settings = true, or remove it",
                ));
            }
            if cap == 0 || cap > most {
                return Err(err(
                    "max_members",
                    format!("`max_members` = {cap}: a batched model trains 1 to {most} members"),
                    &format!("use a value from 1 to {most}"),
                ));
            }
        }
        if spec.max_attempts == 0 {
            return Err(err(
                "max_attempts",
                "`max_attempts` is 0".into(),
                "use at least 1",
            ));
        }
        match spec.kind {
            SweepKind::Plan => {
                if spec.run.is_none() {
                    return Err(spec_err(
                        path,
                        "a plan sweep needs `run`, the trained HiGOC run".into(),
                        "set run = \"runs/…\"",
                    ));
                }
                if let Some(key) = [
                    ("batch_seeds", spec.batch_seeds),
                    ("batch_settings", spec.batch_settings),
                ]
                .into_iter()
                .find_map(|(key, on)| on.then_some(key))
                {
                    return Err(err(
                        key,
                        format!("`{key}` batches training; a plan sweep trains nothing"),
                        "remove it (plan sweeps already run their trials' episodes side by side)",
                    ));
                }
                let keys = spec
                    .axes
                    .keys()
                    .chain(spec.random.iter().flat_map(|r| r.axes.keys()));
                if let Some(k) = keys.into_iter().find(|k| !k.starts_with("planner.")) {
                    return Err(Error::Config {
                        path: path.to_path_buf(),
                        line: axis_line(&text, k),
                        message: format!(
                            "plan sweeps vary planner settings only; `{k}` is not one"
                        ),
                        fix: "use kind = \"train\" to sweep training settings".into(),
                    });
                }
            }
            SweepKind::Train => {
                if spec.planner_device != crate::nn::device::DeviceChoice::Cpu {
                    return Err(err(
                        "planner_device",
                        "`planner_device` chooses a plan sweep's planner; a train sweep's \
                         trials plan as their configs say"
                            .into(),
                        "remove it, or use kind = \"plan\" on a trained run",
                    ));
                }
            }
        }
        Ok((spec, text))
    }

    fn with_base(path: &Path, spec: SweepSpec, text: String, base_path: &Path) -> Result<Self> {
        let base_path = base_path.to_path_buf();
        let base_text = std::fs::read_to_string(&base_path).map_err(|source| Error::Io {
            path: base_path.clone(),
            source,
        })?;
        let base: toml::Table = base_text
            .parse()
            .map_err(|e: toml::de::Error| Error::Config {
                path: base_path.clone(),
                line: e
                    .span()
                    .map(|s| crate::train::config::line_of(&base_text, s.start)),
                message: e.message().trim().to_string(),
                fix: "fix the base config".into(),
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            spec,
            base,
            base_path,
            text,
        })
    }

    /// Every trial, in expansion order, each config checked as `subgoal train` (or, for a
    /// plan sweep, `subgoal plan`) would check it, agent values included: an error names the
    /// spec file, the axis key at fault, its value and the reason.
    pub fn trials(&self) -> Result<Vec<Trial>> {
        let s = &self.spec;
        // Grid: every combination, keys sorted (BTreeMap), last key fastest.
        let mut settings: Vec<BTreeMap<String, toml::Value>> = vec![BTreeMap::new()];
        for (key, axis) in &s.axes {
            let values = axis
                .values(key, &self.path)
                .map_err(|e| self.at_axis(e, key))?;
            settings = settings
                .into_iter()
                .flat_map(|base| {
                    values.iter().map(move |v| {
                        let mut m = base.clone();
                        m.insert(key.clone(), v.clone());
                        m
                    })
                })
                .collect();
        }
        if let Some(r) = &s.random {
            if r.budget == 0 {
                return Err(spec_err(
                    &self.path,
                    "random.budget is 0".into(),
                    "use at least 1",
                ));
            }
            for (k, a) in &r.axes {
                a.check(k, &self.path).map_err(|e| self.at_axis(e, k))?;
                if s.axes.contains_key(k) {
                    return Err(spec_err(
                        &self.path,
                        format!("`{k}` is both a grid and a random axis"),
                        "keep one",
                    ));
                }
            }
            let mut rng = SmallRng::seed_from_u64(r.seed);
            settings = settings
                .into_iter()
                .flat_map(|base| {
                    (0..r.budget)
                        .map(|_| {
                            let mut m = base.clone();
                            for (k, a) in &r.axes {
                                m.insert(k.clone(), a.draw(&mut rng));
                            }
                            m
                        })
                        .collect::<Vec<_>>()
                })
                .collect();
        }
        let mut trials = Vec::with_capacity(settings.len() * s.seeds.len());
        for setting in settings {
            for &seed in &s.seeds {
                let trial = Trial {
                    id: stable_id(&setting, Some(seed)),
                    settings: setting.clone(),
                    seed,
                    config: self.config_with(&setting, seed)?,
                };
                if let Err(e) = self.check_config(&trial.config) {
                    return Err(self.trial_error(&trial, e));
                }
                trials.push(trial);
            }
        }
        Ok(trials)
    }

    /// `e` pointing at the line of axis `key` in the spec.
    fn at_axis(&self, e: Error, key: &str) -> Error {
        match e {
            Error::Config {
                path,
                line: None,
                message,
                fix,
            } => Error::Config {
                path,
                line: axis_line(&self.text, key),
                message,
                fix,
            },
            other => other,
        }
    }

    /// The base config with `setting` and (train sweeps) the seed written in.
    fn config_with(
        &self,
        setting: &BTreeMap<String, toml::Value>,
        seed: u64,
    ) -> Result<toml::Table> {
        let mut config = self.base.clone();
        for (k, v) in setting {
            set_dotted(&mut config, k, v.clone()).map_err(|e| {
                let (reason, fix) = reason_and_fix(e);
                Error::Config {
                    path: self.path.clone(),
                    line: axis_line(&self.text, k),
                    message: format!("axis `{k}` = {v}: {reason}"),
                    fix: fix.unwrap_or_else(|| "sweep over a key inside it instead".into()),
                }
            })?;
        }
        if self.spec.kind == SweepKind::Train {
            set_dotted(&mut config, "train.seed", toml::Value::Integer(seed as i64)).map_err(
                |e| Error::Config {
                    path: self.base_path.clone(),
                    line: None,
                    message: format!("cannot set train.seed: {}", reason_and_fix(e).0),
                    fix: "make [train] a section of the base config".into(),
                },
            )?;
        }
        Ok(config)
    }

    /// Checks one trial's full config as `subgoal train` would (`ExperimentConfig::parse`,
    /// agent value ranges included).
    fn check_config(&self, config: &toml::Table) -> Result<()> {
        let text = toml::to_string(config).expect("a table serialises");
        ExperimentConfig::parse(&text, &self.base_path).map(drop)
    }

    /// `e`, the error of `trial`'s config, as an error naming the spec file and the axis at
    /// fault (the one whose removal makes the config valid), else the base config or the
    /// whole combination.
    fn trial_error(&self, trial: &Trial, e: Error) -> Error {
        let (reason, fix) = reason_and_fix(e);
        let valid = |setting: &BTreeMap<String, toml::Value>| {
            self.config_with(setting, trial.seed)
                .and_then(|c| self.check_config(&c))
                .is_ok()
        };
        let culprit = trial.settings.iter().find(|(k, _)| {
            let mut rest = trial.settings.clone();
            rest.remove(*k);
            valid(&rest)
        });
        if let Some((key, value)) = culprit {
            return Error::Config {
                path: self.path.clone(),
                line: axis_line(&self.text, key),
                message: format!("axis `{key}` = {value}: {reason}"),
                fix: fix
                    .unwrap_or_else(|| format!("change or remove the value {value} of `{key}`")),
            };
        }
        if trial.settings.is_empty() || !valid(&BTreeMap::new()) {
            return Error::Config {
                path: self.path.clone(),
                line: key_line(&self.text, "", "base").or_else(|| key_line(&self.text, "", "run")),
                message: format!("the base config {}: {reason}", self.base_path.display()),
                fix: fix.unwrap_or_else(|| "fix the base config".into()),
            };
        }
        Error::Config {
            path: self.path.clone(),
            line: trial.settings.keys().find_map(|k| axis_line(&self.text, k)),
            message: format!("axes {}: {reason}", trial.label()),
            fix: fix.unwrap_or_else(|| "change the axis values so that they fit together".into()),
        }
    }

    /// The metrics each of `trials` records when it finishes (the keys of its
    /// `result.json`'s `metrics`), from its config: train trials without `[cvae]` those of the
    /// plain evaluation, `return`, `score` (envs with D4RL reference scores) and
    /// `success_rate` (goal envs); HiGOC train trials and plan trials, for each planner
    /// method, `<method>.success_rate`, `.normalized_score` (reference scores),
    /// `.episode_wall_s` and `.plans_per_episode`.
    pub fn metric_names(&self, trials: &[Trial]) -> Result<Vec<BTreeSet<String>>> {
        let mut has_goal: BTreeMap<String, bool> = BTreeMap::new();
        trials
            .iter()
            .map(|t| {
                let text = toml::to_string(&t.config).expect("a table serialises");
                let cfg = ExperimentConfig::parse(&text, &self.base_path)?;
                let scored = crate::eval::reference_scores(&cfg.env.name).is_some();
                let mut names = BTreeSet::new();
                if self.spec.kind == SweepKind::Plan || cfg.cvae.is_some() {
                    let methods = cfg
                        .planner
                        .map_or_else(|| Method::ALL.to_vec(), |p| p.methods);
                    for m in methods {
                        let mut what = vec!["success_rate", "episode_wall_s", "plans_per_episode"];
                        if scored {
                            what.push("normalized_score");
                        }
                        names.extend(what.into_iter().map(|w| format!("{}.{w}", m.name())));
                    }
                } else {
                    names.insert("return".to_string());
                    if scored {
                        names.insert("score".to_string());
                    }
                    let goal = match has_goal.get(&cfg.env.name) {
                        Some(&g) => g,
                        None => {
                            let g = crate::env::make(&cfg.env.name)?.spec().goal.is_some();
                            has_goal.insert(cfg.env.name.clone(), g);
                            g
                        }
                    };
                    if goal {
                        names.insert("success_rate".to_string());
                    }
                }
                Ok(names)
            })
            .collect()
    }

    /// Errors unless some of `trials` record the spec's `metric`, naming the spec file, the
    /// key and the metrics they do record. Returns how many trials do not record it (their
    /// report rows show "-" and are never ranked best).
    pub fn check_metric(&self, trials: &[Trial]) -> Result<usize> {
        let names = self.metric_names(trials)?;
        let metric = &self.spec.metric;
        let missing = names.iter().filter(|n| !n.contains(metric)).count();
        if missing < names.len() {
            return Ok(missing);
        }
        let known: BTreeSet<&String> = names.iter().flatten().collect();
        Err(Error::Config {
            path: self.path.clone(),
            line: key_line(&self.text, "", "metric"),
            message: format!(
                "`metric` = {:?} is not a metric these trials record; they record: {}",
                metric,
                known.into_iter().cloned().collect::<Vec<_>>().join(", ")
            ),
            fix: "set `metric` to one of them".into(),
        })
    }
}

/// The message and (for config errors) the fix of `e`, without its path and line: a trial's
/// config is checked as TOML written from the spec, whose lines are no file's.
fn reason_and_fix(e: Error) -> (String, Option<String>) {
    match e {
        Error::Config { message, fix, .. } => (message, Some(fix)),
        other => (other.to_string(), None),
    }
}

/// The line of a grid or random axis in a spec's text.
fn axis_line(text: &str, key: &str) -> Option<usize> {
    key_line(text, "axes", key).or_else(|| key_line(text, "random.axes", key))
}

/// Checks the form of every `[axes]` and `[random.axes]` entry, naming the key and the forms
/// a spec takes (serde's error for an untagged enum names neither).
fn check_axis_shapes(path: &Path, text: &str, table: &toml::Table) -> Result<()> {
    let err = |section: &str, key: &str, message: String, fix: String| Error::Config {
        path: path.to_path_buf(),
        line: key_line(text, section, key),
        message,
        fix,
    };
    if let Some(axes) = table.get("axes").and_then(|a| a.as_table()) {
        for (key, value) in axes {
            if value.clone().try_into::<GridAxis>().is_ok() {
                continue;
            }
            let fix = match value {
                toml::Value::Table(_) => {
                    "write it as { linspace = [lo, hi, n] }, n a whole number of points".to_string()
                }
                v => format!(
                    "write the values as a list, \"{key}\" = [{v}] (spec keys such as `metric` and `seeds` go above [axes])"
                ),
            };
            return Err(err(
                "axes",
                key,
                format!(
                    "axis `{key}` = {value}: expected a list of values (e.g. [0.7, 0.9]) or {{ linspace = [lo, hi, n] }}"
                ),
                fix,
            ));
        }
    }
    if let Some(axes) = table
        .get("random")
        .and_then(|r| r.get("axes"))
        .and_then(|a| a.as_table())
    {
        for (key, value) in axes {
            if value.clone().try_into::<RandomAxis>().is_err() {
                return Err(err(
                    "random.axes",
                    key,
                    format!(
                        "random axis `{key}` = {value}: expected {{ uniform = [lo, hi] }}, {{ log_uniform = [lo, hi] }} or {{ choice = [a, b, …] }}"
                    ),
                    "write the axis in one of these forms".into(),
                ));
            }
        }
    }
    Ok(())
}
