//! Offline agents behind one flat trait.
//!
//! - [`bc`]: behaviour cloning (MSE or Gaussian NLL).
//! - [`iql`]: Implicit Q-Learning (Kostrikov et al. 2021), CORL defaults.
//! - [`td3_bc`]: TD3+BC (Fujimoto & Gu 2021).
//! - [`td3`]: online TD3 (Fujimoto et al. 2018), also HIRO's two levels.
//! - [`batched`]: E agents (seeds) trained as one model with an ensemble axis.
//! - [`hiro`]: HIRO (Nachum et al. 2018), two TD3 levels with off-policy goal correction;
//!   trained online by `train::online`, not through the flat trait.
//!
//! Every agent takes host-side [`Batch`]es (row-major `f32`), does one gradient step per
//! [`Agent::update`], and returns [`Metrics`] that stay on the device until read: reading is
//! one batched readback ([`Metrics::read`]), and a training loop that only reads every N
//! steps never waits for the device in between. Acting is batched: `obs` is `[B, obs_dim]`.
//!
//! Checkpoints are folders: `agent.json` (agent name, format, dims, step count, seed, config,
//! normalisers) and one burnpack file per network (`*.bpk`, including target networks).
//! Saving writes a sibling temp folder and renames it over the old one, so a crash leaves
//! either the old checkpoint or the new one, never a mix. The optimizer moments are saved too
//! (`*.adam`, see `nn::adam::Adam::save_moments`; the same file from the CPU's fused Adam and
//! wgpu's tensor-op one), so a loaded agent continues with them on either device: on the CPU
//! bit-identically, on a GPU up to its float reductions.

pub mod awr;
pub mod batched;
pub mod bc;
pub mod bcq;
pub mod cql;
pub mod hiro;
pub mod iql;
pub mod registry;
pub mod td3;
pub mod td3_bc;

use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::nn::adam::Adam;
use crate::nn::normalizer::InputNormalizer;
use crate::nn::tensor2;
use crate::planner::ValueModel;
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor, Transaction};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// What [`Agent::dataset_returns`] gives: one target per dataset row.
#[derive(Clone, Debug, PartialEq)]
pub struct DatasetReturns {
    pub per_row: Vec<f32>,
    /// Recompute after this many updates (None: they never change).
    pub refresh_every: Option<u64>,
}

pub use crate::data::batch::{AgentDims, Batch};

/// Checks and uploads acting inputs: `obs` `[B, obs_dim]`, `goals` `[B, goal_dim]`.
pub(crate) fn upload_act_inputs(
    agent: &'static str,
    dims: AgentDims,
    norm: &InputNormalizer,
    obs: &[f32],
    goals: Option<&[f32]>,
    device: &Device,
) -> Result<(usize, Tensor<2>, Option<Tensor<2>>)> {
    let bad = |field, expected, got, what: String| {
        Err(Error::AgentInput {
            agent,
            field,
            expected,
            got,
            what,
        })
    };
    if obs.is_empty() || !obs.len().is_multiple_of(dims.obs_dim) {
        return bad(
            "obs",
            dims.obs_dim,
            obs.len(),
            format!("a whole number (≥ 1) of rows of {}", dims.obs_dim),
        );
    }
    let b = obs.len() / dims.obs_dim;
    let goals = match (goals, dims.goal_dim) {
        (Some(g), d) if d > 0 && g.len() == b * d => {
            Some(tensor2(&norm.goal.normalized(g), b, d, device))
        }
        (Some(g), d) if d > 0 => return bad("goals", b * d, g.len(), format!("{b} rows of {d}")),
        (None, d) if d > 0 => {
            return bad("goals", b * d, 0, "the agent is goal-conditioned".into());
        }
        (Some(g), _) if !g.is_empty() => {
            return bad("goals", 0, g.len(), "the agent has no goal input".into());
        }
        _ => None,
    };
    Ok((
        b,
        tensor2(&norm.obs.normalized(obs), b, dims.obs_dim, device),
        goals,
    ))
}

