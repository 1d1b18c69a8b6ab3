//! The learning core against hand-computed numbers: losses, log-probs (including the tanh
//! correction, checked by integrating the density), ensemble MLPs, target copies and the
//! Polyak update, and device selection.

use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::LinearConfig;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand::rngs::SmallRng;
use subgoal::agents::iql::{awr_actor_loss, expectile_loss};
use subgoal::agents::td3_bc::td3_bc_actor_loss;
use subgoal::agents::{cosine_lr, ensemble_mse, mse};
use subgoal::nn::adam::Adam;
use subgoal::nn::critic::QEnsemble;
use subgoal::nn::device::{AdapterClass, DeviceChoice, probe_adapters, resolve_device};
use subgoal::nn::init::{LayerInit, MlpInit, orthogonal};
use subgoal::nn::members;
use subgoal::nn::mlp::{Members, Mlp, MlpConfig, Params};
use subgoal::nn::policy::{
    GaussianConfig, GaussianPolicy, LogStdAffineConfig, Squash, gaussian_log_prob,
    tanh_gaussian_log_prob, tanh_log_det,
};
use subgoal::nn::polyak::{polyak_update, target_copy};

fn cpu() -> Device {
    Device::flex()
}

fn t1(v: &[f32], d: &Device) -> Tensor<1> {
    Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), d)
}

fn t2(v: &[f32], rows: usize, d: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), [rows, v.len() / rows]), d)
}

