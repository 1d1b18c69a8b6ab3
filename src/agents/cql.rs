//! Conservative Q-Learning, SAC-based CQL(H).
//!
//! Kumar, Zhou, Tucker, Levine, "Conservative Q-Learning for Offline Reinforcement Learning",
//! NeurIPS 2020 (arXiv:2006.04779); defaults and details follow CORL's `cql.py` (seed 003 §2.3
//! runs CQL on Hopper).
//!
//! SAC part, with a tanh-Gaussian actor π, twin critic Q_1, Q_2 and targets Q'_1, Q'_2:
//!
//! - α = exp(log α)·alpha_multiplier; L_α = −E[log α · (log π(ã|s) + H̄)] (H̄ = −act_dim)
//! - L_π = E_D[α·log π(ã|s) − min_i Q_i(s, ã)],  ã ~ π(·|s) reparameterised
//!   (for the first `bc_steps` steps: E_D[α·log π(ã|s) − log π(a|s)])
//! - y = r̃ + γ·m·min_i Q'_i(s', a'),  a' ~ π(·|s'),  r̃ = reward_scale·r + reward_bias
//!   (`max_target_backup`: the max over n sampled a' of min_i Q'_i; `backup_entropy`:
//!   − α·log π(a'|s') in the target)
//! - L_Q = Σ_i E_D[(Q_i(s, a) − y)²] + Σ_i α'·(gap_i − τ_gap)   (α' = cql_alpha, or
//!   cql_alpha·exp(log α'), clamped to [0, 1e6], with `lagrange`)
//!
//! CQL(H) regulariser per head (n = `n_actions` samples of each kind, T = `temperature`):
//!
//! - ood_i(s) = T·log Σ_k exp(q_k / T) over the 3n values
//!   q = {Q_i(s, a_rand) − log U, Q_i(s, a_cur) − log π(a_cur|s), Q_i(s, a_next) − log π(a_next|s')}
//!   with a_rand ~ U[−1, 1]^A (log U = A·log 0.5), a_cur ~ π(·|s), a_next ~ π(·|s'), all
//!   evaluated at s (importance-sampled form, CORL's default). Without importance sampling the
//!   3n + 1 raw values {Q(s, a_rand), Q(s, a), Q(s, a_next), Q(s, a_cur)} are used.
//! - gap_i = E_D[clip(ood_i(s) − Q_i(s, a), clip_diff_min, clip_diff_max)]
//! - Lagrange (target action gap τ_gap): L_α' = −½·Σ_i α'·cql_alpha·(gap_i − τ_gap).
//!
//! Implementation notes:
//! - The sampled actions of the regulariser and of the target come from a graph-free snapshot
//!   of π (CORL's actor gradients from the critic loss are zeroed before they are used, so this
//!   is the same). The actor loss runs through the critic with frozen weights. All losses are
//!   then independent in their parameters and share one backward pass, each network stepping
//!   on its own gradients; every loss uses the parameters from before the step, as in CORL.
//! - Target networks live off autodiff; all noise comes from the agent's seeded host RNG.
//! - The step is written once, for E members at a time ([`cql_step`]): the agent is its
//!   E = 1 case and `agents::batched` trains E seeds as one model with it. Batched members
//!   may also differ in every scalar the losses apply to their own rows (γ, τ, the four
//!   learning rates, alpha_multiplier, T, cql_alpha, target_action_gap, the clip bounds,
//!   reward_scale and reward_bias), so one model can train a sweep's settings; sample
//!   counts, `bc_steps` and the switches that change the graph stay shared.
//! - `act(.., deterministic = true)` returns tanh(μ(s)), otherwise a sample.
//! - As in CORL: 3×256 actor and critics; log α learns at the policy's rate (3e-5) and log α'
//!   at the critic's (3e-4), starting at 0 and 1.
//! - Actor as CORL's `TanhGaussianPolicy`: log σ = clamp(m·h(s) + o, −20, 2) with h the
//!   network's log-std head and m, o two learnable scalars (`log_std_affine`) starting at
//!   `log_std_multiplier` = 1 and `log_std_offset` = −1, trained by the actor's optimizer.
//!   Its hidden layers keep PyTorch's default init and its last layer is Xavier-uniform with
//!   gain 1e-2 and zero bias (CORL's `init_module_weights` without orthogonal init, whatever
//!   `orthogonal_init` says), so at the start μ ≈ 0 and log σ ≈ −1.
//! - Critics as CORL's `FullyConnectedQFunction` with `orthogonal_init` (the default): hidden
//!   weights orthogonal with gain √2, the last layer's with gain 1e-2, zero biases; without
//!   it, PyTorch's default hidden layers and a Xavier-uniform (gain 1e-2) last layer.
//!   All draws come from the seeded host RNG (`nn::init`).
//! - Checkpoints written before `log_std_affine` existed load with it off (their actor has no
//!   m, o); a fresh config lacking the key gets CORL's affine.
//! - [`CqlConfig::antmaze`] gives CORL's antmaze settings as this module reads them (reward
//!   10·r − 5, max backup, cql_alpha 5, 5×256 critics, actor lr 1e-4): check against the
//!   CORL yaml of the run you reproduce.

