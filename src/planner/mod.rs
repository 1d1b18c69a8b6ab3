//! The HiGOC high-level planner (seed 000, Algorithm 2): CEM over the whole latent sequence
//! z_1..z_H of the CVAE, each latent decoded into a subgoal conditioned on the previous one,
//! the chain scored by the low level's value function.
//!
//! Objectives (maximised), with g_0 = s_0, g_{H+1} = g the final goal, and H subgoals:
//! - HiGOC (eq. 4): J = V(s_0, g_1) + Σ_{i=1}^{H−1} V(g_i, g_{i+1}) + V(g_H, g) + λ·Σ_i log p(z_i),
//!   log p the standard-normal prior. The report writes "− λ log p(z)"; read as a maximised
//!   sum that would reward unlikely latents, so the sign is + here: likely latents win.
//! - distance-HiGOC (eq. 5–6): every value term V(·, g_{i+1}) gets + α·||g_{i+1} − g|| (α
//!   signed in the config: the report's +α spreads subgoals away from the goal end), and the
//!   horizon shrinks by one per replanning: H_j = max(H − j, 1).
//!
//! V(g_i, ·) needs a state where it has a subgoal: `PlannerModel::goal_indices` says where the
//! goal coordinates sit in the state vector; the other entries come from
//! `PlannerModel::lift_state` (the dataset's mean observation when exported from a run).
//!
//! CEM: μ = 0, σ = 1 per latent slot (or μ from the previous plan shifted by one slot); each
//! of N iterations draws K candidates from a counter-based generator (`rng`), scores them,
//! keeps the top ρK and refits μ, σ (σ floored at `min_std`). The plan is the best candidate
//! seen. Backends implement the whole loop so it can stay on the device.

pub mod cpu;
pub mod export;
pub mod mlp;
pub mod rng;

use crate::error::{Error, Result};
use mlp::FlatMlp;

/// Which objective the planner maximises.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObjectiveKind {
    /// Eq. 4.
    Higoc,
    /// Eq. 5–6 with the signed distance weight α.
    Distance { alpha: f32 },
}

/// Planner settings; defaults are seed 000's Table 4.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerConfig {
    /// K: candidate latent sequences per iteration.
    pub samples: usize,
    /// ρ: fraction of candidates kept as elites.
    pub elite_fraction: f32,
    /// H: subgoals per plan.
    pub horizon: usize,
    /// N: CEM iterations.
    pub iterations: usize,
    /// λ: weight of Σ log p(z_i), added to the maximised objective.
    pub prior_weight: f32,
    pub objective: ObjectiveKind,
    /// Floor on the refitted σ, so the search never collapses to a point too early.
    pub min_std: f32,
    /// Start from the previous plan's μ shifted by one slot.
    pub warm_start: bool,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            samples: 500,
            elite_fraction: 0.25,
            horizon: 10,
            iterations: 10,
            prior_weight: 0.1,
            objective: ObjectiveKind::Higoc,
            min_std: 0.05,
            warm_start: false,
        }
    }
}

impl PlannerConfig {
    pub fn check(&self) -> Result<()> {
        let bad = |message: String| Err(Error::Planner { message });
        if self.samples < 2 {
            return bad(format!("samples = {} (need ≥ 2)", self.samples));
        }
        if !(self.elite_fraction > 0.0 && self.elite_fraction <= 1.0) {
            return bad(format!(
                "elite_fraction = {} (need 0 < ρ ≤ 1)",
                self.elite_fraction
            ));
        }
        if self.horizon == 0 || self.iterations == 0 {
            return bad("horizon and iterations must be ≥ 1".into());
        }
        Ok(())
    }

    pub fn elites(&self) -> usize {
        ((self.samples as f32 * self.elite_fraction).round() as usize).clamp(1, self.samples)
    }

    /// Horizon of the j-th replanning: H for HiGOC, max(H − j, 1) for distance-HiGOC.
    pub fn horizon_at(&self, replan: usize) -> usize {
        match self.objective {
            ObjectiveKind::Higoc => self.horizon,
            ObjectiveKind::Distance { .. } => self.horizon.saturating_sub(replan).max(1),
        }
    }
}

/// V(s, g) as the planner evaluates it, over rows `[state | goal]` in raw units.
#[derive(Debug, Clone)]
pub enum ValueModel {
    /// A state-value network over `[s | g]` (IQL's V).
    State(FlatMlp),
    /// Q(s, g, π(s, g)) for agents without a V: a deterministic policy over `[s | g]` (its
    /// mode, in [-1, 1]) and one critic head over `[s | g | a]` (TD3+BC, CQL). TD3+BC's actor
    /// is trained against Q1, so that head is the one to plan with.
    Policy { actor: FlatMlp, critic: FlatMlp },
}

impl From<FlatMlp> for ValueModel {
    fn from(v: FlatMlp) -> Self {
        Self::State(v)
    }
}

/// Buffers of [`ValueModel::forward`] beyond the MLP scratch.
#[derive(Debug, Default)]
pub struct ValueScratch {
    pub mlp: mlp::Scratch,
    actions: Vec<f32>,
    critic_in: Vec<f32>,
}

