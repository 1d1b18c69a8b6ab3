//! HiGOC (seed 000): hierarchical goal-conditioned offline RL.
//!
//! - [`cvae`]: the subgoal CVAE E(z | g_t, g_{t+N}), D(g_{t+N} | g_t, z) (§2.1, §3.3).
//! - The low level is any goal-conditioned agent from `agents`, trained by `train::runner`
//!   on goal-relabeled batches (TDM or sparse reward, Algorithm 1) whose noisy goals (eq. 3)
//!   the CVAE decodes; a config with a `[cvae]` section does both in one `subgoal train`.
//! - The high level is `planner`: CEM over the CVAE's latent sequence, scored by the low
//!   level's value network (Algorithm 2, eq. 4–6).
//! - [`control`]: the replanning loop that steers the low level with the plan's first
//!   subgoal, and the flat / HiGOC / distance-HiGOC comparison.
//! - [`report`]: the comparison table, `report.json`, `report.md` and path plots.
//!
//! A HiGOC run folder is a `subgoal train` run folder plus `cvae/` (the CVAE checkpoint)
//! and `cvae_train.json` (its per-epoch losses); `subgoal plan --run DIR` evaluates it.

pub mod control;
pub mod cvae;
pub mod demo;
pub mod report;

use crate::agents::{Agent, registry};
use crate::data::{Dataset, GoalSpace};
use crate::env::EnvSpec;
use crate::error::{Error, Result};
use crate::nn::device::{DeviceChoice, resolve_device};
use crate::planner::{PlannerBackend, PlannerModel};
use crate::train::checkpoint;
use crate::train::config::ExperimentConfig;
use burn::tensor::Device;
use control::{ControlConfig, Method, evaluate_methods};
use cvae::{CvaeConfig, HostCvae, SubgoalCvae, train_cvae};
use report::PlanReport;
use serde::{Deserialize, Serialize};
use std::cell::RefCell;
use std::path::{Path, PathBuf};

/// The CVAE checkpoint folder inside a run.
pub const CVAE_DIR: &str = "cvae";

/// The run's CVAE: loaded from `RUN/cvae` when a previous (interrupted) run trained it with
/// the same config, else trained on `ds` and saved there atomically.
pub fn train_or_load_cvae(
    run: &Path,
    ds: &Dataset,
    space: &GoalSpace,
    config: &CvaeConfig,
    seed: u64,
    device: &Device,
    quiet: bool,
) -> Result<SubgoalCvae> {
    let dir = run.join(CVAE_DIR);
    if dir.exists() {
        let cvae = SubgoalCvae::load(&dir, device)?;
        if cvae.config() != config || cvae.goal_dim() != space.dim() {
            return Err(Error::Config {
                path: run.join("config.toml"),
                line: None,
                message: format!(
                    "{} was trained with another [cvae] config or goal space",
                    dir.display()
                ),
                fix: format!(
                    "delete {} to retrain it, or restore the run's [cvae] section",
                    dir.display()
                ),
            });
        }
        return Ok(cvae);
    }
    let (cvae, losses) = train_cvae(ds, space, config, seed, device, quiet)?;
    cvae.save(&dir)?;
    let text = serde_json::to_string_pretty(&losses).expect("plain data");
    crate::files::write_atomic(&run.join("cvae_train.json"), text.as_bytes())?;
    Ok(cvae)
}

/// The mean observation of `ds`: where the planner lifts subgoals into states.
pub fn mean_observation(ds: &Dataset) -> Vec<f32> {
    let d = ds.obs_dim();
    let mut mean = vec![0.0f64; d];
    for row in ds.observations().as_slice().chunks(d) {
        for (m, &x) in mean.iter_mut().zip(row) {
            *m += x as f64;
        }
    }
    let n = ds.len().max(1) as f64;
    mean.into_iter().map(|m| (m / n) as f32).collect()
}

/// The planner's networks: the CVAE decoder and the low level's V(s, g), for `spec`.
pub fn planner_model(
    agent: &dyn Agent,
    cvae: &HostCvae,
    spec: &EnvSpec,
    lift_state: Vec<f32>,
) -> Result<PlannerModel> {
    let goal_indices = match &spec.goal {
        Some(g) => g.obs_indices.clone(),
        None => (0..spec.obs_dim).collect(),
    };
    PlannerModel::new(
        cvae.decoder.clone(),
        agent.export_value()?,
        spec.obs_dim,
        cvae.goal_dim,
        cvae.latent_dim,
        goal_indices,
    )?
    .with_lift_state(lift_state)
}

