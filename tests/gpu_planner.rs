//! The wgpu CEM planner against the CPU backend, on the same weights and the same
//! counter-based samples: every `shaders/*.wgsl` validates with naga on the CPU; on a wgpu
//! adapter (lavapipe where there is no GPU) the sampler's normals, candidate scores and
//! subgoals, elite sets, μ/σ refits and whole plans (HiGOC, distance-HiGOC, warm start, a
//! policy-based value, a model swap) agree within tolerance. Sizes are small (K ≤ 256, tiny
//! MLPs) because lavapipe runs the kernels on the CPU. With no adapter at all the GPU tests
//! print that they are skipped and why, and pass.

#[path = "common/wgpu.rs"]
mod wgpu_device;
use std::sync::Arc;
use subgoal::gpu::{GpuContext, WgpuPlanner};
use subgoal::nn::device::DeviceChoice;
use subgoal::planner::cpu::CpuPlanner;
use subgoal::planner::mlp::{Activation, FlatMlp};
use subgoal::planner::{
    ObjectiveKind, PlanRequest, PlannerBackend, PlannerConfig, PlannerModel, ValueModel,
    backend_for, rng,
};

const SD: usize = 5;
const GD: usize = 2;
const L: usize = 3;

#[test]
fn every_shader_parses_and_validates_with_naga() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "wgsl"))
        .collect();
    files.sort();
    assert!(files.len() >= 6, "expected the planner kernels in {dir:?}");
    // Each kernel is compiled with its family's shared declarations in front: the planner's
    // `Step` (src/gpu/planner.rs), the losses' `Dims` and reduction (src/nn/fused.rs).
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap();
    let (step, loss) = (read("planner_step.wgsl"), read("loss_common.wgsl"));
    for path in files {
        let own = std::fs::read_to_string(&path).unwrap();
        let name = path.file_name().unwrap().to_string_lossy();
        let source = match name.as_ref() {
            "planner_step.wgsl" | "loss_common.wgsl" => own,
            n if n.starts_with("planner_") => format!("{step}{own}"),
            n if n.starts_with("loss_") => format!("{loss}{own}"),
            _ => own,
        };
        let module = naga::front::wgsl::parse_str(&source)
            .unwrap_or_else(|e| panic!("{}: {}", path.display(), e.emit_to_string(&source)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::empty(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{}: {}", path.display(), e.emit_to_string(&source)));
        println!("{}: ok", path.display());
    }
}

/// The wgpu device, or `None` (after saying so) where this machine has no adapter; an
/// adapter that does not open fails the test.
fn gpu() -> Option<Arc<GpuContext>> {
    if wgpu_device::no_adapter("gpu_planner") {
        return None;
    }
    let sel = subgoal::gpu::select(DeviceChoice::Wgpu)
        .unwrap_or_else(|e| panic!("a wgpu adapter was found but did not open: {e}"));
    println!("{}", sel.reason);
    Some(
        sel.context
            .expect("an explicit wgpu choice yields a context"),
    )
}

/// Decoder [goal | latent] → goal with hidden widths 24 (GEMM path, partial tiles) and a
/// 2-wide head (narrow path); value [state | goal] → 1 with hidden 72 and 40 (two column
/// tiles, the second partial).
fn state_model(hidden: Activation, seed: u64) -> PlannerModel {
    let decoder = FlatMlp::random(&[GD + L, 24, 24, GD], hidden, Activation::Identity, seed);
    let value = FlatMlp::random(
        &[SD + GD, 72, 40, 1],
        Activation::Relu,
        Activation::Identity,
        seed + 1,
    );
    PlannerModel::new(decoder, value, SD, GD, L, vec![3, 1])
        .unwrap()
        .with_lift_state(vec![0.3, -0.2, 0.1, 0.5, -0.4])
        .unwrap()
}

/// Q(s, g, π(s, g)): a tanh policy of 3 actions and a critic over [s | g | a].
fn policy_model() -> PlannerModel {
    let decoder = FlatMlp::random(&[GD + L, 20, GD], Activation::Relu, Activation::Identity, 5);
    let actor = FlatMlp::random(&[SD + GD, 32, 3], Activation::Relu, Activation::Tanh, 6);
    let critic = FlatMlp::random(
        &[SD + GD + 3, 32, 32, 1],
        Activation::Relu,
        Activation::Identity,
        7,
    );
    PlannerModel::new(
        decoder,
        ValueModel::Policy { actor, critic },
        SD,
        GD,
        L,
        vec![0, 2],
    )
    .unwrap()
}

const STATE: [f32; SD] = [0.2, -0.1, 0.4, 0.0, 0.3];
const START: [f32; GD] = [0.2, 0.4];
const GOAL: [f32; GD] = [1.5, -0.8];

fn request(horizon: usize, seed: u64) -> PlanRequest<'static> {
    PlanRequest {
        state: &STATE,
        start_goal: &START,
        goal: &GOAL,
        horizon,
        seed,
        warm_mean: None,
    }
}

fn latents(k: usize, h: usize, seed: u64) -> Vec<f32> {
    (0..k * h * L)
        .map(|i| 1.3 * rng::normal(seed, i as u64))
        .collect()
}

fn close(a: f32, b: f32, tol: f32) -> bool {
    (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
}

fn assert_close(what: &str, a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(close(*x, *y, tol), "{what}[{i}]: cpu {x} vs wgpu {y}");
    }
}

#[test]
fn the_sampler_draws_the_cpu_generators_normals() {
    let Some(ctx) = gpu() else { return };
    let mut planner = WgpuPlanner::new(ctx, &state_model(Activation::Relu, 1)).unwrap();
    // Counters straddling 2^32 exercise the 64-bit carry; a seed with both halves set.
    for (seed, base) in [(0u64, 0u64), (0xDEAD_BEEF_1234_5678, (1 << 32) - 100)] {
        let got = planner.draw_normals(seed, base, 1000).unwrap();
        let mut worst = 0.0f32;
        for (i, g) in got.iter().enumerate() {
            let want = rng::normal(seed, base + i as u64);
            worst = worst.max((want - g).abs());
            assert!(
                (want - g).abs() < 2e-5 * (1.0 + want.abs()),
                "seed {seed:#x} counter {}: cpu {want} vs wgpu {g}",
                base + i as u64
            );
        }
        println!("seed {seed:#x}: worst |Δ| over 1000 normals = {worst:.2e}");
    }
}

/// Scores, subgoals, elite set and μ/σ of one iteration on given latents.
/// `chunk` caps the value rows per chunk of the value net.
fn check_iteration(model: &PlannerModel, config: &PlannerConfig, k: usize, h: usize, chunk: usize) {
    let Some(ctx) = gpu() else { return };
    let mut planner = WgpuPlanner::new(ctx, model)
        .unwrap()
        .with_max_chunk_rows(chunk);
    let r = request(h, 3);
    let z = latents(k, h, 11);
    let mut cpu = CpuPlanner::new();
    let want = cpu.evaluate(model, config, &r, &z, k).to_vec();
    let got = planner.evaluate(model, config, &r, &z, k).unwrap();
    assert_close("scores", &want, &got.scores, 1e-4);
    assert_close("subgoals", cpu.subgoals(), &got.subgoals, 1e-4);
    // Elites: the CPU's top ρK by score, in rank order (scores here have no ties).
    let e = config.elites();
    let mut order: Vec<usize> = (0..k).collect();
    order.sort_by(|&a, &b| want[b].total_cmp(&want[a]).then(a.cmp(&b)));
    let gpu_elites: Vec<usize> = got.elites.iter().map(|&i| i as usize).collect();
    assert_eq!(order[..e], gpu_elites[..], "elite ranks");
    let n = h * L;
    for j in 0..n {
        let m = order[..e].iter().map(|&c| z[c * n + j]).sum::<f32>() / e as f32;
        let v = order[..e]
            .iter()
            .map(|&c| (z[c * n + j] - m).powi(2))
            .sum::<f32>()
            / e as f32;
        assert!(
            close(m, got.mean[j], 1e-4),
            "mean[{j}]: cpu {m} vs wgpu {}",
            got.mean[j]
        );
        let s = v.sqrt().max(config.min_std);
        assert!(
            close(s, got.std[j], 1e-4),
            "std[{j}]: cpu {s} vs wgpu {}",
            got.std[j]
        );
    }
}

#[test]
fn one_iteration_agrees_with_the_cpu_higoc() {
    let config = PlannerConfig {
        samples: 200,
        elite_fraction: 0.2,
        prior_weight: 0.1,
        ..Default::default()
    };
    check_iteration(
        &state_model(Activation::Relu, 1),
        &config,
        200,
        4,
        usize::MAX,
    );
}

#[test]
fn one_iteration_agrees_with_the_cpu_distance_and_tanh() {
    let config = PlannerConfig {
        samples: 256,
        elite_fraction: 0.25,
        prior_weight: 0.05,
        objective: ObjectiveKind::Distance { alpha: -0.3 },
        ..Default::default()
    };
    // 1536 value rows in chunks of 100: 16 chunks, the last one partial.
    check_iteration(&state_model(Activation::Tanh, 2), &config, 256, 5, 100);
}

#[test]
fn one_iteration_agrees_with_the_cpu_policy_value() {
    let config = PlannerConfig {
        samples: 96,
        elite_fraction: 0.25,
        ..Default::default()
    };
    check_iteration(&policy_model(), &config, 96, 3, 70);
}

/// Whole plans: same seed, same objective and subgoals.
fn check_plan(
    planner: &mut WgpuPlanner,
    model: &PlannerModel,
    config: &PlannerConfig,
    r: &PlanRequest,
) -> (subgoal::planner::Plan, subgoal::planner::Plan) {
    let want = CpuPlanner::new().plan(model, config, r).unwrap();
    let got = planner.plan(model, config, r).unwrap();
    println!(
        "K {} H {} N {}: objective cpu {} wgpu {}",
        config.samples, r.horizon, config.iterations, want.objective, got.objective
    );
    assert!(
        close(want.objective, got.objective, 1e-3),
        "objective: cpu {} vs wgpu {}",
        want.objective,
        got.objective
    );
    assert_close("plan subgoals", &want.subgoals, &got.subgoals, 2e-3);
    assert_close("plan latents", &want.latents, &got.latents, 2e-3);
    assert_close("plan mean", &want.mean, &got.mean, 2e-3);
    assert_eq!(got.horizon, r.horizon);
    (want, got)
}

#[test]
fn whole_plans_agree_with_the_cpu_both_objectives_and_warm_start() {
    let Some(ctx) = gpu() else { return };
    let model = state_model(Activation::Relu, 3);
    let mut planner = WgpuPlanner::new(ctx, &model).unwrap();
    let higoc = PlannerConfig {
        samples: 128,
        horizon: 4,
        iterations: 4,
        elite_fraction: 0.25,
        ..Default::default()
    };
    let (_, first) = check_plan(&mut planner, &model, &higoc, &request(4, 21));
    // Warm start from the previous plan's μ, shifted by one slot.
    let warm = PlannerConfig {
        warm_start: true,
        ..higoc.clone()
    };
    let r = PlanRequest {
        warm_mean: Some(&first.mean),
        ..request(4, 22)
    };
    check_plan(&mut planner, &model, &warm, &r);
    let distance = PlannerConfig {
        samples: 160,
        horizon: 3,
        iterations: 3,
        objective: ObjectiveKind::Distance { alpha: 0.2 },
        ..Default::default()
    };
    check_plan(&mut planner, &model, &distance, &request(3, 23));
}

#[test]
fn a_different_model_is_uploaded_and_planned_with() {
    let Some(ctx) = gpu() else { return };
    let a = state_model(Activation::Relu, 4);
    let b = policy_model();
    let mut planner = WgpuPlanner::new(ctx, &a).unwrap();
    let config = PlannerConfig {
        samples: 64,
        horizon: 3,
        iterations: 2,
        ..Default::default()
    };
    check_plan(&mut planner, &a, &config, &request(3, 5));
    // plan() sees other weights (and other dims) and re-uploads; set_model does it eagerly.
    check_plan(&mut planner, &b, &config, &request(3, 5));
    planner.set_model(&a).unwrap();
    check_plan(&mut planner, &a, &config, &request(3, 6));
    // Bad input is an Err, not a panic.
    let bad = PlanRequest {
        state: &STATE[..3],
        ..request(3, 5)
    };
    let err = planner.plan(&a, &config, &bad).unwrap_err().to_string();
    assert!(err.contains("state"), "{err}");
}

#[test]
fn backend_for_gives_a_backend_or_an_error_never_a_panic() {
    let model = state_model(Activation::Relu, 1);
    let (cpu, why) = backend_for(DeviceChoice::Cpu, &model).unwrap();
    assert_eq!(cpu.name(), "cpu");
    println!("cpu: {why}");
    match backend_for(DeviceChoice::Wgpu, &model) {
        Ok((b, why)) => {
            assert_eq!(b.name(), "wgpu");
            println!("wgpu: {why}");
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.contains("fix"), "the error names the fix: {msg}");
            println!("wgpu: {msg}");
        }
    }
    let (auto, why) = backend_for(DeviceChoice::Auto, &model).unwrap();
    println!("auto: {} ({why})", auto.name());
    assert!(!why.is_empty());
    // A software adapter is never what auto picks.
    if auto.name() == "wgpu" {
        assert!(why.contains("GPU adapter"), "{why}");
    }
}
