//! Policies: a deterministic tanh policy and a Gaussian policy with two squashing modes.
//!
//! Every policy is goal-conditioned in the same way: its input is `[obs | goal]` (goal_dim 0
//! means no goal), and its actions lie in [-1, 1]^act_dim.
//!
//! Gaussian squashing modes:
//! - [`Squash::TanhSample`] (SAC/CQL, "tanh-Gaussian"): u ~ N(μ(s), σ(s)), a = tanh(u), and
//!   log π(a|s) = Σ_j [log N(u_j; μ_j, σ_j) − log(1 − tanh²(u_j))], with the correction
//!   written stably as log(1 − tanh²u) = 2(log 2 − u − softplus(−2u)). The log-prob of a
//!   dataset action inverts the squash, u = atanh(a), after clamping a to ±(1 − 1e-6).
//! - [`Squash::TanhMean`] (CORL's IQL actor): μ(s) = tanh(net(s)), a ~ N(μ, σ) clipped to
//!   [-1, 1], and log π(a|s) = Σ_j log N(a_j; μ_j, σ_j), with no correction because the sample
//!   itself is not squashed.
//!
//! The log-std is either a second head of the network (state-dependent) or a free parameter
//! vector initialised to 0 (state-independent, IQL); both are clamped to [−20, 2] (CORL's
//! LOG_STD_MIN/MAX). Optionally ([`GaussianConfig::log_std_affine`], CORL's CQL actor) a
//! learnable affine m·x + o with one scalar pair per member maps it before the clamp
//! ([`LogStdAffine`]). The network's layers are drawn by [`GaussianConfig::init`] (PyTorch's
//! `nn.Linear` default unless set).

use super::init::MlpInit;
use super::mlp::{Mlp, MlpConfig};
use super::net_input;
use burn::module::{Module, Param};
use burn::tensor::activation;
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use serde::{Deserialize, Serialize};

pub const LOG_STD_MIN: f64 = -20.0;
pub const LOG_STD_MAX: f64 = 2.0;
const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_7;
const LN_2: f64 = std::f64::consts::LN_2;

/// Σ_j log N(x_j; μ_j, exp(log_std_j)) over the last axis: `[B, A]` → `[B]`.
pub fn gaussian_log_prob(x: Tensor<2>, mean: Tensor<2>, log_std: Tensor<2>) -> Tensor<1> {
    let z = (x - mean) / log_std.clone().exp();
    let per_dim = z.square().mul_scalar(-0.5) - log_std - HALF_LOG_2PI;
    per_dim.sum_dim(1).squeeze_dim::<1>(1)
}

/// Σ_j log(1 − tanh²(u_j)) over the last axis, computed as 2(log 2 − u − softplus(−2u)) so it
/// stays finite where tanh saturates: `[B, A]` → `[B]`.
pub fn tanh_log_det(u: Tensor<2>) -> Tensor<1> {
    let sp = activation::softplus(u.clone().mul_scalar(-2.0), 1.0);
    (u.neg() - sp + LN_2)
        .mul_scalar(2.0)
        .sum_dim(1)
        .squeeze_dim::<1>(1)
}

/// log π(tanh(u)) for u ~ N(mean, exp(log_std)): the Gaussian log-density minus the tanh
/// Jacobian term. `[B, A]` → `[B]`.
pub fn tanh_gaussian_log_prob(u: Tensor<2>, mean: Tensor<2>, log_std: Tensor<2>) -> Tensor<1> {
    gaussian_log_prob(u.clone(), mean, log_std) - tanh_log_det(u)
}

/// Deterministic policy a = tanh(net([s | g])) (TD3+BC, BC-MSE, deterministic IQL).
#[derive(Module, Debug)]
pub struct DeterministicPolicy {
    pub net: Mlp,
    pub obs_dim: usize,
    pub goal_dim: usize,
    pub act_dim: usize,
}