pub(crate) fn check_norm(norm: &InputNormalizer, dims: AgentDims) -> Result<()> {
    for (what, got, expected) in [
        ("obs", norm.obs.dim(), dims.obs_dim),
        ("goal", norm.goal.dim(), dims.goal_dim),
    ] {
        if got != expected {
            return Err(Error::Normalizer {
                message: format!("the {what} normaliser has {got} features, the agent {expected}"),
            });
        }
    }
    Ok(())
}

/// Reads a `[B, act]` action tensor back to the host.
pub(crate) fn read_actions(actions: Tensor<2>) -> Result<Vec<f32>> {
    actions
        .try_into_vec_as::<f32>()
        .map_err(|e| Error::Readback {
            what: "actions",
            message: format!("{e:?}"),
        })
}

/// Scalar diagnostics of one update, still on the device.
#[derive(Default)]
pub struct Metrics {
    entries: Vec<(&'static str, Tensor<1>)>,
}

impl std::fmt::Debug for Metrics {
    // Names only: printing the values would read them back from the device.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics")
            .field("names", &self.names())
            .finish()
    }
}

impl Metrics {
    /// The metrics of a one-member step: the `[1]` values that an agent's members-form step
    /// function (`cql::cql_step`, …) returns for E = 1.
    pub(crate) fn of_member(values: Vec<(&'static str, Tensor<1>)>) -> Self {
        let mut m = Self::default();
        for (name, v) in values {
            m.push(name, v);
        }
        m
    }

    /// Records a one-element tensor (detached: metrics never keep a graph alive).
    pub fn push(&mut self, name: &'static str, value: Tensor<1>) {
        self.entries.push((name, value.detach().without_autodiff()));
    }

    pub fn names(&self) -> Vec<&'static str> {
        self.entries.iter().map(|(n, _)| *n).collect()
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Every value in one device readback.
    pub fn read(self) -> Result<MetricValues> {
        if self.entries.is_empty() {
            return Ok(MetricValues(Vec::new()));
        }
        let (names, tensors): (Vec<_>, Vec<_>) = self.entries.into_iter().unzip();
        let tx = tensors
            .into_iter()
            .fold(Transaction::default(), |tx, t| tx.register(t));
        let data = tx.try_execute().map_err(|e| Error::Readback {
            what: "metrics",
            message: format!("{e:?}"),
        })?;
        let mut out = Vec::with_capacity(names.len());
        for (name, d) in names.into_iter().zip(data) {
            let v = d.try_to_vec::<f32>().map_err(|e| Error::Readback {
                what: "metrics",
                message: format!("{e:?}"),
            })?;
            out.push((name, v.first().copied().unwrap_or(f32::NAN)));
        }
        Ok(MetricValues(out))
    }
}

/// Metric values read back to the host.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricValues(pub Vec<(&'static str, f32)>);

impl MetricValues {
    pub fn get(&self, name: &str) -> Option<f32> {
        self.0.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)
    }
}

