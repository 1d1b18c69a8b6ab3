//! Batch samplers over a [`Dataset`]: uniform transitions, goal-relabeled transitions
//! (HiGOC, seed 000 Algorithm 1) and subgoal pairs for CVAE training.
//!
//! Every sampler is deterministic under its seed (`SmallRng`) and fills a caller-owned,
//! preallocated batch in one pass over the batch rows: no allocation per row or per batch
//! (the noisy-goal scratch buffers grow once to the batch size and are reused).
//!
//! Goal-conditioned transitions (row i drawn uniformly from the D4RL transition view):
//! - goal source, drawn per row with the config probabilities:
//!   - `future`: the state at row j = min(i + k, last row of i's episode), k ≥ 1 drawn from
//!     Geometric(p) on {1, 2, …} (P(k) = p(1−p)^(k−1)) or Uniform{1..=max_horizon}; target
//!     time t = j. (A terminal row is the last of its episode, so it clamps to j = i.)
//!   - `random`: a uniformly random dataset row j, any episode; no target time.
//!   - `next`: the transition's own next state, j = i + 1, t = i + 1.
//! - goal g = φ(obs[j]) with φ the goal space (GoalSpec indices, or the full observation).
//! - with probability η, g ← D(c, E(c, g) + ε), ε ~ N(0, σ²I), c = φ(obs[max(j − N,
//!   start of j's episode)]) (eq. 3; see `relabel.rs`).
//! - reward and mask from the [`RewardRule`], with τ = i + 1 (the time of next_obs):
//!   - TDM, eq. (2): r = −δ(τ = t)·||φ(s_τ) − g||₂ — zero except at the goal's target time,
//!     where it is minus the goal-space distance of the reached state; mask 0 at τ = t;
//!   - sparse: r = −1, or r = 0 with mask 0 when ||φ(s_τ) − g||₂ <= ε;
//!   - env: the dataset's reward and mask.
//! - for TDM and sparse, the dataset's terminal mask is multiplied in when
//!   `respect_dataset_terminals` (the default: a D4RL terminal is an absorbing state such as
//!   falling over; antmaze's terminals mark the dataset's own goal and may be ignored).
//!
//! Subgoal pairs (g_t, g_{t+N}) for the CVAE (seed 000 §2.1): row t uniform over all rows,
//! partner row min(t + N, last row of t's episode), both projected to goal space.

use super::dataset::Dataset;
use super::relabel::{GoalCodec, GoalSpace, NO_TARGET, RewardRule, sparse_reward, tdm_reward};
use crate::error::{Error, Result};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Geometric, StandardNormal};
use serde::{Deserialize, Serialize};

/// How far ahead a `future` goal is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum FutureOffset {
    /// k ~ Geometric(p) on {1, 2, …}: mean 1/p steps ahead.
    Geometric { p: f64 },
    /// k ~ Uniform{1, …, max_horizon}.
    Uniform { max_horizon: usize },
}

impl Default for FutureOffset {
    fn default() -> Self {
        // The report gives no horizon; 50 steps is its replanning patience, so a low-level
        // goal is at most one subgoal interval ahead.
        Self::Uniform { max_horizon: 50 }
    }
}

/// Noisy out-of-distribution goals (seed 000 eq. 3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoisyGoalConfig {
    /// Probability η that a goal is replaced by its noisy decode. The report gives no value;
    /// 0.1 is ours. Set 0 to train without a CVAE.
    pub eta: f64,
    /// σ of the latent noise ε ~ N(0, σ²I). 1.0 = one prior standard deviation.
    pub latent_noise_std: f32,
    /// N: the condition is the goal-space state this many steps before the goal's row.
    pub context_offset: usize,
}

impl Default for NoisyGoalConfig {
    fn default() -> Self {
        Self {
            eta: 0.1,
            latent_noise_std: 1.0,
            context_offset: 50,
        }
    }
}

