//! Batch-Constrained deep Q-learning (BCQ), continuous actions.
//!
//! Fujimoto, Meger, Precup, "Off-Policy Deep Reinforcement Learning without Exploration",
//! ICML 2019 (arXiv:1812.02900); defaults follow the paper and the authors' `BCQ.py` (seed 003
//! §2.1 uses it as the Hopper baseline).
//!
//! Networks: a conditional VAE G_ω over actions ([`ConditionalVae`], latent 2·act_dim), a
//! perturbation network ξ_φ(s, a, Φ) = Φ·tanh(net([s | g | a])) with a + ξ clipped to [-1, 1],
//! a twin critic Q_θ1, Q_θ2, and targets ξ_φ', Q_θ'.
//!
//! - VAE: L_ω = E[(D(s, z) − a)²] + ½·KL(N(μ, σ) ‖ N(0, 1)),  (μ, σ) = E(s, a)
//! - Target: {a_i ~ G_ω(s')}_{i=1..n}, ã_i = a_i + ξ_φ'(s', a_i, Φ),
//!   y = r + γ·m·max_i [λ·min_j Q_θ'j(s', ã_i) + (1 − λ)·max_j Q_θ'j(s', ã_i)]
//! - Critic: L_θ = Σ_j E[(Q_θj(s, a) − y)²]
//! - Perturbation: L_φ = −E[Q_θ1(s, a + ξ_φ(s, a, Φ))],  a ~ G_ω(s)
//! - Targets: θ' ← τθ + (1 − τ)θ', φ' ← τφ + (1 − τ)φ'   (Φ 0.05, n 10, λ 0.75, τ 0.005)
//! - Acting: π(s) = argmax_{a_i + ξ_φ(s, a_i, Φ)} Q_θ1(s, ·) over n decoded a_i ~ G_ω(s).
//!
//! Implementation notes:
//! - Decoder latents are drawn from N(0, 1) clipped to [−0.5, 0.5] (the authors' code) on the
//!   host from the agent's seeded RNG.
//! - The VAE and the critic losses share one backward pass (they share no parameters); the
//!   perturbation network then steps against the updated critic and VAE, as in the authors'
//!   code. Its loss runs through Q1 with frozen weights.
//! - `act(.., deterministic = true)` uses a fixed set of latents (the same for a row whatever
//!   the batch size, and independent of the seed, so a loaded checkpoint acts exactly as the
//!   saved agent): it is repeatable and still the argmax over n candidates.
//!   `deterministic = false` draws fresh latents. The authors' code samples 100 candidates
//!   when acting; `act_samples` defaults to the paper's n = 10.
//! - Network widths as the authors' code: VAE 750×750, perturbation and critics 400×300.
//! - The step is written once, for E members at a time ([`bcq_step`]): the agent is its
//!   E = 1 case and `agents::batched` trains E seeds as one model with it. Batched members
//!   may also differ in γ, τ, λ, Φ, kl_weight and the three learning rates (each applied to
//!   the member's own rows), so one model can train a sweep's settings; n and the widths
//!   stay shared.

use super::batched::member_agent::{
    MemberState, StepInputs, impl_member_agent, member_from_checkpoint, member_nets,
};
use super::{
    AgentDims, Batch, Slot, ensemble_mse_groups, normal_noise, param_norm, read_actions, update_rng,
};
use crate::error::{Error, Result};
use crate::nn::adam::Adam;
use crate::nn::critic::QEnsemble;
use crate::nn::members::PerMember;
use crate::nn::mlp::{Mlp, MlpConfig};
use crate::nn::normalizer::InputNormalizer;
use crate::nn::polyak::{polyak_update, target_copy};
use crate::nn::vae::{ConditionalVae, vae_kl_members, vae_loss_members};
use crate::nn::{mse_members, net_input, tensor2};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::activation;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const NAME: &str = "bcq";

