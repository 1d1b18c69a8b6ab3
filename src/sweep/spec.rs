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
//! Every trial's config is built and checked before anything runs: an unknown key or bad
//! value is an error naming the trial's settings and the key.

use crate::error::{Error, Result};
use crate::train::config::ExperimentConfig;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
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
    /// for offline experiments whose agent has a batched form; other trials run alone.
    /// Faster on a GPU; on a CPU about the speed of separate runs. Results match the
    /// separate runs up to float summation order (members share one collected dataset).
    #[serde(default)]
    pub batch_seeds: bool,
    #[serde(default)]
    pub slurm: SlurmSection,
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
}

fn spec_err(path: &Path, message: String, fix: &str) -> Error {
    Error::Config {
        path: path.to_path_buf(),
        line: None,
        message,
        fix: fix.into(),
    }
}

/// Sets `root[a][b]…[key] = value` for a dotted key, creating tables on the way; errors when
/// a prefix names a value that is not a table.
pub fn set_dotted(root: &mut toml::Table, dotted: &str, value: toml::Value) -> Result<()> {
    let parts: Vec<&str> = dotted.split('.').collect();
    let (last, prefix) = parts.split_last().expect("split gives one part");
    let mut t = root;
    for (i, part) in prefix.iter().enumerate() {
        t = t
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(Default::default()))
            .as_table_mut()
            .ok_or_else(|| Error::Config {
                path: PathBuf::from(dotted),
                line: None,
                message: format!("`{}` is a value, not a section", parts[..=i].join(".")),
                fix: "sweep over a key inside it instead".into(),
            })?;
    }
    t.insert(last.to_string(), value);
    Ok(())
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
}

impl LoadedSpec {
    /// Reads a spec; its base config is `base` (train) or the run's `config.toml` (plan).
    pub fn load(path: &Path) -> Result<Self> {
        let spec = Self::read_spec(path)?;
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
        Self::with_base(path, spec, &base_path)
    }

    /// Reads a spec with its base config taken from `base_path` (a sweep folder's copy).
    pub fn load_with_base(path: &Path, base_path: &Path) -> Result<Self> {
        let spec = Self::read_spec(path)?;
        Self::with_base(path, spec, base_path)
    }

    fn read_spec(path: &Path) -> Result<SweepSpec> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let spec: SweepSpec = toml::from_str(&text).map_err(|e| Error::Config {
            path: path.to_path_buf(),
            line: e
                .span()
                .map(|s| crate::train::config::line_of(&text, s.start)),
            message: e.message().to_string(),
            fix: "see src/sweep/spec.rs for the spec's keys".into(),
        })?;
        if spec.seeds.is_empty() {
            return Err(spec_err(
                path,
                "`seeds` is empty".into(),
                "give at least one seed",
            ));
        }
        if spec.max_attempts == 0 {
            return Err(spec_err(
                path,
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
                let keys = spec
                    .axes
                    .keys()
                    .chain(spec.random.iter().flat_map(|r| r.axes.keys()));
                if let Some(k) = keys.into_iter().find(|k| !k.starts_with("planner.")) {
                    return Err(spec_err(
                        path,
                        format!("plan sweeps vary planner settings only; `{k}` is not one"),
                        "use kind = \"train\" to sweep training settings",
                    ));
                }
            }
            SweepKind::Train => {}
        }
        Ok(spec)
    }

    fn with_base(path: &Path, spec: SweepSpec, base_path: &Path) -> Result<Self> {
        let base_path = base_path.to_path_buf();
        let base_text = std::fs::read_to_string(&base_path).map_err(|source| Error::Io {
            path: base_path.clone(),
            source,
        })?;
        let base: toml::Table = base_text
            .parse()
            .map_err(|e: toml::de::Error| Error::Config {
                path: base_path.clone(),
                line: None,
                message: e.message().to_string(),
                fix: "fix the base config".into(),
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            spec,
            base,
            base_path,
        })
    }

    /// Every trial, in expansion order, each config checked.
    pub fn trials(&self) -> Result<Vec<Trial>> {
        let s = &self.spec;
        // Grid: every combination, keys sorted (BTreeMap), last key fastest.
        let mut settings: Vec<BTreeMap<String, toml::Value>> = vec![BTreeMap::new()];
        for (key, axis) in &s.axes {
            let values = axis.values(key, &self.path)?;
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
                a.check(k, &self.path)?;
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
                let mut config = self.base.clone();
                for (k, v) in &setting {
                    set_dotted(&mut config, k, v.clone())?;
                }
                if s.kind == SweepKind::Train {
                    set_dotted(&mut config, "train.seed", toml::Value::Integer(seed as i64))?;
                }
                let text = toml::to_string(&config).expect("a table serialises");
                let trial = Trial {
                    id: stable_id(&setting, Some(seed)),
                    settings: setting.clone(),
                    seed,
                    config,
                };
                ExperimentConfig::parse(&text, &self.base_path).map_err(|e| {
                    spec_err(
                        &self.path,
                        format!("trial {} ({}): {e}", trial.id, trial.label()),
                        "fix the axis key or value",
                    )
                })?;
                trials.push(trial);
            }
        }
        Ok(trials)
    }
}