/// Goal-relabeled transition sampling. Probabilities `p_future + p_random + p_next` = 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GoalSamplerConfig {
    /// Goal = a future state of the same episode (Algorithm 1 samples only these).
    pub p_future: f64,
    /// Goal = a random dataset state.
    pub p_random: f64,
    /// Goal = the transition's own next state.
    pub p_next: f64,
    pub future_offset: FutureOffset,
    pub reward: RewardRule,
    pub noisy: NoisyGoalConfig,
    /// Multiply in the dataset's terminal mask (see the module docs).
    pub respect_dataset_terminals: bool,
}

impl Default for GoalSamplerConfig {
    fn default() -> Self {
        Self {
            p_future: 1.0,
            p_random: 0.0,
            p_next: 0.0,
            future_offset: FutureOffset::default(),
            reward: RewardRule::default(),
            noisy: NoisyGoalConfig::default(),
            respect_dataset_terminals: true,
        }
    }
}

fn config_err(key: &str, message: String, fix: &str) -> Error {
    Error::DataConfig {
        key: key.to_string(),
        message,
        fix: fix.to_string(),
    }
}

fn check_probability(key: &str, p: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&p) {
        return Err(config_err(
            key,
            format!("is {p}, not a probability"),
            "use a value in [0, 1]",
        ));
    }
    Ok(())
}

impl GoalSamplerConfig {
    /// Range checks; every error names the config key.
    pub fn validate(&self) -> Result<()> {
        check_probability("p_future", self.p_future)?;
        check_probability("p_random", self.p_random)?;
        check_probability("p_next", self.p_next)?;
        let sum = self.p_future + self.p_random + self.p_next;
        if (sum - 1.0).abs() > 1e-6 {
            return Err(config_err(
                "p_future",
                format!("p_future + p_random + p_next = {sum}, not 1"),
                "make the three goal-source probabilities sum to 1",
            ));
        }
        match self.future_offset {
            FutureOffset::Geometric { p } if !(p > 0.0 && p <= 1.0) => {
                return Err(config_err(
                    "future_offset.p",
                    format!("is {p}"),
                    "use a geometric p in (0, 1]",
                ));
            }
            FutureOffset::Uniform { max_horizon: 0 } => {
                return Err(config_err(
                    "future_offset.max_horizon",
                    "is 0".into(),
                    "use a horizon of at least 1 step",
                ));
            }
            _ => {}
        }
        if let RewardRule::Sparse { epsilon } = self.reward
            && !(epsilon.is_finite() && epsilon >= 0.0)
        {
            return Err(config_err(
                "reward.epsilon",
                format!("is {epsilon}"),
                "use a finite radius >= 0",
            ));
        }
        check_probability("noisy.eta", self.noisy.eta)?;
        let s = self.noisy.latent_noise_std;
        if !(s.is_finite() && s >= 0.0) {
            return Err(config_err(
                "noisy.latent_noise_std",
                format!("is {s}"),
                "use a finite std >= 0",
            ));
        }
        Ok(())
    }
}

/// CVAE subgoal pairs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SubgoalPairConfig {
    /// N: steps between g_t and g_{t+N} (clamped at the episode end).
    pub spacing: usize,
}

impl Default for SubgoalPairConfig {
    fn default() -> Self {
        // Same interval as the replanning patience (50 steps in the report).
        Self { spacing: 50 }
    }
}

fn no_transitions(ds: &Dataset) -> Error {
    Error::Dataset {
        path: ds.origin().to_path_buf(),
        key: "timeouts".into(),
        row: None,
        message: "the transition view is empty (every row is a timeout or the last row)".into(),
        fix: "use a dataset with at least two steps in one episode".into(),
    }
}

/// A uniform transition batch: obs, action, reward, next_obs (= obs[i+1]) and mask.
#[derive(Debug, Clone)]
pub struct TransitionBatch {
    size: usize,
    obs_dim: usize,
    act_dim: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub masks: Vec<f32>,
    /// Dataset row of each transition.
    pub rows: Vec<u32>,
}

impl TransitionBatch {
    pub fn new(size: usize, obs_dim: usize, act_dim: usize) -> Self {
        Self {
            size,
            obs_dim,
            act_dim,
            obs: vec![0.0; size * obs_dim],
            actions: vec![0.0; size * act_dim],
            rewards: vec![0.0; size],
            next_obs: vec![0.0; size * obs_dim],
            masks: vec![0.0; size],
            rows: vec![0; size],
        }
    }

