//! Steering a goal-conditioned low level: flat (the final goal itself) or through subgoals
//! that the CEM planner proposes (HiGOC, distance-HiGOC), with the replanning rule.
//!
//! Per step, for a planned method:
//! 1. Final approach: within `final_approach_radius` of the goal g the low level gets g
//!    itself and no plan is made (near the goal every subgoal is within reach, and replanning
//!    there would only spend time; the report's "excessive planning towards the end").
//! 2. Otherwise a new plan is made when there is none yet, when the agent is within
//!    `replan_radius` of its current subgoal (it got there), or when it has followed that
//!    subgoal for `patience` steps (it is stuck). The plan's first subgoal farther than
//!    `replan_radius` becomes the low level's goal (one already within the radius would only
//!    trigger the next plan at once; if all are, the goal itself). distance-HiGOC's horizon
//!    shrinks with every plan (H_j = max(H − j, 1)).
//!
//! Episodes run one after another on one env, so each episode's wall time is its own; the
//! planner's matrix products use every core. Episode i is reset with the same seed
//! (`episode_seed(seed, i, 0)`, as `VecEnv` does) for every method, so all methods face the
//! same starts and goals.

use crate::agents::Agent;
use crate::data::GoalSpace;
use crate::env::Env;
use crate::env::vector::episode_seed;
use crate::error::{Error, Result};
use crate::eval::{mean_std, normalized_score, to_env_actions};
use crate::planner::{
    ObjectiveKind, Plan, PlanRequest, PlannerBackend, PlannerConfig, PlannerModel,
};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::time::Instant;

/// How the low level gets its goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The final goal, every step.
    Flat,
    /// Subgoals from the HiGOC objective (eq. 4).
    Higoc,
    /// Subgoals from the distance-HiGOC objective (eq. 5–6). Written `distance-higoc`, as
    /// on the command line and in tables; `distance_higoc` (what older runs wrote) is read too.
    #[serde(rename = "distance-higoc", alias = "distance_higoc")]
    #[value(name = "distance-higoc", alias = "distance_higoc")]
    DistanceHigoc,
}

impl Method {
    pub const ALL: [Method; 3] = [Method::Flat, Method::Higoc, Method::DistanceHigoc];

    pub fn name(self) -> &'static str {
        match self {
            Method::Flat => "flat",
            Method::Higoc => "higoc",
            Method::DistanceHigoc => "distance-higoc",
        }
    }

    /// The planner objective, `None` for flat.
    pub fn objective(self, alpha: f32) -> Option<ObjectiveKind> {
        match self {
            Method::Flat => None,
            Method::Higoc => Some(ObjectiveKind::Higoc),
            Method::DistanceHigoc => Some(ObjectiveKind::Distance { alpha }),
        }
    }
}

impl std::str::FromStr for Method {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Method::ALL
            .into_iter()
            .find(|m| {
                m.name() == s || format!("{m:?}").eq_ignore_ascii_case(&s.replace(['-', '_'], ""))
            })
            .ok_or_else(|| Error::Planner {
                message: format!("unknown method `{s}`: use flat, higoc or distance-higoc"),
            })
    }
}

/// Planning and replanning settings (`[planner]` in an experiment config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// CEM settings (seed 000 Table 4). Its `objective` is replaced per method.
    pub cem: PlannerConfig,
    /// α of distance-HiGOC (eq. 6), signed; Table 4: 0.1.
    pub distance_alpha: f32,
    /// Replan when the agent is this close to its current subgoal (goal-space units).
    pub replan_radius: f32,
    /// Replan after this many steps on one subgoal (the report: 50).
    pub patience: usize,
    /// Within this distance of the final goal the low level gets the goal itself.
    pub final_approach_radius: f32,
    /// Methods to compare, in table order.
    pub methods: Vec<Method>,
    /// Episodes per method.
    pub episodes: usize,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            cem: PlannerConfig::default(),
            distance_alpha: 0.1,
            replan_radius: 0.5,
            patience: 50,
            final_approach_radius: 1.0,
            methods: Method::ALL.to_vec(),
            episodes: 20,
        }
    }
}

