//! The fused losses (`src/nn/fused.rs`): values and gradients of `ensemble_mse_groups` and
//! `expectile_losses` against the plain burn composition of the same maths, on the CPU under
//! autodiff (the extension's own backward node) and on a wgpu device (the WGSL kernels in
//! `shaders/loss_*.wgsl`: lavapipe where there is no GPU) against the CPU, forward with and
//! without autodiff. Sizes cross the 256-invocation workgroup so the strided sums, the tree
//! reduction and the multi-workgroup gradient dispatch are all exercised. Machines with no wgpu
//! adapter skip the wgpu half, saying so.

#[path = "common/wgpu.rs"]
mod wgpu_device;
use burn::tensor::{Device, Tensor, TensorData};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use subgoal::nn::fused::{ensemble_mse_groups, expectile_losses, reference};
use subgoal::nn::members::PerMember;
use wgpu_device::wgpu_or_skip;

fn uniform(rng: &mut SmallRng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
}

fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol * (1.0 + w.abs()),
            "{what}[{i}]: got {g}, want {w} (tol {tol})"
        );
    }
}

/// The loss, ∂/∂qs and ∂/∂targets of Σ_g w[g]·loss[g] (w makes the upstream gradient
/// non-uniform), computed with `loss`.
struct MseRun {
    loss: Vec<f32>,
    grad_qs: Vec<f32>,
    grad_targets: Vec<f32>,
}

fn mse_run(
    device: &Device,
    shape: [usize; 3],
    qs: &[f32],
    targets: &[f32],
    weights: &[f32],
    loss: impl Fn(Tensor<3>, Tensor<2>) -> Tensor<1>,
) -> MseRun {
    let [g, k, b] = shape;
    let qs = Tensor::<3>::from_data(TensorData::new(qs.to_vec(), [g, k, b]), device).require_grad();
    let targets =
        Tensor::<2>::from_data(TensorData::new(targets.to_vec(), [g, b]), device).require_grad();
    let w = Tensor::<1>::from_data(TensorData::new(weights.to_vec(), [g]), device);
    let out = loss(qs.clone(), targets.clone());
    let grads = (out.clone() * w).sum().backward();
    MseRun {
        loss: values(out),
        grad_qs: values(qs.grad(&grads).unwrap()),
        grad_targets: values(targets.grad(&grads).unwrap()),
    }
}

fn expectile_run(
    device: &Device,
    shape: [usize; 2],
    diff: &[f32],
    weights: &[f32],
    loss: impl Fn(Tensor<2>) -> Tensor<1>,
) -> (Vec<f32>, Vec<f32>) {
    let diff = Tensor::<2>::from_data(TensorData::new(diff.to_vec(), shape), device).require_grad();
    let w = Tensor::<1>::from_data(TensorData::new(weights.to_vec(), [shape[0]]), device);
    let out = loss(diff.clone());
    let grads = (out.clone() * w).sum().backward();
    (values(out), values(diff.grad(&grads).unwrap()))
}

/// [`expectile_run`] of the composed loss with member e's own τ: row e of the run at τ_e, for
/// the loss and its gradient (member e's loss depends on its rows alone).
fn per_member_reference(
    device: &Device,
    shape: [usize; 2],
    diff: &[f32],
    weights: &[f32],
    taus: &[f64],
) -> (Vec<f32>, Vec<f32>) {
    let [e, b] = shape;
    let (mut loss, mut grad) = (Vec::new(), Vec::new());
    for (m, &tau) in taus.iter().enumerate() {
        let (l, g) = expectile_run(device, shape, diff, weights, |d| {
            reference::expectile_losses(d, tau)
        });
        loss.push(l[m]);
        grad.extend_from_slice(&g[m * b..(m + 1) * b]);
    }
    assert_eq!(loss.len(), e);
    (loss, grad)
}

/// One τ per member of `shape`, all different (0.5 to 0.95).
fn member_taus(shape: [usize; 2]) -> Vec<f64> {
    (0..shape[0])
        .map(|m| 0.5 + 0.45 * m as f64 / shape[0].max(2) as f64)
        .collect()
}

