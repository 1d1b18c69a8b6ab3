//! `subgoal sweep`: many trials of one experiment — training settings, or planner settings on
//! one trained HiGOC run — over seeds, run locally or as a Slurm job array, with results that
//! survive crashes and reruns that do only what is missing.
//!
//! A sweep folder `DIR` holds:
//! - `spec.toml` (the spec as given) and `base.toml` (its base config), so array tasks and
//!   reports read the sweep from `DIR` alone;
//! - `trials/<id>/config.toml` — the trial's full experiment config;
//! - `trials/<id>/attempts.json` — attempts so far and the last error (written atomically
//!   when an attempt starts and when it fails). An attempt that ended with no error recorded
//!   was killed (SIGKILL: the OOM killer, a preemption): it is not counted when the trial's
//!   run checkpoint advanced during it, and counts as "killed (no error recorded)" otherwise;
//! - `trials/<id>/result.json` — written atomically, last, only when the trial finished: a
//!   trial killed mid-run has none and counts as missing;
//! - `trials/<id>/run/` — train trials: the run folder. The next attempt of a trial that was
//!   stopped (Ctrl-C / SIGTERM, which checkpoint the step they stop at, or a kill after a
//!   scheduled checkpoint) resumes it from its checkpoint when that checkpoint holds the Adam
//!   moments (and for an online run its env copies mid-episode): on the CPU the result is
//!   the one an unstopped run gives. Otherwise the partial folder is removed and the trial
//!   starts over. A group trained as one batched model resumes the same way when every member
//!   can, from one common step: a setting's seeds (`batch_seeds`, `groups/<setting>/seed-<s>/`)
//!   or every seed of settings that differ only in per-member agent keys (`batch_settings`,
//!   `groups/<shared settings>/trial-<id>/`).
//!
//! Local backend: `jobs` worker threads take pending trials in order. Plan trials share their
//! trained run: each worker loads the checkpoint, CVAE and dataset once, and takes the
//! trials in groups whose episodes all run side by side — one batched low-level forward pass
//! per step, and the plans due at that step stacked into shared planner passes — instead of
//! one small forward pass per episode and step. Rerunning runs the trials without a result
//! whose attempts are below `max_attempts`.

pub mod pivot;
pub mod report;
pub mod slurm;
pub mod spec;

use crate::error::{Error, Result};
use crate::files::write_atomic;
use crate::higoc::HigocRun;
use crate::higoc::control::ControlConfig;
use crate::train::config::ExperimentConfig;
use serde::{Deserialize, Serialize};
use spec::{LoadedSpec, SweepKind, Trial};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

pub use crate::train::config::set_dotted;

/// Most episodes a plan-sweep worker runs side by side (one env each).
pub const LOCKSTEP_EPISODES: usize = 256;

/// What a finished trial measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialResult {
    pub id: String,
    pub setting: String,
    pub settings: BTreeMap<String, serde_json::Value>,
    pub seed: u64,
    /// e.g. `higoc.success_rate`, `flat.normalized_score`, `score`.
    pub metrics: BTreeMap<String, f64>,
    pub wall_s: f64,
    /// `batch_seeds` / `batch_settings`: the seeds of the members of the batched model this
    /// trial was trained in, its own among them (a seed once per member: with
    /// `batch_settings` it repeats for each setting of the group); empty for a trial that
    /// ran alone.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub batched_seeds: Vec<u64>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Attempts {
    pub attempts: usize,
    pub last_error: Option<String>,
    /// `batch_seeds`: the seeds of the batched model that trained this trial's `run/`, once
    /// it is in the trial's folder (for its result, should the attempt stop before it).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub batched_seeds: Vec<u64>,
    /// The step of the trial's run checkpoint when the latest attempt started (`None`: it had
    /// none, or the file predates this field). A killed attempt whose checkpoint advanced
    /// past it made progress and is not counted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_step: Option<u64>,
    /// The process running the latest attempt: while it is alive, an attempt with no error
    /// recorded is still running, not killed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pid: Option<u32>,
}

/// The reason recorded for an attempt whose process died before it could record one.
pub const KILLED: &str = "killed (no error recorded)";

/// Where one trial stands.
#[derive(Debug, Clone, PartialEq)]
pub enum TrialState {
    Done(TrialResult),
    /// Attempts used up; the last error.
    Failed(Attempts),
    /// Not run yet, or interrupted / failed with attempts left.
    Pending(Attempts),
}

use crate::files::io_error as io;

/// A sweep folder with its spec and trials.
pub struct Sweep {
    pub dir: PathBuf,
    pub spec: LoadedSpec,
    pub trials: Vec<Trial>,
    /// Trial id → (its part, the parts) for the trials of batched groups larger than the
    /// spec's `max_members` ([`Sweep::group_dir`]), worked out once.
    group_parts: std::sync::OnceLock<HashMap<String, (usize, usize)>>,
}

impl Sweep {
    /// Expands `spec_path` into `dir` (writing `spec.toml` and `base.toml` there), checking
    /// every trial's config and the spec's `metric` first.
    pub fn create(spec_path: &Path, dir: &Path) -> Result<Self> {
        Self::create_with(spec_path, dir, false)
    }

    /// [`Sweep::create`]; `other_base` lets a spec whose base config differs from the one
    /// the folder's finished trials ran with reuse their results (otherwise an error: the
    /// ids hash the axis settings only, so those results would stand for trials they are
    /// not).
    pub fn create_with(spec_path: &Path, dir: &Path, other_base: bool) -> Result<Self> {
        Self::create_with_sets(spec_path, dir, other_base, &[])
    }

