//! HIRO: HIerarchical Reinforcement learning with Off-policy correction.
//!
//! Nachum, Gu, Lee, Levine, "Data-Efficient Hierarchical Reinforcement Learning", NeurIPS 2018
//! (arXiv:1805.08296); seed 001 and `../shared/DESIGN.md` ("Algorithm decisions").
//!
//! Two TD3 agents ([`super::td3::Td3`]). Every c = 10 steps the high level μ_hi observes s_t
//! and proposes a goal g_t ∈ [−b, b] (a desired change of the goal-space projection s^G of
//! the state, `goal_dims`, within per-dim bounds b); in between, the goal follows the state:
//!
//! - goal transition h(s, g, s') = s^G + g − s'^G (the absolute target s^G + g stays fixed);
//! - the low level μ_lo(s, g) acts every step and learns from the intrinsic reward
//!   r(s, g, s') = −||s^G + g − s'^G|| on transitions (s_t, g_t, a_t, r_t, s_{t+1},
//!   g_{t+1} = h(s_t, g_t, s_{t+1})): its TD3 target bootstraps from Q_lo(s', g', ·);
//! - the high level learns from (s_t, g̃_t, Σ_{i<c} R_{t+i}, s_{t+c}) with the summed env
//!   reward, and its TD3 losses over the goal as its action.
//!
//! Off-policy correction: when a high-level transition is sampled, its goal is relabelled to
//! the candidate g̃ that makes the stored low-level actions most likely under the *current*
//! low-level policy, whose behaviour is a Gaussian around its deterministic action:
//!
//!   g̃ = argmax_{g̃ ∈ C} log μ_lo(a_{t:t+c−1} | s_{t:t+c−1}, g̃_{t:t+c−1})
//!     = argmax_{g̃ ∈ C} −½ Σ_i ||a_{t+i} − μ_lo(s_{t+i}, g̃_{t+i})||² (+ const),
//!
//! where g̃_{t+i} follows h from g̃_t = g̃, i.e. g̃_{t+i} = s_t^G + g̃ − s_{t+i}^G, and C holds
//! 10 candidates: the original g_t, s_{t+c}^G − s_t^G, and 8 samples of
//! N(s_{t+c}^G − s_t^G, (σ_c·b)²) (σ_c = 0.5, as the authors' code), all clipped to [−b, b].
//!
//! Implementation notes:
//! - Goals are raw state deltas for the low level (input [s | g]); the high level's action is
//!   g / b ∈ [−1, 1] (its tanh output), so its exploration and smoothing noise are relative to
//!   the bounds.
//! - Paper defaults for both levels: actor lr 1e-4, critic lr 1e-3, 300-300 networks
//!   ([`Td3Config::hiro_level`]), 200k-transition buffers.
//! - A segment ends early when the episode does; its high transition then covers k < c steps
//!   (mask 0 on termination, 1 on truncation) and the correction scores those k steps. The
//!   low level bootstraps through env terminations unless `low_on_termination` says
//!   otherwise ([`LowTermination`]: with rewards ≤ 0 a plain terminal mask teaches it to end
//!   episodes; `worst_case` charges the rest of the episode the worst intrinsic reward).
//! - One high-level update per `high_update_every` low-level updates (default c: one per
//!   high-level transition collected, the low level's update-to-data ratio).
//! - The correction scores every candidate of a whole batch in one batched forward of the
//!   low-level actor (B × 10 × c rows).
//! - The levels' seeds derive from `seed` (the low level's from (seed, 1), the high level's
//!   from (seed, 2)); their own `seed` keys must stay 0.

use super::td3::{Td3, Td3Config};
use super::{Agent, AgentDims, Batch, Metrics, write_checkpoint};
use crate::data::columns::{WriteStats, read_columns, take_column, write_columns};
use crate::data::replay::{ReplayBuffer, Transition};
use crate::error::{Error, Result};
use crate::nn::normalizer::InputNormalizer;
use crate::rng::StreamRng;
use burn::tensor::Device;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const NAME: &str = "hiro";
const FORMAT: u32 = 1;
const META_FILE: &str = "hiro.json";
const LOW_REPLAY: &str = "low_replay.bin";
const HIGH_REPLAY: &str = "high_replay.bin";
const HIGH_SEGMENTS: &str = "high_segments.bin";
/// What [`Hiro::save_replay`] writes beside the networks.
pub const REPLAY_FILES: [&str; 3] = [LOW_REPLAY, HIGH_REPLAY, HIGH_SEGMENTS];

/// How the low level's TD target treats an env termination.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LowTermination {
    /// Bootstrap through it (mask 1), the default: the intrinsic reward is ≤ 0, so a plain
    /// terminal mask makes ending the episode the best thing the low level can do (on
    /// inverted-pendulum it learns to drop the pole in three steps). The targets then read
    /// Q at terminal next states that the buffer never trains: on inverted-pendulum that
    /// extrapolation diverged after ~20k env steps.
    #[default]
    Bootstrap,
    /// Mask 0: the episode's end is worth nothing more.
    Mask,
    /// Mask 0 and the rest of the episode charged the worst intrinsic reward forever:
    /// r + γ·r_worst / (1 − γ), r_worst = −intrinsic_scale·2·‖b‖ (b the goal bounds, so
    /// ‖s + g − s'‖ ≤ ‖g‖ + ‖s − s'‖ is at most about 2‖b‖). Falling is then the worst
    /// outcome, and the target is anchored instead of extrapolated.
    WorstCase,
}