struct Case {
    mse_shape: [usize; 3],
    qs: Vec<f32>,
    targets: Vec<f32>,
    mse_weights: Vec<f32>,
    expectile_shape: [usize; 2],
    diff: Vec<f32>,
    expectile_weights: Vec<f32>,
}

fn cases() -> Vec<Case> {
    let mut rng = SmallRng::seed_from_u64(7);
    // (groups, heads, batch): one member's twin critic, a CQL-like 2E ensemble with a batch past
    // one workgroup, and a tiny odd one.
    [
        ([1, 2, 64], [1, 64]),
        ([6, 2, 300], [3, 700]),
        ([3, 5, 7], [5, 3]),
    ]
    .into_iter()
    .map(|(mse_shape, expectile_shape)| {
        let [g, k, b] = mse_shape;
        let [e, n] = expectile_shape;
        let mut diff = uniform(&mut rng, e * n, 3.0);
        diff[0] = 0.0; // the kink of the weight
        Case {
            mse_shape,
            qs: uniform(&mut rng, g * k * b, 5.0),
            targets: uniform(&mut rng, g * b, 5.0),
            mse_weights: uniform(&mut rng, g, 2.0),
            expectile_shape,
            diff,
            expectile_weights: uniform(&mut rng, e, 2.0),
        }
    })
    .collect()
}

#[test]
fn fused_losses_match_the_burn_composition_on_the_cpu() {
    let device = Device::flex().autodiff();
    for case in cases() {
        let fused = mse_run(
            &device,
            case.mse_shape,
            &case.qs,
            &case.targets,
            &case.mse_weights,
            ensemble_mse_groups,
        );
        let composed = mse_run(
            &device,
            case.mse_shape,
            &case.qs,
            &case.targets,
            &case.mse_weights,
            reference::ensemble_mse_groups,
        );
        let at = format!("{:?}", case.mse_shape);
        assert_close(&format!("mse loss {at}"), &fused.loss, &composed.loss, 1e-5);
        assert_close(
            &format!("mse ∂q {at}"),
            &fused.grad_qs,
            &composed.grad_qs,
            1e-5,
        );
        assert_close(
            &format!("mse ∂y {at}"),
            &fused.grad_targets,
            &composed.grad_targets,
            1e-5,
        );
        for tau in [0.7, 0.9] {
            let fused = expectile_run(
                &device,
                case.expectile_shape,
                &case.diff,
                &case.expectile_weights,
                |d| expectile_losses(d, tau),
            );
            let composed = expectile_run(
                &device,
                case.expectile_shape,
                &case.diff,
                &case.expectile_weights,
                |d| reference::expectile_losses(d, tau),
            );
            let at = format!("{:?} τ {tau}", case.expectile_shape);
            assert_close(&format!("expectile loss {at}"), &fused.0, &composed.0, 1e-5);
            assert_close(&format!("expectile ∂u {at}"), &fused.1, &composed.1, 1e-5);
        }
        // Batched members of different expectiles: member e's loss and gradient are those of
        // its own τ.
        let taus = member_taus(case.expectile_shape);
        let fused = expectile_run(
            &device,
            case.expectile_shape,
            &case.diff,
            &case.expectile_weights,
            |d| expectile_losses(d, PerMember::Each(taus.clone())),
        );
        let composed = per_member_reference(
            &device,
            case.expectile_shape,
            &case.diff,
            &case.expectile_weights,
            &taus,
        );
        let at = format!("{:?} τ {taus:?}", case.expectile_shape);
        assert_close(&format!("expectile loss {at}"), &fused.0, &composed.0, 1e-5);
        assert_close(&format!("expectile ∂u {at}"), &fused.1, &composed.1, 1e-5);
    }
    // Hand numbers: q = [[1, 3], [2, 2]] (two heads, batch 2) against y = [1, 0]:
    // (0 + 9)/2 + (1 + 4)/2 = 7; u = [−2, 1] at τ 0.7: (0.3·4 + 0.7·1)/2 = 0.95.
    let plain = Device::flex();
    let qs = Tensor::<3>::from_data(
        TensorData::new(vec![1.0f32, 3.0, 2.0, 2.0], [1, 2, 2]),
        &plain,
    );
    let y = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 0.0], [1, 2]), &plain);
    assert_close(
        "mse by hand",
        &values(ensemble_mse_groups(qs, y)),
        &[7.0],
        1e-6,
    );
    let u = Tensor::<2>::from_data(TensorData::new(vec![-2.0f32, 1.0], [1, 2]), &plain);
    assert_close(
        "expectile by hand",
        &values(expectile_losses(u, 0.7)),
        &[0.95],
        1e-6,
    );
    // Two members, u = [[−2, 1], [−2, 1]] at τ 0.7 and 0.9: 0.95 and (0.1·4 + 0.9·1)/2 = 0.65.
    let u = Tensor::<2>::from_data(
        TensorData::new(vec![-2.0f32, 1.0, -2.0, 1.0], [2, 2]),
        &plain,
    );
    assert_close(
        "per-member expectile by hand",
        &values(expectile_losses(u, PerMember::Each(vec![0.7, 0.9]))),
        &[0.95, 0.65],
        1e-6,
    );
}

