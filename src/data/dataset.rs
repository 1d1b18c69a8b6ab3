//! The columnar offline dataset and its D4RL transition view.
//!
//! Rows follow the D4RL layout (`../shared/reference/d4rl-and-envs.md`): one row per step,
//! N rows, `observations` [N, obs_dim], `actions` [N, act_dim], `rewards` [N], `terminals`
//! [N], `timeouts` [N], optional `next_observations` and `infos/{goal,qpos,qvel}`. All float
//! columns are f32 row-major (`Rows`), whatever the file stored, so samplers gather rows with
//! plain slice copies.
//!
//! Episodes: an episode ends at row i when `terminals[i] || timeouts[i]`; rows after the last
//! flagged row form a final unterminated episode (the data simply stopped there).
//!
//! Transition view, exactly D4RL's `qlearning_dataset`: for i in 0..N−1 the transition is
//! (obs[i], actions[i], rewards[i], obs[i+1]); the file's own `next_observations` is ignored;
//! a row with `timeouts[i]` is dropped (its obs[i+1] starts another episode); a terminal row is
//! kept with mask 0 (no bootstrap); the last row N−1 is always dropped (it has no obs[i+1]).
//! [`Transitions`] holds the surviving row indices and their masks, built once per dataset.

use crate::env::EnvSpec;
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// A row-major f32 table: `len()` rows of `dim()` values.
#[derive(Debug, Clone, PartialEq)]
pub struct Rows {
    data: Vec<f32>,
    dim: usize,
}

impl Rows {
    /// Wraps `data` as rows of `dim` values. The shape is checked by [`Dataset::new`], which is
    /// where a ragged table (length not a multiple of `dim`) or `dim == 0` becomes an `Err`.
    pub fn new(data: Vec<f32>, dim: usize) -> Self {
        Self { data, dim }
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.dim).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    #[inline]
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }

    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    /// Appends rows `range` of `self` to `out` (used to build episode subsets).
    fn extend_rows(&self, range: std::ops::Range<usize>, out: &mut Vec<f32>) {
        out.extend_from_slice(&self.data[range.start * self.dim..range.end * self.dim]);
    }
}

/// Optional per-step extras (`infos/*` in D4RL). Stored as f32 whatever the file held.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Infos {
    /// `infos/goal`: the commanded goal (xy for the mazes; Minari's `desired_goal`).
    pub goal: Option<Rows>,
    pub qpos: Option<Rows>,
    pub qvel: Option<Rows>,
}

impl Infos {
    /// (key, column) for every present info, in file order.
    pub fn present(&self) -> Vec<(&'static str, &Rows)> {
        [
            ("infos/goal", &self.goal),
            ("infos/qpos", &self.qpos),
            ("infos/qvel", &self.qvel),
        ]
        .into_iter()
        .filter_map(|(k, r)| r.as_ref().map(|r| (k, r)))
        .collect()
    }
}

/// Everything a [`Dataset`] is made of, before validation. Readers and collectors fill one
/// and call [`Dataset::new`].
#[derive(Debug, Clone)]
pub struct DatasetParts {
    /// Where the data came from (named in every error); `<memory>` for collected data.
    pub origin: PathBuf,
    pub observations: Rows,
    pub actions: Rows,
    pub rewards: Vec<f32>,
    pub terminals: Vec<bool>,
    pub timeouts: Vec<bool>,
    pub next_observations: Option<Rows>,
    pub infos: Infos,
    /// `metadata/source`, when the file had one.
    pub source: Option<String>,
}

/// One episode: rows `start..end` (end exclusive).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Episode {
    pub start: usize,
    pub end: usize,
    /// How it ended: `terminals`/`timeouts` of its last row; both false for the final
    /// unterminated tail.
    pub terminal: bool,
    pub timeout: bool,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.end - self.start
    }

    pub fn is_empty(&self) -> bool {
        self.end == self.start
    }

    /// The index of its last row.
    pub fn last(&self) -> usize {
        self.end - 1
    }

    /// The final unterminated tail of a dataset.
    pub fn is_tail(&self) -> bool {
        !self.terminal && !self.timeout
    }
}

/// The D4RL `qlearning_dataset` view: valid transition rows and their bootstrap masks.
/// Transition k is (obs[rows[k]], actions[rows[k]], rewards[rows[k]], obs[rows[k] + 1]).
#[derive(Debug, Clone, PartialEq)]
pub struct Transitions {
    rows: Vec<u32>,
    masks: Vec<f32>,
}