use super::batched::member_agent::{
    ActingPolicy, MemberState, StepInputs, impl_member_agent, member_from_checkpoint, member_nets,
};
use super::{AgentDims, Batch, Slot, ensemble_mse_groups, normal_noise, param_norm, update_rng};
use crate::error::{Error, Result};
use crate::nn::adam::Adam;
use crate::nn::critic::QEnsemble;
use crate::nn::init::MlpInit;
use crate::nn::members::PerMember;
use crate::nn::mlp::{MlpConfig, Params};
use crate::nn::normalizer::InputNormalizer;
use crate::nn::policy::{GaussianConfig, GaussianPolicy, LogStdAffineConfig, Squash};
use crate::nn::polyak::{polyak_update, target_copy};
use burn::module::{Module, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const NAME: &str = "cql";

/// CQL hyperparameters (CORL `cql.py` defaults for locomotion; `antmaze()` for AntMaze).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CqlConfig {
    /// γ.
    pub discount: f64,
    /// Polyak rate of the target critic.
    pub tau: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    /// Learning rate of log α (CORL: the policy's rate).
    pub alpha_lr: f64,
    /// Learning rate of log α' with `lagrange` (CORL: the critic's rate).
    pub alpha_prime_lr: f64,
    /// Learn α against the target entropy −act_dim; otherwise α = `alpha_multiplier`.
    pub automatic_entropy_tuning: bool,
    pub alpha_multiplier: f64,
    /// Subtract α·log π(a'|s') in the TD target.
    pub backup_entropy: bool,
    /// Actor steps that maximise log π(a|s) of dataset actions instead of Q.
    pub bc_steps: u64,
    /// n: sampled actions of each kind (random, current, next) per state.
    pub n_actions: usize,
    /// Importance-corrected logsumexp (subtract the sampling log-densities).
    pub importance_sample: bool,
    /// T of the logsumexp.
    pub temperature: f64,
    /// α' (the weight of the gap; the multiplier of exp(log α') with `lagrange`).
    pub cql_alpha: f64,
    /// Tune α' by dual gradient descent to keep the gap at `target_action_gap`.
    pub lagrange: bool,
    pub target_action_gap: f64,
    /// Clip of ood − Q(s, a) per row (`None`: unbounded).
    pub clip_diff_min: Option<f64>,
    pub clip_diff_max: Option<f64>,
    /// Target = max over n sampled next actions (AntMaze).
    pub max_target_backup: bool,
    /// r̃ = reward_scale·r + reward_bias.
    pub reward_scale: f64,
    pub reward_bias: f64,
    pub actor: MlpConfig,
    pub critic: MlpConfig,
    /// CORL's orthogonal init of the critics (see the module docs; the actor's init is
    /// CORL's either way).
    pub orthogonal_init: bool,
    /// Learn log σ = m·head + o, m and o one scalar each (CORL's actor); false: log σ = head.
    pub log_std_affine: bool,
    /// m at the start (CORL's `policy_log_std_multiplier`).
    pub log_std_multiplier: f64,
    /// o at the start (CORL's `log_std_offset`).
    pub log_std_offset: f64,
    /// Seeds initialisation and all noise.
    pub seed: u64,
}

