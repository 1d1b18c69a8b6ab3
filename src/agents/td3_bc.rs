//! TD3+BC.
//!
//! Fujimoto & Gu, "A Minimalist Approach to Offline Reinforcement Learning", NeurIPS 2021
//! (arXiv:2106.06860), on TD3 (Fujimoto, van Hoof, Meger, ICML 2018). Defaults follow the
//! authors' code, CORL's `td3_bc.py` and the HiGOC report's Table 3 (seed 000, §3.2.3).
//!
//! Critic (every step), with target actor π' and target twin critic Q'_1, Q'_2:
//!
//! - ã = clip(π'(s') + clip(ε, −c, c), −1, 1),  ε ~ N(0, σ²)   (σ = 0.2, c = 0.5)
//! - y = r + γ·m·min_i Q'_i(s', ã)                               (m = 1 − done)
//! - L_Q(θ) = Σ_{i=1,2} E_D[(Q_θi(s, a) − y)²]
//!
//! Actor and targets (every `policy_freq` = 2 steps), with λ = α / E_D|Q_θ1(s, π(s))| (α 2.5,
//! the mean taken as a constant):
//!
//! - L_π(φ) = −λ·E_D[Q_θ1(s, π_φ(s))] + E_D[(π_φ(s) − a)²]
//! - θ'_i ← (1 − τ)θ'_i + τθ_i, φ' ← (1 − τ)φ' + τφ   (τ = 0.005)
//!
//! Implementation notes:
//! - Independent work runs on two threads (`rayon::join`): the target y beside the online
//!   Q forward, π(s) beside the critic step, and the critic's Polyak update beside the actor
//!   step. burn's autodiff keeps disjoint graphs apart, and many of an update's small
//!   operations are single-threaded, so this is what lets an update use a second core.
//! - The actor loss uses the critic just updated, so the two losses take separate backward
//!   passes. The actor loss runs through Q1 with frozen (detached) weights: gradients reach
//!   the action, and the critic's weight gradients, which nothing would use, are not computed.
//! - Target networks live off autodiff; the target-policy noise is drawn on the host from the
//!   agent's seeded RNG.
//! - The twin critic is one ensemble network (one batched product per layer).
//! - `act(.., deterministic = false)` adds TD3's exploration noise N(0, 0.1²), clipped to
//!   the action bounds.
//! - The step counter is incremented before the delay test, as in the reference code, so the
//!   first actor update happens on the second step.

use super::{
    Agent, AgentDims, Batch, CheckpointMeta, DeviceBatch, Metrics, Slot, check_norm, ensemble_mse,
    load_module, mse, normal_noise, param_norm, read_actions, read_meta, same_arch, save_module,
    upload_act_inputs, write_checkpoint, write_meta,
};
use crate::error::{Error, Result};
use crate::nn::adam::Adam;
use crate::nn::critic::QEnsemble;
use crate::nn::mlp::MlpConfig;
use crate::nn::normalizer::InputNormalizer;
use crate::nn::policy::DeterministicPolicy;
use crate::nn::polyak::{polyak_update, target_copy};
use crate::nn::tensor2;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Mutex;

pub const NAME: &str = "td3_bc";

/// TD3+BC hyperparameters (paper / CORL / HiGOC Table 3 defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3BcConfig {
    /// γ.
    pub discount: f64,
    /// Polyak rate τ of both targets.
    pub tau: f64,
    /// α in λ = α / E|Q|.
    pub alpha: f64,
    /// σ of the target-policy smoothing noise.
    pub policy_noise: f64,
    /// c, the clip of that noise.
    pub noise_clip: f64,
    /// Actor and targets update every this many critic steps.
    pub policy_freq: u64,
    /// σ of the exploration noise added by `act(.., deterministic = false)`.
    pub expl_noise: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub actor: MlpConfig,
    pub critic: MlpConfig,
    /// Seeds initialisation and all noise.
    pub seed: u64,
}

impl Default for Td3BcConfig {
    fn default() -> Self {
        Self {
            discount: 0.99,
            tau: 0.005,
            alpha: 2.5,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_freq: 2,
            expl_noise: 0.1,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            actor: MlpConfig::default(),
            critic: MlpConfig::default(),
            seed: 0,
        }
    }
}

impl Td3BcConfig {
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
        if self.policy_freq == 0 {
            return bad("policy_freq", "0".into(), "must be at least 1");
        }
        for (key, v) in [
            ("alpha", self.alpha),
            ("policy_noise", self.policy_noise),
            ("noise_clip", self.noise_clip),
            ("expl_noise", self.expl_noise),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(key, v.to_string(), "must be a finite value ≥ 0");
            }
        }
        for (key, lr) in [("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr)] {
            if !(lr > 0.0 && lr.is_finite()) {
                return bad(key, lr.to_string(), "learning rates must be positive");
            }
        }
        self.actor.check(NAME, "actor")?;
        self.critic.check(NAME, "critic")
    }
}

