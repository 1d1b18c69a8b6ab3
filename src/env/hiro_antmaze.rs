//! HIRO's Ant Maze task (`hiro-antmaze`; Nachum et al. 2018, "Data-Efficient Hierarchical
//! Reinforcement Learning", §5 and Appendix C; the `AntMaze` env of their `efficient-hrl`
//! code).
//!
//! The U-maze of D4RL's `antmaze-umaze` (the same wall grid, `maze::MazeLayout::UMaze`) at
//! HIRO's size scaling 8: cells are 8 m, world (x, y) = (col·8 − 8, row·8 − 8), so the ant
//! starts at the origin (cell (1, 1)) and the evaluation target (0, 16) is the centre of cell
//! (3, 1), around the U's bend. Walls are 4 m tall (maze height 0.5 × scaling 8).
//! - ant: D4RL's ant (which descends from efficient-hrl's), RK4 0.02 s × frame skip 5, motors
//!   ±30; action a ∈ [−1, 1] mapped linearly onto the ctrl range as in `antmaze.rs`;
//! - obs = qpos[:15] ++ qvel[:14] (29): xy first, so HIRO's goal space (the first 15
//!   dimensions: position, orientation, joint angles) is a prefix;
//! - r = −||xy − (0, 16)|| (HIRO's negative-distance reward for the maze tasks);
//! - no termination; 500-step episodes (truncated);
//! - `success` = within distance 5 of (0, 16) after the step; HIRO counts an episode as a
//!   success when its final state is, which is what the online evaluation reads;
//! - reset: qpos0 + U(±0.1), qvel 0.1·N(0, 1) (efficient-hrl's ant reset).

use super::antmaze::{ant_ctrl, ant_reset_state};
use super::maze::{MazeFrame, MazeGrid, MazeLayout, ant_arena_xml};
use super::sim::Sim;
use super::{Env, EnvSpec, GoalSpec, StepOutcome, check_action, reset_rng};
use crate::error::{Error, Result};
use rand::rngs::SmallRng;

pub const NAME: &str = "hiro-antmaze";
/// HIRO's evaluation target.
pub const TARGET: [f64; 2] = [0.0, 16.0];
/// Success radius around the target.
pub const SUCCESS_DISTANCE: f64 = 5.0;
pub const EPISODE_STEPS: usize = 500;
/// HIRO's maze frame: 8 m cells, start cell (1, 1) at the origin.
pub const FRAME: MazeFrame = MazeFrame {
    scale: 8.0,
    origin: [-8.0, -8.0],
    x_is_row: false,
};

pub struct HiroAntMaze {
    grid: MazeGrid,
    spec: EnvSpec,
    sim: Sim,
    init_qpos: Vec<f64>,
    ctrl_lo: Vec<f64>,
    ctrl_hi: Vec<f64>,
    ctrl: Vec<f64>,
    target_f32: [f32; 2],
    elapsed: usize,
}

impl HiroAntMaze {
    pub fn new() -> Result<Self> {
        let grid = MazeLayout::UMaze.grid();
        let ant = super::assets::read_model("d4rl_ant.xml")?;
        let xml = ant_arena_xml(&ant, &grid, FRAME, 2.0).ok_or_else(|| Error::Model {
            env: NAME,
            message: "d4rl_ant.xml has no </worldbody>; rerun tools/setup".into(),
        })?;
        let sim = Sim::from_xml_string(NAME, "D4RL ant + HIRO U-maze (scale 8)", &xml, 5)?;
        let ranges = sim.ctrl_range();
        let spec = EnvSpec {
            name: NAME,
            reference: "HIRO (Nachum et al. 2018) Ant Maze, efficient-hrl semantics, MuJoCo 3.17.0",
            obs_dim: 29,
            act_dim: sim.nu(),
            action_low: vec![-1.0; sim.nu()],
            action_high: vec![1.0; sim.nu()],
            max_episode_steps: EPISODE_STEPS,
            dt: sim.dt(),
            goal: Some(GoalSpec {
                obs_indices: vec![0, 1],
                success_radius: SUCCESS_DISTANCE as f32,
            }),
        };
        let mut env = Self {
            grid,
            spec,
            init_qpos: sim.init_qpos(),
            ctrl_lo: ranges.iter().map(|r| r[0]).collect(),
            ctrl_hi: ranges.iter().map(|r| r[1]).collect(),
            ctrl: vec![0.0; sim.nu()],
            target_f32: [TARGET[0] as f32, TARGET[1] as f32],
            elapsed: 0,
            sim,
        };
        let (q, v) = (env.init_qpos.clone(), vec![0.0; env.sim.nv()]);
        env.sim.reset_to(&q, &v)?;
        Ok(env)
    }

    pub fn grid(&self) -> &MazeGrid {
        &self.grid
    }

    pub fn frame(&self) -> MazeFrame {
        FRAME
    }

    /// ||xy − target||.
    pub fn distance(&self) -> f64 {
        let q = self.sim.qpos();
        ((q[0] - TARGET[0]).powi(2) + (q[1] - TARGET[1]).powi(2)).sqrt()
    }
}

impl Env for HiroAntMaze {
    fn sim(&self) -> &Sim {
        &self.sim
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset_into(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = reset_rng(seed);
        let (qpos, qvel) = ant_reset_state(&self.init_qpos, self.sim.nv(), &mut rng);
        self.sim
            .reset_to(&qpos, &qvel)
            .expect("ant state has the model's dims");
        self.elapsed = 0;
        self.observe(obs);
    }

    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome> {
        check_action(&self.spec, action)?;
        ant_ctrl(action, &self.ctrl_lo, &self.ctrl_hi, &mut self.ctrl);
        self.sim.step(&self.ctrl);
        self.elapsed += 1;
        self.observe(obs);
        let d = self.distance();
        Ok(StepOutcome {
            reward: -d as f32,
            terminated: false,
            truncated: self.elapsed >= self.spec.max_episode_steps,
            success: Some(d <= SUCCESS_DISTANCE),
        })
    }

    fn observe(&self, obs: &mut [f32]) {
        let (q, v) = (self.sim.qpos(), self.sim.qvel());
        for (o, &x) in obs.iter_mut().zip(q[..15].iter().chain(&v[..14])) {
            *o = x as f32;
        }
    }

    sim_state_methods!();

    fn desired_goal(&self) -> Option<&[f32]> {
        Some(&self.target_f32)
    }

    fn set_desired_goal(&mut self, _goal: &[f32]) -> Result<()> {
        Err(Error::Model {
            env: NAME,
            message: "the target is fixed at (0, 16) (HIRO's evaluation task); for other goals use antmaze-umaze".into(),
        })
    }

    fn sample_eval_goal(&self, _rng: &mut SmallRng) -> Option<Vec<f32>> {
        Some(self.target_f32.to_vec())
    }
}