    /// [`Sweep::create_with`] with `--set KEY=VALUE` overrides of the spec's base config
    /// ([`crate::train::config::apply_sets`]): every trial starts from the changed base, and
    /// the folder's `base.toml` records it (a later run without them is a changed base).
    pub fn create_with_sets(
        spec_path: &Path,
        dir: &Path,
        other_base: bool,
        sets: &[String],
    ) -> Result<Self> {
        let mut spec = LoadedSpec::load(spec_path)?;
        if !sets.is_empty() {
            let text = toml::to_string(&spec.base).expect("a table serialises");
            let text = crate::train::config::apply_sets(&text, sets, &spec.base_path)?;
            spec.base = text.parse().expect("apply_sets writes a TOML table");
        }
        let trials = spec.trials()?;
        let unranked = spec.check_metric(&trials)?;
        // Data the trials read must be there before any of them runs (each would fail alone).
        let missing: std::collections::BTreeSet<&str> = trials
            .iter()
            .filter_map(|t| t.config.get("dataset")?.get("path")?.as_str())
            .filter(|p| !Path::new(p).exists())
            .collect();
        if let Some(first) = missing.first() {
            // antmaze data is collected with the released goal-reaching ant.
            let antmaze = trials.iter().any(|t| {
                t.config
                    .get("env")
                    .and_then(|e| e.get("name"))
                    .and_then(|n| n.as_str())
                    .is_some_and(|n| n.starts_with("antmaze"))
            });
            let make = if antmaze {
                format!(
                    "collect them with the goal-reaching ant (`subgoal collect --env antmaze-umaze \
                     --policy models/ant-reacher --steps 1000000 --seed 0 --out {first}`, \
                     `--variant diverse` for the -diverse files; see the spec's comments), or \
                     copy D4RL's own files there"
                )
            } else {
                format!(
                    "make them first (`subgoal collect ... --out {first}`, see the spec's comments)"
                )
            };
            return Err(Error::Config {
                path: spec_path.to_path_buf(),
                line: None,
                message: format!(
                    "the trials read datasets that do not exist: {}",
                    missing.iter().copied().collect::<Vec<_>>().join(", ")
                ),
                fix: format!("{make}, or fix `dataset.path`"),
            });
        }
        if unranked > 0 {
            eprintln!(
                "note: {unranked} of {} trials do not record `{}`; their settings cannot rank best",
                trials.len(),
                spec.spec.metric
            );
        }
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let spec_text = std::fs::read_to_string(spec_path).map_err(io(spec_path))?;
        let existing = dir.join("spec.toml");
        if let Ok(old) = std::fs::read_to_string(&existing)
            && old != spec_text
        {
            // Earlier results stay valid (ids are settings hashes); the spec copy follows
            // the latest command so array tasks and reports see what was asked for.
            eprintln!(
                "note: {} differs from the spec given; updating it",
                existing.display()
            );
        }
        let base_text = toml::to_string(&spec.base).expect("a table serialises");
        let base_path = dir.join("base.toml");
        if !other_base
            && let Some(key) = std::fs::read_to_string(&base_path)
                .ok()
                .and_then(|old| old.parse::<toml::Table>().ok())
                .and_then(|old| first_difference(&old, &spec.base, ""))
            && any_finished(dir)
        {
            return Err(Error::Config {
                path: spec_path.to_path_buf(),
                line: None,
                message: format!(
                    "{} holds finished trials of another base config (`{key}` differs from \
                     this spec's), and a trial's id covers only its axis settings, so their \
                     results would be taken as this spec's",
                    dir.display()
                ),
                fix: "run this spec into a new --out folder, or pass --force to keep this \
                      folder's results for it anyway"
                    .into(),
            });
        }
        write_atomic(&existing, spec_text.as_bytes())?;
        write_atomic(&base_path, base_text.as_bytes())?;
        Ok(Self::new(dir, spec, trials))
    }

    fn new(dir: &Path, spec: LoadedSpec, trials: Vec<Trial>) -> Self {
        Self {
            dir: dir.to_path_buf(),
            spec,
            trials,
            group_parts: Default::default(),
        }
    }

    /// The same sweep in another folder (the Slurm backend's absolute one).
    pub fn moved_to(&self, dir: &Path) -> Self {
        Self::new(dir, self.spec.clone(), self.trials.clone())
    }

    /// Reopens a sweep folder made by [`Sweep::create`].
    pub fn open(dir: &Path) -> Result<Self> {
        let spec_path = dir.join("spec.toml");
        if !spec_path.exists() {
            return Err(Error::Config {
                path: dir.to_path_buf(),
                line: None,
                message: "not a sweep folder (no spec.toml)".into(),
                fix: "pass the --out folder of `subgoal sweep run`".into(),
            });
        }
        let mut spec = LoadedSpec::load_with_base(&spec_path, &dir.join("base.toml"))?;
        spec.path = spec_path;
        let trials = spec.trials()?;
        Ok(Self::new(dir, spec, trials))
    }

    pub fn trial_dir(&self, t: &Trial) -> PathBuf {
        self.dir.join("trials").join(&t.id)
    }

    pub fn state(&self, t: &Trial) -> TrialState {
        let dir = self.trial_dir(t);
        if let Some(r) = std::fs::read_to_string(dir.join("result.json"))
            .ok()
            .and_then(|s| serde_json::from_str::<TrialResult>(&s).ok())
        {
            return TrialState::Done(r);
        }
        let a: Attempts = std::fs::read_to_string(dir.join("attempts.json"))
            .ok()
            .and_then(|s| serde_json::from_str(&s).ok())
            .unwrap_or_default();
        let a = self.judge_killed(t, a);
        if a.attempts >= self.spec.spec.max_attempts {
            TrialState::Failed(a)
        } else {
            TrialState::Pending(a)
        }
    }