/// The low level's (reward, mask) for a step with intrinsic reward `intrinsic` that
/// `terminated` the episode or not, under `mode`; `terminal_value` is γ·r_worst / (1 − γ)
/// ([`Hiro::terminal_value`]).
pub fn low_reward_and_mask(
    intrinsic: f32,
    terminated: bool,
    mode: LowTermination,
    terminal_value: f32,
) -> (f32, f32) {
    match (terminated, mode) {
        (false, _) | (true, LowTermination::Bootstrap) => (intrinsic, 1.0),
        (true, LowTermination::Mask) => (intrinsic, 0.0),
        (true, LowTermination::WorstCase) => (intrinsic + terminal_value, 0.0),
    }
}

/// HIRO hyperparameters (paper defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HiroConfig {
    /// c: env steps per high-level decision.
    pub c: usize,
    /// Observation indices forming the goal space (empty: every observation dimension).
    pub goal_dims: Vec<usize>,
    /// Bound b per goal dim (goals lie in [−b, b]); a single value applies to every dim.
    pub goal_bounds: Vec<f32>,
    /// Candidates scored by the off-policy correction (the original goal, s_{t+c} − s_t, and
    /// `candidates − 2` Gaussian samples around the latter).
    pub candidates: usize,
    /// σ of the Gaussian candidates as a fraction of each dim's bound.
    pub candidate_std: f32,
    /// Relabel high-level goals when training (false: plain off-policy high level, an
    /// ablation).
    pub off_policy_correction: bool,
    /// Multiplies the intrinsic reward −||s + g − s'||.
    pub intrinsic_scale: f32,
    /// Multiplies the summed env reward of a high-level transition.
    pub high_reward_scale: f32,
    /// What an env termination means to the low level (the high level, which sees the env
    /// reward, always keeps the true terminal mask). HIRO's Ant tasks never terminate, so
    /// the paper does not meet this.
    pub low_on_termination: LowTermination,
    pub low_buffer: usize,
    pub high_buffer: usize,
    /// One high-level update per this many low-level updates.
    pub high_update_every: u64,
    pub low: Td3Config,
    pub high: Td3Config,
    pub seed: u64,
}

impl Default for HiroConfig {
    fn default() -> Self {
        Self {
            c: 10,
            goal_dims: Vec::new(),
            goal_bounds: vec![1.0],
            candidates: 10,
            candidate_std: 0.5,
            off_policy_correction: true,
            intrinsic_scale: 1.0,
            high_reward_scale: 1.0,
            low_on_termination: LowTermination::Bootstrap,
            low_buffer: 200_000,
            high_buffer: 200_000,
            high_update_every: 10,
            low: Td3Config::hiro_level(),
            high: Td3Config::hiro_level(),
            seed: 0,
        }
    }
}

impl HiroConfig {
    /// Checks the config against an env with `obs_dim` observation features; returns the
    /// goal indices and the per-dim bounds.
    pub fn resolve(&self, obs_dim: usize) -> Result<(Vec<usize>, Vec<f32>)> {
        let bad = |key: &'static str, value: String, message: String| {
            Err(Error::AgentConfig {
                agent: NAME,
                key,
                value,
                message,
            })
        };
        for (key, v) in [
            ("c", self.c),
            ("candidates", self.candidates),
            ("low_buffer", self.low_buffer),
            ("high_buffer", self.high_buffer),
        ] {
            if v == 0 {
                return bad(key, "0".into(), "must be at least 1".into());
            }
        }
        if self.high_update_every == 0 {
            return bad("high_update_every", "0".into(), "must be at least 1".into());
        }
        if self.candidates < 2 {
            return bad(
                "candidates",
                self.candidates.to_string(),
                "needs at least the original goal and s_{t+c} − s_t (2)".into(),
            );
        }
        for (key, v) in [
            ("candidate_std", self.candidate_std),
            ("intrinsic_scale", self.intrinsic_scale),
            ("high_reward_scale", self.high_reward_scale),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(key, v.to_string(), "must be a finite value ≥ 0".into());
            }
        }
        for (key, level) in [("low", &self.low), ("high", &self.high)] {
            if level.seed != 0 {
                return bad(
                    key,
                    format!("{{ seed = {} }}", level.seed),
                    "the levels' seeds derive from the HIRO seed (train.seed); remove `seed`"
                        .into(),
                );
            }
            level.check()?;
        }
        let goal_dims: Vec<usize> = if self.goal_dims.is_empty() {
            (0..obs_dim).collect()
        } else {
            self.goal_dims.clone()
        };
        if let Some(&i) = goal_dims.iter().find(|&&i| i >= obs_dim) {
            return bad(
                "goal_dims",
                format!("{:?}", self.goal_dims),
                format!("index {i} is past the observation's {obs_dim} features"),
            );
        }
        let bounds = match self.goal_bounds.len() {
            1 => vec![self.goal_bounds[0]; goal_dims.len()],
            n if n == goal_dims.len() => self.goal_bounds.clone(),
            n => {
                return bad(
                    "goal_bounds",
                    format!("{:?}", self.goal_bounds),
                    format!(
                        "has {n} values; give one, or one per goal dim ({})",
                        goal_dims.len()
                    ),
                );
            }
        };
        if bounds.iter().any(|b| !(*b > 0.0 && b.is_finite())) {
            return bad(
                "goal_bounds",
                format!("{:?}", self.goal_bounds),
                "bounds must be positive and finite".into(),
            );
        }
        Ok((goal_dims, bounds))
    }
}

