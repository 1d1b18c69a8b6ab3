//! Gradient-update throughput of the offline agents on burn flex (CPU) at CORL shapes
//! (256×256 MLPs, batch 256, obs 29, act 8), and the GFLOP/s they achieve next to the peak
//! GEMM rate the same run measures with a plain burn matmul.
//!
//! Bar (issue 4): IQL and TD3+BC sustain ≥ 55% of the [256,256]×[256,256] GEMM rate.
//!
//! FLOP count (matrix products only; elementwise work, Adam and the host side are overhead
//! the ratio charges to the agent). A linear layer with fan-in i, fan-out o, E ensemble
//! members and batch B costs 2·B·i·o·E in the forward pass; its backward pass costs the same
//! again for the weight gradient (when the weights are trained) and again for the input
//! gradient (except in a network's first layer when its input needs no gradient). So a
//! trained network costs ≈ 3× its forward FLOPs, less the first layer's input gradient.
//! Per update:
//! - IQL: target twin Q forward; V(s') forward; V(s), twin Q(s, a) and the actor forward +
//!   backward.
//! - TD3+BC, averaged over its 2-step cycle: per step the target actor and target twin Q
//!   forward and the twin Q forward + backward; every second step the actor forward +
//!   backward and Q1 forward + input-only backward (its weights are frozen, the input
//!   gradient reaches the action through the first layer too).
//! - BC: the actor forward + backward.
//!
//! That is 556 MFLOP per IQL update, 431 per TD3+BC update and 111 per BC update. Bias
//! additions are not counted; the thin 1- and 8-wide output layers are, like any other
//! layer. The peak is the better of two measurements of a plain [256,256]×[256,256] burn
//! matmul in the same process (criterion's median and a second median-of-41 pass). The report
//! also prints a GEMM-only time per update: the sum, over the update's own products, of a plain
//! matmul at each shape, which is what the update would take if nothing but GEMM ran.
//!
//! The process starts with `nn::device::tune_host_allocator` applied, as `resolve_device` does
//! for the CPU; `SUBGOAL_UNTUNED_MALLOC=1` measures without it. Run with
//! `cargo bench --bench agents_update` (it shares the release build's artifacts).

mod common;

use burn::tensor::{Device, Distribution, Tensor};
use rand::SeedableRng;
use rand::rngs::SmallRng;
use std::hint::black_box;
use subgoal::agents::bc::{Bc, BcConfig};
use subgoal::agents::iql::{Iql, IqlConfig};
use subgoal::agents::td3_bc::{Td3Bc, Td3BcConfig};
use subgoal::agents::{Agent, AgentDims, Batch};
use subgoal::nn::normalizer::InputNormalizer;

const B: usize = 256;
const OBS: usize = 29;
const ACT: usize = 8;
const H: usize = 256;
const GROUP: &str = "agents_update";

/// (fan-in, fan-out, members) of each layer.
type Net = Vec<(usize, usize, usize)>;

fn mlp(d_in: usize, d_out: usize, members: usize) -> Net {
    vec![(d_in, H, members), (H, H, members), (H, d_out, members)]
}

fn fwd(net: &Net) -> f64 {
    net.iter()
        .map(|&(i, o, e)| 2.0 * (B * i * o * e) as f64)
        .sum()
}

/// Weight gradients of every layer plus input gradients of all but the first.
fn bwd(net: &Net) -> f64 {
    2.0 * fwd(net) - fwd(&net[..1].to_vec())
}

/// Input gradients only, first layer included (frozen weights, input needs a gradient).
fn bwd_input_only(net: &Net) -> f64 {
    fwd(net)
}

fn iql_flops() -> f64 {
    let (q, v, a) = (mlp(OBS + ACT, 1, 2), mlp(OBS, 1, 1), mlp(OBS, ACT, 1));
    fwd(&q) + fwd(&v) + (fwd(&v) + bwd(&v)) + (fwd(&q) + bwd(&q)) + (fwd(&a) + bwd(&a))
}

fn td3_bc_flops_per_step() -> f64 {
    let (q, q1, a) = (mlp(OBS + ACT, 1, 2), mlp(OBS + ACT, 1, 1), mlp(OBS, ACT, 1));
    let critic_step = fwd(&a) + fwd(&q) + fwd(&q) + bwd(&q);
    let actor_step = fwd(&a) + bwd(&a) + fwd(&q1) + bwd_input_only(&q1);
    (2.0 * critic_step + actor_step) / 2.0
}