    /// `a` with its latest attempt judged when that attempt ended with no error recorded
    /// (its process died: SIGKILL, the OOM killer, a preemption; Ctrl-C and failures record
    /// theirs): not counted when the trial's run checkpoint advanced since it started, so a
    /// trial that keeps progressing is not given up; counted as [`KILLED`] otherwise.
    fn judge_killed(&self, t: &Trial, mut a: Attempts) -> Attempts {
        let running = a
            .pid
            .is_some_and(|p| p != std::process::id() && crate::files::pid_alive(p));
        if a.attempts == 0 || a.last_error.is_some() || running {
            return a;
        }
        match self.checkpoint_step(t) {
            Some(step) if a.start_step.is_none_or(|s| step > s) => {
                a.attempts -= 1;
                a.last_error = Some(format!(
                    "{KILLED}, after its checkpoint advanced to step {step}; not counted"
                ));
            }
            _ => a.last_error = Some(KILLED.into()),
        }
        a
    }

    /// The step of trial `t`'s run checkpoint: its `run/`, or its member run in the batched
    /// group training it ([`Sweep::group_run`]); the further one where both have one.
    fn checkpoint_step(&self, t: &Trial) -> Option<u64> {
        [self.trial_dir(t).join("run"), self.group_run(t)]
            .iter()
            .filter_map(|run| {
                let dir = crate::train::checkpoint::checkpoint_dir(run)?;
                Some(crate::train::checkpoint::load_state(&dir).ok()?.step)
            })
            .max()
    }

    /// Indexes of the trials still to run.
    pub fn pending(&self) -> Vec<usize> {
        (0..self.trials.len())
            .filter(|&i| matches!(self.state(&self.trials[i]), TrialState::Pending(_)))
            .collect()
    }

    fn write_attempts(&self, t: &Trial, a: &Attempts) -> Result<()> {
        let dir = self.trial_dir(t);
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        write_atomic(
            &dir.join("attempts.json"),
            serde_json::to_string_pretty(a).expect("plain").as_bytes(),
        )
    }

    /// Counts a new attempt of trial `index` and writes its config: `None` when it is done
    /// already.
    fn begin_trial(&self, index: usize) -> Result<Option<Started>> {
        let t = &self.trials[index];
        let mut attempts = match self.state(t) {
            TrialState::Done(_) => return Ok(None),
            TrialState::Failed(a) | TrialState::Pending(a) => a,
        };
        attempts.attempts += 1;
        // No error recorded until this attempt ends: one that stays `None` was killed.
        attempts.last_error = None;
        attempts.start_step = self.checkpoint_step(t);
        attempts.pid = Some(std::process::id());
        self.write_attempts(t, &attempts)?;
        let dir = self.trial_dir(t);
        let config_text = toml::to_string(&t.config).expect("a table serialises");
        write_atomic(&dir.join("config.toml"), config_text.as_bytes())?;
        Ok(Some(Started {
            index,
            attempts,
            dir,
            config_text,
        }))
    }

    /// Records what a started trial measured (its `result.json`, atomically) or its error.
    fn finish_trial(
        &self,
        started: Started,
        outcome: Result<BTreeMap<String, f64>>,
        wall_s: f64,
        batched_seeds: &[u64],
    ) -> Result<()> {
        let Started {
            index,
            mut attempts,
            dir,
            ..
        } = started;
        let t = &self.trials[index];
        match outcome {
            Ok(metrics) => {
                let result = TrialResult {
                    id: t.id.clone(),
                    setting: t.label(),
                    settings: t
                        .settings
                        .iter()
                        .map(|(k, v)| {
                            (
                                k.clone(),
                                serde_json::to_value(v).unwrap_or(serde_json::Value::Null),
                            )
                        })
                        .collect(),
                    seed: t.seed,
                    metrics,
                    wall_s,
                    batched_seeds: batched_seeds.to_vec(),
                };
                write_atomic(
                    &dir.join("result.json"),
                    serde_json::to_string_pretty(&result)
                        .expect("plain")
                        .as_bytes(),
                )
            }
            Err(e) => {
                self.record_error(index, &mut attempts, &e)?;
                Err(e)
            }
        }
    }

    /// Records a started trial's error in its attempts (a stop the user asked for, Ctrl-C /
    /// SIGTERM, is not a failed attempt); errors only where that cannot be written.
    fn record_error(&self, index: usize, attempts: &mut Attempts, e: &Error) -> Result<()> {
        if matches!(e, Error::Interrupted { .. }) {
            attempts.attempts = attempts.attempts.saturating_sub(1);
        }
        attempts.last_error = Some(e.to_string());
        attempts.pid = None;
        self.write_attempts(&self.trials[index], attempts)
    }

    /// [`Sweep::finish_trial`] for a trial that failed (or was stopped) where the caller
    /// goes on with the others: its error recorded, only a failure to record it returned.
    fn fail_trial(&self, started: Started, e: &Error) -> Result<()> {
        let Started {
            index,
            mut attempts,
            ..
        } = started;
        self.record_error(index, &mut attempts, e)
    }