impl Transitions {
    fn build(terminals: &[bool], timeouts: &[bool]) -> Self {
        let n = terminals.len();
        let mut rows = Vec::with_capacity(n.saturating_sub(1));
        let mut masks = Vec::with_capacity(n.saturating_sub(1));
        for i in 0..n.saturating_sub(1) {
            // A timeout row's obs[i+1] is the first state of the next episode: drop it, as
            // qlearning_dataset does (terminate_on_end=False).
            if timeouts[i] {
                continue;
            }
            rows.push(i as u32);
            masks.push(if terminals[i] { 0.0 } else { 1.0 });
        }
        Self { rows, masks }
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Dataset rows of the transitions, ascending.
    pub fn rows(&self) -> &[u32] {
        &self.rows
    }

    /// 0 for terminal transitions, 1 otherwise.
    pub fn masks(&self) -> &[f32] {
        &self.masks
    }
}

/// A validated offline dataset. Immutable once built; derived indices (transitions, the
/// row → episode map) are built lazily, once.
#[derive(Debug, Clone)]
pub struct Dataset {
    origin: PathBuf,
    observations: Rows,
    actions: Rows,
    rewards: Vec<f32>,
    terminals: Vec<bool>,
    timeouts: Vec<bool>,
    next_observations: Option<Rows>,
    infos: Infos,
    source: Option<String>,
    episodes: Vec<Episode>,
    transitions: OnceLock<Transitions>,
    row_episode: OnceLock<Vec<u32>>,
}

/// Builds a `Error::Dataset`.
pub(crate) fn dataset_err(
    path: &Path,
    key: &str,
    row: Option<usize>,
    message: impl Into<String>,
    fix: impl Into<String>,
) -> Error {
    Error::Dataset {
        path: path.to_path_buf(),
        key: key.to_string(),
        row,
        message: message.into(),
        fix: fix.into(),
    }
}

/// Index of the first non-finite value, if any. Checks blocks with a branch-free fold (it
/// vectorises) and only searches inside a block that failed, so a clean 1M-row file costs a
/// memory-bandwidth pass.
pub(crate) fn first_non_finite(data: &[f32]) -> Option<usize> {
    const BLOCK: usize = 4096;
    for (b, block) in data.chunks(BLOCK).enumerate() {
        let ok = block.iter().fold(true, |ok, x| ok & x.is_finite());
        if !ok {
            return block
                .iter()
                .position(|x| !x.is_finite())
                .map(|i| b * BLOCK + i);
        }
    }
    None
}

/// `Err` naming the first row of `rows` (key `key`) that holds NaN or ±Inf.
pub(crate) fn check_finite(
    origin: &Path,
    key: &str,
    data: &[f32],
    dim: usize,
    row_offset: usize,
) -> Result<()> {
    if let Some(i) = first_non_finite(data) {
        let (row, col) = (i / dim.max(1), i % dim.max(1));
        return Err(dataset_err(
            origin,
            key,
            Some(row + row_offset),
            format!("value {} at column {col} is not finite", data[i]),
            "drop or repair the non-finite rows before training (every float column must be finite)",
        ));
    }
    Ok(())
}

impl Dataset {
    /// Validates `parts` and builds the dataset: shapes, one row per step in every column,
    /// finite floats, at least one row. Errors name the origin file, the key and the row.
    pub fn new(parts: DatasetParts) -> Result<Self> {
        let origin = parts.origin;
        let check_shape = |key: &str, rows: &Rows| -> Result<()> {
            if rows.dim == 0 {
                return Err(dataset_err(
                    &origin,
                    key,
                    None,
                    "has 0 columns",
                    "store at least one value per row",
                ));
            }
            if !rows.data.len().is_multiple_of(rows.dim) {
                return Err(dataset_err(
                    &origin,
                    key,
                    None,
                    format!(
                        "{} values is not a whole number of rows of {}",
                        rows.data.len(),
                        rows.dim
                    ),
                    "store the column as [N, dim]",
                ));
            }
            Ok(())
        };
        check_shape("observations", &parts.observations)?;
        check_shape("actions", &parts.actions)?;
        if let Some(next) = &parts.next_observations {
            check_shape("next_observations", next)?;
            if next.dim != parts.observations.dim {
                return Err(dataset_err(
                    &origin,
                    "next_observations",
                    None,
                    format!(
                        "has {} columns but observations has {}",
                        next.dim, parts.observations.dim
                    ),
                    "next_observations must have the observation layout (or be left out)",
                ));
            }
        }
        for (key, rows) in parts.infos.present() {
            check_shape(key, rows)?;
        }
        let n = parts.observations.len();
        if n == 0 {
            return Err(dataset_err(
                &origin,
                "observations",
                None,
                "the dataset has no rows (an empty episode)",
                "write at least one step",
            ));
        }
        if n >= u32::MAX as usize {
            return Err(dataset_err(
                &origin,
                "observations",
                None,
                format!("{n} rows exceed the 2^32 − 1 rows the samplers index"),
                "split the dataset",
            ));
        }
        let mut lengths: Vec<(&str, usize)> = vec![
            ("actions", parts.actions.len()),
            ("rewards", parts.rewards.len()),
            ("terminals", parts.terminals.len()),
            ("timeouts", parts.timeouts.len()),
        ];
        if let Some(next) = &parts.next_observations {
            lengths.push(("next_observations", next.len()));
        }
        for (key, rows) in parts.infos.present() {
            lengths.push((key, rows.len()));
        }
        for (key, len) in lengths {
            if len != n {
                return Err(dataset_err(
                    &origin,
                    key,
                    None,
                    format!("has {len} rows but observations has {n}"),
                    "every per-step column must have exactly one row per step",
                ));
            }
        }
        check_finite(
            &origin,
            "observations",
            &parts.observations.data,
            parts.observations.dim,
            0,
        )?;
        check_finite(
            &origin,
            "actions",
            &parts.actions.data,
            parts.actions.dim,
            0,
        )?;
        check_finite(&origin, "rewards", &parts.rewards, 1, 0)?;
        if let Some(next) = &parts.next_observations {
            check_finite(&origin, "next_observations", &next.data, next.dim, 0)?;
        }
        for (key, rows) in parts.infos.present() {
            check_finite(&origin, key, &rows.data, rows.dim, 0)?;
        }
        let episodes = split_episodes(&parts.terminals, &parts.timeouts);
        Ok(Self {
            origin,
            observations: parts.observations,
            actions: parts.actions,
            rewards: parts.rewards,
            terminals: parts.terminals,
            timeouts: parts.timeouts,
            next_observations: parts.next_observations,
            infos: parts.infos,
            source: parts.source,
            episodes,
            transitions: OnceLock::new(),
            row_episode: OnceLock::new(),
        })
    }

