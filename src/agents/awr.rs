//! Advantage-Weighted Regression (AWR), offline, with TD(λ) returns (seed 003's
//! "bootstrap-AWR" is the same recursion in its own notation).
//!
//! Peng, Kumar, Zhang, Levine, "Advantage-Weighted Regression: Simple and Scalable Off-Policy
//! Reinforcement Learning", 2019 (arXiv:1910.00177); seed 003 §2.2.
//!
//! - Value: L_V = E_D[(R_t − V(s_t))²]
//! - Actor: L_π = −E_D[w_t · log π(a_t|s_t)],  w_t = min(exp(Â_t / β), w_max)
//!   (β = 1, w_max = 20 as in the paper; the advantage is a constant for the actor), with
//!   A_t = R_t − V(s_t) and Â_t = (A_t − mean_B A) / (std_B A + 1e-5) over the batch, as the
//!   reference code normalises it ([`AwrConfig::normalize_advantages`], the default; off,
//!   Â = A as checkpoints from before the option ran)
//!
//! Returns R_t (per dataset row, computed over whole episodes by [`Agent::dataset_returns`],
//! which the training loop calls before the first update and, unless they are Monte Carlo,
//! every [`AwrConfig::returns_refresh_every`] updates with the current V):
//! - TD(λ), [`bootstrapped_returns`] with w = 1 − λ:
//!   R_t = r_t + γ·((1 − λ)·V(s_{t+1}) + λ·R_{t+1}), and at an episode end
//!   R_T = r_T + γ·(1 − terminal_T)·V(s_{T+1}) (a time-limit end bootstraps, a terminal does
//!   not). λ = [`AwrConfig::td_lambda`], 0.95 by default as in Peng et al.'s code (its
//!   `compute_return`, recomputed over the buffer once per iteration of a few hundred value
//!   steps; here every 500 updates by default).
//! - Seed 003's "bootstrap-AWR" is this recursion in other words: its Figure 2 code weighs V
//!   by w and the next return by 1 − w, so w = 1 − λ ([`AwrConfig::bootstrap_w`], the same
//!   knob in its notation). Its text chose w = 0.05 (λ 0.95, the reference's own value) from
//!   {0, 0.05, 0.1, 0.2, 0.5}; the code it shows used 0.5 and bootstrapped the last step of
//!   its buffer with V of that step's own state, as done here for a final row without a next
//!   observation.
//! - Monte Carlo, [`discounted_returns`] (λ = 1, w = 0): R_t = r_t + γ·R_{t+1}, R_T = r_T at
//!   an episode end, a time-limit end included: the seed report's plain-AWR baseline, whose
//!   truncated tails are part of what its bootstrapped variant fixes (so λ → 1⁻ is not λ = 1
//!   at such ends).
//!
//! Implementation notes:
//! - [`Agent::update`] regresses on [`Batch::returns`] when the batch carries them. Without
//!   (goal-relabeled batches, whose rewards depend on the goal, or a caller without a
//!   dataset) it uses the one-step target R = r + γ·m·V(s') on a graph-free snapshot of V
//!   (the λ = 0 limit of the recursion, for a row whose R_{t+1} is not known).
//! - A resumed TD(λ) run recomputes its returns with the loaded V: it matches an
//!   uninterrupted run exactly when it resumes at a refresh step (Monte Carlo returns never
//!   change, so plain AWR always does).
//! - Actor: CORL IQL's Gaussian (μ = tanh(net), free log-std), so AWR and IQL differ only
//!   in the advantage; both losses share one backward pass (no shared parameters).
//! - The step is written once, for E members at a time ([`awr_step`]): the agent is its
//!   E = 1 case and `agents::batched` trains E seeds as one model with it.
//! - Adam for both networks (the paper used SGD with momentum, policy 5e-5, value 1e-2); the
//!   defaults here are Adam 5e-5 for the actor and 1e-3 for the value.

use super::batched::member_agent::{
    ActingPolicy, MemberState, StepInputs, impl_member_agent, member_from_checkpoint, member_nets,
};
use super::{Agent, AgentDims, Batch, DatasetReturns, Metrics, Slot, param_norm};
use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::nn::adam::Adam;
use crate::nn::critic::ValueNet;
use crate::nn::members::PerMember;
use crate::nn::mlp::MlpConfig;
use crate::nn::normalizer::InputNormalizer;
use crate::nn::policy::{GaussianConfig, GaussianPolicy, Squash};
use crate::nn::polyak::target_copy;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const NAME: &str = "awr";

