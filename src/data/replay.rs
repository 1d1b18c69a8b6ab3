//! A ring replay buffer for online off-policy learners (TD3, both HIRO levels).
//!
//! Preallocated, row-major f32 columns: obs, action, reward, next obs, mask (1 − terminal),
//! and optionally a goal and the goal that conditions the next obs (HIRO's low level, where
//! g' = h(s, g, s') differs from g). Once full, each push overwrites the oldest row. Batches
//! are drawn uniformly with replacement from the buffer's own seeded RNG, so a seed fixes the
//! whole sample stream. Rows are addressed by slot index, so a caller can keep parallel
//! per-row data (HIRO's c-step segments) in step with the buffer: [`ReplayBuffer::push`]
//! returns the slot it wrote and [`ReplayBuffer::sample_into`] the slots it drew.

use crate::agents::{AgentDims, Batch};
use crate::error::{Error, Result};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

/// One transition, borrowed from the caller's buffers.
#[derive(Clone, Copy, Debug)]
pub struct Transition<'a> {
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub reward: f32,
    pub next_obs: &'a [f32],
    /// 1 − terminal (a time-limit truncation is not terminal).
    pub mask: f32,
    /// Required when the buffer has goals.
    pub goal: Option<&'a [f32]>,
    /// The goal conditioning `next_obs`; `None` means the same as `goal`.
    pub next_goal: Option<&'a [f32]>,
}

pub struct ReplayBuffer {
    capacity: usize,
    dims: AgentDims,
    len: usize,
    /// Slot the next push writes.
    head: usize,
    pushed: u64,
    obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_obs: Vec<f32>,
    masks: Vec<f32>,
    goals: Vec<f32>,
    next_goals: Vec<f32>,
    rng: SmallRng,
}

fn bad(field: &'static str, expected: usize, got: usize, what: &str) -> Error {
    Error::AgentInput {
        agent: "replay buffer",
        field,
        expected,
        got,
        what: what.into(),
    }
}

impl ReplayBuffer {
    /// A buffer of `capacity` rows for `dims` (goal_dim 0: no goal columns).
    pub fn new(capacity: usize, dims: AgentDims, seed: u64) -> Result<Self> {
        if capacity == 0 {
            return Err(Error::DataConfig {
                key: "buffer_size".into(),
                message: "a replay buffer needs at least one row".into(),
                fix: "set a positive buffer size".into(),
            });
        }
        let (o, a, g) = (dims.obs_dim, dims.act_dim, dims.goal_dim);
        Ok(Self {
            capacity,
            dims,
            len: 0,
            head: 0,
            pushed: 0,
            obs: vec![0.0; capacity * o],
            actions: vec![0.0; capacity * a],
            rewards: vec![0.0; capacity],
            next_obs: vec![0.0; capacity * o],
            masks: vec![0.0; capacity],
            goals: vec![0.0; capacity * g],
            next_goals: vec![0.0; capacity * g],
            rng: SmallRng::seed_from_u64(seed),
        })
    }

    pub fn dims(&self) -> AgentDims {
        self.dims
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Rows held (≤ capacity).
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Rows pushed since creation (including overwritten ones).
    pub fn pushed(&self) -> u64 {
        self.pushed
    }

    /// Writes `t` over the oldest row once full; returns the slot written.
    pub fn push(&mut self, t: Transition<'_>) -> Result<usize> {
        let AgentDims {
            obs_dim: o,
            act_dim: a,
            goal_dim: g,
        } = self.dims;
        for (field, len, want) in [
            ("obs", t.obs.len(), o),
            ("actions", t.action.len(), a),
            ("next_obs", t.next_obs.len(), o),
        ] {
            if len != want {
                return Err(bad(field, want, len, "one row"));
            }
        }
        let goal = match (t.goal, g) {
            (Some(x), g) if x.len() == g => x,
            (None, 0) => &[],
            (x, g) => {
                return Err(bad(
                    "goals",
                    g,
                    x.map_or(0, <[f32]>::len),
                    "one goal row per transition when goal_dim > 0, none otherwise",
                ));
            }
        };
        let next_goal = t.next_goal.unwrap_or(goal);
        if next_goal.len() != g {
            return Err(bad("next_goals", g, next_goal.len(), "one goal row"));
        }
        let i = self.head;
        self.obs[i * o..(i + 1) * o].copy_from_slice(t.obs);
        self.actions[i * a..(i + 1) * a].copy_from_slice(t.action);
        self.rewards[i] = t.reward;
        self.next_obs[i * o..(i + 1) * o].copy_from_slice(t.next_obs);
        self.masks[i] = t.mask;
        self.goals[i * g..(i + 1) * g].copy_from_slice(goal);
        self.next_goals[i * g..(i + 1) * g].copy_from_slice(next_goal);
        self.head = (self.head + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.pushed += 1;
        Ok(i)
    }

    /// `n` slots drawn uniformly with replacement from the held rows.
    pub fn sample_slots(&mut self, n: usize) -> Result<Vec<usize>> {
        if self.len == 0 {
            return Err(bad("len", 1, 0, "sampling needs at least one stored row"));
        }
        Ok((0..n).map(|_| self.rng.random_range(0..self.len)).collect())
    }

    /// Copies the rows at `slots` into `batch` (its dims set to the buffer's) and, for a
    /// goal buffer, their next goals into `next_goals`.
    pub fn gather_into(&self, slots: &[usize], batch: &mut Batch, next_goals: &mut Vec<f32>) {
        let AgentDims {
            obs_dim: o,
            act_dim: a,
            goal_dim: g,
        } = self.dims;
        let n = slots.len();
        batch.batch_size = n;
        (batch.obs_dim, batch.act_dim, batch.goal_dim) = (o, a, g);
        let gather = |src: &[f32], w: usize, out: &mut Vec<f32>| {
            out.clear();
            out.reserve(n * w);
            for &i in slots {
                out.extend_from_slice(&src[i * w..(i + 1) * w]);
            }
        };
        gather(&self.obs, o, &mut batch.obs);
        gather(&self.actions, a, &mut batch.actions);
        gather(&self.rewards, 1, &mut batch.rewards);
        gather(&self.next_obs, o, &mut batch.next_obs);
        gather(&self.masks, 1, &mut batch.masks);
        if g > 0 {
            let goals = batch.goals.get_or_insert_with(Vec::new);
            gather(&self.goals, g, goals);
        } else {
            batch.goals = None;
        }
        gather(&self.next_goals, g, next_goals);
    }

    /// Draws `n` rows into `batch` (and next goals); returns the slots drawn.
    pub fn sample_into(
        &mut self,
        n: usize,
        batch: &mut Batch,
        next_goals: &mut Vec<f32>,
    ) -> Result<Vec<usize>> {
        let slots = self.sample_slots(n)?;
        self.gather_into(&slots, batch, next_goals);
        Ok(slots)
    }

    /// The observation stored in `slot`.
    pub fn obs(&self, slot: usize) -> &[f32] {
        let o = self.dims.obs_dim;
        &self.obs[slot * o..(slot + 1) * o]
    }

    /// The action stored in `slot`.
    pub fn action(&self, slot: usize) -> &[f32] {
        let a = self.dims.act_dim;
        &self.actions[slot * a..(slot + 1) * a]
    }

    /// The reward stored in `slot`.
    pub fn reward(&self, slot: usize) -> f32 {
        self.rewards[slot]
    }
}
