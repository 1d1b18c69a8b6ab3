//! The training loop behind `subgoal train`.
//!
//! Per step: draw batch k with a sampler seeded from (seed, k), one `Agent::update`. Metrics
//! stay on the device except every `log_every` steps (and at checkpoints), where that step's
//! metrics are read in one readback, checked for NaN/Inf, and appended to `metrics.jsonl`.
//! Every `eval_every` steps (and at the end) the agent is evaluated over parallel env
//! rollouts. Every `checkpoint_every` steps (and at the end) a checkpoint is written, after
//! checking that the metrics and parameter norms are finite, so a checkpoint on disk is
//! always a good one. At the end: training-curve PNGs in `plots/`.
//!
//! A config with an `[online]` section (TD3, HIRO) is handed to `train::online`.
//!
//! A config with a `[cvae]` section (HiGOC) first trains the subgoal CVAE into `RUN/cvae`
//! (or loads it from there on a resumed run); its decoder makes the sampler's noisy goals.

use super::checkpoint::{self, TRAIN_STATE_FORMAT, TrainState};
use super::config::{ExperimentConfig, SamplerKind};
use crate::agents::{Agent, AgentDims, Batch, DatasetReturns, MetricValues, registry};
use crate::data::{
    Dataset, GoalBatch, GoalCodec, GoalSampler, GoalSpace, TransitionBatch, UniformSampler,
};
use crate::error::{Error, Result};
use crate::eval::{EvalReport, evaluate};
use crate::higoc::cvae::HostCvae;
use crate::nn::device::{DeviceChoice, resolve_device};
use crate::nn::normalizer::InputNormalizer;
use crate::progress::progress_bar;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Seed streams derived from the run seed.
const STREAM_BATCH: usize = 1;
const STREAM_EVAL: usize = 2;

/// Seed of the sampler that draws batch `step` (1-based).
pub fn batch_seed(seed: u64, step: u64) -> u64 {
    crate::env::vector::episode_seed(seed, STREAM_BATCH, step)
}

/// Seed of the evaluation episodes (the same episodes at every evaluation).
pub fn eval_seed(seed: u64) -> u64 {
    crate::env::vector::episode_seed(seed, STREAM_EVAL, 0)
}

#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    /// The experiment file; with `resume` it may be left out (the run's `config.toml` is used).
    pub config: Option<PathBuf>,
    pub out: PathBuf,
    pub device: Option<DeviceChoice>,
    /// Overrides `train.steps`.
    pub steps: Option<u64>,
    /// `--set KEY=VALUE` overrides of the config file (`config::apply_sets`); a fresh run
    /// only (a resumed run keeps its own config.toml).
    pub sets: Vec<String>,
    pub resume: bool,
    /// Stop after this step as if interrupted (after its checkpoint, if one is due).
    pub stop_after: Option<u64>,
    /// No progress bar.
    pub quiet: bool,
    /// How `--seeds` trains an online experiment's members (offline members always train as
    /// one batched model).
    pub online_members: OnlineMembers,
    /// Draw the progress bar in this group of bars (members trained side by side).
    pub progress: Option<indicatif::MultiProgress>,
    /// An online member's place among lockstep members (`train::lockstep`), set by
    /// `train_seeds`: its agent (HIRO: each level) trains in their batched model.
    pub lockstep: Option<super::lockstep::LockstepSeat>,
}

/// How `--seeds` trains the members of an online experiment.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum OnlineMembers {
    /// As one batched model in lockstep (`train::lockstep`; HIRO members whose warm-up lies
    /// within a copy's first c steps train one after another instead).
    #[default]
    Lockstep,
    /// As separate runs, this many side by side (`--jobs N`, N ≥ 1).
    Separate(usize),
}

impl OnlineMembers {
    /// `--jobs`: absent or 0 is lockstep, N ≥ 1 separate runs N at a time.
    pub fn from_jobs(jobs: Option<usize>) -> Self {
        match jobs {
            None | Some(0) => Self::Lockstep,
            Some(n) => Self::Separate(n),
        }
    }
}

#[derive(Clone, Debug)]
pub struct TrainSummary {
    pub run: PathBuf,
    pub start_step: u64,
    pub step: u64,
    pub device: String,
    pub last_eval: Option<EvalReport>,
    pub best_score: Option<f64>,
    pub checkpoint: Option<PathBuf>,
    pub plots: Vec<PathBuf>,
}

pub(super) fn run_err(run: &Path, message: impl Into<String>, fix: impl Into<String>) -> Error {
    Error::Run {
        path: run.to_path_buf(),
        message: message.into(),
        fix: fix.into(),
    }
}

pub(super) use crate::files::io_error as io;

/// Run folders a call creates (`create_dir_all`), with the parents it had to make: those
/// still empty when this is dropped are removed again, so that an error before anything was
/// written into them (no device, a dataset that does not load) leaves no empty `--out`
/// behind. Folders that existed before are never touched; only empty ones are removed.
pub(super) struct NewFolders(Vec<PathBuf>);

impl NewFolders {
    pub(super) fn create(dirs: &[PathBuf]) -> Result<Self> {
        let mut made = Self(Vec::new());
        for dir in dirs {
            let mut missing = Vec::new();
            let mut d = Some(dir.as_path());
            while let Some(p) = d.filter(|p| !p.as_os_str().is_empty() && !p.exists()) {
                missing.push(p.to_path_buf());
                d = p.parent();
            }
            std::fs::create_dir_all(dir).map_err(io(dir))?;
            // Outermost first: the order they were created in.
            made.0.extend(missing.into_iter().rev());
        }
        Ok(made)
    }
}

