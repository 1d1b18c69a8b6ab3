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

use super::{BatchedAgent, MemberBatch, Stackable, check_stackable, member_index, split_metrics};
use crate::agents::awr::{Awr, AwrConfig, awr_actor_losses, awr_networks, awr_weights};
use crate::agents::{Agent, AgentDims, Batch, Metrics, Slot, act_rng};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::critic::ValueNet;
use crate::nn::members::{member, stack};
use crate::nn::normalizer::InputNormalizer;
use crate::nn::policy::GaussianPolicy;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand::rngs::SmallRng;

pub const NAME: &str = crate::agents::awr::NAME;

/// E AWR agents as one batched model.
pub struct BatchedAwr {
    /// Member 0's config; the members differ only in `seed`.
    config: AwrConfig,
    seeds: Vec<u64>,
    dims: AgentDims,
    norm: InputNormalizer,
    inner: Device,
    train: Device,
    actor: Slot<GaussianPolicy>,
    value: Slot<ValueNet>,
    actor_optim: Adam,
    value_optim: Adam,
    steps: u64,
}

impl BatchedAwr {
    /// Stacks agents that differ only in their seed (and have taken the same number of steps).
    pub fn stack(members: Vec<Awr>) -> Result<Self> {
        check_stackable(
            NAME,
            &members
                .iter()
                .map(|m| Stackable {
                    config: AwrConfig {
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
        let (actor_t, value_t) = awr_networks(
            &first.config,
            first.dims,
            members.len(),
            &train,
            &mut SmallRng::seed_from_u64(0),
        );
        let actor = stack(
            actor_t,
            &members.iter().map(|m| &*m.actor).collect::<Vec<_>>(),
        );
        let value = stack(
            value_t,
            &members.iter().map(|m| &*m.value).collect::<Vec<_>>(),
        );
        let actor_optim = Adam::stack(
            &members
                .iter()
                .map(|m| (&m.actor_optim, &*m.actor))
                .collect::<Vec<_>>(),
            &actor,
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
        Ok(Self {
            seeds: members.iter().map(|m| m.config.seed).collect(),
            config: first.config.clone(),
            dims: first.dims,
            norm: first.norm.clone(),
            inner: first.inner.clone(),
            train,
            actor: Slot::new(actor),
            value: Slot::new(value),
            actor_optim,
            value_optim,
            steps: first.steps,
        })
    }

    /// Member `e` as a standalone AWR agent.
    pub fn member_agent(&self, e: usize) -> Result<Awr> {
        let config = AwrConfig {
            seed: self.seeds[e],
            ..self.config.clone()
        };
        let n = self.seeds.len();
        let t = &self.train;
        let mut agent = Awr::new(config, self.dims, self.norm.clone(), &self.inner)?;
        let actor = member(&*self.actor, (*agent.actor).clone(), e, n);
        let value = member(&*self.value, (*agent.value).clone(), e, n);
        agent.actor_optim = self.actor_optim.member(&*self.actor, &actor, e, n, t);
        agent.value_optim = self.value_optim.member(&*self.value, &value, e, n, t);
        agent.actor = Slot::new(actor);
        agent.value = Slot::new(value);
        agent.steps = self.steps;
        agent.act_rng = act_rng(self.seeds[e], self.steps);
        Ok(agent)
    }
}

impl BatchedAgent for BatchedAwr {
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
        let c = &self.config;
        let returns: Tensor<2> = match b.returns {
            Some(r) => r,
            None => {
                let next_v = self
                    .value
                    .valid()
                    .forward_members(b.next_obs.clone(), b.goals.clone());
                b.rewards.clone() + b.masks.clone() * next_v.mul_scalar(c.discount)
            }
        };
        let v = self.value.forward_members(b.obs.clone(), b.goals.clone());
        let value_loss = (returns.clone() - v.clone())
            .square()
            .mean_dim(1)
            .reshape([e]);
        let advantage = returns.clone() - v.clone().detach();
        let weights = awr_weights(advantage.clone(), c.beta, c.weight_clip);
        let log_probs = self.actor.log_prob_members(b.obs, b.goals, b.actions);
        let actor_loss = awr_actor_losses(weights.clone(), log_probs);

        let mut grads = (value_loss.clone() + actor_loss.clone()).sum().backward();
        let value_grads = GradientsParams::from_module(&mut grads, &*self.value);
        let actor_grads = GradientsParams::from_module(&mut grads, &*self.actor);
        drop(grads);
        let (value_lr, actor_lr) = (c.value_lr, c.actor_lr);
        self.value
            .replace_with(|m| self.value_optim.step(value_lr, m, value_grads));
        self.actor
            .replace_with(|m| self.actor_optim.step(actor_lr, m, actor_grads));
        self.steps += 1;

        let mean = |t: Tensor<2>| t.mean_dim(1).reshape([e]);
        Ok(split_metrics(
            e,
            vec![
                ("value_loss", value_loss),
                ("actor_loss", actor_loss),
                ("v_mean", mean(v)),
                ("return_mean", mean(returns)),
                ("advantage_mean", mean(advantage)),
                ("weight_mean", mean(weights.clone())),
                ("weight_max", weights.max_dim(1).reshape([e])),
            ],
        ))
    }

    fn member(&self, e: usize) -> Result<Box<dyn Agent>> {
        member_index(NAME, e, self.seeds.len())?;
        Ok(Box::new(self.member_agent(e)?))
    }
}

impl super::Stacked for BatchedAwr {
    type Single = Awr;
    type Config = AwrConfig;

    fn single(
        config: AwrConfig,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Awr> {
        Awr::new(config, dims, norm, device)
    }

    fn single_from_checkpoint(dir: &std::path::Path, device: &Device) -> Result<Awr> {
        Awr::from_checkpoint(dir, device)
    }

    fn stack(members: Vec<Awr>) -> Result<Self> {
        Self::stack(members)
    }
}
