//! A ring replay buffer for online off-policy learners (TD3, both HIRO levels).
//!
//! Preallocated, row-major f32 columns: obs, action, reward, next obs, mask (1 − terminal),
//! and optionally a goal and the goal that conditions the next obs (HIRO's low level, where
//! g' = h(s, g, s') differs from g). Once full, each push overwrites the oldest row. Batches
//! are drawn uniformly with replacement from the buffer's own seeded RNG, so a seed fixes the
//! whole sample stream. Rows are addressed by slot index, so a caller can keep parallel
//! per-row data (HIRO's c-step segments) in step with the buffer: [`ReplayBuffer::push`]
//! returns the slot it wrote and [`ReplayBuffer::sample_into`] the slots it drew.
//! [`ReplayBuffer::save`] / [`ReplayBuffer::restore`] carry the rows and the sampling stream
//! through a checkpoint, so an online run resumes with the experience it had and draws the
//! batches it would have drawn.

use super::batch::{AgentDims, Batch};
use super::columns::{WriteStats, read_columns, take_column, write_columns};
use crate::error::{Error, Result};
use crate::rng::StreamRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::Path;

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
    rng: StreamRng,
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
            rng: StreamRng::seed_from_u64(seed),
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

    /// Copies the rows at `slots` into `batch` (its dims set to the buffer's), for a goal
    /// buffer their goals and next goals too.
    pub fn gather_into(&self, slots: &[usize], batch: &mut Batch) {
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
            gather(&self.goals, g, batch.goals.get_or_insert_with(Vec::new));
            gather(
                &self.next_goals,
                g,
                batch.next_goals.get_or_insert_with(Vec::new),
            );
        } else {
            (batch.goals, batch.next_goals) = (None, None);
        }
    }

    /// Draws `n` rows into `batch`; returns the slots drawn.
    pub fn sample_into(&mut self, n: usize, batch: &mut Batch) -> Result<Vec<usize>> {
        let slots = self.sample_slots(n)?;
        self.gather_into(&slots, batch);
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

/// What a saved buffer records besides its rows.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SavedBuffer {
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    goal_dim: usize,
    len: usize,
    head: usize,
    pushed: u64,
    /// The sampling stream where it stood (absent in buffers saved before it was kept).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    rng: Option<StreamRng>,
}

impl ReplayBuffer {
    /// Writes the held rows (slots `0..len`, so a wrapped ring keeps its slot order and
    /// HIRO's per-slot segments stay in step), the ring position and the sampling stream to
    /// `path` (a chunked table, [`super::columns`]), linking the chunks that are unchanged
    /// from the same file in `previous` (the last checkpoint's folder).
    pub fn save(&self, path: &Path, previous: Option<&Path>) -> Result<WriteStats> {
        let AgentDims {
            obs_dim: o,
            act_dim: a,
            goal_dim: g,
        } = self.dims;
        let n = self.len;
        let meta = SavedBuffer {
            capacity: self.capacity,
            obs_dim: o,
            act_dim: a,
            goal_dim: g,
            len: n,
            head: self.head,
            pushed: self.pushed,
            rng: Some(self.rng.clone()),
        };
        write_columns(
            path,
            serde_json::to_value(meta).expect("plain fields serialise"),
            n,
            &[
                ("obs", &self.obs[..n * o]),
                ("actions", &self.actions[..n * a]),
                ("rewards", &self.rewards[..n]),
                ("next_obs", &self.next_obs[..n * o]),
                ("masks", &self.masks[..n]),
                ("goals", &self.goals[..n * g]),
                ("next_goals", &self.next_goals[..n * g]),
            ],
            previous,
        )
    }