impl ControlConfig {
    pub fn check(&self) -> Result<()> {
        self.cem.check()?;
        let bad = |message: String| Err(Error::Planner { message });
        if self.patience == 0 {
            return bad("patience = 0 (need ≥ 1 step per subgoal)".into());
        }
        if self.episodes == 0 {
            return bad(
                "episodes = 0 (need ≥ 1: pass --episodes N or set planner.episodes)".into(),
            );
        }
        if self.methods.is_empty() {
            return bad("methods is empty (use flat, higoc, distance-higoc)".into());
        }
        for (key, v) in [
            ("replan_radius", self.replan_radius),
            ("final_approach_radius", self.final_approach_radius),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("{key} = {v} (need a finite radius ≥ 0)"));
            }
        }
        if !self.distance_alpha.is_finite() {
            return bad(format!("distance_alpha = {}", self.distance_alpha));
        }
        Ok(())
    }

    /// The CEM settings of `method`.
    pub fn planner_for(&self, method: Method) -> Option<PlannerConfig> {
        method
            .objective(self.distance_alpha)
            .map(|objective| PlannerConfig {
                objective,
                ..self.cem.clone()
            })
    }
}

/// One plan made during an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanRecord {
    /// Env step at which it was made.
    pub step: usize,
    /// `[horizon, goal_dim]`.
    pub subgoals: Vec<f32>,
    pub objective: f32,
}

/// What happened in one episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeTrace {
    pub method: Method,
    pub episode: usize,
    pub goal: Vec<f32>,
    /// Goal-space positions, start first, `[length + 1, goal_dim]`.
    pub path: Vec<f32>,
    pub plans: Vec<PlanRecord>,
    pub success: bool,
    pub episode_return: f64,
    pub length: usize,
    pub wall_s: f64,
    /// Of which planning.
    pub plan_s: f64,
}

fn dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

/// The planner and its settings for a planned method.
pub struct Planning<'a> {
    pub model: &'a PlannerModel,
    pub backend: &'a mut dyn PlannerBackend,
    pub config: PlannerConfig,
}

/// One episode in progress: where the agent is, what it is heading for, and its trace.
/// [`run_episode`] drives one; [`run_episodes_lockstep`] drives many side by side.
struct Episode<'c> {
    control: &'c ControlConfig,
    /// The CEM settings of a planned method.
    planner: Option<PlannerConfig>,
    seed: u64,
    obs: Vec<f32>,
    pos: Vec<f32>,
    subgoal: Option<Vec<f32>>,
    warm_mean: Option<Vec<f32>>,
    since_plan: usize,
    trace: EpisodeTrace,
    done: bool,
}

impl<'c> Episode<'c> {
    /// Resets `env` with the episode's seed (`episode_seed(seed, episode, 0)`).
    fn start(
        env: &mut dyn Env,
        space: &GoalSpace,
        method: Method,
        control: &'c ControlConfig,
        seed: u64,
        episode: usize,
    ) -> Result<Self> {
        let spec = env.spec();
        let gd = space.dim();
        let mut obs = vec![0.0f32; spec.obs_dim];
        env.reset_into(episode_seed(seed, episode, 0), &mut obs);
        let goal = env
            .desired_goal()
            .ok_or(Error::NotGoalConditioned {
                env: env.spec().name,
            })?
            .to_vec();
        if goal.len() != gd {
            return Err(Error::StateDim {
                env: env.spec().name,
                what: "desired goal",
                expected: gd,
                got: goal.len(),
            });
        }
        let mut pos = vec![0.0f32; gd];
        space.project(&obs, &mut pos);
        Ok(Self {
            control,
            planner: control.planner_for(method),
            seed,
            obs,
            subgoal: None,
            warm_mean: None,
            since_plan: 0,
            trace: EpisodeTrace {
                method,
                episode,
                goal,
                path: pos.clone(),
                plans: Vec::new(),
                success: false,
                episode_return: 0.0,
                length: 0,
                wall_s: 0.0,
                plan_s: 0.0,
            },
            pos,
            done: false,
        })
    }

    /// A planned method away from the goal steers by subgoals; near it (final approach),
    /// and always for flat, the low level gets the goal itself.
    fn steering(&self) -> bool {
        self.planner.is_some()
            && dist(&self.pos, &self.trace.goal) > self.control.final_approach_radius
    }

    /// Whether this step needs a new plan (no subgoal yet, subgoal reached, or patience
    /// spent).
    fn plan_due(&self) -> bool {
        self.steering()
            && match &self.subgoal {
                None => true,
                Some(sg) => {
                    dist(&self.pos, sg) <= self.control.replan_radius
                        || self.since_plan >= self.control.patience
                }
            }
    }