impl Drop for NewFolders {
    fn drop(&mut self) {
        // Innermost first; `remove_dir` leaves a folder with anything in it alone.
        for dir in self.0.iter().rev() {
            let _ = std::fs::remove_dir(dir);
        }
    }
}

/// Loads the run's dataset: the configured file, or `RUN/dataset.hdf5` (collected once).
pub fn load_dataset(cfg: &ExperimentConfig, run: &Path, quiet: bool) -> Result<Dataset> {
    if let Some(path) = &cfg.dataset.path {
        return crate::data::load_any(path);
    }
    let c = cfg
        .dataset
        .collect
        .as_ref()
        .expect("checked: path or collect");
    let file = run.join("dataset.hdf5");
    if file.exists() {
        return crate::data::d4rl::load(&file);
    }
    let name = crate::env::canonical_name(&cfg.env.name).expect("checked env name");
    let layout = name
        .strip_prefix("maze2d-")
        .and_then(crate::env::maze::MazeLayout::from_name)
        .ok_or_else(|| {
            run_err(
                run,
                format!("{name}: only maze2d datasets can be collected"),
                "set dataset.path",
            )
        })?;
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        crate::progress::new_bar(c.steps as u64)
    };
    let ds = crate::data::collect::collect_maze2d(
        layout,
        c.steps,
        c.seed.unwrap_or(cfg.train.seed),
        c.noise,
        &bar,
    )?;
    bar.finish_and_clear();
    crate::data::d4rl::save(&file, &ds, ds.source().unwrap_or("subgoal collect"))?;
    crate::data::d4rl::load(&file)
}

/// The goal space of a goal-conditioned run, `None` for a plain one.
pub(super) fn goal_space(cfg: &ExperimentConfig) -> Result<Option<GoalSpace>> {
    match cfg.sampler.kind {
        SamplerKind::Uniform => Ok(None),
        SamplerKind::Goal => {
            let env = crate::env::make(&cfg.env.name)?;
            Ok(Some(GoalSpace::for_env(env.spec())?))
        }
    }
}

/// The agent's input normaliser from the dataset (identity with `normalize_obs = false`).
pub(super) fn normalizer(
    cfg: &ExperimentConfig,
    ds: &Dataset,
    space: Option<&GoalSpace>,
) -> Result<InputNormalizer> {
    let (od, gd) = (ds.obs_dim(), space.map_or(0, GoalSpace::dim));
    if !cfg.train.normalize_obs {
        return Ok(InputNormalizer::identity(od, gd));
    }
    let obs = ds.observations().as_slice();
    let goals = space.map(|s| {
        let mut g = vec![0.0; ds.len() * gd];
        for (row, out) in obs.chunks(od).zip(g.chunks_mut(gd)) {
            s.project(row, out);
        }
        g
    });
    InputNormalizer::from_dataset(obs, od, goals.as_deref().map(|g| (g, gd)))
}

/// A batch for `dims` with no rows yet (filled by [`Sampling::draw`]).
pub(super) fn empty_batch(batch_size: usize, dims: AgentDims) -> Batch {
    Batch {
        batch_size,
        obs_dim: dims.obs_dim,
        act_dim: dims.act_dim,
        goal_dim: dims.goal_dim,
        ..Batch::default()
    }
}

/// Per-row returns for agents that regress on them (AWR, [`Agent::dataset_returns`]),
/// recomputed when stale and attached to every uniform batch.
pub(super) struct RowReturns {
    current: Option<DatasetReturns>,
    /// Until the agent says it has none (or the batches are goal-relabeled).
    wanted: bool,
}

impl RowReturns {
    pub(super) fn new(sampling: &Sampling<'_>) -> Self {
        Self {
            current: None,
            wanted: sampling.rows().is_some(),
        }
    }

    /// Before update `step`: asks `compute` for the returns when there are none yet or
    /// they are due for a refresh.
    pub(super) fn refresh(
        &mut self,
        step: u64,
        compute: impl FnOnce() -> Option<Result<DatasetReturns>>,
    ) -> Result<()> {
        if !self.wanted {
            return Ok(());
        }
        let stale = self.current.as_ref().is_none_or(|r| {
            r.refresh_every
                .is_some_and(|every| (step - 1).is_multiple_of(every))
        });
        if stale {
            self.current = compute().transpose()?;
            self.wanted = self.current.is_some();
        }
        Ok(())
    }

    /// Puts the returns of the rows `sampling` just drew into `batch`.
    pub(super) fn attach(&self, sampling: &Sampling<'_>, batch: &mut Batch) {
        if let (Some(r), Some(rows)) = (&self.current, sampling.rows()) {
            let targets = batch.returns.get_or_insert_with(Vec::new);
            targets.clear();
            targets.extend(rows.iter().map(|&row| r.per_row[row as usize]));
        }
    }
}

/// Draws batch `step` into `batch`.
pub(super) enum Sampling<'a> {
    Uniform {
        ds: &'a Dataset,
        buf: TransitionBatch,
        /// `[sampler] reward_scale`, `reward_bias`.
        reward: (f32, f32),
    },
    Goal {
        ds: &'a Dataset,
        space: GoalSpace,
        cfg: crate::data::GoalSamplerConfig,
        buf: GoalBatch,
        /// The subgoal CVAE that decodes noisy goals (HiGOC runs).
        codec: Option<HostCvae>,
    },
}