/// BCQ hyperparameters (paper / authors' code defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BcqConfig {
    /// γ.
    pub discount: f64,
    /// Polyak rate τ of both targets.
    pub tau: f64,
    /// λ of the soft clipped double-Q target.
    pub lambda: f64,
    /// Φ, the largest perturbation (actions lie in [-1, 1]).
    pub phi: f64,
    /// n, sampled actions per next state in the target.
    pub n_actions: usize,
    /// Candidates per state when acting.
    pub act_samples: usize,
    /// Latent width; `None`: 2·act_dim.
    pub latent_dim: Option<usize>,
    /// Weight of the KL term of the VAE loss.
    pub kl_weight: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub vae_lr: f64,
    pub actor: MlpConfig,
    pub critic: MlpConfig,
    pub vae: MlpConfig,
    /// Seeds initialisation and all noise.
    pub seed: u64,
}

impl Default for BcqConfig {
    fn default() -> Self {
        Self {
            discount: 0.99,
            tau: 0.005,
            lambda: 0.75,
            phi: 0.05,
            n_actions: 10,
            act_samples: 10,
            latent_dim: None,
            kl_weight: 0.5,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            vae_lr: 1e-3,
            actor: MlpConfig::new(&[400, 300]),
            critic: MlpConfig::new(&[400, 300]),
            vae: MlpConfig::new(&[750, 750]),
            seed: 0,
        }
    }
}

impl BcqConfig {
    pub fn check(&self) -> Result<()> {
        let bad = |key: &'static str, value: String, message: &str| {
            Err(Error::AgentConfig {
                agent: NAME,
                key,
                value,
                message: message.into(),
            })
        };
        if !(0.0..=1.0).contains(&self.discount) {
            return bad("discount", self.discount.to_string(), "must lie in [0, 1]");
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return bad("tau", self.tau.to_string(), "must lie in (0, 1]");
        }
        if !(0.0..=1.0).contains(&self.lambda) {
            return bad("lambda", self.lambda.to_string(), "must lie in [0, 1]");
        }
        if !(self.phi >= 0.0 && self.phi <= 2.0) {
            return bad(
                "phi",
                self.phi.to_string(),
                "must lie in [0, 2] (actions lie in [-1, 1])",
            );
        }
        for (key, v) in [
            ("n_actions", self.n_actions),
            ("act_samples", self.act_samples),
        ] {
            if v == 0 {
                return bad(key, "0".into(), "must be at least 1");
            }
        }
        if self.latent_dim == Some(0) {
            return bad(
                "latent_dim",
                "0".into(),
                "must be at least 1 (or left out for 2·act_dim)",
            );
        }
        if !(self.kl_weight >= 0.0 && self.kl_weight.is_finite()) {
            return bad(
                "kl_weight",
                self.kl_weight.to_string(),
                "must be a finite value ≥ 0",
            );
        }
        for (key, lr) in [
            ("actor_lr", self.actor_lr),
            ("critic_lr", self.critic_lr),
            ("vae_lr", self.vae_lr),
        ] {
            if !(lr > 0.0 && lr.is_finite()) {
                return bad(key, lr.to_string(), "learning rates must be positive");
            }
        }
        self.actor.check(NAME, "actor")?;
        self.critic.check(NAME, "critic")?;
        self.vae.check(NAME, "vae")
    }
}

/// ξ_φ: a ↦ clip(a + Φ·tanh(net([s | g | a])), −1, 1).
#[derive(Module, Debug)]
pub struct Perturbation {
    pub net: Mlp,
    pub obs_dim: usize,
    pub goal_dim: usize,
    pub act_dim: usize,
}

impl Perturbation {
    pub fn new(
        obs_dim: usize,
        goal_dim: usize,
        act_dim: usize,
        config: &MlpConfig,
        device: &Device,
        rng: &mut impl rand::Rng,
    ) -> Self {
        Self::with_members(1, obs_dim, goal_dim, act_dim, config, device, rng)
    }

    /// `members` independent perturbation networks (batched agents, one per member).
    pub fn with_members(
        members: usize,
        obs_dim: usize,
        goal_dim: usize,
        act_dim: usize,
        config: &MlpConfig,
        device: &Device,
        rng: &mut impl rand::Rng,
    ) -> Self {
        Self {
            net: Mlp::new(
                obs_dim + goal_dim + act_dim,
                act_dim,
                config,
                members,
                device,
                rng,
            ),
            obs_dim,
            goal_dim,
            act_dim,
        }
    }