    pub fn for_dataset(ds: &Dataset, size: usize) -> Self {
        Self::new(size, ds.obs_dim(), ds.act_dim())
    }

    pub fn len(&self) -> usize {
        self.size
    }

    pub fn is_empty(&self) -> bool {
        self.size == 0
    }
}

/// Uniform sampling from the D4RL transition view.
pub struct UniformSampler<'a> {
    ds: &'a Dataset,
    rng: SmallRng,
}

impl<'a> UniformSampler<'a> {
    pub fn new(ds: &'a Dataset, seed: u64) -> Result<Self> {
        if ds.transitions().is_empty() {
            return Err(no_transitions(ds));
        }
        Ok(Self {
            ds,
            rng: SmallRng::seed_from_u64(seed),
        })
    }

    /// Fills `out` with `out.len()` transitions.
    ///
    /// # Panics
    /// If `out` was allocated for other dimensions (a programming error, not bad input).
    pub fn sample_into(&mut self, out: &mut TransitionBatch) {
        let (od, ad) = (self.ds.obs_dim(), self.ds.act_dim());
        assert!(
            out.obs_dim == od && out.act_dim == ad,
            "TransitionBatch dims do not match the dataset"
        );
        let tr = self.ds.transitions();
        let obs = self.ds.observations().as_slice();
        let act = self.ds.actions().as_slice();
        let rew = self.ds.rewards();
        for b in 0..out.size {
            let k = self.rng.random_range(0..tr.len());
            let row = tr.rows()[k] as usize;
            out.obs[b * od..(b + 1) * od].copy_from_slice(&obs[row * od..(row + 1) * od]);
            out.next_obs[b * od..(b + 1) * od]
                .copy_from_slice(&obs[(row + 1) * od..(row + 2) * od]);
            out.actions[b * ad..(b + 1) * ad].copy_from_slice(&act[row * ad..(row + 1) * ad]);
            out.rewards[b] = rew[row];
            out.masks[b] = tr.masks()[k];
            out.rows[b] = row as u32;
        }
    }
}

/// Where a batch row's goal came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum GoalSource {
    Future,
    Random,
    Next,
}

/// A goal-relabeled transition batch.
#[derive(Debug, Clone)]
pub struct GoalBatch {
    size: usize,
    obs_dim: usize,
    act_dim: usize,
    goal_dim: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// [size, goal_dim].
    pub goals: Vec<f32>,
    /// Relabeled rewards.
    pub rewards: Vec<f32>,
    /// Relabeled masks (0 = do not bootstrap).
    pub masks: Vec<f32>,
    /// Dataset row i of each transition.
    pub rows: Vec<u32>,
    /// Dataset row j the goal was projected from (before noise).
    pub goal_rows: Vec<u32>,
    /// The goal's target time t (= j), or `NO_TARGET` for random goals.
    pub targets: Vec<u32>,
    pub sources: Vec<GoalSource>,
    /// Whether the goal was replaced by a noisy decode.
    pub noisy: Vec<bool>,
}

impl GoalBatch {
    pub fn new(size: usize, obs_dim: usize, act_dim: usize, goal_dim: usize) -> Self {
        Self {
            size,
            obs_dim,
            act_dim,
            goal_dim,
            obs: vec![0.0; size * obs_dim],
            actions: vec![0.0; size * act_dim],
            next_obs: vec![0.0; size * obs_dim],
            goals: vec![0.0; size * goal_dim],
            rewards: vec![0.0; size],
            masks: vec![0.0; size],
            rows: vec![0; size],
            goal_rows: vec![0; size],
            targets: vec![0; size],
            sources: vec![GoalSource::Future; size],
            noisy: vec![false; size],
        }
    }

    pub fn for_sampler(s: &GoalSampler<'_>, size: usize) -> Self {
        Self::new(size, s.ds.obs_dim(), s.ds.act_dim(), s.space.dim())
    }

    pub fn len(&self) -> usize {
        self.size
    }