    /// Gives the columns back (e.g. to edit and rebuild).
    pub fn into_parts(self) -> DatasetParts {
        DatasetParts {
            origin: self.origin,
            observations: self.observations,
            actions: self.actions,
            rewards: self.rewards,
            terminals: self.terminals,
            timeouts: self.timeouts,
            next_observations: self.next_observations,
            infos: self.infos,
            source: self.source,
        }
    }

    /// Number of rows (steps).
    pub fn len(&self) -> usize {
        self.observations.len()
    }

    /// Always false: construction rejects empty datasets.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn origin(&self) -> &Path {
        &self.origin
    }

    pub fn obs_dim(&self) -> usize {
        self.observations.dim
    }

    pub fn act_dim(&self) -> usize {
        self.actions.dim
    }

    pub fn observations(&self) -> &Rows {
        &self.observations
    }

    pub fn actions(&self) -> &Rows {
        &self.actions
    }

    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    pub fn terminals(&self) -> &[bool] {
        &self.terminals
    }

    pub fn timeouts(&self) -> &[bool] {
        &self.timeouts
    }

    /// The file's `next_observations` (kept for writing back; the transition view ignores
    /// it, as D4RL does).
    pub fn next_observations(&self) -> Option<&Rows> {
        self.next_observations.as_ref()
    }

    pub fn infos(&self) -> &Infos {
        &self.infos
    }

    pub fn source(&self) -> Option<&str> {
        self.source.as_deref()
    }

    #[inline]
    pub fn obs(&self, row: usize) -> &[f32] {
        self.observations.row(row)
    }

    #[inline]
    pub fn action(&self, row: usize) -> &[f32] {
        self.actions.row(row)
    }

    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// The D4RL transition view, built on first use.
    pub fn transitions(&self) -> &Transitions {
        self.transitions
            .get_or_init(|| Transitions::build(&self.terminals, &self.timeouts))
    }

    /// Episode index of every row, built on first use (samplers look up episode bounds with
    /// it in O(1)).
    pub fn row_episode(&self) -> &[u32] {
        self.row_episode.get_or_init(|| {
            let mut map = Vec::with_capacity(self.len());
            for (e, ep) in self.episodes.iter().enumerate() {
                map.resize(map.len() + ep.len(), e as u32);
            }
            map
        })
    }

    /// The episode that contains `row`.
    #[inline]
    pub fn episode_of(&self, row: usize) -> &Episode {
        &self.episodes[self.row_episode()[row] as usize]
    }

