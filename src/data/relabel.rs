//! Goal space, reward/mask relabeling rules and the CVAE goal codec used for noisy goals.
//!
//! HiGOC (seed 000, §2.2.1) relabels every sampled transition with a goal and a reward.
//!
//! Timing convention used throughout: a transition at dataset row i is
//! (s_i, a_i, s_{i+1}); the time τ at which its reward is evaluated is that of the state it
//! reaches, τ = i + 1, and s_τ = s_{i+1} = next_obs. A goal drawn from dataset row j carries
//! the target time t = j (the time at which that state was actually reached). This is TDM's
//! own convention (the reward is a function of s_{t+1}) and it matches the sparse rule, which
//! also looks at next_obs.
//!
//! **TDM reward, eq. (2)**: r_TDM(s_τ, g_t, τ) = −δ(τ = t) · d(s_τ, g_t), with δ the indicator
//! and d the Euclidean distance in goal space. The reward is zero at every step except the
//! target step τ = t, where it is minus the distance between the reached state and the goal.
//! For a goal that really is the state reached at t the distance is 0, so reachable goals
//! have value 0; a noisy (out-of-distribution) goal keeps its target time and is penalised by
//! its distance there, which is what makes unreachable goals low-valued. At τ = t the
//! goal's horizon is over, so the mask is 0 (TDM stops bootstrapping at the horizon; without
//! τ as a network input nothing after t could be credited to this goal). A goal without a
//! target time in this episode (a random dataset state) never triggers δ: reward 0 and the
//! dataset's mask.
//!
//! **Sparse goal reaching** (goal-conditioned IQL): r = −1 per step; when
//! ||φ(s_{i+1}) − g|| <= ε the reward is 0 and the mask 0 (the goal was reached).
//!
//! **Noisy goals, eq. (3)**: g_{t_i+1} = D_ν(E_μ(s_τ) + ε, s_{t_i−N}). With probability η the
//! goal is replaced by decoding the encoded goal plus Gaussian latent noise ε ~ N(0, σ²I),
//! conditioned on the previous subgoal: the goal-space projection of the state N steps before
//! the goal's own row (clamped at its episode start). The CVAE's encoder is conditional,
//! E(z | g_t, g_{t+1}), so the codec's encoder also receives that condition.

use crate::env::EnvSpec;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// A projection of the observation: GoalSpec `obs_indices` for goal-conditioned envs (xy for
/// the mazes), the full observation otherwise.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalSpace {
    obs_dim: usize,
    /// `None`: the full observation.
    indices: Option<Vec<usize>>,
}

impl GoalSpace {
    /// The full observation as goal space (non-goal envs).
    pub fn full(obs_dim: usize) -> Self {
        Self {
            obs_dim,
            indices: None,
        }
    }

    /// Observation indices `indices` (each < obs_dim, at least one).
    pub fn from_indices(obs_dim: usize, indices: &[usize]) -> Result<Self> {
        if indices.is_empty() {
            return Err(Error::DataConfig {
                key: "goal_space".into(),
                message: "no observation indices".into(),
                fix: "give at least one index, or use the full observation".into(),
            });
        }
        if let Some(&bad) = indices.iter().find(|&&i| i >= obs_dim) {
            return Err(Error::DataConfig {
                key: "goal_space".into(),
                message: format!("index {bad} is outside the observation (obs_dim {obs_dim})"),
                fix: "use indices below obs_dim".into(),
            });
        }
        Ok(Self {
            obs_dim,
            indices: Some(indices.to_vec()),
        })
    }

