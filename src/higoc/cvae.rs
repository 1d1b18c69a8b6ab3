//! The subgoal CVAE of HiGOC: a conditional VAE over pairs of subgoals in goal space.
//!
//! Paper: the HiGOC report (seed 000), §2.1 (model and loss, eq. 1) and §3.3 (Figure 6 and
//! the hyperparameters). The encoder E(z | g_t, g_{t+N}) maps a subgoal and the one N steps
//! later in the same episode to a Gaussian posterior over a latent z; the decoder
//! D(g_{t+N} | g_t, z) maps the earlier subgoal and a latent back to the later one. The
//! planner searches the latent space (z ~ N(0, I) is the prior it scores and samples), and the
//! low level's noisy goals (eq. 3) decode perturbed latents.
//!
//! Networks (Figure 6), all ReLU, with `hidden` the hidden widths (the report: one layer of 64)
//! and d the goal dimension, L the latent dimension (8):
//! - encoder `[ĝ_t | ĝ_{t+N}]` (2d) → hidden → 2L outputs (μ, log σ);
//! - decoder `[ĝ_t | z]` (d + L) → hidden → d outputs ĝ_{t+N} (linear).
//!
//! ĝ are goals normalised with the dataset's goal-space statistics (a [`Normalizer`] over the
//! goal-space projections φ(s) of every dataset observation): ĝ = (g − m) / s per dimension.
//! The networks and the loss work in those units, so a maze whose coordinates span ten metres
//! and a locomotion goal space of velocities train with the same learning rate; the public
//! host API ([`SubgoalCvae::encode`], [`SubgoalCvae::decode`], [`HostCvae`]) takes and returns
//! raw goal units, and [`SubgoalCvae::export`] folds the normaliser into the first and last
//! layers so the planner never applies it itself.
//!
//! Loss, over a batch of B pairs (c_b, g_b) = (ĝ_t, ĝ_{t+N}) with ε_b ~ N(0, I):
//!
//!   (μ_b, log σ_b) = E(c_b, g_b),  log σ clamped to [−4, 15],  z_b = μ_b + σ_b ⊙ ε_b,
//!   L_rec = (1/B) Σ_b Σ_k (D(c_b, z_b)_k − g_{b,k})²,
//!   L_KL  = (1/B) Σ_b Σ_j −½ (1 + 2 log σ_{b,j} − μ_{b,j}² − σ_{b,j}²),
//!   L     = L_rec + β · L_KL,   β = `kl_weight` (1 in eq. 1; 0.1 here, see the field).
//!
//! Implementation details and why:
//! - Sums over dimensions, means over rows (the standard ELBO form) rather than BCQ's mean over
//!   everything (`nn::vae::vae_loss`): with means, the weight of the KL against the
//!   reconstruction would change with the latent and goal widths. The report writes the
//!   reconstruction term as |ĝ − g|; squared error is the Gaussian log-likelihood the ELBO
//!   needs and what CVAE codes use.
//! - The encoder's second head is log σ (clamped to [−4, 15] as in `nn::vae`, the bounds of
//!   Fujimoto's BCQ code) rather than the report's log σ²: the same model, and the clamp keeps
//!   exp(·) finite early in training.
//! - Pairs: row t uniform over the dataset, partner min(t + N, last row of t's episode)
//!   ([`SubgoalPairSampler`]). One epoch is ceil(rows / batch_size) batches (pairs are drawn
//!   with replacement, so an epoch sees about as many pairs as the dataset has rows), capped by
//!   `max_steps_per_epoch` for quick runs.
//! - Adam (PyTorch defaults, the report's "default β₁ and β₂") with cosine annealing from `lr`
//!   to 0 over every step of every epoch (the report's "cosine annealing scheduler").
//! - Reparameterisation noise comes from a host RNG seeded by `fit`'s seed, so a seed gives the
//!   same model on every backend. Losses are summed on the device and read back once per
//!   epoch, never per step.
//! - The exported encoder keeps only the μ head: the sampler and the planner encode to the
//!   posterior mean (see [`GoalCodec`]) and add their own noise.