    /// Checks the dimensions against an environment: obs_dim, act_dim, and the goal
    /// dimension of `infos/goal` when both the env and the data have a goal.
    pub fn check_env(&self, spec: &EnvSpec) -> Result<()> {
        let mismatch = |key: &str, got: usize, expected: usize, what: &str| {
            dataset_err(
                &self.origin,
                key,
                None,
                format!(
                    "has {got} columns but env `{}` has {what} {expected}",
                    spec.name
                ),
                format!(
                    "use a dataset recorded on `{}` or pick the env the data came from",
                    spec.name
                ),
            )
        };
        if self.obs_dim() != spec.obs_dim {
            return Err(mismatch(
                "observations",
                self.obs_dim(),
                spec.obs_dim,
                "obs_dim",
            ));
        }
        if self.act_dim() != spec.act_dim {
            return Err(mismatch("actions", self.act_dim(), spec.act_dim, "act_dim"));
        }
        if let Some(next) = &self.next_observations
            && next.dim != spec.obs_dim
        {
            return Err(mismatch(
                "next_observations",
                next.dim,
                spec.obs_dim,
                "obs_dim",
            ));
        }
        if let (Some(goal), Some(gs)) = (&self.infos.goal, &spec.goal)
            && goal.dim != gs.dim()
        {
            return Err(mismatch("infos/goal", goal.dim, gs.dim(), "goal dim"));
        }
        Ok(())
    }

    /// A new dataset made of the episodes `indices` (strictly increasing, so the final
    /// unterminated tail, if kept, stays last and no two episodes merge). Every column,
    /// including `next_observations` and infos, is carried over.
    pub fn select_episodes(&self, indices: &[usize]) -> Result<Self> {
        for w in indices.windows(2) {
            if w[0] >= w[1] {
                return Err(Error::DataConfig {
                    key: "episodes".into(),
                    message: format!(
                        "episode indices must be strictly increasing, got {} then {}",
                        w[0], w[1]
                    ),
                    fix: "sort and deduplicate the indices".into(),
                });
            }
        }
        if let Some(&bad) = indices.iter().find(|&&i| i >= self.episodes.len()) {
            return Err(Error::DataConfig {
                key: "episodes".into(),
                message: format!(
                    "episode {bad} does not exist ({} episodes)",
                    self.episodes.len()
                ),
                fix: "pick indices below the episode count".into(),
            });
        }
        let rows: usize = indices.iter().map(|&i| self.episodes[i].len()).sum();
        let mut obs = Vec::with_capacity(rows * self.obs_dim());
        let mut act = Vec::with_capacity(rows * self.act_dim());
        let mut rewards = Vec::with_capacity(rows);
        let mut terminals = Vec::with_capacity(rows);
        let mut timeouts = Vec::with_capacity(rows);
        let mut next = self
            .next_observations
            .as_ref()
            .map(|r| (r, Vec::with_capacity(rows * r.dim)));
        let mut infos: Vec<(&Rows, Vec<f32>)> =
            [&self.infos.goal, &self.infos.qpos, &self.infos.qvel]
                .into_iter()
                .flatten()
                .map(|r| (r, Vec::with_capacity(rows * r.dim)))
                .collect();
        for &i in indices {
            let ep = self.episodes[i];
            let range = ep.start..ep.end;
            self.observations.extend_rows(range.clone(), &mut obs);
            self.actions.extend_rows(range.clone(), &mut act);
            rewards.extend_from_slice(&self.rewards[range.clone()]);
            terminals.extend_from_slice(&self.terminals[range.clone()]);
            timeouts.extend_from_slice(&self.timeouts[range.clone()]);
            if let Some((src, out)) = &mut next {
                src.extend_rows(range.clone(), out);
            }
            for (src, out) in &mut infos {
                src.extend_rows(range.clone(), out);
            }
        }
        // `infos` holds the present columns in goal, qpos, qvel order.
        let mut infos = infos
            .into_iter()
            .map(|(src, data)| Rows::new(data, src.dim));
        let goal = self.infos.goal.as_ref().and_then(|_| infos.next());
        let qpos = self.infos.qpos.as_ref().and_then(|_| infos.next());
        let qvel = self.infos.qvel.as_ref().and_then(|_| infos.next());
        Self::new(DatasetParts {
            origin: self.origin.clone(),
            observations: Rows::new(obs, self.obs_dim()),
            actions: Rows::new(act, self.act_dim()),
            rewards,
            terminals,
            timeouts,
            next_observations: next.map(|(src, data)| Rows::new(data, src.dim)),
            infos: Infos { goal, qpos, qvel },
            source: self.source.clone(),
        })
    }
}

/// Splits rows into episodes at `terminals[i] || timeouts[i]`; a non-empty unflagged tail is
/// one more episode.
fn split_episodes(terminals: &[bool], timeouts: &[bool]) -> Vec<Episode> {
    let mut episodes = Vec::new();
    let mut start = 0;
    for i in 0..terminals.len() {
        if terminals[i] || timeouts[i] {
            episodes.push(Episode {
                start,
                end: i + 1,
                terminal: terminals[i],
                timeout: timeouts[i],
            });
            start = i + 1;
        }
    }
    if start < terminals.len() {
        episodes.push(Episode {
            start,
            end: terminals.len(),
            terminal: false,
            timeout: false,
        });
    }
    episodes
}
