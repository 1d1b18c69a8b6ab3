//! TD3: Twin Delayed Deep Deterministic policy gradient, for online training.
//!
//! Fujimoto, van Hoof, Meger, "Addressing Function Approximation Error in Actor-Critic
//! Methods", ICML 2018 (arXiv:1802.09477). Defaults follow the authors' updated code
//! (`TD3.py`: 256-256 networks, lr 3e-4, batch 256, 25k random warm-up steps in their
//! `main.py`), which HIRO's two levels override (seed 001 / Nachum et al. 2018: actor lr 1e-4,
//! critic lr 1e-3, 300-300; see `hiro.rs`).
//!
//! Critic (every step), with target actor π' and target twin critic Q'_1, Q'_2:
//!
//! - ã = clip(π'(s', g') + clip(ε, −c, c), −1, 1),  ε ~ N(0, σ²)   (σ = 0.2, c = 0.5)
//! - y = r + γ·m·min_i Q'_i(s', g', ã)                                (m = 1 − terminal)
//! - L_Q(θ) = Σ_{i=1,2} E[(Q_θi(s, g, a) − y)²]
//!
//! Actor and targets (every `policy_freq` = 2 steps):
//!
//! - L_π(φ) = −E[Q_θ1(s, g, π_φ(s, g))]
//! - θ'_i ← (1 − τ)θ'_i + τθ_i, φ' ← (1 − τ)φ' + τφ   (τ = 0.005)
//!
//! Behaviour: a = clip(π(s, g) + N(0, 0.1²), −1, 1) (`act(.., deterministic = false)`).
//!
//! The goal g is optional (goal_dim 0: plain TD3). When goal-conditioned, the goal that
//! conditions s' may differ from the one that conditions s: HIRO's low level bootstraps from
//! the transitioned goal g' = h(s, g, s'), which its batches carry as
//! [`Batch::next_goals`]; without them g' = g.
//!
//! Implementation: TD3 and TD3+BC (`td3_bc.rs`) share one step, [`td3_family_step`], which
//! differs between them only in the actor loss ([`ActorLoss`]), and one set of networks
//! ([`Td3Nets`]), acting and checkpoint layout; TD3 is a member agent
//! (`batched::member_agent`) like the offline ones, so its update is that step at E = 1.
//! See `td3_bc.rs` for the notes on threading, frozen-critic actor gradients and seeding.

use super::batched::MemberBatch;
use super::batched::member_agent::{
    ActingPolicy, Batched, MemberState, StepInputs, impl_member_agent, member_from_checkpoint,
    member_nets,
};
use super::batched::{BatchedAgent, Seeded};
use super::td3_bc::td3_bc_actor_losses;
use super::{
    AgentDims, Batch, Slot, branches, ensemble_mse_groups, normal_noise, param_norm, update_rng,
};
use crate::error::{Error, Result};
use crate::nn::adam::Adam;
use crate::nn::critic::QEnsemble;
use crate::nn::members::PerMember;
use crate::nn::mlp::MlpConfig;
use crate::nn::mse_members;
use crate::nn::normalizer::InputNormalizer;
use crate::nn::policy::DeterministicPolicy;
use crate::nn::polyak::{polyak_update, target_copy};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const NAME: &str = "td3";

/// TD3 hyperparameters (paper / authors' code defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Config {
    /// γ.
    pub discount: f64,
    /// Polyak rate τ of both targets.
    pub tau: f64,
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