/// s^G: the goal-space projection of `obs` (`idx` into it) written into `out`.
pub fn project(obs: &[f32], idx: &[usize], out: &mut [f32]) {
    for (o, &i) in out.iter_mut().zip(idx) {
        *o = obs[i];
    }
}

/// h(s, g, s') = s + g − s' (all in goal space), written into `out`.
pub fn goal_transition(s: &[f32], g: &[f32], s_next: &[f32], out: &mut [f32]) {
    for (((o, s), g), n) in out.iter_mut().zip(s).zip(g).zip(s_next) {
        *o = s + g - n;
    }
}

/// r(s, g, s') = −||s + g − s'|| (goal space).
pub fn intrinsic_reward(s: &[f32], g: &[f32], s_next: &[f32]) -> f32 {
    let sq: f32 = s
        .iter()
        .zip(g)
        .zip(s_next)
        .map(|((s, g), n)| (s + g - n) * (s + g - n))
        .sum();
    -sq.sqrt()
}

/// The correction's candidate goals `[K, G]`: the original goal, Δ = s_{t+c}^G − s_t^G, and
/// K − 2 draws of N(Δ, (σ·b)²); all clipped to [−b, b].
pub fn correction_candidates(
    original: &[f32],
    delta: &[f32],
    bounds: &[f32],
    count: usize,
    std_frac: f32,
    rng: &mut impl Rng,
) -> Vec<f32> {
    let g = bounds.len();
    let mut out = Vec::with_capacity(count * g);
    out.extend_from_slice(original);
    out.extend_from_slice(delta);
    for _ in 2..count {
        for (d, b) in delta.iter().zip(bounds) {
            let e: f32 = StandardNormal.sample(rng);
            out.push(d + e * std_frac * b);
        }
    }
    for (k, x) in out.iter_mut().enumerate() {
        let b = bounds[k % g];
        *x = x.clamp(-b, b);
    }
    out
}

/// The goal a candidate g̃ implies at each step of its segment: g̃_{t+i} = s_t^G + g̃ −
/// s_{t+i}^G (h applied i times). `states` `[k, G]` (goal space, s_t first) → `[k, G]`.
pub fn candidate_goal_sequence(start: &[f32], candidate: &[f32], states: &[f32]) -> Vec<f32> {
    let g = start.len();
    let mut out = vec![0.0; states.len()];
    for (row, s) in out.chunks_mut(g).zip(states.chunks(g)) {
        for j in 0..g {
            row[j] = start[j] + candidate[j] - s[j];
        }
    }
    out
}

/// log μ_lo(a | s, g̃) up to a constant for a Gaussian behaviour around the deterministic
/// action: −½ Σ_i ||a_i − μ_i||² over a segment (`actions`, `means` `[k, A]`).
pub fn correction_log_likelihood(actions: &[f32], means: &[f32]) -> f32 {
    -0.5 * actions
        .iter()
        .zip(means)
        .map(|(a, m)| (a - m) * (a - m))
        .sum::<f32>()
}

/// Index of the best score (the first on ties, so the original goal wins a tie).
pub fn best_candidate(scores: &[f32]) -> usize {
    let mut best = 0;
    for (i, &s) in scores.iter().enumerate() {
        if s > scores[best] {
            best = i;
        }
    }
    best
}

/// One stored high-level segment, for the correction.
#[derive(Clone, Copy, Debug)]
pub struct Segment<'a> {
    /// s_t, s_{t+1}, …, s_{t+k−1} (full observations), `[k, obs_dim]`.
    pub obs: &'a [f32],
    /// The low-level actions a_t … a_{t+k−1}, `[k, act_dim]`.
    pub actions: &'a [f32],
    /// s_{t+k}.
    pub end: &'a [f32],
    /// The goal g_t it was collected with (raw, `[G]`).
    pub goal: &'a [f32],
}

/// The off-policy correction of a batch of segments: for each, the candidate (see
/// [`correction_candidates`]) maximising [`correction_log_likelihood`] under `low`'s
/// deterministic action. Returns the chosen raw goals `[n, G]` and the chosen candidate
/// indices (0: the original goal, 1: s_{t+k} − s_t).
pub fn relabel_goals(
    low: &dyn Agent,
    goal_idx: &[usize],
    bounds: &[f32],
    segments: &[Segment<'_>],
    candidates: usize,
    std_frac: f32,
    rng: &mut impl Rng,
) -> Result<(Vec<f32>, Vec<usize>)> {
    let AgentDims {
        obs_dim: o,
        act_dim: a,
        goal_dim: g,
    } = low.dims();
    let mut cands = Vec::with_capacity(segments.len());
    let (mut rows_obs, mut rows_goal) = (Vec::new(), Vec::new());
    let (mut start, mut end, mut states) = (vec![0.0; g], vec![0.0; g], Vec::new());
    for seg in segments {
        let k = seg.obs.len() / o;
        project(&seg.obs[..o], goal_idx, &mut start);
        project(seg.end, goal_idx, &mut end);
        let delta: Vec<f32> = end.iter().zip(&start).map(|(e, s)| e - s).collect();
        let c = correction_candidates(seg.goal, &delta, bounds, candidates, std_frac, rng);
        states.resize(k * g, 0.0);
        for (row, s) in states.chunks_mut(g).zip(seg.obs.chunks(o)) {
            project(s, goal_idx, row);
        }
        for cand in c.chunks(g) {
            rows_obs.extend_from_slice(seg.obs);
            rows_goal.extend(candidate_goal_sequence(&start, cand, &states));
        }
        cands.push(c);
    }
    // One batched forward for every (segment, candidate, step); lockstep members make it
    // together (they correct at the same update).
    let means = low.act_in_step(&rows_obs, Some(&rows_goal), true)?;
    let (mut goals, mut chosen) = (Vec::with_capacity(segments.len() * g), Vec::new());
    let mut row = 0;
    for (seg, c) in segments.iter().zip(&cands) {
        let k = seg.obs.len() / o;
        let scores: Vec<f32> = (0..candidates)
            .map(|m| {
                let mu = &means[(row + m * k) * a..(row + (m + 1) * k) * a];
                correction_log_likelihood(seg.actions, mu)
            })
            .collect();
        row += candidates * k;
        let best = best_candidate(&scores);
        goals.extend_from_slice(&c[best * g..(best + 1) * g]);
        chosen.push(best);
    }
    Ok((goals, chosen))
}

/// How the hierarchy picks actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActMode {
    /// Uniform goals and actions (warm-up).
    Random,
    /// Policy modes plus each level's TD3 exploration noise.
    Explore,
    /// Policy modes.
    Deterministic,
}