impl Default for CqlConfig {
    fn default() -> Self {
        Self {
            discount: 0.99,
            tau: 5e-3,
            actor_lr: 3e-5,
            critic_lr: 3e-4,
            alpha_lr: 3e-5,
            alpha_prime_lr: 3e-4,
            automatic_entropy_tuning: true,
            alpha_multiplier: 1.0,
            backup_entropy: false,
            bc_steps: 0,
            n_actions: 10,
            importance_sample: true,
            temperature: 1.0,
            cql_alpha: 10.0,
            lagrange: false,
            target_action_gap: -1.0,
            clip_diff_min: None,
            clip_diff_max: None,
            max_target_backup: false,
            reward_scale: 1.0,
            reward_bias: 0.0,
            actor: MlpConfig::new(&[256, 256, 256]),
            critic: MlpConfig::new(&[256, 256, 256]),
            orthogonal_init: true,
            log_std_affine: true,
            log_std_multiplier: 1.0,
            log_std_offset: -1.0,
            seed: 0,
        }
    }
}

impl CqlConfig {
    /// AntMaze settings (see the module docs).
    pub fn antmaze() -> Self {
        Self {
            actor_lr: 1e-4,
            alpha_lr: 1e-4,
            cql_alpha: 5.0,
            max_target_backup: true,
            reward_scale: 10.0,
            reward_bias: -5.0,
            critic: MlpConfig::new(&[256; 5]),
            ..Self::default()
        }
    }

    pub fn check(&self) -> Result<()> {
        let bad = |key: &'static str, value: String, message: &str| {
            Err(Error::AgentConfig {
                agent: NAME,
                key,
                value,
                message: message.into(),
            })
        };
        if !(0.0..=1.0).contains(&self.discount) {
            return bad("discount", self.discount.to_string(), "must lie in [0, 1]");
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return bad("tau", self.tau.to_string(), "must lie in (0, 1]");
        }
        if self.n_actions == 0 {
            return bad("n_actions", "0".into(), "must be at least 1");
        }
        if !(self.temperature > 0.0 && self.temperature.is_finite()) {
            return bad(
                "temperature",
                self.temperature.to_string(),
                "must be positive",
            );
        }
        for (key, v) in [
            ("cql_alpha", self.cql_alpha),
            ("alpha_multiplier", self.alpha_multiplier),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(key, v.to_string(), "must be a finite value ≥ 0");
            }
        }
        for (key, v) in [
            ("target_action_gap", self.target_action_gap),
            ("reward_scale", self.reward_scale),
            ("reward_bias", self.reward_bias),
            ("log_std_multiplier", self.log_std_multiplier),
            ("log_std_offset", self.log_std_offset),
        ] {
            if !v.is_finite() {
                return bad(key, v.to_string(), "must be finite");
            }
        }
        if let (Some(lo), Some(hi)) = (self.clip_diff_min, self.clip_diff_max)
            && lo > hi
        {
            return bad(
                "clip_diff_min",
                lo.to_string(),
                "must not exceed clip_diff_max",
            );
        }
        if self.max_target_backup && self.backup_entropy {
            return bad(
                "backup_entropy",
                "true".into(),
                "is not supported with max_target_backup; set one of them to false",
            );
        }
        for (key, lr) in [
            ("actor_lr", self.actor_lr),
            ("critic_lr", self.critic_lr),
            ("alpha_lr", self.alpha_lr),
            ("alpha_prime_lr", self.alpha_prime_lr),
        ] {
            if !(lr > 0.0 && lr.is_finite()) {
                return bad(key, lr.to_string(), "learning rates must be positive");
            }
        }
        self.actor.check(NAME, "actor")?;
        self.critic.check(NAME, "critic")
    }

    fn gaussian(&self) -> GaussianConfig {
        GaussianConfig {
            net: self.actor.clone(),
            squash: Squash::TanhSample,
            state_independent_std: false,
            // CORL calls `init_module_weights` on the actor without its `orthogonal_init`.
            init: MlpInit::corl(false),
            log_std_affine: self.log_std_affine.then_some(LogStdAffineConfig {
                multiplier: self.log_std_multiplier as f32,
                offset: self.log_std_offset as f32,
            }),
        }
    }
}

