//! TD3+BC for E members at once (see `agents::td3_bc` for the paper and the losses, and the
//! module docs of `agents::batched` for the batching).
//!
//! Per member e, on its own batch and with its own target-policy noise (the stream of
//! (seed_e, step), as the single agent draws it), exactly TD3+BC's step:
//!
//! - critic: L_Q^e = Σ_{i=1,2} mean_B (Q_{e,i}(s, a) − y_e)²,
//!   y_e = r + γ·m·min_i Q'_{e,i}(s', clip(π'_e(s') + ε_e, −1, 1))
//! - actor (every `policy_freq` steps): L_π^e = −λ_e·mean_B Q_{e,1}(s, π_e(s)) +
//!   mean (π_e(s) − a)², λ_e = α / mean_B |Q_{e,1}(s, π_e(s))| (a constant)
//!
//! and each network minimises Σ_e L^e. The twin critics are one 2E-head ensemble (heads 2e
//! and 2e+1 are member e's); the actor loss runs every head with frozen weights and keeps
//! each member's first.

use super::{
    BatchedAgent, MemberBatch, Stackable, check_stackable, member_index, refs, split_metrics,
};
use crate::agents::td3::{Td3Core, td3_networks};
use crate::agents::td3_bc::{Td3Bc, Td3BcConfig};
use crate::agents::{
    Agent, AgentDims, Batch, Metrics, Slot, act_rng, branches, ensemble_mse_groups, normal_noise,
    update_rng,
};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::critic::QEnsemble;
use crate::nn::members::{member, stack};
use crate::nn::mlp::Params;
use crate::nn::mse_members;
use crate::nn::normalizer::InputNormalizer;
use crate::nn::policy::DeterministicPolicy;
use crate::nn::polyak::{polyak_update, target_copy};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand::rngs::SmallRng;

pub const NAME: &str = crate::agents::td3_bc::NAME;

/// E TD3+BC agents as one batched model.
pub struct BatchedTd3Bc {
    /// Member 0's config; the members differ only in `seed`.
    config: Td3BcConfig,
    seeds: Vec<u64>,
    dims: AgentDims,
    norm: InputNormalizer,
    inner: Device,
    train: Device,
    actor: Slot<DeterministicPolicy>,
    target_actor: Slot<DeterministicPolicy>,
    critic: Slot<QEnsemble>,
    target_critic: Slot<QEnsemble>,
    actor_optim: Adam,
    critic_optim: Adam,
    steps: u64,
}

impl BatchedTd3Bc {
    /// Stacks agents that differ only in their seed (and have taken the same number of steps).
    pub fn stack(members: Vec<Td3Bc>) -> Result<Self> {
        check_stackable(
            NAME,
            &members
                .iter()
                .map(|m| Stackable {
                    config: Td3BcConfig {
                        seed: 0,
                        ..m.config.clone()
                    },
                    seed: m.config.seed,
                    steps: m.core.steps,
                    dims: m.core.dims,
                    norm: &m.core.norm,
                })
                .collect::<Vec<_>>(),
        )?;
        let first = &members[0];
        let (config, e) = (first.config.clone(), members.len());
        let c = &first.core;
        let (actor_t, critic_t) = td3_networks(
            c.dims,
            &config.actor,
            &config.critic,
            e,
            &c.train,
            &mut SmallRng::seed_from_u64(0),
        );
        let (target_actor_t, target_critic_t) = (target_copy(&actor_t), target_copy(&critic_t));
        let actor = stack(actor_t, &refs(&members, |m| &*m.core.actor));
        let critic = stack(critic_t, &refs(&members, |m| &*m.core.critic));
        let target_actor = stack(target_actor_t, &refs(&members, |m| &*m.core.target_actor));
        let target_critic = stack(target_critic_t, &refs(&members, |m| &*m.core.target_critic));
        let actor_optim = Adam::stack(
            &members
                .iter()
                .map(|m| (&m.core.actor_optim, &*m.core.actor))
                .collect::<Vec<_>>(),
            &actor,
            &c.train,
        );
        let critic_optim = Adam::stack(
            &members
                .iter()
                .map(|m| (&m.core.critic_optim, &*m.core.critic))
                .collect::<Vec<_>>(),
            &critic,
            &c.train,
        );
        Ok(Self {
            seeds: members.iter().map(|m| m.config.seed).collect(),
            dims: c.dims,
            norm: c.norm.clone(),
            inner: c.inner.clone(),
            train: c.train.clone(),
            steps: c.steps,
            config,
            actor: Slot::new(actor),
            target_actor: Slot::new(target_actor),
            critic: Slot::new(critic),
            target_critic: Slot::new(target_critic),
            actor_optim,
            critic_optim,
        })
    }

    /// Member `e` as a standalone TD3+BC agent.
    pub fn member_agent(&self, e: usize) -> Result<Td3Bc> {
        let n = self.seeds.len();
        let config = Td3BcConfig {
            seed: self.seeds[e],
            ..self.config.clone()
        };
        let mut rng = SmallRng::seed_from_u64(config.seed);
        let (actor_t, critic_t) = td3_networks(
            self.dims,
            &config.actor,
            &config.critic,
            1,
            &self.train,
            &mut rng,
        );
        let (target_actor_t, target_critic_t) = (target_copy(&actor_t), target_copy(&critic_t));
        let actor = member(&*self.actor, actor_t, e, n);
        let critic = member(&*self.critic, critic_t, e, n);
        let target_actor = member(&*self.target_actor, target_actor_t, e, n);
        let target_critic = member(&*self.target_critic, target_critic_t, e, n);
        let t = &self.train;
        let core = Td3Core {
            actor_optim: self.actor_optim.member(&*self.actor, &actor, e, n, t),
            critic_optim: self.critic_optim.member(&*self.critic, &critic, e, n, t),
            dims: self.dims,
            norm: self.norm.clone(),
            inner: self.inner.clone(),
            train: self.train.clone(),
            actor: Slot::new(actor),
            target_actor: Slot::new(target_actor),
            critic: Slot::new(critic),
            target_critic: Slot::new(target_critic),
            steps: self.steps,
            seed: config.seed,
            act_rng: act_rng(config.seed, self.steps),
        };
        Ok(Td3Bc { config, core })
    }
}

