//! D4RL maze2d: a point mass in a maze (`maze2d-umaze`, `maze2d-medium`, `maze2d-large`).
//!
//! Semantics of D4RL's `MazeEnv` (sparse reward, the v1 datasets):
//! - obs = qpos ++ qvel (4), qpos in D4RL's (row, col) frame;
//! - step: a ← clip(a, −1, 1); qvel ← clip(qvel, ±5); ctrl = a; one `mj_step` (dt 0.01);
//! - r = 1 if ||obs[0:2] − target|| <= 0.5 else 0, with the post-step observation;
//! - never terminates; truncated after 300 / 600 / 800 steps;
//! - reset: a random free cell + U(±0.1) on qpos, qvel = 0.1·N(0, 1);
//! - the evaluation target is fixed: umaze (1, 1), medium (6, 6), large (7, 9).

use super::maze::{MazeFrame, MazeGrid, MazeLayout, maze2d_xml};
use super::sim::Sim;
use super::{Env, EnvSpec, GoalSpec, StepOutcome, check_action, reset_rng, standard_normal};
use crate::error::{Error, Result};
use rand::Rng;
use rand::rngs::SmallRng;

pub const SUCCESS_RADIUS: f64 = 0.5;
const QVEL_LIMIT: f64 = 5.0;

pub struct PointMaze {
    layout: MazeLayout,
    grid: MazeGrid,
    spec: EnvSpec,
    sim: Sim,
    target: [f64; 2],
    target_f32: [f32; 2],
    ctrl: [f64; 2],
    elapsed: usize,
}

impl PointMaze {
    pub fn new(layout: MazeLayout) -> Result<Self> {
        let name = match layout {
            MazeLayout::UMaze => "maze2d-umaze",
            MazeLayout::Medium => "maze2d-medium",
            MazeLayout::Large => "maze2d-large",
        };
        let grid = layout.grid();
        let sim = Sim::from_xml_string(name, "generated maze2d arena", &maze2d_xml(&grid), 1)?;
        let spec = EnvSpec {
            name,
            reference: "D4RL 1.1 maze2d (sparse), MuJoCo 3.17.0",
            obs_dim: 4,
            act_dim: 2,
            action_low: vec![-1.0; 2],
            action_high: vec![1.0; 2],
            max_episode_steps: match layout {
                MazeLayout::UMaze => 300,
                MazeLayout::Medium => 600,
                MazeLayout::Large => 800,
            },
            dt: sim.dt(),
            goal: Some(GoalSpec {
                obs_indices: vec![0, 1],
                success_radius: SUCCESS_RADIUS as f32,
            }),
        };
        let (r, c) = layout.maze2d_goal_cell();
        let target = [r as f64, c as f64];
        let mut env = Self {
            layout,
            grid,
            spec,
            sim,
            target,
            target_f32: [target[0] as f32, target[1] as f32],
            ctrl: [0.0; 2],
            elapsed: 0,
        };
        env.sim.reset_to(&[0.0; 2], &[0.0; 2])?;
        Ok(env)
    }

    pub fn layout(&self) -> MazeLayout {
        self.layout
    }

    pub fn grid(&self) -> &MazeGrid {
        &self.grid
    }

    /// The frame in which qpos (and so goals) are expressed.
    pub fn frame(&self) -> MazeFrame {
        MazeFrame::MAZE2D
    }

    fn at_target(&self) -> bool {
        let q = self.sim.qpos();
        ((q[0] - self.target[0]).powi(2) + (q[1] - self.target[1]).powi(2)).sqrt() <= SUCCESS_RADIUS
    }
}

impl Env for PointMaze {
    fn sim(&self) -> &Sim {
        &self.sim
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset_into(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = reset_rng(seed);
        let cells = self.grid.free_cells();
        let (r, c) = cells[rng.random_range(0..cells.len())];
        let qpos = [
            r as f64 + rng.random_range(-0.1..0.1),
            c as f64 + rng.random_range(-0.1..0.1),
        ];
        let mut qvel = [0.0; 2];
        for v in &mut qvel {
            *v = 0.1 * standard_normal(&mut rng);
        }
        self.sim
            .reset_to(&qpos, &qvel)
            .expect("maze2d state is 2 + 2");
        self.elapsed = 0;
        self.observe(obs);
    }

    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome> {
        check_action(&self.spec, action)?;
        for (c, &a) in self.ctrl.iter_mut().zip(action) {
            *c = (a as f64).clamp(-1.0, 1.0);
        }
        // D4RL clips the velocity through set_state (which runs mj_forward); when nothing
        // exceeds the limit that is the identity, so it is skipped.
        if self.sim.qvel().iter().any(|v| v.abs() > QVEL_LIMIT) {
            let qpos = [self.sim.qpos()[0], self.sim.qpos()[1]];
            let qvel = [
                self.sim.qvel()[0].clamp(-QVEL_LIMIT, QVEL_LIMIT),
                self.sim.qvel()[1].clamp(-QVEL_LIMIT, QVEL_LIMIT),
            ];
            self.sim.set_state(&qpos, &qvel)?;
        }
        self.sim.step(&self.ctrl);
        self.elapsed += 1;
        self.observe(obs);
        let success = self.at_target();
        Ok(StepOutcome {
            reward: if success { 1.0 } else { 0.0 },
            terminated: false,
            truncated: self.elapsed >= self.spec.max_episode_steps,
            success: Some(success),
        })
    }

    fn observe(&self, obs: &mut [f32]) {
        let (q, v) = (self.sim.qpos(), self.sim.qvel());
        obs[0] = q[0] as f32;
        obs[1] = q[1] as f32;
        obs[2] = v[0] as f32;
        obs[3] = v[1] as f32;
    }

    sim_state_methods!();

    fn desired_goal(&self) -> Option<&[f32]> {
        Some(&self.target_f32)
    }

    fn goal_state(&self) -> Option<[f64; 2]> {
        Some(self.target)
    }

    fn set_goal_state(&mut self, goal: [f64; 2]) -> Result<()> {
        self.target = goal;
        self.target_f32 = [goal[0] as f32, goal[1] as f32];
        Ok(())
    }

    fn set_desired_goal(&mut self, goal: &[f32]) -> Result<()> {
        set_goal_checked(self.spec.name, goal, &mut self.target, &mut self.target_f32)
    }

    /// maze2d evaluates on its fixed target (D4RL's `G` cell).
    fn sample_eval_goal(&self, _rng: &mut SmallRng) -> Option<Vec<f32>> {
        let (r, c) = self.layout.maze2d_goal_cell();
        Some(vec![r as f32, c as f32])
    }
}

/// Shared by both maze families: validate and store a 2-d goal.
pub(crate) fn set_goal_checked(
    env: &'static str,
    goal: &[f32],
    f64_goal: &mut [f64; 2],
    f32_goal: &mut [f32; 2],
) -> Result<()> {
    if goal.len() != 2 {
        return Err(Error::StateDim {
            env,
            what: "goal",
            expected: 2,
            got: goal.len(),
        });
    }
    if goal.iter().any(|g| !g.is_finite()) {
        return Err(Error::Model {
            env,
            message: format!("goal {goal:?} is not finite"),
        });
    }
    *f64_goal = [goal[0] as f64, goal[1] as f64];
    *f32_goal = [goal[0], goal[1]];
    Ok(())
}