/// Peng et al.'s λ (their code's `td_lambda` default).
pub const DEFAULT_TD_LAMBDA: f64 = 0.95;

/// AWR hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AwrConfig {
    /// γ (of the one-step fallback target; the return functions take it as an argument).
    pub discount: f64,
    /// Temperature β of exp(A / β).
    pub beta: f64,
    /// w_max, the upper clip of the weights.
    pub weight_clip: f64,
    /// λ of the TD(λ) returns (Peng et al.'s `td_lambda`; see the module docs): 1 is Monte
    /// Carlo. Unset: 0.95, the reference's, unless `bootstrap_w` is set.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub td_lambda: Option<f64>,
    /// Seed 003's partial-bootstrap weight w on V, the same recursion in its notation
    /// (λ = 1 − w; 0: Monte Carlo). Set at most one of `td_lambda` and `bootstrap_w`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bootstrap_w: Option<f64>,
    /// Updates between recomputations of the returns with the current V (Monte Carlo
    /// returns never change and are computed once). Each one runs V over every row: on a
    /// 1M-row dataset about 5.6 s on two busy CPU cores against ~4.6 ms per update, so at
    /// 500 a CPU run takes about 3× as long as at 5000 (a GPU makes it cheap).
    pub returns_refresh_every: u64,
    /// Normalise each batch's advantages to zero mean and unit std (+1e-5) before the
    /// exponential, as Peng et al.'s code does, so β is in units of the batch's spread.
    pub normalize_advantages: bool,
    pub actor_lr: f64,
    pub value_lr: f64,
    pub actor: MlpConfig,
    pub value: MlpConfig,
    /// Seeds initialisation and acting noise.
    pub seed: u64,
}

impl Default for AwrConfig {
    fn default() -> Self {
        Self {
            discount: 0.99,
            beta: 1.0,
            weight_clip: 20.0,
            td_lambda: None,
            bootstrap_w: None,
            returns_refresh_every: 500,
            normalize_advantages: true,
            actor_lr: 5e-5,
            value_lr: 1e-3,
            actor: MlpConfig::default(),
            value: MlpConfig::default(),
            seed: 0,
        }
    }
}

impl AwrConfig {
    pub fn check(&self) -> Result<()> {
        let bad = |key: &'static str, value: f64, message: &str| {
            Err(Error::AgentConfig {
                agent: NAME,
                key,
                value: value.to_string(),
                message: message.into(),
            })
        };
        if !(0.0..=1.0).contains(&self.discount) {
            return bad("discount", self.discount, "must lie in [0, 1]");
        }
        if !(self.beta > 0.0 && self.beta.is_finite()) {
            return bad("beta", self.beta, "the temperature must be positive");
        }
        if !(self.weight_clip > 0.0) {
            return bad("weight_clip", self.weight_clip, "must be positive");
        }
        match (self.td_lambda, self.bootstrap_w) {
            (Some(_), Some(w)) => {
                return bad(
                    "bootstrap_w",
                    w,
                    "set td_lambda or bootstrap_w, not both: they are one recursion (λ = 1 − w)",
                );
            }
            (Some(l), None) if !(0.0..=1.0).contains(&l) => {
                return bad(
                    "td_lambda",
                    l,
                    "must lie in [0, 1] (1: Monte Carlo returns)",
                );
            }
            (None, Some(w)) if !(0.0..=1.0).contains(&w) => {
                return bad(
                    "bootstrap_w",
                    w,
                    "must lie in [0, 1] (0: Monte Carlo returns)",
                );
            }
            _ => {}
        }
        if self.returns_refresh_every == 0 {
            return bad(
                "returns_refresh_every",
                0.0,
                "refresh after at least one update",
            );
        }
        for (key, lr) in [("actor_lr", self.actor_lr), ("value_lr", self.value_lr)] {
            if !(lr > 0.0 && lr.is_finite()) {
                return bad(key, lr, "learning rates must be positive");
            }
        }
        self.actor.check(NAME, "actor")?;
        self.value.check(NAME, "value")
    }

    /// The weight w = 1 − λ on V in the return recursion (0: Monte Carlo).
    pub fn bootstrap_weight(&self) -> f64 {
        match (self.td_lambda, self.bootstrap_w) {
            (_, Some(w)) => w,
            (Some(l), None) => 1.0 - l,
            (None, None) => 1.0 - DEFAULT_TD_LAMBDA,
        }
    }

    fn gaussian(&self) -> GaussianConfig {
        GaussianConfig {
            net: self.actor.clone(),
            squash: Squash::TanhMean,
            state_independent_std: true,
            ..GaussianConfig::default()
        }
    }
}

