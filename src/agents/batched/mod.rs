//! Batched multi-member training: E independent agents (seeds, or hyperparameter settings)
//! trained at once as one model with an ensemble axis.
//!
//! Member e's networks are chunk e of every parameter (`nn::members`): each layer is one
//! batched matrix product over the E members (`[E, B, in] × [E, in, out]`), the losses are
//! per-member means summed over members (so member e's gradient is exactly its own loss's),
//! and Adam is elementwise, so its moments are per-member by construction. Each member draws
//! its own batches (the sampler stream of its seed), and acting noise and checkpoints are
//! those of the member as a standalone agent ([`BatchedAgent::member`]). Stacking E agents
//! built from seeds s_0 … s_{E−1} and updating them on their own batches therefore follows
//! the E separate runs, up to float summation order.
//!
//! Why: at CORL's shapes (256×256, batch 256) one agent's products are too small to fill a
//! device (or even the two cores of a CPU: a 256³ product reaches about half of gemm's
//! large-matrix speed here), and most of an update's cost is per-op overhead — launches,
//! autodiff nodes, optimizer passes — that E members share.
//!
//! Every offline agent with a batched form (IQL, TD3+BC, BC, AWR, CQL, BCQ) writes its update
//! once, for E members, and they share one batched form ([`member_agent::Batched`]).
//!
//! Members may differ in their seed and in the scalar hyperparameters an agent lists in
//! [`Seeded::PER_MEMBER`] (IQL: discount, Polyak rate, expectile, β, learning rates), so one
//! batched model can train a sweep's settings side by side: each such value is applied to its
//! member's rows as a `[E, 1, …]` column ([`crate::nn::members::PerMember`]), Adam and the
//! Polyak update take one rate per member chunk, and members that agree keep the plain scalar
//! op, so a batch of seeds computes what it did before. Keys that shape the networks or the
//! schedule must match; [`build`] names the first that does not.

pub mod member_agent;

use super::registry::parse;
use super::{Agent, AgentDims, Batch, DatasetReturns, Metrics};
use super::{awr, bc, bcq, cql, iql, td3_bc};
use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::nn::normalizer::InputNormalizer;
use burn::tensor::{Device, Tensor, TensorData};
use member_agent::{Batched, MemberAgent};
use std::path::PathBuf;

/// Agent kinds with a batched form.
pub const KINDS: &[&str] = &[
    iql::NAME,
    td3_bc::NAME,
    bc::NAME,
    awr::NAME,
    cql::NAME,
    bcq::NAME,
];

/// E agents of one kind updated as one model.
pub trait BatchedAgent: Send {
    fn name(&self) -> &'static str;
    /// E.
    fn members(&self) -> usize;
    fn dims(&self) -> AgentDims;
    /// Gradient steps taken so far (the same for every member).
    fn steps(&self) -> u64;
    /// One gradient step for every member, member e on `batches[e]`; member e's metrics at
    /// index e (the single agent's metric names).
    fn update(&mut self, batches: &[Batch]) -> Result<Vec<Metrics>>;
    /// Actions of every member in one batched forward: `obs` (and `goals`) hold member e's
    /// `n` rows at rows `e·n ..`, and so does the result `[E·n, act_dim]`. Member e acts as
    /// [`Agent::act`] of its standalone agent: with `deterministic = false` its exploration
    /// noise comes from its own acting stream, which [`BatchedAgent::member`] hands on.
    /// Errors for an agent kind that does not act batched (only the TD3 family explores with
    /// a deterministic actor, which is what online members need).
    fn act(&self, obs: &[f32], goals: Option<&[f32]>, deterministic: bool) -> Result<Vec<f32>> {
        let (e, d) = (self.members(), self.dims().obs_dim);
        if d == 0 || !obs.len().is_multiple_of(e * d) {
            return Err(Error::AgentInput {
                agent: self.name(),
                field: "obs",
                expected: e * d,
                got: obs.len(),
                what: "a multiple of members × obs_dim values (the same rows for every member)"
                    .into(),
            });
        }
        self.act_rows(&vec![obs.len() / (e * d); e], obs, goals, deterministic)
    }
    /// [`BatchedAgent::act`] where member e has `rows[e]` rows (maybe none), one after
    /// another in `obs` (and `goals`) and in the result: HIRO's high level, which sets goals
    /// only for the env copies due for one.
    fn act_rows(
        &self,
        rows: &[usize],
        obs: &[f32],
        goals: Option<&[f32]>,
        deterministic: bool,
    ) -> Result<Vec<f32>>;
    /// Member `e` as a standalone agent: its weights, optimizer moments, step count, seed
    /// and acting stream. This is what gets evaluated and checkpointed.
    fn member(&self, e: usize) -> Result<Box<dyn Agent>>;
    /// Member `e`'s per-row regression targets over `ds` ([`Agent::dataset_returns`]).
    fn member_returns(&self, e: usize, ds: &Dataset) -> Option<Result<DatasetReturns>> {
        match self.member(e) {
            Ok(m) => m.dataset_returns(ds),
            Err(err) => Some(Err(err)),
        }
    }
}

