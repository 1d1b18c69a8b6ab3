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

use super::{Core, Stacked, fields_view, refs, single_ctors, split_metrics, stack_adam};
use crate::agents::iql::{Iql, IqlActor, IqlConfig, IqlTrained, iql_networks, iql_step};
use crate::agents::{Batch, Metrics, Slot, act_rng};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::critic::{QEnsemble, ValueNet};
use crate::nn::members::stack;
use crate::nn::polyak::target_copy;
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
        let c = &self.core;
        let values = iql_step(
            IqlTrained {
                actor: &mut self.actor,
                critic: &mut self.critic,
                target_critic: &mut self.target_critic,
                value: &mut self.value,
                actor_optim: &mut self.actor_optim,
                critic_optim: &mut self.critic_optim,
                value_optim: &mut self.value_optim,
            },
            c.members(),
            &c.config,
            c.steps,
            c.dims,
            &c.norm,
            &c.inner,
            batches,
        )?;
        self.core.steps += 1;
        Ok(split_metrics(self.core.members(), values))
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
