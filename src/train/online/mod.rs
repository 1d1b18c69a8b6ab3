//! The online training loop behind `subgoal train` for configs with an `[online]` section:
//! TD3 alone, or HIRO (`agents::hiro`), learning from its own rollouts.
//!
//! ```toml
//! [env]
//! name = "inverted-pendulum"
//!
//! [online]
//! algorithm = "hiro"     # td3 | hiro
//! warmup = 10000         # env steps of uniformly random actions before the policy acts
//! envs = 1               # env copies stepped together (host threads: `threads`)
//! [online.hiro]          # agents::hiro::HiroConfig (levels in [online.hiro.low/high])
//! goal_bounds = [1.0]
//!
//! [train]
//! steps = 200000         # env steps in all (all copies together)
//! ```
//!
//! Per iteration: every copy acts (random during warm-up, else the policy plus its
//! exploration noise), the copies step in parallel on host threads ([`VecEnv`], auto-reset),
//! the transitions go into the replay buffer(s), and once `warmup` env steps are done,
//! `updates_per_step` gradient updates follow per env step. `train.batch_size`,
//! `train.log_every`, `train.eval_every` and `train.checkpoint_every` count in env steps;
//! `train.normalize_obs` does not apply (there is no dataset to take statistics from: inputs
//! are raw, as in the TD3 and HIRO reference code). One seed (`train.seed`) drives the
//! agents, the replay sampling, the random warm-up actions and the rollout resets.
//!
//! `metrics.jsonl` gets one `episode` line per finished training episode (its return, length
//! and, in goal envs, final success), `train` lines with the last update's metrics and the
//! throughput, and `eval` lines (deterministic policy, fixed episodes; success = the final
//! state is a success, HIRO's Ant Maze criterion). At the end: a checkpoint
//! (`RUN/checkpoint/`, the agent plus `train_state.json`), the training-curve PNGs of every
//! series and `plots/reward_per_episode.png` (return against episode number, seed 001's plot).
//! Every checkpoint also holds the replay buffer(s) (HIRO's with its c-step segments), so
//! `train --resume` continues an online run from its last checkpoint with the agent, its
//! optimizer moments and the experience it had; their chunks that did not change since the
//! checkpoint before are hard-linked from it, not written again (`data::columns`), so a
//! checkpoint costs the rows added since the last one (`timing.json`: `checkpoint_s`,
//! `checkpoint_written_bytes`, `checkpoint_reused_bytes`). A recording (`record_dataset`) is saved
//! into each checkpoint too (`checkpoint/replay.hdf5`, atomically with it; `RUN/replay.hdf5`
//! is a hard link to the last one), so it goes on from exactly the checkpoint's step. A run
//! that ended at its `stop_at_return` resumes as done.
//!
//! A resume is exact: a run stopped and resumed writes the metrics, weights and recording
//! of a run never stopped, bit for bit. Each checkpoint holds, besides the agent and the
//! buffers, the env copies mid-episode (`rollout.json`: MuJoCo's integration state, step
//! counters, goals, the episodes' returns so far) and every random stream where it stood
//! (`learner.json`, the buffers' headers, `agent.json`'s acting stream; HIRO's open segments
//! and goals). A checkpoint written before those were kept, or a resume with another number
//! of env copies (`envs`), continues reproducibly but not exactly: the copies start fresh
//! episodes (their resets reseeded by the step), and the streams the checkpoint did not keep
//! are reseeded from the run seed and the step; the ones it kept go on. One more limit: the
//! metrics of updates since the last `train` line are not kept, so after a resume from a
//! scheduled checkpoint between two log steps, a part updated more rarely than every step
//! (HIRO's high level) can be missing from the first line.

use super::checkpoint::{TRAIN_STATE_FORMAT, TrainState};
use super::config::ExperimentConfig;
use super::goal_reacher::{self, GoalTd3Learner, ReacherPolicy};
use super::lockstep::LockstepSeat;
use super::runner::{MetricsLog, TrainOptions, TrainSummary, eval_line, headline, write_plots};
use crate::agents::hiro::{ActMode, Hiro, HiroConfig, HiroRollout, Level};
use crate::agents::td3::{Td3, Td3Config};
use crate::agents::{Agent, AgentDims, Batch, MetricValues, Metrics};
use crate::data::collect::TrajectoryRecorder;
use crate::data::columns::WriteStats;
use crate::data::replay::{ReplayBuffer, Transition};
use crate::env::ant_reacher;
use crate::env::vector::VecEnvState;
use crate::env::vector::{VecEnv, episode_seed};
use crate::error::{Error, Result};
use crate::eval::{EvalReport, to_env_actions};
use crate::nn::device::resolve_device;
use crate::nn::normalizer::InputNormalizer;
use crate::rng::StreamRng;
use burn::tensor::Device;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