/// −λ·mean(Q) + mean((π − a)²) with λ = α / mean|Q| taken as a constant: `q` `[B]`,
/// `pi`, `actions` `[B, A]` → `[1]`.
pub fn td3_bc_actor_loss(q: Tensor<1>, pi: Tensor<2>, actions: Tensor<2>, alpha: f64) -> Tensor<1> {
    let lambda = q.clone().abs().mean().detach().recip().mul_scalar(alpha);
    mse(pi, actions) - q.mean() * lambda
}

/// The TD3+BC agent.
pub struct Td3Bc {
    config: Td3BcConfig,
    dims: AgentDims,
    norm: InputNormalizer,
    inner: Device,
    /// Autodiff device the networks train on.
    train: Device,
    actor: Slot<DeterministicPolicy>,
    target_actor: Slot<DeterministicPolicy>,
    critic: Slot<QEnsemble>,
    target_critic: Slot<QEnsemble>,
    actor_optim: Adam,
    critic_optim: Adam,
    steps: u64,
    rng: SmallRng,
    act_rng: Mutex<SmallRng>,
}

const ACT_STREAM: u64 = 0x9e37_79b9_7f4a_7c15;
const TRAIN_STREAM: u64 = 0x632b_e59b_d9b4_e019;

impl Td3Bc {
    pub fn new(
        config: Td3BcConfig,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Self> {
        config.check()?;
        check_norm(&norm, dims)?;
        let train = device.clone().autodiff();
        let mut rng = SmallRng::seed_from_u64(config.seed);
        let AgentDims {
            obs_dim,
            act_dim,
            goal_dim,
        } = dims;
        let actor =
            DeterministicPolicy::new(obs_dim, goal_dim, act_dim, &config.actor, &train, &mut rng);
        let critic = QEnsemble::twin(obs_dim, goal_dim, act_dim, &config.critic, &train, &mut rng);
        Ok(Self {
            rng: SmallRng::seed_from_u64(config.seed ^ TRAIN_STREAM),
            act_rng: Mutex::new(SmallRng::seed_from_u64(config.seed ^ ACT_STREAM)),
            target_actor: Slot::new(target_copy(&actor)),
            target_critic: Slot::new(target_copy(&critic)),
            actor: Slot::new(actor),
            critic: Slot::new(critic),
            config,
            dims,
            norm,
            inner: device.clone().without_autodiff(),
            train: train.clone(),
            actor_optim: Adam::new(&train),
            critic_optim: Adam::new(&train),
            steps: 0,
        })
    }

    pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Self> {
        let meta: CheckpointMeta<Td3BcConfig> = read_meta(dir, NAME, None)?;
        let mut agent = Self::new(meta.config, meta.dims, meta.normalizer, device)?;
        agent.load(dir)?;
        Ok(agent)
    }

    pub fn config(&self) -> &Td3BcConfig {
        &self.config
    }

    pub fn critic(&self) -> &QEnsemble {
        &self.critic
    }
}

impl Agent for Td3Bc {
    fn name(&self) -> &'static str {
        NAME
    }

    fn dims(&self) -> AgentDims {
        self.dims
    }

    fn steps(&self) -> u64 {
        self.steps
    }

    fn update(&mut self, batch: &Batch) -> Result<Metrics> {
        batch.check(NAME, self.dims)?;
        let c = &self.config;
        let (rows, act_dim) = (batch.batch_size, self.dims.act_dim);
        let b = DeviceBatch::upload(batch, &self.norm, &self.inner);
        // The target-policy noise of update k comes from a stream seeded by (seed, k), the
        // same stream `load` restores, so a resumed run draws exactly the noise it would have.
        self.rng = SmallRng::seed_from_u64(c.seed ^ TRAIN_STREAM ^ self.steps);
        self.steps += 1;
        let actor_turn = self.steps % c.policy_freq == 0;
        let noise = normal_noise(
            &mut self.rng,
            rows,
            act_dim,
            c.policy_noise as f32,
            Some(c.noise_clip as f32),
        );
        let noise = tensor2(&noise, rows, act_dim, &self.inner);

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

        // Critic step, with the target y and the online Q forward on two threads; alongside
        // it, π(s) for the actor step (the actor loss needs the updated critic, π does not).
        let ((critic_loss, q_mean), pi) = rayon::join(
            || {
                let (y, qs) = rayon::join(
                    || {
                        let next_action =
                            (target_actor.forward(b.next_obs.clone(), b.goals.clone()) + noise)
                                .clamp(-1.0, 1.0);
                        let target_q =
                            target_critic.min(b.next_obs.clone(), b.goals.clone(), next_action);
                        b.rewards.clone() + b.masks.clone() * target_q.mul_scalar(c.discount)
                    },
                    || critic.forward(b.obs.clone(), b.goals.clone(), b.actions.clone()),
                );
                let loss = ensemble_mse(qs.clone(), y);
                let mut grads = loss.backward();
                let g = GradientsParams::from_module(&mut grads, &**critic);
                drop(grads);
                critic.replace_with(|m| critic_optim.step(c.critic_lr, m, g));
                (loss, qs.mean())
            },
            || actor_turn.then(|| actor.forward(b.obs.clone(), b.goals.clone())),
        );

        let mut m = Metrics::default();
        m.push("critic_loss", critic_loss);
        m.push("q_mean", q_mean);

        // Delayed actor step through the updated critic's Q1, and the target updates (the
        // critic's target runs beside the actor step).
        if let Some(pi) = pi {
            let critic = &**critic;
            let ((), (actor_loss, bc_mse, pi_q_mean)) = rayon::join(
                || target_critic.replace_with(|t| polyak_update(t, critic, c.tau)),
                || {
                    let q = critic.head_frozen(0, b.obs.clone(), b.goals.clone(), pi.clone());
                    let loss = td3_bc_actor_loss(q.clone(), pi.clone(), b.actions.clone(), c.alpha);
                    let mut grads = loss.backward();
                    let g = GradientsParams::from_module(&mut grads, &**actor);
                    drop(grads);
                    actor.replace_with(|m| actor_optim.step(c.actor_lr, m, g));
                    target_actor.replace_with(|t| polyak_update(t, &**actor, c.tau));
                    (loss, mse(pi, b.actions.clone()), q.mean())
                },
            );
            m.push("actor_loss", actor_loss);
            m.push("bc_mse", bc_mse);
            m.push("pi_q_mean", pi_q_mean);
        }
        Ok(m)
    }