/// The per-env-copy state of a running hierarchy: the current goal and the steps into the
/// current c-step segment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HiroRollout {
    n: usize,
    goal_dim: usize,
    /// g_t of every copy, raw, `[n, G]`.
    pub goals: Vec<f32>,
    /// The high-level action (g / b) that started every copy's segment, `[n, G]`.
    pub segment_goal: Vec<f32>,
    /// Steps into the current segment (0: a new goal is due).
    pub t: Vec<usize>,
}

impl HiroRollout {
    pub fn new(n: usize, goal_dim: usize) -> Self {
        Self {
            n,
            goal_dim,
            goals: vec![0.0; n * goal_dim],
            segment_goal: vec![0.0; n * goal_dim],
            t: vec![0; n],
        }
    }
}

/// A segment being collected in one env copy.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct OpenSegment {
    obs: Vec<f32>,
    actions: Vec<f32>,
    reward: f32,
}

/// HIRO's training-side counters, read by the online loop.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HiroStats {
    pub high_updates: u64,
    /// Share of corrected goals that kept the original goal / took s_{t+c} − s_t.
    pub kept_original: f64,
    pub took_delta: f64,
}

/// [`Hiro::in_flight`]: what an exact resume needs beyond the checkpoint's weights and
/// buffers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HiroInFlight {
    rng: StreamRng,
    open: Vec<OpenSegment>,
    stats: HiroStats,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct HiroMeta {
    agent: String,
    format: u32,
    obs_dim: usize,
    act_dim: usize,
    config: HiroConfig,
    low_steps: u64,
    high_steps: u64,
}

/// The two-level agent with its replay buffers.
pub struct Hiro {
    config: HiroConfig,
    obs_dim: usize,
    act_dim: usize,
    goal_idx: Vec<usize>,
    bounds: Vec<f32>,
    /// γ·r_worst / (1 − γ), what [`LowTermination::WorstCase`] adds at a termination.
    terminal_value: f32,
    /// The levels' TD3 agents, or their places in lockstep members' batched models
    /// ([`Hiro::new_seated`]).
    pub low: Box<dyn Agent>,
    pub high: Box<dyn Agent>,
    low_buf: ReplayBuffer,
    /// (s_t, g_t / b, Σ R, s_{t+k}, mask); the segments live in `seg_*` at the same slot.
    high_buf: ReplayBuffer,
    seg_obs: Vec<f32>,
    seg_act: Vec<f32>,
    seg_len: Vec<usize>,
    open: Vec<OpenSegment>,
    rng: StreamRng,
    low_updates: u64,
    stats: HiroStats,
    scratch: Batch,
}

/// A level of the hierarchy.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Level {
    Low,
    High,
}

/// What takes a level's TD3 agent and gives the agent that level trains with: the agent
/// itself, or its place among online `--seeds` members in lockstep (`train::lockstep`).
pub type SeatLevel<'a> = dyn FnMut(Level, Td3) -> Result<Box<dyn Agent>> + 'a;

/// Each level trains with its own agent.
fn alone(_: Level, agent: Td3) -> Result<Box<dyn Agent>> {
    Ok(Box::new(agent))
}

fn level_seed(seed: u64, level: usize) -> u64 {
    crate::env::vector::episode_seed(seed, level, 0)
}

impl Hiro {
    /// A fresh agent for an env with `obs_dim` / `act_dim` (actions in [−1, 1]).
    pub fn new(
        config: HiroConfig,
        obs_dim: usize,
        act_dim: usize,
        device: &Device,
    ) -> Result<Self> {
        Self::new_seated(config, obs_dim, act_dim, device, &mut alone)
    }

    /// [`Hiro::new`] with each level's agent handed to `seat` first (low, then high).
    pub fn new_seated(
        config: HiroConfig,
        obs_dim: usize,
        act_dim: usize,
        device: &Device,
        seat: &mut SeatLevel<'_>,
    ) -> Result<Self> {
        let (low, high) = Self::levels(&config, obs_dim, act_dim, device)?;
        Self::assemble(config, obs_dim, act_dim, low, high, seat)
    }

