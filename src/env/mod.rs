//! Environments: the `Env` trait, the registry, and the vectorised runner.
//!
//! Semantics follow the references the published offline-RL numbers were measured on:
//! Gymnasium v4 for locomotion (the D4RL v2 datasets), D4RL for maze2d and antmaze.
//! Observations are f32 in D4RL order; the MuJoCo state itself stays f64 so that a fixed
//! action sequence from a fixed state reproduces the reference bit for bit.

/// The `Env` methods that only delegate to a `sim: Sim` field and an `elapsed` counter,
/// shared by every env type.
macro_rules! sim_state_methods {
    () => {
        fn qpos(&self) -> &[f64] {
            self.sim.qpos()
        }

        fn qvel(&self) -> &[f64] {
            self.sim.qvel()
        }

        fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> $crate::error::Result<()> {
            self.sim.set_state(qpos, qvel)
        }

        fn elapsed_steps(&self) -> usize {
            self.elapsed
        }

        fn reset_to_state(&mut self, qpos: &[f64], qvel: &[f64]) -> $crate::error::Result<()> {
            self.sim.reset_to(qpos, qvel)?;
            self.elapsed = 0;
            Ok(())
        }

        fn save_state(&self) -> $crate::env::EnvState {
            $crate::env::EnvState {
                physics: self.sim.physics_state(),
                elapsed: self.elapsed,
                goal: self.goal_state(),
            }
        }

        fn restore_state(&mut self, state: &$crate::env::EnvState) -> $crate::error::Result<()> {
            self.sim.set_physics_state(&state.physics)?;
            self.elapsed = state.elapsed;
            // An env whose goal is fixed (hiro-antmaze) keeps it.
            match state.goal {
                Some(goal) if self.goal_state().is_some() => self.set_goal_state(goal),
                _ => Ok(()),
            }
        }
    };
}

pub mod ant_reacher;
pub mod antmaze;
pub mod assets;
pub mod hiro_antmaze;
pub mod locomotion;
pub mod maze;
pub mod maze2d;
pub mod render;
pub mod sim;
pub mod vector;

use crate::error::{Error, Result};
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};

/// Where an env stands mid-episode, for a checkpoint: its physics
/// ([`sim::Sim::physics_state`]), its step counter and its goal ([`Env::goal_state`], at the
/// f64 precision success is judged at). Restored into an env of the same kind, its next step
/// is the one it would have taken.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvState {
    pub physics: Vec<f64>,
    pub elapsed: usize,
    pub goal: Option<[f64; 2]>,
}

/// Static facts about an environment.
#[derive(Debug, Clone)]
pub struct EnvSpec {
    pub name: &'static str,
    /// What the semantics reproduce, e.g. "Gymnasium 1.4.0 Hopper-v4".
    pub reference: &'static str,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    pub max_episode_steps: usize,
    /// Control period: MuJoCo timestep × frame skip.
    pub dt: f64,
    /// Present for goal-conditioned environments (the mazes).
    pub goal: Option<GoalSpec>,
}

/// The goal space of a goal-conditioned env: a projection of the observation.
#[derive(Debug, Clone)]
pub struct GoalSpec {
    /// Observation indices that form the achieved goal (xy for the mazes).
    pub obs_indices: Vec<usize>,
    /// Success when ||achieved − desired|| <= this radius.
    pub success_radius: f32,
}

impl GoalSpec {
    pub fn dim(&self) -> usize {
        self.obs_indices.len()
    }

    /// Writes the achieved goal of `obs` into `out`.
    pub fn project(&self, obs: &[f32], out: &mut [f32]) {
        for (o, &i) in out.iter_mut().zip(&self.obs_indices) {
            *o = obs[i];
        }
    }

    pub fn achieved(&self, obs: &[f32]) -> Vec<f32> {
        let mut g = vec![0.0; self.dim()];
        self.project(obs, &mut g);
        g
    }