    pub fn is_empty(&self) -> bool {
        self.size == 0
    }

    pub fn goal_dim(&self) -> usize {
        self.goal_dim
    }

    pub fn goal(&self, b: usize) -> &[f32] {
        &self.goals[b * self.goal_dim..(b + 1) * self.goal_dim]
    }

    pub fn next_obs_row(&self, b: usize) -> &[f32] {
        &self.next_obs[b * self.obs_dim..(b + 1) * self.obs_dim]
    }
}

/// Goal-conditioned transition sampler with HiGOC relabeling (module docs).
pub struct GoalSampler<'a> {
    ds: &'a Dataset,
    space: GoalSpace,
    cfg: GoalSamplerConfig,
    rng: SmallRng,
    geometric: Option<Geometric>,
    /// (batch row, condition row) of rows whose goal gets noise in this batch.
    noisy_rows: Vec<(usize, u32)>,
    cond: Vec<f32>,
    clean: Vec<f32>,
    z: Vec<f32>,
    decoded: Vec<f32>,
}

impl<'a> GoalSampler<'a> {
    pub fn new(
        ds: &'a Dataset,
        space: GoalSpace,
        cfg: GoalSamplerConfig,
        seed: u64,
    ) -> Result<Self> {
        cfg.validate()?;
        if space.obs_dim() != ds.obs_dim() {
            return Err(config_err(
                "goal_space",
                format!(
                    "is defined over obs_dim {} but the dataset has {}",
                    space.obs_dim(),
                    ds.obs_dim()
                ),
                "build the goal space from the env the data came from",
            ));
        }
        if ds.transitions().is_empty() {
            return Err(no_transitions(ds));
        }
        // Build the row → episode map now rather than inside the first batch.
        ds.row_episode();
        let geometric =
            match cfg.future_offset {
                FutureOffset::Geometric { p } => Some(Geometric::new(p).map_err(|e| {
                    config_err("future_offset.p", format!("{e}"), "use p in (0, 1]")
                })?),
                FutureOffset::Uniform { .. } => None,
            };
        Ok(Self {
            ds,
            space,
            cfg,
            rng: SmallRng::seed_from_u64(seed),
            geometric,
            noisy_rows: Vec::new(),
            cond: Vec::new(),
            clean: Vec::new(),
            z: Vec::new(),
            decoded: Vec::new(),
        })
    }

    pub fn space(&self) -> &GoalSpace {
        &self.space
    }

    pub fn config(&self) -> &GoalSamplerConfig {
        &self.cfg
    }

    #[inline]
    fn offset(&mut self) -> usize {
        match (self.cfg.future_offset, &self.geometric) {
            (FutureOffset::Geometric { .. }, Some(g)) => {
                1 + g.sample(&mut self.rng).min(u32::MAX as u64) as usize
            }
            (FutureOffset::Uniform { max_horizon }, _) => self.rng.random_range(1..=max_horizon),
            (FutureOffset::Geometric { .. }, None) => {
                unreachable!("geometric distribution built in new()")
            }
        }
    }

    /// (reward, mask) of batch row `b` under the configured rule.
    #[inline]
    fn relabel(
        &self,
        next_obs: &[f32],
        goal: &[f32],
        tau: u32,
        target: u32,
        env_reward: f32,
        ds_mask: f32,
    ) -> (f32, f32) {
        let (r, m) = match self.cfg.reward {
            RewardRule::Tdm => tdm_reward(tau, target, || self.space.distance(next_obs, goal)),
            RewardRule::Sparse { epsilon } => {
                sparse_reward(self.space.distance(next_obs, goal), epsilon)
            }
            RewardRule::Env => return (env_reward, ds_mask),
        };
        (
            r,
            if self.cfg.respect_dataset_terminals {
                m * ds_mask
            } else {
                m
            },
        )
    }