    fn request(&self) -> (&PlannerConfig, PlanRequest<'_>) {
        let config = self.planner.as_ref().expect("a planned method");
        let replan = self.trace.plans.len();
        let request = PlanRequest {
            state: &self.obs,
            start_goal: &self.pos,
            goal: &self.trace.goal,
            horizon: config.horizon_at(replan),
            seed: episode_seed(self.seed, self.trace.episode, 1 + replan as u64),
            warm_mean: self.warm_mean.as_deref(),
        };
        (config, request)
    }

    /// Follows `plan` from this step on.
    fn take_plan(&mut self, plan: Plan, plan_s: f64) {
        let gd = self.pos.len();
        // Follow the first subgoal not already reached: one within the radius would
        // trigger the next replan at once. All reached: head for g.
        let next = (0..plan.horizon)
            .map(|i| plan.subgoal(i, gd))
            .find(|sg| dist(&self.pos, sg) > self.control.replan_radius)
            .unwrap_or(&self.trace.goal);
        self.subgoal = Some(next.to_vec());
        self.trace.plans.push(PlanRecord {
            step: self.trace.length,
            subgoals: plan.subgoals,
            objective: plan.objective,
        });
        self.trace.plan_s += plan_s;
        self.warm_mean = Some(plan.mean);
        self.since_plan = 0;
    }

    /// What the low level is asked to reach this step.
    fn target(&self) -> &[f32] {
        match &self.subgoal {
            Some(sg) if self.steering() => sg,
            _ => &self.trace.goal,
        }
    }

    /// Steps `env` with the low level's `action` (in [-1, 1]).
    fn advance(
        &mut self,
        env: &mut dyn Env,
        space: &GoalSpace,
        mut action: Vec<f32>,
    ) -> Result<()> {
        to_env_actions(env.spec(), &mut action);
        let out = env.step_into(&action, &mut self.obs)?;
        self.since_plan += 1;
        space.project(&self.obs, &mut self.pos);
        self.trace.path.extend_from_slice(&self.pos);
        self.trace.episode_return += out.reward as f64;
        self.trace.length += 1;
        self.trace.success |= out.success == Some(true);
        self.done =
            out.terminated || out.truncated || self.trace.length >= env.spec().max_episode_steps;
        Ok(())
    }
}

fn needs_planner(method: Method, planning: bool) -> Result<()> {
    if method != Method::Flat && !planning {
        return Err(Error::Planner {
            message: format!("{} needs a planner model", method.name()),
        });
    }
    Ok(())
}

/// Runs episode `episode` (reset seed `episode_seed(seed, episode, 0)`) of `env` with `agent`
/// steered by `method`. `planning` is required for planned methods.
#[allow(clippy::too_many_arguments)]
pub fn run_episode(
    env: &mut dyn Env,
    agent: &dyn Agent,
    space: &GoalSpace,
    method: Method,
    mut planning: Option<Planning<'_>>,
    control: &ControlConfig,
    seed: u64,
    episode: usize,
) -> Result<EpisodeTrace> {
    let start = Instant::now();
    needs_planner(method, planning.is_some())?;
    let mut ep = Episode::start(env, space, method, control, seed, episode)?;
    // The method's own CEM settings come from `planning`.
    if let Some(p) = &planning {
        ep.planner = Some(p.config.clone());
    }
    while !ep.done {
        if ep.plan_due() {
            let p = planning.as_mut().expect("checked above");
            let t0 = Instant::now();
            let (config, request) = ep.request();
            let plan = p.backend.plan(p.model, config, &request)?;
            ep.take_plan(plan, t0.elapsed().as_secs_f64());
        }
        let action = agent.act(&ep.obs, Some(ep.target()), true)?;
        ep.advance(env, space, action)?;
    }
    ep.trace.wall_s = start.elapsed().as_secs_f64();
    Ok(ep.trace)
}

/// One episode for [`run_episodes_lockstep`]: `method` steered with `control`'s settings,
/// reset with `episode_seed(seed, episode, 0)`.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeJob<'c> {
    pub method: Method,
    pub control: &'c ControlConfig,
    pub seed: u64,
    pub episode: usize,
}