/// A learnable scalar (log α, log α').
#[derive(Module, Debug)]
pub struct LogScalar {
    pub value: Param<Tensor<1>>,
}

impl LogScalar {
    pub fn new(init: f32, device: &Device) -> Self {
        Self::with_members(1, init, device)
    }

    /// One scalar per member of a batched agent: `[members]`.
    pub fn with_members(members: usize, init: f32, device: &Device) -> Self {
        Self {
            value: Param::from_data(TensorData::new(vec![init; members], [members]), device),
        }
    }

    pub fn val(&self) -> Tensor<1> {
        self.value.val()
    }
}

/// T·logsumexp(x / T) over axis 1 of `[E, K, B]` → `[E, B]` (max-shifted, stable); T: one,
/// or one per index of the first axis.
pub fn logsumexp_dim1(x: Tensor<3>, temperature: impl Into<PerMember>) -> Tensor<2> {
    let [e, _, b] = x.dims();
    let temperature = temperature.into();
    let x = temperature.div(x);
    let m = x.clone().max_dim(1).detach();
    let lse = (x - m.clone()).exp().sum_dim(1).log() + m;
    temperature.mul(lse).reshape([e, b])
}

/// The CQL(H) "ood" term per head and row, `[E, B]`, from Q values `[E, n, B]` of the random,
/// current-policy and next-policy actions (all at s), the dataset Q `[E, B]`, and the policy
/// log-densities `[G, n, B]` of the current and next actions, for G groups of E / G
/// consecutive heads (G = 1: one policy for every head; batched agents: one per member's
/// twin). T: one, or one per head. See the module docs for both forms.
#[allow(clippy::too_many_arguments)]
pub fn cql_ood(
    q_data: Tensor<2>,
    q_rand: Tensor<3>,
    q_cur: Tensor<3>,
    logp_cur: Tensor<3>,
    q_next: Tensor<3>,
    logp_next: Tensor<3>,
    act_dim: usize,
    temperature: impl Into<PerMember>,
    importance_sample: bool,
) -> Tensor<2> {
    let [e, b] = q_data.dims();
    let [g, n, _] = logp_cur.dims();
    // Each group's densities serve each of its heads: [G, n, B] → [E, n, B].
    let per_head = |logp: Tensor<3>| {
        logp.detach()
            .unsqueeze_dim::<4>(1)
            .expand([g, e / g, n, b])
            .reshape([e, n, b])
    };
    let parts = if importance_sample {
        let log_uniform = act_dim as f64 * 0.5f64.ln();
        vec![
            q_rand.sub_scalar(log_uniform),
            q_next - per_head(logp_next),
            q_cur - per_head(logp_cur),
        ]
    } else {
        vec![q_rand, q_data.reshape([e, 1, b]), q_next, q_cur]
    };
    logsumexp_dim1(Tensor::cat(parts, 1), temperature)
}

/// gap_i = mean over rows of clip(ood − Q(s, a)): `[E, B]`, `[E, B]` → `[E]`.
pub fn cql_gap(
    ood: Tensor<2>,
    q_data: Tensor<2>,
    clip_min: Option<f64>,
    clip_max: Option<f64>,
) -> Tensor<1> {
    // No bound is the infinite one, which clips nothing.
    let lo = PerMember::All(clip_min.unwrap_or(f64::NEG_INFINITY));
    let hi = PerMember::All(clip_max.unwrap_or(f64::INFINITY));
    cql_gap_heads(ood, q_data, &lo, &hi)
}