use crate::agents::{
    Metrics, Slot, cosine_lr, load_module, normal_noise, save_module, write_checkpoint,
};
use crate::data::{
    Dataset, GoalCodec, GoalSpace, SubgoalPairBatch, SubgoalPairConfig, SubgoalPairSampler,
};
use crate::env::vector::episode_seed;
use crate::error::{Error, Result};
use crate::nn::adam::Adam;
use crate::nn::mlp::{Activation as NetActivation, Mlp, MlpConfig};
use crate::nn::normalizer::{DEFAULT_EPS, Normalizer};
use crate::nn::tensor2;
use crate::nn::vae::{LOG_STD_MAX, LOG_STD_MIN};
use crate::planner::export::{InputAffine, export_head, export_mlp, fold_output_affine};
use crate::planner::mlp::{Activation, FlatMlp, Scratch};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The name in config errors and checkpoint metadata.
pub const NAME: &str = "cvae";
/// The checkpoint's metadata file.
pub const META_FILE: &str = "cvae.json";
/// The checkpoint's weights file (encoder and decoder).
pub const WEIGHTS_FILE: &str = "cvae.bpk";
/// Version of the checkpoint layout [`SubgoalCvae::save`] writes.
pub const CHECKPOINT_FORMAT: u32 = 1;

/// RNG streams of one `fit` (pairs and reparameterisation noise never share draws).
const PAIR_STREAM: usize = 0x5c_0a1;
const NOISE_STREAM: usize = 0x5c_0a2;

/// CVAE settings; defaults are seed 000's §3.3.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CvaeConfig {
    /// Hidden widths of both the encoder and the decoder (report: `[64]`, `hidden_size`).
    pub hidden: Vec<usize>,
    /// Latent width L (report: 8, `latent_dim`).
    pub latent_dim: usize,
    /// Adam learning rate at the start of the cosine schedule (report: 0.01, `lr`).
    pub lr: f64,
    /// Passes over the dataset (report: 30, `epochs`).
    pub epochs: usize,
    /// Subgoal pairs per gradient step (report: 2048, `batch_size`).
    pub batch_size: usize,
    /// N: steps between g_t and g_{t+N}, clamped at the episode end (the report gives none;
    /// 50, its replanning patience, so one latent spans one subgoal interval).
    pub spacing: usize,
    /// β: weight of the KL term. Eq. 1 adds the two terms unweighted (β = 1), but on
    /// normalised maze2d goals β = 1 collapses the posterior (measured: KL 0.000 nats,
    /// reconstruction 0.67 = the latent-free error, so every decode is the conditional mean
    /// and the planner has nothing to choose from); β = 0.1 keeps 1.7 nats and cuts the
    /// reconstruction error 8× (0.085), while the prior still covers the posteriors.
    pub kl_weight: f64,
    /// Caps the batches of one epoch, for quick runs (report: none, every epoch is
    /// ceil(rows / batch_size) batches).
    pub max_steps_per_epoch: Option<usize>,
}

impl Default for CvaeConfig {
    fn default() -> Self {
        Self {
            hidden: vec![64],
            latent_dim: 8,
            lr: 0.01,
            epochs: 30,
            batch_size: 2048,
            spacing: 50,
            kl_weight: 0.1,
            max_steps_per_epoch: None,
        }
    }
}

fn config_err(key: &'static str, value: String, message: &str) -> Error {
    Error::AgentConfig {
        agent: NAME,
        key,
        value,
        message: message.into(),
    }
}