/// `subgoal plan`: evaluate a trained HiGOC run.
#[derive(Debug, Clone, Default)]
pub struct PlanOptions {
    /// A run folder with a low-level checkpoint and `cvae/`.
    pub run: PathBuf,
    /// Where the report goes (default: the run folder; `RUN/plan-<env>` for another env).
    pub out: Option<PathBuf>,
    /// Evaluate on another goal env with the same dims (default: the run's env).
    pub env: Option<String>,
    pub episodes: Option<usize>,
    pub methods: Option<Vec<Method>>,
    pub device: Option<DeviceChoice>,
    /// Where the planner runs: cpu (default) | wgpu | auto.
    pub planner_device: DeviceChoice,
    /// Seed of the evaluation episodes and plans (default: the run's seed).
    pub seed: Option<u64>,
    /// Path plots per method.
    pub plots: usize,
    /// `--set planner.KEY=VALUE` overrides of the run's `[planner]` settings.
    pub sets: Vec<String>,
    /// A flat agent trained on the task's own reward (e.g. configs/antmaze/iql.toml), evaluated
    /// on the same env and episode stream as the [`report::TASK_TRAINED`] row: the baseline
    /// the HiGOC margins are taken against. A `--seeds` folder pairs member seed s with its
    /// seed-s member where it has one.
    pub baseline: Option<PathBuf>,
    pub quiet: bool,
}

/// `control` with `--set planner.…` overrides ([`crate::train::config::apply_sets`]); keys
/// outside `[planner]` are refused: they would change how the run was trained, not how it
/// plans. Errors name the run's config.toml and the flag.
pub fn control_with_sets(
    control: &ControlConfig,
    sets: &[String],
    run: &Path,
) -> Result<ControlConfig> {
    if sets.is_empty() {
        return Ok(control.clone());
    }
    let path = run.join("config.toml");
    if let Some(other) = sets
        .iter()
        .find(|s| !s.trim_start().starts_with("planner."))
    {
        return Err(Error::Config {
            path,
            line: None,
            message: format!("--set {other}: plan changes only [planner] settings"),
            fix: "set planner.KEY=VALUE (e.g. planner.cem.samples=4096), or retrain with `subgoal train --set …` to change how the run was trained"
                .into(),
        });
    }
    #[derive(Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct PlannerOnly {
        planner: ControlConfig,
    }
    let text = toml::to_string(&PlannerOnly {
        planner: control.clone(),
    })
    .expect("planner settings serialise");
    let text = crate::train::config::apply_sets(&text, sets, &path)?;
    let shown = crate::train::config::path_with_sets(&path, sets);
    let parsed: PlannerOnly =
        toml::from_str(&text).map_err(|e| crate::train::config::toml_err(&shown, &text, &e, ""))?;
    parsed.planner.check()?;
    Ok(parsed.planner)
}

fn run_err(run: &Path, message: impl Into<String>, fix: impl Into<String>) -> Error {
    Error::Config {
        path: run.to_path_buf(),
        line: None,
        message: message.into(),
        fix: fix.into(),
    }
}

/// A trained HiGOC run, loaded once: the low level, the planner's networks and the run's
/// settings. Evaluating several planner settings on it reloads nothing.
pub struct HigocRun {
    pub cfg: ExperimentConfig,
    pub agent: Box<dyn Agent>,
    pub model: PlannerModel,
    /// The env evaluated on (the run's, or another with the same dims).
    pub env: String,
    /// The planner backend (built once: GPU pipelines and weights stay on the device).
    backend: RefCell<Box<dyn PlannerBackend>>,
    /// Which backend and why (`--planner-device`).
    pub backend_reason: String,
}

