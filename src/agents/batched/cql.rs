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

use super::{
    Core, MemberBatch, Stacked, fields_view, refs, single_ctors, split_metrics, stack_adam,
};
use crate::agents::cql::{Cql, CqlConfig, LogScalar, cql_gap, cql_networks, cql_ood};
use crate::agents::{Batch, Metrics, Slot, act_rng, ensemble_mse_groups, normal_noise, update_rng};
use crate::error::Result;
use crate::nn::adam::Adam;
use crate::nn::critic::QEnsemble;
use crate::nn::members::stack;
use crate::nn::mlp::Params;
use crate::nn::policy::GaussianPolicy;
use crate::nn::polyak::{polyak_update, target_copy};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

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

/// One update's host noise for every member, each drawn as the single agent draws it.
struct MemberNoise {
    /// ã ~ π(·|s): `[E, B, act]`.
    pi: Tensor<3>,
    /// a' ~ π(·|s'): `[E, B, act]`, or `[E, n·B, act]` with `max_target_backup`.
    target: Tensor<3>,
    /// Uniform actions in [−1, 1]: `[E, n·B, act]`.
    uniform: Tensor<3>,
    /// The regulariser's current- and next-policy samples: `[E, n·B, act]` each.
    cur: Tensor<3>,
    next: Tensor<3>,
}

impl MemberNoise {
    fn draw(seeds: &[u64], step: u64, c: &CqlConfig, rows: usize, a: usize, d: &Device) -> Self {
        let (e, n) = (seeds.len(), c.n_actions);
        let target_rows = if c.max_target_backup { n * rows } else { rows };
        let mut parts: [Vec<f32>; 5] = Default::default();
        for &seed in seeds {
            // The order of `Cql::update`'s draws.
            let rng = &mut update_rng(seed, step);
            parts[0].extend(normal_noise(rng, rows, a, 1.0, None));
            parts[1].extend(normal_noise(rng, target_rows, a, 1.0, None));
            parts[2].extend((0..n * rows * a).map(|_| rng.random_range(-1.0f32..1.0)));
            parts[3].extend(normal_noise(rng, n * rows, a, 1.0, None));
            parts[4].extend(normal_noise(rng, n * rows, a, 1.0, None));
        }
        let [pi, target, uniform, cur, next] = parts;
        let up = |v: Vec<f32>, r: usize| Tensor::from_data(TensorData::new(v, [e, r, a]), d);
        Self {
            pi: up(pi, rows),
            target: up(target, target_rows),
            uniform: up(uniform, n * rows),
            cur: up(cur, n * rows),
            next: up(next, n * rows),
        }
    }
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
        let (rows, act_dim, n) = (batches[0].batch_size, self.core.dims.act_dim, c.n_actions);
        let noise = MemberNoise::draw(
            &self.core.seeds,
            self.core.steps,
            &c,
            rows,
            act_dim,
            &self.core.inner,
        );
        let goals = || b.goals.clone();
        // Rows tiled n times per member: [E, B, ·] → [E, n·B, ·], row k·B + i being row i.
        let tile = |x: Tensor<3>| x.repeat_dim(1, n);
        let goals_n = || b.goals.clone().map(tile);
        let (obs_n, next_n) = (tile(b.obs.clone()), tile(b.next_obs.clone()));
        let snapshot = self.actor.valid();
        let per_row = |t: Tensor<1>| t.reshape([e, 1]);

        // Entropy temperature, one per member.
        let (pi_actions, pi_logp) = self.actor.sample_members(b.obs.clone(), goals(), noise.pi);
        let (alpha, alpha_loss) = if c.automatic_entropy_tuning {
            let log_alpha = self.log_alpha.val();
            let target = pi_logp.clone().detach().add_scalar(-(act_dim as f64));
            let loss = (log_alpha.clone() * target.mean_dim(1).reshape([e])).neg();
            (
                log_alpha.detach().exp().mul_scalar(c.alpha_multiplier),
                Some(loss),
            )
        } else {
            let alpha = vec![c.alpha_multiplier as f32; e];
            (
                Tensor::from_data(TensorData::new(alpha, [e]), &self.core.inner),
                None,
            )
        };

        // Actor.
        let policy_term = if self.core.steps < c.bc_steps {
            self.actor
                .log_prob_members(b.obs.clone(), goals(), b.actions.clone())
        } else {
            self.critic
                .forward_groups_with(b.obs.clone(), goals(), pi_actions, Params::Frozen)
                .min_dim(1)
                .reshape([e, rows])
        };
        let actor_loss = (pi_logp.clone() * per_row(alpha.clone()) - policy_term)
            .mean_dim(1)
            .reshape([e]);