impl<'a> Sampling<'a> {
    /// Uniform transitions, or goal-relabeled ones when the run has a goal space.
    pub(super) fn new(
        ds: &'a Dataset,
        space: Option<&GoalSpace>,
        cfg: &ExperimentConfig,
        codec: Option<HostCvae>,
    ) -> Result<Self> {
        let reward =
            super::config::reward_map(&cfg.sampler, &crate::data::stats::episode_returns(ds))
                .map_err(|message| Error::DataConfig {
                    key: "sampler.normalize_returns".into(),
                    message,
                    fix: "leave [sampler] normalize_returns out for this dataset".into(),
                })?;
        Ok(Self::with_reward(ds, space, cfg, codec, reward))
    }

    fn with_reward(
        ds: &'a Dataset,
        space: Option<&GoalSpace>,
        cfg: &ExperimentConfig,
        codec: Option<HostCvae>,
        reward: (f32, f32),
    ) -> Self {
        let b = cfg.train.batch_size;
        match space {
            None => Sampling::Uniform {
                ds,
                buf: TransitionBatch::for_dataset(ds, b),
                reward,
            },
            Some(s) => Sampling::Goal {
                ds,
                space: s.clone(),
                cfg: cfg.sampler.goal,
                buf: GoalBatch::new(b, ds.obs_dim(), ds.act_dim(), s.dim()),
                codec,
            },
        }
    }

    /// The dataset rows of the last drawn batch, where each batch row is one (uniform
    /// sampling; goal batches relabel their rewards, so per-row returns do not apply).
    fn rows(&self) -> Option<&[u32]> {
        match self {
            Sampling::Uniform { buf, .. } => Some(&buf.rows),
            Sampling::Goal { .. } => None,
        }
    }

    pub(super) fn draw(&mut self, seed: u64, step: u64, batch: &mut Batch) -> Result<()> {
        let s = batch_seed(seed, step);
        match self {
            Sampling::Uniform { ds, buf, reward } => {
                UniformSampler::new(ds, s)?.sample_into(buf);
                batch.obs.clone_from(&buf.obs);
                batch.actions.clone_from(&buf.actions);
                batch.rewards.clone_from(&buf.rewards);
                let (scale, bias) = *reward;
                if (scale, bias) != (1.0, 0.0) {
                    batch
                        .rewards
                        .iter_mut()
                        .for_each(|r| *r = scale * *r + bias);
                }
                batch.next_obs.clone_from(&buf.next_obs);
                batch.masks.clone_from(&buf.masks);
                batch.goals = None;
            }
            Sampling::Goal {
                ds,
                space,
                cfg,
                buf,
                codec,
            } => {
                GoalSampler::new(ds, space.clone(), *cfg, s)?
                    .sample_into(buf, codec.as_ref().map(|c| c as &dyn GoalCodec))?;
                batch.obs.clone_from(&buf.obs);
                batch.actions.clone_from(&buf.actions);
                batch.rewards.clone_from(&buf.rewards);
                batch.next_obs.clone_from(&buf.next_obs);
                batch.masks.clone_from(&buf.masks);
                match &mut batch.goals {
                    Some(g) => g.clone_from(&buf.goals),
                    None => batch.goals = Some(buf.goals.clone()),
                }
            }
        }
        Ok(())
    }
}

/// Keeps the lines of `metrics.jsonl` with `step <= keep` (a resumed run rewrites the rest).
pub(super) fn truncate_metrics(path: &Path, keep: u64) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                .is_some_and(|s| s <= keep)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    crate::files::write_atomic(path, kept.as_bytes())
}

/// A run's log: `metrics.jsonl` (each line stamped with `elapsed_s`, the run's training
/// wall-clock so far), the same scalars as TensorBoard events in `tb/`, and this session in
/// `run.json` ([`super::run_record`]).
pub(crate) struct MetricsLog {
    file: std::fs::File,
    path: PathBuf,
    events: crate::report::tensorboard::EventWriter,
    session: super::run_record::SessionLog,
    /// `elapsed_s` of the kept lines of earlier sessions, and this session's start.
    elapsed_before: f64,
    started: std::time::Instant,
}

/// The TensorBoard folder of a run.
pub const TENSORBOARD_DIR: &str = "tb";

impl MetricsLog {
    /// Opens `path` (RUN/metrics.jsonl) for appending; `resumed_at`: the step a resumed run
    /// continues from (its file already truncated there), None for a fresh run (whose old
    /// `tb/` events are removed with its old metrics).
    pub(crate) fn open(path: &Path, device: &str, resumed_at: Option<u64>) -> Result<Self> {
        let run = path.parent().unwrap_or(Path::new("."));
        let tb = run.join(TENSORBOARD_DIR);
        let elapsed_before = match resumed_at {
            Some(_) => std::fs::read_to_string(path)
                .ok()
                .and_then(|t| {
                    t.lines()
                        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                        .filter_map(|v| v.get("elapsed_s").and_then(|e| e.as_f64()))
                        .last()
                })
                .unwrap_or(0.0),
            None => {
                let _ = std::fs::remove_dir_all(&tb);
                0.0
            }
        };
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(io(path))?;
        let start = resumed_at.unwrap_or(0);
        Ok(Self {
            file,
            path: path.to_path_buf(),
            events: crate::report::tensorboard::EventWriter::create(&tb, resumed_at)?,
            session: super::run_record::SessionLog::start(
                run,
                device,
                start,
                resumed_at.is_some(),
            )?,
            elapsed_before,
            started: std::time::Instant::now(),
        })
    }

