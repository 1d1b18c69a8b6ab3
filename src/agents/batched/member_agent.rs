//! The one batched form of every agent whose update is written for E members.
//!
//! Such an agent keeps everything it trains, networks and their optimizers, in one `*Nets`
//! struct declared with [`member_nets!`], and its update as a step function of those nets and
//! the [`StepInputs`]. The single agent runs the step with E = 1 ([`update_member`]);
//! [`Batched`] stacks E agents' nets into one E-member set ([`MemberNets::stack`]) and runs
//! the same step with E, so there is one copy of each algorithm, and member e comes back out
//! as a standalone agent with its own weights, moments and acting stream
//! ([`MemberNets::member_into`]).

use super::{BatchedAgent, Core, MemberBatch, MemberView, Seeded, member_index, split_metrics};
use crate::agents::{
    Agent, AgentDims, Batch, CheckpointMeta, Metrics, act_rng, check_norm, normal_noise,
    read_actions, read_meta, upload_act_inputs, write_checkpoint, write_meta,
};
use crate::error::Result;
use crate::nn::members::PerMember;
use crate::nn::normalizer::InputNormalizer;
use crate::nn::policy::{DeterministicPolicy, GaussianPolicy};
use crate::nn::tensor2;
use burn::tensor::TensorData;
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand::rngs::SmallRng;
use std::path::Path;
use std::sync::Mutex;

/// What a member step reads besides the nets: member 0's config (for the keys members share),
/// every member's config (for the [`Seeded::PER_MEMBER`] keys, read through
/// [`StepInputs::each`]), the members' seeds (E = `seeds.len()`; member e draws its noise
/// from the (`seeds[e]`, `steps`) stream), the steps taken so far, the dims, the normaliser
/// and the plain device that batches and targets live on.
pub(in crate::agents) struct StepInputs<'a, C> {
    pub config: &'a C,
    pub configs: &'a [C],
    pub seeds: &'a [u64],
    pub steps: u64,
    pub dims: AgentDims,
    pub norm: &'a InputNormalizer,
    pub inner: &'a Device,
}

impl<C> StepInputs<'_, C> {
    /// E.
    pub fn members(&self) -> usize {
        self.seeds.len()
    }

    /// A per-member hyperparameter: `value` of each member's config.
    pub fn each(&self, value: impl Fn(&C) -> f64) -> PerMember {
        PerMember::of(self.configs, value)
    }

    /// The members' batches, one per member, checked against the dims, normalised and
    /// uploaded ([`MemberBatch::upload`]); batches with goals of s' are refused.
    pub fn upload(&self, agent: &'static str, batches: &[Batch]) -> Result<MemberBatch> {
        self.upload_taking(agent, batches, false)
    }

    /// [`StepInputs::upload`] for an agent that conditions s' on [`Batch::next_goals`] where
    /// the batches have them (the TD3 family).
    pub fn upload_with_next_goals(
        &self,
        agent: &'static str,
        batches: &[Batch],
    ) -> Result<MemberBatch> {
        self.upload_taking(agent, batches, true)
    }

    fn upload_taking(
        &self,
        agent: &'static str,
        batches: &[Batch],
        takes_next_goals: bool,
    ) -> Result<MemberBatch> {
        MemberBatch::upload(
            agent,
            batches,
            self.dims,
            self.members(),
            self.norm,
            self.inner,
            takes_next_goals,
        )
    }
}

/// An agent's networks and optimizers for E members (E = 1: the single agent); written by
/// [`member_nets!`], which knows the fields.
pub(in crate::agents) trait MemberNets: Sized + Send {
    /// Single-member `members` as one set in the shapes of `template` (built for E members).
    fn stack(template: Self, members: &[&Self], train: &Device) -> Result<Self>;
    /// Member `e` of `count` (with its optimizer moments) into `single`, whose current
    /// networks give the shapes.
    fn member_into(&self, e: usize, count: usize, single: &mut Self, train: &Device) -> Result<()>;
    /// Every network into the checkpoint folder `dir` (trained ones with their moments), one
    /// file per field name.
    fn save(&self, dir: &Path) -> Result<()>;
    /// Every optimizer back to its first step (fine-tuning loaded networks).
    fn fresh_optimizers(&mut self, train: &Device);
    /// Every network's parameters, named after its field ([`crate::nn::inspect`]).
    fn named_params(&self) -> Vec<crate::nn::inspect::NamedParam>;
    /// The nets [`MemberNets::save`] wrote to `dir`, in the shapes of `self`; `self` is
    /// untouched, so a failed load changes nothing.
    fn load(&self, dir: &Path, train: &Device) -> Result<Self>;
}