/// [`cql_gap`] with clip bounds for each head (index of the first axis), ±∞ for none: batched
/// members of different settings clip their own heads' rows.
pub fn cql_gap_heads(
    ood: Tensor<2>,
    q_data: Tensor<2>,
    clip_min: &PerMember,
    clip_max: &PerMember,
) -> Tensor<1> {
    let [e, _] = ood.dims();
    let d = clip_max.clamp_max(clip_min.clamp_min(ood - q_data));
    d.mean_dim(1).reshape([e])
}

/// One update's host noise for every member, each drawn as the single agent draws it.
struct MemberNoise {
    /// ã ~ π(·|s): `[E, B, act]`.
    pi: Tensor<3>,
    /// a' ~ π(·|s'): `[E, B, act]`, or `[E, n·B, act]` with `max_target_backup`.
    target: Tensor<3>,
    /// Uniform actions in [−1, 1]: `[E, n·B, act]`.
    uniform: Tensor<3>,
    /// The regulariser's current- and next-policy samples: `[E, n·B, act]` each.
    cur: Tensor<3>,
    next: Tensor<3>,
}

impl MemberNoise {
    fn draw(seeds: &[u64], step: u64, c: &CqlConfig, rows: usize, a: usize, d: &Device) -> Self {
        let (e, n) = (seeds.len(), c.n_actions);
        let target_rows = if c.max_target_backup { n * rows } else { rows };
        let mut parts: [Vec<f32>; 5] = Default::default();
        for &seed in seeds {
            // The order of `Cql::update`'s draws.
            let rng = &mut update_rng(seed, step);
            parts[0].extend(normal_noise(rng, rows, a, 1.0, None));
            parts[1].extend(normal_noise(rng, target_rows, a, 1.0, None));
            parts[2].extend((0..n * rows * a).map(|_| rng.random_range(-1.0f32..1.0)));
            parts[3].extend(normal_noise(rng, n * rows, a, 1.0, None));
            parts[4].extend(normal_noise(rng, n * rows, a, 1.0, None));
        }
        let [pi, target, uniform, cur, next] = parts;
        let up = |v: Vec<f32>, r: usize| Tensor::from_data(TensorData::new(v, [e, r, a]), d);
        Self {
            pi: up(pi, rows),
            target: up(target, target_rows),
            uniform: up(uniform, n * rows),
            cur: up(cur, n * rows),
            next: up(next, n * rows),
        }
    }
}

member_nets! {
    /// What one CQL step trains: the networks and optimizers of one agent (E = 1) or of E
    /// batched members (heads 2e and 2e+1 of the critics are member e's twin; log α and log α'
    /// hold one value per member).
    pub(in crate::agents) struct CqlNets {
        trained {
            actor: GaussianPolicy => actor_optim,
            critic: QEnsemble => critic_optim,
            log_alpha: LogScalar => alpha_optim,
            log_alpha_prime: LogScalar => alpha_prime_optim,
        }
        targets { target_critic: QEnsemble }
    }
}

