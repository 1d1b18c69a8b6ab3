//! The CEM latent planner on the CPU backend: objectives against hand-computed values, and
//! CEM finding the known optimum of a whole subgoal sequence.

use subgoal::planner::cpu::CpuPlanner;
use subgoal::planner::mlp::{Activation, Dense, FlatMlp};
use subgoal::planner::rng;
use subgoal::planner::{
    ObjectiveKind, PlanRequest, PlannerBackend, PlannerConfig, PlannerModel, log_prior,
};

fn dense(inputs: usize, outputs: usize, weight: Vec<f32>, bias: Vec<f32>) -> Dense {
    Dense {
        inputs,
        outputs,
        weight,
        bias,
    }
}

/// 1-d toy: decoder g_i = g_{i−1} + z_i; value V(s, g) = s − g.
fn linear_model() -> PlannerModel {
    let decoder = FlatMlp::new(
        vec![dense(2, 1, vec![1.0, 1.0], vec![0.0])],
        Activation::Relu,
        Activation::Identity,
    )
    .unwrap();
    let value = FlatMlp::new(
        vec![dense(2, 1, vec![1.0, -1.0], vec![0.0])],
        Activation::Relu,
        Activation::Identity,
    )
    .unwrap();
    PlannerModel::new(decoder, value, 1, 1, 1, vec![0]).unwrap()
}

#[test]
fn objectives_match_hand_computed_values() {
    let model = linear_model();
    let req = PlanRequest {
        state: &[0.0],
        start_goal: &[0.0],
        goal: &[3.0],
        horizon: 2,
        seed: 0,
        warm_mean: None,
    };
    // z = (0.5, −1): g_1 = 0.5, g_2 = −0.5.
    // Values: V(0, 0.5) = −0.5, V(0.5, −0.5) = 1, V(−0.5, 3) = −3.5 → −3.
    // Prior: λ·Σ log N(z) = 0.1·(−0.5·(0.25 + 1) − ln 2π) = 0.1·(−0.625 − 1.837877).
    let prior = 0.1 * (-0.625 - (std::f32::consts::TAU).ln());
    let higoc = PlannerConfig {
        prior_weight: 0.1,
        ..Default::default()
    };
    let mut cpu = CpuPlanner::new();
    let s = cpu.evaluate(&model, &higoc, &req, &[0.5, -1.0], 1)[0];
    assert!((s - (-3.0 + prior)).abs() < 1e-5, "HiGOC objective {s}");
    assert_eq!(cpu.subgoals(), &[0.5, -0.5]);
    // distance-HiGOC adds α·(|0.5 − 3| + |−0.5 − 3|) = 0.1·6 = 0.6.
    let distance = PlannerConfig {
        prior_weight: 0.1,
        objective: ObjectiveKind::Distance { alpha: 0.1 },
        ..Default::default()
    };
    let s = cpu.evaluate(&model, &distance, &req, &[0.5, -1.0], 1)[0];
    assert!(
        (s - (-3.0 + prior + 0.6)).abs() < 1e-5,
        "distance-HiGOC objective {s}"
    );
    assert!((log_prior(&[0.0, 0.0]) + (std::f32::consts::TAU).ln()).abs() < 1e-6);
    // The horizon shrinks per replanning only for distance-HiGOC.
    assert_eq!(higoc.horizon_at(3), 10);
    assert_eq!(distance.horizon_at(3), 7);
    assert_eq!(distance.horizon_at(20), 1);
}