mod section;
pub use section::{OnlineAlgorithm, OnlineSection};

mod learners;
use learners::*;
pub use learners::{
    HiroLearner, OnlineLearner, RolloutPolicy, Td3Learner, build_learner, next_observations,
};
pub(super) use learners::{random_actions, read_json_if_present, replay_update, write_json};

/// The learner of a resumed run: the agent of checkpoint `dir` with the replay buffer(s) it
/// saved, checked against the env's dims, its optimizer moments, and the config's buffer
/// sizes. Errors name the file at fault and what to do.
#[allow(clippy::too_many_arguments)]
fn resume_learner(
    run: &Path,
    online: &OnlineSection,
    dir: &Path,
    state: &TrainState,
    (obs_dim, act_dim): (usize, usize),
    chosen: &crate::nn::device::ChosenDevice,
    episodes: bool,
    seat: Option<&LockstepSeat>,
) -> Result<Box<dyn OnlineLearner>> {
    let device = &chosen.device;
    let (mut learner, saved, agent_dirs): (Box<dyn OnlineLearner>, (usize, usize), Vec<PathBuf>) =
        match online.algorithm {
            OnlineAlgorithm::Td3 => {
                let agent = Td3::from_checkpoint(dir, device)?;
                // A run that started from another's agent (`init_from`) has that agent's
                // hyperparameters, not its own section's.
                let want = Td3Config {
                    seed: state.seed,
                    ..online.td3.clone()
                };
                if online.init_from.is_none() && agent.config() != &want {
                    return Err(edited_section(run, dir, "td3", "agent.json"));
                }
                let saved = (agent.dims().obs_dim, agent.dims().act_dim);
                let learner = Td3Learner::with_agent(
                    seated(agent, seat, 0)?,
                    online.buffer_size,
                    state.seed,
                )?;
                (Box::new(learner), saved, vec![dir.to_path_buf()])
            }
            OnlineAlgorithm::GoalTd3 => {
                let agent = Td3::from_checkpoint(dir, device)?;
                let want = Td3Config {
                    seed: state.seed,
                    ..online.td3.clone()
                };
                if agent.config() != &want {
                    return Err(edited_section(run, dir, "td3", "agent.json"));
                }
                goal_reacher::check_dims(&agent)?;
                // The agent sees policy inputs; the env's observations are what it checks.
                let saved = (ant_reacher::OBS_DIM, agent.dims().act_dim);
                let learner = GoalTd3Learner::new(
                    seated(agent, seat, 0)?,
                    online.hindsight.clone(),
                    online.buffer_size,
                    reacher_dt()?,
                    state.seed,
                )?;
                (Box::new(learner), saved, vec![dir.to_path_buf()])
            }
            OnlineAlgorithm::Hiro => {
                let agent = Hiro::from_checkpoint_seated(dir, device, &mut seat_levels(seat))?;
                let want = HiroConfig {
                    seed: state.seed,
                    ..online.hiro.clone()
                };
                if agent.config() != &want {
                    return Err(edited_section(run, dir, "hiro", "hiro.json"));
                }
                let saved = (agent.obs_dim(), agent.act_dim());
                let dirs = vec![dir.join("low"), dir.join("high")];
                (Box::new(HiroLearner::new(agent)), saved, dirs)
            }
        };
    if saved != (obs_dim, act_dim) {
        return Err(Error::Resume {
            path: dir.to_path_buf(),
            key: "dims".into(),
            message: format!(
                "the checkpoint's agent has (obs, act) dims {saved:?}, the run's env needs \
                 ({obs_dim}, {act_dim})"
            ),
            fix: format!(
                "restore the env name in {} to the one the run trained on",
                run.join("config.toml").display()
            ),
        });
    }
    if let Some(missing) = learner
        .replay_files()
        .iter()
        .map(|f| dir.join(f))
        .find(|p| !p.exists())
    {
        return Err(Error::Resume {
            path: missing,
            key: "replay".into(),
            message: "the checkpoint has no replay buffer (it predates online resumes, or the \
                      file was removed), and a resume without its experience would not \
                      continue the run"
                .into(),
            fix: match online.algorithm {
                OnlineAlgorithm::Td3 => format!(
                    "start a new run (its `[online] init_from = {:?}` continues this agent)",
                    run.display().to_string()
                ),
                OnlineAlgorithm::Hiro | OnlineAlgorithm::GoalTd3 => "start a new run".into(),
            },
        });
    }
    if state.optimizer_state {
        for agent_dir in &agent_dirs {
            super::checkpoint::check_moments(agent_dir, run)?;
        }
    }
    learner.restore(dir, episode_seed(state.seed, 14, state.step), episodes)?;
    Ok(learner)
}