/// One CQL step (the module docs' losses) for every member: member e on `batches[e]` with the
/// noise of its (`seeds[e]`, `steps`) stream. Every loss is a per-member mean (per-head gaps
/// summed over the member's two heads) and all networks minimise the sum over members in one
/// backward pass. Each metric holds one value per member. The `Seeded::PER_MEMBER` keys are
/// read from each member's own config, those of the regulariser once per head, so that
/// members of different settings train as their separate agents would.
pub(in crate::agents) fn cql_step(
    t: &mut CqlNets,
    inputs: &StepInputs<'_, CqlConfig>,
    batches: &[Batch],
) -> Result<Vec<(&'static str, Tensor<1>)>> {
    let StepInputs {
        config: c,
        seeds,
        steps,
        dims,
        inner,
        ..
    } = *inputs;
    let e = seeds.len();
    let b = inputs.upload(NAME, batches)?;
    let (rows, act_dim, n) = (batches[0].batch_size, dims.act_dim, c.n_actions);
    let noise = MemberNoise::draw(seeds, steps, c, rows, act_dim, inner);
    let goals = || b.goals.clone();
    // Rows tiled n times per member: [E, B, ·] → [E, n·B, ·], row k·B + i being row i.
    let tile = |x: Tensor<3>| x.repeat_dim(1, n);
    let goals_n = || b.goals.clone().map(tile);
    let (obs_n, next_n) = (tile(b.obs.clone()), tile(b.next_obs.clone()));
    let snapshot = t.actor.valid();
    let per_row = |t: Tensor<1>| t.reshape([e, 1]);
    // Member e's own scalars on its rows (one scalar op when the members agree), the ones of
    // the regulariser on its two heads.
    let (discount, tau) = (inputs.each(|c| c.discount), inputs.each(|c| c.tau));
    let (reward_scale, reward_bias) = (
        inputs.each(|c| c.reward_scale),
        inputs.each(|c| c.reward_bias),
    );
    let alpha_multiplier = inputs.each(|c| c.alpha_multiplier);
    let (cql_alpha, target_action_gap) = (
        inputs.each(|c| c.cql_alpha),
        inputs.each(|c| c.target_action_gap),
    );
    let temperature = inputs.each(|c| c.temperature).repeat_each(2);
    let clip_min = inputs
        .each(|c| c.clip_diff_min.unwrap_or(f64::NEG_INFINITY))
        .repeat_each(2);
    let clip_max = inputs
        .each(|c| c.clip_diff_max.unwrap_or(f64::INFINITY))
        .repeat_each(2);

    // Entropy temperature, one per member.
    let (pi_actions, pi_logp) = t.actor.sample_members(b.obs.clone(), goals(), noise.pi);
    let (alpha, alpha_loss) = if c.automatic_entropy_tuning {
        let log_alpha = t.log_alpha.val();
        let target = pi_logp.clone().detach().add_scalar(-(act_dim as f64));
        let loss = (log_alpha.clone() * target.mean_dim(1).reshape([e])).neg();
        (alpha_multiplier.mul(log_alpha.detach().exp()), Some(loss))
    } else {
        let alpha: Vec<f32> = (0..e).map(|m| alpha_multiplier.get(m) as f32).collect();
        (Tensor::from_data(TensorData::new(alpha, [e]), inner), None)
    };

    // Actor.
    let policy_term = if steps < c.bc_steps {
        t.actor
            .log_prob_members(b.obs.clone(), goals(), b.actions.clone())
    } else {
        t.critic
            .forward_groups_with(b.obs.clone(), goals(), pi_actions, Params::Frozen)
            .min_dim(1)
            .reshape([e, rows])
    };
    let actor_loss = (pi_logp.clone() * per_row(alpha.clone()) - policy_term)
        .mean_dim(1)
        .reshape([e]);

    // TD target from the target twin and a snapshot of the actor.
    let target_q = if c.max_target_backup {
        let (a, _) = snapshot.sample_members(next_n.clone(), goals_n(), noise.target);
        t.target_critic
            .forward_groups(next_n.clone(), goals_n(), a)
            .min_dim(1)
            .reshape([e, n, rows])
            .max_dim(1)
            .reshape([e, rows])
    } else {
        let (a, logp) = snapshot.sample_members(b.next_obs.clone(), goals(), noise.target);
        let q = t
            .target_critic
            .forward_groups(b.next_obs.clone(), goals(), a)
            .min_dim(1)
            .reshape([e, rows]);
        if c.backup_entropy {
            q - logp * per_row(alpha.clone())
        } else {
            q
        }
    };
    let rewards = reward_bias.add(reward_scale.mul(b.rewards.clone()));
    let y = rewards + b.masks.clone() * discount.mul(target_q);
    let qs = t
        .critic
        .forward_groups(b.obs.clone(), goals(), b.actions.clone());
    // Σ_i mean_B (Q_i − y)² per member.
    let td_loss = ensemble_mse_groups(qs.clone(), y);

    // CQL(H) regulariser over the 2E heads.
    let heads = 2 * e;
    let q_data = qs.clone().reshape([heads, rows]);
    let (cur, logp_cur) = snapshot.sample_members(obs_n.clone(), goals_n(), noise.cur);
    let (next, logp_next) = snapshot.sample_members(next_n, goals_n(), noise.next);
    let q_at = |a: Tensor<3>| {
        t.critic
            .forward_groups(obs_n.clone(), goals_n(), a)
            .reshape([heads, n, rows])
    };
    let ood = cql_ood(
        q_data.clone(),
        q_at(noise.uniform),
        q_at(cur),
        logp_cur.reshape([e, n, rows]),
        q_at(next),
        logp_next.reshape([e, n, rows]),
        act_dim,
        temperature,
        c.importance_sample,
    );
    // Per head, then summed over each member's two heads.
    let gap = cql_gap_heads(ood, q_data, &clip_min, &clip_max).reshape([e, 2]);
    let (cql_loss, alpha_prime_loss, alpha_prime) = if c.lagrange {
        let ap = t.log_alpha_prime.val().exp().clamp(0.0, 1e6);
        let shifted = target_action_gap.sub(gap.clone());
        let loss = cql_alpha.mul(
            (shifted.clone() * per_row(ap.clone().detach()))
                .sum_dim(1)
                .reshape([e]),
        );
        let ap_loss = cql_alpha.map(|a| -0.5 * a).mul(
            (shifted.detach() * per_row(ap.clone()))
                .sum_dim(1)
                .reshape([e]),
        );
        (loss, Some(ap_loss), Some(ap))
    } else {
        let loss = cql_alpha.mul(gap.clone().sum_dim(1).reshape([e]));
        (loss, None, None)
    };
    let critic_loss = td_loss.clone() + cql_loss;

    let mut total = critic_loss.clone() + actor_loss.clone();
    if let Some(l) = &alpha_loss {
        total = total + l.clone();
    }
    if let Some(l) = &alpha_prime_loss {
        total = total + l.clone();
    }
    let mut grads = total.sum().backward();
    let critic_grads = GradientsParams::from_module(&mut grads, &*t.critic);
    let actor_grads = GradientsParams::from_module(&mut grads, &*t.actor);
    let alpha_grads = alpha_loss
        .is_some()
        .then(|| GradientsParams::from_module(&mut grads, &*t.log_alpha));
    let alpha_prime_grads = alpha_prime_loss
        .is_some()
        .then(|| GradientsParams::from_module(&mut grads, &*t.log_alpha_prime));
    drop(grads);
    let (critic_lr, actor_lr) = (inputs.each(|c| c.critic_lr), inputs.each(|c| c.actor_lr));
    t.critic
        .replace_with(|m| t.critic_optim.step(critic_lr, m, critic_grads));
    t.actor
        .replace_with(|m| t.actor_optim.step(actor_lr, m, actor_grads));
    if let Some(g) = alpha_grads {
        let lr = inputs.each(|c| c.alpha_lr);
        t.log_alpha.replace_with(|m| t.alpha_optim.step(lr, m, g));
    }
    if let Some(g) = alpha_prime_grads {
        let lr = inputs.each(|c| c.alpha_prime_lr);
        t.log_alpha_prime
            .replace_with(|m| t.alpha_prime_optim.step(lr, m, g));
    }
    t.target_critic
        .replace_with(|target| polyak_update(target, &*t.critic, tau));

    let mean = |t: Tensor<2>| t.mean_dim(1).reshape([e]);
    let mut metrics = vec![
        ("critic_loss", critic_loss),
        ("td_loss", td_loss),
        ("cql_gap", mean(gap)),
        ("actor_loss", actor_loss),
        ("alpha", alpha),
        ("log_pi", mean(pi_logp)),
        ("q_mean", mean(qs.reshape([e, 2 * rows]))),
    ];
    if let Some(l) = alpha_loss {
        metrics.push(("alpha_loss", l));
    }
    if let Some(ap) = alpha_prime {
        metrics.push(("alpha_prime", ap));
    }
    Ok(metrics)
}