/// The interface every agent (and HIRO's levels and HiGOC's low level) implements.
pub trait Agent: Send {
    /// Short algorithm name (`bc`, `iql`, `td3_bc`), also written into checkpoints.
    fn name(&self) -> &'static str;
    fn dims(&self) -> AgentDims;
    /// Gradient steps taken so far.
    fn steps(&self) -> u64;
    /// One gradient step on `batch`. Errors when the batch does not fit the agent's dims.
    fn update(&mut self, batch: &Batch) -> Result<Metrics>;
    /// Actions for `obs` `[B, obs_dim]` (and `goals` `[B, goal_dim]`), `[B, act_dim]` in
    /// [-1, 1]. `deterministic` takes the policy's mode; otherwise a sample from a stochastic
    /// policy, or the mode plus exploration noise where the algorithm defines one (TD3+BC).
    /// A deterministic policy without exploration noise (BC-MSE, deterministic IQL) returns
    /// its mode either way.
    fn act(&self, obs: &[f32], goals: Option<&[f32]>, deterministic: bool) -> Result<Vec<f32>>;
    /// [`Agent::act`] at a point that every online `--seeds` member in lockstep reaches
    /// together (HIRO's goal correction, deterministic): a member's agent in lockstep
    /// (`train::lockstep`) makes it one batched call with the others'; any other agent acts.
    /// (Exploring acts are always such points; deterministic ones, evaluation, are not.)
    fn act_in_step(
        &self,
        obs: &[f32],
        goals: Option<&[f32]>,
        deterministic: bool,
    ) -> Result<Vec<f32>> {
        self.act(obs, goals, deterministic)
    }
    /// Writes a checkpoint folder (atomically, see the module docs).
    fn save(&self, dir: &Path) -> Result<()>;
    /// Loads a checkpoint written by an agent of the same kind, dims and network shapes.
    fn load(&mut self, dir: &Path) -> Result<()>;
    /// Every network's parameters with their names, shapes and values (empty for an agent
    /// that does not list them).
    fn named_params(&self) -> Vec<crate::nn::inspect::NamedParam> {
        Vec::new()
    }
    /// Starts from the networks (and normaliser) of a checkpoint of the same kind, dims and
    /// shapes, keeping this agent's config, seed and step count 0, with fresh optimizers:
    /// fine-tuning an earlier run at new learning rates (`[train] init_from`).
    fn start_from(&mut self, dir: &Path) -> Result<()> {
        let _ = dir;
        Err(Error::AgentConfig {
            agent: self.name(),
            key: "init_from",
            value: dir.display().to_string(),
            message: "this agent cannot start from another run's networks".into(),
        })
    }
    /// L2 norm of each network's parameters (targets included), for diagnostics and tests.
    fn param_norms(&self) -> Vec<(&'static str, f32)>;
    /// Per-row regression targets over a whole dataset, for agents that regress on returns
    /// rather than one-step targets (AWR). The training loop puts `per_row[row]` of every
    /// sampled row into [`Batch::returns`] and asks again every `refresh_every` updates
    /// (bootstrapped returns follow the agent's own V). None, the default: one-step targets.
    fn dataset_returns(&self, _ds: &Dataset) -> Option<Result<DatasetReturns>> {
        None
    }
    /// The deterministic acting policy (what `act(.., deterministic = true)` computes) as a
    /// host MLP over raw `[obs | goal]`, the input normaliser folded into its first layer, its
    /// output the action in [−1, 1]: what `subgoal export` writes for use outside the
    /// framework. Agents whose acting is not one network (BCQ's sampled candidates scored by
    /// Q, HIRO's two levels) say so.
    fn export_policy(&self) -> Result<crate::planner::mlp::FlatMlp> {
        Err(Error::Planner {
            message: format!(
                "the `{}` agent does not act through one policy network, so it cannot be \
                 exported as one; export a bc, td3, td3_bc, iql, cql or awr run",
                self.name()
            ),
        })
    }
    /// The goal-conditioned value V(s, g) as host MLPs over raw `[obs | goal]` (the input
    /// normalisers folded in): what the HiGOC planner scores subgoal chains with. IQL exports
    /// its V; actor-critic agents Q(s, g, π(s, g)); agents with neither say so.
    fn export_value(&self) -> Result<ValueModel> {
        Err(Error::Planner {
            message: format!(
                "the `{}` agent has no value network for the planner; \
                 train the low level with kind = \"iql\", \"td3_bc\" or \"cql\"",
                self.name()
            ),
        })
    }
}

/// Q(s, g, π(s, g)) for the planner: the policy's mode (the first `act_dim` outputs of
/// `actor`, through tanh) and member 0 of `critic`, with `norm` folded into both.
pub(crate) fn export_policy_value(
    norm: &InputNormalizer,
    actor: &crate::nn::mlp::Mlp,
    act_dim: usize,
    critic: &crate::nn::critic::QEnsemble,
) -> Result<ValueModel> {
    use crate::planner::export::{InputAffine, export_head, export_mlp};
    use crate::planner::mlp::Activation;
    let (mut mean, mut std) = obs_goal_affine(norm);
    let actor = export_head(
        actor,
        Some(InputAffine {
            mean: &mean,
            std: &std,
        }),
        act_dim,
        Activation::Tanh,
    )?;
    // Actions enter the critic unnormalised.
    mean.extend(std::iter::repeat_n(0.0, act_dim));
    std.extend(std::iter::repeat_n(1.0, act_dim));
    let critic = export_mlp(
        &critic.net,
        0,
        Some(InputAffine {
            mean: &mean,
            std: &std,
        }),
        Activation::Identity,
    )?;
    Ok(ValueModel::Policy { actor, critic })
}

/// The affine map an agent applies to `[obs | goal]`, for folding into an exported network.
pub(crate) fn obs_goal_affine(norm: &InputNormalizer) -> (Vec<f32>, Vec<f32>) {
    let mean = [norm.obs.mean.as_slice(), norm.goal.mean.as_slice()].concat();
    let std = [norm.obs.std.as_slice(), norm.goal.std.as_slice()].concat();
    (mean, std)
}

/// Runs two independent pieces of an update: on two threads on the CPU (burn flex's small ops
/// are single-threaded, so this is how an update uses a second core), one after the other on
/// any other device. A GPU gains nothing from a second host thread (one queue), and burn's
/// wgpu backend is not safe to drive from two threads inside one update: with two branches
/// stepping their optimizers concurrently, a loss read after its branch's step sometimes came
/// back computed from other values (`tests/agents_wgpu.rs` on lavapipe).
pub(crate) fn branches<A: Send, B: Send>(
    device: &Device,
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    if device.clone().without_autodiff() == Device::flex() {
        rayon::join(a, b)
    } else {
        (a(), b())
    }
}

/// A network that is moved out and back in around optimizer steps. Moving (rather than
/// cloning) keeps every parameter buffer uniquely owned, so flex can update it in place.
#[derive(Debug)]
pub(crate) struct Slot<M>(Option<M>);

impl<M> Slot<M> {
    pub(crate) fn new(m: M) -> Self {
        Self(Some(m))
    }