impl HigocRun {
    /// Loads `run`'s checkpoint and CVAE for evaluation on `env` (default: the run's env).
    /// `device` runs the low level (default: the run's `train.device`), `planner_device`
    /// the planner (cpu | wgpu | auto).
    pub fn open(
        run: &Path,
        env: Option<&str>,
        device: Option<DeviceChoice>,
        planner_device: DeviceChoice,
        quiet: bool,
    ) -> Result<Self> {
        let cfg = crate::train::config::load_run_config(
            run,
            "pass the --out folder of a `subgoal train` run",
        )?;
        let ckpt = checkpoint::checkpoint_dir(run).ok_or_else(|| {
            run_err(
                run,
                "the run has no checkpoint",
                "train it first (`subgoal train --config FILE --out DIR`)",
            )
        })?;
        let cvae_dir = run.join(CVAE_DIR);
        if !cvae_dir.exists() {
            return Err(run_err(
                run,
                "the run has no subgoal CVAE (cvae/)",
                "train it with a [cvae] section in its config (see configs/maze2d/higoc_iql.toml)",
            ));
        }
        let chosen = resolve_device(device.unwrap_or(cfg.train.device))?;
        let agent = registry::load_checkpoint(&ckpt, &chosen.device)?;
        let cvae = SubgoalCvae::load(&cvae_dir, &chosen.device)?.export()?;
        let env_name = env.map_or_else(|| cfg.env.name.clone(), str::to_string);
        let spec_env = crate::env::make(&env_name)?;
        if env.is_some() {
            // Another env than the run's: the low level and the CVAE need its dims.
            let (theirs, ours) = (spec_env.spec(), crate::env::make(&cfg.env.name)?);
            let ours = ours.spec();
            let goal_dim = |s: &crate::env::EnvSpec| s.goal.as_ref().map(|g| g.dim());
            if theirs.obs_dim != ours.obs_dim || goal_dim(theirs) != goal_dim(ours) {
                let dims = |s: &crate::env::EnvSpec| match goal_dim(s) {
                    Some(g) => format!("obs {}, goal {g}", s.obs_dim),
                    None => format!("obs {}, no goal", s.obs_dim),
                };
                return Err(run_err(
                    run,
                    format!(
                        "--env {env_name} ({}) does not fit the run, trained on {} ({})",
                        dims(theirs),
                        ours.name,
                        dims(ours)
                    ),
                    "pass a goal env with the run's dims (e.g. another maze of the same family), or leave out --env",
                ));
            }
        }
        let ds = crate::train::runner::load_dataset(&cfg, run, quiet)?;
        let model = planner_model(
            agent.as_ref(),
            &cvae,
            spec_env.spec(),
            mean_observation(&ds),
        )?;
        let (backend, backend_reason) = crate::planner::backend_for(planner_device, &model)?;
        Ok(Self {
            env: spec_env.spec().name.to_string(),
            cfg,
            agent,
            model,
            backend: RefCell::new(backend),
            backend_reason,
        })
    }

    /// The run's own planner settings (`[planner]`, or the defaults).
    pub fn control(&self) -> ControlConfig {
        self.cfg.planner.clone().unwrap_or_default()
    }

    /// Compares `control.methods` with the run's planner backend; `seed` picks the episodes
    /// and plans.
    pub fn evaluate(&self, control: &ControlConfig, seed: u64, quiet: bool) -> Result<PlanReport> {
        let mut backend = self.backend.borrow_mut();
        let results = evaluate_methods(
            &self.env,
            self.agent.as_ref(),
            Some(&self.model),
            backend.as_mut(),
            control,
            crate::train::runner::eval_seed(seed),
            quiet,
        )?;
        Ok(PlanReport::new(
            &self.env,
            self.agent.name(),
            seed,
            backend.name(),
            results,
        ))
    }
}

impl HigocRun {
    /// Compares the methods for every `(control, seed)` setting at once: all their episodes
    /// run side by side ([`control::run_episodes_lockstep`]) with the CPU planner stacking
    /// the plans due at each step into shared passes. Reports come back in input order;
    /// episode wall times in them are the batch's, shared out per episode.
    pub fn evaluate_many(&self, settings: &[(ControlConfig, u64)]) -> Result<Vec<PlanReport>> {
        let mut jobs = Vec::new();
        for (control, seed) in settings {
            control.check()?;
            for &method in &control.methods {
                for episode in 0..control.episodes {
                    jobs.push(control::EpisodeJob {
                        method,
                        control,
                        seed: crate::train::runner::eval_seed(*seed),
                        episode,
                    });
                }
            }
        }
        let mut backend = crate::planner::cpu::CpuPlanner::new();
        let mut traces = control::run_episodes_lockstep(
            &self.env,
            self.agent.as_ref(),
            Some(&self.model),
            &mut backend,
            &jobs,
        )?
        .into_iter();
        Ok(settings
            .iter()
            .map(|(control, seed)| {
                let results = control
                    .methods
                    .iter()
                    .map(|&method| {
                        let mine: Vec<_> = traces.by_ref().take(control.episodes).collect();
                        control::MethodResult::from_traces(&self.env, method, mine)
                    })
                    .collect();
                PlanReport::new(&self.env, self.agent.name(), *seed, backend.name(), results)
            })
            .collect())
    }
}