    /// Runs one trial attempt (counting it first) and records its result or error.
    /// `plan_run` is the loaded HiGOC run for plan sweeps (loaded by the caller, once).
    pub fn run_trial(&self, index: usize, plan_run: Option<&HigocRun>) -> Result<()> {
        let Some(mut started) = self.begin_trial(index)? else {
            return Ok(());
        };
        let start = Instant::now();
        // A run a seed group trained (an earlier attempt stopped before its result) is kept:
        // the result records that group's seeds. Any other run trains alone, and the seeds
        // of a group that once trained it no longer apply.
        let seeds = if trained_to_end(&started) {
            started.attempts.batched_seeds.clone()
        } else {
            if !started.attempts.batched_seeds.is_empty() {
                started.attempts.batched_seeds.clear();
                self.write_attempts(&self.trials[index], &started.attempts)?;
            }
            Vec::new()
        };
        let outcome = match self.spec.spec.kind {
            SweepKind::Train => run_train_trial(&started.dir, &started.config_text, &seeds),
            SweepKind::Plan => match plan_run {
                Some(run) => plan_setting(&started, self.trials[index].seed)
                    .and_then(|setting| run.evaluate_many(std::slice::from_ref(&setting)))
                    .map(|reports| report_metrics(&reports[0])),
                None => Err(missing_run(&started.dir)),
            },
        };
        self.finish_trial(started, outcome, start.elapsed().as_secs_f64(), &seeds)
    }

    /// Runs plan trials `indexes` together on `run`: every trial's episodes side by side,
    /// the plans due at each step in shared planner passes ([`HigocRun::evaluate_many`]).
    /// A trial whose config is bad fails alone; an error while evaluating fails the group.
    /// Returns how many failed.
    pub fn run_plan_group(&self, indexes: &[usize], run: &HigocRun) -> Result<usize> {
        let start = Instant::now();
        let mut failed = 0;
        let mut ready = Vec::new();
        for &i in indexes {
            let Some(started) = self.begin_trial(i)? else {
                continue;
            };
            match plan_setting(&started, self.trials[i].seed) {
                Ok(setting) => ready.push((started, setting)),
                Err(e) => {
                    failed += 1;
                    self.fail_trial(started, &e)?;
                }
            }
        }
        if ready.is_empty() {
            return Ok(failed);
        }
        let settings: Vec<_> = ready.iter().map(|(_, s)| s.clone()).collect();
        let outcome = run.evaluate_many(&settings);
        let wall_s = start.elapsed().as_secs_f64() / ready.len() as f64;
        match outcome {
            Err(Error::Interrupted { what, resume }) => {
                // Ctrl-C: these trials stay pending, their attempts uncounted.
                for (started, _) in ready {
                    let e = Error::Interrupted {
                        what: what.clone(),
                        resume: resume.clone(),
                    };
                    self.fail_trial(started, &e)?;
                }
            }
            Ok(reports) => {
                for ((started, _), report) in ready.into_iter().zip(&reports) {
                    self.finish_trial(started, Ok(report_metrics(report)), wall_s, &[])?;
                }
            }
            Err(e) => {
                let message = e.to_string();
                for (started, _) in ready {
                    failed += 1;
                    let e = Error::Planner {
                        message: message.clone(),
                    };
                    self.fail_trial(started, &e)?;
                }
            }
        }
        Ok(failed)
    }

    /// Loads the shared run of a plan sweep.
    pub fn open_plan_run(&self) -> Result<Option<HigocRun>> {
        match (&self.spec.spec.kind, &self.spec.spec.run) {
            (SweepKind::Plan, Some(run)) => Ok(Some(HigocRun::open(
                run,
                None,
                None,
                self.spec.spec.planner_device,
                true,
            )?)),
            _ => Ok(None),
        }
    }
}

/// Whether a train trial's config can join a batched group: an offline experiment (HiGOC's
/// `[cvae]` included) whose agent has a batched form, or with `batch_seeds` alone an online
/// TD3 or HIRO one (its seeds train in lockstep, `train::lockstep`; online settings are not
/// per-member keys).
fn batchable(config: &toml::Table, batch_settings: bool) -> bool {
    if config.contains_key("online") {
        return !batch_settings;
    }
    let kind = config
        .get("agent")
        .and_then(|a| a.get("kind"))
        .and_then(|k| k.as_str())
        .unwrap_or_default();
    crate::agents::batched::KINDS.contains(&kind)
}

/// The plain evaluation's metrics of a finished training run.
fn eval_metrics(summary: &crate::train::TrainSummary) -> BTreeMap<String, f64> {
    let mut m = BTreeMap::new();
    if let Some(r) = &summary.last_eval {
        m.insert("return".into(), r.return_mean);
        if let Some(s) = r.score_mean {
            m.insert("score".into(), s);
        }
        if let Some(s) = r.success_rate {
            m.insert("success_rate".into(), s);
        }
    }
    m
}

impl Sweep {
    /// Whether a stopped attempt's partial seed group resumes exactly: every started seed's
    /// member run resumes exactly (as [`exact_resume`] judges a trial's run), all from one
    /// step.
    fn exact_group_resume(&self, started: &[Started]) -> bool {
        let seeds: Vec<u64> = started.iter().map(|s| self.trials[s.index].seed).collect();
        let steps: Option<Vec<u64>> = started
            .iter()
            .map(|s| {
                let run = self.group_run(&self.trials[s.index]);
                exact_resume(&run, &member_config(s, &seeds)?)
            })
            .collect();
        steps.is_some_and(|s| s.windows(2).all(|w| w[0] == w[1]))
    }

