//! TD3: Twin Delayed Deep Deterministic policy gradient, for online training.
//!
//! Fujimoto, van Hoof, Meger, "Addressing Function Approximation Error in Actor-Critic
//! Methods", ICML 2018 (arXiv:1802.09477). Defaults follow the authors' updated code
//! (`TD3.py`: 256-256 networks, lr 3e-4, batch 256, 25k random warm-up steps in their
//! `main.py`), which HIRO's two levels override (seed 001 / Nachum et al. 2018: actor lr 1e-4,
//! critic lr 1e-3, 300-300; see `hiro.rs`).
//!
//! Critic (every step), with target actor π' and target twin critic Q'_1, Q'_2:
//!
//! - ã = clip(π'(s', g') + clip(ε, −c, c), −1, 1),  ε ~ N(0, σ²)   (σ = 0.2, c = 0.5)
//! - y = r + γ·m·min_i Q'_i(s', g', ã)                                (m = 1 − terminal)
//! - L_Q(θ) = Σ_{i=1,2} E[(Q_θi(s, g, a) − y)²]
//!
//! Actor and targets (every `policy_freq` = 2 steps):
//!
//! - L_π(φ) = −E[Q_θ1(s, g, π_φ(s, g))]
//! - θ'_i ← (1 − τ)θ'_i + τθ_i, φ' ← (1 − τ)φ' + τφ   (τ = 0.005)
//!
//! Behaviour: a = clip(π(s, g) + N(0, 0.1²), −1, 1) (`act(.., deterministic = false)`).
//!
//! The goal g is optional (goal_dim 0: plain TD3). When goal-conditioned, the goal that
//! conditions s' may differ from the one that conditions s: HIRO's low level bootstraps from
//! the transitioned goal g' = h(s, g, s'). [`Td3::update_with_next_goals`] takes g'
//! explicitly; [`Agent::update`] uses g' = g (the convention of [`Batch`]).
//!
//! Implementation: the networks, optimizers, update schedule, noise streams and checkpoint
//! layout are [`Td3Core`] (also HIRO's two levels); the networks ([`Td3Nets`]), acting and
//! checkpoint files are shared with TD3+BC (`td3_bc.rs`), which differs only in its actor
//! loss; see that file's notes on threading, frozen-critic actor gradients and seeding.

