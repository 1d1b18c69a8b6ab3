//! Implicit Q-Learning (IQL).
//!
//! Kostrikov, Nair, Levine, "Offline Reinforcement Learning with Implicit Q-Learning",
//! ICLR 2022 (arXiv:2110.06169). Defaults follow CORL's `iql.py` and the HiGOC report's
//! Table 2 (seed 000, §3.2.2).
//!
//! With u = Q̂(s, a) − V(s), Q̂ = min_i Q_θ̂i the target twin critic and L₂^τ(u) =
//! |τ − 1(u < 0)|·u² the expectile loss, one gradient step minimises
//!
//! - value:  L_V(ψ) = E_D[ L₂^τ(Q̂(s, a) − V_ψ(s)) ]
//! - critic: L_Q(θ) = ½ Σ_{i=1,2} E_D[ (Q_θi(s, a) − r − γ·m·V_ψ(s'))² ]  (m = 1 − done)
//! - actor:  L_π(φ) = E_D[ min(exp(β·(Q̂(s, a) − V_ψ(s))), 100) · ℓ_φ(s, a) ]
//!
//! where ℓ_φ = −log π_φ(a|s) (Gaussian actor) or ‖π_φ(s) − a‖² (deterministic actor), then
//! θ̂ ← (1 − α)θ̂ + αθ. Goals, when present, are extra inputs of every network.
//!
//! Implementation notes:
//! - The step is written once, for E members at a time ([`iql_step`]): the agent is its
//!   E = 1 case and `agents::batched` trains E seeds as one model with it.
//! - All three losses are computed from the parameters before the step (as in CORL, where
//!   V(s') and the advantage are taken before the value update) and share no parameters or
//!   graph, so each takes its own backward pass and the gradients are those of their sum.
//!   The critic's branch and the value-then-actor branch run on two threads (`rayon::join`):
//!   burn's autodiff keeps disjoint graphs apart, and most of an update's small operations
//!   are single-threaded, so this is what lets an update use a second core.
//! - V(s') is evaluated on a validation snapshot of V (no graph); the target critic lives
//!   off autodiff altogether. The advantage is a constant for the actor loss.
//! - The twin critic is one ensemble network (one batched product per layer).
//! - Actor: CORL's Gaussian policy (μ = tanh(net(s)), state-independent log-std clamped to
//!   [−20, 2]); its learning rate is cosine-annealed over `actor_lr_cosine_steps` steps (a run's
//!   length unless its config says otherwise).
//! - expectile 0.7 for locomotion, 0.9 for antmaze ([`IqlConfig::antmaze`], β 3.0 as the
//!   HiGOC report ran it; CORL's antmaze configs use β 10).

use super::batched::member_agent::{
    ActingPolicy, MemberState, StepInputs, impl_member_agent, member_from_checkpoint, member_nets,
};
use super::{AgentDims, Batch, Slot, branches, cosine_lr, ensemble_mse_groups, param_norm};
use crate::error::{Error, Result};
use crate::nn::adam::Adam;
use crate::nn::critic::{QEnsemble, ValueNet};
use crate::nn::members::PerMember;
use crate::nn::mlp::MlpConfig;
use crate::nn::normalizer::InputNormalizer;
use crate::nn::policy::{DeterministicPolicy, GaussianConfig, GaussianPolicy, Squash};
use crate::nn::polyak::{polyak_update, target_copy};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const NAME: &str = "iql";

/// IQL hyperparameters (CORL defaults; `antmaze()` for the HiGOC antmaze runs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IqlConfig {
    /// γ.
    pub discount: f64,
    /// Polyak rate α of the target critic.
    pub tau: f64,
    /// Expectile τ of the value regression (0.7; 0.9 on antmaze).
    pub expectile: f64,
    /// Inverse temperature β of the advantage weights.
    pub beta: f64,
    /// Upper clip of exp(β·A).
    pub exp_adv_max: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub value_lr: f64,
    /// Cosine-anneal the actor learning rate to 0 over this many steps (CORL: the run
    /// length, 1e6). A training run sets it to its `train.steps` unless the config does;
    /// `0` (or `None` in code) keeps the rate constant.
    pub actor_lr_cosine_steps: Option<u64>,
    /// Deterministic tanh actor with an MSE behaviour term instead of the Gaussian.
    pub deterministic_actor: bool,
    pub actor: MlpConfig,
    pub critic: MlpConfig,
    pub value: MlpConfig,
    /// Seeds initialisation and acting noise.
    pub seed: u64,
}