fn unsupported(kind: &str) -> Error {
    Error::Config {
        path: PathBuf::from("[agent]"),
        line: None,
        message: format!(
            "batched multi-seed training (`--seeds`) is implemented for {} only, not `{kind}`",
            KINDS.join(", ")
        ),
        fix: "train that agent's seeds as separate runs (one `subgoal train` per seed), or \
              use a sweep"
            .into(),
    }
}

/// A config with a `seed` and the hyperparameters batched members may differ in.
pub trait Seeded: Clone + PartialEq + serde::Serialize {
    /// The config keys besides `seed` that may differ between batched members: scalars that
    /// each member's step applies to its own rows ([`crate::nn::members::PerMember`]). Every
    /// other key shapes the networks or the schedule and must be the same.
    const PER_MEMBER: &'static [&'static str];
    fn seed(&self) -> u64;
    /// The seed as the one-member seed list of a step.
    fn seeds(&self) -> &[u64];
    fn with_seed(&self, seed: u64) -> Self;
}

/// The first key (in `a`'s order) that differs between two member configs and may not:
/// neither `seed` nor one of `C::PER_MEMBER`.
pub fn shared_key_difference<C: Seeded>(a: &C, b: &C) -> Option<String> {
    let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) =
        (serde_json::to_value(a), serde_json::to_value(b))
    else {
        return (a != b).then(|| "the config".to_string());
    };
    a.iter()
        .filter(|(key, _)| key.as_str() != "seed" && !C::PER_MEMBER.contains(&key.as_str()))
        .find(|(key, value)| b.get(key.as_str()) != Some(value))
        .map(|(key, _)| key.clone())
}

macro_rules! seeded {
    ($($config:ty: [$($key:literal),* $(,)?]),* $(,)?) => {
        $(impl Seeded for $config {
            const PER_MEMBER: &'static [&'static str] = &[$($key),*];

            fn seed(&self) -> u64 {
                self.seed
            }

            fn seeds(&self) -> &[u64] {
                std::slice::from_ref(&self.seed)
            }

            fn with_seed(&self, seed: u64) -> Self {
                Self { seed, ..self.clone() }
            }
        })*
    };
}
seeded!(
    crate::agents::bc::BcConfig: ["lr"],
    crate::agents::iql::IqlConfig: [
        "discount",
        "tau",
        "expectile",
        "beta",
        "actor_lr",
        "critic_lr",
        "value_lr",
        "actor_lr_cosine_steps",
    ],
    crate::agents::td3_bc::Td3BcConfig: [
        "discount",
        "tau",
        "alpha",
        "policy_noise",
        "noise_clip",
        "actor_lr",
        "critic_lr",
    ],
    crate::agents::td3::Td3Config: [],
    crate::agents::cql::CqlConfig: [
        "discount",
        "tau",
        "actor_lr",
        "critic_lr",
        "alpha_lr",
        "alpha_prime_lr",
        "alpha_multiplier",
        "temperature",
        "cql_alpha",
        "target_action_gap",
        "clip_diff_min",
        "clip_diff_max",
        "reward_scale",
        "reward_bias",
    ],
    crate::agents::bcq::BcqConfig: [
        "discount",
        "tau",
        "lambda",
        "phi",
        "kl_weight",
        "actor_lr",
        "critic_lr",
        "vae_lr",
    ],
    crate::agents::awr::AwrConfig: ["discount", "beta", "actor_lr", "value_lr"],
);

