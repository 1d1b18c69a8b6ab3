//! BCQ for E members at once (see `agents::bcq` for the paper and the losses, and the module
//! docs of `agents::batched` for the batching).
//!
//! Per member e, on its own batch and with its own latents (the (seed_e, step) stream the
//! single agent draws, in the same order), exactly BCQ's step: the VAE and critic losses in
//! one backward pass, then the perturbation network against the updated critic and VAE.
//! Every loss is a per-member mean and each network minimises Σ_e of its members' losses. The
//! twin critics are one 2E-head ensemble (heads 2e and 2e+1 are member e's); the VAE and the
//! perturbation network E-member ones.

use super::{
    BatchedAgent, MemberBatch, Stackable, check_stackable, member_index, refs, split_metrics,
    stack_adam,
};
use crate::agents::bcq::{
    Bcq, BcqConfig, Perturbation, bcq_networks, repeat_rows_members, soft_clipped_q_groups,
};
use crate::agents::{
    Agent, AgentDims, Batch, Metrics, Slot, act_rng, ensemble_mse_groups, normal_noise, update_rng,
};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::critic::QEnsemble;
use crate::nn::members::{member, stack};
use crate::nn::mlp::Params;
use crate::nn::mse_members;
use crate::nn::normalizer::InputNormalizer;
use crate::nn::polyak::{polyak_update, target_copy};
use crate::nn::vae::{ConditionalVae, vae_kl_members, vae_loss_members};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand::rngs::SmallRng;

pub const NAME: &str = crate::agents::bcq::NAME;

/// E BCQ agents as one batched model.
pub struct BatchedBcq {
    /// Member 0's config; the members differ only in `seed`.
    config: BcqConfig,
    seeds: Vec<u64>,
    dims: AgentDims,
    latent_dim: usize,
    norm: InputNormalizer,
    inner: Device,
    train: Device,
    actor: Slot<Perturbation>,
    target_actor: Slot<Perturbation>,
    critic: Slot<QEnsemble>,
    target_critic: Slot<QEnsemble>,
    vae: Slot<ConditionalVae>,
    actor_optim: Adam,
    critic_optim: Adam,
    vae_optim: Adam,
    steps: u64,
}

/// One update's host noise for every member, each drawn as the single agent draws it.
struct MemberLatents {
    /// The VAE's reparameterisation noise: `[E, B, latent]`.
    vae: Tensor<3>,
    /// Prior latents (clipped) of the n target samples per next state: `[E, B·n, latent]`.
    target: Tensor<3>,
    /// Prior latents of the perturbation step: `[E, B, latent]`.
    actor: Tensor<3>,
}

impl MemberLatents {
    fn draw(seeds: &[u64], step: u64, rows: usize, n: usize, l: usize, d: &Device) -> Self {
        let e = seeds.len();
        let mut parts: [Vec<f32>; 3] = Default::default();
        for &seed in seeds {
            // The order of `Bcq::update`'s draws.
            let rng = &mut update_rng(seed, step);
            parts[0].extend(normal_noise(rng, rows, l, 1.0, None));
            parts[1].extend(normal_noise(rng, rows * n, l, 1.0, Some(0.5)));
            parts[2].extend(normal_noise(rng, rows, l, 1.0, Some(0.5)));
        }
        let [vae, target, actor] = parts;
        let up = |v: Vec<f32>, r: usize| Tensor::from_data(TensorData::new(v, [e, r, l]), d);
        Self {
            vae: up(vae, rows),
            target: up(target, rows * n),
            actor: up(actor, rows),
        }
    }
}

