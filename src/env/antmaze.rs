//! D4RL antmaze (`antmaze-umaze`, `antmaze-medium`, `antmaze-large`; the `-diverse`/`-play`
//! variants differ only in their datasets).
//!
//! D4RL's ant (not Gymnasium's): RK4 at 0.02 s × frame skip 5, motors ±30 at gear 1, contacts
//! with solref ".02 1" and solimp ".8 .8 .01", in an arena of 4 m cells with 2 m walls.
//! Semantics of `AntMazeEnv` with `eval=True, reward_type='sparse', v2_resets=True` wrapped in
//! `NormalizedBoxEnv`:
//! - action a ∈ [−1, 1] is mapped to ctrl = clip(lo + (a + 1)/2 · (hi − lo), lo, hi), in f64
//!   with lo/hi = ∓30 from the actuators' ctrlrange (the same formula, so the same bits);
//! - obs = qpos[:15] ++ qvel[:14] (29);
//! - r = 1 if ||qpos[:2] − goal|| <= 0.5 else 0; the episode terminates on success;
//! - truncated after 700 (umaze) / 1000 steps;
//! - reset: qpos0 + U(±0.1), qvel 0.1·N(0, 1), and a new evaluation goal: goal cell centre
//!   + U(0, 1) + U(0, 0.5) per axis (clamped at 0), as the v2 envs do per episode.

use super::maze::{MazeFrame, MazeGrid, MazeLayout, antmaze_xml, uniform};
use super::maze2d::set_goal_checked;
use super::sim::Sim;
use super::{Env, EnvSpec, GoalSpec, StepOutcome, check_action, reset_rng, standard_normal};
use crate::error::{Error, Result};
use rand::Rng;
use rand::rngs::SmallRng;

pub const SUCCESS_RADIUS: f64 = 0.5;

pub struct AntMaze {
    layout: MazeLayout,
    grid: MazeGrid,
    spec: EnvSpec,
    sim: Sim,
    init_qpos: Vec<f64>,
    ctrl_lo: Vec<f64>,
    ctrl_hi: Vec<f64>,
    ctrl: Vec<f64>,
    goal: [f64; 2],
    goal_f32: [f32; 2],
    elapsed: usize,
}

impl AntMaze {
    pub fn new(layout: MazeLayout) -> Result<Self> {
        let name = match layout {
            MazeLayout::UMaze => "antmaze-umaze",
            MazeLayout::Medium => "antmaze-medium",
            MazeLayout::Large => "antmaze-large",
        };
        let grid = layout.grid();
        let ant = super::assets::read_model("d4rl_ant.xml")?;
        let xml = antmaze_xml(&ant, &grid).ok_or_else(|| Error::Model {
            env: name,
            message: "d4rl_ant.xml has no </worldbody>; rerun tools/setup".into(),
        })?;
        let sim = Sim::from_xml_string(name, "D4RL ant + generated maze arena", &xml, 5)?;
        let ranges = sim.ctrl_range();
        let spec = EnvSpec {
            name,
            reference: "D4RL 1.1 antmaze-v2 (eval, sparse), MuJoCo 3.17.0",
            obs_dim: 29,
            act_dim: sim.nu(),
            action_low: vec![-1.0; sim.nu()],
            action_high: vec![1.0; sim.nu()],
            max_episode_steps: if layout == MazeLayout::UMaze {
                700
            } else {
                1000
            },
            dt: sim.dt(),
            goal: Some(GoalSpec {
                obs_indices: vec![0, 1],
                success_radius: SUCCESS_RADIUS as f32,
            }),
        };
        let init_qpos = sim.init_qpos();
        let goal = MazeFrame::ANTMAZE.cell_center(layout.antmaze_goal_cell());
        let mut env = Self {
            layout,
            grid,
            spec,
            init_qpos,
            ctrl_lo: ranges.iter().map(|r| r[0]).collect(),
            ctrl_hi: ranges.iter().map(|r| r[1]).collect(),
            ctrl: vec![0.0; sim.nu()],
            goal,
            goal_f32: [goal[0] as f32, goal[1] as f32],
            elapsed: 0,
            sim,
        };
        let (q, v) = (env.init_qpos.clone(), vec![0.0; env.sim.nv()]);
        env.sim.reset_to(&q, &v)?;
        Ok(env)
    }

    pub fn layout(&self) -> MazeLayout {
        self.layout
    }