fn check_lengths(what: &'static str, n: usize, others: &[(&'static str, usize)]) -> Result<()> {
    for &(field, got) in others {
        if got != n {
            return Err(Error::AgentInput {
                agent: NAME,
                field,
                expected: n,
                got,
                what: format!("one value per row of `{what}`"),
            });
        }
    }
    Ok(())
}

/// Monte Carlo returns R_t = r_t + γ·R_{t+1}, restarting after every `episode_ends[t]`
/// (true on the last row of an episode; the final row always ends one).
pub fn discounted_returns(rewards: &[f32], episode_ends: &[bool], gamma: f64) -> Result<Vec<f32>> {
    check_lengths(
        "rewards",
        rewards.len(),
        &[("episode_ends", episode_ends.len())],
    )?;
    let mut out = vec![0.0f32; rewards.len()];
    let mut next = 0.0f64;
    for t in (0..rewards.len()).rev() {
        if episode_ends[t] {
            next = 0.0;
        }
        next = rewards[t] as f64 + gamma * next;
        out[t] = next as f32;
    }
    Ok(out)
}

/// Partially bootstrapped returns (seed 003): R_t = r_t + γ·((1 − w)·R_{t+1} + w·V(s_{t+1})),
/// and R_T = r_T + γ·(1 − terminal_T)·V(s_{T+1}) on the last row of an episode.
/// `next_values[t]` is V(s_{t+1}) (the value of row t's next observation).
pub fn bootstrapped_returns(
    rewards: &[f32],
    episode_ends: &[bool],
    terminals: &[bool],
    next_values: &[f32],
    gamma: f64,
    w: f64,
) -> Result<Vec<f32>> {
    check_lengths(
        "rewards",
        rewards.len(),
        &[
            ("episode_ends", episode_ends.len()),
            ("terminals", terminals.len()),
            ("next_values", next_values.len()),
        ],
    )?;
    let mut out = vec![0.0f32; rewards.len()];
    let mut next_return = 0.0f64;
    for t in (0..rewards.len()).rev() {
        let v = next_values[t] as f64;
        let r = rewards[t] as f64;
        let ret = if episode_ends[t] || t + 1 == rewards.len() {
            r + if terminals[t] { 0.0 } else { gamma * v }
        } else {
            r + gamma * ((1.0 - w) * next_return + w * v)
        };
        out[t] = ret as f32;
        next_return = ret;
    }
    Ok(out)
}

/// w_t = min(exp(A_t / β), w_max), A a constant, elementwise (`[B]`, or `[E, B]` for
/// batched members).
/// Each row of `advantage` `[E, B]` standardised over its B entries: (A − mean) / (std +
/// 1e-5), std the population one (the reference's `np.std`).
pub fn normalized_advantages(advantage: Tensor<2>) -> Tensor<2> {
    let mean = advantage.clone().mean_dim(1);
    let centred = advantage - mean;
    let std = centred.clone().square().mean_dim(1).sqrt();
    centred / std.add_scalar(1e-5)
}

pub fn awr_weights<const D: usize>(
    advantage: Tensor<D>,
    beta: impl Into<PerMember>,
    clip: f64,
) -> Tensor<D> {
    beta.into().div(advantage.detach()).exp().clamp_max(clip)
}

/// −mean(w · log π(a|s)): `[B]`, `[B]` → `[1]` (one member's [`awr_actor_losses`]).
pub fn awr_actor_loss(weights: Tensor<1>, log_probs: Tensor<1>) -> Tensor<1> {
    awr_actor_losses(weights.unsqueeze(), log_probs.unsqueeze())
}

/// [`awr_actor_loss`] of each member's rows: `[E, B]`, `[E, B]` → `[E]`.
pub fn awr_actor_losses(weights: Tensor<2>, log_probs: Tensor<2>) -> Tensor<1> {
    let [e, _] = weights.dims();
    (weights * log_probs).mean_dim(1).reshape([e]).neg()
}