    /// What trial `t`'s batched group shares: its setting, or with `batch_settings` the
    /// settings other than per-member agent keys.
    fn group_key(&self, t: &Trial) -> String {
        if self.spec.spec.batch_settings {
            t.shared_settings_id()
        } else {
            t.setting_id()
        }
    }

    /// The folder of the batched group that trains trial `t` with the others of its
    /// setting (`groups/<setting>/`) or, with `batch_settings`, of its shared settings. A
    /// group of more than `max_members` trials trains in parts of about equal size,
    /// `groups/<id>-part<k>of<n>/`, each trial's part fixed by its place among all the
    /// group's trials (finished ones included), so that a rerun finds its part's folder.
    fn group_dir(&self, t: &Trial) -> PathBuf {
        let id = self.group_key(t);
        let name = match self.group_parts().get(&t.id) {
            Some((k, n)) => format!("{id}-part{}of{n}", k + 1),
            None => id,
        };
        self.dir.join("groups").join(name)
    }

    fn group_parts(&self) -> &HashMap<String, (usize, usize)> {
        self.group_parts.get_or_init(|| {
            let spec = &self.spec.spec;
            let mut groups: BTreeMap<String, Vec<&Trial>> = BTreeMap::new();
            if spec.kind == SweepKind::Train && (spec.batch_seeds || spec.batch_settings) {
                let settings = spec.batch_settings;
                for t in self
                    .trials
                    .iter()
                    .filter(|t| batchable(&t.config, settings))
                {
                    groups.entry(self.group_key(t)).or_default().push(t);
                }
            }
            let cap = spec.member_cap();
            let mut parts = HashMap::new();
            for members in groups.values().filter(|m| m.len() > cap) {
                // n parts of ⌊len/n⌋ or ⌈len/n⌉ ≤ cap members each.
                let n = members.len().div_ceil(cap);
                for (place, t) in members.iter().enumerate() {
                    parts.insert(t.id.clone(), (place * n / members.len(), n));
                }
            }
            parts
        })
    }

    /// Trial `t`'s member run in its group's folder: `seed-<s>/` in a seed group (as
    /// `train --seeds` names it), `trial-<id>/` where settings share a group (seeds repeat).
    fn group_run(&self, t: &Trial) -> PathBuf {
        let group = self.group_dir(t);
        if self.spec.spec.batch_settings {
            group.join(format!("trial-{}", t.id))
        } else {
            crate::train::members::member_dir(&group, t.seed)
        }
    }

    /// Trains the pending trials of one group (a setting's seeds; with `batch_settings`,
    /// every seed of settings that differ only in per-member agent keys) as one batched
    /// model ([`crate::train::members::train_members`]) in [`Sweep::group_dir`], then moves
    /// each member's run folder into its trial's `run/` and records its result. A failed
    /// group fails each of its trials (a rerun trains the group again). Returns the failures.
    fn run_seed_group(&self, indexes: &[usize]) -> Vec<(usize, Error)> {
        let mut started = Vec::new();
        let mut errors = Vec::new();
        for &i in indexes {
            match self.begin_trial(i) {
                Ok(Some(s)) => started.push(s),
                Ok(None) => {}
                Err(e) => errors.push((i, e)),
            }
        }
        // A trial whose member run an earlier attempt trained to the end and moved into its
        // folder (a stop while it was being evaluated or planned with) only needs its
        // result: it gets it as a single trial does, and the group trains the others.
        let (finished, started): (Vec<Started>, Vec<Started>) =
            started.into_iter().partition(trained_to_end);
        for s in finished {
            let (index, start) = (s.index, Instant::now());
            let outcome = run_train_trial(&s.dir, &s.config_text, &s.attempts.batched_seeds);
            let seeds = s.attempts.batched_seeds.clone();
            if let Err(e) = self.finish_trial(s, outcome, start.elapsed().as_secs_f64(), &seeds) {
                errors.push((index, e));
            }
        }
        if started.is_empty() {
            return errors;
        }
        let start = Instant::now();
        let group = self.group_dir(&self.trials[started[0].index]);
        let seeds: Vec<u64> = started.iter().map(|s| self.trials[s.index].seed).collect();
        let runs: Vec<PathBuf> = started
            .iter()
            .map(|s| self.group_run(&self.trials[s.index]))
            .collect();
        let outcome = (|| {
            let configs = started
                .iter()
                .map(|s| ExperimentConfig::parse(&s.config_text, &s.dir.join("config.toml")))
                .collect::<Result<Vec<_>>>()?;
            // Each member's own agent table: its setting's per-member keys.
            let agents: Vec<toml::Table> = configs.iter().map(|c| c.agent.config.clone()).collect();
            let resume = group.exists() && self.exact_group_resume(&started);
            if group.exists() && !resume {
                // A stopped attempt's partial group that cannot continue exactly: start over.
                std::fs::remove_dir_all(&group).map_err(io(&group))?;
            }
            std::fs::create_dir_all(&group).map_err(io(&group))?;
            let cfg_path = group.join("config.toml");
            write_atomic(&cfg_path, started[0].config_text.as_bytes())?;
            let opts = crate::train::TrainOptions {
                config: (!resume).then(|| cfg_path.clone()),
                out: group.clone(),
                resume,
                quiet: true,
                ..Default::default()
            };
            let base = configs.into_iter().next().expect("a started trial");
            match base.online {
                // Online seeds: side by side in lockstep, one batched model (per level).
                Some(_) => crate::train::members::train_online_seeds(
                    &opts,
                    &seeds,
                    &runs,
                    (base, cfg_path),
                )?,
                None => crate::train::members::train_members(&opts, &seeds, &runs, Some(&agents))?,
            }
            .into_iter()
            .map(with_last_eval)
            .collect::<Result<Vec<_>>>()
        })();
        let wall_s = start.elapsed().as_secs_f64() / started.len() as f64;
        match outcome {
            Ok(summaries) => {
                for (mut s, summary) in started.into_iter().zip(&summaries) {
                    let index = s.index;
                    let run = s.dir.join("run");
                    s.attempts.batched_seeds = seeds.clone();
                    let moved = (|| {
                        if run.exists() {
                            std::fs::remove_dir_all(&run).map_err(io(&run))?;
                        }
                        std::fs::rename(&summary.run, &run).map_err(io(&summary.run))?;
                        self.write_attempts(&self.trials[index], &s.attempts)
                    })();
                    let outcome = moved.and_then(|()| trial_metrics(&run, &s.config_text, summary));
                    if let Err(e) = self.finish_trial(s, outcome, wall_s, &seeds) {
                        errors.push((index, e));
                    }
                }
                let _ = std::fs::remove_dir_all(&group);
            }
            Err(Error::Interrupted { what, resume }) => {
                // Ctrl-C: every member has a checkpoint of the step it stopped at; the
                // rerun resumes the group from there.
                for s in started {
                    let index = s.index;
                    let e = Error::Interrupted {
                        what: what.clone(),
                        resume: resume.clone(),
                    };
                    if let Err(e) = self.finish_trial(s, Err(e), wall_s, &seeds) {
                        errors.push((index, e));
                    }
                }
            }
            Err(e) => {
                let message = e.to_string();
                for s in started {
                    let index = s.index;
                    let e = Error::Run {
                        path: group.clone(),
                        message: format!("batched group: {message}"),
                        fix: "fix the config, or set batch_seeds = false (and batch_settings = \
                              false) to run the trials alone"
                            .into(),
                    };
                    if let Err(e) = self.finish_trial(s, Err(e), wall_s, &seeds) {
                        errors.push((index, e));
                    }
                }
            }
        }
        errors
    }
}