    pub fn grid(&self) -> &MazeGrid {
        &self.grid
    }

    pub fn frame(&self) -> MazeFrame {
        MazeFrame::ANTMAZE
    }

    /// D4RL's evaluation goal sampler for this layout.
    pub fn eval_goal(layout: MazeLayout, rng: &mut SmallRng) -> [f64; 2] {
        Self::eval_goal_at(layout.antmaze_goal_cell(), rng)
    }

    /// D4RL's goal sampler around any cell: centre + U(0, 1) + U(0, 0.5) per axis, ≥ 0.
    pub fn eval_goal_at(cell: (usize, usize), rng: &mut SmallRng) -> [f64; 2] {
        let [cx, cy] = MazeFrame::ANTMAZE.cell_center(cell);
        let x = cx + uniform(rng, 0.0, 1.0) + uniform(rng, 0.0, 0.5);
        let y = cy + uniform(rng, 0.0, 1.0) + uniform(rng, 0.0, 0.5);
        [x.max(0.0), y.max(0.0)]
    }

    fn at_goal(&self) -> bool {
        let q = self.sim.qpos();
        ((q[0] - self.goal[0]).powi(2) + (q[1] - self.goal[1]).powi(2)).sqrt() <= SUCCESS_RADIUS
    }
}

impl Env for AntMaze {
    fn sim(&self) -> &Sim {
        &self.sim
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset_into(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = reset_rng(seed);
        let goal = Self::eval_goal(self.layout, &mut rng);
        self.goal = goal;
        self.goal_f32 = [goal[0] as f32, goal[1] as f32];
        let (qpos, qvel) = ant_reset_state(&self.init_qpos, self.sim.nv(), &mut rng);
        self.sim
            .reset_to(&qpos, &qvel)
            .expect("antmaze state has the model's dims");
        self.elapsed = 0;
        self.observe(obs);
    }

    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome> {
        check_action(&self.spec, action)?;
        ant_ctrl(action, &self.ctrl_lo, &self.ctrl_hi, &mut self.ctrl);
        self.sim.step(&self.ctrl);
        self.elapsed += 1;
        self.observe(obs);
        let success = self.at_goal();
        Ok(StepOutcome {
            reward: if success { 1.0 } else { 0.0 },
            terminated: success,
            truncated: self.elapsed >= self.spec.max_episode_steps,
            success: Some(success),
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
        Some(&self.goal_f32)
    }

    fn goal_state(&self) -> Option<[f64; 2]> {
        Some(self.goal)
    }

    fn set_goal_state(&mut self, goal: [f64; 2]) -> Result<()> {
        self.goal = goal;
        self.goal_f32 = [goal[0] as f32, goal[1] as f32];
        Ok(())
    }

    fn set_desired_goal(&mut self, goal: &[f32]) -> Result<()> {
        set_goal_checked(self.spec.name, goal, &mut self.goal, &mut self.goal_f32)
    }

    fn sample_eval_goal(&self, rng: &mut SmallRng) -> Option<Vec<f32>> {
        let [x, y] = Self::eval_goal(self.layout, rng);
        Some(vec![x as f32, y as f32])
    }
}

/// D4RL's ant reset (shared with `hiro_antmaze`): qpos0 + U(±0.1) on every entry (the
/// quaternion left unnormalised, as D4RL does), qvel 0.1·N(0, 1).
pub(crate) fn ant_reset_state(
    init_qpos: &[f64],
    nv: usize,
    rng: &mut rand::rngs::SmallRng,
) -> (Vec<f64>, Vec<f64>) {
    let qpos = init_qpos
        .iter()
        .map(|q| q + rng.random_range(-0.1..0.1))
        .collect();
    let qvel = (0..nv).map(|_| 0.1 * standard_normal(rng)).collect();
    (qpos, qvel)
}

/// D4RL's NormalizedBoxEnv action map: the affine map of the *unclipped* action a ∈ [−1, 1]
/// onto [lo, hi], then clipped.
pub(crate) fn ant_ctrl(action: &[f32], lo: &[f64], hi: &[f64], ctrl: &mut [f64]) {
    for (i, &a) in action.iter().enumerate() {
        let (lo, hi) = (lo[i], hi[i]);
        ctrl[i] = (lo + (a as f64 + 1.0) * 0.5 * (hi - lo)).clamp(lo, hi);
    }
}