    /// Per member: inputs `[E, B, ·]` → perturbed actions `[E, B, act]` in [-1, 1] (Φ: one,
    /// or one per member).
    pub fn forward_members(
        &self,
        obs: Tensor<3>,
        goal: Option<Tensor<3>>,
        act: Tensor<3>,
        phi: impl Into<PerMember>,
    ) -> Tensor<3> {
        let x = net_input(obs, goal, Some(act.clone()), self.goal_dim);
        let xi = activation::tanh(self.net.forward(x));
        (act + phi.into().mul(xi)).clamp(-1.0, 1.0)
    }

    /// `[B, obs]`, `[B, goal]`, `[B, act]` → perturbed actions `[B, act]` in [-1, 1].
    pub fn forward(
        &self,
        obs: Tensor<2>,
        goal: Option<Tensor<2>>,
        act: Tensor<2>,
        phi: f64,
    ) -> Tensor<2> {
        let one = |x: Tensor<2>| x.unsqueeze::<3>();
        self.forward_members(one(obs), goal.map(one), one(act), phi)
            .squeeze_dim::<2>(0)
    }
}

/// λ·min_j Q_j + (1 − λ)·max_j Q_j over the heads of `[E, B]` → `[B]`.
pub fn soft_clipped_q(qs: Tensor<2>, lambda: f64) -> Tensor<1> {
    let [_, b] = qs.dims();
    soft_clipped_q_groups(qs.unsqueeze::<3>(), lambda).reshape([b])
}

/// [`soft_clipped_q`] per group of heads (each batched member's twin): `[G, H, B]` → `[G, B]`
/// (λ: one, or one per group).
pub fn soft_clipped_q_groups(qs: Tensor<3>, lambda: impl Into<PerMember>) -> Tensor<2> {
    let [g, _, b] = qs.dims();
    let lambda = lambda.into();
    let lo = qs.clone().min_dim(1).reshape([g, b]);
    let hi = qs.max_dim(1).reshape([g, b]);
    lambda.mul(lo) + lambda.map(|l| 1.0 - l).mul(hi)
}

/// Each row repeated n times in place: `[B, D]` → `[B·n, D]`, rows i·n .. i·n + n being row i.
fn repeat_rows(x: Tensor<2>, n: usize) -> Tensor<2> {
    let [b, d] = x.dims();
    repeat_rows_members(x.unsqueeze::<3>(), n).reshape([b * n, d])
}

/// [`repeat_rows`] within each member: `[E, B, D]` → `[E, B·n, D]`.
pub(in crate::agents) fn repeat_rows_members(x: Tensor<3>, n: usize) -> Tensor<3> {
    let [e, b, d] = x.dims();
    x.reshape([e, b, 1, d])
        .repeat_dim(2, n)
        .reshape([e, b * n, d])
}

/// The VAE, the perturbation network and the twin critics (2·`members` heads) for `members`
/// members (1: the single agent; more: batched), initialised from `rng` in the order the
/// single agent always used, with fresh optimizers and the target copies.
fn bcq_networks(
    config: &BcqConfig,
    dims: AgentDims,
    members: usize,
    device: &Device,
    rng: &mut SmallRng,
) -> BcqNets {
    let AgentDims {
        obs_dim,
        act_dim,
        goal_dim,
    } = dims;
    let m = members;
    let actor =
        Perturbation::with_members(m, obs_dim, goal_dim, act_dim, &config.actor, device, rng);
    let critic = QEnsemble::new(
        2 * m,
        obs_dim,
        goal_dim,
        act_dim,
        &config.critic,
        device,
        rng,
    );
    let vae = ConditionalVae::with_members(
        m,
        obs_dim,
        goal_dim,
        act_dim,
        latent_dim(config, dims),
        &config.vae,
        device,
        rng,
    );
    BcqNets {
        target_actor: Slot::new(target_copy(&actor)),
        target_critic: Slot::new(target_copy(&critic)),
        actor: Slot::new(actor),
        critic: Slot::new(critic),
        vae: Slot::new(vae),
        actor_optim: Adam::new(device),
        critic_optim: Adam::new(device),
        vae_optim: Adam::new(device),
    }
}

