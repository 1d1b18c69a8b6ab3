//! TD3+BC.
//!
//! Fujimoto & Gu, "A Minimalist Approach to Offline Reinforcement Learning", NeurIPS 2021
//! (arXiv:2106.06860), on TD3 (Fujimoto, van Hoof, Meger, ICML 2018). Defaults follow the
//! authors' code, CORL's `td3_bc.py` and the HiGOC report's Table 3 (seed 000, §3.2.3).
//!
//! Critic (every step), with target actor π' and target twin critic Q'_1, Q'_2:
//!
//! - ã = clip(π'(s') + clip(ε, −c, c), −1, 1),  ε ~ N(0, σ²)   (σ = 0.2, c = 0.5)
//! - y = r + γ·m·min_i Q'_i(s', ã)                               (m = 1 − done)
//! - L_Q(θ) = Σ_{i=1,2} E_D[(Q_θi(s, a) − y)²]
//!
//! Actor and targets (every `policy_freq` = 2 steps), with λ = α / E_D|Q_θ1(s, π(s))| (α 2.5,
//! the mean taken as a constant):
//!
//! - L_π(φ) = −λ·E_D[Q_θ1(s, π_φ(s))] + E_D[(π_φ(s) − a)²]
//! - θ'_i ← (1 − τ)θ'_i + τθ_i, φ' ← (1 − τ)φ' + τφ   (τ = 0.005)
//!
//! Implementation notes (the networks, update schedule, noise streams and checkpoint layout
//! are online TD3's, `td3::Td3Nets`; TD3 differs only in its actor loss):
//! - The step is written once, for E members at a time, and shared with TD3
//!   ([`td3_family_step`], which takes the actor loss): the agent is its
//!   E = 1 case and `agents::batched` trains E seeds as one model with it (member e's twin is
//!   heads 2e and 2e+1 of one 2E-head critic; each member draws its own target-policy noise
//!   from its (seed, step) stream, as alone).
//! - Independent work runs on two threads (`rayon::join`): the target y beside the online
//!   Q forward, π(s) beside the critic step, and the critic's Polyak update beside the actor
//!   step. burn's autodiff keeps disjoint graphs apart, and many of an update's small
//!   operations are single-threaded, so this is what lets an update use a second core.
//! - The actor loss uses the critic just updated, so the two losses take separate backward
//!   passes. The actor loss runs through Q1 with frozen (detached) weights: gradients reach
//!   the action, and the critic's weight gradients, which nothing would use, are not computed.
//! - Target networks live off autodiff; the target-policy noise is drawn on the host from the
//!   agent's seeded RNG.
//! - The twin critic is one ensemble network (one batched product per layer).
//! - `act(.., deterministic = false)` adds TD3's exploration noise N(0, 0.1²), clipped to
//!   the action bounds.
//! - The step counter is incremented before the delay test, as in the reference code, so the
//!   first actor update happens on the second step.

use super::batched::member_agent::{
    ActingPolicy, MemberState, StepInputs, impl_member_agent, member_from_checkpoint,
};
use super::td3::{ActorLoss, Td3Hyper, Td3Nets, td3_agent_methods, td3_family_step, td3_networks};
use super::{AgentDims, Batch, mse};
use crate::error::{Error, Result};
use crate::nn::critic::QEnsemble;
use crate::nn::members::PerMember;
use crate::nn::mlp::MlpConfig;
use crate::nn::normalizer::InputNormalizer;
use burn::module::Module;
use burn::tensor::{Device, Tensor};
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const NAME: &str = "td3_bc";

/// TD3+BC hyperparameters (paper / CORL / HiGOC Table 3 defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3BcConfig {
    /// γ.
    pub discount: f64,
    /// Polyak rate τ of both targets.
    pub tau: f64,
    /// α in λ = α / E|Q|.
    pub alpha: f64,
    /// σ of the target-policy smoothing noise.
    pub policy_noise: f64,
    /// c, the clip of that noise.
    pub noise_clip: f64,
    /// Actor and targets update every this many critic steps.
    pub policy_freq: u64,
    /// σ of the exploration noise added by `act(.., deterministic = false)`.
    pub expl_noise: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub actor: MlpConfig,
    pub critic: MlpConfig,
    /// Seeds initialisation and all noise.
    pub seed: u64,
}