    /// Fresh TD3 agents of both levels: the low one on [s | g] with raw goals, the high one
    /// on s with the goal / b as its action.
    fn levels(
        config: &HiroConfig,
        obs_dim: usize,
        act_dim: usize,
        device: &Device,
    ) -> Result<(Td3, Td3)> {
        let (goal_idx, _) = config.resolve(obs_dim)?;
        let g = goal_idx.len();
        let level = |cfg: &Td3Config, level: usize, dims: AgentDims| {
            let cfg = Td3Config {
                seed: level_seed(config.seed, level),
                ..cfg.clone()
            };
            Td3::new(
                cfg,
                dims,
                InputNormalizer::identity(obs_dim, dims.goal_dim),
                device,
            )
        };
        let low_dims = AgentDims {
            obs_dim,
            act_dim,
            goal_dim: g,
        };
        let high_dims = AgentDims {
            obs_dim,
            act_dim: g,
            goal_dim: 0,
        };
        Ok((
            level(&config.low, 1, low_dims)?,
            level(&config.high, 2, high_dims)?,
        ))
    }

    /// The agent around its levels (each handed to `seat`), with empty buffers.
    fn assemble(
        config: HiroConfig,
        obs_dim: usize,
        act_dim: usize,
        low: Td3,
        high: Td3,
        seat: &mut SeatLevel<'_>,
    ) -> Result<Self> {
        let (goal_idx, bounds) = config.resolve(obs_dim)?;
        let (low_dims, high_dims) = (low.dims(), high.dims());
        let c = config.c;
        let worst =
            -config.intrinsic_scale * 2.0 * bounds.iter().map(|b| b * b).sum::<f32>().sqrt();
        let gamma = config.low.discount as f32;
        let terminal_value = gamma * worst / (1.0 - gamma).max(1e-6);
        Ok(Self {
            terminal_value,
            low_buf: ReplayBuffer::new(config.low_buffer, low_dims, level_seed(config.seed, 3))?,
            high_buf: ReplayBuffer::new(config.high_buffer, high_dims, level_seed(config.seed, 4))?,
            seg_obs: vec![0.0; config.high_buffer * c * obs_dim],
            seg_act: vec![0.0; config.high_buffer * c * act_dim],
            seg_len: vec![0; config.high_buffer],
            open: Vec::new(),
            rng: StreamRng::seed_from_u64(level_seed(config.seed, 5)),
            low_updates: 0,
            stats: HiroStats::default(),
            scratch: Batch::default(),
            low: seat(Level::Low, low)?,
            high: seat(Level::High, high)?,
            config,
            obs_dim,
            act_dim,
            goal_idx,
            bounds,
        })
    }

    pub fn config(&self) -> &HiroConfig {
        &self.config
    }

    pub fn goal_dims(&self) -> &[usize] {
        &self.goal_idx
    }

    /// γ·r_worst / (1 − γ) with r_worst = −intrinsic_scale·2·‖b‖: what
    /// [`LowTermination::WorstCase`] adds to the low level's reward at a termination.
    pub fn terminal_value(&self) -> f32 {
        self.terminal_value
    }

