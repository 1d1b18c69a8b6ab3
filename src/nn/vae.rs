//! A conditional VAE over actions (BCQ's generative model G_ω = {E_ω1, D_ω2}).
//!
//! Encoder [s | g | a] → (μ, log σ) with log σ clamped to [−4, 15] (Fujimoto's BCQ code);
//! decoder [s | g | z] → tanh(·) in [-1, 1]. Sampling from the prior uses z ~ N(0, 1) clipped
//! to [−0.5, 0.5]; the caller passes the noise so a seed fixes it on any backend.
//!
//! Loss (BCQ): L = E[(D(s, z) − a)²] + kl_weight·KL, KL = −½·E[1 + log σ² − μ² − σ²]
//! (means over rows and dimensions; kl_weight 0.5 in BCQ).

use super::members::PerMember;
use super::mlp::{Mlp, MlpConfig};
use super::{mse_members, net_input};
use burn::module::Module;
use burn::tensor::activation;
use burn::tensor::{Device, Tensor};
use rand::Rng;

pub const LOG_STD_MIN: f64 = -4.0;
pub const LOG_STD_MAX: f64 = 15.0;

/// Conditional VAE p(a | s, g).
#[derive(Module, Debug)]
pub struct ConditionalVae {
    pub encoder: Mlp,
    pub decoder: Mlp,
    pub obs_dim: usize,
    pub goal_dim: usize,
    pub act_dim: usize,
    pub latent_dim: usize,
}

/// One pass through encoder and decoder: `[B, ·]` (D = 2) or per member `[E, B, ·]` (D = 3).
pub struct VaeOutput<const D: usize> {
    pub recon: Tensor<D>,
    pub mean: Tensor<D>,
    pub log_std: Tensor<D>,
}

/// `[B, ·]` → `[1, B, ·]`, the single network's rows as one member's.
fn one(x: Tensor<2>) -> Tensor<3> {
    x.unsqueeze::<3>()
}

fn unone(x: Tensor<3>) -> Tensor<2> {
    x.squeeze_dim::<2>(0)
}

impl ConditionalVae {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        obs_dim: usize,
        goal_dim: usize,
        act_dim: usize,
        latent_dim: usize,
        config: &MlpConfig,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        Self::with_members(
            1, obs_dim, goal_dim, act_dim, latent_dim, config, device, rng,
        )
    }

    /// `members` independent VAEs (batched agents, one per member).
    #[allow(clippy::too_many_arguments)]
    pub fn with_members(
        members: usize,
        obs_dim: usize,
        goal_dim: usize,
        act_dim: usize,
        latent_dim: usize,
        config: &MlpConfig,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        let encoder = Mlp::new(
            obs_dim + goal_dim + act_dim,
            2 * latent_dim,
            config,
            members,
            device,
            rng,
        );
        let decoder = Mlp::new(
            obs_dim + goal_dim + latent_dim,
            act_dim,
            config,
            members,
            device,
            rng,
        );
        Self {
            encoder,
            decoder,
            obs_dim,
            goal_dim,
            act_dim,
            latent_dim,
        }
    }

    /// Per member (μ, clamped log σ), both `[E, B, latent]`, from inputs `[E, B, ·]`.
    pub fn encode_members(
        &self,
        obs: Tensor<3>,
        goal: Option<Tensor<3>>,
        act: Tensor<3>,
    ) -> (Tensor<3>, Tensor<3>) {
        let out = self
            .encoder
            .forward(net_input(obs, goal, Some(act), self.goal_dim));
        let l = self.latent_dim;
        (
            out.clone().narrow(2, 0, l),
            out.narrow(2, l, l).clamp(LOG_STD_MIN, LOG_STD_MAX),
        )
    }

    /// Per member actions `[E, B, act]` in [-1, 1] for latents `z` `[E, B, latent]`.
    pub fn decode_members(
        &self,
        obs: Tensor<3>,
        goal: Option<Tensor<3>>,
        z: Tensor<3>,
    ) -> Tensor<3> {
        activation::tanh(
            self.decoder
                .forward(net_input(obs, goal, Some(z), self.goal_dim)),
        )
    }

    /// Per member: encode, reparameterise with standard-normal `noise` `[E, B, latent]`,
    /// decode.
    pub fn forward_members(
        &self,
        obs: Tensor<3>,
        goal: Option<Tensor<3>>,
        act: Tensor<3>,
        noise: Tensor<3>,
    ) -> VaeOutput<3> {
        let (mean, log_std) = self.encode_members(obs.clone(), goal.clone(), act);
        let z = mean.clone() + noise * log_std.clone().exp();
        VaeOutput {
            recon: self.decode_members(obs, goal, z),
            mean,
            log_std,
        }
    }

    /// (μ, clamped log σ), both `[B, latent]`.
    pub fn encode(
        &self,
        obs: Tensor<2>,
        goal: Option<Tensor<2>>,
        act: Tensor<2>,
    ) -> (Tensor<2>, Tensor<2>) {
        let (mean, log_std) = self.encode_members(one(obs), goal.map(one), one(act));
        (unone(mean), unone(log_std))
    }

    /// Actions `[B, act]` in [-1, 1] for latents `z` `[B, latent]`.
    pub fn decode(&self, obs: Tensor<2>, goal: Option<Tensor<2>>, z: Tensor<2>) -> Tensor<2> {
        unone(self.decode_members(one(obs), goal.map(one), one(z)))
    }

    /// Encode, reparameterise with standard-normal `noise` `[B, latent]`, decode.
    pub fn forward(
        &self,
        obs: Tensor<2>,
        goal: Option<Tensor<2>>,
        act: Tensor<2>,
        noise: Tensor<2>,
    ) -> VaeOutput<2> {
        let out = self.forward_members(one(obs), goal.map(one), one(act), one(noise));
        VaeOutput {
            recon: unone(out.recon),
            mean: unone(out.mean),
            log_std: unone(out.log_std),
        }
    }
}

/// KL(N(μ, σ) ‖ N(0, 1)) as BCQ writes it: −½·mean(1 + log σ² − μ² − σ²) → `[1]`.
pub fn vae_kl(mean: Tensor<2>, log_std: Tensor<2>) -> Tensor<1> {
    vae_kl_members(one(mean), one(log_std))
}

/// [`vae_kl`] of each member's rows: `[E, B, latent]` → `[E]`.
pub fn vae_kl_members(mean: Tensor<3>, log_std: Tensor<3>) -> Tensor<1> {
    let [e, _, _] = mean.dims();
    let log_var = log_std.mul_scalar(2.0);
    (log_var.clone().add_scalar(1.0) - mean.square() - log_var.exp())
        .mean_dim(2)
        .mean_dim(1)
        .reshape([e])
        .mul_scalar(-0.5)
}

/// mean((recon − a)²) + kl_weight·KL → `[1]`.
pub fn vae_loss(
    recon: Tensor<2>,
    actions: Tensor<2>,
    mean: Tensor<2>,
    log_std: Tensor<2>,
    kl_weight: f64,
) -> Tensor<1> {
    vae_loss_members(one(recon), one(actions), one(mean), one(log_std), kl_weight)
}

/// [`vae_loss`] of each member's rows: `[E, B, ·]` → `[E]` (kl_weight: one, or one per
/// member).
pub fn vae_loss_members(
    recon: Tensor<3>,
    actions: Tensor<3>,
    mean: Tensor<3>,
    log_std: Tensor<3>,
    kl_weight: impl Into<PerMember>,
) -> Tensor<1> {
    mse_members(recon, actions) + kl_weight.into().mul(vae_kl_members(mean, log_std))
}
