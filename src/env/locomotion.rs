//! Gymnasium-v4 locomotion tasks (the semantics of the D4RL v2 datasets): hopper, walker2d,
//! halfcheetah, ant, inverted-pendulum, reacher.
//!
//! Each task loads the reference MJCF from the Gymnasium 1.4.0 wheel and reproduces v4's
//! observation, reward, termination and reset noise:
//! - hopper / walker2d: obs = qpos[1:] ++ clip(qvel, ±10); r = Δx/dt + 1 − 1e-3·|a|²;
//!   healthy hopper: z > 0.7, |angle| < 0.2, |state[2:]| < 100; walker2d: 0.8 < z < 2,
//!   |angle| < 1. Reset noise U(±5e-3) on qpos and qvel.
//! - halfcheetah: obs = qpos[1:] ++ qvel; r = Δx/dt − 0.1·|a|²; never terminates; reset qpos
//!   U(±0.1), qvel 0.1·N(0,1).
//! - ant: obs = qpos[2:] ++ qvel (27); r = Δx_torso/dt + 1 − 0.5·|a|²; healthy 0.2 ≤ z ≤ 1.
//! - inverted-pendulum: obs = qpos ++ qvel; r = 1; terminates when |qpos[1]| > 0.2.
//! - reacher: r = −|fingertip − target| − |a|², computed before the step as v4 does.

use super::sim::Sim;
use super::{Env, EnvSpec, StepOutcome, check_action, reset_rng, standard_normal};
use crate::error::Result;
use rand::Rng;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Task {
    Hopper,
    Walker2d,
    HalfCheetah,
    Ant,
    InvertedPendulum,
    Reacher,
}

/// Reset noise of a task: uniform half-width on qpos, and the qvel noise kind.
enum QvelNoise {
    Uniform(f64),
    Normal(f64),
}

impl Task {
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "hopper" => Task::Hopper,
            "walker2d" => Task::Walker2d,
            "halfcheetah" => Task::HalfCheetah,
            "ant" => Task::Ant,
            "inverted-pendulum" => Task::InvertedPendulum,
            "reacher" => Task::Reacher,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Task::Hopper => "hopper",
            Task::Walker2d => "walker2d",
            Task::HalfCheetah => "halfcheetah",
            Task::Ant => "ant",
            Task::InvertedPendulum => "inverted-pendulum",
            Task::Reacher => "reacher",
        }
    }

    fn reference(self) -> &'static str {
        match self {
            Task::Hopper => "Gymnasium 1.4.0 Hopper-v4",
            Task::Walker2d => "Gymnasium 1.4.0 Walker2d-v4",
            Task::HalfCheetah => "Gymnasium 1.4.0 HalfCheetah-v4",
            Task::Ant => "Gymnasium 1.4.0 Ant-v4",
            Task::InvertedPendulum => "Gymnasium 1.4.0 InvertedPendulum-v4",
            Task::Reacher => "Gymnasium 1.4.0 Reacher-v4",
        }
    }

    fn model_file(self) -> &'static str {
        match self {
            Task::Hopper => "hopper.xml",
            Task::Walker2d => "walker2d.xml",
            Task::HalfCheetah => "half_cheetah.xml",
            Task::Ant => "ant.xml",
            Task::InvertedPendulum => "inverted_pendulum.xml",
            Task::Reacher => "reacher.xml",
        }
    }

    fn frame_skip(self) -> usize {
        match self {
            Task::Hopper | Task::Walker2d => 4,
            Task::HalfCheetah | Task::Ant => 5,
            Task::InvertedPendulum | Task::Reacher => 2,
        }
    }

    fn max_episode_steps(self) -> usize {
        match self {
            Task::Reacher => 50,
            _ => 1000,
        }
    }

    fn obs_dim(self) -> usize {
        match self {
            Task::Hopper => 11,
            Task::Walker2d | Task::HalfCheetah => 17,
            Task::Ant => 27,
            Task::InvertedPendulum => 4,
            Task::Reacher => 11,
        }
    }

    fn reset_noise(self) -> (f64, QvelNoise) {
        match self {
            Task::Hopper | Task::Walker2d => (5e-3, QvelNoise::Uniform(5e-3)),
            Task::HalfCheetah | Task::Ant => (0.1, QvelNoise::Normal(0.1)),
            Task::InvertedPendulum => (0.01, QvelNoise::Uniform(0.01)),
            Task::Reacher => (0.1, QvelNoise::Uniform(5e-3)),
        }
    }
}