impl ValueModel {
    /// Width of the `[s | g]` rows it takes.
    pub fn input_dim(&self) -> usize {
        match self {
            Self::State(v) => v.input_dim(),
            Self::Policy { actor, .. } => actor.input_dim(),
        }
    }

    /// Multiply-adds per row.
    pub fn macs_per_row(&self) -> usize {
        match self {
            Self::State(v) => v.macs_per_row(),
            Self::Policy { actor, critic } => actor.macs_per_row() + critic.macs_per_row(),
        }
    }

    fn check(&self, state_dim: usize, goal_dim: usize) -> Result<()> {
        let bad = |message: String| Err(Error::Planner { message });
        let sg = state_dim + goal_dim;
        match self {
            Self::State(v) if v.input_dim() != sg || v.output_dim() != 1 => bad(format!(
                "value maps {} → {}, expected state {state_dim} + goal {goal_dim} → 1",
                v.input_dim(),
                v.output_dim()
            )),
            Self::Policy { actor, critic }
                if actor.input_dim() != sg
                    || critic.input_dim() != sg + actor.output_dim()
                    || critic.output_dim() != 1 =>
            {
                bad(format!(
                    "policy maps {} → {} and critic {} → {}, expected state {state_dim} + goal \
                     {goal_dim} → actions, and state + goal + actions → 1",
                    actor.input_dim(),
                    actor.output_dim(),
                    critic.input_dim(),
                    critic.output_dim()
                ))
            }
            _ => Ok(()),
        }
    }

    /// `out[rows] = V(x[rows, state + goal])`.
    pub fn forward(&self, x: &[f32], rows: usize, work: &mut ValueScratch, out: &mut [f32]) {
        match self {
            Self::State(v) => v.forward(x, rows, &mut work.mlp, out),
            Self::Policy { actor, critic } => {
                let (w, a) = (actor.input_dim(), actor.output_dim());
                work.actions.resize(rows * a, 0.0);
                actor.forward(x, rows, &mut work.mlp, &mut work.actions);
                work.critic_in.clear();
                for (row, act) in x.chunks_exact(w).zip(work.actions.chunks_exact(a)) {
                    work.critic_in.extend_from_slice(row);
                    work.critic_in.extend_from_slice(act);
                }
                critic.forward(&work.critic_in, rows, &mut work.mlp, out);
            }
        }
    }
}

/// The networks the planner evaluates, as flat host weights.
#[derive(Debug, Clone)]
pub struct PlannerModel {
    /// D(g_i | g_{i−1}, z_i): input [goal ++ latent], output goal.
    pub decoder: FlatMlp,
    /// V(s, g) over [state ++ goal].
    pub value: ValueModel,
    pub state_dim: usize,
    pub goal_dim: usize,
    pub latent_dim: usize,
    /// Where goal coordinate j sits in a state vector.
    pub goal_indices: Vec<usize>,
    /// The state a subgoal is lifted into before its goal entries are written: V(g_i, ·)
    /// sees `lift_state` with `goal_indices` replaced by g_i. Zeros by default; the dataset's
    /// mean observation ([`PlannerModel::with_lift_state`]) keeps the non-goal entries
    /// (velocities, joint angles) at typical values.
    pub lift_state: Vec<f32>,
}

impl PlannerModel {
    pub fn new(
        decoder: FlatMlp,
        value: impl Into<ValueModel>,
        state_dim: usize,
        goal_dim: usize,
        latent_dim: usize,
        goal_indices: Vec<usize>,
    ) -> Result<Self> {
        let bad = |message: String| Err(Error::Planner { message });
        if decoder.input_dim() != goal_dim + latent_dim || decoder.output_dim() != goal_dim {
            return bad(format!(
                "decoder maps {} → {}, expected goal {goal_dim} + latent {latent_dim} → goal {goal_dim}",
                decoder.input_dim(),
                decoder.output_dim()
            ));
        }
        let value = value.into();
        value.check(state_dim, goal_dim)?;
        if goal_indices.len() != goal_dim || goal_indices.iter().any(|&i| i >= state_dim) {
            return bad(format!(
                "goal_indices {goal_indices:?} must name {goal_dim} state entries < {state_dim}"
            ));
        }
        Ok(Self {
            decoder,
            value,
            state_dim,
            goal_dim,
            latent_dim,
            goal_indices,
            lift_state: vec![0.0; state_dim],
        })
    }

    /// Multiply-adds the CPU backend spends per value term: a state-value MLP's first layer
    /// costs 2·goal_dim per hidden unit there (see `cpu::CpuPlanner::state_values`), any
    /// other value model its full rows.
    pub fn value_macs_per_term(&self) -> usize {
        match &self.value {
            ValueModel::State(v) if v.layers.len() >= 2 => {
                2 * self.goal_dim * v.layers[0].outputs
                    + v.layers[1..]
                        .iter()
                        .map(|l| l.inputs * l.outputs)
                        .sum::<usize>()
            }
            other => other.macs_per_row(),
        }
    }

