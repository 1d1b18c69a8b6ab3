//! Behaviour cloning for E members at once (see `agents::bc` for the losses, and the module
//! docs of `agents::batched` for the batching).
//!
//! Per member e, on its own batch: L^e = mean_{B, act} (π_e(s) − a)² (`mse`) or
//! L^e = −mean_B log π_e(a|s) (`gaussian_nll`), and the policy minimises Σ_e L^e.

use super::{BatchedAgent, MemberBatch, Stackable, check_stackable, member_index, split_metrics};
use crate::agents::bc::{Bc, BcConfig, BcPolicy, bc_policy};
use crate::agents::{Agent, AgentDims, Batch, Metrics, Slot, act_rng};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::members::{member, stack};
use crate::nn::normalizer::InputNormalizer;
use burn::optim::GradientsParams;
use burn::tensor::Device;
use rand::SeedableRng;
use rand::rngs::SmallRng;

pub const NAME: &str = crate::agents::bc::NAME;

/// E BC agents as one batched model.
pub struct BatchedBc {
    /// Member 0's config; the members differ only in `seed`.
    config: BcConfig,
    seeds: Vec<u64>,
    dims: AgentDims,
    norm: InputNormalizer,
    inner: Device,
    train: Device,
    policy: Slot<BcPolicy>,
    optim: Adam,
    steps: u64,
}

impl BatchedBc {
    /// Stacks agents that differ only in their seed (and have taken the same number of steps).
    pub fn stack(members: Vec<Bc>) -> Result<Self> {
        check_stackable(
            NAME,
            &members
                .iter()
                .map(|m| Stackable {
                    config: BcConfig {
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
        let train = first.train.clone();
        let template = bc_policy(
            &first.config,
            first.dims,
            members.len(),
            &train,
            &mut SmallRng::seed_from_u64(0),
        );
        let policy = stack(
            template,
            &members.iter().map(|m| &*m.policy).collect::<Vec<_>>(),
        );
        let optim = Adam::stack(
            &members
                .iter()
                .map(|m| (&m.optim, &*m.policy))
                .collect::<Vec<_>>(),
            &policy,
            &train,
        );
        Ok(Self {
            seeds: members.iter().map(|m| m.config.seed).collect(),
            config: first.config.clone(),
            dims: first.dims,
            norm: first.norm.clone(),
            inner: first.inner.clone(),
            train,
            policy: Slot::new(policy),
            optim,
            steps: first.steps,
        })
    }

    /// Member `e` as a standalone BC agent.
    pub fn member_agent(&self, e: usize) -> Result<Bc> {
        let config = BcConfig {
            seed: self.seeds[e],
            ..self.config.clone()
        };
        let n = self.seeds.len();
        let mut agent = Bc::new(config, self.dims, self.norm.clone(), &self.inner)?;
        let policy = member(&*self.policy, (*agent.policy).clone(), e, n);
        agent.optim = self.optim.member(&*self.policy, &policy, e, n, &self.train);
        agent.policy = Slot::new(policy);
        agent.steps = self.steps;
        agent.act_rng = act_rng(self.seeds[e], self.steps);
        Ok(agent)
    }
}

impl BatchedAgent for BatchedBc {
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
        let losses = self.policy.losses_members(b.obs, b.goals, b.actions);
        let mut grads = losses.clone().sum().backward();
        let g = GradientsParams::from_module(&mut grads, &*self.policy);
        drop(grads);
        let lr = self.config.lr;
        self.policy.replace_with(|m| self.optim.step(lr, m, g));
        self.steps += 1;
        Ok(split_metrics(e, vec![("bc_loss", losses)]))
    }

    fn member(&self, e: usize) -> Result<Box<dyn Agent>> {
        member_index(NAME, e, self.seeds.len())?;
        Ok(Box::new(self.member_agent(e)?))
    }
}

impl super::Stacked for BatchedBc {
    type Single = Bc;
    type Config = BcConfig;

    fn single(
        config: BcConfig,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Bc> {
        Bc::new(config, dims, norm, device)
    }

    fn single_from_checkpoint(dir: &std::path::Path, device: &Device) -> Result<Bc> {
        Bc::from_checkpoint(dir, device)
    }

    fn stack(members: Vec<Bc>) -> Result<Self> {
        Self::stack(members)
    }
}