pub struct Locomotion {
    task: Task,
    spec: EnvSpec,
    sim: Sim,
    init_qpos: Vec<f64>,
    ctrl: Vec<f64>,
    elapsed: usize,
    /// Ant: torso; reacher: fingertip.
    body_a: usize,
    /// Reacher: target.
    body_b: usize,
}

impl Locomotion {
    pub fn new(task: Task) -> Result<Self> {
        let xml = super::assets::read_model(task.model_file())?;
        let sim = Sim::from_xml_string(task.name(), task.model_file(), &xml, task.frame_skip())?;
        let ranges = sim.ctrl_range();
        let (body_a, body_b) = match task {
            Task::Ant => (sim.body_id("torso")?, 0),
            Task::Reacher => (sim.body_id("fingertip")?, sim.body_id("target")?),
            _ => (0, 0),
        };
        let spec = EnvSpec {
            name: task.name(),
            reference: task.reference(),
            obs_dim: task.obs_dim(),
            act_dim: sim.nu(),
            action_low: ranges.iter().map(|r| r[0] as f32).collect(),
            action_high: ranges.iter().map(|r| r[1] as f32).collect(),
            max_episode_steps: task.max_episode_steps(),
            dt: sim.dt(),
            goal: None,
        };
        let init_qpos = sim.init_qpos();
        let ctrl = vec![0.0; sim.nu()];
        let mut env = Self {
            task,
            spec,
            sim,
            init_qpos,
            ctrl,
            elapsed: 0,
            body_a,
            body_b,
        };
        let (qpos, qvel) = (env.init_qpos.clone(), vec![0.0; env.sim.nv()]);
        env.sim.reset_to(&qpos, &qvel)?;
        Ok(env)
    }

    pub fn task(&self) -> Task {
        self.task
    }

    fn is_healthy(&self) -> bool {
        let (q, v) = (self.sim.qpos(), self.sim.qvel());
        match self.task {
            Task::Hopper => {
                let (z, angle) = (q[1], q[2]);
                let state_ok = q[2..].iter().chain(v).all(|&s| -100.0 < s && s < 100.0);
                state_ok && z > 0.7 && -0.2 < angle && angle < 0.2
            }
            Task::Walker2d => {
                let (z, angle) = (q[1], q[2]);
                0.8 < z && z < 2.0 && -1.0 < angle && angle < 1.0
            }
            Task::Ant => q.iter().chain(v).all(|s| s.is_finite()) && (0.2..=1.0).contains(&q[2]),
            Task::InvertedPendulum => q.iter().chain(v).all(|s| s.is_finite()) && q[1].abs() <= 0.2,
            Task::HalfCheetah | Task::Reacher => true,
        }
    }
}