/// A resume whose `[online.<section>]` in the run's config.toml differs from what the
/// checkpoint trained with (which a resume would otherwise use silently).
fn edited_section(run: &Path, dir: &Path, section: &str, file: &str) -> Error {
    Error::Resume {
        path: run.join("config.toml"),
        key: format!("online.{section}"),
        message: format!(
            "[online.{section}] differs from the settings the checkpoint trained with ({})",
            dir.join(file).display()
        ),
        fix: format!(
            "restore [online.{section}] in {} (a resume keeps the agent's settings; start a \
             new run to change them)",
            run.join("config.toml").display()
        ),
    }
}

/// Whether a resume from checkpoint `dir` (with its run's config unchanged) continues the
/// run exactly: the checkpoint holds the env copies mid-episode and the learner's state in
/// flight.
pub fn resumes_exactly(dir: &Path) -> bool {
    ONLINE_FILES.iter().all(|f| dir.join(f).exists())
}

/// The env copies and episodes in flight that a resume from checkpoint `dir` continues:
/// `None` for a checkpoint written before they were kept, or one of another number of env
/// copies than the config's `copies` (said on stderr: those copies start fresh episodes).
fn continued_rollout(dir: &Path, copies: usize, quiet: bool) -> Result<Option<RolloutState>> {
    let path = dir.join(ROLLOUT_FILE);
    let Some(saved) = read_json_if_present::<RolloutState>(&path)? else {
        return Ok(None);
    };
    let (n, counts) = (saved.envs.envs.len(), saved.episodes.lengths.len());
    if n != counts || saved.episodes.returns.len() != n {
        return Err(Error::Checkpoint {
            path,
            key: "episodes".into(),
            message: format!("{n} env copies but {counts} episodes in flight"),
        });
    }
    if n != copies {
        if !quiet {
            eprintln!(
                "[train] the checkpoint has {n} env copies and the config {copies}: the copies \
                 start fresh episodes (a resume continues them exactly only with the same \
                 `envs`)"
            );
        }
        return Ok(None);
    }
    Ok(Some(saved))
}

/// A resumed run's recording: the checkpoint's `replay.hdf5` (saved with it), or for a
/// checkpoint written before recordings went into checkpoints, the run folder's, which must
/// then hold the checkpoint's `step` transitions. `open`: the lengths of the copies'
/// episodes in flight, which the recording's snapshot closed and the resume reopens (`None`
/// where the copies start fresh episodes).
fn resume_recording(
    run: &Path,
    dir: &Path,
    step: u64,
    copies: usize,
    open: Option<&[usize]>,
) -> Result<TrajectoryRecorder> {
    let path = &[dir.join(RECORDING), run.join(RECORDING)]
        .into_iter()
        .find(|p| p.exists())
        .unwrap_or_else(|| dir.join(RECORDING));
    let fix = format!(
        "set `record_dataset = false` under [online] in {} to resume without recording (the \
         recording so far stays where it is)",
        run.join("config.toml").display()
    );
    if !path.exists() {
        return Err(Error::Resume {
            path: path.to_path_buf(),
            key: "record_dataset".into(),
            message: "the run records its experience, but the recording is missing".into(),
            fix,
        });
    }
    let recorded = crate::data::d4rl::load(path)?;
    if recorded.len() as u64 != step {
        return Err(Error::Resume {
            path: path.to_path_buf(),
            key: "record_dataset".into(),
            message: format!(
                "the recording holds {} transitions, the checkpoint is at env step {step} \
                 (the run stopped between writing the two)",
                recorded.len()
            ),
            fix,
        });
    }
    TrajectoryRecorder::resume(recorded, copies, open)
}

