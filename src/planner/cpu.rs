//! The CPU planner backend: the CEM loop with every candidate of an iteration scored in
//! batched GEMMs — one decoder pass per subgoal slot over all K candidates, then one value
//! pass over all K·(H+1) (state, goal) pairs.

use super::mlp::Scratch;
use super::{
    ObjectiveKind, Plan, PlanRequest, PlannerBackend, PlannerConfig, PlannerModel, ValueScratch,
    check_request, log_prior,
};
use crate::error::Result;

/// Buffers reused across calls (sized on first use).
#[derive(Debug, Default)]
pub struct CpuPlanner {
    scratch: Scratch,
    value_work: ValueScratch,
    latents: Vec<f32>,
    subgoals: Vec<f32>,
    decoder_in: Vec<f32>,
    decoder_out: Vec<f32>,
    value_in: Vec<f32>,
    values: Vec<f32>,
    scores: Vec<f32>,
    order: Vec<usize>,
}

impl CpuPlanner {
    pub fn new() -> Self {
        Self::default()
    }

    /// Scores `k` candidate latent sequences `latents [k, H, latent]`: returns the objective
    /// of each and leaves their subgoals in `self.subgoals [k, H, goal]`.
    pub fn evaluate(
        &mut self,
        model: &PlannerModel,
        config: &PlannerConfig,
        r: &PlanRequest,
        latents: &[f32],
        k: usize,
    ) -> &[f32] {
        let (h, l, gd, sd) = (r.horizon, model.latent_dim, model.goal_dim, model.state_dim);
        assert_eq!(latents.len(), k * h * l);
        // 1. Decode the chain slot by slot: g_i = D(g_{i−1}, z_i), g_0 = start_goal.
        self.subgoals.resize(k * h * gd, 0.0);
        self.decoder_in.resize(k * (gd + l), 0.0);
        self.decoder_out.resize(k * gd, 0.0);
        for slot in 0..h {
            for c in 0..k {
                let row = &mut self.decoder_in[c * (gd + l)..(c + 1) * (gd + l)];
                let prev = if slot == 0 {
                    r.start_goal
                } else {
                    &self.subgoals[(c * h + slot - 1) * gd..(c * h + slot) * gd]
                };
                row[..gd].copy_from_slice(prev);
                row[gd..].copy_from_slice(&latents[(c * h + slot) * l..(c * h + slot + 1) * l]);
            }
            model.decoder.forward(
                &self.decoder_in,
                k,
                &mut self.scratch,
                &mut self.decoder_out,
            );
            for c in 0..k {
                self.subgoals[(c * h + slot) * gd..(c * h + slot + 1) * gd]
                    .copy_from_slice(&self.decoder_out[c * gd..(c + 1) * gd]);
            }
        }
        // 2. All value terms at once: term 0 = (s_0, g_1), term i = (lift(g_i), g_{i+1}),
        //    term H = (lift(g_H), g).
        let terms = h + 1;
        let width = sd + gd;
        self.value_in.clear();
        self.value_in.resize(k * terms * width, 0.0);
        for c in 0..k {
            for t in 0..terms {
                let row = &mut self.value_in[(c * terms + t) * width..(c * terms + t + 1) * width];
                if t == 0 {
                    row[..sd].copy_from_slice(r.state);
                } else {
                    let g = &self.subgoals[(c * h + t - 1) * gd..(c * h + t) * gd];
                    row[..sd].copy_from_slice(&model.lift_state);
                    for (j, &idx) in model.goal_indices.iter().enumerate() {
                        row[idx] = g[j];
                    }
                }
                let next = if t < h {
                    &self.subgoals[(c * h + t) * gd..(c * h + t + 1) * gd]
                } else {
                    r.goal
                };
                row[sd..].copy_from_slice(next);
            }
        }
        self.values.resize(k * terms, 0.0);
        model.value.forward(
            &self.value_in,
            k * terms,
            &mut self.value_work,
            &mut self.values,
        );
        // 3. Sum the terms, add the prior and (distance-HiGOC) the distance terms.
        self.scores.resize(k, 0.0);
        for c in 0..k {
            let mut s: f32 = self.values[c * terms..(c + 1) * terms].iter().sum();
            for slot in 0..h {
                s += config.prior_weight
                    * log_prior(&latents[(c * h + slot) * l..(c * h + slot + 1) * l]);
            }
            if let ObjectiveKind::Distance { alpha } = config.objective {
                // The last term's second argument is g itself: its distance is 0.
                for slot in 0..h {
                    let g = &self.subgoals[(c * h + slot) * gd..(c * h + slot + 1) * gd];
                    let d: f32 = g
                        .iter()
                        .zip(r.goal)
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum::<f32>()
                        .sqrt();
                    s += alpha * d;
                }
            }
            self.scores[c] = s;
        }
        &self.scores
    }