/// The actor and V for `members` members (1: the single agent; more: a batched one),
/// initialised from `rng` in that order, with fresh optimizers.
fn awr_networks(
    config: &AwrConfig,
    dims: AgentDims,
    members: usize,
    device: &Device,
    rng: &mut SmallRng,
) -> AwrNets {
    let AgentDims {
        obs_dim,
        act_dim,
        goal_dim,
    } = dims;
    let actor = GaussianPolicy::with_members(
        members,
        obs_dim,
        goal_dim,
        act_dim,
        &config.gaussian(),
        device,
        rng,
    );
    let value = ValueNet::with_members(members, obs_dim, goal_dim, &config.value, device, rng);
    AwrNets {
        actor: Slot::new(actor),
        target_value: Slot::new(target_copy(&value)),
        value: Slot::new(value),
        actor_optim: Adam::new(device),
        value_optim: Adam::new(device),
    }
}

member_nets! {
    /// What one AWR step trains: the networks and optimizers of one agent (E = 1) or of E
    /// batched members.
    pub(in crate::agents) struct AwrNets {
        trained {
            actor: GaussianPolicy => actor_optim,
            value: ValueNet => value_optim,
        }
        snapshots { target_value: ValueNet = value }
    }
}

/// One AWR step (the module docs' losses) for every member: member e on `batches[e]`,
/// regressing on its returns ([`Batch::returns`]) or, without, on the one-step target
/// r + γ·m·V_e(s'). Both networks minimise the sum over members in one backward pass. Each
/// metric holds one value per member.
pub(in crate::agents) fn awr_step(
    t: &mut AwrNets,
    inputs: &StepInputs<'_, AwrConfig>,
    batches: &[Batch],
) -> Result<Vec<(&'static str, Tensor<1>)>> {
    let c = inputs.config;
    let e = inputs.members();
    let b = inputs.upload(NAME, batches)?;
    let returns: Tensor<2> = match b.returns {
        Some(r) => r,
        None => {
            let next_v = t
                .value
                .valid()
                .forward_members(b.next_obs.clone(), b.goals.clone());
            b.rewards.clone() + b.masks.clone() * inputs.each(|c| c.discount).mul(next_v)
        }
    };
    let v = t.value.forward_members(b.obs.clone(), b.goals.clone());
    let value_loss = (returns.clone() - v.clone())
        .square()
        .mean_dim(1)
        .reshape([e]);
    let advantage = returns.clone() - v.clone().detach();
    let scaled = if c.normalize_advantages {
        normalized_advantages(advantage.clone())
    } else {
        advantage.clone()
    };
    let weights = awr_weights(scaled, inputs.each(|c| c.beta), c.weight_clip);
    let log_probs = t.actor.log_prob_members(b.obs, b.goals, b.actions);
    let actor_loss = awr_actor_losses(weights.clone(), log_probs);

    let mut grads = (value_loss.clone() + actor_loss.clone()).sum().backward();
    let value_grads = GradientsParams::from_module(&mut grads, &*t.value);
    let actor_grads = GradientsParams::from_module(&mut grads, &*t.actor);
    drop(grads);
    let (value_lr, actor_lr) = (inputs.each(|c| c.value_lr), inputs.each(|c| c.actor_lr));
    t.value
        .replace_with(|m| t.value_optim.step(value_lr, m, value_grads));
    t.actor
        .replace_with(|m| t.actor_optim.step(actor_lr, m, actor_grads));
    // The V that TD(λ) returns are computed from: a copy taken every `returns_refresh_every`
    // updates, the steps at which the training loop recomputes them, so that a run resumed
    // between two refreshes recomputes the very returns it had.
    if c.bootstrap_weight() > 0.0 && (inputs.steps + 1).is_multiple_of(c.returns_refresh_every) {
        t.target_value = Slot::new(target_copy(&*t.value));
    }

    let mean = |t: Tensor<2>| t.mean_dim(1).reshape([e]);
    Ok(vec![
        ("value_loss", value_loss),
        ("actor_loss", actor_loss),
        ("v_mean", mean(v)),
        ("return_mean", mean(returns)),
        ("advantage_mean", mean(advantage)),
        ("weight_mean", mean(weights.clone())),
        ("weight_max", weights.max_dim(1).reshape([e])),
    ])
}

/// The AWR agent.
pub struct Awr {
    pub(in crate::agents) state: MemberState<AwrConfig, AwrNets>,
}

