//! A conditional VAE over actions (BCQ's generative model G_ω = {E_ω1, D_ω2}).
//!
//! Encoder [s | g | a] → (μ, log σ) with log σ clamped to [−4, 15] (Fujimoto's BCQ code);
//! decoder [s | g | z] → tanh(·) in [-1, 1]. Sampling from the prior uses z ~ N(0, 1) clipped
//! to [−0.5, 0.5]; the caller passes the noise so a seed fixes it on any backend.
//!
//! Loss (BCQ): L = E[(D(s, z) − a)²] + kl_weight·KL, KL = −½·E[1 + log σ² − μ² − σ²]
//! (means over rows and dimensions; kl_weight 0.5 in BCQ).

use super::mlp::{Mlp, MlpConfig};
use super::net_input;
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

/// One pass through encoder and decoder.
pub struct VaeOutput {
    pub recon: Tensor<2>,
    pub mean: Tensor<2>,
    pub log_std: Tensor<2>,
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
        let encoder = Mlp::new(
            obs_dim + goal_dim + act_dim,
            2 * latent_dim,
            config,
            1,
            device,
            rng,
        );
        let decoder = Mlp::new(
            obs_dim + goal_dim + latent_dim,
            act_dim,
            config,
            1,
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

    /// (μ, clamped log σ), both `[B, latent]`.
    pub fn encode(
        &self,
        obs: Tensor<2>,
        goal: Option<Tensor<2>>,
        act: Tensor<2>,
    ) -> (Tensor<2>, Tensor<2>) {
        let out = self
            .encoder
            .forward2(net_input(obs, goal, Some(act), self.goal_dim));
        let l = self.latent_dim;
        (
            out.clone().narrow(1, 0, l),
            out.narrow(1, l, l).clamp(LOG_STD_MIN, LOG_STD_MAX),
        )
    }

    /// Actions `[B, act]` in [-1, 1] for latents `z` `[B, latent]`.
    pub fn decode(&self, obs: Tensor<2>, goal: Option<Tensor<2>>, z: Tensor<2>) -> Tensor<2> {
        activation::tanh(
            self.decoder
                .forward2(net_input(obs, goal, Some(z), self.goal_dim)),
        )
    }

    /// Encode, reparameterise with standard-normal `noise` `[B, latent]`, decode.
    pub fn forward(
        &self,
        obs: Tensor<2>,
        goal: Option<Tensor<2>>,
        act: Tensor<2>,
        noise: Tensor<2>,
    ) -> VaeOutput {
        let (mean, log_std) = self.encode(obs.clone(), goal.clone(), act);
        let z = mean.clone() + noise * log_std.clone().exp();
        VaeOutput {
            recon: self.decode(obs, goal, z),
            mean,
            log_std,
        }
    }
}

/// KL(N(μ, σ) ‖ N(0, 1)) as BCQ writes it: −½·mean(1 + log σ² − μ² − σ²) → `[1]`.
pub fn vae_kl(mean: Tensor<2>, log_std: Tensor<2>) -> Tensor<1> {
    let log_var = log_std.mul_scalar(2.0);
    (log_var.clone().add_scalar(1.0) - mean.square() - log_var.exp())
        .mean()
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
    (recon - actions).square().mean() + vae_kl(mean, log_std).mul_scalar(kl_weight)
}