#[test]
fn wgsl_loss_kernels_agree_with_the_cpu() {
    let Some(wgpu) = wgpu_or_skip("wgsl_loss_kernels_agree_with_the_cpu") else {
        return;
    };
    // The kernels themselves must run: a silent fallback to the composed maths would compare
    // the CPU's maths with itself.
    let launches = subgoal::nn::fused::wgsl_launches();
    let cpu = Device::flex().autodiff();
    let gpu = wgpu.train_device();
    for case in cases() {
        let on = |device: &Device| {
            mse_run(
                device,
                case.mse_shape,
                &case.qs,
                &case.targets,
                &case.mse_weights,
                ensemble_mse_groups,
            )
        };
        let (want, got) = (on(&cpu), on(&gpu));
        let at = format!("{:?}", case.mse_shape);
        assert_close(&format!("wgsl mse loss {at}"), &got.loss, &want.loss, 1e-4);
        assert_close(
            &format!("wgsl mse ∂q {at}"),
            &got.grad_qs,
            &want.grad_qs,
            1e-4,
        );
        assert_close(
            &format!("wgsl mse ∂y {at}"),
            &got.grad_targets,
            &want.grad_targets,
            1e-4,
        );
        // Without autodiff the forward runs alone (the untracked path of the extension).
        let [g, k, b] = case.mse_shape;
        let plain = |device: &Device| {
            values(ensemble_mse_groups(
                Tensor::<3>::from_data(TensorData::new(case.qs.clone(), [g, k, b]), device),
                Tensor::<2>::from_data(TensorData::new(case.targets.clone(), [g, b]), device),
            ))
        };
        assert_close(
            &format!("wgsl mse inference {at}"),
            &plain(&wgpu.device),
            &want.loss,
            1e-4,
        );

        // One τ for all members, then one τ per member.
        for tau in [
            PerMember::All(0.7),
            PerMember::Each(member_taus(case.expectile_shape)),
        ] {
            let on = |device: &Device| {
                expectile_run(
                    device,
                    case.expectile_shape,
                    &case.diff,
                    &case.expectile_weights,
                    |d| expectile_losses(d, tau.clone()),
                )
            };
            let (want, got) = (on(&cpu), on(&gpu));
            let at = format!("{:?} τ {tau:?}", case.expectile_shape);
            assert_close(&format!("wgsl expectile loss {at}"), &got.0, &want.0, 1e-4);
            assert_close(&format!("wgsl expectile ∂u {at}"), &got.1, &want.1, 1e-4);
        }
    }
    // Per case: the MSE forward and gradient, the MSE inference forward, the expectile
    // forward and gradient at one τ and at one τ per member.
    let ran = subgoal::nn::fused::wgsl_launches() - launches;
    assert!(
        ran >= 7 * cases().len() as u64,
        "only {ran} WGSL loss kernels ran for {} cases",
        cases().len()
    );
}