    pub fn subgoals(&self) -> &[f32] {
        &self.subgoals
    }
}

impl PlannerBackend for CpuPlanner {
    fn name(&self) -> &'static str {
        "cpu"
    }

    fn plan(
        &mut self,
        model: &PlannerModel,
        config: &PlannerConfig,
        r: &PlanRequest,
    ) -> Result<Plan> {
        config.check()?;
        check_request(model, r)?;
        let (k, h, l, gd) = (config.samples, r.horizon, model.latent_dim, model.goal_dim);
        let n = h * l;
        let elites = config.elites();
        let mut mean = vec![0.0f32; n];
        if let (true, Some(prev)) = (config.warm_start, r.warm_mean) {
            // Shift by one slot: the old second latent becomes the first; the new last slot
            // starts from the prior.
            for (i, m) in mean.iter_mut().enumerate() {
                if let Some(&v) = prev.get(i + l) {
                    *m = v;
                }
            }
        }
        let mut std = vec![1.0f32; n];
        let mut best = Plan {
            subgoals: vec![0.0; h * gd],
            latents: vec![0.0; n],
            objective: f32::NEG_INFINITY,
            mean: vec![],
            horizon: h,
        };
        let mut latents = std::mem::take(&mut self.latents);
        latents.resize(k * n, 0.0);
        for it in 0..config.iterations {
            let base = (it * k * n) as u64;
            for (i, z) in latents.iter_mut().enumerate() {
                let j = i % n;
                *z = mean[j] + std[j] * super::rng::normal(r.seed, base + i as u64);
            }
            self.evaluate(model, config, r, &latents, k);
            self.order.clear();
            self.order.extend(0..k);
            let scores = &self.scores;
            // Non-finite scores (a diverged value net) sort last instead of poisoning the fit.
            let key = |i: usize| {
                if scores[i].is_finite() {
                    scores[i]
                } else {
                    f32::NEG_INFINITY
                }
            };
            self.order
                .select_nth_unstable_by(elites - 1, |&a, &b| key(b).total_cmp(&key(a)));
            let top = self.order[..elites]
                .iter()
                .copied()
                .max_by(|&a, &b| key(a).total_cmp(&key(b)))
                .expect("elites ≥ 1");
            if key(top) > best.objective {
                best.objective = key(top);
                best.latents
                    .copy_from_slice(&latents[top * n..(top + 1) * n]);
                best.subgoals
                    .copy_from_slice(&self.subgoals[top * h * gd..(top + 1) * h * gd]);
            }
            for j in 0..n {
                let m = self.order[..elites]
                    .iter()
                    .map(|&c| latents[c * n + j])
                    .sum::<f32>()
                    / elites as f32;
                let v = self.order[..elites]
                    .iter()
                    .map(|&c| (latents[c * n + j] - m).powi(2))
                    .sum::<f32>()
                    / elites as f32;
                mean[j] = m;
                std[j] = v.sqrt().max(config.min_std);
            }
        }
        self.latents = latents;
        best.mean = mean;
        Ok(best)
    }
}
