//! The CPU planner backend: the CEM loop with every candidate of an iteration scored in
//! batched GEMMs — one decoder pass per subgoal slot over all K candidates, then one value
//! pass over all K·(H+1) (state, goal) pairs.
//!
//! [`PlannerBackend::plan_many`] runs several plans' CEM loops in lockstep: each iteration
//! stacks every plan's candidates into the same decoder and value passes, so many small plans
//! (a sweep's episodes running side by side) cost a few large GEMMs instead of many small
//! ones. Each plan's samples, elites and refits are its own: a plan made alone or together
//! with others draws the same candidates and ranks them the same way.

use super::mlp::{FlatMlp, Scratch, structured_first};
use super::{
    ObjectiveKind, Plan, PlanRequest, PlannerBackend, PlannerConfig, PlannerModel, ValueModel,
    ValueScratch, check_request, log_prior,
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
    /// First-layer base rows and per-row goal coefficients of [`CpuPlanner::state_values`].
    bases: Vec<f32>,
    base_of_row: Vec<u32>,
    pair_coefs: Vec<f32>,
    scores: Vec<f32>,
    order: Vec<usize>,
}

/// Where one plan's candidates sit in the stacked buffers of [`CpuPlanner::evaluate_stacked`].
#[derive(Debug, Clone, Copy)]
struct Block {
    /// First candidate (row of `scores`); its latents start at `latent_at`, its subgoals at
    /// `subgoal_at`.
    first: usize,
    k: usize,
    horizon: usize,
    latent_at: usize,
    subgoal_at: usize,
}