/// What every batched agent keeps besides its networks and optimizers.
pub struct Core<C> {
    /// Member 0's config: what the members share (they differ only in `seed` and the keys of
    /// [`Seeded::PER_MEMBER`]).
    pub config: C,
    /// Every member's own config.
    pub configs: Vec<C>,
    pub seeds: Vec<u64>,
    pub dims: AgentDims,
    pub norm: InputNormalizer,
    /// Plain device: batches, targets.
    pub inner: Device,
    /// Autodiff device the networks train on.
    pub train: Device,
    /// Gradient steps so far (the same for every member).
    pub steps: u64,
    /// Each member's acting stream, where its standalone agent's stood when stacked.
    pub act_streams: Vec<std::sync::Mutex<crate::rng::StreamRng>>,
}

/// What [`Core::new`] reads of each single agent.
pub(crate) struct MemberView<'a, C> {
    pub config: &'a C,
    pub steps: u64,
    pub act_stream: crate::rng::StreamRng,
    pub dims: AgentDims,
    pub norm: &'a InputNormalizer,
    pub inner: &'a Device,
    pub train: &'a Device,
}

impl<C: Seeded> Core<C> {
    /// The shared state of `members`; errors unless there is at least one and all differ
    /// only in their seed and per-member keys (same config otherwise, dims, normaliser and
    /// step count).
    pub(crate) fn new<S>(
        agent: &'static str,
        members: &[S],
        view: impl Fn(&S) -> MemberView<'_, C>,
    ) -> Result<Self> {
        let bad = |value: String, message: String| Error::AgentConfig {
            agent,
            key: "members",
            value,
            message,
        };
        let views: Vec<MemberView<'_, C>> = members.iter().map(view).collect();
        let first = views.first().ok_or_else(|| {
            bad(
                "0".into(),
                "a batched agent needs at least one member".into(),
            )
        })?;
        for m in &views {
            if let Some(key) = shared_key_difference(first.config, m.config) {
                let may_differ = std::iter::once("seed")
                    .chain(C::PER_MEMBER.iter().copied())
                    .map(|k| format!("`{k}`"))
                    .collect::<Vec<_>>()
                    .join(", ");
                return Err(bad(
                    format!("seed {}", m.config.seed()),
                    format!(
                        "batched members differ in `{key}`; {agent} members may differ only in \
                         {may_differ}"
                    ),
                ));
            }
        }
        if let Some(m) = views
            .iter()
            .find(|m| m.steps != first.steps || m.dims != first.dims || m.norm != first.norm)
        {
            return Err(bad(
                format!("seed {} at step {}", m.config.seed(), m.steps),
                format!(
                    "batched members must share dims, normaliser and step count (member 0: step {})",
                    first.steps
                ),
            ));
        }
        Ok(Self {
            config: first.config.clone(),
            configs: views.iter().map(|m| m.config.clone()).collect(),
            seeds: views.iter().map(|m| m.config.seed()).collect(),
            dims: first.dims,
            norm: first.norm.clone(),
            inner: first.inner.clone(),
            train: first.train.clone(),
            steps: first.steps,
            act_streams: views
                .iter()
                .map(|m| std::sync::Mutex::new(m.act_stream.clone()))
                .collect(),
        })
    }

    pub fn members(&self) -> usize {
        self.seeds.len()
    }

    /// The inputs of the members' next step.
    pub(in crate::agents) fn inputs(&self) -> member_agent::StepInputs<'_, C> {
        member_agent::StepInputs {
            config: &self.config,
            configs: &self.configs,
            seeds: &self.seeds,
            steps: self.steps,
            dims: self.dims,
            norm: &self.norm,
            inner: &self.inner,
        }
    }

    /// Member `e`'s own config.
    pub fn member_config(&self, e: usize) -> C {
        self.configs[e].clone()
    }
}