impl Default for Td3BcConfig {
    fn default() -> Self {
        Self {
            discount: 0.99,
            tau: 0.005,
            alpha: 2.5,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_freq: 2,
            expl_noise: 0.1,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            actor: MlpConfig::default(),
            critic: MlpConfig::default(),
            seed: 0,
        }
    }
}

impl Td3BcConfig {
    pub fn check(&self) -> Result<()> {
        if !(self.alpha >= 0.0 && self.alpha.is_finite()) {
            return Err(Error::AgentConfig {
                agent: NAME,
                key: "alpha",
                value: self.alpha.to_string(),
                message: "must be a finite value ≥ 0".into(),
            });
        }
        self.hyper().check(NAME)?;
        self.actor.check(NAME, "actor")?;
        self.critic.check(NAME, "critic")
    }

    pub(in crate::agents) fn hyper(&self) -> Td3Hyper {
        Td3Hyper {
            discount: self.discount,
            tau: self.tau,
            policy_noise: self.policy_noise,
            noise_clip: self.noise_clip,
            policy_freq: self.policy_freq,
            expl_noise: self.expl_noise,
            actor_lr: self.actor_lr,
            critic_lr: self.critic_lr,
        }
    }
}

/// TD3+BC's actor loss per member, mean_B (π − a)² − λ·mean_B Q_1 with
/// λ = α / mean_B |Q_1| taken as a constant: `q1` `[E, B]` and the behaviour-cloning terms
/// `bc` (mean_B (π − a)²) `[E]` → `[E]`.
pub fn td3_bc_actor_losses(q1: Tensor<2>, bc: Tensor<1>, alpha: impl Into<PerMember>) -> Tensor<1> {
    let [e, _] = q1.dims();
    let lambda = alpha
        .into()
        .mul(q1.clone().abs().mean_dim(1).detach().recip())
        .reshape([e]);
    bc - q1.mean_dim(1).reshape([e]) * lambda
}

/// [`td3_bc_actor_losses`] for one agent: `q` `[B]`, `pi`, `actions` `[B, A]` → `[1]`.
pub fn td3_bc_actor_loss(q: Tensor<1>, pi: Tensor<2>, actions: Tensor<2>, alpha: f64) -> Tensor<1> {
    td3_bc_actor_losses(q.unsqueeze(), mse(pi, actions), alpha)
}

/// One TD3+BC step (the module docs' losses) for every member, member e on `batches[e]`: the
/// TD3 step with TD3+BC's actor loss ([`td3_family_step`]).
pub(in crate::agents) fn td3_bc_step(
    nets: &mut Td3Nets,
    inputs: &StepInputs<'_, Td3BcConfig>,
    batches: &[Batch],
) -> Result<Vec<(&'static str, Tensor<1>)>> {
    let b = inputs.upload_with_next_goals(NAME, batches)?;
    let alpha = inputs.each(|c| c.alpha);
    let hypers: Vec<Td3Hyper> = inputs.configs.iter().map(Td3BcConfig::hyper).collect();
    Ok(td3_family_step(
        nets,
        &hypers,
        ActorLoss::Td3Bc { alpha },
        inputs.seeds,
        inputs.steps,
        &b,
        inputs.inner,
    ))
}

/// TD3's networks for TD3+BC's config.
fn td3_bc_networks(
    config: &Td3BcConfig,
    dims: AgentDims,
    members: usize,
    device: &Device,
    rng: &mut SmallRng,
) -> Td3Nets {
    td3_networks(dims, &config.actor, &config.critic, members, device, rng)
}

/// The TD3+BC agent.
pub struct Td3Bc {
    pub(in crate::agents) state: MemberState<Td3BcConfig, Td3Nets>,
}

impl Td3Bc {
    pub fn new(
        config: Td3BcConfig,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Self> {
        config.check()?;
        Ok(Self {
            state: MemberState::new(config, dims, norm, device, td3_bc_networks)?,
        })
    }

    pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Self> {
        member_from_checkpoint(dir, device)
    }

    pub fn config(&self) -> &Td3BcConfig {
        &self.state.config
    }

    pub fn critic(&self) -> &QEnsemble {
        &self.state.nets.critic
    }
}

impl_member_agent! {
    Td3Bc, NAME, Td3BcConfig, Td3Nets, td3_bc_networks, td3_bc_step,
    same_arch(actor, critic),
    exploring(actor, expl_noise),
    impl Agent {
        td3_agent_methods!();
    }
}