/// The CQL agent.
pub struct Cql {
    pub(in crate::agents) state: MemberState<CqlConfig, CqlNets>,
}

/// The actor and the twin critics (2·`members` heads: member e's are 2e and 2e + 1) for
/// `members` members (1: the single agent; more: batched), initialised from `rng` in that
/// order, with log α = log α' = 0, fresh optimizers and the target copy of the critic.
fn cql_networks(
    config: &CqlConfig,
    dims: AgentDims,
    members: usize,
    device: &Device,
    rng: &mut SmallRng,
) -> CqlNets {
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
    let critic = QEnsemble::with_init(
        2 * members,
        obs_dim,
        goal_dim,
        act_dim,
        &config.critic,
        MlpInit::corl(config.orthogonal_init),
        device,
        rng,
    );
    CqlNets {
        target_critic: Slot::new(target_copy(&critic)),
        actor: Slot::new(actor),
        critic: Slot::new(critic),
        log_alpha: Slot::new(LogScalar::with_members(members, 0.0, device)),
        // CORL starts log α' at 1 (α' = e·cql_alpha at first).
        log_alpha_prime: Slot::new(LogScalar::with_members(members, 1.0, device)),
        actor_optim: Adam::new(device),
        critic_optim: Adam::new(device),
        alpha_optim: Adam::new(device),
        alpha_prime_optim: Adam::new(device),
    }
}