fn build_as<A: MemberAgent>(
    configs: &[toml::Value],
    dims: AgentDims,
    norm: InputNormalizer,
    device: &Device,
) -> Result<Box<dyn BatchedAgent>> {
    let members = configs
        .iter()
        .map(|t| A::build(parse(t.clone())?, dims, norm.clone(), device))
        .collect::<Result<Vec<_>>>()?;
    Ok(Box::new(Batched::stack(members)?))
}

fn load_as<A: MemberAgent>(dirs: &[PathBuf], device: &Device) -> Result<Box<dyn BatchedAgent>> {
    let members = dirs
        .iter()
        .map(|d| member_agent::member_from_checkpoint::<A>(d, device))
        .collect::<Result<Vec<_>>>()?;
    Ok(Box::new(Batched::stack(members)?))
}

/// E members of `kind` with the agent configs `configs` (one table per member, equal except
/// for `seed`), all on the same normaliser.
pub fn build(
    kind: &str,
    configs: &[toml::Value],
    dims: AgentDims,
    norm: InputNormalizer,
    device: &Device,
) -> Result<Box<dyn BatchedAgent>> {
    match kind {
        iql::NAME => build_as::<iql::Iql>(configs, dims, norm, device),
        td3_bc::NAME => build_as::<td3_bc::Td3Bc>(configs, dims, norm, device),
        bc::NAME => build_as::<bc::Bc>(configs, dims, norm, device),
        awr::NAME => build_as::<awr::Awr>(configs, dims, norm, device),
        cql::NAME => build_as::<cql::Cql>(configs, dims, norm, device),
        bcq::NAME => build_as::<bcq::Bcq>(configs, dims, norm, device),
        _ => Err(unsupported(kind)),
    }
}

/// The config keys besides `seed` in which batched members of `kind` may differ
/// ([`Seeded::PER_MEMBER`]); `None` for a kind without a batched form.
pub fn per_member_keys(kind: &str) -> Option<&'static [&'static str]> {
    Some(match kind {
        iql::NAME => <iql::IqlConfig as Seeded>::PER_MEMBER,
        td3_bc::NAME => <td3_bc::Td3BcConfig as Seeded>::PER_MEMBER,
        bc::NAME => <bc::BcConfig as Seeded>::PER_MEMBER,
        awr::NAME => <awr::AwrConfig as Seeded>::PER_MEMBER,
        cql::NAME => <cql::CqlConfig as Seeded>::PER_MEMBER,
        bcq::NAME => <bcq::BcqConfig as Seeded>::PER_MEMBER,
        _ => return None,
    })
}

/// E members loaded from their checkpoint folders (a resumed batched run).
pub fn load(kind: &str, dirs: &[PathBuf], device: &Device) -> Result<Box<dyn BatchedAgent>> {
    match kind {
        iql::NAME => load_as::<iql::Iql>(dirs, device),
        td3_bc::NAME => load_as::<td3_bc::Td3Bc>(dirs, device),
        bc::NAME => load_as::<bc::Bc>(dirs, device),
        awr::NAME => load_as::<awr::Awr>(dirs, device),
        cql::NAME => load_as::<cql::Cql>(dirs, device),
        bcq::NAME => load_as::<bcq::Bcq>(dirs, device),
        _ => Err(unsupported(kind)),
    }
}

/// E [`Batch`]es normalised, stacked and uploaded: `[E, B, ·]` (rewards and masks `[E, B]`).
pub struct MemberBatch {
    pub obs: Tensor<3>,
    pub actions: Tensor<3>,
    pub rewards: Tensor<2>,
    pub next_obs: Tensor<3>,
    pub masks: Tensor<2>,
    pub goals: Option<Tensor<3>>,
    /// `[E, B, goal_dim]` (normalised) goals conditioning s' ([`Batch::next_goals`]) when
    /// every batch has them (then only an agent that takes them uploads the batch).
    pub next_goals: Option<Tensor<3>>,
    /// `[E, B]` per-row regression targets ([`Batch::returns`]) when every batch has them.
    pub returns: Option<Tensor<2>>,
}