/// The VAE's latent width: `latent_dim`, or 2·act_dim as in the authors' code.
fn latent_dim(config: &BcqConfig, dims: AgentDims) -> usize {
    config.latent_dim.unwrap_or(2 * dims.act_dim)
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

member_nets! {
    /// What one BCQ step trains: the networks and optimizers of one agent (E = 1) or of E
    /// batched members (heads 2e and 2e+1 of the critics are member e's twin).
    pub(in crate::agents) struct BcqNets {
        trained {
            actor: Perturbation => actor_optim,
            critic: QEnsemble => critic_optim,
            vae: ConditionalVae => vae_optim,
        }
        targets { target_actor: Perturbation, target_critic: QEnsemble }
    }
}

/// One BCQ step (the module docs' losses) for every member: member e on `batches[e]` with
/// the latents of its (`seeds[e]`, `steps`) stream; every loss a per-member mean, each
/// network minimising the sum over members. Each metric holds one value per member. The
/// `Seeded::PER_MEMBER` keys are read from each member's own config, so that members of
/// different settings train as their separate agents would.
pub(in crate::agents) fn bcq_step(
    t: &mut BcqNets,
    inputs: &StepInputs<'_, BcqConfig>,
    batches: &[Batch],
) -> Result<Vec<(&'static str, Tensor<1>)>> {
    let StepInputs {
        config: c,
        seeds,
        steps,
        dims,
        inner,
        ..
    } = *inputs;
    let e = seeds.len();
    let b = inputs.upload(NAME, batches)?;
    let (rows, n) = (batches[0].batch_size, c.n_actions);
    let z = MemberLatents::draw(seeds, steps, rows, n, latent_dim(c, dims), inner);
    let goals = || b.goals.clone();
    // Member e's own scalars on its rows (one scalar op when the members agree).
    let (discount, tau) = (inputs.each(|c| c.discount), inputs.each(|c| c.tau));
    let (phi, lambda) = (inputs.each(|c| c.phi), inputs.each(|c| c.lambda));
    let (vae_lr, critic_lr, actor_lr) = (
        inputs.each(|c| c.vae_lr),
        inputs.each(|c| c.critic_lr),
        inputs.each(|c| c.actor_lr),
    );

    // VAE.
    let out = t
        .vae
        .forward_members(b.obs.clone(), goals(), b.actions.clone(), z.vae);
    let recon = mse_members(out.recon.clone(), b.actions.clone());
    let kl = vae_kl_members(out.mean.clone(), out.log_std.clone());
    let vae_l = vae_loss_members(
        out.recon,
        b.actions.clone(),
        out.mean,
        out.log_std,
        inputs.each(|c| c.kl_weight),
    );

    // Critic: n perturbed VAE samples per next state.
    let next_n = repeat_rows_members(b.next_obs.clone(), n);
    let goals_n = b.goals.clone().map(|g| repeat_rows_members(g, n));
    let sampled = t
        .vae
        .valid()
        .decode_members(next_n.clone(), goals_n.clone(), z.target);
    let next_a =
        t.target_actor
            .forward_members(next_n.clone(), goals_n.clone(), sampled, phi.clone());
    let tq = soft_clipped_q_groups(
        t.target_critic.forward_groups(next_n, goals_n, next_a),
        lambda,
    );
    let tq = tq.reshape([e, rows, n]).max_dim(2).reshape([e, rows]);
    let y = b.rewards.clone() + b.masks.clone() * discount.mul(tq);
    let qs = t
        .critic
        .forward_groups(b.obs.clone(), goals(), b.actions.clone());
    let critic_loss = ensemble_mse_groups(qs.clone(), y);

    let mut grads = (vae_l.clone() + critic_loss.clone()).sum().backward();
    let vae_grads = GradientsParams::from_module(&mut grads, &*t.vae);
    let critic_grads = GradientsParams::from_module(&mut grads, &*t.critic);
    drop(grads);
    t.vae
        .replace_with(|m| t.vae_optim.step(vae_lr, m, vae_grads));
    t.critic
        .replace_with(|m| t.critic_optim.step(critic_lr, m, critic_grads));

    // Perturbation networks against the updated critics and VAEs: each member's Q_1 through
    // frozen weights (the second head of each twin is not run).
    let sampled = t
        .vae
        .valid()
        .decode_members(b.obs.clone(), goals(), z.actor);
    let perturbed = t
        .actor
        .forward_members(b.obs.clone(), goals(), sampled, phi);
    let q1 = t
        .critic
        .first_heads_frozen(b.obs.clone(), goals(), perturbed);
    let actor_loss = q1.mean_dim(1).reshape([e]).neg();
    let mut grads = actor_loss.clone().sum().backward();
    let actor_grads = GradientsParams::from_module(&mut grads, &*t.actor);
    drop(grads);
    t.actor
        .replace_with(|m| t.actor_optim.step(actor_lr, m, actor_grads));
    t.target_critic
        .replace_with(|target| polyak_update(target, &*t.critic, tau.clone()));
    t.target_actor
        .replace_with(|target| polyak_update(target, &*t.actor, tau));

    Ok(vec![
        ("vae_loss", vae_l),
        ("vae_recon", recon),
        ("vae_kl", kl),
        ("critic_loss", critic_loss),
        ("actor_loss", actor_loss),
        ("q_mean", qs.reshape([e, 2 * rows]).mean_dim(1).reshape([e])),
    ])
}

/// The BCQ agent.
pub struct Bcq {
    pub(in crate::agents) state: MemberState<BcqConfig, BcqNets>,
    /// The VAE's latent width.
    pub(in crate::agents) latent_dim: usize,
}

const FIXED_STREAM: u64 = 0x2545_f491_4f6c_dd1d;

impl Bcq {
    pub fn new(
        config: BcqConfig,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Self> {
        config.check()?;
        let latent_dim = latent_dim(&config, dims);
        Ok(Self {
            state: MemberState::new(config, dims, norm, device, bcq_networks)?,
            latent_dim,
        })
    }

    pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Self> {
        member_from_checkpoint(dir, device)
    }

    pub fn config(&self) -> &BcqConfig {
        &self.state.config
    }

    pub fn critic(&self) -> &QEnsemble {
        &self.state.nets.critic
    }

    pub fn vae(&self) -> &ConditionalVae {
        &self.state.nets.vae
    }
}

impl_member_agent! {
    Bcq, NAME, BcqConfig, BcqNets, bcq_networks, bcq_step,
    same_arch(actor, critic, vae, latent_dim),
    impl Agent {
        fn act(&self, obs: &[f32], goals: Option<&[f32]>, deterministic: bool) -> Result<Vec<f32>> {
            let (rows, obs, goals) = self.state.act_inputs(NAME, obs, goals)?;
            let (n, l, a) = (
                self.state.config.act_samples,
                self.latent_dim,
                self.state.dims.act_dim,
            );
            // Row-major [rows, n, latent]: a row's latents do not depend on the batch size.
            let z = if deterministic {
                normal_noise(
                    &mut SmallRng::seed_from_u64(FIXED_STREAM),
                    rows * n,
                    l,
                    1.0,
                    Some(0.5),
                )
            } else {
                let mut rng = self.state.act_rng.lock().unwrap_or_else(|e| e.into_inner());
                normal_noise(&mut *rng, rows * n, l, 1.0, Some(0.5))
            };
            let obs_n = repeat_rows(obs, n);
            let goals_n = goals.map(|g| repeat_rows(g, n));
            let sampled = self.state.nets.vae.valid().decode(
                obs_n.clone(),
                goals_n.clone(),
                tensor2(&z, rows * n, l, &self.state.inner),
            );
            let candidates = self.state.nets.actor.valid().forward(
                obs_n.clone(),
                goals_n.clone(),
                sampled,
                self.state.config.phi,
            );
            let q1 = self
                .state
                .nets
                .critic
                .valid()
                .forward(obs_n, goals_n, candidates.clone())
                .narrow(0, 0, 1)
                .reshape([rows, n]);
            let best = q1.argmax(1).reshape([rows, 1, 1]).repeat_dim(2, a);
            read_actions(
                candidates
                    .reshape([rows, n, a])
                    .gather(1, best)
                    .reshape([rows, a]),
            )
        }

        fn param_norms(&self) -> Vec<(&'static str, f32)> {
            vec![
                ("actor", param_norm(&*self.state.nets.actor)),
                ("target_actor", param_norm(&*self.state.nets.target_actor)),
                ("critic", param_norm(&*self.state.nets.critic)),
                ("target_critic", param_norm(&*self.state.nets.target_critic)),
                ("vae", param_norm(&*self.state.nets.vae)),
            ]
        }
    }
}