    pub(crate) fn write(&mut self, value: &serde_json::Value) -> Result<()> {
        let mut value = value.clone();
        if let Some(map) = value.as_object_mut() {
            let elapsed = self.elapsed_before + self.started.elapsed().as_secs_f64();
            map.insert("elapsed_s".into(), serde_json::json!(elapsed));
            if let Some(step) = map.get("step").and_then(|s| s.as_u64()) {
                self.session.logged(step);
            }
        }
        writeln!(self.file, "{value}")
            .and_then(|()| self.file.flush())
            .map_err(io(&self.path))?;
        let mut scalars = value;
        if let Some(map) = scalars.as_object_mut() {
            // TensorBoard keeps its own wall time per point.
            map.remove("elapsed_s");
        }
        self.events.metrics_line(&scalars)
    }
}

pub(crate) fn eval_line(step: u64, r: &EvalReport) -> serde_json::Value {
    serde_json::json!({
        "step": step,
        "kind": "eval",
        "return_mean": r.return_mean,
        "return_std": r.return_std,
        "score_mean": r.score_mean,
        "score_std": r.score_std,
        "success_rate": r.success_rate,
        "episodes": r.episodes,
    })
}

/// The score an evaluation is ranked by: normalised score, else return.
pub fn headline(r: &EvalReport) -> f64 {
    r.score_mean.unwrap_or(r.return_mean)
}

/// On a resume: `Ok(true)` when the run already has its `steps` (nothing to train), an error
/// when the checkpoint is past them (`flag`: they come from `--steps`, not `config.toml`).
/// `slack`: how far past `steps` a finished run may be (an online run's last iteration steps
/// every env copy, so it ends up to `envs − 1` steps past them).
pub(super) fn resume_is_done(
    run: &Path,
    dir: &Path,
    state: &TrainState,
    steps: u64,
    flag: bool,
    slack: u64,
) -> Result<bool> {
    let done = state.step;
    if steps >= done {
        return Ok(steps == done);
    }
    if done - steps <= slack {
        return Ok(true);
    }
    let asked = if flag {
        format!("--steps {steps}")
    } else {
        format!(
            "{}'s train.steps = {steps}",
            run.join("config.toml").display()
        )
    };
    Err(Error::Resume {
        path: dir.join(checkpoint::TRAIN_STATE_FILE),
        key: "step".into(),
        message: format!(
            "the checkpoint is at step {done}, past {asked} (a run cannot be shortened)"
        ),
        fix: format!("pass --steps greater than {done} to train further"),
    })
}

/// The summary of a resume that had nothing to train (the run is at its `steps` already);
/// says so unless `quiet`.
pub(super) fn already_done(
    run: &Path,
    dir: &Path,
    state: &TrainState,
    quiet: bool,
) -> TrainSummary {
    let step = state.step;
    if !quiet {
        eprintln!(
            "[train] {} is already at step {step}; nothing to train (pass --steps greater \
             than {step} to train further)",
            run.display()
        );
    }
    TrainSummary {
        run: run.to_path_buf(),
        start_step: step,
        step,
        device: format!("no device (already at step {step}, nothing trained)"),
        last_eval: None,
        best_score: state.best_score,
        checkpoint: Some(dir.to_path_buf()),
        plots: Vec::new(),
    }
}

/// Says which device a run trains on and why (a software adapter is slow: better known at
/// the start than from the summary).
pub(super) fn say_device(chosen: &crate::nn::device::ChosenDevice, quiet: bool) {
    if !quiet {
        eprintln!("[train] device: {} ({})", chosen.backend, chosen.reason);
    }
}

/// Trains (or resumes) a run; see the module docs. Holds the run folder's lock
/// ([`super::lock`]) while it trains: another process training into it is refused.
pub fn train(opts: &TrainOptions) -> Result<TrainSummary> {
    let _lock = super::lock::lock_folder(&opts.out, "train")?;
    let run = opts.out.clone();
    let resolved_path = run.join("config.toml");
    let ckpt = checkpoint::checkpoint_dir(&run);
    check_sets(opts)?;
    let (cfg, state, source) = if opts.resume {
        // A damaged checkpoint (train_state.json or agent.json missing or not text) is said
        // here, naming the file, rather than taken for none.
        let dir = checkpoint::usable_dir(&run)?.ok_or_else(|| {
            run_err(
                &run,
                "--resume: no checkpoint in this run folder",
                "train without --resume to start the run",
            )
        })?;
        let source = if resolved_path.exists() {
            resolved_path.clone()
        } else {
            opts.config
                .clone()
                .ok_or_else(|| run_err(&run, "no config.toml in the run", "pass --config FILE"))?
        };
        (
            ExperimentConfig::load(&source)?,
            Some(checkpoint::load_state(&dir)?),
            source,
        )
    } else {
        let file = opts
            .config
            .as_ref()
            .ok_or_else(|| run_err(&run, "no experiment config given", "pass --config FILE"))?;
        if let Some(dir) = &ckpt {
            return Err(checkpoint::refuse_existing(&run, dir));
        }
        (
            ExperimentConfig::load_with_sets(file, &opts.sets)?,
            None,
            super::config::path_with_sets(file, &opts.sets),
        )
    };
    train_loaded(opts, cfg, state, &source)
}

/// `--set` changes a new run's config; a resumed run continues with its own.
pub(super) fn check_sets(opts: &TrainOptions) -> Result<()> {
    match opts.sets.first() {
        Some(first) if opts.resume => Err(run_err(
            &opts.out,
            format!("--set {first} with --resume: a resumed run keeps its config.toml"),
            "drop --set to continue the run, or start a new run (another --out) with it",
        )),
        _ => Ok(()),
    }
}

