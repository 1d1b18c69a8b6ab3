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

use super::{
    Core, MemberBatch, Stacked, fields_view, refs, single_ctors, split_metrics, stack_adam,
};
use crate::agents::iql::{
    Iql, IqlActor, IqlConfig, awr_actor_losses, expectile_losses, iql_networks,
};
use crate::agents::{Batch, Metrics, Slot, act_rng, branches};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::critic::{QEnsemble, ValueNet};
use crate::nn::members::stack;
use crate::nn::polyak::{polyak_update, target_copy};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use rand::SeedableRng;
use rand::rngs::SmallRng;

pub const NAME: &str = crate::agents::iql::NAME;

/// E IQL agents as one batched model.
pub struct BatchedIql {
    core: Core<IqlConfig>,
    actor: Slot<IqlActor>,
    critic: Slot<QEnsemble>,
    target_critic: Slot<QEnsemble>,
    value: Slot<ValueNet>,
    actor_optim: Adam,
    critic_optim: Adam,
    value_optim: Adam,
}

impl BatchedIql {
    /// Stacks agents that differ only in their seed (and have taken the same number of steps).
    pub fn stack(members: Vec<Iql>) -> Result<Self> {
        <Self as Stacked>::stack(members)
    }
}

impl Stacked for BatchedIql {
    const NAME: &'static str = NAME;
    type Single = Iql;
    type Config = IqlConfig;
    single_ctors!(Iql, IqlConfig);

    fn stack(members: Vec<Iql>) -> Result<Self> {
        let core = Core::new(NAME, &members, fields_view!())?;
        let (e, t) = (core.members(), &core.train);
        let (critic_t, value_t, actor_t) = iql_networks(
            &core.config,
            core.dims,
            e,
            t,
            &mut SmallRng::seed_from_u64(0),
        );
        let target_t = target_copy(&critic_t);
        let critic = stack(critic_t, &refs(&members, |m| &*m.critic));
        let target_critic = stack(target_t, &refs(&members, |m| &*m.target_critic));
        let value = stack(value_t, &refs(&members, |m| &*m.value));
        let actor = stack(actor_t, &refs(&members, |m| &*m.actor));
        Ok(Self {
            critic_optim: stack_adam(&members, |m| (&m.critic_optim, &*m.critic), &critic, t),
            value_optim: stack_adam(&members, |m| (&m.value_optim, &*m.value), &value, t),
            actor_optim: stack_adam(&members, |m| (&m.actor_optim, &*m.actor), &actor, t),
            actor: Slot::new(actor),
            critic: Slot::new(critic),
            target_critic: Slot::new(target_critic),
            value: Slot::new(value),
            core,
        })
    }

    fn core(&self) -> &Core<IqlConfig> {
        &self.core
    }

    fn step(&mut self, batches: &[Batch]) -> Result<Vec<Metrics>> {
        let core = &self.core;
        let e = core.members();
        let b = MemberBatch::upload(NAME, batches, core.dims, e, &core.norm, &core.inner)?;
        let rows = batches[0].batch_size;
        let c = &core.config;

        // Constants: target Q̂(s, a) (min over each member's twin) and V(s').
        let (target_q, next_v) = branches(
            &core.inner,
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
        let actor_lr = c.actor_lr_at(core.steps);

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
            &core.inner,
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
        self.core.steps += 1;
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

    /// Each member's twin is two consecutive heads of the 2E-head critic: chunk e of E.
    fn member_agent(&self, e: usize) -> Result<Iql> {
        let c = &self.core;
        let mut agent = Iql::new(c.member_config(e), c.dims, c.norm.clone(), &c.inner)?;
        c.take(
            e,
            (&*self.critic, &self.critic_optim),
            (&mut agent.critic, &mut agent.critic_optim),
        );
        c.take(
            e,
            (&*self.value, &self.value_optim),
            (&mut agent.value, &mut agent.value_optim),
        );
        c.take(
            e,
            (&*self.actor, &self.actor_optim),
            (&mut agent.actor, &mut agent.actor_optim),
        );
        c.take_target(e, &*self.target_critic, &mut agent.target_critic);
        agent.steps = c.steps;
        agent.act_rng = act_rng(c.seeds[e], c.steps);
        Ok(agent)
    }
}