/// Runs many episodes side by side, one env each, one step at a time: every step the plans
/// due go to the planner in one `plan_many` call and the low level acts on every live
/// episode in one batched forward pass. This is how a planner sweep evaluates many settings
/// at once; each episode makes the same plans and actions as [`run_episode`] would (same
/// seeds), up to the last bits of batched arithmetic. Identical plan requests at a step are
/// planned once.
///
/// Wall times are shared: each trace's `wall_s` is the batch's wall time over the number of
/// episodes, `plan_s` its share of the planner calls it took part in.
pub fn run_episodes_lockstep(
    env_name: &str,
    agent: &dyn Agent,
    model: Option<&PlannerModel>,
    backend: &mut dyn PlannerBackend,
    jobs: &[EpisodeJob<'_>],
) -> Result<Vec<EpisodeTrace>> {
    let start = Instant::now();
    let mut envs = Vec::with_capacity(jobs.len());
    let mut episodes = Vec::with_capacity(jobs.len());
    let mut space = None;
    for job in jobs {
        job.control.check()?;
        needs_planner(job.method, model.is_some())?;
        let mut env = crate::env::make(env_name)?;
        let space = match &space {
            Some(s) => s,
            None => space.insert(GoalSpace::for_env(env.spec())?),
        };
        check_agent_fits(agent, env.spec(), space)?;
        episodes.push(Episode::start(
            env.as_mut(),
            space,
            job.method,
            job.control,
            job.seed,
            job.episode,
        )?);
        envs.push(env);
    }
    let Some(space) = space else {
        return Ok(Vec::new());
    };
    let dims = agent.dims();
    let (mut obs, mut goals) = (Vec::new(), Vec::new());
    loop {
        let live: Vec<usize> = (0..episodes.len()).filter(|&i| !episodes[i].done).collect();
        if live.is_empty() {
            break;
        }
        if crate::interrupt::requested() {
            return Err(crate::interrupt::stopped(
                format!(
                    "the evaluation stopped with {} of {} episodes unfinished; nothing was written",
                    live.len(),
                    episodes.len()
                ),
                "run the same command again".into(),
            ));
        }
        let due: Vec<usize> = live
            .iter()
            .copied()
            .filter(|&i| episodes[i].plan_due())
            .collect();
        if !due.is_empty() {
            let model = model.expect("checked above");
            let t0 = Instant::now();
            // Identical requests (same settings, state, goal, seed and warm start) are
            // planned once: sweep trials that differ only in the replanning rule follow the
            // same path until the rule makes a difference, and CEM is deterministic.
            let mut unique: Vec<(&PlannerConfig, PlanRequest)> = Vec::new();
            let mut index: HashMap<Vec<u32>, usize> = HashMap::new();
            let mut slot = Vec::with_capacity(due.len());
            for &i in &due {
                let (config, request) = episodes[i].request();
                let next = unique.len();
                let at = *index.entry(plan_key(config, &request)).or_insert(next);
                if at == next {
                    unique.push((config, request));
                }
                slot.push(at);
            }
            let plans = backend.plan_many(model, &unique)?;
            let share = t0.elapsed().as_secs_f64() / due.len() as f64;
            for (&i, &at) in due.iter().zip(&slot) {
                episodes[i].take_plan(plans[at].clone(), share);
            }
        }
        obs.clear();
        goals.clear();
        for &i in &live {
            obs.extend_from_slice(&episodes[i].obs);
            goals.extend_from_slice(episodes[i].target());
        }
        let actions = agent.act(&obs, Some(&goals), true)?;
        for (&i, action) in live.iter().zip(actions.chunks_exact(dims.act_dim)) {
            episodes[i].advance(envs[i].as_mut(), &space, action.to_vec())?;
        }
    }
    let wall = start.elapsed().as_secs_f64() / jobs.len() as f64;
    Ok(episodes
        .into_iter()
        .map(|mut e| {
            e.trace.wall_s = wall;
            e.trace
        })
        .collect())
}

/// Everything a plan depends on, as exact bits: equal keys make equal plans.
fn plan_key(config: &PlannerConfig, r: &PlanRequest) -> Vec<u32> {
    let (kind, alpha) = match config.objective {
        ObjectiveKind::Higoc => (0, 0.0),
        ObjectiveKind::Distance { alpha } => (1, alpha),
    };
    let mut key = vec![
        config.samples as u32,
        config.elite_fraction.to_bits(),
        config.horizon as u32,
        config.iterations as u32,
        config.prior_weight.to_bits(),
        kind,
        alpha.to_bits(),
        config.min_std.to_bits(),
        r.horizon as u32,
        r.seed as u32,
        (r.seed >> 32) as u32,
    ];
    for part in [r.state, r.start_goal, r.goal] {
        key.push(part.len() as u32);
        key.extend(part.iter().map(|v| v.to_bits()));
    }
    match (config.warm_start, r.warm_mean) {
        (true, Some(m)) => key.extend(m.iter().map(|v| v.to_bits())),
        _ => key.push(u32::MAX),
    }
    key
}

/// Errors unless `agent` takes `spec`'s observations, actions and goals.
fn check_agent_fits(
    agent: &dyn Agent,
    spec: &crate::env::EnvSpec,
    space: &GoalSpace,
) -> Result<()> {
    let dims = agent.dims();
    if dims.obs_dim != spec.obs_dim || dims.act_dim != spec.act_dim || dims.goal_dim != space.dim()
    {
        return Err(Error::VecEnv(format!(
            "{}: the low level was built for obs {} / act {} / goal {}, the env has {} / {} / {}",
            spec.name,
            dims.obs_dim,
            dims.act_dim,
            dims.goal_dim,
            spec.obs_dim,
            spec.act_dim,
            space.dim()
        )));
    }
    Ok(())
}

/// One method's episodes, summarised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodResult {
    pub method: Method,
    pub episodes: usize,
    pub success_rate: f64,
    /// D4RL normalised score (mean, std over episodes), where the env has reference scores.
    pub normalized_score: Option<f64>,
    pub normalized_score_std: Option<f64>,
    pub return_mean: f64,
    /// Mean wall time of one episode, planning included.
    pub episode_wall_s: f64,
    pub plans_per_episode: f64,
    #[serde(skip)]
    pub traces: Vec<EpisodeTrace>,
}