/// [`train`] of a config in hand: `state` the run's checkpoint state on `--resume`, `source`
/// the file the config came from (what errors about its keys name).
pub(super) fn train_loaded(
    opts: &TrainOptions,
    mut cfg: ExperimentConfig,
    state: Option<TrainState>,
    source: &Path,
) -> Result<TrainSummary> {
    let run = opts.out.clone();
    let ckpt = checkpoint::checkpoint_dir(&run);
    if let Some(s) = opts.steps {
        if s == 0 {
            return Err(run_err(&run, "--steps 0", "train for at least one step"));
        }
        cfg.train.steps = s;
        cfg.check_steps_flag(source)?;
    }
    // Before the device line and the run folder: the files the run reads.
    cfg.check_inputs(source, opts.resume)?;
    if let Some(d) = opts.device {
        cfg.train.device = d;
    }
    let start = state.as_ref().map_or(0, |s| s.step);
    if let Some(s) = &state
        && s.seed != cfg.train.seed
    {
        return Err(run_err(
            &run,
            format!(
                "the checkpoint's seed {} differs from config.toml's {}",
                s.seed, cfg.train.seed
            ),
            "restore the run's config.toml",
        ));
    }
    let slack = cfg.online.as_ref().map_or(0, |o| o.envs.max(1) as u64 - 1);
    if let (Some(s), Some(dir)) = (&state, &ckpt)
        && resume_is_done(&run, dir, s, cfg.train.steps, opts.steps.is_some(), slack)?
    {
        return Ok(already_done(&run, dir, s, opts.quiet));
    }
    if cfg.online.is_some() {
        let resume = ckpt.clone().zip(state.clone()).filter(|_| opts.resume);
        return super::online::train_online(opts, cfg, resume);
    }
    // Nothing in the run is rewritten until everything a resume needs (device, dataset,
    // checkpoint, optimizer moments) has loaded and checked out; a fresh folder that an
    // early error leaves empty is removed again.
    let _folder = NewFolders::create(std::slice::from_ref(&run))?;

    let chosen = resolve_device(cfg.train.device)?;
    say_device(&chosen, opts.quiet);
    let device = chosen.device.clone();
    let ds = load_dataset(&cfg, &run, opts.quiet)?;
    let env = crate::env::make(&cfg.env.name)?;
    ds.check_env(env.spec())?;
    let space = goal_space(&cfg)?;
    let codec = match (&cfg.cvae, &space) {
        (Some(c), Some(s)) => Some({
            if state.is_some() && !opts.quiet && !run.join(crate::higoc::CVAE_DIR).exists() {
                eprintln!(
                    "[train] {} has no cvae/: training it again (seeded by the run's seed) before resuming",
                    run.display()
                );
            }
            crate::higoc::train_or_load_cvae(&run, &ds, s, c, cfg.train.seed, &device, opts.quiet)?
                .export()?
        }),
        _ => None,
    };
    let dims = AgentDims {
        obs_dim: ds.obs_dim(),
        act_dim: ds.act_dim(),
        goal_dim: space.as_ref().map_or(0, GoalSpace::dim),
    };
    let mut agent: Box<dyn Agent> = match (&ckpt, &state) {
        (Some(dir), Some(s)) => {
            if s.optimizer_state {
                checkpoint::check_moments(dir, &run)?;
            }
            registry::load_checkpoint(dir, &device)?
        }
        _ => {
            let mut agent = registry::build(
                &cfg.agent.kind,
                cfg.agent_table(),
                dims,
                normalizer(&cfg, &ds, space.as_ref())?,
                &device,
            )?;
            if let Some(from) = &cfg.train.init_from {
                // check_inputs made sure there is one.
                let dir = checkpoint::agent_dir(from).unwrap_or_else(|| from.clone());
                agent.start_from(&dir)?;
                if !opts.quiet {
                    eprintln!("[train] starting from the networks of {}", dir.display());
                }
            }
            agent
        }
    };
    if agent.dims() != dims {
        return Err(run_err(
            &run,
            format!(
                "the checkpoint's dims {:?} differ from the data's {dims:?}",
                agent.dims()
            ),
            "resume with the run's own dataset",
        ));
    }
    crate::files::write_atomic(&run.join("config.toml"), cfg.resolved_toml()?.as_bytes())?;

    let mut log = RunLog::open(
        &run,
        start,
        state.as_ref(),
        ckpt.filter(|_| opts.resume),
        &chosen.describe(),
    )?;
    let t = cfg.train.clone();
    let mut sampling = Sampling::new(&ds, space.as_ref(), &cfg, codec.clone())?;
    let mut batch = empty_batch(t.batch_size, dims);

    let bar = progress_bar(
        opts.quiet,
        t.steps,
        start,
        format!("train {} on {}", cfg.agent.kind, chosen.backend),
    );

    let mut step = start;
    let mut returns = RowReturns::new(&sampling);
    let mut interrupted = false;
    while step < t.steps {
        step += 1;
        returns.refresh(step, || agent.dataset_returns(&ds))?;
        sampling.draw(t.seed, step, &mut batch)?;
        returns.attach(&sampling, &mut batch);
        let metrics = agent.update(&batch)?;
        let last = step == t.steps || opts.stop_after == Some(step);
        // Ctrl-C / SIGTERM: log and checkpoint this step, skip the evaluation, stop.
        interrupted = crate::interrupt::requested();
        let log_now = step.is_multiple_of(t.log_every) || last || interrupted;
        let ckpt_now = step.is_multiple_of(t.checkpoint_every) || last || interrupted;
        if log_now || ckpt_now {
            let values = metrics.read()?;
            log.check_finite(&values, step)
                .inspect_err(|_| bar.abandon())?;
            if log_now {
                log.train_line(step, &values)?;
                let shown: Vec<String> = values
                    .0
                    .iter()
                    .take(3)
                    .map(|(n, v)| format!("{n} {v:.3}"))
                    .collect();
                bar.set_message(format!("{} {}", cfg.agent.kind, shown.join(" ")));
            }
        }
        if (t.eval_every > 0 && step.is_multiple_of(t.eval_every)) || last {
            log.evaluate(agent.as_ref(), &cfg, step)?;
        }
        if ckpt_now {
            log.checkpoint(agent.as_ref(), step, t.seed)
                .inspect_err(|_| bar.abandon())?;
        }
        bar.set_position(step);
        if opts.stop_after == Some(step) || interrupted {
            break;
        }
    }
    bar.finish_and_clear();
    let summary = log.finish(start, step, &chosen)?;
    if interrupted && step < t.steps {
        return Err(stopped_at(&run, step, t.steps, ""));
    }
    Ok(summary)
}