fn vec1(t: Tensor<1>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn scalar(t: Tensor<1>) -> f32 {
    t.into_scalar::<f32>()
}

fn close(a: f32, b: f32, tol: f32) -> bool {
    (a - b).abs() <= tol * (1.0 + b.abs())
}

#[test]
fn expectile_loss_weights_the_two_sides_by_tau_and_one_minus_tau() {
    let d = cpu();
    // u = [1, −2], τ = 0.7: (0.7·1² + 0.3·(−2)²) / 2 = 0.95.
    let got = scalar(expectile_loss(t1(&[1.0, -2.0], &d), 0.7));
    assert!(close(got, 0.95, 1e-6), "{got}");
    // τ = 0.5 is half the MSE.
    let got = scalar(expectile_loss(t1(&[1.0, -2.0, 3.0], &d), 0.5));
    assert!(close(got, 0.5 * (1.0 + 4.0 + 9.0) / 3.0, 1e-6), "{got}");
}

#[test]
fn awr_weights_are_exponentiated_clipped_and_constant() {
    let d = cpu().autodiff();
    // A = [0, 1, 10], ℓ = [1, 2, 3], β = 1, clip 100: (1·1 + e·2 + 100·3) / 3.
    let adv = t1(&[0.0, 1.0, 10.0], &d).require_grad();
    let bc = t1(&[1.0, 2.0, 3.0], &d).require_grad();
    let loss = awr_actor_loss(adv.clone(), bc.clone(), 1.0, 100.0);
    let want = (1.0 + 2.0 * std::f32::consts::E + 300.0) / 3.0;
    assert!(close(scalar(loss.clone()), want, 1e-5));
    let grads = loss.backward();
    // The advantage is a constant: no gradient reaches it.
    assert!(adv.grad(&grads).is_none());
    let g = vec1(bc.grad(&grads).unwrap());
    let want = [1.0 / 3.0, std::f32::consts::E / 3.0, 100.0 / 3.0];
    assert!(g.iter().zip(want).all(|(a, b)| close(*a, b, 1e-5)), "{g:?}");
}

#[test]
fn td3_bc_actor_loss_matches_hand_numbers_and_treats_lambda_as_constant() {
    let d = cpu().autodiff();
    // q = [1, −3]: mean|q| = 2, λ = 2.5 / 2 = 1.25, −λ·mean(q) = 1.25.
    // π = [[0.5, 0], [0, 0]], a = [[0, 0], [0, 1]]: mse = (0.25 + 1) / 4 = 0.3125.
    let q = t1(&[1.0, -3.0], &d).require_grad();
    let pi = t2(&[0.5, 0.0, 0.0, 0.0], 2, &d).require_grad();
    let a = t2(&[0.0, 0.0, 0.0, 1.0], 2, &d);
    let loss = td3_bc_actor_loss(q.clone(), pi.clone(), a, 2.5);
    assert!(close(scalar(loss.clone()), 1.5625, 1e-6));
    let grads = loss.backward();
    // ∂/∂q_i = −λ / B = −0.625 each; were λ differentiated, the two would differ.
    let gq = vec1(q.grad(&grads).unwrap());
    assert!(gq.iter().all(|g| close(*g, -0.625, 1e-6)), "{gq:?}");
    // ∂mse/∂π = 2(π − a) / 4.
    let gp = pi
        .grad(&grads)
        .unwrap()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    assert!(
        gp.iter()
            .zip([0.25, 0.0, 0.0, -0.5])
            .all(|(a, b)| close(*a, b, 1e-6)),
        "{gp:?}"
    );
}

#[test]
fn critic_losses_sum_heads_and_mse_averages_elements() {
    let d = cpu();
    // Heads [1, 2] and [3, 4] against [1, 1]: (0 + 1)/2 + (4 + 9)/2 = 7.
    let got = scalar(ensemble_mse(
        t2(&[1.0, 2.0, 3.0, 4.0], 2, &d),
        t1(&[1.0, 1.0], &d),
    ));
    assert!(close(got, 7.0, 1e-6), "{got}");
    let got = scalar(mse(t2(&[1.0, 2.0], 1, &d), t2(&[0.0, 0.0], 1, &d)));
    assert!(close(got, 2.5, 1e-6), "{got}");
    assert!(close(cosine_lr(1.0, 0, 100) as f32, 1.0, 1e-9));
    assert!(close(cosine_lr(1.0, 50, 100) as f32, 0.5, 1e-6));
    assert!(cosine_lr(1.0, 100, 100).abs() < 1e-12 && cosine_lr(1.0, 500, 100).abs() < 1e-12);
}

#[test]
fn gaussian_and_tanh_log_probs_match_closed_forms() {
    let d = cpu();
    // x = 0.5, μ = 0, σ = 0.5: z = 1, log N = −0.5 − ln 0.5 − ½ ln 2π.
    let lp = scalar(gaussian_log_prob(
        t2(&[0.5], 1, &d),
        t2(&[0.0], 1, &d),
        t2(&[0.5f32.ln()], 1, &d),
    ));
    let want = -0.5 - 0.5f64.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
    assert!(close(lp, want as f32, 1e-6), "{lp} vs {want}");
    // Sums over action dimensions.
    let lp2 = scalar(gaussian_log_prob(
        t2(&[0.5, 0.5], 1, &d),
        t2(&[0.0, 0.0], 1, &d),
        t2(&[0.5f32.ln(); 2], 1, &d),
    ));
    assert!(close(lp2, 2.0 * want as f32, 1e-6));
    // log(1 − tanh²u) against f64, including where tanh saturates in f32.
    let us = [0.0f32, 0.5, -2.0, 8.0, -15.0];
    let got = vec1(tanh_log_det(t2(&us, us.len(), &d)));
    for (u, g) in us.iter().zip(got) {
        let u = *u as f64;
        let want = 2.0 * (std::f64::consts::LN_2 - u - (-2.0 * u).exp().ln_1p());
        assert!(close(g, want as f32, 1e-5), "u = {u}: {g} vs {want}");
    }
}

#[test]
fn tanh_gaussian_density_integrates_to_one_over_the_action_box() {
    // ∫_{−1}^{1} π(a) da = 1 only if the tanh correction is right.
    let d = cpu();
    let n = 200_001usize;
    let h = 2.0 / n as f64;
    let a: Vec<f32> = (0..n)
        .map(|i| (-1.0 + (i as f64 + 0.5) * h) as f32)
        .collect();
    let u: Vec<f32> = a.iter().map(|x| x.atanh()).collect();
    for (mu, log_std) in [(0.3f32, -0.5f32), (-1.2, 0.4), (0.0, -2.0)] {
        let lp = vec1(tanh_gaussian_log_prob(
            t2(&u, n, &d),
            t2(&vec![mu; n], n, &d),
            t2(&vec![log_std; n], n, &d),
        ));
        let mass: f64 = lp.iter().map(|l| (*l as f64).exp() * h).sum();
        assert!(
            (mass - 1.0).abs() < 2e-3,
            "μ {mu}, log σ {log_std}: mass {mass}"
        );
    }
}

#[test]
fn gaussian_policy_log_prob_of_its_own_samples_matches_sample_log_prob() {
    let d = cpu();
    let mut rng = SmallRng::seed_from_u64(1);
    for squash in [Squash::TanhSample, Squash::TanhMean] {
        for state_independent_std in [false, true] {
            let cfg = GaussianConfig {
                net: MlpConfig::new(&[16]),
                squash,
                state_independent_std,
                ..GaussianConfig::default()
            };
            let p = GaussianPolicy::new(3, 0, 2, &cfg, &d, &mut rng);
            let obs = t2(&[0.1, -0.2, 0.3, 0.5, 0.5, -0.5], 2, &d);
            let noise = t2(&[0.3, -0.1, 0.2, 0.4], 2, &d);
            let (a, lp) = p.sample(obs.clone(), None, noise);
            let a_host = a.clone().into_data().try_to_vec::<f32>().unwrap();
            assert!(a_host.iter().all(|x| (-1.0..=1.0).contains(x)));
            let lp2 = p.log_prob(obs, None, a);
            let (x, y) = (vec1(lp), vec1(lp2));
            // Small noise keeps samples inside the clip, so both modes must agree.
            assert!(
                x.iter().zip(&y).all(|(a, b)| close(*a, *b, 1e-3)),
                "{squash:?}: {x:?} vs {y:?}"
            );
        }
    }
}

/// The Gram matrix of the smaller side of a row-major `[rows, cols]` matrix: W·Wᵀ when
/// rows ≤ cols, else Wᵀ·W.
fn small_gram(w: &[f32], rows: usize, cols: usize) -> (usize, Vec<f64>) {
    let at = |r: usize, c: usize| w[r * cols + c] as f64;
    let n = rows.min(cols);
    let mut g = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            g[i * n + j] = if rows <= cols {
                (0..cols).map(|k| at(i, k) * at(j, k)).sum()
            } else {
                (0..rows).map(|k| at(k, i) * at(k, j)).sum()
            };
        }
    }
    (n, g)
}