impl DeterministicPolicy {
    pub fn new(
        obs_dim: usize,
        goal_dim: usize,
        act_dim: usize,
        config: &MlpConfig,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        Self::with_members(1, obs_dim, goal_dim, act_dim, config, device, rng)
    }

    /// `members` independent policies (batched agents, one per member).
    pub fn with_members(
        members: usize,
        obs_dim: usize,
        goal_dim: usize,
        act_dim: usize,
        config: &MlpConfig,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        Self {
            net: Mlp::new(obs_dim + goal_dim, act_dim, config, members, device, rng),
            obs_dim,
            goal_dim,
            act_dim,
        }
    }

    /// Per-member inputs `[E, B, ·]` → `[E, B, act]`.
    pub fn forward_members(&self, obs: Tensor<3>, goal: Option<Tensor<3>>) -> Tensor<3> {
        activation::tanh(self.net.forward(net_input(obs, goal, None, self.goal_dim)))
    }

    /// `[B, obs]`, `[B, goal]` → `[B, act]` in [-1, 1].
    pub fn forward(&self, obs: Tensor<2>, goal: Option<Tensor<2>>) -> Tensor<2> {
        activation::tanh(self.net.forward2(net_input(obs, goal, None, self.goal_dim)))
    }
}

/// Where the tanh goes in a Gaussian policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Squash {
    /// a = tanh(u), u ~ N(μ, σ); log-prob with the tanh correction (SAC, CQL).
    #[default]
    TanhSample,
    /// μ = tanh(net), a = clip(N(μ, σ), −1, 1); plain Gaussian log-prob (CORL IQL).
    TanhMean,
}

/// Gaussian policy configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaussianConfig {
    pub net: MlpConfig,
    pub squash: Squash,
    /// A free log-std vector (IQL) instead of a second network head.
    pub state_independent_std: bool,
    /// How the network's layers are drawn.
    pub init: MlpInit,
    /// A learnable affine on the log-std before the clamp, starting at these values (`None`:
    /// the log-std as the network or the free vector gives it).
    pub log_std_affine: Option<LogStdAffineConfig>,
}

impl Default for GaussianConfig {
    fn default() -> Self {
        Self {
            net: MlpConfig::default(),
            squash: Squash::TanhSample,
            state_independent_std: false,
            init: MlpInit::default(),
            log_std_affine: None,
        }
    }
}

/// The starting values of a [`LogStdAffine`] (CORL's CQL actor: 1 and −1).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogStdAffineConfig {
    pub multiplier: f32,
    pub offset: f32,
}

/// log σ = multiplier·x + offset, two learnable scalars per member (CORL's
/// `TanhGaussianPolicy.log_std_multiplier` and `.log_std_offset`), held as one `[members, 2]`
/// parameter: row e is member e's (multiplier, offset), so stacking members concatenates
/// their rows and member e is row e.
#[derive(Module, Debug)]
pub struct LogStdAffine {
    pub value: Param<Tensor<2>>,
}

impl LogStdAffine {
    pub fn new(members: usize, init: LogStdAffineConfig, device: &Device) -> Self {
        let rows = [init.multiplier, init.offset].repeat(members);
        Self {
            value: Param::from_data(TensorData::new(rows, [members, 2]), device),
        }
    }

    /// The members' multipliers: `[members]`.
    pub fn multiplier(&self) -> Tensor<1> {
        self.column(0)
    }

    /// The members' offsets: `[members]`.
    pub fn offset(&self) -> Tensor<1> {
        self.column(1)
    }

    fn column(&self, c: usize) -> Tensor<1> {
        let [e, _] = self.value.dims();
        self.value.val().narrow(1, c, 1).reshape([e])
    }

    /// Member e's affine on `x[e]` of per-member `x` `[E, ·, ·]`.
    fn apply(&self, x: Tensor<3>) -> Tensor<3> {
        let [e, _, _] = x.dims();
        let v = self.value.val();
        let m = v.clone().narrow(1, 0, 1).reshape([e, 1, 1]);
        let o = v.narrow(1, 1, 1).reshape([e, 1, 1]);
        x * m + o
    }
}