impl Awr {
    pub fn new(
        config: AwrConfig,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Self> {
        config.check()?;
        Ok(Self {
            state: MemberState::new(config, dims, norm, device, awr_networks)?,
        })
    }

    pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Self> {
        member_from_checkpoint(dir, device)
    }

    pub fn config(&self) -> &AwrConfig {
        &self.state.config
    }

    pub fn value(&self) -> &ValueNet {
        &self.state.nets.value
    }

    /// V(s, g) for `obs` `[B, obs_dim]` (raw, normalised here), e.g. to refresh
    /// [`bootstrapped_returns`] on a dataset.
    pub fn values(&self, obs: &[f32], goals: Option<&[f32]>) -> Result<Vec<f32>> {
        self.values_of(&self.state.nets.value.valid(), obs, goals)
    }

    fn values_of(&self, net: &ValueNet, obs: &[f32], goals: Option<&[f32]>) -> Result<Vec<f32>> {
        let (_, obs, goals) = self.state.act_inputs(NAME, obs, goals)?;
        let v = net.forward(obs, goals);
        v.try_into_vec_as::<f32>().map_err(|e| Error::Readback {
            what: "values",
            message: format!("{e:?}"),
        })
    }

    /// R_t for every row of `ds`: Monte Carlo when λ = 1, else TD(λ) from V as it was at the
    /// last multiple of `returns_refresh_every` updates (the current V when called at a
    /// refresh step, as the training loop does; V(s_{t+1}) for every row: the next row's observation inside an episode, the
    /// dataset's `next_observations` at an episode end, or the row's own observation when
    /// the file has none).
    pub fn returns_over(&self, ds: &Dataset) -> Result<DatasetReturns> {
        let n = ds.len();
        let mut ends = vec![false; n];
        for e in ds.episodes() {
            ends[e.last()] = true;
        }
        let (gamma, w) = (
            self.state.config.discount,
            self.state.config.bootstrap_weight(),
        );
        if w == 0.0 {
            return Ok(DatasetReturns {
                per_row: discounted_returns(ds.rewards(), &ends, gamma)?,
                refresh_every: None,
            });
        }
        // V in chunks: a 1M-row dataset at once would hold every hidden activation.
        const CHUNK: usize = 16384;
        let od = ds.obs_dim();
        let mut next_values = Vec::with_capacity(n);
        let mut next_obs = Vec::with_capacity(CHUNK * od);
        for start in (0..n).step_by(CHUNK) {
            next_obs.clear();
            for t in start..(start + CHUNK).min(n) {
                let next = match (ends[t], ds.next_observations()) {
                    (false, _) => ds.obs(t + 1),
                    (true, Some(rows)) => rows.row(t),
                    (true, None) => ds.obs(t),
                };
                next_obs.extend_from_slice(next);
            }
            next_values.extend(self.values_of(&self.state.nets.target_value, &next_obs, None)?);
        }
        Ok(DatasetReturns {
            per_row: bootstrapped_returns(
                ds.rewards(),
                &ends,
                ds.terminals(),
                &next_values,
                gamma,
                w,
            )?,
            refresh_every: Some(self.state.config.returns_refresh_every),
        })
    }

    /// One gradient step with the given per-row returns R (`[batch_size]`).
    pub fn update_with_returns(&mut self, batch: &Batch, returns: &[f32]) -> Result<Metrics> {
        let mut batch = batch.clone();
        batch.returns = Some(returns.to_vec());
        self.update(&batch)
    }
}

impl_member_agent! {
    Awr, NAME, AwrConfig, AwrNets, awr_networks, awr_step,
    same_arch(actor, value, normalize_advantages),
    // Checkpoints from before the advantage normalisation weighted raw advantages.
    legacy_config("normalize_advantages" = "false"),
    impl Agent {
        fn act(&self, obs: &[f32], goals: Option<&[f32]>, deterministic: bool) -> Result<Vec<f32>> {
            let actor = self.state.nets.actor.valid();
            let policy = ActingPolicy::Gaussian(&actor);
            self.state.act_with(NAME, policy, obs, goals, deterministic)
        }

        fn export_policy(&self) -> Result<crate::planner::mlp::FlatMlp> {
            self.state.export_policy(ActingPolicy::Gaussian(&self.state.nets.actor.valid()))
        }

        /// Returns over whole episodes; goal-conditioned AWR keeps one-step targets (relabeled
        /// goals change the rewards, so per-row returns would not apply).
        fn dataset_returns(&self, ds: &Dataset) -> Option<Result<DatasetReturns>> {
            (self.state.dims.goal_dim == 0).then(|| self.returns_over(ds))
        }

        fn param_norms(&self) -> Vec<(&'static str, f32)> {
            vec![
                ("actor", param_norm(&*self.state.nets.actor)),
                ("value", param_norm(&*self.state.nets.value)),
            ]
        }
    }
}