    /// Fills `out` with `out.len()` goal-relabeled transitions. `codec` is the trained CVAE
    /// for noisy goals; it is required when `noisy.eta > 0`.
    ///
    /// # Panics
    /// If `out` was allocated for other dimensions (a programming error, not bad input).
    pub fn sample_into(
        &mut self,
        out: &mut GoalBatch,
        codec: Option<&dyn GoalCodec>,
    ) -> Result<()> {
        let ds = self.ds;
        let (od, ad, gd) = (ds.obs_dim(), ds.act_dim(), self.space.dim());
        assert!(
            out.obs_dim == od && out.act_dim == ad && out.goal_dim == gd,
            "GoalBatch dims do not match the sampler"
        );
        let eta = self.cfg.noisy.eta;
        if eta > 0.0 && codec.is_none() {
            return Err(config_err(
                "noisy.eta",
                format!("is {eta} but no goal codec (trained CVAE) was given"),
                "pass the CVAE as the codec, or set noisy.eta = 0",
            ));
        }
        let tr = ds.transitions();
        let obs = ds.observations().as_slice();
        let act = ds.actions().as_slice();
        let rew = ds.rewards();
        let row_episode = ds.row_episode();
        let episodes = ds.episodes();
        let n_rows = ds.len();
        let (p_future, p_random) = (self.cfg.p_future, self.cfg.p_random);
        let mixed = p_future < 1.0;
        let context = self.cfg.noisy.context_offset;
        self.noisy_rows.clear();

        for b in 0..out.size {
            let k = self.rng.random_range(0..tr.len());
            let row = tr.rows()[k] as usize;
            let ds_mask = tr.masks()[k];
            let next_obs = &obs[(row + 1) * od..(row + 2) * od];
            out.obs[b * od..(b + 1) * od].copy_from_slice(&obs[row * od..(row + 1) * od]);
            out.next_obs[b * od..(b + 1) * od].copy_from_slice(next_obs);
            out.actions[b * ad..(b + 1) * ad].copy_from_slice(&act[row * ad..(row + 1) * ad]);

            let u: f64 = if mixed { self.rng.random() } else { 0.0 };
            let (source, j, target) = if u < p_future {
                let last = episodes[row_episode[row] as usize].last();
                let j = (row + self.offset()).min(last);
                (GoalSource::Future, j, j as u32)
            } else if u < p_future + p_random {
                (
                    GoalSource::Random,
                    self.rng.random_range(0..n_rows),
                    NO_TARGET,
                )
            } else {
                (GoalSource::Next, row + 1, (row + 1) as u32)
            };
            let goal = &mut out.goals[b * gd..(b + 1) * gd];
            self.space.project(&obs[j * od..(j + 1) * od], goal);
            out.rows[b] = row as u32;
            out.goal_rows[b] = j as u32;
            out.targets[b] = target;
            out.sources[b] = source;

            let noisy = eta > 0.0 && self.rng.random::<f64>() < eta;
            out.noisy[b] = noisy;
            if noisy {
                let start = episodes[row_episode[j] as usize].start;
                self.noisy_rows
                    .push((b, j.saturating_sub(context).max(start) as u32));
                // Reward waits for the noisy goal (below).
                out.rewards[b] = rew[row];
                out.masks[b] = ds_mask;
            } else {
                let (r, m) =
                    self.relabel(next_obs, goal, (row + 1) as u32, target, rew[row], ds_mask);
                out.rewards[b] = r;
                out.masks[b] = m;
            }
        }

        let m = self.noisy_rows.len();
        if m > 0 {
            let codec = codec.expect("checked above");
            let zd = codec.latent_dim();
            self.cond.resize(m * gd, 0.0);
            self.clean.resize(m * gd, 0.0);
            self.decoded.resize(m * gd, 0.0);
            self.z.resize(m * zd, 0.0);
            for (r, &(b, c)) in self.noisy_rows.iter().enumerate() {
                let c = c as usize;
                self.space.project(
                    &obs[c * od..(c + 1) * od],
                    &mut self.cond[r * gd..(r + 1) * gd],
                );
                self.clean[r * gd..(r + 1) * gd].copy_from_slice(&out.goals[b * gd..(b + 1) * gd]);
            }
            codec.encode_batch(m, &self.cond, &self.clean, &mut self.z);
            let sigma = self.cfg.noisy.latent_noise_std;
            for z in self.z.iter_mut() {
                let e: f32 = self.rng.sample(StandardNormal);
                *z += sigma * e;
            }
            codec.decode_batch(m, &self.cond, &self.z, &mut self.decoded);
            for r in 0..m {
                let b = self.noisy_rows[r].0;
                out.goals[b * gd..(b + 1) * gd]
                    .copy_from_slice(&self.decoded[r * gd..(r + 1) * gd]);
                let row = out.rows[b] as usize;
                let next_obs = &obs[(row + 1) * od..(row + 2) * od];
                let (rw, mk) = self.relabel(
                    next_obs,
                    &out.goals[b * gd..(b + 1) * gd],
                    (row + 1) as u32,
                    out.targets[b],
                    out.rewards[b],
                    out.masks[b],
                );
                out.rewards[b] = rw;
                out.masks[b] = mk;
            }
        }
        Ok(())
    }
}