impl Cql {
    pub fn new(
        config: CqlConfig,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Self> {
        config.check()?;
        Ok(Self {
            state: MemberState::new(config, dims, norm, device, cql_networks)?,
        })
    }

    pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Self> {
        member_from_checkpoint(dir, device)
    }

    pub fn config(&self) -> &CqlConfig {
        &self.state.config
    }

    pub fn actor(&self) -> &GaussianPolicy {
        &self.state.nets.actor
    }

    pub fn critic(&self) -> &QEnsemble {
        &self.state.nets.critic
    }
}

impl_member_agent! {
    Cql, NAME, CqlConfig, CqlNets, cql_networks, cql_step,
    same_arch(actor, critic, log_std_affine),
    // Checkpoints from before the log-std affine have none.
    legacy_config("log_std_affine" = "false"),
    impl Agent {
        fn export_value(&self) -> Result<crate::planner::ValueModel> {
            super::export_policy_value(
                &self.state.norm,
                &self.state.nets.actor.net,
                self.state.dims.act_dim,
                &self.state.nets.critic,
            )
        }

        fn act(&self, obs: &[f32], goals: Option<&[f32]>, deterministic: bool) -> Result<Vec<f32>> {
            let actor = self.state.nets.actor.valid();
            let policy = ActingPolicy::Gaussian(&actor);
            self.state.act_with(NAME, policy, obs, goals, deterministic)
        }

        fn export_policy(&self) -> Result<crate::planner::mlp::FlatMlp> {
            self.state.export_policy(ActingPolicy::Gaussian(&self.state.nets.actor.valid()))
        }

        /// Networks that train under this config: log α only with automatic entropy tuning,
        /// log α' only with `lagrange`.
        fn param_norms(&self) -> Vec<(&'static str, f32)> {
            let mut v = vec![
                ("actor", param_norm(&*self.state.nets.actor)),
                ("critic", param_norm(&*self.state.nets.critic)),
                ("target_critic", param_norm(&*self.state.nets.target_critic)),
            ];
            if self.state.config.automatic_entropy_tuning {
                v.push(("log_alpha", param_norm(&*self.state.nets.log_alpha)));
            }
            if self.state.config.lagrange {
                v.push((
                    "log_alpha_prime",
                    param_norm(&*self.state.nets.log_alpha_prime),
                ));
            }
            v
        }
    }
}
