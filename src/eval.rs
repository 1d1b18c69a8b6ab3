//! Policy evaluation over parallel env rollouts (one episode per env copy).
//!
//! Each of the N episodes runs in its own copy of the env on a [`VecEnv`], all copies acting
//! in one batched `act` call per step. Reported: mean and std of the undiscounted return, the
//! D4RL normalised score 100·(R − REF_MIN)/(REF_MAX − REF_MIN) where the env has reference
//! scores, and (goal envs) the success rate: the share of episodes that were at the goal at
//! any step. Goal-conditioned agents get each copy's desired goal at every step.

use crate::agents::Agent;
use crate::env::vector::VecEnv;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// D4RL's (REF_MIN, REF_MAX) for an env name (`../shared/reference/d4rl-and-envs.md`).
pub fn reference_scores(env: &str) -> Option<(f64, f64)> {
    let name = crate::env::canonical_name(env)?;
    Some(match name {
        "hopper" => (-20.272305, 3234.3),
        "halfcheetah" => (-280.178953, 12135.0),
        "walker2d" => (1.629008, 4592.3),
        "ant" => (-325.6, 3879.7),
        "maze2d-umaze" => (23.85, 161.86),
        "maze2d-medium" => (13.13, 277.39),
        "maze2d-large" => (6.7, 273.99),
        n if n.starts_with("antmaze-") => (0.0, 1.0),
        _ => return None,
    })
}

/// The D4RL normalised score of a return, where the env has reference scores.
pub fn normalized_score(env: &str, ret: f64) -> Option<f64> {
    reference_scores(env).map(|(lo, hi)| 100.0 * (ret - lo) / (hi - lo))
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub env: String,
    pub episodes: usize,
    pub return_mean: f64,
    pub return_std: f64,
    pub score_mean: Option<f64>,
    pub score_std: Option<f64>,
    pub success_rate: Option<f64>,
    pub mean_length: f64,
    pub returns: Vec<f64>,
}

/// The evaluations of a `--seeds` run's members, with the across-seed summary that papers
/// report: mean ± std over seeds of each seed's mean.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeedsReport {
    /// (seed, its evaluation), by seed.
    pub members: Vec<(u64, EvalReport)>,
    /// Over seeds: (mean, std) of the seeds' mean returns.
    pub return_over_seeds: (f64, f64),
    pub score_over_seeds: Option<(f64, f64)>,
    pub success_over_seeds: Option<(f64, f64)>,
}

impl SeedsReport {
    pub fn new(members: Vec<(u64, EvalReport)>) -> Self {
        let over = |f: &dyn Fn(&EvalReport) -> Option<f64>| {
            let xs: Option<Vec<f64>> = members.iter().map(|(_, r)| f(r)).collect();
            xs.filter(|x| !x.is_empty()).map(|x| mean_std(&x))
        };
        Self {
            return_over_seeds: over(&|r| Some(r.return_mean)).unwrap_or((f64::NAN, f64::NAN)),
            score_over_seeds: over(&|r| r.score_mean),
            success_over_seeds: over(&|r| r.success_rate),
            members,
        }
    }

    /// One row per seed, then the across-seed row.
    pub fn table(&self) -> crate::report::table::Table {
        let mut t = crate::report::table::Table::new([
            "seed", "episodes", "return", "score", "success", "length",
        ]);
        let pm = |(m, s): (f64, f64)| format!("{m:.2} ± {s:.2}");
        let pct = |x: f64| format!("{:.0}%", 100.0 * x);
        for (seed, r) in &self.members {
            t.row([
                seed.to_string(),
                r.episodes.to_string(),
                pm((r.return_mean, r.return_std)),
                r.score_mean.zip(r.score_std).map_or("-".into(), pm),
                r.success_rate.map_or("-".into(), pct),
                format!("{:.1}", r.mean_length),
            ]);
        }
        t.row([
            format!("{} seeds", self.members.len()),
            "-".into(),
            pm(self.return_over_seeds),
            self.score_over_seeds.map_or("-".into(), pm),
            self.success_over_seeds
                .map_or("-".into(), |(m, s)| format!("{} ± {}", pct(m), pct(s))),
            "-".into(),
        ]);
        t
    }
}

/// Agents act in [-1, 1]; maps rows of such actions onto the env's box in place (identity
/// for [-1, 1] envs).
pub fn to_env_actions(spec: &crate::env::EnvSpec, actions: &mut [f32]) {
    for (k, a) in actions.iter_mut().enumerate() {
        let j = k % spec.act_dim;
        let (lo, hi) = (spec.action_low[j], spec.action_high[j]);
        *a = lo + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo);
    }
}