/// Trains the trial's config into `dir/run` and evaluates it: the planner comparison for a
/// HiGOC config (`[cvae]`), the plain evaluation otherwise.
/// `group_seeds`: the seeds of the seed group that trained the trial's `run/` (empty: it runs
/// alone), whose shared collect seed its config then records.
fn run_train_trial(
    dir: &Path,
    config_text: &str,
    group_seeds: &[u64],
) -> Result<BTreeMap<String, f64>> {
    let run = dir.join("run");
    let cfg_path = dir.join("config.toml");
    let cfg = ExperimentConfig::parse(config_text, &cfg_path)?;
    let judged = if group_seeds.is_empty() {
        cfg.clone()
    } else {
        crate::train::members::member_config(&cfg, group_seeds, cfg.train.seed)
    };
    let resume = run.exists() && exact_resume(&run, &judged).is_some();
    if run.exists() && !resume {
        // A stopped attempt's partial run that cannot continue exactly: start over, so the
        // result is the fresh run's.
        std::fs::remove_dir_all(&run).map_err(io(&run))?;
    }
    let summary = with_last_eval(crate::train::train(&crate::train::TrainOptions {
        config: (!resume).then_some(cfg_path),
        out: run.clone(),
        resume,
        quiet: true,
        ..Default::default()
    })?)?;
    trial_metrics(&run, config_text, &summary)
}

/// What a trained train trial records: the planner comparison on its run for a HiGOC config
/// (`[cvae]`), the run's last evaluation otherwise.
fn trial_metrics(
    run: &Path,
    config_text: &str,
    summary: &crate::train::TrainSummary,
) -> Result<BTreeMap<String, f64>> {
    let cfg = ExperimentConfig::parse(config_text, &run.join("config.toml"))?;
    if cfg.cvae.is_some() {
        let report = crate::higoc::plan_run(&crate::higoc::PlanOptions {
            run: run.to_path_buf(),
            quiet: true,
            plots: 0,
            ..Default::default()
        })?;
        Ok(report_metrics(&report))
    } else {
        Ok(eval_metrics(summary))
    }
}

/// A started trial's config as a member of a seed group of `seeds` gives it (the shared
/// collect seed filled in: `train::members::member_config`).
fn member_config(s: &Started, seeds: &[u64]) -> Option<ExperimentConfig> {
    let cfg = ExperimentConfig::parse(&s.config_text, &s.dir.join("config.toml")).ok()?;
    let seed = cfg.train.seed;
    Some(crate::train::members::member_config(&cfg, seeds, seed))
}

/// Whether a started batched trial's `run/` was trained to the end by an earlier attempt's
/// group (and moved into its folder), with the trial's config unchanged.
fn trained_to_end(s: &Started) -> bool {
    let run = s.dir.join("run");
    !s.attempts.batched_seeds.is_empty()
        && member_config(s, &s.attempts.batched_seeds)
            .and_then(|cfg| Some((exact_resume(&run, &cfg)?, cfg.train.steps)))
            .is_some_and(|(step, steps)| step >= steps)
}

/// Whether the partial `run` of a stopped attempt resumes to exactly what an unstopped run
/// gives: a checkpoint that holds the Adam moments (and for an online run, its env copies
/// mid-episode), with the trial's config unchanged. Its checkpoint's step when it does.
fn exact_resume(run: &Path, cfg: &ExperimentConfig) -> Option<u64> {
    let dir = crate::train::checkpoint::checkpoint_dir(run)?;
    let saved = ExperimentConfig::load(&run.join("config.toml")).ok()?;
    let same_config = saved.resolved_toml().ok()? == cfg.resolved_toml().ok()?;
    let state = crate::train::checkpoint::load_state(&dir).ok()?;
    let continues = cfg.online.is_none() || crate::train::online::resumes_exactly(&dir);
    (continues && same_config && state.optimizer_state).then_some(state.step)
}