/// Runs `episodes` episodes (one per env copy) with `policy`; success is the final state's.
pub fn evaluate_policy(
    policy: &mut dyn RolloutPolicy,
    env: &str,
    episodes: usize,
    threads: usize,
    seed: u64,
) -> Result<EvalReport> {
    let mut venv = VecEnv::new(env, episodes.max(1), threads, seed)?;
    let n = venv.len();
    let spec = venv.envs()[0].spec().clone();
    let mut returns = vec![0.0f64; n];
    let mut lengths = vec![0usize; n];
    let mut success = vec![false; n];
    let mut done = vec![false; n];
    for _ in 0..spec.max_episode_steps + 1 {
        if done.iter().all(|&d| d) {
            break;
        }
        let obs = venv.obs.clone();
        let mut actions = policy.act(&obs)?;
        to_env_actions(&spec, &mut actions);
        venv.step(&actions)?;
        policy.after_step(&obs, &venv);
        for i in 0..n {
            if done[i] {
                continue;
            }
            let out = venv.outcomes[i];
            returns[i] += out.reward as f64;
            lengths[i] += 1;
            success[i] = out.success == Some(true);
            done[i] = venv.done(i);
        }
    }
    Ok(EvalReport::from_episodes(
        &spec, returns, &success, &lengths,
    ))
}

/// Where an online run's time went.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct OnlineTiming {
    /// Acting (policy forwards) and env stepping, and storing transitions.
    pub rollout: Duration,
    /// Gradient updates (including HIRO's correction and metric readbacks).
    pub update: Duration,
    /// Evaluation episodes.
    pub eval: Duration,
    /// Writing checkpoints.
    pub checkpoint: Duration,
    /// What the checkpoints' replay files wrote, and took over from the checkpoint before.
    pub checkpoint_bytes: WriteStats,
    pub env_steps: u64,
    pub updates: u64,
}

/// The latest update metrics of each part (prefix), kept until read.
pub type LatestMetrics = Vec<(&'static str, Metrics)>;

/// The return and length so far of every copy's episode in flight.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Episodes {
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
}

impl Episodes {
    /// `copies` episodes at their start.
    pub fn new(copies: usize) -> Self {
        Self {
            returns: vec![0.0; copies],
            lengths: vec![0; copies],
        }
    }
}

/// A checkpoint's `rollout.json`: the env copies and their episodes in flight.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RolloutState {
    envs: VecEnvState,
    episodes: Episodes,
}

/// What [`run_steps`] hands its `on_tick` after every iteration.
pub struct Tick<'a> {
    pub learner: &'a mut dyn OnlineLearner,
    /// Env steps so far.
    pub step: u64,
    /// The latest metrics of each part, which the tick may drain.
    pub latest: &'a mut LatestMetrics,
    pub recording: Option<&'a TrajectoryRecorder>,
    pub venv: &'a VecEnv,
    pub episodes: &'a Episodes,
}