    pub(crate) fn into_inner(self) -> M {
        self.0
            .expect("network lost after a panic in an earlier update")
    }

    pub(crate) fn replace_with(&mut self, f: impl FnOnce(M) -> M) {
        let m = self
            .0
            .take()
            .expect("network lost after a panic in an earlier update");
        self.0 = Some(f(m));
    }
}

impl<M> std::ops::Deref for Slot<M> {
    type Target = M;
    fn deref(&self) -> &M {
        self.0
            .as_ref()
            .expect("network lost after a panic in an earlier update")
    }
}

/// Σ over heads of the per-head mean squared error: `qs` `[E, B]` against `target` `[B]`.
/// TD3 sums the heads' losses; IQL averages them (divide by E). One group of
/// [`ensemble_mse_groups`].
pub fn ensemble_mse(qs: Tensor<2>, target: Tensor<1>) -> Tensor<1> {
    let [e, b] = qs.dims();
    ensemble_mse_groups(qs.reshape([1, e, b]), target.reshape([1, b]))
}

/// [`ensemble_mse`] per group of heads (batched agents: each member's twin): `qs`
/// `[G, H, B]` against `target` `[G, B]` → `[G]`. The fused loss of `nn::fused` (one WGSL
/// kernel forward and one backward on wgpu).
pub use crate::nn::fused::ensemble_mse_groups;

/// Mean over every element of (a − b)²: PyTorch's `F.mse_loss`.
pub fn mse(a: Tensor<2>, b: Tensor<2>) -> Tensor<1> {
    (a - b).square().mean()
}

/// Standard-normal noise `[rows, cols]` from a host RNG (so a seed fixes it on any backend).
pub(crate) fn normal_noise(
    rng: &mut impl rand::Rng,
    rows: usize,
    cols: usize,
    scale: f32,
    clip: Option<f32>,
) -> Vec<f32> {
    use rand_distr::{Distribution, StandardNormal};
    (0..rows * cols)
        .map(|_| {
            let x: f32 = StandardNormal.sample(rng);
            let x = x * scale;
            match clip {
                Some(c) => x.clamp(-c, c),
                None => x,
            }
        })
        .collect()
}

/// Cosine annealing from `lr` to 0 over `total` steps (PyTorch `CosineAnnealingLR`, η_min 0).
pub fn cosine_lr(lr: f64, step: u64, total: u64) -> f64 {
    let t = (step.min(total)) as f64 / total.max(1) as f64;
    lr * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

struct SquaredNorm(Vec<Tensor<1>>);

impl ModuleVisitor for SquaredNorm {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0
            .push(param.val().detach().without_autodiff().square().sum());
    }
}

/// ‖θ‖₂ of a module (one readback).
pub(crate) fn param_norm<M: Module>(module: &M) -> f32 {
    let mut v = SquaredNorm(Vec::new());
    module.visit(&mut v);
    let total = v.0.into_iter().reduce(|a, b| a + b);
    total.map(|t| t.into_scalar::<f32>().sqrt()).unwrap_or(0.0)
}

/// What `agent.json` holds.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct CheckpointMeta<C> {
    pub agent: String,
    pub format: u32,
    pub dims: AgentDims,
    pub steps: u64,
    pub seed: u64,
    pub config: C,
    pub normalizer: InputNormalizer,
    /// The acting-noise stream where it stood, so that an online run resumed from here
    /// explores as it would have (absent in checkpoints written before it was kept).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub act_stream: Option<crate::rng::StreamRng>,
}