/// A run that a stopped attempt had trained to the end has no last evaluation in its
/// resume's summary: its final one again (policy and episodes are deterministic, so it is
/// the same evaluation).
fn with_last_eval(mut summary: crate::train::TrainSummary) -> Result<crate::train::TrainSummary> {
    if summary.step == summary.start_step && summary.last_eval.is_none() {
        summary.last_eval = Some(crate::train::eval_run(&summary.run, None, None)?);
    }
    Ok(summary)
}

/// A trial that has started: its attempt counted, its config written.
struct Started {
    index: usize,
    attempts: Attempts,
    dir: PathBuf,
    config_text: String,
}

/// The planner settings and evaluation seed of a started plan trial.
fn plan_setting(started: &Started, seed: u64) -> Result<(ControlConfig, u64)> {
    let cfg = ExperimentConfig::parse(&started.config_text, &started.dir.join("config.toml"))?;
    let control = cfg.planner.unwrap_or_default();
    control.check()?;
    Ok((control, seed))
}

fn missing_run(dir: &Path) -> Error {
    Error::Config {
        path: dir.to_path_buf(),
        line: None,
        message: "a plan trial needs its loaded run".into(),
        fix: "report this as a bug".into(),
    }
}

/// `method.metric` for every row of a planner comparison.
fn report_metrics(report: &crate::higoc::report::PlanReport) -> BTreeMap<String, f64> {
    let mut m = BTreeMap::new();
    for r in &report.rows {
        m.insert(format!("{}.success_rate", r.method), r.success_rate);
        if let Some(s) = r.normalized_score {
            m.insert(format!("{}.normalized_score", r.method), s);
        }
        m.insert(format!("{}.episode_wall_s", r.method), r.episode_wall_s);
        m.insert(
            format!("{}.plans_per_episode", r.method),
            r.plans_per_episode,
        );
    }
    m
}

/// Counts for progress and the final summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Progress {
    pub total: usize,
    pub done: usize,
    pub failed: usize,
    pub pending: usize,
}

impl Sweep {
    pub fn progress(&self) -> Progress {
        let mut p = Progress {
            total: self.trials.len(),
            ..Default::default()
        };
        for t in &self.trials {
            match self.state(t) {
                TrialState::Done(_) => p.done += 1,
                TrialState::Failed(_) => p.failed += 1,
                TrialState::Pending(_) => p.pending += 1,
            }
        }
        p
    }

    /// What to do about the trials `p` counts as not done, for the end of `sweep run`: a
    /// rerun runs the pending ones, but retries a trial failed for good only once its
    /// attempts are below `max_attempts` again. `None` when every trial is done.
    pub fn missing_hint(&self, p: &Progress) -> Option<String> {
        let rerun = format!(
            "rerun the same `subgoal sweep run` command (--out {})",
            self.dir.display()
        );
        let retry = format!(
            "{} failed for good after `max_attempts` = {} attempts (see report.md for why): fix \
             the cause, then raise `max_attempts` in {} or delete \
             {}/trials/<id>/attempts.json of the trials to retry, and {rerun}",
            p.failed,
            self.spec.spec.max_attempts,
            self.spec.path.display(),
            self.dir.display()
        );
        match (p.pending, p.failed) {
            (0, 0) => None,
            (n, 0) => Some(format!(
                "{n} trials not done (see report.md); {rerun} to run them"
            )),
            (0, _) => Some(retry),
            (n, _) => Some(format!("{n} trials not done: {rerun} to run them; {retry}")),
        }
    }

    /// The sizes of the batched groups the pending train trials form (`batch_seeds` /
    /// `batch_settings`: each trains as one model; trials outside them run alone), largest
    /// first. Empty for a plan sweep or one without those options.
    pub fn batched_groups(&self) -> Vec<usize> {
        if self.spec.spec.kind == SweepKind::Plan {
            return Vec::new();
        }
        let mut sizes: Vec<usize> = self
            .work_units(&self.pending(), 1)
            .iter()
            .map(Vec::len)
            .filter(|&n| n > 1)
            .collect();
        sizes.sort_unstable_by(|a, b| b.cmp(a));
        sizes
    }