/// Value −10·(relu(s − g − 1) + relu(g − s − 1)): steps longer than 1 are penalised. From 0
/// to 5 with 4 subgoals (5 steps) the only penalty-free chain has every step exactly 1, and
/// the prior then prefers z = (1, 1, 1, 1) over any other such chain: a unique optimum over
/// the whole sequence, not just the first latent.
#[test]
fn cem_finds_the_optimum_of_the_whole_sequence() {
    let decoder = FlatMlp::new(
        vec![dense(2, 1, vec![1.0, 1.0], vec![0.0])],
        Activation::Relu,
        Activation::Identity,
    )
    .unwrap();
    let value = FlatMlp::new(
        vec![
            dense(2, 2, vec![1.0, -1.0, -1.0, 1.0], vec![-1.0, -1.0]),
            dense(2, 1, vec![-10.0, -10.0], vec![0.0]),
        ],
        Activation::Relu,
        Activation::Identity,
    )
    .unwrap();
    let model = PlannerModel::new(decoder, value, 1, 1, 1, vec![0]).unwrap();
    let config = PlannerConfig {
        samples: 1000,
        iterations: 25,
        horizon: 4,
        prior_weight: 0.1,
        min_std: 0.01,
        ..Default::default()
    };
    let req = PlanRequest {
        state: &[0.0],
        start_goal: &[0.0],
        goal: &[5.0],
        horizon: 4,
        seed: 7,
        warm_mean: None,
    };
    let plan = CpuPlanner::new().plan(&model, &config, &req).unwrap();
    for (i, z) in plan.latents.iter().enumerate() {
        assert!(
            (z - 1.0).abs() < 0.08,
            "latent {i} = {z}, optimum 1 (plan {:?})",
            plan.latents
        );
    }
    for (i, g) in plan.subgoals.iter().enumerate() {
        assert!((g - (i + 1) as f32).abs() < 0.15, "subgoal {i} = {g}");
    }
    let optimum = 4.0 * 0.1 * log_prior(&[1.0]);
    assert!(
        plan.objective <= optimum + 1e-5 && plan.objective > optimum - 0.05,
        "objective {} vs optimum {optimum}",
        plan.objective
    );
    // Same seed, same plan: the counter-based generator makes CEM deterministic.
    assert_eq!(CpuPlanner::new().plan(&model, &config, &req).unwrap(), plan);
}

#[test]
fn warm_start_shifts_the_previous_mean_and_bad_input_is_an_error() {
    let model = linear_model();
    // One iteration keeping every candidate: the refitted mean is the mean of the draws.
    let config = PlannerConfig {
        samples: 4096,
        iterations: 1,
        elite_fraction: 1.0,
        horizon: 3,
        warm_start: true,
        ..Default::default()
    };
    let prev = [9.0, 1.0, 2.0];
    let req = PlanRequest {
        state: &[0.0],
        start_goal: &[0.0],
        goal: &[1.0],
        horizon: 3,
        seed: 1,
        warm_mean: Some(&prev),
    };
    // The previous mean (9, 1, 2) shifted by one slot is (1, 2, 0): the new last slot starts
    // from the prior.
    let mut cpu = CpuPlanner::new();
    let plan = cpu.plan(&model, &config, &req).unwrap();
    assert_eq!(plan.latents.len(), 3);
    for (m, want) in plan.mean.iter().zip([1.0, 2.0, 0.0]) {
        assert!(
            (m - want).abs() < 0.1,
            "warm-started mean {:?}, expected ≈ (1, 2, 0)",
            plan.mean
        );
    }
    let cold = PlannerConfig {
        warm_start: false,
        ..config.clone()
    };
    assert!(
        cpu.plan(&model, &cold, &req)
            .unwrap()
            .mean
            .iter()
            .all(|m| m.abs() < 0.1)
    );
    let bad = PlanRequest {
        state: &[0.0, 1.0],
        ..req.clone()
    };
    assert!(cpu.plan(&model, &config, &bad).is_err());
    let nan = PlanRequest {
        goal: &[f32::NAN],
        ..req.clone()
    };
    assert!(cpu.plan(&model, &config, &nan).is_err());
    assert!(
        FlatMlp::new(
            vec![dense(2, 1, vec![1.0], vec![0.0])],
            Activation::Relu,
            Activation::Identity
        )
        .is_err()
    );
}

