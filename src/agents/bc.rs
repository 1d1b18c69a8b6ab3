//! Behaviour cloning.
//!
//! Pomerleau, "ALVINN" (1989) / Bain & Sammut (1995); the offline-RL baseline as in CORL's
//! `any_percent_bc.py` (and D4RL's BC rows). Two losses:
//!
//! - `mse` (CORL): deterministic a = tanh(net([s | g])), L(φ) = E_D[(π_φ(s) − a)²] (mean over
//!   rows and action dimensions).
//! - `gaussian_nll`: a tanh-Gaussian policy, L(φ) = −E_D[log π_φ(a|s)] with the tanh
//!   correction, the dataset action inverted through atanh after clamping to ±(1 − 1e-6).
//!
//! CORL defaults (`any_percent_bc.py`): actor 256×256 ReLU, Adam lr 3e-4.

use super::batched::member_agent::{
    ActingPolicy, MemberState, StepInputs, impl_member_agent, member_from_checkpoint, member_nets,
};
use super::{AgentDims, Batch, Slot, param_norm};
use crate::error::{Error, Result};
use crate::nn::adam::Adam;
use crate::nn::mlp::MlpConfig;
use crate::nn::mse_members;
use crate::nn::normalizer::InputNormalizer;
use crate::nn::policy::{DeterministicPolicy, GaussianConfig, GaussianPolicy, Squash};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const NAME: &str = "bc";

/// Which likelihood the clone maximises.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BcLoss {
    /// Deterministic tanh policy, mean squared error.
    #[default]
    Mse,
    /// Tanh-Gaussian policy, negative log-likelihood.
    GaussianNll,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BcConfig {
    pub loss: BcLoss,
    pub actor: MlpConfig,
    pub lr: f64,
    pub seed: u64,
}

impl Default for BcConfig {
    fn default() -> Self {
        Self {
            loss: BcLoss::Mse,
            actor: MlpConfig::default(),
            lr: 3e-4,
            seed: 0,
        }
    }
}

impl BcConfig {
    pub fn check(&self) -> Result<()> {
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(Error::AgentConfig {
                agent: NAME,
                key: "lr",
                value: self.lr.to_string(),
                message: "learning rates must be positive".into(),
            });
        }
        self.actor.check(NAME, "actor")
    }
}

#[derive(Module, Debug)]
pub enum BcPolicy {
    Deterministic(DeterministicPolicy),
    Gaussian(GaussianPolicy),
}

impl BcPolicy {
    /// Each member's loss (mean squared error, or negative log-likelihood) on its own rows:
    /// inputs `[E, B, ·]` → `[E]`; the single agent's loss at E = 1.
    pub(in crate::agents) fn losses_members(
        &self,
        obs: Tensor<3>,
        goal: Option<Tensor<3>>,
        actions: Tensor<3>,
    ) -> Tensor<1> {
        let [e, _, _] = actions.dims();
        match self {
            Self::Deterministic(p) => mse_members(p.forward_members(obs, goal), actions),
            Self::Gaussian(p) => p
                .log_prob_members(obs, goal, actions)
                .mean_dim(1)
                .reshape([e])
                .neg(),
        }
    }
}

member_nets! {
    /// What one BC step trains: the policy and its optimizer, of one agent (E = 1) or of E
    /// batched members.
    pub(in crate::agents) struct BcNets {
        trained { policy: BcPolicy => optim }
    }
}

/// One BC step for every member (member e on `batches[e]`): the policy minimises the sum of
/// the members' losses. The single agent is E = 1, a batched one E members. Each metric
/// holds one value per member.
pub(in crate::agents) fn bc_step(
    nets: &mut BcNets,
    inputs: &StepInputs<'_, BcConfig>,
    batches: &[Batch],
) -> Result<Vec<(&'static str, Tensor<1>)>> {
    let lr = inputs.each(|c| c.lr);
    let BcNets { policy, optim } = nets;
    let b = inputs.upload(NAME, batches)?;
    let losses = policy.losses_members(b.obs, b.goals, b.actions);
    let mut grads = losses.clone().sum().backward();
    let g = GradientsParams::from_module(&mut grads, &**policy);
    drop(grads);
    policy.replace_with(|m| optim.step(lr, m, g));
    Ok(vec![("bc_loss", losses)])
}

/// The policy of `config.loss` for `members` members (1: the single agent; more: a batched
/// one) with a fresh optimizer.
fn bc_nets(
    config: &BcConfig,
    dims: AgentDims,
    members: usize,
    device: &Device,
    rng: &mut SmallRng,
) -> BcNets {
    BcNets {
        policy: Slot::new(bc_policy(config, dims, members, device, rng)),
        optim: Adam::new(device),
    }
}

fn bc_policy(
    config: &BcConfig,
    dims: AgentDims,
    members: usize,
    device: &Device,
    rng: &mut SmallRng,
) -> BcPolicy {
    let AgentDims {
        obs_dim,
        act_dim,
        goal_dim,
    } = dims;
    match config.loss {
        BcLoss::Mse => BcPolicy::Deterministic(DeterministicPolicy::with_members(
            members,
            obs_dim,
            goal_dim,
            act_dim,
            &config.actor,
            device,
            rng,
        )),
        BcLoss::GaussianNll => {
            let g = GaussianConfig {
                net: config.actor.clone(),
                squash: Squash::TanhSample,
                state_independent_std: false,
                ..GaussianConfig::default()
            };
            BcPolicy::Gaussian(GaussianPolicy::with_members(
                members, obs_dim, goal_dim, act_dim, &g, device, rng,
            ))
        }
    }
}

pub struct Bc {
    pub(in crate::agents) state: MemberState<BcConfig, BcNets>,
}

impl Bc {
    pub fn new(
        config: BcConfig,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Self> {
        config.check()?;
        Ok(Self {
            state: MemberState::new(config, dims, norm, device, bc_nets)?,
        })
    }

    pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Self> {
        member_from_checkpoint(dir, device)
    }

    pub fn config(&self) -> &BcConfig {
        &self.state.config
    }
}

/// What BC acts with.
fn acting(policy: &BcPolicy) -> ActingPolicy<'_> {
    match policy {
        BcPolicy::Deterministic(p) => ActingPolicy::Deterministic(p),
        BcPolicy::Gaussian(p) => ActingPolicy::Gaussian(p),
    }
}

impl_member_agent! {
    Bc, NAME, BcConfig, BcNets, bc_nets, bc_step,
    same_arch(loss, actor),
    impl Agent {
        fn act(&self, obs: &[f32], goals: Option<&[f32]>, deterministic: bool) -> Result<Vec<f32>> {
            let valid = self.state.nets.policy.valid();
            self.state.act_with(NAME, acting(&valid), obs, goals, deterministic)
        }

        fn export_policy(&self) -> Result<crate::planner::mlp::FlatMlp> {
            self.state.export_policy(acting(&self.state.nets.policy.valid()))
        }

        fn param_norms(&self) -> Vec<(&'static str, f32)> {
            vec![("policy", param_norm(&*self.state.nets.policy))]
        }
    }
}