/// Gaussian policy over [-1, 1] actions, see the module docs for the two squashing modes.
#[derive(Module, Debug)]
pub struct GaussianPolicy {
    /// Outputs the mean (and the log-std when it is state-dependent).
    pub net: Mlp,
    /// `[act]`, present when the log-std is state-independent.
    pub log_std: Option<Param<Tensor<1>>>,
    /// Present with [`GaussianConfig::log_std_affine`].
    pub log_std_affine: Option<LogStdAffine>,
    #[module(skip)]
    pub squash: Squash,
    pub obs_dim: usize,
    pub goal_dim: usize,
    pub act_dim: usize,
}

/// Mean and clamped log-std, both `[B, act]`; for `TanhMean` the mean is already squashed.
pub struct GaussianParams {
    pub mean: Tensor<2>,
    pub log_std: Tensor<2>,
}

impl GaussianPolicy {
    pub fn new(
        obs_dim: usize,
        goal_dim: usize,
        act_dim: usize,
        config: &GaussianConfig,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        Self::with_members(1, obs_dim, goal_dim, act_dim, config, device, rng)
    }

    /// `members` independent policies (batched agents); a free log-std is `[members·act]`.
    pub fn with_members(
        members: usize,
        obs_dim: usize,
        goal_dim: usize,
        act_dim: usize,
        config: &GaussianConfig,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        let heads = if config.state_independent_std {
            act_dim
        } else {
            2 * act_dim
        };
        let d_in = obs_dim + goal_dim;
        let net = Mlp::with_init(d_in, heads, &config.net, members, config.init, device, rng);
        let n = members * act_dim;
        let log_std = config
            .state_independent_std
            .then(|| Param::from_data(TensorData::new(vec![0.0f32; n], [n]), device));
        let log_std_affine = config
            .log_std_affine
            .map(|init| LogStdAffine::new(members, init, device));
        Self {
            net,
            log_std,
            log_std_affine,
            squash: config.squash,
            obs_dim,
            goal_dim,
            act_dim,
        }
    }

    pub fn params(&self, obs: Tensor<2>, goal: Option<Tensor<2>>) -> GaussianParams {
        let out = self.net.forward2(net_input(obs, goal, None, self.goal_dim));
        let [b, _] = out.dims();
        let a = self.act_dim;
        let (raw_mean, log_std) = match &self.log_std {
            Some(p) => (out, p.val().reshape([1, a]).expand([b, a])),
            None => (out.clone().narrow(1, 0, a), out.narrow(1, a, a)),
        };
        let mean = match self.squash {
            Squash::TanhSample => raw_mean,
            Squash::TanhMean => activation::tanh(raw_mean),
        };
        let log_std = match &self.log_std_affine {
            Some(affine) => affine.apply(log_std.unsqueeze::<3>()).reshape([b, a]),
            None => log_std,
        };
        GaussianParams {
            mean,
            log_std: log_std.clamp(LOG_STD_MIN, LOG_STD_MAX),
        }
    }

    /// [`GaussianPolicy::params`] of every member's rows, side by side: inputs `[E, B, ·]` →
    /// mean and log-std `[E·B, act]` (member e's rows at e·B..(e+1)·B).
    fn params_members(&self, obs: Tensor<3>, goal: Option<Tensor<3>>) -> GaussianParams {
        let [e, b, _] = obs.dims();
        let a = self.act_dim;
        let out = self.net.forward(net_input(obs, goal, None, self.goal_dim));
        let (raw_mean, log_std) = match &self.log_std {
            Some(p) => (out, p.val().reshape([e, 1, a]).expand([e, b, a])),
            None => (out.clone().narrow(2, 0, a), out.narrow(2, a, a)),
        };
        let log_std = match &self.log_std_affine {
            Some(affine) => affine.apply(log_std),
            None => log_std,
        };
        let flat = |t: Tensor<3>| t.reshape([e * b, a]);
        let mean = match self.squash {
            Squash::TanhSample => flat(raw_mean),
            Squash::TanhMean => activation::tanh(flat(raw_mean)),
        };
        GaussianParams {
            mean,
            log_std: flat(log_std).clamp(LOG_STD_MIN, LOG_STD_MAX),
        }
    }