impl BatchedAgent for BatchedTd3Bc {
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
        let (rows, act_dim) = (batches[0].batch_size, self.dims.act_dim);
        let h = self.config.hyper();
        // Each member's target-policy noise from its own (seed, step) stream, as alone.
        let noise: Vec<f32> = self
            .seeds
            .iter()
            .flat_map(|&seed| {
                let mut rng = update_rng(seed, self.steps);
                normal_noise(
                    &mut rng,
                    rows,
                    act_dim,
                    h.policy_noise as f32,
                    Some(h.noise_clip as f32),
                )
            })
            .collect();
        let noise = Tensor::<3>::from_data(TensorData::new(noise, [e, rows, act_dim]), &self.inner);
        self.steps += 1;
        let actor_turn = self.steps % h.policy_freq == 0;

        let (actor, actor_optim, target_actor) = (
            &mut self.actor,
            &mut self.actor_optim,
            &mut self.target_actor,
        );
        let (critic, critic_optim, target_critic) = (
            &mut self.critic,
            &mut self.critic_optim,
            &mut self.target_critic,
        );
        let b = &b;
        // As in `Td3Core::update`: the critic step (target y beside the online Q forward),
        // with π(s) for the actor step alongside.
        let ((critic_loss, q_mean), pi) = branches(
            &self.inner,
            || {
                let (y, qs) = branches(
                    &self.inner,
                    || {
                        let next = (target_actor
                            .forward_members(b.next_obs.clone(), b.goals.clone())
                            + noise)
                            .clamp(-1.0, 1.0);
                        let target_q = target_critic
                            .forward_groups(b.next_obs.clone(), b.goals.clone(), next)
                            .min_dim(1)
                            .reshape([e, rows]);
                        b.rewards.clone() + b.masks.clone() * target_q.mul_scalar(h.discount)
                    },
                    || critic.forward_groups(b.obs.clone(), b.goals.clone(), b.actions.clone()),
                );
                // Per member: Σ_i mean_B (Q_i − y)² (TD3 sums its twin's losses).
                let per_member = ensemble_mse_groups(qs.clone(), y);
                let mut grads = per_member.clone().sum().backward();
                let g = GradientsParams::from_module(&mut grads, &**critic);
                drop(grads);
                critic.replace_with(|m| critic_optim.step(h.critic_lr, m, g));
                (per_member, qs.mean_dim(2).mean_dim(1).reshape([e]))
            },
            || actor_turn.then(|| actor.forward_members(b.obs.clone(), b.goals.clone())),
        );
        let mut values = vec![("critic_loss", critic_loss), ("q_mean", q_mean)];
        if let Some(pi) = pi {
            let critic = &**critic;
            let alpha = self.config.alpha;
            let ((), (actor_loss, bc_mse, pi_q_mean)) = branches(
                &self.inner,
                || target_critic.replace_with(|t| polyak_update(t, critic, h.tau)),
                || {
                    // Q_{e,1}(s, π_e(s)) through frozen weights: the first head of each pair.
                    let q1 = critic
                        .forward_groups_with(
                            b.obs.clone(),
                            b.goals.clone(),
                            pi.clone(),
                            Params::Frozen,
                        )
                        .narrow(1, 0, 1)
                        .reshape([e, rows]);
                    let lambda = q1
                        .clone()
                        .abs()
                        .mean_dim(1)
                        .detach()
                        .recip()
                        .mul_scalar(alpha);
                    let bc = mse_members(pi, b.actions.clone());
                    let q_mean = q1.mean_dim(1).reshape([e]);
                    let loss = bc.clone() - q_mean.clone() * lambda.reshape([e]);
                    let mut grads = loss.clone().sum().backward();
                    let g = GradientsParams::from_module(&mut grads, &**actor);
                    drop(grads);
                    actor.replace_with(|m| actor_optim.step(h.actor_lr, m, g));
                    target_actor.replace_with(|t| polyak_update(t, &**actor, h.tau));
                    (loss, bc, q_mean)
                },
            );
            values.extend([
                ("actor_loss", actor_loss),
                ("bc_mse", bc_mse),
                ("pi_q_mean", pi_q_mean),
            ]);
        }
        Ok(split_metrics(e, values))
    }

    fn member(&self, e: usize) -> Result<Box<dyn Agent>> {
        member_index(NAME, e, self.seeds.len())?;
        Ok(Box::new(self.member_agent(e)?))
    }
}

impl super::Stacked for BatchedTd3Bc {
    type Single = Td3Bc;
    type Config = Td3BcConfig;

    fn single(
        config: Td3BcConfig,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Td3Bc> {
        Td3Bc::new(config, dims, norm, device)
    }

    fn single_from_checkpoint(dir: &std::path::Path, device: &Device) -> Result<Td3Bc> {
        Td3Bc::from_checkpoint(dir, device)
    }

    fn stack(members: Vec<Td3Bc>) -> Result<Self> {
        Self::stack(members)
    }
}