fn bc_flops() -> f64 {
    let a = mlp(OBS, ACT, 1);
    fwd(&a) + bwd(&a)
}

fn batch(rng: &mut SmallRng) -> Batch {
    common::uniform_batch(rng, B, OBS, ACT)
}

/// Median seconds of `f` over `reps` runs after `warm` untimed ones.
fn median_secs(warm: usize, reps: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..warm {
        f();
    }
    common::median_secs(reps, &mut f)
}

/// Time of a plain burn matmul `[batch, m, k] × [batch, k, n]` on flex.
fn gemm_secs(device: &Device, batch: usize, m: usize, k: usize, n: usize) -> f64 {
    let a = Tensor::<3>::random([batch, m, k], Distribution::Default, device);
    let b = Tensor::<3>::random([batch, k, n], Distribution::Default, device);
    median_secs(5, 41, || {
        black_box(a.clone().matmul(b.clone()));
    })
}

/// How one update uses a network: forward passes, weight-gradient passes, input-gradient
/// passes, and whether the first layer's input gradient is among them.
struct Use<'a> {
    net: &'a Net,
    fwd: f64,
    wgrad: f64,
    igrad: f64,
    igrad_first_layer: bool,
}

/// Σ over an update's matrix products of the plain-matmul time at that shape (weight
/// gradients as `[i, B] × [B, o]`, input gradients as `[B, o] × [o, i]`): the update's time
/// if nothing but its GEMMs ran, each at flex's speed for its shape.
fn gemm_only_secs(
    device: &Device,
    cache: &mut Vec<((usize, usize, usize, usize), f64)>,
    uses: &[Use],
) -> f64 {
    let mut time = |e: usize, m: usize, k: usize, n: usize| -> f64 {
        if let Some((_, t)) = cache.iter().find(|(key, _)| *key == (e, m, k, n)) {
            return *t;
        }
        let t = gemm_secs(device, e, m, k, n);
        cache.push(((e, m, k, n), t));
        t
    };
    let mut total = 0.0;
    for u in uses {
        for (li, &(i, o, e)) in u.net.iter().enumerate() {
            total += u.fwd * time(e, B, i, o);
            if u.wgrad > 0.0 {
                total += u.wgrad * time(e, i, B, o);
            }
            if u.igrad > 0.0 && (li > 0 || u.igrad_first_layer) {
                total += u.igrad * time(e, B, o, i);
            }
        }
    }
    total
}