use super::batched::member_agent::{MemberNets, member_nets};
use super::{
    Agent, AgentDims, Batch, CheckpointMeta, DeviceBatch, Metrics, Slot, act_rng, branches,
    check_norm, ensemble_mse, normal_noise, param_norm, read_actions, read_meta, same_arch,
    update_rng, upload_act_inputs, write_checkpoint, write_meta,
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
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Mutex;

pub const NAME: &str = "td3";

/// TD3 hyperparameters (paper / authors' code defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Config {
    /// γ.
    pub discount: f64,
    /// Polyak rate τ of both targets.
    pub tau: f64,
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

impl Default for Td3Config {
    fn default() -> Self {
        Self {
            discount: 0.99,
            tau: 0.005,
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

impl Td3Config {
    /// HIRO's per-level defaults (Nachum et al. 2018 §C): actor lr 1e-4, critic lr 1e-3,
    /// 300-300 networks; the rest as TD3.
    pub fn hiro_level() -> Self {
        Self {
            actor_lr: 1e-4,
            critic_lr: 1e-3,
            actor: MlpConfig::new(&[300, 300]),
            critic: MlpConfig::new(&[300, 300]),
            ..Self::default()
        }
    }

    pub fn check(&self) -> Result<()> {
        self.hyper().check(NAME)?;
        self.actor.check(NAME, "actor")?;
        self.critic.check(NAME, "critic")
    }

    pub(crate) fn hyper(&self) -> Td3Hyper {
        Td3Hyper {
            discount: self.discount,
            tau: self.tau,
            policy_noise: self.policy_noise,
            noise_clip: self.noise_clip,
            policy_freq: self.policy_freq,
            expl_noise: self.expl_noise,
            actor_lr: self.actor_lr,
            critic_lr: self.critic_lr,
        }
    }
}

/// The scalar hyperparameters TD3 and TD3+BC share.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Td3Hyper {
    pub discount: f64,
    pub tau: f64,
    pub policy_noise: f64,
    pub noise_clip: f64,
    pub policy_freq: u64,
    pub expl_noise: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
}

impl Td3Hyper {
    pub(crate) fn check(&self, agent: &'static str) -> Result<()> {
        let bad = |key: &'static str, value: String, message: &str| {
            Err(Error::AgentConfig {
                agent,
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
        Ok(())
    }
}

/// y = r + γ·m·min_i Q'_i(s', g', clip(π'(s', g') + ε, −1, 1)): TD3's clipped double-Q
/// target with target-policy smoothing (`noise` is ε, already clipped). `[B]`.
pub fn td3_target(
    target_actor: &DeterministicPolicy,
    target_critic: &QEnsemble,
    next_obs: Tensor<2>,
    next_goals: Option<Tensor<2>>,
    rewards: Tensor<1>,
    masks: Tensor<1>,
    noise: Tensor<2>,
    discount: f64,
) -> Tensor<1> {
    let next_action =
        (target_actor.forward(next_obs.clone(), next_goals.clone()) + noise).clamp(-1.0, 1.0);
    let target_q = target_critic.min(next_obs, next_goals, next_action);
    rewards + masks * target_q.mul_scalar(discount)
}

/// TD3's actor loss −mean Q_1(s, π(s)): `q` `[B]` → `[1]`.
pub fn td3_actor_loss(q: Tensor<1>) -> Tensor<1> {
    q.mean().neg()
}

/// TD3's machinery: actor, twin critic, their targets and optimizers, the step counter and the
/// seeded noise streams. TD3 (and so HIRO's levels) is this plus a config and an actor loss.
pub(crate) struct Td3Core {
    pub dims: AgentDims,
    pub norm: InputNormalizer,
    pub inner: Device,
    /// Autodiff device the networks train on.
    pub train: Device,
    pub nets: Td3Nets,
    pub steps: u64,
    pub(in crate::agents) seed: u64,
    pub(in crate::agents) act_rng: Mutex<SmallRng>,
}

member_nets! {
    /// What a TD3 step trains (TD3, HIRO's levels, TD3+BC): the actor and the twin critic
    /// with their optimizers and target copies, of one agent or of E batched members (heads
    /// 2e and 2e+1 of the critics are member e's twin).
    pub(crate) struct Td3Nets {
        trained {
            actor: DeterministicPolicy => actor_optim,
            critic: QEnsemble => critic_optim,
        }
        targets { target_actor: DeterministicPolicy, target_critic: QEnsemble }
    }
}

/// TD3's actor and twin critic for `members` agents side by side (1: one agent), drawn from
/// `rng` in the order a single agent draws them (actor, then critic), with fresh optimizers
/// and the target copies.
pub(in crate::agents) fn td3_networks(
    dims: AgentDims,
    actor_cfg: &MlpConfig,
    critic_cfg: &MlpConfig,
    members: usize,
    device: &Device,
    rng: &mut SmallRng,
) -> Td3Nets {
    let AgentDims {
        obs_dim,
        act_dim,
        goal_dim,
    } = dims;
    let actor = DeterministicPolicy::with_members(
        members, obs_dim, goal_dim, act_dim, actor_cfg, device, rng,
    );
    let critic = QEnsemble::new(
        2 * members,
        obs_dim,
        goal_dim,
        act_dim,
        critic_cfg,
        device,
        rng,
    );
    Td3Nets {
        target_actor: Slot::new(target_copy(&actor)),
        target_critic: Slot::new(target_copy(&critic)),
        actor: Slot::new(actor),
        critic: Slot::new(critic),
        actor_optim: Adam::new(device),
        critic_optim: Adam::new(device),
    }
}

/// A deterministic policy's `[B, act_dim]` actions: π(s) when `deterministic`, otherwise with
/// N(0, `expl_noise`²) from the agent's acting stream `act_rng` added and clipped to [−1, 1].
pub(in crate::agents) fn td3_actions(
    actor: &DeterministicPolicy,
    obs: Tensor<2>,
    goals: Option<Tensor<2>>,
    act_dim: usize,
    deterministic: bool,
    expl_noise: f64,
    act_rng: &Mutex<SmallRng>,
) -> Tensor<2> {
    let actions = actor.forward(obs, goals);
    if deterministic || expl_noise <= 0.0 {
        return actions;
    }
    let [rows, _] = actions.dims();
    let noise = {
        let mut rng = act_rng.lock().unwrap_or_else(|e| e.into_inner());
        normal_noise(&mut *rng, rows, act_dim, expl_noise as f32, None)
    };
    (actions.clone() + tensor2(&noise, rows, act_dim, &actions.device())).clamp(-1.0, 1.0)
}

impl Td3Core {
    pub(crate) fn new(
        dims: AgentDims,
        norm: InputNormalizer,
        actor_cfg: &MlpConfig,
        critic_cfg: &MlpConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        check_norm(&norm, dims)?;
        let train = device.clone().autodiff();
        let mut rng = SmallRng::seed_from_u64(seed);
        let nets = td3_networks(dims, actor_cfg, critic_cfg, 1, &train, &mut rng);
        Ok(Self {
            act_rng: act_rng(seed, 0),
            nets,
            dims,
            norm,
            inner: device.clone().without_autodiff(),
            train,
            steps: 0,
            seed,
        })
    }

    /// One TD3 step: the critic on every call, the actor ([`td3_actor_loss`]) and the targets
    /// every `policy_freq` calls. `next_goals` (`[B, goal_dim]`, raw) condition s' when given, else
    /// the batch's goals do.
    pub(crate) fn update(
        &mut self,
        name: &'static str,
        h: &Td3Hyper,
        batch: &Batch,
        next_goals: Option<&[f32]>,
    ) -> Result<Metrics> {
        batch.check(name, self.dims)?;
        let (rows, act_dim, goal_dim) = (batch.batch_size, self.dims.act_dim, self.dims.goal_dim);
        let next_goals = match next_goals {
            Some(g) if goal_dim > 0 && g.len() == rows * goal_dim => Some(tensor2(
                &self.norm.goal.normalized(g),
                rows,
                goal_dim,
                &self.inner,
            )),
            Some(g) => {
                return Err(Error::AgentInput {
                    agent: name,
                    field: "next_goals",
                    expected: rows * goal_dim,
                    got: g.len(),
                    what: format!("{rows} rows of {goal_dim} (the goals that condition s')"),
                });
            }
            None => None,
        };
        let b = DeviceBatch::upload(batch, &self.norm, &self.inner);
        let next_goals = next_goals.or_else(|| b.goals.clone());
        // The target-policy noise of update k comes from a stream seeded by (seed, k), the
        // same stream `load` restores, so a resumed run draws exactly the noise it would have.
        let mut rng = update_rng(self.seed, self.steps);
        self.steps += 1;
        let actor_turn = self.steps % h.policy_freq == 0;
        let noise = normal_noise(
            &mut rng,
            rows,
            act_dim,
            h.policy_noise as f32,
            Some(h.noise_clip as f32),
        );
        let noise = tensor2(&noise, rows, act_dim, &self.inner);

        let (actor, actor_optim, target_actor) = (
            &mut self.nets.actor,
            &mut self.nets.actor_optim,
            &mut self.nets.target_actor,
        );
        let (critic, critic_optim, target_critic) = (
            &mut self.nets.critic,
            &mut self.nets.critic_optim,
            &mut self.nets.target_critic,
        );
        let b = &b;

        // Critic step, with the target y and the online Q forward on two threads; alongside
        // it, π(s) for the actor step (the actor loss needs the updated critic, π does not).
        let ((critic_loss, q_mean), pi) = branches(
            &self.inner,
            || {
                let (y, qs) = branches(
                    &self.inner,
                    || {
                        td3_target(
                            target_actor,
                            target_critic,
                            b.next_obs.clone(),
                            next_goals,
                            b.rewards.clone(),
                            b.masks.clone(),
                            noise,
                            h.discount,
                        )
                    },
                    || critic.forward(b.obs.clone(), b.goals.clone(), b.actions.clone()),
                );
                let loss = ensemble_mse(qs.clone(), y);
                let mut grads = loss.backward();
                let g = GradientsParams::from_module(&mut grads, &**critic);
                drop(grads);
                critic.replace_with(|m| critic_optim.step(h.critic_lr, m, g));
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
            let ((), (loss, pi_q_mean)) = branches(
                &self.inner,
                || target_critic.replace_with(|t| polyak_update(t, critic, h.tau)),
                || {
                    let q = critic.head_frozen(0, b.obs.clone(), b.goals.clone(), pi);
                    let loss = td3_actor_loss(q.clone());
                    let mut grads = loss.backward();
                    let g = GradientsParams::from_module(&mut grads, &**actor);
                    drop(grads);
                    actor.replace_with(|m| actor_optim.step(h.actor_lr, m, g));
                    target_actor.replace_with(|t| polyak_update(t, &**actor, h.tau));
                    (loss, q.mean())
                },
            );
            m.push("actor_loss", loss);
            m.push("pi_q_mean", pi_q_mean);
        }
        Ok(m)
    }

    pub(crate) fn act(
        &self,
        name: &'static str,
        expl_noise: f64,
        obs: &[f32],
        goals: Option<&[f32]>,
        deterministic: bool,
    ) -> Result<Vec<f32>> {
        let (_, obs, goals) =
            upload_act_inputs(name, self.dims, &self.norm, obs, goals, &self.inner)?;
        read_actions(td3_actions(
            &self.nets.actor.valid(),
            obs,
            goals,
            self.dims.act_dim,
            deterministic,
            expl_noise,
            &self.act_rng,
        ))
    }

    pub(crate) fn save<C: Serialize + Clone>(
        &self,
        name: &'static str,
        config: &C,
        dir: &Path,
    ) -> Result<()> {
        write_checkpoint(dir, |tmp| {
            let meta =
                CheckpointMeta::new(name, self.dims, self.steps, self.seed, config, &self.norm);
            write_meta(tmp, &meta)?;
            self.nets.save(tmp)
        })
    }

    /// Loads a checkpoint written by [`Td3Core::save`] under `name`, after checking that its
    /// network shapes are `actor_cfg` / `critic_cfg`. Returns its metadata.
    pub(crate) fn load<C: DeserializeOwned>(
        &mut self,
        name: &'static str,
        dir: &Path,
        shapes: impl Fn(&C) -> (&MlpConfig, &MlpConfig),
        actor_cfg: &MlpConfig,
        critic_cfg: &MlpConfig,
    ) -> Result<CheckpointMeta<C>> {
        let meta: CheckpointMeta<C> = read_meta(dir, name, Some(self.dims))?;
        let (a, c) = shapes(&meta.config);
        same_arch(dir, "actor", actor_cfg, a)?;
        same_arch(dir, "critic", critic_cfg, c)?;
        // Everything is read before anything is replaced: a failed load changes nothing.
        self.nets = self.nets.load(dir, &self.train)?;
        self.norm = meta.normalizer.clone();
        self.steps = meta.steps;
        // The checkpoint's seed drives the restored noise streams.
        self.seed = meta.seed;
        self.act_rng = act_rng(self.seed, self.steps);
        Ok(meta)
    }

    pub(crate) fn param_norms(&self) -> Vec<(&'static str, f32)> {
        vec![
            ("actor", param_norm(&*self.nets.actor)),
            ("target_actor", param_norm(&*self.nets.target_actor)),
            ("critic", param_norm(&*self.nets.critic)),
            ("target_critic", param_norm(&*self.nets.target_critic)),
        ]
    }
}

/// The online TD3 agent.
pub struct Td3 {
    config: Td3Config,
    core: Td3Core,
}

impl Td3 {
    pub fn new(
        config: Td3Config,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Self> {
        config.check()?;
        let core = Td3Core::new(
            dims,
            norm,
            &config.actor,
            &config.critic,
            config.seed,
            device,
        )?;
        Ok(Self { config, core })
    }

    pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Self> {
        let meta: CheckpointMeta<Td3Config> = read_meta(dir, NAME, None)?;
        let mut agent = Self::new(meta.config, meta.dims, meta.normalizer, device)?;
        agent.load(dir)?;
        Ok(agent)
    }

    pub fn config(&self) -> &Td3Config {
        &self.config
    }

    pub fn critic(&self) -> &QEnsemble {
        &self.core.nets.critic
    }

    /// One TD3 step where s' is conditioned on `next_goals` (`[B, goal_dim]`) rather than on
    /// the batch's goals: HIRO's low level, whose goal moves with the state.
    pub fn update_with_next_goals(&mut self, batch: &Batch, next_goals: &[f32]) -> Result<Metrics> {
        let h = self.config.hyper();
        self.core.update(NAME, &h, batch, Some(next_goals))
    }
}

impl Agent for Td3 {
    fn name(&self) -> &'static str {
        NAME
    }

    fn dims(&self) -> AgentDims {
        self.core.dims
    }

    fn steps(&self) -> u64 {
        self.core.steps
    }

    fn update(&mut self, batch: &Batch) -> Result<Metrics> {
        let h = self.config.hyper();
        self.core.update(NAME, &h, batch, None)
    }

    fn export_value(&self) -> Result<crate::planner::ValueModel> {
        super::export_policy_value(
            &self.core.norm,
            &self.core.nets.actor.net,
            self.core.dims.act_dim,
            &self.core.nets.critic,
        )
    }

    fn act(&self, obs: &[f32], goals: Option<&[f32]>, deterministic: bool) -> Result<Vec<f32>> {
        self.core
            .act(NAME, self.config.expl_noise, obs, goals, deterministic)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        self.core.save(NAME, &self.config, dir)
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        self.core.load::<Td3Config>(
            NAME,
            dir,
            |c| (&c.actor, &c.critic),
            &self.config.actor,
            &self.config.critic,
        )?;
        Ok(())
    }

    fn param_norms(&self) -> Vec<(&'static str, f32)> {
        self.core.param_norms()
    }
}