fn naive_forward(mlp: &FlatMlp, x: &[f32], relu: bool) -> Vec<f32> {
    let mut h = x.to_vec();
    for (li, l) in mlp.layers.iter().enumerate() {
        let mut y = l.bias.clone();
        for (i, &xi) in h.iter().enumerate() {
            for o in 0..l.outputs {
                y[o] += xi * l.weight[i * l.outputs + o];
            }
        }
        if li + 1 < mlp.layers.len() {
            let act = |v: f32| if relu { v.max(0.0) } else { v.tanh() };
            y.iter_mut().for_each(|v| *v = act(*v));
        }
        h = y;
    }
    h
}

#[test]
fn batched_mlp_forward_matches_a_naive_loop() {
    // Small (one thread, one block), and large enough to split into per-thread shares of
    // several row blocks, with a one-output value head (the dot-product path).
    let cases = [
        (vec![7, 33, 17, 3], Activation::Tanh, 300),
        (vec![31, 256, 256, 1], Activation::Relu, 1100),
    ];
    for (sizes, act, rows) in cases {
        let mlp = FlatMlp::random(&sizes, act, Activation::Identity, 5);
        let (ind, outd) = (sizes[0], *sizes.last().unwrap());
        let x: Vec<f32> = (0..rows * ind)
            .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
            .collect();
        let mut out = vec![0.0; rows * outd];
        let mut scratch = Default::default();
        mlp.forward(&x, rows, &mut scratch, &mut out);
        for r in [0, 1, 150, 255, 256, 299, rows - 1] {
            let h = naive_forward(&mlp, &x[r * ind..(r + 1) * ind], act == Activation::Relu);
            for o in 0..outd {
                let got = out[r * outd + o];
                assert!(
                    (h[o] - got).abs() < 1e-4 * (1.0 + h[o].abs()),
                    "{sizes:?} row {r} out {o}: {} vs {got}",
                    h[o]
                );
            }
        }
        // The same scratch serves a smaller batch next.
        let mut again = vec![0.0; 10 * outd];
        mlp.forward(&x[..10 * ind], 10, &mut scratch, &mut again);
        assert_eq!(again, out[..10 * outd]);
    }
}

#[test]
fn stacked_plans_match_plans_made_alone() {
    // Random tanh networks over a 3-d goal space with latent 2: plans with different K, H,
    // iteration counts, objectives and warm starts, made together in one `plan_many` call,
    // equal each plan made on its own.
    let decoder = FlatMlp::random(&[5, 16, 3], Activation::Tanh, Activation::Identity, 1);
    let value = FlatMlp::random(&[7, 16, 1], Activation::Tanh, Activation::Identity, 2);
    let model = PlannerModel::new(decoder, value, 4, 3, 2, vec![0, 1, 2]).unwrap();
    let configs = [
        PlannerConfig {
            samples: 32,
            horizon: 3,
            iterations: 3,
            ..Default::default()
        },
        PlannerConfig {
            samples: 9,
            horizon: 5,
            iterations: 1,
            objective: ObjectiveKind::Distance { alpha: -0.3 },
            ..Default::default()
        },
        PlannerConfig {
            samples: 64,
            horizon: 2,
            iterations: 4,
            warm_start: true,
            ..Default::default()
        },
    ];
    let warm = [0.5f32, -0.5, 1.0, 0.25];
    let states: Vec<[f32; 4]> = (0..3).map(|i| [0.1 * i as f32, -0.2, 0.3, 0.05]).collect();
    let goal = [1.0f32, 0.5, -0.5];
    let requests: Vec<PlanRequest> = (0..3)
        .map(|i| PlanRequest {
            state: &states[i],
            start_goal: &states[i][..3],
            goal: &goal,
            horizon: [3, 4, 2][i],
            seed: 10 + i as u64,
            warm_mean: (i == 2).then_some(&warm[..]),
        })
        .collect();
    let alone: Vec<_> = configs
        .iter()
        .zip(&requests)
        .map(|(c, r)| CpuPlanner::new().plan(&model, c, r).unwrap())
        .collect();
    let jobs: Vec<(&PlannerConfig, PlanRequest)> =
        configs.iter().zip(requests.iter().cloned()).collect();
    let together = CpuPlanner::new().plan_many(&model, &jobs).unwrap();
    assert_eq!(together.len(), 3);
    for (i, (a, t)) in alone.iter().zip(&together).enumerate() {
        assert_eq!(t.horizon, requests[i].horizon);
        assert_eq!(a.latents, t.latents, "plan {i}: the same best candidate");
        assert_eq!(a.mean, t.mean, "plan {i}: the same refits");
        for (x, y) in a.subgoals.iter().zip(&t.subgoals) {
            assert!(
                (x - y).abs() < 1e-5,
                "plan {i}: {:?} vs {:?}",
                a.subgoals,
                t.subgoals
            );
        }
        assert!((a.objective - t.objective).abs() < 1e-4);
    }
    // A bad request anywhere in the batch is an error, not a silently skipped plan.
    let mut bad = jobs.clone();
    bad[1].1.goal = &[f32::NAN, 0.0, 0.0];
    assert!(CpuPlanner::new().plan_many(&model, &bad).is_err());
}

