//! `ant-reacher`: antmaze's ant walking to an xy waypoint in an open arena, the task that
//! D4RL's (unpublished) goal-reaching ant solved before it drove the ant through the mazes to
//! collect the antmaze datasets.
//!
//! - ant: D4RL's (`d4rl_ant.xml`, as `antmaze.rs`): RK4 0.02 s × frame skip 5, motors ±30,
//!   the same action map and the same 29-d state (qpos[:15] ++ qvel[:14]), on its 80 × 80 m
//!   floor with no walls;
//! - obs (31) = that state ++ the goal xy (absolute), so every row says what it was asked;
//!   the policy itself sees [`policy_input`], the same state in the torso's heading frame with
//!   the goal relative to the torso, which does not change when the ant is moved or turned,
//!   so one controller serves every maze cell (antmaze-large reaches x = 28 m);
//! - reset: D4RL's ant reset (qpos0 + U(±0.1), qvel 0.1·N(0, 1)) turned to a heading
//!   ψ ~ U(−π, π), and a goal at distance U(1, 5) m in a uniform direction;
//! - r = (d_t − d_{t+1}) / dt + 10·[d_{t+1} ≤ 0.5] with d the distance to the goal
//!   ([`reward`]): the speed towards the goal (potential-based, so it does not change which
//!   policies are optimal) and a bonus for arriving; the episode terminates on arrival,
//!   success = arrived, truncated after 150 steps (15 s).

use super::antmaze::{SUCCESS_RADIUS, ant_ctrl, ant_reset_state};
use super::maze2d::set_goal_checked;
use super::sim::Sim;
use super::{Env, EnvSpec, GoalSpec, StepOutcome, check_action, reset_rng};
use crate::error::{Error, Result};
use rand::Rng;
use rand::rngs::SmallRng;

pub const NAME: &str = "ant-reacher";
/// The ant's state (D4RL's antmaze observation).
pub const STATE_DIM: usize = 29;
/// The env's observation: the state and the goal xy.
pub const OBS_DIM: usize = STATE_DIM + 2;
/// What the policy sees ([`policy_input`]).
pub const POLICY_INPUT_DIM: usize = 29;
pub const EPISODE_STEPS: usize = 150;
/// Goals are drawn this far from the start (m).
pub const GOAL_DISTANCE: (f64, f64) = (1.0, 5.0);
/// The relative goal the policy sees is clipped to this length (m): farther waypoints (the
/// maze collector's can be ~6 m off) are seen at the edge of the trained range, same
/// direction.
pub const MAX_GOAL_INPUT: f32 = 5.0;
/// Reward for arriving within [`SUCCESS_RADIUS`].
pub const ARRIVAL_BONUS: f32 = 10.0;

/// Whether an ant state's torso is upside down: the z of its up axis, 1 − 2(x² + y²) for
/// the orientation quaternion (w, x, y, z) at `state[3..7]`, is negative. A flipped ant
/// cannot right itself: the way its episodes fail.
pub fn upside_down(state: &[f32]) -> bool {
    let n2 = state[3..7].iter().map(|q| q * q).sum::<f32>().max(1e-12);
    1.0 - 2.0 * (state[4] * state[4] + state[5] * state[5]) / n2 < 0.0
}