    /// The env's goal space: its GoalSpec indices, or the full observation.
    pub fn for_env(spec: &EnvSpec) -> Result<Self> {
        match &spec.goal {
            Some(g) => Self::from_indices(spec.obs_dim, &g.obs_indices),
            None => Ok(Self::full(spec.obs_dim)),
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn dim(&self) -> usize {
        self.indices.as_ref().map_or(self.obs_dim, Vec::len)
    }

    /// Writes φ(obs) into `out` (length `dim()`).
    #[inline]
    pub fn project(&self, obs: &[f32], out: &mut [f32]) {
        match &self.indices {
            None => out.copy_from_slice(obs),
            Some(idx) => {
                for (o, &i) in out.iter_mut().zip(idx) {
                    *o = obs[i];
                }
            }
        }
    }

    /// ||φ(obs) − goal||₂ without materialising φ(obs).
    #[inline]
    pub fn distance(&self, obs: &[f32], goal: &[f32]) -> f32 {
        let sq: f32 = match &self.indices {
            None => obs.iter().zip(goal).map(|(a, b)| (a - b) * (a - b)).sum(),
            Some(idx) => idx
                .iter()
                .zip(goal)
                .map(|(&i, b)| (obs[i] - b) * (obs[i] - b))
                .sum(),
        };
        sq.sqrt()
    }
}

/// How sampled transitions are rewarded and masked.
/// The default is TDM: seed 000, Algorithm 1 "Relabel the reward following equation (2)".
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum RewardRule {
    /// HiGOC's TDM reward, eq. (2): −δ(τ = t)·||φ(s_τ) − g||, mask 0 at τ = t.
    #[default]
    Tdm,
    /// −1 per step; 0 with mask 0 once ||φ(next_obs) − g|| <= epsilon.
    Sparse { epsilon: f32 },
    /// Keep the dataset's reward and mask (no relabeling).
    Env,
}

/// Sentinel target time for goals without one in the transition's episode.
pub const NO_TARGET: u32 = u32::MAX;

/// eq. (2): (reward, mask factor) for the transition reaching time `tau` = row + 1, with the
/// goal's target time `target` (`NO_TARGET` for none) and `distance` = ||φ(s_τ) − g||
/// (only used when δ fires).
#[inline]
pub fn tdm_reward(tau: u32, target: u32, distance: impl FnOnce() -> f32) -> (f32, f32) {
    if target != NO_TARGET && tau == target {
        (-distance(), 0.0)
    } else {
        (0.0, 1.0)
    }
}

/// Sparse goal reaching: (reward, mask factor) for `distance` = ||φ(next_obs) − g||.
#[inline]
pub fn sparse_reward(distance: f32, epsilon: f32) -> (f32, f32) {
    if distance <= epsilon {
        (0.0, 0.0)
    } else {
        (-1.0, 1.0)
    }
}

/// The CVAE as the sampler sees it: E(z | cond, goal) and D(goal | cond, z) in goal space.
/// `cond` is the previous subgoal g_t, `goal` the next one g_{t+1} (seed 000 §2.1).
/// Implementations should encode to the posterior mean; the sampler adds the noise.
pub trait GoalCodec {
    fn latent_dim(&self) -> usize;

    /// z_out (latent_dim) = E(cond, goal).
    fn encode(&self, cond: &[f32], goal: &[f32], z_out: &mut [f32]);

    /// goal_out (goal dim) = D(cond, z).
    fn decode(&self, cond: &[f32], z: &[f32], goal_out: &mut [f32]);

    /// `n` rows at once (rows contiguous). Override to run one device call per batch.
    fn encode_batch(&self, n: usize, cond: &[f32], goals: &[f32], z_out: &mut [f32]) {
        let (gd, zd) = (cond.len() / n.max(1), self.latent_dim());
        for r in 0..n {
            self.encode(
                &cond[r * gd..(r + 1) * gd],
                &goals[r * gd..(r + 1) * gd],
                &mut z_out[r * zd..(r + 1) * zd],
            );
        }
    }

    /// `n` rows at once (rows contiguous). Override to run one device call per batch.
    fn decode_batch(&self, n: usize, cond: &[f32], z: &[f32], goals_out: &mut [f32]) {
        let (gd, zd) = (cond.len() / n.max(1), self.latent_dim());
        for r in 0..n {
            self.decode(
                &cond[r * gd..(r + 1) * gd],
                &z[r * zd..(r + 1) * zd],
                &mut goals_out[r * gd..(r + 1) * gd],
            );
        }
    }
}