#[test]
fn state_values_match_full_rows_through_the_whole_mlp() {
    // The CPU backend builds a state-value MLP's first layer from base rows plus goal
    // coefficients; here every term is recomputed from its full [lift(g_i) | g_{i+1}] row
    // (non-contiguous goal entries, a non-zero lift state, several candidates and plans).
    let (sd, gd, l) = (6, 2, 3);
    let decoder = FlatMlp::random(&[gd + l, 16, gd], Activation::Relu, Activation::Identity, 3);
    let value = FlatMlp::random(
        &[sd + gd, 24, 24, 1],
        Activation::Relu,
        Activation::Identity,
        4,
    );
    let lift = vec![0.3, -0.7, 0.0, 1.1, 0.25, -0.4];
    let goal_indices = vec![4, 1];
    let model = PlannerModel::new(decoder, value.clone(), sd, gd, l, goal_indices.clone())
        .unwrap()
        .with_lift_state(lift.clone())
        .unwrap();
    let state = [0.5, -0.1, 0.9, 0.2, -0.6, 0.05];
    let req = PlanRequest {
        state: &state,
        start_goal: &[-0.6, -0.1],
        goal: &[1.5, 2.0],
        horizon: 3,
        seed: 0,
        warm_mean: None,
    };
    let config = PlannerConfig {
        prior_weight: 0.1,
        ..Default::default()
    };
    let k = 7;
    let latents: Vec<f32> = (0..k * 3 * l)
        .map(|i| ((i * 29 % 17) as f32 / 8.0) - 1.0)
        .collect();
    let mut cpu = CpuPlanner::new();
    let scores = cpu.evaluate(&model, &config, &req, &latents, k).to_vec();
    // The subgoal chains recomputed here, g_i = D(g_{i−1}, z_i) from g_0 = start_goal through
    // the naive loop, not read back from the planner.
    let mut subgoals = Vec::with_capacity(k * 3 * gd);
    for c in 0..k {
        let mut prev = req.start_goal.to_vec();
        for slot in 0..3 {
            let mut x = prev.clone();
            x.extend_from_slice(&latents[(c * 3 + slot) * l..(c * 3 + slot + 1) * l]);
            prev = naive_forward(&model.decoder, &x, true);
            subgoals.extend_from_slice(&prev);
        }
    }
    for (i, (a, b)) in cpu.subgoals().iter().zip(&subgoals).enumerate() {
        assert!((a - b).abs() < 1e-5, "subgoal entry {i}: {a} vs {b}");
    }
    for c in 0..k {
        let g = |i: usize| &subgoals[(c * 3 + i) * gd..(c * 3 + i + 1) * gd];
        let mut want = 0.0;
        for t in 0..=3 {
            let mut row = if t == 0 {
                state.to_vec()
            } else {
                let mut s = lift.clone();
                for (j, &idx) in goal_indices.iter().enumerate() {
                    s[idx] = g(t - 1)[j];
                }
                s
            };
            row.extend_from_slice(if t < 3 { g(t) } else { req.goal });
            want += naive_forward(&value, &row, true)[0];
        }
        for slot in 0..3 {
            want += 0.1 * log_prior(&latents[(c * 3 + slot) * l..(c * 3 + slot + 1) * l]);
        }
        assert!(
            (scores[c] - want).abs() < 1e-4,
            "candidate {c}: {} vs {want}",
            scores[c]
        );
    }
}