impl CvaeConfig {
    /// Errors for a value no CVAE can be built or trained with.
    pub fn check(&self) -> Result<()> {
        if self.hidden.contains(&0) {
            return Err(config_err(
                "hidden",
                format!("{:?}", self.hidden),
                "hidden widths must be positive",
            ));
        }
        for (key, value) in [
            ("latent_dim", self.latent_dim),
            ("epochs", self.epochs),
            ("batch_size", self.batch_size),
            ("spacing", self.spacing),
        ] {
            if value == 0 {
                return Err(config_err(key, "0".into(), "must be at least 1"));
            }
        }
        if self.max_steps_per_epoch == Some(0) {
            return Err(config_err(
                "max_steps_per_epoch",
                "0".into(),
                "must be at least 1, or left out for full epochs",
            ));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(config_err(
                "lr",
                self.lr.to_string(),
                "the learning rate must be positive and finite",
            ));
        }
        if !(self.kl_weight >= 0.0 && self.kl_weight.is_finite()) {
            return Err(config_err(
                "kl_weight",
                self.kl_weight.to_string(),
                "the KL weight must be finite and >= 0",
            ));
        }
        Ok(())
    }

    /// Gradient steps in one epoch over `rows` dataset rows.
    pub fn steps_per_epoch(&self, rows: usize) -> usize {
        let full = rows.div_ceil(self.batch_size.max(1)).max(1);
        self.max_steps_per_epoch.map_or(full, |cap| full.min(cap))
    }

    fn mlp(&self) -> MlpConfig {
        MlpConfig {
            hidden: self.hidden.clone(),
            activation: NetActivation::Relu,
            layer_norm: false,
        }
    }
}

/// Encoder and decoder, in normalised goal units.
#[derive(Module, Debug)]
pub struct CvaeNets {
    /// `[ĝ_t | ĝ_{t+N}]` → `[μ | log σ]` (unclamped).
    pub encoder: Mlp,
    /// `[ĝ_t | z]` → ĝ_{t+N}.
    pub decoder: Mlp,
}

impl CvaeNets {
    /// (μ, log σ clamped to [`LOG_STD_MIN`], [`LOG_STD_MAX`]), both `[B, latent]`.
    pub fn encode(&self, cond: Tensor<2>, goal: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let out = self.encoder.forward2(Tensor::cat(vec![cond, goal], 1));
        let latent = out.dims()[1] / 2;
        (
            out.clone().narrow(1, 0, latent),
            out.narrow(1, latent, latent)
                .clamp(LOG_STD_MIN, LOG_STD_MAX),
        )
    }

    /// ĝ_{t+N} `[B, goal]` for latents `z` `[B, latent]`.
    pub fn decode(&self, cond: Tensor<2>, z: Tensor<2>) -> Tensor<2> {
        self.decoder.forward2(Tensor::cat(vec![cond, z], 1))
    }
}

/// (1/B) Σ_b Σ_k (recon − target)²_{b,k} → `[1]`.
pub fn reconstruction_loss(recon: Tensor<2>, target: Tensor<2>) -> Tensor<1> {
    (recon - target).square().sum_dim(1).mean()
}

/// (1/B) Σ_b Σ_j KL(N(μ, σ) ‖ N(0, 1))_{b,j} = (1/B) Σ −½(1 + 2 log σ − μ² − σ²) → `[1]`.
/// The per-row sum form; `nn::vae::vae_kl` is BCQ's mean over every element.
pub fn gaussian_kl_sum(mean: Tensor<2>, log_std: Tensor<2>) -> Tensor<1> {
    let log_var = log_std.mul_scalar(2.0);
    (log_var.clone().add_scalar(1.0) - mean.square() - log_var.exp())
        .sum_dim(1)
        .mean()
        .mul_scalar(-0.5)
}

/// The CVAE objective and its two terms, each `[1]`.
pub struct CvaeLoss {
    /// L_rec + β·L_KL.
    pub total: Tensor<1>,
    pub recon: Tensor<1>,
    pub kl: Tensor<1>,
}

/// L = L_rec + `kl_weight`·L_KL (see the module docs).
pub fn cvae_loss(
    recon: Tensor<2>,
    target: Tensor<2>,
    mean: Tensor<2>,
    log_std: Tensor<2>,
    kl_weight: f64,
) -> CvaeLoss {
    let recon = reconstruction_loss(recon, target);
    let kl = gaussian_kl_sum(mean, log_std);
    CvaeLoss {
        total: recon.clone() + kl.clone().mul_scalar(kl_weight),
        recon,
        kl,
    }
}