impl BatchedBcq {
    /// Stacks agents that differ only in their seed (and have taken the same number of steps).
    pub fn stack(members: Vec<Bcq>) -> Result<Self> {
        check_stackable(
            NAME,
            &members
                .iter()
                .map(|m| Stackable {
                    config: BcqConfig {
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
        let (e, train) = (members.len(), first.train.clone());
        let (actor_t, critic_t, vae_t) = bcq_networks(
            &first.config,
            first.dims,
            e,
            &train,
            &mut SmallRng::seed_from_u64(0),
        );
        let (target_actor_t, target_critic_t) = (target_copy(&actor_t), target_copy(&critic_t));
        let actor = stack(actor_t, &refs(&members, |m| &*m.actor));
        let target_actor = stack(target_actor_t, &refs(&members, |m| &*m.target_actor));
        let critic = stack(critic_t, &refs(&members, |m| &*m.critic));
        let target_critic = stack(target_critic_t, &refs(&members, |m| &*m.target_critic));
        let vae = stack(vae_t, &refs(&members, |m| &*m.vae));
        let actor_optim = stack_adam(&members, |m| (&m.actor_optim, &*m.actor), &actor, &train);
        let critic_optim = stack_adam(&members, |m| (&m.critic_optim, &*m.critic), &critic, &train);
        let vae_optim = stack_adam(&members, |m| (&m.vae_optim, &*m.vae), &vae, &train);
        Ok(Self {
            seeds: members.iter().map(|m| m.config.seed).collect(),
            config: first.config.clone(),
            dims: first.dims,
            latent_dim: first.latent_dim,
            norm: first.norm.clone(),
            inner: first.inner.clone(),
            train,
            actor: Slot::new(actor),
            target_actor: Slot::new(target_actor),
            critic: Slot::new(critic),
            target_critic: Slot::new(target_critic),
            vae: Slot::new(vae),
            actor_optim,
            critic_optim,
            vae_optim,
            steps: first.steps,
        })
    }

    /// Member `e` as a standalone BCQ agent.
    pub fn member_agent(&self, e: usize) -> Result<Bcq> {
        let config = BcqConfig {
            seed: self.seeds[e],
            ..self.config.clone()
        };
        let (n, t) = (self.seeds.len(), &self.train);
        let mut agent = Bcq::new(config, self.dims, self.norm.clone(), &self.inner)?;
        let actor = member(&*self.actor, (*agent.actor).clone(), e, n);
        let target_actor = member(&*self.target_actor, (*agent.target_actor).clone(), e, n);
        let critic = member(&*self.critic, (*agent.critic).clone(), e, n);
        let target_critic = member(&*self.target_critic, (*agent.target_critic).clone(), e, n);
        let vae = member(&*self.vae, (*agent.vae).clone(), e, n);
        agent.actor_optim = self.actor_optim.member(&*self.actor, &actor, e, n, t);
        agent.critic_optim = self.critic_optim.member(&*self.critic, &critic, e, n, t);
        agent.vae_optim = self.vae_optim.member(&*self.vae, &vae, e, n, t);
        agent.actor = Slot::new(actor);
        agent.target_actor = Slot::new(target_actor);
        agent.critic = Slot::new(critic);
        agent.target_critic = Slot::new(target_critic);
        agent.vae = Slot::new(vae);
        agent.steps = self.steps;
        agent.rng = update_rng(self.seeds[e], self.steps);
        agent.act_rng = act_rng(self.seeds[e], self.steps);
        Ok(agent)
    }
}

impl BatchedAgent for BatchedBcq {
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
        let c = self.config.clone();
        let (rows, n) = (batches[0].batch_size, c.n_actions);
        let z = MemberLatents::draw(
            &self.seeds,
            self.steps,
            rows,
            n,
            self.latent_dim,
            &self.inner,
        );
        let goals = || b.goals.clone();

        // VAE.
        let out = self
            .vae
            .forward_members(b.obs.clone(), goals(), b.actions.clone(), z.vae);
        let recon = mse_members(out.recon.clone(), b.actions.clone());
        let kl = vae_kl_members(out.mean.clone(), out.log_std.clone());
        let vae_l = vae_loss_members(
            out.recon,
            b.actions.clone(),
            out.mean,
            out.log_std,
            c.kl_weight,
        );

        // Critic: n perturbed VAE samples per next state.
        let next_n = repeat_rows_members(b.next_obs.clone(), n);
        let goals_n = b.goals.clone().map(|g| repeat_rows_members(g, n));
        let sampled = self
            .vae
            .valid()
            .decode_members(next_n.clone(), goals_n.clone(), z.target);
        let next_a =
            self.target_actor
                .forward_members(next_n.clone(), goals_n.clone(), sampled, c.phi);
        let tq = soft_clipped_q_groups(
            self.target_critic.forward_groups(next_n, goals_n, next_a),
            c.lambda,
        );
        let tq = tq.reshape([e, rows, n]).max_dim(2).reshape([e, rows]);
        let y = b.rewards.clone() + b.masks.clone() * tq.mul_scalar(c.discount);
        let qs = self
            .critic
            .forward_groups(b.obs.clone(), goals(), b.actions.clone());
        let critic_loss = ensemble_mse_groups(qs.clone(), y);

        let mut grads = (vae_l.clone() + critic_loss.clone()).sum().backward();
        let vae_grads = GradientsParams::from_module(&mut grads, &*self.vae);
        let critic_grads = GradientsParams::from_module(&mut grads, &*self.critic);
        drop(grads);
        self.vae
            .replace_with(|m| self.vae_optim.step(c.vae_lr, m, vae_grads));
        self.critic
            .replace_with(|m| self.critic_optim.step(c.critic_lr, m, critic_grads));

        // Perturbation networks against the updated critics and VAEs: each member's Q_1
        // (every head runs with frozen weights; the first of each twin is kept).
        let sampled = self
            .vae
            .valid()
            .decode_members(b.obs.clone(), goals(), z.actor);
        let perturbed = self
            .actor
            .forward_members(b.obs.clone(), goals(), sampled, c.phi);
        let q1 = self
            .critic
            .forward_groups_with(b.obs.clone(), goals(), perturbed, Params::Frozen)
            .narrow(1, 0, 1)
            .reshape([e, rows]);
        let actor_loss = q1.mean_dim(1).reshape([e]).neg();
        let mut grads = actor_loss.clone().sum().backward();
        let actor_grads = GradientsParams::from_module(&mut grads, &*self.actor);
        drop(grads);
        self.actor
            .replace_with(|m| self.actor_optim.step(c.actor_lr, m, actor_grads));
        self.target_critic
            .replace_with(|t| polyak_update(t, &*self.critic, c.tau));
        self.target_actor
            .replace_with(|t| polyak_update(t, &*self.actor, c.tau));
        self.steps += 1;

        Ok(split_metrics(
            e,
            vec![
                ("vae_loss", vae_l),
                ("vae_recon", recon),
                ("vae_kl", kl),
                ("critic_loss", critic_loss),
                ("actor_loss", actor_loss),
                ("q_mean", qs.reshape([e, 2 * rows]).mean_dim(1).reshape([e])),
            ],
        ))
    }

    fn member(&self, e: usize) -> Result<Box<dyn Agent>> {
        member_index(NAME, e, self.seeds.len())?;
        Ok(Box::new(self.member_agent(e)?))
    }
}

impl super::Stacked for BatchedBcq {
    type Single = Bcq;
    type Config = BcqConfig;

    fn single(
        config: BcqConfig,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Bcq> {
        Bcq::new(config, dims, norm, device)
    }

    fn single_from_checkpoint(dir: &std::path::Path, device: &Device) -> Result<Bcq> {
        Bcq::from_checkpoint(dir, device)
    }

    fn stack(members: Vec<Bcq>) -> Result<Self> {
        Self::stack(members)
    }
}