fn assert_orthogonal(w: &[f32], rows: usize, cols: usize, gain: f64, what: &str) {
    let (n, g) = small_gram(w, rows, cols);
    for i in 0..n {
        for j in 0..n {
            let want = if i == j { gain * gain } else { 0.0 };
            let got = g[i * n + j];
            assert!(
                (got - want).abs() < 1e-5,
                "{what} [{i}, {j}]: {got} vs {want}"
            );
        }
    }
}

/// CORL's inits (`nn::init`): orthogonal weights whose smaller side is orthonormal × gain
/// (PyTorch's `orthogonal_`), a Xavier-uniform last layer within its bound, zero biases there,
/// every member drawn on its own; PyTorch's default hidden layers are `Mlp::new`'s draws.
#[test]
fn orthogonal_and_xavier_inits_follow_pytorch() {
    let d = cpu();
    let (d_in, d_out, members) = (5, 2, 3);
    let cfg = MlpConfig::new(&[16, 8]);
    let widths = [5, 16, 8, 2];
    let net = Mlp::with_init(
        d_in,
        d_out,
        &cfg,
        members,
        MlpInit::corl(true),
        &d,
        &mut SmallRng::seed_from_u64(4),
    );
    for (l, layer) in net.layers.iter().enumerate() {
        let (rows, cols) = (widths[l], widths[l + 1]);
        let gain = if l + 1 == net.layers.len() {
            1e-2
        } else {
            2f64.sqrt()
        };
        let w = vec_of(layer.weight.val());
        assert!(vec_of(layer.bias.val()).iter().all(|&b| b == 0.0));
        let per = rows * cols;
        for e in 0..members {
            let we = &w[e * per..(e + 1) * per];
            assert_orthogonal(we, rows, cols, gain, &format!("layer {l} member {e}"));
        }
        assert!(
            max_diff(&w[..per], &w[per..2 * per]) > 1e-3,
            "members differ"
        );
    }
    // Square: both sides orthonormal.
    let w = orthogonal(8, 8, 3.0, &mut SmallRng::seed_from_u64(1));
    assert_orthogonal(&w, 8, 8, 3.0, "square");
    let t: Vec<f32> = (0..64).map(|i| w[(i % 8) * 8 + i / 8]).collect();
    assert_orthogonal(&t, 8, 8, 3.0, "square, transposed");

    // Without orthogonal init: the hidden layers are PyTorch's default (the very draws of
    // `Mlp::new`), the last is Xavier-uniform with gain 1e-2 and zero bias.
    let rng = || SmallRng::seed_from_u64(4);
    let xavier = Mlp::with_init(
        d_in,
        d_out,
        &cfg,
        members,
        MlpInit::corl(false),
        &d,
        &mut rng(),
    );
    let plain = Mlp::new(d_in, d_out, &cfg, members, &d, &mut rng());
    for l in 0..2 {
        assert_eq!(
            vec_of(xavier.layers[l].weight.val()),
            vec_of(plain.layers[l].weight.val())
        );
        assert_eq!(
            vec_of(xavier.layers[l].bias.val()),
            vec_of(plain.layers[l].bias.val())
        );
    }
    let last = &xavier.layers[2];
    let bound = 1e-2 * (6.0f32 / (8.0 + 2.0)).sqrt();
    let w = vec_of(last.weight.val());
    assert!(w.iter().all(|x| x.abs() <= bound) && w.iter().any(|x| x.abs() > bound / 4.0));
    assert!(vec_of(last.bias.val()).iter().all(|&b| b == 0.0));
    assert_eq!(MlpInit::default().last, LayerInit::Default);
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// The learnable log-std affine (CORL's CQL actor): log σ = clamp(m·head + o), one (m, o) per
/// member, which stack and split with the members like every other parameter.
#[test]
fn the_log_std_affine_maps_each_members_head_and_stacks_with_the_members() {
    let d = cpu();
    let mut rng = SmallRng::seed_from_u64(5);
    let cfg = |multiplier, offset| GaussianConfig {
        net: MlpConfig::new(&[8]),
        log_std_affine: Some(LogStdAffineConfig { multiplier, offset }),
        ..GaussianConfig::default()
    };
    let a = GaussianPolicy::new(3, 0, 2, &cfg(1.0, -1.0), &d, &mut rng);
    let b = GaussianPolicy::new(3, 0, 2, &cfg(0.5, 0.3), &d, &mut rng);
    let head_of = |p: &GaussianPolicy| GaussianPolicy {
        log_std_affine: None,
        ..p.clone()
    };
    let obs = [0.1, -0.2, 0.3, 0.5, 0.5, -0.5];
    for (p, (m, o)) in [(&a, (1.0, -1.0)), (&b, (0.5, 0.3))] {
        let (got, head) = (
            p.params(t2(&obs, 2, &d), None),
            head_of(p).params(t2(&obs, 2, &d), None),
        );
        assert_eq!(vec_of(got.mean), vec_of(head.mean));
        let (got, head) = (vec_of(got.log_std), vec_of(head.log_std));
        for (g, h) in got.iter().zip(&head) {
            assert!((g - (m * h + o)).abs() < 1e-6, "{g} vs {m}·{h} + {o}");
        }
    }

    let mut template = |n| GaussianPolicy::with_members(n, 3, 0, 2, &cfg(1.0, -1.0), &d, &mut rng);
    let stacked = members::stack(template(2), &[&a, &b]);
    let affine = stacked.log_std_affine.as_ref().unwrap();
    assert_eq!(vec_of(affine.multiplier()), [1.0, 0.5]);
    assert_eq!(vec_of(affine.offset()), [-1.0, 0.3]);
    // Each member's rows go through its own affine.
    let noise = [0.3, -0.1, 0.2, 0.4];
    let rows3 = |v: &[f32], w: usize| {
        let both: Vec<f32> = v.iter().chain(v).copied().collect();
        Tensor::<3>::from_data(TensorData::new(both, [2, 2, w]), &d)
    };
    let (acts, logp) = stacked.sample_members(rows3(&obs, 3), None, rows3(&noise, 2));
    let (acts, logp) = (vec_of(acts), vec_of(logp));
    for (e, p) in [&a, &b].into_iter().enumerate() {
        let (want_a, want_lp) = p.sample(t2(&obs, 2, &d), None, t2(&noise, 2, &d));
        assert!(max_diff(&acts[4 * e..4 * (e + 1)], &vec_of(want_a)) < 1e-6);
        assert!(max_diff(&logp[2 * e..2 * (e + 1)], &vec_of(want_lp)) < 1e-5);
    }
    let back = members::member(&stacked, template(1), 1, 2);
    let affine = back.log_std_affine.as_ref().unwrap();
    assert_eq!(
        (vec_of(affine.multiplier()), vec_of(affine.offset())),
        (vec![0.5], vec![0.3])
    );
}

/// `PerMember` (batched members of different settings): one shared value is the plain scalar
/// op; one value per member scales, shifts or clamps only that member's rows (the first
/// axis, whatever the rank) or its chunk of a flattened parameter.
#[test]
fn per_member_values_apply_to_their_own_rows_and_a_shared_value_is_the_scalar_op() {
    use subgoal::nn::members::PerMember;
    let d = cpu();
    assert_eq!(PerMember::of(&[0.7, 0.7], |&v| v), PerMember::All(0.7));
    let each = PerMember::of(&[2.0, 3.0], |&v| v);
    assert_eq!(each, PerMember::Each(vec![2.0, 3.0]));
    assert_eq!(
        each.repeat_each(2),
        PerMember::Each(vec![2.0, 2.0, 3.0, 3.0])
    );
    assert_eq!(each.map(|v| 1.0 - v), PerMember::Each(vec![-1.0, -2.0]));

    let rows = [1.0, -2.0, 4.0, 0.5, 3.0, -6.0];
    let x = || t2(&rows, 2, &d);
    assert_eq!(vec_of(each.mul(x())), [2.0, -4.0, 8.0, 1.5, 9.0, -18.0]);
    assert_eq!(vec_of(each.add(x())), [3.0, 0.0, 6.0, 3.5, 6.0, -3.0]);
    assert_eq!(vec_of(each.sub(x())), [-1.0, -4.0, 2.0, -2.5, 0.0, -9.0]);
    assert_eq!(
        vec_of(each.div(x())),
        [0.5, -1.0, 2.0, 0.5 / 3.0, 1.0, -2.0]
    );
    // Rank 3: member e is index e of the first axis.
    let x3 = Tensor::<3>::from_data(TensorData::new(rows.to_vec(), [2, 3, 1]), &d);
    assert_eq!(vec_of(each.mul(x3)), [2.0, -4.0, 8.0, 1.5, 9.0, -18.0]);
    // A flattened parameter: chunk e of E equal chunks.
    assert_eq!(
        vec_of(each.mul_chunks(t1(&rows, &d))),
        [2.0, -4.0, 8.0, 1.5, 9.0, -18.0]
    );
    // A shared value is exactly the scalar op, bit for bit.
    let shared = PerMember::All(0.3);
    assert_eq!(vec_of(shared.mul(x())), vec_of(x().mul_scalar(0.3)));
    assert_eq!(vec_of(shared.div(x())), vec_of(x().div_scalar(0.3)));

    // Clamps: ±∞ bounds nothing, for one member or all.
    let lo = PerMember::Each(vec![0.0, f64::NEG_INFINITY]);
    assert_eq!(vec_of(lo.clamp_min(x())), [1.0, 0.0, 4.0, 0.5, 3.0, -6.0]);
    let hi = PerMember::Each(vec![f64::INFINITY, 1.0]);
    assert_eq!(vec_of(hi.clamp_max(x())), [1.0, -2.0, 4.0, 0.5, 1.0, -6.0]);
    assert_eq!(vec_of(PerMember::All(f64::INFINITY).clamp_max(x())), rows);
    assert_eq!(
        vec_of(PerMember::All(0.0).clamp_min(x())),
        [1.0, 0.0, 4.0, 0.5, 3.0, 0.0]
    );
}

#[test]
fn ensemble_members_are_independent_networks_and_frozen_params_get_no_gradient() {
    let d = cpu().autodiff();
    let mut rng = SmallRng::seed_from_u64(7);
    let net = Mlp::new(
        4,
        3,
        &MlpConfig {
            layer_norm: true,
            ..MlpConfig::new(&[8, 8])
        },
        2,
        &d,
        &mut rng,
    );
    let x = Tensor::<3>::from_data(
        TensorData::new(
            (0..20).map(|i| i as f32 * 0.1 - 1.0).collect::<Vec<_>>(),
            [1, 5, 4],
        ),
        &d,
    );
    let all = net.forward(x.clone());
    assert_eq!(all.dims(), [2, 5, 3]);
    let m1 = net.forward_with(x.clone(), Members::One(1), Params::Train);
    let (a, b) = (
        all.clone()
            .narrow(0, 1, 1)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap(),
        m1.into_data().try_to_vec::<f32>().unwrap(),
    );
    assert!(a.iter().zip(&b).all(|(p, q)| (p - q).abs() < 1e-6));
    let m0 = all.narrow(0, 0, 1).into_data().try_to_vec::<f32>().unwrap();
    assert!(
        a.iter().zip(&m0).any(|(p, q)| (p - q).abs() > 1e-3),
        "members must differ"
    );

    // Frozen: the input gets a gradient, no parameter does.
    let xg = x.require_grad();
    let out = net
        .forward_with(xg.clone(), Members::One(0), Params::Frozen)
        .sum();
    let mut grads = out.backward();
    assert!(xg.grad(&grads).is_some());
    assert!(GradientsParams::from_module(&mut grads, &net).is_empty());
}

/// `Members::FirstOf(k)` runs members 0, k, 2k, … and nothing else: its rows are those of
/// the full forward, and a twin critic's first heads per group are `forward_groups`' head 0.
#[test]
fn first_of_each_group_runs_exactly_those_members() {
    let d = cpu().autodiff();
    let mut rng = SmallRng::seed_from_u64(9);
    let cfg = MlpConfig {
        layer_norm: true,
        ..MlpConfig::new(&[8, 8])
    };
    let net = Mlp::new(4, 3, &cfg, 6, &d, &mut rng);
    let data: Vec<f32> = (0..6 * 5 * 4).map(|i| (i as f32 * 0.37).sin()).collect();
    let x = Tensor::<3>::from_data(TensorData::new(data, [6, 5, 4]), &d);
    let all = vec_of(net.forward(x.clone()));
    let firsts = net.forward_with(
        Tensor::cat(
            vec![x.clone().narrow(0, 0, 1), x.clone().narrow(0, 3, 1)],
            0,
        ),
        Members::FirstOf(3),
        Params::Frozen,
    );
    assert_eq!(firsts.dims(), [2, 5, 3]);
    let firsts = vec_of(firsts);
    // Member 0's rows, then member 3's: rows 0..15 and 45..60 of the full output.
    let want: Vec<f32> = all[..15].iter().chain(&all[45..60]).copied().collect();
    assert!(
        firsts.iter().zip(&want).all(|(p, q)| (p - q).abs() < 1e-6),
        "{firsts:?} vs {want:?}"
    );

    // A batched twin critic: 3 groups (members) of 2 heads.
    let critic = QEnsemble::new(6, 3, 1, 2, &MlpConfig::new(&[8]), &d, &mut rng);
    let rows = |n: usize, w: usize, seed: f32| {
        let v: Vec<f32> = (0..3 * n * w).map(|i| (i as f32 * seed).cos()).collect();
        Tensor::<3>::from_data(TensorData::new(v, [3, n, w]), &d)
    };
    let (obs, goal, act) = (rows(4, 3, 0.3), rows(4, 1, 0.7), rows(4, 2, 1.1));
    let head0 = critic
        .forward_groups(obs.clone(), Some(goal.clone()), act.clone())
        .narrow(1, 0, 1)
        .reshape([3, 4]);
    let act = act.require_grad();
    let first = critic.first_heads_frozen(obs, Some(goal), act.clone());
    let (a, b) = (vec_of(head0), vec_of(first.clone()));
    assert!(
        a.iter().zip(&b).all(|(p, q)| (p - q).abs() < 1e-6),
        "{a:?} vs {b:?}"
    );
    let mut grads = first.sum().backward();
    assert!(act.grad(&grads).is_some(), "the actions get a gradient");
    assert!(GradientsParams::from_module(&mut grads, &critic).is_empty());
}

fn vec_of<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

struct Collect(Vec<f32>);
impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        self.0.extend(
            p.val()
                .into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .unwrap(),
        );
    }
}