    pub fn distance(&self, achieved: &[f32], desired: &[f32]) -> f32 {
        achieved
            .iter()
            .zip(desired)
            .map(|(a, d)| (a - d) * (a - d))
            .sum::<f32>()
            .sqrt()
    }

    pub fn is_success(&self, achieved: &[f32], desired: &[f32]) -> bool {
        self.distance(achieved, desired) <= self.success_radius
    }
}

/// What a step returns besides the observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    pub reward: f32,
    /// The MDP ended (fell over, reached the goal in antmaze eval).
    pub terminated: bool,
    /// The time limit was hit (`max_episode_steps`).
    pub truncated: bool,
    /// Goal-conditioned envs: whether the desired goal is reached after this step.
    pub success: Option<bool>,
}

/// A step with an owned observation, for callers that do not reuse buffers.
#[derive(Debug, Clone)]
pub struct Step {
    pub obs: Vec<f32>,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    pub info: StepOutcome,
}

/// One environment instance. Flat on purpose: goal-conditioned methods have defaults that
/// say "not goal-conditioned", so callers never downcast.
pub trait Env: Send {
    fn spec(&self) -> &EnvSpec;

    /// Resets with a seed (all reset noise, and antmaze's eval goal, come from it) and writes
    /// the first observation.
    fn reset_into(&mut self, seed: u64, obs: &mut [f32]);

    /// Applies `action` and writes the next observation. Errors on a wrong length or a
    /// non-finite value; out-of-range values follow the reference (MuJoCo's ctrlrange clamp,
    /// or D4RL's explicit clip for the mazes).
    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome>;

    /// Writes the observation of the current state.
    fn observe(&self, obs: &mut [f32]);

    fn qpos(&self) -> &[f64];
    fn qvel(&self) -> &[f64];

    /// Sets the full MuJoCo state (as Gymnasium's `set_state`: then `mj_forward`). The step
    /// counter is left alone.
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<()>;

    fn elapsed_steps(&self) -> usize;

    /// Starts a new episode from the given state, as a reset that landed there would:
    /// MuJoCo's data is reset first (solver warm starts included), then the state is set and
    /// the step counter zeroed. Replaying a recorded episode must start this way to reproduce
    /// it bit for bit.
    fn reset_to_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<()>;

    /// Where the env stands now, mid-episode included.
    fn save_state(&self) -> EnvState;

    /// Puts the env back where [`Env::save_state`] found it (an env of the same kind): the
    /// steps that follow are, bit for bit, the ones it would have taken from there.
    fn restore_state(&mut self, state: &EnvState) -> Result<()>;

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut obs = vec![0.0; self.spec().obs_dim];
        self.reset_into(seed, &mut obs);
        obs
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let mut obs = vec![0.0; self.spec().obs_dim];
        let info = self.step_into(action, &mut obs)?;
        Ok(Step {
            obs,
            reward: info.reward,
            terminated: info.terminated,
            truncated: info.truncated,
            info,
        })
    }

    /// The MuJoCo simulation behind the env, for rendering its state (`env::render`).
    fn sim(&self) -> &sim::Sim;

    /// The goal the env currently rewards (mazes), else `None`.
    fn desired_goal(&self) -> Option<&[f32]> {
        None
    }

    fn set_desired_goal(&mut self, _goal: &[f32]) -> Result<()> {
        Err(Error::NotGoalConditioned {
            env: self.spec().name,
        })
    }

    /// The goal the env rewards as it judges success (f64; [`Env::desired_goal`] is its f32
    /// copy), for [`Env::save_state`]: the mazes' drawn goal, else `None` (none, or fixed).
    fn goal_state(&self) -> Option<[f64; 2]> {
        None
    }

    /// Sets what [`Env::goal_state`] returned.
    fn set_goal_state(&mut self, _goal: [f64; 2]) -> Result<()> {
        Err(Error::NotGoalConditioned {
            env: self.spec().name,
        })
    }

    /// Draws a goal from the D4RL evaluation-goal distribution (mazes), else `None`.
    fn sample_eval_goal(&self, _rng: &mut SmallRng) -> Option<Vec<f32>> {
        None
    }
}