impl MethodResult {
    pub fn from_traces(env: &str, method: Method, traces: Vec<EpisodeTrace>) -> Self {
        let n = traces.len().max(1) as f64;
        let returns: Vec<f64> = traces.iter().map(|t| t.episode_return).collect();
        let scores: Option<Vec<f64>> = returns.iter().map(|&r| normalized_score(env, r)).collect();
        let (score, score_std) = match scores {
            Some(s) => {
                let (m, sd) = mean_std(&s);
                (Some(m), Some(sd))
            }
            None => (None, None),
        };
        Self {
            method,
            episodes: traces.len(),
            success_rate: traces.iter().filter(|t| t.success).count() as f64 / n,
            normalized_score: score,
            normalized_score_std: score_std,
            return_mean: mean_std(&returns).0,
            episode_wall_s: traces.iter().map(|t| t.wall_s).sum::<f64>() / n,
            plans_per_episode: traces.iter().map(|t| t.plans.len()).sum::<usize>() as f64 / n,
            traces,
        }
    }
}

/// Runs `control.episodes` episodes of every method in `control.methods` on `env_name`.
/// `backend` makes the plans (planned methods need `model`).
pub fn evaluate_methods(
    env_name: &str,
    agent: &dyn Agent,
    model: Option<&PlannerModel>,
    backend: &mut dyn PlannerBackend,
    control: &ControlConfig,
    seed: u64,
    quiet: bool,
) -> Result<Vec<MethodResult>> {
    control.check()?;
    let mut env = crate::env::make(env_name)?;
    let spec = env.spec().clone();
    let space = GoalSpace::for_env(&spec)?;
    check_agent_fits(agent, &spec, &space)?;
    let total = (control.episodes * control.methods.len()) as u64;
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        crate::progress::new_bar(total)
    };
    bar.set_style(crate::progress::bar_style("episodes"));
    let mut results = Vec::new();
    for &method in &control.methods {
        bar.set_message(format!("evaluate {}", method.name()));
        let config = control.planner_for(method);
        if config.is_some() && model.is_none() {
            return Err(Error::Planner {
                message: format!("{} needs a CVAE and a value network", method.name()),
            });
        }
        let mut traces = Vec::with_capacity(control.episodes);
        for episode in 0..control.episodes {
            if crate::interrupt::requested() {
                bar.abandon();
                return Err(crate::interrupt::stopped(
                    format!(
                        "the evaluation stopped before {} episode {episode} of {}; nothing \
                         was written",
                        method.name(),
                        control.episodes
                    ),
                    "run the same command again".into(),
                ));
            }
            let planning = match (&config, model) {
                (Some(c), Some(m)) => Some(Planning {
                    model: m,
                    backend: &mut *backend,
                    config: c.clone(),
                }),
                _ => None,
            };
            traces.push(run_episode(
                env.as_mut(),
                agent,
                &space,
                method,
                planning,
                control,
                seed,
                episode,
            )?);
            bar.inc(1);
        }
        results.push(MethodResult::from_traces(spec.name, method, traces));
    }
    bar.finish_and_clear();
    Ok(results)
}