    /// Refills this buffer (same capacity and dims) with the rows saved at `path`, and its
    /// sampling stream with the saved one; a buffer saved without its stream (older
    /// checkpoints) samples from a stream seeded with `seed` instead.
    pub fn restore(&mut self, path: &Path, seed: u64) -> Result<()> {
        let (meta, mut columns) = read_columns(path)?;
        let bad = |key: &str, message: String| Error::Checkpoint {
            path: path.to_path_buf(),
            key: key.into(),
            message,
        };
        let saved: SavedBuffer =
            serde_json::from_value(meta).map_err(|e| bad("meta", e.to_string()))?;
        let AgentDims {
            obs_dim: o,
            act_dim: a,
            goal_dim: g,
        } = self.dims;
        let want = (o, a, g);
        let got = (saved.obs_dim, saved.act_dim, saved.goal_dim);
        if got != want {
            return Err(bad(
                "dims",
                format!("saved rows of (obs, act, goal) dims {got:?}, this buffer's are {want:?}"),
            ));
        }
        if saved.capacity != self.capacity {
            return Err(Error::Resume {
                path: path.to_path_buf(),
                key: "capacity".into(),
                message: format!(
                    "the saved buffer holds up to {} rows, the run's config.toml now asks for {}",
                    saved.capacity, self.capacity
                ),
                fix: format!(
                    "set the buffer size in the run's config.toml back to {} (`buffer_size`, \
                     or HIRO's `low_buffer` / `high_buffer`)",
                    saved.capacity
                ),
            });
        }
        let n = saved.len;
        if n > self.capacity
            || saved.head >= self.capacity
            || (n < self.capacity && saved.head != n)
        {
            return Err(bad(
                "len",
                format!(
                    "{n} rows with the next write at slot {} do not fit a ring of {}",
                    saved.head, self.capacity
                ),
            ));
        }
        let mut fill = |name: &str, dst: &mut Vec<f32>, w: usize| -> Result<()> {
            let column = take_column(path, &mut columns, name, n * w)?;
            dst[..n * w].copy_from_slice(&column);
            Ok(())
        };
        fill("obs", &mut self.obs, o)?;
        fill("actions", &mut self.actions, a)?;
        fill("rewards", &mut self.rewards, 1)?;
        fill("next_obs", &mut self.next_obs, o)?;
        fill("masks", &mut self.masks, 1)?;
        fill("goals", &mut self.goals, g)?;
        fill("next_goals", &mut self.next_goals, g)?;
        (self.len, self.head, self.pushed) = (n, saved.head, saved.pushed);
        self.rng = saved.rng.unwrap_or_else(|| StreamRng::seed_from_u64(seed));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_buffer_saved_with_its_stream_samples_on_and_an_older_one_from_the_seed() {
        let dims = AgentDims {
            obs_dim: 1,
            act_dim: 1,
            goal_dim: 0,
        };
        let mut buf = ReplayBuffer::new(8, dims, 3).unwrap();
        for i in 0..6 {
            let x = [i as f32];
            buf.push(Transition {
                obs: &x,
                action: &x,
                reward: 0.0,
                next_obs: &x,
                mask: 1.0,
                goal: None,
                next_goal: None,
            })
            .unwrap();
        }
        buf.sample_slots(7).unwrap();
        let dir =
            std::env::temp_dir().join(format!("subgoal-replay-stream-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("replay.bin");
        buf.save(&file, None).unwrap();
        let mut back = ReplayBuffer::new(8, dims, 99).unwrap();
        back.restore(&file, 5).unwrap();
        assert_eq!(
            back.sample_slots(40).unwrap(),
            buf.sample_slots(40).unwrap(),
            "the saved stream, where it stood"
        );
        // A file written before the stream was kept: the seed given to restore.
        let (mut meta, columns) = read_columns(&file).unwrap();
        assert!(meta.as_object_mut().unwrap().remove("rng").is_some());
        let columns: Vec<(&str, &[f32])> = columns
            .iter()
            .map(|(name, values)| (name.as_str(), values.as_slice()))
            .collect();
        write_columns(&file, meta, 6, &columns, None).unwrap();
        let mut older = ReplayBuffer::new(8, dims, 99).unwrap();
        older.restore(&file, 5).unwrap();
        let mut seeded = StreamRng::seed_from_u64(5);
        let want: Vec<usize> = (0..40).map(|_| seeded.random_range(0..6)).collect();
        assert_eq!(older.sample_slots(40).unwrap(), want);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