impl Default for Td3Config {
    fn default() -> Self {
        Self {
            discount: 0.99,
            tau: 0.005,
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

impl Td3Config {
    /// HIRO's per-level defaults (Nachum et al. 2018 §C): actor lr 1e-4, critic lr 1e-3,
    /// 300-300 networks; the rest as TD3.
    pub fn hiro_level() -> Self {
        Self {
            actor_lr: 1e-4,
            critic_lr: 1e-3,
            actor: MlpConfig::new(&[300, 300]),
            critic: MlpConfig::new(&[300, 300]),
            ..Self::default()
        }
    }

    pub fn check(&self) -> Result<()> {
        self.hyper().check(NAME)?;
        self.actor.check(NAME, "actor")?;
        self.critic.check(NAME, "critic")
    }

    pub(crate) fn hyper(&self) -> Td3Hyper {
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

/// The scalar hyperparameters TD3 and TD3+BC share.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Td3Hyper {
    pub discount: f64,
    pub tau: f64,
    pub policy_noise: f64,
    pub noise_clip: f64,
    pub policy_freq: u64,
    pub expl_noise: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
}

impl Td3Hyper {
    pub(crate) fn check(&self, agent: &'static str) -> Result<()> {
        let bad = |key: &'static str, value: String, message: &str| {
            Err(Error::AgentConfig {
                agent,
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
        if self.policy_freq == 0 {
            return bad("policy_freq", "0".into(), "must be at least 1");
        }
        for (key, v) in [
            ("policy_noise", self.policy_noise),
            ("noise_clip", self.noise_clip),
            ("expl_noise", self.expl_noise),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(key, v.to_string(), "must be a finite value ≥ 0");
            }
        }
        for (key, lr) in [("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr)] {
            if !(lr > 0.0 && lr.is_finite()) {
                return bad(key, lr.to_string(), "learning rates must be positive");
            }
        }
        Ok(())
    }
}

/// y = r + γ·m·min_i Q'_i(s', g', clip(π'(s', g') + ε, −1, 1)) for every member: TD3's
/// clipped double-Q target with target-policy smoothing (`noise` is ε, already clipped; member
/// e's twin is heads 2e, 2e + 1 of `target_critic`). `next_obs`, `next_goals`, `noise`
/// `[E, B, ·]`, `rewards`, `masks` `[E, B]` → `[E, B]`.
#[allow(clippy::too_many_arguments)]
pub fn td3_targets(
    target_actor: &DeterministicPolicy,
    target_critic: &QEnsemble,
    next_obs: Tensor<3>,
    next_goals: Option<Tensor<3>>,
    rewards: Tensor<2>,
    masks: Tensor<2>,
    noise: Tensor<3>,
    discount: impl Into<PerMember>,
) -> Tensor<2> {
    let [e, rows, _] = next_obs.dims();
    let next_action = (target_actor.forward_members(next_obs.clone(), next_goals.clone()) + noise)
        .clamp(-1.0, 1.0);
    let target_q = target_critic
        .forward_groups(next_obs, next_goals, next_action)
        .min_dim(1)
        .reshape([e, rows]);
    rewards + masks * discount.into().mul(target_q)
}

/// TD3's actor loss −mean_B Q_1(s, π(s)) per member: `q1` `[E, B]` → `[E]`.
pub fn td3_actor_losses(q1: Tensor<2>) -> Tensor<1> {
    let [e, _] = q1.dims();
    q1.mean_dim(1).reshape([e]).neg()
}

member_nets! {
    /// What a TD3-family step trains (TD3, HIRO's levels, TD3+BC): the actor and the twin critic
    /// with their optimizers and target copies, of one agent or of E batched members (heads
    /// 2e and 2e+1 of the critics are member e's twin).
    pub(crate) struct Td3Nets {
        trained {
            actor: DeterministicPolicy => actor_optim,
            critic: QEnsemble => critic_optim,
        }
        targets { target_actor: DeterministicPolicy, target_critic: QEnsemble }
    }
}

/// TD3's actor and twin critic for `members` agents side by side (1: one agent), drawn from
/// `rng` in the order a single agent draws them (actor, then critic), with fresh optimizers
/// and the target copies.
pub(in crate::agents) fn td3_networks(
    dims: AgentDims,
    actor_cfg: &MlpConfig,
    critic_cfg: &MlpConfig,
    members: usize,
    device: &Device,
    rng: &mut SmallRng,
) -> Td3Nets {
    let AgentDims {
        obs_dim,
        act_dim,
        goal_dim,
    } = dims;
    let actor = DeterministicPolicy::with_members(
        members, obs_dim, goal_dim, act_dim, actor_cfg, device, rng,
    );
    let critic = QEnsemble::new(
        2 * members,
        obs_dim,
        goal_dim,
        act_dim,
        critic_cfg,
        device,
        rng,
    );
    Td3Nets {
        target_actor: Slot::new(target_copy(&actor)),
        target_critic: Slot::new(target_copy(&critic)),
        actor: Slot::new(actor),
        critic: Slot::new(critic),
        actor_optim: Adam::new(device),
        critic_optim: Adam::new(device),
    }
}

/// What TD3 and TD3+BC agents do alike outside their step.
impl<C: Seeded> MemberState<C, Td3Nets> {
    /// Q(s, g, π(s, g)) for the planner ([`super::export_policy_value`]).
    pub(in crate::agents) fn td3_value(&self) -> Result<crate::planner::ValueModel> {
        super::export_policy_value(
            &self.norm,
            &self.nets.actor.net,
            self.dims.act_dim,
            &self.nets.critic,
        )
    }

    pub(in crate::agents) fn td3_param_norms(&self) -> Vec<(&'static str, f32)> {
        vec![
            ("actor", param_norm(&*self.nets.actor)),
            ("target_actor", param_norm(&*self.nets.target_actor)),
            ("critic", param_norm(&*self.nets.critic)),
            ("target_critic", param_norm(&*self.nets.target_critic)),
        ]
    }
}

/// How a TD3-family step trains its actor through Q_1 of the critic it has just updated.
#[derive(Clone, Debug)]
pub(in crate::agents) enum ActorLoss {
    /// TD3: [`td3_actor_losses`].
    Td3,
    /// TD3+BC with this α (one per member): `td3_bc::td3_bc_actor_losses`, with the
    /// behaviour-cloning term reported as `bc_mse`.
    Td3Bc { alpha: PerMember },
}

/// One step of TD3 or TD3+BC (their module docs' losses) for the E members of `b`: the
/// critic on every call, the actor and both targets every `policy_freq`-th step (number
/// `steps + 1`, as the reference code counts), member e drawing its target-policy noise from
/// its (`seeds[e]`, `steps`) stream, the stream a resumed run restores. The batch's
/// `next_goals` condition s' when it has them, else its goals do. Every
/// loss is a per-member mean and each network minimises their sum; each metric holds one
/// value per member.
///
/// Independent work runs on two threads ([`branches`]): the target y beside the online Q
/// forward, π(s) beside the critic step, and the critic's Polyak update beside the actor step.
/// The actor loss runs through Q_1 with frozen weights, so the critic's weight gradients,
/// which nothing would use, are not computed.
#[allow(clippy::too_many_arguments)]
pub(in crate::agents) fn td3_family_step(
    nets: &mut Td3Nets,
    hypers: &[Td3Hyper],
    actor_loss: ActorLoss,
    seeds: &[u64],
    steps: u64,
    b: &MemberBatch,
    inner: &Device,
) -> Vec<(&'static str, Tensor<1>)> {
    let [e, rows, act_dim] = b.actions.dims();
    assert_eq!(hypers.len(), e, "td3_family_step: one Td3Hyper per member");
    // Member e's own noise scale and clip, learning rates, γ and τ (one scalar when the
    // members agree); the actor's schedule is shared.
    let each = |value: fn(&Td3Hyper) -> f64| PerMember::of(hypers, value);
    let (discount, tau) = (each(|h| h.discount), each(|h| h.tau));
    let (actor_lr, critic_lr) = (each(|h| h.actor_lr), each(|h| h.critic_lr));
    let noise: Vec<f32> = seeds
        .iter()
        .zip(hypers)
        .flat_map(|(&seed, h)| {
            normal_noise(
                &mut update_rng(seed, steps),
                rows,
                act_dim,
                h.policy_noise as f32,
                Some(h.noise_clip as f32),
            )
        })
        .collect();
    let noise = Tensor::<3>::from_data(TensorData::new(noise, [e, rows, act_dim]), inner);
    let next_goals = b.next_goals.clone().or_else(|| b.goals.clone());
    let actor_turn = (steps + 1).is_multiple_of(hypers[0].policy_freq);
    let Td3Nets {
        actor,
        critic,
        target_actor,
        target_critic,
        actor_optim,
        critic_optim,
    } = nets;
    let ((critic_loss, q_mean), pi) = branches(
        inner,
        || {
            let (y, qs) = branches(
                inner,
                || {
                    td3_targets(
                        target_actor,
                        target_critic,
                        b.next_obs.clone(),
                        next_goals,
                        b.rewards.clone(),
                        b.masks.clone(),
                        noise,
                        discount,
                    )
                },
                || critic.forward_groups(b.obs.clone(), b.goals.clone(), b.actions.clone()),
            );
            // Per member: Σ_i mean_B (Q_i − y)² (TD3 sums its twin's losses).
            let per_member = ensemble_mse_groups(qs.clone(), y);
            let mut grads = per_member.clone().sum().backward();
            let g = GradientsParams::from_module(&mut grads, &**critic);
            drop(grads);
            critic.replace_with(|m| critic_optim.step(critic_lr, m, g));
            (per_member, qs.mean_dim(2).mean_dim(1).reshape([e]))
        },
        || actor_turn.then(|| actor.forward_members(b.obs.clone(), b.goals.clone())),
    );
    let mut values = vec![("critic_loss", critic_loss), ("q_mean", q_mean)];
    let Some(pi) = pi else {
        return values;
    };
    let critic = &**critic;
    let ((), (loss, bc_mse, pi_q_mean)) = branches(
        inner,
        || target_critic.replace_with(|t| polyak_update(t, critic, tau.clone())),
        || {
            // Q_{e,1}(s, π_e(s)) through frozen weights: the first head of each twin only
            // (the second would be computed and thrown away).
            let q1 = critic.first_heads_frozen(b.obs.clone(), b.goals.clone(), pi.clone());
            let (loss, bc_mse) = match actor_loss {
                ActorLoss::Td3 => (td3_actor_losses(q1.clone()), None),
                ActorLoss::Td3Bc { alpha } => {
                    let bc = mse_members(pi, b.actions.clone());
                    (td3_bc_actor_losses(q1.clone(), bc.clone(), alpha), Some(bc))
                }
            };
            let mut grads = loss.clone().sum().backward();
            let g = GradientsParams::from_module(&mut grads, &**actor);
            drop(grads);
            actor.replace_with(|m| actor_optim.step(actor_lr, m, g));
            target_actor.replace_with(|t| polyak_update(t, &**actor, tau.clone()));
            (loss, bc_mse, q1.mean_dim(1).reshape([e]))
        },
    );
    values.push(("actor_loss", loss));
    values.extend(bc_mse.map(|bc| ("bc_mse", bc)));
    values.push(("pi_q_mean", pi_q_mean));
    values
}

/// TD3's networks for TD3's config.
fn td3_config_networks(
    config: &Td3Config,
    dims: AgentDims,
    members: usize,
    device: &Device,
    rng: &mut SmallRng,
) -> Td3Nets {
    td3_networks(dims, &config.actor, &config.critic, members, device, rng)
}

/// One TD3 step of every member, s' conditioned on the batches' goals.
fn td3_step(
    nets: &mut Td3Nets,
    inputs: &StepInputs<'_, Td3Config>,
    batches: &[Batch],
) -> Result<Vec<(&'static str, Tensor<1>)>> {
    let b = inputs.upload_with_next_goals(NAME, batches)?;
    let hypers: Vec<Td3Hyper> = inputs.configs.iter().map(Td3Config::hyper).collect();
    Ok(td3_family_step(
        nets,
        &hypers,
        ActorLoss::Td3,
        inputs.seeds,
        inputs.steps,
        &b,
        inputs.inner,
    ))
}

/// The online TD3 agent.
pub struct Td3 {
    pub(in crate::agents) state: MemberState<Td3Config, Td3Nets>,
}

impl Td3 {
    pub fn new(
        config: Td3Config,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Self> {
        config.check()?;
        Ok(Self {
            state: MemberState::new(config, dims, norm, device, td3_config_networks)?,
        })
    }

    pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Self> {
        member_from_checkpoint(dir, device)
    }

    pub fn config(&self) -> &Td3Config {
        &self.state.config
    }

    pub fn critic(&self) -> &QEnsemble {
        &self.state.nets.critic
    }

    /// `members` (differing only in their seed, at the same step) as one batched model that
    /// trains and acts for all of them at once: online `--seeds` members in lockstep
    /// (`train::lockstep`). Member e comes back out, acting stream included, as
    /// [`BatchedAgent::member`]`(e)`.
    pub fn stack(members: Vec<Td3>) -> Result<Box<dyn BatchedAgent>> {
        Ok(Box::new(Batched::stack(members)?))
    }
}

/// The `Agent` methods TD3 and TD3+BC share (their nets are the same [`Td3Nets`]; each
/// acts with its own config's exploration noise), for their `impl_member_agent!` bodies.
macro_rules! td3_agent_methods {
    () => {
        fn export_value(&self) -> Result<crate::planner::ValueModel> {
            self.state.td3_value()
        }

        fn act(&self, obs: &[f32], goals: Option<&[f32]>, deterministic: bool) -> Result<Vec<f32>> {
            let actor = self.state.nets.actor.valid();
            let policy = ActingPolicy::Exploring(&actor, self.state.config.expl_noise);
            self.state.act_with(NAME, policy, obs, goals, deterministic)
        }

        fn export_policy(&self) -> Result<crate::planner::mlp::FlatMlp> {
            self.state
                .export_policy(ActingPolicy::Deterministic(&self.state.nets.actor.valid()))
        }

        fn param_norms(&self) -> Vec<(&'static str, f32)> {
            self.state.td3_param_norms()
        }
    };
}
pub(in crate::agents) use td3_agent_methods;

impl_member_agent! {
    Td3, NAME, Td3Config, Td3Nets, td3_config_networks, td3_step,
    same_arch(actor, critic),
    exploring(actor, expl_noise),
    impl Agent {
        td3_agent_methods!();
    }
}