/// Mean losses of one epoch (normalised goal units).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CvaeEpoch {
    /// 0-based.
    pub epoch: usize,
    /// L_rec + β·L_KL.
    pub loss: f32,
    pub recon: f32,
    pub kl: f32,
}

/// What [`SubgoalCvae::fit`] did, epoch by epoch.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CvaeTrainReport {
    pub epochs: Vec<CvaeEpoch>,
}

/// What `cvae.json` holds.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CvaeMeta {
    model: String,
    format: u32,
    goal_dim: usize,
    latent_dim: usize,
    seed: u64,
    config: CvaeConfig,
    goal_normalizer: Normalizer,
}

/// The subgoal CVAE: burn networks on a training device, the goal normaliser and the config.
pub struct SubgoalCvae {
    config: CvaeConfig,
    goal_dim: usize,
    goal_norm: Normalizer,
    /// The initialisation seed, recorded in checkpoints.
    seed: u64,
    /// The plain device batches and inference run on.
    inner: Device,
    /// Autodiff device the networks train on.
    train: Device,
    nets: Slot<CvaeNets>,
}

impl std::fmt::Debug for SubgoalCvae {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SubgoalCvae")
            .field("goal_dim", &self.goal_dim)
            .field("config", &self.config)
            .field("goal_norm", &self.goal_norm)
            .finish_non_exhaustive()
    }
}

fn input_err(field: &'static str, expected: usize, got: usize, what: String) -> Error {
    Error::AgentInput {
        agent: NAME,
        field,
        expected,
        got,
        what,
    }
}

fn read_rows(t: Tensor<2>, what: &'static str) -> Result<Vec<f32>> {
    t.try_into_vec_as::<f32>().map_err(|e| Error::Readback {
        what,
        message: format!("{e:?}"),
    })
}

/// The goal-space statistics of `ds`: mean and std (+ [`DEFAULT_EPS`]) of φ(s) over every row.
pub fn goal_normalizer(ds: &Dataset, space: &GoalSpace) -> Result<Normalizer> {
    check_space(ds, space)?;
    let (od, gd) = (ds.obs_dim(), space.dim());
    let mut goals = vec![0.0; ds.len() * gd];
    for (row, out) in ds
        .observations()
        .as_slice()
        .chunks_exact(od)
        .zip(goals.chunks_exact_mut(gd))
    {
        space.project(row, out);
    }
    Normalizer::from_rows(&goals, gd, DEFAULT_EPS)
}

fn check_space(ds: &Dataset, space: &GoalSpace) -> Result<()> {
    if ds.is_empty() {
        return Err(Error::Dataset {
            path: ds.origin().to_path_buf(),
            key: "observations".into(),
            row: None,
            message: "the dataset has no rows to draw subgoal pairs from".into(),
            fix: "train the CVAE on a non-empty dataset".into(),
        });
    }
    if space.obs_dim() != ds.obs_dim() {
        return Err(Error::DataConfig {
            key: "goal_space".into(),
            message: format!(
                "is defined over obs_dim {} but the dataset {} has {}",
                space.obs_dim(),
                ds.origin().display(),
                ds.obs_dim()
            ),
            fix: "build the goal space from the env the data came from".into(),
        });
    }
    Ok(())
}

