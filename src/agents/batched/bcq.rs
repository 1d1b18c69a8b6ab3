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
    Core, MemberBatch, Stacked, fields_view, refs, single_ctors, split_metrics, stack_adam,
};
use crate::agents::bcq::{
    Bcq, BcqConfig, Perturbation, bcq_networks, repeat_rows_members, soft_clipped_q_groups,
};
use crate::agents::{Batch, Metrics, Slot, act_rng, ensemble_mse_groups, normal_noise, update_rng};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::critic::QEnsemble;
use crate::nn::members::stack;
use crate::nn::mlp::Params;
use crate::nn::mse_members;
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
    core: Core<BcqConfig>,
    latent_dim: usize,
    actor: Slot<Perturbation>,
    target_actor: Slot<Perturbation>,
    critic: Slot<QEnsemble>,
    target_critic: Slot<QEnsemble>,
    vae: Slot<ConditionalVae>,
    actor_optim: Adam,
    critic_optim: Adam,
    vae_optim: Adam,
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
            latent_dim: members[0].latent_dim,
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
        let e = self.core.members();
        let b = MemberBatch::upload(
            NAME,
            batches,
            self.core.dims,
            e,
            &self.core.norm,
            &self.core.inner,
        )?;
        let c = self.core.config.clone();
        let (rows, n) = (batches[0].batch_size, c.n_actions);
        let z = MemberLatents::draw(
            &self.core.seeds,
            self.core.steps,
            rows,
            n,
            self.latent_dim,
            &self.core.inner,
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
        self.core.steps += 1;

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
        agent.rng = update_rng(c.seeds[e], c.steps);
        agent.act_rng = act_rng(c.seeds[e], c.steps);
        Ok(agent)
    }
}