/// Declares an agent's `*Nets` struct and its [`MemberNets`] impl from one list of fields:
/// `trained { net: Type => its_optimizer, … }` (a `Slot<Type>` and its `Adam` each) and
/// optionally `targets { net: Type, … }` (Polyak copies, no optimizer) and `snapshots { net:
/// Type = source, … }` (copies of a trained net taken at steps the agent chooses; a checkpoint
/// written before a snapshot existed loads it as a copy of its source; name them `target_*`
/// too, as the resume check knows untrained files by that prefix). Checkpoint files are
/// named after the fields (`actor.bpk` with `actor.adam…`, `target_critic.bpk`).
macro_rules! member_nets {
    (
        $(#[$doc:meta])*
        $vis:vis struct $name:ident {
            trained { $($net:ident: $net_ty:ty => $optim:ident),+ $(,)? }
            $(targets { $($target:ident: $target_ty:ty),+ $(,)? })?
            $(snapshots { $($snap:ident: $snap_ty:ty = $source:ident),+ $(,)? })?
        }
    ) => {
        $(#[$doc])*
        $vis struct $name {
            $(
                pub $net: $crate::agents::Slot<$net_ty>,
                pub $optim: $crate::nn::adam::Adam,
            )+
            $($(pub $target: $crate::agents::Slot<$target_ty>,)+)?
            $($(pub $snap: $crate::agents::Slot<$snap_ty>,)+)?
        }

        impl $crate::agents::batched::member_agent::MemberNets for $name {
            fn stack(
                template: Self,
                members: &[&Self],
                train: &burn::tensor::Device,
            ) -> $crate::error::Result<Self> {
                use $crate::nn::members::stack;
                $(
                    let $net = stack(
                        template.$net.into_inner(),
                        &members.iter().map(|m| &*m.$net).collect::<Vec<_>>(),
                    );
                    let $optim = $crate::nn::adam::Adam::stack(
                        &members.iter().map(|m| (&m.$optim, &*m.$net)).collect::<Vec<_>>(),
                        &$net,
                        train,
                    )?;
                )+
                $($(
                    let $target = stack(
                        template.$target.into_inner(),
                        &members.iter().map(|m| &*m.$target).collect::<Vec<_>>(),
                    );
                )+)?
                $($(
                    let $snap = stack(
                        template.$snap.into_inner(),
                        &members.iter().map(|m| &*m.$snap).collect::<Vec<_>>(),
                    );
                )+)?
                Ok(Self {
                    $($net: $crate::agents::Slot::new($net), $optim,)+
                    $($($target: $crate::agents::Slot::new($target),)+)?
                    $($($snap: $crate::agents::Slot::new($snap),)+)?
                })
            }

            fn member_into(
                &self,
                e: usize,
                count: usize,
                single: &mut Self,
                train: &burn::tensor::Device,
            ) -> $crate::error::Result<()> {
                use $crate::nn::members::member;
                $(
                    let net = member(&*self.$net, (*single.$net).clone(), e, count);
                    single.$optim = self.$optim.member(&*self.$net, &net, e, count, train)?;
                    single.$net = $crate::agents::Slot::new(net);
                )+
                $($(
                    single.$target = $crate::agents::Slot::new(
                        member(&*self.$target, (*single.$target).clone(), e, count),
                    );
                )+)?
                $($(
                    single.$snap = $crate::agents::Slot::new(
                        member(&*self.$snap, (*single.$snap).clone(), e, count),
                    );
                )+)?
                Ok(())
            }

            fn fresh_optimizers(&mut self, train: &burn::tensor::Device) {
                $(self.$optim = $crate::nn::adam::Adam::new(train);)+
            }

            fn named_params(&self) -> Vec<$crate::nn::inspect::NamedParam> {
                use $crate::nn::inspect::named_params;
                let mut out = Vec::new();
                $(out.extend(named_params(stringify!($net), &*self.$net));)+
                $($(out.extend(named_params(stringify!($target), &*self.$target));)+)?
                $($(out.extend(named_params(stringify!($snap), &*self.$snap));)+)?
                out
            }

            fn save(&self, dir: &std::path::Path) -> $crate::error::Result<()> {
                $($crate::agents::save_trained(&*self.$net, &self.$optim, dir, stringify!($net))?;)+
                $($(
                    $crate::agents::save_module(
                        &*self.$target,
                        dir,
                        concat!(stringify!($target), ".bpk"),
                    )?;
                )+)?
                $($(
                    $crate::agents::save_module(
                        &*self.$snap,
                        dir,
                        concat!(stringify!($snap), ".bpk"),
                    )?;
                )+)?
                Ok(())
            }

            fn load(
                &self,
                dir: &std::path::Path,
                train: &burn::tensor::Device,
            ) -> $crate::error::Result<Self> {
                $(
                    let ($net, $optim) = $crate::agents::load_trained(
                        (*self.$net).clone(),
                        train,
                        dir,
                        stringify!($net),
                    )?;
                )+
                $($(
                    let $target = $crate::agents::load_module(
                        (*self.$target).clone(),
                        dir,
                        concat!(stringify!($target), ".bpk"),
                    )?;
                )+)?
                $($(
                    let file = concat!(stringify!($snap), ".bpk");
                    let $snap = if dir.join(file).exists() {
                        $crate::agents::load_module((*self.$snap).clone(), dir, file)?
                    } else {
                        $crate::nn::polyak::target_copy(&$source)
                    };
                )+)?
                Ok(Self {
                    $($net: $crate::agents::Slot::new($net), $optim,)+
                    $($($target: $crate::agents::Slot::new($target),)+)?
                    $($($snap: $crate::agents::Slot::new($snap),)+)?
                })
            }
        }
    };
}
pub(in crate::agents) use member_nets;

/// What every member agent keeps besides its own extras: its config (with `seed`), dims,
/// normaliser, the plain and autodiff devices, its nets, the steps taken and its acting
/// stream. The single agent's fields, and what [`Batched`] reads of each member.
pub(in crate::agents) struct MemberState<C, N> {
    pub config: C,
    pub dims: AgentDims,
    pub norm: InputNormalizer,
    /// Plain device: batches, targets, acting.
    pub inner: Device,
    /// Autodiff device the networks train on.
    pub train: Device,
    pub nets: N,
    pub steps: u64,
    pub act_rng: Mutex<crate::rng::StreamRng>,
}

/// The networks a [`MemberAgent`] starts from ([`MemberAgent::networks`]).
pub(in crate::agents) type Networks<C, N> = fn(&C, AgentDims, usize, &Device, &mut SmallRng) -> N;

impl<C: Seeded, N> MemberState<C, N> {
    /// A fresh single agent: `norm` checked against `dims`, the nets drawn by `networks` from
    /// the config's seed on the autodiff form of `device`.
    pub fn new(
        config: C,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
        networks: Networks<C, N>,
    ) -> Result<Self> {
        check_norm(&norm, dims)?;
        let train = device.clone().autodiff();
        let mut rng = SmallRng::seed_from_u64(config.seed());
        let nets = networks(&config, dims, 1, &train, &mut rng);
        Ok(Self {
            act_rng: act_rng(config.seed(), 0),
            nets,
            config,
            dims,
            norm,
            inner: device.clone().without_autodiff(),
            train,
            steps: 0,
        })
    }

    pub fn view(&self) -> MemberView<'_, C> {
        MemberView {
            config: &self.config,
            steps: self.steps,
            act_stream: self
                .act_rng
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .clone(),
            dims: self.dims,
            norm: &self.norm,
            inner: &self.inner,
            train: &self.train,
        }
    }

    /// The nets to train and the inputs of this agent's next step (E = 1).
    fn split(&mut self) -> (&mut N, StepInputs<'_, C>) {
        (
            &mut self.nets,
            StepInputs {
                config: &self.config,
                configs: std::slice::from_ref(&self.config),
                seeds: self.config.seeds(),
                steps: self.steps,
                dims: self.dims,
                norm: &self.norm,
                inner: &self.inner,
            },
        )
    }

    /// Acting inputs checked, normalised and uploaded ([`upload_act_inputs`]): (rows, obs,
    /// goals).
    pub fn act_inputs(
        &self,
        agent: &'static str,
        obs: &[f32],
        goals: Option<&[f32]>,
    ) -> Result<(usize, Tensor<2>, Option<Tensor<2>>)> {
        upload_act_inputs(agent, self.dims, &self.norm, obs, goals, &self.inner)
    }

    /// [`Agent::act`] with `policy`: `obs` (and `goals`) checked, normalised and uploaded, the
    /// actions read back; exploration and Gaussian noise come from this agent's acting stream.
    /// No rows (and no goals) give no actions and draw nothing: HIRO's high level, asked for
    /// the goals of the copies due for one when none is, as lockstep members must ask.
    pub fn act_with(
        &self,
        agent: &'static str,
        policy: ActingPolicy<'_>,
        obs: &[f32],
        goals: Option<&[f32]>,
        deterministic: bool,
    ) -> Result<Vec<f32>> {
        if obs.is_empty() && goals.is_none_or(<[f32]>::is_empty) {
            return Ok(Vec::new());
        }
        let (rows, obs, goals) = self.act_inputs(agent, obs, goals)?;
        let act_dim = self.dims.act_dim;
        let noise = |sigma: f32| {
            let mut rng = self.act_rng.lock().unwrap_or_else(|e| e.into_inner());
            let noise = normal_noise(&mut *rng, rows, act_dim, sigma, None);
            tensor2(&noise, rows, act_dim, &self.inner)
        };
        let actions = match policy {
            ActingPolicy::Deterministic(p) => p.forward(obs, goals),
            ActingPolicy::Exploring(p, sigma) if deterministic || sigma <= 0.0 => {
                p.forward(obs, goals)
            }
            ActingPolicy::Exploring(p, sigma) => {
                (p.forward(obs, goals) + noise(sigma as f32)).clamp(-1.0, 1.0)
            }
            ActingPolicy::Gaussian(p) if deterministic => p.deterministic(obs, goals),
            ActingPolicy::Gaussian(p) => p.sample(obs, goals, noise(1.0)).0,
        };
        read_actions(actions)
    }

    /// `policy` as [`Agent::export_policy`] gives it: tanh of the network's first `act_dim`
    /// outputs (a deterministic actor's output, a Gaussian's mean), the normaliser folded in.
    pub fn export_policy(&self, policy: ActingPolicy<'_>) -> Result<crate::planner::mlp::FlatMlp> {
        use crate::planner::export::{InputAffine, export_head};
        let net = match policy {
            ActingPolicy::Deterministic(p) | ActingPolicy::Exploring(p, _) => &p.net,
            ActingPolicy::Gaussian(p) => &p.net,
        };
        let (mean, std) = crate::agents::obs_goal_affine(&self.norm);
        export_head(
            net,
            Some(InputAffine {
                mean: &mean,
                std: &std,
            }),
            self.dims.act_dim,
            crate::planner::mlp::Activation::Tanh,
        )
    }

    /// Sets the step count and restarts the acting stream there, as a checkpoint resumed at
    /// `steps` does where it did not save the stream itself.
    fn restart_at(&mut self, steps: u64) {
        self.steps = steps;
        self.act_rng = act_rng(self.config.seed(), steps);
    }
}

/// The policy a member agent acts with ([`MemberState::act_with`]) and what `deterministic`
/// means for it.
pub(in crate::agents) enum ActingPolicy<'a> {
    /// π(s) either way (BC-MSE, deterministic IQL).
    Deterministic(&'a DeterministicPolicy),
    /// π(s) when deterministic, else π(s) + N(0, σ²) clipped to [−1, 1] (TD3, TD3+BC; σ given).
    Exploring(&'a DeterministicPolicy, f64),
    /// tanh(μ) when deterministic, else a sample (BC, IQL, AWR, CQL).
    Gaussian(&'a GaussianPolicy),
}

/// A single agent whose update is its E-member step at E = 1, so that E of them stack into
/// one [`Batched`] model; [`impl_member_agent!`] writes the impl.
pub(in crate::agents) trait MemberAgent: Agent + Sized + 'static {
    const NAME: &'static str;
    type Config: Seeded + serde::Serialize + serde::de::DeserializeOwned + Send;
    type Nets: MemberNets;
    /// Config keys added after checkpoints of this agent were first written, each with the
    /// value (as JSON) that reproduces what those checkpoints hold: a checkpoint whose
    /// `agent.json` lacks one loads with it, while a fresh config lacking it takes the key's
    /// default (`agents::read_meta`).
    const LEGACY_CONFIG: &'static [(&'static str, &'static str)] = &[];

    fn build(
        config: Self::Config,
        dims: AgentDims,
        norm: InputNormalizer,
        device: &Device,
    ) -> Result<Self>;
    /// Fresh nets for `members` members on `train`, initialised from `rng` (the single agent
    /// seeds it with its `seed`; stacking only takes the shapes).
    fn networks(
        config: &Self::Config,
        dims: AgentDims,
        members: usize,
        train: &Device,
        rng: &mut SmallRng,
    ) -> Self::Nets;
    /// One gradient step of every member, member e on `batches[e]`; each metric `[E]`.
    fn step(
        nets: &mut Self::Nets,
        inputs: &StepInputs<'_, Self::Config>,
        batches: &[Batch],
    ) -> Result<Vec<(&'static str, Tensor<1>)>>;
    fn state(&self) -> &MemberState<Self::Config, Self::Nets>;
    fn state_mut(&mut self) -> &mut MemberState<Self::Config, Self::Nets>;
    /// The actor E members of this kind act with as one model, on the plain device, and the
    /// σ of the exploration noise `config` adds to its action ([`ActingPolicy::Exploring`]):
    /// what [`BatchedAgent::act`] runs. `None` (the default): the kind does not act batched.
    fn exploring_actor(
        _nets: &Self::Nets,
        _config: &Self::Config,
    ) -> Option<(DeterministicPolicy, f64)> {
        None
    }
}

/// `impl MemberAgent for $agent` (whose `state` field is its [`MemberState`] and whose
/// `new(config, dims, norm, device)` builds it) with the networks and the step of the
/// functions `$networks` and `$step` (the trait's signatures), and `impl Agent` with what every
/// member agent does the same way (name, dims, steps, update, save, load) around the agent's
/// own methods (`act`, `param_norms`, …). `same_arch(fields)` names the config fields a
/// checkpoint must match to load (the network shapes); the optional
/// `legacy_config("key" = "json", …)` is [`MemberAgent::LEGACY_CONFIG`], and the optional
/// `exploring(actor_field, sigma_key)` gives [`MemberAgent::exploring_actor`] (the nets'
/// actor, the config's noise σ).
macro_rules! impl_member_agent {
    (
        $agent:ty, $name:expr, $config:ty, $nets:ty, $networks:path, $step:path,
        same_arch($($arch:ident),+ $(,)?),
        $(legacy_config($($key:literal = $value:literal),+ $(,)?),)?
        $(exploring($actor:ident, $sigma:ident),)?
        impl Agent { $($methods:tt)* }
    ) => {
        impl $crate::agents::batched::member_agent::MemberAgent for $agent {
            const NAME: &'static str = $name;
            type Config = $config;
            type Nets = $nets;
            $(
                const LEGACY_CONFIG: &'static [(&'static str, &'static str)] =
                    &[$(($key, $value)),+];
            )?

            fn build(
                config: $config,
                dims: $crate::agents::AgentDims,
                norm: $crate::nn::normalizer::InputNormalizer,
                device: &burn::tensor::Device,
            ) -> $crate::error::Result<Self> {
                Self::new(config, dims, norm, device)
            }

            fn networks(
                config: &$config,
                dims: $crate::agents::AgentDims,
                members: usize,
                train: &burn::tensor::Device,
                rng: &mut rand::rngs::SmallRng,
            ) -> $nets {
                $networks(config, dims, members, train, rng)
            }

            fn step(
                nets: &mut $nets,
                inputs: &$crate::agents::batched::member_agent::StepInputs<'_, $config>,
                batches: &[$crate::agents::Batch],
            ) -> $crate::error::Result<Vec<(&'static str, burn::tensor::Tensor<1>)>> {
                $step(nets, inputs, batches)
            }

            fn state(&self) -> &$crate::agents::batched::member_agent::MemberState<$config, $nets> {
                &self.state
            }

            fn state_mut(
                &mut self,
            ) -> &mut $crate::agents::batched::member_agent::MemberState<$config, $nets> {
                &mut self.state
            }

            $(
                fn exploring_actor(
                    nets: &$nets,
                    config: &$config,
                ) -> Option<($crate::nn::policy::DeterministicPolicy, f64)> {
                    Some((nets.$actor.valid(), config.$sigma))
                }
            )?
        }

        impl $agent {
            /// Errors unless a checkpoint's config `theirs` gives this agent's network shapes.
            fn same_shapes(
                dir: &std::path::Path,
                ours: &$config,
                theirs: &$config,
            ) -> $crate::error::Result<()> {
                $(
                    $crate::agents::same_arch(dir, stringify!($arch), &ours.$arch, &theirs.$arch)?;
                )+
                Ok(())
            }
        }

        impl $crate::agents::Agent for $agent {
            fn name(&self) -> &'static str {
                $name
            }

            fn dims(&self) -> $crate::agents::AgentDims {
                self.state.dims
            }

            fn steps(&self) -> u64 {
                self.state.steps
            }

            fn update(
                &mut self,
                batch: &$crate::agents::Batch,
            ) -> $crate::error::Result<$crate::agents::Metrics> {
                $crate::agents::batched::member_agent::update_member(self, batch)
            }

            fn save(&self, dir: &std::path::Path) -> $crate::error::Result<()> {
                $crate::agents::batched::member_agent::save_member(self, dir)
            }

            fn load(&mut self, dir: &std::path::Path) -> $crate::error::Result<()> {
                $crate::agents::batched::member_agent::load_member(self, dir, Self::same_shapes)
            }

            fn named_params(&self) -> Vec<$crate::nn::inspect::NamedParam> {
                $crate::agents::batched::member_agent::MemberNets::named_params(&self.state.nets)
            }

            fn start_from(&mut self, dir: &std::path::Path) -> $crate::error::Result<()> {
                $crate::agents::batched::member_agent::start_member_from(self, dir, Self::same_shapes)
            }

            $($methods)*
        }
    };
}
pub(in crate::agents) use impl_member_agent;

/// [`Agent::update`] of a [`MemberAgent`]: its step with E = 1.
pub(in crate::agents) fn update_member<A: MemberAgent>(
    agent: &mut A,
    batch: &Batch,
) -> Result<Metrics> {
    let state = agent.state_mut();
    let (nets, inputs) = state.split();
    let values = A::step(nets, &inputs, std::slice::from_ref(batch))?;
    state.steps += 1;
    Ok(Metrics::of_member(values))
}

/// [`Agent::save`] of a [`MemberAgent`]: its checkpoint meta and every net, written
/// atomically.
pub(in crate::agents) fn save_member<A: MemberAgent>(agent: &A, dir: &Path) -> Result<()> {
    let s = agent.state();
    write_checkpoint(dir, |tmp| {
        let mut meta = CheckpointMeta::new(
            A::NAME,
            s.dims,
            s.steps,
            s.config.seed(),
            &s.config,
            &s.norm,
        );
        meta.act_stream = Some(s.act_rng.lock().unwrap_or_else(|e| e.into_inner()).clone());
        write_meta(tmp, &meta)?;
        s.nets.save(tmp)
    })
}

/// A checkpoint's meta and networks for `agent`, checked by `same_arch(dir, ours, theirs)`
/// (the checkpoint's networks have this agent's shapes); nothing of `agent` is replaced.
fn read_member<A: MemberAgent>(
    agent: &A,
    dir: &Path,
    same_arch: impl FnOnce(&Path, &A::Config, &A::Config) -> Result<()>,
) -> Result<(CheckpointMeta<A::Config>, A::Nets)> {
    let s = agent.state();
    let meta: CheckpointMeta<A::Config> = read_meta(dir, A::NAME, Some(s.dims), A::LEGACY_CONFIG)?;
    same_arch(dir, &s.config, &meta.config)?;
    let nets = s.nets.load(dir, &s.train)?;
    Ok((meta, nets))
}

/// [`Agent::load`] of a [`MemberAgent`]: everything is read ([`read_member`]) before anything
/// is replaced, so a failed load changes nothing, and the checkpoint's seed and step count
/// then drive the restored noise streams.
pub(in crate::agents) fn load_member<A: MemberAgent>(
    agent: &mut A,
    dir: &Path,
    same_arch: impl FnOnce(&Path, &A::Config, &A::Config) -> Result<()>,
) -> Result<()> {
    let (meta, nets) = read_member(agent, dir, same_arch)?;
    let s = agent.state_mut();
    s.nets = nets;
    s.norm = meta.normalizer;
    s.config = s.config.with_seed(meta.seed);
    s.restart_at(meta.steps);
    if let Some(stream) = meta.act_stream {
        s.act_rng = Mutex::new(stream);
    }
    Ok(())
}

/// [`Agent::start_from`] of a [`MemberAgent`]: the checkpoint's networks and normaliser
/// (read as [`load_member`] reads them), this agent's config, seed and step count, fresh
/// optimizers.
pub(in crate::agents) fn start_member_from<A: MemberAgent>(
    agent: &mut A,
    dir: &Path,
    same_arch: impl FnOnce(&Path, &A::Config, &A::Config) -> Result<()>,
) -> Result<()> {
    let (meta, mut nets) = read_member(agent, dir, same_arch)?;
    let s = agent.state_mut();
    nets.fresh_optimizers(&s.train);
    s.nets = nets;
    s.norm = meta.normalizer;
    Ok(())
}

/// A [`MemberAgent`] built from a checkpoint's own config and loaded from it.
pub(in crate::agents) fn member_from_checkpoint<A: MemberAgent>(
    dir: &Path,
    device: &Device,
) -> Result<A> {
    let meta: CheckpointMeta<A::Config> = read_meta(dir, A::NAME, None, A::LEGACY_CONFIG)?;
    let mut agent = A::build(meta.config, meta.dims, meta.normalizer, device)?;
    agent.load(dir)?;
    Ok(agent)
}

/// E agents of kind `A` as one model: every network an E-member one (member e's chunk of
/// each parameter, twin critics as 2E heads), one step for all.
pub(in crate::agents) struct Batched<A: MemberAgent> {
    core: Core<A::Config>,
    nets: A::Nets,
}

impl<A: MemberAgent> Batched<A> {
    /// Member e's `rows[e]` acting inputs checked and laid out as `[E, n, ·]` (n the most
    /// rows of a member; the others' padded with zeros), normalised and uploaded.
    fn act_inputs(
        &self,
        rows: &[usize],
        obs: &[f32],
        goals: Option<&[f32]>,
    ) -> Result<(usize, Tensor<3>, Option<Tensor<3>>)> {
        let c = &self.core;
        let (e, d, g) = (c.members(), c.dims.obs_dim, c.dims.goal_dim);
        let bad = |field: &'static str, expected: usize, got: usize, what: String| {
            crate::error::Error::AgentInput {
                agent: A::NAME,
                field,
                expected,
                got,
                what,
            }
        };
        let total: usize = rows.iter().sum();
        if rows.len() != e {
            return Err(bad(
                "rows",
                e,
                rows.len(),
                "one row count per member".into(),
            ));
        }
        if d == 0 || obs.len() != total * d {
            return Err(bad(
                "obs",
                total * d,
                obs.len(),
                format!("the members' {total} rows of {d}"),
            ));
        }
        let n = rows.iter().copied().max().unwrap_or(0);
        // Member e's rows first, then zeros up to n.
        let padded = |values: &[f32], width: usize| -> Vec<f32> {
            if rows.iter().all(|&r| r == n) {
                return values.to_vec();
            }
            let mut out = vec![0.0; e * n * width];
            let mut at = 0;
            for (k, &r) in rows.iter().enumerate() {
                out[k * n * width..(k * n + r) * width]
                    .copy_from_slice(&values[at..at + r * width]);
                at += r * width;
            }
            out
        };
        let obs = padded(obs, d);
        let goals = match goals {
            Some(goals) if g > 0 && goals.len() != total * g => {
                return Err(bad(
                    "goals",
                    total * g,
                    goals.len(),
                    format!("the members' {total} rows of {g}"),
                ));
            }
            Some(goals) if g > 0 => Some(padded(goals, g)),
            _ => None,
        };
        let (_, obs, goals) =
            upload_act_inputs(A::NAME, c.dims, &c.norm, &obs, goals.as_deref(), &c.inner)?;
        let per_member = |t: Tensor<2>| {
            let [_, width] = t.dims();
            t.reshape([e, n, width])
        };
        Ok((n, per_member(obs), goals.map(per_member)))
    }

    /// Errors unless the members differ only in their seed and per-member keys
    /// ([`Core::new`]).
    pub(in crate::agents) fn stack(members: Vec<A>) -> Result<Self> {
        let core = Core::new(A::NAME, &members, |m| m.state().view())?;
        let template = A::networks(
            &core.config,
            core.dims,
            core.members(),
            &core.train,
            &mut SmallRng::seed_from_u64(0),
        );
        let parts: Vec<&A::Nets> = members.iter().map(|m| &m.state().nets).collect();
        let nets = A::Nets::stack(template, &parts, &core.train)?;
        Ok(Self { core, nets })
    }
}

impl<A: MemberAgent> BatchedAgent for Batched<A> {
    fn name(&self) -> &'static str {
        A::NAME
    }

    fn members(&self) -> usize {
        self.core.members()
    }

    fn dims(&self) -> AgentDims {
        self.core.dims
    }

    fn steps(&self) -> u64 {
        self.core.steps
    }

    fn update(&mut self, batches: &[Batch]) -> Result<Vec<Metrics>> {
        let values = A::step(&mut self.nets, &self.core.inputs(), batches)?;
        self.core.steps += 1;
        Ok(split_metrics(self.core.members(), values))
    }

    fn act_rows(
        &self,
        rows: &[usize],
        obs: &[f32],
        goals: Option<&[f32]>,
        deterministic: bool,
    ) -> Result<Vec<f32>> {
        let c = &self.core;
        let Some((actor, sigma)) = A::exploring_actor(&self.nets, &c.config) else {
            return Err(crate::error::Error::AgentConfig {
                agent: A::NAME,
                key: "members",
                value: c.members().to_string(),
                message: "batched acting is implemented for the TD3 family (td3, td3_bc) only; \
                          act with each member's own agent (`member(e)`)"
                    .into(),
            });
        };
        if rows.iter().all(|&r| r == 0) && obs.is_empty() && goals.is_none_or(<[f32]>::is_empty) {
            return Ok(Vec::new());
        }
        let (n, obs, goals) = self.act_inputs(rows, obs, goals)?;
        let (e, act_dim) = (c.members(), c.dims.act_dim);
        let mut actions = actor.forward_members(obs, goals);
        // As `act_with` does alone: no draw when deterministic or σ is 0, else N(0, σ²) from
        // member e's own stream on its rows (none on the padding), then the clip to the
        // action bounds.
        if !deterministic && sigma > 0.0 {
            let noise: Vec<f32> = c
                .act_streams
                .iter()
                .zip(rows)
                .flat_map(|(stream, &r)| {
                    let mut rng = stream.lock().unwrap_or_else(|p| p.into_inner());
                    let mut drawn = normal_noise(&mut *rng, r, act_dim, sigma as f32, None);
                    drawn.resize(n * act_dim, 0.0);
                    drawn
                })
                .collect();
            let noise = Tensor::<3>::from_data(TensorData::new(noise, [e, n, act_dim]), &c.inner);
            actions = (actions + noise).clamp(-1.0, 1.0);
        }
        let all = read_actions(actions.reshape([e * n, act_dim]))?;
        if rows.iter().all(|&r| r == n) {
            return Ok(all);
        }
        Ok(rows
            .iter()
            .enumerate()
            .flat_map(|(k, &r)| all[k * n * act_dim..(k * n + r) * act_dim].iter().copied())
            .collect())
    }

    fn member(&self, e: usize) -> Result<Box<dyn Agent>> {
        let c = &self.core;
        member_index(A::NAME, e, c.members())?;
        let mut agent = A::build(c.member_config(e), c.dims, c.norm.clone(), &c.inner)?;
        let state = agent.state_mut();
        self.nets
            .member_into(e, c.members(), &mut state.nets, &c.train)?;
        state.steps = c.steps;
        // Where the member's acting stream stands: its stacked agent's, plus what batched
        // acting drew from it (nothing, for a model that only trains).
        let stream = c.act_streams[e].lock().unwrap_or_else(|p| p.into_inner());
        state.act_rng = Mutex::new(stream.clone());
        Ok(Box::new(agent))
    }
}