/// `subgoal plan` on a `--seeds` folder (`opts.run`): [`plan_run`] on every member (its
/// report in its own folder, or in `OUT/seed-<s>` with `--out`), then the mean ± std over
/// seeds per method, written to `report.json` / `report.md` beside the members.
pub fn plan_seeds(opts: &PlanOptions) -> Result<report::PlanSeedsReport> {
    let members = crate::train::runner::member_runs(&opts.run);
    if members.is_empty() {
        return Err(run_err(
            &opts.run,
            "no seed-<s>/ member runs with a checkpoint here",
            "pass the --out folder of `subgoal train --seeds` on a HiGOC config, or plan one run",
        ));
    }
    let reports = members
        .into_iter()
        .map(|(seed, run)| {
            // A --seeds baseline: its member of the same seed, where it has one.
            let baseline = opts.baseline.as_ref().map(|b| {
                crate::train::runner::member_runs(b)
                    .into_iter()
                    .find(|(s, _)| *s == seed)
                    .map_or_else(|| b.clone(), |(_, m)| m)
            });
            let member = PlanOptions {
                out: opts.out.as_ref().map(|o| o.join(format!("seed-{seed}"))),
                run,
                baseline,
                ..opts.clone()
            };
            Ok((seed, plan_run(&member)?))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut over_seeds = report::PlanSeedsReport::new(reports);
    // Beside the members' reports: the folder, or its plan-<env> for another env.
    over_seeds.folder = match &opts.out {
        Some(out) => out.clone(),
        None => {
            let member = &over_seeds.members[0].1.folder;
            let sub = member
                .strip_prefix(member_dir_of(member))
                .unwrap_or(Path::new(""));
            opts.run.join(sub)
        }
    };
    over_seeds.write(&over_seeds.folder)?;
    Ok(over_seeds)
}

/// Evaluates the task-trained flat agent of run folder `baseline` on `env` over `episodes`
/// episodes of the evaluation stream of `seed`: (its agent's name, the evaluation).
fn evaluate_baseline(
    baseline: &Path,
    env: &str,
    episodes: usize,
    seed: u64,
) -> Result<(String, crate::eval::EvalReport)> {
    let cfg = crate::train::config::load_run_config(
        baseline,
        "--baseline takes a flat run trained on the task's reward, e.g. `subgoal train \
         --config configs/antmaze/iql.toml --out runs/iql`",
    )?;
    if crate::env::canonical_name(&cfg.env.name) != crate::env::canonical_name(env) {
        return Err(run_err(
            baseline,
            format!(
                "--baseline trained on {}, the plan evaluates {env}",
                cfg.env.name
            ),
            "pass a baseline trained on the same env",
        ));
    }
    let dir = checkpoint::usable_dir(baseline)?.ok_or_else(|| {
        run_err(
            baseline,
            "--baseline: no checkpoint in this run folder",
            "train it first",
        )
    })?;
    let device =
        crate::nn::device::ChosenDevice::cpu("the baseline is evaluated on the CPU").device;
    let agent = registry::load_checkpoint(&dir, &device)?;
    if agent.dims().goal_dim != 0 {
        return Err(run_err(
            baseline,
            "--baseline is goal-conditioned (a HiGOC low level?); the baseline is the flat agent \
             trained on the task's own reward, with no goal input",
            "train one with configs/<maze>/iql.toml or td3_bc.toml and pass its run",
        ));
    }
    let eval = crate::eval::evaluate(
        agent.as_ref(),
        env,
        episodes,
        cfg.train.eval_threads,
        crate::train::runner::eval_seed(seed),
    )?;
    Ok((agent.name().to_string(), eval))
}

/// The member run folder a member's report folder is in (itself, or its parent for a
/// `plan-<env>` folder).
fn member_dir_of(report: &Path) -> &Path {
    match report.file_name().and_then(|f| f.to_str()) {
        Some(name) if name.starts_with("plan-") => report.parent().unwrap_or(report),
        _ => report,
    }
}

/// Loads the run's low level and CVAE, compares the methods, writes the report.
pub fn plan_run(opts: &PlanOptions) -> Result<PlanReport> {
    let run = HigocRun::open(
        &opts.run,
        opts.env.as_deref(),
        opts.device,
        opts.planner_device,
        opts.quiet,
    )?;
    if !opts.quiet {
        eprintln!("planner: {}", run.backend_reason);
    }
    let mut control = control_with_sets(&run.control(), &opts.sets, &opts.run)?;
    if let Some(n) = opts.episodes {
        control.episodes = n;
    }
    if let Some(m) = &opts.methods {
        control.methods = m.clone();
    }
    let seed = opts.seed.unwrap_or(run.cfg.train.seed);
    let mut report = run.evaluate(&control, seed, opts.quiet)?;
    if let Some(b) = &opts.baseline {
        let (agent, eval) = evaluate_baseline(b, &run.env, control.episodes, seed)?;
        report = report.with_baseline(b, &agent, &eval);
    }
    // Another env's report goes beside the run's own, not over it.
    let out = match (&opts.out, &opts.env) {
        (Some(out), _) => out.clone(),
        (None, Some(_))
            if crate::env::canonical_name(&run.cfg.env.name) != Some(run.env.as_str()) =>
        {
            opts.run.join(format!("plan-{}", run.env))
        }
        (None, _) => opts.run.clone(),
    };
    report.write(&out, opts.plots)?;
    let mut report = report;
    report.folder = out;
    Ok(report)
}