fn flat<M: Module>(m: &M) -> Vec<f32> {
    let mut c = Collect(Vec::new());
    m.visit(&mut c);
    c.0
}

#[test]
fn polyak_moves_the_target_by_tau_and_leaves_the_online_net_trainable() {
    let d = cpu().autodiff();
    let mut rng = SmallRng::seed_from_u64(3);
    let mut online = QEnsemble::twin(3, 1, 2, &MlpConfig::new(&[8]), &d, &mut rng);
    let target = target_copy(&online);
    assert_eq!(flat(&online), flat(&target));

    let obs = t2(&[0.1, 0.2, 0.3, -0.1, 0.0, 0.4], 2, &d);
    let goal = t2(&[0.5, -0.5], 2, &d);
    let act = t2(&[0.2, -0.3, 0.9, 0.1], 2, &d);
    let step = |online: QEnsemble| {
        let loss = online
            .forward(obs.clone(), Some(goal.clone()), act.clone())
            .square()
            .mean();
        let mut grads = loss.backward();
        let g = GradientsParams::from_module(&mut grads, &online);
        let n = g.len();
        let mut opt = burn::optim::SgdConfig::new().init();
        (opt.step(0.5, online, g), n)
    };
    let (moved, n_grads) = step(online);
    online = moved;
    assert_eq!(
        n_grads, 4,
        "every online parameter (2 layers × weight, bias) gets a gradient"
    );

    let (t_old, o_new) = (flat(&target), flat(&online));
    assert_ne!(t_old, o_new, "the SGD step moved the online net");
    let target = polyak_update(target, &online, 0.1);
    let t_new = flat(&target);
    for ((t, o), n) in t_old.iter().zip(&o_new).zip(&t_new) {
        assert!(
            (n - (0.9 * t + 0.1 * o)).abs() < 1e-6,
            "{n} vs 0.9·{t} + 0.1·{o}"
        );
    }

    // After the Polyak step the online net still trains; the target gets no gradients.
    let (_, n_after) = step(online.clone());
    assert_eq!(n_after, 4);
    let loss = target
        .forward(obs.clone(), Some(goal.clone()), act.clone())
        .sum();
    assert!(!loss.is_tracked(), "the target records no graph");
}

