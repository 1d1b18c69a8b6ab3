//! AWR (and bootstrap-AWR) for E members at once (see `agents::awr` for the paper and the
//! losses, and the module docs of `agents::batched` for the batching).
//!
//! Per member e, on its own batch and its own returns R_e (each member's
//! [`Agent::dataset_returns`]: the same Monte Carlo returns for every member, or bootstrapped
//! from that member's own V), exactly AWR's step:
//!
//! - value: L_V^e = mean_B (R_e − V_e(s))²
//! - actor: L_π^e = −mean_B w_e · log π_e(a|s),  w_e = min(exp((R_e − V_e(s)) / β), w_max)
//!
//! and both networks minimise Σ_e (L_V^e + L_π^e) in one backward pass. Batches without
//! returns take the one-step target R = r + γ·m·V_e(s') as the single agent does.
//!
//! [`Agent::dataset_returns`]: crate::agents::Agent::dataset_returns

use super::{Core, Stacked, fields_view, refs, single_ctors, split_metrics, stack_adam};
use crate::agents::awr::{Awr, AwrConfig, AwrTrained, awr_networks, awr_step};
use crate::agents::{Batch, Metrics, Slot, act_rng};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::critic::ValueNet;
use crate::nn::members::stack;
use crate::nn::policy::GaussianPolicy;
use rand::SeedableRng;
use rand::rngs::SmallRng;

pub const NAME: &str = crate::agents::awr::NAME;

/// E AWR agents as one batched model.
pub struct BatchedAwr {
    core: Core<AwrConfig>,
    actor: Slot<GaussianPolicy>,
    value: Slot<ValueNet>,
    actor_optim: Adam,
    value_optim: Adam,
}

impl Stacked for BatchedAwr {
    const NAME: &'static str = NAME;
    type Single = Awr;
    type Config = AwrConfig;
    single_ctors!(Awr, AwrConfig);

    fn stack(members: Vec<Awr>) -> Result<Self> {
        let core = Core::new(NAME, &members, fields_view!())?;
        let (e, t) = (core.members(), &core.train);
        let (actor_t, value_t) = awr_networks(
            &core.config,
            core.dims,
            e,
            t,
            &mut SmallRng::seed_from_u64(0),
        );
        let actor = stack(actor_t, &refs(&members, |m| &*m.actor));
        let value = stack(value_t, &refs(&members, |m| &*m.value));
        Ok(Self {
            actor_optim: stack_adam(&members, |m| (&m.actor_optim, &*m.actor), &actor, t),
            value_optim: stack_adam(&members, |m| (&m.value_optim, &*m.value), &value, t),
            actor: Slot::new(actor),
            value: Slot::new(value),
            core,
        })
    }

    fn core(&self) -> &Core<AwrConfig> {
        &self.core
    }

    fn step(&mut self, batches: &[Batch]) -> Result<Vec<Metrics>> {
        let c = &self.core;
        let values = awr_step(
            AwrTrained {
                actor: &mut self.actor,
                value: &mut self.value,
                actor_optim: &mut self.actor_optim,
                value_optim: &mut self.value_optim,
            },
            c.members(),
            &c.config,
            c.dims,
            &c.norm,
            &c.inner,
            batches,
        )?;
        self.core.steps += 1;
        Ok(split_metrics(self.core.members(), values))
    }

    fn member_agent(&self, e: usize) -> Result<Awr> {
        let c = &self.core;
        let mut agent = Awr::new(c.member_config(e), c.dims, c.norm.clone(), &c.inner)?;
        c.take(
            e,
            (&*self.actor, &self.actor_optim),
            (&mut agent.actor, &mut agent.actor_optim),
        );
        c.take(
            e,
            (&*self.value, &self.value_optim),
            (&mut agent.value, &mut agent.value_optim),
        );
        agent.steps = c.steps;
        agent.act_rng = act_rng(c.seeds[e], c.steps);
        Ok(agent)
    }
}
