//! BCQ for E members at once (see `agents::bcq` for the paper and the losses, and the module
//! docs of `agents::batched` for the batching).
//!
//! Per member e, on its own batch and with its own latents (the (seed_e, step) stream the
//! single agent draws, in the same order), exactly BCQ's step: the VAE and critic losses in
//! one backward pass, then the perturbation network against the updated critic and VAE.
//! Every loss is a per-member mean and each network minimises Σ_e of its members' losses. The
//! twin critics are one 2E-head ensemble (heads 2e and 2e+1 are member e's); the VAE and the
//! perturbation network E-member ones.

use super::{Core, Stacked, fields_view, refs, single_ctors, split_metrics, stack_adam};
use crate::agents::bcq::{Bcq, BcqConfig, BcqTrained, Perturbation, bcq_networks, bcq_step};
use crate::agents::{Batch, Metrics, Slot, act_rng};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::critic::QEnsemble;
use crate::nn::members::stack;
use crate::nn::polyak::target_copy;
use crate::nn::vae::ConditionalVae;
use rand::SeedableRng;
use rand::rngs::SmallRng;

pub const NAME: &str = crate::agents::bcq::NAME;

/// E BCQ agents as one batched model.
pub struct BatchedBcq {
    core: Core<BcqConfig>,
    actor: Slot<Perturbation>,
    target_actor: Slot<Perturbation>,
    critic: Slot<QEnsemble>,
    target_critic: Slot<QEnsemble>,
    vae: Slot<ConditionalVae>,
    actor_optim: Adam,
    critic_optim: Adam,
    vae_optim: Adam,
}

impl Stacked for BatchedBcq {
    const NAME: &'static str = NAME;
    type Single = Bcq;
    type Config = BcqConfig;
    single_ctors!(Bcq, BcqConfig);

    fn stack(members: Vec<Bcq>) -> Result<Self> {
        let core = Core::new(NAME, &members, fields_view!())?;
        let (e, t) = (core.members(), &core.train);
        let (actor_t, critic_t, vae_t) = bcq_networks(
            &core.config,
            core.dims,
            e,
            t,
            &mut SmallRng::seed_from_u64(0),
        );
        let (target_actor_t, target_critic_t) = (target_copy(&actor_t), target_copy(&critic_t));
        let actor = stack(actor_t, &refs(&members, |m| &*m.actor));
        let target_actor = stack(target_actor_t, &refs(&members, |m| &*m.target_actor));
        let critic = stack(critic_t, &refs(&members, |m| &*m.critic));
        let target_critic = stack(target_critic_t, &refs(&members, |m| &*m.target_critic));
        let vae = stack(vae_t, &refs(&members, |m| &*m.vae));
        Ok(Self {
            actor_optim: stack_adam(&members, |m| (&m.actor_optim, &*m.actor), &actor, t),
            critic_optim: stack_adam(&members, |m| (&m.critic_optim, &*m.critic), &critic, t),
            vae_optim: stack_adam(&members, |m| (&m.vae_optim, &*m.vae), &vae, t),
            actor: Slot::new(actor),
            target_actor: Slot::new(target_actor),
            critic: Slot::new(critic),
            target_critic: Slot::new(target_critic),
            vae: Slot::new(vae),
            core,
        })
    }

    fn core(&self) -> &Core<BcqConfig> {
        &self.core
    }

    fn step(&mut self, batches: &[Batch]) -> Result<Vec<Metrics>> {
        let c = &self.core;
        let values = bcq_step(
            BcqTrained {
                actor: &mut self.actor,
                target_actor: &mut self.target_actor,
                critic: &mut self.critic,
                target_critic: &mut self.target_critic,
                vae: &mut self.vae,
                actor_optim: &mut self.actor_optim,
                critic_optim: &mut self.critic_optim,
                vae_optim: &mut self.vae_optim,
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

    fn member_agent(&self, e: usize) -> Result<Bcq> {
        let c = &self.core;
        let mut agent = Bcq::new(c.member_config(e), c.dims, c.norm.clone(), &c.inner)?;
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
            (&*self.vae, &self.vae_optim),
            (&mut agent.vae, &mut agent.vae_optim),
        );
        c.take_target(e, &*self.target_actor, &mut agent.target_actor);
        c.take_target(e, &*self.target_critic, &mut agent.target_critic);
        agent.steps = c.steps;
        agent.act_rng = act_rng(c.seeds[e], c.steps);
        Ok(agent)
    }
}