impl Env for Locomotion {
    fn sim(&self) -> &Sim {
        &self.sim
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset_into(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = reset_rng(seed);
        let (pos_noise, vel_noise) = self.task.reset_noise();
        let mut qpos: Vec<f64> = self
            .init_qpos
            .iter()
            .map(|q| q + rng.random_range(-pos_noise..pos_noise))
            .collect();
        let mut qvel: Vec<f64> = (0..self.sim.nv())
            .map(|_| match vel_noise {
                QvelNoise::Uniform(h) => rng.random_range(-h..h),
                QvelNoise::Normal(s) => s * standard_normal(&mut rng),
            })
            .collect();
        if self.task == Task::Reacher {
            // Target uniform in the disk of radius 0.2, by rejection as v4 does.
            let goal = loop {
                let g: [f64; 2] = [rng.random_range(-0.2..0.2), rng.random_range(-0.2..0.2)];
                if (g[0] * g[0] + g[1] * g[1]).sqrt() < 0.2 {
                    break g;
                }
            };
            let n = qpos.len();
            qpos[n - 2..].copy_from_slice(&goal);
            let m = qvel.len();
            qvel[m - 2..].fill(0.0);
        }
        self.sim
            .reset_to(&qpos, &qvel)
            .expect("reset state has the model's dims");
        self.elapsed = 0;
        self.observe(obs);
    }

    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome> {
        check_action(&self.spec, action)?;
        for (c, &a) in self.ctrl.iter_mut().zip(action) {
            *c = a as f64;
        }
        let act_sq: f64 = self.ctrl.iter().map(|a| a * a).sum();
        let dt = self.sim.dt();
        let reward = match self.task {
            Task::Hopper | Task::Walker2d | Task::HalfCheetah => {
                let x_before = self.sim.qpos()[0];
                self.sim.step(&self.ctrl);
                let forward = (self.sim.qpos()[0] - x_before) / dt;
                let ctrl_cost = if self.task == Task::HalfCheetah {
                    0.1
                } else {
                    1e-3
                } * act_sq;
                // Healthy reward is paid every step: v4 terminates when unhealthy.
                let healthy = if self.task == Task::HalfCheetah {
                    0.0
                } else {
                    1.0
                };
                forward + healthy - ctrl_cost
            }
            Task::Ant => {
                let x_before = self.sim.body_xpos(self.body_a)[0];
                self.sim.step(&self.ctrl);
                let forward = (self.sim.body_xpos(self.body_a)[0] - x_before) / dt;
                forward + 1.0 - 0.5 * act_sq
            }
            Task::InvertedPendulum => {
                self.sim.step(&self.ctrl);
                1.0
            }
            Task::Reacher => {
                let (f, t) = (
                    self.sim.body_xpos(self.body_a),
                    self.sim.body_xpos(self.body_b),
                );
                let dist =
                    ((f[0] - t[0]).powi(2) + (f[1] - t[1]).powi(2) + (f[2] - t[2]).powi(2)).sqrt();
                self.sim.step(&self.ctrl);
                -dist - act_sq
            }
        };
        self.elapsed += 1;
        self.observe(obs);
        Ok(StepOutcome {
            reward: reward as f32,
            terminated: !self.is_healthy(),
            truncated: self.elapsed >= self.spec.max_episode_steps,
            success: None,
        })
    }

    fn observe(&self, obs: &mut [f32]) {
        let (q, v) = (self.sim.qpos(), self.sim.qvel());
        let mut out = obs.iter_mut();
        let mut push = |x: f64| *out.next().expect("obs buffer has obs_dim slots") = x as f32;
        match self.task {
            Task::Hopper | Task::Walker2d => {
                q[1..].iter().for_each(|&x| push(x));
                v.iter().for_each(|&x| push(x.clamp(-10.0, 10.0)));
            }
            Task::HalfCheetah => {
                q[1..].iter().chain(v).for_each(|&x| push(x));
            }
            Task::Ant => {
                q[2..].iter().chain(v).for_each(|&x| push(x));
            }
            Task::InvertedPendulum => {
                q.iter().chain(v).for_each(|&x| push(x));
            }
            Task::Reacher => {
                push(q[0].cos());
                push(q[1].cos());
                push(q[0].sin());
                push(q[1].sin());
                q[2..].iter().for_each(|&x| push(x));
                v[..2].iter().for_each(|&x| push(x));
                let (f, t) = (
                    self.sim.body_xpos(self.body_a),
                    self.sim.body_xpos(self.body_b),
                );
                (0..3).for_each(|i| push(f[i] - t[i]));
            }
        }
    }

    sim_state_methods!();
}

impl std::fmt::Debug for Locomotion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Locomotion")
            .field("task", &self.task)
            .field("elapsed", &self.elapsed)
            .finish()
    }
}