    /// Lifts subgoals into `template` (length `state_dim`, finite) instead of zeros.
    pub fn with_lift_state(mut self, template: Vec<f32>) -> Result<Self> {
        if template.len() != self.state_dim || template.iter().any(|v| !v.is_finite()) {
            return Err(Error::Planner {
                message: format!(
                    "lift state needs {} finite values, got {}",
                    self.state_dim,
                    template.len()
                ),
            });
        }
        self.lift_state = template;
        Ok(self)
    }
}

/// One planning query.
#[derive(Debug, Clone)]
pub struct PlanRequest<'a> {
    /// s_0, the current state.
    pub state: &'a [f32],
    /// The goal-space projection of s_0 (conditions the first decoder call).
    pub start_goal: &'a [f32],
    /// g, the final goal.
    pub goal: &'a [f32],
    /// Subgoals to plan (H, or H_j for distance-HiGOC).
    pub horizon: usize,
    /// Stream of the counter-based generator (e.g. hash of episode seed and replan index).
    pub seed: u64,
    /// Warm start: μ of a previous plan, `[horizon_prev, latent]`, shifted by one slot.
    pub warm_mean: Option<&'a [f32]>,
}

/// A plan: the best latent sequence found and its subgoals.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// `[H, goal_dim]`.
    pub subgoals: Vec<f32>,
    /// `[H, latent_dim]`.
    pub latents: Vec<f32>,
    pub objective: f32,
    /// Final CEM mean, `[H, latent_dim]` (for warm starts).
    pub mean: Vec<f32>,
    pub horizon: usize,
}

impl Plan {
    pub fn subgoal(&self, i: usize, goal_dim: usize) -> &[f32] {
        &self.subgoals[i * goal_dim..(i + 1) * goal_dim]
    }
}

/// A planner backend runs the whole CEM loop for a request.
pub trait PlannerBackend {
    fn name(&self) -> &'static str;
    fn plan(
        &mut self,
        model: &PlannerModel,
        config: &PlannerConfig,
        request: &PlanRequest,
    ) -> Result<Plan>;

    /// Several independent plans (each with its own settings and request), in request
    /// order. Backends that can stack them into shared passes override this; the result is
    /// what `plan` gives for each one alone.
    fn plan_many(
        &mut self,
        model: &PlannerModel,
        jobs: &[(&PlannerConfig, PlanRequest)],
    ) -> Result<Vec<Plan>> {
        jobs.iter()
            .map(|(config, request)| self.plan(model, config, request))
            .collect()
    }
}

/// log N(z; 0, I) of one latent.
pub fn log_prior(z: &[f32]) -> f32 {
    let d = z.len() as f32;
    -0.5 * z.iter().map(|v| v * v).sum::<f32>() - 0.5 * d * (std::f32::consts::TAU).ln()
}

/// Checks a request's dims against the model.
pub(crate) fn check_request(model: &PlannerModel, r: &PlanRequest) -> Result<()> {
    let bad = |message: String| Err(Error::Planner { message });
    if r.state.len() != model.state_dim {
        return bad(format!(
            "state has {} values, the value net takes {}",
            r.state.len(),
            model.state_dim
        ));
    }
    if r.start_goal.len() != model.goal_dim || r.goal.len() != model.goal_dim {
        return bad(format!(
            "start_goal/goal need {} values, got {}/{}",
            model.goal_dim,
            r.start_goal.len(),
            r.goal.len()
        ));
    }
    if r.horizon == 0 {
        return bad("horizon must be ≥ 1".into());
    }
    if r.state
        .iter()
        .chain(r.start_goal)
        .chain(r.goal)
        .any(|v| !v.is_finite())
    {
        return bad("state or goals contain NaN/Inf".into());
    }
    Ok(())
}

/// The planner backend for a device choice, and one sentence on what was chosen and why:
/// `cpu` → [`cpu::CpuPlanner`]; `wgpu` → [`crate::gpu::WgpuPlanner`] on the best adapter (a
/// software one where there is no GPU), or the `Err` that names the fix; `auto` → the wgpu
/// backend on a real GPU adapter, else the CPU backend (a software adapter is never taken,
/// and a GPU whose pipelines fail to build falls back too, saying so). Adapter choice is
/// `crate::gpu::select`, which shares its probe and classification with `crate::nn::device`.
pub fn backend_for(
    choice: crate::nn::device::DeviceChoice,
    model: &PlannerModel,
) -> Result<(Box<dyn PlannerBackend>, String)> {
    use crate::nn::device::DeviceChoice;
    let selection = crate::gpu::select(choice)?;
    let Some(ctx) = selection.context else {
        return Ok((Box::new(cpu::CpuPlanner::new()), selection.reason));
    };
    match crate::gpu::WgpuPlanner::new(ctx, model) {
        Ok(gpu) => Ok((Box::new(gpu), selection.reason)),
        Err(e) if choice == DeviceChoice::Auto => Ok((
            Box::new(cpu::CpuPlanner::new()),
            format!(
                "{}, but the wgpu planner did not start ({e}); using the CPU",
                selection.reason
            ),
        )),
        Err(e) => Err(e),
    }
}