impl Default for IqlConfig {
    fn default() -> Self {
        Self {
            discount: 0.99,
            tau: 0.005,
            expectile: 0.7,
            beta: 3.0,
            exp_adv_max: 100.0,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            value_lr: 3e-4,
            actor_lr_cosine_steps: Some(1_000_000),
            deterministic_actor: false,
            actor: MlpConfig::default(),
            critic: MlpConfig::default(),
            value: MlpConfig::default(),
            seed: 0,
        }
    }
}

impl IqlConfig {
    /// HiGOC Table 2 on antmaze: expectile 0.9, β 3.0 (batch 2048 is the sampler's).
    pub fn antmaze() -> Self {
        Self {
            expectile: 0.9,
            ..Self::default()
        }
    }

    pub fn check(&self) -> Result<()> {
        let bad = |key: &'static str, value: f64, message: &str| {
            Err(Error::AgentConfig {
                agent: NAME,
                key,
                value: value.to_string(),
                message: message.into(),
            })
        };
        if !(self.expectile > 0.0 && self.expectile < 1.0) {
            return bad(
                "expectile",
                self.expectile,
                "must lie strictly between 0 and 1 (0.5 is plain MSE)",
            );
        }
        if !(0.0..=1.0).contains(&self.discount) {
            return bad("discount", self.discount, "must lie in [0, 1]");
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return bad("tau", self.tau, "must lie in (0, 1]");
        }
        if !(self.beta >= 0.0 && self.exp_adv_max > 0.0) {
            return bad("beta", self.beta, "β must be ≥ 0 and exp_adv_max > 0");
        }
        for (key, lr) in [
            ("actor_lr", self.actor_lr),
            ("critic_lr", self.critic_lr),
            ("value_lr", self.value_lr),
        ] {
            if !(lr > 0.0 && lr.is_finite()) {
                return bad(key, lr, "learning rates must be positive");
            }
        }
        self.actor.check(NAME, "actor")?;
        self.critic.check(NAME, "critic")?;
        self.value.check(NAME, "value")
    }

    /// The actor's learning rate for update `step` (cosine-annealed when configured).
    pub fn actor_lr_at(&self, step: u64) -> f64 {
        match self.actor_lr_cosine_steps {
            Some(total) => cosine_lr(self.actor_lr, step, total),
            None => self.actor_lr,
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

/// L₂^τ(u) = mean(|τ − 1(u < 0)| · u²), u = Q̂ − V: `[B]` → `[1]`.
pub fn expectile_loss(diff: Tensor<1>, expectile: f64) -> Tensor<1> {
    let [b] = diff.dims();
    expectile_losses(diff.reshape([1, b]), expectile)
}

/// [`expectile_loss`] of each member's rows: `[E, B]` → `[E]`. The fused loss of `nn::fused`
/// (one WGSL kernel forward and one backward on wgpu).
pub use crate::nn::fused::expectile_losses;

/// min(exp(β·A), clip) · ℓ per element, with the advantage A treated as a constant (β per
/// member: index e of the first axis).
fn awr_terms<const D: usize>(
    advantage: Tensor<D>,
    bc_losses: Tensor<D>,
    beta: PerMember,
    clip: f64,
) -> Tensor<D> {
    let weights = beta.mul(advantage.detach()).exp().clamp_max(clip);
    weights * bc_losses
}

/// mean(min(exp(β·A), clip) · ℓ) with the advantage A treated as a constant: `[B]` → `[1]`.
pub fn awr_actor_loss(
    advantage: Tensor<1>,
    bc_losses: Tensor<1>,
    beta: f64,
    clip: f64,
) -> Tensor<1> {
    awr_terms(advantage, bc_losses, PerMember::All(beta), clip).mean()
}

/// [`awr_actor_loss`] of each member's rows: `[E, B]` → `[E]` (β: one, or one per member).
pub fn awr_actor_losses(
    advantage: Tensor<2>,
    bc_losses: Tensor<2>,
    beta: impl Into<PerMember>,
    clip: f64,
) -> Tensor<1> {
    let [e, _] = advantage.dims();
    awr_terms(advantage, bc_losses, beta.into(), clip)
        .mean_dim(1)
        .reshape([e])
}

/// IQL's actor: CORL's Gaussian (default) or deterministic policy.
#[derive(Module, Debug)]
pub enum IqlActor {
    Gaussian(GaussianPolicy),
    Deterministic(DeterministicPolicy),
}

impl IqlActor {
    /// Per-member ℓ(s, a): inputs `[E, B, ·]` → `[E, B]` (batched agents).
    pub(crate) fn bc_losses_members(
        &self,
        obs: Tensor<3>,
        goal: Option<Tensor<3>>,
        actions: Tensor<3>,
    ) -> Tensor<2> {
        let [e, b, _] = actions.dims();
        match self {
            Self::Gaussian(p) => p.log_prob_members(obs, goal, actions).neg(),
            Self::Deterministic(p) => (p.forward_members(obs, goal) - actions)
                .square()
                .sum_dim(2)
                .reshape([e, b]),
        }
    }
}

/// The IQL agent.
///
/// Its state is open to `agents::batched`, which stacks E of these into one batched model
/// and takes members back out.
pub struct Iql {
    pub(in crate::agents) state: MemberState<IqlConfig, IqlNets>,
}

member_nets! {
    /// What one IQL step trains: the networks and optimizers of one agent (E = 1) or of E
    /// batched members (heads 2e and 2e+1 of the critics are member e's twin).
    pub(in crate::agents) struct IqlNets {
        trained {
            actor: IqlActor => actor_optim,
            critic: QEnsemble => critic_optim,
            value: ValueNet => value_optim,
        }
        targets { target_critic: QEnsemble }
    }
}

/// One IQL step (the module docs' losses) for every member, member e on `batches[e]`, each
/// loss a per-member mean. The critic's loss shares no graph with the value's and the
/// actor's, so the two branches (critic | value then actor) run on two threads (CPU), each
/// with its own backward pass. Each metric holds one value per member.
pub(in crate::agents) fn iql_step(
    nets: &mut IqlNets,
    inputs: &StepInputs<'_, IqlConfig>,
    batches: &[Batch],
) -> Result<Vec<(&'static str, Tensor<1>)>> {
    let StepInputs {
        config: c,
        steps,
        inner,
        ..
    } = *inputs;
    let e = inputs.members();
    let b = inputs.upload(NAME, batches)?;
    let rows = batches[0].batch_size;
    let IqlNets {
        actor,
        critic,
        target_critic,
        value,
        actor_optim,
        critic_optim,
        value_optim,
    } = nets;

    // Constants: target Q̂(s, a) (min over each member's twin) and V(s').
    let (target_q, next_v) = branches(
        inner,
        || {
            target_critic
                .forward_groups(b.obs.clone(), b.goals.clone(), b.actions.clone())
                .min_dim(1)
                .reshape([e, rows])
        },
        || {
            value
                .valid()
                .forward_members(b.next_obs.clone(), b.goals.clone())
        },
    );
    // Member e's hyperparameters on member e's rows (one scalar when the members agree).
    let discount = inputs.each(|c| c.discount);
    let (critic_lr, value_lr, tau) = (
        inputs.each(|c| c.critic_lr),
        inputs.each(|c| c.value_lr),
        inputs.each(|c| c.tau),
    );
    let (expectile, beta) = (inputs.each(|c| c.expectile), inputs.each(|c| c.beta));
    let actor_lr = inputs.each(|c| c.actor_lr_at(steps));
    let q_target = b.rewards.clone() + b.masks.clone() * discount.mul(next_v);

    // As in `Iql::update`: the critic branch and the value-then-actor branch share no
    // graph, so they run on two threads with their own backward passes.
    let b = &b;
    let ((critic_loss, q_mean), (value_loss, v_mean, advantage_mean, actor_loss)) = branches(
        inner,
        || {
            let qs = critic.forward_groups(b.obs.clone(), b.goals.clone(), b.actions.clone());
            // Per member: Σ_i mean_B (Q_i − y)², halved (IQL averages its twin).
            let per_member = ensemble_mse_groups(qs.clone(), q_target).div_scalar(2.0);
            let mut grads = per_member.clone().sum().backward();
            let g = GradientsParams::from_module(&mut grads, &**critic);
            drop(grads);
            critic.replace_with(|m| critic_optim.step(critic_lr, m, g));
            target_critic.replace_with(|t| polyak_update(t, &**critic, tau));
            (per_member, qs.mean_dim(2).mean_dim(1).reshape([e]))
        },
        || {
            let v = value.forward_members(b.obs.clone(), b.goals.clone());
            let advantage = target_q.clone() - v.clone().detach();
            let value_loss = expectile_losses(target_q - v.clone(), expectile);
            let mut grads = value_loss.clone().sum().backward();
            let g = GradientsParams::from_module(&mut grads, &**value);
            drop(grads);
            value.replace_with(|m| value_optim.step(value_lr, m, g));

            let bc = actor.bc_losses_members(b.obs.clone(), b.goals.clone(), b.actions.clone());
            let actor_loss = awr_actor_losses(advantage.clone(), bc, beta, c.exp_adv_max);
            let mut grads = actor_loss.clone().sum().backward();
            let g = GradientsParams::from_module(&mut grads, &**actor);
            drop(grads);
            actor.replace_with(|m| actor_optim.step(actor_lr, m, g));
            let mean = |t: Tensor<2>| t.mean_dim(1).reshape([e]);
            (value_loss, mean(v), mean(advantage), actor_loss)
        },
    );
    Ok(vec![
        ("value_loss", value_loss),
        ("critic_loss", critic_loss),
        ("actor_loss", actor_loss),
        ("v_mean", v_mean),
        ("q_mean", q_mean),
        ("advantage_mean", advantage_mean),
    ])
}

/// IQL's three trained networks for `members` agents side by side (1: one agent), drawn from
/// `rng` in the order a single agent draws them (critic, value, actor), with fresh
/// optimizers and the target copy of the critic.
fn iql_networks(
    config: &IqlConfig,
    dims: AgentDims,
    members: usize,
    device: &Device,
    rng: &mut SmallRng,
) -> IqlNets {
    let AgentDims {
        obs_dim,
        act_dim,
        goal_dim,
    } = dims;
    let critic = QEnsemble::new(
        2 * members,
        obs_dim,
        goal_dim,
        act_dim,
        &config.critic,
        device,
        rng,
    );
    let value = ValueNet::with_members(members, obs_dim, goal_dim, &config.value, device, rng);
    let actor = if config.deterministic_actor {
        IqlActor::Deterministic(DeterministicPolicy::with_members(
            members,
            obs_dim,
            goal_dim,
            act_dim,
            &config.actor,
            device,
            rng,
        ))
    } else {
        IqlActor::Gaussian(GaussianPolicy::with_members(
            members,
            obs_dim,
            goal_dim,
            act_dim,
            &config.gaussian(),
            device,
            rng,
        ))
    };
    IqlNets {
        target_critic: Slot::new(target_copy(&critic)),
        actor: Slot::new(actor),
        critic: Slot::new(critic),
        value: Slot::new(value),
        actor_optim: Adam::new(device),
        critic_optim: Adam::new(device),
        value_optim: Adam::new(device),
    }
}

impl Iql {
    /// A fresh agent on `device` (plain or autodiff; training uses its autodiff form).
    pub fn new(
        config: IqlConfig,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Self> {
        config.check()?;
        Ok(Self {
            state: MemberState::new(config, dims, norm, device, iql_networks)?,
        })
    }

    /// An agent built from a checkpoint's own config and loaded from it.
    pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Self> {
        member_from_checkpoint(dir, device)
    }

    pub fn config(&self) -> &IqlConfig {
        &self.state.config
    }

    /// The critic (for planners that score with Q, and for tests).
    pub fn critic(&self) -> &QEnsemble {
        &self.state.nets.critic
    }

    /// V(s, g), e.g. for HiGOC's subgoal scoring.
    pub fn value(&self) -> &ValueNet {
        &self.state.nets.value
    }
}

/// What IQL acts with.
fn acting(actor: &IqlActor) -> ActingPolicy<'_> {
    match actor {
        IqlActor::Deterministic(p) => ActingPolicy::Deterministic(p),
        IqlActor::Gaussian(p) => ActingPolicy::Gaussian(p),
    }
}

impl_member_agent! {
    Iql, NAME, IqlConfig, IqlNets, iql_networks, iql_step,
    same_arch(actor, critic, value, deterministic_actor),
    impl Agent {
        fn export_value(&self) -> Result<crate::planner::ValueModel> {
            let (mean, std) = super::obs_goal_affine(&self.state.norm);
            Ok(crate::planner::ValueModel::State(
                crate::planner::export::export_mlp(
                    &self.state.nets.value.net,
                    0,
                    Some(crate::planner::export::InputAffine {
                        mean: &mean,
                        std: &std,
                    }),
                    crate::planner::mlp::Activation::Identity,
                )?,
            ))
        }

        fn act(&self, obs: &[f32], goals: Option<&[f32]>, deterministic: bool) -> Result<Vec<f32>> {
            let valid = self.state.nets.actor.valid();
            self.state.act_with(NAME, acting(&valid), obs, goals, deterministic)
        }

        fn export_policy(&self) -> Result<crate::planner::mlp::FlatMlp> {
            self.state.export_policy(acting(&self.state.nets.actor.valid()))
        }

        fn param_norms(&self) -> Vec<(&'static str, f32)> {
            vec![
                ("actor", param_norm(&*self.state.nets.actor)),
                ("critic", param_norm(&*self.state.nets.critic)),
                ("target_critic", param_norm(&*self.state.nets.target_critic)),
                ("value", param_norm(&*self.state.nets.value)),
            ]
        }
    }
}