impl SubgoalCvae {
    /// Fresh networks (PyTorch-default initialisation from `seed`) for goals of `goal_dim`
    /// dimensions normalised by `goal_norm`.
    pub fn new(
        goal_dim: usize,
        goal_norm: Normalizer,
        config: CvaeConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        config.check()?;
        if goal_dim == 0 {
            return Err(config_err(
                "goal_dim",
                "0".into(),
                "a subgoal CVAE needs a goal space of at least one dimension",
            ));
        }
        if goal_norm.dim() != goal_dim || goal_norm.std.len() != goal_dim {
            return Err(Error::Normalizer {
                message: format!(
                    "the CVAE's goal normaliser has {} features, the goal space {goal_dim}",
                    goal_norm.dim()
                ),
            });
        }
        if let Some(i) = (0..goal_dim).find(|&i| {
            !(goal_norm.mean[i].is_finite() && goal_norm.std[i].is_finite())
                || goal_norm.std[i] <= 0.0
        }) {
            return Err(Error::Normalizer {
                message: format!(
                    "goal feature {i}: mean {} / std {} cannot normalise (std must be positive)",
                    goal_norm.mean[i], goal_norm.std[i]
                ),
            });
        }
        let train = device.clone().autodiff();
        let mut rng = SmallRng::seed_from_u64(seed);
        let latent = config.latent_dim;
        let mlp = config.mlp();
        let encoder = Mlp::new(2 * goal_dim, 2 * latent, &mlp, 1, &train, &mut rng);
        let decoder = Mlp::new(goal_dim + latent, goal_dim, &mlp, 1, &train, &mut rng);
        Ok(Self {
            config,
            goal_dim,
            goal_norm,
            seed,
            inner: device.clone().without_autodiff(),
            train,
            nets: Slot::new(CvaeNets { encoder, decoder }),
        })
    }

    pub fn goal_dim(&self) -> usize {
        self.goal_dim
    }

    pub fn latent_dim(&self) -> usize {
        self.config.latent_dim
    }

    pub fn config(&self) -> &CvaeConfig {
        &self.config
    }

    /// The goal-space statistics the networks' inputs and outputs are normalised with.
    pub fn goal_normalizer(&self) -> &Normalizer {
        &self.goal_norm
    }

    /// Trains on subgoal pairs of `ds` in `space`; shows an indicatif progress bar unless
    /// `quiet`; returns per-epoch mean losses. Every call runs the whole schedule (`epochs`
    /// epochs, cosine learning rate from `lr` to 0) with fresh Adam moments.
    pub fn fit(
        &mut self,
        ds: &Dataset,
        space: &GoalSpace,
        seed: u64,
        quiet: bool,
    ) -> Result<CvaeTrainReport> {
        check_space(ds, space)?;
        if space.dim() != self.goal_dim {
            return Err(Error::DataConfig {
                key: "goal_space".into(),
                message: format!(
                    "has {} dimensions, the CVAE was built for {}",
                    space.dim(),
                    self.goal_dim
                ),
                fix: "train the CVAE on the goal space it was built for".into(),
            });
        }
        let c = self.config.clone();
        let (gd, latent) = (self.goal_dim, c.latent_dim);
        let mut pairs = SubgoalPairSampler::new(
            ds,
            space.clone(),
            SubgoalPairConfig { spacing: c.spacing },
            episode_seed(seed, PAIR_STREAM, 0),
        )?;
        let mut noise_rng = SmallRng::seed_from_u64(episode_seed(seed, NOISE_STREAM, 0));
        let mut batch = SubgoalPairBatch::new(c.batch_size, gd);
        let per_epoch = c.steps_per_epoch(ds.len());
        let total = (per_epoch * c.epochs) as u64;
        let mut optim = Adam::new(&self.train);

        let bar = crate::progress::progress_bar(quiet, total, 0, "train cvae".into());

        let mut report = CvaeTrainReport::default();
        let mut step = 0u64;
        for epoch in 0..c.epochs {
            let mut sums: Option<(Tensor<1>, Tensor<1>, Tensor<1>)> = None;
            for _ in 0..per_epoch {
                if crate::interrupt::requested() {
                    bar.abandon();
                    return Err(crate::interrupt::stopped(
                        format!("the CVAE stopped at step {step} of {total}, before it was saved"),
                        "run the same command again (the CVAE trains again from its start)".into(),
                    ));
                }
                pairs.sample_into(&mut batch);
                self.goal_norm.apply(&mut batch.cond);
                self.goal_norm.apply(&mut batch.target);
                let b = batch.len();
                let cond = tensor2(&batch.cond, b, gd, &self.inner);
                let target = tensor2(&batch.target, b, gd, &self.inner);
                let noise = normal_noise(&mut noise_rng, b, latent, 1.0, None);
                let noise = tensor2(&noise, b, latent, &self.inner);

                let nets = &*self.nets;
                let (mean, log_std) = nets.encode(cond.clone(), target.clone());
                let z = mean.clone() + noise * log_std.clone().exp();
                let loss = cvae_loss(nets.decode(cond, z), target, mean, log_std, c.kl_weight);
                let mut grads = loss.total.backward();
                let grads = GradientsParams::from_module(&mut grads, nets);
                let lr = cosine_lr(c.lr, step, total);
                self.nets.replace_with(|m| optim.step(lr, m, grads));

                let detached = |t: &Tensor<1>| t.clone().detach().without_autodiff();
                let now = (
                    detached(&loss.total),
                    detached(&loss.recon),
                    detached(&loss.kl),
                );
                sums = Some(match sums {
                    None => now,
                    Some((t, r, k)) => (t + now.0, r + now.1, k + now.2),
                });
                step += 1;
                bar.inc(1);
            }
            let (t, r, k) = sums.expect("an epoch has at least one step");
            let mut metrics = Metrics::default();
            metrics.push("cvae_loss", t);
            metrics.push("cvae_recon", r);
            metrics.push("cvae_kl", k);
            let values = metrics.read()?;
            let mean_of = |name: &str| values.get(name).unwrap_or(f32::NAN) / per_epoch as f32;
            let row = CvaeEpoch {
                epoch,
                loss: mean_of("cvae_loss"),
                recon: mean_of("cvae_recon"),
                kl: mean_of("cvae_kl"),
            };
            for (metric, value) in [
                ("cvae_loss", row.loss),
                ("cvae_recon", row.recon),
                ("cvae_kl", row.kl),
            ] {
                if !value.is_finite() {
                    bar.abandon();
                    return Err(Error::NonFinite {
                        metric: metric.into(),
                        step,
                        value,
                        checkpoint: None,
                    });
                }
            }
            bar.set_message(format!(
                "train cvae: epoch {}/{} loss {:.4} (recon {:.4}, kl {:.4})",
                epoch + 1,
                c.epochs,
                row.loss,
                row.recon,
                row.kl
            ));
            report.epochs.push(row);
        }
        bar.finish_and_clear();
        Ok(report)
    }

