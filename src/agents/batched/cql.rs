//! CQL for E members at once (see `agents::cql` for the paper and the losses, and the module
//! docs of `agents::batched` for the batching).
//!
//! Per member e, on its own batch and with its own noise (the (seed_e, step) stream the single
//! agent draws, in the same order), exactly CQL's step: the entropy temperature α_e, the actor
//! loss through the member's frozen twin, the TD target from its target twin, and the CQL(H)
//! gap over its n random, current-policy and next-policy actions, with α'_e under
//! `lagrange`. Every loss is a per-member mean (per-head gaps summed over the member's two
//! heads), and all networks minimise Σ_e of their members' losses in one backward pass. The
//! twin critics are one 2E-head ensemble (heads 2e and 2e+1 are member e's); log α and log α'
//! hold one value per member.

use super::{Core, Stacked, fields_view, refs, single_ctors, split_metrics, stack_adam};
use crate::agents::cql::{Cql, CqlConfig, CqlTrained, LogScalar, cql_networks, cql_step};
use crate::agents::{Batch, Metrics, Slot, act_rng};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::critic::QEnsemble;
use crate::nn::members::stack;
use crate::nn::policy::GaussianPolicy;
use crate::nn::polyak::target_copy;
use rand::SeedableRng;
use rand::rngs::SmallRng;

pub const NAME: &str = crate::agents::cql::NAME;

/// E CQL agents as one batched model.
pub struct BatchedCql {
    core: Core<CqlConfig>,
    actor: Slot<GaussianPolicy>,
    critic: Slot<QEnsemble>,
    target_critic: Slot<QEnsemble>,
    log_alpha: Slot<LogScalar>,
    log_alpha_prime: Slot<LogScalar>,
    actor_optim: Adam,
    critic_optim: Adam,
    alpha_optim: Adam,
    alpha_prime_optim: Adam,
}

impl Stacked for BatchedCql {
    const NAME: &'static str = NAME;
    type Single = Cql;
    type Config = CqlConfig;
    single_ctors!(Cql, CqlConfig);

    fn stack(members: Vec<Cql>) -> Result<Self> {
        let core = Core::new(NAME, &members, fields_view!())?;
        let (e, t) = (core.members(), &core.train);
        let (actor_t, critic_t) = cql_networks(
            &core.config,
            core.dims,
            e,
            t,
            &mut SmallRng::seed_from_u64(0),
        );
        let target_t = target_copy(&critic_t);
        let actor = stack(actor_t, &refs(&members, |m| &*m.actor));
        let critic = stack(critic_t, &refs(&members, |m| &*m.critic));
        let target_critic = stack(target_t, &refs(&members, |m| &*m.target_critic));
        let scalar = || LogScalar::with_members(e, 0.0, t);
        let log_alpha = stack(scalar(), &refs(&members, |m| &*m.log_alpha));
        let log_alpha_prime = stack(scalar(), &refs(&members, |m| &*m.log_alpha_prime));
        Ok(Self {
            actor_optim: stack_adam(&members, |m| (&m.actor_optim, &*m.actor), &actor, t),
            critic_optim: stack_adam(&members, |m| (&m.critic_optim, &*m.critic), &critic, t),
            alpha_optim: stack_adam(&members, |m| (&m.alpha_optim, &*m.log_alpha), &log_alpha, t),
            alpha_prime_optim: stack_adam(
                &members,
                |m| (&m.alpha_prime_optim, &*m.log_alpha_prime),
                &log_alpha_prime,
                t,
            ),
            actor: Slot::new(actor),
            critic: Slot::new(critic),
            target_critic: Slot::new(target_critic),
            log_alpha: Slot::new(log_alpha),
            log_alpha_prime: Slot::new(log_alpha_prime),
            core,
        })
    }

    fn core(&self) -> &Core<CqlConfig> {
        &self.core
    }

    fn step(&mut self, batches: &[Batch]) -> Result<Vec<Metrics>> {
        let c = &self.core;
        let values = cql_step(
            CqlTrained {
                actor: &mut self.actor,
                critic: &mut self.critic,
                target_critic: &mut self.target_critic,
                log_alpha: &mut self.log_alpha,
                log_alpha_prime: &mut self.log_alpha_prime,
                actor_optim: &mut self.actor_optim,
                critic_optim: &mut self.critic_optim,
                alpha_optim: &mut self.alpha_optim,
                alpha_prime_optim: &mut self.alpha_prime_optim,
            },
            &c.config,
            &c.seeds,
            c.steps,
            c.dims,
            &c.norm,
            &c.inner,
            batches,
        )?;
        self.core.steps += 1;
        Ok(split_metrics(self.core.members(), values))
    }

    fn member_agent(&self, e: usize) -> Result<Cql> {
        let c = &self.core;
        let mut agent = Cql::new(c.member_config(e), c.dims, c.norm.clone(), &c.inner)?;
        c.take(
            e,
            (&*self.actor, &self.actor_optim),
            (&mut agent.actor, &mut agent.actor_optim),
        );
        c.take(
            e,
            (&*self.critic, &self.critic_optim),
            (&mut agent.critic, &mut agent.critic_optim),
        );
        c.take(
            e,
            (&*self.log_alpha, &self.alpha_optim),
            (&mut agent.log_alpha, &mut agent.alpha_optim),
        );
        c.take(
            e,
            (&*self.log_alpha_prime, &self.alpha_prime_optim),
            (&mut agent.log_alpha_prime, &mut agent.alpha_prime_optim),
        );
        c.take_target(e, &*self.target_critic, &mut agent.target_critic);
        agent.steps = c.steps;
        agent.act_rng = act_rng(c.seeds[e], c.steps);
        Ok(agent)
    }
}