impl MemberBatch {
    /// Errors unless every batch fits `dims` and all have the same size, and unless the
    /// agent `takes_next_goals` where a batch has them (another would ignore them).
    pub fn upload(
        agent: &'static str,
        batches: &[Batch],
        dims: AgentDims,
        members: usize,
        norm: &InputNormalizer,
        device: &Device,
        takes_next_goals: bool,
    ) -> Result<Self> {
        if batches.len() != members {
            return Err(Error::AgentInput {
                agent,
                field: "batches",
                expected: members,
                got: batches.len(),
                what: "one batch per member".into(),
            });
        }
        let b = batches[0].batch_size;
        for batch in batches {
            batch.check(agent, dims)?;
            if batch.batch_size != b {
                return Err(Error::AgentInput {
                    agent,
                    field: "batch_size",
                    expected: b,
                    got: batch.batch_size,
                    what: "every member's batch has the same size".into(),
                });
            }
        }
        let with_returns = batches.iter().filter(|x| x.returns.is_some()).count();
        if with_returns != 0 && with_returns != members {
            return Err(Error::AgentInput {
                agent,
                field: "returns",
                expected: members,
                got: with_returns,
                what: "per-row returns in every member's batch or in none".into(),
            });
        }
        let with_next_goals = batches.iter().filter(|x| x.next_goals.is_some()).count();
        if with_next_goals != 0 && (with_next_goals != members || !takes_next_goals) {
            return Err(Error::AgentInput {
                agent,
                field: "next_goals",
                expected: if takes_next_goals { members } else { 0 },
                got: with_next_goals,
                what: if takes_next_goals {
                    "goals of s' in every member's batch or in none".into()
                } else {
                    "this agent conditions s' on the batch's goals (only td3 and td3_bc take \
                     goals of their own for s')"
                        .into()
                },
            });
        }
        let e = members;
        let stack3 = |width: usize, rows: &dyn Fn(&Batch) -> Vec<f32>| -> Tensor<3> {
            let data: Vec<f32> = batches.iter().flat_map(rows).collect();
            Tensor::from_data(TensorData::new(data, [e, b, width]), device)
        };
        let stack2 = |rows: &dyn Fn(&Batch) -> &[f32]| -> Tensor<2> {
            let data: Vec<f32> = batches.iter().flat_map(|x| rows(x).to_vec()).collect();
            Tensor::from_data(TensorData::new(data, [e, b]), device)
        };
        let goals = (dims.goal_dim > 0).then(|| {
            stack3(dims.goal_dim, &|x: &Batch| {
                norm.goal
                    .normalized(x.goals.as_deref().expect("checked: goal-conditioned"))
            })
        });
        let next_goals = (with_next_goals > 0).then(|| {
            stack3(dims.goal_dim, &|x: &Batch| {
                norm.goal
                    .normalized(x.next_goals.as_deref().expect("checked: all have"))
            })
        });
        Ok(Self {
            obs: stack3(dims.obs_dim, &|x: &Batch| norm.obs.normalized(&x.obs)),
            actions: stack3(dims.act_dim, &|x: &Batch| x.actions.clone()),
            rewards: stack2(&|x: &Batch| &x.rewards),
            next_obs: stack3(dims.obs_dim, &|x: &Batch| norm.obs.normalized(&x.next_obs)),
            masks: stack2(&|x: &Batch| &x.masks),
            returns: (with_returns > 0)
                .then(|| stack2(&|x: &Batch| x.returns.as_deref().expect("checked: all have"))),
            goals,
            next_goals,
        })
    }
}

/// Errors unless `e` is a member index.
pub(crate) fn member_index(agent: &'static str, e: usize, members: usize) -> Result<()> {
    if e < members {
        return Ok(());
    }
    Err(Error::AgentInput {
        agent,
        field: "member",
        expected: members,
        got: e,
        what: "a member index below the member count".into(),
    })
}

/// Splits `[E]` metric tensors into one [`Metrics`] per member.
pub(crate) fn split_metrics(
    members: usize,
    values: Vec<(&'static str, Tensor<1>)>,
) -> Vec<Metrics> {
    (0..members)
        .map(|e| {
            let mut m = Metrics::default();
            for (name, v) in &values {
                m.push(name, v.clone().narrow(0, e, 1));
            }
            m
        })
        .collect()
}