/// The error of a run stopped by Ctrl-C / SIGTERM at `step` with its checkpoint written;
/// `extra` goes into the resume command (`--seeds …`).
pub(super) fn stopped_at(run: &Path, step: u64, steps: u64, extra: &str) -> Error {
    crate::interrupt::stopped(
        format!(
            "{} stopped at step {step} of {steps}, with a checkpoint of that step",
            run.display()
        ),
        format!("subgoal train --out {}{extra} --resume", run.display()),
    )
}

/// One run folder's bookkeeping during training: its `metrics.jsonl`, the best evaluation so
/// far, the last checkpoint. Shared by the single-agent loop and the batched one
/// (`train::members`, one per member).
pub(super) struct RunLog {
    run: PathBuf,
    log: MetricsLog,
    best: Option<f64>,
    best_step: Option<u64>,
    last_ckpt: Option<PathBuf>,
    last_eval: Option<EvalReport>,
    /// Start of the current throughput window: (time, step).
    window: (std::time::Instant, u64),
}

impl RunLog {
    /// Opens `RUN/metrics.jsonl`: truncated to `start` on a resumed run (`state` and
    /// `checkpoint` from the run's checkpoint), emptied on a fresh one.
    pub(super) fn open(
        run: &Path,
        start: u64,
        state: Option<&TrainState>,
        checkpoint: Option<PathBuf>,
        device: &str,
    ) -> Result<Self> {
        let path = run.join("metrics.jsonl");
        if state.is_some() {
            truncate_metrics(&path, start)?;
        } else {
            let _ = std::fs::remove_file(&path);
        }
        let kept = checkpoint::prior_best(run, state.is_some())?;
        let best = checkpoint::better_best(state, kept);
        Ok(Self {
            run: run.to_path_buf(),
            log: MetricsLog::open(&path, device, state.map(|_| start))?,
            best: best.map(|b| b.0),
            best_step: best.map(|b| b.1),
            last_ckpt: checkpoint,
            last_eval: None,
            window: (std::time::Instant::now(), start),
        })
    }

    /// Errors on the first NaN/Inf metric, naming the last good checkpoint.
    pub(super) fn check_finite(&self, values: &MetricValues, step: u64) -> Result<()> {
        match values.0.iter().find(|(_, v)| !v.is_finite()) {
            Some((name, v)) => Err(Error::NonFinite {
                metric: name.to_string(),
                step,
                value: *v,
                checkpoint: self.last_ckpt.clone(),
            }),
            None => Ok(()),
        }
    }

    /// A `train` line: the metrics and the steps/s since the previous one.
    pub(super) fn train_line(&mut self, step: u64, values: &MetricValues) -> Result<()> {
        let (t0, s0) = self.window;
        let secs = t0.elapsed().as_secs_f64();
        let mut line = serde_json::Map::new();
        line.insert("step".into(), step.into());
        line.insert("kind".into(), "train".into());
        for (name, v) in &values.0 {
            line.insert((*name).into(), serde_json::json!(*v));
        }
        line.insert(
            "steps_per_s".into(),
            serde_json::json!((step - s0) as f64 / secs.max(1e-9)),
        );
        self.log.write(&serde_json::Value::Object(line))?;
        self.window = (std::time::Instant::now(), step);
        Ok(())
    }

    /// Evaluates `agent` on the run's fixed episodes and logs an `eval` line.
    pub(super) fn evaluate(
        &mut self,
        agent: &dyn Agent,
        cfg: &ExperimentConfig,
        step: u64,
    ) -> Result<()> {
        let t = &cfg.train;
        let r = evaluate(
            agent,
            &cfg.env.name,
            t.eval_episodes,
            t.eval_threads,
            eval_seed(t.seed),
        )?;
        self.log.write(&eval_line(step, &r))?;
        let h = headline(&r);
        if self.best.is_none_or(|b| h > b) {
            self.best = Some(h);
            self.best_step = Some(step);
            if t.keep_best {
                let best = checkpoint::BestState { step, score: h };
                checkpoint::save_best(&self.run, |dir| agent.save(dir), &best)?;
            }
        }
        self.last_eval = Some(r);
        Ok(())
    }

    /// Checks the parameter norms and writes the run's checkpoint.
    pub(super) fn checkpoint(&mut self, agent: &dyn Agent, step: u64, seed: u64) -> Result<()> {
        let state = self.checkpoint_state(agent, step, seed)?;
        self.last_ckpt = Some(checkpoint::save(&self.run, agent, &state)?);
        Ok(())
    }