impl<C: Clone> CheckpointMeta<C> {
    /// The metadata of a checkpoint written now, in the current format.
    pub(crate) fn new(
        agent: &str,
        dims: AgentDims,
        steps: u64,
        seed: u64,
        config: &C,
        normalizer: &InputNormalizer,
    ) -> Self {
        Self {
            agent: agent.into(),
            format: CHECKPOINT_FORMAT,
            dims,
            steps,
            seed,
            config: config.clone(),
            normalizer: normalizer.clone(),
            act_stream: None,
        }
    }
}

pub(crate) const CHECKPOINT_FORMAT: u32 = 1;
pub(crate) const META_FILE: &str = "agent.json";

use crate::files::io_error as io_err;

/// Writes a checkpoint folder through a sibling temp folder and renames.
pub(crate) fn write_checkpoint(dir: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let name = dir
        .file_name()
        .and_then(|s| s.to_str())
        .ok_or_else(|| Error::Checkpoint {
            path: dir.to_path_buf(),
            key: "path".into(),
            message: "a checkpoint path must end in a folder name".into(),
        })?;
    let sibling = |tag: &str| -> PathBuf {
        dir.with_file_name(format!(".{name}.{tag}-{}-{n}", std::process::id()))
    };
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    let tmp = sibling("tmp");
    // A killed writer's siblings (`.{name}.tmp-<pid>-<n>`, a replay buffer's worth, and
    // `.{name}.old-<pid>-<n>`) would stay forever: remove those of dead processes.
    for tag in ["tmp", "old"] {
        crate::files::remove_stale_temps(
            dir.parent().unwrap_or(Path::new("")),
            &format!(".{name}.{tag}-"),
        );
    }
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
    let result = write(&tmp).and_then(|()| {
        // Flush file contents before the rename makes them visible under the final name.
        for entry in std::fs::read_dir(&tmp).map_err(io_err(&tmp))? {
            let path = entry.map_err(io_err(&tmp))?.path();
            std::fs::File::open(&path)
                .and_then(|f| f.sync_all())
                .map_err(io_err(&path))?;
        }
        if dir.exists() {
            let old = sibling("old");
            std::fs::rename(dir, &old).map_err(io_err(dir))?;
            std::fs::rename(&tmp, dir).map_err(io_err(dir))?;
            let _ = std::fs::remove_dir_all(&old);
        } else {
            std::fs::rename(&tmp, dir).map_err(io_err(dir))?;
        }
        Ok(())
    });
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

pub(crate) fn save_module<M: Module>(module: &M, dir: &Path, file: &str) -> Result<()> {
    let path = dir.join(file);
    module
        .clone()
        .into_record()
        .save(&path)
        .map_err(|e| Error::Checkpoint {
            path: path.clone(),
            key: file.to_string(),
            message: e.to_string(),
        })
}

pub(crate) fn load_module<M: Module>(module: M, dir: &Path, file: &str) -> Result<M> {
    let path = dir.join(file);
    let err = |message: String| Error::Checkpoint {
        path: path.clone(),
        key: file.to_string(),
        message,
    };
    let record = burn::store::ModuleRecord::load(&path).map_err(|e| err(e.to_string()))?;
    module.try_load_record(record).map_err(|e| {
        err(format!(
            "{e} (the checkpoint's network shapes differ from this agent's)"
        ))
    })
}

/// Saves a trained network as `{name}.bpk` and its Adam moments as `{name}.adam`, so a
/// loaded agent takes the steps the saved one would have.
pub(crate) fn save_trained<M: Module>(
    module: &M,
    optim: &Adam,
    dir: &Path,
    name: &str,
) -> Result<()> {
    save_module(module, dir, &format!("{name}.bpk"))?;
    optim.save_moments(module, &dir.join(format!("{name}.adam")))?;
    Ok(())
}

/// Loads what [`save_trained`] wrote into `module`'s shapes, with a fresh optimizer for
/// `device` holding the saved moments (fresh moments where none were saved: a checkpoint
/// written on a GPU, or anywhere before moments were saved).
pub(crate) fn load_trained<M: Module>(
    module: M,
    device: &Device,
    dir: &Path,
    name: &str,
) -> Result<(M, Adam)> {
    let module = load_module(module, dir, &format!("{name}.bpk"))?;
    let mut optim = Adam::new(device);
    optim.load_moments(&module, &dir.join(format!("{name}.adam")))?;
    Ok((module, optim))
}

/// The update-noise stream of update `step`: seeded by (seed, step) alone, so a resumed
/// agent draws exactly the noise an uninterrupted one would have.
pub(crate) fn update_rng(seed: u64, step: u64) -> rand::rngs::SmallRng {
    use rand::SeedableRng;
    rand::rngs::SmallRng::seed_from_u64(seed ^ TRAIN_STREAM ^ step)
}

/// The acting-noise stream an agent starts at after `step` updates: a fresh agent's, and a
/// loaded one's when its checkpoint did not save the stream itself.
pub(crate) fn act_rng(seed: u64, step: u64) -> std::sync::Mutex<crate::rng::StreamRng> {
    use rand::SeedableRng;
    std::sync::Mutex::new(crate::rng::StreamRng::seed_from_u64(
        seed ^ ACT_STREAM ^ step,
    ))
}

const ACT_STREAM: u64 = 0x9e37_79b9_7f4a_7c15;
const TRAIN_STREAM: u64 = 0x632b_e59b_d9b4_e019;

pub(crate) fn write_meta<C: Serialize>(dir: &Path, meta: &CheckpointMeta<C>) -> Result<()> {
    let path = dir.join(META_FILE);
    let text = serde_json::to_string_pretty(meta).map_err(|e| Error::Checkpoint {
        path: path.clone(),
        key: "agent.json".into(),
        message: e.to_string(),
    })?;
    std::fs::write(&path, text).map_err(io_err(&path))
}

/// Reads `agent.json` and checks that it is `agent`'s, in a known format, for `dims`. The
/// config may predate some of its keys: each `(key, value)` of `legacy` (the value as JSON)
/// fills a key the saved config lacks with the value that reproduces what checkpoints written
/// before the key existed hold (a fresh config lacking the key takes its default instead,
/// which may differ).
pub(crate) fn read_meta<C: DeserializeOwned>(
    dir: &Path,
    agent: &str,
    dims: Option<AgentDims>,
    legacy: &[(&str, &str)],
) -> Result<CheckpointMeta<C>> {
    let path = dir.join(META_FILE);
    let text = crate::files::read_text(&path, "agent.json")?;
    let err = |key: &str, message: String| Error::Checkpoint {
        path: path.clone(),
        key: key.to_string(),
        message,
    };
    // Check the name first, so loading another agent's checkpoint says so rather than
    // complaining about its config keys.
    let mut head: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| err("agent.json", e.to_string()))?;
    let found = head.get("agent").and_then(|v| v.as_str()).unwrap_or("");
    if found != agent {
        return Err(err(
            "agent",
            format!("this is a `{found}` checkpoint, not `{agent}`"),
        ));
    }
    if let Some(config) = head.get_mut("config").and_then(|c| c.as_object_mut()) {
        for &(key, value) in legacy {
            if !config.contains_key(key) {
                let value = serde_json::from_str(value).map_err(|e| {
                    err(
                        &format!("config.{key}"),
                        format!("bad legacy value {value:?} ({e}); report this as a bug"),
                    )
                })?;
                config.insert(key.to_string(), value);
            }
        }
    }
    let meta: CheckpointMeta<C> =
        serde_json::from_value(head).map_err(|e| err("agent.json", e.to_string()))?;
    if meta.format != CHECKPOINT_FORMAT {
        return Err(err(
            "format",
            format!(
                "format {} is not the supported {CHECKPOINT_FORMAT}",
                meta.format
            ),
        ));
    }
    if let Some(d) = dims
        && d != meta.dims
    {
        return Err(err(
            "dims",
            format!(
                "checkpoint dims {:?} differ from the agent's {:?}",
                meta.dims, d
            ),
        ));
    }
    Ok(meta)
}