fn main() {
    // What `resolve_device` does for the CPU (see its docs); measured in both directions in
    // the report.
    let tuned = std::env::var_os("SUBGOAL_UNTUNED_MALLOC").is_none()
        && subgoal::nn::device::tune_host_allocator();
    println!(
        "[setup] {GROUP}: host allocator tuned: {tuned}; rayon threads: {}; host CPU: {}",
        rayon::current_num_threads(),
        common::cpu_line()
    );
    let mut c = common::criterion();
    let device = Device::flex();
    let mut rng = SmallRng::seed_from_u64(0);
    let dims = AgentDims {
        obs_dim: OBS,
        act_dim: ACT,
        goal_dim: 0,
    };
    let norm = InputNormalizer::identity(OBS, 0);
    let data = batch(&mut rng);

    let mut group = c.benchmark_group(GROUP);
    for (m, k, n) in [(H, H, H), (B, OBS, H)] {
        let a = Tensor::<2>::random([m, k], Distribution::Default, &device);
        let b = Tensor::<2>::random([k, n], Distribution::Default, &device);
        group.bench_function(format!("gemm_{m}x{k}x{n}"), |bench| {
            bench.iter(|| {
                let out = a.clone().matmul(b.clone());
                device.sync().unwrap();
                black_box(out)
            })
        });
    }
    let mut iql = Iql::new(IqlConfig::default(), dims, norm.clone(), &device).unwrap();
    group.bench_function("iql", |bench| {
        bench.iter(|| {
            black_box(iql.update(&data).unwrap());
            device.sync().unwrap();
        })
    });
    // One iteration = one full 2-step cycle (critic, critic + actor), so the median is not
    // skewed by which step a sample starts on.
    let mut td3 = Td3Bc::new(Td3BcConfig::default(), dims, norm.clone(), &device).unwrap();
    group.bench_function("td3_bc_2steps", |bench| {
        bench.iter(|| {
            black_box(td3.update(&data).unwrap());
            black_box(td3.update(&data).unwrap());
            device.sync().unwrap();
        })
    });
    let mut bc = Bc::new(BcConfig::default(), dims, norm, &device).unwrap();
    group.bench_function("bc", |bench| {
        bench.iter(|| {
            black_box(bc.update(&data).unwrap());
            device.sync().unwrap();
        })
    });
    group.finish();
    c.final_summary();

    let ns = |id: &str| common::median_ns(GROUP, id);
    let Some(peak_ns) = ns(&format!("gemm_{H}x{H}x{H}")) else {
        println!("[ratio] {GROUP}: estimates missing (filtered out?)");
        return;
    };
    let flops_256 = 2.0 * (H * H * H) as f64;
    if let Some(t) = ns(&format!("gemm_{B}x{OBS}x{H}")) {
        println!(
            "[gemm] {GROUP}: [{B},{OBS}]x[{OBS},{H}] {:.1} GFLOP/s",
            2.0 * (B * OBS * H) as f64 / t
        );
    }

    // GEMM-only estimate at the updates' own shapes (see gemm_only_secs).
    let (q, q1, v, a) = (
        mlp(OBS + ACT, 1, 2),
        mlp(OBS + ACT, 1, 1),
        mlp(OBS, 1, 1),
        mlp(OBS, ACT, 1),
    );
    let trained = |net, fwd| Use {
        net,
        fwd,
        wgrad: 1.0,
        igrad: 1.0,
        igrad_first_layer: false,
    };
    let mut cache = Vec::new();
    let iql_gemm = gemm_only_secs(
        &device,
        &mut cache,
        &[trained(&q, 2.0), trained(&v, 2.0), trained(&a, 1.0)],
    );
    let td3_gemm = gemm_only_secs(
        &device,
        &mut cache,
        &[
            trained(&a, 3.0),
            Use {
                net: &q,
                fwd: 4.0,
                wgrad: 2.0,
                igrad: 2.0,
                igrad_first_layer: false,
            },
            Use {
                net: &q1,
                fwd: 1.0,
                wgrad: 0.0,
                igrad: 1.0,
                igrad_first_layer: true,
            },
        ],
    ) / 2.0;
    let bc_gemm = gemm_only_secs(&device, &mut cache, &[trained(&a, 1.0)]);
    // The peak is the better of the two [256,256]×[256,256] measurements (criterion's median
    // and the median of the GEMM-only pass), so a noisy sample cannot flatter the ratio.
    let second = cache
        .iter()
        .find(|(k, _)| *k == (1, B, H, H))
        .map(|(_, t)| *t * 1e9);
    let peak = flops_256 / second.map_or(peak_ns, |t| t.min(peak_ns));
    println!(
        "[gemm] {GROUP}: [{H},{H}]x[{H},{H}] {:.1} GFLOP/s (criterion), {:.1} GFLOP/s (second pass); peak {peak:.1} GFLOP/s",
        flops_256 / peak_ns,
        second.map_or(f64::NAN, |t| flops_256 / t),
    );

    let bar = 0.55;
    for (id, per_iter, flops, gemm_secs) in [
        ("iql", 1.0, iql_flops(), iql_gemm),
        ("td3_bc_2steps", 2.0, td3_bc_flops_per_step(), td3_gemm),
        ("bc", 1.0, bc_flops(), bc_gemm),
    ] {
        let Some(t) = ns(id) else { continue };
        let step_ns = t / per_iter;
        let gflops = flops / step_ns;
        let ratio = gflops / peak;
        let verdict = if id == "bc" {
            "(no bar)"
        } else if ratio >= bar {
            "PASS"
        } else {
            "FAIL"
        };
        println!(
            "[ratio] {GROUP}: {id}: {:.1} steps/s, {:.1} MFLOP/step, {gflops:.1} GFLOP/s = {ratio:.3} of peak; bar ≥ {bar}: {verdict}; \
             GEMM-only time at its shapes {:.2} ms vs {:.2} ms per step ({:.0}%)",
            1e9 / step_ns,
            flops / 1e6,
            gemm_secs * 1e3,
            step_ns / 1e6,
            100.0 * gemm_secs * 1e9 / step_ns,
        );
    }
}