/// Mean and population standard deviation.
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let m = xs.iter().sum::<f64>() / n;
    let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, v.sqrt())
}

/// One evaluation episode's trace: the xy of the first two observation entries (the agent's
/// position in the mazes) at reset and after every step, and whether it reached the goal.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeTrace {
    pub xy: Vec<[f64; 2]>,
    pub success: bool,
    /// The episode's last observation.
    pub last_obs: Vec<f32>,
}

/// Runs `episodes` episodes of `env` (one per env copy, on `threads` host threads, 0 = one per
/// core) with the agent acting deterministically; copy i's reset seed comes from `seed`.
pub fn evaluate(
    agent: &dyn Agent,
    env: &str,
    episodes: usize,
    threads: usize,
    seed: u64,
) -> Result<EvalReport> {
    evaluate_traced(agent, env, episodes, threads, seed).map(|(report, _)| report)
}

/// [`evaluate`], also returning each episode's [`EpisodeTrace`] (what `subgoal eval --paths`
/// draws).
pub fn evaluate_traced(
    agent: &dyn Agent,
    env: &str,
    episodes: usize,
    threads: usize,
    seed: u64,
) -> Result<(EvalReport, Vec<EpisodeTrace>)> {
    let mut venv = VecEnv::new(env, episodes.max(1), threads, seed)?;
    let n = venv.len();
    let spec = venv.envs()[0].spec().clone();
    let dims = agent.dims();
    if dims.obs_dim != spec.obs_dim || dims.act_dim != spec.act_dim {
        return Err(Error::VecEnv(format!(
            "{}: the agent was built for obs {} / act {}, the env has obs {} / act {}",
            spec.name, dims.obs_dim, dims.act_dim, spec.obs_dim, spec.act_dim
        )));
    }
    let goal_dim = dims.goal_dim;
    let mut returns = vec![0.0f64; n];
    let mut lengths = vec![0usize; n];
    let mut success = vec![false; n];
    let mut done = vec![false; n];
    let mut goals = vec![0.0f32; n * goal_dim];
    let od = spec.obs_dim;
    let xy_of = |obs: &[f32], i: usize| [obs[i * od] as f64, obs[i * od + 1.min(od - 1)] as f64];
    let mut paths: Vec<Vec<[f64; 2]>> = (0..n).map(|i| vec![xy_of(&venv.obs, i)]).collect();
    let mut last_obs: Vec<Vec<f32>> = (0..n)
        .map(|i| venv.obs[i * od..(i + 1) * od].to_vec())
        .collect();
    for _ in 0..spec.max_episode_steps + 1 {
        if done.iter().all(|&d| d) {
            break;
        }
        let goal_arg = if goal_dim > 0 {
            for (i, env) in venv.envs().iter().enumerate() {
                let g = env
                    .desired_goal()
                    .ok_or(Error::NotGoalConditioned { env: spec.name })?;
                if g.len() != goal_dim {
                    return Err(Error::StateDim {
                        env: spec.name,
                        what: "desired goal",
                        expected: goal_dim,
                        got: g.len(),
                    });
                }
                goals[i * goal_dim..(i + 1) * goal_dim].copy_from_slice(g);
            }
            Some(goals.as_slice())
        } else {
            None
        };
        let mut actions = agent.act(&venv.obs, goal_arg, true)?;
        to_env_actions(&spec, &mut actions);
        venv.step(&actions)?;
        for i in 0..n {
            if done[i] {
                continue;
            }
            let out = venv.outcomes[i];
            // After a done the copy has already reset: its last position is in `final_obs`.
            let now = if venv.done(i) {
                &venv.final_obs
            } else {
                &venv.obs
            };
            paths[i].push(xy_of(now, i));
            last_obs[i].copy_from_slice(&now[i * od..(i + 1) * od]);
            returns[i] += out.reward as f64;
            lengths[i] += 1;
            success[i] |= out.success == Some(true);
            done[i] = venv.done(i);
        }
    }
    let traces = paths
        .into_iter()
        .zip(last_obs)
        .zip(&success)
        .map(|((xy, last_obs), &success)| EpisodeTrace {
            xy,
            success,
            last_obs,
        })
        .collect();
    Ok((
        EvalReport::from_episodes(&spec, returns, &success, &lengths),
        traces,
    ))
}