    /// [`RunLog::checkpoint`] in two halves, for the members of a `--seeds` run: every
    /// member stages its checkpoint, then every member commits it ([`checkpoint::stage`]).
    pub(super) fn stage_checkpoint(&self, agent: &dyn Agent, step: u64, seed: u64) -> Result<()> {
        let state = self.checkpoint_state(agent, step, seed)?;
        checkpoint::stage(&self.run, agent, &state).map(drop)
    }

    pub(super) fn commit_checkpoint(&mut self) -> Result<()> {
        self.last_ckpt = Some(checkpoint::commit(&self.run)?);
        Ok(())
    }

    /// The train state of a checkpoint at `step`; an error for a non-finite parameter.
    fn checkpoint_state(&self, agent: &dyn Agent, step: u64, seed: u64) -> Result<TrainState> {
        if let Some((name, v)) = agent
            .param_norms()
            .into_iter()
            .find(|(_, v)| !v.is_finite())
        {
            return Err(Error::NonFinite {
                metric: format!("‖{name}‖ (parameter norm)"),
                step,
                value: v,
                checkpoint: self.last_ckpt.clone(),
            });
        }
        let state = TrainState {
            format: TRAIN_STATE_FORMAT,
            step,
            seed,
            best_score: self.best,
            best_step: self.best_step,
            optimizer_state: true,
            online_files: false,
            reached_return: None,
        };
        Ok(state)
    }

    /// Closes the log, draws the plots and sums the run up.
    pub(super) fn finish(
        self,
        start: u64,
        step: u64,
        chosen: &crate::nn::device::ChosenDevice,
    ) -> Result<TrainSummary> {
        let Self {
            run,
            log,
            best,
            last_ckpt,
            last_eval,
            ..
        } = self;
        drop(log);
        let plots = write_plots(&run)?;
        Ok(TrainSummary {
            run,
            start_step: start,
            step,
            device: format!("{} ({})", chosen.backend, chosen.reason),
            last_eval,
            best_score: best,
            checkpoint: last_ckpt,
            plots,
        })
    }
}

/// A run's curves: every number in its `metrics.jsonl` as series `<kind>_<metric>` against
/// the step (`train_critic_loss`, `eval_return_mean`, `episode_return`, …; `_std` columns
/// are left out), plus `reward_per_episode` (each logged episode's return against its
/// number, seed 001's plot) when the run logged episodes.
pub fn run_series(run: &Path) -> Result<BTreeMap<String, Vec<(f64, f64)>>> {
    let path = run.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let mut series: BTreeMap<String, Vec<(f64, f64)>> = Default::default();
    for line in text.lines() {
        let Ok(serde_json::Value::Object(m)) = serde_json::from_str::<serde_json::Value>(line)
        else {
            continue;
        };
        let Some(step) = m.get("step").and_then(|s| s.as_f64()) else {
            continue;
        };
        let kind = m
            .get("kind")
            .and_then(|k| k.as_str())
            .unwrap_or("train")
            .to_string();
        for (k, v) in &m {
            if k == "step"
                || k == "kind"
                || k == "episodes"
                || k == "elapsed_s"
                || k.ends_with("_std")
            {
                continue;
            }
            if let Some(x) = v.as_f64() {
                series
                    .entry(format!("{kind}_{k}"))
                    .or_default()
                    .push((step, x));
            }
        }
    }
    if let Some(returns) = series.get("episode_return") {
        let per_episode = returns
            .iter()
            .enumerate()
            .map(|(i, &(_, r))| ((i + 1) as f64, r))
            .collect();
        series.insert("reward_per_episode".into(), per_episode);
    }
    Ok(series)
}

/// What a [`run_series`] series is plotted against.
pub fn x_axis(series: &str) -> &'static str {
    if series == "reward_per_episode" {
        "episode"
    } else {
        "step"
    }
}

/// One PNG per series of [`run_series`] in `RUN/plots/`, plus `ranges.json` with the data
/// range behind each chart's ticks.
pub fn write_plots(run: &Path) -> Result<Vec<PathBuf>> {
    let series = run_series(run)?;
    let label = run
        .file_name()
        .map_or_else(String::new, |n| format!("{}: ", n.to_string_lossy()));
    let dir = run.join("plots");
    let mut out = Vec::new();
    let mut ranges = serde_json::Map::new();
    for (name, pts) in &series {
        let file = dir.join(format!("{name}.png"));
        let title = format!("{label}{name} vs {}", x_axis(name));
        if let Some(r) = crate::report::plot::save_line_chart(&title, pts, &file)? {
            ranges.insert(name.clone(), serde_json::to_value(r).expect("plain struct"));
            out.push(file);
        }
    }
    if !out.is_empty() {
        let text = serde_json::to_string_pretty(&serde_json::Value::Object(ranges)).expect("json");
        crate::files::write_atomic(&dir.join("ranges.json"), text.as_bytes())?;
    }
    Ok(out)
}

/// The member runs of a `--seeds` run folder (`seed-<s>/` with a checkpoint), by seed.
pub fn member_runs(run: &Path) -> Vec<(u64, PathBuf)> {
    let mut members: Vec<(u64, PathBuf)> = std::fs::read_dir(run)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| checkpoint::checkpoint_dir(&e.path()).is_some())
        .filter_map(|e| {
            let seed = e
                .file_name()
                .to_str()?
                .strip_prefix("seed-")?
                .parse()
                .ok()?;
            Some((seed, e.path()))
        })
        .collect();
    members.sort();
    members
}