    fn export_value(&self) -> Result<crate::planner::ValueModel> {
        super::export_policy_value(&self.norm, &self.actor.net, self.dims.act_dim, &self.critic)
    }

    fn act(&self, obs: &[f32], goals: Option<&[f32]>, deterministic: bool) -> Result<Vec<f32>> {
        let (rows, obs, goals) =
            upload_act_inputs(NAME, self.dims, &self.norm, obs, goals, &self.inner)?;
        let mut actions = self.actor.valid().forward(obs, goals);
        if !deterministic && self.config.expl_noise > 0.0 {
            let noise = {
                let mut rng = self.act_rng.lock().unwrap_or_else(|e| e.into_inner());
                normal_noise(
                    &mut *rng,
                    rows,
                    self.dims.act_dim,
                    self.config.expl_noise as f32,
                    None,
                )
            };
            actions =
                (actions + tensor2(&noise, rows, self.dims.act_dim, &self.inner)).clamp(-1.0, 1.0);
        }
        read_actions(actions)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        write_checkpoint(dir, |tmp| {
            let meta = CheckpointMeta::new(
                NAME,
                self.dims,
                self.steps,
                self.config.seed,
                &self.config,
                &self.norm,
            );
            write_meta(tmp, &meta)?;
            save_module(&*self.actor, tmp, "actor.bpk")?;
            save_module(&*self.target_actor, tmp, "target_actor.bpk")?;
            save_module(&*self.critic, tmp, "critic.bpk")?;
            save_module(&*self.target_critic, tmp, "target_critic.bpk")?;
            self.actor_optim
                .save_moments(&*self.actor, &tmp.join("actor.adam"))?;
            self.critic_optim
                .save_moments(&*self.critic, &tmp.join("critic.adam"))?;
            Ok(())
        })
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        let meta: CheckpointMeta<Td3BcConfig> = read_meta(dir, NAME, Some(self.dims))?;
        same_arch(dir, "actor", &self.config.actor, &meta.config.actor)?;
        same_arch(dir, "critic", &self.config.critic, &meta.config.critic)?;
        let actor = load_module((*self.actor).clone(), dir, "actor.bpk")?;
        let target_actor = load_module((*self.target_actor).clone(), dir, "target_actor.bpk")?;
        let critic = load_module((*self.critic).clone(), dir, "critic.bpk")?;
        let target_critic = load_module((*self.target_critic).clone(), dir, "target_critic.bpk")?;
        // Everything is read before anything is replaced: a failed load changes nothing.
        let (mut actor_optim, mut critic_optim) = (Adam::new(&self.train), Adam::new(&self.train));
        actor_optim.load_moments(&actor, &dir.join("actor.adam"))?;
        critic_optim.load_moments(&critic, &dir.join("critic.adam"))?;
        self.actor = Slot::new(actor);
        self.target_actor = Slot::new(target_actor);
        self.critic = Slot::new(critic);
        self.target_critic = Slot::new(target_critic);
        (self.actor_optim, self.critic_optim) = (actor_optim, critic_optim);
        self.norm = meta.normalizer;
        self.steps = meta.steps;
        self.rng = SmallRng::seed_from_u64(self.config.seed ^ TRAIN_STREAM ^ self.steps);
        *self.act_rng.lock().unwrap_or_else(|e| e.into_inner()) =
            SmallRng::seed_from_u64(self.config.seed ^ ACT_STREAM ^ self.steps);
        Ok(())
    }

    fn param_norms(&self) -> Vec<(&'static str, f32)> {
        vec![
            ("actor", param_norm(&*self.actor)),
            ("target_actor", param_norm(&*self.target_actor)),
            ("critic", param_norm(&*self.critic)),
            ("target_critic", param_norm(&*self.target_critic)),
        ]
    }
}