/// Errors unless a checkpoint's value for an architecture key equals the agent's.
pub(crate) fn same_arch<T: PartialEq + std::fmt::Debug>(
    dir: &Path,
    key: &str,
    ours: &T,
    theirs: &T,
) -> Result<()> {
    if ours == theirs {
        Ok(())
    } else {
        Err(Error::Checkpoint {
            path: dir.join(META_FILE),
            key: format!("config.{key}"),
            message: format!(
                "the checkpoint has {theirs:?}, this agent {ours:?}; build the agent from the checkpoint's config"
            ),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::normal_noise;
    use rand::SeedableRng;
    use rand::rngs::SmallRng;
    use rand_distr::{Distribution, StandardNormal};

    /// TD3's target-policy smoothing noise: clip(σ·ε, −c, c), ε ~ N(0, 1) from the host RNG
    /// (`td3_family_step` draws it with σ = policy_noise, c = noise_clip).
    #[test]
    fn normal_noise_scales_then_clips() {
        let (sigma, c) = (0.2f32, 0.3f32);
        let mut rng = SmallRng::seed_from_u64(11);
        let mut same = rng.clone();
        let noise = normal_noise(&mut rng, 100, 2, sigma, Some(c));
        assert_eq!(noise.len(), 200);
        let raw: Vec<f32> = (0..200).map(|_| StandardNormal.sample(&mut same)).collect();
        let (mut above, mut below, mut inside) = (0, 0, 0);
        for (i, (&n, &e)) in noise.iter().zip(&raw).enumerate() {
            let scaled = sigma * e;
            let want = if scaled > c {
                above += 1;
                c
            } else if scaled < -c {
                below += 1;
                -c
            } else {
                inside += 1;
                scaled
            };
            assert_eq!(n, want, "draw {i}: ε = {e}");
        }
        // Both clip sides and the unclipped middle were exercised (|ε| > 1.5 has p ≈ 0.13).
        assert!(
            above > 0 && below > 0 && inside > 100,
            "{above} {below} {inside}"
        );
        // Clip 0 or σ 0: no noise at all. No clip: σ·ε unchanged.
        let mut r = SmallRng::seed_from_u64(11);
        assert!(
            normal_noise(&mut r, 10, 3, 0.2, Some(0.0))
                .iter()
                .all(|&x| x == 0.0)
        );
        assert!(
            normal_noise(&mut r, 10, 3, 0.0, Some(0.5))
                .iter()
                .all(|&x| x == 0.0)
        );
        let mut r = SmallRng::seed_from_u64(11);
        let unclipped = normal_noise(&mut r, 100, 2, sigma, None);
        let scaled: Vec<f32> = raw.iter().map(|e| sigma * e).collect();
        assert_eq!(unclipped, scaled);
    }
}