/// Steps `learner` through `steps` env steps of `venv` (warm-up, rollouts, updates), from
/// the copies' `episodes` in flight, calling `on_episode(env_step, return, length, success)`
/// per finished episode and `on_tick` after every iteration ([`Tick`]); `on_tick` returning
/// false ends the run there. `recorder` keeps every transition (env actions) for a dataset.
/// What the CLI loop and the bench share.
#[allow(clippy::too_many_arguments)]
pub fn run_steps(
    learner: &mut dyn OnlineLearner,
    venv: &mut VecEnv,
    episodes: &mut Episodes,
    online: &OnlineSection,
    batch_size: usize,
    start: u64,
    steps: u64,
    timing: &mut OnlineTiming,
    mut recorder: Option<&mut TrajectoryRecorder>,
    mut on_tick: impl FnMut(Tick<'_>) -> Result<bool>,
    mut on_episode: impl FnMut(u64, f64, usize, Option<bool>) -> Result<()>,
) -> Result<u64> {
    let n = venv.len();
    if episodes.returns.len() != n || episodes.lengths.len() != n {
        return Err(Error::VecEnv(format!(
            "{} episodes in flight for {n} env copies",
            episodes.returns.len()
        )));
    }
    let mut step = start;
    let mut latest: LatestMetrics = Vec::new();
    let spec = venv.envs()[0].spec().clone();
    while step < steps {
        let t0 = Instant::now();
        let obs = venv.obs.clone();
        // A run that starts from a trained agent collects its warm-up with that agent: random
        // actions would fill the fresh buffer with data unlike the policy's and drag it down.
        let random = step < online.warmup && online.init_from.is_none();
        let actions = learner.act(&obs, random)?;
        let mut env_actions = actions.clone();
        to_env_actions(&spec, &mut env_actions);
        venv.step(&env_actions)?;
        learner.observe(&obs, &actions, venv)?;
        if let Some(r) = recorder.as_deref_mut() {
            let (o, a) = (venv.obs_dim(), venv.act_dim());
            let next = next_observations(venv);
            for i in 0..n {
                r.push(
                    i,
                    &obs[i * o..(i + 1) * o],
                    &env_actions[i * a..(i + 1) * a],
                    &next[i * o..(i + 1) * o],
                    venv.outcomes[i],
                );
            }
        }
        step += n as u64;
        let Episodes { returns, lengths } = &mut *episodes;
        for i in 0..n {
            let out = venv.outcomes[i];
            returns[i] += out.reward as f64;
            lengths[i] += 1;
            if venv.done(i) {
                on_episode(step, returns[i], lengths[i], out.success)?;
                (returns[i], lengths[i]) = (0.0, 0);
            }
        }
        let t1 = Instant::now();
        timing.rollout += t1 - t0;
        if step >= online.warmup {
            for _ in 0..n * online.updates_per_step {
                let parts = learner.update(batch_size)?;
                if !parts.is_empty() {
                    timing.updates += 1;
                }
                for (prefix, m) in parts {
                    latest.retain(|(p, _)| *p != prefix);
                    latest.push((prefix, m));
                }
            }
        }
        timing.update += t1.elapsed();
        timing.env_steps = step;
        let tick = Tick {
            learner: &mut *learner,
            step,
            latest: &mut latest,
            recording: recorder.as_deref(),
            venv,
            episodes,
        };
        if !on_tick(tick)? {
            break;
        }
    }
    Ok(step)
}

fn check_finite(values: &MetricValues, step: u64, ckpt: &Option<PathBuf>) -> Result<()> {
    if let Some((name, v)) = values.0.iter().find(|(_, v)| !v.is_finite()) {
        return Err(Error::NonFinite {
            metric: name.to_string(),
            step,
            value: *v,
            checkpoint: ckpt.clone(),
        });
    }
    Ok(())
}

/// A recording's file, in each checkpoint and (the last checkpoint's) in the run folder.
const RECORDING: &str = "replay.hdf5";

/// Saves `learner` as `RUN/checkpoint/` with `train_state.json`, atomically, with the env
/// copies and episodes in flight (`rollout`) and the recording so far (`recorded`: the
/// dataset and its origin) inside it, then publishes that recording as `RUN/replay.hdf5`.
fn save_checkpoint(
    run: &Path,
    learner: &dyn OnlineLearner,
    state: &TrainState,
    rollout: &RolloutState,
    recorded: Option<(&crate::data::Dataset, &str)>,
) -> Result<(PathBuf, WriteStats)> {
    if let Some((name, v)) = learner
        .param_norms()
        .into_iter()
        .find(|(_, v)| !v.is_finite())
    {
        return Err(Error::NonFinite {
            metric: format!("‖{name}‖ (parameter norm)"),
            step: state.step,
            value: v,
            checkpoint: None,
        });
    }
    // The checkpoint this one replaces: the replay chunks it shares with it are linked.
    let previous = super::checkpoint::checkpoint_dir(run);
    let mut stats = WriteStats::default();
    let dir = super::checkpoint::save_with(
        run,
        |dir| {
            stats = learner.save(dir, previous.as_deref())?;
            write_json(&dir.join(ROLLOUT_FILE), rollout)?;
            match recorded {
                Some((ds, origin)) => crate::data::d4rl::save(&dir.join(RECORDING), ds, origin),
                None => Ok(()),
            }
        },
        state,
    )?;
    if recorded.is_some() {
        crate::files::publish(&dir.join(RECORDING), &run.join(RECORDING))?;
    }
    Ok((dir, stats))
}

/// `subgoal train` for a config with `[online]`; see the module docs. `resume`: the run's
/// checkpoint folder and train state, on `--resume`.
pub fn train_online(
    opts: &TrainOptions,
    cfg: ExperimentConfig,
    resume: Option<(PathBuf, TrainState)>,
) -> Result<TrainSummary> {
    let run = opts.out.clone();
    let online = cfg.online.clone().expect("dispatched on [online]");
    if resume.is_none()
        && let Some(dir) = super::checkpoint::checkpoint_dir(&run)
    {
        return Err(super::checkpoint::refuse_existing(&run, &dir));
    }
    let t = cfg.train.clone();
    let start = resume.as_ref().map_or(0, |(_, s)| s.step);
    // A run that ended at its `stop_at_return` has nothing to train: its checkpoint is the
    // policy at that level, which training on would replace.
    if let Some((dir, state)) = &resume
        && let (Some(got), Some(target)) = (state.reached_return, online.stop_at_return)
        && got >= target
    {
        if !opts.quiet {
            eprintln!(
                "[train] {} reached stop_at_return = {target} at step {start} (mean return \
                 {got:.1}); nothing to train (remove stop_at_return from its config.toml to \
                 train on)",
                run.display()
            );
        }
        return Ok(super::runner::already_done(&run, dir, state, true));
    }
    // A checkpoint that recorded its in-flight files must have them: without one the resume
    // would depart from the unstopped run silently.
    if let Some((dir, state)) = &resume
        && state.online_files
    {
        super::checkpoint::check_online_files(dir, &run, &ONLINE_FILES)?;
    }
    // The device first: a run that cannot start leaves no folder behind. Nothing in the run
    // is (re)written until the env copies, the learner and a resume's recording are in hand.
    let chosen = resolve_device(t.device)?;
    // Beside other members' bars the line would cut into them; each bar names the backend.
    super::runner::say_device(&chosen, opts.quiet || opts.progress.is_some());
    // A resume continues the copies' episodes where the checkpoint saved them; one that
    // cannot (an older checkpoint, another number of copies) starts fresh episodes, reseeded
    // by the step so that they are not the first ones again.
    let rollout = match &resume {
        Some((dir, _)) => continued_rollout(dir, online.envs, opts.quiet)?,
        None => None,
    };
    let venv_seed = match (&resume, &rollout) {
        (Some(_), None) => episode_seed(t.seed, 13, start),
        _ => episode_seed(t.seed, 13, 0),
    };
    let mut venv = VecEnv::new(&cfg.env.name, online.envs, online.threads, venv_seed)?;
    let mut episodes = Episodes::new(venv.len());
    if let (Some((dir, _)), Some(saved)) = (&resume, &rollout) {
        venv.restore_state(&saved.envs).map_err(|e| Error::Resume {
            path: dir.join(ROLLOUT_FILE),
            key: "envs".into(),
            message: e.to_string(),
            fix: format!(
                "restore the env in {} to the one the run trained on",
                run.join("config.toml").display()
            ),
        })?;
        episodes = saved.episodes.clone();
    }
    let dims = (venv.obs_dim(), venv.act_dim());
    let continues = rollout.is_some();
    let mut learner = match &resume {
        None => build_learner(
            &online,
            dims.0,
            dims.1,
            t.seed,
            &chosen.device,
            opts.lockstep.as_ref(),
        )?,
        Some((dir, state)) => resume_learner(
            &run,
            &online,
            dir,
            state,
            dims,
            &chosen,
            continues,
            opts.lockstep.as_ref(),
        )?,
    };
    let open = continues.then_some(episodes.lengths.as_slice());
    let mut recorder = match (online.record_dataset, &resume) {
        (false, _) => None,
        (true, None) => Some(TrajectoryRecorder::new(venv.len(), dims.0, dims.1)),
        (true, Some((dir, _))) => Some(resume_recording(&run, dir, start, venv.len(), open)?),
    };
    std::fs::create_dir_all(&run).map_err(|source| Error::Io {
        path: run.clone(),
        source,
    })?;
    crate::files::write_atomic(&run.join("config.toml"), cfg.resolved_toml()?.as_bytes())?;
    let metrics_path = run.join("metrics.jsonl");
    if resume.is_some() {
        super::runner::truncate_metrics(&metrics_path, start)?;
    } else {
        let _ = std::fs::remove_file(&metrics_path);
    }
    let kept = super::checkpoint::prior_best(&run, resume.is_some())?;
    let log = std::cell::RefCell::new(MetricsLog::open(
        &metrics_path,
        &chosen.describe(),
        resume.is_some().then_some(start),
    )?);
    let bar = if opts.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        let bar = crate::progress::new_bar(t.steps);
        bar.set_position(start);
        match &opts.progress {
            Some(group) => group.add(bar),
            None => bar,
        }
    };
    bar.set_style(crate::progress::bar_style("env steps"));
    let name = online.algorithm.name();
    // Side by side with other members' bars, each says whose it is.
    let whose = match (&opts.progress, run.file_name()) {
        (Some(_), Some(folder)) => format!("{}: ", folder.to_string_lossy()),
        _ => String::new(),
    };
    bar.set_message(format!("{whose}{name} online on {}", chosen.backend));
    // Returns of the episodes so far, for the progress bar's running mean.
    let finished = std::cell::RefCell::new(Vec::<f64>::new());
    let mut timing = OnlineTiming::default();
    let mut best = super::checkpoint::better_best(resume.as_ref().map(|(_, s)| s), kept);
    let mut last_eval: Option<EvalReport> = None;
    let mut last_ckpt: Option<PathBuf> = None;
    let every = |x: u64| x.max(1);
    // The first log / eval / checkpoint past `start` (all at their own cadence from 0).
    let after = |x: u64| {
        let mut next = x;
        while next <= start {
            next += every(x);
        }
        next
    };
    let (mut next_log, mut next_eval, mut next_ckpt) = (
        after(t.log_every),
        after(t.eval_every),
        after(t.checkpoint_every),
    );
    let mut window = (Instant::now(), start);
    let stop = opts.stop_after.map_or(t.steps, |s| s.min(t.steps));
    let mut eval_time = Duration::ZERO;
    let (mut ckpt_time, mut ckpt_bytes) = (Duration::ZERO, WriteStats::default());
    let mut reached = false;
    let origin = format!(
        "subgoal train {} ({name} online, seed {})",
        cfg.env.name, t.seed
    );
    let final_step = {
        let on_episode = |step: u64, ret: f64, len: usize, success: Option<bool>| {
            finished.borrow_mut().push(ret);
            let mut line = serde_json::json!({
                "step": step, "kind": "episode", "return": ret, "length": len,
            });
            if let Some(s) = success {
                line["success"] = serde_json::json!(s);
            }
            log.borrow_mut().write(&line)
        };
        let on_tick = |tick: Tick<'_>| {
            let Tick {
                learner,
                step,
                latest,
                recording,
                venv,
                episodes,
            } = tick;
            let last = step >= stop;
            // Ctrl-C / SIGTERM: log and checkpoint this step (the recording too), skip the
            // evaluation, stop.
            let interrupted = match &opts.lockstep {
                // Lockstep members agree on it, so that all stop at the same step.
                Some(seat) => seat.interrupted()?,
                None => crate::interrupt::requested(),
            };
            if step >= next_log || last || interrupted {
                if !latest.is_empty() {
                    let (t0, s0) = window;
                    let mut line = serde_json::Map::new();
                    line.insert("step".into(), step.into());
                    line.insert("kind".into(), "train".into());
                    for (prefix, m) in latest.drain(..) {
                        let values = m.read()?;
                        check_finite(&values, step, &last_ckpt)?;
                        for (k, v) in &values.0 {
                            line.insert(format!("{prefix}{k}"), serde_json::json!(*v));
                        }
                    }
                    for (k, v) in learner.extra_metrics() {
                        line.insert(k.into(), serde_json::json!(v));
                    }
                    line.insert(
                        "env_steps_per_s".into(),
                        serde_json::json!(
                            (step - s0) as f64 / t0.elapsed().as_secs_f64().max(1e-9)
                        ),
                    );
                    log.borrow_mut().write(&serde_json::Value::Object(line))?;
                    window = (Instant::now(), step);
                }
                let eps = finished.borrow();
                let recent = &eps[eps.len().saturating_sub(10)..];
                if !recent.is_empty() {
                    bar.set_message(format!(
                        "{whose}{name} return(last {}) {:.1}",
                        recent.len(),
                        recent.iter().sum::<f64>() / recent.len() as f64
                    ));
                }
                while next_log <= step {
                    next_log += every(t.log_every);
                }
            }
            if (t.eval_every > 0 && step >= next_eval) || last {
                let e0 = Instant::now();
                let mut policy = learner.policy(t.eval_episodes);
                let r = evaluate_policy(
                    policy.as_mut(),
                    &cfg.env.name,
                    t.eval_episodes,
                    t.eval_threads,
                    super::runner::eval_seed(t.seed),
                )?;
                drop(policy);
                log.borrow_mut().write(&eval_line(step, &r))?;
                let h = headline(&r);
                if best.is_none_or(|(b, _)| h > b) {
                    best = Some((h, step));
                    if t.keep_best {
                        let state = super::checkpoint::BestState { step, score: h };
                        super::checkpoint::save_best(&run, |dir| learner.save_policy(dir), &state)?;
                    }
                }
                reached = online
                    .stop_at_return
                    .is_some_and(|target| r.return_mean >= target);
                last_eval = Some(r);
                while t.eval_every > 0 && next_eval <= step {
                    next_eval += t.eval_every;
                }
                eval_time += e0.elapsed();
            }
            if step >= next_ckpt || last || reached || interrupted {
                let state = TrainState {
                    format: TRAIN_STATE_FORMAT,
                    step,
                    seed: t.seed,
                    best_score: best.map(|b| b.0),
                    best_step: best.map(|b| b.1),
                    optimizer_state: true,
                    online_files: true,
                    reached_return: last_eval
                        .as_ref()
                        .map(|r| r.return_mean)
                        .filter(|_| reached),
                };
                // The recording so far goes into each checkpoint (atomically with it), so a
                // run that is stopped keeps its data up to there and resumes with it.
                let snapshot = recording.map(|r| r.snapshot(&origin)).transpose()?;
                let recorded = snapshot.as_ref().map(|ds| (ds, origin.as_str()));
                let rollout = RolloutState {
                    envs: venv.save_state(),
                    episodes: episodes.clone(),
                };
                let c0 = Instant::now();
                let (dir, bytes) = save_checkpoint(&run, &*learner, &state, &rollout, recorded)?;
                ckpt_time += c0.elapsed();
                ckpt_bytes += bytes;
                last_ckpt = Some(dir);
                while next_ckpt <= step {
                    next_ckpt += every(t.checkpoint_every);
                }
            }
            bar.set_position(step.min(t.steps));
            Ok(!reached && !interrupted)
        };
        run_steps(
            learner.as_mut(),
            &mut venv,
            &mut episodes,
            &online,
            t.batch_size,
            start,
            stop,
            &mut timing,
            recorder.as_mut(),
            on_tick,
            on_episode,
        )?
    };
    // The last tick checkpointed the whole recording (its snapshot closes the open episodes
    // as `finish` does) and published it as RUN/replay.hdf5.
    if let Some(r) = recorder
        && !opts.quiet
    {
        eprintln!(
            "[train] wrote {} transitions to {}",
            r.len(),
            run.join(RECORDING).display()
        );
    }
    timing.eval = eval_time;
    (timing.checkpoint, timing.checkpoint_bytes) = (ckpt_time, ckpt_bytes);
    bar.finish_and_clear();
    // Where the time went (rollout vs updates vs evaluation), beside the metrics.
    let mut timing_json = serde_json::json!({
        // This invocation's: a resumed run's times cover its env steps since `start_step`.
        "start_step": start,
        "end_step": timing.env_steps,
        "env_steps": timing.env_steps - start,
        "updates": timing.updates,
        "rollout_s": timing.rollout.as_secs_f64(),
        "update_s": timing.update.as_secs_f64(),
        "eval_s": timing.eval.as_secs_f64(),
        // The replay files' bytes the checkpoints wrote, and linked unchanged from the one
        // before (`data::columns`): an online checkpoint writes its new rows, not its buffer.
        "checkpoint_s": timing.checkpoint.as_secs_f64(),
        "checkpoint_written_bytes": timing.checkpoint_bytes.written,
        "checkpoint_reused_bytes": timing.checkpoint_bytes.reused,
    });
    // A member that trained in lockstep: how many members its agent's batched model held.
    if let Some(members) = opts
        .lockstep
        .as_ref()
        .and_then(LockstepSeat::members_in_model)
    {
        timing_json["lockstep_members"] = members.into();
    }
    let text = serde_json::to_string_pretty(&timing_json).expect("json");
    crate::files::write_atomic(&run.join("timing.json"), text.as_bytes())?;
    drop(log);
    let plots = write_plots(&run)?;
    if crate::interrupt::requested() && !reached && final_step < stop {
        return Err(super::runner::stopped_at(&run, final_step, t.steps, ""));
    }
    Ok(TrainSummary {
        run,
        start_step: start,
        step: final_step,
        device: format!("{} ({})", chosen.backend, chosen.reason),
        last_eval,
        best_score: best.map(|b| b.0),
        checkpoint: last_ckpt,
        plots,
    })
}

