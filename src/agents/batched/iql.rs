//! IQL for E members at once (see `agents::iql` for the paper and the losses, and the module
//! docs of `agents::batched` for the batching).
//!
//! Per member e, on its own batch, exactly IQL's step:
//!
//! - value:  L_V^e = mean_B L₂^τ(Q̂_e(s, a) − V_e(s))
//! - critic: L_Q^e = ½ Σ_{i=1,2} mean_B (Q_{e,i}(s, a) − r − γ·m·V_e(s'))²
//! - actor:  L_π^e = mean_B min(exp(β·(Q̂_e − V_e)), 100) · ℓ_e(s, a)
//!
//! and each network minimises Σ_e L^e: the members share no parameters, so member e's
//! gradient is ∇L^e alone. The twin critics of the E members are one 2E-member ensemble
//! (heads 2e and 2e+1 are member e's), V and the actor E-member ones.

use super::{BatchedAgent, MemberBatch, Stackable, check_stackable, member_index, split_metrics};
use crate::agents::iql::{
    Iql, IqlActor, IqlConfig, awr_actor_losses, expectile_losses, iql_networks,
};
use crate::agents::{Agent, AgentDims, Batch, Metrics, Slot, act_rng, branches};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::critic::{QEnsemble, ValueNet};
use crate::nn::members::{member, stack};
use crate::nn::normalizer::InputNormalizer;
use crate::nn::polyak::{polyak_update, target_copy};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand::rngs::SmallRng;

pub const NAME: &str = crate::agents::iql::NAME;

/// E IQL agents as one batched model.
pub struct BatchedIql {
    /// Member 0's config; the members differ only in `seed`.
    config: IqlConfig,
    seeds: Vec<u64>,
    dims: AgentDims,
    norm: InputNormalizer,
    inner: Device,
    train: Device,
    actor: Slot<IqlActor>,
    critic: Slot<QEnsemble>,
    target_critic: Slot<QEnsemble>,
    value: Slot<ValueNet>,
    actor_optim: Adam,
    critic_optim: Adam,
    value_optim: Adam,
    steps: u64,
}

impl BatchedIql {
    /// Stacks agents that differ only in their seed (and have taken the same number of steps).
    pub fn stack(members: Vec<Iql>) -> Result<Self> {
        check_stackable(
            NAME,
            &members
                .iter()
                .map(|m| Stackable {
                    config: IqlConfig {
                        seed: 0,
                        ..m.config.clone()
                    },
                    seed: m.config.seed,
                    steps: m.steps,
                    dims: m.dims,
                    norm: &m.norm,
                })
                .collect::<Vec<_>>(),
        )?;
        let first = &members[0];
        let e = members.len();
        let (config, dims, norm) = (first.config.clone(), first.dims, first.norm.clone());
        let (inner, train) = (first.inner.clone(), first.train.clone());
        let steps = first.steps;
        let (critic_t, value_t, actor_t) =
            iql_networks(&config, dims, e, &train, &mut SmallRng::seed_from_u64(0));
        let target_t = target_copy(&critic_t);
        let critic = stack(
            critic_t,
            &members.iter().map(|m| &*m.critic).collect::<Vec<_>>(),
        );
        let value = stack(
            value_t,
            &members.iter().map(|m| &*m.value).collect::<Vec<_>>(),
        );
        let actor = stack(
            actor_t,
            &members.iter().map(|m| &*m.actor).collect::<Vec<_>>(),
        );
        let target_critic = stack(
            target_t,
            &members
                .iter()
                .map(|m| &*m.target_critic)
                .collect::<Vec<_>>(),
        );
        let critic_optim = Adam::stack(
            &members
                .iter()
                .map(|m| (&m.critic_optim, &*m.critic))
                .collect::<Vec<_>>(),
            &critic,
            &train,
        );
        let value_optim = Adam::stack(
            &members
                .iter()
                .map(|m| (&m.value_optim, &*m.value))
                .collect::<Vec<_>>(),
            &value,
            &train,
        );
        let actor_optim = Adam::stack(
            &members
                .iter()
                .map(|m| (&m.actor_optim, &*m.actor))
                .collect::<Vec<_>>(),
            &actor,
            &train,
        );
        Ok(Self {
            seeds: members.iter().map(|m| m.config.seed).collect(),
            config,
            dims,
            norm,
            inner,
            train,
            actor: Slot::new(actor),
            critic: Slot::new(critic),
            target_critic: Slot::new(target_critic),
            value: Slot::new(value),
            actor_optim,
            critic_optim,
            value_optim,
            steps,
        })
    }

    /// Member `e` as a standalone IQL agent.
    pub fn member_agent(&self, e: usize) -> Result<Iql> {
        let n = self.seeds.len();
        let config = IqlConfig {
            seed: self.seeds[e],
            ..self.config.clone()
        };
        let mut rng = SmallRng::seed_from_u64(config.seed);
        let (critic_t, value_t, actor_t) =
            iql_networks(&config, self.dims, 1, &self.train, &mut rng);
        let target_t = target_copy(&critic_t);
        // Each member's twin is two consecutive heads of the 2E-head critic: chunk e of E.
        let critic = member(&*self.critic, critic_t, e, n);
        let target_critic = member(&*self.target_critic, target_t, e, n);
        let value = member(&*self.value, value_t, e, n);
        let actor = member(&*self.actor, actor_t, e, n);
        let t = &self.train;
        Ok(Iql {
            critic_optim: self.critic_optim.member(&*self.critic, &critic, e, n, t),
            value_optim: self.value_optim.member(&*self.value, &value, e, n, t),
            actor_optim: self.actor_optim.member(&*self.actor, &actor, e, n, t),
            act_rng: act_rng(config.seed, self.steps),
            config,
            dims: self.dims,
            norm: self.norm.clone(),
            inner: self.inner.clone(),
            train: self.train.clone(),
            actor: Slot::new(actor),
            critic: Slot::new(critic),
            target_critic: Slot::new(target_critic),
            value: Slot::new(value),
            steps: self.steps,
        })
    }
}