    /// Rows of `[B, width]` in raw goal units, normalised and uploaded.
    fn upload_goals(&self, field: &'static str, rows: usize, goals: &[f32]) -> Result<Tensor<2>> {
        let gd = self.goal_dim;
        if goals.len() != rows * gd {
            return Err(input_err(
                field,
                rows * gd,
                goals.len(),
                format!("{rows} rows of {gd}"),
            ));
        }
        Ok(tensor2(
            &self.goal_norm.normalized(goals),
            rows,
            gd,
            &self.inner,
        ))
    }

    fn rows_of(&self, cond: &[f32]) -> Result<usize> {
        let gd = self.goal_dim;
        if cond.is_empty() || !cond.len().is_multiple_of(gd) {
            return Err(input_err(
                "cond",
                gd,
                cond.len(),
                format!("a whole number (>= 1) of rows of {gd}"),
            ));
        }
        Ok(cond.len() / gd)
    }

    /// The posterior (μ, log σ), each `[B, latent]`, of pairs `cond` = g_t and `goal` =
    /// g_{t+N} (`[B, goal_dim]` each, raw goal units), through the burn networks.
    pub fn encode(&self, cond: &[f32], goal: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let rows = self.rows_of(cond)?;
        let c = self.upload_goals("cond", rows, cond)?;
        let g = self.upload_goals("goal", rows, goal)?;
        let (mean, log_std) = self.nets.valid().encode(c, g);
        Ok((
            read_rows(mean, "cvae latent means")?,
            read_rows(log_std, "cvae latent log-stds")?,
        ))
    }