/// Every environment name `make` accepts, in `subgoal envs` order.
pub const ENV_NAMES: &[&str] = &[
    "hopper",
    "walker2d",
    "halfcheetah",
    "ant",
    "inverted-pendulum",
    "reacher",
    "maze2d-umaze",
    "maze2d-medium",
    "maze2d-large",
    "antmaze-umaze",
    "antmaze-medium",
    "antmaze-large",
    "hiro-antmaze",
    "ant-reacher",
];

/// Builds an environment by name. D4RL-style suffixes (`-v2`, `-diverse`, `-play`, `-dense`)
/// are accepted for the mazes since those variants differ only in data, not in the env.
pub fn make(name: &str) -> Result<Box<dyn Env>> {
    let canonical = canonical_name(name).ok_or_else(|| Error::UnknownEnv {
        name: name.to_string(),
        known: ENV_NAMES.to_vec(),
    })?;
    if let Some(task) = locomotion::Task::from_name(canonical) {
        return Ok(Box::new(locomotion::Locomotion::new(task)?));
    }
    if let Some(layout) = canonical.strip_prefix("maze2d-") {
        return Ok(Box::new(maze2d::PointMaze::new(
            maze::MazeLayout::from_name(layout).unwrap(),
        )?));
    }
    if let Some(layout) = canonical.strip_prefix("antmaze-") {
        return Ok(Box::new(antmaze::AntMaze::new(
            maze::MazeLayout::from_name(layout).unwrap(),
        )?));
    }
    if canonical == hiro_antmaze::NAME {
        return Ok(Box::new(hiro_antmaze::HiroAntMaze::new()?));
    }
    if canonical == ant_reacher::NAME {
        return Ok(Box::new(ant_reacher::AntReacher::new()?));
    }
    unreachable!("ENV_NAMES and make() disagree on {canonical}")
}

/// Maps a user-facing name (possibly with a D4RL suffix) to an entry of `ENV_NAMES`.
pub fn canonical_name(name: &str) -> Option<&'static str> {
    let lower = name.trim().to_ascii_lowercase();
    let mut base = lower.as_str();
    for suffix in [
        "-v0",
        "-v1",
        "-v2",
        "-v3",
        "-v4",
        "-dense",
        "-diverse",
        "-play",
        "-random",
        "-medium-replay",
        "-medium-expert",
        "-expert",
        "-replay",
    ] {
        if base.len() > suffix.len() && (base.starts_with("maze2d") || base.starts_with("antmaze"))
        {
            base = base.strip_suffix(suffix).unwrap_or(base);
        }
    }
    let base = base.strip_suffix("-v4").unwrap_or(base);
    let base = match base {
        "half-cheetah" | "half_cheetah" | "cheetah" => "halfcheetah",
        "invertedpendulum" | "inverted_pendulum" => "inverted-pendulum",
        other => other,
    };
    ENV_NAMES.iter().copied().find(|n| *n == base)
}

/// Shared action check: right length, every value finite.
pub(crate) fn check_action(spec: &EnvSpec, action: &[f32]) -> Result<()> {
    if action.len() != spec.act_dim {
        return Err(Error::ActionDim {
            env: spec.name,
            expected: spec.act_dim,
            got: action.len(),
        });
    }
    if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
        return Err(Error::NonFiniteAction {
            env: spec.name,
            index,
            value,
        });
    }
    Ok(())
}

/// Seeds the per-reset RNG. SplitMix-style mixing so nearby seeds give unrelated streams.
pub(crate) fn reset_rng(seed: u64) -> SmallRng {
    use rand::SeedableRng;
    SmallRng::seed_from_u64(seed ^ 0x9E37_79B9_7F4A_7C15)
}

/// One standard-normal draw (reset noise).
pub(crate) fn standard_normal(rng: &mut SmallRng) -> f64 {
    use rand_distr::Distribution;
    rand_distr::StandardNormal.sample(rng)
}
