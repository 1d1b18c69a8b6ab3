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
//! and 2e+1 are member e's); the actor loss runs each member's first head with frozen
//! weights.

use super::{
    Core, MemberBatch, MemberView, Stacked, refs, single_ctors, split_metrics, stack_adam,
};
use crate::agents::td3::td3_networks;
use crate::agents::td3_bc::{Td3Bc, Td3BcConfig};
use crate::agents::{
    Batch, Metrics, Slot, act_rng, branches, ensemble_mse_groups, normal_noise, update_rng,
};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::critic::QEnsemble;
use crate::nn::members::stack;
use crate::nn::mse_members;
use crate::nn::policy::DeterministicPolicy;
use crate::nn::polyak::{polyak_update, target_copy};
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use rand::SeedableRng;
use rand::rngs::SmallRng;

pub const NAME: &str = crate::agents::td3_bc::NAME;

/// E TD3+BC agents as one batched model.
pub struct BatchedTd3Bc {
    core: Core<Td3BcConfig>,
    actor: Slot<DeterministicPolicy>,
    target_actor: Slot<DeterministicPolicy>,
    critic: Slot<QEnsemble>,
    target_critic: Slot<QEnsemble>,
    actor_optim: Adam,
    critic_optim: Adam,
}

impl Stacked for BatchedTd3Bc {
    const NAME: &'static str = NAME;
    type Single = Td3Bc;
    type Config = Td3BcConfig;
    single_ctors!(Td3Bc, Td3BcConfig);

    fn stack(members: Vec<Td3Bc>) -> Result<Self> {
        let core = Core::new(NAME, &members, |m| MemberView {
            config: &m.config,
            steps: m.core.steps,
            dims: m.core.dims,
            norm: &m.core.norm,
            inner: &m.core.inner,
            train: &m.core.train,
        })?;
        let (e, t, c) = (core.members(), &core.train, &core.config);
        let (actor_t, critic_t) = td3_networks(
            core.dims,
            &c.actor,
            &c.critic,
            e,
            t,
            &mut SmallRng::seed_from_u64(0),
        );
        let (target_actor_t, target_critic_t) = (target_copy(&actor_t), target_copy(&critic_t));
        let actor = stack(actor_t, &refs(&members, |m| &*m.core.actor));
        let critic = stack(critic_t, &refs(&members, |m| &*m.core.critic));
        let target_actor = stack(target_actor_t, &refs(&members, |m| &*m.core.target_actor));
        let target_critic = stack(target_critic_t, &refs(&members, |m| &*m.core.target_critic));
        Ok(Self {
            actor_optim: stack_adam(
                &members,
                |m| (&m.core.actor_optim, &*m.core.actor),
                &actor,
                t,
            ),
            critic_optim: stack_adam(
                &members,
                |m| (&m.core.critic_optim, &*m.core.critic),
                &critic,
                t,
            ),
            actor: Slot::new(actor),
            target_actor: Slot::new(target_actor),
            critic: Slot::new(critic),
            target_critic: Slot::new(target_critic),
            core,
        })
    }

    fn core(&self) -> &Core<Td3BcConfig> {
        &self.core
    }

    fn step(&mut self, batches: &[Batch]) -> Result<Vec<Metrics>> {
        let e = self.core.members();
        let b = MemberBatch::upload(
            NAME,
            batches,
            self.core.dims,
            e,
            &self.core.norm,
            &self.core.inner,
        )?;
        let (rows, act_dim) = (batches[0].batch_size, self.core.dims.act_dim);
        let h = self.core.config.hyper();
        // Each member's target-policy noise from its own (seed, step) stream, as alone.
        let noise: Vec<f32> = self
            .core
            .seeds
            .iter()
            .flat_map(|&seed| {
                let mut rng = update_rng(seed, self.core.steps);
                normal_noise(
                    &mut rng,
                    rows,
                    act_dim,
                    h.policy_noise as f32,
                    Some(h.noise_clip as f32),
                )
            })
            .collect();
        let noise =
            Tensor::<3>::from_data(TensorData::new(noise, [e, rows, act_dim]), &self.core.inner);
        self.core.steps += 1;
        let actor_turn = self.core.steps % h.policy_freq == 0;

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
            &self.core.inner,
            || {
                let (y, qs) = branches(
                    &self.core.inner,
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
            let alpha = self.core.config.alpha;
            let ((), (actor_loss, bc_mse, pi_q_mean)) = branches(
                &self.core.inner,
                || target_critic.replace_with(|t| polyak_update(t, critic, h.tau)),
                || {
                    // Q_{e,1}(s, π_e(s)) through frozen weights: the first head of each pair
                    // only (the second would be computed and thrown away).
                    let q1 = critic.first_heads_frozen(b.obs.clone(), b.goals.clone(), pi.clone());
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

    fn member_agent(&self, e: usize) -> Result<Td3Bc> {
        let c = &self.core;
        let mut agent = Td3Bc::new(c.member_config(e), c.dims, c.norm.clone(), &c.inner)?;
        let a = &mut agent.core;
        c.take(
            e,
            (&*self.actor, &self.actor_optim),
            (&mut a.actor, &mut a.actor_optim),
        );
        c.take(
            e,
            (&*self.critic, &self.critic_optim),
            (&mut a.critic, &mut a.critic_optim),
        );
        c.take_target(e, &*self.target_actor, &mut a.target_actor);
        c.take_target(e, &*self.target_critic, &mut a.target_critic);
        a.steps = c.steps;
        a.act_rng = act_rng(c.seeds[e], c.steps);
        Ok(agent)
    }
}