    /// D(g_t, z) `[B, goal_dim]` in raw goal units for `cond` `[B, goal_dim]` (raw) and `z`
    /// `[B, latent]`, through the burn networks.
    pub fn decode(&self, cond: &[f32], z: &[f32]) -> Result<Vec<f32>> {
        let rows = self.rows_of(cond)?;
        let latent = self.latent_dim();
        if z.len() != rows * latent {
            return Err(input_err(
                "z",
                rows * latent,
                z.len(),
                format!("{rows} rows of {latent}"),
            ));
        }
        let c = self.upload_goals("cond", rows, cond)?;
        let z = tensor2(z, rows, latent, &self.inner);
        let mut out = read_rows(self.nets.valid().decode(c, z), "cvae decoded goals")?;
        self.goal_norm.denormalize(&mut out);
        Ok(out)
    }

    /// Writes an atomic checkpoint folder: `cvae.json` (format, config, dims, seed, goal
    /// normaliser) and `cvae.bpk` (encoder and decoder weights).
    pub fn save(&self, dir: &Path) -> Result<()> {
        write_checkpoint(dir, |tmp| {
            let meta = CvaeMeta {
                model: NAME.into(),
                format: CHECKPOINT_FORMAT,
                goal_dim: self.goal_dim,
                latent_dim: self.latent_dim(),
                seed: self.seed,
                config: self.config.clone(),
                goal_normalizer: self.goal_norm.clone(),
            };
            let path = tmp.join(META_FILE);
            let text = serde_json::to_string_pretty(&meta).map_err(|e| Error::Checkpoint {
                path: path.clone(),
                key: META_FILE.into(),
                message: e.to_string(),
            })?;
            std::fs::write(&path, text).map_err(|source| Error::Io { path, source })?;
            save_module(&*self.nets, tmp, WEIGHTS_FILE)
        })
    }

    /// Loads a folder written by [`SubgoalCvae::save`] onto `device`.
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        let path = dir.join(META_FILE);
        let err = |key: &str, message: String| Error::Checkpoint {
            path: dir.to_path_buf(),
            key: key.into(),
            message,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| {
            err(
                META_FILE,
                format!(
                    "cannot read {} ({e}); fix: point at a folder written by SubgoalCvae::save \
                     (a HiGOC run keeps it in RUN/cvae), or train the CVAE first",
                    path.display()
                ),
            )
        })?;
        let head: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| err(META_FILE, format!("{e}; fix: re-train the CVAE")))?;
        let model = head.get("model").and_then(|v| v.as_str()).unwrap_or("");
        if model != NAME {
            return Err(err(
                "model",
                format!(
                    "this is not a subgoal CVAE checkpoint (model `{model}`); fix: point at \
                     the folder SubgoalCvae::save wrote"
                ),
            ));
        }
        let meta: CvaeMeta = serde_json::from_value(head)
            .map_err(|e| err(META_FILE, format!("{e}; fix: re-train the CVAE")))?;
        if meta.format != CHECKPOINT_FORMAT {
            return Err(err(
                "format",
                format!(
                    "format {} is not the supported {CHECKPOINT_FORMAT}; fix: re-train the CVAE \
                     with this version",
                    meta.format
                ),
            ));
        }
        if meta.latent_dim != meta.config.latent_dim {
            return Err(err(
                "latent_dim",
                format!(
                    "{} disagrees with config.latent_dim {}; fix: re-train the CVAE",
                    meta.latent_dim, meta.config.latent_dim
                ),
            ));
        }
        let mut cvae = Self::new(
            meta.goal_dim,
            meta.goal_normalizer,
            meta.config,
            meta.seed,
            device,
        )
        .map_err(|e| err(META_FILE, format!("{e}; fix: re-train the CVAE")))?;
        let nets = load_module((*cvae.nets).clone(), dir, WEIGHTS_FILE)?;
        cvae.nets = Slot::new(nets);
        Ok(cvae)
    }

    /// Host copies for the planner and the sampler (normalisers folded in).
    pub fn export(&self) -> Result<HostCvae> {
        let (gd, latent) = (self.goal_dim, self.latent_dim());
        let Normalizer { mean, std } = &self.goal_norm;
        let nets = &*self.nets;

        let pair_mean = [mean.as_slice(), mean.as_slice()].concat();
        let pair_std = [std.as_slice(), std.as_slice()].concat();
        let encoder = export_head(
            &nets.encoder,
            Some(InputAffine {
                mean: &pair_mean,
                std: &pair_std,
            }),
            latent,
            Activation::Identity,
        )?;

        let cond_z_mean = [mean.as_slice(), &vec![0.0; latent]].concat();
        let cond_z_std = [std.as_slice(), &vec![1.0; latent]].concat();
        let mut decoder = export_mlp(
            &nets.decoder,
            0,
            Some(InputAffine {
                mean: &cond_z_mean,
                std: &cond_z_std,
            }),
            Activation::Identity,
        )?;
        let last = decoder.layers.last_mut().expect("an MLP has a layer");
        fold_output_affine(last, mean, std)?;

        Ok(HostCvae {
            encoder,
            decoder,
            goal_dim: gd,
            latent_dim: latent,
        })
    }
}