#[test]
fn target_copy_of_a_lazily_initialised_module_does_not_freeze_the_original() {
    // burn's Linear initialises lazily; `clone().no_grad()` would switch gradients off for the
    // original through the shared init state. target_copy must not.
    let d = cpu().autodiff();
    let online = LinearConfig::new(3, 2).init(&d);
    let target = target_copy(&online);
    let x = Tensor::<2>::ones([4, 3], &d);
    let mut grads = online.forward(x.clone()).sum().backward();
    assert_eq!(GradientsParams::from_module(&mut grads, &online).len(), 2);
    assert!(!target.weight.val().is_require_grad());
    assert_ne!(online.weight.id, target.weight.id);
}

#[test]
fn device_choice_resolves_consistently_with_the_adapters_found() {
    let cpu = resolve_device(DeviceChoice::Cpu).unwrap();
    assert_eq!(cpu.backend, "cpu");
    assert_eq!(cpu.device, Device::flex());

    let adapters = probe_adapters();
    let has_gpu = adapters.iter().any(|a| a.class == AdapterClass::Gpu);
    let auto = resolve_device(DeviceChoice::Auto).unwrap();
    assert!(
        !auto.software,
        "auto never picks a software adapter: {}",
        auto.reason
    );
    assert!(auto.reason.starts_with("auto"), "{}", auto.reason);
    if has_gpu {
        // A GPU that is there but does not open falls back to the CPU and says so.
        assert!(
            auto.backend == "wgpu" || auto.reason.contains("did not open"),
            "{}",
            auto.reason
        );
    } else {
        assert_eq!(auto.backend, "cpu", "{}", auto.reason);
        let software = adapters.iter().any(|a| a.class == AdapterClass::Software);
        let why = if software {
            "only software adapters"
        } else {
            "no wgpu adapter"
        };
        assert!(auto.reason.contains(why), "{}", auto.reason);
    }
    println!(
        "auto: {} ({} adapters: {:?})",
        auto.reason,
        adapters.len(),
        adapters.iter().map(|a| &a.name).collect::<Vec<_>>()
    );

    match resolve_device(DeviceChoice::Wgpu) {
        Ok(w) => {
            assert_eq!(w.backend, "wgpu");
            assert_eq!(w.software, !has_gpu, "{}", w.reason);
            // The device works.
            let s = Tensor::<1>::from_floats([1.0, 2.0, 3.0], &w.device)
                .sum()
                .into_scalar::<f32>();
            assert_eq!(s, 6.0);
        }
        Err(e) => {
            // An explicit wgpu fails only where nothing opens, and the error says what to do.
            let msg = e.to_string();
            if adapters.is_empty() {
                assert!(msg.contains("no adapter"), "{msg}");
            } else {
                assert!(msg.contains("did not open"), "{msg}");
            }
            assert!(msg.contains("--device cpu"), "{msg}");
        }
    }
}