impl EvalReport {
    /// Summarises per-episode returns, success flags and lengths on `spec`'s env (D4RL
    /// normalised scores where it has reference scores, success where it has goals).
    pub fn from_episodes(
        spec: &crate::env::EnvSpec,
        returns: Vec<f64>,
        success: &[bool],
        lengths: &[usize],
    ) -> Self {
        let n = returns.len().max(1);
        let (return_mean, return_std) = mean_std(&returns);
        let scores: Option<Vec<f64>> = returns
            .iter()
            .map(|&r| normalized_score(spec.name, r))
            .collect();
        let (score_mean, score_std) = match scores.as_deref().map(mean_std) {
            Some((m, s)) => (Some(m), Some(s)),
            None => (None, None),
        };
        Self {
            env: spec.name.to_string(),
            episodes: returns.len(),
            return_mean,
            return_std,
            score_mean,
            score_std,
            success_rate: spec
                .goal
                .as_ref()
                .map(|_| success.iter().filter(|&&s| s).count() as f64 / n as f64),
            mean_length: lengths.iter().sum::<usize>() as f64 / n as f64,
            returns,
        }
    }
}

impl EvalReport {
    /// A one-row table: env, episodes, return, score, success, length.
    pub fn table(&self) -> crate::report::table::Table {
        let mut t = crate::report::table::Table::new([
            "env", "episodes", "return", "score", "success", "length",
        ]);
        let pm = |m: f64, s: f64| format!("{m:.2} ± {s:.2}");
        t.row([
            self.env.clone(),
            self.episodes.to_string(),
            pm(self.return_mean, self.return_std),
            match (self.score_mean, self.score_std) {
                (Some(m), Some(s)) => pm(m, s),
                _ => "-".into(),
            },
            self.success_rate
                .map_or("-".into(), |s| format!("{:.0}%", 100.0 * s)),
            format!("{:.1}", self.mean_length),
        ]);
        t
    }
}

/// Frames of `episodes` evaluation episodes of `env` played side by side (the same episodes
/// [`evaluate`] runs with `seed`), each `width × height`, tiled left to right: one picture
/// every `every` steps, and the last one. An episode that ended keeps its last frame.
/// Returns the frames and their width (episodes × `width`).
pub fn record_episodes(
    agent: &dyn Agent,
    env: &str,
    episodes: usize,
    seed: u64,
    (width, height): (usize, usize),
    every: usize,
) -> Result<(Vec<Vec<u8>>, usize)> {
    let mut venv = VecEnv::new(env, episodes.max(1), 1, seed)?;
    let n = venv.len();
    let spec = venv.envs()[0].spec().clone();
    let goal_dim = agent.dims().goal_dim;
    let mut cameras = (0..n)
        .map(|i| crate::env::render::Camera::new(venv.envs()[i].as_ref(), width, height))
        .collect::<Result<Vec<_>>>()?;
    let mut last: Vec<Vec<u8>> = (0..n)
        .map(|i| cameras[i].frame(venv.envs()[i].as_ref()))
        .collect::<Result<_>>()?;
    let mut frames = vec![crate::env::render::tile(&last, width, height)];
    let mut done = vec![false; n];
    let mut goals = vec![0.0f32; n * goal_dim];
    for step in 1..=spec.max_episode_steps {
        if done.iter().all(|&d| d) {
            break;
        }
        if goal_dim > 0 {
            for (i, e) in venv.envs().iter().enumerate() {
                let g = e
                    .desired_goal()
                    .ok_or(Error::NotGoalConditioned { env: spec.name })?;
                goals[i * goal_dim..(i + 1) * goal_dim].copy_from_slice(&g[..goal_dim]);
            }
        }
        let goal_arg = (goal_dim > 0).then_some(goals.as_slice());
        let mut actions = agent.act(&venv.obs, goal_arg, true)?;
        to_env_actions(&spec, &mut actions);
        // The state before an auto-reset is the one to show for a copy that ends now.
        let ending: Vec<bool> = (0..n).map(|i| !done[i]).collect();
        venv.step(&actions)?;
        let due = step % every.max(1) == 0;
        for i in 0..n {
            if !ending[i] {
                continue;
            }
            if venv.done(i) {
                // The copy has already reset: its final state is gone from the env, so its
                // last rendered frame stays (at most `every` steps old).
                done[i] = true;
            } else if due {
                last[i] = cameras[i].frame(venv.envs()[i].as_ref())?;
            }
        }
        if due || done.iter().all(|&d| d) {
            frames.push(crate::env::render::tile(&last, width, height));
        }
    }
    Ok((frames, n * width))
}