/// Encoder and decoder as host MLPs over raw goal units.
#[derive(Debug, Clone)]
pub struct HostCvae {
    /// `[cond | goal]` → μ (the log σ head is dropped).
    pub encoder: FlatMlp,
    /// `[cond | z]` → goal.
    pub decoder: FlatMlp,
    pub goal_dim: usize,
    pub latent_dim: usize,
}

/// `[a_r | b_r]` for each of `n` rows of `a` (`a_w` wide) and `b` (`b_w` wide).
fn concat_rows(n: usize, a: &[f32], a_w: usize, b: &[f32], b_w: usize) -> Vec<f32> {
    assert!(
        a.len() == n * a_w && b.len() == n * b_w,
        "HostCvae: {n} rows need {}+{} values, got {}+{}",
        n * a_w,
        n * b_w,
        a.len(),
        b.len()
    );
    let mut x = Vec::with_capacity(n * (a_w + b_w));
    for (ra, rb) in a.chunks_exact(a_w).zip(b.chunks_exact(b_w)) {
        x.extend_from_slice(ra);
        x.extend_from_slice(rb);
    }
    x
}

impl GoalCodec for HostCvae {
    fn latent_dim(&self) -> usize {
        self.latent_dim
    }

    fn encode(&self, cond: &[f32], goal: &[f32], z_out: &mut [f32]) {
        self.encode_batch(1, cond, goal, z_out);
    }

    fn decode(&self, cond: &[f32], z: &[f32], goal_out: &mut [f32]) {
        self.decode_batch(1, cond, z, goal_out);
    }

    fn encode_batch(&self, n: usize, cond: &[f32], goals: &[f32], z_out: &mut [f32]) {
        if n == 0 {
            return;
        }
        let gd = self.goal_dim;
        let x = concat_rows(n, cond, gd, goals, gd);
        self.encoder.forward(&x, n, &mut Scratch::default(), z_out);
    }

    fn decode_batch(&self, n: usize, cond: &[f32], z: &[f32], goals_out: &mut [f32]) {
        if n == 0 {
            return;
        }
        let x = concat_rows(n, cond, self.goal_dim, z, self.latent_dim);
        self.decoder
            .forward(&x, n, &mut Scratch::default(), goals_out);
    }
}

/// Computes the goal normaliser from `ds`, builds a CVAE (initialised from `seed`) and fits it
/// (pairs and noise also from `seed`).
pub fn train_cvae(
    ds: &Dataset,
    space: &GoalSpace,
    config: &CvaeConfig,
    seed: u64,
    device: &Device,
    quiet: bool,
) -> Result<(SubgoalCvae, CvaeTrainReport)> {
    let norm = goal_normalizer(ds, space)?;
    let mut cvae = SubgoalCvae::new(space.dim(), norm, config.clone(), seed, device)?;
    let report = cvae.fit(ds, space, seed, quiet)?;
    Ok((cvae, report))
}