impl Block {
    /// Stacks blocks of `(k, horizon)` one after another.
    fn layout(shapes: impl Iterator<Item = (usize, usize)>, l: usize, gd: usize) -> Vec<Self> {
        let (mut first, mut latent_at, mut subgoal_at) = (0, 0, 0);
        shapes
            .map(|(k, horizon)| {
                let b = Block {
                    first,
                    k,
                    horizon,
                    latent_at,
                    subgoal_at,
                };
                first += k;
                latent_at += k * horizon * l;
                subgoal_at += k * horizon * gd;
                b
            })
            .collect()
    }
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
        assert_eq!(latents.len(), k * r.horizon * model.latent_dim);
        let blocks = Block::layout(
            std::iter::once((k, r.horizon)),
            model.latent_dim,
            model.goal_dim,
        );
        self.evaluate_stacked(model, &[(config, r)], &blocks, latents);
        &self.scores[..k]
    }

    pub fn subgoals(&self) -> &[f32] {
        &self.subgoals
    }

    /// Scores the candidates of every block (`jobs[i]` owns `blocks[i]`) in shared passes;
    /// scores land in `self.scores`, subgoals in `self.subgoals`, both stacked by block.
    fn evaluate_stacked(
        &mut self,
        model: &PlannerModel,
        jobs: &[(&PlannerConfig, &PlanRequest)],
        blocks: &[Block],
        latents: &[f32],
    ) {
        let (l, gd) = (model.latent_dim, model.goal_dim);
        let candidates: usize = blocks.iter().map(|b| b.k).sum();
        let subgoal_len: usize = blocks.iter().map(|b| b.k * b.horizon * gd).sum();
        let max_h = blocks.iter().map(|b| b.horizon).max().unwrap_or(0);
        // 1. Decode the chains slot by slot, every block still that long in one pass:
        //    g_i = D(g_{i−1}, z_i), g_0 = start_goal.
        self.subgoals.resize(subgoal_len, 0.0);
        for slot in 0..max_h {
            self.decoder_in.clear();
            for (b, (_, r)) in blocks.iter().zip(jobs) {
                if slot >= b.horizon {
                    continue;
                }
                let h = b.horizon;
                for c in 0..b.k {
                    if slot == 0 {
                        self.decoder_in.extend_from_slice(r.start_goal);
                    } else {
                        let at = b.subgoal_at + (c * h + slot - 1) * gd;
                        self.decoder_in
                            .extend_from_slice(&self.subgoals[at..at + gd]);
                    }
                    let at = b.latent_at + (c * h + slot) * l;
                    self.decoder_in.extend_from_slice(&latents[at..at + l]);
                }
            }
            let rows = self.decoder_in.len() / (gd + l);
            self.decoder_out.resize(rows * gd, 0.0);
            model.decoder.forward(
                &self.decoder_in,
                rows,
                &mut self.scratch,
                &mut self.decoder_out,
            );
            let mut row = 0;
            for b in blocks.iter().filter(|b| slot < b.horizon) {
                for c in 0..b.k {
                    let at = b.subgoal_at + (c * b.horizon + slot) * gd;
                    self.subgoals[at..at + gd]
                        .copy_from_slice(&self.decoder_out[row * gd..(row + 1) * gd]);
                    row += 1;
                }
            }
        }
        // 2. All value terms at once: term 0 = (s_0, g_1), term i = (lift(g_i), g_{i+1}),
        //    term H = (lift(g_H), g).
        let rows: usize = blocks.iter().map(|b| b.k * (b.horizon + 1)).sum();
        self.values.resize(rows, 0.0);
        match &model.value {
            ValueModel::State(v) if v.layers.len() >= 2 => {
                self.state_values(model, v, jobs, blocks, rows)
            }
            _ => self.full_row_values(model, jobs, blocks, rows),
        }
        // 3. Sum the terms, add the prior and (distance-HiGOC) the distance terms.
        self.scores.resize(candidates, 0.0);
        let mut value_row = 0;
        for (b, (config, r)) in blocks.iter().zip(jobs) {
            let h = b.horizon;
            for c in 0..b.k {
                let mut s: f32 = self.values[value_row..value_row + h + 1].iter().sum();
                value_row += h + 1;
                for slot in 0..h {
                    let at = b.latent_at + (c * h + slot) * l;
                    s += config.prior_weight * log_prior(&latents[at..at + l]);
                }
                if let ObjectiveKind::Distance { alpha } = config.objective {
                    // The last term's second argument is g itself: its distance is 0.
                    for slot in 0..h {
                        let at = b.subgoal_at + (c * h + slot) * gd;
                        let d: f32 = self.subgoals[at..at + gd]
                            .iter()
                            .zip(r.goal)
                            .map(|(a, b)| (a - b) * (a - b))
                            .sum::<f32>()
                            .sqrt();
                        s += alpha * d;
                    }
                }
                self.scores[b.first + c] = s;
            }
        }
    }

    /// Value terms through the whole MLP over full `[state | goal]` rows (any value model).
    fn full_row_values(
        &mut self,
        model: &PlannerModel,
        jobs: &[(&PlannerConfig, &PlanRequest)],
        blocks: &[Block],
        rows: usize,
    ) {
        let (gd, sd) = (model.goal_dim, model.state_dim);
        let width = sd + gd;
        self.value_in.clear();
        self.value_in.resize(rows * width, 0.0);
        let mut at_row = 0;
        for (b, (_, r)) in blocks.iter().zip(jobs) {
            let h = b.horizon;
            for c in 0..b.k {
                for t in 0..=h {
                    let row = &mut self.value_in[at_row * width..(at_row + 1) * width];
                    at_row += 1;
                    if t == 0 {
                        row[..sd].copy_from_slice(r.state);
                    } else {
                        let at = b.subgoal_at + (c * h + t - 1) * gd;
                        let g = &self.subgoals[at..at + gd];
                        row[..sd].copy_from_slice(&model.lift_state);
                        for (j, &idx) in model.goal_indices.iter().enumerate() {
                            row[idx] = g[j];
                        }
                    }
                    let next = if t < h {
                        let at = b.subgoal_at + (c * h + t) * gd;
                        &self.subgoals[at..at + gd]
                    } else {
                        r.goal
                    };
                    row[sd..].copy_from_slice(next);
                }
            }
        }
        model
            .value
            .forward(&self.value_in, rows, &mut self.value_work, &mut self.values);
    }

    /// Value terms of a state-value MLP without materialising its `[state | goal]` rows: they
    /// differ only in goal entries (a lifted subgoal is `lift_state` with its goal entries
    /// written; term 0 is s_0), so the first layer is a per-plan base row (bias + the fixed
    /// entries' product, for s_0 or for the lift state) plus 2·goal_dim weight rows scaled
    /// by (g_i, g_{i+1}): 4 multiply-adds per hidden unit for 2-D goals instead of 31.
    fn state_values(
        &mut self,
        model: &PlannerModel,
        v: &FlatMlp,
        jobs: &[(&PlannerConfig, &PlanRequest)],
        blocks: &[Block],
        rows: usize,
    ) {
        let (gd, sd) = (model.goal_dim, model.state_dim);
        let first = &v.layers[0];
        let h = first.outputs;
        let w_row = |i: usize| &first.weight[i * h..(i + 1) * h];
        // bases[0] = the lift state's row (goal entries zero), bases[1 + j] = job j's s_0.
        let base_of = |x: &[f32], skip_goal: bool, out: &mut Vec<f32>| {
            let at = out.len();
            out.extend_from_slice(&first.bias);
            for (i, &xi) in x.iter().enumerate() {
                if xi == 0.0 || (skip_goal && model.goal_indices.contains(&i)) {
                    continue;
                }
                for (o, &w) in out[at..].iter_mut().zip(w_row(i)) {
                    *o += xi * w;
                }
            }
        };
        self.bases.clear();
        base_of(&model.lift_state, true, &mut self.bases);
        for (_, r) in jobs {
            base_of(r.state, false, &mut self.bases);
        }
        // Per row: which base, and the coefficients of the goal weight rows.
        self.base_of_row.clear();
        self.pair_coefs.clear();
        for (j, (b, (_, r))) in blocks.iter().zip(jobs).enumerate() {
            let hz = b.horizon;
            for c in 0..b.k {
                for t in 0..=hz {
                    if t == 0 {
                        self.base_of_row.push(1 + j as u32);
                        self.pair_coefs.extend(std::iter::repeat_n(0.0, gd));
                    } else {
                        self.base_of_row.push(0);
                        let at = b.subgoal_at + (c * hz + t - 1) * gd;
                        self.pair_coefs
                            .extend_from_slice(&self.subgoals[at..at + gd]);
                    }
                    if t < hz {
                        let at = b.subgoal_at + (c * hz + t) * gd;
                        self.pair_coefs
                            .extend_from_slice(&self.subgoals[at..at + gd]);
                    } else {
                        self.pair_coefs.extend_from_slice(r.goal);
                    }
                }
            }
        }
        let weight_rows: Vec<&[f32]> = model
            .goal_indices
            .iter()
            .map(|&i| w_row(i))
            .chain((0..gd).map(|j| w_row(sd + j)))
            .collect();
        let (bases, base_of_row, coefs) = (&self.bases, &self.base_of_row, &self.pair_coefs);
        let fill = |start: usize, n: usize, dst: &mut [f32]| {
            for r in 0..n {
                let row = start + r;
                let base = base_of_row[row] as usize * h;
                structured_first(
                    &bases[base..base + h],
                    &coefs[row * 2 * gd..(row + 1) * 2 * gd],
                    &weight_rows,
                    v.hidden,
                    &mut dst[r * h..(r + 1) * h],
                );
            }
        };
        v.forward_with_first(
            rows,
            fill,
            model.value_macs_per_term(),
            &mut self.value_work.mlp,
            &mut self.values,
        );
    }
}