        // TD target from the target twin and a snapshot of the actor.
        let target_q = if c.max_target_backup {
            let (a, _) = snapshot.sample_members(next_n.clone(), goals_n(), noise.target);
            self.target_critic
                .forward_groups(next_n.clone(), goals_n(), a)
                .min_dim(1)
                .reshape([e, n, rows])
                .max_dim(1)
                .reshape([e, rows])
        } else {
            let (a, logp) = snapshot.sample_members(b.next_obs.clone(), goals(), noise.target);
            let q = self
                .target_critic
                .forward_groups(b.next_obs.clone(), goals(), a)
                .min_dim(1)
                .reshape([e, rows]);
            if c.backup_entropy {
                q - logp * per_row(alpha.clone())
            } else {
                q
            }
        };
        let rewards = b
            .rewards
            .clone()
            .mul_scalar(c.reward_scale)
            .add_scalar(c.reward_bias);
        let y = rewards + b.masks.clone() * target_q.mul_scalar(c.discount);
        let qs = self
            .critic
            .forward_groups(b.obs.clone(), goals(), b.actions.clone());
        // Σ_i mean_B (Q_i − y)² per member.
        let td_loss = ensemble_mse_groups(qs.clone(), y);

        // CQL(H) regulariser over the 2E heads.
        let heads = 2 * e;
        let q_data = qs.clone().reshape([heads, rows]);
        let (cur, logp_cur) = snapshot.sample_members(obs_n.clone(), goals_n(), noise.cur);
        let (next, logp_next) = snapshot.sample_members(next_n, goals_n(), noise.next);
        let q_at = |a: Tensor<3>| {
            self.critic
                .forward_groups(obs_n.clone(), goals_n(), a)
                .reshape([heads, n, rows])
        };
        let ood = cql_ood(
            q_data.clone(),
            q_at(noise.uniform),
            q_at(cur),
            logp_cur.reshape([e, n, rows]),
            q_at(next),
            logp_next.reshape([e, n, rows]),
            act_dim,
            c.temperature,
            c.importance_sample,
        );
        // Per head, then summed over each member's two heads.
        let gap = cql_gap(ood, q_data, c.clip_diff_min, c.clip_diff_max).reshape([e, 2]);
        let (cql_loss, alpha_prime_loss, alpha_prime) = if c.lagrange {
            let ap = self.log_alpha_prime.val().exp().clamp(0.0, 1e6);
            let shifted = gap.clone().sub_scalar(c.target_action_gap);
            let loss = (shifted.clone() * per_row(ap.clone().detach()))
                .sum_dim(1)
                .reshape([e])
                .mul_scalar(c.cql_alpha);
            let ap_loss = (shifted.detach() * per_row(ap.clone()))
                .sum_dim(1)
                .reshape([e])
                .mul_scalar(-0.5 * c.cql_alpha);
            (loss, Some(ap_loss), Some(ap))
        } else {
            let loss = gap.clone().sum_dim(1).reshape([e]).mul_scalar(c.cql_alpha);
            (loss, None, None)
        };
        let critic_loss = td_loss.clone() + cql_loss;

        let mut total = critic_loss.clone() + actor_loss.clone();
        if let Some(l) = &alpha_loss {
            total = total + l.clone();
        }
        if let Some(l) = &alpha_prime_loss {
            total = total + l.clone();
        }
        let mut grads = total.sum().backward();
        let critic_grads = GradientsParams::from_module(&mut grads, &*self.critic);
        let actor_grads = GradientsParams::from_module(&mut grads, &*self.actor);
        let alpha_grads = alpha_loss
            .is_some()
            .then(|| GradientsParams::from_module(&mut grads, &*self.log_alpha));
        let alpha_prime_grads = alpha_prime_loss
            .is_some()
            .then(|| GradientsParams::from_module(&mut grads, &*self.log_alpha_prime));
        drop(grads);
        self.critic
            .replace_with(|m| self.critic_optim.step(c.critic_lr, m, critic_grads));
        self.actor
            .replace_with(|m| self.actor_optim.step(c.actor_lr, m, actor_grads));
        if let Some(g) = alpha_grads {
            self.log_alpha
                .replace_with(|m| self.alpha_optim.step(c.alpha_lr, m, g));
        }
        if let Some(g) = alpha_prime_grads {
            self.log_alpha_prime
                .replace_with(|m| self.alpha_prime_optim.step(c.alpha_lr, m, g));
        }
        self.target_critic
            .replace_with(|t| polyak_update(t, &*self.critic, c.tau));
        self.core.steps += 1;

        let mean = |t: Tensor<2>| t.mean_dim(1).reshape([e]);
        let mut metrics = vec![
            ("critic_loss", critic_loss),
            ("td_loss", td_loss),
            ("cql_gap", mean(gap)),
            ("actor_loss", actor_loss),
            ("alpha", alpha),
            ("log_pi", mean(pi_logp)),
            ("q_mean", mean(qs.reshape([e, 2 * rows]))),
        ];
        if let Some(l) = alpha_loss {
            metrics.push(("alpha_loss", l));
        }
        if let Some(ap) = alpha_prime {
            metrics.push(("alpha_prime", ap));
        }
        Ok(split_metrics(e, metrics))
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
        agent.rng = update_rng(c.seeds[e], c.steps);
        agent.act_rng = act_rng(c.seeds[e], c.steps);
        Ok(agent)
    }
}