    pub fn goal_bounds(&self) -> &[f32] {
        &self.bounds
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    pub fn stats(&self) -> HiroStats {
        self.stats
    }

    /// Low-level transitions stored / high-level transitions stored.
    pub fn buffer_lens(&self) -> (usize, usize) {
        (self.low_buf.len(), self.high_buf.len())
    }

    /// A rollout state for `n` env copies (every copy due for a new goal).
    pub fn rollout(&self, n: usize) -> HiroRollout {
        HiroRollout::new(n, self.goal_idx.len())
    }

    /// Low-level actions `[n, act_dim]` for `obs` `[n, obs_dim]`; copies whose segment starts
    /// now first get a new goal from the high level (uniform in the bounds in `Random` mode).
    pub fn act(&mut self, r: &mut HiroRollout, obs: &[f32], mode: ActMode) -> Result<Vec<f32>> {
        let mut rng = std::mem::replace(&mut self.rng, StreamRng::seed_from_u64(0));
        let out = self.act_with(r, obs, mode, &mut rng);
        self.rng = rng;
        out
    }

    /// [`Hiro::act`] with the caller's random numbers and no mutation of the agent (what
    /// evaluation uses).
    pub fn act_with(
        &self,
        r: &mut HiroRollout,
        obs: &[f32],
        mode: ActMode,
        rng: &mut impl Rng,
    ) -> Result<Vec<f32>> {
        let (o, g, n) = (self.obs_dim, r.goal_dim, r.n);
        if obs.len() != n * o {
            return Err(Error::AgentInput {
                agent: NAME,
                field: "obs",
                expected: n * o,
                got: obs.len(),
                what: format!("{n} env copies × {o}"),
            });
        }
        let due: Vec<usize> = (0..n).filter(|&i| r.t[i] == 0).collect();
        // The high level is asked every step, for no rows where no copy is due: levels in
        // lockstep take every turn together.
        let high: Vec<f32> = match mode {
            ActMode::Random => (0..due.len() * g)
                .map(|_| rng.random_range(-1.0..=1.0))
                .collect(),
            _ => {
                let rows: Vec<f32> = due
                    .iter()
                    .flat_map(|&i| obs[i * o..(i + 1) * o].iter().copied())
                    .collect();
                self.high.act(&rows, None, mode == ActMode::Deterministic)?
            }
        };
        for (k, &i) in due.iter().enumerate() {
            let h = &high[k * g..(k + 1) * g];
            r.segment_goal[i * g..(i + 1) * g].copy_from_slice(h);
            for j in 0..g {
                r.goals[i * g + j] = h[j] * self.bounds[j];
            }
        }
        match mode {
            ActMode::Random => Ok((0..n * self.act_dim)
                .map(|_| rng.random_range(-1.0..=1.0))
                .collect()),
            _ => self
                .low
                .act(obs, Some(&r.goals), mode == ActMode::Deterministic),
        }
    }

    /// After an env step: every copy's goal follows h, and a copy whose segment is over
    /// (c steps, or `done`) is due for a new goal. `next_obs` is each copy's s_{t+1} (the
    /// final observation where the episode ended).
    pub fn advance(&self, r: &mut HiroRollout, obs: &[f32], next_obs: &[f32], done: &[bool]) {
        let (o, g) = (self.obs_dim, r.goal_dim);
        let (mut s, mut s2, mut h) = (vec![0.0; g], vec![0.0; g], vec![0.0; g]);
        for i in 0..r.n {
            r.t[i] += 1;
            if r.t[i] >= self.config.c || done[i] {
                r.t[i] = 0;
                continue;
            }
            project(&obs[i * o..(i + 1) * o], &self.goal_idx, &mut s);
            project(&next_obs[i * o..(i + 1) * o], &self.goal_idx, &mut s2);
            goal_transition(&s, &r.goals[i * g..(i + 1) * g], &s2, &mut h);
            r.goals[i * g..(i + 1) * g].copy_from_slice(&h);
        }
    }

    /// Stores what every copy just did — the low-level transition, and the high-level one
    /// where a segment ends — then [`Hiro::advance`]s the rollout. Call after `act` and the
    /// env step, with the same rollout.
    #[allow(clippy::too_many_arguments)]
    pub fn observe(
        &mut self,
        r: &mut HiroRollout,
        obs: &[f32],
        actions: &[f32],
        rewards: &[f32],
        next_obs: &[f32],
        terminated: &[bool],
        done: &[bool],
    ) -> Result<()> {
        let (o, a, g, c) = (self.obs_dim, self.act_dim, r.goal_dim, self.config.c);
        if self.open.len() != r.n {
            self.open = vec![OpenSegment::default(); r.n];
        }
        let (mut s, mut s2, mut g2) = (vec![0.0; g], vec![0.0; g], vec![0.0; g]);
        for i in 0..r.n {
            let (oi, ni) = (&obs[i * o..(i + 1) * o], &next_obs[i * o..(i + 1) * o]);
            let ai = &actions[i * a..(i + 1) * a];
            let gi = &r.goals[i * g..(i + 1) * g];
            project(oi, &self.goal_idx, &mut s);
            project(ni, &self.goal_idx, &mut s2);
            goal_transition(&s, gi, &s2, &mut g2);
            let mask = if terminated[i] { 0.0 } else { 1.0 };
            let (low_reward, low_mask) = low_reward_and_mask(
                self.config.intrinsic_scale * intrinsic_reward(&s, gi, &s2),
                terminated[i],
                self.config.low_on_termination,
                self.terminal_value,
            );
            self.low_buf.push(Transition {
                obs: oi,
                action: ai,
                reward: low_reward,
                next_obs: ni,
                mask: low_mask,
                goal: Some(gi),
                next_goal: Some(&g2),
            })?;
            let seg = &mut self.open[i];
            if r.t[i] == 0 {
                seg.obs.clear();
                seg.actions.clear();
                seg.reward = 0.0;
            }
            seg.obs.extend_from_slice(oi);
            seg.actions.extend_from_slice(ai);
            seg.reward += rewards[i];
            let k = r.t[i] + 1;
            if k >= c || done[i] {
                let slot = self.high_buf.push(Transition {
                    obs: &seg.obs[..o],
                    action: &r.segment_goal[i * g..(i + 1) * g],
                    reward: self.config.high_reward_scale * seg.reward,
                    next_obs: ni,
                    mask,
                    goal: None,
                    next_goal: None,
                })?;
                self.seg_obs[slot * c * o..slot * c * o + k * o].copy_from_slice(&seg.obs);
                self.seg_act[slot * c * a..slot * c * a + k * a].copy_from_slice(&seg.actions);
                self.seg_len[slot] = k;
            }
        }
        self.advance(r, obs, next_obs, done);
        Ok(())
    }

    /// One low-level update (and a high-level one every `high_update_every`), on batches of
    /// `batch_size`; `None` until both buffers hold data.
    pub fn update(&mut self, batch_size: usize) -> Result<Option<(Metrics, Option<Metrics>)>> {
        if self.low_buf.is_empty() || self.high_buf.is_empty() {
            return Ok(None);
        }
        let mut batch = std::mem::take(&mut self.scratch);
        // The low level's rows carry g' = h(s, g, s'), which its target bootstraps from.
        self.low_buf.sample_into(batch_size, &mut batch)?;
        let low = self.low.update(&batch)?;
        self.low_updates += 1;
        let high = if self
            .low_updates
            .is_multiple_of(self.config.high_update_every)
        {
            let slots = self.high_buf.sample_into(batch_size, &mut batch)?;
            if self.config.off_policy_correction {
                self.correct(&slots, &mut batch)?;
            }
            self.stats.high_updates += 1;
            Some(self.high.update(&batch)?)
        } else {
            None
        };
        self.scratch = batch;
        Ok(Some((low, high)))
    }

    /// Relabels the goals (`batch.actions`, as g / b) of the high-level rows at `slots`.
    fn correct(&mut self, slots: &[usize], batch: &mut Batch) -> Result<()> {
        let (o, a, c, g) = (
            self.obs_dim,
            self.act_dim,
            self.config.c,
            self.goal_idx.len(),
        );
        let raw: Vec<Vec<f32>> = slots
            .iter()
            .map(|&s| {
                self.high_buf
                    .action(s)
                    .iter()
                    .zip(&self.bounds)
                    .map(|(x, b)| x * b)
                    .collect()
            })
            .collect();
        let segments: Vec<Segment<'_>> = slots
            .iter()
            .zip(&raw)
            .enumerate()
            .map(|(row, (&s, goal))| {
                let k = self.seg_len[s];
                Segment {
                    obs: &self.seg_obs[s * c * o..s * c * o + k * o],
                    actions: &self.seg_act[s * c * a..s * c * a + k * a],
                    end: &batch.next_obs[row * o..(row + 1) * o],
                    goal,
                }
            })
            .collect();
        let (goals, chosen) = relabel_goals(
            &*self.low,
            &self.goal_idx,
            &self.bounds,
            &segments,
            self.config.candidates,
            self.config.candidate_std,
            &mut self.rng,
        )?;
        for (out, (x, b)) in batch
            .actions
            .iter_mut()
            .zip(goals.iter().zip(self.bounds.iter().cycle()))
        {
            *out = (x / b).clamp(-1.0, 1.0);
        }
        let n = chosen.len().max(1) as f64;
        // Running shares over this batch (a diagnostic of how stale the stored goals are).
        self.stats.kept_original = chosen.iter().filter(|&&k| k == 0).count() as f64 / n;
        self.stats.took_delta = chosen.iter().filter(|&&k| k == 1).count() as f64 / n;
        debug_assert_eq!(goals.len(), slots.len() * g);
        Ok(())
    }

    /// Writes `dir/hiro.json`, `dir/low/` and `dir/high/` (atomically as a whole). The replay
    /// buffers are [`Hiro::save_replay`]'s.
    pub fn save(&self, dir: &Path) -> Result<()> {
        write_checkpoint(dir, |tmp| {
            self.low.save(&tmp.join("low"))?;
            self.high.save(&tmp.join("high"))?;
            let meta = HiroMeta {
                agent: NAME.into(),
                format: FORMAT,
                obs_dim: self.obs_dim,
                act_dim: self.act_dim,
                config: self.config.clone(),
                low_steps: self.low.steps(),
                high_steps: self.high.steps(),
            };
            let path = tmp.join(META_FILE);
            let text = serde_json::to_string_pretty(&meta).map_err(|e| Error::Checkpoint {
                path: path.clone(),
                key: META_FILE.into(),
                message: e.to_string(),
            })?;
            std::fs::write(&path, text).map_err(|source| Error::Io { path, source })
        })
    }

    /// Loads a checkpoint written by [`Hiro::save`].
    pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Self> {
        Self::from_checkpoint_seated(dir, device, &mut alone)
    }

    /// [`Hiro::from_checkpoint`] with each level's loaded agent handed to `seat` (low, then
    /// high).
    pub fn from_checkpoint_seated(
        dir: &Path,
        device: &Device,
        seat: &mut SeatLevel<'_>,
    ) -> Result<Self> {
        let path = dir.join(META_FILE);
        let text = crate::files::read_text(&path, META_FILE)?;
        let meta: HiroMeta = serde_json::from_str(&text).map_err(|e| Error::Checkpoint {
            path: path.clone(),
            key: META_FILE.into(),
            message: e.to_string(),
        })?;
        if meta.agent != NAME || meta.format != FORMAT {
            return Err(Error::Checkpoint {
                path,
                key: "format".into(),
                message: format!(
                    "`{}` format {}, expected `{NAME}` format {FORMAT}",
                    meta.agent, meta.format
                ),
            });
        }
        let (mut low, mut high) = Self::levels(&meta.config, meta.obs_dim, meta.act_dim, device)?;
        low.load(&dir.join("low"))?;
        high.load(&dir.join("high"))?;
        Self::assemble(meta.config, meta.obs_dim, meta.act_dim, low, high, seat)
    }

    /// Writes both levels' replay buffers and the high level's c-step segments (what its
    /// off-policy correction re-scores) beside the networks of a checkpoint, so an online run
    /// resumes with its experience. Segments still open in a rollout are in
    /// [`Hiro::in_flight`]. `previous`: the last checkpoint's folder, whose unchanged chunks
    /// of these files are linked, not written again ([`crate::data::columns`]).
    pub fn save_replay(&self, dir: &Path, previous: Option<&Path>) -> Result<WriteStats> {
        let mut stats = self.low_buf.save(&dir.join(LOW_REPLAY), previous)?;
        stats += self.high_buf.save(&dir.join(HIGH_REPLAY), previous)?;
        let (n, c, o, a) = (
            self.high_buf.len(),
            self.config.c,
            self.obs_dim,
            self.act_dim,
        );
        // Lengths are at most c, so f32 holds them exactly.
        let lengths: Vec<f32> = self.seg_len[..n].iter().map(|&k| k as f32).collect();
        stats += write_columns(
            &dir.join(HIGH_SEGMENTS),
            serde_json::json!({ "rows": n, "c": c }),
            n,
            &[
                ("obs", &self.seg_obs[..n * c * o]),
                ("actions", &self.seg_act[..n * c * a]),
                ("lengths", &lengths),
            ],
            previous,
        )?;
        Ok(stats)
    }

    /// Restores what [`Hiro::save_replay`] wrote into this agent (loaded from the same
    /// checkpoint): the buffers and segments, the update counters (from the levels' steps,
    /// so high-level updates keep their cadence), and fresh RNG streams from `seed`.
    pub fn restore_replay(&mut self, dir: &Path, seed: u64) -> Result<()> {
        self.low_buf
            .restore(&dir.join(LOW_REPLAY), level_seed(seed, 3))?;
        self.high_buf
            .restore(&dir.join(HIGH_REPLAY), level_seed(seed, 4))?;
        let path = dir.join(HIGH_SEGMENTS);
        let (meta, mut columns) = read_columns(&path)?;
        let (n, c, o, a) = (
            self.high_buf.len(),
            self.config.c,
            self.obs_dim,
            self.act_dim,
        );
        if meta["rows"].as_u64() != Some(n as u64) || meta["c"].as_u64() != Some(c as u64) {
            return Err(Error::Checkpoint {
                path,
                key: "rows".into(),
                message: format!(
                    "segments for {} rows of c = {}, the high-level buffer holds {n} rows of c = {c}",
                    meta["rows"], meta["c"]
                ),
            });
        }
        let obs = take_column(&path, &mut columns, "obs", n * c * o)?;
        let actions = take_column(&path, &mut columns, "actions", n * c * a)?;
        let lengths = take_column(&path, &mut columns, "lengths", n)?;
        // A stored segment has at least one step (the correction reads its first state).
        if let Some(k) = lengths
            .iter()
            .find(|&&k| !(k >= 1.0 && k <= c as f32 && k.fract() == 0.0))
        {
            return Err(Error::Checkpoint {
                path,
                key: "lengths".into(),
                message: format!(
                    "a segment length of {k} (they are whole numbers from 1 to c = {c})"
                ),
            });
        }
        self.seg_obs[..n * c * o].copy_from_slice(&obs);
        self.seg_act[..n * c * a].copy_from_slice(&actions);
        for (dst, &k) in self.seg_len.iter_mut().zip(&lengths) {
            *dst = k as usize;
        }
        self.open.clear();
        self.rng = StreamRng::seed_from_u64(level_seed(seed, 5));
        self.low_updates = self.low.steps();
        self.stats.high_updates = self.high.steps();
        Ok(())
    }

    /// What a checkpoint needs besides the weights and buffers to continue the run exactly:
    /// the goal-relabeling stream, the segments collected so far in the episodes in flight,
    /// and the counters.
    pub fn in_flight(&self) -> HiroInFlight {
        HiroInFlight {
            rng: self.rng.clone(),
            open: self.open.clone(),
            stats: self.stats,
        }
    }

    /// Takes back what [`Hiro::in_flight`] saved, after [`Hiro::restore_replay`]. The open
    /// segments only where the env copies continue their episodes with `rollout` (else they
    /// start fresh ones and the segments stay closed). Errors (the message) where the
    /// segments and the rollout do not fit this agent and each other, as a damaged file
    /// would have them: `observe` would panic on them, or write past a stored segment.
    pub fn resume_in_flight(
        &mut self,
        saved: HiroInFlight,
        rollout: Option<&HiroRollout>,
    ) -> std::result::Result<(), String> {
        if let Some(r) = rollout {
            self.check_in_flight(&saved.open, r)?;
        }
        self.rng = saved.rng;
        self.stats = saved.stats;
        if rollout.is_some() {
            self.open = saved.open;
        }
        Ok(())
    }

    fn check_in_flight(
        &self,
        open: &[OpenSegment],
        r: &HiroRollout,
    ) -> std::result::Result<(), String> {
        let (n, g, c) = (r.n, r.goal_dim, self.config.c);
        if g != self.goal_idx.len() {
            return Err(format!(
                "rollout goals of {g} dims, the agent's have {}",
                self.goal_idx.len()
            ));
        }
        if r.goals.len() != n * g || r.segment_goal.len() != n * g || r.t.len() != n {
            return Err(format!(
                "a rollout of {n} copies with {} goal values, {} segment goals and {} \
                 segment positions",
                r.goals.len(),
                r.segment_goal.len(),
                r.t.len()
            ));
        }
        if let Some(t) = r.t.iter().find(|&&t| t >= c) {
            return Err(format!(
                "a segment position of {t} (they run from 0 to c − 1)"
            ));
        }
        let started = r.t.iter().any(|&t| t > 0);
        if open.len() != n && (started || !open.is_empty()) {
            return Err(format!("{} open segments for {n} copies", open.len()));
        }
        for (i, (seg, &t)) in open.iter().zip(&r.t).enumerate() {
            if t > 0 && (seg.obs.len() != t * self.obs_dim || seg.actions.len() != t * self.act_dim)
            {
                return Err(format!(
                    "copy {i}'s open segment holds {} observation and {} action values at \
                     segment position {t} (expected {} and {})",
                    seg.obs.len(),
                    seg.actions.len(),
                    t * self.obs_dim,
                    t * self.act_dim
                ));
            }
        }
        Ok(())
    }

    pub fn param_norms(&self) -> Vec<(&'static str, f32)> {
        let name = |level: &str, net: &str| -> &'static str {
            match (level, net) {
                ("low", "actor") => "low_actor",
                ("low", "target_actor") => "low_target_actor",
                ("low", "critic") => "low_critic",
                ("low", _) => "low_target_critic",
                (_, "actor") => "high_actor",
                (_, "target_actor") => "high_target_actor",
                (_, "critic") => "high_critic",
                _ => "high_target_critic",
            }
        };
        let mut out = Vec::new();
        for (level, agent) in [("low", &self.low), ("high", &self.high)] {
            for (net, v) in agent.param_norms() {
                out.push((name(level, net), v));
            }
        }
        out
    }
}