/// Decoder g_1 = g_0 + z[0] (1-d goal, 2-d latent), value V(s, g) = g: with s_0 = g_0 = 0,
/// goal 3, H = 1 and λ = 1 a candidate z scores
/// J(z) = V(0, z0) + V(lift(z0), 3) + log N(z) = z0 + 3 − ½(z0² + z1²) − ln 2π.
fn elite_model() -> PlannerModel {
    let decoder = FlatMlp::new(
        vec![dense(3, 1, vec![1.0, 1.0, 0.0], vec![0.0])],
        Activation::Relu,
        Activation::Identity,
    )
    .unwrap();
    let value = FlatMlp::new(
        vec![dense(2, 1, vec![0.0, 1.0], vec![0.0])],
        Activation::Relu,
        Activation::Identity,
    )
    .unwrap();
    PlannerModel::new(decoder, value, 1, 1, 2, vec![0]).unwrap()
}

fn elite_objective(z: &[f32]) -> f32 {
    z[0] + 3.0 - 0.5 * (z[0] * z[0] + z[1] * z[1]) - std::f32::consts::TAU.ln()
}

#[test]
fn cem_refits_mean_and_floored_population_std_on_the_top_elites() {
    // K = 8, ρ = 0.25 → 2 elites; min_std 0.3. Iteration i draws candidate c's latent d as
    // μ_d + σ_d·normal(seed, i·K·n + c·n + d), n = H·latent = 2.
    let model = elite_model();
    let (k, n, seed) = (8usize, 2usize, 3u64);
    let config = PlannerConfig {
        samples: k,
        elite_fraction: 0.25,
        horizon: 1,
        iterations: 1,
        prior_weight: 1.0,
        min_std: 0.3,
        ..Default::default()
    };
    assert_eq!(config.elites(), 2);
    let req = PlanRequest {
        state: &[0.0],
        start_goal: &[0.0],
        goal: &[3.0],
        horizon: 1,
        seed,
        warm_mean: None,
    };
    // Iteration 0 (μ = 0, σ = 1), seed 3, by hand from the generator:
    //   c   z0        z1         J − 3 + ln 2π = z0 − ½|z|²
    //   0   0.862739  0.138274    0.481020   ← best
    //   1   1.613450 −2.275746   −2.277670
    //   2  −0.763362 −0.876158   −1.438549
    //   3   0.070024 −0.866165   −0.307548
    //   4   1.442289  1.922765   −1.446323
    //   5   0.336861  0.997167   −0.217047   ← second
    //   6  −1.865895  0.995682   −4.102367
    //   7  −1.033707  1.033879   −2.102434
    // Elites {0, 5}: μ = ((0.862739 + 0.336861)/2, (0.138274 + 0.997167)/2)
    //                  = (0.599800, 0.567721);
    // population σ = |difference|/2 = (0.262939, 0.429446) → floored: (0.3, 0.429446)
    // (sample σ would be √2 larger: 0.371851, 0.607324).
    let z0: Vec<f32> = (0..k * n).map(|i| rng::normal(seed, i as u64)).collect();
    let table = [
        [0.862739, 0.138274],
        [1.61345, -2.275746],
        [-0.763362, -0.876158],
        [0.070024, -0.866165],
        [1.442289, 1.922765],
        [0.336861, 0.997167],
        [-1.865895, 0.995682],
        [-1.033707, 1.033879],
    ];
    for c in 0..k {
        for d in 0..n {
            assert!(
                (z0[c * n + d] - table[c][d]).abs() < 1e-5,
                "draw ({c}, {d}) = {} vs {}",
                z0[c * n + d],
                table[c][d]
            );
        }
    }
    // The planner scores them as J above.
    let scores = CpuPlanner::new()
        .evaluate(&model, &config, &req, &z0, k)
        .to_vec();
    for c in 0..k {
        let want = elite_objective(&z0[c * n..(c + 1) * n]);
        assert!(
            (scores[c] - want).abs() < 1e-5,
            "J({c}) = {} vs {want}",
            scores[c]
        );
    }
    let mu1 = [0.599800f32, 0.567721];
    let sigma1 = [0.3f32, 0.429446];
    let plan = CpuPlanner::new().plan(&model, &config, &req).unwrap();
    for d in 0..n {
        assert!(
            (plan.mean[d] - mu1[d]).abs() < 1e-5,
            "μ after one iteration {:?}, want {mu1:?}",
            plan.mean
        );
    }
    // The plan is the best candidate seen: c = 0.
    assert!((plan.latents[0] - 0.862739).abs() < 1e-5 && (plan.latents[1] - 0.138274).abs() < 1e-5);
    assert!(
        (plan.subgoals[0] - 0.862739).abs() < 1e-5,
        "{:?}",
        plan.subgoals
    );
    assert!((plan.objective - elite_objective(&table[0])).abs() < 1e-5);

    // σ is only visible through the next iteration's draws: z = μ¹ + σ¹·ε with
    // ε = normal(seed, K·n + c·n + d). Refit it here with population σ floored at min_std,
    // and check the planner's second mean against it and against the wrong refits.
    let refit = |sigma: [f32; 2]| -> Vec<f32> {
        let z: Vec<f32> = (0..k * n)
            .map(|i| mu1[i % n] + sigma[i % n] * rng::normal(seed, (k * n + i) as u64))
            .collect();
        let mut order: Vec<usize> = (0..k).collect();
        order.sort_by(|&a, &b| {
            elite_objective(&z[b * n..(b + 1) * n])
                .total_cmp(&elite_objective(&z[a * n..(a + 1) * n]))
        });
        (0..n)
            .map(|d| (z[order[0] * n + d] + z[order[1] * n + d]) / 2.0)
            .collect()
    };
    let two = PlannerConfig {
        iterations: 2,
        ..config.clone()
    };
    let plan2 = CpuPlanner::new().plan(&model, &two, &req).unwrap();
    // By hand (iteration 1's elites are its candidates 3 and 2): μ² ≈ (0.581070, 0.120132).
    let want = refit(sigma1);
    for d in 0..n {
        assert!(
            (plan2.mean[d] - want[d]).abs() < 1e-4,
            "μ after two iterations {:?}, want {want:?}",
            plan2.mean
        );
        assert!((want[d] - [0.581070, 0.120132][d]).abs() < 1e-4, "{want:?}");
    }
    // Neither the sample σ nor an unfloored σ gives that mean.
    let sample = refit([0.3f32.max(0.262939 * 2f32.sqrt()), 0.429446 * 2f32.sqrt()]);
    let unfloored = refit([0.262939, 0.429446]);
    for wrong in [sample, unfloored] {
        assert!(
            (0..n).any(|d| (plan2.mean[d] - wrong[d]).abs() > 1e-3),
            "the mean {:?} does not tell the σ refits apart ({wrong:?})",
            plan2.mean
        );
    }
    // Iteration 1's best (J − 3 + ln 2π = 0.4506) is below iteration 0's 0.4810: still c = 0.
    assert_eq!(plan2.latents, plan.latents);
}
