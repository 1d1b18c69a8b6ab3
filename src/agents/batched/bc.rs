//! Behaviour cloning for E members at once (see `agents::bc` for the losses, and the module
//! docs of `agents::batched` for the batching).
//!
//! Per member e, on its own batch: L^e = mean_{B, act} (π_e(s) − a)² (`mse`) or
//! L^e = −mean_B log π_e(a|s) (`gaussian_nll`), and the policy minimises Σ_e L^e.

use super::{Core, Stacked, fields_view, refs, single_ctors, split_metrics, stack_adam};
use crate::agents::bc::{Bc, BcConfig, BcPolicy, bc_policy, bc_step};
use crate::agents::{Batch, Metrics, Slot, act_rng};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::members::stack;
use rand::SeedableRng;
use rand::rngs::SmallRng;

pub const NAME: &str = crate::agents::bc::NAME;

/// E BC agents as one batched model.
pub struct BatchedBc {
    core: Core<BcConfig>,
    policy: Slot<BcPolicy>,
    optim: Adam,
}

impl Stacked for BatchedBc {
    const NAME: &'static str = NAME;
    type Single = Bc;
    type Config = BcConfig;
    single_ctors!(Bc, BcConfig);

    fn stack(members: Vec<Bc>) -> Result<Self> {
        let core = Core::new(NAME, &members, fields_view!())?;
        let (e, t) = (core.members(), &core.train);
        let template = bc_policy(
            &core.config,
            core.dims,
            e,
            t,
            &mut SmallRng::seed_from_u64(0),
        );
        let policy = stack(template, &refs(&members, |m| &*m.policy));
        let optim = stack_adam(&members, |m| (&m.optim, &*m.policy), &policy, t);
        Ok(Self {
            core,
            policy: Slot::new(policy),
            optim,
        })
    }

    fn core(&self) -> &Core<BcConfig> {
        &self.core
    }

    fn step(&mut self, batches: &[Batch]) -> Result<Vec<Metrics>> {
        let c = &self.core;
        let values = bc_step(
            (&mut self.policy, &mut self.optim),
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

    fn member_agent(&self, e: usize) -> Result<Bc> {
        let c = &self.core;
        let mut agent = Bc::new(c.member_config(e), c.dims, c.norm.clone(), &c.inner)?;
        c.take(
            e,
            (&*self.policy, &self.optim),
            (&mut agent.policy, &mut agent.optim),
        );
        agent.steps = c.steps;
        agent.act_rng = act_rng(c.seeds[e], c.steps);
        Ok(agent)
    }
}