/// One plan's CEM state.
struct Search {
    mean: Vec<f32>,
    std: Vec<f32>,
    best: Plan,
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
        Ok(self
            .plan_many(model, &[(config, r.clone())])?
            .pop()
            .expect("one plan per job"))
    }

    fn plan_many(
        &mut self,
        model: &PlannerModel,
        jobs: &[(&PlannerConfig, PlanRequest)],
    ) -> Result<Vec<Plan>> {
        for (config, r) in jobs {
            config.check()?;
            check_request(model, r)?;
        }
        let (l, gd) = (model.latent_dim, model.goal_dim);
        let mut searches: Vec<Search> = jobs
            .iter()
            .map(|(config, r)| {
                let n = r.horizon * l;
                let mut mean = vec![0.0f32; n];
                if let (true, Some(prev)) = (config.warm_start, r.warm_mean) {
                    // Shift by one slot: the old second latent becomes the first; the new
                    // last slot starts from the prior.
                    for (i, m) in mean.iter_mut().enumerate() {
                        if let Some(&v) = prev.get(i + l) {
                            *m = v;
                        }
                    }
                }
                Search {
                    mean,
                    std: vec![1.0f32; n],
                    best: Plan {
                        subgoals: vec![0.0; r.horizon * gd],
                        latents: vec![0.0; n],
                        objective: f32::NEG_INFINITY,
                        mean: vec![],
                        horizon: r.horizon,
                    },
                }
            })
            .collect();
        let mut latents = std::mem::take(&mut self.latents);
        let rounds = jobs.iter().map(|(c, _)| c.iterations).max().unwrap_or(0);
        for it in 0..rounds {
            // The plans still iterating, stacked.
            let live: Vec<usize> = (0..jobs.len())
                .filter(|&j| it < jobs[j].0.iterations)
                .collect();
            let blocks = Block::layout(
                live.iter().map(|&j| (jobs[j].0.samples, jobs[j].1.horizon)),
                l,
                gd,
            );
            let total: usize = blocks.iter().map(|b| b.k * b.horizon * l).sum();
            latents.resize(total, 0.0);
            for (b, &j) in blocks.iter().zip(&live) {
                let (s, r) = (&searches[j], &jobs[j].1);
                let n = b.horizon * l;
                let base = (it * b.k * n) as u64;
                // Counter-based draws: any split of the block gives the same samples, so
                // large blocks are drawn on every pool thread (log + cos per draw).
                let draw = |at: usize, zs: &mut [f32]| {
                    for (i, z) in zs.iter_mut().enumerate() {
                        let i = at + i;
                        let d = i % n;
                        *z = s.mean[d] + s.std[d] * super::rng::normal(r.seed, base + i as u64);
                    }
                };
                let block = &mut latents[b.latent_at..b.latent_at + b.k * n];
                const CHUNK: usize = 8192;
                if block.len() > CHUNK {
                    use rayon::prelude::*;
                    block
                        .par_chunks_mut(CHUNK)
                        .enumerate()
                        .for_each(|(c, zs)| draw(c * CHUNK, zs));
                } else {
                    draw(0, block);
                }
            }
            let live_jobs: Vec<(&PlannerConfig, &PlanRequest)> =
                live.iter().map(|&j| (jobs[j].0, &jobs[j].1)).collect();
            self.evaluate_stacked(model, &live_jobs, &blocks, &latents);
            for (b, &j) in blocks.iter().zip(&live) {
                let config = jobs[j].0;
                let (k, h, n) = (b.k, b.horizon, b.horizon * l);
                let elites = config.elites();
                let z = &latents[b.latent_at..b.latent_at + k * n];
                let scores = &self.scores[b.first..b.first + k];
                // Non-finite scores (a diverged value net) sort last instead of poisoning
                // the fit.
                let key = |i: usize| {
                    if scores[i].is_finite() {
                        scores[i]
                    } else {
                        f32::NEG_INFINITY
                    }
                };
                self.order.clear();
                self.order.extend(0..k);
                self.order
                    .select_nth_unstable_by(elites - 1, |&a, &b| key(b).total_cmp(&key(a)));
                let elite = &self.order[..elites];
                let top = elite
                    .iter()
                    .copied()
                    .max_by(|&a, &b| key(a).total_cmp(&key(b)))
                    .expect("elites ≥ 1");
                let s = &mut searches[j];
                if key(top) > s.best.objective {
                    s.best.objective = key(top);
                    s.best.latents.copy_from_slice(&z[top * n..(top + 1) * n]);
                    let at = b.subgoal_at + top * h * gd;
                    s.best
                        .subgoals
                        .copy_from_slice(&self.subgoals[at..at + h * gd]);
                }
                for d in 0..n {
                    let m = elite.iter().map(|&c| z[c * n + d]).sum::<f32>() / elites as f32;
                    let v = elite
                        .iter()
                        .map(|&c| (z[c * n + d] - m).powi(2))
                        .sum::<f32>()
                        / elites as f32;
                    s.mean[d] = m;
                    s.std[d] = v.sqrt().max(config.min_std);
                }
            }
        }
        self.latents = latents;
        Ok(searches
            .into_iter()
            .map(|mut s| {
                s.best.mean = s.mean;
                s.best
            })
            .collect())
    }
}