    /// log π(a) under `p` of actions in [-1, 1]: `[B]`.
    fn log_prob_under(&self, p: GaussianParams, actions: Tensor<2>) -> Tensor<1> {
        match self.squash {
            Squash::TanhSample => {
                let u = actions.clamp(-1.0 + 1e-6, 1.0 - 1e-6).atanh();
                tanh_gaussian_log_prob(u, p.mean, p.log_std)
            }
            Squash::TanhMean => gaussian_log_prob(actions, p.mean, p.log_std),
        }
    }

    /// A reparameterised sample under `p` from standard-normal `noise`: (actions, log-probs).
    fn sample_under(&self, p: GaussianParams, noise: Tensor<2>) -> (Tensor<2>, Tensor<1>) {
        let u = p.mean.clone() + noise * p.log_std.clone().exp();
        match self.squash {
            Squash::TanhSample => {
                let log_prob = tanh_gaussian_log_prob(u.clone(), p.mean, p.log_std);
                (activation::tanh(u), log_prob)
            }
            Squash::TanhMean => {
                let log_prob = gaussian_log_prob(u.clone(), p.mean, p.log_std);
                (u.clamp(-1.0, 1.0), log_prob)
            }
        }
    }

    /// Per-member log π(a|s, g): inputs `[E, B, ·]` → `[E, B]` (E = the ensemble size).
    pub fn log_prob_members(
        &self,
        obs: Tensor<3>,
        goal: Option<Tensor<3>>,
        actions: Tensor<3>,
    ) -> Tensor<2> {
        let [e, b, a] = actions.dims();
        let p = self.params_members(obs, goal);
        self.log_prob_under(p, actions.reshape([e * b, a]))
            .reshape([e, b])
    }

    /// Per-member [`GaussianPolicy::sample`]: inputs and noise `[E, B, ·]` → actions
    /// `[E, B, act]` and log-probs `[E, B]`.
    pub fn sample_members(
        &self,
        obs: Tensor<3>,
        goal: Option<Tensor<3>>,
        noise: Tensor<3>,
    ) -> (Tensor<3>, Tensor<2>) {
        let [e, b, a] = noise.dims();
        let p = self.params_members(obs, goal);
        let (actions, log_prob) = self.sample_under(p, noise.reshape([e * b, a]));
        (actions.reshape([e, b, a]), log_prob.reshape([e, b]))
    }

    /// log π(a|s, g) of given actions in [-1, 1]: `[B]`.
    pub fn log_prob(
        &self,
        obs: Tensor<2>,
        goal: Option<Tensor<2>>,
        actions: Tensor<2>,
    ) -> Tensor<1> {
        self.log_prob_under(self.params(obs, goal), actions)
    }

    /// Reparameterised sample from standard-normal `noise` `[B, act]`: (actions, log-probs).
    pub fn sample(
        &self,
        obs: Tensor<2>,
        goal: Option<Tensor<2>>,
        noise: Tensor<2>,
    ) -> (Tensor<2>, Tensor<1>) {
        self.sample_under(self.params(obs, goal), noise)
    }

    /// The mode of the squashed distribution: tanh(μ) (TanhSample) or μ (TanhMean).
    pub fn deterministic(&self, obs: Tensor<2>, goal: Option<Tensor<2>>) -> Tensor<2> {
        let p = self.params(obs, goal);
        match self.squash {
            Squash::TanhSample => activation::tanh(p.mean),
            Squash::TanhMean => p.mean,
        }
    }
}