/// Yaw ψ of a MuJoCo quaternion (w, x, y, z), normalised first (D4RL's reset leaves it
/// unnormalised).
pub fn yaw(q: &[f32]) -> f32 {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        .sqrt()
        .max(1e-8);
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// Hamilton product a ⊗ b of (w, x, y, z) quaternions.
fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// (x, y) turned by −ψ: a world vector in the frame of a torso heading ψ.
fn to_heading_frame(v: [f32; 2], psi: f32) -> [f32; 2] {
    let (s, c) = psi.sin_cos();
    [c * v[0] + s * v[1], -s * v[0] + c * v[1]]
}

/// The controller's input for ant state `state` (29: qpos[:15] ++ qvel[:14]) and goal xy
/// `goal`, into `out` (29), all in the torso's heading frame:
/// z, the orientation with the heading taken out (4), the joint angles (8), the planar
/// velocity (2), the vertical velocity, the angular velocity (3; MuJoCo keeps a free
/// joint's in the body frame already), the joint velocities (8), and goal − xy (2, clipped
/// to [`MAX_GOAL_INPUT`] m).
pub fn policy_input(state: &[f32], goal: &[f32], out: &mut [f32]) {
    debug_assert!(state.len() >= STATE_DIM && goal.len() == 2 && out.len() == POLICY_INPUT_DIM);
    let q = &state[3..7];
    let psi = yaw(q);
    let half = -(psi as f64) / 2.0;
    let level = quat_mul(
        [half.cos(), 0.0, 0.0, half.sin()],
        [q[0] as f64, q[1] as f64, q[2] as f64, q[3] as f64],
    );
    out[0] = state[2];
    for (o, v) in out[1..5].iter_mut().zip(level) {
        *o = v as f32;
    }
    out[5..13].copy_from_slice(&state[7..15]);
    let v = to_heading_frame([state[15], state[16]], psi);
    out[13..15].copy_from_slice(&v);
    out[15..27].copy_from_slice(&state[17..29]);
    let mut g = to_heading_frame([goal[0] - state[0], goal[1] - state[1]], psi);
    let len = (g[0] * g[0] + g[1] * g[1]).sqrt();
    if len > MAX_GOAL_INPUT {
        g = [g[0] * MAX_GOAL_INPUT / len, g[1] * MAX_GOAL_INPUT / len];
    }
    out[27..29].copy_from_slice(&g);
}

/// The reward of a step from xy `from` to xy `to` towards `goal`, with control period `dt`,
/// and whether it arrived (the env's reward, and hindsight relabeling's for any goal).
pub fn reward(from: &[f32], to: &[f32], goal: &[f32], dt: f32) -> (f32, bool) {
    let dist = |p: &[f32]| ((p[0] - goal[0]).powi(2) + (p[1] - goal[1]).powi(2)).sqrt();
    let (before, after) = (dist(from), dist(to));
    let arrived = after <= SUCCESS_RADIUS as f32;
    let bonus = if arrived { ARRIVAL_BONUS } else { 0.0 };
    ((before - after) / dt + bonus, arrived)
}

pub struct AntReacher {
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

impl AntReacher {
    pub fn new() -> Result<Self> {
        let ant = super::assets::read_model("d4rl_ant.xml")?;
        let sim = Sim::from_xml_string(NAME, "D4RL ant, open floor", &ant, 5)?;
        let ranges = sim.ctrl_range();
        let spec = EnvSpec {
            name: NAME,
            reference: "D4RL 1.1 antmaze ant (no maze), xy waypoints; MuJoCo 3.17.0",
            obs_dim: OBS_DIM,
            act_dim: sim.nu(),
            action_low: vec![-1.0; sim.nu()],
            action_high: vec![1.0; sim.nu()],
            max_episode_steps: EPISODE_STEPS,
            dt: sim.dt(),
            goal: Some(GoalSpec {
                obs_indices: vec![0, 1],
                success_radius: SUCCESS_RADIUS as f32,
            }),
        };
        let mut env = Self {
            spec,
            init_qpos: sim.init_qpos(),
            ctrl_lo: ranges.iter().map(|r| r[0]).collect(),
            ctrl_hi: ranges.iter().map(|r| r[1]).collect(),
            ctrl: vec![0.0; sim.nu()],
            goal: [GOAL_DISTANCE.0, 0.0],
            goal_f32: [GOAL_DISTANCE.0 as f32, 0.0],
            elapsed: 0,
            sim,
        };
        let (q, v) = (env.init_qpos.clone(), vec![0.0; env.sim.nv()]);
        env.sim.reset_to(&q, &v)?;
        Ok(env)
    }

    fn xy(&self) -> [f32; 2] {
        let q = self.sim.qpos();
        [q[0] as f32, q[1] as f32]
    }

    /// A goal U(1, 5) m from `from` in a uniform direction.
    fn draw_goal(from: [f64; 2], rng: &mut SmallRng) -> [f64; 2] {
        let angle = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let dist = rng.random_range(GOAL_DISTANCE.0..GOAL_DISTANCE.1);
        [from[0] + dist * angle.cos(), from[1] + dist * angle.sin()]
    }
}

impl Env for AntReacher {
    fn sim(&self) -> &Sim {
        &self.sim
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset_into(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = reset_rng(seed);
        let (mut qpos, qvel) = ant_reset_state(&self.init_qpos, self.sim.nv(), &mut rng);
        let psi = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let turned = quat_mul(
            [(psi / 2.0).cos(), 0.0, 0.0, (psi / 2.0).sin()],
            [qpos[3], qpos[4], qpos[5], qpos[6]],
        );
        qpos[3..7].copy_from_slice(&turned);
        self.sim
            .reset_to(&qpos, &qvel)
            .expect("ant state has the model's dims");
        self.goal = Self::draw_goal([qpos[0], qpos[1]], &mut rng);
        self.goal_f32 = [self.goal[0] as f32, self.goal[1] as f32];
        self.elapsed = 0;
        self.observe(obs);
    }

    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome> {
        check_action(&self.spec, action)?;
        let from = self.xy();
        ant_ctrl(action, &self.ctrl_lo, &self.ctrl_hi, &mut self.ctrl);
        self.sim.step(&self.ctrl);
        self.elapsed += 1;
        self.observe(obs);
        let (r, arrived) = reward(&from, &self.xy(), &self.goal_f32, self.spec.dt as f32);
        Ok(StepOutcome {
            reward: r,
            terminated: arrived,
            truncated: self.elapsed >= self.spec.max_episode_steps,
            success: Some(arrived),
        })
    }

    fn observe(&self, obs: &mut [f32]) {
        let (q, v) = (self.sim.qpos(), self.sim.qvel());
        for (o, &x) in obs.iter_mut().zip(q[..15].iter().chain(&v[..14])) {
            *o = x as f32;
        }
        obs[STATE_DIM..OBS_DIM].copy_from_slice(&self.goal_f32);
    }

    sim_state_methods!();

    fn desired_goal(&self) -> Option<&[f32]> {
        Some(&self.goal_f32)
    }

    fn set_desired_goal(&mut self, goal: &[f32]) -> Result<()> {
        set_goal_checked(self.spec.name, goal, &mut self.goal, &mut self.goal_f32)
    }

    fn goal_state(&self) -> Option<[f64; 2]> {
        Some(self.goal)
    }

    fn set_goal_state(&mut self, goal: [f64; 2]) -> Result<()> {
        if !(goal[0].is_finite() && goal[1].is_finite()) {
            return Err(Error::Model {
                env: NAME,
                message: format!("goal {goal:?} is not finite"),
            });
        }
        self.goal = goal;
        self.goal_f32 = [goal[0] as f32, goal[1] as f32];
        Ok(())
    }

    fn sample_eval_goal(&self, rng: &mut SmallRng) -> Option<Vec<f32>> {
        let q = self.sim.qpos();
        let g = Self::draw_goal([q[0], q[1]], rng);
        Some(vec![g[0] as f32, g[1] as f32])
    }
}