/// `subgoal eval` for an online run: loads the agent (TD3 or HIRO) saved in `dir` (the run's
/// checkpoint or best agent) and evaluates it.
pub fn eval_online_run(
    dir: &Path,
    cfg: &ExperimentConfig,
    episodes: usize,
    device: &Device,
) -> Result<EvalReport> {
    let online = cfg.online.as_ref().expect("dispatched on [online]");
    let seed = super::runner::eval_seed(cfg.train.seed);
    let t = &cfg.train;
    match online.algorithm {
        OnlineAlgorithm::Td3 => {
            let agent = Td3::from_checkpoint(dir, device)?;
            evaluate_policy(
                &mut AgentPolicy(&agent),
                &cfg.env.name,
                episodes,
                t.eval_threads,
                seed,
            )
        }
        OnlineAlgorithm::GoalTd3 => {
            let agent = Td3::from_checkpoint(dir, device)?;
            goal_reacher::check_dims(&agent)?;
            evaluate_policy(
                &mut ReacherPolicy(&agent),
                &cfg.env.name,
                episodes,
                t.eval_threads,
                seed,
            )
        }
        OnlineAlgorithm::Hiro => {
            let agent = Hiro::from_checkpoint(dir, device)?;
            let mut policy = HiroPolicy {
                rollout: agent.rollout(episodes),
                agent: &agent,
                rng: SmallRng::seed_from_u64(0),
            };
            evaluate_policy(&mut policy, &cfg.env.name, episodes, t.eval_threads, seed)
        }
    }
}