impl BatchedAgent for BatchedIql {
    fn name(&self) -> &'static str {
        NAME
    }

    fn members(&self) -> usize {
        self.seeds.len()
    }

    fn dims(&self) -> AgentDims {
        self.dims
    }

    fn steps(&self) -> u64 {
        self.steps
    }

    fn update(&mut self, batches: &[Batch]) -> Result<Vec<Metrics>> {
        let e = self.seeds.len();
        let b = MemberBatch::upload(NAME, batches, self.dims, e, &self.norm, &self.inner)?;
        let rows = batches[0].batch_size;
        let c = &self.config;

        // Constants: target Q̂(s, a) (min over each member's twin) and V(s').
        let (target_q, next_v) = branches(
            &self.inner,
            || {
                self.target_critic
                    .forward_groups(b.obs.clone(), b.goals.clone(), b.actions.clone())
                    .min_dim(1)
                    .reshape([e, rows])
            },
            || {
                self.value
                    .valid()
                    .forward_members(b.next_obs.clone(), b.goals.clone())
            },
        );
        let q_target = b.rewards.clone() + b.masks.clone() * next_v.mul_scalar(c.discount);
        let actor_lr = c.actor_lr_at(self.steps);

        // As in `Iql::update`: the critic branch and the value-then-actor branch share no
        // graph, so they run on two threads with their own backward passes.
        let (critic, critic_optim, target_critic) = (
            &mut self.critic,
            &mut self.critic_optim,
            &mut self.target_critic,
        );
        let (value, value_optim, actor, actor_optim) = (
            &mut self.value,
            &mut self.value_optim,
            &mut self.actor,
            &mut self.actor_optim,
        );
        let b = &b;
        let ((critic_loss, q_mean), (value_loss, v_mean, advantage_mean, actor_loss)) = branches(
            &self.inner,
            || {
                let qs = critic.forward_groups(b.obs.clone(), b.goals.clone(), b.actions.clone());
                let heads = qs.dims()[1];
                // Per member: Σ_i mean_B (Q_i − y)², halved (IQL averages its twin).
                let per_member = (qs.clone() - q_target.unsqueeze_dim::<3>(1))
                    .square()
                    .sum_dim(2)
                    .sum_dim(1)
                    .reshape([e])
                    .div_scalar((rows * heads) as f64);
                let mut grads = per_member.clone().sum().backward();
                let g = GradientsParams::from_module(&mut grads, &**critic);
                drop(grads);
                critic.replace_with(|m| critic_optim.step(c.critic_lr, m, g));
                target_critic.replace_with(|t| polyak_update(t, &**critic, c.tau));
                (per_member, qs.mean_dim(2).mean_dim(1).reshape([e]))
            },
            || {
                let v = value.forward_members(b.obs.clone(), b.goals.clone());
                let advantage = target_q.clone() - v.clone().detach();
                let value_loss = expectile_losses(target_q - v.clone(), c.expectile);
                let mut grads = value_loss.clone().sum().backward();
                let g = GradientsParams::from_module(&mut grads, &**value);
                drop(grads);
                value.replace_with(|m| value_optim.step(c.value_lr, m, g));

                let bc = actor.bc_losses_members(b.obs.clone(), b.goals.clone(), b.actions.clone());
                let actor_loss = awr_actor_losses(advantage.clone(), bc, c.beta, c.exp_adv_max);
                let mut grads = actor_loss.clone().sum().backward();
                let g = GradientsParams::from_module(&mut grads, &**actor);
                drop(grads);
                actor.replace_with(|m| actor_optim.step(actor_lr, m, g));
                let mean = |t: Tensor<2>| t.mean_dim(1).reshape([e]);
                (value_loss, mean(v), mean(advantage), actor_loss)
            },
        );
        self.steps += 1;
        Ok(split_metrics(
            e,
            vec![
                ("value_loss", value_loss),
                ("critic_loss", critic_loss),
                ("actor_loss", actor_loss),
                ("v_mean", v_mean),
                ("q_mean", q_mean),
                ("advantage_mean", advantage_mean),
            ],
        ))
    }

    fn member(&self, e: usize) -> Result<Box<dyn Agent>> {
        member_index(NAME, e, self.seeds.len())?;
        Ok(Box::new(self.member_agent(e)?))
    }
}

impl super::Stacked for BatchedIql {
    type Single = Iql;
    type Config = IqlConfig;

    fn single(
        config: IqlConfig,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Iql> {
        Iql::new(config, dims, norm, device)
    }

    fn single_from_checkpoint(dir: &std::path::Path, device: &Device) -> Result<Iql> {
        Iql::from_checkpoint(dir, device)
    }

    fn stack(members: Vec<Iql>) -> Result<Self> {
        Self::stack(members)
    }
}
