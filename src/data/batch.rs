//! The minibatch every sampler fills and every agent trains on, and the widths (dims) it is
//! drawn for: data, so samplers fill it without reaching into the agents.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// The widths every agent is built for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentDims {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// 0: not goal-conditioned.
    pub goal_dim: usize,
}

/// One minibatch of transitions, host side, row-major.
///
/// `masks` multiplies the bootstrap term: 1 − terminal (a time-limit truncation is not
/// terminal). With goals, the same goal conditions (s, a) and s', unless `next_goals` says
/// otherwise.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub masks: Vec<f32>,
    pub goals: Option<Vec<f32>>,
    /// The goals that condition s' where they are not `goals` (raw, `[B, goal_dim]`): HIRO's
    /// low level, whose goal moves with the state (g' = h(s, g, s')). Only the TD3 family
    /// takes them; None: s' is conditioned on `goals`.
    pub next_goals: Option<Vec<f32>>,
    /// Per-row regression targets from [`crate::agents::Agent::dataset_returns`] (AWR's returns), when the
    /// agent asked for them; None: the agent uses one-step targets.
    pub returns: Option<Vec<f32>>,
    pub batch_size: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub goal_dim: usize,
}

impl Batch {
    pub fn dims(&self) -> AgentDims {
        AgentDims {
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            goal_dim: self.goal_dim,
        }
    }

    /// Errors unless every array has the length its dims say and the dims are `agent`'s.
    pub fn check(&self, agent: &'static str, dims: AgentDims) -> Result<()> {
        let b = self.batch_size;
        let bad = |field: &'static str, expected: usize, got: usize, what: String| {
            Err(Error::AgentInput {
                agent,
                field,
                expected,
                got,
                what,
            })
        };
        if b == 0 {
            return bad("batch_size", 1, 0, "a batch needs at least one row".into());
        }
        for (field, expected, got) in [
            ("obs_dim", dims.obs_dim, self.obs_dim),
            ("act_dim", dims.act_dim, self.act_dim),
            ("goal_dim", dims.goal_dim, self.goal_dim),
        ] {
            if expected != got {
                return bad(
                    field,
                    expected,
                    got,
                    "the batch was sampled for another agent or dataset".into(),
                );
            }
        }
        let rows = |what: &str, w: usize| format!("{b} rows of {w} ({what})");
        for (field, data, w) in [
            ("obs", &self.obs, self.obs_dim),
            ("actions", &self.actions, self.act_dim),
            ("rewards", &self.rewards, 1),
            ("next_obs", &self.next_obs, self.obs_dim),
            ("masks", &self.masks, 1),
        ] {
            if data.len() != b * w {
                return bad(field, b * w, data.len(), rows(field, w));
            }
        }
        if let Some(r) = &self.returns
            && r.len() != b
        {
            return bad("returns", b, r.len(), rows("returns", 1));
        }
        match (&self.next_goals, self.goal_dim) {
            (Some(g), 0) => {
                return bad(
                    "next_goals",
                    0,
                    g.len(),
                    "the agent has no goal input".into(),
                );
            }
            (Some(g), d) if g.len() != b * d => {
                return bad("next_goals", b * d, g.len(), rows("next_goals", d));
            }
            _ => {}
        }
        match (&self.goals, self.goal_dim) {
            (Some(g), d) if g.len() != b * d => bad("goals", b * d, g.len(), rows("goals", d)),
            (None, d) if d > 0 => bad("goals", b * d, 0, "the agent is goal-conditioned".into()),
            (Some(g), 0) if !g.is_empty() => {
                bad("goals", 0, g.len(), "the agent has no goal input".into())
            }
            _ => Ok(()),
        }
    }
}