/// The Adam tests' network and loss: a small twin critic from seed 2, and the gradients of
/// its scaled squared outputs on two fixed rows.
struct AdamFixture {
    obs: Tensor<2>,
    act: Tensor<2>,
}

impl AdamFixture {
    fn new(d: &Device) -> Self {
        Self {
            obs: t2(&[0.1, 0.2, 0.3, -0.1, 0.0, 0.4], 2, d),
            act: t2(&[0.2, -0.3, 0.9, 0.1], 2, d),
        }
    }

    /// Identical, independent networks on every call.
    fn net(d: &Device) -> QEnsemble {
        let mut rng = SmallRng::seed_from_u64(2);
        QEnsemble::twin(3, 0, 2, &MlpConfig::new(&[8]), d, &mut rng)
    }

    fn grads(&self, m: &QEnsemble, scale: f32) -> GradientsParams {
        let loss = m
            .forward(self.obs.clone(), None, self.act.clone())
            .mul_scalar(scale)
            .square()
            .mean();
        let mut g = loss.backward();
        GradientsParams::from_module(&mut g, m)
    }
}

#[test]
fn fused_host_adam_matches_burns_adam() {
    let d = cpu().autodiff();
    // Two identical, independent networks from the same seed.
    let make = || AdamFixture::net(&d);
    let net = make();
    let mut fused = Adam::new(&d);
    let mut reference = Adam::burn();
    assert!(fused.is_fused() && !reference.is_fused());
    let (mut a, mut b) = (make(), make());
    assert_eq!(flat(&a), flat(&b));
    let fixture = AdamFixture::new(&d);
    let grads = |m: &QEnsemble, scale: f32| fixture.grads(m, scale);
    for (step, scale) in [1.0f32, -0.5, 2.0, 0.1].into_iter().enumerate() {
        let (ga, gb) = (grads(&a, scale), grads(&b, scale));
        a = fused.step(1e-2, a, ga);
        b = reference.step(1e-2, b, gb);
        let (fa, fb) = (flat(&a), flat(&b));
        let worst = fa
            .iter()
            .zip(&fb)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst < 1e-6,
            "step {step}: fused and burn Adam differ by {worst}"
        );
    }
    assert_ne!(flat(&a), flat(&net), "the parameters moved");
    // The fused step keeps the parameters trainable leaves.
    assert_eq!(grads(&a, 1.0).len(), 4);
}