    /// How `pending` trials are handed to `jobs` workers: train trials one by one, or in
    /// their batched groups ([`Sweep::group_dir`]); plan trials in groups evaluated together, each at most [`LOCKSTEP_EPISODES`] episodes and
    /// small enough that every worker gets a group.
    fn work_units(&self, pending: &[usize], jobs: usize) -> Vec<Vec<usize>> {
        if self.spec.spec.kind != SweepKind::Plan {
            if !self.spec.spec.batch_seeds && !self.spec.spec.batch_settings {
                return pending.iter().map(|&i| vec![i]).collect();
            }
            // One unit per group (a setting, or settings that differ only in per-member
            // agent keys): its pending trials, trained together when they can be.
            let mut units: Vec<Vec<usize>> = Vec::new();
            let mut by_group: BTreeMap<PathBuf, usize> = BTreeMap::new();
            for &i in pending {
                let t = &self.trials[i];
                if !batchable(&t.config, self.spec.spec.batch_settings) {
                    units.push(vec![i]);
                    continue;
                }
                let group = self.group_dir(t);
                match by_group.get(&group) {
                    Some(&u) => units[u].push(i),
                    None => {
                        by_group.insert(group, units.len());
                        units.push(vec![i]);
                    }
                }
            }
            return units;
        }
        let episodes = |i: usize| {
            let text = toml::to_string(&self.trials[i].config).expect("a table serialises");
            ExperimentConfig::parse(&text, &self.spec.path)
                .ok()
                .and_then(|c| c.planner)
                .map_or(1, |p| (p.episodes * p.methods.len()).max(1))
        };
        let sizes: Vec<usize> = pending.iter().map(|&i| episodes(i)).collect();
        let per_worker = sizes.iter().sum::<usize>().div_ceil(jobs.max(1));
        let cap = per_worker.clamp(1, LOCKSTEP_EPISODES);
        let mut units: Vec<Vec<usize>> = Vec::new();
        let mut load = 0;
        for (&i, &n) in pending.iter().zip(&sizes) {
            match units.last_mut() {
                Some(unit) if load + n <= cap => unit.push(i),
                _ => {
                    units.push(vec![i]);
                    load = 0;
                }
            }
            load += n;
        }
        units
    }

    /// Runs every pending trial on `jobs` worker threads (0 = one per core). Failed attempts
    /// are recorded and do not stop the others; the call errors only on I/O trouble, and on
    /// Ctrl-C / SIGTERM (`train::interrupt`): the trials running then stop with a
    /// checkpoint, no new ones start, and [`Error::Interrupted`] says how to go on.
    pub fn run_local(&self, jobs: usize, quiet: bool) -> Result<Progress> {
        let pending = self.pending();
        let jobs = if jobs == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            jobs
        }
        .clamp(1, pending.len().max(1));
        let bar = if quiet {
            indicatif::ProgressBar::hidden()
        } else {
            crate::progress::new_bar(pending.len() as u64)
        };
        bar.set_style(crate::progress::sweep_style());
        let units = self.work_units(&pending, jobs);
        let next = AtomicUsize::new(0);
        let running = AtomicUsize::new(0);
        let failed = AtomicUsize::new(0);
        let fatal: Mutex<Option<Error>> = Mutex::new(None);
        std::thread::scope(|scope| {
            for _ in 0..jobs {
                scope.spawn(|| {
                    // Plan sweeps: this worker's copy of the shared run, loaded once.
                    let plan_run = match self.open_plan_run() {
                        Ok(r) => r,
                        Err(e) => {
                            *fatal.lock().expect("no poisoning") = Some(e);
                            return;
                        }
                    };
                    loop {
                        if crate::interrupt::requested() {
                            break;
                        }
                        let k = next.fetch_add(1, Ordering::SeqCst);
                        let Some(unit) = units.get(k) else { break };
                        running.fetch_add(unit.len(), Ordering::SeqCst);
                        let errors: Vec<(usize, Error)> = match &plan_run {
                            Some(run) => match self.run_plan_group(unit, run) {
                                Ok(n) => {
                                    failed.fetch_add(n, Ordering::SeqCst);
                                    Vec::new()
                                }
                                Err(e) => vec![(unit[0], e)],
                            },
                            None if unit.len() > 1 => self.run_seed_group(unit),
                            None => unit
                                .iter()
                                .filter_map(|&i| self.run_trial(i, None).err().map(|e| (i, e)))
                                .collect(),
                        };
                        running.fetch_sub(unit.len(), Ordering::SeqCst);
                        for (i, e) in errors {
                            if matches!(e, Error::Interrupted { .. }) {
                                continue;
                            }
                            failed.fetch_add(1, Ordering::SeqCst);
                            if !quiet {
                                // Also into a log file, where the bar is hidden and
                                // `println` would drop the line.
                                let (id, label) = (&self.trials[i].id, self.trials[i].label());
                                bar.suspend(|| eprintln!("trial {id} ({label}) failed: {e}"));
                            }
                        }
                        bar.inc(unit.len() as u64);
                        bar.set_message(format!(
                            "running {} failed {}",
                            running.load(Ordering::SeqCst),
                            failed.load(Ordering::SeqCst)
                        ));
                    }
                });
            }
        });
        bar.finish_and_clear();
        if let Some(e) = fatal.into_inner().expect("no poisoning") {
            return Err(e);
        }
        if crate::interrupt::requested() {
            let left = self.pending().len();
            return Err(crate::interrupt::stopped(
                format!(
                    "sweep {}: {left} of {} trials left to run",
                    self.dir.display(),
                    self.trials.len()
                ),
                format!(
                    "the same `subgoal sweep run` command (--out {}) runs the trials left",
                    self.dir.display()
                ),
            ));
        }
        Ok(self.progress())
    }
}

/// The first dotted key whose value differs between two config tables (`None`: equal).
fn first_difference(a: &toml::Table, b: &toml::Table, prefix: &str) -> Option<String> {
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    keys.into_iter().find_map(|k| {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match (a.get(k), b.get(k)) {
            (Some(toml::Value::Table(x)), Some(toml::Value::Table(y))) => {
                first_difference(x, y, &key)
            }
            (x, y) => (x != y).then_some(key),
        }
    })
}

/// Whether any trial of the sweep folder `dir` has finished (has its `result.json`).
fn any_finished(dir: &Path) -> bool {
    std::fs::read_dir(dir.join("trials")).is_ok_and(|entries| {
        entries
            .flatten()
            .any(|e| e.path().join("result.json").is_file())
    })
}