/// `subgoal eval` on a `--seeds` run folder: every member on its own seed's episodes (as
/// [`eval_run`] evaluates it alone), with the mean ± std over seeds.
pub fn eval_seeds(
    run: &Path,
    saved: checkpoint::Saved,
    episodes: Option<usize>,
    device: Option<DeviceChoice>,
) -> Result<crate::eval::SeedsReport> {
    let members = member_runs(run);
    if members.is_empty() {
        return Err(run_err(
            run,
            "no seed-<s>/ member runs with a checkpoint here",
            "pass the --out folder of `subgoal train --seeds`, or evaluate one run with eval",
        ));
    }
    let reports = members
        .into_iter()
        .map(|(seed, dir)| Ok((seed, eval_saved(&dir, saved, episodes, device)?)))
        .collect::<Result<Vec<_>>>()?;
    Ok(crate::eval::SeedsReport::new(reports))
}

/// `subgoal eval`: loads `RUN/checkpoint` and `RUN/config.toml`, evaluates over `episodes`
/// (default: the config's `eval_episodes`).
pub fn eval_run(
    run: &Path,
    episodes: Option<usize>,
    device: Option<DeviceChoice>,
) -> Result<EvalReport> {
    eval_saved(run, checkpoint::Saved::Last, episodes, device)
}

/// [`eval_run`] of the run's `saved` agent: its last checkpoint, or its best (`--best`).
pub fn eval_saved(
    run: &Path,
    saved: checkpoint::Saved,
    episodes: Option<usize>,
    device: Option<DeviceChoice>,
) -> Result<EvalReport> {
    eval_saved_traced(run, saved, episodes, device).map(|(report, _)| report)
}

/// [`eval_saved`] with each episode's trace (`subgoal eval --paths`); online runs evaluate
/// through their own learner and give no traces (an empty list).
pub fn eval_saved_traced(
    run: &Path,
    saved: checkpoint::Saved,
    episodes: Option<usize>,
    device: Option<DeviceChoice>,
) -> Result<(EvalReport, Vec<crate::eval::EpisodeTrace>)> {
    let found = match saved {
        // A damaged checkpoint is said, naming the file, rather than taken for none.
        checkpoint::Saved::Last => checkpoint::usable_dir(run)?,
        checkpoint::Saved::Best => saved.dir(run),
    };
    let dir = found.ok_or_else(|| {
        let members = member_runs(run);
        match members.first() {
            _ if saved == checkpoint::Saved::Best && checkpoint::checkpoint_dir(run).is_some() => {
                run_err(
                    run,
                    "no best/ agent in this run folder (it trained with `keep_best = false`, \
                     or before best agents were kept, or has not evaluated yet)",
                    "evaluate its last checkpoint: subgoal eval --run RUN without --best",
                )
            }
            Some((_, first)) => run_err(
                run,
                format!("this is a --seeds run with {} member runs", members.len()),
                format!(
                    "evaluate them all with `subgoal eval --run {}` (eval_seeds), or one: --run {}",
                    run.display(),
                    first.display()
                ),
            ),
            None => run_err(
                run,
                "no checkpoint in this run folder",
                "train it first (subgoal train --out RUN)",
            ),
        }
    })?;
    let cfg = ExperimentConfig::load(&run.join("config.toml"))?;
    let chosen = resolve_device(device.unwrap_or(cfg.train.device))?;
    let n = episodes.unwrap_or(cfg.train.eval_episodes);
    if n == 0 {
        return Err(run_err(
            run,
            "--episodes 0",
            "evaluate at least one episode",
        ));
    }
    if cfg.online.is_some() {
        return super::online::eval_online_run(&dir, &cfg, n, &chosen.device)
            .map(|r| (r, Vec::new()));
    }
    let agent = registry::load_checkpoint(&dir, &chosen.device)?;
    crate::eval::evaluate_traced(
        agent.as_ref(),
        &cfg.env.name,
        n,
        cfg.train.eval_threads,
        eval_seed(cfg.train.seed),
    )
}

/// `subgoal eval --video`: frames of `episodes` episodes of `run`'s `saved` agent played side
/// by side ([`crate::eval::record_episodes`], the evaluation's own episode stream), one every
/// `every` steps. Online runs act through their learners and are not filmed here.
pub fn record_saved(
    run: &Path,
    saved: checkpoint::Saved,
    episodes: usize,
    size: (usize, usize),
    every: usize,
) -> Result<(Vec<Vec<u8>>, usize, usize)> {
    let cfg = ExperimentConfig::load(&run.join("config.toml"))?;
    if cfg.online.is_some() {
        return Err(run_err(
            run,
            "--video films offline runs; this one trained online (TD3, HIRO or the ant reacher)",
            "film an offline run, or evaluate this one without --video",
        ));
    }
    let dir = match saved {
        checkpoint::Saved::Last => checkpoint::usable_dir(run)?,
        checkpoint::Saved::Best => saved.dir(run),
    }
    .ok_or_else(|| run_err(run, "no checkpoint in this run folder", "train it first"))?;
    let device = crate::nn::device::ChosenDevice::cpu("--video acts on the CPU").device;
    let agent = registry::load_checkpoint(&dir, &device)?;
    let (frames, width) = crate::eval::record_episodes(
        agent.as_ref(),
        &cfg.env.name,
        episodes,
        eval_seed(cfg.train.seed),
        size,
        every,
    )?;
    Ok((frames, width, size.1))
}