/// The tensor-op Adam (what wgpu runs) does the fused host loop's arithmetic op for op: on
/// flex the two give the same bits, write the same moments file, and each continues from the
/// other's file exactly, so a checkpoint moves between devices with its optimizer state.
#[test]
fn tensor_op_adam_matches_the_fused_loop_bit_for_bit_and_shares_its_moments_file() {
    let d = cpu().autodiff();
    let make = || AdamFixture::net(&d);
    let fixture = AdamFixture::new(&d);
    let grads = |m: &QEnsemble, scale: f32| fixture.grads(m, scale);
    let bits = |m: &QEnsemble| flat(m).iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let (mut fused, mut tensors) = (Adam::new(&d), Adam::on_device(&d));
    assert!(fused.is_fused() && !tensors.is_fused() && tensors.saves_moments());
    let (mut a, mut b) = (make(), make());
    let start = flat(&a);
    let scales = [1.0f32, -0.5, 2.0, 0.1, 0.7, -1.3];
    for (step, &scale) in scales[..3].iter().enumerate() {
        let (ga, gb) = (grads(&a, scale), grads(&b, scale));
        a = fused.step(1e-2, a, ga);
        b = tensors.step(1e-2, b, gb);
        assert_eq!(bits(&a), bits(&b), "step {step}");
    }
    assert_ne!(flat(&a), start, "the parameters moved");
    let dir = std::env::temp_dir().join(format!("subgoal-adam-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (fa, fb) = (dir.join("fused.adam"), dir.join("tensors.adam"));
    assert!(fused.save_moments(&a, &fa).unwrap());
    assert!(tensors.save_moments(&b, &fb).unwrap());
    assert_eq!(std::fs::read(&fa).unwrap(), std::fs::read(&fb).unwrap());
    // Swapped: the fused loop continues from the tensor path's file and vice versa.
    let (mut fused, mut tensors) = (Adam::new(&d), Adam::on_device(&d));
    assert!(fused.load_moments(&a, &fb).unwrap());
    assert!(tensors.load_moments(&b, &fa).unwrap());
    let (mut fresh, mut c) = (Adam::new(&d), a.clone());
    for (step, &scale) in scales[3..].iter().enumerate() {
        let (ga, gb, gc) = (grads(&a, scale), grads(&b, scale), grads(&c, scale));
        a = fused.step(1e-2, a, ga);
        b = tensors.step(1e-2, b, gb);
        c = fresh.step(1e-2, c, gc);
        assert_eq!(bits(&a), bits(&b), "step {} after the swap", step + 3);
    }
    // Control: the moments mattered (an optimizer restarted from zero ends elsewhere).
    assert_ne!(bits(&a), bits(&c));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn host_adam_paths_are_bit_identical_to_the_portable_loop() {
    use rand::Rng;
    use subgoal::nn::adam::{adam_update, adam_update_portable};
    let mut rng = SmallRng::seed_from_u64(3);
    // A small tensor (one chunk, the widest vectors) and one past the chunking threshold with a
    // ragged tail; a few steps so the moments carry state.
    for n in [7, 70_001] {
        let mut u =
            |k: usize| -> Vec<f32> { (0..k).map(|_| rng.random_range(-1.0..1.0)).collect() };
        let (p0, m0) = (u(n), u(n));
        let v0: Vec<f32> = u(n).iter().map(|x| x * x).collect();
        let start = p0.clone();
        let (mut a, mut b) = ((p0.clone(), m0.clone(), v0.clone()), (p0, m0, v0));
        for t in 1..=3 {
            let g = u(n);
            let (step, bc2) = (
                1e-3 / (1.0 - 0.9f32.powi(t)),
                1.0 / (1.0 - 0.999f32.powi(t)).sqrt(),
            );
            adam_update(&mut a.0, &g, &mut a.1, &mut a.2, step, bc2);
            adam_update_portable(&mut b.0, &g, &mut b.1, &mut b.2, step, bc2);
        }
        let bits = |x: &[f32]| x.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a.0), bits(&b.0), "parameters, n = {n}");
        assert_eq!(bits(&a.1), bits(&b.1), "first moments, n = {n}");
        assert_eq!(bits(&a.2), bits(&b.2), "second moments, n = {n}");
        assert!(
            a.0.iter().zip(&start).all(|(x, y)| x != y),
            "every parameter moved"
        );
    }
}