/// A batch of CVAE subgoal pairs (g_t, g_{t+N}).
#[derive(Debug, Clone)]
pub struct SubgoalPairBatch {
    size: usize,
    goal_dim: usize,
    /// g_t, [size, goal_dim].
    pub cond: Vec<f32>,
    /// g_{t+N}, [size, goal_dim].
    pub target: Vec<f32>,
    pub rows: Vec<u32>,
    pub target_rows: Vec<u32>,
}

impl SubgoalPairBatch {
    pub fn new(size: usize, goal_dim: usize) -> Self {
        Self {
            size,
            goal_dim,
            cond: vec![0.0; size * goal_dim],
            target: vec![0.0; size * goal_dim],
            rows: vec![0; size],
            target_rows: vec![0; size],
        }
    }

    pub fn len(&self) -> usize {
        self.size
    }

    pub fn is_empty(&self) -> bool {
        self.size == 0
    }

    pub fn goal_dim(&self) -> usize {
        self.goal_dim
    }
}

/// Same-episode subgoal pairs for CVAE training.
pub struct SubgoalPairSampler<'a> {
    ds: &'a Dataset,
    space: GoalSpace,
    spacing: usize,
    rng: SmallRng,
}

impl<'a> SubgoalPairSampler<'a> {
    pub fn new(
        ds: &'a Dataset,
        space: GoalSpace,
        cfg: SubgoalPairConfig,
        seed: u64,
    ) -> Result<Self> {
        if cfg.spacing == 0 {
            return Err(config_err(
                "spacing",
                "is 0".into(),
                "use a subgoal spacing of at least 1 step",
            ));
        }
        if space.obs_dim() != ds.obs_dim() {
            return Err(config_err(
                "goal_space",
                format!(
                    "is defined over obs_dim {} but the dataset has {}",
                    space.obs_dim(),
                    ds.obs_dim()
                ),
                "build the goal space from the env the data came from",
            ));
        }
        // Build the row → episode map now rather than inside the first batch.
        ds.row_episode();
        Ok(Self {
            ds,
            space,
            spacing: cfg.spacing,
            rng: SmallRng::seed_from_u64(seed),
        })
    }

    /// Fills `out` with `out.len()` pairs.
    ///
    /// # Panics
    /// If `out` was allocated for another goal dimension (a programming error).
    pub fn sample_into(&mut self, out: &mut SubgoalPairBatch) {
        let gd = self.space.dim();
        assert!(
            out.goal_dim == gd,
            "SubgoalPairBatch goal_dim does not match the goal space"
        );
        let od = self.ds.obs_dim();
        let obs = self.ds.observations().as_slice();
        let row_episode = self.ds.row_episode();
        let episodes = self.ds.episodes();
        for b in 0..out.size {
            let t = self.rng.random_range(0..self.ds.len());
            let j = (t + self.spacing).min(episodes[row_episode[t] as usize].last());
            self.space.project(
                &obs[t * od..(t + 1) * od],
                &mut out.cond[b * gd..(b + 1) * gd],
            );
            self.space.project(
                &obs[j * od..(j + 1) * od],
                &mut out.target[b * gd..(b + 1) * gd],
            );
            out.rows[b] = t as u32;
            out.target_rows[b] = j as u32;
        }
    }
}
