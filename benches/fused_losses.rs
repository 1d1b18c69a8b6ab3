//! The fused losses (`src/nn/fused.rs`, issue 6 §2) against the plain burn composition they
//! replace (`nn::fused::reference`): one forward + backward of the critic TD loss
//! (`ensemble_mse_groups`, E members × 2 heads × batch 256) and of IQL's expectile value loss
//! (`expectile_losses`, E × 256), gradients read back, timed in alternating rounds in the same
//! run; the ratio is composed time / fused time (above 1: the fused loss is faster).
//!
//! `SUBGOAL_BENCH_DEVICE=cpu|wgpu|auto` picks the device (default cpu). On wgpu each loss is one
//! WGSL kernel forward and one backward instead of about a dozen burn kernels; on the CPU both
//! sides are burn ops (the fused form records one autodiff node with a closed-form gradient).
//! lavapipe timings say nothing about a GPU. Run with `cargo bench --bench fused_losses`.

mod common;

use burn::tensor::{Device, Tensor, TensorData};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use subgoal::nn::fused::{ensemble_mse_groups, expectile_losses, reference};
use subgoal::nn::members::PerMember;

const B: usize = 256;
const HEADS: usize = 2;
const GROUP: &str = "fused_losses";
const BUDGET_S: f64 = 4.0;

fn tensor<const D: usize>(rng: &mut SmallRng, shape: [usize; D], device: &Device) -> Tensor<D> {
    let n = shape.iter().product();
    let data: Vec<f32> = (0..n).map(|_| rng.random_range(-3.0..3.0)).collect();
    Tensor::from_data(TensorData::new(data, shape), device)
}

/// Loss, backward and a read of the gradient (so the device work is done).
fn step<const D: usize>(x: &Tensor<D>, loss: &dyn Fn(Tensor<D>) -> Tensor<1>) {
    let x = x.clone().require_grad();
    let grads = loss(x.clone()).sum().backward();
    x.grad(&grads).expect("a gradient").into_data();
}

fn main() {
    let chosen = common::bench_device(GROUP);
    let device = chosen.train_device();
    let mut rng = SmallRng::seed_from_u64(0);
    for e in [1, 8, 32] {
        let qs = tensor(&mut rng, [e, HEADS, B], &device);
        let targets = tensor(&mut rng, [e, B], &device);
        let diff = tensor(&mut rng, [e, B], &device);
        let mse = |f: fn(Tensor<3>, Tensor<2>) -> Tensor<1>| {
            let targets = targets.clone();
            move |q: Tensor<3>| f(q, targets.clone())
        };
        let (fused_mse, composed_mse) = (
            mse(ensemble_mse_groups),
            mse(reference::ensemble_mse_groups),
        );
        let (composed_s, fused_s, ratio) =
            common::paired(BUDGET_S, &mut || step(&qs, &composed_mse), &mut || {
                step(&qs, &fused_mse)
            });
        println!(
            "[ratio] {GROUP}: ensemble_mse_groups [{e}, {HEADS}, {B}] forward+backward: fused \
             {:.3} ms, composed {:.3} ms: {ratio:.2}× (median over alternating rounds)",
            fused_s * 1e3,
            composed_s * 1e3
        );
        let (composed_s, fused_s, ratio) = common::paired(
            BUDGET_S,
            &mut || step(&diff, &|d| reference::expectile_losses(d, 0.7)),
            &mut || step(&diff, &|d| expectile_losses(d, 0.7)),
        );
        println!(
            "[ratio] {GROUP}: expectile_losses [{e}, {B}] forward+backward: fused {:.3} ms, \
             composed {:.3} ms: {ratio:.2}× (median over alternating rounds)",
            fused_s * 1e3,
            composed_s * 1e3
        );
        if e > 1 {
            // Members of different expectiles (a `batch_settings` sweep) run the same kernels,
            // their τ in the kernels' small parameter buffer: about the speed of one τ.
            let taus = PerMember::Each((0..e).map(|m| 0.6 + 0.3 * m as f64 / e as f64).collect());
            let (one_s, each_s, ratio) = common::paired(
                BUDGET_S / 2.0,
                &mut || step(&diff, &|d| expectile_losses(d, 0.7)),
                &mut || step(&diff, &|d| expectile_losses(d, taus.clone())),
            );
            println!(
                "[ratio] {GROUP}: expectile_losses [{e}, {B}] one τ per member vs one τ for all \
                 (both fused): {:.3} vs {:.3} ms: {ratio:.2}× (median over alternating rounds)",
                each_s * 1e3,
                one_s * 1e3
            );
        }
    }
}
